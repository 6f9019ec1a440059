//! Training of [`Ffb6d`]: host-side samples and their batching ([`Ffb6dSample`],
//! [`Ffb6dBatch`]), one optimiser step ([`Ffb6dTrainer::step`]: train-mode forward,
//! FFB6D / DKS-Net loss, backward, [`Adam`]), exact checkpoints (weights, running
//! statistics, Adam moments, step, RNG state; written atomically) and a run directory
//! that keeps the last k checkpoints and the best on validation ([`CheckpointDir`]).
//!
//! A resumed trainer continues bit-identically: every piece of state that the update
//! reads is in the checkpoint, stored in the network's dtype without conversion.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use super::optim::{ffb6d_bn_momentum, Adam, AdamConfig, CyclicLr};
use super::{ffb6d_loss_weighted, Ffb6d, Ffb6dConfig, Ffb6dInputs, LossWeights, WeightSource};
use crate::{dks_weights, DksConfig, NetError};

/// One frame's network inputs and targets as plain vectors (FFB6D's dataset dict).
/// `N` points, `N_i = N / 4^i`, `K` = [`Ffb6dConfig::k_n`]; all matrices row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Ffb6dSample {
    /// Image height H (multiple of 8).
    pub height: usize,
    /// Image width W (multiple of 8).
    pub width: usize,
    /// `[3 × H × W]` RGB, 0..255 (channel-major).
    pub rgb: Vec<f32>,
    /// `[in_c × N]`: x, y, z (m, camera frame), r, g, b (0..255), nx, ny, nz.
    pub cld_rgb_nrm: Vec<f32>,
    /// `[N]` pixel `v·W + u` of each point.
    pub choose: Vec<u32>,
    /// Per level i = 0..3: `[N_i × 3]` points (m).
    pub cld_xyz: Vec<Vec<f32>>,
    /// Per level: `[N_i × K]` neighbours within the level.
    pub cld_nei_idx: Vec<Vec<u32>>,
    /// Per level: `[N_{i+1} × K]` pooling neighbourhoods into level i.
    pub cld_sub_idx: Vec<Vec<u32>>,
    /// Per level: `[N_i]` nearest point of level i+1.
    pub cld_interp_idx: Vec<Vec<u32>>,
    /// Per level: `[N_{i+1} × K]` pixels of the stride-[4,8,8,8] grid.
    pub r2p_ds_nei_idx: Vec<Vec<u32>>,
    /// Per level: `[h·w]` nearest level-(i+1) point of each grid pixel.
    pub p2r_ds_nei_idx: Vec<Vec<u32>>,
    /// Per decoder stage j = 0..2: `[N_{3−j} × K]` pixels of the stride-[4,2,2] grid.
    pub r2p_up_nei_idx: Vec<Vec<u32>>,
    /// Per decoder stage: `[h·w]` nearest level-(3−j) point of each grid pixel.
    pub p2r_up_nei_idx: Vec<Vec<u32>>,
    /// `[N]` class per point (0 = background).
    pub labels: Vec<u32>,
    /// `[N × n_kps × 3]` point − keypoint (m, camera frame).
    pub kp_targ_ofst: Vec<f32>,
    /// `[N × 3]` point − centre (m).
    pub ctr_targ_ofst: Vec<f32>,
}

/// A batch of B samples as tensors: the network inputs (U32 indices, f32 values) and
/// the targets `labels` `[B, N]` (U32), `kp_targ_ofst` `[B, N, n_kps, 3]`,
/// `ctr_targ_ofst` `[B, N, 3]` (f32, m).
#[derive(Debug, Clone)]
pub struct Ffb6dBatch {
    /// Network inputs.
    #[doc(hidden)]
    pub inputs: Ffb6dInputs,
    /// Labels tensor.
    #[doc(hidden)]
    pub labels: Tensor,
    /// Keypoint offsets.
    #[doc(hidden)]
    pub kp_targ_ofst: Tensor,
    /// Centre offsets.
    #[doc(hidden)]
    pub ctr_targ_ofst: Tensor,
    /// The labels on the host (B vectors of N), for DKS.
    pub host_labels: Vec<Vec<u32>>,
    /// Per-point offset-loss weights given by the caller (B vectors of N, e.g. the
    /// paper's FPS8 baseline); when set they replace the trainer's rule (DKS or
    /// FFB6D's foreground mask). `None` from [`Ffb6dBatch::from_samples`].
    pub loss_weights: Option<Vec<Vec<f32>>>,
}

impl Ffb6dInputs {
    /// Stacks the network inputs of `samples` (B ≥ 1, equal sizes) for a network of
    /// config `cfg`; targets are neither read nor checked (inference). Errors name the
    /// sample and field whose length is wrong.
    pub fn from_samples(samples: &[Ffb6dSample], cfg: &Ffb6dConfig) -> Result<Self, NetError> {
        let first = samples.first().ok_or_else(|| NetError::Batch("empty FFB6D batch".into()))?;
        let (h, w, n) = (first.height, first.width, first.choose.len());
        let b = samples.len();
        let ni = super::level_sizes(n);
        for (si, s) in samples.iter().enumerate() {
            let bad = |what: &str, got: usize, want: usize| NetError::Sample {
                index: si,
                reason: format!("FFB6D sample: {what} has {got} entries, expected {want}"),
            };
            if s.height != h || s.width != w || s.choose.len() != n {
                return Err(NetError::Sample {
                    index: si,
                    reason: format!(
                        "{}x{} with {} points, the batch's first sample is {h}x{w} with {n}",
                        s.height,
                        s.width,
                        s.choose.len()
                    ),
                });
            }
            let lv = |v: &Vec<Vec<u32>>, m: usize, what: &str| -> Result<(), NetError> {
                if v.len() != m {
                    return Err(bad(what, v.len(), m));
                }
                Ok(())
            };
            lv(&s.cld_nei_idx, 4, "cld_nei_idx levels")?;
            lv(&s.cld_sub_idx, 4, "cld_sub_idx levels")?;
            lv(&s.cld_interp_idx, 4, "cld_interp_idx levels")?;
            lv(&s.r2p_ds_nei_idx, 4, "r2p_ds_nei_idx levels")?;
            lv(&s.p2r_ds_nei_idx, 4, "p2r_ds_nei_idx levels")?;
            lv(&s.r2p_up_nei_idx, 3, "r2p_up_nei_idx levels")?;
            lv(&s.p2r_up_nei_idx, 3, "p2r_up_nei_idx levels")?;
            if s.cld_xyz.len() != 4 {
                return Err(bad("cld_xyz levels", s.cld_xyz.len(), 4));
            }
            for (what, got, want) in [
                ("rgb", s.rgb.len(), 3 * h * w),
                ("cld_rgb_nrm", s.cld_rgb_nrm.len(), cfg.in_c * n),
            ] {
                if got != want {
                    return Err(bad(what, got, want));
                }
            }
            for i in 0..4 {
                if s.cld_xyz[i].len() != ni[i] * 3 {
                    return Err(bad(&format!("cld_xyz{i}"), s.cld_xyz[i].len(), ni[i] * 3));
                }
            }
        }
        // Shapes of the index tensors are checked by `Ffb6dInputs::validate`.
        let k = cfg.k_n;
        let mut inp = Ffb6dInputs {
            rgb: stack_f(samples, |s| &s.rgb, &[b, 3, h, w])?,
            cld_rgb_nrm: stack_f(samples, |s| &s.cld_rgb_nrm, &[b, cfg.in_c, n])?,
            choose: stack_u(samples, |s| &s.choose, n)?,
            cld_xyz: Vec::new(),
            cld_nei_idx: Vec::new(),
            cld_sub_idx: Vec::new(),
            cld_interp_idx: Vec::new(),
            r2p_ds_nei_idx: Vec::new(),
            p2r_ds_nei_idx: Vec::new(),
            r2p_up_nei_idx: Vec::new(),
            p2r_up_nei_idx: Vec::new(),
        };
        for i in 0..4 {
            inp.cld_xyz.push(stack_f(samples, |s| &s.cld_xyz[i], &[b, ni[i], 3])?);
            inp.cld_nei_idx.push(stack_u(samples, |s| &s.cld_nei_idx[i], k)?);
            inp.cld_sub_idx.push(stack_u(samples, |s| &s.cld_sub_idx[i], k)?);
            inp.cld_interp_idx.push(stack_u(samples, |s| &s.cld_interp_idx[i], 1)?);
            inp.r2p_ds_nei_idx.push(stack_u(samples, |s| &s.r2p_ds_nei_idx[i], k)?);
            inp.p2r_ds_nei_idx.push(stack_u(samples, |s| &s.p2r_ds_nei_idx[i], 1)?);
        }
        for j in 0..3 {
            inp.r2p_up_nei_idx.push(stack_u(samples, |s| &s.r2p_up_nei_idx[j], k)?);
            inp.p2r_up_nei_idx.push(stack_u(samples, |s| &s.p2r_up_nei_idx[j], 1)?);
        }
        inp.validate(cfg)?;
        Ok(inp)
    }
}

fn stack_err(source: candle_core::Error) -> NetError {
    NetError::Candle { context: "stacking an FFB6D batch", source: source.into() }
}

/// One f32 field of every sample, concatenated into a tensor of `shape`.
fn stack_f(
    samples: &[Ffb6dSample],
    f: impl Fn(&Ffb6dSample) -> &Vec<f32>,
    shape: &[usize],
) -> Result<Tensor, NetError> {
    let v: Vec<f32> = samples.iter().flat_map(|s| f(s).iter().copied()).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).map_err(stack_err)
}

/// One u32 index field of every sample as `[B, rows, tail]`.
fn stack_u(
    samples: &[Ffb6dSample],
    f: impl Fn(&Ffb6dSample) -> &Vec<u32>,
    tail: usize,
) -> Result<Tensor, NetError> {
    let b = samples.len();
    let v: Vec<u32> = samples.iter().flat_map(|s| f(s).iter().copied()).collect();
    let rows = v.len() / (b * tail).max(1);
    Tensor::from_vec(v, (b, rows, tail), &Device::Cpu).map_err(stack_err)
}

impl Ffb6dBatch {
    /// Stacks `samples` (B ≥ 1, equal sizes) with their targets for a network of config
    /// `cfg`. Errors name the sample and field whose length is wrong.
    pub fn from_samples(samples: &[Ffb6dSample], cfg: &Ffb6dConfig) -> Result<Self, NetError> {
        let inputs = Ffb6dInputs::from_samples(samples, cfg)?;
        let (b, n) = (samples.len(), samples[0].choose.len());
        for (si, s) in samples.iter().enumerate() {
            for (what, got, want) in [
                ("labels", s.labels.len(), n),
                ("kp_targ_ofst", s.kp_targ_ofst.len(), n * cfg.n_kps * 3),
                ("ctr_targ_ofst", s.ctr_targ_ofst.len(), n * 3),
            ] {
                if got != want {
                    return Err(NetError::Sample {
                        index: si,
                        reason: format!("FFB6D sample: {what} has {got} entries, expected {want}"),
                    });
                }
            }
            if let Some(&l) = s.labels.iter().find(|&&l| l as usize >= cfg.n_classes) {
                return Err(NetError::Sample {
                    index: si,
                    reason: format!("label {l} outside 0..{}", cfg.n_classes),
                });
            }
        }
        let labels: Vec<u32> = samples.iter().flat_map(|s| s.labels.iter().copied()).collect();
        Ok(Self {
            inputs,
            labels: Tensor::from_vec(labels, (b, n), &Device::Cpu).map_err(stack_err)?,
            kp_targ_ofst: stack_f(samples, |s| &s.kp_targ_ofst, &[b, n, cfg.n_kps, 3])?,
            ctr_targ_ofst: stack_f(samples, |s| &s.ctr_targ_ofst, &[b, n, 3])?,
            host_labels: samples.iter().map(|s| s.labels.clone()).collect(),
            loss_weights: None,
        })
    }

    /// Batch size B.
    pub fn len(&self) -> usize {
        self.host_labels.len()
    }

    /// True for an empty batch (never built by [`Ffb6dBatch::from_samples`]).
    pub fn is_empty(&self) -> bool {
        self.host_labels.is_empty()
    }
}

/// Learning-rate schedule over the 0-based optimiser step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum LrSchedule {
    /// A constant rate.
    Constant(f64),
    /// FFB6D's triangular CyclicLR ([`CyclicLr::lr_for_step`]).
    Cyclic(CyclicLr),
}

impl LrSchedule {
    /// The rate of step `i`.
    pub fn lr(&self, i: u64) -> f64 {
        match self {
            LrSchedule::Constant(l) => *l,
            LrSchedule::Cyclic(c) => c.lr_for_step(i),
        }
    }
}

/// BatchNorm momentum schedule (PyTorch semantics: weight of the new batch).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum BnMomentum {
    /// A constant momentum (PyTorch default 0.1).
    Constant(f64),
    /// FFB6D's [`ffb6d_bn_momentum`] (0.9, halved every 2·10⁵ samples, ≥ 0.01).
    Ffb6d,
}

/// How [`Ffb6dTrainer`] trains.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Ffb6dTrainConfig {
    /// Loss term weights (default: the paper's 1 seg, 3 kp, 1 ctr).
    pub loss: LossWeights,
    /// DKS-Net offset weights from the fused feature (K = 25, 2/0/1), or FFB6D's
    /// foreground mask when `None`.
    pub dks: Option<DksConfig>,
    /// Learning rate.
    pub lr: LrSchedule,
    /// Adam.
    pub adam: AdamConfig,
    /// BatchNorm momentum.
    pub bn_momentum: BnMomentum,
    /// Seed of the trainer's RNG ([`Ffb6dTrainer::rng`]).
    pub seed: u64,
}

impl Ffb6dTrainConfig {
    /// FFB6D's recipe for a run of `total_steps` (Adam, CyclicLR 1e-5 … 1e-3 with
    /// half cycle total/6, FFB6D's BN momentum) with the paper's loss weights and DKS
    /// (K = 25, weights 2 / 0 / 1).
    pub fn ffb6d(total_steps: u64) -> Self {
        Self {
            loss: LossWeights::paper(),
            dks: Some(DksConfig { k: 25, ..DksConfig::default() }),
            lr: LrSchedule::Cyclic(CyclicLr::ffb6d(total_steps)),
            adam: AdamConfig::default(),
            bn_momentum: BnMomentum::Ffb6d,
            seed: 0,
        }
    }
}

/// Loss terms and statistics of one step or evaluation (batch means where applicable).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepStats {
    /// Weighted total.
    pub all: f64,
    /// Focal segmentation loss.
    pub seg: f64,
    /// Keypoint offset loss (summed over batch and keypoints, as FFB6D).
    pub kp: f64,
    /// Centre offset loss (summed over the batch).
    pub ctr: f64,
    /// Segmentation accuracy over all points.
    pub acc: f64,
    /// Learning rate of the step (0 for evaluations).
    pub lr: f64,
    /// DKS-selected points in the batch.
    pub n_selected: usize,
}

/// Metadata of a checkpoint (the safetensors metadata key [`CKPT_KEY`], as JSON).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// Always [`CKPT_FORMAT`].
    pub format: String,
    /// The network's config.
    pub net: Ffb6dConfig,
    /// The trainer's config.
    pub train: Ffb6dTrainConfig,
    /// `"f32"` or `"f64"`.
    pub dtype: String,
    /// Completed optimiser steps.
    pub step: u64,
    /// Adam's step count.
    pub adam_t: u64,
    /// BatchNorm momentum at save time.
    pub bn_momentum: f64,
    /// The RNG: ChaCha8 seed (hex), stream, word position (decimal).
    pub rng_seed: String,
    /// ChaCha stream.
    pub rng_stream: u64,
    /// ChaCha word position.
    pub rng_word_pos: String,
    /// The caller's own state (data order, best validation, …).
    pub extra: serde_json::Value,
}

/// Metadata key of FFB6D training checkpoints.
pub const CKPT_KEY: &str = "dkspose_ffb6d";
/// Format tag.
pub const CKPT_FORMAT: &str = "dkspose-ffb6d-train/1";

/// The FFB6D trainer: network + Adam + step counter + RNG.
#[derive(Debug)]
pub struct Ffb6dTrainer {
    net: Ffb6d,
    cfg: Ffb6dTrainConfig,
    opt: Adam,
    step: u64,
    rng: ChaCha8Rng,
}

fn ckpt_err(path: &Path, reason: impl Into<String>) -> NetError {
    NetError::Checkpoint { path: path.to_path_buf(), reason: reason.into() }
}

/// Writes `data` to `path` atomically: a temporary file in the same directory, flushed
/// and renamed over `path`.
pub fn write_atomic(path: &Path, data: &[u8]) -> Result<(), NetError> {
    let name = path.file_name().ok_or_else(|| ckpt_err(path, "path has no file name"))?;
    let mut tmp_name = name.to_os_string();
    tmp_name.push(format!(".tmp-{}", std::process::id()));
    let tmp = path.with_file_name(tmp_name);
    let res = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(data)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(source) = res {
        let _ = std::fs::remove_file(&tmp);
        return Err(NetError::Io { path: path.to_path_buf(), source });
    }
    Ok(())
}

impl Ffb6dTrainer {
    /// A trainer for `net` (its parameters all train).
    #[doc(hidden)]
    pub fn new(net: Ffb6d, cfg: Ffb6dTrainConfig) -> Result<Self, NetError> {
        if let LrSchedule::Constant(l) = cfg.lr {
            if !(l.is_finite() && l >= 0.0) {
                return Err(NetError::TrainConfig(format!("learning rate {l}")));
            }
        }
        let opt = Adam::new(net.named_vars().to_vec(), cfg.adam)?;
        let rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        Ok(Self { net, cfg, opt, step: 0, rng })
    }

    /// The network.
    #[doc(hidden)]
    pub fn net(&self) -> &Ffb6d {
        &self.net
    }

    /// The config.
    pub fn config(&self) -> &Ffb6dTrainConfig {
        &self.cfg
    }

    /// Completed steps.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// The trainer's RNG (saved in checkpoints; for the caller's sampling).
    pub fn rng(&mut self) -> &mut ChaCha8Rng {
        &mut self.rng
    }

    /// The optimiser.
    #[doc(hidden)]
    pub fn optimizer(&self) -> &Adam {
        &self.opt
    }

    /// Ends training.
    #[doc(hidden)]
    pub fn into_net(self) -> Ffb6d {
        self.net
    }

    fn losses(
        &self,
        batch: &Ffb6dBatch,
        train: bool,
    ) -> Result<(super::Ffb6dLoss, StepStats), NetError> {
        let fwd = super::prof::scope("step.1 forward");
        let out = self.net.forward(&batch.inputs, train, false)?;
        drop(fwd);
        let _p = super::prof::scope("step.2 dks+loss");
        let e = |context| {
            move |source: candle_core::Error| NetError::Candle { context, source: source.into() }
        };
        let (b, n) = (batch.len(), batch.host_labels.first().map(|l| l.len()).unwrap_or(0));
        let mut n_selected = 0;
        let dev = self.net.device();
        let point_w = match (&batch.loss_weights, &self.cfg.dks) {
            (Some(w), _) => {
                if w.len() != b || w.iter().any(|v| v.len() != n) {
                    return Err(NetError::Batch(format!(
                        "loss weights for {} samples of {:?} points, the batch has {b} of {n}",
                        w.len(),
                        w.iter().map(Vec::len).collect::<Vec<_>>()
                    )));
                }
                let flat: Vec<f32> = w.iter().flatten().copied().collect();
                n_selected = flat.iter().filter(|&&x| x > 1.0).count();
                Some(Tensor::from_vec(flat, (b, n), dev).map_err(e("loss weights"))?)
            }
            (None, None) => None,
            (None, Some(dcfg)) => {
                let fd = out.feature.dim(1).map_err(e("reading the feature"))?;
                // [B, F, N] → point-major [B, N, F], no gradient.
                let feat = out
                    .feature
                    .detach()
                    .transpose(1, 2)
                    .and_then(|t| t.contiguous())
                    .and_then(|t| t.to_dtype(DType::F32))
                    .and_then(|t| t.flatten_all())
                    .and_then(|t| t.to_vec1::<f32>())
                    .map_err(e("reading the feature"))?;
                let mut w = Vec::with_capacity(b * n);
                for (bi, lab) in batch.host_labels.iter().enumerate() {
                    let d = dks_weights(&feat[bi * n * fd..(bi + 1) * n * fd], lab, n, fd, dcfg)?;
                    n_selected += d.selected.len();
                    w.extend(d.weights);
                }
                Some(Tensor::from_vec(w, (b, n), dev).map_err(e("DKS weights"))?)
            }
        };
        // targets are stacked on the host; the loss runs where the network does
        let on = |t: &Tensor| -> Result<Tensor, NetError> {
            if t.device().same_device(dev) {
                Ok(t.clone()) // shares the storage
            } else {
                t.to_device(dev).map_err(e("copying the targets"))
            }
        };
        let loss = ffb6d_loss_weighted(
            &out,
            &on(&batch.labels)?,
            &on(&batch.kp_targ_ofst)?,
            &on(&batch.ctr_targ_ofst)?,
            point_w.as_ref(),
            &self.cfg.loss,
        )?;
        let s = |t: &Tensor| {
            t.to_dtype(DType::F64).and_then(|t| t.to_scalar::<f64>()).map_err(e("reading the loss"))
        };
        let pred = out
            .pred_rgbd_segs
            .argmax(1)
            .and_then(|p| p.to_dtype(DType::U32))
            .and_then(|p| p.flatten_all())
            .and_then(|p| p.to_vec1::<u32>())
            .map_err(e("segmentation accuracy"))?;
        let hits =
            pred.iter().zip(batch.host_labels.iter().flatten()).filter(|(p, l)| p == l).count();
        let stats = StepStats {
            all: s(&loss.all)?,
            seg: s(&loss.seg)?,
            kp: s(&loss.kp)?,
            ctr: s(&loss.ctr)?,
            acc: hits as f64 / pred.len().max(1) as f64,
            lr: 0.0,
            n_selected,
        };
        Ok((loss, stats))
    }

    /// The scheduled learning rate of the next step; sets the scheduled BatchNorm
    /// momentum for `batch`'s train-mode forward.
    fn schedule(&self, batch: &Ffb6dBatch) -> f64 {
        let m = match self.cfg.bn_momentum {
            BnMomentum::Constant(m) => m,
            BnMomentum::Ffb6d => ffb6d_bn_momentum(self.step, batch.len()),
        };
        self.net.set_bn_momentum(m);
        self.cfg.lr.lr(self.step)
    }

    /// One optimiser step on `batch`: BatchNorm in train mode (running statistics
    /// updated with the scheduled momentum), loss, backward, Adam at the scheduled
    /// rate. A non-finite loss is reported and nothing is updated but the running
    /// statistics.
    pub fn step(&mut self, batch: &Ffb6dBatch) -> Result<StepStats, NetError> {
        let lr = self.schedule(batch);
        let (loss, mut stats) = self.losses(batch, true)?;
        if !stats.all.is_finite() {
            return Err(NetError::NonFiniteLoss(format!("{stats:?}")));
        }
        let bwd = super::prof::scope("step.3 backward");
        let grads = loss.all.backward().map_err(|source| NetError::Candle {
            context: "FFB6D backward pass",
            source: source.into(),
        })?;
        drop(bwd);
        let _p = super::prof::scope("step.4 adam");
        self.opt.step(&grads, lr)?;
        self.step += 1;
        stats.lr = lr;
        Ok(stats)
    }

    /// One data-parallel step: as [`Ffb6dTrainer::step`] on this rank's `batch`, with
    /// the gradients, BatchNorm running statistics and loss terms averaged over the
    /// ranks of `group` before the update (every rank must call it with the same
    /// network, in step). A non-finite loss on any rank skips the update on all of them
    /// (the running statistics stay averaged). [`Collective::single`] is
    /// [`Ffb6dTrainer::step`]. The returned losses and accuracy are the ranks' means;
    /// `n_selected` is this rank's.
    ///
    /// [`Collective::single`]: super::dist::Collective::single
    pub fn step_synced(
        &mut self,
        batch: &Ffb6dBatch,
        group: &super::dist::Collective,
    ) -> Result<StepStats, NetError> {
        if group.is_single() {
            return self.step(batch);
        }
        let e = |context| {
            move |source: candle_core::Error| NetError::Candle { context, source: source.into() }
        };
        let lr = self.schedule(batch);
        let (loss, mut stats) = self.losses(batch, true)?;
        let finite = stats.all.is_finite();
        let mut grads = if finite {
            Some(loss.all.backward().map_err(e("FFB6D backward pass"))?)
        } else {
            None
        };
        let dev = self.net.device().clone();
        let vars = self.net.named_vars().to_vec();
        let buffers = self.net.named_buffers().to_vec();
        let mut parts = Vec::with_capacity(vars.len() + buffers.len() + 1);
        for (_, v) in &vars {
            let g = grads.as_ref().and_then(|g| g.get(v.as_tensor()));
            parts.push(
                match g {
                    Some(g) => g.flatten_all().and_then(|g| g.to_dtype(DType::F32)),
                    None => Tensor::zeros(v.elem_count(), DType::F32, &dev),
                }
                .map_err(e("flattening the gradients"))?,
            );
        }
        for (_, b) in &buffers {
            parts.push(
                b.as_tensor()
                    .flatten_all()
                    .and_then(|t| t.to_dtype(DType::F32))
                    .map_err(e("flattening the running statistics"))?,
            );
        }
        let tail: Vec<f32> = if finite {
            [stats.all, stats.seg, stats.kp, stats.ctr, stats.acc, 0.0].map(|x| x as f32).to_vec()
        } else {
            vec![0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
        };
        parts.push(Tensor::from_vec(tail, 6, &dev).map_err(e("the loss terms"))?);
        let flat = Tensor::cat(&parts, 0).map_err(e("flattening the gradients"))?;
        let sum = group.sum(&flat)?;
        let n = flat.dim(0).map_err(e("the gradient buffer"))?;
        let w = group.world_size() as f64;
        let tail = sum
            .narrow(0, n - 6, 6)
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(e("reading the loss terms"))?;
        let avg = sum.affine(1.0 / w, 0.0).map_err(e("averaging the gradients"))?;
        let mut off = 0;
        let mut take = |len: usize, shape: &[usize], dtype: DType| {
            let t = avg
                .narrow(0, off, len)
                .and_then(|t| t.reshape(shape))
                .and_then(|t| t.to_dtype(dtype));
            off += len;
            t.map_err(e("splitting the averaged gradients"))
        };
        let mut avg_grads = Vec::with_capacity(vars.len());
        for (_, v) in &vars {
            avg_grads.push(take(v.elem_count(), v.dims(), v.dtype())?);
        }
        for (_, b) in &buffers {
            let t = take(b.elem_count(), b.dims(), b.dtype())?;
            b.set(&t).map_err(e("setting the averaged running statistics"))?;
        }
        if tail[5] > 0.0 {
            return Err(NetError::NonFiniteLoss(format!(
                "on {} of {} data-parallel ranks ({stats:?} here); update skipped on all",
                tail[5], w
            )));
        }
        let Some(g) = grads.as_mut() else {
            return Err(NetError::NonFiniteLoss(format!("{stats:?}")));
        };
        for ((_, v), a) in vars.iter().zip(avg_grads) {
            g.insert(v.as_tensor(), a);
        }
        self.opt.step(g, lr)?;
        self.step += 1;
        let mean = |i: usize| f64::from(tail[i]) / w;
        (stats.all, stats.seg, stats.kp, stats.ctr, stats.acc) =
            (mean(0), mean(1), mean(2), mean(3), mean(4));
        stats.lr = lr;
        Ok(stats)
    }

    /// Loss and accuracy of `batch` in eval mode (running statistics, no update).
    pub fn evaluate(&self, batch: &Ffb6dBatch) -> Result<StepStats, NetError> {
        Ok(self.losses(batch, false)?.1)
    }

    /// Loss and accuracy of `batch` with train-mode BatchNorm (the batch's own
    /// statistics, as a step sees them) and nothing updated: the running statistics
    /// are frozen for the call. Compared with [`Ffb6dTrainer::evaluate`] it tells a
    /// generalisation gap from a running-statistics one.
    pub fn evaluate_batch_stats(&self, batch: &Ffb6dBatch) -> Result<StepStats, NetError> {
        let m = self.net.bn_momentum();
        self.net.set_bn_momentum(0.0);
        let r = self.losses(batch, true).map(|x| x.1);
        self.net.set_bn_momentum(m);
        r
    }

    /// Writes a checkpoint to `path` (atomic): every parameter and running statistic
    /// (`net.<name>`), Adam's moments (`adam.m.<name>`, `adam.v.<name>`) and, in the
    /// metadata, configs, step, Adam's t, the RNG state and `extra`.
    pub fn save(&self, path: &Path, extra: serde_json::Value) -> Result<(), NetError> {
        let e = |source: candle_core::Error| NetError::Candle {
            context: "reading weights for a checkpoint",
            source: source.into(),
        };
        let (adam, adam_t) = self.opt.state();
        let mut named: Vec<(String, Tensor)> =
            self.net.state_tensors().into_iter().map(|(n, t)| (format!("net.{n}"), t)).collect();
        named.extend(adam.into_iter().map(|(n, t)| (format!("adam.{n}"), t)));
        let (dt, tag) = match self.net.dtype() {
            DType::F64 => (Dtype::F64, "f64"),
            _ => (Dtype::F32, "f32"),
        };
        let mut blobs: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::with_capacity(named.len());
        for (n, t) in named {
            let flat = t.flatten_all().map_err(e)?;
            let bytes: Vec<u8> = match dt {
                Dtype::F64 => {
                    flat.to_vec1::<f64>().map_err(e)?.iter().flat_map(|v| v.to_le_bytes()).collect()
                }
                _ => {
                    flat.to_vec1::<f32>().map_err(e)?.iter().flat_map(|v| v.to_le_bytes()).collect()
                }
            };
            blobs.push((n, t.dims().to_vec(), bytes));
        }
        let views = blobs
            .iter()
            .map(|(n, shape, bytes)| {
                TensorView::new(dt, shape.clone(), bytes)
                    .map(|v| (n.as_str(), v))
                    .map_err(|er| ckpt_err(path, format!("tensor {n}: {er}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let seed: String = self.rng.get_seed().iter().map(|b| format!("{b:02x}")).collect();
        let meta = CheckpointMeta {
            format: CKPT_FORMAT.into(),
            net: self.net.config().clone(),
            train: self.cfg,
            dtype: tag.into(),
            step: self.step,
            adam_t,
            bn_momentum: self.net.bn_momentum(),
            rng_seed: seed,
            rng_stream: self.rng.get_stream(),
            rng_word_pos: self.rng.get_word_pos().to_string(),
            extra,
        };
        let json = serde_json::to_string(&meta)
            .map_err(|er| ckpt_err(path, format!("cannot encode metadata: {er}")))?;
        let data =
            safetensors::serialize(views, Some(HashMap::from([(CKPT_KEY.to_string(), json)])))
                .map_err(|er| ckpt_err(path, format!("cannot serialise: {er}")))?;
        write_atomic(path, &data)
    }

    /// Reads only the metadata of a checkpoint.
    pub fn read_meta(path: &Path) -> Result<CheckpointMeta, NetError> {
        let bytes = std::fs::read(path)
            .map_err(|source| NetError::Io { path: path.to_path_buf(), source })?;
        meta_of(&bytes, path)
    }

    /// Restores a trainer from a checkpoint written by [`Ffb6dTrainer::save`]; returns
    /// it with the checkpoint's `extra`. Errors name the file and what is missing.
    #[doc(hidden)]
    pub fn load(path: &Path, device: &Device) -> Result<(Self, serde_json::Value), NetError> {
        let bytes = std::fs::read(path)
            .map_err(|source| NetError::Io { path: path.to_path_buf(), source })?;
        let meta = meta_of(&bytes, path)?;
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|er| ckpt_err(path, format!("not a valid safetensors file ({er})")))?;
        let dtype = match meta.dtype.as_str() {
            "f32" => DType::F32,
            "f64" => DType::F64,
            d => return Err(ckpt_err(path, format!("unknown dtype {d}"))),
        };
        let mut net_t = HashMap::new();
        let mut adam_t = HashMap::new();
        for (name, view) in st.tensors() {
            let t = match view.dtype() {
                Dtype::F32 => {
                    let v: Vec<f32> = view
                        .data()
                        .chunks_exact(4)
                        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                        .collect();
                    Tensor::from_vec(v, view.shape(), device)
                }
                Dtype::F64 => {
                    let v: Vec<f64> = view
                        .data()
                        .chunks_exact(8)
                        .map(|c| {
                            let mut a = [0u8; 8];
                            a.copy_from_slice(c);
                            f64::from_le_bytes(a)
                        })
                        .collect();
                    Tensor::from_vec(v, view.shape(), device)
                }
                d => return Err(ckpt_err(path, format!("tensor {name} has dtype {d:?}"))),
            }
            .map_err(|source| NetError::Candle {
                context: "reading a checkpoint",
                source: source.into(),
            })?;
            if let Some(n) = name.strip_prefix("net.") {
                net_t.insert(n.to_string(), t);
            } else if let Some(n) = name.strip_prefix("adam.") {
                adam_t.insert(n.to_string(), t);
            } else {
                return Err(ckpt_err(path, format!("unexpected tensor {name}")));
            }
        }
        let net = Ffb6d::new(&meta.net, &WeightSource::Zeros, dtype, device)?;
        net.load_state_tensors(&net_t, path)?;
        net.set_bn_momentum(meta.bn_momentum);
        let mut tr = Self::new(net, meta.train)?;
        tr.opt.load_state(&adam_t, meta.adam_t, path)?;
        tr.step = meta.step;
        let seed_bytes: Vec<u8> = (0..meta.rng_seed.len() / 2)
            .map(|i| u8::from_str_radix(&meta.rng_seed[2 * i..2 * i + 2], 16))
            .collect::<Result<_, _>>()
            .map_err(|er| ckpt_err(path, format!("bad RNG seed: {er}")))?;
        let seed: [u8; 32] =
            seed_bytes.try_into().map_err(|_| ckpt_err(path, "RNG seed must be 32 bytes"))?;
        let word_pos: u128 = meta
            .rng_word_pos
            .parse()
            .map_err(|er| ckpt_err(path, format!("bad RNG word position: {er}")))?;
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(meta.rng_stream);
        rng.set_word_pos(word_pos);
        tr.rng = rng;
        Ok((tr, meta.extra))
    }
}

fn meta_of(bytes: &[u8], path: &Path) -> Result<CheckpointMeta, NetError> {
    let (_, m) = SafeTensors::read_metadata(bytes)
        .map_err(|er| ckpt_err(path, format!("not a valid safetensors file ({er})")))?;
    let json = m.metadata().as_ref().and_then(|mm| mm.get(CKPT_KEY)).ok_or_else(|| {
        ckpt_err(path, format!("no '{CKPT_KEY}' metadata: not an FFB6D training checkpoint"))
    })?;
    let meta: CheckpointMeta = serde_json::from_str(json)
        .map_err(|er| ckpt_err(path, format!("invalid metadata: {er}")))?;
    if meta.format != CKPT_FORMAT {
        return Err(ckpt_err(path, format!("format '{}', expected '{CKPT_FORMAT}'", meta.format)));
    }
    Ok(meta)
}

/// A run directory of checkpoints `ckpt-<step>.safetensors` (keeps the last `keep`),
/// `best.safetensors` (lowest validation loss so far) and `best.json`.
#[derive(Debug, Clone)]
pub struct CheckpointDir {
    /// The directory.
    pub dir: PathBuf,
    /// How many step checkpoints to keep (≥ 1).
    pub keep: usize,
}

#[derive(Debug, Serialize, Deserialize)]
struct BestInfo {
    step: u64,
    val_loss: f64,
}

impl CheckpointDir {
    /// Creates the directory if needed.
    pub fn new(dir: &Path, keep: usize) -> Result<Self, NetError> {
        std::fs::create_dir_all(dir)
            .map_err(|source| NetError::Io { path: dir.to_path_buf(), source })?;
        Ok(Self { dir: dir.to_path_buf(), keep: keep.max(1) })
    }

    /// The path of step `step`'s checkpoint.
    pub fn path_of(&self, step: u64) -> PathBuf {
        self.dir.join(format!("ckpt-{step:09}.safetensors"))
    }

    /// Step checkpoints present, ascending by step.
    pub fn list(&self) -> Result<Vec<(u64, PathBuf)>, NetError> {
        let rd = std::fs::read_dir(&self.dir)
            .map_err(|source| NetError::Io { path: self.dir.clone(), source })?;
        let mut v = Vec::new();
        for ent in rd.flatten() {
            let name = ent.file_name().to_string_lossy().to_string();
            if let Some(s) = name.strip_prefix("ckpt-").and_then(|r| r.strip_suffix(".safetensors"))
            {
                if let Ok(step) = s.parse::<u64>() {
                    v.push((step, ent.path()));
                }
            }
        }
        v.sort();
        Ok(v)
    }

    /// The newest step checkpoint.
    pub fn latest(&self) -> Result<Option<PathBuf>, NetError> {
        Ok(self.list()?.pop().map(|(_, p)| p))
    }

    /// The best validation loss recorded so far.
    pub fn best_loss(&self) -> Option<f64> {
        let text = std::fs::read_to_string(self.dir.join("best.json")).ok()?;
        serde_json::from_str::<BestInfo>(&text).ok().map(|b| b.val_loss)
    }

    /// Saves the trainer's checkpoint for its current step, prunes old ones, and when
    /// `val_loss` beats the best so far also writes `best.safetensors`. Returns whether
    /// it became the best.
    pub fn save(
        &self,
        tr: &Ffb6dTrainer,
        val_loss: Option<f64>,
        extra: serde_json::Value,
    ) -> Result<bool, NetError> {
        let path = self.path_of(tr.step_count());
        tr.save(&path, extra.clone())?;
        let all = self.list()?;
        if all.len() > self.keep {
            for (_, p) in &all[..all.len() - self.keep] {
                std::fs::remove_file(p)
                    .map_err(|source| NetError::Io { path: p.clone(), source })?;
            }
        }
        let mut best = false;
        if let Some(v) = val_loss.filter(|v| v.is_finite()) {
            if self.best_loss().is_none_or(|b| v < b) {
                tr.save(&self.dir.join("best.safetensors"), extra)?;
                let info = serde_json::to_vec(&BestInfo { step: tr.step_count(), val_loss: v })
                    .map_err(|er| ckpt_err(&self.dir, format!("best.json: {er}")))?;
                write_atomic(&self.dir.join("best.json"), &info)?;
                best = true;
            }
        }
        Ok(best)
    }
}
