//! Optional point-to-plane ICP refinement of a pose against a scene point cloud.

use dks_geom::Pose;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix6, Rotation3, Vector3, Vector6};

/// Why [`SceneCloud::new`] or [`refine_icp`] failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum IcpError {
    /// `points` and `normals` differ in length.
    #[error("scene has {points} points but {normals} normals")]
    LengthMismatch { points: usize, normals: usize },
    /// A scene point is NaN or infinite.
    #[error("non-finite scene point {0}")]
    NonFinitePoint(usize),
    /// A model point or the initial pose is NaN or infinite.
    #[error("non-finite {0}")]
    NonFiniteInput(&'static str),
    /// No scene point has a usable (finite, non-zero) normal, or there are no model
    /// points.
    #[error("empty {0}")]
    Empty(&'static str),
    /// Fewer correspondences within `max_distance` than `min_correspondences`.
    #[error("only {found} ICP correspondences within range, {needed} needed")]
    TooFewCorrespondences { found: usize, needed: usize },
    /// The KD-tree could not be built.
    #[error("KD-tree: {0}")]
    Tree(String),
}

/// A scene point cloud with unit normals (camera frame, m) and its KD-tree.
#[derive(Debug)]
pub struct SceneCloud {
    points: Vec<[f64; 3]>,
    normals: Vec<Vector3<f64>>,
    tree: ImmutableKdTree<f64, 3>,
}

impl SceneCloud {
    /// Builds the cloud from `points` and their `normals` (same length; normals are
    /// re-normalised; points whose normal is zero or non-finite — e.g. FFB6D's 0
    /// normals beyond 2 m — are dropped). Errors on a length mismatch, a non-finite
    /// point, or no usable point.
    pub fn new(points: &[[f32; 3]], normals: &[[f32; 3]]) -> Result<Self, IcpError> {
        if points.len() != normals.len() {
            return Err(IcpError::LengthMismatch { points: points.len(), normals: normals.len() });
        }
        if let Some(i) = points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
            return Err(IcpError::NonFinitePoint(i));
        }
        let mut pts = Vec::new();
        let mut nrm = Vec::new();
        for (p, n) in points.iter().zip(normals) {
            let n = dks_geom::v3(n);
            let len = n.norm();
            if len.is_finite() && len > 1e-12 {
                pts.push([p[0] as f64, p[1] as f64, p[2] as f64]);
                nrm.push(n / len);
            }
        }
        if pts.is_empty() {
            return Err(IcpError::Empty("scene cloud (no point with a usable normal)"));
        }
        let tree =
            ImmutableKdTree::new_from_slice(&pts).map_err(|e| IcpError::Tree(e.to_string()))?;
        Ok(SceneCloud { points: pts, normals: nrm, tree })
    }

    /// Number of usable points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Always false (an empty cloud cannot be built).
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// Parameters of [`refine_icp`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpConfig {
    /// Maximum number of Gauss–Newton iterations. Default 20.
    pub max_iterations: usize,
    /// Model points whose nearest scene point is farther than this (m) are ignored in
    /// an iteration. Default 0.02.
    pub max_distance: f64,
    /// Fewer correspondences than this is an error. Default 6.
    pub min_correspondences: usize,
    /// Converged when an update rotates by less than `tol` rad and translates by less
    /// than `tol` m. Default 1e-7.
    pub tol: f64,
}

impl Default for IcpConfig {
    fn default() -> Self {
        IcpConfig { max_iterations: 20, max_distance: 0.02, min_correspondences: 6, tol: 1e-7 }
    }
}

/// Result of [`refine_icp`].
#[derive(Debug, Clone, PartialEq)]
pub struct IcpResult {
    /// Refined pose (model → camera, m).
    pub pose: Pose,
    /// Iterations run.
    pub iterations: usize,
    /// True when the last update was below `tol`.
    pub converged: bool,
    /// Correspondences of the last iteration.
    pub n_correspondences: usize,
    /// Root-mean-square point-to-plane residual of the last iteration's
    /// correspondences before its update (m).
    pub rms: f64,
}

/// Point-to-plane ICP: refines `initial` (model → camera) so that the posed
/// `model_points` (model frame, m; e.g. the model's surface samples) lie on the
/// scene surface.
///
/// Each iteration pairs every posed model point `p` with its nearest scene point `q`
/// (KD-tree) within `max_distance`, and solves the linearised least squares
/// `min Σ ((p + ω×p + τ − q)·n_q)²` over the small rotation `ω` and translation `τ`
/// (6×6 normal equations with a tiny Levenberg damping, so directions the surface
/// does not constrain, e.g. sliding along a plane, stay put); the pose is updated by
/// `exp(ω)`, `τ` in the camera frame. Off by default in the pipeline (the paper's
/// numbers are without refinement).
pub fn refine_icp(
    initial: &Pose,
    model_points: &[Vector3<f64>],
    scene: &SceneCloud,
    cfg: &IcpConfig,
) -> Result<IcpResult, IcpError> {
    if model_points.is_empty() {
        return Err(IcpError::Empty("model points"));
    }
    if !model_points.iter().all(|p| p.iter().all(|v| v.is_finite())) {
        return Err(IcpError::NonFiniteInput("model point"));
    }
    if !initial.r.iter().chain(initial.t.iter()).all(|v| v.is_finite()) {
        return Err(IcpError::NonFiniteInput("initial pose"));
    }
    let max_d2 = cfg.max_distance * cfg.max_distance;
    let needed = cfg.min_correspondences.max(1);
    let mut pose = *initial;
    let mut result =
        IcpResult { pose, iterations: 0, converged: false, n_correspondences: 0, rms: f64::NAN };
    for it in 0..cfg.max_iterations {
        let mut a = Matrix6::<f64>::zeros();
        let mut b = Vector6::<f64>::zeros();
        let (mut n_corr, mut sse) = (0usize, 0.0f64);
        for m in model_points {
            let p = pose.apply(m);
            let nn =
                scene.tree.query(&[p.x, p.y, p.z]).nearest_one::<SquaredEuclidean<f64>>().execute();
            if nn.distance.is_nan() || nn.distance > max_d2 {
                continue;
            }
            let k = nn.item as usize;
            let q = Vector3::from(scene.points[k]);
            let n = scene.normals[k];
            let r = (p - q).dot(&n);
            let c = p.cross(&n);
            let j = Vector6::new(c.x, c.y, c.z, n.x, n.y, n.z);
            a += j * j.transpose();
            b += j * r;
            n_corr += 1;
            sse += r * r;
        }
        result.iterations = it + 1;
        result.n_correspondences = n_corr;
        if n_corr < needed {
            return Err(IcpError::TooFewCorrespondences { found: n_corr, needed });
        }
        result.rms = (sse / n_corr as f64).sqrt();
        let damping = 1e-9 * (a.trace() / 6.0).max(f64::MIN_POSITIVE);
        let a = a + Matrix6::identity() * damping;
        let Some(chol) = a.cholesky() else { break };
        let x = -chol.solve(&b);
        let w = Vector3::new(x[0], x[1], x[2]);
        let tau = Vector3::new(x[3], x[4], x[5]);
        let dr = *Rotation3::new(w).matrix();
        pose = Pose { r: dr * pose.r, t: dr * pose.t + tau };
        result.pose = pose;
        if w.norm() < cfg.tol && tau.norm() < cfg.tol {
            result.converged = true;
            break;
        }
    }
    Ok(result)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use nalgebra::UnitQuaternion;
    use proptest::prelude::*;

    /// Points and outward unit normals on an ellipsoid with semi-axes 5, 4, 3 cm
    /// (no symmetry that ICP could slide along), on a Fibonacci sphere of `n` points.
    fn ellipsoid(n: usize, phase: f64) -> (Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
        let ax = Vector3::new(0.05, 0.04, 0.03);
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - z * z).sqrt();
                let th = golden * i as f64 + phase;
                let u = Vector3::new(r * th.cos(), r * th.sin(), z);
                let p = u.component_mul(&ax);
                let nrm = u.component_div(&ax).normalize();
                (p, nrm)
            })
            .unzip()
    }

    fn scene_of(gt: &Pose) -> SceneCloud {
        let (p, n) = ellipsoid(6000, 0.3);
        let to32 = |v: Vector3<f64>| [v.x as f32, v.y as f32, v.z as f32];
        let pts: Vec<[f32; 3]> = p.iter().map(|x| to32(gt.apply(x))).collect();
        let nrm: Vec<[f32; 3]> = n.iter().map(|x| to32(gt.r * x)).collect();
        SceneCloud::new(&pts, &nrm).unwrap()
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(16))]
        #[test]
        fn perturbed_pose_converges_back(
            e in prop::array::uniform3(-3.0f64..3.0),
            de in prop::array::uniform3(-0.06f64..0.06),
            dt in prop::array::uniform3(-0.008f64..0.008),
        ) {
            let gt = Pose::from_quat(
                &UnitQuaternion::from_euler_angles(e[0], e[1], e[2]),
                Vector3::new(0.05, -0.02, 0.7),
            );
            let scene = scene_of(&gt);
            let (model, _) = ellipsoid(400, 1.1);
            let d = Pose::from_quat(
                &UnitQuaternion::from_euler_angles(de[0], de[1], de[2]),
                Vector3::from(dt),
            );
            let init = gt.compose(&d);
            let before = init.rotation_error_deg(&gt);
            let cfg = IcpConfig { max_iterations: 30, ..Default::default() };
            let res = refine_icp(&init, &model, &scene, &cfg).unwrap();
            prop_assert!(res.pose.is_valid(1e-9));
            let t_err = (res.pose.t - gt.t).norm();
            let r_err = res.pose.rotation_error_deg(&gt);
            // Start: up to ~6° and ~1.4 cm off; end: well below 1 mm / 0.5°.
            prop_assert!(t_err < 5e-4, "t error {t_err} m (start {} m)", (init.t - gt.t).norm());
            prop_assert!(r_err < 0.5, "R error {r_err}° (start {before}°)");
            prop_assert!(res.rms < 1e-3);
        }
    }

    #[test]
    fn errors() {
        let gt = Pose::from_quat(&UnitQuaternion::identity(), Vector3::new(0.0, 0.0, 0.7));
        let scene = scene_of(&gt);
        assert_eq!(scene.len(), 6000);
        let (model, _) = ellipsoid(50, 0.0);
        let far = Pose::from_quat(&UnitQuaternion::identity(), Vector3::new(1.0, 0.0, 0.7));
        assert_eq!(
            refine_icp(&far, &model, &scene, &IcpConfig::default()),
            Err(IcpError::TooFewCorrespondences { found: 0, needed: 6 })
        );
        assert_eq!(
            refine_icp(&gt, &[], &scene, &IcpConfig::default()),
            Err(IcpError::Empty("model points"))
        );
        assert!(matches!(
            SceneCloud::new(&[[0.0; 3]], &[]),
            Err(IcpError::LengthMismatch { points: 1, normals: 0 })
        ));
        assert_eq!(
            SceneCloud::new(&[[0.0; 3], [f32::NAN, 0.0, 0.0]], &[[0.0, 0.0, 1.0]; 2]).unwrap_err(),
            IcpError::NonFinitePoint(1)
        );
        assert!(matches!(SceneCloud::new(&[[0.0; 3]], &[[0.0; 3]]), Err(IcpError::Empty(_))));
        let mut bad = gt;
        bad.t.x = f64::NAN;
        assert_eq!(
            refine_icp(&bad, &model, &scene, &IcpConfig::default()),
            Err(IcpError::NonFiniteInput("initial pose"))
        );
    }

    #[test]
    fn plane_slides_nowhere_it_is_not_pushed() {
        // A flat scene constrains only z, tilt; the refinement must not drift along
        // the plane and must remove the 5 mm offset along the normal.
        let pts: Vec<[f32; 3]> = (0..900)
            .map(|i| [(i % 30) as f32 * 0.004 - 0.06, (i / 30) as f32 * 0.004 - 0.06, 0.8])
            .collect();
        let nrm = vec![[0.0f32, 0.0, -1.0]; 900];
        let scene = SceneCloud::new(&pts, &nrm).unwrap();
        let model: Vec<Vector3<f64>> = (0..100)
            .map(|i| {
                Vector3::new((i % 10) as f64 * 0.008 - 0.04, (i / 10) as f64 * 0.008 - 0.04, 0.0)
            })
            .collect();
        let init = Pose::from_quat(&UnitQuaternion::identity(), Vector3::new(0.001, 0.0, 0.805));
        let res = refine_icp(&init, &model, &scene, &IcpConfig::default()).unwrap();
        assert!((res.pose.t.z - 0.8).abs() < 1e-6, "{}", res.pose.t);
        assert!((res.pose.t.x - 0.001).abs() < 1e-6 && res.pose.t.y.abs() < 1e-6);
        assert!(res.converged);
    }
}
