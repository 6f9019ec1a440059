//! The FFB6D network (ResNet34-PSPNet + RandLA-Net + bidirectional fusion + heads), with
//! FFB6D's module names, in float32 or float64.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use candle_core::{DType, Device, Result, Tensor, Var};

use crate::ffb6d::ops;
use crate::ffb6d::weights::{Builder, ParamSpec, WeightSource};
use crate::ffb6d::{Ffb6dConfig, Ffb6dInputs, Ffb6dMode, Ffb6dOutputs};
use crate::NetError;

/// BatchNorm eps of RandLA-Net's blocks (`models/RandLA/pytorch_utils.py`).
pub const RANDLA_BN_EPS: f64 = 1e-6;
/// BatchNorm eps of everything else (PyTorch default).
pub const BN_EPS: f64 = 1e-5;
/// LeakyReLU slope of RandLA-Net's blocks.
pub const RANDLA_LEAKY: f64 = 0.2;

pub(super) type B<'a> = &'a mut Builder;

/// Activation recorder (`<module>.in` / `<module>.out`), active only when asked for.
pub(crate) struct Rec {
    pub(crate) on: bool,
    pub(crate) map: BTreeMap<String, Tensor>,
}

impl Rec {
    fn put(&mut self, name: &str, t: &Tensor) {
        if self.on {
            self.map.insert(name.to_string(), t.clone());
        }
    }
}

/// Clean mode: the unit of the offset heads' raw outputs, in metres (FFB6D mode: 1 m).
/// Offsets to keypoints and centres are a few centimetres, while one Adam step moves
/// a raw output by roughly the same amount whatever its unit; in decimetres the
/// per-step jitter of the predicted offsets is ten times smaller than in metres (the
/// small network's `xyz_scale = 10` does the same). The forward returns metres in both
/// modes. Measured effect at `tiny` (200 steps, one seed): keypoint loss 2.82 vs 2.85
/// over the last 25 steps, held-out ADD(S) 25.9 vs 23.7 and ADD-S 39.9 vs 40.1 —
/// within run-to-run noise (docs/results.md, "Training design choices").
pub const CLEAN_OFFSET_UNIT_M: f64 = 0.1;

mod layers;
pub(in crate::ffb6d) use layers::*;

/// Which points the centre and keypoint heads run on ([`Ffb6d::forward_with`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum HeadPoints {
    /// Every point (FFB6D).
    All,
    /// The points the segmentation head labels foreground (DKS-Net's FBP).
    Predicted,
    /// Given point indices per sample (e.g. ground-truth foreground, for timing).
    Given(Vec<Vec<u32>>),
}

/// FFB6D (`ffb6d/models/ffb6d.py::FFB6D`) at its only architecture: ResNet34 backbone
/// (layer3/4 at stride 1, output stride 8), PSP module (pools 1/2/3/6), 3 PSP up
/// stages, RandLA-Net (4 encoder blocks, d_out from the config), 4 + 3 fusion stages and
/// the seg / ctr / kp heads on the 128-d per-point feature.
///
/// Parameters are candle [`Var`]s named exactly as FFB6D's `state_dict`
/// ([`Ffb6d::named_vars`]); `PSPNet.final[0]` is one shared conv used in
/// `cnn_up_stages.2` and `cnn_up_stages.3`.
#[derive(Debug)]
pub struct Ffb6d {
    cfg: Ffb6dConfig,
    dtype: DType,
    device: Device,
    specs: Vec<ParamSpec>,
    vars: Vec<(String, Var)>,
    buffers: Vec<(String, Var)>,
    bn_momentum: Arc<AtomicU64>,
    pub(super) stem: Conv,
    pub(super) stem_bn: Bn,
    rndla_pre: ConvBnAct,
    pub(super) layers: [Vec<BasicBlock>; 4],
    psp_stages: Vec<Pw>,
    psp_bottleneck: Pw,
    rndla_ds: Vec<DilatedRes>,
    ds_fuse: Vec<Fuse>,
    pub(super) up1: PspUp,
    pub(super) up2: PspUp,
    pub(super) final_conv: Pw,
    pub(super) up3: PspUp,
    pub(super) final_conv_alias: Pw,
    rndla_up: Vec<ConvBnAct>,
    up_fuse: Vec<Fuse>,
    seg: Head,
    ctr: Head,
    kp: Head,
}

const PSP_SIZES: [usize; 4] = [1, 2, 3, 6];

impl Ffb6d {
    /// Builds the network in `dtype` (F32 or F64) with weights from `src`.
    pub fn new(
        cfg: &Ffb6dConfig,
        src: &WeightSource,
        dtype: DType,
        device: &Device,
    ) -> std::result::Result<Self, NetError> {
        cfg.validate()?;
        let mut bld = Builder::new(src, dtype, device)?;
        let b = &mut bld;
        let c = |x: usize| cfg.cnn(x);
        let nb = cfg.resnet_blocks;
        let stem = Conv::new(b, "cnn_pre_stages.0", 3, c(64), 7, 2, 3, false)?;
        let stem_bn = Bn::new(b, "cnn_pre_stages.1", c(64), BN_EPS)?;
        let rndla_pre =
            ConvBnAct::new(b, "rndla_pre_stages", cfg.in_c, 8, false, true, Act::Leaky)?;
        let l1 = layer(b, "cnn_ds_stages.0", c(64), c(64), nb[0], 1)?;
        let l2 = layer(b, "cnn_ds_stages.1", c(64), c(128), nb[1], 2)?;
        let l3 = layer(b, "cnn_ds_stages.2.0", c(128), c(256), nb[2], 1)?;
        let l4 = layer(b, "cnn_ds_stages.2.1", c(256), c(512), nb[3], 1)?;
        let mut psp_stages = Vec::new();
        for i in 0..4 {
            psp_stages.push(Pw::new(
                b,
                &format!("cnn_ds_stages.3.0.stages.{i}.1"),
                c(512),
                c(512),
                true,
                false,
            )?);
        }
        let psp_bottleneck =
            Pw::new(b, "cnn_ds_stages.3.0.bottleneck", c(512) * 5, c(1024), true, true)?;
        let mut rndla_ds = Vec::new();
        let mut d_in = 8;
        for (i, &d) in cfg.d_out.iter().enumerate() {
            rndla_ds.push(DilatedRes::new(b, &format!("rndla_ds_stages.{i}"), d_in, d)?);
            d_in = 2 * d;
        }
        let rgb_oc = [c(64), c(128), c(512), c(1024)];
        let rnd_oc: Vec<usize> = cfg.d_out.iter().map(|d| 2 * d).collect();
        let ds_fuse = fuse_layers(b, "ds", &rgb_oc, &rnd_oc)?;
        let up1 = PspUp::new(b, "cnn_up_stages.0.0", c(1024), c(256))?;
        let up2 = PspUp::new(b, "cnn_up_stages.1.0", c(256), c(64))?;
        let final_conv = Pw::new(b, "cnn_up_stages.2.0.0", c(64), c(64), true, true)?;
        let up3 = PspUp::new(b, "cnn_up_stages.3.0", c(64), c(64))?;
        let final_conv_alias =
            Pw::alias(b, "cnn_up_stages.3.1.0", "cnn_up_stages.2.0.0", c(64), c(64))?;
        // RandLA decoder blocks
        let mut rndla_up = Vec::new();
        let mut d = 2 * cfg.d_out[3];
        for j in 0..4 {
            let (di, dout) = if j < 3 {
                (d + 2 * cfg.d_out[2 - j], 2 * cfg.d_out[2 - j])
            } else {
                (4 * cfg.d_out[0], 2 * cfg.d_out[0])
            };
            rndla_up.push(ConvBnAct::new(
                b,
                &format!("rndla_up_stages.{j}"),
                di,
                dout,
                true,
                true,
                Act::Leaky,
            )?);
            d = dout;
        }
        let up_rgb = [c(256), c(64), c(64)];
        let up_rnd = [rnd_oc[2], rnd_oc[1], rnd_oc[0]];
        let up_fuse = fuse_layers(b, "up", &up_rgb, &up_rnd)?;
        let feat = rnd_oc[0] + c(64);
        let hw = c(128);
        let seg = Head::new(b, "rgbd_seg_layer", feat, hw, cfg.n_classes)?;
        let ctr = Head::new(b, "ctr_ofst_layer", feat, hw, 3)?;
        let kp = Head::new(b, "kp_ofst_layer", feat, hw, cfg.n_kps * 3)?;
        let Builder { specs, vars, buffers, bn_momentum, .. } = bld;
        Ok(Self {
            cfg: cfg.clone(),
            dtype,
            device: device.clone(),
            specs,
            vars,
            buffers,
            bn_momentum,
            stem,
            stem_bn,
            rndla_pre,
            layers: [l1, l2, l3, l4],
            psp_stages,
            psp_bottleneck,
            rndla_ds,
            ds_fuse,
            up1,
            up2,
            final_conv,
            up3,
            final_conv_alias,
            rndla_up,
            up_fuse,
            seg,
            ctr,
            kp,
        })
    }

    /// FFB6D's `state_dict` entries in order (684 at the fixture / paper config).
    pub fn state_dict_spec(&self) -> &[ParamSpec] {
        &self.specs
    }

    /// The trainable parameters by FFB6D name (each shared tensor once).
    pub fn named_vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    /// The BatchNorm running statistics by FFB6D name (`*.running_mean`,
    /// `*.running_var`), updated by every train-mode forward (see
    /// [`Ffb6d::set_bn_momentum`]).
    pub fn named_buffers(&self) -> &[(String, Var)] {
        &self.buffers
    }

    /// Sets PyTorch's BatchNorm momentum `m` for the following train-mode forwards:
    /// `running ← (1 − m)·running + m·batch` (unbiased variance). Default 0.1 (PyTorch);
    /// 0 freezes the running statistics. FFB6D schedules it
    /// ([`super::optim::ffb6d_bn_momentum`]).
    pub fn set_bn_momentum(&self, m: f64) {
        self.bn_momentum.store(m.to_bits(), Ordering::Relaxed);
    }

    /// The current BatchNorm momentum.
    pub fn bn_momentum(&self) -> f64 {
        f64::from_bits(self.bn_momentum.load(Ordering::Relaxed))
    }

    /// Every tensor of the `state_dict` this network stores (parameters and running
    /// statistics, aliases once), by FFB6D name, in the net's dtype. Loadable with
    /// [`WeightSource::Tensors`] or, saved as safetensors, [`WeightSource::Safetensors`].
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        self.vars
            .iter()
            .chain(self.buffers.iter())
            .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
            .collect()
    }

    /// Copies `tensors` (by FFB6D name; every parameter and buffer must be present, with
    /// its shape) into the network's variables.
    pub fn load_state_tensors(
        &self,
        tensors: &std::collections::HashMap<String, Tensor>,
        origin: &std::path::Path,
    ) -> std::result::Result<(), NetError> {
        for (name, v) in self.vars.iter().chain(self.buffers.iter()) {
            let t = tensors.get(name).ok_or_else(|| NetError::Checkpoint {
                path: origin.to_path_buf(),
                reason: format!("missing tensor {name}"),
            })?;
            if t.dims() != v.as_tensor().dims() {
                return Err(NetError::Checkpoint {
                    path: origin.to_path_buf(),
                    reason: format!(
                        "tensor {name} has shape {:?}, the network expects {:?}",
                        t.dims(),
                        v.as_tensor().dims()
                    ),
                });
            }
            t.to_dtype(self.dtype)
                .and_then(|t| t.to_device(&self.device))
                .and_then(|t| v.set(&t))
                .map_err(|source| NetError::Candle {
                    context: "loading a weight",
                    source: source.into(),
                })?;
        }
        Ok(())
    }

    /// Number of trainable parameter elements (shared tensors counted once).
    pub fn n_params(&self) -> usize {
        self.vars.iter().map(|(_, v)| v.as_tensor().elem_count()).sum()
    }

    /// The dtype of all weights and activations.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The config the network was built with.
    pub fn config(&self) -> &Ffb6dConfig {
        &self.cfg
    }

    /// The device its parameters live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Forward pass. `train_bn`: BatchNorm uses batch statistics (Dropout is identity
    /// in both modes). `record`: keep the intermediate activations under FFB6D module
    /// names (`<module>.in` / `.out`) in [`Ffb6dOutputs::activations`].
    pub fn forward(
        &self,
        inp: &Ffb6dInputs,
        train_bn: bool,
        record: bool,
    ) -> std::result::Result<Ffb6dOutputs, NetError> {
        self.forward_with(inp, train_bn, record, &HeadPoints::All)
    }

    /// [`Ffb6d::forward`] with the centre and keypoint heads run only on `heads`' points
    /// (DKS-Net's foreground-based prediction, FBP). The other points' offsets are 0.
    /// The heads act on every point alone (1×1 convolutions; BatchNorm on running
    /// statistics in eval mode), so the offsets of the points they run on equal those of
    /// [`Ffb6d::forward`]; in train mode BatchNorm's batch statistics would change, so
    /// only `HeadPoints::All` is allowed there.
    pub fn forward_with(
        &self,
        inp: &Ffb6dInputs,
        train_bn: bool,
        record: bool,
        heads: &HeadPoints,
    ) -> std::result::Result<Ffb6dOutputs, NetError> {
        if !inp.rgb.device().same_device(&self.device) {
            // inputs are stacked on the host: one copy to the network's device
            let moved = inp.to_device(&self.device).map_err(|source| NetError::Candle {
                context: "copying the inputs to the network's device",
                source: source.into(),
            })?;
            return self.forward_with(&moved, train_bn, record, heads);
        }
        inp.validate(&self.cfg)?;
        if train_bn && !matches!(heads, HeadPoints::All) {
            return Err(NetError::Config(
                "FFB6D heads on a subset of the points need eval-mode BatchNorm".into(),
            ));
        }
        if let HeadPoints::Given(g) = heads {
            let (b, n) = (inp.rgb.dim(0).unwrap_or(0), inp.cld_rgb_nrm.dim(2).unwrap_or(0));
            if g.len() != b || g.iter().flatten().any(|&i| i as usize >= n) {
                return Err(NetError::Batch(format!(
                    "head points: {} index lists for {b} samples, indices must be < {n}",
                    g.len()
                )));
            }
        }
        let mut rec = Rec { on: record, map: BTreeMap::new() };
        let out = self.forward_inner(inp, train_bn, heads, &mut rec).map_err(|source| {
            NetError::Candle { context: "running the FFB6D forward pass", source: source.into() }
        })?;
        Ok(Ffb6dOutputs { activations: rec.map, ..out })
    }

    /// Runs `head` on the points `idx[b]` of each sample of `feat` `[B, C, N]` and returns
    /// `[B, O, N]` with zeros elsewhere.
    fn head_on(&self, head: &Head, feat: &Tensor, idx: &[Vec<u32>], o: usize) -> Result<Tensor> {
        let (bs, _, n) = feat.dims3()?;
        let mut outs = Vec::with_capacity(bs);
        for (b, ix) in idx.iter().enumerate() {
            let zeros = Tensor::zeros((o, n), feat.dtype(), feat.device())?;
            if ix.is_empty() {
                outs.push(zeros);
                continue;
            }
            let it = Tensor::from_slice(ix, ix.len(), feat.device())?;
            let fb = feat.get(b)?.index_select(&it, 1)?.unsqueeze(0)?;
            let y = head.forward(&fb, false, "", &mut Rec { on: false, map: BTreeMap::new() })?;
            outs.push(zeros.index_add(&it, &y.squeeze(0)?, 1)?);
        }
        Tensor::stack(&outs, 0)
    }

    fn forward_inner(
        &self,
        inp: &Ffb6dInputs,
        tr: bool,
        heads: &HeadPoints,
        rec: &mut Rec,
    ) -> Result<Ffb6dOutputs> {
        let dt = self.dtype;
        let mut rgb = inp.rgb.to_dtype(dt)?.to_device(&self.device)?;
        let mut cld = inp.cld_rgb_nrm.to_dtype(dt)?.to_device(&self.device)?;
        let mut centroid: Option<Tensor> = None;
        if self.cfg.mode == Ffb6dMode::Clean {
            // ImageNet normalisation of the CNN input; point colours in 0..1.
            let mean = Tensor::from_vec(vec![0.485f64, 0.456, 0.406], (1, 3, 1, 1), &self.device)?
                .to_dtype(dt)?;
            let std = Tensor::from_vec(vec![0.229f64, 0.224, 0.225], (1, 3, 1, 1), &self.device)?
                .to_dtype(dt)?;
            rgb = (rgb / 255.0)?.broadcast_sub(&mean)?.broadcast_div(&std)?;
            // Point coordinates relative to the frame's cloud centroid (features and every
            // level's xyz): the offsets to predict do not depend on where the camera is.
            let xyz = cld.narrow(1, 0, 3)?;
            let c = xyz.mean_keepdim(2)?; // [B, 3, 1]
            let xyz = xyz.broadcast_sub(&c)?;
            centroid = Some(c);
            let col = (cld.narrow(1, 3, 3)? / 255.0)?;
            let rest = cld.narrow(1, 6, cld.dim(1)? - 6)?;
            cld = Tensor::cat(&[&xyz, &col, &rest], 1)?;
        }
        let xyz: Vec<Tensor> = inp
            .cld_xyz
            .iter()
            .map(|t| {
                let t = t.to_dtype(dt)?.to_device(&self.device)?;
                match &centroid {
                    Some(c) => t.broadcast_sub(&c.transpose(1, 2)?),
                    None => Ok(t),
                }
            })
            .collect::<Result<_>>()?;
        let idx = |t: &Tensor| t.to_device(&self.device);

        // stem
        let stem = crate::ffb6d::prof::scope("fwd.stem");
        let x = ops::relu(&self.stem_bn.forward(&self.stem.forward(&rgb)?, tr)?)?;
        let mut rgb_emb = ops::maxpool3x3s2p1_nonneg(&x)?;
        rec.put("cnn_pre_stages.out", &rgb_emb);
        drop(stem);
        let mut p_emb = self.rndla_pre.forward(&cld, tr)?;
        rec.put("rndla_pre_stages.out", &p_emb);

        let mut ds_emb: Vec<Tensor> = Vec::new();
        for i in 0..4 {
            let rgb0 = match i {
                0 | 1 => run_layer(&self.layers[i], &rgb_emb, tr)?,
                2 => run_layer(&self.layers[3], &run_layer(&self.layers[2], &rgb_emb, tr)?, tr)?,
                _ => self.psp(&rgb_emb, tr, rec)?,
            };
            rec.put(&format!("cnn_ds_stages.{i}.out"), &rgb0);
            let (lfa, f_enc) =
                self.rndla_ds[i].forward(&p_emb, &xyz[i], &idx(&inp.cld_nei_idx[i])?, tr)?;
            rec.put(&format!("rndla_ds_stages.{i}.lfa.out"), &lfa);
            rec.put(&format!("rndla_ds_stages.{i}.out"), &f_enc);
            let f_s = ops::pool_max(&f_enc, &idx(&inp.cld_sub_idx[i])?)?;
            if i == 0 {
                ds_emb.push(f_enc.clone());
            }
            let nei = [idx(&inp.p2r_ds_nei_idx[i])?, idx(&inp.r2p_ds_nei_idx[i])?];
            let name = format!("ds_fuse_{{}}_{{}}_layers.{i}");
            (rgb_emb, p_emb) = fuse(&self.ds_fuse[i], &name, &rgb0, &f_s, &nei, tr, rec)?;
            ds_emb.push(p_emb.clone());
        }

        for j in 0..3 {
            let rgb0 = match j {
                0 => self.up1.forward(&rgb_emb, tr)?,
                1 => self.up2.forward(&rgb_emb, tr)?,
                _ => self.final_stage(&self.final_conv, &rgb_emb)?,
            };
            rec.put(&format!("cnn_up_stages.{j}.out"), &rgb0);
            let interp = ops::gather_nearest(&p_emb, &idx(&inp.cld_interp_idx[3 - j])?)?;
            let cat = Tensor::cat(&[&ds_emb[ds_emb.len() - j - 2], &interp], 1)?;
            rec.put(&format!("rndla_up_stages.{j}.in"), &cat);
            let f_dec = self.rndla_up[j].forward(&cat, tr)?;
            rec.put(&format!("rndla_up_stages.{j}.out"), &f_dec);
            let nei = [idx(&inp.p2r_up_nei_idx[j])?, idx(&inp.r2p_up_nei_idx[j])?];
            let name = format!("up_fuse_{{}}_{{}}_layers.{j}");
            (rgb_emb, p_emb) = fuse(&self.up_fuse[j], &name, &rgb0, &f_dec, &nei, tr, rec)?;
        }
        let rgb_final =
            self.final_stage(&self.final_conv_alias, &self.up3.forward(&rgb_emb, tr)?)?;
        rec.put("cnn_up_stages.3.out", &rgb_final);
        let interp = ops::gather_nearest(&p_emb, &idx(&inp.cld_interp_idx[0])?)?;
        let cat = Tensor::cat(&[&ds_emb[0], &interp], 1)?;
        rec.put("rndla_up_stages.3.in", &cat);
        let p_final = self.rndla_up[3].forward(&cat, tr)?;
        rec.put("rndla_up_stages.3.out", &p_final);

        let (bs, di, h, w) = rgb_final.dims4()?;
        let rgb_c = ops::gather_nearest(
            &rgb_final.reshape((bs, di, h * w))?,
            &idx(&inp.choose)?.transpose(1, 2)?.contiguous()?,
        )?;
        let feat = Tensor::cat(&[&rgb_c, &p_final], 1)?;
        rec.put("rgbd_seg_layer.in", &feat);
        let segs = self.seg.forward(&feat, tr, "rgbd_seg_layer", rec)?;
        let subset = match heads {
            HeadPoints::All => None,
            HeadPoints::Given(g) => Some(g.to_vec()),
            HeadPoints::Predicted => {
                let labels = segs.argmax(1)?.to_dtype(DType::U32)?.to_vec2::<u32>()?;
                Some(
                    labels
                        .iter()
                        .map(|l| (0..l.len() as u32).filter(|&i| l[i as usize] != 0).collect())
                        .collect(),
                )
            }
        };
        let (kp, ctr) = match &subset {
            None => (
                self.kp.forward(&feat, tr, "kp_ofst_layer", rec)?,
                self.ctr.forward(&feat, tr, "ctr_ofst_layer", rec)?,
            ),
            Some(ix) => (
                self.head_on(&self.kp, &feat, ix, 3 * self.cfg.n_kps)?,
                self.head_on(&self.ctr, &feat, ix, 3)?,
            ),
        };
        let (kp, ctr) = match self.cfg.mode {
            Ffb6dMode::Ffb6dCompatible => (kp, ctr),
            Ffb6dMode::Clean => ((kp * CLEAN_OFFSET_UNIT_M)?, (ctr * CLEAN_OFFSET_UNIT_M)?),
        };
        let n = feat.dim(2)?;
        let kp = kp.reshape((bs, self.cfg.n_kps, 3, n))?.permute((0, 1, 3, 2))?.contiguous()?;
        let ctr = ctr.reshape((bs, 1, 3, n))?.permute((0, 1, 3, 2))?.contiguous()?;
        Ok(Ffb6dOutputs {
            pred_rgbd_segs: segs,
            pred_kp_ofs: kp,
            pred_ctr_ofs: ctr,
            feature: feat,
            activations: BTreeMap::new(),
        })
    }

    pub(super) fn final_stage(&self, conv: &Pw, x: &Tensor) -> Result<Tensor> {
        let y = conv.forward(x)?;
        match self.cfg.mode {
            Ffb6dMode::Ffb6dCompatible => ops::log_softmax(&y, 1),
            Ffb6dMode::Clean => Ok(y),
        }
    }

    pub(super) fn psp(&self, feats: &Tensor, tr: bool, rec: &mut Rec) -> Result<Tensor> {
        let _p = crate::ffb6d::prof::scope("fwd.psp");
        let _ = tr; // the PSP module has no BatchNorm
        let (_, _, h, w) = feats.dims4()?;
        let mut priors = Vec::new();
        for (i, (conv, &s)) in self.psp_stages.iter().zip(PSP_SIZES.iter()).enumerate() {
            let p = conv.forward(&ops::adaptive_avg_pool(feats, s)?)?;
            rec.put(&format!("cnn_ds_stages.3.0.stages.{i}.out"), &p);
            priors.push(ops::bilinear(&p, h, w, false)?);
        }
        priors.push(feats.clone());
        ops::relu(&self.psp_bottleneck.forward(&Tensor::cat(&priors, 1)?)?)
    }
}

fn fuse_layers(
    b: B,
    tag: &str,
    rgb_oc: &[usize],
    rnd_oc: &[usize],
) -> std::result::Result<Vec<Fuse>, NetError> {
    let n = rgb_oc.len();
    let mk = |b: B, kind: &str, i: usize, c: usize, o: usize| {
        ConvBnAct::new(b, &format!("{tag}_fuse_{kind}_layers.{i}"), c, o, true, false, Act::Relu)
    };
    let mut r2p_pre = Vec::new();
    let mut r2p_fuse = Vec::new();
    let mut p2r_pre = Vec::new();
    let mut p2r_fuse = Vec::new();
    for i in 0..n {
        r2p_pre.push(mk(b, "r2p_pre", i, rgb_oc[i], rnd_oc[i])?);
    }
    for i in 0..n {
        r2p_fuse.push(mk(b, "r2p_fuse", i, 2 * rnd_oc[i], rnd_oc[i])?);
    }
    for i in 0..n {
        p2r_pre.push(mk(b, "p2r_pre", i, rnd_oc[i], rgb_oc[i])?);
    }
    for i in 0..n {
        p2r_fuse.push(mk(b, "p2r_fuse", i, 2 * rgb_oc[i], rgb_oc[i])?);
    }
    Ok(r2p_pre
        .into_iter()
        .zip(r2p_fuse)
        .zip(p2r_pre.into_iter().zip(p2r_fuse))
        .map(|((r2p_pre, r2p_fuse), (p2r_pre, p2r_fuse))| Fuse {
            r2p_pre,
            r2p_fuse,
            p2r_pre,
            p2r_fuse,
        })
        .collect())
}

/// One bidirectional fusion of `rgb0` `[B, c, h, w]` and points `p0` `[B, C_p, M]`
/// with the neighbour indices `[p2r, r2p]`: returns (new rgb `[B, c, h, w]`, new points
/// `[B, C_p, M]`). `pattern` has two `{}` for the direction and the kind
/// (`ds_fuse_{}_{}_layers.i`).
fn fuse(
    f: &Fuse,
    pattern: &str,
    rgb0: &Tensor,
    p0: &Tensor,
    [p2r_idx, r2p_idx]: &[Tensor; 2],
    tr: bool,
    rec: &mut Rec,
) -> Result<(Tensor, Tensor)> {
    let _p = crate::ffb6d::prof::scope("fwd.fuse");
    let (bs, c, hr, wr) = rgb0.dims4()?;
    let name = |dir: &str, kind: &str| pattern.replacen("{}", dir, 1).replacen("{}", kind, 1);
    rec.put(&format!("{}.in", name("p2r", "pre")), p0);
    let p2r = f.p2r_pre.forward(p0, tr)?;
    rec.put(&format!("{}.out", name("p2r", "pre")), &p2r);
    let p2r = ops::gather_nearest(&p2r, p2r_idx)?.reshape((bs, (), hr, wr))?;
    let cat = Tensor::cat(&[rgb0, &p2r], 1)?;
    rec.put(&format!("{}.in", name("p2r", "fuse")), &cat);
    let rgb = f.p2r_fuse.forward(&cat, tr)?;
    rec.put(&format!("{}.out", name("p2r", "fuse")), &rgb);
    let r2p = ops::pool_max(&rgb0.reshape((bs, c, hr * wr))?, r2p_idx)?;
    rec.put(&format!("{}.in", name("r2p", "pre")), &r2p);
    let r2p = f.r2p_pre.forward(&r2p, tr)?;
    rec.put(&format!("{}.out", name("r2p", "pre")), &r2p);
    let cat = Tensor::cat(&[p0, &r2p], 1)?;
    rec.put(&format!("{}.in", name("r2p", "fuse")), &cat);
    let p = f.r2p_fuse.forward(&cat, tr)?;
    rec.put(&format!("{}.out", name("r2p", "fuse")), &p);
    Ok((rgb, p))
}

#[cfg(test)]
mod tests;
