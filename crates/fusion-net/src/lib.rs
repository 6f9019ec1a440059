//! fusion-net: the DKS-Net / FFB6D per-point pose networks in candle (CPU, f32/f64).
//!
//! Two networks, one API:
//!
//! - [`ffb6d`]: the full FFB6D network (ResNet34-PSPNet + RandLA-Net with bidirectional
//!   fusion), FFB6D's `state_dict` names, numerically matching PyTorch FFB6D on
//!   `../shared/parity`; its trainer, checkpoints and `.pth` import;
//! - [`compact`]: a small FFB6D-shaped network that trains from scratch in minutes on
//!   a CPU (`dkspose train`);
//! - [`PoseNet`]: either network loaded from its checkpoint, run on a [`NetSample`]
//!   → [`Prediction`] (labels, foreground probability, centre and keypoint offsets);
//! - [`dks_weights`]: DKS-Net's dynamic keypoint selection as per-point loss weights.
//!
//! The public API speaks plain Rust types (`Vec<f32>`, arrays, paths); candle stays
//! inside. Units: metres, camera frame; offsets are point − target.

#![warn(missing_docs)]

mod device;
mod dks;
mod error;
mod host;
mod network;

pub mod compact;
pub mod ffb6d;

pub use device::ComputeDevice;
pub use dks::{dks_weights, DksConfig, DksWeights};
pub use error::{BackendError, NetError};
pub use network::{NetKind, NetSample, PoseNet, Prediction};

/// Deterministic synthetic samples for tests, examples and benchmarks (not part of the
/// supported API).
#[doc(hidden)]
pub mod synthetic {
    pub use crate::compact::toy::{brute_force_knn, scene as compact_scene};
    pub use crate::ffb6d::synthetic::random_sample as ffb6d_sample;
}
