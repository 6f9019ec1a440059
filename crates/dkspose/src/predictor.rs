//! The end-to-end predictor: network → foreground filtering (FBP) → per-object MeanShift
//! voting → least-squares fit of the voted keypoints and centre to the model's.

use std::path::Path;

use dks_geom::Pose;
use fusion_net::{Model, Prediction};
use hough_vote::{ObjectVote, VoteConfig};
use nalgebra::Vector3;
use rgbd_io::Frame;

use crate::objects::ObjectSet;
use crate::prep::{prepare, PrepConfig, Prepared};
use crate::Result;

/// One estimated object pose.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseEstimate {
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
    pub prep: PrepConfig,
    pub vote: VoteConfig,
    /// Seed of the point sampling.
    pub seed: u64,
}

impl Default for PredictorConfig {
    fn default() -> Self {
        PredictorConfig { prep: PrepConfig::tiny(), vote: VoteConfig::default(), seed: 0 }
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
    let votes = hough_vote::vote_objects(xyz, labels, ctr_of, kp_of, objects.n_kps(), vote)
        .map_err(|e| crate::Error::Data(format!("voting: {e}")))?;
    Ok(fit_votes(objects, &votes, None))
}

/// Ground-truth labels and offsets of a prepared frame as `(labels, ctr_of, kp_of)`.
pub fn gt_offsets(p: &Prepared) -> (Vec<u32>, Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let s = &p.sample;
    let ctr = s.ctr_of.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let kp = s.kp_of.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    (s.labels.clone(), ctr, kp)
}

/// A trained network plus its object set, ready to estimate poses.
#[derive(Debug)]
pub struct Predictor {
    pub model: Model,
    pub objects: ObjectSet,
    pub cfg: PredictorConfig,
}

impl Predictor {
    /// Loads a checkpoint (`.safetensors` written by `dkspose train`) for an object set.
    pub fn new(checkpoint: &Path, objects: ObjectSet, cfg: PredictorConfig) -> Result<Self> {
        let model = Model::load(checkpoint)?;
        let net = model.config();
        if net.n_classes != objects.n_classes() || net.n_kps != objects.n_kps() {
            return Err(crate::Error::Data(format!(
                "{}: network has {} classes / {} keypoints, object set {} has {} / {}",
                checkpoint.display(),
                net.n_classes,
                net.n_kps,
                objects.dir.display(),
                objects.n_classes(),
                objects.n_kps()
            )));
        }
        let cfg = PredictorConfig { prep: PrepConfig { knn_k: net.knn_k, ..cfg.prep }, ..cfg };
        Ok(Predictor { model, objects, cfg })
    }

    /// Runs the network on a prepared frame.
    pub fn network(&self, p: &Prepared) -> Result<Prediction> {
        let mut preds = self.model.predict(std::slice::from_ref(&p.sample))?;
        preds.pop().ok_or_else(|| crate::Error::Data("network returned no prediction".into()))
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

    /// Estimates the poses of the object set's objects visible in `frame`.
    pub fn predict(&self, frame: &Frame) -> Result<Vec<PoseEstimate>> {
        let p = prepare(frame, &self.objects, &self.cfg.prep, false, self.cfg.seed)?;
        let pred = self.network(&p)?;
        self.poses(&p, &pred)
    }
}
