//! RANSAC over model ↔ scene correspondences (e.g. the 8 voted keypoints + centre).

use dks_geom::Pose;
use nalgebra::Vector3;

use crate::{fit_rigid, FitError};

/// Parameters of [`fit_rigid_ransac`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RansacConfig {
    /// A correspondence is an inlier when `‖scene_i − (R·model_i + t)‖ <` this (m).
    /// Default 0.02.
    pub inlier_threshold: f64,
    /// Maximum number of minimal 3-point hypotheses. When all `C(N, 3)` triples fit in
    /// this budget they are all tried (exhaustive, so the seed is irrelevant);
    /// otherwise this many random triples are drawn. Default 500.
    pub max_hypotheses: usize,
    /// Fewer inliers than `max(3, min_inliers)` is [`FitError::NoConsensus`]. Default 3.
    pub min_inliers: usize,
    /// Seed of the random triples (deterministic for a given seed). Default 0.
    pub seed: u64,
}

impl Default for RansacConfig {
    fn default() -> Self {
        RansacConfig { inlier_threshold: 0.02, max_hypotheses: 500, min_inliers: 3, seed: 0 }
    }
}

/// Result of [`fit_rigid_ransac`].
#[derive(Debug, Clone, PartialEq)]
pub struct RansacFit {
    /// The weighted least-squares fit on the final inliers (model → scene).
    pub pose: Pose,
    /// Ascending indices of the inlier correspondences under `pose`.
    pub inliers: Vec<usize>,
    /// Root-mean-square residual of the inliers under `pose` (m).
    pub rms: f64,
}

/// SplitMix64 step: a tiny deterministic generator for the random triples.
fn splitmix(s: &mut u64) -> u64 {
    *s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *s;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn residual(p: &Pose, m: &Vector3<f64>, s: &Vector3<f64>) -> f64 {
    (s - p.apply(m)).norm()
}

/// Inliers (ascending) of `pose` and the sum of their squared residuals.
fn consensus(
    pose: &Pose,
    model: &[Vector3<f64>],
    scene: &[Vector3<f64>],
    w: &[f64],
    thr: f64,
) -> (Vec<usize>, f64) {
    let mut inl = Vec::new();
    let mut sse = 0.0;
    for i in 0..model.len() {
        let r = residual(pose, &model[i], &scene[i]);
        if w[i] > 0.0 && r < thr {
            inl.push(i);
            sse += r * r;
        }
    }
    (inl, sse)
}

/// RANSAC rigid fit `scene_i ≈ R·model_i + t` robust to gross outlier
/// correspondences (m, model frame → camera frame).
///
/// Hypotheses are exact fits ([`fit_rigid`]) of 3-point samples (degenerate samples
/// are skipped); the best has most inliers (ties → smaller inlier residual sum, then
/// the earlier sample). It is refined by a weighted least-squares fit on its inliers,
/// re-scoring and refitting until the inlier set no longer changes (at most 10
/// rounds). `weights` (optional, ≥ 0) weight the refits; zero-weight points are never
/// inliers. Errors: the input errors of [`fit_rigid`], and
/// [`FitError::NoConsensus`] when no hypothesis reaches `max(3, cfg.min_inliers)`
/// inliers or the threshold is not a positive finite number.
pub fn fit_rigid_ransac(
    model: &[Vector3<f64>],
    scene: &[Vector3<f64>],
    weights: Option<&[f64]>,
    cfg: &RansacConfig,
) -> Result<RansacFit, FitError> {
    // Input validation (lengths, count, finiteness, weights) as fit_rigid does.
    let n = model.len();
    crate::validate(model, scene, weights)?;
    let w: Vec<f64> = weights.map_or_else(|| vec![1.0; n], <[f64]>::to_vec);
    let thr = cfg.inlier_threshold;
    let needed = cfg.min_inliers.max(3);
    if !(thr.is_finite() && thr > 0.0) {
        return Err(FitError::NoConsensus { best: 0, needed });
    }

    let n_triples = (n as u128) * (n as u128 - 1) * (n as u128 - 2) / 6;
    let mut triples: Vec<[usize; 3]> = Vec::new();
    if n_triples <= cfg.max_hypotheses as u128 {
        for a in 0..n {
            for b in a + 1..n {
                for c in b + 1..n {
                    triples.push([a, b, c]);
                }
            }
        }
    } else {
        let mut s = cfg.seed;
        while triples.len() < cfg.max_hypotheses {
            let mut t = [0usize; 3];
            let mut k = 0;
            while k < 3 {
                let i = (splitmix(&mut s) % n as u64) as usize;
                if !t[..k].contains(&i) {
                    t[k] = i;
                    k += 1;
                }
            }
            triples.push(t);
        }
    }

    let mut best: Option<(Vec<usize>, f64)> = None;
    for t in &triples {
        if t.iter().any(|&i| w[i] <= 0.0) {
            continue;
        }
        let m3 = t.map(|i| model[i]);
        let s3 = t.map(|i| scene[i]);
        let Ok(pose) = fit_rigid(&m3, &s3, None) else { continue };
        let (inl, sse) = consensus(&pose, model, scene, &w, thr);
        let better = match &best {
            None => true,
            Some((b, bsse)) => inl.len() > b.len() || (inl.len() == b.len() && sse < *bsse),
        };
        if better {
            best = Some((inl, sse));
        }
    }
    let best_n = best.as_ref().map_or(0, |b| b.0.len());
    let Some((mut inliers, _)) = best.filter(|b| b.0.len() >= needed) else {
        return Err(FitError::NoConsensus { best: best_n, needed });
    };
    let refit = |inl: &[usize]| -> Result<Pose, FitError> {
        let wi: Vec<f64> = (0..n).map(|i| if inl.contains(&i) { w[i] } else { 0.0 }).collect();
        fit_rigid(model, scene, Some(&wi))
    };
    let mut pose = refit(&inliers)?;
    for _ in 0..10 {
        let (inl, _) = consensus(&pose, model, scene, &w, thr);
        if inl == inliers || inl.len() < needed {
            break;
        }
        match refit(&inl) {
            Ok(p) => {
                pose = p;
                inliers = inl;
            }
            Err(_) => break,
        }
    }
    let (inliers, sse) = consensus(&pose, model, scene, &w, thr);
    if inliers.len() < needed {
        return Err(FitError::NoConsensus { best: inliers.len(), needed });
    }
    let rms = (sse / inliers.len() as f64).sqrt();
    Ok(RansacFit { pose, inliers, rms })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use nalgebra::UnitQuaternion;
    use proptest::prelude::*;

    fn keypoints() -> Vec<Vector3<f64>> {
        // 8 keypoints + centre of a ~10 cm object.
        vec![
            Vector3::new(0.05, 0.01, -0.02),
            Vector3::new(-0.04, 0.03, 0.01),
            Vector3::new(0.01, -0.05, 0.03),
            Vector3::new(0.03, 0.04, 0.04),
            Vector3::new(-0.02, -0.03, -0.04),
            Vector3::new(0.0, 0.05, -0.03),
            Vector3::new(-0.05, 0.0, 0.02),
            Vector3::new(0.02, -0.01, -0.05),
            Vector3::zeros(),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn rejects_gross_outliers(
            e in prop::array::uniform3(-3.0f64..3.0), t in prop::array::uniform3(-0.3f64..0.3),
            bad in 0usize..9, bad2 in 0usize..9, off in prop::array::uniform3(-0.3f64..0.3),
        ) {
            let gt = Pose::from_quat(
                &UnitQuaternion::from_euler_angles(e[0], e[1], e[2]),
                Vector3::new(t[0], t[1], t[2] + 1.0),
            );
            let model = keypoints();
            let mut scene: Vec<_> = model.iter().map(|m| gt.apply(m)).collect();
            let o = Vector3::from(off);
            prop_assume!(o.norm() > 0.05);
            scene[bad] += o;
            if bad2 != bad {
                scene[bad2] -= o * 0.7; // ≥ 3.5 cm off, above the 2 cm threshold
            }
            let fit = fit_rigid_ransac(&model, &scene, None, &RansacConfig::default()).unwrap();
            prop_assert!(!fit.inliers.contains(&bad) && !fit.inliers.contains(&bad2));
            prop_assert_eq!(fit.inliers.len(), if bad == bad2 { 8 } else { 7 });
            prop_assert!((fit.pose.t - gt.t).norm() < 1e-9);
            prop_assert!((fit.pose.r - gt.r).abs().max() < 1e-9);
            prop_assert!(fit.rms < 1e-9);
            // Plain least squares is pulled away by the outliers.
            let ls = fit_rigid(&model, &scene, None).unwrap();
            prop_assert!((ls.t - gt.t).norm() > 1e-3 || ls.rotation_error_deg(&gt) > 0.1);
        }
    }

    #[test]
    fn random_sampling_is_deterministic_and_finds_the_pose() {
        // 40 correspondences (C(40,3) = 9880 > 500 hypotheses): random triples.
        let gt = Pose::from_quat(
            &UnitQuaternion::from_euler_angles(0.4, -0.2, 1.0),
            Vector3::new(0.1, 0.0, 0.8),
        );
        let mut s = 7u64;
        let model: Vec<Vector3<f64>> = (0..40)
            .map(|_| {
                Vector3::from_fn(|_, _| (splitmix(&mut s) as f64 / u64::MAX as f64 - 0.5) * 0.1)
            })
            .collect();
        let mut scene: Vec<_> = model.iter().map(|m| gt.apply(m)).collect();
        for i in (0..40).step_by(4) {
            scene[i] += Vector3::new(0.2, -0.1, 0.05); // 25 % outliers
        }
        let cfg = RansacConfig { seed: 3, ..Default::default() };
        let a = fit_rigid_ransac(&model, &scene, None, &cfg).unwrap();
        assert_eq!(a, fit_rigid_ransac(&model, &scene, None, &cfg).unwrap());
        assert_eq!(a.inliers.len(), 30);
        assert!((a.pose.t - gt.t).norm() < 1e-9);
    }

    #[test]
    fn errors() {
        let model = keypoints();
        let scene = model.clone();
        let cfg = RansacConfig::default();
        assert!(matches!(
            fit_rigid_ransac(&model[..2], &scene[..2], None, &cfg),
            Err(FitError::TooFewPoints(2))
        ));
        assert!(matches!(
            fit_rigid_ransac(&model, &scene[..4], None, &cfg),
            Err(FitError::LengthMismatch { .. })
        ));
        let bad = RansacConfig { inlier_threshold: f64::NAN, ..cfg };
        assert!(matches!(
            fit_rigid_ransac(&model, &scene, None, &bad),
            Err(FitError::NoConsensus { .. })
        ));
        // Every correspondence disagrees with every other: no 4-point consensus.
        let scatter: Vec<_> = (0..9).map(|i| Vector3::new(i as f64, (i * i) as f64, 0.3)).collect();
        let strict = RansacConfig { min_inliers: 4, inlier_threshold: 1e-6, ..cfg };
        assert!(matches!(
            fit_rigid_ransac(&model, &scatter, None, &strict),
            Err(FitError::NoConsensus { needed: 4, .. })
        ));
        let mut nan = scene.clone();
        nan[2].x = f64::NAN;
        assert!(matches!(
            fit_rigid_ransac(&model, &nan, None, &cfg),
            Err(FitError::NonFinitePoint { .. })
        ));
    }
}
