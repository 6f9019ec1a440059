//! dks-synth: synthetic RGB-D training/test data for dkspose.
//!
//! - [`objects`]: procedurally generated, textured, closed test meshes (m) and their
//!   BOP / FFB6D side files (models in mm, keypoints in m).
//! - [`raster`]: an exact CPU z-buffer rasterizer (pixel centres at integer
//!   coordinates, metric z-depth, perspective-correct interpolation) with an analytic
//!   ground plane.
//! - [`physics`]: rapier3d drop simulation for resting clutter.
//! - [`sensor`]: switchable depth / RGB sensor effects.
//! - [`models`]: BOP model directories and OBJ directories as generator inputs.
//! - [`keypoints`]: surface FPS and texture-aware (corner-feature) keypoints and
//!   FFB6D-format keypoint files for any mesh.
//! - [`scene`]: random non-colliding table-top scenes, hemisphere cameras, GT
//!   computation and the parallel, deterministic, resumable BOP writer
//!   [`generate_dataset`].
//!
//! Conventions as in `dks-geom`: metres, OpenCV camera frame, model→camera poses,
//! row-major H×W images.

pub mod keypoints;
pub mod models;
pub mod objects;
pub mod physics;
pub mod raster;
pub mod scene;
pub mod sensor;
#[doc(hidden)]
pub mod stage_timer;

pub use objects::{
    builtin_objects, fps_keypoints, random_distractor, write_builtin_objects, BuiltinObject,
};
pub use physics::DropConfig;
pub use raster::{
    render, render_full_masks, render_with_full_masks, render_with_full_masks_of, RenderInstance,
    RenderOptions, RenderOutput,
};
pub use scene::{generate_dataset, write_dataset_root, GenStats, ImageList, SynthConfig};
pub use sensor::SensorConfig;

/// Errors of dks-synth.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SynthError {
    /// Reading or writing a dataset file failed.
    #[error(transparent)]
    Io(#[from] rgbd_io::IoError),
    /// JSON encoding failed.
    #[error("JSON encoding failed: {0}")]
    Json(#[from] serde_json::Error),
    /// The configuration is inconsistent (the message says what).
    #[error("invalid synthesis config: {0}")]
    InvalidConfig(String),
    /// Writing an output file failed (the message says why).
    #[error("cannot write {}: {msg}", path.display())]
    Write { path: std::path::PathBuf, msg: String },
    /// `generate_dataset` was given no object models.
    #[error("no object models given")]
    NoModels,
}
