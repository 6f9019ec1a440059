//! The end-to-end predictor: network → foreground filtering (FBP) → per-object MeanShift
//! voting → least-squares fit of the voted keypoints and centre to the model's.

use std::path::Path;

use dks_geom::Pose;
use fusion_net::ffb6d::Ffb6dConfig;
use fusion_net::{PoseNet, Prediction};
use hough_vote::{ObjectVote, VoteConfig};
use nalgebra::Vector3;
use rgbd_io::Frame;

use crate::objects::ObjectSet;
use crate::prep::{prepare, PrepConfig, Prepared};
use crate::prep_ffb6d::{prepare_ffb6d, Ffb6dPrepConfig};
use crate::Result;

/// One estimated object pose.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseEstimate {
    /// The object's id (see [`crate::ObjectEntry::obj_id`]).
    pub obj_id: u32,
    /// Model → camera, metres.
    pub pose: Pose,
    /// Confidence in [0, 1]: the fraction of the instance's keypoint votes within the
    /// MeanShift bandwidth of their keypoint's mode (the BOP CSV `score`).
    pub score: f32,
    /// Points predicted for this object instance.
    pub n_points: usize,
    /// Votes that supported the pose (inlier points × (keypoints + centre)).
    pub n_votes: usize,
    /// Instance number within its class in this frame (0 = strongest).
    pub instance: usize,
    /// Basic checks that failed (behind the camera, centre outside the image, too few
    /// votes); empty when the pose looks plausible. Set by [`flag_estimates`].
    pub flags: pose_fit::PoseFlags,
    /// The voted keypoints (camera frame, m; the object set's keypoint order) the pose
    /// was fitted to; empty when the estimate did not come from voting (results CSV).
    pub keypoints: Vec<Vector3<f64>>,
}

/// Minimum number of supporting votes below which a pose is flagged.
pub const MIN_VOTES: usize = 45;

/// Sets [`PoseEstimate::flags`] from the pose, the object's centre and the camera.
pub fn flag_estimates(objects: &ObjectSet, k: &dks_geom::Intrinsics, est: &mut [PoseEstimate]) {
    for e in est {
        if let Some(obj) = objects.by_id(e.obj_id) {
            e.flags = pose_fit::check_pose(&e.pose, &obj.center, k, e.n_votes, MIN_VOTES);
        }
    }
}

/// Inference settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PredictorConfig {
    /// Preprocessing of the compact network (an FFB6D checkpoint brings its own).
    pub prep: PrepConfig,
    /// Voting (FBP, MeanShift, instances).
    pub vote: VoteConfig,
    /// Seed of the point sampling.
    pub seed: u64,
    /// Refine every pose against the frame's depth by ICP ([`crate::refine`]); off by
    /// default.
    pub refine: Option<crate::refine::RefineConfig>,
    /// FBP inside the network (DKS-Net): an FFB6D network runs its centre and keypoint
    /// heads only on the points it segments as foreground (same offsets there, 0 on the
    /// background, less work); `false` is FFB6D's inference. The compact network
    /// ignores it. On by default.
    pub foreground_heads: bool,
    /// Where the network runs: the CPU (default) or a CUDA GPU (FFB6D network only,
    /// CUDA builds only). Sampling, voting and fitting stay on the CPU.
    pub device: fusion_net::ComputeDevice,
}

impl Default for PredictorConfig {
    fn default() -> Self {
        PredictorConfig {
            prep: PrepConfig::tiny(),
            vote: VoteConfig::default(),
            seed: 0,
            refine: None,
            foreground_heads: true,
            device: fusion_net::ComputeDevice::Cpu,
        }
    }
}

/// Fits one pose per voted object instance: the model's keypoints and centre against
/// the voted ones (9 correspondences with 8 keypoints), by least squares or, with
/// `ransac`, by RANSAC over the correspondences. Instances whose fit is degenerate are
/// dropped (reported as missing downstream).
pub fn fit_votes(
    objects: &ObjectSet,
    votes: &[ObjectVote],
    ransac: Option<&pose_fit::RansacConfig>,
) -> Vec<PoseEstimate> {
    let mut out = Vec::new();
    for v in votes {
        let Some(obj) = objects.by_class(v.class_id) else { continue };
        if v.keypoints.len() != obj.keypoints.len() {
            continue;
        }
        let mut model: Vec<Vector3<f64>> = obj.keypoints.clone();
        model.push(obj.center);
        let mut scene: Vec<Vector3<f64>> = v.keypoints.iter().map(dks_geom::v3).collect();
        let voted = scene.clone();
        scene.push(dks_geom::v3(&v.center));
        let fit = match ransac {
            None => pose_fit::fit_rigid(&model, &scene, None),
            Some(cfg) => pose_fit::fit_rigid_ransac(&model, &scene, None, cfg).map(|f| f.pose),
        };
        if let Ok(pose) = fit {
            out.push(PoseEstimate {
                obj_id: obj.obj_id,
                pose,
                score: v.score,
                n_points: v.n_points,
                n_votes: v.n_votes,
                instance: v.instance,
                flags: pose_fit::PoseFlags::empty(),
                keypoints: voted,
            });
        }
    }
    out
}

/// Votes and fits from per-point labels and offsets (network output or ground truth).
pub fn poses_from_offsets(
    objects: &ObjectSet,
    xyz: &[[f32; 3]],
    labels: &[u32],
    ctr_of: &[[f32; 3]],
    kp_of: &[[f32; 3]],
    vote: &VoteConfig,
) -> Result<Vec<PoseEstimate>> {
    let radii = class_radii(objects);
    let input = hough_vote::VoteInput {
        xyz,
        labels,
        ctr_offsets: ctr_of,
        kp_offsets: kp_of,
        n_kps: objects.n_kps(),
        class_radius: &radii,
    };
    let votes = hough_vote::vote_instances(&input, vote)?;
    Ok(fit_votes(objects, &votes, None))
}

/// `(class, radius)` of every object for FFB6D's centre-cluster filter: class `c` is
/// `objects.entries[c − 1]`, radius half its bounding-box diagonal (m), as FFB6D's
/// `radius.txt`. Objects with a degenerate box are left out (never filter targets).
pub fn class_radii(objects: &ObjectSet) -> Vec<(u32, f32)> {
    objects
        .entries
        .iter()
        .enumerate()
        .filter_map(|(i, e)| {
            let s = e.info.size;
            let r = 0.5 * (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt();
            (r.is_finite() && r > 0.0).then_some((i as u32 + 1, r as f32))
        })
        .collect()
}

/// Ground-truth labels and offsets of a prepared frame as `(labels, ctr_of, kp_of)`.
pub fn gt_offsets(p: &Prepared) -> (Vec<u32>, Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let (labels, ctr, kp) = p.gt_flat();
    let ctr = ctr.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let kp = kp.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    (labels.to_vec(), ctr, kp)
}

/// A trained network plus its object set, ready to estimate poses.
#[derive(Debug)]
pub struct Predictor {
    /// The network, either kind ([`PoseNet`]).
    pub network: PoseNet,
    /// Input sizes of an FFB6D network (the sizes it was trained at); `None` for the
    /// compact network, whose input sizes are [`PredictorConfig::prep`].
    pub ffb6d_prep: Option<Ffb6dPrepConfig>,
    /// The objects the network was trained for, in its class order.
    pub objects: ObjectSet,
    /// Inference settings.
    pub cfg: PredictorConfig,
}

impl Predictor {
    /// Loads a checkpoint for an object set: a `.safetensors` written by `dkspose train`
    /// (compact network) or by `dkspose train-ffb6d` (FFB6D; its input sizes are read
    /// from the run's `train_ffb6d.json` beside the `checkpoints/` directory, else the
    /// preset's).
    pub fn new(checkpoint: &Path, objects: ObjectSet, cfg: PredictorConfig) -> Result<Self> {
        let network = PoseNet::load_on(checkpoint, cfg.device)?;
        let (ffb6d_prep, cfg) = match (&network, network.knn_k()) {
            (PoseNet::Ffb6d(m), _) => (Some(ffb6d_prep_of_run(checkpoint, m.config())?), cfg),
            (PoseNet::Compact(_), k) => (
                None,
                PredictorConfig {
                    prep: PrepConfig {
                        knn_k: k.unwrap_or(cfg.prep.knn_k),
                        color: network.uses_color(),
                        ..cfg.prep
                    },
                    ..cfg
                },
            ),
        };
        let (nc, nk) = (network.n_classes(), network.n_kps());
        if nc != objects.n_classes() || nk != objects.n_kps() {
            return Err(crate::Error::NetworkMismatch {
                checkpoint: checkpoint.to_path_buf(),
                net_classes: nc,
                net_kps: nk,
                objects: objects.dir.clone(),
                obj_classes: objects.n_classes(),
                obj_kps: objects.n_kps(),
            });
        }
        Ok(Predictor { network, ffb6d_prep, objects, cfg })
    }

    /// Prepares a frame for this predictor's network (no targets).
    pub fn prepare(&self, frame: &Frame) -> Result<Prepared> {
        match (&self.network, &self.ffb6d_prep) {
            (PoseNet::Ffb6d(m), prep) => {
                let prep = prep.unwrap_or_else(|| {
                    Ffb6dPrepConfig::for_net(m.config(), m.config().width_div == 1)
                });
                prepare_ffb6d(frame, &self.objects, &prep, false, self.cfg.seed)
            }
            _ => prepare(frame, &self.objects, &self.cfg.prep, false, self.cfg.seed),
        }
    }

    /// Runs the network on a frame prepared by [`Predictor::prepare`].
    pub fn network(&self, p: &Prepared) -> Result<Prediction> {
        Ok(self.network.predict_one_with(&p.input, self.cfg.foreground_heads)?)
    }

    /// Poses from a network prediction (FBP: predicted-background points do not vote).
    pub fn poses(&self, p: &Prepared, pred: &Prediction) -> Result<Vec<PoseEstimate>> {
        poses_from_offsets(
            &self.objects,
            &p.xyz,
            &pred.labels,
            &pred.ctr_of,
            &pred.kp_of,
            &self.cfg.vote,
        )
    }

    /// Applies the configured depth refinement (if any) to estimates of `frame`.
    pub fn refine(&self, frame: &Frame, est: &mut [PoseEstimate]) {
        if let Some(r) = &self.cfg.refine {
            crate::refine::refine_estimates(frame, &self.objects, est, r);
        }
    }

    /// Estimates the poses of the object set's objects visible in `frame`.
    pub fn predict(&self, frame: &Frame) -> Result<Vec<PoseEstimate>> {
        let p = self.prepare(frame)?;
        let pred = self.network(&p)?;
        let mut est = self.poses(&p, &pred)?;
        self.refine(frame, &mut est);
        Ok(est)
    }
}

/// Input sizes of an FFB6D checkpoint: from the run's `train_ffb6d.json` (beside the
/// checkpoint or one directory up, as `dkspose train-ffb6d` writes it), else the
/// preset's defaults for the network's configuration.
pub fn ffb6d_prep_of_run(checkpoint: &Path, net: &Ffb6dConfig) -> Result<Ffb6dPrepConfig> {
    // The two fields of the run's options file that fix the network's input.
    #[derive(serde::Deserialize)]
    struct RunSizes {
        n_points: usize,
        /// (height, width)
        image: (usize, usize),
    }
    let dirs = checkpoint.parent().into_iter().flat_map(|d| [Some(d), d.parent()]).flatten();
    for d in dirs {
        let path = d.join("train_ffb6d.json");
        if !path.is_file() {
            continue;
        }
        let text = std::fs::read_to_string(&path)
            .map_err(|source| crate::Error::File { path: path.clone(), source })?;
        let o: RunSizes = serde_json::from_str(&text)
            .map_err(|source| crate::Error::Json { path: path.clone(), source })?;
        return Ok(Ffb6dPrepConfig {
            n_points: o.n_points,
            k_n: net.k_n,
            height: o.image.0,
            width: o.image.1,
        });
    }
    Ok(Ffb6dPrepConfig::for_net(net, net.width_div == 1))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::ObjectEntry;

    fn cube_entry(obj_id: u32) -> ObjectEntry {
        let kps: Vec<Vector3<f64>> = (0..8)
            .map(|i| {
                let c = |b: usize| if i & b == 0 { -0.05 } else { 0.05 };
                Vector3::new(c(1), c(2), c(4))
            })
            .collect();
        ObjectEntry {
            obj_id,
            name: format!("cube{obj_id}"),
            symmetric: false,
            keypoints: kps.clone(),
            center: Vector3::zeros(),
            metric_points: kps,
            info: rgbd_io::ModelInfo {
                diameter: 0.173,
                min: [-0.05; 3],
                size: [0.1; 3],
                symmetries_discrete: Vec::new(),
                symmetries_continuous: Vec::new(),
            },
            mesh: Default::default(),
        }
    }

    /// FFB6D's centre-cluster filter in the facade: points labelled class 2 whose
    /// centre votes land on class 1's centre are handed to class 1.
    #[test]
    fn centre_filter_uses_the_objects_radii() {
        let objects = ObjectSet { dir: "mem".into(), entries: vec![cube_entry(7), cube_entry(9)] };
        let r = class_radii(&objects);
        assert_eq!(r.len(), 2);
        assert!((r[0].1 - 0.5 * 0.03f32.sqrt()).abs() < 1e-6 && r[1].0 == 2);
        let centres = [[0.0f32, 0.0, 1.0], [0.3, 0.0, 1.0]];
        let (mut xyz, mut labels, mut ctr, mut kp) = (vec![], vec![], vec![], vec![]);
        let mut push = |p: [f32; 3], obj: usize, label: u32| {
            let c = centres[obj];
            xyz.push(p);
            labels.push(label);
            ctr.push([p[0] - c[0], p[1] - c[1], p[2] - c[2]]);
            for k in &objects.entries[obj].keypoints {
                let q = [c[0] + k.x as f32, c[1] + k.y as f32, c[2] + k.z as f32];
                kp.push([p[0] - q[0], p[1] - q[1], p[2] - q[2]]);
            }
        };
        for obj in 0..2 {
            for i in 0..100 {
                let a = i as f32 * 0.37;
                let c = centres[obj];
                push(
                    [c[0] + 0.04 * a.cos(), c[1] + 0.04 * a.sin(), c[2] - 0.03],
                    obj,
                    obj as u32 + 1,
                );
            }
        }
        // Ten points of object 1 that the segmentation called class 2.
        for i in 0..10 {
            push([0.01 * i as f32, 0.02, 0.97], 0, 2);
        }
        let count = |filter: Option<f32>| {
            let vote = VoteConfig { center_filter: filter, ..VoteConfig::default() };
            let est = poses_from_offsets(&objects, &xyz, &labels, &ctr, &kp, &vote).unwrap();
            let by = |id: u32| est.iter().find(|e| e.obj_id == id).map(|e| e.n_points);
            (by(7), by(9))
        };
        assert_eq!(count(None), (Some(100), Some(110)));
        assert_eq!(count(Some(0.8)), (Some(110), Some(100)));
    }
}
