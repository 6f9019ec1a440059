//! Random table-top scenes and the BOP dataset generator.
//!
//! A world frame has the table plane at `z = 0` (z up). Objects rest on one of their
//! bbox faces at random non-colliding positions; cameras sit on a hemisphere looking
//! at the clutter centre. Poses written are model→camera = world→camera ∘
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
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use rgbd_io::{BopSceneWriter, CameraJson, GtEntry, GtInfo, ObjectModel};

use crate::raster::{self, GroundPlane, Light, RenderInstance, RenderOptions};
use crate::SynthError;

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
}

/// The YCB-Video camera at 640×480.
pub fn ycbv_intrinsics() -> Intrinsics {
    Intrinsics { fx: 1066.778, fy: 1067.487, cx: 312.9869, cy: 241.3109, width: 640, height: 480 }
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
    pub color_a: [u8; 3],
    pub color_b: [u8; 3],
    pub cell_m: f64,
    pub noise_amp: f64,
    pub noise_cell_m: f64,
    pub noise_seed: u32,
}

/// The objects and table of one scene (shared by all its views).
#[derive(Debug, Clone, PartialEq)]
pub struct SceneLayout {
    pub objects: Vec<PlacedObject>,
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
/// `(cfg.seed, scene)`). Objects that find no free spot in 200 tries are left out.
pub fn sample_layout(cfg: &SynthConfig, models: &[ObjectModel], scene: u32) -> SceneLayout {
    let mut rng = rng_for(cfg.seed, TAG_LAYOUT, scene as u64, 0);
    let (omin, omax) = cfg.objects_per_scene;
    let n_max = omax.min(models.len());
    let n = if omin >= n_max { n_max } else { rng.random_range(omin..=n_max) };
    let mut order: Vec<usize> = (0..models.len()).collect();
    order.shuffle(&mut rng);
    let h = cfg.placement_half_extent_m;
    let mut placed: Vec<(PlacedObject, [f64; 2], f64)> = Vec::new();
    for &mi in order.iter().take(n) {
        let m = &models[mi];
        let up = rng.random_range(0..6usize);
        let yaw = rng.random_range(0.0..std::f64::consts::TAU);
        let r = *Rotation3::from_axis_angle(&Vector3::z_axis(), yaw).matrix() * up_rotation(up);
        let (mut zmin, mut rad) = (f64::INFINITY, 0.0f64);
        for v in &m.mesh.vertices {
            let q = r * dks_geom::v3(v);
            zmin = zmin.min(q.z);
            rad = rad.max(q.x.hypot(q.y));
        }
        if !zmin.is_finite() {
            continue;
        }
        for _ in 0..200 {
            let xy = [rng.random_range(-h..=h), rng.random_range(-h..=h)];
            let free = placed.iter().all(|(_, c, r2)| {
                (xy[0] - c[0]).hypot(xy[1] - c[1]) > rad + r2 + cfg.placement_gap_m
            });
            if free {
                let pose = Pose::new(r, Vector3::new(xy[0], xy[1], -zmin));
                placed.push((
                    PlacedObject { model_index: mi, obj_id: m.obj_id, model_to_world: pose },
                    xy,
                    rad,
                ));
                break;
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
    let table = TableLook {
        color_a,
        color_b,
        cell_m: rng.random_range(0.02..0.08),
        noise_amp: rng.random_range(0.05..0.3),
        noise_cell_m: rng.random_range(0.004..0.03),
        noise_seed: rng.random::<u32>(),
    };
    SceneLayout { objects: placed.into_iter().map(|(p, _, _)| p).collect(), table, center }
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
    let world_to_cam = look_at(&eye, &target).unwrap_or_default();
    let laz = rng.random_range(0.0..std::f64::consts::TAU);
    let lel = rng.random_range(30f64.to_radians()..90f64.to_radians());
    let dir_world = Vector3::new(lel.cos() * laz.cos(), lel.cos() * laz.sin(), lel.sin());
    let light = Light {
        dir_cam: world_to_cam.r * dir_world,
        ambient: rng.random_range(0.25..0.45),
        diffuse: rng.random_range(0.45..0.75),
        ..Default::default()
    };
    ViewSample { world_to_cam, light }
}

/// BOP-style box `[x, y, w, h]` with `w = x_max − x_min` (no +1, as bop_toolkit's
/// `calc_2d_bbox`); `None` when empty.
fn bop_bbox(mask: &Mask) -> Option<[i32; 4]> {
    mask.bbox().map(|[x, y, w, h]| [x, y, w - 1, h - 1])
}

/// Renders view `view` of a scene with its ground truth.
///
/// GT per object (bop_toolkit conventions): `px_count_all` counts the full
/// silhouette on a 3W×3H canvas (truncated parts included), `bbox_obj` is its
/// unclipped box; the visible mask is where the object wins the z-buffer;
/// `px_count_valid` = in-image silhouette pixels with depth > 0; `visib_fract` =
/// visible / all (0 if all = 0); both boxes are `[-1; 4]` when nothing is visible.
pub fn render_view(
    cfg: &SynthConfig,
    models: &[ObjectModel],
    layout: &SceneLayout,
    scene: u32,
    view: u32,
) -> SynthFrame {
    let vs = sample_view(cfg, layout, scene, view);
    let t = &layout.table;
    let opts = RenderOptions {
        light: vs.light,
        background: Some(GroundPlane::checker(
            vs.world_to_cam,
            cfg.plane_max_depth_m,
            t.color_a,
            t.color_b,
            t.cell_m,
            t.noise_amp,
            t.noise_cell_m,
            t.noise_seed,
        )),
        ..Default::default()
    };
    let placed: Vec<(&PlacedObject, &ObjectModel)> =
        layout.objects.iter().filter_map(|p| models.get(p.model_index).map(|m| (p, m))).collect();
    let instances: Vec<RenderInstance> = placed
        .iter()
        .enumerate()
        .map(|(i, (p, m))| RenderInstance {
            mesh: &m.mesh,
            pose: vs.world_to_cam.compose(&p.model_to_world),
            instance_id: (i + 1) as u16,
        })
        .collect();
    let mut out = raster::render(&cfg.k, &instances, &opts);
    let full = raster::render_full_masks(&cfg.k, &instances, &opts);
    let (w, h) = (cfg.k.width, cfg.k.height);
    let gt = instances
        .iter()
        .zip(&full)
        .zip(&placed)
        .map(|((inst, fm), (p, _))| {
            let visib = Mask {
                width: w,
                height: h,
                data: out.instance.iter().map(|&id| id == inst.instance_id).collect(),
            };
            let n_visib = visib.count() as u64;
            let n_valid =
                fm.mask.data.iter().zip(&out.depth.data).filter(|(m, z)| **m && **z > 0.0).count()
                    as u64;
            let none = [-1; 4];
            let info = GtInfo {
                bbox_obj: if n_visib > 0 { fm.bbox.unwrap_or(none) } else { none },
                bbox_visib: bop_bbox(&visib).unwrap_or(none),
                px_count_all: fm.px_count_all,
                px_count_valid: n_valid,
                px_count_visib: n_visib,
                visib_fract: if fm.px_count_all > 0 {
                    n_visib as f64 / fm.px_count_all as f64
                } else {
                    0.0
                },
            };
            (GtEntry { obj_id: p.obj_id, pose: inst.pose }, info, visib, fm.mask.clone())
        })
        .collect();
    if cfg.depth_noise_std_m > 0.0 {
        let mut rng = rng_for(cfg.seed, TAG_VIEW, scene as u64, view as u64 ^ (1 << 63));
        if let Ok(noise) = Normal::new(0.0f64, cfg.depth_noise_std_m) {
            for z in out.depth.data.iter_mut().filter(|z| **z > 0.0) {
                let zn = *z as f64 + noise.sample(&mut rng);
                // Keep valid pixels valid.
                *z = zn.max(1e-4) as f32;
            }
        }
    }
    SynthFrame { rgb: out.rgb, depth: out.depth, gt }
}

/// Generates `cfg.n_scenes × cfg.views_per_scene` frames into
/// `out_split_dir/{scene:06}` (BOP layout, scene ids 0.., image ids 0..), rayon-parallel
/// over scenes. Deterministic for a seed; resumable: frames the scene writer already
/// has are skipped, and the scene JSON files are rewritten after every written frame,
/// so an interrupted run loses at most the frames in flight. `progress(done, total)`
/// is called after each frame (from worker threads).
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
    let per_scene: Vec<Result<GenStats, SynthError>> = (0..cfg.n_scenes)
        .into_par_iter()
        .map(|s| {
            let scene = s as u32;
            let mut writer = BopSceneWriter::create(out_split_dir, scene, cfg.depth_scale)?;
            let mut stats = GenStats::default();
            let mut layout = None;
            for view in 0..cfg.views_per_scene as u32 {
                if writer.has_frame(view) {
                    stats.frames_skipped += 1;
                } else {
                    let layout = layout.get_or_insert_with(|| sample_layout(cfg, models, scene));
                    let frame = render_view(cfg, models, layout, scene, view);
                    writer.write_frame(view, &frame.rgb, &frame.depth, &cfg.k, &frame.gt)?;
                    writer.finish()?;
                    stats.frames_written += 1;
                    stats.instances_written += frame.gt.len();
                }
                progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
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

/// Writes the dataset-level files: `root/camera.json` (intrinsics and depth_scale)
/// and `root/models/` (`obj_%06d.ply` in mm + `models_info.json`).
pub fn write_dataset_root(
    root: &Path,
    cfg: &SynthConfig,
    models: &[ObjectModel],
) -> Result<(), SynthError> {
    cfg.validate()?;
    let cam = CameraJson {
        fx: cfg.k.fx,
        fy: cfg.k.fy,
        cx: cfg.k.cx,
        cy: cfg.k.cy,
        width: cfg.k.width,
        height: cfg.k.height,
        depth_scale: cfg.depth_scale,
    };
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
        let mut out = Vec::new();
        let mut stack = vec![dir.to_path_buf()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    let md = std::fs::metadata(&p).unwrap();
                    let bytes = std::fs::read(&p).unwrap();
                    out.push((p, md.modified().unwrap(), bytes));
                }
            }
        }
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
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
}
