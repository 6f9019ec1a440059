//! The custom kernels' maths in candle's own differentiable ops, for devices other than
//! the CPU (CUDA): each custom op of this module (`conv`, `bn`, `fused`, `gemm`, the
//! Adam update) sends tensors that are not on the CPU here instead of to its host
//! kernel, so the network and its training step run wherever candle has kernels.
//!
//! The same functions run on the CPU too (forced per thread by [`with_portable`]), which
//! is how they are tested without a GPU: against the host kernels, values and
//! gradients, op by op and for the whole network's loss and gradients.
//!
//! Semantics follow the host kernels: ReLU's gradient at exactly 0 is 0 (PyTorch),
//! LeakyReLU's slope at 0 is 1; BatchNorm statistics in f64 (biased variance);
//! stride-s convolutions as stride 1 plus row/column selection (candle's stride-2
//! backward is wrong for maps of mixed parity, see `ops.rs`).

use std::cell::Cell;

use candle_core::{DType, Result, Tensor, D};

thread_local! {
    static FORCED: Cell<bool> = const { Cell::new(false) };
}

/// Whether the ops on `x` take this module's path: `x` lives off the CPU, or the
/// calling thread is inside [`with_portable`].
pub(crate) fn active(x: &Tensor) -> bool {
    !x.device().is_cpu() || FORCED.with(Cell::get)
}

/// Runs `f` with every custom op on the calling thread taking the portable path, also on
/// the CPU (for tests and comparisons; other threads are unaffected).
#[doc(hidden)]
pub fn with_portable<R>(f: impl FnOnce() -> R) -> R {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            FORCED.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(FORCED.with(|c| c.replace(true)));
    f()
}

/// Per-channel view `[1, C, 1]` of a `[C]` (or any C-element) tensor.
fn per_channel(t: &Tensor, c: usize) -> Result<Tensor> {
    t.reshape((1, c, 1))
}

/// Leaky ReLU with slope `a` below 0 (`a = 0`: ReLU, gradient only where x > 0;
/// otherwise slope 1 at x ≥ 0): `x · s(x)` with the slope map `s` held constant.
pub(crate) fn leaky_relu(x: &Tensor, a: f64) -> Result<Tensor> {
    let m = if a == 0.0 { x.gt(0.0)? } else { x.ge(0.0)? };
    let s = m.to_dtype(x.dtype())?.affine(1.0 - a, a)?;
    x.mul(&s)
}

/// PReLU with one learned slope `a` (`[1]`): `x` where x > 0, `a·x` elsewhere.
pub(crate) fn prelu(x: &Tensor, a: &Tensor) -> Result<Tensor> {
    let m = x.gt(0.0)?.to_dtype(x.dtype())?;
    let pos = x.mul(&m)?;
    let neg = x.sub(&pos)?;
    pos.add(&neg.broadcast_mul(&a.flatten_all()?.reshape(())?)?)
}

/// Softmax-weighted sum over the last dimension: `x`, `s` `[…, K]` → `[…]`.
pub(crate) fn att_pool(x: &Tensor, s: &Tensor) -> Result<Tensor> {
    let p = super::ops::softmax_last(s)?;
    x.mul(&p)?.sum(D::Minus1)
}

/// 1×1 convolution: `x` `[B, C, L…]`, `w` `[O, C, 1…]`, `bias` `[O]` → `[B, O, L…]`.
pub(crate) fn pointwise(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    // the host kernel's shape check and error
    let (b, c, l, o) = super::gemm::pw_dims(x.dims(), w.dims())?;
    let y = w.reshape((o, c))?.broadcast_left(b)?.matmul(&x.reshape((b, c, l))?)?;
    let y = match bias {
        Some(bs) => y.broadcast_add(&per_channel(bs, o)?)?,
        None => y,
    };
    let mut dims = x.dims().to_vec();
    dims[1] = o;
    y.reshape(dims)
}

/// `conv2d` (square kernel, zero padding `pad`, stride `stride`) plus optional bias.
pub(crate) fn conv2d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    pad: usize,
    stride: usize,
) -> Result<Tensor> {
    let y = x.conv2d(w, pad, 1, 1, 1)?;
    let y = if stride > 1 { super::ops::subsample(&y, stride)? } else { y };
    match bias {
        Some(b) => {
            let o = w.dim(0)?;
            y.broadcast_add(&b.reshape((1, o, 1, 1))?)
        }
        None => Ok(y),
    }
}

/// Train-mode BatchNorm with batch statistics computed in f64 (biased variance), then
/// the optional activation (`Some(a)`: LeakyReLU slope `a`, 0 = ReLU). Returns the
/// output and the per-channel (mean, biased variance).
pub(crate) fn batch_norm_train(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    act: Option<f64>,
) -> Result<(Tensor, Vec<(f64, f64)>)> {
    let (b, c, l) = super::bn::bcl(x.dims())?;
    if gamma.elem_count() != c || beta.elem_count() != c {
        candle_core::bail!("batch_norm: {c} channels vs γ/β of {:?}", gamma.dims());
    }
    let xd = x.reshape((b, c, l))?.to_dtype(DType::F64)?;
    let n = (b * l) as f64;
    let mean = xd.sum_keepdim(2)?.sum_keepdim(0)?.affine(1.0 / n, 0.0)?; // [1, C, 1]
    let centred = xd.broadcast_sub(&mean)?;
    let var = centred.sqr()?.sum_keepdim(2)?.sum_keepdim(0)?.affine(1.0 / n, 0.0)?;
    let inv = var.affine(1.0, eps)?.sqrt()?.recip()?;
    let g = per_channel(&gamma.to_dtype(DType::F64)?, c)?;
    let bt = per_channel(&beta.to_dtype(DType::F64)?, c)?;
    let y = centred.broadcast_mul(&inv.broadcast_mul(&g)?)?.broadcast_add(&bt)?;
    let y = y.to_dtype(x.dtype())?;
    let y = match act {
        Some(a) => leaky_relu(&y, a)?,
        None => y,
    };
    let means = mean.detach().flatten_all()?.to_vec1::<f64>()?;
    let vars = var.detach().flatten_all()?.to_vec1::<f64>()?;
    Ok((y.reshape(x.shape())?, means.into_iter().zip(vars).collect()))
}

/// Eval-mode BatchNorm with folded `alpha`, `beta` (`[C]`): `act(x·α_c + β_c)`.
pub(crate) fn batch_norm_eval(
    x: &Tensor,
    alpha: &Tensor,
    beta: &Tensor,
    act: Option<f64>,
) -> Result<Tensor> {
    let (b, c, l) = super::bn::bcl(x.dims())?;
    let z = x
        .reshape((b, c, l))?
        .broadcast_mul(&per_channel(alpha, c)?)?
        .broadcast_add(&per_channel(beta, c)?)?;
    let y = match act {
        Some(a) => leaky_relu(&z, a)?,
        None => z,
    };
    y.reshape(x.shape())
}

/// Adam with coupled L2 weight decay, as the host kernels: `g' = g + wd·θ`,
/// `m ← β1·m + (1−β1)·g'`, `v ← β2·v + (1−β2)·g'²`,
/// `θ ← θ − (m / (√v · inv_sqrt_bc2 + ε)) · step_size`. Returns the new (θ, m, v).
#[allow(clippy::too_many_arguments)]
pub(crate) fn adam_update(
    th: &Tensor,
    g: &Tensor,
    m: &Tensor,
    v: &Tensor,
    (beta1, beta2, wd): (f64, f64, f64),
    step_size: f64,
    inv_sqrt_bc2: f64,
    eps: f64,
) -> Result<(Tensor, Tensor, Tensor)> {
    let g = if wd != 0.0 { g.add(&th.affine(wd, 0.0)?)? } else { g.clone() };
    let m = m.affine(beta1, 0.0)?.add(&g.affine(1.0 - beta1, 0.0)?)?;
    let v = v.affine(beta2, 0.0)?.add(&g.sqr()?.affine(1.0 - beta2, 0.0)?)?;
    let denom = v.sqrt()?.affine(inv_sqrt_bc2, eps)?;
    let th = th.sub(&m.div(&denom)?.affine(step_size, 0.0)?)?;
    Ok((th, m, v))
}
