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

use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

use dks_geom::{DepthMap, Intrinsics, Mask, Pose, Rgb8};
use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use rgbd_io::{BopSceneWriter, CameraJson, GtEntry, GtInfo, ObjectModel, WritePolicy};

use crate::physics::{drop_objects, DropConfig, DropObject};
use crate::raster::{
    self, Backdrop, GroundPlane, Light, PlaneTexture, PointLight, RenderInstance, RenderOptions,
};
use crate::sensor::SensorConfig;
use crate::SynthError;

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
            physics: None,
            sensor: SensorConfig::default(),
            write_policy: WritePolicy::fast(),
            distractors: 0,
            cam_roll_deg: 0.0,
            light_scale: (1.0, 1.0),
            specular: (0.0, 0.0),
        }
    }
}

impl SynthConfig {
    /// YCB-Video-like randomisation (BlenderProc's YCB-V recipe, adapted): camera
    /// 0.6–1.25 m from the clutter at 10–85° elevation with ±25° roll, physics-dropped
    /// objects with 4 distractors, light strength ×0.6–1.4, specular highlights, and the
    /// structured-light sensor model ([`SensorConfig::structured_light`]).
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

/// SplitMix64 finaliser.
fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// An RNG determined by `(seed, tag, a, b)` only.
fn rng_for(seed: u64, tag: u64, a: u64, b: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(mix64(mix64(mix64(seed ^ mix64(tag)) ^ a) ^ b))
}

const TAG_LAYOUT: u64 = 1;
const TAG_VIEW: u64 = 2;
const TAG_DISTRACTOR: u64 = 3;

fn uniform(rng: &mut ChaCha8Rng, (lo, hi): (f64, f64)) -> f64 {
    if hi > lo {
        rng.random_range(lo..hi)
    } else {
        lo
    }
}

/// Rotation taking model axis `up` (0..6 = +x, −x, +y, −y, +z, −z) to world +z.
fn up_rotation(up: usize) -> Matrix3<f64> {
    use std::f64::consts::{FRAC_PI_2, PI};
    let r = match up {
        0 => Rotation3::from_axis_angle(&Vector3::y_axis(), -FRAC_PI_2),
        1 => Rotation3::from_axis_angle(&Vector3::y_axis(), FRAC_PI_2),
        2 => Rotation3::from_axis_angle(&Vector3::x_axis(), FRAC_PI_2),
        3 => Rotation3::from_axis_angle(&Vector3::x_axis(), -FRAC_PI_2),
        4 => Rotation3::identity(),
        _ => Rotation3::from_axis_angle(&Vector3::x_axis(), PI),
    };
    *r.matrix()
}

/// Samples the objects and the table of scene `scene` (deterministic in
/// `(cfg.seed, scene)`). Each model may appear up to `cfg.instances_per_object`
/// times. Without physics, objects that find no free spot in 200 tries are left out;
/// with physics, objects that end off the table (or outside the bin) are left out.
pub fn sample_layout(cfg: &SynthConfig, models: &[ObjectModel], scene: u32) -> SceneLayout {
    let mut rng = rng_for(cfg.seed, TAG_LAYOUT, scene as u64, 0);
    let (omin, omax) = cfg.objects_per_scene;
    let reps = cfg.instances_per_object.max(1);
    let n_max = omax.min(models.len() * reps);
    let n = if omin >= n_max { n_max } else { rng.random_range(omin..=n_max) };
    let mut order: Vec<usize> = (0..models.len() * reps).map(|i| i % models.len()).collect();
    order.shuffle(&mut rng);
    order.truncate(n);
    let h = cfg.placement_half_extent_m;
    let mut placed: Vec<(PlacedObject, [f64; 2], f64)> = Vec::new();
    // Distractors come from their own random stream, so turning them on changes
    // neither which objects a scene holds nor (without physics) where they stand.
    let mut drng = rng_for(cfg.seed, TAG_DISTRACTOR, scene as u64, 0);
    let dmeshes: Vec<std::sync::Arc<dks_geom::Mesh>> = (0..cfg.distractors)
        .map(|_| std::sync::Arc::new(crate::objects::random_distractor(&mut drng)))
        .collect();
    let mut distractors = Vec::new();
    if let Some(pc) = &cfg.physics {
        let meshes: Vec<&dks_geom::Mesh> = order
            .iter()
            .map(|&mi| &models[mi].mesh)
            .chain(dmeshes.iter().map(|m| m.as_ref()))
            .collect();
        let zs = crate::physics::stacked_heights(&meshes, pc.drop_height_m, pc.drop_spacing_m);
        let random_start = |rng: &mut ChaCha8Rng, z: f64| {
            let q: nalgebra::UnitQuaternion<f64> =
                nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                    rng.sample::<f64, _>(rand_distr::StandardNormal),
                    rng.sample::<f64, _>(rand_distr::StandardNormal),
                    rng.sample::<f64, _>(rand_distr::StandardNormal),
                    rng.sample::<f64, _>(rand_distr::StandardNormal),
                ));
            let e = 0.6 * pc.half_extent_m;
            let t = Vector3::new(rng.random_range(-e..=e), rng.random_range(-e..=e), z);
            Pose::new(*q.to_rotation_matrix().matrix(), t)
        };
        let mut starts: Vec<DropObject> = order
            .iter()
            .enumerate()
            .map(|(i, &mi)| DropObject {
                mesh: &models[mi].mesh,
                start: random_start(&mut rng, zs[i]),
            })
            .collect();
        for (j, m) in dmeshes.iter().enumerate() {
            let start = random_start(&mut drng, zs[order.len() + j]);
            starts.push(DropObject { mesh: m.as_ref(), start });
        }
        let res = drop_objects(&starts, pc);
        let lim = if pc.bin_wall_height_m > 0.0 { pc.half_extent_m + 0.02 } else { 1.5 };
        let kept = |mesh: &dks_geom::Mesh, pose: &Pose| {
            let zmin =
                mesh.vertices.iter().map(|v| pose.apply_f32(v).z).fold(f64::INFINITY, f64::min);
            zmin.is_finite() && zmin > -0.02 && pose.t.x.abs() < lim && pose.t.y.abs() < lim
        };
        for (&mi, pose) in order.iter().zip(&res.poses) {
            let m = &models[mi];
            if !kept(&m.mesh, pose) {
                continue;
            }
            placed.push((
                PlacedObject { model_index: mi, obj_id: m.obj_id, model_to_world: *pose },
                [pose.t.x, pose.t.y],
                0.0,
            ));
        }
        for (m, pose) in dmeshes.iter().zip(&res.poses[order.len()..]) {
            if kept(m, pose) {
                distractors.push(PlacedDistractor { mesh: m.clone(), model_to_world: *pose });
            }
        }
    } else {
        let mut circles: Vec<([f64; 2], f64)> = Vec::new();
        for &mi in &order {
            let m = &models[mi];
            let gap = cfg.placement_gap_m;
            if let Some((pose, xy, rad)) = place_upright(&m.mesh, &mut rng, &circles, h, gap) {
                circles.push((xy, rad));
                placed.push((
                    PlacedObject { model_index: mi, obj_id: m.obj_id, model_to_world: pose },
                    xy,
                    rad,
                ));
            }
        }
        for m in &dmeshes {
            let gap = cfg.placement_gap_m;
            if let Some((pose, xy, rad)) = place_upright(m, &mut drng, &circles, h, gap) {
                circles.push((xy, rad));
                distractors.push(PlacedDistractor { mesh: m.clone(), model_to_world: pose });
            }
        }
    }
    let mut center = Vector3::zeros();
    for (_, c, _) in &placed {
        center += Vector3::new(c[0], c[1], 0.0) / placed.len() as f64;
    }
    let hue = rng.random::<f64>();
    let color_a =
        crate::objects::hsv(hue, rng.random_range(0.1..0.6), rng.random_range(0.55..0.95));
    let color_b = crate::objects::hsv(
        hue + rng.random_range(-0.15..0.15),
        rng.random_range(0.1..0.7),
        rng.random_range(0.2..0.6),
    );
    let n_img = cfg.table_images.0.len();
    let image = (n_img > 0 && rng.random::<f64>() < 0.8).then(|| rng.random_range(0..n_img));
    let table = TableLook {
        image,
        tile_m: rng.random_range(0.25..0.8),
        color_a,
        color_b,
        cell_m: rng.random_range(0.02..0.08),
        noise_amp: rng.random_range(0.05..0.3),
        noise_cell_m: rng.random_range(0.004..0.03),
        noise_seed: rng.random::<u32>(),
    };
    SceneLayout {
        objects: placed.into_iter().map(|(p, _, _)| p).collect(),
        distractors,
        table,
        center,
    }
}

/// Places `mesh` upright on a random bbox face with a random yaw at a random spot of
/// `[-h, h]²` whose xy bounding circle keeps `gap` (m) from the `circles` already
/// there; 200 tries. Returns the model→world pose, the spot and the circle radius.
fn place_upright(
    mesh: &dks_geom::Mesh,
    rng: &mut ChaCha8Rng,
    circles: &[([f64; 2], f64)],
    h: f64,
    gap: f64,
) -> Option<(Pose, [f64; 2], f64)> {
    let up = rng.random_range(0..6usize);
    let yaw = rng.random_range(0.0..std::f64::consts::TAU);
    let r = *Rotation3::from_axis_angle(&Vector3::z_axis(), yaw).matrix() * up_rotation(up);
    let (mut zmin, mut rad) = (f64::INFINITY, 0.0f64);
    for v in &mesh.vertices {
        let q = r * dks_geom::v3(v);
        zmin = zmin.min(q.z);
        rad = rad.max(q.x.hypot(q.y));
    }
    if !zmin.is_finite() {
        return None;
    }
    for _ in 0..200 {
        let xy = [rng.random_range(-h..=h), rng.random_range(-h..=h)];
        let free =
            circles.iter().all(|(c, r2)| (xy[0] - c[0]).hypot(xy[1] - c[1]) > rad + r2 + gap);
        if free {
            return Some((Pose::new(r, Vector3::new(xy[0], xy[1], -zmin)), xy, rad));
        }
    }
    None
}

/// World→camera pose of a camera at `eye` looking at `target` (world z up), OpenCV
/// axes: x right, y down, z forward. `None` when looking straight up or down.
pub fn look_at(eye: &Vector3<f64>, target: &Vector3<f64>) -> Option<Pose> {
    let f = (target - eye).try_normalize(1e-12)?;
    let right = f.cross(&Vector3::z()).try_normalize(1e-9)?;
    let down = f.cross(&right);
    let r = Matrix3::from_rows(&[right.transpose(), down.transpose(), f.transpose()]);
    Some(Pose::new(r, -(r * eye)))
}

/// Samples camera and light of view `view` of a scene (deterministic in
/// `(cfg.seed, scene, view)`).
pub fn sample_view(cfg: &SynthConfig, layout: &SceneLayout, scene: u32, view: u32) -> ViewSample {
    let mut rng = rng_for(cfg.seed, TAG_VIEW, scene as u64, view as u64);
    let j = cfg.look_at_jitter_m;
    let jit = |rng: &mut ChaCha8Rng| if j > 0.0 { rng.random_range(-j..=j) } else { 0.0 };
    let target =
        layout.center + Vector3::new(jit(&mut rng), jit(&mut rng), 0.5 * jit(&mut rng).abs());
    let az = rng.random_range(0.0..std::f64::consts::TAU);
    let (e0, e1) = cfg.cam_elevation_deg;
    let el = uniform(&mut rng, (e0.to_radians(), e1.to_radians()));
    let dist = uniform(&mut rng, cfg.cam_distance);
    let eye = target + dist * Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
    // Elevation < 90° (validated), so the look-at frame exists.
    let mut world_to_cam = look_at(&eye, &target).unwrap_or_default();
    let laz = rng.random_range(0.0..std::f64::consts::TAU);
    let lel = rng.random_range(30f64.to_radians()..90f64.to_radians());
    let dir_world = Vector3::new(lel.cos() * laz.cos(), lel.cos() * laz.sin(), lel.sin());
    let light = Light {
        dir_cam: world_to_cam.r * dir_world,
        ambient: rng.random_range(0.25..0.45),
        diffuse: rng.random_range(0.45..0.75),
        ..Default::default()
    };
    let jc = cfg.light_color_jitter;
    let tint = |rng: &mut ChaCha8Rng| {
        [0, 1, 2].map(|_| if jc > 0.0 { 1.0 + rng.random_range(-jc..=jc) } else { 1.0 })
    };
    let light = Light { color: tint(&mut rng), ..light };
    let point_light = if rng.random::<f64>() < cfg.point_light_prob {
        // Somewhere 0.3–0.9 m above the clutter, within 0.5 m sideways.
        let p = layout.center
            + Vector3::new(
                rng.random_range(-0.5..0.5),
                rng.random_range(-0.5..0.5),
                rng.random_range(0.3..0.9),
            );
        Some(PointLight {
            pos_cam: world_to_cam.apply(&p),
            intensity: rng.random_range(0.05..0.3),
            color: tint(&mut rng),
        })
    } else {
        None
    };
    // Draws only when the option is on, so default configs render as before.
    let light = if cfg.light_scale != (1.0, 1.0) {
        let f = uniform(&mut rng, cfg.light_scale);
        Light { ambient: light.ambient * f, diffuse: light.diffuse * f, ..light }
    } else {
        light
    };
    let light = if cfg.specular.1 > 0.0 {
        let specular = uniform(&mut rng, cfg.specular);
        Light { specular, shininess: rng.random_range(8.0..64.0), ..light }
    } else {
        light
    };
    if cfg.cam_roll_deg > 0.0 {
        // Roll about the optical axis: rotate the camera frame (and the lights in it).
        let a = rng.random_range(-cfg.cam_roll_deg..=cfg.cam_roll_deg).to_radians();
        let roll = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), a).into_inner();
        world_to_cam = Pose::new(roll * world_to_cam.r, roll * world_to_cam.t);
        let light = Light { dir_cam: roll * light.dir_cam, ..light };
        let point_light = point_light.map(|p| PointLight { pos_cam: roll * p.pos_cam, ..p });
        return ViewSample { world_to_cam, light, point_light };
    }
    ViewSample { world_to_cam, light, point_light }
}

/// Renders view `view` of a scene with its ground truth.
///
/// GT per object (bop_toolkit conventions): `px_count_all` counts the full
/// silhouette on a 3W×3H canvas (truncated parts included), `bbox_obj` is its
/// unclipped box; the visible mask is where the object wins the z-buffer;
/// `px_count_valid` = in-image silhouette pixels with depth > 0; `visib_fract` =
/// visible / all (0 if all = 0); both boxes are `[-1; 4]` when nothing is visible.
///
/// Back faces are culled for the models where [`raster::is_closed_outward`] holds
/// (exact there, see [`RenderOptions::cull_instances`]); that test is run here for
/// every model, so when rendering many views use [`render_view_with`] with the flags
/// computed once ([`closed_models`]).
pub fn render_view(
    cfg: &SynthConfig,
    models: &[ObjectModel],
    layout: &SceneLayout,
    scene: u32,
    view: u32,
) -> SynthFrame {
    render_view_with(cfg, models, &closed_models(models), layout, scene, view)
}

/// Per model: is back-face culling exact for its mesh ([`raster::is_closed_outward`])?
pub fn closed_models(models: &[ObjectModel]) -> Vec<bool> {
    models.iter().map(|m| raster::is_closed_outward(&m.mesh)).collect()
}

/// [`render_view`] with the per-model culling flags given (`closed[i]` for
/// `models[i]`, as [`closed_models`] computes them; missing entries = no culling).
/// Identical output to [`render_view`] when `closed` is [`closed_models`]`(models)`.
pub fn render_view_with(
    cfg: &SynthConfig,
    models: &[ObjectModel],
    closed: &[bool],
    layout: &SceneLayout,
    scene: u32,
    view: u32,
) -> SynthFrame {
    let vs = sample_view(cfg, layout, scene, view);
    let t = &layout.table;
    let texture = match t.image.and_then(|i| cfg.table_images.0.get(i)) {
        Some(img) => PlaneTexture::Image { image: img, tile_m: t.tile_m },
        None => PlaneTexture::Checker { color_a: t.color_a, color_b: t.color_b, cell_m: t.cell_m },
    };
    let placed: Vec<(&PlacedObject, &ObjectModel)> =
        layout.objects.iter().filter_map(|p| models.get(p.model_index).map(|m| (p, m))).collect();
    // Culling flags in instance order: objects, then distractors (small meshes,
    // tested here).
    let cull: Vec<bool> = placed
        .iter()
        .map(|(p, _)| closed.get(p.model_index).copied().unwrap_or(false))
        .chain(layout.distractors.iter().map(|d| raster::is_closed_outward(&d.mesh)))
        .collect();
    let opts = RenderOptions {
        // Arbitrary (scanned, possibly open) meshes: let the z-buffer resolve
        // back faces instead of culling them, except where that is exact.
        cull_backfaces: false,
        cull_instances: &cull,
        light: vs.light,
        point_light: vs.point_light,
        supersample: cfg.supersample,
        background: Some(GroundPlane {
            world_to_cam: vs.world_to_cam,
            max_depth: cfg.plane_max_depth_m,
            texture,
            noise_amp: t.noise_amp,
            noise_cell_m: t.noise_cell_m,
            noise_seed: t.noise_seed,
        }),
        backdrop: Backdrop::Noise {
            color_a: t.color_a,
            color_b: t.color_b,
            cell_px: 40.0,
            seed: t.noise_seed ^ 0xA5A5,
        },
        ..Default::default()
    };
    // Objects get ids 1..=n, distractors the ids after them (no masks, no GT).
    let instances: Vec<RenderInstance> = placed
        .iter()
        .map(|(p, m)| (&m.mesh, &p.model_to_world))
        .chain(layout.distractors.iter().map(|d| (d.mesh.as_ref(), &d.model_to_world)))
        .enumerate()
        .map(|(i, (mesh, m2w))| RenderInstance {
            mesh,
            pose: vs.world_to_cam.compose(m2w),
            instance_id: (i + 1) as u16,
        })
        .collect();
    let (mut out, full) =
        raster::render_with_full_masks_of(&cfg.k, &instances, placed.len(), &opts);
    // Sensor effects first, so px_count_valid sees the final depth.
    let c0 = crate::stage_timer::now();
    let mut srng = rng_for(cfg.seed, TAG_VIEW, scene as u64, view as u64 ^ (1 << 62));
    let sensor = SensorConfig {
        depth_noise_std_m: cfg.sensor.depth_noise_std_m + cfg.depth_noise_std_m,
        ..cfg.sensor
    };
    crate::sensor::apply_depth(&sensor, &mut out.depth, cfg.k.fx, &mut srng);
    crate::sensor::apply_rgb(&sensor, &mut out.rgb, &mut srng);
    crate::stage_timer::add(11, c0);
    let c0 = crate::stage_timer::now();
    let (w, h) = (cfg.k.width, cfg.k.height);
    // One pass over the id image: every object's visible mask, pixel count and box
    // (objects have ids 1..=placed.len()); boxes are BOP-style `[x, y, w, h]` with
    // `w = x_max − x_min` (no +1, as bop_toolkit's `calc_2d_bbox`).
    let n_obj = placed.len();
    let mut visib: Vec<Mask> = (0..n_obj).map(|_| Mask::new(w, h)).collect();
    let mut vis_count = vec![0u64; n_obj];
    let mut vis_box = vec![[usize::MAX, usize::MAX, 0, 0]; n_obj];
    for (y, row) in out.instance.chunks_exact(w.max(1)).enumerate() {
        for (x, &id) in row.iter().enumerate() {
            let Some(o) = (id as usize).checked_sub(1).filter(|&o| o < n_obj) else { continue };
            visib[o].data[y * w + x] = true;
            vis_count[o] += 1;
            let b = &mut vis_box[o];
            *b = [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)];
        }
    }
    let gt = full
        .into_iter()
        .zip(&placed)
        .zip(instances.iter().zip(visib))
        .enumerate()
        .map(|(o, ((fm, (p, _)), (inst, visib)))| {
            let n_visib = vis_count[o];
            // Full-mask pixels with depth, over the full mask's in-image box only.
            let n_valid = match fm.bbox {
                Some([bx, by, bw, bh]) => {
                    let x0 = (bx.max(0) as usize).min(w);
                    let x1 = ((bx as i64 + bw as i64 + 1).clamp(0, w as i64)) as usize;
                    let y0 = (by.max(0) as usize).min(h);
                    let y1 = ((by as i64 + bh as i64 + 1).clamp(0, h as i64)) as usize;
                    (y0..y1)
                        .map(|y| {
                            let r = y * w + x0..y * w + x1.max(x0);
                            fm.mask.data[r.clone()]
                                .iter()
                                .zip(&out.depth.data[r])
                                .filter(|(m, z)| **m && **z > 0.0)
                                .count() as u64
                        })
                        .sum()
                }
                None => 0,
            };
            let none = [-1; 4];
            let [x0, y0, x1, y1] = vis_box[o];
            let info = GtInfo {
                bbox_obj: if n_visib > 0 { fm.bbox.unwrap_or(none) } else { none },
                bbox_visib: if n_visib > 0 {
                    [x0 as i32, y0 as i32, (x1 - x0) as i32, (y1 - y0) as i32]
                } else {
                    none
                },
                px_count_all: fm.px_count_all,
                px_count_valid: n_valid,
                px_count_visib: n_visib,
                visib_fract: if fm.px_count_all > 0 {
                    n_visib as f64 / fm.px_count_all as f64
                } else {
                    0.0
                },
            };
            (GtEntry { obj_id: p.obj_id, pose: inst.pose }, info, visib, fm.mask)
        })
        .collect();
    crate::stage_timer::add(10, c0);
    SynthFrame { rgb: out.rgb, depth: out.depth, gt }
}

/// Generates `cfg.n_scenes × cfg.views_per_scene` frames into
/// `out_split_dir/{scene:06}` (BOP layout, scene ids 0.., image ids 0..), rayon-parallel
/// over scenes and over the views of each scene. Deterministic for a seed; resumable: frames the scene writer already
/// has are skipped. Files go through [`BopSceneWriter`] with `cfg.write_policy`:
/// every image is complete or absent when the process dies (temporary file +
/// rename); the scene JSON files are rewritten (fsynced) every
/// [`WritePolicy::json_flush_every`] frames and at the end of each scene, so an
/// interrupted run loses at most that many frames per scene in flight (they are
/// rendered again on resume). `progress(done, total)` is called after each frame
/// (from worker threads).
pub fn generate_dataset(
    cfg: &SynthConfig,
    models: &[ObjectModel],
    out_split_dir: &Path,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<GenStats, SynthError> {
    cfg.validate()?;
    if models.is_empty() {
        return Err(SynthError::NoModels);
    }
    let total = cfg.n_scenes * cfg.views_per_scene;
    let done = AtomicUsize::new(0);
    let closed = closed_models(models);
    let per_scene: Vec<Result<GenStats, SynthError>> = (0..cfg.n_scenes)
        .into_par_iter()
        .map(|s| {
            let scene = s as u32;
            let mut writer = BopSceneWriter::create_with(
                out_split_dir,
                scene,
                cfg.depth_scale,
                cfg.write_policy,
            )?;
            let recorded = recorded_instances(writer.dir())?;
            let mut stats = GenStats::default();
            let mut todo = Vec::new();
            for view in 0..cfg.views_per_scene as u32 {
                let complete = writer.has_frame(view)
                    && recorded
                        .get(&view)
                        .is_some_and(|&n| frame_files_exist(writer.dir(), view, n));
                if complete {
                    stats.frames_skipped += 1;
                    progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
                } else {
                    todo.push(view);
                }
            }
            if !todo.is_empty() {
                let layout = sample_layout(cfg, models, scene);
                // Views are rendered in parallel too (a view depends only on the
                // layout, the scene and its own index, so the files do not depend on
                // the order); they are written in view order, a few at a time so that
                // only that many frames are held in memory.
                for chunk in todo.chunks(2 * rayon::current_num_threads().max(1)) {
                    let frames: Vec<SynthFrame> = chunk
                        .par_iter()
                        .map(|&view| render_view_with(cfg, models, &closed, &layout, scene, view))
                        .collect();
                    for (&view, frame) in chunk.iter().zip(frames) {
                        writer.write_frame(view, &frame.rgb, &frame.depth, &cfg.k, &frame.gt)?;
                        stats.frames_written += 1;
                        stats.instances_written += frame.gt.len();
                        progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
                    }
                }
            }
            if writer.pending_frames() > 0 {
                writer.finish()?;
            }
            Ok(stats)
        })
        .collect();
    let mut stats = GenStats::default();
    for r in per_scene {
        let s = r?;
        stats.frames_written += s.frames_written;
        stats.frames_skipped += s.frames_skipped;
        stats.instances_written += s.instances_written;
    }
    Ok(stats)
}

/// Number of GT instances per image recorded in `scene_dir/scene_gt.json` (empty
/// when the file does not exist yet).
fn recorded_instances(
    scene_dir: &Path,
) -> Result<std::collections::BTreeMap<u32, usize>, SynthError> {
    let p = scene_dir.join("scene_gt.json");
    if !p.is_file() {
        return Ok(Default::default());
    }
    Ok(rgbd_io::read_scene_gt(&p)?.into_iter().map(|(k, v)| (k, v.len())).collect())
}

/// True when every image file of frame `im` with `n` instances is on disk (the writer
/// writes each file atomically, so existing files are complete).
fn frame_files_exist(scene_dir: &Path, im: u32, n: usize) -> bool {
    let stem = format!("{im:06}");
    scene_dir.join("rgb").join(format!("{stem}.png")).is_file()
        && scene_dir.join("depth").join(format!("{stem}.png")).is_file()
        && (0..n).all(|i| {
            ["mask", "mask_visib"]
                .iter()
                .all(|d| scene_dir.join(d).join(format!("{stem}_{i:06}.png")).is_file())
        })
}

/// Writes the dataset-level files: `root/camera.json` (intrinsics and depth_scale)
/// and `root/models/` (`obj_%06d.ply` in mm + `models_info.json`).
pub fn write_dataset_root(
    root: &Path,
    cfg: &SynthConfig,
    models: &[ObjectModel],
) -> Result<(), SynthError> {
    cfg.validate()?;
    let cam = CameraJson { intrinsics: cfg.k, depth_scale: cfg.depth_scale };
    rgbd_io::write_camera_json(&root.join("camera.json"), &cam)?;
    crate::objects::write_models_dir(&root.join("models"), models)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::builtin_objects;

    fn models() -> Vec<ObjectModel> {
        builtin_objects().iter().map(|o| o.to_object_model()).collect()
    }

    #[test]
    fn default_config_is_the_scaled_ycbv_camera() {
        let c = SynthConfig::default();
        assert!(c.validate().is_ok());
        assert_eq!((c.width, c.height), (160, 120));
        assert!((c.k.fx - 1066.778 / 4.0).abs() < 1e-9);
        assert!((c.k.cx - ((312.9869 + 0.5) / 4.0 - 0.5)).abs() < 1e-9);
        let mut bad = c.clone();
        bad.width = 161;
        assert!(matches!(bad.validate(), Err(SynthError::InvalidConfig(_))));
        let mut bad = c;
        bad.objects_per_scene = (4, 2);
        assert!(bad.validate().is_err());
    }

    #[test]
    fn look_at_is_opencv_and_centres_the_target() {
        let eye = Vector3::new(0.3, -0.2, 0.4);
        let target = Vector3::new(0.01, 0.02, 0.0);
        let p = look_at(&eye, &target).unwrap();
        assert!(p.is_valid(1e-9));
        let tc = p.apply(&target);
        assert!(tc.x.abs() < 1e-12 && tc.y.abs() < 1e-12 && tc.z > 0.0);
        // World up (+z) appears upwards in the image (negative camera y).
        let up = p.apply(&(target + Vector3::z() * 0.05));
        assert!(up.y < 0.0);
    }

    #[test]
    fn layout_objects_rest_on_the_table_without_overlap() {
        let ms = models();
        let cfg = SynthConfig { objects_per_scene: (5, 6), ..Default::default() };
        for scene in 0..5 {
            let lay = sample_layout(&cfg, &ms, scene);
            assert!(lay.objects.len() >= 4, "scene {scene}: {}", lay.objects.len());
            let mut circles = Vec::new();
            for o in &lay.objects {
                assert!(o.model_to_world.is_valid(1e-9));
                let pts: Vec<Vector3<f64>> = ms[o.model_index]
                    .mesh
                    .vertices
                    .iter()
                    .map(|v| o.model_to_world.apply_f32(v))
                    .collect();
                let zmin = pts.iter().map(|p| p.z).fold(f64::INFINITY, f64::min);
                assert!(zmin.abs() < 1e-9, "lowest vertex at {zmin}");
                let c = o.model_to_world.t;
                let r = pts.iter().map(|p| (p.x - c.x).hypot(p.y - c.y)).fold(0.0, f64::max);
                circles.push((c, r));
                // Rests on a bbox face: one model axis is vertical.
                let vertical =
                    (0..3).any(|a| (o.model_to_world.r.column(a).z.abs() - 1.0).abs() < 1e-9);
                assert!(vertical);
            }
            for i in 0..circles.len() {
                for j in 0..i {
                    let d = (circles[i].0 - circles[j].0).xy().norm();
                    assert!(d > circles[i].1 + circles[j].1, "objects {i},{j} overlap");
                }
            }
            let ids: std::collections::BTreeSet<u32> =
                lay.objects.iter().map(|o| o.obj_id).collect();
            assert_eq!(ids.len(), lay.objects.len());
        }
    }

    #[test]
    fn frames_are_deterministic_and_gt_is_consistent() {
        let ms = models();
        let cfg = SynthConfig { seed: 42, ..Default::default() };
        let lay = sample_layout(&cfg, &ms, 3);
        let a = render_view(&cfg, &ms, &lay, 3, 1);
        let b = render_view(&cfg, &ms, &sample_layout(&cfg, &ms, 3), 3, 1);
        assert_eq!(a.rgb, b.rgb);
        assert_eq!(
            a.depth.data.iter().map(|z| z.to_bits()).collect::<Vec<_>>(),
            b.depth.data.iter().map(|z| z.to_bits()).collect::<Vec<_>>()
        );
        let c = render_view(&cfg, &ms, &lay, 3, 2);
        assert_ne!(a.rgb, c.rgb, "another view must differ");
        let other = SynthConfig { seed: 43, ..Default::default() };
        let d = render_view(&other, &ms, &sample_layout(&other, &ms, 3), 3, 1);
        assert_ne!(a.rgb, d.rgb, "another seed must differ");
        // Every pixel sees the table or an object.
        assert!(a.depth.data.iter().all(|z| *z > 0.0));
        let mut any_visible = false;
        for (e, info, visib, full) in &a.gt {
            assert!(e.pose.is_valid(1e-9));
            // Visible ⊆ full, counts match the masks.
            assert!(visib.data.iter().zip(&full.data).all(|(v, f)| !v || *f));
            assert_eq!(info.px_count_visib, visib.count() as u64);
            assert!(info.px_count_all >= full.count() as u64);
            assert!((0.0..=1.0).contains(&info.visib_fract));
            if info.px_count_visib > 0 {
                any_visible = true;
                let px: Vec<(i32, i32)> = (0..160 * 120)
                    .filter(|&i| visib.data[i])
                    .map(|i| ((i % 160) as i32, (i / 160) as i32))
                    .collect();
                let xs = px.iter().map(|p| p.0);
                let ys = px.iter().map(|p| p.1);
                let (x0, x1) = (xs.clone().min().unwrap(), xs.max().unwrap());
                let (y0, y1) = (ys.clone().min().unwrap(), ys.max().unwrap());
                assert_eq!(info.bbox_visib, [x0, y0, x1 - x0, y1 - y0]);
            } else {
                assert_eq!(info.bbox_visib, [-1; 4]);
            }
            // The model centre projects near the instance's silhouette.
            let c = cfg.k.project(&e.pose.t).unwrap();
            assert!(c[0] > -50.0 && c[0] < 210.0 && c[1] > -50.0 && c[1] < 170.0);
        }
        assert!(any_visible);
    }

    #[test]
    fn depth_noise_changes_depth_only() {
        let ms = models();
        let cfg = SynthConfig { seed: 5, ..Default::default() };
        let noisy = SynthConfig { depth_noise_std_m: 0.002, ..cfg.clone() };
        let lay = sample_layout(&cfg, &ms, 0);
        let a = render_view(&cfg, &ms, &lay, 0, 0);
        let b = render_view(&noisy, &ms, &lay, 0, 0);
        assert_eq!(a.rgb, b.rgb);
        let diffs: Vec<f64> =
            a.depth.data.iter().zip(&b.depth.data).map(|(x, y)| (*x - *y) as f64).collect();
        let rms = (diffs.iter().map(|d| d * d).sum::<f64>() / diffs.len() as f64).sqrt();
        assert!((rms - 0.002).abs() < 0.0003, "rms {rms}");
    }

    fn unique_temp_dir(tag: &str) -> std::path::PathBuf {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        std::env::temp_dir().join(format!("dks-synth-{tag}-{}-{nanos}", std::process::id()))
    }

    fn files_with_mtimes(dir: &Path) -> Vec<(std::path::PathBuf, std::time::SystemTime, Vec<u8>)> {
        let read = |p: std::path::PathBuf| {
            let mtime = std::fs::metadata(&p).unwrap().modified().unwrap();
            let bytes = std::fs::read(&p).unwrap();
            (p, mtime, bytes)
        };
        rgbd_io::files_below(dir).unwrap().into_iter().map(read).collect()
    }

    #[test]
    fn generate_dataset_writes_resumes_and_is_thread_independent() {
        let ms = models();
        let cfg = SynthConfig {
            n_scenes: 2,
            views_per_scene: 2,
            seed: 9,
            objects_per_scene: (3, 4),
            ..Default::default()
        };
        let root = unique_temp_dir("gen");
        let split = root.join("train_synt");
        write_dataset_root(&root, &cfg, &ms).unwrap();
        assert!(root.join("camera.json").is_file());
        assert!(root.join("models/models_info.json").is_file());
        assert!(root.join("models/obj_000001.ply").is_file());
        let calls = AtomicUsize::new(0);
        let s1 = generate_dataset(&cfg, &ms, &split, &|_, total| {
            assert_eq!(total, 4);
            calls.fetch_add(1, Ordering::Relaxed);
        })
        .unwrap();
        assert_eq!(calls.load(Ordering::Relaxed), 4);
        assert_eq!((s1.frames_written, s1.frames_skipped), (4, 0));
        for scene in ["000000", "000001"] {
            let d = split.join(scene);
            for f in [
                "scene_gt.json",
                "scene_gt_info.json",
                "scene_camera.json",
                "rgb/000000.png",
                "depth/000001.png",
            ] {
                assert!(d.join(f).is_file(), "{scene}/{f} missing");
            }
            assert!(d.join("mask_visib/000000_000000.png").is_file());
            assert!(d.join("mask/000001_000000.png").is_file());
        }
        let before = files_with_mtimes(&split);
        let s2 = generate_dataset(&cfg, &ms, &split, &|_, _| {}).unwrap();
        assert_eq!((s2.frames_written, s2.frames_skipped), (0, 4));
        assert_eq!(before, files_with_mtimes(&split), "resume rewrote files");
        // Same seed on one thread gives identical bytes.
        let split1 = root.join("one_thread");
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        pool.install(|| generate_dataset(&cfg, &ms, &split1, &|_, _| {})).unwrap();
        let a: Vec<_> = before
            .iter()
            .map(|(p, _, b)| (p.strip_prefix(&split).unwrap().to_path_buf(), b.clone()))
            .collect();
        let b: Vec<_> = files_with_mtimes(&split1)
            .into_iter()
            .map(|(p, _, b)| (p.strip_prefix(&split1).unwrap().to_path_buf(), b))
            .collect();
        assert_eq!(a, b);
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn killed_generation_resumes_without_corrupt_or_duplicated_frames() {
        let ms = models();
        let cfg = SynthConfig {
            n_scenes: 2,
            views_per_scene: 3,
            seed: 21,
            objects_per_scene: (2, 3),
            ..Default::default()
        };
        let root = unique_temp_dir("resume");
        // Reference: a complete run.
        let full = root.join("full");
        generate_dataset(&cfg, &ms, &full, &|_, _| {}).unwrap();
        // "Killed" run: only the first 2 views of each scene...
        let part = root.join("part");
        let first = SynthConfig { views_per_scene: 2, ..cfg.clone() };
        generate_dataset(&first, &ms, &part, &|_, _| {}).unwrap();
        // ...and frame 1 of scene 0 interrupted half-way: its RGB and one mask gone,
        // plus a stray temporary file from the interrupted atomic write.
        let s0 = part.join("000000");
        std::fs::remove_file(s0.join("rgb/000001.png")).unwrap();
        std::fs::remove_file(s0.join("mask_visib/000001_000000.png")).unwrap();
        std::fs::write(s0.join("rgb/.000001.png.tmp1-0"), b"partial").unwrap();
        let st = generate_dataset(&cfg, &ms, &part, &|_, _| {}).unwrap();
        assert_eq!((st.frames_written, st.frames_skipped), (3, 3));
        // Same JSON and images as the uninterrupted run (the stray temp file aside).
        let strip = |root: &Path| -> Vec<(std::path::PathBuf, Vec<u8>)> {
            files_with_mtimes(root)
                .into_iter()
                .filter(|(p, _, _)| !p.to_string_lossy().contains(".tmp"))
                .map(|(p, _, b)| (p.strip_prefix(root).unwrap().to_path_buf(), b))
                .collect()
        };
        let (a, b) = (strip(&full), strip(&part));
        let names =
            |v: &[(std::path::PathBuf, Vec<u8>)]| v.iter().map(|x| x.0.clone()).collect::<Vec<_>>();
        assert_eq!(names(&a), names(&b));
        for (x, y) in a.iter().zip(&b) {
            if x.0.extension().is_some_and(|e| e == "png") || x.0.ends_with("scene_camera.json") {
                assert!(x.1 == y.1, "{} differs after resuming", x.0.display());
            }
        }
        // The JSON of frames re-read on resume goes through mm→m→mm, which may change
        // the last printed digit: compare values, not bytes.
        for scene in ["000000", "000001"] {
            let ga = rgbd_io::read_scene_gt(&full.join(scene).join("scene_gt.json")).unwrap();
            let gb = rgbd_io::read_scene_gt(&part.join(scene).join("scene_gt.json")).unwrap();
            assert_eq!(ga.keys().collect::<Vec<_>>(), gb.keys().collect::<Vec<_>>());
            for (im, ea) in &ga {
                let eb = &gb[im];
                assert_eq!(ea.len(), eb.len());
                for (x, y) in ea.iter().zip(eb) {
                    assert_eq!(x.obj_id, y.obj_id);
                    assert!(
                        (x.pose.t - y.pose.t).norm() < 1e-9 && (x.pose.r - y.pose.r).norm() < 1e-9
                    );
                }
            }
            let info = |r: &Path| {
                rgbd_io::read_scene_gt_info(&r.join(scene).join("scene_gt_info.json")).unwrap()
            };
            assert_eq!(info(&full), info(&part));
        }
        let gt = rgbd_io::read_scene_gt(&s0.join("scene_gt.json")).unwrap();
        assert_eq!(gt.keys().cloned().collect::<Vec<_>>(), vec![0, 1, 2]);
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn physics_layouts_rest_and_allow_repeated_objects() {
        let ms = models();
        let cfg = SynthConfig {
            objects_per_scene: (6, 6),
            instances_per_object: 3,
            physics: Some(DropConfig { bin_wall_height_m: 0.08, ..Default::default() }),
            seed: 4,
            ..Default::default()
        };
        let mut repeated = false;
        for scene in 0..2 {
            let lay = sample_layout(&cfg, &ms[..2], scene);
            assert_eq!(lay, sample_layout(&cfg, &ms[..2], scene));
            assert!(lay.objects.len() >= 5, "{}", lay.objects.len());
            let ids: std::collections::BTreeSet<u32> =
                lay.objects.iter().map(|o| o.obj_id).collect();
            repeated |= ids.len() < lay.objects.len();
            for o in &lay.objects {
                let zmin = ms[o.model_index]
                    .mesh
                    .vertices
                    .iter()
                    .map(|v| o.model_to_world.apply_f32(v).z)
                    .fold(f64::INFINITY, f64::min);
                assert!(zmin > -0.005 && zmin < 0.25, "zmin {zmin}");
            }
            let f = render_view(&cfg, &ms[..2], &lay, scene, 0);
            assert_eq!(f.gt.len(), lay.objects.len());
        }
        assert!(repeated);
    }

    #[test]
    fn distractors_occlude_but_get_no_ground_truth() {
        let ms = models();
        let bin = DropConfig { bin_wall_height_m: 0.08, ..Default::default() };
        for physics in [None, Some(bin)] {
            let cfg = SynthConfig {
                seed: 8,
                objects_per_scene: (4, 5),
                distractors: 6,
                physics,
                ..Default::default()
            };
            assert!(cfg.validate().is_ok());
            let plain = SynthConfig { distractors: 0, ..cfg.clone() };
            let (mut cut, mut distractor_px) = (0usize, 0usize);
            for scene in 0..4 {
                let lay = sample_layout(&cfg, &ms, scene);
                assert!(lay.distractors.len() >= 3, "{}", lay.distractors.len());
                assert_eq!(lay, sample_layout(&cfg, &ms, scene), "deterministic");
                let bare = SceneLayout { distractors: Vec::new(), ..lay.clone() };
                if physics.is_none() {
                    // Distractors have their own random stream: same objects, same spots.
                    assert_eq!(bare, sample_layout(&plain, &ms, scene));
                }
                for view in 0..3 {
                    let a = render_view(&cfg, &ms, &lay, scene, view);
                    let b = render_view(&cfg, &ms, &bare, scene, view);
                    assert_eq!(a.gt.len(), lay.objects.len(), "no GT for distractors");
                    assert_eq!(a.gt.len(), b.gt.len());
                    let (za, zb) = (&a.depth.data, &b.depth.data);
                    for (x, y) in za.iter().zip(zb) {
                        // Distractors only add surfaces: nearer, or where nothing was.
                        assert!(*y == 0.0 || *x <= *y, "{x} behind {y}");
                        distractor_px += usize::from(x != y);
                    }
                    for ((ea, ia, va, fa), (eb, ib, vb, fb)) in a.gt.iter().zip(&b.gt) {
                        assert_eq!(ea.obj_id, eb.obj_id);
                        assert_eq!(ea.pose, eb.pose);
                        // The full silhouette ignores distractors...
                        assert_eq!(fa, fb);
                        assert_eq!(ia.px_count_all, ib.px_count_all);
                        assert_eq!(ia.px_count_visib, va.count() as u64);
                        // ...the visible mask loses exactly the pixels where a
                        // distractor is in front, and never gains any.
                        for i in 0..va.data.len() {
                            if va.data[i] {
                                assert!(vb.data[i] && za[i] == zb[i], "pixel {i}");
                            } else if vb.data[i] {
                                assert!(za[i] <= zb[i]);
                                cut += 1;
                            }
                        }
                        assert!(ia.visib_fract <= ib.visib_fract);
                    }
                }
            }
            println!(
                "physics {}: {distractor_px} px changed by distractors, {cut} object px cut",
                physics.is_some()
            );
            assert!(distractor_px > 200, "distractors barely visible: {distractor_px} px");
            assert!(cut > 20, "distractors never occlude an object: {cut} px");
        }
        let bad = SynthConfig { distractors: 65, ..Default::default() };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn roll_lights_and_specular_follow_their_options_and_defaults_stay_put() {
        let ms = models();
        let base = SynthConfig { seed: 9, ..Default::default() };
        let lay = sample_layout(&base, &ms, 0);
        // World up seen from the camera: no roll means it has no x component.
        let roll_of = |v: &ViewSample| {
            let up = v.world_to_cam.r * Vector3::z();
            up.x.atan2(-up.y).to_degrees()
        };
        let centre = |v: &ViewSample| -(v.world_to_cam.r.transpose() * v.world_to_cam.t);
        let rolled = SynthConfig { cam_roll_deg: 30.0, ..base.clone() };
        let mut rolls = Vec::new();
        for view in 0..12 {
            let (v0, v1) = (sample_view(&base, &lay, 0, view), sample_view(&rolled, &lay, 0, view));
            assert!(roll_of(&v0).abs() < 1e-9);
            let r = roll_of(&v1);
            assert!(r.abs() <= 30.0 + 1e-9, "roll {r}");
            rolls.push(r);
            // Same camera centre and the same light in the world.
            assert!((centre(&v0) - centre(&v1)).norm() < 1e-9);
            let l0 = v0.world_to_cam.r.transpose() * v0.light.dir_cam;
            let l1 = v1.world_to_cam.r.transpose() * v1.light.dir_cam;
            assert!((l0 - l1).norm() < 1e-9);
            assert_eq!(v0.light.specular, 0.0);
        }
        assert!(rolls.iter().any(|r| r.abs() > 5.0), "{rolls:?}");
        let lit = SynthConfig { light_scale: (0.5, 0.5), specular: (40.0, 40.0), ..base.clone() };
        let (v0, v2) = (sample_view(&base, &lay, 0, 0), sample_view(&lit, &lay, 0, 0));
        assert!((v2.light.ambient - 0.5 * v0.light.ambient).abs() < 1e-12);
        assert_eq!(v2.light.specular, 40.0);
        // Highlights brighten some object pixels, never darken any.
        let f0 = render_view(&base, &ms, &lay, 0, 0);
        let shiny = SynthConfig { specular: (120.0, 120.0), ..base.clone() };
        let f1 = render_view(&shiny, &ms, &lay, 0, 0);
        let (mut brighter, mut darker) = (0, 0);
        for (a, b) in f0.rgb.data.iter().zip(&f1.rgb.data) {
            brighter += usize::from(b > a);
            darker += usize::from(b < a);
        }
        assert!(brighter > 20 && darker == 0, "brighter {brighter} darker {darker}");
        assert!(SynthConfig::default().ycbv_like().validate().is_ok());
        assert!(SynthConfig { cam_roll_deg: 200.0, ..Default::default() }.validate().is_err());
        assert!(SynthConfig { light_scale: (0.0, 1.0), ..Default::default() }.validate().is_err());
        assert!(SynthConfig { specular: (5.0, 1.0), ..Default::default() }.validate().is_err());
    }

    #[test]
    fn projected_model_vertices_fall_inside_the_written_visible_masks() {
        let ms = models();
        let k = ycbv_intrinsics().scaled(0.5);
        let cfg = SynthConfig {
            width: k.width,
            height: k.height,
            k,
            n_scenes: 2,
            views_per_scene: 2,
            seed: 77,
            objects_per_scene: (4, 6),
            ..Default::default()
        };
        let root = unique_temp_dir("vtx");
        write_dataset_root(&root, &cfg, &ms).unwrap();
        generate_dataset(&cfg, &ms, &root.join("train"), &|_, _| {}).unwrap();
        let plys: std::collections::BTreeMap<u32, dks_geom::Mesh> = ms
            .iter()
            .map(|m| {
                let p = root.join(format!("models/obj_{:06}.ply", m.obj_id));
                (m.obj_id, rgbd_io::read_ply(&p, rgbd_io::LengthUnit::Millimetre).unwrap())
            })
            .collect();
        let (w, h) = (cfg.k.width as i64, cfg.k.height as i64);
        let (mut vis, mut inside, mut inside_dil) = (0usize, 0usize, 0usize);
        // Visible vertices whose nearest pixel centre the object's own (written, full)
        // silhouette covers, and how many of those are in mask_visib.
        let (mut in_sil, mut in_sil_visib) = (0usize, 0usize);
        // Depth-consistent vertices within the depth tolerance of the table plane, and
        // how many of those are in mask_visib.
        let (mut contact, mut contact_inside) = (0usize, 0usize);
        const TOL_M: f64 = 0.003;
        for scene in 0..2 {
            let d = root.join(format!("train/{scene:06}"));
            let gt = rgbd_io::read_scene_gt(&d.join("scene_gt.json")).unwrap();
            let layout = sample_layout(&cfg, &ms, scene);
            for (im, entries) in &gt {
                let depth =
                    rgbd_io::read_depth(&d.join(format!("depth/{im:06}.png")), cfg.depth_scale)
                        .unwrap();
                // The table plane is world z = 0; the camera pose is regenerated from
                // the seed (deterministic), not read from the masks.
                let cam_to_world = sample_view(&cfg, &layout, scene, *im).world_to_cam.inverse();
                for (i, e) in entries.iter().enumerate() {
                    let m = rgbd_io::read_mask(&d.join(format!("mask_visib/{im:06}_{i:06}.png")))
                        .unwrap();
                    let full =
                        rgbd_io::read_mask(&d.join(format!("mask/{im:06}_{i:06}.png"))).unwrap();
                    for v in &plys[&e.obj_id].vertices {
                        let p = e.pose.apply_f32(v);
                        let Some([u, vv]) = cfg.k.project(&p) else { continue };
                        let (x, y) = (u.round() as i64, vv.round() as i64);
                        if x < 0 || y < 0 || x >= w || y >= h {
                            continue;
                        }
                        let z = depth.data[(y * w + x) as usize] as f64;
                        if z <= 0.0 || (z - p.z).abs() > TOL_M {
                            continue; // occluded or self-occluded vertex
                        }
                        let hit = m.get(x as usize, y as usize);
                        if cam_to_world.apply(&p).z.abs() <= TOL_M {
                            // Within the depth tolerance of the table: the depth test
                            // cannot tell whether the pixel shows the object or the
                            // table it stands on (a bottom-rim vertex whose nearest
                            // pixel centre lies just off the silhouette passes it on
                            // the table's depth), so "visible" is undecided here.
                            contact += 1;
                            contact_inside += usize::from(hit);
                        } else {
                            vis += 1;
                            inside += usize::from(hit);
                        }
                        if full.get(x as usize, y as usize) {
                            in_sil += 1;
                            in_sil_visib += usize::from(hit);
                        }
                        // 1-px dilation, as the reference measurement in
                        // rendering-notes.md §4.
                        let near = (-1i64..=1).any(|dy| {
                            (-1i64..=1).any(|dx| {
                                let (xx, yy) = (x + dx, y + dy);
                                xx >= 0
                                    && yy >= 0
                                    && xx < w
                                    && yy < h
                                    && m.get(xx as usize, yy as usize)
                            })
                        });
                        inside_dil += usize::from(near);
                    }
                }
            }
        }
        // Every depth-consistent vertex (contact ones included).
        let all = vis + contact;
        let frac = inside as f64 / vis as f64;
        let frac_all = (inside + contact_inside) as f64 / all as f64;
        let frac_dil = inside_dil as f64 / all as f64;
        let frac_sil = in_sil as f64 / all as f64;
        let frac_sil_visib = in_sil_visib as f64 / in_sil as f64;
        println!(
            "{vis} visible vertices off the table: {frac:.4} inside mask_visib; {contact} more \
             within {TOL_M} m of the table (of those {contact_inside} inside mask_visib); all \
             {all}: {frac_all:.4} inside mask_visib, {frac_dil:.4} inside it dilated by 1 px; \
             {frac_sil:.4} land on a pixel of their own full mask, and of those \
             {frac_sil_visib:.4} are inside mask_visib"
        );
        assert!(vis > 500 && contact > 20, "{vis} {contact}");
        // Vertices whose visibility the depth test decides: ≥ 99 % in mask_visib, with
        // no dilation. The contact vertices left out are bottom-rim vertices: about half
        // of them round to a pixel centre just off the object's own silhouette, where
        // the table shows at the same depth, so they are counted by the dilated check
        // below instead (the reference renderers reach 99.6–99.8 % against the
        // 1-px-dilated mask, rendering-notes.md §4).
        assert!(frac >= 0.99, "{frac} of {vis} visible vertices inside mask_visib");
        assert!(frac_dil >= 0.99, "{frac_dil} of {all} vertices inside dilated mask_visib");
        // Poses, full masks and depth agree: almost every depth-consistent vertex
        // projects into its object's written full silhouette (a pose or half-pixel
        // error would move many of them off it)...
        assert!(frac_sil >= 0.98, "{frac_sil} of {all} vertices inside their full mask");
        // ...and visibility is right: those are in mask_visib unless occluded.
        assert!(
            frac_sil_visib >= 0.99,
            "{frac_sil_visib} of {in_sil} silhouette vertices inside mask_visib"
        );
        let _ = std::fs::remove_dir_all(&root);
    }
}
