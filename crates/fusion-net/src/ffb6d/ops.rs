//! Exact, differentiable building blocks of FFB6D that candle 0.11 lacks or gets wrong,
//! composed from candle ops whose backward is exact (see `../shared/docs/candle-notes.md`).
//!
//! * bilinear resizing (both `align_corners` conventions) and adaptive average pooling as
//!   two matmuls with fixed interpolation / pooling matrices (candle has no bilinear
//!   backward and no adaptive pooling);
//! * the ResNet stem's padded 3×3/2 max pool as a max over 9 strided views with a single
//!   winner per window (candle's `max_pool2d` has no padding, and its `max` backward
//!   gives the gradient to every tied element; PyTorch gives it to the first);
//! * a stride-2 convolution as a stride-1 convolution followed by row/column selection
//!   where candle's stride-2 backward is wrong (height and width of different parity);
//! * gathers over points as `index_select` (backward `index_add`; candle's `scatter_add`
//!   backward is wrong).
//!
//! All tensors are NCHW images `[B, C, H, W]` or channel-major point features
//! `[B, C, N]` / `[B, C, N, K]`, as in PyTorch.

use candle_core::{DType, Device, Result, Tensor, D};

/// Interpolation matrix `[out, in]` of PyTorch's 1-D linear resampling.
///
/// `align_corners = false`: source `max(0, (o + 0.5)·in/out − 0.5)`; `true`:
/// `o·(in − 1)/(out − 1)`. Each row has the two weights `1 − λ`, `λ` at `floor(src)` and
/// `min(floor(src) + 1, in − 1)`.
pub fn linear_resize_matrix(n_in: usize, n_out: usize, align_corners: bool) -> Vec<f64> {
    let mut m = vec![0.0; n_out * n_in];
    for o in 0..n_out {
        let src = if align_corners {
            if n_out > 1 {
                o as f64 * (n_in as f64 - 1.0) / (n_out as f64 - 1.0)
            } else {
                0.0
            }
        } else {
            let scale = n_in as f64 / n_out as f64;
            ((o as f64 + 0.5) * scale - 0.5).max(0.0)
        };
        let i0 = (src.floor() as usize).min(n_in - 1);
        let i1 = (i0 + 1).min(n_in - 1);
        let l1 = src - i0 as f64;
        let l0 = 1.0 - l1;
        m[o * n_in + i0] += l0;
        m[o * n_in + i1] += l1;
    }
    m
}

/// Averaging matrix `[out, in]` of PyTorch's adaptive average pooling: bin `o` covers
/// `floor(o·in/out) .. ceil((o+1)·in/out)`.
pub fn adaptive_pool_matrix(n_in: usize, n_out: usize) -> Vec<f64> {
    let mut m = vec![0.0; n_out * n_in];
    for o in 0..n_out {
        let start = (o * n_in) / n_out;
        let end = ((o + 1) * n_in).div_ceil(n_out);
        let w = 1.0 / (end - start) as f64;
        for i in start..end {
            m[o * n_in + i] = w;
        }
    }
    m
}

fn mat(v: Vec<f64>, rows: usize, cols: usize, dtype: DType, dev: &Device) -> Result<Tensor> {
    Tensor::from_vec(v, (rows, cols), dev)?.to_dtype(dtype)
}

/// Applies `A_h · X · A_wᵀ` per image and channel: `x` `[B, C, H, W]`, `ah` `[Ho, H]`,
/// `aw` `[Wo, W]` → `[B, C, Ho, Wo]`.
fn separable(x: &Tensor, ah: &Tensor, aw: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let (ho, _) = ah.dims2()?;
    let (wo, _) = aw.dims2()?;
    // rows: [B·C·H, W] × [W, Wo]
    let y = x.reshape((b * c * h, w))?.matmul(&aw.t()?)?;
    // [B·C, H, Wo] → per (b, c): [Ho, H] × [H, Wo]
    let y = y.reshape((b * c, h, wo))?;
    let y = ah.unsqueeze(0)?.broadcast_as((b * c, ho, h))?.contiguous()?.matmul(&y)?;
    y.reshape((b, c, ho, wo))
}

/// Bilinear resize of `x` `[B, C, H, W]` to `[B, C, ho, wo]` (PyTorch's
/// `F.interpolate(mode="bilinear", align_corners=…)` with an explicit size, or with
/// scale factor 2 and `align_corners=True`). Exact backward.
pub fn bilinear(x: &Tensor, ho: usize, wo: usize, align_corners: bool) -> Result<Tensor> {
    let _p = super::prof::scope("op.bilinear");
    let (_, _, h, w) = x.dims4()?;
    let ah = mat(linear_resize_matrix(h, ho, align_corners), ho, h, x.dtype(), x.device())?;
    let aw = mat(linear_resize_matrix(w, wo, align_corners), wo, w, x.dtype(), x.device())?;
    separable(x, &ah, &aw)
}

/// Adaptive average pooling of `x` `[B, C, H, W]` to `[B, C, s, s]`. Exact backward.
pub fn adaptive_avg_pool(x: &Tensor, s: usize) -> Result<Tensor> {
    let _p = super::prof::scope("op.adaptive_pool");
    let (_, _, h, w) = x.dims4()?;
    let ah = mat(adaptive_pool_matrix(h, s), s, h, x.dtype(), x.device())?;
    let aw = mat(adaptive_pool_matrix(w, s), s, w, x.dtype(), x.device())?;
    separable(x, &ah, &aw)
}

/// Maximum over `dim` keeping it (size 1), the gradient going to the **first** maximal
/// element only, as PyTorch's `max(dim)` and max pooling do.
pub fn max_first_keepdim(x: &Tensor, dim: usize) -> Result<Tensor> {
    let idx = x.detach().argmax_keepdim(dim)?;
    x.gather(&idx, dim)
}

fn strided_index(start: usize, count: usize, step: usize, dev: &Device) -> Result<Tensor> {
    let v: Vec<u32> = (0..count).map(|i| (start + i * step) as u32).collect();
    Tensor::from_vec(v, count, dev)
}

/// Selects every `step`-th row and column starting at 0: `[B, C, H, W]` →
/// `[B, C, ceil(H/step), ceil(W/step)]`.
pub fn subsample(x: &Tensor, step: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let ri = strided_index(0, h.div_ceil(step), step, x.device())?;
    let ci = strided_index(0, w.div_ceil(step), step, x.device())?;
    x.index_select(&ri, 2)?.index_select(&ci, 3)
}

/// 3×3 / stride 2 / padding 1 max pooling of a **non-negative** map `x` `[B, C, H, W]`
/// (the ResNet stem follows a ReLU, so zero padding equals PyTorch's −∞ padding).
/// Ties go to the first element of the window in raster order, as in PyTorch.
pub fn maxpool3x3s2p1_nonneg(x: &Tensor) -> Result<Tensor> {
    let _p = super::prof::scope("op.maxpool");
    let (_, _, h, w) = x.dims4()?;
    let ho = (h + 2 - 3) / 2 + 1;
    let wo = (w + 2 - 3) / 2 + 1;
    let xp = x.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?;
    let mut views = Vec::with_capacity(9);
    for dy in 0..3 {
        let rows = xp.index_select(&strided_index(dy, ho, 2, x.device())?, 2)?;
        for dx in 0..3 {
            views.push(rows.index_select(&strided_index(dx, wo, 2, x.device())?, 3)?);
        }
    }
    let st = Tensor::stack(&views, 2)?; // [B, C, 9, Ho, Wo]
    max_first_keepdim(&st, 2)?.squeeze(2)
}

/// Softmax over the last dimension (max subtracted without gradient: exact).
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    let m = x.detach().max_keepdim(D::Minus1)?;
    let e = x.broadcast_sub(&m)?.exp()?;
    e.broadcast_div(&e.sum_keepdim(D::Minus1)?)
}

/// Log-softmax over `dim`: `x − max − log Σ exp(x − max)`.
pub fn log_softmax(x: &Tensor, dim: usize) -> Result<Tensor> {
    let m = x.detach().max_keepdim(dim)?;
    let s = x.broadcast_sub(&m)?;
    let lse = s.exp()?.sum_keepdim(dim)?.log()?;
    s.broadcast_sub(&lse)
}

/// LeakyReLU with slope `a` for x < 0 (one fused op, exact gradient 1 / `a`).
pub fn leaky_relu(x: &Tensor, a: f64) -> Result<Tensor> {
    super::fused::leaky_relu(x, a)
}

/// ReLU whose gradient at exactly 0 is 0 (PyTorch), not 1 (candle's `relu`).
pub fn relu(x: &Tensor) -> Result<Tensor> {
    super::fused::relu(x)
}

/// PReLU with one learned slope `a` (shape `[1]`): `x` for x > 0, `a·x` otherwise.
pub fn prelu(x: &Tensor, a: &Tensor) -> Result<Tensor> {
    super::fused::prelu(x, a)
}

/// Gathers point or pixel features: `x` `[B, C, S]`, `idx` `[B, M, K]` (I64, values in
/// `0..S`) → `[B, M, K, C]`. One `index_select` on the flattened batch.
pub fn gather_points(x: &Tensor, idx: &Tensor) -> Result<Tensor> {
    let (b, c, s) = x.dims3()?;
    let (bi, m, k) = idx.dims3()?;
    if bi != b {
        candle_core::bail!("gather: batch {b} of the features vs {bi} of the indices");
    }
    let flat = x.transpose(1, 2)?.contiguous()?.reshape((b * s, c))?;
    let off: Vec<i64> = (0..b).map(|i| (i * s) as i64).collect();
    let off = Tensor::from_vec(off, (b, 1, 1), x.device())?;
    let g = idx.to_dtype(DType::I64)?.broadcast_add(&off)?.flatten_all()?;
    flat.index_select(&g, 0)?.reshape((b, m, k, c))
}

/// FFB6D's `random_sample`: gather with `K` indices then max over them (first maximum
/// gets the gradient). `x` `[B, C, S]`, `idx` `[B, M, K]` → `[B, C, M]`.
pub fn pool_max(x: &Tensor, idx: &Tensor) -> Result<Tensor> {
    let _p = super::prof::scope("op.gather_max");
    let g = gather_points(x, idx)?; // [B, M, K, C]
    max_first_keepdim(&g, 2)?.squeeze(2)?.transpose(1, 2)?.contiguous()
}

/// FFB6D's `nearest_interpolation`: `x` `[B, C, S]`, `idx` `[B, M, 1]` → `[B, C, M]`.
pub fn gather_nearest(x: &Tensor, idx: &Tensor) -> Result<Tensor> {
    let _p = super::prof::scope("op.gather_nearest");
    let g = gather_points(x, idx)?; // [B, M, 1, C]
    g.squeeze(2)?.transpose(1, 2)?.contiguous()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(v: Vec<f64>, s: &[usize]) -> Tensor {
        Tensor::from_vec(v, s, &Device::Cpu).unwrap()
    }

    #[test]
    fn resize_matrix_rows_sum_to_one() {
        for &(i, o, ac) in &[(6usize, 15usize, false), (1, 20, false), (15, 30, true), (3, 7, true)]
        {
            let m = linear_resize_matrix(i, o, ac);
            for r in 0..o {
                let s: f64 = m[r * i..(r + 1) * i].iter().sum();
                assert!((s - 1.0).abs() < 1e-12, "{i}->{o} row {r}: {s}");
            }
        }
        // align_corners=True keeps the end points
        let m = linear_resize_matrix(4, 7, true);
        assert_eq!(m[0], 1.0);
        assert_eq!(m[6 * 4 + 3], 1.0);
    }

    #[test]
    fn adaptive_pool_bins_match_pytorch_edges() {
        // 15 → 6: bins [0,3),[2,5),[5,8),[7,10),[10,13),[12,15)
        let m = adaptive_pool_matrix(15, 6);
        let nz = |r: usize| (0..15).filter(|&i| m[r * 15 + i] > 0.0).collect::<Vec<_>>();
        assert_eq!(nz(1), vec![2, 3, 4]);
        assert_eq!(nz(5), vec![12, 13, 14]);
    }

    #[test]
    fn maxpool_matches_brute_force_and_first_tie_wins() {
        let (h, w) = (5usize, 6usize);
        let v: Vec<f64> = (0..h * w).map(|i| ((i * 7) % 5) as f64).collect();
        let x = t(v.clone(), &[1, 1, h, w]);
        let y = maxpool3x3s2p1_nonneg(&x).unwrap();
        let (ho, wo) = (3, 3);
        let yv = y.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        for oy in 0..ho {
            for ox in 0..wo {
                let mut m = f64::MIN;
                for dy in 0..3 {
                    for dx in 0..3 {
                        let (iy, ix) = (2 * oy + dy, 2 * ox + dx);
                        if iy >= 1 && iy <= h && ix >= 1 && ix <= w {
                            m = m.max(v[(iy - 1) * w + ix - 1]);
                        }
                    }
                }
                assert_eq!(yv[oy * wo + ox], m);
            }
        }
        // gradient goes to exactly one element per window
        let var = candle_core::Var::from_tensor(&t(vec![1.0; 4], &[1, 1, 2, 2])).unwrap();
        let y = maxpool3x3s2p1_nonneg(var.as_tensor()).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        let gv = g.get(&var).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        assert_eq!(gv, vec![1.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn bilinear_and_pool_gradients_match_finite_differences() {
        let v: Vec<f64> = (0..2 * 3 * 4).map(|i| ((i as f64) * 0.37).sin()).collect();
        let w: Vec<f64> = (0..2 * 5 * 7).map(|i| ((i as f64) * 0.11).cos()).collect();
        let wt = t(w, &[1, 2, 5, 7]);
        let f = |x: &Tensor| -> f64 {
            let a = bilinear(x, 5, 7, false).unwrap();
            let b = bilinear(&adaptive_avg_pool(x, 2).unwrap(), 5, 7, true).unwrap();
            a.add(&b).unwrap().mul(&wt).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
        };
        let var = candle_core::Var::from_tensor(&t(v.clone(), &[1, 2, 3, 4])).unwrap();
        let a = bilinear(var.as_tensor(), 5, 7, false).unwrap();
        let b = bilinear(&adaptive_avg_pool(var.as_tensor(), 2).unwrap(), 5, 7, true).unwrap();
        let loss = a.add(&b).unwrap().mul(&wt).unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        let gv = g.get(&var).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let eps = 1e-6;
        for i in 0..v.len() {
            let mut p = v.clone();
            p[i] += eps;
            let mut m = v.clone();
            m[i] -= eps;
            let fd = (f(&t(p, &[1, 2, 3, 4])) - f(&t(m, &[1, 2, 3, 4]))) / (2.0 * eps);
            assert!((fd - gv[i]).abs() < 1e-7, "elem {i}: fd {fd} vs {}", gv[i]);
        }
    }

    #[test]
    fn pool_max_picks_first_and_gathers_per_batch() {
        // B=2, C=1, S=3
        let x = t(vec![1.0, 5.0, 5.0, 2.0, 0.0, 7.0], &[2, 1, 3]);
        let idx = Tensor::from_vec(vec![1i64, 2, 0, 1], (2, 1, 2), &Device::Cpu).unwrap();
        let var = candle_core::Var::from_tensor(&x).unwrap();
        let y = pool_max(var.as_tensor(), &idx).unwrap();
        assert_eq!(y.flatten_all().unwrap().to_vec1::<f64>().unwrap(), vec![5.0, 2.0]);
        let g = y.sum_all().unwrap().backward().unwrap();
        let gv = g.get(&var).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        assert_eq!(gv, vec![0.0, 1.0, 0.0, 1.0, 0.0, 0.0]);
    }
}
