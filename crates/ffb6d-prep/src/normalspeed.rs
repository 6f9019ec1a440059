//! Surface normals exactly as FFB6D computes them:
//! `normalSpeed.depth_normal(depth_mm, fx, fy, 5, 2000, 20, False)` (github
//! hfutcgncas/normalSpeed, `depthNormals`), i.e. a LINEMOD-style least-squares fit of
//! the depth gradient on 8 neighbours at ±`kernel_size` pixels, followed by a 3×3
//! median blur of each component (`cv2.medianBlur`, replicated border).
//!
//! The arithmetic follows the C++ code:
//! * depth is integer millimetres (`u16`); pixel `(u, v)` is processed only for
//!   `r ≤ v < H − r − 1` and `r ≤ u < W − r − 1` (`r = kernel_size`); every other
//!   pixel is 0 before the blur;
//! * a processed pixel with depth `d ≥ distance_threshold` gets 0; note that `d = 0`
//!   (missing depth) *is* processed, as in normalSpeed;
//! * each of the 8 neighbours `(i, j) ∈ {−r, 0, r}² \ {(0, 0)}` with
//!   `|Δ| = |d_nb − d| < difference_threshold` adds to the integer sums
//!   `A = [Σi², Σij; Σij, Σj²]`, `b = [Σiδ, Σjδ]`;
//! * `det = A00·A11 − A01²`, `ddx = A11·b0 − A01·b1`, `ddy = A00·b1 − A01·b0` (i64),
//!   `n = (fx·ddx, fy·ddy, −det·d)` in f32 (`fx`, `fy` rounded to f32, the integers
//!   converted to f32), normalised in f32 with `1/√(nx² + ny² + nz²)`; 0 when the
//!   norm is 0 (depth discontinuities: fewer than two independent neighbours);
//! * `point_into_face` flips normals with `nz < 0` (FFB6D passes `false`).
//!
//! The output is camera frame, unit length before the blur (after the per-component
//! median it is no longer exactly unit), oriented towards the camera (`nz < 0`) for
//! surfaces facing it. Layout: row-major `H × W` entries `[nx, ny, nz]`.

use dks_geom::{DepthMap, Intrinsics};
use rayon::prelude::*;

use crate::simd::simd_copies;
use point_sampling::SampleError;

/// Parameters of `normalSpeed.depth_normal`; [`Default`] is FFB6D's call
/// `(kernel_size 5, distance_threshold 2000 mm, difference_threshold 20 mm, False)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NormalSpeedParams {
    /// Neighbour offset `r` (pixels).
    pub kernel_size: usize,
    /// Pixels with depth ≥ this (mm) get a zero normal.
    pub distance_threshold_mm: i64,
    /// Neighbours whose depth differs from the centre by this much or more (mm) are
    /// ignored.
    pub difference_threshold_mm: i64,
    /// Flip normals to point into the surface (`nz > 0`).
    pub point_into_face: bool,
}

impl Default for NormalSpeedParams {
    fn default() -> Self {
        NormalSpeedParams {
            kernel_size: 5,
            distance_threshold_mm: 2000,
            difference_threshold_mm: 20,
            point_into_face: false,
        }
    }
}

/// FFB6D's integer-millimetre depth: the depth (m) is rounded to 0.1 mm (the YCB-Video
/// PNG unit, `factor_depth` 10000) and then truncated to mm, as
/// `(depth_png / 10).astype(np.uint16)` does; for millimetre-resolution depth this is
/// the millimetre value. Invalid depth (0, negative, NaN, ∞) gives 0; values above
/// 65535 mm saturate. Row-major `H × W`.
pub fn depth_to_mm_ffb6d(depth: &DepthMap) -> Vec<u16> {
    let mut out = vec![0u16; depth.data.len()];
    out.par_chunks_mut(16_384)
        .zip(depth.data.par_chunks(16_384))
        .for_each(|(o, z)| depth_to_mm_row(z, o));
    out
}

simd_copies! {
/// [`depth_to_mm_ffb6d`] of one run of pixels, branch-free: `round(x)` (half away
/// from zero) of `x = z·10⁴` and `floor(raw / 10)` in integers, exact for
/// `0 < x < 655360`; larger `x` is clamped first (the result saturates at 65535
/// either way), invalid depth gives 0. Avoids a libm `round` call per pixel on
/// baseline x86-64 and runs in SIMD lanes (baseline and AVX2 copies,
/// [`crate::simd`]).
fn depth_to_mm_row(z: &[f32], out: &mut [u16]) = depth_to_mm_row_body for [Avx2];
}

#[inline(always)]
fn depth_to_mm_row_body(z: &[f32], out: &mut [u16]) {
    let n = z.len().min(out.len());
    for (o, &z) in out[..n].iter_mut().zip(&z[..n]) {
        // `is_valid_value`: finite and > 0.
        let valid = z > 0.0 && z < f32::INFINITY;
        let x = (z as f64 * 10000.0).min(655_359.0);
        let t = x as i32;
        let raw = t as u32 + u32::from(x - t as f64 >= 0.5);
        let mm = (raw / 10).min(65535) as u16;
        *o = if valid { mm } else { 0 };
    }
}

/// normalSpeed's raw (un-blurred) normal map of integer-mm depth `depth_mm`
/// (row-major `height × width`), see the module docs. `fx`, `fy` in pixels.
/// Errors when the buffer length is not `width·height`.
pub fn normalspeed_raw(
    depth_mm: &[u16],
    width: usize,
    height: usize,
    fx: f32,
    fy: f32,
    params: &NormalSpeedParams,
) -> Result<Vec<[f32; 3]>, SampleError> {
    check_len(depth_mm.len(), width, height)?;
    let mut out = vec![[0f32; 3]; width * height];
    let r = params.kernel_size;
    if width == 0 || height <= 2 * r + 1 || width <= 2 * r + 1 {
        return Ok(out);
    }
    out.par_chunks_mut(width).enumerate().for_each(|(v, row)| {
        if v < r || v >= height - r - 1 {
            return;
        }
        for (u, o) in row.iter_mut().enumerate().take(width - r - 1).skip(r) {
            *o = raw_at(depth_mm, width, u, v, fx, fy, params);
        }
    });
    Ok(out)
}

/// normalSpeed's raw normal at pixel `(u, v)`, which must be processable
/// (`r ≤ u < W − r − 1`, `r ≤ v < H − r − 1`).
#[inline]
fn raw_at(
    d: &[u16],
    w: usize,
    u: usize,
    v: usize,
    fx: f32,
    fy: f32,
    p: &NormalSpeedParams,
) -> [f32; 3] {
    let r = p.kernel_size;
    let c = v * w + u;
    let ld = d[c] as i64;
    if ld >= p.distance_threshold_mm {
        return [0.0; 3];
    }
    let ri = r as i64;
    let (mut a0, mut a1, mut a3, mut b0, mut b1) = (0i64, 0i64, 0i64, 0i64, 0i64);
    let mut acc = |nb: usize, i: i64, j: i64| {
        let delta = d[nb] as i64 - ld;
        let f = i64::from(delta.abs() < p.difference_threshold_mm);
        let (fi, fj) = (f * i, f * j);
        a0 += fi * i;
        a1 += fi * j;
        a3 += fj * j;
        b0 += fi * delta;
        b1 += fj * delta;
    };
    let (up, dn) = (c - r * w, c + r * w);
    acc(up - r, -ri, -ri);
    acc(up, 0, -ri);
    acc(up + r, ri, -ri);
    acc(c - r, -ri, 0);
    acc(c + r, ri, 0);
    acc(dn - r, -ri, ri);
    acc(dn, 0, ri);
    acc(dn + r, ri, ri);
    let det = a0 * a3 - a1 * a1;
    let ddx = a3 * b0 - a1 * b1;
    let ddy = -a1 * b0 + a0 * b1;
    let mut nx = fx * ddx as f32;
    let mut ny = fy * ddy as f32;
    let mut nz = (-det * ld) as f32;
    if nz < 0.0 && p.point_into_face {
        nx = -nx;
        ny = -ny;
        nz = -nz;
    }
    let s = (nx * nx + ny * ny + nz * nz).sqrt();
    if s > 0.0 {
        let inv = 1.0f32 / s;
        [nx * inv, ny * inv, nz * inv]
    } else {
        [0.0; 3]
    }
}

/// Whether [`raw_block`]'s i32 lanes hold every intermediate of `p` exactly: with
/// `A = 8·r²` (the largest `|a_ij|`) and `B = 8·r·t` (the largest `|b_i|`, `t` the
/// difference threshold), `2·A·B` (`ddx`, `ddy`) and `A²·D` (`det·d`, `D` the
/// distance threshold, at most 65536) stay below `2³¹`.
fn block_fits_i32(p: &NormalSpeedParams) -> bool {
    let r = p.kernel_size as i64;
    if !(1..=1000).contains(&r) {
        return false;
    }
    let a = 8 * r * r;
    let b = 8 * r * p.difference_threshold_mm.clamp(0, 1 << 16);
    let d = p.distance_threshold_mm.clamp(0, 1 << 16);
    2 * a * b < i32::MAX as i64 && a * a * d.max(1) < i32::MAX as i64
}

/// Lanes of [`raw_block`]: the 9 pixels of a 3×3 block, padded to a whole number of
/// AVX2 vectors.
const BLOCK_LANES: usize = 16;

simd_copies! {
/// normalSpeed's raw normals ([`raw_at`], the same values) of the 3×3 block of pixels
/// centred at `(u, v)`, row-major; every one of them must be processable, and `p` must
/// pass [`block_fits_i32`]. The 9 pixels are SIMD lanes: the neighbour sums run in
/// i32 (exact under [`block_fits_i32`]; `raw_at` uses i64), the normalisation in f32
/// with the same operations as `raw_at` (IEEE `sqrt` and division are correctly
/// rounded in every lane). Baseline and AVX2 copies ([`crate::simd`]).
fn raw_block(
    d: &[u16],
    w: usize,
    u: usize,
    v: usize,
    fx: f32,
    fy: f32,
    p: &NormalSpeedParams,
) -> [[f32; 3]; 9] = raw_block_body for [Avx2];
}

#[inline(always)]
fn raw_block_body(
    d: &[u16],
    w: usize,
    u: usize,
    v: usize,
    fx: f32,
    fy: f32,
    p: &NormalSpeedParams,
) -> [[f32; 3]; 9] {
    const L: usize = BLOCK_LANES;
    let r = p.kernel_size as isize;
    let ri = r as i32;
    let thr = p.difference_threshold_mm.clamp(0, 1 << 16) as i32;
    let dthr = p.distance_threshold_mm.clamp(-1, 1 << 17) as i32;
    let c0 = (v - 1) * w + (u - 1);
    let cs: [usize; 9] = std::array::from_fn(|l| c0 + (l / 3) * w + l % 3);
    let mut ld = [0i32; L];
    for l in 0..9 {
        ld[l] = i32::from(d[cs[l]]);
    }
    let (mut a0, mut a1, mut a3, mut b0, mut b1) =
        ([0i32; L], [0i32; L], [0i32; L], [0i32; L], [0i32; L]);
    let wi = w as isize;
    for (i, j) in [(-1, -1), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)] {
        let off = (j * wi + i) * r;
        let (i, j) = (i as i32 * ri, j as i32 * ri);
        let mut nb = [0i32; L];
        for l in 0..9 {
            nb[l] = i32::from(d[cs[l].wrapping_add_signed(off)]);
        }
        for l in 0..L {
            let delta = nb[l] - ld[l];
            let f = i32::from(delta.abs() < thr);
            let (fi, fj) = (f * i, f * j);
            a0[l] += fi * i;
            a1[l] += fi * j;
            a3[l] += fj * j;
            b0[l] += fi * delta;
            b1[l] += fj * delta;
        }
    }
    let (mut nx, mut ny, mut nz) = ([0f32; L], [0f32; L], [0f32; L]);
    for l in 0..L {
        let det = a0[l] * a3[l] - a1[l] * a1[l];
        let ddx = a3[l] * b0[l] - a1[l] * b1[l];
        let ddy = -a1[l] * b0[l] + a0[l] * b1[l];
        let (x, y, z) = (fx * ddx as f32, fy * ddy as f32, (-det * ld[l]) as f32);
        let flip = z < 0.0 && p.point_into_face;
        (nx[l], ny[l], nz[l]) = if flip { (-x, -y, -z) } else { (x, y, z) };
    }
    let mut out = [[0f32; 3]; 9];
    for (l, o) in out.iter_mut().enumerate() {
        let s = (nx[l] * nx[l] + ny[l] * ny[l] + nz[l] * nz[l]).sqrt();
        if ld[l] < dthr && s > 0.0 {
            let inv = 1.0f32 / s;
            *o = [nx[l] * inv, ny[l] * inv, nz[l] * inv];
        }
    }
    out
}

fn check_len(len: usize, width: usize, height: usize) -> Result<(), SampleError> {
    let expected = width.checked_mul(height).ok_or(SampleError::ImageTooLarge(usize::MAX))?;
    if len != expected {
        return Err(SampleError::DepthDataLength { width, height, expected, got: len });
    }
    Ok(())
}

/// Median of 9 values (exact selection, finite inputs).
#[inline(always)]
fn median9(mut p: [f32; 9]) -> f32 {
    // Paeth's 19-exchange median network (the one OpenCV uses).
    #[inline(always)]
    fn s(p: &mut [f32; 9], a: usize, b: usize) {
        let (x, y) = (p[a], p[b]);
        p[a] = x.min(y);
        p[b] = x.max(y);
    }
    s(&mut p, 1, 2);
    s(&mut p, 4, 5);
    s(&mut p, 7, 8);
    s(&mut p, 0, 1);
    s(&mut p, 3, 4);
    s(&mut p, 6, 7);
    s(&mut p, 1, 2);
    s(&mut p, 4, 5);
    s(&mut p, 7, 8);
    s(&mut p, 0, 3);
    s(&mut p, 5, 8);
    s(&mut p, 4, 7);
    s(&mut p, 3, 6);
    s(&mut p, 1, 4);
    s(&mut p, 2, 5);
    s(&mut p, 4, 7);
    s(&mut p, 4, 2);
    s(&mut p, 6, 4);
    s(&mut p, 4, 2);
    p[4]
}

/// The 3×3 median (per component, replicated border, as `cv2.medianBlur(src, 3)`)
/// of map `raw` (row-major `height × width`) at pixel index `pix = v·W + u`.
#[inline]
pub fn median3x3_at(raw: &[[f32; 3]], width: usize, height: usize, pix: usize) -> [f32; 3] {
    let (u, v) = (pix % width, pix / width);
    let us = [u.saturating_sub(1), u, (u + 1).min(width - 1)];
    let vs = [v.saturating_sub(1), v, (v + 1).min(height - 1)];
    let mut out = [0f32; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let mut p = [0f32; 9];
        for (a, &vv) in vs.iter().enumerate() {
            for (b, &uu) in us.iter().enumerate() {
                p[a * 3 + b] = raw[vv * width + uu][c];
            }
        }
        *o = median9(p);
    }
    out
}

/// The 3×3 median blur of a whole map (see [`median3x3_at`]).
pub fn median3x3(raw: &[[f32; 3]], width: usize, height: usize) -> Vec<[f32; 3]> {
    if raw.len() != width * height || raw.is_empty() {
        return raw.to_vec();
    }
    (0..raw.len()).into_par_iter().map(|p| median3x3_at(raw, width, height, p)).collect()
}

/// FFB6D's normal map of `depth` (m): [`depth_to_mm_ffb6d`], [`normalspeed_raw`] with
/// `k.fx`, `k.fy` (as f32), then [`median3x3`]. Row-major `H × W`.
/// Errors: buffer size mismatch, intrinsics invalid or of another size.
pub fn normal_map_ffb6d(
    depth: &DepthMap,
    k: &Intrinsics,
    params: &NormalSpeedParams,
) -> Result<Vec<[f32; 3]>, SampleError> {
    point_sampling::check_depth(depth, k)?;
    let mm = depth_to_mm_ffb6d(depth);
    let raw = normalspeed_raw(&mm, depth.width, depth.height, k.fx as f32, k.fy as f32, params)?;
    Ok(median3x3(&raw, depth.width, depth.height))
}

/// FFB6D's normals at the given pixels only (`v·W + u`, each `< W·H`): the same values
/// as indexing [`normal_map_ffb6d`], computed without the whole map. Errors as
/// [`normal_map_ffb6d`], plus an out-of-range pixel.
pub fn normals_at_ffb6d(
    depth: &DepthMap,
    k: &Intrinsics,
    params: &NormalSpeedParams,
    pixels: &[u32],
) -> Result<Vec<[f32; 3]>, SampleError> {
    point_sampling::check_depth(depth, k)?;
    let n_pixels = depth.data.len();
    if let Some(&bad) = pixels.iter().find(|&&p| p as usize >= n_pixels) {
        return Err(SampleError::CandidateOutOfRange { index: bad, n_pixels });
    }
    let mm = depth_to_mm_ffb6d(depth);
    normals_at_mm(&mm, depth.width, depth.height, k.fx as f32, k.fy as f32, params, pixels)
}

/// As [`normals_at_ffb6d`] from integer-mm depth (row-major `height × width`): for
/// each pixel, the 3×3 median of the raw normals of its (border-replicated)
/// neighbourhood, each raw normal computed on demand.
pub fn normals_at_mm(
    depth_mm: &[u16],
    width: usize,
    height: usize,
    fx: f32,
    fy: f32,
    params: &NormalSpeedParams,
    pixels: &[u32],
) -> Result<Vec<[f32; 3]>, SampleError> {
    check_len(depth_mm.len(), width, height)?;
    let n_pixels = width * height;
    if let Some(&bad) = pixels.iter().find(|&&p| p as usize >= n_pixels) {
        return Err(SampleError::CandidateOutOfRange { index: bad, n_pixels });
    }
    let r = params.kernel_size;
    let processable =
        |u: usize, v: usize| u >= r && v >= r && u + r + 1 < width && v + r + 1 < height;
    let blocks = block_fits_i32(params);
    Ok(pixels
        .par_iter()
        .with_min_len(256)
        .map(|&pix| {
            let (u, v) = (pix as usize % width, pix as usize / width);
            if blocks && u >= 1 && v >= 1 && processable(u - 1, v - 1) && processable(u + 1, v + 1)
            {
                let raw = raw_block(depth_mm, width, u, v, fx, fy, params);
                return [0, 1, 2].map(|c| median9(raw.map(|n| n[c])));
            }
            let us = [u.saturating_sub(1), u, (u + 1).min(width - 1)];
            let vs = [v.saturating_sub(1), v, (v + 1).min(height - 1)];
            let mut raw = [[0f32; 3]; 9];
            for (a, &vv) in vs.iter().enumerate() {
                for (b, &uu) in us.iter().enumerate() {
                    if processable(uu, vv) {
                        raw[a * 3 + b] = raw_at(depth_mm, width, uu, vv, fx, fy, params);
                    }
                }
            }
            [0, 1, 2].map(|c| median9(raw.map(|n| n[c])))
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn k(w: usize, h: usize) -> Intrinsics {
        Intrinsics {
            fx: 600.0,
            fy: 610.0,
            cx: w as f64 / 2.0,
            cy: h as f64 / 2.0,
            width: w,
            height: h,
        }
    }

    /// Depth (m) of the plane `z = z0 + a·x + b·y` in camera coordinates.
    fn plane(k: &Intrinsics, z0: f64, a: f64, b: f64) -> DepthMap {
        let mut d = DepthMap::new(k.width, k.height);
        for v in 0..k.height {
            for u in 0..k.width {
                let (xn, yn) = ((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy);
                d.data[v * k.width + u] = (z0 / (1.0 - a * xn - b * yn)) as f32;
            }
        }
        d
    }

    #[test]
    fn analytic_plane_gives_its_normal_inside_and_zero_at_the_border() {
        let k = k(64, 48);
        let (a, b) = (0.3, -0.2);
        let d = plane(&k, 0.9, a, b);
        let n = normal_map_ffb6d(&d, &k, &NormalSpeedParams::default()).unwrap();
        // True normal of z = z0 + a x + b y, facing the camera: ∝ (a, b, −1).
        let t = [a, b, -1.0];
        let tn = (a * a + b * b + 1.0f64).sqrt();
        let (mut inside, mut sum_dot) = (0, 0.0);
        for v in 0..48 {
            for u in 0..64 {
                let m = n[v * 64 + u];
                // Processed region after the 3×3 blur: 6 ≤ v < 41, 6 ≤ u < 57 (the blur
                // spreads zeros one pixel in).
                if (6..41).contains(&v) && (6..57).contains(&u) {
                    let dot: f64 = (0..3).map(|c| m[c] as f64 * t[c] / tn).sum();
                    // Depth is quantised to 1 mm: a few degrees of noise per pixel.
                    assert!(dot > 0.995, "({u},{v}) {m:?}");
                    inside += 1;
                    sum_dot += dot;
                } else if !(4..44).contains(&v) || !(4..60).contains(&u) {
                    assert_eq!(m, [0.0; 3], "({u},{v}) must be zero");
                }
            }
        }
        assert!(inside > 1500);
        assert!(sum_dot / inside as f64 > 0.999);
    }

    #[test]
    fn far_depth_and_discontinuities_give_zero() {
        let k = k(40, 40);
        let mut d = plane(&k, 0.8, 0.0, 0.0);
        // An isolated pillar 30 cm in front: none of its neighbours is within 20 mm,
        // so its normal is 0; its neighbours (which do not see it) stay fronto-parallel.
        d.data[20 * 40 + 20] = 0.5;
        let far = plane(&k, 2.5, 0.0, 0.0);
        let p = NormalSpeedParams::default();
        let mm = depth_to_mm_ffb6d(&d);
        let raw = normalspeed_raw(&mm, 40, 40, 600.0, 610.0, &p).unwrap();
        assert_eq!(raw[20 * 40 + 20], [0.0; 3]);
        let n = raw[20 * 40 + 19];
        assert_eq!([n[0], n[1]], [0.0, 0.0]);
        assert!((n[2] + 1.0).abs() < 1e-6);
        let nf = normal_map_ffb6d(&far, &k, &p).unwrap();
        assert!(nf.iter().all(|n| *n == [0.0; 3]));
    }

    #[test]
    fn depth_to_mm_matches_ffb6d_rounding() {
        let mut d = DepthMap::new(5, 1);
        // YCB raw values 7999, 8000, 12345 (0.1 mm), then invalid ones.
        d.data =
            vec![7999.0f32 / 10000.0, 8000.0f32 / 10000.0, 12345.0f32 / 10000.0, 0.0, f32::NAN];
        assert_eq!(depth_to_mm_ffb6d(&d), vec![799, 800, 1234, 0, 0]);
        let mut mm = DepthMap::new(2, 1);
        mm.data = vec![0.799, 1.001];
        assert_eq!(depth_to_mm_ffb6d(&mm), vec![799, 1001]);
        // Invalid, tiny and saturating values; 65.5355 m is the last unsaturated step.
        let mut e = DepthMap::new(10, 1);
        e.data = vec![
            -1.0,
            -0.0,
            f32::INFINITY,
            f32::NEG_INFINITY,
            1e-30,
            0.00005,
            65.5349,
            65.5355,
            70.0,
            f32::MAX,
        ];
        assert_eq!(depth_to_mm_ffb6d(&e), vec![0, 0, 0, 0, 0, 0, 65534, 65535, 65535, 65535]);
    }

    #[test]
    fn depth_to_mm_equals_the_float_formula() {
        // The integer rounding against `floor(round(z·10⁴) / 10)` in f64, on every
        // YCB-Video raw value (0.1 mm steps) and on random depths incl. halves.
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut d = DepthMap::new(70_000 + 4000, 1);
        for (i, z) in d.data.iter_mut().enumerate() {
            *z = if i < 70_000 {
                i as f32 / 10000.0
            } else if i % 2 == 0 {
                (rng.random_range(0..700_000) as f32 * 2.0 + 1.0) / 20000.0
            } else {
                rng.random_range(0.0..80.0f32)
            };
        }
        let want: Vec<u16> = d
            .data
            .iter()
            .map(|&z| {
                if DepthMap::is_valid_value(z) {
                    ((z as f64 * 10000.0).round() / 10.0).floor().min(65535.0) as u16
                } else {
                    0
                }
            })
            .collect();
        assert_eq!(depth_to_mm_ffb6d(&d), want);
        // Every copy of the row kernel (the rayon workers above run the best one).
        crate::simd::for_each_supported(|level| {
            let mut mm = vec![0u16; d.data.len()];
            depth_to_mm_row(&d.data, &mut mm);
            assert!(mm == want, "level {level}");
        });
    }

    #[test]
    fn size_errors() {
        let p = NormalSpeedParams::default();
        assert!(normalspeed_raw(&[0u16; 10], 4, 3, 1.0, 1.0, &p).is_err());
        let kk = k(8, 8);
        let d = DepthMap::new(8, 7);
        assert!(normal_map_ffb6d(&d, &kk, &p).is_err());
        let d = DepthMap::new(8, 8);
        assert!(matches!(
            normals_at_ffb6d(&d, &kk, &p, &[64]),
            Err(SampleError::CandidateOutOfRange { .. })
        ));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn median9_is_the_sorted_middle(v in proptest::array::uniform9(-10.0f32..10.0)) {
            let mut s = v;
            s.sort_by(f32::total_cmp);
            prop_assert_eq!(median9(v), s[4]);
        }

        #[test]
        fn raw_block_equals_raw_at(
            seed in 0u64..10_000,
            r in 1usize..7,
            diff in 0i64..120,
            dist in 0i64..70_000,
            into in proptest::bool::ANY,
        ) {
            use rand::{Rng, SeedableRng};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let (w, h) = (2 * r + 12, 2 * r + 9);
            // Smooth depth with noise, steps, holes and far values (mm).
            let base = rng.random_range(300..3000) as i64;
            let d: Vec<u16> = (0..w * h)
                .map(|i| {
                    let (u, v) = ((i % w) as i64, (i / w) as i64);
                    match rng.random_range(0..20) {
                        0 => 0,
                        1 => rng.random_range(0..=u16::MAX),
                        2 => (base + 400).min(65535) as u16,
                        _ => (base + 3 * u - 2 * v + rng.random_range(-8..9)).clamp(0, 65535) as u16,
                    }
                })
                .collect();
            let p = NormalSpeedParams {
                kernel_size: r,
                distance_threshold_mm: dist,
                difference_threshold_mm: diff,
                point_into_face: into,
            };
            prop_assume!(block_fits_i32(&p));
            let (fx, fy) = (rng.random_range(100.0..2000.0f32), rng.random_range(100.0..2000.0f32));
            // Every copy this CPU can run.
            for level in crate::simd::SimdLevel::supported() {
                for v in r + 1..h - r - 2 {
                    for u in r + 1..w - r - 2 {
                        crate::simd::set_thread_cap(Some(level));
                        let b = raw_block(&d, w, u, v, fx, fy, &p);
                        crate::simd::set_thread_cap(None);
                        for (l, got) in b.iter().enumerate() {
                            let want = raw_at(&d, w, u + l % 3 - 1, v + l / 3 - 1, fx, fy, &p);
                            prop_assert_eq!(got.map(f32::to_bits), want.map(f32::to_bits),
                                "({}, {}) lane {} level {}", u, v, l, level);
                        }
                    }
                }
            }
        }

        #[test]
        fn normals_at_equal_the_full_map(seed in 0u64..1000) {
            use rand::{Rng, SeedableRng};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let kk = k(30, 24);
            let mut d = plane(&kk, 0.9, 0.2, 0.1);
            for z in d.data.iter_mut() {
                if rng.random::<f32>() < 0.1 { *z = 0.0 } else { *z += rng.random_range(0.0..0.03) }
            }
            let p = NormalSpeedParams::default();
            let full = normal_map_ffb6d(&d, &kk, &p).unwrap();
            let pix: Vec<u32> = (0..720).step_by(7).collect();
            let at = normals_at_ffb6d(&d, &kk, &p, &pix).unwrap();
            for (i, &q) in pix.iter().enumerate() {
                prop_assert_eq!(at[i], full[q as usize]);
            }
        }
    }
}
