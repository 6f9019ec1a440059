//! Fused CPU kernels (candle custom ops) for the two hot spots of the network.
//!
//! candle 0.11's generic ops are slow on CPU for reductions over rows and for
//! broadcasting per-channel parameters (their backward reduces over a strided dimension):
//! a train-mode `candle_nn::BatchNorm` on a 9,600×16 matrix took ≈ 96 ms forward +
//! backward, and gather + add + ReLU + max over 16 neighbours of 3,072×64 points
//! ≈ 100 ms. These two ops do the same maths in one or two passes over memory.

use std::sync::{Arc, Mutex};

use candle_core::cpu::kernels::VecOps;
use candle_core::{DType, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::host::{Float, FloatOp};

fn lock<T>(m: &Mutex<T>) -> Result<std::sync::MutexGuard<'_, T>> {
    m.lock().map_err(|_| candle_core::Error::Msg("custom-op cache lock poisoned".into()))
}

/// Fused local aggregation over self-neighbourhoods:
///
/// out[i, c] = max_{j < k} ReLU(G[knn[i·k + j], c] + Σ_d rel[i·k + j, d] · W[c, d])
///
/// with `G` (R_g, C) per-point features, `rel` (R·k, D) relative-position codes and `W`
/// (C, D) the position weights; `knn` (R·k, point-major) are rows of `G`. Output (R, C).
/// Backward: the gradient of each output goes to the arg-max neighbour (the first one on
/// ties), and nowhere when the maximum is ≤ 0 (ReLU inactive); `rel` gets none.
pub(crate) struct KnnMaxPool {
    knn: Arc<Vec<u32>>,
    k: usize,
    /// Arg-max neighbour slot j of every (i, c), written by the forward pass.
    argmax: Mutex<Vec<u32>>,
}

impl KnnMaxPool {
    /// `g` (R_g, C), `rel` (R·k, D), `w` (C, D) → (R, C); `knn` holds R·k rows of `g`.
    pub(crate) fn apply(
        g: &Tensor,
        rel: &Tensor,
        w: &Tensor,
        knn: Arc<Vec<u32>>,
        k: usize,
    ) -> Result<Tensor> {
        let op = KnnMaxPool { knn, k, argmax: Mutex::new(Vec::new()) };
        g.contiguous()?.apply_op3(&rel.contiguous()?, &w.contiguous()?, Float(op))
    }
}

impl FloatOp<3> for KnnMaxPool {
    const NAME: &'static str = "knn-max-pool";
    const DTYPES: &'static [DType] = &[DType::F32];

    fn fwd<T: WithDType>(
        &self,
        [g, rel, w]: [&[T]; 3],
        [l1, l2, l3]: [&Layout; 3],
    ) -> Result<(Vec<T>, Shape)> {
        let (rg, c) = l1.shape().dims2()?;
        let (rk, d) = l2.shape().dims2()?;
        let (cw, dw) = l3.shape().dims2()?;
        let k = self.k;
        if k == 0 || rk % k != 0 || rk != self.knn.len() || cw != c || dw != d {
            candle_core::bail!(
                "knn-max-pool: G {rg}×{c}, rel {rk}×{d}, W {cw}×{dw}, {} indices, k = {k}",
                self.knn.len()
            );
        }
        if let Some(&bad) = self.knn.iter().find(|&&r| r as usize >= rg) {
            candle_core::bail!("knn-max-pool: neighbour row {bad} ≥ {rg}");
        }
        let r = rk / k;
        // Wᵀ (D, C) so that the inner loops run over contiguous channels.
        let mut wt = vec![T::zero(); d * c];
        for ch in 0..c {
            for dd in 0..d {
                wt[dd * c + ch] = w[ch * d + dd];
            }
        }
        let mut out = vec![T::zero(); r * c];
        let mut arg = vec![0u32; r * c];
        out.par_chunks_mut(c).zip(arg.par_chunks_mut(c)).enumerate().for_each_init(
            || vec![T::zero(); c],
            |v, (i, (o, a))| {
                o.fill(T::from_f64(f64::NEG_INFINITY));
                for j in 0..k {
                    let slot = i * k + j;
                    let row = self.knn[slot] as usize;
                    v.copy_from_slice(&g[row * c..(row + 1) * c]);
                    for (dd, &x) in rel[slot * d..(slot + 1) * d].iter().enumerate() {
                        for (vc, &wc) in v.iter_mut().zip(&wt[dd * c..(dd + 1) * c]) {
                            *vc += x * wc;
                        }
                    }
                    for ((oc, ac), &vc) in o.iter_mut().zip(a.iter_mut()).zip(v.iter()) {
                        if vc > *oc {
                            *oc = vc;
                            *ac = j as u32;
                        }
                    }
                }
                for x in o.iter_mut() {
                    *x = VecOps::max(*x, T::zero());
                }
            },
        );
        *lock(&self.argmax)? = arg;
        Ok((out, Shape::from((r, c))))
    }

    fn bwd(
        &self,
        [g, rel, w]: [&Tensor; 3],
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<[Option<Tensor>; 3]> {
        let (rg, c) = g.dims2()?;
        let (_, d) = rel.dims2()?;
        let rel_v = rel.flatten_all()?.to_vec1::<f32>()?;
        let res_v = res.flatten_all()?.to_vec1::<f32>()?;
        let grad_v = grad.flatten_all()?.to_vec1::<f32>()?;
        let arg = lock(&self.argmax)?;
        if arg.len() != res_v.len() {
            candle_core::bail!("knn-max-pool: backward without forward");
        }
        let k = self.k;
        let mut dg = vec![0f32; rg * c];
        let mut dw = vec![0f32; c * d];
        for (idx, (&gv, &ov)) in grad_v.iter().zip(&res_v).enumerate() {
            if ov <= 0.0 || gv == 0.0 {
                continue;
            }
            let (i, ch) = (idx / c, idx % c);
            let slot = i * k + arg[idx] as usize;
            dg[self.knn[slot] as usize * c + ch] += gv;
            for (dwv, x) in
                dw[ch * d..(ch + 1) * d].iter_mut().zip(&rel_v[slot * d..(slot + 1) * d])
            {
                *dwv += gv * x;
            }
        }
        let dev = g.device();
        Ok([
            Some(Tensor::from_vec(dg, (rg, c), dev)?),
            None,
            Some(Tensor::from_vec(dw, w.shape(), dev)?),
        ])
    }
}

/// Batch statistics of one train-mode batch-norm call: per-channel mean and biased variance.
pub(crate) type BnStats = Arc<Mutex<Option<(Vec<f32>, Vec<f32>)>>>;

/// Train-mode batch normalisation over the rows of a (R, C) matrix:
/// y = γ · (x − μ) / √(σ² + ε) + β with μ, σ² (biased) the per-column batch statistics.
/// Inputs x (R, C), γ (C), β (C). The batch statistics are published through `stats`
/// (for the running averages). Backward is the closed form of the BN gradient.
pub(crate) struct RowBatchNorm {
    eps: f64,
    stats: BnStats,
    /// (mean, 1/√(var+ε)) per channel, written by the forward pass.
    cache: Mutex<(Vec<f64>, Vec<f64>)>,
}

impl RowBatchNorm {
    pub(crate) fn apply(
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        eps: f64,
        stats: BnStats,
    ) -> Result<Tensor> {
        let op = RowBatchNorm { eps, stats, cache: Mutex::new((Vec::new(), Vec::new())) };
        x.contiguous()?.apply_op3(gamma, beta, Float(op))
    }
}

impl FloatOp<3> for RowBatchNorm {
    const NAME: &'static str = "row-batch-norm";
    const DTYPES: &'static [DType] = &[DType::F32];

    fn fwd<T: WithDType>(
        &self,
        [x, gamma, beta]: [&[T]; 3],
        [l1, _, _]: [&Layout; 3],
    ) -> Result<(Vec<T>, Shape)> {
        let (r, c) = l1.shape().dims2()?;
        if gamma.len() != c || beta.len() != c || r < 2 {
            candle_core::bail!("row-batch-norm: x {r}×{c}, γ {}, β {}", gamma.len(), beta.len());
        }
        let mut sum = vec![0f64; c];
        for row in x.chunks_exact(c) {
            for (s, &v) in sum.iter_mut().zip(row) {
                *s += v.to_f64();
            }
        }
        let mean: Vec<f64> = sum.iter().map(|s| s / r as f64).collect();
        let mut var = vec![0f64; c];
        for row in x.chunks_exact(c) {
            for ((s, &v), m) in var.iter_mut().zip(row).zip(&mean) {
                *s += (v.to_f64() - m).powi(2);
            }
        }
        var.iter_mut().for_each(|v| *v /= r as f64);
        let inv: Vec<f64> = var.iter().map(|v| 1.0 / (v + self.eps).sqrt()).collect();
        let scale: Vec<T> = (0..c).map(|j| T::from_f64(gamma[j].to_f64() * inv[j])).collect();
        let shift: Vec<T> = (0..c)
            .map(|j| T::from_f64(beta[j].to_f64() - mean[j] * gamma[j].to_f64() * inv[j]))
            .collect();
        let mut y = vec![T::zero(); r * c];
        for (yr, xr) in y.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
            for j in 0..c {
                yr[j] = xr[j] * scale[j] + shift[j];
            }
        }
        *lock(&self.stats)? = Some((
            mean.iter().map(|&m| m as f32).collect(),
            var.iter().map(|&v| v as f32).collect(),
        ));
        *lock(&self.cache)? = (mean, inv);
        Ok((y, Shape::from((r, c))))
    }

    fn bwd(
        &self,
        [x, gamma, _]: [&Tensor; 3],
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<[Option<Tensor>; 3]> {
        let (r, c) = x.dims2()?;
        let xv = x.flatten_all()?.to_vec1::<f32>()?;
        let gv = grad.flatten_all()?.to_vec1::<f32>()?;
        let gam = gamma.to_vec1::<f32>()?;
        let cache = lock(&self.cache)?;
        let (mean, inv) = (&cache.0, &cache.1);
        if mean.len() != c {
            candle_core::bail!("row-batch-norm: backward without forward");
        }
        // dβ = Σ dy, dγ = Σ dy·x̂, dx = γ·s/R · (R·dy − dβ − x̂·dγ).
        let mut dbeta = vec![0f64; c];
        let mut dgamma = vec![0f64; c];
        for (xr, gr) in xv.chunks_exact(c).zip(gv.chunks_exact(c)) {
            for j in 0..c {
                let xh = (xr[j] as f64 - mean[j]) * inv[j];
                dbeta[j] += gr[j] as f64;
                dgamma[j] += gr[j] as f64 * xh;
            }
        }
        let rf = r as f64;
        let mut dx = vec![0f32; r * c];
        for ((dr, xr), gr) in dx.chunks_exact_mut(c).zip(xv.chunks_exact(c)).zip(gv.chunks_exact(c))
        {
            for j in 0..c {
                let xh = (xr[j] as f64 - mean[j]) * inv[j];
                let v =
                    gam[j] as f64 * inv[j] / rf * (rf * gr[j] as f64 - dbeta[j] - xh * dgamma[j]);
                dr[j] = v as f32;
            }
        }
        let dev = x.device();
        let to = |v: Vec<f64>| {
            Tensor::from_vec(v.into_iter().map(|x| x as f32).collect::<Vec<_>>(), c, dev)
        };
        Ok([Some(Tensor::from_vec(dx, (r, c), dev)?), Some(to(dgamma)?), Some(to(dbeta)?)])
    }
}

/// Per-column affine map of a (R, C) matrix, y = x · scale + shift with scale, shift (C):
/// eval-mode batch norm. Forward only (inference never needs its gradient); candle's
/// broadcasting multiply/add is several times slower on CPU for these shapes.
pub(crate) struct RowAffine;

impl RowAffine {
    pub(crate) fn apply(x: &Tensor, scale: &Tensor, shift: &Tensor) -> Result<Tensor> {
        x.contiguous()?.apply_op3_no_bwd(
            &scale.contiguous()?,
            &shift.contiguous()?,
            &Float(RowAffine),
        )
    }
}

impl FloatOp<3> for RowAffine {
    const NAME: &'static str = "row-affine";
    const DTYPES: &'static [DType] = &[DType::F32];

    fn fwd<T: WithDType>(
        &self,
        [x, scale, shift]: [&[T]; 3],
        [l1, _, _]: [&Layout; 3],
    ) -> Result<(Vec<T>, Shape)> {
        let (r, c) = l1.shape().dims2()?;
        if scale.len() != c || shift.len() != c {
            candle_core::bail!(
                "row-affine: x {r}×{c}, scale {}, shift {}",
                scale.len(),
                shift.len()
            );
        }
        let mut y = vec![T::zero(); r * c];
        for (yr, xr) in y.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
            for j in 0..c {
                yr[j] = xr[j] * scale[j] + shift[j];
            }
        }
        Ok((y, Shape::from((r, c))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use candle_nn::ModuleT;

    /// Reference: the same maths from generic candle ops (with their autograd).
    #[test]
    fn knn_max_pool_matches_generic_ops_forward_and_backward() {
        let dev = Device::Cpu;
        let (r, c, d, k) = (7usize, 5usize, 3usize, 4usize);
        let g = Var::from_tensor(&Tensor::rand(-1f32, 1f32, (r, c), &dev).unwrap()).unwrap();
        let rel = Tensor::rand(-1f32, 1f32, (r * k, d), &dev).unwrap();
        let w = Var::from_tensor(&Tensor::rand(-1f32, 1f32, (c, d), &dev).unwrap()).unwrap();
        let knn: Vec<u32> = (0..r * k).map(|s| ((s * 5 + s / k) % r) as u32).collect();
        let upstream = Tensor::rand(-1f32, 1f32, (r, c), &dev).unwrap();

        let fused = KnnMaxPool::apply(g.as_tensor(), &rel, w.as_tensor(), Arc::new(knn.clone()), k)
            .unwrap();
        let idx = Tensor::from_vec(knn, r * k, &dev).unwrap();
        let generic = (g.as_tensor().index_select(&idx, 0).unwrap()
            + rel.matmul(&w.as_tensor().t().unwrap()).unwrap())
        .unwrap()
        .relu()
        .unwrap()
        .reshape((r, k, c))
        .unwrap()
        .max(1)
        .unwrap();
        let diff = (&fused - &generic).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-5);

        let ga = (fused * &upstream).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (generic * &upstream).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [g.as_tensor(), w.as_tensor()] {
            let d = (ga.get(v).unwrap() - gb.get(v).unwrap()).unwrap().abs().unwrap();
            assert!(d.max_all().unwrap().to_scalar::<f32>().unwrap() < 1e-5);
        }
    }

    #[test]
    fn row_affine_matches_broadcast_ops() {
        let dev = Device::Cpu;
        let x = Tensor::rand(-1f32, 1f32, (9, 4), &dev).unwrap();
        let (a, b) = (
            Tensor::new(&[1f32, 2., 3., 4.], &dev).unwrap(),
            Tensor::new(&[0f32, -1., 1., 5.], &dev).unwrap(),
        );
        let want = x
            .broadcast_mul(&a.unsqueeze(0).unwrap())
            .unwrap()
            .broadcast_add(&b.unsqueeze(0).unwrap())
            .unwrap();
        let got = RowAffine::apply(&x, &a, &b).unwrap();
        let diff = (got - want).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-6);
    }

    #[test]
    fn row_batch_norm_matches_candle_nn_forward_and_backward() {
        let dev = Device::Cpu;
        let (r, c) = (33usize, 6usize);
        let x =
            Var::from_tensor(&(Tensor::rand(-1f32, 1f32, (r, c), &dev).unwrap() * 3.0).unwrap())
                .unwrap();
        let gamma = Var::from_tensor(&Tensor::rand(0.5f32, 1.5f32, c, &dev).unwrap()).unwrap();
        let beta = Var::from_tensor(&Tensor::rand(-1f32, 1f32, c, &dev).unwrap()).unwrap();
        let upstream = Tensor::rand(-1f32, 1f32, (r, c), &dev).unwrap();
        let stats: BnStats = Arc::new(Mutex::new(None));
        let ours = RowBatchNorm::apply(
            x.as_tensor(),
            gamma.as_tensor(),
            beta.as_tensor(),
            1e-5,
            stats.clone(),
        )
        .unwrap();
        let reference = candle_nn::BatchNorm::new(
            c,
            Tensor::zeros(c, candle_core::DType::F32, &dev).unwrap(),
            Tensor::ones(c, candle_core::DType::F32, &dev).unwrap(),
            gamma.as_tensor().clone(),
            beta.as_tensor().clone(),
            1e-5,
        )
        .unwrap()
        .forward_t(x.as_tensor(), true)
        .unwrap();
        let diff = (&ours - &reference).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-5);
        let (mean, var) = stats.lock().unwrap().clone().unwrap();
        let xm = x.as_tensor().mean(0).unwrap().to_vec1::<f32>().unwrap();
        assert!(mean.iter().zip(&xm).all(|(a, b)| (a - b).abs() < 1e-5));
        assert!(var.iter().all(|&v| v > 0.5));

        let ga = (ours * &upstream).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (reference * &upstream).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [x.as_tensor(), gamma.as_tensor(), beta.as_tensor()] {
            let d = (ga.get(v).unwrap() - gb.get(v).unwrap()).unwrap().abs().unwrap();
            assert!(d.max_all().unwrap().to_scalar::<f32>().unwrap() < 1e-4);
        }
    }
}
