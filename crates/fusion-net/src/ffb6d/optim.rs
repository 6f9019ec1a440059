//! FFB6D's training recipe as plain, serialisable pieces: an Adam optimiser whose
//! state (moments, step count) can be saved and restored exactly, FFB6D's CyclicLR
//! schedule and its BatchNorm-momentum schedule, both pure functions of the iteration.
//!
//! FFB6D (`ffb6d/train_ycb.py`): `optim.Adam(params, lr, weight_decay=0)` (PyTorch
//! Adam: coupled L2, `g ← g + wd·θ`), `CyclicLR(base_lr=1e-5, max_lr=1e-3,
//! mode='triangular', cycle_momentum=False)` with `step_size_up = step_size_down =
//! total_iters / 6` (`clr_div = 6`), stepped with the iteration after every optimiser
//! step, and `bn_momentum = max(0.9·0.5^⌊it·batch / 2e5⌋, 0.01)`.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var, WithDType};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::host::{Inplace, InplaceKernel};
use crate::NetError;

/// Adam hyper-parameters (PyTorch's `torch.optim.Adam` defaults; FFB6D: weight decay 0).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamConfig {
    /// β1.
    pub beta1: f64,
    /// β2.
    pub beta2: f64,
    /// ε added to `√v̂`.
    pub eps: f64,
    /// Coupled L2 weight decay (added to the gradient, as PyTorch's Adam).
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0 }
    }
}

fn cand(context: &'static str) -> impl Fn(candle_core::Error) -> NetError {
    move |source| NetError::Candle { context, source: source.into() }
}

/// Adam over named candle [`Var`]s with visible state (PyTorch's update, non-AMSGrad):
///
/// `g ← g + wd·θ; m ← β1·m + (1−β1)·g; v ← β2·v + (1−β2)·g²;
///  θ ← θ − lr/(1−β1ᵗ) · m / (√v / √(1−β2ᵗ) + ε)`.
///
/// Moments are kept in each variable's dtype; a variable without a gradient in a step
/// is left alone (its moments too), as PyTorch does for `grad = None`. `t` counts
/// the optimiser steps.
#[derive(Debug)]
#[doc(hidden)]
pub struct Adam {
    cfg: AdamConfig,
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    t: u64,
}

impl Adam {
    /// Zero moments for `vars` (names must be unique).
    pub fn new(vars: Vec<(String, Var)>, cfg: AdamConfig) -> Result<Self, NetError> {
        let mut m = Vec::with_capacity(vars.len());
        for (_, v) in &vars {
            m.push(v.as_tensor().zeros_like().map_err(cand("creating Adam moments"))?);
        }
        // separate storage: the moments are updated in place
        let v = m.iter().map(|t| t.zeros_like()).collect::<candle_core::Result<Vec<_>>>();
        let v = v.map_err(cand("creating Adam moments"))?;
        Ok(Self { cfg, vars, m, v, t: 0 })
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &AdamConfig {
        &self.cfg
    }

    /// Steps taken.
    pub fn t(&self) -> u64 {
        self.t
    }

    /// One update with learning rate `lr` from `grads`, in place on the parameters'
    /// and moments' storage (three fused passes per variable, no temporaries).
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<(), NetError> {
        self.t += 1;
        let c = self.cfg;
        let t = self.t as i32;
        let bc1 = 1.0 - c.beta1.powi(t);
        let bc2 = 1.0 - c.beta2.powi(t);
        let e = cand("Adam step");
        let mom1 = Inplace(Moment { beta: c.beta1, square: false, wd: c.weight_decay });
        let mom2 = Inplace(Moment { beta: c.beta2, square: true, wd: c.weight_decay });
        let upd =
            Inplace(Update { step_size: lr / bc1, inv_sqrt_bc2: 1.0 / bc2.sqrt(), eps: c.eps });
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            let g = g.contiguous().map_err(&e)?;
            let th = var.as_tensor();
            if super::portable::active(th) {
                let (th, m, v) = super::portable::adam_update(
                    th,
                    &g,
                    &self.m[i],
                    &self.v[i],
                    (c.beta1, c.beta2, c.weight_decay),
                    lr / bc1,
                    1.0 / bc2.sqrt(),
                    c.eps,
                )
                .map_err(&e)?;
                var.set(&th).map_err(&e)?;
                (self.m[i], self.v[i]) = (m, v);
                continue;
            }
            self.m[i].inplace_op3(&g, th, &mom1).map_err(&e)?;
            self.v[i].inplace_op3(&g, th, &mom2).map_err(&e)?;
            th.inplace_op3(&self.m[i], &self.v[i], &upd).map_err(&e)?;
        }
        Ok(())
    }

    /// The state as named tensors (`m.<name>`, `v.<name>`) plus `t`.
    pub fn state(&self) -> (Vec<(String, Tensor)>, u64) {
        let mut out = Vec::with_capacity(2 * self.vars.len());
        for (i, (n, _)) in self.vars.iter().enumerate() {
            // copies: the moments are updated in place by later steps
            for (w, t) in [("m", &self.m[i]), ("v", &self.v[i])] {
                out.push((format!("{w}.{n}"), t.copy().unwrap_or_else(|_| t.clone())));
            }
        }
        (out, self.t)
    }

    /// Restores a state written by [`Adam::state`]; every moment must be present with
    /// the variable's shape (`origin` names the file in errors).
    pub fn load_state(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        t: u64,
        origin: &std::path::Path,
    ) -> Result<(), NetError> {
        let bad = |reason: String| NetError::Checkpoint { path: origin.to_path_buf(), reason };
        for (i, (n, var)) in self.vars.iter().enumerate() {
            for (which, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let key = format!("{which}.{n}");
                let src =
                    tensors.get(&key).ok_or_else(|| bad(format!("missing Adam moment {key}")))?;
                if src.dims() != var.as_tensor().dims() {
                    return Err(bad(format!(
                        "Adam moment {key} has shape {:?}, the parameter {:?}",
                        src.dims(),
                        var.as_tensor().dims()
                    )));
                }
                // a private copy: the moments are updated in place
                *slot = src
                    .to_dtype(var.dtype())
                    .and_then(|x| x.to_device(var.device()))
                    .and_then(|x| x.contiguous())
                    .and_then(|x| x.copy())
                    .map_err(cand("loading Adam moments"))?;
            }
        }
        self.t = t;
        Ok(())
    }

    /// The dtype of the moments of the first variable (F32 when empty).
    pub fn dtype(&self) -> DType {
        self.vars.first().map(|(_, v)| v.dtype()).unwrap_or(DType::F32)
    }
}

/// `f(d_i, a_i, b_i)` for every element, on rayon's pool in chunks of 2¹⁵ (each element
/// is computed alone, so the result does not depend on the split).
fn par_elementwise<T: Send + Sync, F: Fn(&mut T, &T, &T) + Sync>(
    d: &mut [T],
    a: &[T],
    b: &[T],
    f: F,
) {
    const CHUNK: usize = 1 << 15;
    d.par_chunks_mut(CHUNK).zip(a.par_chunks(CHUNK)).zip(b.par_chunks(CHUNK)).for_each(
        |((d, a), b)| {
            for ((d, a), b) in d.iter_mut().zip(a).zip(b) {
                f(d, a, b);
            }
        },
    );
}

/// In place on a moment `m` with sources (g, θ): `g' = g + wd·θ`,
/// `m ← β·m + (1 − β)·g'` (`g'²` for the second moment). Arithmetic in the
/// tensors' dtype, in the order of the composed candle ops it replaces.
struct Moment {
    beta: f64,
    square: bool,
    wd: f64,
}

impl InplaceKernel for Moment {
    const NAME: &'static str = "ffb6d-adam-moment";
    const OPERANDS: [&'static str; 3] = ["moment", "gradient", "parameter"];

    fn run<T: WithDType>(&self, m: &mut [T], g: &[T], th: &[T]) -> candle_core::Result<()> {
        if m.len() != g.len() || m.len() != th.len() {
            candle_core::bail!("Adam: moment of {} elements, gradient {}", m.len(), g.len());
        }
        let (b, omb, wd) = (T::from_f64(self.beta), T::from_f64(1.0 - self.beta), self.wd);
        let wdt = T::from_f64(wd);
        let square = self.square;
        par_elementwise(m, g, th, |m, &g, &th| {
            let g = if wd != 0.0 { g + th * wdt } else { g };
            let g = if square { g * g } else { g };
            *m = *m * b + g * omb;
        });
        Ok(())
    }
}

/// In place on θ with sources (m, v):
/// `θ ← θ − (m / (√v · (1/√(1−β2ᵗ)) + ε)) · step_size`.
struct Update {
    step_size: f64,
    inv_sqrt_bc2: f64,
    eps: f64,
}

impl InplaceKernel for Update {
    const NAME: &'static str = "ffb6d-adam-update";
    const OPERANDS: [&'static str; 3] = ["parameter", "moment", "moment"];

    fn run<T: WithDType>(&self, th: &mut [T], m: &[T], v: &[T]) -> candle_core::Result<()> {
        if th.len() != m.len() || th.len() != v.len() {
            candle_core::bail!("Adam: parameter of {} elements, moments {}", th.len(), m.len());
        }
        let (ss, ib, eps) =
            (T::from_f64(self.step_size), T::from_f64(self.inv_sqrt_bc2), T::from_f64(self.eps));
        par_elementwise(th, m, v, |th, &m, &v| {
            // √ in f64 then rounded: the correctly rounded √ of the dtype
            let sq = T::from_f64(v.to_f64().sqrt());
            let denom = sq * ib + eps;
            *th -= (m / denom) * ss;
        });
        Ok(())
    }
}

/// PyTorch's `CyclicLR(mode='triangular')`: the learning rate of iteration `it`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CyclicLr {
    /// Lower bound (FFB6D: 1e-5).
    pub base_lr: f64,
    /// Upper bound (FFB6D: 1e-3).
    pub max_lr: f64,
    /// Iterations of one half cycle (`step_size_up` = `step_size_down`); ≥ 1.
    pub step_size: u64,
}

impl CyclicLr {
    /// FFB6D's schedule for a run of `total_iters` optimiser steps: 1e-5 … 1e-3,
    /// half cycle `total_iters / 6` (three full cycles).
    pub fn ffb6d(total_iters: u64) -> Self {
        Self { base_lr: 1e-5, max_lr: 1e-3, step_size: (total_iters / 6).max(1) }
    }

    /// `base + (max − base)·max(0, 1 − |it/s − 2·c + 1|)` with `c = ⌊1 + it/(2s)⌋`.
    pub fn lr(&self, it: u64) -> f64 {
        let s = self.step_size.max(1) as f64;
        let x = it as f64;
        let cycle = (1.0 + x / (2.0 * s)).floor();
        let d = (x / s - 2.0 * cycle + 1.0).abs();
        self.base_lr + (self.max_lr - self.base_lr) * (1.0 - d).max(0.0)
    }

    /// The rate FFB6D's loop uses for its 0-based optimiser step `i`: the scheduler is
    /// stepped with `it` after step `it`, so step `i` runs at `lr(max(i, 1) − 1)`.
    pub fn lr_for_step(&self, i: u64) -> f64 {
        self.lr(i.max(1) - 1)
    }
}

/// FFB6D's BatchNorm momentum at iteration `it` with mini-batch `batch` (PyTorch
/// semantics, weight of the new batch): `max(0.9·0.5^⌊it·batch / 2e5⌋, 0.01)`.
pub fn ffb6d_bn_momentum(it: u64, batch: usize) -> f64 {
    let k = ((it as f64) * batch as f64 / 2e5).floor();
    (0.9 * 0.5f64.powf(k)).max(1e-2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn adam_matches_a_hand_computed_step_and_state_round_trips() {
        let dev = Device::Cpu;
        let p = Var::from_vec(vec![1.0f64, -2.0], 2, &dev).unwrap();
        let cfg = AdamConfig { weight_decay: 0.1, ..AdamConfig::default() };
        let mut opt = Adam::new(vec![("p".into(), p.clone())], cfg).unwrap();
        // loss = Σ p² → g = 2p = (2, −4); with decay g' = g + 0.1·p = (2.1, −4.2).
        let loss = p.as_tensor().sqr().unwrap().sum_all().unwrap();
        opt.step(&loss.backward().unwrap(), 0.01).unwrap();
        // t = 1: m = 0.1·g', v = 0.001·g'², m̂ = g', v̂ = g'² → θ −= lr·g'/(|g'| + ε).
        let got = p.as_tensor().to_vec1::<f64>().unwrap();
        let want = [1.0 - 0.01 * 2.1 / (2.1 + 1e-8), -2.0 + 0.01 * 4.2 / (4.2 + 1e-8)];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-15, "{g} vs {w}");
        }
        // Second step by hand: θ1 = got, g = 2θ1 + 0.1θ1.
        let g2: Vec<f64> = got.iter().map(|x| 2.1 * x).collect();
        let g1 = [2.1, -4.2];
        let loss = p.as_tensor().sqr().unwrap().sum_all().unwrap();
        opt.step(&loss.backward().unwrap(), 0.01).unwrap();
        let got2 = p.as_tensor().to_vec1::<f64>().unwrap();
        for i in 0..2 {
            let m = 0.9 * 0.1 * g1[i] + 0.1 * g2[i];
            let v = 0.999 * 0.001 * g1[i] * g1[i] + 0.001 * g2[i] * g2[i];
            let (bc1, bc2) = (1.0 - 0.9f64.powi(2), 1.0 - 0.999f64.powi(2));
            let want = got[i] - 0.01 / bc1 * m / (v.sqrt() / bc2.sqrt() + 1e-8);
            assert!((got2[i] - want).abs() < 1e-14, "step 2 [{i}]: {} vs {want}", got2[i]);
        }
        // The saved state continues exactly like the original optimiser.
        let (st, t) = opt.state();
        assert_eq!(t, 2);
        let map: HashMap<String, Tensor> = st.into_iter().collect();
        let q = Var::from_vec(got2.clone(), 2, &dev).unwrap();
        let mut opt2 = Adam::new(vec![("p".into(), q.clone())], cfg).unwrap();
        opt2.load_state(&map, t, std::path::Path::new("mem")).unwrap();
        for (o, v) in [(&mut opt, &p), (&mut opt2, &q)] {
            let l = v.as_tensor().sqr().unwrap().sum_all().unwrap();
            o.step(&l.backward().unwrap(), 0.01).unwrap();
        }
        assert_eq!(
            p.as_tensor().to_vec1::<f64>().unwrap(),
            q.as_tensor().to_vec1::<f64>().unwrap()
        );
        let mut bad = map.clone();
        bad.remove("v.p");
        let err = opt2.load_state(&bad, 2, std::path::Path::new("ck.safetensors")).unwrap_err();
        assert!(err.to_string().contains("v.p"), "{err}");
    }

    #[test]
    fn cyclic_lr_is_triangular_with_ffb6d_bounds() {
        let s = CyclicLr::ffb6d(600); // half cycle 100
        assert_eq!(s.step_size, 100);
        assert!((s.lr(0) - 1e-5).abs() < 1e-18);
        assert!((s.lr(100) - 1e-3).abs() < 1e-15);
        assert!((s.lr(200) - 1e-5).abs() < 1e-15);
        assert!((s.lr(50) - (1e-5 + 0.5 * (1e-3 - 1e-5))).abs() < 1e-15);
        assert!((s.lr(150) - s.lr(50)).abs() < 1e-15);
        assert!((s.lr(325) - s.lr(125)).abs() < 1e-15, "periodic with 2·step");
        assert_eq!(s.lr_for_step(0), s.lr(0));
        assert_eq!(s.lr_for_step(1), s.lr(0));
        assert_eq!(s.lr_for_step(51), s.lr(50));
        for it in 0..700 {
            let l = s.lr(it);
            assert!((1e-5 - 1e-18..=1e-3 + 1e-15).contains(&l), "it {it}: {l}");
        }
    }

    #[test]
    fn bn_momentum_halves_every_2e5_samples() {
        assert_eq!(ffb6d_bn_momentum(0, 3), 0.9);
        assert_eq!(ffb6d_bn_momentum(66_666, 3), 0.9);
        assert_eq!(ffb6d_bn_momentum(66_667, 3), 0.45);
        assert_eq!(ffb6d_bn_momentum(10_000_000, 3), 0.01);
    }
}
