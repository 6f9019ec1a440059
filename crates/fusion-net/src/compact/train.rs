//! [`Trainer`]: one AdamW step per batch on focal + offset L1 losses.

use candle_core::{Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};

use crate::compact::inputs::{build_inputs, validate_batch, Sample};
use crate::compact::layers::{is_buffer, sorted_vars};
use crate::compact::loss::{focal_loss, offset_l1_loss};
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

/// Trains a [`Model`] in place with AdamW (candle-nn).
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
        let vars: Vec<Var> = sorted_vars(&model.varmap)
            .ctx("collecting variables")?
            .into_iter()
            .filter(|(n, _)| !is_buffer(n))
            .map(|(_, v)| v)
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
            let seg = focal_loss(&out.seg, &onehot, tc.focal_gamma)?;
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
        self.opt.set_learning_rate(lr);
        self.cfg.lr = lr;
    }

    /// Number of completed steps.
    pub fn steps(&self) -> usize {
        self.steps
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
