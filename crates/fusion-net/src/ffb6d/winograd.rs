//! Winograd F(2×2, 3×3) forward of the stride-1, padding-1 3×3 convolutions (f32).
//!
//! Each 2×2 output tile comes from a 4×4 input patch d: Y = Aᵀ[(G g Gᵀ) ⊙ (Bᵀ d B)]A
//! (Lavin & Gray, 2016). Summed over input channels, the 16 element-wise products
//! become 16 GEMMs `U_ξ [O × C] · V_ξ [C × T]` (T = tiles of the whole batch): 16 · O · C
//! · T multiply-adds against direct convolution's 9 · O · C · 4T, i.e. 2.25× fewer,
//! plus transforms linear in C · T and O · T. ResNet34's 3×3 convolutions are most of
//! FFB6D's forward, and their GEMMs the part where the `gemm` crate trails oneDNN on
//! AVX2 (docs/results.md).
//!
//! **Off by default** (`DKSPOSE_WINOGRAD=1` turns it on): measured on the 2-core AVX2
//! EPYC (`net_profile conv3x3`, docs/results.md) it is not faster than the direct
//! GEMMs at FFB6D's shapes — its 16 GEMMs are small (e.g. 64 × 64 × 600) and run far
//! below the direct path's 50–70 GMAC/s, and the transforms cost a third of the time.
//! Kept, tested, as the measured alternative.
//!
//! Only the forward changes: the backward of [`super::conv`] does not depend on how
//! the output was computed. Only f32: its rounding differs from the direct sum (tested
//! to ≤ 1e-5 relative), and the f64 path stays the one whose parity with PyTorch is
//! recorded to 1e-12.
//!
//! Layouts (row-major): x `[B, C, H, W]`, w `[O, C, 3, 3]`, output `[B, O, H, W]`;
//! U `[O, 16, C]`, V `[C, 16, T]`, M `[O, 16, T]` (tile t = (b · th + ty) · tw + tx
//! with th = ⌈H/2⌉, tw = ⌈W/2⌉), so that each transform runs in parallel over whole
//! contiguous chunks and every GEMM reads and writes strided views of them.

use candle_core::{DType, Result, WithDType};
use rayon::prelude::*;

use super::gemm::{gemm_into, Mat};

/// Output channels × input channels below which the transforms outweigh any GEMM
/// saving.
const MIN_OC: usize = 64 * 64;

/// Whether [`conv3x3_fwd`] serves a convolution of `c → o` channels with kernel `k`,
/// padding `pad` and `stride` in type `T`: when switched on, f32, 3×3, stride 1,
/// padding 1, and enough channels for the GEMMs to outweigh the transforms.
pub(super) fn applies<T: WithDType>(
    c: usize,
    o: usize,
    k: usize,
    pad: usize,
    stride: usize,
) -> bool {
    T::DTYPE == DType::F32 && k == 3 && pad == 1 && stride == 1 && c * o >= MIN_OC && enabled()
}

/// `DKSPOSE_WINOGRAD=1` turns the Winograd path on (read once per process).
fn enabled() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("DKSPOSE_WINOGRAD").is_ok_and(|v| v == "1"))
}

/// U = G g Gᵀ for every (o, c): `[O, 16, C]`.
fn weight_transform<T: WithDType>(w: &[T], o: usize, c: usize) -> Vec<T> {
    let half = T::from_f64(0.5);
    let mut u = vec![T::zero(); o * 16 * c];
    u.par_chunks_mut(16 * c).enumerate().for_each(|(oi, uo)| {
        for ci in 0..c {
            let g = &w[(oi * c + ci) * 9..(oi * c + ci) * 9 + 9];
            // t = G g (4×3), G = [[1,0,0],[½,½,½],[½,−½,½],[0,0,1]].
            let mut t = [[T::zero(); 3]; 4];
            for j in 0..3 {
                let (g0, g1, g2) = (g[j], g[3 + j], g[6 + j]);
                t[0][j] = g0;
                t[1][j] = (g0 + g1 + g2) * half;
                t[2][j] = (g0 - g1 + g2) * half;
                t[3][j] = g2;
            }
            // u = t Gᵀ (4×4).
            for (i, ti) in t.iter().enumerate() {
                let (a, b, cc) = (ti[0], ti[1], ti[2]);
                let row = [a, (a + b + cc) * half, (a - b + cc) * half, cc];
                for (j, v) in row.into_iter().enumerate() {
                    uo[(i * 4 + j) * c + ci] = v;
                }
            }
        }
    });
    u
}

/// V = Bᵀ d B for every (c, tile): `[C, 16, T]`; d is the 4×4 patch at rows
/// 2ty − 1 .. 2ty + 3 and columns 2tx − 1 .. 2tx + 3, zero outside the image.
fn input_transform<T: WithDType>(x: &[T], (b, c, h, w): (usize, usize, usize, usize)) -> Vec<T> {
    let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
    let nt = b * th * tw;
    // A zero-bordered copy of one plane, (2·th + 2) × (2·tw + 2): every patch in range.
    let (ph, pw) = (2 * th + 2, 2 * tw + 2);
    let mut v = vec![T::zero(); c * 16 * nt];
    v.par_chunks_mut(16 * nt).enumerate().for_each(|(ci, vc)| {
        let mut p = vec![T::zero(); ph * pw];
        for bi in 0..b {
            let plane = &x[(bi * c + ci) * h * w..(bi * c + ci + 1) * h * w];
            for (iy, row) in plane.chunks_exact(w).enumerate() {
                p[(iy + 1) * pw + 1..(iy + 1) * pw + 1 + w].copy_from_slice(row);
            }
            for ty in 0..th {
                let r = &p[2 * ty * pw..(2 * ty + 4) * pw];
                let (r0, r1, r2, r3) = (&r[..pw], &r[pw..2 * pw], &r[2 * pw..3 * pw], &r[3 * pw..]);
                for tx in 0..tw {
                    let tile = (bi * th + ty) * tw + tx;
                    let s = 2 * tx;
                    // t = Bᵀ d, Bᵀ = [[1,0,−1,0],[0,1,1,0],[0,−1,1,0],[0,1,0,−1]];
                    // then v = t B, the same combination of t's columns.
                    let col = |j: usize| {
                        let (d0, d1, d2, d3) = (r0[s + j], r1[s + j], r2[s + j], r3[s + j]);
                        [d0 - d2, d1 + d2, d2 - d1, d1 - d3]
                    };
                    let (c0, c1, c2, c3) = (col(0), col(1), col(2), col(3));
                    for i in 0..4 {
                        let base = i * 4 * nt + tile;
                        vc[base] = c0[i] - c2[i];
                        vc[base + nt] = c1[i] + c2[i];
                        vc[base + 2 * nt] = c2[i] - c1[i];
                        vc[base + 3 * nt] = c1[i] - c3[i];
                    }
                }
            }
        }
    });
    v
}

/// The 3×3, stride-1, padding-1 convolution of `x` `[B, C, H, W]` with `w` `[O, C, 3,
/// 3]` (+ `bias` `[O]`) by Winograd F(2×2, 3×3): `[B, O, H, W]`.
pub(super) fn conv3x3_fwd<T: WithDType>(
    x: &[T],
    w: &[T],
    bias: Option<&[T]>,
    (b, c, h, wd): (usize, usize, usize, usize),
    o: usize,
) -> Result<Vec<T>> {
    if x.len() != b * c * h * wd || w.len() != o * c * 9 || bias.is_some_and(|v| v.len() != o) {
        candle_core::bail!("winograd: buffers do not match [{b}, {c}, {h}, {wd}] → {o}");
    }
    let (th, tw) = (h.div_ceil(2), wd.div_ceil(2));
    let nt = b * th * tw;
    let p = super::prof::scope("op.conv.fwd.winograd.transform");
    let u = weight_transform(w, o, c);
    let v = input_transform(x, (b, c, h, wd));
    drop(p);
    let p = super::prof::scope("op.conv.fwd.gemm");
    let mut m = vec![T::zero(); o * 16 * nt];
    for xi in 0..16 {
        let ux = Mat::rows(&u[xi * c..], o, c, 16 * c)?;
        let vx = Mat::rows(&v[xi * nt..], c, nt, 16 * nt)?;
        gemm_into(&mut m[xi * nt..], 16 * nt, ux, vx, false)?;
    }
    drop(p);
    let _p = super::prof::scope("op.conv.fwd.winograd.transform");
    // Y = Aᵀ M A per (b, o) plane, Aᵀ = [[1,1,1,0],[0,1,−1,−1]].
    let mut y = vec![T::zero(); b * o * h * wd];
    y.par_chunks_mut(h * wd).enumerate().for_each(|(bo, plane)| {
        let (bi, oi) = (bo / o, bo % o);
        let mo = &m[oi * 16 * nt..(oi + 1) * 16 * nt];
        let b0 = bias.map_or(T::zero(), |v| v[oi]);
        for ty in 0..th {
            for tx in 0..tw {
                let tile = (bi * th + ty) * tw + tx;
                let e = |i: usize, j: usize| mo[(i * 4 + j) * nt + tile];
                let mut s = [[T::zero(); 4]; 2];
                for j in 0..4 {
                    s[0][j] = e(0, j) + e(1, j) + e(2, j);
                    s[1][j] = e(1, j) - e(2, j) - e(3, j);
                }
                for (i, r) in s.iter().enumerate() {
                    let oy = 2 * ty + i;
                    if oy >= h {
                        continue;
                    }
                    let out = [r[0] + r[1] + r[2], r[1] - r[2] - r[3]];
                    for (j, val) in out.into_iter().enumerate() {
                        let ox = 2 * tx + j;
                        if ox < wd {
                            plane[oy * wd + ox] = val + b0;
                        }
                    }
                }
            }
        }
    });
    Ok(y)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct 3×3 convolution, padding 1, in f64.
    fn direct(
        x: &[f32],
        w: &[f32],
        bias: Option<&[f32]>,
        dims: (usize, usize, usize, usize),
        o: usize,
    ) -> Vec<f64> {
        let (b, c, h, wd) = dims;
        let mut y = vec![0f64; b * o * h * wd];
        for bi in 0..b {
            for oi in 0..o {
                for oy in 0..h {
                    for ox in 0..wd {
                        let mut s = bias.map_or(0.0, |v| v[oi] as f64);
                        for ci in 0..c {
                            for ky in 0..3 {
                                for kx in 0..3 {
                                    let (iy, ix) = (oy + ky, ox + kx);
                                    if iy == 0 || ix == 0 || iy > h || ix > wd {
                                        continue;
                                    }
                                    let xv = x[((bi * c + ci) * h + iy - 1) * wd + ix - 1] as f64;
                                    s += xv * w[((oi * c + ci) * 3 + ky) * 3 + kx] as f64;
                                }
                            }
                        }
                        y[((bi * o + oi) * h + oy) * wd + ox] = s;
                    }
                }
            }
        }
        y
    }

    #[test]
    fn winograd_equals_the_direct_convolution_for_odd_and_even_sizes() {
        for &(b, c, h, wd, o, with_bias) in &[
            (1, 1, 2, 2, 1, false),
            (2, 3, 5, 7, 4, true),
            (1, 8, 6, 4, 5, false),
            (3, 5, 1, 9, 2, true),
            (2, 16, 11, 10, 12, true),
        ] {
            let f =
                |n: usize, a: f32| -> Vec<f32> { (0..n).map(|i| (i as f32 * a).sin()).collect() };
            let x = f(b * c * h * wd, 0.37);
            let w = f(o * c * 9, 0.71);
            let bias = f(o, 1.3);
            let bias = with_bias.then_some(bias.as_slice());
            let got = conv3x3_fwd(&x, &w, bias, (b, c, h, wd), o).unwrap();
            let want = direct(&x, &w, bias, (b, c, h, wd), o);
            assert_eq!(got.len(), want.len());
            let scale = want.iter().fold(1f64, |m, v| m.max(v.abs()));
            for (i, (g, d)) in got.iter().zip(&want).enumerate() {
                assert!(
                    ((*g as f64) - d).abs() <= 1e-5 * scale,
                    "({b},{c},{h},{wd})→{o} at {i}: {g} vs {d}"
                );
            }
        }
    }

    #[test]
    fn mismatched_buffers_are_an_error_and_only_f32_3x3_qualifies() {
        assert!(conv3x3_fwd(&[0f32; 3], &[0f32; 9], None, (1, 1, 2, 2), 1).is_err());
        assert!(conv3x3_fwd(&[0f32; 4], &[0f32; 9], Some(&[0f32; 2]), (1, 1, 2, 2), 1).is_err());
        assert!(!applies::<f64>(64, 64, 3, 1, 1));
        assert!(!applies::<f32>(64, 64, 3, 1, 2));
        assert!(!applies::<f32>(64, 64, 1, 0, 1));
        assert!(!applies::<f32>(3, 64, 3, 1, 1));
    }
}
