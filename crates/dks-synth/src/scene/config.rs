//! The dataset configuration: [`SynthConfig`], its defaults and presets, validation,
//! and the table images.

use std::path::Path;

use dks_geom::{Intrinsics, Rgb8};
use rgbd_io::WritePolicy;

use crate::physics::DropConfig;
use crate::sensor::SensorConfig;
use crate::SynthError;

use super::TablePatterns;

// Doc links only.
#[cfg(doc)]
use super::generate_dataset;
#[cfg(doc)]
use crate::raster::{Light, RenderOptions};

/// Images for the table texture (shared, cheap to clone; `Debug` prints sizes only).
#[derive(Clone, Default, PartialEq)]
pub struct ImageList(pub Vec<std::sync::Arc<Rgb8>>);

impl std::fmt::Debug for ImageList {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_list().entries(self.0.iter().map(|i| (i.width, i.height))).finish()
    }
}

impl ImageList {
    /// Loads every `.png` / `.jpg` / `.jpeg` file of `dir` (sorted by name).
    pub fn load_dir(dir: &Path) -> Result<Self, SynthError> {
        let rd = std::fs::read_dir(dir).map_err(|e| {
            SynthError::InvalidConfig(format!(
                "{}: cannot list background images: {e}",
                dir.display()
            ))
        })?;
        let mut paths: Vec<std::path::PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension().and_then(|x| x.to_str()).is_some_and(|x| {
                    matches!(x.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg")
                })
            })
            .collect();
        paths.sort();
        let mut out = Vec::new();
        for p in paths {
            out.push(std::sync::Arc::new(rgbd_io::read_rgb(&p)?));
        }
        Ok(ImageList(out))
    }
}

/// Parameters of a synthetic dataset. Lengths in metres, angles in degrees.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    /// Image size (must equal `k.width`, `k.height`).
    pub width: usize,
    pub height: usize,
    /// Camera intrinsics (pixels, integer pixel centres).
    pub k: Intrinsics,
    pub n_scenes: usize,
    pub views_per_scene: usize,
    /// Inclusive range of objects per scene (clamped to the number of models; each
    /// model appears at most once per scene).
    pub objects_per_scene: (usize, usize),
    pub seed: u64,
    /// Depth PNG unit in millimetres (0.1 → 0.1 mm steps, max 6.55 m).
    pub depth_scale: f64,
    /// Camera distance range to the look-at point (m).
    pub cam_distance: (f64, f64),
    /// Camera elevation range above the table (degrees).
    pub cam_elevation_deg: (f64, f64),
    /// Standard deviation of Gaussian noise added to every valid depth pixel (m).
    /// Masks and GT are computed from the noise-free render.
    pub depth_noise_std_m: f64,
    /// Objects are placed with centres in `[-h, h]²` (m) of the table.
    pub placement_half_extent_m: f64,
    /// Minimum gap between the xy bounding circles of two objects (m).
    pub placement_gap_m: f64,
    /// Uniform jitter of the look-at point around the clutter centre (m, per axis).
    pub look_at_jitter_m: f64,
    /// Table pixels farther than this z-depth (m) get depth 0.
    pub plane_max_depth_m: f64,
    /// Maximum copies of one model in a scene (≥ 1). Default 1.
    pub instances_per_object: usize,
    /// Colour supersampling factor per axis of edge pixels (1 = no anti-aliasing;
    /// see [`RenderOptions::supersample`]); depth and masks are always exact at pixel
    /// centres. Default 2.
    pub supersample: u32,
    /// Probability that a view gets a point light besides the directional one.
    pub point_light_prob: f64,
    /// Light colours are drawn per channel in `[1 − j, 1 + j]`.
    pub light_color_jitter: f64,
    /// User images for the table texture (tiled); empty → procedural checkers only.
    pub table_images: ImageList,
    /// User images pasted behind the rendered scene (FFB6D's trick for its synthetic
    /// frames): in every view every pixel that shows neither an object nor a distractor
    /// (table, backdrop) takes the colour of a random image of the list, scaled to
    /// cover the frame (1–1.5× the covering scale), randomly placed and flipped. The
    /// depth stays the rendered table's. Empty (default) → no pasting.
    pub backgrounds: ImageList,
    /// Drop the objects with rapier3d (physically resting clutter) instead of the
    /// non-colliding upright placement. Default `None`.
    pub physics: Option<DropConfig>,
    /// Sensor effects (all off by default); applied on top of `depth_noise_std_m`.
    pub sensor: SensorConfig,
    /// How [`generate_dataset`] writes files. Default [`WritePolicy::fast`] (fast
    /// PNGs, images renamed into place without fsync, scene JSON every 4 frames);
    /// [`WritePolicy::default`] is the fully fsynced one.
    pub write_policy: WritePolicy,
    /// In-plane camera rotation (roll) drawn uniformly in `±cam_roll_deg` degrees about
    /// the optical axis. Default 0.
    pub cam_roll_deg: f64,
    /// The ambient and diffuse factors of every view are multiplied by a factor drawn
    /// uniformly in this range (darker and brighter scenes). Default `(1, 1)`.
    pub light_scale: (f64, f64),
    /// Range of the specular strength (0–255 units at full highlight, see
    /// [`Light::specular`]) drawn per view; shininess is drawn in 8–64. Default `(0, 0)`.
    pub specular: (f64, f64),
    /// Distractor objects per scene: random primitives ([`random_distractor`]) placed
    /// or dropped with the objects. They occlude the objects and appear in RGB and
    /// depth, but get no `scene_gt` entries and no masks of their own; they cut the
    /// objects' `mask_visib` and lower `visib_fract`. Default 0, at most 64.
    pub distractors: usize,
    /// Table patterns scenes draw from (without `table_images`). Default: checkers.
    pub table_patterns: TablePatterns,
}

/// The YCB-Video camera at 640×480 (the first real camera, videos 0000–0059).
pub fn ycbv_intrinsics() -> Intrinsics {
    rgbd_io::ycb::ycb_camera(0)
}

impl Default for SynthConfig {
    /// 160×120 with the YCB-Video camera scaled by 0.25.
    fn default() -> Self {
        let k = ycbv_intrinsics().scaled(0.25);
        SynthConfig {
            width: k.width,
            height: k.height,
            k,
            n_scenes: 10,
            views_per_scene: 4,
            objects_per_scene: (3, 6),
            seed: 0,
            depth_scale: 0.1,
            cam_distance: (0.45, 0.75),
            cam_elevation_deg: (35.0, 80.0),
            depth_noise_std_m: 0.0,
            placement_half_extent_m: 0.15,
            placement_gap_m: 0.005,
            look_at_jitter_m: 0.02,
            plane_max_depth_m: 3.0,
            instances_per_object: 1,
            supersample: 2,
            point_light_prob: 0.5,
            light_color_jitter: 0.15,
            table_images: ImageList::default(),
            backgrounds: ImageList::default(),
            physics: None,
            sensor: SensorConfig::default(),
            write_policy: WritePolicy::fast(),
            distractors: 0,
            cam_roll_deg: 0.0,
            light_scale: (1.0, 1.0),
            specular: (0.0, 0.0),
            table_patterns: TablePatterns::Checker,
        }
    }
}

impl SynthConfig {
    /// YCB-Video-like randomisation (BlenderProc's YCB-V recipe, adapted): camera
    /// 0.6–1.25 m from the clutter at 10–85° elevation with ±25° roll, physics-dropped
    /// objects with 4 distractors, light strength ×0.6–1.4, specular highlights, mixed
    /// table patterns ([`TablePatterns::Mixed`]), and the structured-light sensor model ([`SensorConfig::structured_light`]).
    pub fn ycbv_like(self) -> Self {
        SynthConfig {
            cam_distance: (0.6, 1.25),
            cam_elevation_deg: (10.0, 85.0),
            cam_roll_deg: 25.0,
            light_scale: (0.6, 1.4),
            specular: (0.0, 60.0),
            point_light_prob: 0.7,
            light_color_jitter: 0.2,
            physics: Some(DropConfig::default()),
            distractors: 4,
            table_patterns: TablePatterns::Mixed,
            sensor: SensorConfig::structured_light(),
            ..self
        }
    }
}

impl SynthConfig {
    /// Checks the configuration for consistency.
    pub fn validate(&self) -> Result<(), SynthError> {
        let bad = |m: &str| Err(SynthError::InvalidConfig(m.to_string()));
        if !self.k.is_valid() {
            return bad("intrinsics are not valid");
        }
        if self.width != self.k.width || self.height != self.k.height {
            return bad("width/height differ from k.width/k.height");
        }
        let (omin, omax) = self.objects_per_scene;
        if omin == 0 || omin > omax {
            return bad("objects_per_scene must satisfy 1 <= min <= max");
        }
        if !(self.depth_scale.is_finite() && self.depth_scale > 0.0) {
            return bad("depth_scale must be > 0");
        }
        let (d0, d1) = self.cam_distance;
        if !(d0.is_finite() && d1.is_finite() && d0 > 0.1 && d0 <= d1) {
            return bad("cam_distance must satisfy 0.1 < min <= max");
        }
        let (e0, e1) = self.cam_elevation_deg;
        if !(e0 > 0.0 && e0 <= e1 && e1 < 90.0) {
            return bad("cam_elevation_deg must satisfy 0 < min <= max < 90");
        }
        if !(self.depth_noise_std_m.is_finite() && self.depth_noise_std_m >= 0.0) {
            return bad("depth_noise_std_m must be >= 0");
        }
        let pos = [self.placement_half_extent_m, self.plane_max_depth_m];
        if pos.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
            return bad("placement_half_extent_m and plane_max_depth_m must be > 0");
        }
        let nonneg = [self.placement_gap_m, self.look_at_jitter_m];
        if nonneg.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
            return bad("placement_gap_m and look_at_jitter_m must be >= 0");
        }
        if self.instances_per_object == 0 {
            return bad("instances_per_object must be >= 1");
        }
        if !(1..=4).contains(&self.supersample) {
            return bad("supersample must be 1..=4");
        }
        if !((0.0..=1.0).contains(&self.point_light_prob)
            && (0.0..1.0).contains(&self.light_color_jitter))
        {
            return bad("point_light_prob must be in [0, 1], light_color_jitter in [0, 1)");
        }
        if self.table_images.0.iter().any(|i| i.width == 0 || i.height == 0) {
            return bad("table_images contains an empty image");
        }
        if self.backgrounds.0.iter().any(|i| i.width == 0 || i.height == 0) {
            return bad("backgrounds contains an empty image");
        }
        if let Some(p) = &self.physics {
            let pos = [p.half_extent_m, p.dt_s, p.drop_height_m];
            if pos.iter().any(|v| !(v.is_finite() && *v > 0.0))
                || p.max_steps == 0
                || !(p.sleep_after_s.is_finite() && p.sleep_after_s >= 0.0)
            {
                return bad(
                    "physics: half_extent_m, dt_s, drop_height_m and max_steps must be > 0, sleep_after_s >= 0",
                );
            }
        }
        if self.distractors > 64 {
            return bad("distractors must be <= 64");
        }
        if !(self.cam_roll_deg.is_finite() && (0.0..=180.0).contains(&self.cam_roll_deg)) {
            return bad("cam_roll_deg must be in [0, 180]");
        }
        let (l0, l1) = self.light_scale;
        let (s0, s1) = self.specular;
        if !(l0.is_finite() && l1.is_finite() && 0.0 < l0 && l0 <= l1 && l1 <= 4.0) {
            return bad("light_scale must satisfy 0 < min <= max <= 4");
        }
        if !(s0.is_finite() && s1.is_finite() && 0.0 <= s0 && s0 <= s1 && s1 <= 255.0) {
            return bad("specular must satisfy 0 <= min <= max <= 255");
        }
        self.sensor.validate().map_err(SynthError::InvalidConfig)?;
        Ok(())
    }
}
