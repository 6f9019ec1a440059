//! Weighted least-squares rigid fit between corresponding model and scene points.
//!
//! [`fit_rigid`] finds the rotation `R` and translation `t` minimising
//! `Σ_i w_i ‖scene_i − (R·model_i + t)‖²` (Umeyama / Kabsch without scale), with the
//! determinant correction that keeps `R` a proper rotation when the best orthogonal
//! fit would be a reflection. The result is a [`Pose`] mapping model to scene
//! (camera) frame, `scene_i ≈ R·model_i + t`, in the units of the inputs (metres by
//! project convention).
//!
//! Also: [`fit_rigid_ransac`] (RANSAC over the correspondences), [`refine_icp`]
//! (optional point-to-plane ICP against a scene cloud) and [`check_pose`] (sanity
//! flags of an estimate).
//!
//! Bad input never panics: it yields a [`FitError`] / [`IcpError`].

use dks_geom::Pose;
use nalgebra::{DMatrix, Matrix3, Vector3};

mod check;
mod icp;
mod ransac;
pub use check::{check_pose, PoseFlags};
pub use icp::{refine_icp, IcpConfig, IcpError, IcpResult, SceneCloud};
pub use ransac::{fit_rigid_ransac, RansacConfig, RansacFit};

/// Relative tolerance on the second singular value of the centred, weighted point
/// spread: a set with `σ₂ < COLLINEAR_REL_TOL · σ₁` is treated as collinear.
pub const COLLINEAR_REL_TOL: f64 = 1e-9;

/// Relative tolerance on the root-mean-square spread of a point set, relative to the
/// largest point magnitude: a set with `rms_spread ≤ COINCIDENT_REL_TOL · max_i ‖x_i‖`
/// (or a zero spread) is treated as coincident.
pub const COINCIDENT_REL_TOL: f64 = 1e-12;

/// Which of the two point sets a [`FitError`] refers to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PointSet {
    Model,
    Scene,
}

impl std::fmt::Display for PointSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PointSet::Model => write!(f, "model"),
            PointSet::Scene => write!(f, "scene"),
        }
    }
}

/// Why a rigid fit could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum FitError {
    /// `model`, `scene` (and `weights`, when given) differ in length.
    #[error("length mismatch: {model} model points, {scene} scene points, {weights:?} weights")]
    LengthMismatch { model: usize, scene: usize, weights: Option<usize> },
    /// A rigid fit needs at least three correspondences.
    #[error("too few points: {0} given, at least 3 needed")]
    TooFewPoints(usize),
    /// A coordinate is NaN or infinite.
    #[error("non-finite coordinate in {set} point {index}")]
    NonFinitePoint { set: PointSet, index: usize },
    /// A weight is negative, NaN or infinite.
    #[error("invalid weight {value} at index {index} (weights must be finite and >= 0)")]
    InvalidWeight { index: usize, value: f64 },
    /// All weights are zero.
    #[error("weights sum to zero")]
    ZeroWeightSum,
    /// Every weight is finite but their sum overflows `f64`.
    #[error("weight sum overflows")]
    WeightSumOverflow,
    /// The (weighted) points of one set all coincide: no rotation is defined.
    #[error("degenerate {set} points: all (weighted) points coincide")]
    Coincident { set: PointSet },
    /// The (weighted) points of one set lie on a line: the rotation about it is free.
    #[error("degenerate {set} points: collinear (singular values {sigma1:e}, {sigma2:e})")]
    Collinear { set: PointSet, sigma1: f64, sigma2: f64 },
    /// The SVD did not converge (should not happen for finite input).
    #[error("SVD did not converge")]
    SvdFailed,
    /// RANSAC found no hypothesis with enough inliers (or its threshold is not a
    /// positive finite number).
    #[error("RANSAC found no consensus: best hypothesis has {best} inliers, {needed} needed")]
    NoConsensus { best: usize, needed: usize },
}

/// Checks lengths, count, finiteness and weights as [`fit_rigid`] documents.
pub(crate) fn validate(
    model: &[Vector3<f64>],
    scene: &[Vector3<f64>],
    weights: Option<&[f64]>,
) -> Result<(), FitError> {
    let n = model.len();
    if scene.len() != n || weights.is_some_and(|w| w.len() != n) {
        return Err(FitError::LengthMismatch {
            model: n,
            scene: scene.len(),
            weights: weights.map(<[f64]>::len),
        });
    }
    if n < 3 {
        return Err(FitError::TooFewPoints(n));
    }
    for (set, pts) in [(PointSet::Model, model), (PointSet::Scene, scene)] {
        if let Some(index) = pts.iter().position(|p| !p.iter().all(|c| c.is_finite())) {
            return Err(FitError::NonFinitePoint { set, index });
        }
    }
    if let Some(w) = weights {
        if let Some(index) = w.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
            return Err(FitError::InvalidWeight { index, value: w[index] });
        }
    }
    Ok(())
}

/// Weighted least-squares rigid transform with `scene_i ≈ R·model_i + t`.
///
/// - `model`, `scene`: `N ≥ 3` corresponding points (any consistent unit, metres by
///   convention); `model` in the model frame, `scene` in the camera frame.
/// - `weights`: optional `N` non-negative finite weights (not all zero); `None` means
///   all ones. Points with zero weight are ignored.
///
/// Returns the pose (model → scene) whose `r` is a proper rotation (det = +1). Errors:
/// length mismatch, fewer than 3 points, non-finite coordinates, negative/non-finite
/// weights, zero weight sum, and degenerate point sets (coincident or collinear, as
/// judged from the singular values of the centred weighted spread, see
/// [`COLLINEAR_REL_TOL`] and [`COINCIDENT_REL_TOL`]) in either set.
pub fn fit_rigid(
    model: &[Vector3<f64>],
    scene: &[Vector3<f64>],
    weights: Option<&[f64]>,
) -> Result<Pose, FitError> {
    let n = model.len();
    validate(model, scene, weights)?;
    let ones;
    let w: &[f64] = match weights {
        Some(w) => w,
        None => {
            ones = vec![1.0; n];
            &ones
        }
    };
    let w_sum: f64 = w.iter().sum();
    if w_sum <= 0.0 {
        return Err(FitError::ZeroWeightSum);
    }
    if !w_sum.is_finite() {
        return Err(FitError::WeightSumOverflow);
    }

    let centroid = |pts: &[Vector3<f64>]| -> Vector3<f64> {
        pts.iter().zip(w).fold(Vector3::zeros(), |acc, (p, wi)| acc + p * *wi) / w_sum
    };
    let mu_m = centroid(model);
    let mu_s = centroid(scene);
    check_spread(model, w, w_sum, &mu_m, PointSet::Model)?;
    check_spread(scene, w, w_sum, &mu_s, PointSet::Scene)?;

    // Cross-covariance H = Σ w (m − μm)(s − μs)ᵀ / W.
    let mut h = Matrix3::zeros();
    for ((m, s), wi) in model.iter().zip(scene).zip(w) {
        h += (m - mu_m) * (s - mu_s).transpose() * (*wi / w_sum);
    }
    let svd = h.try_svd(true, true, f64::EPSILON, 10_000).ok_or(FitError::SvdFailed)?;
    let (u, v_t) = match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => (u, v_t),
        _ => return Err(FitError::SvdFailed),
    };
    let v = v_t.transpose();
    // Singular values are sorted descending: the correction goes on the last one.
    let d = if (v * u.transpose()).determinant() < 0.0 { -1.0 } else { 1.0 };
    let r = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let t = mu_s - r * mu_m;
    Ok(Pose { r, t })
}

/// Convenience wrapper of [`fit_rigid`] for `f32` points and weights (computes in f64).
pub fn fit_rigid_f32(
    model: &[[f32; 3]],
    scene: &[[f32; 3]],
    weights: Option<&[f32]>,
) -> Result<Pose, FitError> {
    let m: Vec<Vector3<f64>> = model.iter().map(dks_geom::v3).collect();
    let s: Vec<Vector3<f64>> = scene.iter().map(dks_geom::v3).collect();
    let w: Option<Vec<f64>> = weights.map(|w| w.iter().map(|v| *v as f64).collect());
    fit_rigid(&m, &s, w.as_deref())
}

/// Rejects coincident or collinear weighted point sets, from the singular values of
/// the `N × 3` matrix with rows `sqrt(w_i / W)·(x_i − μ)` (computed directly rather
/// than from the 3×3 covariance so that tiny singular values keep their precision).
fn check_spread(
    pts: &[Vector3<f64>],
    w: &[f64],
    w_sum: f64,
    mu: &Vector3<f64>,
    set: PointSet,
) -> Result<(), FitError> {
    let n = pts.len();
    let a = DMatrix::from_fn(n, 3, |i, k| (w[i] / w_sum).sqrt() * (pts[i][k] - mu[k]));
    let sv = a.try_svd(false, false, f64::EPSILON, 10_000).ok_or(FitError::SvdFailed)?;
    let sigma = sv.singular_values;
    let (s1, s2) = (sigma[0], sigma[1]);
    let scale = pts.iter().map(|p| p.norm()).fold(0.0, f64::max);
    if s1 <= COINCIDENT_REL_TOL * scale || s1 == 0.0 {
        return Err(FitError::Coincident { set });
    }
    if s2 < COLLINEAR_REL_TOL * s1 {
        return Err(FitError::Collinear { set, sigma1: s1, sigma2: s2 });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use nalgebra::{Quaternion, UnitQuaternion};
    use proptest::prelude::*;

    /// Uniform random rotation: a unit quaternion from four standard normals
    /// (Box–Muller), i.e. a uniform direction on S³.
    fn rotation() -> impl Strategy<Value = UnitQuaternion<f64>> {
        (prop::array::uniform4(1e-12f64..1.0), prop::array::uniform4(0.0f64..1.0)).prop_map(
            |(a, b)| {
                let g: Vec<f64> = (0..4)
                    .map(|i| (-2.0 * a[i].ln()).sqrt() * (std::f64::consts::TAU * b[i]).cos())
                    .collect();
                UnitQuaternion::from_quaternion(Quaternion::new(g[0], g[1], g[2], g[3]))
            },
        )
    }

    fn translation() -> impl Strategy<Value = Vector3<f64>> {
        prop::array::uniform3(-2.0f64..2.0).prop_map(Vector3::from)
    }

    /// 3..50 points in a 0.4 m cube, rejected when nearly collinear (σ₂ < 1e-3·σ₁),
    /// so the recovery tolerance below is meaningful.
    fn cloud() -> impl Strategy<Value = Vec<Vector3<f64>>> {
        prop::collection::vec(prop::array::uniform3(-0.2f64..0.2).prop_map(Vector3::from), 3..50)
            .prop_filter("well spread", |pts| {
                let mu = pts.iter().sum::<Vector3<f64>>() / pts.len() as f64;
                let a = DMatrix::from_fn(pts.len(), 3, |i, k| pts[i][k] - mu[k]);
                let s = a.singular_values();
                s[1] > 1e-3 * s[0] && s[0] > 1e-3
            })
    }

    fn apply_all(p: &Pose, pts: &[Vector3<f64>]) -> Vec<Vector3<f64>> {
        pts.iter().map(|x| p.apply(x)).collect()
    }

    fn assert_close(est: &Pose, gt: &Pose, tol: f64) -> Result<(), TestCaseError> {
        prop_assert!(est.is_valid(1e-9), "not a rotation: {:?}", est.r);
        prop_assert!((est.r - gt.r).abs().max() < tol, "R error {}", (est.r - gt.r).abs().max());
        prop_assert!((est.t - gt.t).abs().max() < tol, "t error {}", (est.t - gt.t).abs().max());
        Ok(())
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(200))]

        #[test]
        fn recovers_exact_pose(q in rotation(), t in translation(), model in cloud()) {
            let gt = Pose::from_quat(&q, t);
            let scene = apply_all(&gt, &model);
            let est = fit_rigid(&model, &scene, None).unwrap();
            assert_close(&est, &gt, 1e-5)?;
        }

        #[test]
        fn recovers_exact_pose_weighted(
            q in rotation(), t in translation(), model in cloud(), seed in any::<u64>()
        ) {
            let gt = Pose::from_quat(&q, t);
            let scene = apply_all(&gt, &model);
            // Weights in (0.01, 10], deterministic from the seed.
            let mut s = seed | 1;
            let w: Vec<f64> = (0..model.len())
                .map(|_| {
                    s ^= s << 13;
                    s ^= s >> 7;
                    s ^= s << 17;
                    0.01 + 9.99 * ((s >> 11) as f64 / (1u64 << 53) as f64)
                })
                .collect();
            let est = fit_rigid(&model, &scene, Some(&w)).unwrap();
            assert_close(&est, &gt, 1e-5)?;
        }

        #[test]
        fn f32_wrapper_recovers_pose(q in rotation(), t in translation(), model in cloud()) {
            let gt = Pose::from_quat(&q, t);
            let scene = apply_all(&gt, &model);
            let to32 = |v: &Vector3<f64>| [v.x as f32, v.y as f32, v.z as f32];
            let m32: Vec<[f32; 3]> = model.iter().map(to32).collect();
            let s32: Vec<[f32; 3]> = scene.iter().map(to32).collect();
            let est = fit_rigid_f32(&m32, &s32, None).unwrap();
            // f32 rounding of ~0.2 m coordinates is ~1e-8 m; allow for lever arms.
            assert_close(&est, &gt, 1e-4)?;
        }

        #[test]
        fn collinear_points_are_rejected(
            q in rotation(), t in translation(), dir in prop::array::uniform3(-1.0f64..1.0),
            ts in prop::collection::vec(-1.0f64..1.0, 3..20)
        ) {
            let d = Vector3::from(dir);
            prop_assume!(d.norm() > 0.1);
            let base = Vector3::new(0.3, -0.1, 0.5);
            let model: Vec<_> = ts.iter().map(|s| base + d * *s).collect();
            prop_assume!(ts.iter().cloned().fold(f64::MIN, f64::max)
                - ts.iter().cloned().fold(f64::MAX, f64::min) > 0.05);
            let scene = apply_all(&Pose::from_quat(&q, t), &model);
            let err = fit_rigid(&model, &scene, None).unwrap_err();
            prop_assert!(matches!(err, FitError::Collinear { set: PointSet::Model, .. }), "{err:?}");
        }

        #[test]
        fn noisy_fit_error_is_bounded(
            q in rotation(), t in translation(), seed in any::<u64>()
        ) {
            // 200 points in a 0.2 m box; uniform noise of ±1 mm per coordinate.
            let gt = Pose::from_quat(&q, t);
            let mut s = seed | 1;
            let mut next = || {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
            };
            let model: Vec<_> =
                (0..200).map(|_| Vector3::new(next(), next(), next()) * 0.1).collect();
            let scene: Vec<_> = model
                .iter()
                .map(|x| gt.apply(x) + Vector3::new(next(), next(), next()) * 1e-3)
                .collect();
            let est = fit_rigid(&model, &scene, None).unwrap();
            prop_assert!(est.is_valid(1e-9));
            // Expected errors are ~0.1 mm and ~0.05°; bounds leave ample margin but
            // would catch a wrong transpose, sign or centroid.
            prop_assert!((est.t - gt.t).norm() < 2e-3, "t error {}", (est.t - gt.t).norm());
            prop_assert!(est.rotation_error_deg(&gt) < 0.5, "R error {}", est.rotation_error_deg(&gt));
            // The least-squares fit is no worse than the true pose on the data.
            let cost = |p: &Pose| -> f64 {
                model.iter().zip(&scene).map(|(m, s)| (s - p.apply(m)).norm_squared()).sum()
            };
            prop_assert!(cost(&est) <= cost(&gt) * (1.0 + 1e-12));
        }
    }

    fn tri() -> Vec<Vector3<f64>> {
        vec![Vector3::new(0.0, 0.0, 0.0), Vector3::new(0.1, 0.0, 0.0), Vector3::new(0.0, 0.1, 0.0)]
    }

    #[test]
    fn planar_three_points_need_reflection_fix() {
        // Three points are always coplanar: the unconstrained orthogonal fit is
        // ambiguous up to a reflection; the result must still be a proper rotation.
        let gt = Pose::from_quat(
            &UnitQuaternion::from_euler_angles(0.3, -1.1, 2.0),
            Vector3::new(0.1, 0.2, 0.9),
        );
        let model = tri();
        let scene = apply_all(&gt, &model);
        let est = fit_rigid(&model, &scene, None).unwrap();
        assert!((est.r.determinant() - 1.0).abs() < 1e-12);
        assert!((est.r - gt.r).abs().max() < 1e-10);
        assert!((est.t - gt.t).abs().max() < 1e-10);
    }

    #[test]
    fn mirrored_scene_gives_proper_rotation() {
        // A scene that is the mirror image of a non-planar model has no exact rigid
        // fit; the det correction must still give det = +1.
        let model = vec![
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(0.1, 0.0, 0.0),
            Vector3::new(0.0, 0.1, 0.0),
            Vector3::new(0.0, 0.0, 0.1),
        ];
        let scene: Vec<_> = model.iter().map(|p| Vector3::new(-p.x, p.y, p.z)).collect();
        let est = fit_rigid(&model, &scene, None).unwrap();
        assert!(est.is_valid(1e-12));
    }

    #[test]
    fn zero_weights_drop_outliers() {
        let gt = Pose::from_quat(
            &UnitQuaternion::from_euler_angles(0.5, 0.2, -0.7),
            Vector3::new(-0.2, 0.1, 1.2),
        );
        let mut model = tri();
        model.push(Vector3::new(0.05, 0.05, 0.08));
        let mut scene = apply_all(&gt, &model);
        model.push(Vector3::new(0.3, 0.3, 0.3));
        scene.push(Vector3::new(5.0, -3.0, 2.0)); // gross outlier, weight 0
        let est = fit_rigid(&model, &scene, Some(&[1.0, 2.0, 0.5, 1.0, 0.0])).unwrap();
        assert!((est.r - gt.r).abs().max() < 1e-10);
        assert!((est.t - gt.t).abs().max() < 1e-10);
    }

    #[test]
    fn input_errors() {
        let m = tri();
        let s = tri();
        assert_eq!(fit_rigid(&m[..2], &s[..2], None), Err(FitError::TooFewPoints(2)));
        assert_eq!(fit_rigid(&[], &[], None), Err(FitError::TooFewPoints(0)));
        assert!(matches!(fit_rigid(&m, &s[..2], None), Err(FitError::LengthMismatch { .. })));
        assert!(matches!(
            fit_rigid(&m, &s, Some(&[1.0, 1.0])),
            Err(FitError::LengthMismatch { weights: Some(2), .. })
        ));
        assert_eq!(
            fit_rigid(&m, &s, Some(&[1.0, -1.0, 1.0])),
            Err(FitError::InvalidWeight { index: 1, value: -1.0 })
        );
        assert!(matches!(
            fit_rigid(&m, &s, Some(&[1.0, 1.0, f64::NAN])),
            Err(FitError::InvalidWeight { index: 2, .. })
        ));
        assert_eq!(fit_rigid(&m, &s, Some(&[0.0, 0.0, 0.0])), Err(FitError::ZeroWeightSum));
        assert_eq!(
            fit_rigid(&m, &s, Some(&[f64::MAX, f64::MAX, 1.0])),
            Err(FitError::WeightSumOverflow)
        );
        let mut bad = s.clone();
        bad[1].y = f64::INFINITY;
        assert_eq!(
            fit_rigid(&m, &bad, None),
            Err(FitError::NonFinitePoint { set: PointSet::Scene, index: 1 })
        );
        // Only two points carry weight: collinear.
        assert!(matches!(
            fit_rigid(&m, &s, Some(&[1.0, 1.0, 0.0])),
            Err(FitError::Collinear { set: PointSet::Model, .. })
        ));
    }

    #[test]
    fn coincident_points_are_rejected() {
        let p = Vector3::new(0.1, -0.2, 0.7);
        let m = vec![p; 5];
        let s = tri().into_iter().chain(tri().into_iter().take(2)).collect::<Vec<_>>();
        assert_eq!(fit_rigid(&m, &s, None), Err(FitError::Coincident { set: PointSet::Model }));
        // Degenerate scene with a good model.
        let good: Vec<_> =
            s.iter().map(|x| x + Vector3::new(0.0, 0.0, x.x * x.y * 100.0)).collect();
        let coincident_scene = vec![Vector3::new(1.0, 2.0, 3.0); 5];
        assert_eq!(
            fit_rigid(&good, &coincident_scene, None),
            Err(FitError::Coincident { set: PointSet::Scene })
        );
    }

    #[test]
    fn f32_errors_propagate() {
        let m = [[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]];
        assert!(matches!(fit_rigid_f32(&m, &m, None), Err(FitError::Collinear { .. })));
        assert!(matches!(
            fit_rigid_f32(&m, &m, Some(&[1.0, 1.0])),
            Err(FitError::LengthMismatch { .. })
        ));
    }
}
