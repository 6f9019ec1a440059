//! The full FFB6D network (He et al., CVPR 2021; github.com/ethnhe/FFB6D) in candle,
//! numerically matching PyTorch FFB6D on the parity fixture `../shared/parity`.
//!
//! * [`Ffb6d`]: the network, parameters named as FFB6D's `state_dict`, generic over
//!   f32 / f64 (candle `DType` chosen at construction), weights from the fixture's
//!   formula, a safetensors file or a PyTorch `.pth` checkpoint ([`WeightSource`]).
//! * [`Ffb6dInputs`]: FFB6D's input dict (image, cloud, `choose` and the index pyramid).
//! * [`ffb6d_loss`]: train_ycb.py's `model_fn` loss (focal γ = 2 + OFLoss).
//!
//! Units: point coordinates in metres (camera frame), RGB 0..255 in
//! [`Ffb6dMode::Ffb6dCompatible`]; offsets predicted in metres.
//!
//! # Kernels
//!
//! candle's CPU ops are slow or missing for some of FFB6D's layers, so the crate has
//! its own, each tested against the same maths from generic candle ops:
//! - `host.rs` (crate root): the one f32/f64 dispatch of the custom ops (`FloatOp` /
//!   `Float<O>` for candle's `CustomOp1/2/3`, `InplaceKernel` for Adam's in-place
//!   updates), so each kernel is written once;
//! - `gemm.rs`: GEMM on strided views of host slices (the `gemm` crate behind candle's
//!   matmul, AVX-512 variants on), and the 1×1 convolution as one op on it;
//! - `conv.rs`: 3×3 / 7×7 conv — stride-1 convs on large maps as k² GEMMs on shifted
//!   views of the padded input (no im2col), the others im2col + one GEMM per sample;
//! - `bn.rs`: BatchNorm as one op (train: f64 batch statistics, analytic backward;
//!   eval: folded scale and shift), with the following ReLU / LeakyReLU fused;
//! - `ops.rs`: exact replacements for candle's gaps (bilinear resize and adaptive
//!   pooling as matmuls, first-max max-pool, mixed-parity stride-2 conv).
//!
//! A fresh network (`WeightSource::Random`) draws He-uniform weights, except the last
//! conv of the two offset heads at 1 % of that scale, so training starts from
//! centimetre-scale offsets. In clean mode the offset heads' raw outputs are in
//! decimetres ([`CLEAN_OFFSET_UNIT_M`]); the forward returns metres in both modes.

mod bn;
#[doc(hidden)]
pub mod device_check;
pub mod dist;
mod fused;
mod gemm;
mod loss;
mod net;
mod portable;
mod runner;
mod weights;
mod winograd;

pub mod optim;
pub mod train;

#[doc(hidden)]
pub use portable::with_portable;

// Tensor-level pieces (candle types) for the crate's own tests, benchmarks and
// profilers; not part of the supported API.
#[doc(hidden)]
pub mod conv;
#[doc(hidden)]
pub mod ops;
#[doc(hidden)]
pub mod parts;
#[doc(hidden)]
pub mod prof;
#[doc(hidden)]
pub mod synthetic;

use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Tensor};
use serde::{Deserialize, Serialize};

pub use loss::LossWeights;
#[doc(hidden)]
pub use loss::{ffb6d_loss, ffb6d_loss_weighted, Ffb6dLoss};
#[doc(hidden)]
pub use net::Ffb6d;
pub use net::{HeadPoints, BN_EPS, CLEAN_OFFSET_UNIT_M, RANDLA_BN_EPS, RANDLA_LEAKY};
pub use runner::{is_ffb6d_checkpoint, Ffb6dModel};
pub use weights::{
    formula_state_dict, formula_values, is_resnet_entry, sin_hash, torchvision_resnet_name,
    ParamKind, ParamSpec, WeightSource,
};

use crate::NetError;

/// Which behaviour the forward pass follows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Ffb6dMode {
    /// Reproduces FFB6D exactly, quirks included (raw 0..255 RGB into the CNN and the
    /// point features; `PSPNet.final`'s LogSoftmax applied to the decoder features).
    Ffb6dCompatible,
    /// Quirks fixed: ImageNet-normalised CNN input, point colours in 0..1, no LogSoftmax
    /// on the final RGB features, and point coordinates (the xyz feature channels and
    /// every level's `cld_xyz`) taken relative to the frame's cloud centroid, so that a
    /// rigid shift of the whole cloud does not change the outputs. Not
    /// checkpoint-compatible in behaviour with FFB6D's released weights.
    Clean,
}

/// FFB6D's constructor arguments plus the width / depth knobs of the small presets.
/// FFB6D's own network is [`Ffb6dConfig::paper`] (`width_div` 1, ResNet34 blocks
/// `[3, 4, 6, 3]`); only that configuration has FFB6D's `state_dict` shapes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ffb6dConfig {
    /// Number of segmentation classes (YCB-Video: 22 with background).
    pub n_classes: usize,
    /// Number of keypoints (FFB6D: 8).
    pub n_kps: usize,
    /// RandLA-Net output widths of the 4 encoder blocks (FFB6D: 32, 64, 128, 256).
    pub d_out: [usize; 4],
    /// Input channels of the point features (FFB6D: 9 = xyz, rgb, normal).
    pub in_c: usize,
    /// Neighbours per point in the index tensors (FFB6D: 16).
    pub k_n: usize,
    /// Compatible or clean forward.
    pub mode: Ffb6dMode,
    /// Divisor of every CNN channel count (ResNet, PSP, up stages) and of the heads'
    /// hidden width 128 (FFB6D: 1). Must divide 64.
    #[serde(default = "one")]
    pub width_div: usize,
    /// BasicBlocks of the four ResNet stages (FFB6D's ResNet34: 3, 4, 6, 3).
    #[serde(default = "resnet34_blocks")]
    pub resnet_blocks: [usize; 4],
}

fn one() -> usize {
    1
}

fn resnet34_blocks() -> [usize; 4] {
    [3, 4, 6, 3]
}

impl Ffb6dConfig {
    /// FFB6D's paper configuration (`FFB6D(n_classes, n_pts, ConfigRandLA, n_kps=8)`),
    /// FFB6D-compatible mode. The parity fixture uses it with 22 classes.
    pub fn paper(n_classes: usize) -> Self {
        Self {
            n_classes,
            n_kps: 8,
            d_out: [32, 64, 128, 256],
            in_c: 9,
            k_n: 16,
            mode: Ffb6dMode::Ffb6dCompatible,
            width_div: 1,
            resnet_blocks: resnet34_blocks(),
        }
    }

    /// The CPU preset: FFB6D's structure at a quarter of the CNN widths (stem 16 …
    /// PSP 256 channels, heads 32 wide), ResNet18 depth (2 blocks per stage) and
    /// RandLA-Net widths 8/16/32/64 (fused feature 32-d). Meant for 120×160 images
    /// and 1,536 points ([`TINY_IMAGE`], [`TINY_POINTS`]).
    pub fn tiny(n_classes: usize) -> Self {
        Self {
            d_out: [8, 16, 32, 64],
            width_div: 4,
            resnet_blocks: [2, 2, 2, 2],
            ..Self::paper(n_classes)
        }
    }

    /// A preset by name: `"paper"` or `"ffb6d-tiny"` (also accepted as `"tiny"`, the
    /// name runs made before the compact network's `tiny` preset was told apart).
    pub fn preset(name: &str, n_classes: usize) -> Result<Self, NetError> {
        match name {
            "paper" => Ok(Self::paper(n_classes)),
            "ffb6d-tiny" | "tiny" => Ok(Self::tiny(n_classes)),
            _ => Err(NetError::Config(format!(
                "unknown FFB6D preset '{name}' (expected 'paper' or 'ffb6d-tiny')"
            ))),
        }
    }

    /// Channel count `c` of the paper network divided by [`Self::width_div`].
    pub fn cnn(&self, c: usize) -> usize {
        (c / self.width_div.max(1)).max(1)
    }

    /// Width of the fused per-point feature (paper: 128).
    pub fn feature_dim(&self) -> usize {
        2 * self.d_out[0] + self.cnn(64)
    }

    /// Checks the config.
    pub fn validate(&self) -> Result<(), NetError> {
        if self.n_classes == 0 || self.n_kps == 0 || self.in_c < 6 || self.k_n == 0 {
            return Err(NetError::Config(format!(
                "FFB6D: n_classes {}, n_kps {}, in_c {} (needs ≥ 6), k_n {} must be positive",
                self.n_classes, self.n_kps, self.in_c, self.k_n
            )));
        }
        if self.d_out.iter().any(|&d| d < 2 || d % 2 != 0) {
            return Err(NetError::Config(format!(
                "FFB6D: d_out {:?} must be even and ≥ 2",
                self.d_out
            )));
        }
        if self.width_div == 0 || 64 % self.width_div != 0 {
            return Err(NetError::Config(format!(
                "FFB6D: width_div {} must divide 64",
                self.width_div
            )));
        }
        if self.resnet_blocks.contains(&0) {
            return Err(NetError::Config(format!(
                "FFB6D: resnet_blocks {:?} must all be ≥ 1",
                self.resnet_blocks
            )));
        }
        Ok(())
    }
}

/// Image size (H, W) the [`Ffb6dConfig::tiny`] preset is meant for.
pub const TINY_IMAGE: (usize, usize) = (120, 160);
/// Points per frame of the [`Ffb6dConfig::tiny`] preset.
pub const TINY_POINTS: usize = 1536;

/// FFB6D's input dict for a batch of B frames of H×W pixels and N points.
///
/// Index tensors are I64 (or U32) with the layouts of FFB6D's dataset
/// (`datasets/ycb/ycb_dataset.py`): level i has N_i points (N_0 = N, N_{i+1} = N_i / 4).
#[derive(Debug, Clone)]
#[doc(hidden)]
pub struct Ffb6dInputs {
    /// `[B, 3, H, W]` RGB (0..255 in compatible mode).
    pub rgb: Tensor,
    /// `[B, in_c, N]`: xyz (m), rgb (0..255), normal.
    pub cld_rgb_nrm: Tensor,
    /// `[B, 1, N]` flat full-resolution pixel index `v·W + u` of each point.
    pub choose: Tensor,
    /// `[B, N_i, 3]` points of level i (m), i = 0..3.
    pub cld_xyz: Vec<Tensor>,
    /// `[B, N_i, K]` neighbours within level i.
    pub cld_nei_idx: Vec<Tensor>,
    /// `[B, N_i/4, K]` pooling neighbourhoods (into level i).
    pub cld_sub_idx: Vec<Tensor>,
    /// `[B, N_i, 1]` nearest sub-sampled point (into level i+1).
    pub cld_interp_idx: Vec<Tensor>,
    /// `[B, N_i/4, K]` pixels of the stride-[4,8,8,8] grid near each sub-sampled point.
    pub r2p_ds_nei_idx: Vec<Tensor>,
    /// `[B, h·w, 1]` nearest sub-sampled point of each grid pixel.
    pub p2r_ds_nei_idx: Vec<Tensor>,
    /// `[B, N_{3−j}, K]` pixels of the stride-[4,2,2] grid near each level-(3−j) point.
    pub r2p_up_nei_idx: Vec<Tensor>,
    /// `[B, h·w, 1]` nearest level-(3−j) point of each grid pixel.
    pub p2r_up_nei_idx: Vec<Tensor>,
}

impl Ffb6dInputs {
    /// Takes the inputs from a map of tensors named as FFB6D's dict keys with `prefix`
    /// (the parity fixture: `"input."`).
    pub fn from_map(map: &HashMap<String, Tensor>, prefix: &str) -> Result<Self, NetError> {
        let get = |k: &str| {
            map.get(&format!("{prefix}{k}"))
                .cloned()
                .ok_or_else(|| NetError::Batch(format!("FFB6D input {prefix}{k} is missing")))
        };
        let many = |k: &str, n: usize| {
            (0..n).map(|i| get(&format!("{k}{i}"))).collect::<Result<Vec<_>, _>>()
        };
        Ok(Self {
            rgb: get("rgb")?,
            cld_rgb_nrm: get("cld_rgb_nrm")?,
            choose: get("choose")?,
            cld_xyz: many("cld_xyz", 4)?,
            cld_nei_idx: many("cld_nei_idx", 4)?,
            cld_sub_idx: many("cld_sub_idx", 4)?,
            cld_interp_idx: many("cld_interp_idx", 4)?,
            r2p_ds_nei_idx: many("r2p_ds_nei_idx", 4)?,
            p2r_ds_nei_idx: many("p2r_ds_nei_idx", 4)?,
            r2p_up_nei_idx: many("r2p_up_nei_idx", 3)?,
            p2r_up_nei_idx: many("p2r_up_nei_idx", 3)?,
        })
    }

    /// Every tensor copied to `dev`.
    pub fn to_device(&self, dev: &candle_core::Device) -> candle_core::Result<Self> {
        let one = |t: &Tensor| t.to_device(dev);
        let all = |v: &[Tensor]| v.iter().map(one).collect::<candle_core::Result<Vec<_>>>();
        Ok(Self {
            rgb: one(&self.rgb)?,
            cld_rgb_nrm: one(&self.cld_rgb_nrm)?,
            choose: one(&self.choose)?,
            cld_xyz: all(&self.cld_xyz)?,
            cld_nei_idx: all(&self.cld_nei_idx)?,
            cld_sub_idx: all(&self.cld_sub_idx)?,
            cld_interp_idx: all(&self.cld_interp_idx)?,
            r2p_ds_nei_idx: all(&self.r2p_ds_nei_idx)?,
            p2r_ds_nei_idx: all(&self.p2r_ds_nei_idx)?,
            r2p_up_nei_idx: all(&self.r2p_up_nei_idx)?,
            p2r_up_nei_idx: all(&self.p2r_up_nei_idx)?,
        })
    }

    /// Checks ranks, batch sizes, point counts and index ranges.
    pub fn validate(&self, cfg: &Ffb6dConfig) -> Result<(), NetError> {
        let bad = |s: String| Err(NetError::Batch(format!("FFB6D inputs: {s}")));
        let d = |t: &Tensor| t.dims().to_vec();
        let r = d(&self.rgb);
        if r.len() != 4 || r[1] != 3 {
            return bad(format!("rgb must be [B,3,H,W], got {r:?}"));
        }
        let (b, h, w) = (r[0], r[2], r[3]);
        if h % 8 != 0 || w % 8 != 0 || h < 8 || w < 8 {
            return bad(format!("image {h}x{w}: H and W must be positive multiples of 8"));
        }
        let c = d(&self.cld_rgb_nrm);
        if c.len() != 3 || c[0] != b || c[1] != cfg.in_c {
            return bad(format!("cld_rgb_nrm must be [{b},{},N], got {c:?}", cfg.in_c));
        }
        let n = c[2];
        let lens = [
            self.cld_xyz.len(),
            self.cld_nei_idx.len(),
            self.cld_sub_idx.len(),
            self.cld_interp_idx.len(),
            self.r2p_ds_nei_idx.len(),
            self.p2r_ds_nei_idx.len(),
        ];
        if lens.iter().any(|&l| l != 4)
            || self.r2p_up_nei_idx.len() != 3
            || self.p2r_up_nei_idx.len() != 3
        {
            return bad("need 4 levels of cld_*/ds indices and 3 of up indices".into());
        }
        let ni = level_sizes(n);
        let check =
            |name: String, t: &Tensor, shape: &[usize], bound: usize| -> Result<(), NetError> {
                if t.dims() != shape {
                    return Err(NetError::Batch(format!(
                        "FFB6D inputs: {name} must be {shape:?}, got {:?}",
                        t.dims()
                    )));
                }
                if t.dtype().is_int() {
                    let v = t
                        .flatten_all()
                        .and_then(|x| x.to_dtype(DType::I64))
                        .and_then(|x| x.to_vec1::<i64>())
                        .map_err(|source| NetError::Candle {
                            context: "reading an FFB6D index tensor",
                            source: source.into(),
                        })?;
                    if let Some(bad) = v.iter().find(|&&x| x < 0 || x as usize >= bound) {
                        return Err(NetError::Batch(format!(
                            "FFB6D inputs: {name} holds index {bad}, outside 0..{bound}"
                        )));
                    }
                } else if bound > 0 {
                    return Err(NetError::Batch(format!(
                        "FFB6D inputs: {name} must be an integer tensor"
                    )));
                }
                Ok(())
            };
        let k = cfg.k_n;
        check("choose".into(), &self.choose, &[b, 1, n], h * w)?;
        let ds = [4usize, 8, 8, 8];
        for i in 0..4 {
            check(format!("cld_xyz{i}"), &self.cld_xyz[i], &[b, ni[i], 3], 0)?;
            check(format!("cld_nei_idx{i}"), &self.cld_nei_idx[i], &[b, ni[i], k], ni[i])?;
            check(format!("cld_sub_idx{i}"), &self.cld_sub_idx[i], &[b, ni[i + 1], k], ni[i])?;
            check(
                format!("cld_interp_idx{i}"),
                &self.cld_interp_idx[i],
                &[b, ni[i], 1],
                ni[i + 1],
            )?;
            let g = (h / ds[i]) * (w / ds[i]);
            check(format!("r2p_ds_nei_idx{i}"), &self.r2p_ds_nei_idx[i], &[b, ni[i + 1], k], g)?;
            check(format!("p2r_ds_nei_idx{i}"), &self.p2r_ds_nei_idx[i], &[b, g, 1], ni[i + 1])?;
        }
        let us = [4usize, 2, 2];
        for j in 0..3 {
            let g = (h / us[j]) * (w / us[j]);
            check(format!("r2p_up_nei_idx{j}"), &self.r2p_up_nei_idx[j], &[b, ni[3 - j], k], g)?;
            check(format!("p2r_up_nei_idx{j}"), &self.p2r_up_nei_idx[j], &[b, g, 1], ni[3 - j])?;
        }
        if ni[4] == 0 {
            return bad(format!("N = {n} leaves no points at the last level (needs N ≥ 256)"));
        }
        Ok(())
    }
}

/// FFB6D's outputs (`end_points`) plus the fused feature and, on request, activations.
#[derive(Debug, Clone)]
#[doc(hidden)]
pub struct Ffb6dOutputs {
    /// `[B, n_classes, N]` raw segmentation logits.
    pub pred_rgbd_segs: Tensor,
    /// `[B, n_kps, N, 3]` keypoint offsets (point − keypoint, m); channel = kp·3 + xyz.
    pub pred_kp_ofs: Tensor,
    /// `[B, 1, N, 3]` centre offsets (m).
    pub pred_ctr_ofs: Tensor,
    /// `[B, 128, N]` fused per-point feature (`rgbd_seg_layer` input).
    pub feature: Tensor,
    /// `<module>.in` / `<module>.out` activations in PyTorch layouts (trailing size-1
    /// dimensions of point tensors dropped), when recorded.
    pub activations: BTreeMap<String, Tensor>,
}

/// `N_0 … N_4` of FFB6D's four ratio-4 point levels for `N_0 = n` points.
pub(crate) fn level_sizes(n: usize) -> [usize; 5] {
    [n, n / 4, n / 16, n / 64, n / 256]
}

/// Makes the tensor library run its element-wise ops on the calling thread instead of
/// its spinning thread pool (sets `CANDLE_NUM_THREADS=1` unless already set): on a few
/// cores that pool competes with the rayon pool of the GEMMs. Call it at the start of
/// `main`, before any tensor op and before other threads exist.
pub fn prefer_inline_elementwise() {
    prof::prefer_inline_elementwise();
}
