//! Pose accuracy metrics: ADD, ADD-S, BOP errors (MSSD, MSPD, VSD, re, te) and recalls,
//! and the YCB-Video VOCap AUC with per-object tables.
//!
//! Poses are [`dks_geom::Pose`] (model → camera, `x_cam = R·x + t`). Unless stated,
//! functions are unit-agnostic: distances come out in the unit of the model points
//! and translations (metres by project convention; millimetres work as well as long
//! as thresholds follow). Exceptions: [`vocap_auc`]/[`exact_auc`] take `max` in the
//! distances' unit (0.1 m in the YCB-Video protocol), [`AucTable`] works in metres
//! (it uses a fixed 2 cm threshold), and [`mspd`] returns pixels.
//!
//! Functions returning a plain `f64` never panic: when the value is undefined (empty
//! point set, non-finite input) they return `NaN`, as documented per function.
//!
//! Definitions follow `bop_toolkit_lib/pose_error.py` (add, adi, mssd, mspd, vsd, re, te),
//! `misc.get_symmetry_transformations`, the BOP19 recall rules, and FFB6D's / PoseCNN's
//! `VOCap` AUC (see `shared/docs/bop-and-metrics.md`).

use dks_geom::{Intrinsics, Pose};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix3, Vector3};

mod table;
pub use table::{AucRow, AucTable, InstanceResult};
mod protocols;
pub use protocols::{RecallRow, RecallTable, TargetErrors};
mod vsd;
pub use vsd::{ar_vsd, sphere_projections_overlap, vsd, vsd_taus, vsd_thresholds, VSD_DELTA_M};

/// Errors of the fallible constructors in this crate.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum MetricsError {
    /// The point set is empty.
    #[error("empty point set")]
    Empty,
    /// A coordinate is NaN or infinite.
    #[error("non-finite coordinate at point {0}")]
    NonFinite(usize),
    /// The KD-tree could not be built (more points than its `u32` item index holds).
    #[error("kd-tree construction failed: {0}")]
    Tree(String),
}

/// ADD: mean over model points of `‖(R̂x + t̂) − (R̄x + t̄)‖`.
///
/// `model_pts`: `N` model-frame points; result in their unit. `NaN` when `N = 0`.
pub fn add(model_pts: &[Vector3<f64>], gt: &Pose, est: &Pose) -> f64 {
    if model_pts.is_empty() {
        return f64::NAN;
    }
    let dr = est.r - gt.r;
    let dt = est.t - gt.t;
    model_pts.iter().map(|x| (dr * x + dt).norm()).sum::<f64>() / model_pts.len() as f64
}

/// A KD-tree over a fixed 3-D point set (kiddo `ImmutableKdTree`, f64, squared
/// Euclidean; duplicate points are allowed), for repeated nearest-neighbour queries.
#[derive(Debug)]
pub struct PointTree {
    tree: ImmutableKdTree<f64, 3>,
    len: usize,
}

impl PointTree {
    /// Builds the tree on `points` (any unit). Errors on an empty set or a non-finite
    /// coordinate.
    pub fn new(points: &[Vector3<f64>]) -> Result<Self, MetricsError> {
        if points.is_empty() {
            return Err(MetricsError::Empty);
        }
        if let Some(i) = points.iter().position(|p| !p.iter().all(|c| c.is_finite())) {
            return Err(MetricsError::NonFinite(i));
        }
        let arr: Vec<[f64; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        let tree =
            ImmutableKdTree::new_from_slice(&arr).map_err(|e| MetricsError::Tree(e.to_string()))?;
        Ok(PointTree { tree, len: points.len() })
    }

    /// Number of points in the tree.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Always false (an empty tree cannot be built).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Distance (not squared) from `q` to its nearest point in the tree.
    pub fn nearest_distance(&self, q: &Vector3<f64>) -> f64 {
        let nn = self.tree.query(&[q.x, q.y, q.z]).nearest_one::<SquaredEuclidean<f64>>().execute();
        nn.distance.sqrt()
    }

    /// Mean nearest-neighbour distance of `queries` to the tree; `NaN` when `queries`
    /// is empty or holds a non-finite point.
    pub fn mean_nearest_distance(&self, queries: &[Vector3<f64>]) -> f64 {
        if queries.is_empty() || !queries.iter().all(|p| p.iter().all(|c| c.is_finite())) {
            return f64::NAN;
        }
        queries.iter().map(|q| self.nearest_distance(q)).sum::<f64>() / queries.len() as f64
    }
}

/// ADD-S exactly as bop_toolkit `adi`: `mean_{x₁} min_{x₂} ‖(R̄x₁ + t̄) − (R̂x₂ + t̂)‖`,
/// a KD-tree built on the ESTIMATED-posed points and queried with the GT-posed points.
///
/// `model_pts`: `N` model-frame points; result in their unit. `NaN` when `N = 0` or an
/// input is non-finite (or, for more than `u32::MAX` points, the tree cannot be built).
pub fn adds(model_pts: &[Vector3<f64>], gt: &Pose, est: &Pose) -> f64 {
    let est_pts: Vec<Vector3<f64>> = model_pts.iter().map(|x| est.apply(x)).collect();
    match PointTree::new(&est_pts) {
        Ok(tree) => adds_with_tree(&tree, model_pts, gt),
        Err(_) => f64::NAN,
    }
}

/// ADD-S with a prebuilt tree on the estimated-posed points (`tree` = [`PointTree`]
/// of `est.apply(x)` for every model point `x`); queries the GT-posed `model_pts`.
pub fn adds_with_tree(tree: &PointTree, model_pts: &[Vector3<f64>], gt: &Pose) -> f64 {
    let gt_pts: Vec<Vector3<f64>> = model_pts.iter().map(|x| gt.apply(x)).collect();
    tree.mean_nearest_distance(&gt_pts)
}

/// Brute-force ADD-S (O(N²)), same definition as [`adds`]; for tests and tiny models.
pub fn adds_brute_force(model_pts: &[Vector3<f64>], gt: &Pose, est: &Pose) -> f64 {
    if model_pts.is_empty() {
        return f64::NAN;
    }
    let est_pts: Vec<Vector3<f64>> = model_pts.iter().map(|x| est.apply(x)).collect();
    model_pts
        .iter()
        .map(|x| {
            let g = gt.apply(x);
            est_pts.iter().map(|e| (g - e).norm_squared()).fold(f64::INFINITY, f64::min).sqrt()
        })
        .sum::<f64>()
        / model_pts.len() as f64
}

/// BOP `re`: rotation error in degrees, `acos(clip((tr(R̂ R̄ᵀ) − 1) / 2, −1, 1))`.
pub fn rotation_error_deg(gt: &Pose, est: &Pose) -> f64 {
    let c = ((est.r * gt.r.transpose()).trace() - 1.0) / 2.0;
    // `clamp` keeps NaN as NaN.
    c.clamp(-1.0, 1.0).acos().to_degrees()
}

/// BOP `te`: translation error `‖t̄ − t̂‖` in the unit of `t`.
pub fn translation_error(gt: &Pose, est: &Pose) -> f64 {
    (gt.t - est.t).norm()
}

/// A continuous rotational symmetry of a model (BOP `symmetries_continuous`): rotation
/// about `axis` (model frame, any non-zero length) through the point `offset` (model
/// frame, unit of the model points).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContinuousSymmetry {
    pub axis: Vector3<f64>,
    pub offset: Vector3<f64>,
}

/// Rotation by `angle` (radians) about the unit vector `a` (Rodrigues' formula).
fn axis_angle(a: &Vector3<f64>, angle: f64) -> Matrix3<f64> {
    let (s, c) = angle.sin_cos();
    let k = Matrix3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0);
    Matrix3::identity() * c + k * s + a * a.transpose() * (1.0 - c)
}

/// The symmetry set of a model, as bop_toolkit `misc.get_symmetry_transformations`.
///
/// - discrete set D = identity followed by `discrete` (model-frame transforms, `t` in
///   the model's unit);
/// - each continuous symmetry becomes `n = ceil(π / max_sym_disc_step)` rotations by
///   `i·2π/n`, `i = 0..n` (identity included; 315 at the default step 0.01), each with
///   `t = −R·offset + offset`;
/// - the result is, for every `d ∈ D` (outer) and every continuous `c` (inner),
///   `R = R_c·R_d`, `t = R_c·t_d + t_c`; with no continuous symmetry it is D itself.
///
/// So a cylinder (continuous z plus a 180° flip about x) at step 0.01 gives 2·315 = 630
/// transforms. Continuous symmetries with a zero/non-finite axis are skipped, and a
/// non-positive or non-finite `max_sym_disc_step` yields only D.
pub fn expand_symmetries(
    discrete: &[Pose],
    continuous: &[ContinuousSymmetry],
    max_sym_disc_step: f64,
) -> Vec<Pose> {
    let mut disc = vec![Pose::identity()];
    disc.extend_from_slice(discrete);

    let mut cont = Vec::new();
    if max_sym_disc_step > 0.0 && max_sym_disc_step.is_finite() {
        let steps = (std::f64::consts::PI / max_sym_disc_step).ceil();
        // A cap far above any sensible use keeps the allocation bounded.
        let steps = steps.min(1e7) as usize;
        let step = 2.0 * std::f64::consts::PI / steps as f64;
        for sym in continuous {
            let norm = sym.axis.norm();
            if !(norm > 0.0 && norm.is_finite()) {
                continue;
            }
            let a = sym.axis / norm;
            for i in 0..steps {
                let r = axis_angle(&a, i as f64 * step);
                cont.push(Pose { r, t: -(r * sym.offset) + sym.offset });
            }
        }
    }
    if cont.is_empty() {
        return disc;
    }
    let mut out = Vec::with_capacity(disc.len() * cont.len());
    for d in &disc {
        for c in &cont {
            out.push(Pose { r: c.r * d.r, t: c.r * d.t + c.t });
        }
    }
    out
}

/// True when `pts` is non-empty and every point, pose and symmetry entry is finite.
fn all_finite(pts: &[Vector3<f64>], poses: &[&Pose], syms: &[Pose]) -> bool {
    let pose_ok = |p: &Pose| p.r.iter().chain(p.t.iter()).all(|v| v.is_finite());
    !pts.is_empty()
        && pts.iter().all(|p| p.iter().all(|c| c.is_finite()))
        && poses.iter().all(|p| pose_ok(p))
        && syms.iter().all(pose_ok)
}

/// The symmetry transforms to use: `syms`, or the identity alone when `syms` is empty.
fn syms_or_identity(syms: &[Pose]) -> std::borrow::Cow<'_, [Pose]> {
    if syms.is_empty() {
        std::borrow::Cow::Owned(vec![Pose::identity()])
    } else {
        std::borrow::Cow::Borrowed(syms)
    }
}

/// `min_S max_i err(gt ∘ S, i)` over the symmetries (identity when `syms` is empty)
/// and the `n` point indices. A symmetry's scan stops as soon as its running max
/// reaches the best value so far (it can no longer win), and starts with the point
/// that was worst for the previous symmetry; the result equals the full min–max.
fn min_over_syms_of_max(
    n: usize,
    syms: &[Pose],
    gt: &Pose,
    err: impl Fn(&Pose, usize) -> f64,
) -> f64 {
    let mut best = f64::INFINITY;
    let mut hint = 0;
    for s in syms_or_identity(syms).iter() {
        let g = gt.compose(s);
        let mut worst = err(&g, hint);
        if worst >= best {
            continue;
        }
        for i in 0..n {
            let d = err(&g, i);
            if d > worst {
                worst = d;
                hint = i;
                if worst >= best {
                    break;
                }
            }
        }
        best = best.min(worst);
    }
    best
}

/// BOP MSSD: `min_S max_x ‖(R̂x + t̂) − (R̄(S_R x + S_t) + t̄)‖` over the symmetry set
/// `syms` (from [`expand_symmetries`], identity included; an empty slice means the
/// identity only). Result in the unit of the points. `NaN` when `model_pts` is empty
/// or any input is non-finite. The sphere gate is NOT applied (see [`sphere_gate`]).
pub fn mssd(model_pts: &[Vector3<f64>], gt: &Pose, est: &Pose, syms: &[Pose]) -> f64 {
    if !all_finite(model_pts, &[gt, est], syms) {
        return f64::NAN;
    }
    let est_pts: Vec<Vector3<f64>> = model_pts.iter().map(|x| est.apply(x)).collect();
    min_over_syms_of_max(model_pts.len(), syms, gt, |g, i| {
        (g.r * model_pts[i] + g.t - est_pts[i]).norm_squared()
    })
    .sqrt()
}

/// Pinhole projection as bop_toolkit `misc.project_pts` (no check of `z > 0`: points
/// behind the camera project to mirrored or infinite coordinates, as in the toolkit).
fn project(k: &Intrinsics, p: &Vector3<f64>) -> [f64; 2] {
    [k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy]
}

/// BOP MSPD: `min_S max_x ‖π(R̂x + t̂) − π(R̄(S_R x + S_t) + t̄)‖` in pixels, `π` the
/// projection through `k` (camera frame in the unit of the points, e.g. metres with
/// metre poses). Empty `syms` means the identity only; `NaN` for empty `model_pts` or
/// any non-finite input. Points at `z ≤ 0` give meaningless pixels, as in the toolkit.
/// To compare across image sizes BOP multiplies by `640 / k.width` before [`ar_mspd`].
pub fn mspd(
    model_pts: &[Vector3<f64>],
    k: &Intrinsics,
    gt: &Pose,
    est: &Pose,
    syms: &[Pose],
) -> f64 {
    let kf = [k.fx, k.fy, k.cx, k.cy].iter().all(|v| v.is_finite());
    if !kf || !all_finite(model_pts, &[gt, est], syms) {
        return f64::NAN;
    }
    let est_px: Vec<[f64; 2]> = model_pts.iter().map(|x| project(k, &est.apply(x))).collect();
    min_over_syms_of_max(model_pts.len(), syms, gt, |g, i| {
        let p = project(k, &(g.r * model_pts[i] + g.t));
        (p[0] - est_px[i][0]).powi(2) + (p[1] - est_px[i][1]).powi(2)
    })
    .sqrt()
}

/// BOP's sphere gate (`eval_calc_errors.py`): returns `∞` when `‖t̂ − t̄‖ ≥ diameter`,
/// else `error`. BOP applies it to add, adi, ad and mssd (not mspd). No other function
/// of this crate applies it; call it explicitly when reproducing BOP scores.
pub fn sphere_gate(error: f64, gt: &Pose, est: &Pose, diameter: f64) -> f64 {
    if translation_error(gt, est) >= diameter {
        f64::INFINITY
    } else {
        error
    }
}

/// BOP recall: fraction of `errors` (one per target, misses as `∞`/`NaN`) with
/// `e < threshold` (strict). `0` for no targets.
pub fn recall(errors: &[f64], threshold: f64) -> f64 {
    if errors.is_empty() {
        return 0.0;
    }
    errors.iter().filter(|e| **e < threshold).count() as f64 / errors.len() as f64
}

/// The BOP19 MSSD thresholds θ ∈ {0.05, 0.10, …, 0.50} (fractions of the diameter),
/// computed as numpy's `arange(0.05, 0.51, 0.05)` does (`0.05 + i·0.05`).
pub fn mssd_thresholds() -> [f64; 10] {
    std::array::from_fn(|i| 0.05 + i as f64 * 0.05)
}

/// The BOP19 MSPD thresholds θ ∈ {5, 10, …, 50} px.
pub fn mspd_thresholds() -> [f64; 10] {
    std::array::from_fn(|i| 5.0 * (i + 1) as f64)
}

/// BOP19 AR_MSSD: mean of [`recall`] over [`mssd_thresholds`], one MSSD error per
/// target already divided by the object diameter (misses as `∞`). In [0, 1].
/// The sphere gate is applied by the caller ([`sphere_gate`]) if wanted.
pub fn ar_mssd(errors_over_diameter: &[f64]) -> f64 {
    let th = mssd_thresholds();
    th.iter().map(|t| recall(errors_over_diameter, *t)).sum::<f64>() / th.len() as f64
}

/// BOP19 AR_MSPD: mean of [`recall`] over [`mspd_thresholds`], one MSPD error per
/// target in pixels already multiplied by `640 / image_width` (misses as `∞`). In [0, 1].
pub fn ar_mspd(errors_px_times_640_over_width: &[f64]) -> f64 {
    let th = mspd_thresholds();
    th.iter().map(|t| recall(errors_px_times_640_over_width, *t)).sum::<f64>() / th.len() as f64
}

/// YCB-Video AUC (percent), exactly PoseCNN's / FFB6D's `VOCap`.
///
/// `dists`: one distance per instance (failures as `∞`/`NaN`/anything `> max`), in
/// the unit of `max` (metres with `max = 0.1` for the standard protocol). Algorithm:
/// distances `> max` (and NaN) become `∞`; sort; accuracy `a_k = k/n` with `n` counting
/// every instance; keep the finite `d_1..d_m`; `mrec = [0, d_1..d_m, max]`,
/// `mpre = [0, a_1..a_m, a_m]`; running (cumulative) max of `mpre` from the left, as
/// in FFB6D's `VOCap` (a no-op); AUC =
/// `100 / max · Σ_{i: mrec_i ≠ mrec_{i−1}} (mrec_i − mrec_{i−1})·mpre_i`.
/// Returns 0 when `n = 0` or no distance is finite; `NaN` when `max` is not a finite
/// positive number. It exceeds [`exact_auc`] by exactly `100·d_m/(max·n)`.
pub fn vocap_auc(dists: &[f64], max: f64) -> f64 {
    if !(max > 0.0 && max.is_finite()) {
        return f64::NAN;
    }
    let n = dists.len();
    if n == 0 {
        return 0.0;
    }
    let mut d: Vec<f64> =
        dists.iter().map(|&x| if x.is_nan() || x > max { f64::INFINITY } else { x }).collect();
    d.sort_by(f64::total_cmp);
    let mut mrec = vec![0.0];
    let mut mpre = vec![0.0];
    for (k, &x) in d.iter().enumerate() {
        if x.is_finite() {
            mrec.push(x);
            mpre.push((k + 1) as f64 / n as f64);
        }
    }
    let m = mrec.len() - 1;
    if m == 0 {
        return 0.0;
    }
    mrec.push(max);
    mpre.push(mpre[m]);
    // FFB6D/PoseCNN take a running max from the LEFT (`mpre[i] = max(mpre[i],
    // mpre[i-1])`), a no-op for the non-decreasing accuracies here. (A VOC-style max
    // from the right would instead flatten every entry to `a_m`.)
    for i in 1..mpre.len() {
        mpre[i] = mpre[i].max(mpre[i - 1]);
    }
    let mut area = 0.0;
    for i in 1..mrec.len() {
        if mrec[i] != mrec[i - 1] {
            area += (mrec[i] - mrec[i - 1]) * mpre[i];
        }
    }
    100.0 * area / max
}

/// Exact area under the accuracy–threshold curve on `[0, max]` (percent):
/// `100 · Σ_{d_k ≤ max} (max − d_k) / (max · n)`. Same input conventions and edge
/// cases as [`vocap_auc`].
pub fn exact_auc(dists: &[f64], max: f64) -> f64 {
    if !(max > 0.0 && max.is_finite()) {
        return f64::NAN;
    }
    if dists.is_empty() {
        return 0.0;
    }
    // `+ 0.0`: an empty float sum is −0.0, which tables would print as "-0.00".
    let s: f64 = dists.iter().filter(|d| **d <= max).map(|d| max - d).sum::<f64>() + 0.0;
    100.0 * s / (max * dists.len() as f64)
}

#[cfg(test)]
mod tests;
