//! One API over both networks: [`PoseNet`] loads either kind of checkpoint and runs it
//! on [`NetSample`]s, returning the same [`Prediction`].

use std::path::Path;

use crate::compact::{Model, Sample};
use crate::ffb6d::train::Ffb6dSample;
use crate::ffb6d::{is_ffb6d_checkpoint, Ffb6dConfig, Ffb6dModel, HeadPoints};
use crate::{ComputeDevice, NetError};

/// Network output for one sample of N points.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    /// N: argmax class per point.
    pub labels: Vec<u32>,
    /// N: 1 − p(background), softmax probability.
    pub fg_prob: Vec<f32>,
    /// N: predicted point − centre (m, camera frame); vote = point − offset.
    pub ctr_of: Vec<[f32; 3]>,
    /// N×n_kps (point-major): predicted point − keypoint_k (m, camera frame).
    pub kp_of: Vec<[f32; 3]>,
    /// N×feat_dim fused per-point feature, point-major.
    pub feature: Vec<f32>,
}

/// Which network a checkpoint or sample is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NetKind {
    /// The compact network ([`crate::compact`], `dkspose train`).
    Compact,
    /// The full FFB6D / DKS-Net network ([`crate::ffb6d`], `dkspose train-ffb6d`).
    Ffb6d,
}

/// One frame's network input, for either network.
#[derive(Debug, Clone)]
pub enum NetSample {
    /// Input of the compact network.
    Compact(Sample),
    /// Input of the FFB6D network (boxed: it carries the whole index pyramid).
    Ffb6d(Box<Ffb6dSample>),
}

impl NetSample {
    /// The network this input is for.
    pub fn kind(&self) -> NetKind {
        match self {
            NetSample::Compact(_) => NetKind::Compact,
            NetSample::Ffb6d(_) => NetKind::Ffb6d,
        }
    }
}

/// A trained pose network of either kind.
#[derive(Debug)]
pub enum PoseNet {
    /// The compact network.
    Compact(Box<Model>),
    /// The full FFB6D / DKS-Net network.
    Ffb6d(Box<Ffb6dModel>),
}

impl PoseNet {
    /// Loads a `.safetensors` checkpoint of either network, told apart by its metadata.
    pub fn load(path: &Path) -> Result<Self, NetError> {
        Self::load_on(path, ComputeDevice::Cpu)
    }

    /// [`PoseNet::load`] onto `device`. Only the FFB6D network runs off the CPU: a
    /// compact checkpoint on a CUDA device is an error saying so.
    pub fn load_on(path: &Path, device: ComputeDevice) -> Result<Self, NetError> {
        Ok(if is_ffb6d_checkpoint(path)? {
            PoseNet::Ffb6d(Box::new(Ffb6dModel::load_on(path, device)?))
        } else if device != ComputeDevice::Cpu {
            device.candle()?; // a build without CUDA, or no GPU, says so first
            return Err(NetError::Device(format!(
                "{}: the compact network runs on the CPU only (its kernels are host code); \
                 use --device cpu, or train the FFB6D network (train-ffb6d) for {device}",
                path.display()
            )));
        } else {
            PoseNet::Compact(Box::new(Model::load(path)?))
        })
    }

    /// The kind of network.
    pub fn kind(&self) -> NetKind {
        match self {
            PoseNet::Compact(_) => NetKind::Compact,
            PoseNet::Ffb6d(_) => NetKind::Ffb6d,
        }
    }

    /// Trainable parameters.
    pub fn n_params(&self) -> usize {
        match self {
            PoseNet::Compact(m) => m.n_params(),
            PoseNet::Ffb6d(m) => m.n_params(),
        }
    }

    /// Classes the segmentation head predicts (background included).
    pub fn n_classes(&self) -> usize {
        match self {
            PoseNet::Compact(m) => m.config().n_classes,
            PoseNet::Ffb6d(m) => m.config().n_classes,
        }
    }

    /// Keypoints per object the keypoint head predicts.
    pub fn n_kps(&self) -> usize {
        match self {
            PoseNet::Compact(m) => m.config().n_kps,
            PoseNet::Ffb6d(m) => m.config().n_kps,
        }
    }

    /// Neighbours per point the compact network's input needs; `None` for FFB6D (its
    /// index pyramid has its own `k_n`).
    pub fn knn_k(&self) -> Option<usize> {
        match self {
            PoseNet::Compact(m) => Some(m.config().knn_k),
            PoseNet::Ffb6d(_) => None,
        }
    }

    /// Whether the network takes colour (`false`: a depth-only compact network, see
    /// [`crate::compact::NetConfig::color`]).
    pub fn uses_color(&self) -> bool {
        match self {
            PoseNet::Compact(m) => m.config().color,
            PoseNet::Ffb6d(_) => true,
        }
    }

    /// The FFB6D network's configuration, `None` for the compact network.
    pub fn ffb6d_config(&self) -> Option<&Ffb6dConfig> {
        match self {
            PoseNet::Compact(_) => None,
            PoseNet::Ffb6d(m) => Some(m.config()),
        }
    }

    /// Eval-mode forward of one frame (targets are ignored) → its [`Prediction`].
    /// Errors when the sample is for the other kind of network.
    pub fn predict_one(&self, sample: &NetSample) -> Result<Prediction, NetError> {
        self.predict_one_with(sample, false)
    }

    /// [`PoseNet::predict_one`]; with `foreground_heads`, the FFB6D network runs its
    /// centre and keypoint heads only on the points it segments as foreground (DKS-Net's
    /// FBP inside the network: background offsets are 0). The compact network always
    /// runs its heads on every point.
    pub fn predict_one_with(
        &self,
        sample: &NetSample,
        foreground_heads: bool,
    ) -> Result<Prediction, NetError> {
        let heads = if foreground_heads { HeadPoints::Predicted } else { HeadPoints::All };
        let preds = match (self, sample) {
            (PoseNet::Compact(m), NetSample::Compact(s)) => m.predict(std::slice::from_ref(s))?,
            (PoseNet::Ffb6d(m), NetSample::Ffb6d(s)) => {
                m.predict_with(std::slice::from_ref(s.as_ref()), &heads)?
            }
            _ => {
                return Err(NetError::Batch(format!(
                    "a {:?} network was given a {:?} sample",
                    self.kind(),
                    sample.kind()
                )))
            }
        };
        preds.into_iter().next().ok_or_else(|| NetError::Batch("no prediction".into()))
    }
}
