//! Train-mode BatchNorm as one custom op with an analytic backward.
//!
//! Composed from candle ops, a train-mode BatchNorm costs ~15 tensor ops forward and
//! more backward, and candle reduces over the batch and spatial dims (0 and 2 of
//! `[B, C, L]`) on a slow per-element path, for the statistics and for every
//! broadcast's gradient. [`batch_norm_train_stats`] computes the batch statistics in f64
//! (as PyTorch's CPU BatchNorm does for float32), normalises in one pass, and its
//! backward is the closed form
//! `dx = γ·σ⁻¹·(dy − mean(dy) − x̂·mean(dy·x̂))`, `dγ = Σ dy·x̂`, `dβ = Σ dy`
//! (sums over batch and positions, accumulated in f64).
//!
//! Shapes: `x` `[B, C, L…]` (any trailing dims, taken as one of length L: no reshape
//! node, whose backward would cost candle a zero-fill and an add of the whole
//! gradient), `γ`, `β` `[C]`; biased variance (normalisation), as PyTorch uses for
//! the forward.

use candle_core::{Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;
use std::sync::{Arc, Mutex};

use crate::host::{with_host, Float, FloatOp};

/// Per-channel (mean, biased variance) written by the forward.
type StatsSink = Arc<Mutex<Vec<(f64, f64)>>>;

struct BnTrain {
    eps: f64,
    /// Receives the per-channel (mean, biased variance) of the forward, when given.
    sink: Option<StatsSink>,
    /// The forward's per-channel (mean, 1/σ), reused by the backward.
    saved: Mutex<Vec<(f64, f64)>>,
    /// An activation applied to the normalised output in the same op: `Some(a)` is
    /// LeakyReLU with slope `a` (1 for z ≥ 0), `Some(0.0)` ReLU (gradient only where
    /// z > 0) — the arithmetic of `fused::leaky_relu` / `fused::relu`.
    act: Option<f64>,
}

/// `act(z)` as `fused::Leaky` computes it: `z` for z ≥ 0, else `z·a`.
fn act_fwd<T: WithDType>(z: T, af: T) -> T {
    if z >= T::zero() {
        z
    } else {
        z * af
    }
}

/// The gradient through `act` at `z` (see [`BnTrain::act`]).
fn act_bwd<T: WithDType>(z: T, g: T, a: f64, af: T) -> T {
    let zero = T::zero();
    if a == 0.0 {
        if z > zero {
            g
        } else {
            zero
        }
    } else if z >= zero {
        g
    } else {
        g * af
    }
}

/// Per-channel (mean, 1/sqrt(var + eps)) of `x` `[B, C, L]`, in f64.
fn stats<T: WithDType>(x: &[T], (b, c, l): (usize, usize, usize), eps: f64) -> Vec<(f64, f64)> {
    let n = (b * l) as f64;
    (0..c)
        .into_par_iter()
        .map(|ci| {
            let plane = |bi: usize| &x[(bi * c + ci) * l..(bi * c + ci + 1) * l];
            let s: f64 = (0..b).map(|bi| plane(bi).iter().map(|v| v.to_f64()).sum::<f64>()).sum();
            let mean = s / n;
            let ss: f64 = (0..b)
                .map(|bi| plane(bi).iter().map(|v| (v.to_f64() - mean).powi(2)).sum::<f64>())
                .sum();
            (mean, 1.0 / (ss / n + eps).sqrt())
        })
        .collect()
}

fn forward_stats<T: WithDType>(
    x: &[T],
    g: &[T],
    bt: &[T],
    dims: (usize, usize, usize),
    eps: f64,
    sink: Option<&Mutex<Vec<(f64, f64)>>>,
    saved: &Mutex<Vec<(f64, f64)>>,
    act: Option<f64>,
) -> Vec<T> {
    let (_, c, l) = dims;
    let st = stats(x, dims, eps);
    if let Ok(mut guard) = saved.lock() {
        guard.clone_from(&st);
    }
    if let Some(sink) = sink {
        let v: Vec<(f64, f64)> = st.iter().map(|&(m, inv)| (m, 1.0 / (inv * inv) - eps)).collect();
        if let Ok(mut guard) = sink.lock() {
            *guard = v;
        }
    }
    let mut y = vec![T::from_f64(0.0); x.len()];
    y.par_chunks_mut(l).zip(x.par_chunks(l)).enumerate().for_each(|(p, (yp, xp))| {
        let ci = p % c;
        let (mean, inv) = st[ci];
        let (gc, bc) = (g[ci].to_f64() * inv, bt[ci].to_f64());
        for (yv, xv) in yp.iter_mut().zip(xp) {
            *yv = T::from_f64((xv.to_f64() - mean) * gc + bc);
        }
        if let Some(a) = act {
            let af = T::from_f64(a);
            for yv in yp.iter_mut() {
                *yv = act_fwd(*yv, af);
            }
        }
    });
    y
}

/// The gradient at the normalised output z (before `act`) from the gradient `dy` after
/// it; z recomputed exactly as the forward computes it.
fn dz_through_act<T: WithDType>(
    x: &[T],
    (g, bt): (&[T], &[T]),
    dy: &[T],
    (c, l): (usize, usize),
    st: &[(f64, f64)],
    a: f64,
) -> Vec<T> {
    let af = T::from_f64(a);
    let mut dz = vec![T::zero(); x.len()];
    dz.par_chunks_mut(l).enumerate().for_each(|(p, dp)| {
        let ci = p % c;
        let (mean, inv) = st[ci];
        let (gc, bc) = (g[ci].to_f64() * inv, bt[ci].to_f64());
        let o = p * l;
        for (i, dv) in dp.iter_mut().enumerate() {
            let z = T::from_f64((x[o + i].to_f64() - mean) * gc + bc);
            *dv = act_bwd(z, dy[o + i], a, af);
        }
    });
    dz
}

/// Returns (dx `[B, C, L]`, dγ `[C]`, dβ `[C]`).
fn backward<T: WithDType>(
    x: &[T],
    g: &[T],
    dy: &[T],
    dims: (usize, usize, usize),
    st: &[(f64, f64)],
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let (b, c, l) = dims;
    let n = (b * l) as f64;
    let sums: Vec<(f64, f64)> = (0..c)
        .into_par_iter()
        .map(|ci| {
            let (mean, inv) = st[ci];
            let (mut sdy, mut sdyx) = (0.0, 0.0);
            for bi in 0..b {
                let o = (bi * c + ci) * l;
                for (xv, dv) in x[o..o + l].iter().zip(&dy[o..o + l]) {
                    let d = dv.to_f64();
                    sdy += d;
                    sdyx += d * (xv.to_f64() - mean) * inv;
                }
            }
            (sdy, sdyx)
        })
        .collect();
    let mut dx = vec![T::from_f64(0.0); x.len()];
    dx.par_chunks_mut(l).enumerate().for_each(|(p, dp)| {
        let ci = p % c;
        let (mean, inv) = st[ci];
        let (sdy, sdyx) = sums[ci];
        let k = g[ci].to_f64() * inv;
        let o = p * l;
        for (i, dv) in dp.iter_mut().enumerate() {
            let xh = (x[o + i].to_f64() - mean) * inv;
            *dv = T::from_f64(k * (dy[o + i].to_f64() - sdy / n - xh * sdyx / n));
        }
    });
    let dg = sums.iter().map(|s| T::from_f64(s.1)).collect();
    let db = sums.iter().map(|s| T::from_f64(s.0)).collect();
    (dx, dg, db)
}

/// `[B, C, L…]` as (B, C, L = the product of the trailing dims).
pub(super) fn bcl(dims: &[usize]) -> Result<(usize, usize, usize)> {
    match dims {
        [b, c, rest @ ..] => Ok((*b, *c, rest.iter().product())),
        _ => candle_core::bail!("batch_norm: input {dims:?} must be [B, C, …]"),
    }
}

impl FloatOp<3> for BnTrain {
    const NAME: &'static str = "ffb6d-batch-norm-train";

    fn fwd<T: WithDType>(
        &self,
        [x, g, b]: [&[T]; 3],
        [l1, l2, l3]: [&Layout; 3],
    ) -> Result<(Vec<T>, Shape)> {
        let _p = super::prof::scope("op.bn.fwd");
        let dims = bcl(l1.dims())?;
        if l2.shape().elem_count() != dims.1 || l3.shape().elem_count() != dims.1 {
            candle_core::bail!("batch_norm: {} channels vs γ/β of {:?}", dims.1, l2.shape());
        }
        let y = forward_stats(x, g, b, dims, self.eps, self.sink.as_deref(), &self.saved, self.act);
        Ok((y, l1.shape().clone()))
    }

    fn bwd(
        &self,
        [x, g, bt]: [&Tensor; 3],
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<[Option<Tensor>; 3]> {
        let _p = super::prof::scope("op.bn.bwd");
        let dims = bcl(x.dims())?;
        let (dev, xshape) = (x.device(), x.shape());
        let gshape = g.shape();
        let dy = dy.contiguous()?;
        let saved = self.saved.lock().map(|v| v.clone()).unwrap_or_default();
        let act = self.act;
        let (dx, dg, db) = with_host!("batch_norm", [x, g, bt, dy], |T| {
            // the forward's statistics, or recomputed (same formula) if absent
            let st = if saved.len() == dims.1 { saved } else { stats(x, dims, self.eps) };
            let dz = act.map(|a| dz_through_act(x, (g, bt), dy, (dims.1, dims.2), &st, a));
            let (dx, dg, db) = backward(x, g, dz.as_deref().unwrap_or(dy), dims, &st);
            (
                Tensor::from_vec(dx, xshape, dev)?,
                Tensor::from_vec(dg, dims.1, dev)?,
                Tensor::from_vec(db, dims.1, dev)?,
            )
        });
        Ok([Some(dx), Some(dg.reshape(gshape)?), Some(db.reshape(gshape)?)])
    }
}

/// Train-mode BatchNorm of `x` `[B, C, L…]` (statistics over all but C) with batch statistics (biased variance,
/// computed in f64), affine `γ`, `β` `[C]`; output `[B, C, L]` in `x`'s dtype (f32/f64).
#[cfg(test)]
pub fn batch_norm_train(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<Tensor> {
    if super::portable::active(x) {
        return Ok(super::portable::batch_norm_train(x, gamma, beta, eps, None)?.0);
    }
    x.contiguous()?.apply_op3(
        &gamma.contiguous()?,
        &beta.contiguous()?,
        Float(BnTrain { eps, sink: None, saved: Mutex::new(Vec::new()), act: None }),
    )
}

/// As [`batch_norm_train`], also returning the batch's per-channel (mean, biased
/// variance) in f64 (for the running statistics), with an optional activation in the
/// same op (`act`: LeakyReLU slope, 0 = ReLU; see `BnTrain::act`).
pub fn batch_norm_train_stats(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    act: Option<f64>,
) -> Result<(Tensor, Vec<(f64, f64)>)> {
    if super::portable::active(x) {
        return super::portable::batch_norm_train(x, gamma, beta, eps, act);
    }
    let sink = Arc::new(Mutex::new(Vec::new()));
    let op = Float(BnTrain { eps, sink: Some(sink.clone()), saved: Mutex::new(Vec::new()), act });
    let y = x.contiguous()?.apply_op3(&gamma.contiguous()?, &beta.contiguous()?, op)?;
    let st = sink.lock().map(|g| g.clone()).unwrap_or_default();
    Ok((y, st))
}

/// Eval-mode BatchNorm with the running statistics folded into per-channel `α`, `β`
/// (`α = γ/√(var + eps)`, `β = b − mean·α`, computed by the caller) and an optional
/// activation, in one pass: `y = act(x·α_c + β_c)`, each product and sum rounded in
/// the dtype — the arithmetic of `x.broadcast_mul(α).broadcast_add(β)` followed by
/// `fused::relu` / `fused::leaky_relu`, without their intermediate tensors.
struct BnEval {
    act: Option<f64>,
}

/// `z = x·α_c + β_c` for one element `x` of channel `c` (rounded after each operation).
fn eval_z<T: WithDType>(xv: T, a: T, b: T) -> T {
    xv * a + b
}

impl FloatOp<3> for BnEval {
    const NAME: &'static str = "ffb6d-batch-norm-eval";

    fn fwd<T: WithDType>(
        &self,
        [x, a, b]: [&[T]; 3],
        [l1, l2, l3]: [&Layout; 3],
    ) -> Result<(Vec<T>, Shape)> {
        let (_, c, l) = bcl(l1.dims())?;
        if l2.shape().elem_count() != c || l3.shape().elem_count() != c {
            candle_core::bail!("batch_norm_eval: {c} channels vs α/β of {:?}", l2.shape());
        }
        let mut y = vec![T::zero(); x.len()];
        let act = self.act.map(T::from_f64);
        y.par_chunks_mut(l.max(1)).zip(x.par_chunks(l.max(1))).enumerate().for_each(
            |(p, (yp, xp))| {
                let (ac, bc) = (a[p % c], b[p % c]);
                for (yv, &xv) in yp.iter_mut().zip(xp) {
                    let z = eval_z(xv, ac, bc);
                    *yv = match act {
                        Some(af) => act_fwd(z, af),
                        None => z,
                    };
                }
            },
        );
        Ok((y, l1.shape().clone()))
    }

    fn bwd(
        &self,
        [x, a, b]: [&Tensor; 3],
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<[Option<Tensor>; 3]> {
        let (_, c, l) = bcl(x.dims())?;
        let (dev, xshape, ashape) = (x.device(), x.shape(), a.shape());
        let dy = dy.contiguous()?;
        let slope = self.act;
        let (dx, da, db) = with_host!("batch_norm_eval", [x, a, b, dy], |T| {
            let l = l.max(1);
            // dz = dy through the activation at z (recomputed as the forward does).
            let dz: Vec<T> = match slope {
                None => dy.to_vec(),
                Some(s) => {
                    let af = T::from_f64(s);
                    x.iter()
                        .zip(dy)
                        .enumerate()
                        .map(|(i, (&xv, &g))| {
                            let ch = (i / l) % c;
                            act_bwd(eval_z(xv, a[ch], b[ch]), g, s, af)
                        })
                        .collect()
                }
            };
            let dx: Vec<T> = dz.iter().enumerate().map(|(i, &g)| g * a[(i / l) % c]).collect();
            let (mut da, mut db) = (vec![0f64; c], vec![0f64; c]);
            for (p, (gp, xp)) in dz.chunks(l).zip(x.chunks(l)).enumerate() {
                for (&g, &xv) in gp.iter().zip(xp) {
                    da[p % c] += g.to_f64() * xv.to_f64();
                    db[p % c] += g.to_f64();
                }
            }
            let cast = |v: Vec<f64>| v.into_iter().map(T::from_f64).collect::<Vec<T>>();
            (
                Tensor::from_vec(dx, xshape, dev)?,
                Tensor::from_vec(cast(da), c, dev)?,
                Tensor::from_vec(cast(db), c, dev)?,
            )
        });
        Ok([Some(dx), Some(da.reshape(ashape)?), Some(db.reshape(ashape)?)])
    }
}

/// Eval-mode BatchNorm of `x` `[B, C, L…]` with folded per-channel `alpha`, `beta`
/// (`[C]`, `x`'s dtype) and an optional activation (LeakyReLU slope, 0 = ReLU; see
/// [`BnEval`]), as one op with a backward.
pub fn batch_norm_eval(
    x: &Tensor,
    alpha: &Tensor,
    beta: &Tensor,
    act: Option<f64>,
) -> Result<Tensor> {
    if super::portable::active(x) {
        return super::portable::batch_norm_eval(x, alpha, beta, act);
    }
    x.contiguous()?.apply_op3(&alpha.contiguous()?, &beta.contiguous()?, Float(BnEval { act }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// BatchNorm + activation in one op equals BatchNorm then the activation op, bit for
    /// bit, forward and all three gradients (ReLU and LeakyReLU).
    #[test]
    fn fused_activation_equals_the_two_ops() {
        let dev = Device::Cpu;
        let (b, c, l) = (2usize, 3usize, 7usize);
        let xv: Vec<f64> = (0..b * c * l).map(|i| ((i as f64) * 0.61).sin() * 1.5).collect();
        let wt: Vec<f64> = (0..b * c * l).map(|i| ((i as f64) * 0.29).cos()).collect();
        let wt = Tensor::from_vec(wt, (b, c, l), &dev).unwrap();
        for a in [0.0, 0.2] {
            let x = Var::from_vec(xv.clone(), (b, c, l), &dev).unwrap();
            let g = Var::from_vec(vec![0.7, -1.2, 1.5], c, &dev).unwrap();
            let bt = Var::from_vec(vec![0.1, 0.0, -0.4], c, &dev).unwrap();
            let (xt, gt, btt) = (x.as_tensor(), g.as_tensor(), bt.as_tensor());
            let (fused, _) = batch_norm_train_stats(xt, gt, btt, 1e-5, Some(a)).unwrap();
            let (z, _) = batch_norm_train_stats(xt, gt, btt, 1e-5, None).unwrap();
            let two = if a == 0.0 {
                super::super::fused::relu(&z).unwrap()
            } else {
                super::super::fused::leaky_relu(&z, a).unwrap()
            };
            let v = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f64>().unwrap();
            assert_eq!(v(&fused), v(&two), "forward, slope {a}");
            assert!(v(&fused).iter().any(|&y| y <= 0.0), "some inputs are clipped");
            let gf = fused.mul(&wt).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = two.mul(&wt).unwrap().sum_all().unwrap().backward().unwrap();
            for var in [&x, &g, &bt] {
                let (p, q) = (gf.get(var).unwrap(), g2.get(var).unwrap());
                assert_eq!(v(p), v(q), "gradient, slope {a}");
            }
        }
    }

    /// The eval op equals `x·α + β` by broadcast ops then the activation op, bit for bit
    /// (f32 and f64); its gradients equal the composition's to 1e-12.
    #[test]
    fn eval_op_equals_the_composed_ops() {
        let dev = Device::Cpu;
        let (b, c, l) = (2usize, 3usize, 7usize);
        let xv: Vec<f64> = (0..b * c * l).map(|i| ((i as f64) * 0.61).sin() * 1.5).collect();
        let wt: Vec<f64> = (0..b * c * l).map(|i| ((i as f64) * 0.29).cos()).collect();
        let wt = Tensor::from_vec(wt, (b, c, l), &dev).unwrap();
        for dt in [candle_core::DType::F32, candle_core::DType::F64] {
            for act in [None, Some(0.0), Some(0.2)] {
                let x = Var::from_vec(xv.clone(), (b, c, l), &dev).unwrap();
                let a = Var::from_vec(vec![0.7, -1.2, 1.5], c, &dev).unwrap();
                let bt = Var::from_vec(vec![0.1, 0.0, -0.4], c, &dev).unwrap();
                let cast = |t: &Tensor| t.to_dtype(dt).unwrap();
                let (xt, at, btt) =
                    (cast(x.as_tensor()), cast(a.as_tensor()), cast(bt.as_tensor()));
                let fused = batch_norm_eval(&xt, &at, &btt, act).unwrap();
                let z = xt
                    .broadcast_mul(&at.reshape((1, c, 1)).unwrap())
                    .unwrap()
                    .broadcast_add(&btt.reshape((1, c, 1)).unwrap())
                    .unwrap();
                let two = match act {
                    None => z,
                    Some(0.0) => super::super::fused::relu(&z).unwrap(),
                    Some(s) => super::super::fused::leaky_relu(&z, s).unwrap(),
                };
                let v = |t: &Tensor| {
                    t.to_dtype(candle_core::DType::F64)
                        .unwrap()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f64>()
                        .unwrap()
                };
                assert_eq!(v(&fused), v(&two), "forward, {dt:?}, act {act:?}");
                if act.is_some() {
                    assert!(v(&fused).iter().any(|&y| y <= 0.0), "some inputs are clipped");
                }
                let wtd = cast(&wt);
                let gf = fused.mul(&wtd).unwrap().sum_all().unwrap().backward().unwrap();
                let g2 = two.mul(&wtd).unwrap().sum_all().unwrap().backward().unwrap();
                let tol = if dt == candle_core::DType::F64 { 1e-12 } else { 1e-5 };
                for var in [&x, &a, &bt] {
                    let (p, q) = (v(gf.get(var).unwrap()), v(g2.get(var).unwrap()));
                    for (pi, qi) in p.iter().zip(&q) {
                        assert!(
                            (pi - qi).abs() <= tol * (1.0 + qi.abs()),
                            "gradient {pi} vs {qi}, {dt:?}, act {act:?}"
                        );
                    }
                }
            }
        }
    }

    /// Forward against the textbook formula; all three gradients against central
    /// finite differences (f64).
    #[test]
    fn matches_formula_and_finite_differences() {
        let dev = Device::Cpu;
        let (b, c, l) = (2usize, 3usize, 5usize);
        let xv: Vec<f64> = (0..b * c * l).map(|i| ((i as f64) * 0.37).sin() * 2.0 + 0.3).collect();
        let gv = vec![0.7, -1.2, 1.5];
        let bv = vec![0.1, 0.0, -0.4];
        let wt = Tensor::from_vec(
            (0..b * c * l).map(|i| ((i as f64) * 0.91).cos()).collect::<Vec<_>>(),
            (b, c, l),
            &dev,
        )
        .unwrap();
        let eps = 1e-5;
        let loss = |xs: &[f64], gs: &[f64], bs: &[f64]| -> f64 {
            // composed reference: (x − mean)/sqrt(var + eps)·γ + β, biased var
            let x = Tensor::from_slice(xs, (b, c, l), &dev).unwrap();
            let g = Tensor::from_slice(gs, (1, c, 1), &dev).unwrap();
            let bt = Tensor::from_slice(bs, (1, c, 1), &dev).unwrap();
            let n = (b * l) as f64;
            let mean = (x.sum_keepdim((0, 2)).unwrap() / n).unwrap();
            let xc = x.broadcast_sub(&mean).unwrap();
            let var = (xc.sqr().unwrap().sum_keepdim((0, 2)).unwrap() / n).unwrap();
            let y = xc
                .broadcast_div(&(var + eps).unwrap().sqrt().unwrap())
                .unwrap()
                .broadcast_mul(&g)
                .unwrap()
                .broadcast_add(&bt)
                .unwrap();
            y.mul(&wt).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
        };
        let x = Var::from_vec(xv.clone(), (b, c, l), &dev).unwrap();
        let g = Var::from_vec(gv.clone(), c, &dev).unwrap();
        let bt = Var::from_vec(bv.clone(), c, &dev).unwrap();
        let y = batch_norm_train(x.as_tensor(), g.as_tensor(), bt.as_tensor(), eps).unwrap();
        let l0 = y.mul(&wt).unwrap().sum_all().unwrap();
        assert!((l0.to_scalar::<f64>().unwrap() - loss(&xv, &gv, &bv)).abs() < 1e-12);
        let grads = l0.backward().unwrap();
        let get = |v: &Var| grads.get(v).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let (gx, gg, gb) = (get(&x), get(&g), get(&bt));
        let h = 1e-6;
        for i in 0..xv.len() {
            let (mut p, mut m) = (xv.clone(), xv.clone());
            p[i] += h;
            m[i] -= h;
            let fd = (loss(&p, &gv, &bv) - loss(&m, &gv, &bv)) / (2.0 * h);
            assert!((fd - gx[i]).abs() < 1e-7, "dx[{i}] fd {fd} vs {}", gx[i]);
        }
        for i in 0..c {
            let (mut p, mut m) = (gv.clone(), gv.clone());
            p[i] += h;
            m[i] -= h;
            let fd = (loss(&xv, &p, &bv) - loss(&xv, &m, &bv)) / (2.0 * h);
            assert!((fd - gg[i]).abs() < 1e-7, "dγ[{i}] fd {fd} vs {}", gg[i]);
            let (mut p, mut m) = (bv.clone(), bv.clone());
            p[i] += h;
            m[i] -= h;
            let fd = (loss(&xv, &gv, &p) - loss(&xv, &gv, &m)) / (2.0 * h);
            assert!((fd - gb[i]).abs() < 1e-7, "dβ[{i}] fd {fd} vs {}", gb[i]);
        }
    }
}
