//! The compact network: a small FFB6D-shaped RGB-D point network (`dkspose train`,
//! presets `tiny` and `base`), trained from scratch in minutes on a CPU.
//!
//! One RGB-D frame ([`Sample`]: image, point cloud, pixel and neighbour indices) goes
//! through
//!
//! 1. an **image branch** ([`NetConfig::img_channels`]): 3×3 stride-2 conv + BN + ReLU
//!    stages at strides 2, 4, 8, …, and a nearest-upsampling decoder back to stride 4
//!    ([`NetConfig::dec_level`]);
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
//! ([`crate::dks_weights`]). Checkpoints are single safetensors files with the config in
//! the metadata.
//!
//! Invariant: activations are row-major (rows, C) matrices, point rows b·N + i and pixel
//! rows b·h·w + y·w + x, so every gather is an `index_select` on rows and every layer a
//! matmul (convolutions as index gather + matmul on pixel-major maps: candle's CPU conv
//! backward is slow). Two fused CPU kernels (`ops`) replace slow candle ops — the KNN
//! gather + ReLU + max pooling and train-mode batch norm — each tested against the same
//! maths built from generic candle ops.

mod checkpoint;
mod config;
mod fusion;
mod heads;
mod image;
mod inputs;
mod layers;
mod loss;
mod model;
mod net;
mod ops;
mod point;
pub(crate) mod toy;
mod train;

pub use config::{NetConfig, TrainConfig, POINT_CHANNELS};
pub use inputs::Sample;
pub use model::Model;
pub use train::{LossTerms, Trainer};
