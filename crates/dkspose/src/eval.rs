//! Evaluation over a BOP split: ADD-S AUC and ADD(S) AUC per object, pooled and class
//! mean (YCB-Video VOCap, max 0.1 m), with a ground-truth sanity mode.

use std::time::Instant;

use metrics::{AucTable, InstanceResult};
use rgbd_io::{BopDataset, Frame};
use serde::Serialize;

use crate::objects::ObjectSet;
use crate::predictor::{gt_offsets, poses_from_offsets, PoseEstimate, Predictor};
use crate::prep::{prepare, PrepConfig};
use crate::Result;

/// What produces the estimates.
#[derive(Debug, Clone, Copy)]
pub enum Source<'a> {
    /// The trained network.
    Network(&'a Predictor),
    /// Ground-truth segmentation and offsets fed into voting and fitting: checks
    /// everything but the network (should give ≈ 100 AUC).
    GtSanity { prep: PrepConfig, vote: hough_vote::VoteConfig, seed: u64 },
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
    pub score: Option<f32>,
}

/// Mean per-frame timings (ms).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Timings {
    pub load_ms: f64,
    pub prep_ms: f64,
    pub network_ms: f64,
    pub pose_ms: f64,
}

/// The result of an evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub mode: String,
    pub split: String,
    pub n_frames: usize,
    pub n_instances: usize,
    pub table: AucTable,
    pub timings: Timings,
    pub instances: Vec<InstanceRecord>,
}

/// Settings of an evaluation run.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    pub split: String,
    /// GT instances less visible than this are not evaluated (BOP uses 0.1).
    pub min_visib_fract: f64,
    /// Evaluate at most this many frames (all when `None`).
    pub max_frames: Option<usize>,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig { split: "test".into(), min_visib_fract: 0.1, max_frames: None }
    }
}

/// Matches estimates to GT instances one-to-one per object id, greedily by centre
/// distance, and computes ADD / ADD-S for each GT instance.
pub fn score_frame(
    frame: &Frame,
    objects: &ObjectSet,
    estimates: &[PoseEstimate],
    min_visib_fract: f64,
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
            let (add, adds, score) = match (gt_used[gi], objects.by_id(g.obj_id)) {
                (Some(ei), Some(obj)) => {
                    let e = &estimates[ei];
                    (
                        Some(metrics::add(&obj.metric_points, &g.pose, &e.pose)),
                        Some(metrics::adds(&obj.metric_points, &g.pose, &e.pose)),
                        Some(e.score),
                    )
                }
                _ => (None, None, None),
            };
            InstanceRecord {
                scene_id: frame.scene_id,
                im_id: frame.im_id,
                obj_id: g.obj_id,
                gt_index: g.gt_index,
                add,
                adds,
                score,
            }
        })
        .collect()
}

/// Estimates for one frame from the chosen source, with timings added to `t`.
pub fn estimate_frame(
    frame: &Frame,
    objects: &ObjectSet,
    source: &Source<'_>,
    t: &mut Timings,
) -> Result<Vec<PoseEstimate>> {
    match source {
        Source::Network(pred) => {
            let t0 = Instant::now();
            let p = prepare(frame, objects, &pred.cfg.prep, false, pred.cfg.seed)?;
            let t1 = Instant::now();
            let net = pred.network(&p)?;
            let t2 = Instant::now();
            let est = pred.poses(&p, &net)?;
            t.prep_ms += (t1 - t0).as_secs_f64() * 1e3;
            t.network_ms += (t2 - t1).as_secs_f64() * 1e3;
            t.pose_ms += t2.elapsed().as_secs_f64() * 1e3;
            Ok(est)
        }
        Source::GtSanity { prep, vote, seed } => {
            let t0 = Instant::now();
            let p = prepare(frame, objects, prep, true, *seed)?;
            let t1 = Instant::now();
            let (labels, ctr, kp) = gt_offsets(&p);
            let est = poses_from_offsets(objects, &p.xyz, &labels, &ctr, &kp, vote)?;
            t.prep_ms += (t1 - t0).as_secs_f64() * 1e3;
            t.pose_ms += t1.elapsed().as_secs_f64() * 1e3;
            Ok(est)
        }
    }
}

/// Evaluates a split of a BOP dataset. `on_frame(done, total, frame, estimates)` is
/// called after each frame (progress bars, overlays).
pub fn evaluate(
    ds: &BopDataset,
    objects: &ObjectSet,
    source: &Source<'_>,
    cfg: &EvalConfig,
    mut on_frame: impl FnMut(usize, usize, &Frame, &[PoseEstimate]),
) -> Result<EvalReport> {
    let mut ids = Vec::new();
    for scene in ds.scenes(&cfg.split)? {
        for im in ds.image_ids(&cfg.split, scene)? {
            ids.push((scene, im));
        }
    }
    if let Some(m) = cfg.max_frames {
        ids.truncate(m);
    }
    if ids.is_empty() {
        return Err(crate::Error::Data(format!(
            "{}: split '{}' has no frames",
            ds.root().display(),
            cfg.split
        )));
    }
    let mut t = Timings::default();
    let mut records = Vec::new();
    for (i, &(scene, im)) in ids.iter().enumerate() {
        let t0 = Instant::now();
        let frame = ds.load_frame(&cfg.split, scene, im)?;
        t.load_ms += t0.elapsed().as_secs_f64() * 1e3;
        let est = estimate_frame(&frame, objects, source, &mut t)?;
        records.extend(score_frame(&frame, objects, &est, cfg.min_visib_fract));
        on_frame(i + 1, ids.len(), &frame, &est);
    }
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
    Ok(EvalReport {
        mode: match source {
            Source::Network(_) => "network".into(),
            Source::GtSanity { .. } => "gt-sanity".into(),
        },
        split: cfg.split.clone(),
        n_frames: ids.len(),
        n_instances: records.len(),
        table,
        timings: t,
        instances: records,
    })
}
