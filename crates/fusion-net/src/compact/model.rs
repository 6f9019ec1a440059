//! [`Model`]: variables + network + config, and eval-mode inference.

use candle_nn::VarMap;

use crate::compact::inputs::{build_inputs, validate_batch, Sample};
use crate::compact::layers::{count_params, ParamBuilder};
use crate::compact::net::Net;
use crate::compact::NetConfig;
use crate::error::Ctx;
use crate::NetError;
use crate::Prediction;

/// The network with its weights (CPU, f32).
pub struct Model {
    pub(crate) cfg: NetConfig,
    pub(crate) varmap: VarMap,
    pub(crate) net: Net,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("cfg", &self.cfg)
            .field("n_params", &self.n_params())
            .finish_non_exhaustive()
    }
}

impl Model {
    /// Builds a network with deterministic weights: the same `cfg` and `seed` always give
    /// bit-identical weights (ChaCha8 RNG, PyTorch-default Kaiming-uniform, BN at 1/0).
    pub fn new(cfg: NetConfig, seed: u64) -> Result<Self, NetError> {
        cfg.validate()?;
        let varmap = VarMap::new();
        let net = {
            let mut p = ParamBuilder::new(&varmap, seed);
            Net::new(&mut p, &cfg).ctx("building the network")?
        };
        Ok(Self { cfg, varmap, net })
    }

    /// The network configuration.
    pub fn config(&self) -> &NetConfig {
        &self.cfg
    }

    /// Number of trainable scalars (BatchNorm running statistics excluded).
    pub fn n_params(&self) -> usize {
        count_params(&self.varmap).unwrap_or(0)
    }

    /// Eval-mode inference (BatchNorm running statistics) on a batch of samples that all
    /// share H, W and N. Targets in the samples are ignored. Returns one [`Prediction`]
    /// per sample; an empty slice gives an empty result.
    pub fn predict(&self, samples: &[Sample]) -> Result<Vec<Prediction>, NetError> {
        if samples.is_empty() {
            return Ok(Vec::new());
        }
        validate_batch(samples, &self.cfg, false)?;
        let inputs = build_inputs(samples, &self.cfg).ctx("building input tensors")?;
        let out = self.net.forward_t(&inputs, false).ctx("forward pass")?;
        let probs = candle_nn::ops::softmax_last_dim(&out.seg).ctx("softmax")?;
        let flat = |t: &candle_core::Tensor| t.flatten_all()?.to_vec1::<f32>();
        let probs = flat(&probs).ctx("reading outputs")?;
        let ctr = flat(&out.ctr).ctx("reading outputs")?;
        let kp = flat(&out.kp).ctx("reading outputs")?;
        let feature = flat(&out.feature).ctx("reading outputs")?;
        let (n, c, nk, fd) = (inputs.n, self.cfg.n_classes, self.cfg.n_kps, self.cfg.feat_dim);
        let triples = |v: &[f32]| -> Vec<[f32; 3]> {
            v.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect()
        };
        let mut preds = Vec::with_capacity(inputs.b);
        for b in 0..inputs.b {
            let pr = &probs[b * n * c..(b + 1) * n * c];
            let mut labels = Vec::with_capacity(n);
            let mut fg_prob = Vec::with_capacity(n);
            for row in pr.chunks_exact(c) {
                let mut best = 0;
                for (j, &p) in row.iter().enumerate() {
                    if p > row[best] {
                        best = j;
                    }
                }
                labels.push(best as u32);
                fg_prob.push(1.0 - row[0]);
            }
            preds.push(Prediction {
                labels,
                fg_prob,
                ctr_of: triples(&ctr[b * n * 3..(b + 1) * n * 3]),
                kp_of: triples(&kp[b * n * nk * 3..(b + 1) * n * nk * 3]),
                feature: feature[b * n * fd..(b + 1) * n * fd].to_vec(),
            });
        }
        Ok(preds)
    }
}
