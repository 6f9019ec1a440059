//! Foreground filtering and per-object MeanShift voting (FFB6D style).
//!
//! Every foreground point casts a vote for its object's centre and for each of the
//! object's keypoints (`vote = point − offset`, where the network predicts
//! `offset = point − target`). The votes of one class are clustered with a Gaussian
//! MeanShift ([`MeanShiftMode`]: FFB6D's blurring update, a seeded non-blurring one,
//! and a fast grid-started one); the densest mode is the estimate, and with
//! `max_instances > 1` further modes of the centre votes become further instances.
//! All positions are camera-frame metres. No I/O.

use std::collections::BTreeMap;

use rayon::prelude::*;

mod meanshift;
use meanshift::{dist2, to_f64};
pub use meanshift::{meanshift, meanshift_modes, MeanShiftConfig, MeanShiftMode, Mode};

/// Parameters of [`vote_objects`] / [`vote_instances`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoteConfig {
    /// MeanShift parameters, shared by centre and keypoint voting.
    pub meanshift: MeanShiftConfig,
    /// Classes with fewer voting points are skipped, and an instance needs at least
    /// this many centre votes supporting its mode. Default 5.
    pub min_points: usize,
    /// Foreground-only voting (the paper's and FFB6D's behaviour): only points with a
    /// predicted label > 0 vote. `false`, a stress test that neither method uses, adds
    /// every predicted-background point to the voting set of every predicted class,
    /// with its own predicted offsets. (The paper's FBP, the offset heads on foreground
    /// points only, is in the network: `fusion_net::ffb6d::HeadPoints`.) Default `true`.
    pub fbp: bool,
    /// Maximum number of instances per class (`1` = FFB6D, one pose per class).
    /// Default 1.
    pub max_instances: usize,
    /// A second or later instance of a class must have at least this fraction of the
    /// first instance's centre-mode support (besides `min_points`), so that scattered
    /// outlier votes do not become instances. Default 0.2.
    pub min_instance_ratio: f32,
    /// FFB6D's centre-cluster filter: `Some(f)` (FFB6D: 0.8) reassigns every
    /// foreground point whose centre vote lies within `f · radius` of the nearest
    /// centre mode (over all classes and instances; `radius` of that mode's class) to
    /// that mode's class, then re-clusters. Classes without a radius in
    /// [`VoteInput::class_radius`] are never targets. Default `None`.
    pub center_filter: Option<f32>,
}

impl Default for VoteConfig {
    fn default() -> Self {
        VoteConfig {
            meanshift: MeanShiftConfig::default(),
            min_points: 5,
            fbp: true,
            max_instances: 1,
            min_instance_ratio: 0.2,
            center_filter: None,
        }
    }
}

impl VoteConfig {
    /// FFB6D's test-time voting: blurring MeanShift, one instance per class, the
    /// centre-cluster filter at 0.8 · radius, FBP.
    pub fn ffb6d() -> Self {
        VoteConfig {
            meanshift: MeanShiftConfig::ffb6d(),
            center_filter: Some(0.8),
            ..Default::default()
        }
    }
}

/// The voted centre and keypoints of one instance of a predicted class (camera
/// frame, m).
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectVote {
    /// Predicted class label (> 0).
    pub class_id: u32,
    /// Instance number within the class, 0-based, in order of decreasing centre-mode
    /// support.
    pub instance: usize,
    /// Centre estimate (m).
    pub center: [f32; 3],
    /// Keypoint estimates, `n_kps` entries in keypoint order (m).
    pub keypoints: Vec<[f32; 3]>,
    /// Number of points voting for this class (after the centre-cluster filter; with
    /// FBP off this includes the background points).
    pub n_points: usize,
    /// Number of points assigned to this instance (centre-mode inliers); these vote
    /// its keypoints.
    pub n_inliers: usize,
    /// `n_inliers / n_points`.
    pub inlier_ratio: f32,
    /// Number of votes cast for this instance: `n_inliers · (n_kps + 1)` (every
    /// instance point votes the centre and each keypoint).
    pub n_votes: usize,
    /// Vote inlier ratio in [0, 1]: the fraction of those `n_votes` votes that lie
    /// strictly within the MeanShift bandwidth of the mode they voted for (original
    /// vote positions). 1 for exact votes; lower for spread or contaminated votes.
    pub score: f32,
}

/// Input errors of [`vote_objects`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum VoteError {
    /// An input array does not have the length implied by `xyz.len()` and `n_kps`.
    #[error("{what} has {got} entries, expected {expected}")]
    LengthMismatch { what: &'static str, got: usize, expected: usize },
    /// The MeanShift bandwidth is not a positive finite number.
    #[error("MeanShift bandwidth must be positive and finite, got {0}")]
    InvalidBandwidth(f32),
    /// A class radius of the centre-cluster filter is not a positive finite number.
    #[error("radius of class {class_id} must be positive and finite, got {radius}")]
    InvalidRadius { class_id: u32, radius: f32 },
}

/// Indices (ascending) of the points with a foreground label (`label > 0`).
pub fn filter_foreground(labels: &[u32]) -> Vec<usize> {
    labels.iter().enumerate().filter(|(_, &l)| l > 0).map(|(i, _)| i).collect()
}

/// Per-point network outputs (or ground truth) for [`vote_instances`], for
/// `N = xyz.len()` points in the camera frame (m).
#[derive(Debug, Clone, Copy)]
pub struct VoteInput<'a> {
    /// Point positions, N.
    pub xyz: &'a [[f32; 3]],
    /// Predicted labels, N (0 = background).
    pub labels: &'a [u32],
    /// Centre offsets `point − centre`, N.
    pub ctr_offsets: &'a [[f32; 3]],
    /// Keypoint offsets, N × `n_kps` row-major: `kp_offsets[i·n_kps + j]` =
    /// `point_i − keypoint_j`.
    pub kp_offsets: &'a [[f32; 3]],
    /// Keypoints per object (8 in FFB6D; the centre is extra).
    pub n_kps: usize,
    /// `(class id, radius in m)` for the centre-cluster filter (FFB6D's radius: half
    /// the model's bounding-box diagonal); may be empty when the filter is off.
    pub class_radius: &'a [(u32, f32)],
}

/// Per-class MeanShift voting of centres and keypoints, one instance per class
/// unless `cfg.max_instances > 1`. Equivalent to [`vote_instances`] with no class
/// radii (so the centre-cluster filter never reassigns).
pub fn vote_objects(
    xyz: &[[f32; 3]],
    labels: &[u32],
    ctr_offsets: &[[f32; 3]],
    kp_offsets: &[[f32; 3]],
    n_kps: usize,
    cfg: &VoteConfig,
) -> Result<Vec<ObjectVote>, VoteError> {
    vote_instances(
        &VoteInput { xyz, labels, ctr_offsets, kp_offsets, n_kps, class_radius: &[] },
        cfg,
    )
}

fn sub(a: &[f32; 3], b: &[f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// Centre modes of one class: `(mode, point indices of the instance)`.
fn centre_instances(
    idx: &[usize],
    ctr_votes: &[[f32; 3]],
    cfg: &VoteConfig,
) -> Vec<(Mode, Vec<usize>)> {
    let votes: Vec<[f32; 3]> = idx.iter().map(|&i| ctr_votes[i]).collect();
    let min_points = cfg.min_points.max(1);
    let modes = meanshift_modes(&votes, &cfg.meanshift, cfg.max_instances.max(1), min_points);
    let first = modes.first().map_or(0, |m| m.n_support);
    let min_later = (cfg.min_instance_ratio.max(0.0) as f64 * first as f64).ceil() as usize;
    modes
        .into_iter()
        .enumerate()
        .filter(|(k, m)| *k == 0 || (m.n_support >= min_points && m.n_support >= min_later))
        .map(|(_, m)| {
            let pts = m.inliers.iter().map(|&k| idx[k]).collect();
            (m, pts)
        })
        .collect()
}

/// Per-class, per-instance MeanShift voting of centres and keypoints.
///
/// 1. Voting sets: the points of each class `> 0` (with FBP off, plus every
///    background point); classes with fewer than `cfg.min_points` points are skipped.
/// 2. Centre votes `xyz − ctr_offsets` of each class are clustered into up to
///    `cfg.max_instances` instances with [`meanshift_modes`]; an instance's points are
///    its mode's inliers (for [`MeanShiftMode::Ffb6d`]: converged positions within the
///    bandwidth, as FFB6D).
/// 3. Optional centre-cluster filter (`cfg.center_filter`): each foreground point is
///    relabelled to the class of the nearest centre mode when its centre vote lies
///    within `f · radius(class)` of it; classes whose membership changed are
///    re-clustered (step 2).
/// 4. For every instance and keypoint `j`, the single densest mode of the instance
///    points' votes `xyz − kp_offsets[·, j]` gives keypoint `j`.
///
/// Classes and instances whose votes are all non-finite are omitted. Parallel over
/// classes, instances and keypoints (rayon). The result is sorted by
/// `(class_id, instance)`.
pub fn vote_instances(
    input: &VoteInput<'_>,
    cfg: &VoteConfig,
) -> Result<Vec<ObjectVote>, VoteError> {
    let VoteInput { xyz, labels, ctr_offsets, kp_offsets, n_kps, class_radius } = *input;
    let n = xyz.len();
    let check = |what: &'static str, got: usize, expected: usize| {
        if got == expected {
            Ok(())
        } else {
            Err(VoteError::LengthMismatch { what, got, expected })
        }
    };
    check("labels", labels.len(), n)?;
    check("ctr_offsets", ctr_offsets.len(), n)?;
    check("kp_offsets", kp_offsets.len(), n.saturating_mul(n_kps))?;
    if !cfg.meanshift.bandwidth_ok() {
        return Err(VoteError::InvalidBandwidth(cfg.meanshift.bandwidth));
    }
    if cfg.center_filter.is_some() {
        if let Some(&(class_id, radius)) =
            class_radius.iter().find(|(_, r)| !(r.is_finite() && *r > 0.0))
        {
            return Err(VoteError::InvalidRadius { class_id, radius });
        }
    }

    let ctr_votes: Vec<[f32; 3]> = xyz.iter().zip(ctr_offsets).map(|(p, o)| sub(p, o)).collect();
    let background: Vec<usize> =
        if cfg.fbp { Vec::new() } else { (0..n).filter(|&i| labels[i] == 0).collect() };
    let min_points = cfg.min_points.max(1);
    let group = |labels: &[u32]| -> BTreeMap<u32, Vec<usize>> {
        let mut classes: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
        for i in filter_foreground(labels) {
            classes.entry(labels[i]).or_default().push(i);
        }
        for idx in classes.values_mut() {
            if !background.is_empty() {
                idx.extend_from_slice(&background);
                idx.sort_unstable();
            }
        }
        classes
    };
    let cluster = |classes: &BTreeMap<u32, Vec<usize>>| -> BTreeMap<u32, Vec<(Mode, Vec<usize>)>> {
        classes
            .par_iter()
            .filter(|(_, idx)| idx.len() >= min_points)
            .map(|(&c, idx)| (c, centre_instances(idx, &ctr_votes, cfg)))
            .collect()
    };
    let mut classes = group(labels);
    let mut instances = cluster(&classes);

    if let Some(f) = cfg.center_filter {
        let radius: BTreeMap<u32, f64> =
            class_radius.iter().map(|&(c, r)| (c, f as f64 * r as f64)).collect();
        let modes: Vec<(u32, [f64; 3])> = instances
            .iter()
            .flat_map(|(&c, inst)| inst.iter().map(move |(m, _)| (c, to_f64(&m.position))))
            .collect();
        if !modes.is_empty() {
            let new_labels: Vec<u32> = (0..n)
                .into_par_iter()
                .map(|i| {
                    if labels[i] == 0 || !ctr_votes[i].iter().all(|v| v.is_finite()) {
                        return labels[i];
                    }
                    let v = to_f64(&ctr_votes[i]);
                    let (mut best, mut bd) = (0usize, f64::INFINITY);
                    for (k, (_, m)) in modes.iter().enumerate() {
                        let d = dist2(&v, m);
                        if d < bd {
                            (best, bd) = (k, d);
                        }
                    }
                    let c = modes[best].0;
                    match radius.get(&c) {
                        Some(&r) if bd.sqrt() < r => c,
                        _ => labels[i],
                    }
                })
                .collect();
            let new_classes = group(&new_labels);
            let changed: BTreeMap<u32, Vec<usize>> = new_classes
                .iter()
                .filter(|(c, idx)| classes.get(c) != Some(idx))
                .map(|(c, idx)| (*c, idx.clone()))
                .collect();
            instances.retain(|c, _| new_classes.get(c) == classes.get(c));
            instances.extend(cluster(&changed));
            classes = new_classes;
        }
    }

    // Flatten (class, instance, keypoint) jobs for parallel keypoint voting.
    let inst_list: Vec<(u32, usize, &Mode, &Vec<usize>)> = instances
        .iter()
        .flat_map(|(&c, inst)| inst.iter().enumerate().map(move |(k, (m, p))| (c, k, m, p)))
        .collect();
    let bw2 = (cfg.meanshift.bandwidth as f64).powi(2);
    let kp_cfg = cfg.meanshift;
    let keypoints: Vec<Option<([f32; 3], usize)>> = if kp_cfg.mode == MeanShiftMode::Fast {
        // One cache-friendly pass per instance over its points' contiguous keypoint
        // offsets builds the finite votes of all keypoints (structure of arrays), then
        // every (instance, keypoint) MeanShift runs as its own rayon job.
        let votes: Vec<Vec<meanshift::Soa>> = inst_list
            .par_iter()
            .map(|(_, _, _, pts)| {
                let mut soas: Vec<meanshift::Soa> =
                    (0..n_kps).map(|_| meanshift::Soa::with_capacity(pts.len())).collect();
                for &i in pts.iter() {
                    let offs = &kp_offsets[i * n_kps..(i + 1) * n_kps];
                    for (soa, o) in soas.iter_mut().zip(offs) {
                        soa.push_finite(sub(&xyz[i], o));
                    }
                }
                soas
            })
            .collect();
        (0..inst_list.len() * n_kps)
            .into_par_iter()
            .map(|job| meanshift::fast_position(&votes[job / n_kps][job % n_kps], &kp_cfg))
            .collect()
    } else {
        (0..inst_list.len() * n_kps)
            .into_par_iter()
            .map(|job| {
                let (_, _, _, pts) = inst_list[job / n_kps.max(1)];
                let j = job % n_kps.max(1);
                let v: Vec<[f32; 3]> =
                    pts.iter().map(|&i| sub(&xyz[i], &kp_offsets[i * n_kps + j])).collect();
                let m = meanshift(&v, &kp_cfg)?;
                let pos = to_f64(&m.position);
                let within = v.iter().filter(|p| dist2(&to_f64(p), &pos) < bw2).count();
                Some((m.position, within))
            })
            .collect()
    };

    let mut out = Vec::new();
    for (k, &(class_id, instance, ctr, pts)) in inst_list.iter().enumerate() {
        let kps = &keypoints[k * n_kps..(k + 1) * n_kps];
        if kps.iter().any(Option::is_none) {
            continue;
        }
        let n_points = classes.get(&class_id).map_or(0, Vec::len);
        let n_inliers = pts.len();
        let cpos = to_f64(&ctr.position);
        let ctr_within =
            pts.iter().filter(|&&i| dist2(&to_f64(&ctr_votes[i]), &cpos) < bw2).count();
        let kp_within: usize = kps.iter().flatten().map(|(_, w)| w).sum();
        let n_votes = n_inliers * (n_kps + 1);
        out.push(ObjectVote {
            class_id,
            instance,
            center: ctr.position,
            keypoints: kps.iter().flatten().map(|(p, _)| *p).collect(),
            n_points,
            n_inliers,
            inlier_ratio: n_inliers as f32 / n_points.max(1) as f32,
            n_votes,
            score: (ctr_within + kp_within) as f32 / n_votes.max(1) as f32,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests;
