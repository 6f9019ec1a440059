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
//! Stride-1 convolutions skip im2col: on a zero-padded copy `Xp` `[C, Hp·Wp]` of each
//! sample, the input of kernel offset `(ky, kx)` for output `(oy, ox)` is column
//! `oy·Wp + ox + ky·Wp + kx`, so with the output laid out at the padded width
//! (`[O, Ho·Wp]`, the last `Wp − Wo` columns of each row unused) the convolution is
//! `Σ_(ky,kx) W_(ky,kx) · Xp[:, ky·Wp + kx ..]`: k² GEMMs on shifted views of one
//! buffer ([`conv_fwd_shifted`]). The backward is the same on the views: `dW_(ky,kx) =
//! dYw · Xp[:, shift]ᵀ` and `dXp[:, shift] += W_(ky,kx)ᵀ · dYw`, with `dYw` the output
//! gradient at the padded width and zeros in the unused columns. Summation order
//! differs from im2col's single product by rounding only.
//!
//! The GEMMs read and write the host buffers in place ([`super::gemm::gemm_into`],
//! one product per sample), so no operand is copied into a candle tensor and no result
//! is transposed. [`conv2d_bias`] adds an optional bias inside the same op.
//!
//! With `DKSPOSE_WINOGRAD=1`, f32 3×3 stride-1 convolutions with enough channels run
//! their forward as Winograd F(2×2, 3×3) instead ([`super::winograd`]: measured, not
//! faster here, so off by default); the backward is the same for all.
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

/// Output size from which the shifted GEMMs beat im2col + one GEMM. Measured with the
/// `gemm` crate on this project's 2-core CPU, 3×3 kernels, per sample (time shifted /
/// im2col, 1 and 2 threads): 64 → 64 channels at 120×160 0.75 / 0.57, at 30×40 0.83 /
/// 0.87; 256 → 256 at 30×40 1.00 / 0.74, at 15×20 1.47 / 0.97; 512 → 512 at 15×20
/// 1.37 / 1.28. Small maps with many channels re-read the output k² times for little
/// work per pass.
const SHIFTED_MIN_PIXELS: usize = 1024;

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

    /// Stride-1 convolutions with a kernel larger than 1 and at least
    /// [`SHIFTED_MIN_PIXELS`] output pixels run as shifted GEMMs.
    fn shifted(&self) -> bool {
        self.stride == 1 && self.k > 1 && self.ho * self.wo >= SHIFTED_MIN_PIXELS
    }

    /// Padded input size `(Hp, Wp)`.
    fn padded(&self) -> (usize, usize) {
        (self.h + 2 * self.pad, self.w + 2 * self.pad)
    }

    /// Columns of one sample's shifted views: `(Ho − 1)·Wp + Wo` (the last output
    /// row needs no unused tail).
    fn shifted_cols(&self) -> usize {
        let (_, wp) = self.padded();
        (self.ho - 1) * wp + self.wo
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
    if super::winograd::applies::<T>(g.c, o, g.k, g.pad, g.stride) {
        super::winograd::conv3x3_fwd(x, w, bias, (g.b, g.c, g.h, g.w), o)
    } else if g.shifted() {
        conv_fwd_shifted(x, w, bias, g, o)
    } else {
        conv_fwd_im2col(x, w, bias, g, o)
    }
}

/// [`conv_fwd`] as im2col + one GEMM per sample (any stride).
fn conv_fwd_im2col<T: WithDType>(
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
    if g.shifted() {
        conv_bwd_shifted(x, w, gy, (g, o), need_dx, need_db)
    } else {
        conv_bwd_im2col(x, w, gy, (g, o), need_dx, need_db)
    }
}

/// [`conv_bwd`] with im2col / col2im (any stride).
fn conv_bwd_im2col<T: WithDType>(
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

/// Zero-padded copy `[B, C, Hp, Wp]` of `x` `[B, C, H, W]` (the padding of `g`).
fn pad_input<T: WithDType>(x: &[T], g: Geo) -> Vec<T> {
    let (hp, wp) = g.padded();
    let mut xp = vec![T::zero(); g.b * g.c * hp * wp];
    xp.par_chunks_mut(hp * wp).zip(x.par_chunks(g.h * g.w)).for_each(|(dst, src)| {
        for (iy, row) in src.chunks(g.w).enumerate() {
            let at = (iy + g.pad) * wp + g.pad;
            dst[at..at + g.w].copy_from_slice(row);
        }
    });
    xp
}

/// `W_(ky,kx)` as an `[O × C]` view of `w` `[O, C, k, k]`.
fn kernel_tap<T>(w: &[T], g: Geo, o: usize, tap: usize) -> Result<Mat<'_, T>> {
    let kk = g.k * g.k;
    Mat::new(&w[tap..], o, g.c, g.c * kk, kk)
}

/// Offset in a padded `[B, C, Hp, Wp]` buffer of sample `b`'s shifted view for kernel
/// tap `tap = ky·k + kx`: `b·C·Hp·Wp + ky·Wp + kx`.
fn tap_offset(g: Geo, b: usize, tap: usize) -> usize {
    let (hp, wp) = g.padded();
    b * g.c * hp * wp + (tap / g.k) * wp + tap % g.k
}

/// Sample `b`'s shifted view `Xp[:, ky·Wp + kx ..]`, `[C × shifted_cols]`.
fn input_tap<T>(xp: &[T], g: Geo, b: usize, tap: usize) -> Result<Mat<'_, T>> {
    let (hp, wp) = g.padded();
    Mat::rows(&xp[tap_offset(g, b, tap)..], g.c, g.shifted_cols(), hp * wp)
}

/// Stride-1 forward as k² shifted GEMMs per sample (see the module docs).
fn conv_fwd_shifted<T: WithDType>(
    x: &[T],
    w: &[T],
    bias: Option<&[T]>,
    g: Geo,
    o: usize,
) -> Result<Vec<T>> {
    let p = super::prof::scope("op.conv.fwd.pad");
    let xp = pad_input(x, g);
    drop(p);
    let _p = super::prof::scope("op.conv.fwd.gemm");
    let (_, wp) = g.padded();
    let (hw, hwp) = (g.ho * g.wo, g.ho * wp);
    let mut y = vec![T::zero(); g.b * o * hw];
    // Each sample's padded-width output starts as the bias (or zeros).
    let start = bias_filled(bias, 1, o, hwp);
    let mut yw = start.clone();
    for (b, yb) in y.chunks_mut(o * hw).enumerate() {
        if b > 0 {
            yw.copy_from_slice(&start);
        }
        for tap in 0..g.k * g.k {
            gemm_into(&mut yw, hwp, kernel_tap(w, g, o, tap)?, input_tap(&xp, g, b, tap)?, true)?;
        }
        yb.par_chunks_mut(hw).zip(yw.par_chunks(hwp)).for_each(|(dst, src)| {
            for (drow, srow) in dst.chunks_mut(g.wo).zip(src.chunks(wp)) {
                drow.copy_from_slice(&srow[..g.wo]);
            }
        });
    }
    Ok(y)
}

/// Stride-1 backward on the shifted views (see the module docs).
fn conv_bwd_shifted<T: WithDType>(
    x: &[T],
    w: &[T],
    gy: &[T],
    (g, o): (Geo, usize),
    need_dx: bool,
    need_db: bool,
) -> Result<Grads<T>> {
    let (hp, wp) = g.padded();
    let (hw, hwp, kk) = (g.ho * g.wo, g.ho * wp, g.k * g.k);
    let p = super::prof::scope("op.conv.bwd.pad");
    let xp = pad_input(x, g);
    drop(p);
    let mut dxp = if need_dx { vec![T::zero(); g.b * g.c * hp * wp] } else { Vec::new() };
    // dW by tap, `[k·k, O, C]`, permuted to `[O, C, k, k]` at the end.
    let mut dwt = vec![T::zero(); kk * o * g.c];
    let mut gyw = vec![T::zero(); o * hwp];
    let ncols = g.shifted_cols();
    for b in 0..g.b {
        gyw.par_chunks_mut(hwp).zip(gy[b * o * hw..(b + 1) * o * hw].par_chunks(hw)).for_each(
            |(dst, src)| {
                for (drow, srow) in dst.chunks_mut(wp).zip(src.chunks(g.wo)) {
                    drow[..g.wo].copy_from_slice(srow);
                }
            },
        );
        let gm = Mat::rows(&gyw, o, ncols, hwp)?;
        let p = super::prof::scope("op.conv.bwd.gw");
        for tap in 0..kk {
            let xt = input_tap(&xp, g, b, tap)?.t();
            gemm_into(&mut dwt[tap * o * g.c..(tap + 1) * o * g.c], g.c, gm, xt, b > 0)?;
        }
        drop(p);
        if need_dx {
            let _p = super::prof::scope("op.conv.bwd.gcol");
            for tap in 0..kk {
                let wt = kernel_tap(w, g, o, tap)?.t();
                gemm_into(&mut dxp[tap_offset(g, b, tap)..], hp * wp, wt, gm, true)?;
            }
        }
    }
    let mut dw = vec![T::zero(); o * g.c * kk];
    for (i, v) in dw.iter_mut().enumerate() {
        let tap = i % kk;
        *v = dwt[tap * o * g.c + i / kk];
    }
    let db = if need_db { Some(channel_sums(gy, g.b, o, hw)) } else { None };
    let dx = need_dx.then(|| {
        let mut dx = vec![T::zero(); g.b * g.c * g.h * g.w];
        dx.par_chunks_mut(g.h * g.w).zip(dxp.par_chunks(hp * wp)).for_each(|(dst, src)| {
            for (iy, drow) in dst.chunks_mut(g.w).enumerate() {
                let at = (iy + g.pad) * wp + g.pad;
                drow.copy_from_slice(&src[at..at + g.w]);
            }
        });
        dx
    });
    Ok((dx, dw, db))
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
    if super::portable::active(x) {
        return super::portable::conv2d(x, w, bias, pad, stride);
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
    fn stride1_other_kernels_and_paddings_match_native_and_finite_differences() {
        check(6, 5, 3, 0, 1, true); // no padding
        check(7, 6, 5, 2, 1, true);
        check(4, 9, 3, 2, 1, true); // p = k − 1: output larger than the input
    }

    /// The stride-1 shifted-GEMM path equals im2col + GEMM: forward and all three
    /// gradients to 1e-12 (f64), with and without bias, at several sizes.
    #[test]
    fn shifted_gemm_path_equals_im2col() {
        for &(b, c, h, w, o, k, pad) in &[
            (2, 3, 5, 7, 4, 3, 1),
            (1, 5, 6, 4, 3, 3, 0),
            (3, 2, 8, 9, 5, 5, 2),
            (2, 4, 3, 3, 2, 3, 2),
            (2, 2, 32, 36, 3, 3, 1), // large enough for the op to take this path
        ] {
            let g = Geo::new(&[b, c, h, w], k, pad, 1).unwrap();
            assert_eq!(g.shifted(), h * w >= SHIFTED_MIN_PIXELS);
            let x = seq(b * c * h * w, 0.37);
            let wt = seq(o * c * k * k, 0.71);
            let bias = seq(o, 1.3);
            let gy = seq(b * o * g.ho * g.wo, 0.23);
            let close = |a: &[f64], r: &[f64], what: &str| {
                assert_eq!(a.len(), r.len(), "{what}");
                for (p, q) in a.iter().zip(r) {
                    assert!((p - q).abs() < 1e-12, "{what}: {p} vs {q}");
                }
            };
            for bs in [None, Some(&bias[..])] {
                let y1 = conv_fwd_shifted(&x, &wt, bs, g, o).unwrap();
                let y2 = conv_fwd_im2col(&x, &wt, bs, g, o).unwrap();
                close(&y1, &y2, "forward");
            }
            let (dx1, dw1, db1) = conv_bwd_shifted(&x, &wt, &gy, (g, o), true, true).unwrap();
            let (dx2, dw2, db2) = conv_bwd_im2col(&x, &wt, &gy, (g, o), true, true).unwrap();
            close(&dx1.unwrap(), &dx2.unwrap(), "dx");
            close(&dw1, &dw2, "dw");
            close(&db1.unwrap(), &db2.unwrap(), "db");
            let (dx3, dw3, db3) = conv_bwd_shifted(&x, &wt, &gy, (g, o), false, false).unwrap();
            assert!(dx3.is_none() && db3.is_none());
            close(&dw3, &dw2, "dw without dx");
        }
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
