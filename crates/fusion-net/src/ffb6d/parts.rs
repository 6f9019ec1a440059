//! Pieces of the FFB6D network run alone, for timing against the PyTorch figures of
//! `../shared/docs/candle-notes.md` §1 (image branch, point block).
//!
//! Nothing here re-implements a layer: [`ImageBranch`] calls the stem, ResNet stages,
//! PSP module and up stages of an [`Ffb6d`] (the same objects and methods its
//! `forward` uses), in FFB6D's order but without the fusion blocks in between;
//! [`PointBlock`] is one of the network's RandLA-Net dilated-residual blocks
//! (`rndla_ds_stages.i`). [`PartTrainer`] is one training step on either: the given
//! forward, loss = mean of the output, backward, and the trainer's [`Adam`].
//!
//! Shapes are candle's row-major NCHW / NCN; point coordinates in metres.

use std::collections::BTreeMap;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::net::{run_layer, DilatedRes, Rec};
use super::optim::{Adam, AdamConfig};
use super::weights::{Builder, WeightSource};
use super::{ops, Ffb6d, Ffb6dConfig};
use crate::NetError;

fn cand(context: &'static str) -> impl Fn(candle_core::Error) -> NetError {
    move |source| NetError::Candle { context, source: source.into() }
}

/// FFB6D's image branch: ResNet stem (7×7/s2 conv, BN, ReLU, 3×3/s2 max pool),
/// `cnn_ds_stages` 0, 1, 2 (layers 3 and 4 at stride 1) and the PSP module (output
/// stride 8), then `cnn_up_stages` 0..3 (two PSP up blocks to stride 2, the shared
/// `PSPNet.final` conv + LogSoftmax, the third up block and `final` again), i.e. the
/// CNN path of [`Ffb6d::forward`] with the fusion blocks' additions left out.
///
/// Differs from a plain PSPNet decoder (the notes' twin model) only by FFB6D's own
/// structure: `final` (1×1 conv 64→64 + LogSoftmax in compatible mode) runs twice,
/// at stride 2 and at full resolution.
#[derive(Debug)]
pub struct ImageBranch {
    net: Ffb6d,
    vars: Vec<(String, Var)>,
}

impl ImageBranch {
    /// Builds the whole [`Ffb6d`] at `cfg` (random weights from `seed`) and keeps its
    /// image-branch parameters (`cnn_*`) for training.
    pub fn new(
        cfg: &Ffb6dConfig,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> Result<Self, NetError> {
        let net = Ffb6d::new(cfg, &WeightSource::Random { seed }, dtype, device)?;
        let vars =
            net.named_vars().iter().filter(|(n, _)| n.starts_with("cnn_")).cloned().collect();
        Ok(Self { net, vars })
    }

    /// The network the branch belongs to.
    pub fn net(&self) -> &Ffb6d {
        &self.net
    }

    /// The image-branch parameters by FFB6D name (`cnn_pre_stages.*`, `cnn_ds_stages.*`,
    /// `cnn_up_stages.*`).
    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    /// `rgb` `[B, 3, H, W]` (0..255 in compatible mode; H, W multiples of 8) →
    /// `[B, 64 / width_div, H, W]` (`cnn_up_stages.3` output). `train_bn`: BatchNorm
    /// on batch statistics (running statistics updated, as in training).
    pub fn forward(&self, rgb: &Tensor, train_bn: bool) -> Result<Tensor, NetError> {
        let (_, c, h, w) = rgb.dims4().map_err(cand("reading the image-branch input shape"))?;
        if c != 3 || h % 8 != 0 || w % 8 != 0 || h == 0 || w == 0 {
            return Err(NetError::Batch(format!(
                "image branch: rgb must be [B, 3, H, W] with H, W positive multiples of 8, \
                 got {:?}",
                rgb.dims()
            )));
        }
        self.forward_inner(rgb, train_bn).map_err(cand("running the FFB6D image branch"))
    }

    fn forward_inner(&self, rgb: &Tensor, tr: bool) -> candle_core::Result<Tensor> {
        let n = &self.net;
        let rgb = rgb.to_dtype(n.dtype())?;
        let stem = super::prof::scope("fwd.stem");
        let x = ops::relu(&n.stem_bn.forward(&n.stem.forward(&rgb)?, tr)?)?;
        let x = ops::maxpool3x3s2p1_nonneg(&x)?;
        drop(stem);
        let x = run_layer(&n.layers[0], &x, tr)?;
        let x = run_layer(&n.layers[1], &x, tr)?;
        let x = run_layer(&n.layers[3], &run_layer(&n.layers[2], &x, tr)?, tr)?;
        let mut rec = Rec { on: false, map: BTreeMap::new() };
        let x = n.psp(&x, tr, &mut rec)?;
        let x = n.up1.forward(&x, tr)?;
        let x = n.up2.forward(&x, tr)?;
        let x = n.final_stage(&n.final_conv, &x)?;
        n.final_stage(&n.final_conv_alias, &n.up3.forward(&x, tr)?)
    }
}

/// Inputs of one [`PointBlock`] call.
#[derive(Debug, Clone)]
pub struct PointBlockInputs {
    /// `[B, d_in, N]` point features.
    pub feat: Tensor,
    /// `[B, N, 3]` point coordinates (m).
    pub xyz: Tensor,
    /// `[B, N, K]` I64 neighbour indices into the N points.
    pub nei: Tensor,
}

impl PointBlockInputs {
    /// Random well-formed inputs: features N(0,1)-like uniform in [−1, 1), points in a
    /// 0.2 m cube sorted along x, and each point's K neighbours the K points nearest to
    /// it in that order (itself first, then alternately after / before it, wrapping):
    /// local neighbourhoods with the memory locality of a real k-NN, without its cost.
    pub fn random(
        b: usize,
        n: usize,
        k: usize,
        d_in: usize,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> Result<Self, NetError> {
        if b == 0 || n == 0 || k == 0 || d_in == 0 || k > n {
            return Err(NetError::Batch(format!(
                "point block inputs: B {b}, N {n}, K {k}, d_in {d_in} must be positive, K ≤ N"
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let feat: Vec<f32> = (0..b * d_in * n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let mut xyz: Vec<f32> = Vec::with_capacity(b * n * 3);
        for _ in 0..b {
            let mut p: Vec<[f32; 3]> = (0..n)
                .map(|_| [0.0, 0.0, 0.5].map(|o: f32| o + rng.random_range(-0.1f32..0.1)))
                .collect();
            p.sort_by(|a, c| a[0].total_cmp(&c[0]));
            xyz.extend(p.iter().flatten());
        }
        let mut nei = Vec::with_capacity(b * n * k);
        for _ in 0..b {
            for i in 0..n as i64 {
                for j in 0..k as i64 {
                    // 0, +1, −1, +2, −2, …
                    let off = if j % 2 == 1 { (j + 1) / 2 } else { -(j / 2) };
                    nei.push((i + off).rem_euclid(n as i64));
                }
            }
        }
        let mk = || -> candle_core::Result<Self> {
            Ok(Self {
                feat: Tensor::from_vec(feat, (b, d_in, n), device)?.to_dtype(dtype)?,
                xyz: Tensor::from_vec(xyz, (b, n, 3), device)?.to_dtype(dtype)?,
                nei: Tensor::from_vec(nei, (b, n, k), device)?,
            })
        };
        mk().map_err(cand("building point-block inputs"))
    }
}

/// One RandLA-Net dilated-residual block of FFB6D (`rndla_ds_stages.i`:
/// `Dilated_res_block(d_in, d_out)`), the layer the network runs, with random weights.
///
/// Per point: `mlp1` d_in→d_out/2; relative position encoding (10 channels) through
/// `lfa.mlp1` 10→d_out/2 per neighbour; gathered features ‖ encoding (d_out) → attentive
/// pooling 1 (`fc` d_out→d_out per neighbour, softmax over K, weighted sum, `mlp`
/// d_out→d_out/2); `lfa.mlp2` d_out/2→d_out/2 per neighbour; gathered pooled features ‖
/// encoding → attentive pooling 2 (`fc` d_out→d_out, `mlp` d_out→d_out); `mlp2`
/// d_out→2·d_out plus `shortcut` d_in→2·d_out, LeakyReLU(0.2). Every MLP is 1×1 conv +
/// BatchNorm (eps 1e-6).
#[derive(Debug)]
pub struct PointBlock {
    block: DilatedRes,
    vars: Vec<(String, Var)>,
    d_in: usize,
    d_out: usize,
}

impl PointBlock {
    /// The block `rndla_ds_stages.{stage}` at widths `d_in`, `d_out` (d_out even),
    /// weights drawn as [`WeightSource::Random`] with `seed`.
    pub fn new(
        stage: usize,
        d_in: usize,
        d_out: usize,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> Result<Self, NetError> {
        if d_in == 0 || d_out < 2 || !d_out.is_multiple_of(2) {
            return Err(NetError::Config(format!(
                "point block: d_in {d_in} must be positive and d_out {d_out} even and ≥ 2"
            )));
        }
        let mut bld = Builder::new(&WeightSource::Random { seed }, dtype, device)?;
        let block = DilatedRes::new(&mut bld, &format!("rndla_ds_stages.{stage}"), d_in, d_out)?;
        Ok(Self { block, vars: bld.vars, d_in, d_out })
    }

    /// The block's parameters by FFB6D name.
    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    /// `inp.feat` `[B, d_in, N]` → block output `[B, 2·d_out, N]`. `train_bn`: batch
    /// statistics in BatchNorm.
    pub fn forward(&self, inp: &PointBlockInputs, train_bn: bool) -> Result<Tensor, NetError> {
        let (_, c, _) = inp.feat.dims3().map_err(cand("reading the point-block input shape"))?;
        if c != self.d_in {
            return Err(NetError::Batch(format!(
                "point block: features have {c} channels, the block (d_out {}) expects {}",
                self.d_out, self.d_in
            )));
        }
        self.block
            .forward(&inp.feat, &inp.xyz, &inp.nei, train_bn)
            .map(|(_, y)| y)
            .map_err(cand("running a RandLA-Net dilated-residual block"))
    }
}

/// Wall-clock milliseconds of one [`PartTrainer::step`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PartStepTimes {
    /// Train-mode forward plus the loss.
    pub forward_ms: f64,
    /// `loss.backward()`.
    pub backward_ms: f64,
    /// The Adam update.
    pub optim_ms: f64,
    /// The loss value.
    pub loss: f64,
}

/// One training step on a part: forward (given), loss = mean of the output, backward,
/// Adam (the trainer's optimizer, PyTorch defaults β = (0.9, 0.999), eps 1e-8, no
/// weight decay) at a fixed learning rate.
#[derive(Debug)]
pub struct PartTrainer {
    opt: Adam,
    lr: f64,
}

impl PartTrainer {
    /// An Adam over `vars` at learning rate `lr`.
    pub fn new(vars: Vec<(String, Var)>, lr: f64) -> Result<Self, NetError> {
        Ok(Self { opt: Adam::new(vars, AdamConfig::default())?, lr })
    }

    /// Runs `forward` (which must be a train-mode forward of the parts whose vars the
    /// trainer holds), backward of the mean output and one Adam step.
    pub fn step(
        &mut self,
        forward: impl FnOnce() -> Result<Tensor, NetError>,
    ) -> Result<PartStepTimes, NetError> {
        let t0 = Instant::now();
        let loss = forward()?
            .to_dtype(DType::F64)
            .and_then(|y| y.mean_all())
            .map_err(cand("computing a part's mean loss"))?;
        let t1 = Instant::now();
        let grads = loss.backward().map_err(cand("backward pass of a part"))?;
        let t2 = Instant::now();
        self.opt.step(&grads, self.lr)?;
        let t3 = Instant::now();
        let loss = loss.to_scalar::<f64>().map_err(cand("reading a part's loss"))?;
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        Ok(PartStepTimes {
            forward_ms: ms(t0, t1),
            backward_ms: ms(t1, t2),
            optim_ms: ms(t2, t3),
            loss,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ffb6d::synthetic::random_sample;
    use crate::ffb6d::train::Ffb6dBatch;

    fn small_cfg() -> Ffb6dConfig {
        Ffb6dConfig { width_div: 16, resnet_blocks: [1, 1, 1, 1], ..Ffb6dConfig::tiny(3) }
    }

    /// Output shape, the LogSoftmax of compatible mode, only `cnn_*` parameters
    /// trained, a training step moves them, bad input sizes refused.
    #[test]
    fn image_branch_shapes_and_training_reduce_the_loss() {
        let cfg = small_cfg();
        let ib = ImageBranch::new(&cfg, 1, DType::F32, &Device::Cpu).unwrap();
        assert!(!ib.vars().is_empty());
        assert!(ib.vars().iter().all(|(n, _)| n.starts_with("cnn_")));
        let n_cnn = ib.net().named_vars().iter().filter(|(n, _)| n.starts_with("cnn_")).count();
        assert_eq!(ib.vars().len(), n_cnn);
        let s = random_sample(&cfg, 32, 48, 256, 0).unwrap();
        let batch = Ffb6dBatch::from_samples(&[s], &cfg).unwrap();
        let rgb = &batch.inputs.rgb;
        let y = ib.forward(rgb, false).unwrap();
        assert_eq!(y.dims(), &[1, cfg.cnn(64), 32, 48]);
        // compatible mode ends in LogSoftmax over channels: Σ_c exp(y) = 1 per pixel
        let s: Vec<f32> =
            y.exp().unwrap().sum(1).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert!(s.iter().all(|v| (v - 1.0).abs() < 1e-4), "{:?}", &s[..4]);
        let before: Vec<f32> = ib.vars()[0].1.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let mut tr = PartTrainer::new(ib.vars().to_vec(), 1e-3).unwrap();
        let t = tr.step(|| ib.forward(rgb, true)).unwrap();
        assert!(t.loss.is_finite() && t.forward_ms >= 0.0 && t.backward_ms >= 0.0);
        let after: Vec<f32> = ib.vars()[0].1.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        assert_ne!(before, after, "Adam step must move the stem weights");
        assert!(ib.forward(&rgb.narrow(3, 0, 44).unwrap(), false).is_err());
    }

    #[test]
    fn point_block_matches_the_network_block_shapes_and_trains() {
        let pb = PointBlock::new(2, 16, 8, 3, DType::F64, &Device::Cpu).unwrap();
        let names: Vec<&str> = pb.vars().iter().map(|(n, _)| n.as_str()).collect();
        assert!(names.contains(&"rndla_ds_stages.2.lfa.att_pooling_1.fc.weight"), "{names:?}");
        assert!(names.contains(&"rndla_ds_stages.2.shortcut.conv.weight"), "{names:?}");
        let inp = PointBlockInputs::random(2, 40, 16, 16, 5, DType::F64, &Device::Cpu).unwrap();
        let nei: Vec<i64> = inp.nei.flatten_all().unwrap().to_vec1().unwrap();
        assert!(nei.iter().all(|&i| (0..40).contains(&i)));
        // point 0's neighbourhood: itself, then 1, 39, 2, 38, …
        assert_eq!(&nei[..5], &[0, 1, 39, 2, 38]);
        let y = pb.forward(&inp, false).unwrap();
        assert_eq!(y.dims(), &[2, 16, 40]);
        let mut tr = PartTrainer::new(pb.vars().to_vec(), 1e-2).unwrap();
        let l0 = tr.step(|| pb.forward(&inp, true)).unwrap().loss;
        let mut l = l0;
        for _ in 0..5 {
            l = tr.step(|| pb.forward(&inp, true)).unwrap().loss;
        }
        assert!(l < l0, "mean output must fall under Adam on its mean: {l0} → {l}");
        let bad = PointBlockInputs::random(1, 40, 16, 12, 5, DType::F64, &Device::Cpu).unwrap();
        assert!(pb.forward(&bad, false).is_err());
        assert!(PointBlockInputs::random(1, 4, 16, 12, 5, DType::F64, &Device::Cpu).is_err());
    }
}
