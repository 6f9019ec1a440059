//! A 2-D convolution as im2col + GEMM with a fast, exact backward (candle CPU backend).
//!
//! candle 0.11 computes the input gradient of `conv2d` with `conv_transpose2d`, a direct
//! (non-GEMM) loop several times slower than the forward, gets its output padding wrong
//! for stride 2 when the output height and width differ in parity
//! (`../shared/docs/candle-notes.md`, gap 4), and builds its tiled im2col column-wise.
//! [`conv2d`] is one custom op:
//!
//! * forward: row-wise im2col `X` `[C·k·k, B·Ho·Wo]` (contiguous row copies for
//!   stride 1), then one GEMM `W` `[O, C·k·k]` · `X`;
//! * backward: `dW = dY · Xᵀ` (im2col recomputed, not stored) and
//!   `dX = col2im(Wᵀ · dY)`, two GEMMs plus the exact adjoint scatter; any stride, any
//!   output parity.
//!
//! The GEMMs read and write the host buffers in place ([`super::gemm::gemm_into`],
//! one product per sample), so no operand is copied into a candle tensor and no result
//! is transposed. [`conv2d_bias`] adds an optional bias inside the same op.
//!
//! Shapes: `x` `[B, C, H, W]`, `w` `[O, C, k, k]` (square kernel, `p ≤ k − 1`),
//! output `[B, O, (H + 2p − k)/s + 1, (W + 2p − k)/s + 1]`; f32 or f64, CPU.

use candle_core::{Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

use super::gemm::{bias_filled, channel_sums, gemm_into, Grads, Mat};
use crate::host::{with_host, Float, FloatOp};

struct Conv2dOp {
    pad: usize,
    stride: usize,
}

/// Geometry of one convolution: input `[B, C, H, W]`, square kernel `k`, output `Ho × Wo`.
#[derive(Clone, Copy)]
struct Geo {
    b: usize,
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    pad: usize,
    stride: usize,
    ho: usize,
    wo: usize,
}

impl Geo {
    fn new(x: &[usize], k: usize, pad: usize, stride: usize) -> Result<Self> {
        let [b, c, h, w] = x else { candle_core::bail!("conv2d: input must be [B, C, H, W]") };
        let (b, c, h, w) = (*b, *c, *h, *w);
        if h + 2 * pad < k || w + 2 * pad < k {
            candle_core::bail!("conv2d: input {h}x{w} smaller than the {k}x{k} kernel");
        }
        let ho = (h + 2 * pad - k) / stride + 1;
        let wo = (w + 2 * pad - k) / stride + 1;
        Ok(Self { b, c, h, w, k, pad, stride, ho, wo })
    }

    /// For kernel offset `d` along an axis of input length `n` and output length `no`:
    /// the output range whose input index `o·s + d − p` lies inside `0..n`.
    fn valid(&self, d: usize, n: usize, no: usize) -> (usize, usize) {
        let (s, p) = (self.stride, self.pad);
        let lo = if d >= p { 0 } else { (p - d).div_ceil(s) };
        // o·s + d − p ≤ n − 1  ⇔  o ≤ (n − 1 + p − d) / s
        let hi = if n + p > d { ((n - 1 + p - d) / s + 1).min(no) } else { 0 };
        (lo, hi.max(lo))
    }
}

/// im2col: `x` `[B, C, H, W]` (contiguous) → columns `[C·k·k, B·Ho·Wo]`, row
/// `(c·k + ky)·k + kx`, column `(b·Ho + oy)·Wo + ox`, zero where the window leaves the
/// (zero-padded) image.
fn im2col<T: WithDType>(x: &[T], g: Geo) -> Vec<T> {
    let (kk, n_out) = (g.k * g.k, g.b * g.ho * g.wo);
    let mut col = vec![T::zero(); g.c * kk * n_out];
    col.par_chunks_mut(n_out).enumerate().for_each(|(r, row)| {
        let (c, ky, kx) = (r / kk, (r % kk) / g.k, r % g.k);
        let (y0, y1) = g.valid(ky, g.h, g.ho);
        let (x0, x1) = g.valid(kx, g.w, g.wo);
        for b in 0..g.b {
            let src = &x[(b * g.c + c) * g.h * g.w..(b * g.c + c + 1) * g.h * g.w];
            for oy in y0..y1 {
                let iy = oy * g.stride + ky - g.pad;
                let dst = &mut row[(b * g.ho + oy) * g.wo..(b * g.ho + oy + 1) * g.wo];
                let srow = &src[iy * g.w..(iy + 1) * g.w];
                if g.stride == 1 {
                    let ix0 = x0 + kx - g.pad;
                    dst[x0..x1].copy_from_slice(&srow[ix0..ix0 + (x1 - x0)]);
                } else {
                    for ox in x0..x1 {
                        dst[ox] = srow[ox * g.stride + kx - g.pad];
                    }
                }
            }
        }
    });
    col
}

/// col2im (adjoint of [`im2col`]): columns `[C·k·k, B·Ho·Wo]` → `[B, C, H, W]`, summing
/// the contributions of overlapping windows (in kernel-offset order per element).
fn col2im<T: WithDType>(col: &[T], g: Geo) -> Vec<T> {
    let n_out = g.b * g.ho * g.wo;
    let mut x = vec![T::zero(); g.b * g.c * g.h * g.w];
    // parallel over (b, c) planes; each plane gathers its k·k column rows
    x.par_chunks_mut(g.h * g.w).enumerate().for_each(|(bc, plane)| {
        let (b, c) = (bc / g.c, bc % g.c);
        for ky in 0..g.k {
            let (y0, y1) = g.valid(ky, g.h, g.ho);
            for kx in 0..g.k {
                let (x0, x1) = g.valid(kx, g.w, g.wo);
                let r = (c * g.k + ky) * g.k + kx;
                let row = &col[r * n_out..(r + 1) * n_out];
                for oy in y0..y1 {
                    let iy = oy * g.stride + ky - g.pad;
                    let src = &row[(b * g.ho + oy) * g.wo..(b * g.ho + oy + 1) * g.wo];
                    let prow = &mut plane[iy * g.w..(iy + 1) * g.w];
                    for ox in x0..x1 {
                        let ix = ox * g.stride + kx - g.pad;
                        prow[ix] += src[ox];
                    }
                }
            }
        }
    });
    x
}

/// `y` `[B, O, Ho·Wo]` (+)= `W`·columns, batch by batch: the columns of sample b are
/// `col[:, b·Ho·Wo .. (b+1)·Ho·Wo]` of `[C·k·k, B·Ho·Wo]`.
fn conv_gemm<T: WithDType>(
    y: &mut [T],
    w: &[T],
    col: &[T],
    g: Geo,
    o: usize,
    acc: bool,
) -> Result<()> {
    let (ckk, hw) = (g.c * g.k * g.k, g.ho * g.wo);
    let wm = Mat::rows(w, o, ckk, ckk)?;
    for (b, yb) in y.chunks_mut(o * hw).enumerate() {
        let cb = Mat::rows(&col[b * hw..], ckk, hw, g.b * hw)?;
        gemm_into(yb, hw, wm, cb, acc)?;
    }
    Ok(())
}

/// Forward: `[B, O, Ho, Wo]` elements of `conv(x, w) (+ bias)`.
fn conv_fwd<T: WithDType>(
    x: &[T],
    w: &[T],
    bias: Option<&[T]>,
    g: Geo,
    o: usize,
) -> Result<Vec<T>> {
    let p = super::prof::scope("op.conv.fwd.im2col");
    let col = im2col(x, g);
    drop(p);
    let _p = super::prof::scope("op.conv.fwd.gemm");
    let hw = g.ho * g.wo;
    let mut y = bias_filled(bias, g.b, o, hw);
    conv_gemm(&mut y, w, &col, g, o, bias.is_some())?;
    Ok(y)
}

/// Backward: `(dx, dw, dbias)` from the output gradient `gy` `[B, O, Ho·Wo]`; `dx`
/// only when `need_dx`, `dbias` only when `need_db`.
fn conv_bwd<T: WithDType>(
    x: &[T],
    w: &[T],
    gy: &[T],
    (g, o): (Geo, usize),
    need_dx: bool,
    need_db: bool,
) -> Result<Grads<T>> {
    let (ckk, hw, n_out) = (g.c * g.k * g.k, g.ho * g.wo, g.b * g.ho * g.wo);
    let p = super::prof::scope("op.conv.bwd.im2col");
    let col = im2col(x, g); // recomputed, not stored
    drop(p);
    let p = super::prof::scope("op.conv.bwd.gw");
    let mut dw = vec![T::zero(); o * ckk];
    for b in 0..g.b {
        let gyb = Mat::rows(&gy[b * o * hw..(b + 1) * o * hw], o, hw, hw)?;
        let cbt = Mat::rows(&col[b * hw..], ckk, hw, n_out)?.t();
        gemm_into(&mut dw, ckk, gyb, cbt, b > 0)?;
    }
    drop(p);
    let db = if need_db { Some(channel_sums(gy, g.b, o, hw)) } else { None };
    if !need_dx {
        return Ok((None, dw, db));
    }
    let p = super::prof::scope("op.conv.bwd.gcol");
    let mut gcol = col; // same shape: reuse the buffer, fully overwritten below
    let wt = Mat::rows(w, o, ckk, ckk)?.t();
    for b in 0..g.b {
        let gyb = Mat::rows(&gy[b * o * hw..(b + 1) * o * hw], o, hw, hw)?;
        gemm_into(&mut gcol[b * hw..], n_out, wt, gyb, false)?;
    }
    drop(p);
    let _p = super::prof::scope("op.conv.bwd.col2im");
    Ok((Some(col2im(&gcol, g)), dw, db))
}

/// Geometry and output shape of `x` `[B, C, H, W]` ⊛ `w` `[O, C, k, k]`.
fn conv_geo(lx: &[usize], lw: &[usize], pad: usize, stride: usize) -> Result<(Geo, usize, Shape)> {
    let [o, c, k, k2] = lw else { candle_core::bail!("conv2d: weight must be [O, C, k, k]") };
    let g = Geo::new(lx, *k, pad, stride)?;
    if k != k2 || *c != g.c {
        candle_core::bail!("conv2d: input {lx:?} and weight {lw:?} do not match");
    }
    Ok((g, *o, Shape::from((g.b, *o, g.ho, g.wo))))
}

/// The gradients of `conv(x, w) (+ bias)` as tensors. The input gradient is computed
/// only when `x` is tracked by autograd (not for the input image), the bias gradient
/// only with `bias`.
fn conv_grads(
    x: &Tensor,
    w: &Tensor,
    gy: &Tensor,
    (pad, stride): (usize, usize),
    bias: bool,
) -> Result<(Option<Tensor>, Tensor, Option<Tensor>)> {
    let _p = super::prof::scope("op.conv.bwd");
    let (g, o, _) = conv_geo(x.dims(), w.dims(), pad, stride)?;
    let (xd, wd, gy) = (x.detach().contiguous()?, w.detach().contiguous()?, gy.contiguous()?);
    let dev = x.device();
    let need_dx = x.track_op();
    with_host!("conv2d backward", [xd, wd, gy], |T| {
        let (dx, dw, db) = conv_bwd::<T>(xd, wd, gy, (g, o), need_dx, bias)?;
        Ok((
            dx.map(|v| Tensor::from_vec(v, x.dims(), dev)).transpose()?,
            Tensor::from_vec(dw, w.dims(), dev)?,
            db.map(|v| Tensor::from_vec(v, o, dev)).transpose()?,
        ))
    })
}

impl FloatOp<2> for Conv2dOp {
    const NAME: &'static str = "ffb6d-conv2d";

    fn fwd<T: WithDType>(
        &self,
        [x, w]: [&[T]; 2],
        [lx, lw]: [&Layout; 2],
    ) -> Result<(Vec<T>, Shape)> {
        let _p = super::prof::scope("op.conv.fwd");
        let (g, o, shape) = conv_geo(lx.dims(), lw.dims(), self.pad, self.stride)?;
        Ok((conv_fwd(x, w, None, g, o)?, shape))
    }

    fn bwd(&self, [x, w]: [&Tensor; 2], _y: &Tensor, gy: &Tensor) -> Result<[Option<Tensor>; 2]> {
        let (gx, gw, _) = conv_grads(x, w, gy, (self.pad, self.stride), false)?;
        Ok([gx, Some(gw)])
    }
}

impl FloatOp<3> for Conv2dOp {
    const NAME: &'static str = "ffb6d-conv2d-bias";

    fn fwd<T: WithDType>(
        &self,
        [x, w, b]: [&[T]; 3],
        [lx, lw, lb]: [&Layout; 3],
    ) -> Result<(Vec<T>, Shape)> {
        let _p = super::prof::scope("op.conv.fwd");
        let (g, o, shape) = conv_geo(lx.dims(), lw.dims(), self.pad, self.stride)?;
        if lb.dims() != [o] {
            candle_core::bail!("conv2d: bias {:?} for {o} outputs", lb.dims());
        }
        Ok((conv_fwd(x, w, Some(b), g, o)?, shape))
    }

    fn bwd(
        &self,
        [x, w, _]: [&Tensor; 3],
        _y: &Tensor,
        gy: &Tensor,
    ) -> Result<[Option<Tensor>; 3]> {
        let (gx, gw, gb) = conv_grads(x, w, gy, (self.pad, self.stride), true)?;
        Ok([gx, Some(gw), gb])
    }
}

/// `conv2d` of `x` `[B, C, H, W]` with a square kernel `w` `[O, C, k, k]`, zero padding
/// `pad ≤ k − 1`, stride `stride`, no bias (PyTorch's `F.conv2d`); forward and both
/// gradients as im2col + GEMM (see the module docs). Any stride and any output parity.
pub fn conv2d(x: &Tensor, w: &Tensor, pad: usize, stride: usize) -> Result<Tensor> {
    conv2d_bias(x, w, None, pad, stride)
}

/// [`conv2d`] plus a per-output-channel `bias` `[O]` (one op, its gradient the sum of
/// the output gradient over batch and pixels).
pub fn conv2d_bias(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    pad: usize,
    stride: usize,
) -> Result<Tensor> {
    let (_, _, k, k2) = w.dims4()?;
    if k != k2 || pad >= k || stride == 0 {
        candle_core::bail!("conv2d: kernel {k}x{k2}, padding {pad}, stride {stride} unsupported");
    }
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    match bias {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, Float(Conv2dOp { pad, stride })),
        None => x.apply_op2(&w, Float(Conv2dOp { pad, stride })),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    fn seq(n: usize, a: f64) -> Vec<f64> {
        (0..n).map(|i| ((i as f64) * a).sin()).collect()
    }

    /// Forward equals candle's conv2d; gradients equal candle's native backward where
    /// that is right (same output parity) and central finite differences everywhere.
    fn check(h: usize, w: usize, k: usize, pad: usize, stride: usize, native_ok: bool) {
        let dev = Device::Cpu;
        let (b, c, o) = (2usize, 3usize, 4usize);
        let xv = seq(b * c * h * w, 0.37);
        let kv = seq(o * c * k * k, 0.71);
        let x = Var::from_vec(xv.clone(), (b, c, h, w), &dev).unwrap();
        let kw = Var::from_vec(kv.clone(), (o, c, k, k), &dev).unwrap();
        let y = conv2d(x.as_tensor(), kw.as_tensor(), pad, stride).unwrap();
        let yn = x.as_tensor().conv2d(kw.as_tensor(), pad, stride, 1, 1).unwrap();
        assert_eq!(y.dims(), yn.dims());
        let d = y.sub(&yn).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
        assert!(d < 1e-13, "forward differs by {d}");
        let wt = Tensor::from_vec(seq(y.elem_count(), 0.13), y.dims(), &dev).unwrap();
        let g = y.mul(&wt).unwrap().sum_all().unwrap().backward().unwrap();
        let gx = g.get(&x).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let gk = g.get(&kw).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        if native_ok {
            let gn = yn.mul(&wt).unwrap().sum_all().unwrap().backward().unwrap();
            let nx = gn.get(&x).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
            let nk = gn.get(&kw).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
            for (a, b) in gx.iter().zip(&nx).chain(gk.iter().zip(&nk)) {
                assert!((a - b).abs() < 1e-12, "{a} vs native {b}");
            }
        }
        let loss = |xs: &[f64], ks: &[f64]| -> f64 {
            let xt = Tensor::from_slice(xs, (b, c, h, w), &dev).unwrap();
            let kt = Tensor::from_slice(ks, (o, c, k, k), &dev).unwrap();
            xt.conv2d(&kt, pad, stride, 1, 1)
                .unwrap()
                .mul(&wt)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let eps = 1e-6;
        for i in (0..xv.len()).step_by(7) {
            let (mut p, mut m) = (xv.clone(), xv.clone());
            p[i] += eps;
            m[i] -= eps;
            let fd = (loss(&p, &kv) - loss(&m, &kv)) / (2.0 * eps);
            assert!((fd - gx[i]).abs() < 1e-7, "dx[{i}]: fd {fd} vs {}", gx[i]);
        }
        for i in (0..kv.len()).step_by(5) {
            let (mut p, mut m) = (kv.clone(), kv.clone());
            p[i] += eps;
            m[i] -= eps;
            let fd = (loss(&xv, &p) - loss(&xv, &m)) / (2.0 * eps);
            assert!((fd - gk[i]).abs() < 1e-7, "dk[{i}]: fd {fd} vs {}", gk[i]);
        }
    }

    #[test]
    fn stride1_3x3_matches_native_and_finite_differences() {
        check(5, 7, 3, 1, 1, true);
    }

    #[test]
    fn stride2_7x7_stem_like_matches_native_and_finite_differences() {
        check(10, 14, 7, 3, 2, true); // output 5×7: both odd
    }

    #[test]
    fn stride2_mixed_parity_matches_finite_differences() {
        check(6, 8, 3, 1, 2, false); // output 3×4 (candle's native backward is wrong)
        check(7, 9, 3, 1, 2, false); // output 4×5, odd input sizes
    }

    #[test]
    fn bias_is_added_per_channel_and_gets_the_summed_gradient() {
        let dev = Device::Cpu;
        let (b, c, o, h, w) = (2usize, 3usize, 4usize, 5usize, 6usize);
        let x = Var::from_vec(seq(b * c * h * w, 0.37), (b, c, h, w), &dev).unwrap();
        let k = Var::from_vec(seq(o * c * 9, 0.71), (o, c, 3, 3), &dev).unwrap();
        let bias = Var::from_vec(seq(o, 1.9), o, &dev).unwrap();
        let y = conv2d_bias(x.as_tensor(), k.as_tensor(), Some(bias.as_tensor()), 1, 2).unwrap();
        let r = conv2d(x.as_tensor(), k.as_tensor(), 1, 2)
            .unwrap()
            .broadcast_add(&bias.as_tensor().reshape((1, o, 1, 1)).unwrap())
            .unwrap();
        let wt = Tensor::from_vec(seq(y.elem_count(), 0.13), y.dims(), &dev).unwrap();
        let diff = |a: &Tensor, b: &Tensor| {
            (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap()
        };
        assert!(diff(&y, &r) < 1e-13);
        let g = (&y * &wt).unwrap().sum_all().unwrap().backward().unwrap();
        let gr = (&r * &wt).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [x.as_tensor(), k.as_tensor(), bias.as_tensor()] {
            assert!(diff(g.get(v).unwrap(), gr.get(v).unwrap()) < 1e-12);
        }
        let bad = Tensor::zeros(o + 1, DType::F64, &dev).unwrap();
        assert!(conv2d_bias(x.as_tensor(), k.as_tensor(), Some(&bad), 1, 1).is_err());
    }

    #[test]
    fn f32_runs_and_rejects_bad_kernels() {
        let dev = Device::Cpu;
        let x = Tensor::ones((1, 2, 4, 4), DType::F32, &dev).unwrap();
        let w = Tensor::ones((3, 2, 3, 3), DType::F32, &dev).unwrap();
        let y = conv2d(&x, &w, 1, 1).unwrap();
        assert_eq!(y.dims(), &[1, 3, 4, 4]);
        assert_eq!(
            y.to_dtype(DType::F64).unwrap().max_all().unwrap().to_scalar::<f64>().unwrap(),
            18.0
        );
        assert!(conv2d(&x, &w, 3, 1).is_err());
    }
}
