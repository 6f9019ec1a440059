//! Random table-top scenes and the BOP dataset generator.
//!
//! A world frame has the table plane at `z = 0` (z up). Objects either rest on one of
//! their bbox faces at random non-colliding positions (default), or, with
//! [`SynthConfig::physics`], are dropped with random orientations and simulated with
//! rapier3d until they rest (see [`crate::physics`]). Cameras sit on a hemisphere
//! looking at the clutter centre. Poses written are model→camera = world→camera ∘
//! model→world (metres).
//!
//! Determinism: the placement of scene `s` depends only on `(seed, s)`, the camera,
//! light and noise of view `v` only on `(seed, s, v)`, so output does not depend on
//! the number of threads or on which frames were already on disk.

mod config;
mod dataset;
mod layout;
mod render;
mod rng;
mod view;

pub use config::{ycbv_intrinsics, ImageList, SynthConfig};
pub use dataset::{generate_dataset, write_dataset_root};
pub use layout::sample_layout;
pub use render::{closed_models, render_view, render_view_with};
pub use view::{look_at, sample_view};

use dks_geom::{DepthMap, Mask, Pose, Rgb8};
use nalgebra::Vector3;
use rgbd_io::{GtEntry, GtInfo};

use crate::raster::{Light, PointLight};

/// One object placed on the table.
#[derive(Debug, Clone, PartialEq)]
pub struct PlacedObject {
    /// Index into the `models` slice.
    pub model_index: usize,
    pub obj_id: u32,
    /// Model→world pose (m); the lowest vertex touches `z = 0`.
    pub model_to_world: Pose,
}

/// Per-scene table appearance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TableLook {
    /// Index into `SynthConfig::table_images` when the table shows a user image.
    pub image: Option<usize>,
    /// Tile size (m) of the image texture.
    pub tile_m: f64,
    pub color_a: [u8; 3],
    pub color_b: [u8; 3],
    pub cell_m: f64,
    pub noise_amp: f64,
    pub noise_cell_m: f64,
    pub noise_seed: u32,
    /// The procedural pattern when no image is shown.
    pub pattern: TablePattern,
}

/// The table's procedural pattern (colours `color_a` / `color_b` of [`TableLook`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TablePattern {
    /// A checker of cells `cell_m`.
    Checker,
    /// One colour (`color_a`).
    Plain,
    /// Value noise with features of about `cell_m`.
    Noise,
    /// Wood-like grain of period `cell_m` across direction `angle` (rad).
    Grain { angle: f64 },
}

/// Which table patterns scenes draw from ([`SynthConfig::table_patterns`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum TablePatterns {
    /// Checkers of random colours only (the original look).
    #[default]
    Checker,
    /// Per scene one of checker (¼), plain (¼), noise (0.3) and grain (0.2), with
    /// colours from near-black to near-white and low to medium saturation.
    Mixed,
}

/// A distractor placed in a scene: its mesh (m, model frame) and model→world pose.
#[derive(Debug, Clone, PartialEq)]
pub struct PlacedDistractor {
    pub mesh: std::sync::Arc<dks_geom::Mesh>,
    pub model_to_world: Pose,
}

/// The objects and table of one scene (shared by all its views).
#[derive(Debug, Clone, PartialEq)]
pub struct SceneLayout {
    pub objects: Vec<PlacedObject>,
    /// Distractors (no ground truth), see [`SynthConfig::distractors`].
    pub distractors: Vec<PlacedDistractor>,
    pub table: TableLook,
    /// Clutter centre on the table (world, m).
    pub center: Vector3<f64>,
}

/// Camera and light of one view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewSample {
    /// World→camera pose (m).
    pub world_to_cam: Pose,
    pub light: Light,
    pub point_light: Option<PointLight>,
}

/// One rendered frame with its ground truth `(entry, info, visible mask, full mask)`
/// per placed object, in placement order.
#[derive(Debug, Clone)]
pub struct SynthFrame {
    pub rgb: Rgb8,
    /// Metric z-depth (m), 0 = missing; with noise if configured.
    pub depth: DepthMap,
    pub gt: Vec<(GtEntry, GtInfo, Mask, Mask)>,
}

/// Counts of a [`generate_dataset`] run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GenStats {
    pub frames_written: usize,
    /// Frames already present on disk (resumed).
    pub frames_skipped: usize,
    /// GT instances in the written frames.
    pub instances_written: usize,
}

#[cfg(test)]
mod tests;
