//! Fused CPU custom ops with their own exact backward, replacing chains of small candle
//! ops (each an allocation and a pass over memory, several more in the backward):
//!
//! * [`relu`], [`leaky_relu`]: one pass forward, one pass backward (gradient 0 at
//!   exactly 0 for ReLU, as PyTorch; LeakyReLU slope `a` for x < 0);
//! * [`prelu`]: PReLU with one learned slope (gradient of the slope accumulated in f64);
//! * [`att_pool`]: RandLA-Net's attentive pooling `Σ_k x·softmax_k(s)` over the last
//!   (neighbour) dimension in one op, backward `dx = g·p`, `ds = g·p·(x − y)`.
//!
//! Shapes are given per op; f32 or f64, CPU, contiguous operands (others are made
//! contiguous by the wrappers).

use candle_core::{Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::host::{with_host, Float, FloatOp};

/// Below this many elements the element-wise loops run on the calling thread.
const PAR_MIN: usize = 1 << 15;
const CHUNK: usize = 1 << 13;

/// `out[i] = f(a[i])`, in parallel chunks for large inputs.
fn map1<T: WithDType, F: Fn(T) -> T + Sync>(a: &[T], f: F) -> Vec<T> {
    let mut out = vec![T::zero(); a.len()];
    if a.len() >= PAR_MIN {
        out.par_chunks_mut(CHUNK).zip(a.par_chunks(CHUNK)).for_each(|(o, a)| {
            for (o, &a) in o.iter_mut().zip(a) {
                *o = f(a);
            }
        });
    } else {
        for (o, &a) in out.iter_mut().zip(a) {
            *o = f(a);
        }
    }
    out
}

/// `out[i] = f(a[i], b[i])`.
fn map2<T: WithDType, F: Fn(T, T) -> T + Sync>(a: &[T], b: &[T], f: F) -> Vec<T> {
    let mut out = vec![T::zero(); a.len()];
    if a.len() >= PAR_MIN {
        out.par_chunks_mut(CHUNK).zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK))).for_each(
            |(o, (a, b))| {
                for ((o, &a), &b) in o.iter_mut().zip(a).zip(b) {
                    *o = f(a, b);
                }
            },
        );
    } else {
        for ((o, &a), &b) in out.iter_mut().zip(a).zip(b) {
            *o = f(a, b);
        }
    }
    out
}

/// ReLU (`relu`: gradient only where x > 0) or LeakyReLU (1 for x ≥ 0, `a` below).
fn leaky_bwd<T: WithDType>(xs: &[T], gs: &[T], a: f64, relu: bool) -> Vec<T> {
    let (af, zero) = (T::from_f64(a), T::zero());
    map2(xs, gs, |x, g| {
        if relu {
            if x > zero {
                g
            } else {
                zero
            }
        } else if x >= zero {
            g
        } else {
            g * af
        }
    })
}

fn prelu_bwd_x<T: WithDType>(xs: &[T], gs: &[T], a: f64) -> Vec<T> {
    let (af, zero) = (T::from_f64(a), T::zero());
    map2(xs, gs, |x, g| if x > zero { g } else { g * af })
}

/// `[Σ_{x ≤ 0} g·x]`, accumulated in f64.
fn prelu_bwd_a<T: WithDType>(xs: &[T], gs: &[T]) -> Vec<T> {
    let s: f64 = xs
        .par_chunks(CHUNK)
        .zip(gs.par_chunks(CHUNK))
        .map(|(xc, gc)| {
            xc.iter()
                .zip(gc)
                .filter(|(x, _)| x.to_f64() <= 0.0)
                .map(|(x, g)| x.to_f64() * g.to_f64())
                .sum::<f64>()
        })
        .sum();
    vec![T::from_f64(s)]
}

/// LeakyReLU with slope `a` below 0; `a = 0` is ReLU (gradient 0 at exactly 0).
struct Leaky {
    a: f64,
}

impl FloatOp<1> for Leaky {
    const NAME: &'static str = "ffb6d-leaky-relu";

    fn fwd<T: WithDType>(&self, [x]: [&[T]; 1], [l]: [&Layout; 1]) -> Result<(Vec<T>, Shape)> {
        let (af, zero) = (T::from_f64(self.a), T::zero());
        Ok((map1(x, |x| if x >= zero { x } else { x * af }), l.shape().clone()))
    }

    fn bwd(&self, [x]: [&Tensor; 1], _y: &Tensor, g: &Tensor) -> Result<[Option<Tensor>; 1]> {
        let g = g.contiguous()?;
        let a = self.a;
        // ReLU (a = 0): gradient only where x > 0; LeakyReLU: 1 for x ≥ 0, a below.
        let relu = a == 0.0;
        let shape = x.shape();
        let t = with_host!("relu backward", [x, g], |T| {
            Tensor::from_vec(leaky_bwd(x, g, a, relu), shape, &candle_core::Device::Cpu)
        })?;
        Ok([Some(t)])
    }
}

/// ReLU whose gradient at exactly 0 is 0 (PyTorch). Any shape.
pub fn relu(x: &Tensor) -> Result<Tensor> {
    if super::portable::active(x) {
        return super::portable::leaky_relu(x, 0.0);
    }
    x.contiguous()?.apply_op1(Float(Leaky { a: 0.0 }))
}

/// LeakyReLU: `x` for x ≥ 0, `a·x` below (gradient 1 / `a`). Any shape.
pub fn leaky_relu(x: &Tensor, a: f64) -> Result<Tensor> {
    if super::portable::active(x) {
        return super::portable::leaky_relu(x, a);
    }
    x.contiguous()?.apply_op1(Float(Leaky { a }))
}

/// PReLU with one slope: `x` for x > 0, `a·x` otherwise.
struct Prelu;

impl FloatOp<2> for Prelu {
    const NAME: &'static str = "ffb6d-prelu";

    fn fwd<T: WithDType>(
        &self,
        [x, a]: [&[T]; 2],
        [l, _]: [&Layout; 2],
    ) -> Result<(Vec<T>, Shape)> {
        let Some(&a) = a.first() else { candle_core::bail!("prelu: empty slope") };
        let zero = T::zero();
        Ok((map1(x, |x| if x > zero { x } else { a * x }), l.shape().clone()))
    }

    fn bwd(&self, [x, a]: [&Tensor; 2], _y: &Tensor, g: &Tensor) -> Result<[Option<Tensor>; 2]> {
        let g = g.contiguous()?;
        let av = a.to_dtype(candle_core::DType::F64)?.flatten_all()?.to_vec1::<f64>()?[0];
        let dev = candle_core::Device::Cpu;
        let (xs, ash) = (x.shape(), a.shape());
        let (gx, ga) = with_host!("prelu backward", [x, g], |T| {
            let gx = Tensor::from_vec(prelu_bwd_x(x, g, av), xs, &dev)?;
            (gx, Tensor::from_vec(prelu_bwd_a(x, g), ash, &dev)?)
        });
        Ok([Some(gx), Some(ga)])
    }
}

/// PReLU with one learned slope `a` (shape `[1]`): `x` for x > 0, `a·x` otherwise.
pub fn prelu(x: &Tensor, a: &Tensor) -> Result<Tensor> {
    if a.elem_count() != 1 {
        candle_core::bail!("prelu: one slope expected, got shape {:?}", a.dims());
    }
    if super::portable::active(x) {
        return super::portable::prelu(x, a);
    }
    x.contiguous()?.apply_op2(&a.contiguous()?, Float(Prelu))
}

/// Attentive pooling over the last dimension: `x`, `s` `[R, K]` (R rows, any leading
/// dims) → `y` `[R]`, `y = Σ_k x_k·p_k`, `p = softmax(s)` (max subtracted).
struct AttPool;

/// Softmax of one row into `p` (in f64), returns nothing.
fn softmax_row<T: WithDType>(s: &[T], p: &mut [f64]) {
    let m = s.iter().fold(f64::NEG_INFINITY, |m, v| m.max(v.to_f64()));
    let mut z = 0.0;
    for (pi, v) in p.iter_mut().zip(s) {
        *pi = (v.to_f64() - m).exp();
        z += *pi;
    }
    for pi in p.iter_mut() {
        *pi /= z;
    }
}

fn att_fwd<T: WithDType>(x: &[T], s: &[T], k: usize) -> Vec<T> {
    let rows = x.len() / k;
    let mut y = vec![T::zero(); rows];
    y.par_chunks_mut(256).enumerate().for_each(|(ci, yc)| {
        let mut p = vec![0.0f64; k];
        for (j, yv) in yc.iter_mut().enumerate() {
            let r = ci * 256 + j;
            softmax_row(&s[r * k..(r + 1) * k], &mut p);
            let acc: f64 = x[r * k..(r + 1) * k].iter().zip(&p).map(|(a, b)| a.to_f64() * b).sum();
            *yv = T::from_f64(acc);
        }
    });
    y
}

/// (dx, ds) for upstream `g` `[R]`.
fn att_bwd<T: WithDType>(x: &[T], s: &[T], g: &[T], k: usize) -> (Vec<T>, Vec<T>) {
    let mut dx = vec![T::zero(); x.len()];
    let mut ds = vec![T::zero(); x.len()];
    let rows_per = 256;
    dx.par_chunks_mut(rows_per * k).zip(ds.par_chunks_mut(rows_per * k)).enumerate().for_each(
        |(ci, (dxc, dsc))| {
            let mut p = vec![0.0f64; k];
            for j in 0..dxc.len() / k {
                let r = ci * rows_per + j;
                let (xr, sr) = (&x[r * k..(r + 1) * k], &s[r * k..(r + 1) * k]);
                softmax_row(sr, &mut p);
                let y: f64 = xr.iter().zip(&p).map(|(a, b)| a.to_f64() * b).sum();
                let gv = g[r].to_f64();
                for i in 0..k {
                    dxc[j * k + i] = T::from_f64(gv * p[i]);
                    dsc[j * k + i] = T::from_f64(gv * p[i] * (xr[i].to_f64() - y));
                }
            }
        },
    );
    (dx, ds)
}

impl FloatOp<2> for AttPool {
    const NAME: &'static str = "ffb6d-att-pool";

    fn fwd<T: WithDType>(
        &self,
        [x, s]: [&[T]; 2],
        [lx, ls]: [&Layout; 2],
    ) -> Result<(Vec<T>, Shape)> {
        let dims = lx.shape().dims();
        if ls.shape().dims() != dims || dims.is_empty() {
            candle_core::bail!("att_pool: x {:?} vs scores {:?}", dims, ls.shape().dims());
        }
        let k = dims[dims.len() - 1];
        Ok((att_fwd(x, s, k), Shape::from(&dims[..dims.len() - 1])))
    }

    fn bwd(&self, [x, s]: [&Tensor; 2], _y: &Tensor, g: &Tensor) -> Result<[Option<Tensor>; 2]> {
        let g = g.contiguous()?;
        let k = x.dim(candle_core::D::Minus1)?;
        let shape = x.shape();
        let dev = candle_core::Device::Cpu;
        let (dx, ds) = with_host!("att_pool", [x, s, g], |T| {
            let (dx, ds) = att_bwd(x, s, g, k);
            (Tensor::from_vec(dx, shape, &dev)?, Tensor::from_vec(ds, shape, &dev)?)
        });
        Ok([Some(dx), Some(ds)])
    }
}

/// RandLA-Net's attentive pooling: `x`, `s` `[…, K]` → `[…]`,
/// `Σ_k x_k · softmax_k(s)` (softmax over the last dimension, max subtracted,
/// accumulated in f64). Exact backward for both operands.
pub fn att_pool(x: &Tensor, s: &Tensor) -> Result<Tensor> {
    if super::portable::active(x) {
        return super::portable::att_pool(x, s);
    }
    x.contiguous()?.apply_op2(&s.contiguous()?, Float(AttPool))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var, D};

    fn seq(n: usize, a: f64, b: f64) -> Vec<f64> {
        (0..n).map(|i| ((i as f64) * a + b).sin() * 2.0).collect()
    }

    /// Composed reference: `Σ_k x·softmax(s)` from candle ops.
    fn att_ref(x: &Tensor, s: &Tensor) -> Tensor {
        let m = s.detach().max_keepdim(D::Minus1).unwrap();
        let e = s.broadcast_sub(&m).unwrap().exp().unwrap();
        let p = e.broadcast_div(&e.sum_keepdim(D::Minus1).unwrap()).unwrap();
        x.mul(&p).unwrap().sum(D::Minus1).unwrap()
    }

    fn grads(
        f: impl Fn(&Tensor, &Tensor) -> Tensor,
        xv: &[f64],
        sv: &[f64],
        dims: &[usize],
    ) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let dev = Device::Cpu;
        let x = Var::from_vec(xv.to_vec(), dims, &dev).unwrap();
        let s = Var::from_vec(sv.to_vec(), dims, &dev).unwrap();
        let y = f(x.as_tensor(), s.as_tensor());
        let w = Tensor::from_vec(seq(y.elem_count(), 0.3, 0.1), y.dims(), &dev).unwrap();
        let g = y.mul(&w).unwrap().sum_all().unwrap().backward().unwrap();
        let v = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        (v(&y), v(g.get(&x).unwrap()), v(g.get(&s).unwrap()))
    }

    #[test]
    fn att_pool_matches_composed_ops_and_finite_differences() {
        let dims = [2usize, 3, 5, 4];
        let n: usize = dims.iter().product();
        let (xv, sv) = (seq(n, 0.37, 0.0), seq(n, 0.71, 0.5));
        let (y, gx, gs) = grads(|x, s| att_pool(x, s).unwrap(), &xv, &sv, &dims);
        let (yr, gxr, gsr) = grads(att_ref, &xv, &sv, &dims);
        for (a, b) in y.iter().zip(&yr).chain(gx.iter().zip(&gxr)).chain(gs.iter().zip(&gsr)) {
            assert!((a - b).abs() < 1e-12, "{a} vs composed {b}");
        }
        // central differences of L = Σ w·y in s
        let dev = Device::Cpu;
        let w = Tensor::from_vec(seq(n / 4, 0.3, 0.1), &dims[..3], &dev).unwrap();
        let loss = |sv: &[f64]| -> f64 {
            let x = Tensor::from_slice(&xv, &dims, &dev).unwrap();
            let s = Tensor::from_slice(sv, &dims, &dev).unwrap();
            att_pool(&x, &s).unwrap().mul(&w).unwrap().sum_all().unwrap().to_scalar().unwrap()
        };
        for i in (0..n).step_by(7) {
            let (mut p, mut m) = (sv.clone(), sv.clone());
            p[i] += 1e-6;
            m[i] -= 1e-6;
            let fd = (loss(&p) - loss(&m)) / 2e-6;
            assert!((fd - gs[i]).abs() < 1e-8, "ds[{i}]: fd {fd} vs {}", gs[i]);
        }
    }

    #[test]
    fn activations_match_masked_products() {
        let dev = Device::Cpu;
        let xv = vec![-2.0f64, -0.5, 0.0, 1.5, 3.0, -0.0];
        let x = Var::from_vec(xv.clone(), 6, &dev).unwrap();
        let a = Var::from_vec(vec![0.25f64], 1, &dev).unwrap();
        let gw = Tensor::from_vec(vec![1.0f64, 2.0, 3.0, 4.0, 5.0, 6.0], 6, &dev).unwrap();
        let run = |y: Tensor| {
            let g = y.mul(&gw).unwrap().sum_all().unwrap().backward().unwrap();
            (y.to_vec1::<f64>().unwrap(), g)
        };
        let (y, g) = run(relu(x.as_tensor()).unwrap());
        assert_eq!(y, vec![0.0, 0.0, 0.0, 1.5, 3.0, 0.0]);
        assert_eq!(
            g.get(&x).unwrap().to_vec1::<f64>().unwrap(),
            vec![0.0, 0.0, 0.0, 4.0, 5.0, 0.0]
        );
        let (y, g) = run(leaky_relu(x.as_tensor(), 0.2).unwrap());
        assert_eq!(y, vec![-0.4, -0.1, 0.0, 1.5, 3.0, 0.0]);
        let gl = g.get(&x).unwrap().to_vec1::<f64>().unwrap();
        assert_eq!(gl, vec![0.2, 0.4, 3.0, 4.0, 5.0, 6.0]);
        let (y, g) = run(prelu(x.as_tensor(), a.as_tensor()).unwrap());
        assert_eq!(y, vec![-0.5, -0.125, 0.0, 1.5, 3.0, 0.0]);
        assert_eq!(
            g.get(&x).unwrap().to_vec1::<f64>().unwrap(),
            vec![0.25, 0.5, 0.75, 4.0, 5.0, 1.5]
        );
        // dL/da = Σ_{x ≤ 0} w·x = −2·1 − 0.5·2 + 0 + 0 = −3
        assert_eq!(g.get(&a).unwrap().to_vec1::<f64>().unwrap(), vec![-3.0]);
        // large input takes the parallel path and agrees with the serial formula
        let big: Vec<f32> = (0..100_000).map(|i| ((i as f32) * 0.013).sin()).collect();
        let t = Tensor::from_vec(big.clone(), big.len(), &dev).unwrap();
        let y = leaky_relu(&t, 0.2).unwrap().to_vec1::<f32>().unwrap();
        for (a, b) in y.iter().zip(&big) {
            assert_eq!(*a, if *b >= 0.0 { *b } else { b * 0.2 });
        }
    }
}
