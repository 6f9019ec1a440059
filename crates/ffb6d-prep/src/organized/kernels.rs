//! The branch-free row kernels of the per-pixel passes (coordinate planes and
//! re-projection offsets, certificates, the scatter's update), one copy per SIMD level.

use crate::grid_knn::Projection;
use crate::simd::simd_copies;

/// The projection `(u, v)` (pixels) of one pixel's xyz for the grid's bounds, and
/// whether it projects (finite coordinates, `Z > 0`, finite `u`, `v`: `QProj`'s
/// test). One division: `x·(1/z)` rounds a few ulp off `QProj`'s `x/z`, far inside
/// the bounds' margin (≥ 10⁻³ pixels). Without branches (`&`, not `&&`), for the
/// SIMD row loops.
#[inline(always)]
fn project_lane(proj: &Projection, x: f64, y: f64, z: f64) -> (f64, f64, bool) {
    let rz = 1.0 / z;
    let u = proj.fx * x * rz + proj.cx;
    let v = proj.fy * y * rz + proj.cy;
    let ok = (x.abs() < f64::INFINITY)
        & (y.abs() < f64::INFINITY)
        & (z < f64::INFINITY)
        & (z > 0.0)
        & (u.abs() < f64::INFINITY)
        & (v.abs() < f64::INFINITY);
    (u, v, ok)
}

simd_copies! {
/// One grid row of [`OrganizedGrid::new`]: the f64 coordinate planes of the row's
/// pixels `p` (nominal `u = s·j`, `v = v_nom`) into `x`, `y`, `z`, and the largest
/// `|u − s·j|`, `|v − v_nom|` (pixels) of their re-projections ([`QProj`]'s
/// formulas) over the pixels that project; `ok[j]`: whether pixel `j` projects, and
/// their number. Without branches, so the divisions run two per instruction
/// (baseline and AVX2 copies, [`crate::simd`]).
///
/// [`OrganizedGrid::new`]: super::OrganizedGrid::new
/// [`QProj`]: super::grid::QProj
pub(super) fn row_planes_dev(
    proj: &Projection,
    s: f64,
    v_nom: f64,
    p: &[[f32; 3]],
    planes: [&mut [f64]; 3],
    ok_out: &mut [bool],
) -> (f64, f64, usize) = row_planes_dev_body for [Avx2];
}

#[inline(always)]
fn row_planes_dev_body(
    proj: &Projection,
    s: f64,
    v_nom: f64,
    p: &[[f32; 3]],
    [x, y, z]: [&mut [f64]; 3],
    ok_out: &mut [bool],
) -> (f64, f64, usize) {
    let n = p.len().min(x.len()).min(y.len()).min(z.len()).min(ok_out.len());
    let (p, x, y, z) = (&p[..n], &mut x[..n], &mut y[..n], &mut z[..n]);
    let ok_out = &mut ok_out[..n];
    let (mut du, mut dv, mut n_ok) = (0.0f64, 0.0f64, 0usize);
    for j in 0..n {
        let (xj, yj, zj) = (f64::from(p[j][0]), f64::from(p[j][1]), f64::from(p[j][2]));
        (x[j], y[j], z[j]) = (xj, yj, zj);
        let (u, v, ok) = project_lane(proj, xj, yj, zj);
        let (eu, ev) = ((u - s * j as f64).abs(), (v - v_nom).abs());
        du = if ok && eu > du { eu } else { du };
        dv = if ok && ev > dv { ev } else { dv };
        ok_out[j] = ok;
        n_ok += usize::from(ok);
    }
    (du, dv, n_ok)
}

simd_copies! {
/// One grid row of [`OrganizedGrid::pixel_certs`] from the row's coordinate planes
/// (nominal `u = s·j`, `v = v_nom`): `[z, du, dv, iku, ikv, margin]` of
/// [`PixCerts`], all 0 for a pixel that does not project. [`QProj`]'s formulas,
/// without branches (baseline and AVX2 copies, [`crate::simd`]).
///
/// [`OrganizedGrid::pixel_certs`]: super::OrganizedGrid::pixel_certs
/// [`PixCerts`]: super::scatter::PixCerts
/// [`QProj`]: super::grid::QProj
pub(super) fn cert_row(
    proj: &Projection,
    s: f64,
    v_nom: f64,
    planes: [&[f64]; 3],
    out: [&mut [f64]; 6],
) = cert_row_body for [Avx2];
}

#[inline(always)]
fn cert_row_body(
    proj: &Projection,
    s: f64,
    v_nom: f64,
    [x, y, z]: [&[f64]; 3],
    [oz, odu, odv, oiku, oikv, om]: [&mut [f64]; 6],
) {
    let n = x.len().min(y.len()).min(z.len()).min(oz.len()).min(odu.len()).min(odv.len());
    let n = n.min(oiku.len()).min(oikv.len()).min(om.len());
    let (x, y, z) = (&x[..n], &y[..n], &z[..n]);
    let (oz, odu, odv) = (&mut oz[..n], &mut odu[..n], &mut odv[..n]);
    let (oiku, oikv, om) = (&mut oiku[..n], &mut oikv[..n], &mut om[..n]);
    for j in 0..n {
        let (xj, yj, zj) = (x[j], y[j], z[j]);
        let (u, v, ok) = project_lane(proj, xj, yj, zj);
        // `1/k_u = Z / (f_x·√(X² + Z²))` in one division (a few ulp off `1/QProj::ku`,
        // as above).
        let iku = zj / (proj.fx * (xj * xj + zj * zj).sqrt());
        let ikv = zj / (proj.fy * (yj * yj + zj * zj).sqrt());
        let sel = |a: f64| if ok { a } else { 0.0 };
        oz[j] = sel(zj);
        odu[j] = sel((u - s * j as f64).abs());
        odv[j] = sel((v - v_nom).abs());
        oiku[j] = sel(iku);
        oikv[j] = sel(ikv);
        om[j] = sel(1e-3 + 1e-9 * (u.abs() + v.abs()));
    }
}

simd_copies! {
/// One row of the scatter of [`OrganizedGrid::nn_of_points`]: for every pixel `j` of
/// the row (coordinates `x[j]`, `y[j]`, `z[j]`, m), point `pi` at `p` replaces the
/// best so far (`bd[j]`, squared m; `bi[j]`) when it is nearer, or as near with a
/// lower index (a NaN best or distance is never replaced / never wins). Branch-free
/// (the winner changes unpredictably) and on equal-length slices, so the compiler
/// runs it in SIMD lanes; baseline, AVX2 and AVX-512 copies ([`crate::simd`]).
///
/// [`OrganizedGrid::nn_of_points`]: super::OrganizedGrid::nn_of_points
pub(crate) fn scatter_row(
    p: &[f64; 3],
    pi: u32,
    planes: [&[f64]; 3],
    bd: &mut [f64],
    bi: &mut [u32],
) = scatter_row_body for [Avx512, Avx2];
}

#[inline(always)]
fn scatter_row_body(p: &[f64; 3], pi: u32, [x, y, z]: [&[f64]; 3], bd: &mut [f64], bi: &mut [u32]) {
    let n = bd.len().min(bi.len()).min(x.len()).min(y.len()).min(z.len());
    let (x, y, z, bd, bi) = (&x[..n], &y[..n], &z[..n], &mut bd[..n], &mut bi[..n]);
    for j in 0..n {
        let (dx, dy, dz) = (p[0] - x[j], p[1] - y[j], p[2] - z[j]);
        let d = dx * dx + dy * dy + dz * dz;
        let better = (d < bd[j]) | ((d == bd[j]) & (pi < bi[j]));
        // A select, not `min`: `min` would replace a NaN best.
        bd[j] = if better { d } else { bd[j] };
        bi[j] = if better { pi } else { bi[j] };
    }
}
