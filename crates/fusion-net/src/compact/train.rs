//! [`Trainer`]: one AdamW step per batch on focal + offset L1 losses.

use std::path::Path;

use candle_core::{Device, Tensor, Var};
use candle_nn::ParamsAdamW;
use safetensors::tensor::{Dtype, SafeTensors};

use crate::compact::inputs::{build_inputs, validate_batch, Sample};
use crate::compact::layers::{is_buffer, sorted_vars};
use crate::compact::loss::{focal_loss, offset_l1_loss, weighted_focal_loss};
use crate::compact::{Model, TrainConfig};
use crate::dks::dks_weights;
use crate::error::Ctx;
use crate::NetError;

/// Loss values of one training step (before the update).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossTerms {
    /// w_kp·kp + w_ctr·ctr + w_seg·seg.
    pub total: f32,
    /// Focal segmentation loss (mean over points).
    pub seg: f32,
    /// Centre-offset L1 loss (m, weighted mean over points, mean over the batch).
    pub ctr: f32,
    /// Keypoint-offset L1 loss (m, weighted mean over points, mean over batch and keypoints).
    pub kp: f32,
    /// Number of DKS-selected points in the batch (0 without DKS).
    pub n_selected: usize,
}

/// AdamW, op for op the update of `candle_nn::AdamW` (so results are the same), with
/// its moments and step count readable: candle-nn keeps them private, and a resumed
/// run needs them to continue exactly where it stopped.
struct AdamW {
    /// `(name, variable, first moment, second moment)`, sorted by name.
    vars: Vec<(String, Var, Var, Var)>,
    params: ParamsAdamW,
    step_t: usize,
}

impl AdamW {
    fn new(vars: Vec<(String, Var)>, params: ParamsAdamW) -> candle_core::Result<Self> {
        let vars = vars
            .into_iter()
            .filter(|(_, v)| v.dtype().is_float())
            .map(|(n, v)| {
                let m = Var::zeros(v.shape(), v.dtype(), v.device())?;
                let s = Var::zeros(v.shape(), v.dtype(), v.device())?;
                Ok((n, v, m, s))
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(AdamW { vars, params, step_t: 0 })
    }

    fn backward_step(&mut self, loss: &Tensor) -> candle_core::Result<()> {
        let grads = loss.backward()?;
        self.step_t += 1;
        let p = &self.params;
        let (lr, beta1, beta2) = (p.lr, p.beta1, p.beta2);
        let lr_lambda = lr * p.weight_decay;
        let scale_m = 1f64 / (1f64 - beta1.powi(self.step_t as i32));
        let scale_v = 1f64 / (1f64 - beta2.powi(self.step_t as i32));
        for (_, theta, m, v) in &self.vars {
            if let Some(g) = grads.get(theta) {
                let next_m = ((m.as_tensor() * beta1)? + (g * (1.0 - beta1))?)?;
                let next_v = ((v.as_tensor() * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
                let m_hat = (&next_m * scale_m)?;
                let v_hat = (&next_v * scale_v)?;
                let next_theta = (theta.as_tensor() * (1f64 - lr_lambda))?;
                let adjusted_grad = (m_hat / (v_hat.sqrt()? + p.eps)?)?;
                let next_theta = (next_theta - (adjusted_grad * lr)?)?;
                m.set(&next_m)?;
                v.set(&next_v)?;
                theta.set(&next_theta)?;
            }
        }
        Ok(())
    }
}

/// Metadata key of an optimiser-state file; its value is the JSON of [`OptHeader`].
const OPT_KEY: &str = "fusion_net_adamw";
const OPT_FORMAT: &str = "dkspose-adamw/1";

#[derive(serde::Serialize, serde::Deserialize)]
struct OptHeader {
    format: String,
    /// Optimiser steps taken.
    step_t: usize,
}

/// Trains a [`Model`] in place with AdamW.
pub struct Trainer {
    model: Model,
    cfg: TrainConfig,
    opt: AdamW,
    steps: usize,
}

impl std::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainer")
            .field("model", &self.model)
            .field("cfg", &self.cfg)
            .field("steps", &self.steps)
            .finish_non_exhaustive()
    }
}

impl Trainer {
    /// Wraps `model`; the optimiser sees every trainable variable (not BN running stats).
    pub fn new(model: Model, cfg: TrainConfig) -> Result<Self, NetError> {
        cfg.validate()?;
        if let Some(w) = &cfg.seg_class_weights {
            if w.len() != model.cfg.n_classes {
                return Err(NetError::TrainConfig(format!(
                    "{} segmentation class weights for a network of {} classes",
                    w.len(),
                    model.cfg.n_classes
                )));
            }
        }
        let vars: Vec<(String, Var)> = sorted_vars(&model.varmap)
            .ctx("collecting variables")?
            .into_iter()
            .filter(|(n, _)| !is_buffer(n))
            .collect();
        let params =
            ParamsAdamW { lr: cfg.lr, weight_decay: cfg.weight_decay, ..Default::default() };
        let opt = AdamW::new(vars, params).ctx("creating the optimiser")?;
        Ok(Self { model, cfg, opt, steps: 0 })
    }

    /// One optimiser step on `batch` (B ≥ 1 samples of equal H, W, N, with targets).
    /// BatchNorm runs in train mode and updates its running statistics.
    pub fn step(&mut self, batch: &[Sample]) -> Result<LossTerms, NetError> {
        let mcfg = &self.model.cfg;
        validate_batch(batch, mcfg, true)?;
        let inputs = build_inputs(batch, mcfg).ctx("building input tensors")?;
        let (b, n, c, nk) = (inputs.b, inputs.n, mcfg.n_classes, mcfg.n_kps);
        let dev = Device::Cpu;

        let mut onehot = vec![0f32; b * n * c];
        let mut ctr_t = Vec::with_capacity(b * n * 3);
        let mut kp_t = Vec::with_capacity(b * n * nk * 3);
        for (bi, s) in batch.iter().enumerate() {
            for (i, &l) in s.labels.iter().enumerate() {
                onehot[(bi * n + i) * c + l as usize] = 1.0;
            }
            ctr_t.extend_from_slice(&s.ctr_of);
            kp_t.extend_from_slice(&s.kp_of);
        }
        let targets = (|| {
            Ok::<_, candle_core::Error>((
                Tensor::from_vec(onehot, (b * n, c), &dev)?,
                Tensor::from_vec(ctr_t, (b, n, 1, 3), &dev)?,
                Tensor::from_vec(kp_t, (b, n, nk, 3), &dev)?,
            ))
        })()
        .ctx("building target tensors")?;
        let (onehot, ctr_t, kp_t) = targets;

        let out = self.model.net.forward_t(&inputs, true).ctx("forward pass")?;

        // Offset-loss weights, no gradient.
        let mut weights = Vec::with_capacity(b * n);
        let mut n_selected = 0;
        match &self.cfg.dks {
            None => {
                for s in batch {
                    if s.loss_weights.is_empty() {
                        weights.extend(s.labels.iter().map(|&l| if l > 0 { 1f32 } else { 0.0 }));
                    } else {
                        n_selected += s.loss_weights.iter().filter(|&&w| w > 1.0).count();
                        weights.extend_from_slice(&s.loss_weights);
                    }
                }
            }
            Some(dcfg) => {
                let fd = mcfg.feat_dim;
                let feat = out
                    .feature
                    .detach()
                    .flatten_all()
                    .and_then(|t| t.to_vec1::<f32>())
                    .ctx("reading features")?;
                for (bi, s) in batch.iter().enumerate() {
                    let w =
                        dks_weights(&feat[bi * n * fd..(bi + 1) * n * fd], &s.labels, n, fd, dcfg)?;
                    n_selected += w.selected.len();
                    weights.extend(w.weights);
                }
            }
        }

        let tc = &self.cfg;
        let losses = (|| {
            let w = Tensor::from_vec(weights, (b, n), &dev)?;
            let seg = match &tc.seg_class_weights {
                None => focal_loss(&out.seg, &onehot, tc.focal_gamma)?,
                Some(cw) => {
                    let cw = Tensor::from_slice(cw, cw.len(), &dev)?;
                    weighted_focal_loss(&out.seg, &onehot, tc.focal_gamma, &cw)?
                }
            };
            let ctr = offset_l1_loss(&out.ctr.reshape((b, n, 1, 3))?, &ctr_t, &w)?;
            let kp = offset_l1_loss(&out.kp.reshape((b, n, nk, 3))?, &kp_t, &w)?;
            let total = ((&kp * tc.w_kp as f64)? + (&ctr * tc.w_ctr as f64)?)?;
            let total = (total + (&seg * tc.w_seg as f64)?)?;
            Ok::<_, candle_core::Error>((total, seg, ctr, kp))
        })()
        .ctx("computing the loss")?;
        let (total, seg, ctr, kp) = losses;
        let scalar = |t: &Tensor| t.to_scalar::<f32>();
        let terms = LossTerms {
            total: scalar(&total).ctx("reading the loss")?,
            seg: scalar(&seg).ctx("reading the loss")?,
            ctr: scalar(&ctr).ctx("reading the loss")?,
            kp: scalar(&kp).ctx("reading the loss")?,
            n_selected,
        };
        if !terms.total.is_finite() {
            return Err(NetError::NonFiniteLoss(format!("{terms:?}")));
        }
        self.opt.backward_step(&total).ctx("backward pass and optimiser step")?;
        self.steps += 1;
        Ok(terms)
    }

    /// Sets the learning rate of the following steps.
    pub fn set_lr(&mut self, lr: f64) {
        self.opt.params.lr = lr;
        self.cfg.lr = lr;
    }

    /// Number of completed steps (of this trainer, plus those of a loaded
    /// optimiser state).
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Writes the optimiser's state (AdamW moments of every trainable variable, f32,
    /// and its step count) to `path` (safetensors, atomic), for
    /// [`Trainer::load_optimizer`] to resume from.
    pub fn save_optimizer(&self, path: &Path) -> Result<(), NetError> {
        let mut tensors = Vec::with_capacity(2 * self.opt.vars.len());
        for (name, _, m, v) in &self.opt.vars {
            tensors.push((format!("m/{name}"), m.as_tensor()));
            tensors.push((format!("v/{name}"), v.as_tensor()));
        }
        let header = OptHeader { format: OPT_FORMAT.into(), step_t: self.opt.step_t };
        let header = serde_json::to_string(&header).map_err(|e| NetError::Checkpoint {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        crate::compact::checkpoint::write_f32_safetensors(
            path,
            tensors,
            (OPT_KEY, header),
            "reading the optimiser state",
        )
    }

    /// Restores the optimiser's state written by [`Trainer::save_optimizer`] for the
    /// same network; returns its step count (also [`Trainer::steps`] from now on).
    /// Errors name the file: unreadable, not such a file, or moments that do not match
    /// this network's variables.
    pub fn load_optimizer(&mut self, path: &Path) -> Result<usize, NetError> {
        let bad = |r: String| NetError::Checkpoint { path: path.to_path_buf(), reason: r };
        let bytes = std::fs::read(path)
            .map_err(|e| NetError::Io { path: path.to_path_buf(), source: e })?;
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|e| bad(format!("not a valid safetensors file ({e})")))?;
        let (_, meta) = SafeTensors::read_metadata(&bytes)
            .map_err(|e| bad(format!("unreadable metadata ({e})")))?;
        let header: OptHeader = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get(OPT_KEY))
            .ok_or_else(|| bad("no optimiser header: not an optimiser-state file".into()))
            .and_then(|h| serde_json::from_str(h).map_err(|e| bad(format!("bad header: {e}"))))?;
        if header.format != OPT_FORMAT {
            return Err(bad(format!("format {:?}, expected {OPT_FORMAT:?}", header.format)));
        }
        if st.len() != 2 * self.opt.vars.len() {
            return Err(bad(format!(
                "{} tensors, this network's optimiser has {}",
                st.len(),
                2 * self.opt.vars.len()
            )));
        }
        let mut staged = Vec::with_capacity(st.len());
        for (name, _, m, v) in &self.opt.vars {
            for (tag, var) in [("m", m), ("v", v)] {
                let key = format!("{tag}/{name}");
                let view = st.tensor(&key).map_err(|_| bad(format!("no tensor {key}")))?;
                if view.dtype() != Dtype::F32 || view.shape() != var.dims() {
                    return Err(bad(format!(
                        "tensor {key}: {:?} {:?}, expected F32 {:?}",
                        view.dtype(),
                        view.shape(),
                        var.dims()
                    )));
                }
                let vals = crate::compact::checkpoint::view_f32(&view);
                let t = Tensor::from_vec(vals, var.dims(), &Device::Cpu)
                    .ctx("building the optimiser state")?;
                staged.push((var.clone(), t));
            }
        }
        // Set only once every tensor checked out, so a bad file changes nothing.
        for (var, t) in staged {
            var.set(&t).ctx("restoring the optimiser state")?;
        }
        self.opt.step_t = header.step_t;
        self.steps = header.step_t;
        Ok(header.step_t)
    }

    /// The training configuration.
    pub fn train_config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// The model being trained.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Ends training and returns the model.
    pub fn into_model(self) -> Model {
        self.model
    }
}
