//! BOP's Visible Surface Discrepancy (Hodaň et al., ECCV 2018, BOP19 variant), on depth
//! images the caller renders: the metric needs the model rendered alone at the GT and at
//! the estimated pose, and the test depth. This crate does no rendering (no I/O, no
//! meshes); the facade renders with the project's rasteriser.

use dks_geom::{DepthMap, Intrinsics, Pose};

use crate::recall;

/// The BOP19 VSD misalignment tolerances τ ∈ {0.05, …, 0.50} (fractions of the
/// diameter), computed as numpy's `arange(0.05, 0.51, 0.05)`.
pub fn vsd_taus() -> [f64; 10] {
    std::array::from_fn(|i| 0.05 + i as f64 * 0.05)
}

/// The BOP19 VSD correctness thresholds θ ∈ {0.05, …, 0.50}.
pub fn vsd_thresholds() -> [f64; 10] {
    vsd_taus()
}

/// BOP's visibility tolerance δ for VSD on every core dataset except ITODD: 15 mm.
pub const VSD_DELTA_M: f64 = 0.015;

/// Distance from the camera centre (m, f64) of the point seen at every pixel of a
/// z-depth image (m; 0 = none stays 0). Same operation order as bop_toolkit's
/// `depth_im_to_dist_im_fast`.
fn distance_image(d: &DepthMap, k: &Intrinsics) -> Vec<f64> {
    let mut out = Vec::with_capacity(d.data.len());
    for y in 0..d.height {
        let py = (y as f64 - k.cy) / k.fy;
        for x in 0..d.width {
            let px = (x as f64 - k.cx) / k.fx;
            let z = d.data[y * d.width + x] as f64;
            out.push(((px * z).powi(2) + (py * z).powi(2) + z * z).sqrt());
        }
    }
    out
}

/// VSD errors, one per τ of `taus` (fractions of `diameter`, m), with BOP19 visibility
/// (missing test depth counts as visible) and the step cost.
///
/// `test`: the test depth image (m, 0 = missing); `gt_render`, `est_render`: the object
/// rendered *alone* at the GT and the estimated pose (m, 0 = not covered), all
/// `k.width × k.height`. `delta`: visibility tolerance (m), [`VSD_DELTA_M`] in BOP.
/// Each error is in [0, 1]; 1 when neither pose has a visible pixel. Errors where the
/// sizes differ or `diameter` is not positive are `NaN` (never silently 0).
pub fn vsd(
    test: &DepthMap,
    gt_render: &DepthMap,
    est_render: &DepthMap,
    k: &Intrinsics,
    delta: f64,
    taus: &[f64],
    diameter: f64,
) -> Vec<f64> {
    let same = |d: &DepthMap| {
        d.width == test.width && d.height == test.height && d.data.len() == d.width * d.height
    };
    let ok = same(test) && same(gt_render) && same(est_render) && diameter > 0.0;
    if !ok {
        return vec![f64::NAN; taus.len()];
    }
    let (dt, dg, de) =
        (distance_image(test, k), distance_image(gt_render, k), distance_image(est_render, k));
    // The toolkit compares distances in float32.
    let delta32 = delta as f32;
    let visible =
        |model: f64, t: f64| model > 0.0 && ((model as f32 - t as f32) <= delta32 || t == 0.0);
    let mut union = 0usize;
    let mut inter_dists = Vec::new();
    for i in 0..dt.len() {
        let vg = visible(dg[i], dt[i]);
        let ve = visible(de[i], dt[i]) || (vg && de[i] > 0.0);
        if vg || ve {
            union += 1;
        }
        if vg && ve {
            inter_dists.push((dg[i] - de[i]).abs() / diameter);
        }
    }
    if union == 0 {
        return vec![1.0; taus.len()];
    }
    let comp = union - inter_dists.len();
    taus.iter()
        .map(|tau| {
            let costs = inter_dists.iter().filter(|d| **d >= *tau).count();
            (costs + comp) as f64 / union as f64
        })
        .collect()
}

/// bop_toolkit's gate before VSD (`misc.overlapping_sphere_projections`): whether the
/// image projections of the bounding spheres (radius = diameter / 2, m) at the two
/// translations overlap. BOP sets every VSD error to 1 when they do not.
pub fn sphere_projections_overlap(diameter: f64, gt: &Pose, est: &Pose) -> bool {
    let (a, b) = (gt.t, est.t);
    if a.z == 0.0 || b.z == 0.0 {
        return false;
    }
    let d = ((a.x / a.z - b.x / b.z).powi(2) + (a.y / a.z - b.y / b.z).powi(2)).sqrt();
    d < 0.5 * diameter * (1.0 / a.z + 1.0 / b.z)
}

/// BOP19 AR_VSD: the mean over every (τ, θ) of [`vsd_taus`] × [`vsd_thresholds`] of
/// the recall of `e_τ < θ`. `errors`: per target its errors per τ (a miss as an empty
/// vector or `NaN`s: never correct). In [0, 1]; 0 for no targets.
pub fn ar_vsd(errors: &[Vec<f64>]) -> f64 {
    let (taus, th) = (vsd_taus(), vsd_thresholds());
    let mut sum = 0.0;
    for ti in 0..taus.len() {
        let e: Vec<f64> =
            errors.iter().map(|v| v.get(ti).copied().unwrap_or(f64::INFINITY)).collect();
        sum += th.iter().map(|t| recall(&e, *t)).sum::<f64>();
    }
    sum / (taus.len() * th.len()) as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn k() -> Intrinsics {
        Intrinsics { fx: 100.0, fy: 100.0, cx: 2.0, cy: 2.0, width: 5, height: 5 }
    }
    fn plane(z: f32, mask: impl Fn(usize, usize) -> bool) -> DepthMap {
        let mut d = DepthMap::new(5, 5);
        for y in 0..5 {
            for x in 0..5 {
                if mask(x, y) {
                    d.data[y * 5 + x] = z;
                }
            }
        }
        d
    }

    #[test]
    fn identical_poses_give_zero_and_disjoint_give_one() {
        let test = plane(1.0, |_, _| true);
        let obj = plane(1.0, |x, _| x < 3);
        let e = vsd(&test, &obj, &obj, &k(), VSD_DELTA_M, &vsd_taus(), 0.1);
        assert!(e.iter().all(|v| *v == 0.0), "{e:?}");
        let other = plane(1.0, |x, _| x >= 3);
        let e = vsd(&test, &obj, &other, &k(), VSD_DELTA_M, &vsd_taus(), 0.1);
        assert!(e.iter().all(|v| *v == 1.0), "{e:?}");
        let empty = plane(0.0, |_, _| false);
        let e = vsd(&test, &empty, &empty, &k(), VSD_DELTA_M, &[0.1], 0.1);
        assert_eq!(e, vec![1.0]);
    }

    #[test]
    fn occluded_pixels_do_not_count_and_depth_offsets_cost_by_tau() {
        // Test depth: an occluder at 0.5 m over the left two columns.
        let test = plane(1.0, |x, _| x >= 2);
        let test = DepthMap {
            data: test.data.iter().map(|v| if *v == 0.0 { 0.5 } else { *v }).collect(),
            ..test
        };
        let gt = plane(1.0, |_, _| true);
        // Estimate 2 cm deeper: behind the test surface by 2 cm > δ, so invisible by
        // the test, but visible where the GT is (the est mask includes visib_gt).
        let est = plane(1.02, |_, _| true);
        let e = vsd(&test, &gt, &est, &k(), VSD_DELTA_M, &[0.1, 0.3], 0.1);
        // Union = the 15 unoccluded pixels; intersection the same 15 with distance
        // offsets ≈ 0.02 m / 0.1 = 0.2 of the diameter (larger at the corners).
        assert!(e[0] == 1.0 && e[1] == 0.0, "{e:?}");
        let wrong = DepthMap::new(4, 5);
        assert!(vsd(&test, &gt, &wrong, &k(), 0.015, &[0.1], 0.1)[0].is_nan());
    }

    #[test]
    fn ar_vsd_averages_the_grid() {
        assert_eq!(ar_vsd(&[vec![0.0; 10]]), 1.0);
        assert_eq!(ar_vsd(&[vec![]]), 0.0);
        // e = 0.22 at every τ: correct for θ ∈ {0.25, …, 0.5} = 6 of 10.
        assert!((ar_vsd(&[vec![0.22; 10]]) - 0.6).abs() < 1e-12);
        let g = Pose::identity();
        let mut far = Pose::identity();
        far.t = Vector3::new(0.0, 0.0, 1.0);
        let mut near = far;
        near.t.x = 0.05;
        assert!(sphere_projections_overlap(0.2, &far, &near));
        near.t.x = 0.3;
        assert!(!sphere_projections_overlap(0.2, &far, &near));
        assert!(!sphere_projections_overlap(0.2, &g, &far));
    }
}
