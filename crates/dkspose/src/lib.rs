//! # dkspose
//!
//! DKS-Net 6DoF object pose estimation from one RGB-D image, in Rust: the library
//! facade. Load an [`ObjectSet`] and a checkpoint into a [`Predictor`], give it a
//! [`Frame`], get [`PoseEstimate`]s.
//!
//! ```no_run
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! use std::path::Path;
//! let objects = dkspose::ObjectSet::load(Path::new("data/models/ycbv-synth/objects"))?;
//! let cfg = dkspose::PredictorConfig::default();
//! let predictor =
//!     dkspose::Predictor::new(Path::new("data/models/ycbv-synth/model.safetensors"), objects, cfg)?;
//! # let frame: dkspose::Frame = unimplemented!();
//! for est in predictor.predict(&frame)? {
//!     println!("object {}: t = {:?} m", est.obj_id, est.pose.t);
//! }
//! # Ok(()) }
//! ```
//!
//! - [`objects`]: the object set a model is trained for (ids, keypoints, meshes);
//! - [`prep`], [`prep_ffb6d`]: frame → network input (points, neighbours, targets) for
//!   the compact and the FFB6D network;
//! - [`predictor`]: network → foreground filtering → MeanShift voting → least-squares
//!   fit → [`PoseEstimate`]s, optionally refined by ICP ([`refine`]).
//!
//! The application (training loops, evaluation reports, plots, the `dkspose` binary)
//! is the `dkspose-app` crate. Conventions: poses are model→camera
//! (`x_cam = R·x_model + t`), metres everywhere (millimetres only in BOP files), OpenCV
//! camera frame, pixel centres at integers, images row-major H×W.

#![warn(missing_docs)]

use std::path::PathBuf;

pub mod objects;
pub mod predictor;
pub mod prep;
pub mod prep_ffb6d;
pub mod refine;

pub use dks_geom::{DepthMap, Intrinsics, Mask, Pose, Rgb8};
pub use fusion_net::{ComputeDevice, NetKind, NetSample, PoseNet, Prediction};
pub use hough_vote::VoteConfig;
pub use objects::{Meshes, ObjectEntry, ObjectSet};
pub use pose_fit::{PoseFlags, RansacConfig};
pub use predictor::{PoseEstimate, Predictor, PredictorConfig};
pub use prep::{prepare, PrepConfig, Prepared};
pub use prep_ffb6d::{prepare_ffb6d, Ffb6dPrepConfig};
pub use refine::RefineConfig;
pub use rgbd_io::{Frame, IoError};

/// Errors of the facade. Every message names the file or frame at fault.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// Reading a dataset or model file failed ([`rgbd_io`]).
    #[error(transparent)]
    Io(#[from] rgbd_io::IoError),
    /// The network failed or its checkpoint is bad ([`fusion_net`]).
    #[error(transparent)]
    Net(#[from] fusion_net::NetError),
    /// Rendering or keypoint generation failed ([`dks_synth`]).
    #[error(transparent)]
    Synth(#[from] dks_synth::SynthError),
    /// Voting failed ([`hough_vote`]).
    #[error("voting: {0}")]
    Vote(#[from] hough_vote::VoteError),
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    File {
        /// The file.
        path: PathBuf,
        /// What the operating system said.
        source: std::io::Error,
    },
    /// A JSON file could not be parsed or written.
    #[error("{}: invalid JSON: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// What the parser said.
        source: serde_json::Error,
    },
    /// A file or directory is readable but its content is unusable.
    #[error("{}: {problem}", path.display())]
    Invalid {
        /// The file or directory.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },
    /// An object set packed without meshes was asked for one (ICP, VSD, rendering).
    #[error(
        "{} is missing: this object set ships without meshes; give the directory of the \
         objects' meshes (e.g. YCB-Video's models/, <name>/textured.obj) with --meshes",
        path.display()
    )]
    MeshesNotShipped {
        /// The mesh file that was looked for.
        path: PathBuf,
    },
    /// A frame cannot be prepared (sizes, masks, ids, no valid depth).
    #[error("scene {scene_id} image {im_id}: {problem}")]
    Frame {
        /// Scene of the frame.
        scene_id: u32,
        /// Image of the frame within its scene.
        im_id: u32,
        /// What is wrong.
        problem: String,
    },
    /// A model's object is not among a dataset's objects.
    #[error(
        "object {obj_id} ({name}) of the model's set {} is not in the dataset's objects {}",
        model_dir.display(),
        dataset_dir.display()
    )]
    ObjectNotInDataset {
        /// The object's id.
        obj_id: u32,
        /// Its name in the model's set.
        name: String,
        /// The model's objects directory.
        model_dir: PathBuf,
        /// The dataset's objects directory.
        dataset_dir: PathBuf,
    },
    /// A model and a dataset give one object id different names.
    #[error("object id {obj_id}: the model calls it '{model_name}', the dataset '{dataset_name}'")]
    ObjectNameMismatch {
        /// The object's id.
        obj_id: u32,
        /// Its name in the model's set.
        model_name: String,
        /// Its name in the dataset's set.
        dataset_name: String,
    },
    /// A checkpoint predicts other classes or keypoints than its object set has.
    #[error(
        "{}: network has {net_classes} classes / {net_kps} keypoints, object set {} has \
         {obj_classes} / {obj_kps}",
        checkpoint.display(),
        objects.display()
    )]
    NetworkMismatch {
        /// The checkpoint.
        checkpoint: PathBuf,
        /// Classes the network predicts (background included).
        net_classes: usize,
        /// Keypoints per object the network predicts.
        net_kps: usize,
        /// The object set's directory.
        objects: PathBuf,
        /// Classes of the object set (background included).
        obj_classes: usize,
        /// Keypoints per object of the object set.
        obj_kps: usize,
    },
}

impl Error {
    /// [`Error::Invalid`] for `path`.
    pub(crate) fn invalid(path: &std::path::Path, problem: impl Into<String>) -> Self {
        Error::Invalid { path: path.to_path_buf(), problem: problem.into() }
    }

    /// [`Error::Frame`] for `frame`.
    pub(crate) fn frame(frame: &Frame, problem: impl Into<String>) -> Self {
        Error::Frame { scene_id: frame.scene_id, im_id: frame.im_id, problem: problem.into() }
    }
}

/// Result of the facade.
pub type Result<T> = std::result::Result<T, Error>;
