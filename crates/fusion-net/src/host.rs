//! Host (CPU) plumbing shared by the crate's custom ops, written once: the contiguous
//! slice of a storage, and the f32 / f64 dispatch of a kernel generic over the dtype.
//!
//! A kernel implements [`FloatOp<N>`] (N = 1, 2, 3 operands) with one generic forward
//! `fwd::<T>`; wrapped in [`Float`] it is a candle `CustomOp1/2/3` whose `cpu_fwd` checks
//! that all operands share one supported dtype, slices them and calls `fwd::<f32>` or
//! `fwd::<f64>` (monomorphised: the same machine code as a hand-written twin per dtype).
//! [`InplaceKernel`] + [`Inplace`] do the same for an in-place op on three operands.
//! [`with_host!`] is the tensor-side dispatch used in backward passes.

use candle_core::backend::BackendStorage;
use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, InplaceOp3, Layout, Result, Shape, Tensor,
    WithDType,
};

/// The elements of `s` that the contiguous layout `l` views (no copy); an error naming
/// `what` when `l` is not contiguous.
pub(crate) fn host_slice<'a, T>(s: &'a [T], l: &Layout, what: &str) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s[a..b]),
        None => candle_core::bail!("{what}: non-contiguous operand"),
    }
}

/// The contiguous host slices of `N` CPU storages, all of dtype `T`.
fn slices<'a, T: WithDType, const N: usize>(
    ss: [&'a CpuStorage; N],
    ls: [&Layout; N],
    what: &str,
) -> Result<[&'a [T]; N]> {
    let mut out: [&'a [T]; N] = [&[]; N];
    for ((o, s), l) in out.iter_mut().zip(ss).zip(ls) {
        *o = host_slice(T::cpu_storage_as_slice(s)?, l, what)?;
    }
    Ok(out)
}

/// The dtype shared by all of `ss` when it is one of `allowed`; otherwise an error naming
/// the op `what`.
fn common_dtype(ss: &[&CpuStorage], allowed: &[DType], what: &str) -> Result<DType> {
    match ss.first().map(|s| s.dtype()) {
        Some(d) if allowed.contains(&d) && ss.iter().all(|s| s.dtype() == d) => Ok(d),
        _ => {
            let names: Vec<&str> = allowed.iter().map(|d| d.as_str()).collect();
            candle_core::bail!("{what}: {} operands of one dtype only", names.join(" / "))
        }
    }
}

/// A CPU custom op on `N` operands of one float dtype, its forward written once for
/// f32 and f64. Used through [`Float`].
pub(crate) trait FloatOp<const N: usize>: Send + Sync {
    /// The op's name (candle's `CustomOp::name`, also used in error messages).
    const NAME: &'static str;
    /// The dtypes the forward accepts (all operands must share one).
    const DTYPES: &'static [DType] = &[DType::F32, DType::F64];

    /// Forward on the operands' contiguous host slices `xs` (layouts `ls`, for their
    /// shapes): the output's elements (row-major) and shape.
    fn fwd<T: WithDType>(&self, xs: [&[T]; N], ls: [&Layout; N]) -> Result<(Vec<T>, Shape)>;

    /// Gradients of the operands `xs` (in order) from the output `y` and its gradient
    /// `g`; by default the op has no backward.
    fn bwd(&self, _xs: [&Tensor; N], _y: &Tensor, _g: &Tensor) -> Result<[Option<Tensor>; N]> {
        Err(candle_core::Error::BackwardNotSupported { op: Self::NAME })
    }
}

/// The f32 / f64 dispatch of a [`FloatOp`] forward.
fn float_fwd<const N: usize, O: FloatOp<N>>(
    op: &O,
    ss: [&CpuStorage; N],
    ls: [&Layout; N],
) -> Result<(CpuStorage, Shape)> {
    match common_dtype(&ss, O::DTYPES, O::NAME)? {
        DType::F32 => {
            let (v, shape) = op.fwd(slices::<f32, N>(ss, ls, O::NAME)?, ls)?;
            Ok((CpuStorage::F32(v), shape))
        }
        DType::F64 => {
            let (v, shape) = op.fwd(slices::<f64, N>(ss, ls, O::NAME)?, ls)?;
            Ok((CpuStorage::F64(v), shape))
        }
        d => candle_core::bail!("{}: unsupported dtype {d:?}", O::NAME),
    }
}

/// A [`FloatOp`] as a candle custom op (`apply_op1/2/3` with `&Float(op)` or `Float(op)`).
pub(crate) struct Float<O>(pub O);

impl<O: FloatOp<1>> CustomOp1 for Float<O> {
    fn name(&self) -> &'static str {
        O::NAME
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        float_fwd(&self.0, [s], [l])
    }

    fn bwd(&self, x: &Tensor, y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let [dx] = self.0.bwd([x], y, g)?;
        Ok(dx)
    }
}

impl<O: FloatOp<2>> CustomOp2 for Float<O> {
    fn name(&self) -> &'static str {
        O::NAME
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        float_fwd(&self.0, [s1, s2], [l1, l2])
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let [da, db] = self.0.bwd([a, b], y, g)?;
        Ok((da, db))
    }
}

impl<O: FloatOp<3>> CustomOp3 for Float<O> {
    fn name(&self) -> &'static str {
        O::NAME
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        float_fwd(&self.0, [s1, s2, s3], [l1, l2, l3])
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        c: &Tensor,
        y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let [da, db, dc] = self.0.bwd([a, b, c], y, g)?;
        Ok((da, db, dc))
    }
}

/// An in-place CPU op on a destination and two sources of one float dtype (f32 / f64),
/// written once generically. Used through [`Inplace`].
pub(crate) trait InplaceKernel: Send + Sync {
    const NAME: &'static str;
    /// Names of (destination, source 1, source 2) for error messages.
    const OPERANDS: [&'static str; 3];

    /// `dst` is updated in place from the contiguous sources `a`, `b`.
    fn run<T: WithDType>(&self, dst: &mut [T], a: &[T], b: &[T]) -> Result<()>;
}

/// An [`InplaceKernel`] as a candle `InplaceOp3` (`dst.inplace_op3(a, b, &Inplace(k))`).
/// The destination must be contiguous from offset 0.
pub(crate) struct Inplace<K>(pub K);

fn inplace_run<T: WithDType, K: InplaceKernel>(
    k: &K,
    dst: &mut [T],
    srcs: [&CpuStorage; 2],
    ls: [&Layout; 2],
) -> Result<()> {
    let [a, b] = srcs;
    let [la, lb] = ls;
    let a = host_slice(T::cpu_storage_as_slice(a)?, la, K::OPERANDS[1])?;
    let b = host_slice(T::cpu_storage_as_slice(b)?, lb, K::OPERANDS[2])?;
    k.run(dst, a, b)
}

impl<K: InplaceKernel> InplaceOp3 for Inplace<K> {
    fn name(&self) -> &'static str {
        K::NAME
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        if !l1.is_contiguous() || l1.start_offset() != 0 {
            candle_core::bail!("{}: non-contiguous {}", K::NAME, K::OPERANDS[0]);
        }
        let d = s1.dtype();
        if !matches!(d, DType::F32 | DType::F64) || s2.dtype() != d || s3.dtype() != d {
            candle_core::bail!("{}: f32 / f64 tensors of one dtype only", K::NAME);
        }
        match s1 {
            CpuStorage::F32(dst) => inplace_run(&self.0, dst.as_mut_slice(), [s2, s3], [l2, l3]),
            CpuStorage::F64(dst) => inplace_run(&self.0, dst.as_mut_slice(), [s2, s3], [l2, l3]),
            _ => candle_core::bail!("{}: f32 / f64 tensors of one dtype only", K::NAME),
        }
    }
}

/// Tensor-side dispatch: binds each named CPU tensor to its contiguous host slice
/// (`&[T]`, all of one dtype, f32 or f64), declares `type $t = f32` (or `f64`) and
/// evaluates `$body`, compiled once per dtype. An error naming `$what` for other dtypes,
/// mixed dtypes, non-CPU or non-contiguous tensors.
///
/// `with_host!("op backward", [x, g], |T| kernel::<T>(x, g))`
macro_rules! with_host {
    ($what:expr, [$($x:ident),+], |$t:ident| $body:expr) => {{
        $( let $x = $x.storage_and_layout(); )+
        let what: &str = $what;
        let dtypes = [$( $x.0.dtype() ),+];
        match dtypes[0] {
            candle_core::DType::F32 if dtypes.iter().all(|&d| d == candle_core::DType::F32) => {
                #[allow(dead_code)]
                type $t = f32;
                $( let $x = $crate::host::tensor_slice::<f32>(&$x.0, $x.1, what)?; )+
                $body
            }
            candle_core::DType::F64 if dtypes.iter().all(|&d| d == candle_core::DType::F64) => {
                #[allow(dead_code)]
                type $t = f64;
                $( let $x = $crate::host::tensor_slice::<f64>(&$x.0, $x.1, what)?; )+
                $body
            }
            _ => candle_core::bail!("{what}: f32 / f64 CPU tensors of one dtype only"),
        }
    }};
}
pub(crate) use with_host;

/// The contiguous host slice of a CPU tensor's storage of dtype `T` (for [`with_host!`]).
pub(crate) fn tensor_slice<'a, T: WithDType>(
    s: &'a candle_core::Storage,
    l: &Layout,
    what: &str,
) -> Result<&'a [T]> {
    match s {
        candle_core::Storage::Cpu(c) => host_slice(T::cpu_storage_as_slice(c)?, l, what),
        _ => candle_core::bail!("{what}: CPU tensors only"),
    }
}
