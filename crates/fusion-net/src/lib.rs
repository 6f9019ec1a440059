//! fusion-net: the FFB6D / DKS-Net per-point network in candle (CPU, f32).
//!
//! Two networks live here: the full-size FFB6D in [`ffb6d`] (FFB6D's `state_dict`
//! names, f32/f64, numerically matching PyTorch FFB6D on `../shared/parity`), and the
//! small FFB6D-shaped network below ([`Model`], [`Trainer`]) used by the `dkspose` facade.
//!
//! One RGB-D frame ([`Sample`]: image, point cloud, pixel and neighbour indices) goes
//! through
//!
//! 1. an **image branch** ([`NetConfig::img_channels`]): 3×3 stride-2 conv + BN + ReLU
//!    stages at strides 2, 4, 8, …, and a nearest-upsampling decoder back to stride 4
//!    ([`NetConfig::dec_level`])
//!    (convolutions as index gather + matmul on pixel-major maps, which avoids candle's
//!    slow CPU conv backward and its stride-2 parity bug);
//! 2. a **point branch** ([`NetConfig::point_channels`]): a per-point stem on 12 inputs
//!    (centred and absolute xyz, rgb, normal) and one KNN block per image stage
//!    (gather over the given self-neighbourhoods, relative-position code, shared MLP, max);
//! 3. **RGB → point fusion** after every block (image features gathered at each point's
//!    pixel at the stage's stride, concat + shared MLP) and a final fusion with a per-sample
//!    global max-pool context and the decoder image feature → `feat_dim` per point;
//! 4. three **heads**: segmentation logits, centre offset, keypoint offsets
//!    (offset = point − target, in metres, camera frame).
//!
//! Training ([`Trainer`]) minimises w_kp·L1(kp) + w_ctr·L1(ctr) + w_seg·focal(seg) with
//! AdamW; the L1 weights are FFB6D's (foreground 1, background 0) or DKS-Net's
//! ([`dks_weights`]). Checkpoints are single safetensors files with the config in the
//! metadata. The public API uses plain Rust types only.
//!
//! All activations are row-major (rows, C) matrices, point rows b·N + i and pixel rows
//! b·h·w + y·w + x, so every gather is an `index_select` on rows and every layer a matmul.
//! Two fused CPU kernels (`ops`) replace candle ops that are slow on CPU here: the KNN
//! gather + ReLU + max pooling and train-mode batch norm; each is tested against the
//! same maths built from generic candle ops.

mod checkpoint;
mod config;
mod dks;
mod error;
pub mod ffb6d;
mod fusion;
mod heads;
mod host;
mod image;
mod inputs;
mod layers;
mod loss;
mod model;
mod net;
mod ops;
mod point;
pub mod toy;
mod train;

pub use config::{NetConfig, TrainConfig, POINT_CHANNELS};
pub use dks::{dks_weights, DksConfig, DksWeights};
pub use error::NetError;
pub use inputs::{Prediction, Sample};
pub use model::Model;
pub use train::{LossTerms, Trainer};
