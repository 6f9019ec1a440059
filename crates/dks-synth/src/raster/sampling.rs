//! Texture sampling and libm-free numeric helpers: bilinear texture lookup,
//! `frac` / `floor`, and the lattice hash and value noise.

use dks_geom::Rgb8;

/// Bilinear sample of `tex` at OBJ-convention `(u, v)` (origin bottom-left, wrapping),
/// texel centres at `((i + 0.5)/W, 1 − (j + 0.5)/H)`. Returns 0–255 floats.
#[inline]
pub(super) fn sample_bilinear(tex: &Rgb8, u: f64, v: f64) -> [f64; 3] {
    let (w, h) = (tex.width as i64, tex.height as i64);
    if w == 0 || h == 0 || tex.data.len() < (w * h * 3) as usize {
        return [255.0; 3];
    }
    if !(u.is_finite() && v.is_finite()) {
        return [255.0; 3];
    }
    // Wrap first (exact for any finite value), so that the texel index below stays
    // in range even for UVs far outside [0, 1] (|u·W| ≥ 2⁶³ would overflow it).
    let x = frac(u) * w as f64 - 0.5;
    let y = (1.0 - frac(v)) * h as f64 - 0.5;
    let (xf, yf) = (floor_i64(x), floor_i64(y));
    let (fx, fy) = (x - xf as f64, y - yf as f64);
    // xf ∈ [-1, w − 1] (and likewise yf), so wrapping is a comparison, not a
    // division.
    let wrap = |i: i64, n: i64| {
        if i < 0 {
            (i + n) as usize
        } else if i >= n {
            (i - n) as usize
        } else {
            i as usize
        }
    };
    let x0 = wrap(xf, w);
    let x1 = wrap(xf + 1, w);
    let y0 = wrap(yf, h);
    let y1 = wrap(yf + 1, h);
    let tw = tex.width;
    let px = |x: usize, y: usize| -> [f64; 3] {
        let i = 3 * (y * tw + x);
        [tex.data[i] as f64, tex.data[i + 1] as f64, tex.data[i + 2] as f64]
    };
    let (a, b, c, d) = (px(x0, y0), px(x1, y0), px(x0, y1), px(x1, y1));
    [0, 1, 2].map(|k| {
        let top = a[k] + (b[k] - a[k]) * fx;
        let bot = c[k] + (d[k] - c[k]) * fx;
        top + (bot - top) * fy
    })
}

/// `x.rem_euclid(1.0)` (in `[0, 1]`, bit for bit) without the libm `fmod` call: for
/// |x| < 2⁵² `x − ⌊x⌋` is the same exact value rounded once; larger finite values
/// are integers (→ 0).
#[inline]
pub(super) fn frac(x: f64) -> f64 {
    if x.abs() < 4_503_599_627_370_496.0 {
        x - floor_i64(x) as f64
    } else {
        x.rem_euclid(1.0)
    }
}

/// `x.floor() as i64` without a libm call (the baseline x86-64 target has no
/// rounding instruction); exact for |x| < 2⁶³.
#[inline]
pub(super) fn floor_i64(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x {
        i - 1
    } else {
        i
    }
}

/// Deterministic hash of an integer lattice point to [0, 1).
pub(super) fn hash01(x: i64, y: i64, seed: u32) -> f64 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (seed as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// A sum of [`value_noise`] octaves: Σ weight · value_noise(freq·x, freq·y, seed ^ salt)
/// over `octaves` = `(freq, weight, salt)`, in [0, Σ weight).
pub(super) fn fbm(x: f64, y: f64, seed: u32, octaves: &[(f64, f64, u32)]) -> f64 {
    octaves.iter().fold(0.0, |acc, &(f, w, salt)| acc + w * value_noise(x * f, y * f, seed ^ salt))
}

/// Smooth value noise in [0, 1) at `(x, y)` (lattice units).
pub(super) fn value_noise(x: f64, y: f64, seed: u32) -> f64 {
    let (xi, yi) = (floor_i64(x), floor_i64(y));
    let (fx, fy) = (x - xi as f64, y - yi as f64);
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (s(fx), s(fy));
    let a = hash01(xi, yi, seed);
    let b = hash01(xi + 1, yi, seed);
    let c = hash01(xi, yi + 1, seed);
    let d = hash01(xi + 1, yi + 1, seed);
    let top = a + (b - a) * sx;
    let bot = c + (d - c) * sx;
    top + (bot - top) * sy
}
