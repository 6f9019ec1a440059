//! Evaluation over a dataset split with every protocol at once:
//!
//! - YCB-Video: ADD-S AUC and ADD(S) AUC (VOCap, max 0.1 m) per object, pooled "ALL"
//!   and class "MEAN", missed objects counted as failures;
//! - LineMOD / Occlusion-LineMOD: ADD(S) < 0.1 · diameter;
//! - BOP19: AR of MSSD and MSPD with the models' symmetries (sphere-gated MSSD).
//!
//! Estimates come from the network, from ground-truth segmentation and offsets
//! (`GtSanity`, checks everything but the network) or from a BOP results CSV of any
//! method. ADD, ADD-S, MSSD and MSPD are computed on every model point (the
//! object's `metric_points`: all mesh vertices, or YCB-Video's whole `points.xyz`).

use std::collections::HashMap;
use std::time::Instant;

use dks_geom::Pose;
use metrics::{AucTable, InstanceResult, RecallTable, TargetErrors};
use rgbd_io::{Frame, RgbdDataset};
use serde::{Deserialize, Serialize};

use anyhow::Result;
use dkspose::objects::ObjectSet;
use dkspose::predictor::{gt_offsets, poses_from_offsets, PoseEstimate, Predictor};
use dkspose::prep::{prepare, PrepConfig};

/// What produces the estimates.
#[derive(Debug, Clone, Copy)]
pub enum Source<'a> {
    /// The trained network.
    Network(&'a Predictor),
    /// Ground-truth segmentation and offsets fed into voting and fitting: checks
    /// everything but the network (should give ≈ 100 AUC).
    GtSanity { prep: PrepConfig, vote: hough_vote::VoteConfig, seed: u64 },
    /// Estimates read from a BOP results CSV of any method, keyed by (scene, image).
    Results(&'a HashMap<(u32, u32), Vec<PoseEstimate>>),
}

/// Groups BOP results rows by (scene_id, im_id) as estimates for [`Source::Results`].
pub fn results_by_frame(rows: &[rgbd_io::BopResult]) -> HashMap<(u32, u32), Vec<PoseEstimate>> {
    let mut map: HashMap<(u32, u32), Vec<PoseEstimate>> = HashMap::new();
    for r in rows {
        map.entry((r.scene_id, r.im_id)).or_default().push(PoseEstimate {
            obj_id: r.obj_id,
            pose: r.pose,
            score: r.score as f32,
            n_points: 0,
            n_votes: 0,
            instance: 0,
            flags: pose_fit::PoseFlags::empty(),
            keypoints: Vec::new(),
        });
    }
    map
}

/// One evaluated ground-truth instance.
#[derive(Debug, Clone, Serialize)]
pub struct InstanceRecord {
    pub scene_id: u32,
    pub im_id: u32,
    pub obj_id: u32,
    pub gt_index: usize,
    /// ADD and ADD-S in metres; `None` when no pose was estimated (a failure).
    pub add: Option<f64>,
    pub adds: Option<f64>,
    /// BOP MSSD (m, sphere-gated) and MSPD (px × 640 / image width).
    pub mssd: Option<f64>,
    pub mspd: Option<f64>,
    /// BOP19 VSD per τ of [`metrics::vsd_taus`] (δ = 15 mm); `None` for a miss, a
    /// frame without depth, a point-only model, or `EvalConfig::vsd == false`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vsd: Option<Vec<f64>>,
    pub score: Option<f32>,
    /// Keypoint error (m): mean distance between the voted keypoints and the GT ones
    /// (the model keypoints at the GT pose), the smallest over the object's symmetries;
    /// `None` without a voted estimate (failures, results CSVs).
    pub kp_err: Option<f64>,
}

/// Per-frame timings (ms): means over all frames, and medians over the frames after
/// the first (warm-up). `total` = preprocessing + network + pose (file loading apart).
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct Timings {
    pub load_ms: f64,
    pub prep_ms: f64,
    pub network_ms: f64,
    pub pose_ms: f64,
    #[serde(default)]
    pub median_load_ms: f64,
    #[serde(default)]
    pub median_prep_ms: f64,
    #[serde(default)]
    pub median_network_ms: f64,
    #[serde(default)]
    pub median_pose_ms: f64,
    #[serde(default)]
    pub median_total_ms: f64,
}

/// Median of `v` (sorts it); `None` when empty.
pub(crate) fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    Some(if v.len() % 2 == 1 { v[m] } else { 0.5 * (v[m - 1] + v[m]) })
}

/// The result of an evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub mode: String,
    pub split: String,
    pub n_frames: usize,
    pub n_instances: usize,
    /// YCB-Video AUC table.
    pub table: AucTable,
    /// LineMOD ADD(S)-0.1d and BOP AR table.
    pub recall: RecallTable,
    pub timings: Timings,
    /// Network parameters (evaluations of a checkpoint only).
    pub n_params: Option<usize>,
    /// Mean keypoint error (m) over the instances with a voted estimate.
    pub mean_kp_err: Option<f64>,
    /// Point segmentation IoU per class (the paper's Table 5), network evaluations of
    /// frames with visible masks only.
    pub segmentation: Option<SegmentationTable>,
    pub instances: Vec<InstanceRecord>,
}

/// Per-class IoU of the predicted point labels against the GT labels of the same
/// sampled points, pooled over frames: IoU = TP / (TP + FP + FN).
#[derive(Debug, Clone, Serialize)]
pub struct SegmentationTable {
    /// Frames that contributed (those whose masks were available).
    pub frames: usize,
    /// `(obj_id, name, IoU %)` per object class with any GT or predicted point.
    pub per_object: Vec<(u32, String, f64)>,
    /// Background IoU (%).
    pub background: f64,
    /// Mean over `per_object` (%), the paper's mIoU.
    pub miou: f64,
    /// Where each class's GT points went: one row per class with GT points
    /// (background first), for telling a missed object from a confused one.
    pub confusion: Vec<ConfusionRow>,
}

/// The predicted labels of one GT class's sampled points, pooled over frames.
#[derive(Debug, Clone, Serialize)]
pub struct ConfusionRow {
    /// 0 for background.
    pub obj_id: u32,
    pub name: String,
    /// GT points of this class.
    pub gt_points: u64,
    /// `(obj_id, name, share %)` of the predicted labels, largest first (at most
    /// [`CONFUSION_TOP`] entries; the rest is summed into nothing, so shares may
    /// add to less than 100).
    pub predicted_as: Vec<(u32, String, f64)>,
}

/// Predicted labels listed per GT class in [`ConfusionRow::predicted_as`].
pub const CONFUSION_TOP: usize = 3;

impl SegmentationTable {
    /// A Markdown table.
    pub fn to_markdown(&self) -> String {
        let mut s = format!(
            "Point segmentation IoU (%, {} frames; mIoU over objects):\n\n| id | object | IoU |\n|---:|---|---:|\n",
            self.frames
        );
        for (id, name, iou) in &self.per_object {
            s.push_str(&format!("| {id} | {name} | {iou:.2} |\n"));
        }
        s.push_str(&format!(
            "|  | background | {:.2} |\n|  | **mIoU** | {:.2} |\n",
            self.background, self.miou
        ));
        if !self.confusion.is_empty() {
            s.push_str(&format!(
                "\nWhere the GT points of each class went (share of its sampled points per predicted label, top {CONFUSION_TOP}):\n\n| id | GT class | GT points | predicted as |\n|---:|---|---:|---|\n"
            ));
            for r in &self.confusion {
                let to: Vec<String> =
                    r.predicted_as.iter().map(|(_, n, p)| format!("{n} {p:.1} %")).collect();
                s.push_str(&format!(
                    "| {} | {} | {} | {} |\n",
                    r.obj_id,
                    r.name,
                    r.gt_points,
                    to.join(", ")
                ));
            }
        }
        s
    }
}

/// Confusion counts of point labels, per class (0 = background).
#[derive(Debug, Default)]
struct SegCounts {
    frames: usize,
    tp: Vec<u64>,
    fp: Vec<u64>,
    fn_: Vec<u64>,
    /// `cm[g][p]`: points of GT class `g` predicted as `p` (square, grown on demand).
    cm: Vec<Vec<u64>>,
}

impl SegCounts {
    fn add(&mut self, gt: &[u32], pred: &[u32]) {
        let n = gt.iter().chain(pred).map(|&c| c as usize + 1).max().unwrap_or(0);
        for v in [&mut self.tp, &mut self.fp, &mut self.fn_] {
            if v.len() < n {
                v.resize(n, 0);
            }
        }
        if self.cm.len() < n {
            self.cm.resize(n, Vec::new());
        }
        for row in &mut self.cm {
            row.resize(row.len().max(n), 0);
        }
        for (&g, &p) in gt.iter().zip(pred) {
            self.cm[g as usize][p as usize] += 1;
            if g == p {
                self.tp[g as usize] += 1;
            } else {
                self.fp[p as usize] += 1;
                self.fn_[g as usize] += 1;
            }
        }
        self.frames += 1;
    }

    fn table(&self, objects: &ObjectSet) -> Option<SegmentationTable> {
        if self.frames == 0 {
            return None;
        }
        let iou = |c: usize| {
            let d = self.tp[c] + self.fp[c] + self.fn_[c];
            (d > 0).then(|| 100.0 * self.tp[c] as f64 / d as f64)
        };
        let per_object: Vec<(u32, String, f64)> = (1..self.tp.len())
            .filter_map(|c| {
                let o = objects.by_class(c as u32)?;
                Some((o.obj_id, o.name.clone(), iou(c)?))
            })
            .collect();
        let miou = if per_object.is_empty() {
            0.0
        } else {
            per_object.iter().map(|x| x.2).sum::<f64>() / per_object.len() as f64
        };
        let name_of = |c: usize| -> Option<(u32, String)> {
            if c == 0 {
                Some((0, "background".to_string()))
            } else {
                objects.by_class(c as u32).map(|o| (o.obj_id, o.name.clone()))
            }
        };
        let confusion = self
            .cm
            .iter()
            .enumerate()
            .filter_map(|(g, row)| {
                let total: u64 = row.iter().sum();
                let (obj_id, name) = name_of(g)?;
                if total == 0 {
                    return None;
                }
                let mut to: Vec<(usize, u64)> =
                    row.iter().copied().enumerate().filter(|x| x.1 > 0).collect();
                // Largest share first; ties by class for a stable report.
                to.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
                let predicted_as = to
                    .into_iter()
                    .take(CONFUSION_TOP)
                    .filter_map(|(p, k)| {
                        let (id, n) = name_of(p)?;
                        Some((id, n, 100.0 * k as f64 / total as f64))
                    })
                    .collect();
                Some(ConfusionRow { obj_id, name, gt_points: total, predicted_as })
            })
            .collect();
        Some(SegmentationTable {
            frames: self.frames,
            per_object,
            background: iou(0).unwrap_or(0.0),
            miou,
            confusion,
        })
    }
}

/// Settings of an evaluation run.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    pub split: String,
    /// GT instances less visible than this are not evaluated (BOP uses 0.1).
    pub min_visib_fract: f64,
    /// Evaluate at most this many frames (all when `None`).
    pub max_frames: Option<usize>,
    /// Compute VSD (two renders of the model per estimate) where the frame has depth
    /// and the model has faces.
    pub vsd: bool,
    /// Only these `(scene, image)` frames (a BOP test-targets file's); all when `None`.
    pub frames: Option<std::collections::BTreeSet<(u32, u32)>>,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            split: "test".into(),
            min_visib_fract: 0.1,
            max_frames: None,
            vsd: true,
            frames: None,
        }
    }
}

/// The symmetry transforms (model frame, metres, identity first) of every object, as
/// bop_toolkit expands them (continuous symmetries at 0.01 rad).
pub fn symmetry_sets(objects: &ObjectSet) -> HashMap<u32, Vec<Pose>> {
    objects
        .entries
        .iter()
        .map(|o| {
            let cont: Vec<metrics::ContinuousSymmetry> = o
                .info
                .symmetries_continuous
                .iter()
                .map(|c| metrics::ContinuousSymmetry {
                    axis: c.axis.into(),
                    offset: c.offset.into(),
                })
                .collect();
            (o.obj_id, metrics::expand_symmetries(&o.info.symmetries_discrete, &cont, 0.01))
        })
        .collect()
}

/// BOP19 VSD errors (one per τ of [`metrics::vsd_taus`], δ = 15 mm) of an estimate:
/// `mesh` rendered alone at both poses with the project's rasteriser (no culling: the
/// depth test decides, as OpenGL does in the toolkit) against the frame's depth. All
/// ones when the toolkit's sphere-projection gate fails; `None` without depth or faces.
pub fn vsd_errors(
    frame: &Frame,
    mesh: &dks_geom::Mesh,
    diameter: f64,
    gt: &Pose,
    est: &Pose,
) -> Option<Vec<f64>> {
    let k = &frame.intrinsics;
    let d = &frame.depth;
    if d.data.is_empty() || mesh.faces.is_empty() || (d.width, d.height) != (k.width, k.height) {
        return None;
    }
    let taus = metrics::vsd_taus();
    if !metrics::sphere_projections_overlap(diameter, gt, est) {
        return Some(vec![1.0; taus.len()]);
    }
    let (dg, de) = (render_model_depth(k, mesh, gt), render_model_depth(k, mesh, est));
    Some(metrics::vsd(d, &dg, &de, k, metrics::VSD_DELTA_M, &taus, diameter))
}

/// The z-depth (m, 0 = not covered) of `mesh` alone at `pose`, `k.width × k.height`, as
/// VSD renders it: the project's rasteriser (pixel centres at integers), no culling.
pub fn render_model_depth(
    k: &dks_geom::Intrinsics,
    mesh: &dks_geom::Mesh,
    pose: &Pose,
) -> dks_geom::DepthMap {
    let opts = dks_synth::raster::RenderOptions { cull_backfaces: false, ..Default::default() };
    let inst = [dks_synth::raster::RenderInstance { mesh, pose: *pose, instance_id: 1 }];
    dks_synth::raster::render(k, &inst, &opts).depth
}

/// Matches estimates to GT instances one-to-one per object id, greedily by centre
/// distance, and computes ADD, ADD-S, MSSD, MSPD (and VSD when `with_vsd`, see
/// [`vsd_errors`]) for each GT instance. `syms` comes from [`symmetry_sets`].
pub fn score_frame(
    frame: &Frame,
    objects: &ObjectSet,
    syms: &HashMap<u32, Vec<Pose>>,
    estimates: &[PoseEstimate],
    min_visib_fract: f64,
    with_vsd: bool,
) -> Vec<InstanceRecord> {
    let gts: Vec<usize> = (0..frame.gt.len())
        .filter(|&i| frame.gt[i].visib_fract.unwrap_or(1.0) >= min_visib_fract)
        .filter(|&i| objects.by_id(frame.gt[i].obj_id).is_some())
        .collect();
    let mut pairs = Vec::new();
    for &gi in &gts {
        for (ei, e) in estimates.iter().enumerate() {
            if e.obj_id == frame.gt[gi].obj_id {
                pairs.push(((e.pose.t - frame.gt[gi].pose.t).norm(), gi, ei));
            }
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut gt_used = vec![None; frame.gt.len()];
    let mut est_used = vec![false; estimates.len()];
    for (_, gi, ei) in pairs {
        if gt_used[gi].is_none() && !est_used[ei] {
            gt_used[gi] = Some(ei);
            est_used[ei] = true;
        }
    }
    gts.iter()
        .map(|&gi| {
            let g = &frame.gt[gi];
            let none = (None, None, None, None, None, None, None);
            let (add, adds, mssd, mspd, vsd, score, kp_err) =
                match (gt_used[gi], objects.by_id(g.obj_id)) {
                    (Some(ei), Some(obj)) => {
                        let e = &estimates[ei];
                        let pts = &obj.metric_points;
                        let sy = syms.get(&g.obj_id).map(Vec::as_slice).unwrap_or(&[]);
                        let k = &frame.intrinsics;
                        let mssd = metrics::mssd(pts, &g.pose, &e.pose, sy);
                        let mssd = metrics::sphere_gate(mssd, &g.pose, &e.pose, obj.info.diameter);
                        let mspd = metrics::mspd(pts, k, &g.pose, &e.pose, sy) * 640.0
                            / k.width.max(1) as f64;
                        (
                            Some(metrics::add(pts, &g.pose, &e.pose)),
                            Some(metrics::adds(pts, &g.pose, &e.pose)),
                            Some(mssd),
                            Some(mspd),
                            if with_vsd {
                                vsd_errors(frame, &obj.mesh, obj.info.diameter, &g.pose, &e.pose)
                            } else {
                                None
                            },
                            Some(e.score),
                            keypoint_error(&e.keypoints, &obj.keypoints, &g.pose, sy),
                        )
                    }
                    _ => none,
                };
            InstanceRecord {
                scene_id: frame.scene_id,
                im_id: frame.im_id,
                obj_id: g.obj_id,
                gt_index: g.gt_index,
                add,
                adds,
                mssd,
                mspd,
                vsd,
                score,
                kp_err,
            }
        })
        .collect()
}

/// Mean distance (m) between voted keypoints (camera frame) and the model keypoints at
/// the GT pose, minimised over the symmetry transforms `syms` (identity when empty).
/// `None` when the counts differ or nothing was voted.
pub fn keypoint_error(
    voted: &[nalgebra::Vector3<f64>],
    model_kps: &[nalgebra::Vector3<f64>],
    gt: &Pose,
    syms: &[Pose],
) -> Option<f64> {
    if voted.is_empty() || voted.len() != model_kps.len() {
        return None;
    }
    let identity = [Pose::identity()];
    let syms = if syms.is_empty() { &identity[..] } else { syms };
    syms.iter()
        .map(|s| {
            voted
                .iter()
                .zip(model_kps)
                .map(|(v, k)| (v - gt.apply(&s.apply(k))).norm())
                .sum::<f64>()
                / voted.len() as f64
        })
        .min_by(f64::total_cmp)
}

/// The BOP toolkit's rule for results with several estimates of one object in an
/// image: per object, the `n` estimates with the highest scores are kept, `n` being the
/// number of GT instances of that object in the image (ties keep file order).
pub fn top_estimates_per_object(frame: &Frame, est: &mut [PoseEstimate]) -> Vec<PoseEstimate> {
    est.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut kept: HashMap<u32, usize> = HashMap::new();
    est.iter()
        .filter(|e| {
            let n_gt = frame.gt.iter().filter(|g| g.obj_id == e.obj_id).count();
            let k = kept.entry(e.obj_id).or_default();
            *k += 1;
            *k <= n_gt
        })
        .cloned()
        .collect()
}

/// Checks a results CSV against a dataset split and an object set before scoring:
/// every row must name a frame of the split and a known object. The error names the
/// file, the row's scene/image/object and how many rows are affected.
pub fn check_results(
    csv: &std::path::Path,
    rows: &[rgbd_io::BopResult],
    frames: &[rgbd_io::FrameId],
    split: &str,
    objects: &ObjectSet,
) -> Result<()> {
    let known: std::collections::HashSet<(u32, u32)> =
        frames.iter().filter(|f| f.split == split).map(|f| (f.scene, f.image)).collect();
    let bad_frame: Vec<&rgbd_io::BopResult> =
        rows.iter().filter(|r| !known.contains(&(r.scene_id, r.im_id))).collect();
    if let Some(r) = bad_frame.first() {
        return Err(crate::data_err(format!(
            "{}: {} rows name frames not in split '{split}' (first: scene {}, image {})",
            csv.display(),
            bad_frame.len(),
            r.scene_id,
            r.im_id
        )));
    }
    let bad_obj: Vec<&rgbd_io::BopResult> =
        rows.iter().filter(|r| objects.by_id(r.obj_id).is_none()).collect();
    if let Some(r) = bad_obj.first() {
        return Err(crate::data_err(format!(
            "{}: {} rows name unknown objects (first: obj_id {} in scene {}, image {})",
            csv.display(),
            bad_obj.len(),
            r.obj_id,
            r.scene_id,
            r.im_id
        )));
    }
    Ok(())
}

/// Estimates for one frame from the chosen source, with timings added to `t`.
pub fn estimate_frame(
    frame: &Frame,
    objects: &ObjectSet,
    source: &Source<'_>,
    t: &mut Timings,
) -> Result<Vec<PoseEstimate>> {
    Ok(estimate_frame_labels(frame, objects, source, t)?.0)
}

/// [`estimate_frame`], plus for the network the sampled points' source pixels and
/// predicted labels (for the segmentation IoU).
#[allow(clippy::type_complexity)]
fn estimate_frame_labels(
    frame: &Frame,
    objects: &ObjectSet,
    source: &Source<'_>,
    t: &mut Timings,
) -> Result<(Vec<PoseEstimate>, Option<(Vec<u32>, Vec<u32>)>)> {
    let est = match source {
        Source::Network(pred) => {
            let t0 = Instant::now();
            let p = pred.prepare(frame)?;
            let t1 = Instant::now();
            let net = pred.network(&p)?;
            let t2 = Instant::now();
            let mut est = pred.poses(&p, &net)?;
            pred.refine(frame, &mut est);
            t.prep_ms += (t1 - t0).as_secs_f64() * 1e3;
            t.network_ms += (t2 - t1).as_secs_f64() * 1e3;
            t.pose_ms += t2.elapsed().as_secs_f64() * 1e3;
            return Ok((est, Some((p.pixel, net.labels))));
        }
        Source::Results(map) => {
            let mut est = map.get(&(frame.scene_id, frame.im_id)).cloned().unwrap_or_default();
            top_estimates_per_object(frame, &mut est)
        }
        Source::GtSanity { prep, vote, seed } => {
            let t0 = Instant::now();
            let p = prepare(frame, objects, prep, true, *seed)?;
            let t1 = Instant::now();
            let (labels, ctr, kp) = gt_offsets(&p);
            let est = poses_from_offsets(objects, &p.xyz, &labels, &ctr, &kp, vote)?;
            t.prep_ms += (t1 - t0).as_secs_f64() * 1e3;
            t.pose_ms += t1.elapsed().as_secs_f64() * 1e3;
            est
        }
    };
    Ok((est, None))
}

/// Evaluates the frames of split `cfg.split` of any dataset (BOP split name; YCB-Video
/// `data` or `data_syn`, optionally restricted by a frame list such as the keyframes;
/// LineMOD `data`). `on_frame(done, total, frame, estimates)` is
/// called after each frame (progress bars, overlays).
pub fn evaluate(
    ds: &dyn RgbdDataset,
    objects: &ObjectSet,
    source: &Source<'_>,
    cfg: &EvalConfig,
    mut on_frame: impl FnMut(usize, usize, &Frame, &[PoseEstimate]),
) -> Result<EvalReport> {
    let mut ids: Vec<rgbd_io::FrameId> = ds
        .frame_ids()?
        .into_iter()
        .filter(|f| f.split == cfg.split)
        .filter(|f| cfg.frames.as_ref().is_none_or(|s| s.contains(&(f.scene, f.image))))
        .collect();
    if let Some(m) = cfg.max_frames {
        ids.truncate(m);
    }
    if ids.is_empty() {
        return Err(crate::data_err(format!(
            "{}: split '{}' has no frames",
            ds.root().display(),
            cfg.split
        )));
    }
    let syms = symmetry_sets(objects);
    let mut seg = SegCounts::default();
    let mut t = Timings::default();
    let mut records = Vec::new();
    // Per-frame [load, prep, network, pose, total] after the warm-up frame.
    let mut per_frame: [Vec<f64>; 5] = Default::default();
    for (i, id) in ids.iter().enumerate() {
        let before = t;
        let t0 = Instant::now();
        // A results CSV is scored against the GT alone: no images needed.
        let frame = match source {
            Source::Results(_) => ds.load_gt_frame(id)?,
            _ => ds.load_frame(id)?,
        };
        t.load_ms += t0.elapsed().as_secs_f64() * 1e3;
        let (est, labelled) = estimate_frame_labels(&frame, objects, source, &mut t)?;
        if let (Source::Network(pred), Some((pixel, labels))) = (source, labelled) {
            // Segmentation against the GT masks (not timed; frames without masks skip).
            let mut f = frame.clone();
            f.gt.retain(|g| pred.objects.by_id(g.obj_id).is_some());
            if let Ok(tg) = dkspose::prep::point_targets(&f, &pred.objects, &pixel) {
                seg.add(&tg.labels, &labels);
            }
        }
        if i > 0 || ids.len() == 1 {
            let d = [
                t.load_ms - before.load_ms,
                t.prep_ms - before.prep_ms,
                t.network_ms - before.network_ms,
                t.pose_ms - before.pose_ms,
            ];
            for (k, x) in d.iter().enumerate() {
                per_frame[k].push(*x);
            }
            per_frame[4].push(d[1] + d[2] + d[3]);
        }
        records.extend(score_frame(&frame, objects, &syms, &est, cfg.min_visib_fract, cfg.vsd));
        on_frame(i + 1, ids.len(), &frame, &est);
    }
    let [ml, mp, mn, mo, mt] = per_frame.each_mut().map(|v| median(v).unwrap_or(0.0));
    t.median_load_ms = ml;
    t.median_prep_ms = mp;
    t.median_network_ms = mn;
    t.median_pose_ms = mo;
    t.median_total_ms = mt;
    let n = ids.len() as f64;
    t.load_ms /= n;
    t.prep_ms /= n;
    t.network_ms /= n;
    t.pose_ms /= n;
    let results: Vec<InstanceResult> = records
        .iter()
        .filter_map(|r| {
            let obj = objects.by_id(r.obj_id)?;
            Some(InstanceResult {
                obj_id: r.obj_id,
                name: obj.name.clone(),
                adds: r.adds,
                add: r.add,
                symmetric: obj.symmetric,
            })
        })
        .collect();
    let table = AucTable::from_results(&results, 0.1);
    let recall = recall_table(objects, &records);
    Ok(EvalReport {
        mode: match source {
            Source::Network(_) => "network".into(),
            Source::GtSanity { .. } => "gt-sanity".into(),
            Source::Results(_) => "results-csv".into(),
        },
        split: cfg.split.clone(),
        n_frames: ids.len(),
        n_instances: records.len(),
        table,
        recall,
        timings: t,
        n_params: match source {
            Source::Network(p) => Some(p.network.n_params()),
            _ => None,
        },
        segmentation: match source {
            Source::Network(pred) => seg.table(&pred.objects),
            _ => None,
        },
        mean_kp_err: {
            let e: Vec<f64> = records.iter().filter_map(|r| r.kp_err).collect();
            (!e.is_empty()).then(|| e.iter().sum::<f64>() / e.len() as f64)
        },
        instances: records,
    })
}

/// The LineMOD / BOP recall table of evaluated instances (objects not in `objects`
/// are skipped).
pub fn recall_table(objects: &ObjectSet, records: &[InstanceRecord]) -> RecallTable {
    let targets: Vec<TargetErrors> = records
        .iter()
        .filter_map(|r| {
            let obj = objects.by_id(r.obj_id)?;
            Some(TargetErrors {
                obj_id: r.obj_id,
                name: obj.name.clone(),
                symmetric: obj.symmetric,
                diameter: obj.info.diameter,
                add: r.add,
                adds: r.adds,
                mssd: r.mssd,
                mspd: r.mspd,
                vsd: r.vsd.clone(),
            })
        })
        .collect();
    RecallTable::from_targets(&targets)
}

/// Writes the accuracy-vs-threshold curves of an evaluation (ADD-S and ADD(S) of all
/// instances pooled, plus ADD-S per object) as a PNG: the YCB-Video AUC is the area
/// under these curves up to 0.1 m.
pub fn write_curves_png(
    report: &EvalReport,
    objects: &ObjectSet,
    path: &std::path::Path,
) -> Result<()> {
    use crate::plot::{accuracy_curve, LineChart, Series, PALETTE};
    let max = 0.1;
    let n = 200;
    let adds: Vec<f64> = report.instances.iter().map(|r| r.adds.unwrap_or(f64::INFINITY)).collect();
    let add_s: Vec<f64> = report
        .instances
        .iter()
        .map(|r| {
            let sym = objects.by_id(r.obj_id).map(|o| o.symmetric).unwrap_or(false);
            if sym { r.adds } else { r.add }.unwrap_or(f64::INFINITY)
        })
        .collect();
    let cm = |c: Vec<(f64, f64)>| c.into_iter().map(|(x, y)| (x * 100.0, y)).collect();
    let mut series = vec![
        Series {
            name: format!("ADD-S ALL (AUC {:.1})", report.table.all().adds_auc),
            color: [0, 0, 0],
            points: cm(accuracy_curve(&adds, max, n)),
        },
        Series {
            name: format!("ADD(S) ALL (AUC {:.1})", report.table.all().add_s_auc),
            color: [120, 120, 120],
            points: cm(accuracy_curve(&add_s, max, n)),
        },
    ];
    for (i, row) in report.table.rows().iter().enumerate() {
        let Some(id) = row.obj_id else { continue };
        let e: Vec<f64> = report
            .instances
            .iter()
            .filter(|r| r.obj_id == id)
            .map(|r| r.adds.unwrap_or(f64::INFINITY))
            .collect();
        series.push(Series {
            name: format!("{} ADD-S ({:.1})", row.name, row.adds_auc),
            color: PALETTE[i % PALETTE.len()],
            points: cm(accuracy_curve(&e, max, n)),
        });
    }
    let chart = LineChart {
        title: format!("ACCURACY VS THRESHOLD ({} INSTANCES)", report.n_instances),
        x_label: "THRESHOLD (CM)".into(),
        y_label: "ACCURACY (%)".into(),
        x_range: Some((0.0, 10.0)),
        y_range: Some((0.0, 100.0)),
        log_y: false,
        series,
    };
    chart.write_png(path, 900, 600)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segmentation_iou_counts_tp_fp_fn_per_class() {
        let dir = std::env::temp_dir().join(format!("dkspose-seg-{}", std::process::id()));
        dks_synth::objects::write_builtin_objects(&dir).unwrap_or_else(|e| panic!("{e}"));
        let objects = ObjectSet::load(&dir).unwrap_or_else(|e| panic!("{e}"));
        let mut c = SegCounts::default();
        // Class 1: TP 2, FP 1 (a background point), FN 1 (called class 2) → 50 %.
        // Class 2: TP 1, FP 1 → 50 %. Background: TP 1, FN 1 → 50 %.
        c.add(&[1, 1, 1, 2, 0, 0], &[1, 1, 2, 2, 0, 1]);
        let t = c.table(&objects).unwrap_or_else(|| panic!("no table"));
        assert_eq!(t.frames, 1);
        let ids: Vec<u32> = t.per_object.iter().map(|x| x.0).collect();
        assert_eq!(ids, vec![objects.entries[0].obj_id, objects.entries[1].obj_id]);
        for (_, _, iou) in &t.per_object {
            assert!((iou - 50.0).abs() < 1e-9, "{iou}");
        }
        assert!((t.background - 50.0).abs() < 1e-9);
        assert!((t.miou - 50.0).abs() < 1e-9);
        assert!(t.to_markdown().contains("mIoU"));
        // Confusion: background 1 of 2 kept, 1 called class 1; class 1 ⅔ kept, ⅓ called
        // class 2; class 2 all kept.
        type Row = (u32, u64, Vec<(u32, f64)>);
        let rows: Vec<Row> = t
            .confusion
            .iter()
            .map(|r| {
                let to = r.predicted_as.iter().map(|x| (x.0, x.2)).collect();
                (r.obj_id, r.gt_points, to)
            })
            .collect();
        let (a, b) = (objects.entries[0].obj_id, objects.entries[1].obj_id);
        assert_eq!(rows.len(), 3);
        assert_eq!((rows[0].0, rows[0].1), (0, 2));
        assert_eq!(rows[0].2, vec![(0, 50.0), (a, 50.0)]);
        assert_eq!((rows[1].0, rows[1].1), (a, 3));
        assert_eq!(rows[1].2[0].0, a);
        assert!((rows[1].2[0].1 - 200.0 / 3.0).abs() < 1e-9);
        assert!((rows[1].2[1].1 - 100.0 / 3.0).abs() < 1e-9);
        assert_eq!(rows[2], (b, 1, vec![(b, 100.0)]));
        assert!(t.to_markdown().contains("predicted as"));
        assert!(SegCounts::default().table(&objects).is_none());
    }
}
