//! Foreground filtering and per-object MeanShift voting (FFB6D style).
//!
//! Every foreground point casts a vote for its object's centre and for each of the
//! object's keypoints (`vote = point − offset`, where the network predicts
//! `offset = point − target`). The votes of one class are clustered with a Gaussian
//! MeanShift; the densest mode is the estimate. All positions are camera-frame metres.
//! No I/O.

use std::collections::BTreeMap;

use rayon::prelude::*;

/// Parameters of [`meanshift`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeanShiftConfig {
    /// Gaussian kernel bandwidth σ (m); also the radius that defines a mode's support
    /// and inliers. Default 0.04.
    pub bandwidth: f32,
    /// Maximum number of MeanShift iterations. Default 300.
    pub max_iter: usize,
    /// Stop once the largest seed shift of an iteration is below
    /// `tol_factor · bandwidth`. Default 1e-3.
    pub tol_factor: f32,
    /// Maximum number of seeds; larger inputs are subsampled with an even stride
    /// (`0` is treated as `1`). Default 2000.
    pub max_seeds: usize,
}

impl Default for MeanShiftConfig {
    fn default() -> Self {
        MeanShiftConfig { bandwidth: 0.04, max_iter: 300, tol_factor: 1e-3, max_seeds: 2000 }
    }
}

impl MeanShiftConfig {
    fn bandwidth_ok(&self) -> bool {
        self.bandwidth.is_finite() && self.bandwidth > 0.0
    }
}

/// The densest mode found by [`meanshift`].
#[derive(Debug, Clone, PartialEq)]
pub struct Mode {
    /// Mode position (m, same frame as the input points).
    pub position: [f32; 3],
    /// Number of converged seeds strictly within `bandwidth` of the mode (itself
    /// included, so ≥ 1).
    pub n_support: usize,
    /// Ascending indices into the input of the points assigned to the mode: seeds whose
    /// converged position, and non-seed points (only when subsampled) whose original
    /// position, lies strictly within `bandwidth` of the mode.
    pub inliers: Vec<usize>,
}

/// Kernel weights below `exp(-KERNEL_CUTOFF)` ≈ 2e-22 are skipped: next to a seed's
/// self-weight of 1 they are far below f64 rounding.
const KERNEL_CUTOFF: f64 = 50.0;

fn dist2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

fn to_f64(p: &[f32; 3]) -> [f64; 3] {
    [p[0] as f64, p[1] as f64, p[2] as f64]
}

/// Gaussian-kernel mean of `pts` around `x`; `None` when every weight is negligible.
fn kernel_mean(pts: &[[f64; 3]], x: &[f64; 3], inv_2bw2: f64) -> Option<[f64; 3]> {
    let (mut acc, mut ws) = ([0.0f64; 3], 0.0f64);
    for p in pts {
        let e = dist2(x, p) * inv_2bw2;
        if e < KERNEL_CUTOFF {
            let w = (-e).exp();
            ws += w;
            for k in 0..3 {
                acc[k] += w * p[k];
            }
        }
    }
    (ws > 0.0).then(|| [acc[0] / ws, acc[1] / ws, acc[2] / ws])
}

/// Gaussian MeanShift (FFB6D's `MeanShiftTorch` update); returns the densest mode,
/// `None` for an empty input (after dropping non-finite points) or a non-positive /
/// non-finite bandwidth.
///
/// Algorithm (computed in f64):
/// 1. Non-finite points are ignored (never inliers). Every remaining point is a seed;
///    when there are more than `max_seeds` of them (`M`), the seeds are the points at
///    the evenly spaced positions `⌊i·M/max_seeds⌋`, `i = 0..max_seeds`.
/// 2. Each seed repeatedly moves to the mean of the ORIGINAL (finite) points weighted
///    by `exp(−d²/(2·bw²))` (non-blurring update: the density is always that of all
///    input points, also when seeds are subsampled). A seed stops when its shift is
///    below `tol_factor · bw` or after `max_iter` updates. Seeds are independent, so
///    stopping each one on its own equals the global "max shift < tol" rule up to the
///    tolerance.
/// 3. The mode is the converged seed with the most converged seeds strictly within
///    `bw` (ties → lowest seed); inliers as documented on [`Mode`].
///
/// Cost O(S·M) per iteration for S seeds, parallel over seeds (rayon).
pub fn meanshift(points: &[[f32; 3]], cfg: &MeanShiftConfig) -> Option<Mode> {
    if !cfg.bandwidth_ok() {
        return None;
    }
    let finite: Vec<usize> =
        (0..points.len()).filter(|&i| points[i].iter().all(|v| v.is_finite())).collect();
    if finite.is_empty() {
        return None;
    }
    let max_seeds = cfg.max_seeds.max(1);
    let m = finite.len();
    let subsampled = m > max_seeds;
    let seed_idx: Vec<usize> = if subsampled {
        (0..max_seeds).map(|i| finite[i * m / max_seeds]).collect()
    } else {
        finite.clone()
    };

    let bw = cfg.bandwidth as f64;
    let bw2 = bw * bw;
    let inv_2bw2 = 1.0 / (2.0 * bw2);
    let tol = cfg.tol_factor as f64 * bw;
    let pts: Vec<[f64; 3]> = finite.iter().map(|&i| to_f64(&points[i])).collect();
    let c: Vec<[f64; 3]> = seed_idx
        .par_iter()
        .map(|&i| {
            let mut x = to_f64(&points[i]);
            for _ in 0..cfg.max_iter {
                let Some(next) = kernel_mean(&pts, &x, inv_2bw2) else { break };
                let shift = dist2(&next, &x).sqrt();
                x = next;
                if shift < tol {
                    break;
                }
            }
            x
        })
        .collect();

    let support: Vec<usize> =
        c.par_iter().map(|ci| c.iter().filter(|cj| dist2(ci, cj) < bw2).count()).collect();
    let (best, n_support) =
        support
            .iter()
            .enumerate()
            .fold((0usize, 0usize), |acc, (i, &s)| if s > acc.1 { (i, s) } else { acc });
    let mode = c[best];

    let mut inliers: Vec<usize> =
        seed_idx.iter().zip(&c).filter(|(_, ci)| dist2(ci, &mode) < bw2).map(|(&i, _)| i).collect();
    if subsampled {
        let mut is_seed = vec![false; points.len()];
        for &i in &seed_idx {
            is_seed[i] = true;
        }
        inliers.extend(
            finite.iter().filter(|&&i| !is_seed[i] && dist2(&to_f64(&points[i]), &mode) < bw2),
        );
        inliers.sort_unstable();
    }
    Some(Mode { position: [mode[0] as f32, mode[1] as f32, mode[2] as f32], n_support, inliers })
}

/// Parameters of [`vote_objects`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoteConfig {
    /// MeanShift parameters, shared by centre and keypoint voting.
    pub meanshift: MeanShiftConfig,
    /// Classes with fewer predicted points are skipped. Default 5.
    pub min_points: usize,
}

impl Default for VoteConfig {
    fn default() -> Self {
        VoteConfig { meanshift: MeanShiftConfig::default(), min_points: 5 }
    }
}

/// The voted centre and keypoints of one predicted class (camera frame, m).
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectVote {
    /// Predicted class label (> 0).
    pub class_id: u32,
    /// Centre estimate (m).
    pub center: [f32; 3],
    /// Keypoint estimates, `n_kps` entries in keypoint order (m).
    pub keypoints: Vec<[f32; 3]>,
    /// Number of points predicted as this class.
    pub n_points: usize,
    /// Number of those points whose centre vote is an inlier of the centre mode.
    pub n_inliers: usize,
    /// `n_inliers / n_points`.
    pub inlier_ratio: f32,
}

/// Input errors of [`vote_objects`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VoteError {
    /// An input array does not have the length implied by `xyz.len()` and `n_kps`.
    #[error("{what} has {got} entries, expected {expected}")]
    LengthMismatch { what: &'static str, got: usize, expected: usize },
    /// The MeanShift bandwidth is not a positive finite number.
    #[error("MeanShift bandwidth must be positive and finite, got {0}")]
    InvalidBandwidth(f32),
}

/// Indices (ascending) of the points with a foreground label (`label > 0`).
pub fn filter_foreground(labels: &[u32]) -> Vec<usize> {
    labels.iter().enumerate().filter(|(_, &l)| l > 0).map(|(i, _)| i).collect()
}

/// Per-class MeanShift voting of centres and keypoints.
///
/// Inputs, for `N = xyz.len()` points (camera frame, m): `labels` (N, 0 = background),
/// `ctr_offsets` (N, `point − centre`), `kp_offsets` (N × `n_kps`, row-major:
/// `kp_offsets[i·n_kps + j]` = `point_i − keypoint_j`).
///
/// For each class `> 0` with at least `cfg.min_points` points: MeanShift on the centre
/// votes `xyz − ctr_offsets` gives the centre; the inliers are the points whose centre
/// vote belongs to that mode (all class points if there were none); for each keypoint
/// `j`, MeanShift on the inliers' votes `xyz − kp_offsets[·, j]` gives keypoint `j`.
/// A class whose votes are all non-finite is omitted. Parallel over classes and
/// keypoints (rayon). The result is sorted by `class_id`.
pub fn vote_objects(
    xyz: &[[f32; 3]],
    labels: &[u32],
    ctr_offsets: &[[f32; 3]],
    kp_offsets: &[[f32; 3]],
    n_kps: usize,
    cfg: &VoteConfig,
) -> Result<Vec<ObjectVote>, VoteError> {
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

    let mut classes: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
    for i in filter_foreground(labels) {
        classes.entry(labels[i]).or_default().push(i);
    }
    let min_points = cfg.min_points.max(1);
    let classes: Vec<(u32, Vec<usize>)> =
        classes.into_iter().filter(|(_, idx)| idx.len() >= min_points).collect();

    let sub = |a: &[f32; 3], b: &[f32; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let votes = classes
        .par_iter()
        .map(|(class_id, idx)| {
            let ctr_votes: Vec<[f32; 3]> =
                idx.iter().map(|&i| sub(&xyz[i], &ctr_offsets[i])).collect();
            let ctr = meanshift(&ctr_votes, &cfg.meanshift)?;
            let inliers: Vec<usize> = if ctr.inliers.is_empty() {
                idx.clone()
            } else {
                ctr.inliers.iter().map(|&k| idx[k]).collect()
            };
            let keypoints = (0..n_kps)
                .into_par_iter()
                .map(|j| {
                    let v: Vec<[f32; 3]> =
                        inliers.iter().map(|&i| sub(&xyz[i], &kp_offsets[i * n_kps + j])).collect();
                    meanshift(&v, &cfg.meanshift).map(|m| m.position)
                })
                .collect::<Option<Vec<[f32; 3]>>>()?;
            let n_points = idx.len();
            let n_inliers = ctr.inliers.len();
            Some(ObjectVote {
                class_id: *class_id,
                center: ctr.position,
                keypoints,
                n_points,
                n_inliers,
                inlier_ratio: n_inliers as f32 / n_points as f32,
            })
        })
        .collect::<Vec<Option<ObjectVote>>>();
    Ok(votes.into_iter().flatten().collect())
}

#[cfg(test)]
mod tests;
