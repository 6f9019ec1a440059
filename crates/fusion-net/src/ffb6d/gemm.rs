//! Strided matrix products on host slices with the `gemm` crate (the kernels behind
//! candle's CPU matmul), and the 1×1 convolution built on them.
//!
//! candle's `matmul` needs its operands as tensors: a custom op holding host slices
//! would copy them in and the product out again. [`gemm_into`] multiplies views of the
//! slices in place, with any row / column strides, optionally accumulating into the
//! destination.
//!
//! [`pointwise`] is FFB6D's 1×1 `Conv1d` / `Conv2d` (with or without bias) as one custom
//! op: forward `y_b = W·x_b (+ bias)`, backward `dx_b = Wᵀ·dy_b`, `dW = Σ_b dy_b·x_bᵀ`,
//! `dbias = Σ_{b,l} dy`. As a chain of candle ops (a batch-broadcast weight, a batched
//! matmul, a broadcast bias add) its backward summed the weight and bias gradients with
//! candle's generic strided reduction and copied every operand once more.

use candle_core::{DType, Layout, Result, Shape, Tensor, WithDType};
use gemm::Parallelism;

use crate::host::{with_host, Float, FloatOp};

/// A `rows × cols` matrix in a slice: element `(i, j)` at `data[i·rs + j·cs]`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Mat<'a, T> {
    data: &'a [T],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a, T> Mat<'a, T> {
    /// The view; an error when its last element lies outside `data`.
    pub(crate) fn new(
        data: &'a [T],
        rows: usize,
        cols: usize,
        rs: usize,
        cs: usize,
    ) -> Result<Self> {
        if rows > 0 && cols > 0 && (rows - 1) * rs + (cols - 1) * cs >= data.len() {
            candle_core::bail!(
                "gemm: a {rows}×{cols} view with strides ({rs}, {cs}) exceeds {} elements",
                data.len()
            );
        }
        Ok(Self { data, rows, cols, rs, cs })
    }

    /// A row-major block: row `i` starts at `data[i·rs]`.
    pub(crate) fn rows(data: &'a [T], rows: usize, cols: usize, rs: usize) -> Result<Self> {
        Self::new(data, rows, cols, rs, 1)
    }

    /// The transpose (no copy).
    pub(crate) fn t(self) -> Self {
        Self { rows: self.cols, cols: self.rows, rs: self.cs, cs: self.rs, ..self }
    }
}

/// `dst ← a·b`, or `dst ← dst + a·b` with `accumulate`.
///
/// The workspace denies `unsafe`; this function is its one allowed exception: the
/// crate's kernel takes raw pointers and strides, and every bound it relies on is
/// checked here first (see the SAFETY note), so callers stay safe. `dst` holds the `a.rows × b.cols`
/// result row-major with row stride `dst_rs ≥ b.cols`. f32 / f64 only; threads: rayon's
/// pool for products of more than 2¹⁶ multiply-adds.
#[allow(unsafe_code)]
pub(crate) fn gemm_into<T: WithDType>(
    dst: &mut [T],
    dst_rs: usize,
    a: Mat<'_, T>,
    b: Mat<'_, T>,
    accumulate: bool,
) -> Result<()> {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    if !matches!(T::DTYPE, DType::F32 | DType::F64) {
        candle_core::bail!("gemm: f32 / f64 only, not {:?}", T::DTYPE);
    }
    if b.rows != k {
        candle_core::bail!("gemm: {m}×{k} times {}×{n}", b.rows);
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    if dst_rs < n || (m - 1) * dst_rs + n > dst.len() {
        candle_core::bail!(
            "gemm: a {m}×{n} result with row stride {dst_rs} exceeds {} elements",
            dst.len()
        );
    }
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                dst[r * dst_rs..r * dst_rs + n].fill(T::zero());
            }
        }
        return Ok(());
    }
    let threads = rayon::current_num_threads();
    let par = if threads > 1 && m * n * k > 1 << 16 {
        Parallelism::Rayon(threads)
    } else {
        Parallelism::None
    };
    // SAFETY: `Mat::new` and the check above keep every element the kernel reads
    // (`a`: (i, p) at i·rs + p·cs for i < m, p < k; `b` likewise) and writes (`dst`:
    // i·dst_rs + j for i < m, j < n) inside its slice; `dst` is borrowed mutably, so it
    // does not overlap `a` or `b`; T is f32 or f64 (checked), types the crate supports.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            T::one(),
            T::one(),
            false,
            false,
            false,
            par,
        );
    }
    Ok(())
}

/// A `[B, O, L]` output buffer: `bias[o]` in every row `(b, o)` (the start of an
/// accumulating GEMM), zeros without a bias.
pub(crate) fn bias_filled<T: WithDType>(
    bias: Option<&[T]>,
    b: usize,
    o: usize,
    l: usize,
) -> Vec<T> {
    let mut y = vec![T::zero(); b * o * l];
    if let Some(bias) = bias {
        for yb in y.chunks_mut(o * l) {
            for (row, &v) in yb.chunks_mut(l.max(1)).zip(bias) {
                row.fill(v);
            }
        }
    }
    y
}

/// `[B, C, L…]` and `[O, C, 1…]` (+ `[O]`) → (B, C, L, O).
pub(super) fn pw_dims(x: &[usize], w: &[usize]) -> Result<(usize, usize, usize, usize)> {
    if x.len() < 2 || w.len() < 2 || w[2..].iter().any(|&d| d != 1) || w[1] != x[1] {
        candle_core::bail!("pointwise: input {x:?} and weight {w:?} do not match");
    }
    Ok((x[0], x[1], x[2..].iter().product(), w[0]))
}

struct Pointwise;

impl Pointwise {
    /// `y_b = W·x_b` (+ bias) for every sample b.
    fn run<T: WithDType>(
        x: &[T],
        w: &[T],
        bias: Option<&[T]>,
        (b, c, l, o): (usize, usize, usize, usize),
    ) -> Result<Vec<T>> {
        let mut y = bias_filled(bias, b, o, l);
        let wm = Mat::rows(w, o, c, c)?;
        for (bi, yb) in y.chunks_mut(o * l).enumerate() {
            let xb = Mat::rows(&x[bi * c * l..(bi + 1) * c * l], c, l, l)?;
            gemm_into(yb, l, wm, xb, bias.is_some())?;
        }
        Ok(y)
    }

    /// `(dx, dW, dbias)` for the output gradient `g` `[B, O, L]`; `dx` only when
    /// `need_dx`, `dbias` only when `need_db`.
    fn grads<T: WithDType>(
        x: &[T],
        w: &[T],
        g: &[T],
        (b, c, l, o): (usize, usize, usize, usize),
        need_dx: bool,
        need_db: bool,
    ) -> Result<Grads<T>> {
        let mut dx = if need_dx { Some(vec![T::zero(); b * c * l]) } else { None };
        let mut dw = vec![T::zero(); o * c];
        let wt = Mat::rows(w, o, c, c)?.t();
        for bi in 0..b {
            let gb = Mat::rows(&g[bi * o * l..(bi + 1) * o * l], o, l, l)?;
            if let Some(dx) = dx.as_mut() {
                gemm_into(&mut dx[bi * c * l..(bi + 1) * c * l], l, wt, gb, false)?;
            }
            let xbt = Mat::rows(&x[bi * c * l..(bi + 1) * c * l], c, l, l)?.t();
            gemm_into(&mut dw, c, gb, xbt, bi > 0)?;
        }
        let db = if need_db { Some(channel_sums(g, b, o, l)) } else { None };
        Ok((dx, dw, db))
    }
}

/// `(dx, dW, dbias)` of a convolution as host vectors; `None` where not asked for.
pub(crate) type Grads<T> = (Option<Vec<T>>, Vec<T>, Option<Vec<T>>);

/// Per-channel sums of `g` `[B, O, L]` over B and L (accumulated in f64), `[O]`; one
/// rayon task per channel.
pub(crate) fn channel_sums<T: WithDType>(g: &[T], b: usize, o: usize, l: usize) -> Vec<T> {
    use rayon::prelude::*;
    (0..o)
        .into_par_iter()
        .map(|ch| {
            let s: f64 = (0..b)
                .map(|bi| {
                    g[(bi * o + ch) * l..(bi * o + ch + 1) * l]
                        .iter()
                        .map(|v| v.to_f64())
                        .sum::<f64>()
                })
                .sum();
            T::from_f64(s)
        })
        .collect()
}

/// The gradients of a 1×1 convolution as tensors. The input gradient is computed only
/// when `x` is tracked by autograd (not for network inputs), the bias gradient only
/// with `bias`.
fn pw_bwd(
    x: &Tensor,
    w: &Tensor,
    g: &Tensor,
    bias: bool,
) -> Result<(Option<Tensor>, Tensor, Option<Tensor>)> {
    let dims = pw_dims(x.dims(), w.dims())?;
    let (xd, wd) = (x.detach().contiguous()?, w.detach().contiguous()?);
    let g = g.contiguous()?;
    let dev = x.device();
    let need_dx = x.track_op();
    with_host!("pointwise backward", [xd, wd, g], |T| {
        let (dx, dw, db) = Pointwise::grads::<T>(xd, wd, g, dims, need_dx, bias)?;
        Ok((
            dx.map(|v| Tensor::from_vec(v, x.dims(), dev)).transpose()?,
            Tensor::from_vec(dw, w.dims(), dev)?,
            db.map(|v| Tensor::from_vec(v, dims.3, dev)).transpose()?,
        ))
    })
}

struct PointwiseNoBias;

impl FloatOp<2> for PointwiseNoBias {
    const NAME: &'static str = "ffb6d-pointwise";

    fn fwd<T: WithDType>(
        &self,
        [x, w]: [&[T]; 2],
        [lx, lw]: [&Layout; 2],
    ) -> Result<(Vec<T>, Shape)> {
        let _p = super::prof::scope("op.pw.fwd");
        let dims = pw_dims(lx.dims(), lw.dims())?;
        let mut shape = lx.dims().to_vec();
        shape[1] = dims.3;
        Ok((Pointwise::run(x, w, None, dims)?, shape.into()))
    }

    fn bwd(&self, [x, w]: [&Tensor; 2], _y: &Tensor, g: &Tensor) -> Result<[Option<Tensor>; 2]> {
        let _p = super::prof::scope("op.pw.bwd");
        let (dx, dw, _) = pw_bwd(x, w, g, false)?;
        Ok([dx, Some(dw)])
    }
}

struct PointwiseBias;

impl FloatOp<3> for PointwiseBias {
    const NAME: &'static str = "ffb6d-pointwise-bias";

    fn fwd<T: WithDType>(
        &self,
        [x, w, bias]: [&[T]; 3],
        [lx, lw, lb]: [&Layout; 3],
    ) -> Result<(Vec<T>, Shape)> {
        let _p = super::prof::scope("op.pw.fwd");
        let dims = pw_dims(lx.dims(), lw.dims())?;
        if lb.dims() != [dims.3] {
            candle_core::bail!("pointwise: bias {:?} for {} outputs", lb.dims(), dims.3);
        }
        let mut shape = lx.dims().to_vec();
        shape[1] = dims.3;
        Ok((Pointwise::run(x, w, Some(bias), dims)?, shape.into()))
    }

    fn bwd(&self, [x, w, _]: [&Tensor; 3], _y: &Tensor, g: &Tensor) -> Result<[Option<Tensor>; 3]> {
        let _p = super::prof::scope("op.pw.bwd");
        let (dx, dw, db) = pw_bwd(x, w, g, true)?;
        Ok([dx, Some(dw), db])
    }
}

/// A 1×1 convolution: `x` `[B, C, L…]` (any trailing dims, L their product), weight
/// `w` `[O, C]` or `[O, C, 1]` / `[O, C, 1, 1]`, optional `bias` `[O]` → `[B, O, L…]`,
/// `y[b, o, ·] = Σ_c w[o, c]·x[b, c, ·] + bias[o]`. One custom op with an exact
/// backward (see the module docs); f32 / f64, CPU.
pub fn pointwise(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    if super::portable::active(x) {
        return super::portable::pointwise(x, w, bias);
    }
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    match bias {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, Float(PointwiseBias)),
        None => x.apply_op2(&w, Float(PointwiseNoBias)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn seq(n: usize, a: f64) -> Vec<f64> {
        (0..n).map(|i| ((i as f64) * a).sin()).collect()
    }

    #[test]
    fn gemm_into_matches_a_naive_product_with_strides_and_accumulation() {
        // a: 3×4 taken transposed from a 4×3 buffer; b: 4×2 every other column of 4×4.
        let abuf = seq(12, 0.3);
        let bbuf = seq(16, 0.7);
        let a = Mat::new(&abuf, 3, 4, 1, 3).unwrap();
        let b = Mat::new(&bbuf, 4, 2, 4, 2).unwrap();
        let mut dst = vec![1.0f64; 3 * 5];
        gemm_into(&mut dst, 5, a, b, true).unwrap();
        for i in 0..3 {
            for j in 0..2 {
                let want: f64 =
                    1.0 + (0..4).map(|p| abuf[p * 3 + i] * bbuf[p * 4 + 2 * j]).sum::<f64>();
                assert!((dst[i * 5 + j] - want).abs() < 1e-12, "({i}, {j})");
            }
            assert_eq!(&dst[i * 5 + 2..i * 5 + 5], &[1.0; 3], "padding of row {i} untouched");
        }
        assert!(Mat::new(&abuf, 4, 4, 3, 1).is_err(), "view past the end");
        assert!(gemm_into(&mut dst[..4], 5, a, b, false).is_err(), "result past the end");
    }

    /// Forward equals the matmul formulation; gradients equal candle's autograd of it.
    #[test]
    fn pointwise_matches_candle_matmul_forward_and_backward() {
        let dev = Device::Cpu;
        let (b, c, h, w, o) = (2usize, 3usize, 2usize, 5usize, 4usize);
        for bias in [false, true] {
            let x = Var::from_vec(seq(b * c * h * w, 0.37), (b, c, h, w), &dev).unwrap();
            let k = Var::from_vec(seq(o * c, 0.71), (o, c, 1, 1), &dev).unwrap();
            let bv = Var::from_vec(seq(o, 1.3), o, &dev).unwrap();
            let y = pointwise(x.as_tensor(), k.as_tensor(), bias.then(|| bv.as_tensor())).unwrap();
            let km = k.as_tensor().reshape((o, c)).unwrap();
            let mut yr = km
                .broadcast_left(b)
                .unwrap()
                .matmul(&x.as_tensor().reshape((b, c, h * w)).unwrap())
                .unwrap();
            if bias {
                yr = yr.broadcast_add(&bv.as_tensor().reshape((1, o, 1)).unwrap()).unwrap();
            }
            let yr = yr.reshape((b, o, h, w)).unwrap();
            let d =
                (&y - &yr).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
            assert!(d < 1e-13, "forward differs by {d}");
            let wt = Tensor::from_vec(seq(y.elem_count(), 0.13), y.dims(), &dev).unwrap();
            let g = (&y * &wt).unwrap().sum_all().unwrap().backward().unwrap();
            let gr = (&yr * &wt).unwrap().sum_all().unwrap().backward().unwrap();
            let mut vars = vec![x.as_tensor(), k.as_tensor()];
            if bias {
                vars.push(bv.as_tensor());
            }
            for v in vars {
                let (a, r) = (g.get(v).unwrap(), gr.get(v).unwrap());
                assert_eq!(a.dims(), v.dims());
                let d =
                    (a - r).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
                assert!(d < 1e-12, "gradient differs by {d}");
            }
        }
        let x = Tensor::zeros((1, 3, 4), DType::F64, &dev).unwrap();
        let k = Tensor::zeros((2, 4, 1), DType::F64, &dev).unwrap();
        assert!(pointwise(&x, &k, None).is_err(), "channel mismatch");
    }
}
