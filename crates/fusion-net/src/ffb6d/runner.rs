//! The FFB6D network behind plain Rust types, for callers that must not know candle
//! (the `dkspose` facade): a CPU trainer built from a config or a checkpoint, and an
//! inference model returning the same [`Prediction`] as the small network.
//!
//! Everything here runs in f32, on the CPU unless a [`ComputeDevice`] says otherwise
//! (`*_on` constructors; CUDA needs the crate's `cuda` feature). Inputs are [`Ffb6dSample`]s (host vectors);
//! outputs are host vectors in the conventions of [`Prediction`]: per point (N rows),
//! offsets `point − target` in metres, camera frame.

use std::path::Path;

use candle_core::{DType, Tensor};

use super::train::{Ffb6dBatch, Ffb6dSample, Ffb6dTrainConfig, Ffb6dTrainer, CKPT_KEY};
use super::{Ffb6d, Ffb6dConfig, Ffb6dInputs, HeadPoints, WeightSource};
use crate::{ComputeDevice, NetError, Prediction};

fn candle(context: &'static str) -> impl Fn(candle_core::Error) -> NetError {
    move |source| NetError::Candle { context, source: source.into() }
}

impl Ffb6dTrainer {
    /// A fresh CPU f32 trainer: `net_cfg` initialised from `WeightSource::Random{init_seed}`.
    pub fn new_cpu(
        net_cfg: &Ffb6dConfig,
        train_cfg: Ffb6dTrainConfig,
        init_seed: u64,
    ) -> Result<Self, NetError> {
        Self::new_on(
            net_cfg,
            train_cfg,
            &WeightSource::Random { seed: init_seed },
            ComputeDevice::Cpu,
        )
    }

    /// A fresh CPU f32 trainer with weights from `src` (e.g.
    /// [`WeightSource::RandomWithBackbone`] for an ImageNet-initialised ResNet).
    pub fn new_cpu_from(
        net_cfg: &Ffb6dConfig,
        train_cfg: Ffb6dTrainConfig,
        src: &WeightSource,
    ) -> Result<Self, NetError> {
        Self::new_on(net_cfg, train_cfg, src, ComputeDevice::Cpu)
    }

    /// [`Ffb6dTrainer::load`] on the CPU.
    pub fn load_cpu(path: &Path) -> Result<(Self, serde_json::Value), NetError> {
        Self::load_on(path, ComputeDevice::Cpu)
    }

    /// A fresh f32 trainer on `device` with weights from `src`.
    pub fn new_on(
        net_cfg: &Ffb6dConfig,
        train_cfg: Ffb6dTrainConfig,
        src: &WeightSource,
        device: ComputeDevice,
    ) -> Result<Self, NetError> {
        let net = Ffb6d::new(net_cfg, src, DType::F32, &device.candle()?)?;
        Ffb6dTrainer::new(net, train_cfg)
    }

    /// [`Ffb6dTrainer::load`] onto `device` (a checkpoint written on any device).
    pub fn load_on(
        path: &Path,
        device: ComputeDevice,
    ) -> Result<(Self, serde_json::Value), NetError> {
        Ffb6dTrainer::load(path, &device.candle()?)
    }

    /// The device the network lives on.
    pub fn device(&self) -> ComputeDevice {
        ComputeDevice::of(self.net().device())
    }

    /// Joins a data-parallel run as rank `rank` of `world` (one process per GPU, NCCL on
    /// this trainer's device; see [`super::dist::Collective`]). `id_file`: a fresh path
    /// every rank can read, written by rank 0; the others wait up to `wait_s` seconds.
    /// An error in a build without the `nccl` feature or off a CUDA device.
    pub fn nccl_group(
        &self,
        rank: usize,
        world: usize,
        id_file: &Path,
        wait_s: f64,
    ) -> Result<super::dist::Collective, NetError> {
        super::dist::Collective::nccl(rank, world, id_file, self.net().device(), wait_s)
    }

    /// One step on host samples (stacked with [`Ffb6dBatch::from_samples`]).
    pub fn step_samples(
        &mut self,
        samples: &[Ffb6dSample],
    ) -> Result<super::train::StepStats, NetError> {
        let b = Ffb6dBatch::from_samples(samples, self.net().config())?;
        self.step(&b)
    }

    /// Re-estimates every BatchNorm's running statistics with the current weights
    /// ("precise BN"): train-mode forwards over `batches` with momentum `1/(i+1)`, so
    /// each running mean / variance becomes the average of the batches' (unbiased)
    /// statistics. Parameters, optimiser state and step are untouched; the momentum
    /// is restored. FFB6D's schedule (momentum 0.9) leaves statistics of the last
    /// training batch only, and with small batches of few scenes the eval-mode network
    /// is far worse than with batch statistics (measured: validation loss 335 vs 17
    /// after 100 `tiny` steps).
    pub fn recalibrate_bn(&self, batches: &[Ffb6dBatch]) -> Result<(), NetError> {
        let m = self.net().bn_momentum();
        let mut r = Ok(());
        for (i, b) in batches.iter().enumerate() {
            self.net().set_bn_momentum(1.0 / (i as f64 + 1.0));
            if let Err(e) = self.net().forward(&b.inputs, true, false) {
                r = Err(e);
                break;
            }
        }
        self.net().set_bn_momentum(m);
        r
    }

    /// Every parameter and running statistic as `(name, f32 values)`, in state order
    /// (for comparing two trainers bit for bit).
    pub fn state_values(&self) -> Result<Vec<(String, Vec<f32>)>, NetError> {
        state_values(self.net())
    }
}

fn state_values(net: &Ffb6d) -> Result<Vec<(String, Vec<f32>)>, NetError> {
    net.state_tensors()
        .into_iter()
        .map(|(n, t)| {
            let v = t
                .to_dtype(DType::F32)
                .and_then(|t| t.flatten_all())
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(candle("reading network state"))?;
            Ok((n, v))
        })
        .collect()
}

/// True when `path` is a safetensors file with the FFB6D training-checkpoint metadata
/// (as written by [`Ffb6dTrainer::save`]). Unreadable or non-safetensors files give
/// `Ok(false)` only when they are valid safetensors without that key; I/O errors and
/// corrupt headers are errors naming the file.
pub fn is_ffb6d_checkpoint(path: &Path) -> Result<bool, NetError> {
    use std::io::Read;
    let mut f = std::fs::File::open(path)
        .map_err(|source| NetError::Io { path: path.to_path_buf(), source })?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len).map_err(|source| NetError::Io { path: path.to_path_buf(), source })?;
    let n = u64::from_le_bytes(len);
    if n > 100_000_000 {
        return Err(NetError::Checkpoint {
            path: path.to_path_buf(),
            reason: format!("safetensors header of {n} bytes: not a safetensors file"),
        });
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header)
        .map_err(|source| NetError::Io { path: path.to_path_buf(), source })?;
    let v: serde_json::Value =
        serde_json::from_slice(&header).map_err(|e| NetError::Checkpoint {
            path: path.to_path_buf(),
            reason: format!("safetensors header is not JSON ({e})"),
        })?;
    Ok(v.get("__metadata__").and_then(|m| m.get(CKPT_KEY)).is_some())
}

/// An FFB6D network for inference (eval-mode BatchNorm, CPU, f32).
#[derive(Debug)]
pub struct Ffb6dModel {
    net: Ffb6d,
}

impl Ffb6dModel {
    /// Loads the network of a training checkpoint ([`Ffb6dTrainer::save`]).
    pub fn load(path: &Path) -> Result<Self, NetError> {
        Self::load_on(path, ComputeDevice::Cpu)
    }

    /// [`Ffb6dModel::load`] onto `device`.
    pub fn load_on(path: &Path, device: ComputeDevice) -> Result<Self, NetError> {
        let (t, _) = Ffb6dTrainer::load_on(path, device)?;
        Ok(Self { net: t.into_net() })
    }

    /// The device the network lives on.
    pub fn device(&self) -> ComputeDevice {
        ComputeDevice::of(self.net.device())
    }

    /// Builds `cfg` with weights from `src` (e.g. FFB6D's released `.pth` via
    /// [`WeightSource::Pth`] or a safetensors `state_dict`).
    pub fn from_source(cfg: &Ffb6dConfig, src: &WeightSource) -> Result<Self, NetError> {
        Self::from_source_on(cfg, src, ComputeDevice::Cpu)
    }

    /// [`Ffb6dModel::from_source`] on `device`.
    pub fn from_source_on(
        cfg: &Ffb6dConfig,
        src: &WeightSource,
        device: ComputeDevice,
    ) -> Result<Self, NetError> {
        Ok(Self { net: Ffb6d::new(cfg, src, DType::F32, &device.candle()?)? })
    }

    /// Wraps a trained network.
    pub fn from_trainer(t: Ffb6dTrainer) -> Self {
        Self { net: t.into_net() }
    }

    /// The network's config.
    pub fn config(&self) -> &Ffb6dConfig {
        self.net.config()
    }

    /// Trainable parameters.
    pub fn n_params(&self) -> usize {
        self.net.n_params()
    }

    /// Every parameter and running statistic as `(name, f32 values)`.
    pub fn state_values(&self) -> Result<Vec<(String, Vec<f32>)>, NetError> {
        state_values(&self.net)
    }

    /// Eval-mode forward of a batch of samples (targets may be empty) → one
    /// [`Prediction`] per sample: argmax labels, `1 − softmax(background)`, centre and
    /// keypoint offsets (point-major, `N × n_kps` rows for keypoints) and the fused
    /// 128-d feature (point-major `N × 128`).
    pub fn predict(&self, samples: &[Ffb6dSample]) -> Result<Vec<Prediction>, NetError> {
        self.predict_with(samples, &HeadPoints::All)
    }

    /// [`Ffb6dModel::predict`] with the centre and keypoint heads only on `heads`' points
    /// (`HeadPoints::Predicted`: DKS-Net's FBP); the other points' offsets are 0.
    pub fn predict_with(
        &self,
        samples: &[Ffb6dSample],
        heads: &HeadPoints,
    ) -> Result<Vec<Prediction>, NetError> {
        let cfg = self.net.config();
        let inputs = Ffb6dInputs::from_samples(samples, cfg)?;
        let out = self.net.forward_with(&inputs, false, false, heads)?;
        let host = |t: &Tensor, what: &'static str| -> Result<Vec<f32>, NetError> {
            t.to_dtype(DType::F32)
                .and_then(|t| t.contiguous())
                .and_then(|t| t.flatten_all())
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(candle(what))
        };
        let (b, c, n) = out.pred_rgbd_segs.dims3().map_err(candle("segmentation shape"))?;
        let probs = candle_nn::ops::softmax(&out.pred_rgbd_segs, 1)
            .map_err(candle("segmentation softmax"))?;
        let logits = host(&out.pred_rgbd_segs, "segmentation logits")?;
        let probs = host(&probs, "segmentation probabilities")?;
        let kp = host(&out.pred_kp_ofs, "keypoint offsets")?; // [B, K, N, 3]
        let ctr = host(&out.pred_ctr_ofs, "centre offsets")?; // [B, 1, N, 3]
        let fd = out.feature.dim(1).map_err(candle("feature shape"))?;
        let feat = host(
            &out.feature.transpose(1, 2).map_err(candle("feature transpose"))?,
            "fused feature",
        )?; // [B, N, F]
        let nk = cfg.n_kps;
        let mut preds = Vec::with_capacity(b);
        for bi in 0..b {
            let mut labels = Vec::with_capacity(n);
            let mut fg_prob = Vec::with_capacity(n);
            for i in 0..n {
                let mut best = 0;
                for k in 1..c {
                    if logits[(bi * c + k) * n + i] > logits[(bi * c + best) * n + i] {
                        best = k;
                    }
                }
                labels.push(best as u32);
                fg_prob.push(1.0 - probs[(bi * c) * n + i]);
            }
            let ctr_of = (0..n)
                .map(|i| {
                    let o = (bi * n + i) * 3;
                    [ctr[o], ctr[o + 1], ctr[o + 2]]
                })
                .collect();
            let mut kp_of = Vec::with_capacity(n * nk);
            for i in 0..n {
                for k in 0..nk {
                    let o = ((bi * nk + k) * n + i) * 3;
                    kp_of.push([kp[o], kp[o + 1], kp[o + 2]]);
                }
            }
            preds.push(Prediction {
                labels,
                fg_prob,
                ctr_of,
                kp_of,
                feature: feat[bi * n * fd..(bi + 1) * n * fd].to_vec(),
            });
        }
        Ok(preds)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ffb6d::synthetic::random_sample;

    fn micro() -> Ffb6dConfig {
        Ffb6dConfig {
            k_n: 8,
            d_out: [4, 4, 8, 8],
            width_div: 8,
            resnet_blocks: [1, 1, 1, 1],
            ..Ffb6dConfig::tiny(3)
        }
    }

    #[test]
    fn clean_mode_ignores_a_shift_of_the_whole_cloud_and_ffb6d_mode_does_not() {
        let shifted = |s: &Ffb6dSample| {
            let mut t = s.clone();
            let n = t.choose.len();
            let d = [0.3f32, -0.2, 0.5];
            for (c, dc) in d.iter().enumerate() {
                for v in &mut t.cld_rgb_nrm[c * n..(c + 1) * n] {
                    *v += dc;
                }
            }
            for lvl in &mut t.cld_xyz {
                for p in lvl.chunks_exact_mut(3) {
                    for c in 0..3 {
                        p[c] += d[c];
                    }
                }
            }
            t
        };
        for (mode, invariant) in [
            (super::super::Ffb6dMode::Clean, true),
            (super::super::Ffb6dMode::Ffb6dCompatible, false),
        ] {
            let cfg = Ffb6dConfig { mode, ..micro() };
            let s = random_sample(&cfg, 32, 48, 512, 4).unwrap();
            let t = Ffb6dTrainer::new_cpu(&cfg, Ffb6dTrainConfig::ffb6d(10), 2).unwrap();
            let run = |s: &Ffb6dSample| {
                let b = Ffb6dBatch::from_samples(std::slice::from_ref(s), &cfg).unwrap();
                // Eval mode: in train mode every BatchNorm would also remove the
                // shift (it moves each channel by a constant over the batch).
                let o = t.net().forward(&b.inputs, false, false).unwrap();
                o.pred_rgbd_segs.flatten_all().unwrap().to_vec1::<f32>().unwrap()
            };
            let (a, b) = (run(&s), run(&shifted(&s)));
            let scale = a.iter().fold(0f32, |m, v| m.max(v.abs()));
            let diff = a.iter().zip(&b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            if invariant {
                assert!(diff <= 1e-5 * scale, "{mode:?}: max diff {diff} of {scale}");
            } else {
                assert!(diff > 1e-4 * scale, "{mode:?}: shift changed little ({diff} of {scale})");
            }
        }
    }

    #[test]
    fn clean_mode_offsets_are_the_heads_raw_outputs_in_decimetres() {
        // pred = CLEAN_OFFSET_UNIT_M · (W·h + b) for the centre head's last conv, with h
        // its recorded input; FFB6D mode returns W·h + b itself.
        for (mode, unit) in [
            (super::super::Ffb6dMode::Clean, super::super::CLEAN_OFFSET_UNIT_M),
            (super::super::Ffb6dMode::Ffb6dCompatible, 1.0),
        ] {
            let cfg = Ffb6dConfig { mode, ..micro() };
            let s = random_sample(&cfg, 32, 48, 256, 6).unwrap();
            let t = Ffb6dTrainer::new_cpu(&cfg, Ffb6dTrainConfig::ffb6d(10), 3).unwrap();
            let b = Ffb6dBatch::from_samples(std::slice::from_ref(&s), &cfg).unwrap();
            let o = t.net().forward(&b.inputs, false, true).unwrap();
            let h = o.activations["ctr_ofst_layer.2.out"].squeeze(0).unwrap(); // [C, N]
            let st: std::collections::HashMap<_, _> = t.net().state_tensors().into_iter().collect();
            let w = st["ctr_ofst_layer.3.conv.weight"].squeeze(2).unwrap(); // [3, C]
            let bias = st["ctr_ofst_layer.3.conv.bias"].unsqueeze(1).unwrap(); // [3, 1]
            let raw = w.matmul(&h).unwrap().broadcast_add(&bias).unwrap(); // [3, N]
            let raw = raw.t().unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let pred = o.pred_ctr_ofs.flatten_all().unwrap().to_vec1::<f32>().unwrap(); // [N, 3]
            assert_eq!(raw.len(), pred.len());
            let scale = raw.iter().fold(0f32, |m, v| m.max(v.abs()));
            assert!(scale > 0.0);
            for (r, p) in raw.iter().zip(&pred) {
                let want = (f64::from(*r) * unit) as f32;
                assert!((p - want).abs() <= 1e-5 * scale, "{mode:?}: {p} vs {want}");
            }
        }
    }

    #[test]
    fn a_batch_gives_each_sample_the_outputs_it_gets_alone() {
        // Eval mode (running statistics): batch items must not see each other.
        let cfg = micro();
        let t = Ffb6dTrainer::new_cpu(&cfg, Ffb6dTrainConfig::ffb6d(10), 5).unwrap();
        let s: Vec<_> = (0..3).map(|i| random_sample(&cfg, 32, 48, 512, 20 + i).unwrap()).collect();
        let run = |ss: &[Ffb6dSample]| {
            let b = Ffb6dBatch::from_samples(ss, &cfg).unwrap();
            let o = t.net().forward(&b.inputs, false, false).unwrap();
            let v = |x: &Tensor| x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            [v(&o.pred_rgbd_segs), v(&o.pred_kp_ofs), v(&o.pred_ctr_ofs)]
        };
        let all = run(&s);
        for (i, si) in s.iter().enumerate() {
            let one = run(std::slice::from_ref(si));
            for (k, (a, o)) in all.iter().zip(&one).enumerate() {
                let n = o.len();
                let part = &a[i * n..(i + 1) * n];
                let scale = o.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
                let diff = part.iter().zip(o).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
                assert!(diff <= 1e-4 * scale, "sample {i}, output {k}: {diff} of {scale}");
            }
        }
    }

    #[test]
    fn fresh_offset_heads_start_near_zero_and_the_seg_head_does_not() {
        // Train-mode forward (batch statistics, as in the first optimiser step) of a
        // freshly drawn network: offsets at centimetre scale, logits at He scale.
        let cfg = micro();
        let s = random_sample(&cfg, 32, 48, 512, 3).unwrap();
        let t = Ffb6dTrainer::new_cpu(&cfg, Ffb6dTrainConfig::ffb6d(10), 7).unwrap();
        let b = Ffb6dBatch::from_samples(std::slice::from_ref(&s), &cfg).unwrap();
        let out = t.net().forward(&b.inputs, true, false).unwrap();
        let rms = |x: &Tensor| {
            let v = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            (v.iter().map(|a| f64::from(*a).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
        };
        let (kp, ctr, seg) =
            (rms(&out.pred_kp_ofs), rms(&out.pred_ctr_ofs), rms(&out.pred_rgbd_segs));
        assert!(kp > 1e-4 && kp < 0.03, "initial keypoint offsets RMS {kp} m");
        assert!(ctr > 1e-4 && ctr < 0.03, "initial centre offsets RMS {ctr} m");
        assert!(seg > 0.2, "initial segmentation logits RMS {seg}");
    }

    #[test]
    fn predict_matches_the_raw_forward_and_checkpoints_are_recognised() {
        let cfg = micro();
        let s = random_sample(&cfg, 32, 48, 256, 5).unwrap();
        let t = Ffb6dTrainer::new_cpu(&cfg, Ffb6dTrainConfig::ffb6d(10), 1).unwrap();
        let dir = std::env::temp_dir().join(format!("ffb6d-runner-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let ck = dir.join("c.safetensors");
        t.save(&ck, serde_json::Value::Null).unwrap();
        assert!(is_ffb6d_checkpoint(&ck).unwrap());
        let plain = dir.join("plain.safetensors");
        safetensors::serialize_to_file(
            Vec::<(&str, safetensors::tensor::TensorView<'_>)>::new(),
            None,
            &plain,
        )
        .unwrap();
        assert!(!is_ffb6d_checkpoint(&plain).unwrap());
        std::fs::write(dir.join("bad"), b"\x05\0\0\0\0\0\0\0{oops").unwrap();
        assert!(is_ffb6d_checkpoint(&dir.join("bad")).is_err());

        let m = Ffb6dModel::load(&ck).unwrap();
        let mut unlabelled = s.clone();
        unlabelled.labels.clear();
        unlabelled.kp_targ_ofst.clear();
        unlabelled.ctr_targ_ofst.clear();
        let p = m.predict(&[unlabelled]).unwrap().remove(0);
        let n = s.choose.len();
        assert_eq!((p.labels.len(), p.ctr_of.len(), p.kp_of.len()), (n, n, n * cfg.n_kps));
        // Against the raw forward of the same network.
        let b = Ffb6dBatch::from_samples(std::slice::from_ref(&s), &cfg).unwrap();
        let out = m.net.forward(&b.inputs, false, false).unwrap();
        let kp = out.pred_kp_ofs.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (i, k) = (17, 5);
        for d in 0..3 {
            assert_eq!(p.kp_of[i * cfg.n_kps + k][d], kp[(k * n + i) * 3 + d]);
        }
        let am = out.pred_rgbd_segs.argmax(1).unwrap().flatten_all().unwrap();
        let am: Vec<u32> = am.to_dtype(DType::U32).unwrap().to_vec1().unwrap();
        assert_eq!(p.labels, am);
        assert!(p.fg_prob.iter().all(|v| (0.0..=1.0).contains(v)));

        // Recalibrated on one batch, eval mode sees that batch's statistics: its loss
        // equals the batch-statistics loss up to the unbiased-variance factor.
        // (Enough points that no BatchNorm sees fewer than 32 values: with a handful the
        // unbiased running variance alone changes the eval output a lot.)
        let t = Ffb6dTrainer::load_cpu(&ck).unwrap().0;
        let big: Vec<_> =
            (0..2).map(|i| random_sample(&cfg, 32, 48, 2048, 9 + i).unwrap()).collect();
        let b = Ffb6dBatch::from_samples(&big, &cfg).unwrap();
        let before = t.state_values().unwrap();
        let bs = t.evaluate_batch_stats(&b).unwrap().all;
        let ev0 = t.evaluate(&b).unwrap().all;
        t.recalibrate_bn(std::slice::from_ref(&b)).unwrap();
        let ev1 = t.evaluate(&b).unwrap().all;
        assert!((ev1 - bs).abs() < 0.02 * bs.abs(), "eval {ev1} vs batch stats {bs}");
        assert!((ev0 - bs).abs() > (ev1 - bs).abs(), "init stats {ev0} were already as good");
        let after = t.state_values().unwrap();
        for ((n, x), (_, y)) in before.iter().zip(&after) {
            if n.contains("running_") {
                continue;
            }
            assert!(x == y, "{n} changed by recalibration");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
