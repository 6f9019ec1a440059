//! # dkspose
//!
//! DKS-Net 6DoF object pose estimation from one RGB-D image, in Rust. This facade
//! re-exports the focused crates and adds the end-to-end pieces:
//!
//! - [`objects`]: the object set a model is trained for (ids, keypoints, model points);
//! - [`prep`]: frame → network sample (points, neighbours, targets);
//! - [`predictor`]: [`Predictor`] = network → foreground filtering → MeanShift voting →
//!   least-squares fit → [`PoseEstimate`]s;
//! - [`prep_ffb6d`]: frame → the full FFB6D network's input (index pyramid, targets);
//! - [`train`]: the training loop of the small network (DKS-weighted losses);
//! - [`train_ffb6d`]: the training driver of the full FFB6D network;
//! - [`eval`]: ADD-S / ADD(S) AUC evaluation over a BOP split, with a GT-sanity mode;
//! - [`overlay`]: pictures of estimated poses over the RGB image.
//!
//! Conventions: poses are model→camera (`x_cam = R·x_model + t`), metres everywhere
//! (millimetres only in BOP files), OpenCV camera frame, pixel centres at integers.

pub use dks_geom;
pub use dks_select;
pub use dks_synth;
pub use fusion_net;
pub use hough_vote;
pub use metrics;
pub use point_sampling;
pub use pose_fit;
pub use rgbd_io;

pub mod depth_stats;
pub mod eval;
pub mod objects;
pub mod overlay;
pub mod plot;
pub mod predictor;
pub mod prep;
pub mod prep_ffb6d;
pub mod refine;
pub mod train;
pub mod train_ffb6d;

pub use objects::ObjectSet;
pub use predictor::{PoseEstimate, Predictor, PredictorConfig};

/// Errors of the end-to-end pipeline. Every message names the file or frame at fault.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Io(#[from] rgbd_io::IoError),
    #[error(transparent)]
    Net(#[from] fusion_net::NetError),
    #[error(transparent)]
    Synth(#[from] dks_synth::SynthError),
    #[error("{0}")]
    Data(String),
    #[error("{path}: {source}")]
    File { path: std::path::PathBuf, source: std::io::Error },
}

pub type Result<T> = std::result::Result<T, Error>;
