//! Parameter creation with seeded initialisation, and the small building blocks that
//! work on row-major (rows, C) matrices: batch norm over rows, Σ-of-linears + BN + ReLU,
//! and 3×3 convolutions on pixel-major maps.

use std::sync::{Arc, Mutex};

use candle_core::{Device, Result, Tensor, Var};
use candle_nn::VarMap;
use rand::Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::compact::ops::{BnStats, RowAffine, RowBatchNorm};

/// BatchNorm epsilon (PyTorch default).
pub(crate) const BN_EPS: f64 = 1e-5;
/// BatchNorm momentum of the running statistics (PyTorch default).
pub(crate) const BN_MOMENTUM: f32 = 0.1;
/// Suffixes of BatchNorm running statistics: stored in checkpoints, never optimised.
pub(crate) const BUFFER_SUFFIXES: [&str; 2] = [".running_mean", ".running_var"];

/// Whether a variable name is a BatchNorm running statistic (not a trainable parameter).
pub(crate) fn is_buffer(name: &str) -> bool {
    BUFFER_SUFFIXES.iter().any(|s| name.ends_with(s))
}

fn poisoned() -> candle_core::Error {
    candle_core::Error::Msg("VarMap lock poisoned".into())
}

/// Creates named variables in a [`VarMap`], drawing weights from a seeded ChaCha RNG in
/// construction order, so the same seed always gives the same network.
///
/// Weights and biases follow PyTorch's default for `Linear`/`Conv2d`
/// (Kaiming-uniform with a = √5, i.e. U(±1/√fan_in)); BatchNorm starts at weight 1,
/// bias 0, running mean 0, running variance 1.
pub(crate) struct ParamBuilder<'a> {
    varmap: &'a VarMap,
    rng: ChaCha8Rng,
    device: Device,
}

impl<'a> ParamBuilder<'a> {
    pub(crate) fn new(varmap: &'a VarMap, seed: u64) -> Self {
        Self { varmap, rng: ChaCha8Rng::seed_from_u64(seed), device: Device::Cpu }
    }

    fn insert(&mut self, name: String, data: Vec<f32>, shape: &[usize]) -> Result<Var> {
        let var = Var::from_vec(data, shape, &self.device)?;
        let mut map = self.varmap.data().lock().map_err(|_| poisoned())?;
        if map.insert(name.clone(), var.clone()).is_some() {
            candle_core::bail!("duplicate variable name {name}");
        }
        Ok(var)
    }

    fn uniform(&mut self, n: usize, bound: f32) -> Vec<f32> {
        (0..n).map(|_| self.rng.random_range(-bound..=bound)).collect()
    }

    /// Weight `{name}.weight` of shape (out, in) ~ U(±1/√fan_in); `fan_in` defaults to `in`.
    pub(crate) fn weight(
        &mut self,
        name: &str,
        din: usize,
        dout: usize,
        fan_in: usize,
    ) -> Result<Tensor> {
        let bound = 1.0 / (fan_in.max(1) as f32).sqrt();
        let w = self.uniform(din * dout, bound);
        Ok(self.insert(format!("{name}.weight"), w, &[dout, din])?.as_tensor().clone())
    }

    /// Bias `{name}.bias` of shape (out) ~ U(±1/√fan_in).
    pub(crate) fn bias(&mut self, name: &str, dout: usize, fan_in: usize) -> Result<Tensor> {
        let bound = 1.0 / (fan_in.max(1) as f32).sqrt();
        let b = self.uniform(dout, bound);
        Ok(self.insert(format!("{name}.bias"), b, &[dout])?.as_tensor().clone())
    }

    /// One weight per input j of a layer on the concatenation of its inputs, shape
    /// (dout, taps·dins[j]), named `{name}.{base}` (one input) or `{name}.{base}{j}`,
    /// drawn in input order with fan-in taps·Σ dins; then the BatchNorm `{name}.bn` over
    /// `dout` channels.
    pub(crate) fn weights_per_input_bn(
        &mut self,
        name: &str,
        base: &str,
        taps: usize,
        dins: &[usize],
        dout: usize,
    ) -> Result<(Vec<Tensor>, RowBn)> {
        let fan_in: usize = taps * dins.iter().sum::<usize>();
        let weights = dins
            .iter()
            .enumerate()
            .map(|(j, &din)| {
                let wname = if dins.len() == 1 {
                    format!("{name}.{base}")
                } else {
                    format!("{name}.{base}{j}")
                };
                self.weight(&wname, taps * din, dout, fan_in)
            })
            .collect::<Result<_>>()?;
        Ok((weights, self.batch_norm(&format!("{name}.bn"), dout)?))
    }

    /// BatchNorm over `c` channels, variables `{name}.weight/bias/running_mean/running_var`.
    pub(crate) fn batch_norm(&mut self, name: &str, c: usize) -> Result<RowBn> {
        Ok(RowBn {
            weight: self.insert(format!("{name}.weight"), vec![1.0; c], &[c])?.as_tensor().clone(),
            bias: self.insert(format!("{name}.bias"), vec![0.0; c], &[c])?.as_tensor().clone(),
            running_mean: self.insert(format!("{name}.running_mean"), vec![0.0; c], &[c])?,
            running_var: self.insert(format!("{name}.running_var"), vec![1.0; c], &[c])?,
        })
    }
}

/// BatchNorm over the rows of a (rows, C) matrix. Train mode normalises with the batch
/// statistics and updates the running ones in place (momentum 0.1, unbiased variance, as
/// PyTorch); eval mode uses the running statistics.
#[derive(Debug, Clone)]
pub(crate) struct RowBn {
    weight: Tensor,
    bias: Tensor,
    running_mean: Var,
    running_var: Var,
}

impl RowBn {
    pub(crate) fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if train {
            let stats: BnStats = Arc::new(Mutex::new(None));
            let y = RowBatchNorm::apply(x, &self.weight, &self.bias, BN_EPS, stats.clone())?;
            let r = x.dim(0)? as f32;
            let taken = stats.lock().map_err(|_| poisoned())?.take();
            if let Some((mean, var)) = taken {
                let m = BN_MOMENTUM;
                let upd = |old: &Var, new: Vec<f32>, unbias: f32| -> Result<()> {
                    let old_v = old.as_tensor().to_vec1::<f32>()?;
                    let v: Vec<f32> = old_v
                        .iter()
                        .zip(&new)
                        .map(|(o, n)| (1.0 - m) * o + m * n * unbias)
                        .collect();
                    old.set(&Tensor::from_vec(v, old_v.len(), old.device())?)
                };
                upd(&self.running_mean, mean, 1.0)?;
                upd(&self.running_var, var, r / (r - 1.0))?;
            }
            Ok(y)
        } else {
            let inv = (self.running_var.as_tensor() + BN_EPS)?.sqrt()?.recip()?;
            let scale = (&self.weight * &inv)?;
            let shift = (&self.bias - (self.running_mean.as_tensor() * &scale)?)?;
            RowAffine::apply(x, &scale, &shift)
        }
    }
}

/// Adds a per-column bias (C) to (R, C) as `x + 1_R · bᵀ`: the matmul form keeps the
/// bias gradient a matmul too (candle's broadcast backward reduces over a strided dim).
pub(crate) fn add_bias(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    let r = x.dim(0)?;
    let ones = Tensor::ones((r, 1), x.dtype(), x.device())?;
    x + ones.matmul(&b.unsqueeze(0)?)?
}

/// `Σ_j x_j · W_jᵀ → BatchNorm → ReLU`: a shared MLP layer on the concatenation of its
/// inputs, computed without materialising the concatenation. Inputs (R, in_j), output
/// (R, out). Weights `{name}.lin.weight` (one input) or `{name}.lin{j}.weight`, no bias
/// (BatchNorm follows); BN `{name}.bn`.
#[derive(Debug, Clone)]
pub(crate) struct MixBnRelu {
    weights: Vec<Tensor>,
    bn: RowBn,
}

impl MixBnRelu {
    pub(crate) fn new(
        p: &mut ParamBuilder,
        name: &str,
        dins: &[usize],
        dout: usize,
    ) -> Result<Self> {
        let (weights, bn) = p.weights_per_input_bn(name, "lin", 1, dins, dout)?;
        Ok(Self { weights, bn })
    }

    /// Σ_j x_j · W_jᵀ before normalisation.
    pub(crate) fn pre(&self, xs: &[&Tensor]) -> Result<Tensor> {
        if xs.len() != self.weights.len() {
            candle_core::bail!("MixBnRelu: {} inputs for {} weights", xs.len(), self.weights.len());
        }
        let mut acc: Option<Tensor> = None;
        for (x, w) in xs.iter().zip(&self.weights) {
            let y = x.matmul(&w.t()?)?;
            acc = Some(match acc {
                None => y,
                Some(a) => (a + y)?,
            });
        }
        acc.ok_or_else(|| candle_core::Error::Msg("MixBnRelu without inputs".into()))
    }

    /// One term x · W_jᵀ of the sum.
    pub(crate) fn term(&self, j: usize, x: &Tensor) -> Result<Tensor> {
        match self.weights.get(j) {
            Some(w) => x.matmul(&w.t()?),
            None => candle_core::bail!("MixBnRelu: no input {j}"),
        }
    }

    /// BN + ReLU of a pre-activation.
    pub(crate) fn finish(&self, pre: &Tensor, train: bool) -> Result<Tensor> {
        self.bn.forward_t(pre, train)?.relu()
    }

    pub(crate) fn forward_t(&self, xs: &[&Tensor], train: bool) -> Result<Tensor> {
        self.finish(&self.pre(xs)?, train)
    }
}

/// 3×3 convolution as gather + matmul on pixel-major maps (see [`crate::compact::image`]):
/// `x` (R_in, C_in), `taps` (R_out·9) u32 rows into `x` with one appended zero row
/// (index R_in = zero padding), `weight` (C_out, 9·C_in) with column `tap·C_in + c`,
/// tap = 3·ky + kx (PyTorch's (C_out, C_in, 3, 3) weight permuted to (C_out, 3, 3, C_in)).
/// Returns (R_out, C_out).
pub(crate) fn im2col_conv(x: &Tensor, taps: &Tensor, weight: &Tensor) -> Result<Tensor> {
    let cin = x.dim(1)?;
    let rows_out = taps.dim(0)? / 9;
    let cols = x.pad_with_zeros(0, 0, 1)?.index_select(taps, 0)?.reshape((rows_out, 9 * cin))?;
    cols.matmul(&weight.t()?)
}

/// 3×3 conv (padding 1; stride set by the tap indices) on the channel-concatenation of
/// its inputs, then BatchNorm and ReLU: (R_in, Σ C_in_j) → (R_out, C_out). One weight per
/// input, `{name}.conv.weight` or `{name}.conv{j}.weight` of shape (C_out, 9·C_in_j); no
/// bias (BN follows).
#[derive(Debug, Clone)]
pub(crate) struct Conv3x3BnRelu {
    weights: Vec<Tensor>,
    bn: RowBn,
}

impl Conv3x3BnRelu {
    pub(crate) fn new(
        p: &mut ParamBuilder,
        name: &str,
        dins: &[usize],
        dout: usize,
    ) -> Result<Self> {
        let (weights, bn) = p.weights_per_input_bn(name, "conv", 9, dins, dout)?;
        Ok(Self { weights, bn })
    }

    pub(crate) fn forward_t(&self, xs: &[&Tensor], taps: &Tensor, train: bool) -> Result<Tensor> {
        if xs.len() != self.weights.len() {
            candle_core::bail!(
                "Conv3x3BnRelu: {} inputs for {} weights",
                xs.len(),
                self.weights.len()
            );
        }
        let mut acc: Option<Tensor> = None;
        for (x, w) in xs.iter().zip(&self.weights) {
            let y = im2col_conv(x, taps, w)?;
            acc = Some(match acc {
                None => y,
                Some(a) => (a + y)?,
            });
        }
        let pre = acc.ok_or_else(|| candle_core::Error::Msg("conv without inputs".into()))?;
        self.bn.forward_t(&pre, train)?.relu()
    }
}

/// Number of elements of all trainable (non-buffer) variables of a VarMap.
pub(crate) fn count_params(varmap: &VarMap) -> Result<usize> {
    let map = varmap.data().lock().map_err(|_| poisoned())?;
    Ok(map.iter().filter(|(n, _)| !is_buffer(n)).map(|(_, v)| v.elem_count()).sum())
}

/// All variables of a VarMap sorted by name.
pub(crate) fn sorted_vars(varmap: &VarMap) -> Result<Vec<(String, Var)>> {
    let map = varmap.data().lock().map_err(|_| poisoned())?;
    let mut v: Vec<(String, Var)> = map.iter().map(|(n, v)| (n.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(v)
}
