//! Commands that make or inspect data: `objects`, `synth`, `keypoints`, `dataset check`,
//! `dataset depth-stats`.

use super::*;
use anyhow::{bail, Context, Result};
use clap::Args;
use dkspose::ObjectSet;
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub(crate) struct KeypointsArgs {
    /// BOP models directory (models_info.json + obj_XXXXXX.ply in mm).
    #[arg(long, conflicts_with = "obj_models", required_unless_present = "obj_models")]
    bop_models: Option<PathBuf>,
    /// Directory of <name>.obj or <name>/textured.obj meshes.
    #[arg(long)]
    obj_models: Option<PathBuf>,
    /// Metres per OBJ unit (1 for metre meshes, 0.001 for mm).
    #[arg(long, default_value_t = 1.0)]
    obj_scale: f64,
    #[arg(long)]
    out: PathBuf,
    /// `fps` (farthest points over the surface) or `texture` (FFB6D's texture-aware
    /// variant: corners detected in rendered views, back-projected, then FPS; on
    /// meshes whose corners concentrate in one area it gives clustered points — check
    /// the output).
    #[arg(long, default_value = "fps")]
    method: String,
    #[arg(long, default_value_t = 8)]
    n: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Args, Debug)]
pub(crate) struct ObjectsArgs {
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    obj: ObjModelArgs,
    /// A BOP models directory (models_info.json + obj_XXXXXX.ply, mm, e.g. LM-O's
    /// models/) instead of OBJ meshes: ids and symmetries as in models_info.json,
    /// vertex colours kept, names `obj_XXXXXX`.
    #[arg(long, conflicts_with = "obj_models")]
    bop_models: Option<PathBuf>,
    /// Names (as in the OBJ directory, or `obj_XXXXXX` for BOP models) of objects
    /// evaluated as symmetric (ADD-S), comma-separated, e.g. 061_foam_brick.
    #[arg(long, value_delimiter = ',')]
    symmetric: Vec<String>,
    /// Seed of the surface sampling behind the farthest-point keypoints.
    #[arg(long, default_value_t = 0)]
    kp_seed: u64,
}

/// Textured OBJ meshes as objects (for `objects` and `synth`).
#[derive(Args, Debug)]
pub(crate) struct ObjModelArgs {
    /// A directory of OBJ meshes (`<name>/textured.obj` with its MTL and texture, as in
    /// YCB-Video's models/, or `<name>.obj`); `synth` renders them with their textures.
    #[arg(long)]
    obj_models: Option<PathBuf>,
    /// Length unit of the OBJ files in metres (1 = metres, 0.001 = millimetres).
    #[arg(long, default_value_t = 1.0)]
    obj_scale: f64,
    /// Object id = 1-based line of this class list (e.g. YCB-Video's classes.txt), so
    /// that ids match a dataset's class ids; default: 1.. in name order.
    #[arg(long, requires = "obj_models")]
    classes: Option<PathBuf>,
}

impl ObjModelArgs {
    /// The OBJ models with their ids, or `None` without `--obj-models`.
    fn load(&self) -> Result<Option<Vec<(String, rgbd_io::ObjectModel)>>> {
        let Some(dir) = &self.obj_models else { return Ok(None) };
        let mut ms = dks_synth::models::load_obj_models(dir, self.obj_scale)
            .with_context(|| format!("loading OBJ models from {}", dir.display()))?;
        if let Some(list) = &self.classes {
            let classes = rgbd_io::ycb::read_list_txt(list)
                .with_context(|| format!("reading class list {}", list.display()))?;
            dks_synth::models::assign_class_ids(&mut ms, &classes)
                .with_context(|| format!("ids from {}", list.display()))?;
        }
        Ok(Some(ms))
    }
}

#[derive(Args, Debug)]
pub(crate) struct SynthArgs {
    /// Objects directory (models/, keypoints/), e.g. data/objects.
    #[arg(
        long,
        required_unless_present_any = ["bop_models", "obj_models"],
        conflicts_with_all = ["bop_models", "obj_models"]
    )]
    objects: Option<PathBuf>,
    /// A BOP models directory (models_info.json + obj_XXXXXX.ply, mm) instead.
    #[arg(long, conflicts_with = "obj_models")]
    bop_models: Option<PathBuf>,
    #[command(flatten)]
    obj: ObjModelArgs,
    /// Randomisation preset: `plain` (upright objects, 0.45–0.75 m, no sensor model: the
    /// demo's) or `ycbv` (YCB-Video-like: 0.6–1.25 m, 10–85° elevation, ±25° roll,
    /// physics, 4 distractors, light strength and specular highlights, mixed table
    /// patterns, the structured-light sensor model). The options below override it.
    #[arg(long, default_value = "plain", value_parser = ["plain", "ycbv"])]
    preset: String,
    /// Sensor model: `off` or `structured-light` (Kinect/Xtion-like); default: the
    /// preset's.
    #[arg(long, value_parser = ["off", "structured-light"])]
    sensor: Option<String>,
    /// Camera distance range to the clutter, metres: MIN,MAX.
    #[arg(long, value_delimiter = ',', num_args = 2)]
    cam_distance: Option<Vec<f64>>,
    /// Camera elevation range above the table, degrees: MIN,MAX (0 < MIN ≤ MAX < 90).
    #[arg(long, value_delimiter = ',', num_args = 2)]
    cam_elevation: Option<Vec<f64>>,
    /// In-plane camera rotation, uniform in ±DEG.
    #[arg(long)]
    cam_roll: Option<f64>,
    /// Camera intrinsics to render with: a camera.json (BOP's or dkspose's: fx, fy, cx,
    /// cy, width, height), scaled to --width × --height, which must keep its aspect
    /// ratio; e.g. LM-O's camera.json for LM-O-like renders. Default: YCB-Video's
    /// camera 1, scaled.
    #[arg(long)]
    camera: Option<PathBuf>,
    /// A directory of images tiled as table textures (instead of procedural patterns).
    #[arg(long)]
    table_images: Option<PathBuf>,
    /// Procedural table patterns: `checker` (random-colour checkers) or `mixed`
    /// (checker, plain, value noise or wood-like grain per scene, near-black to
    /// near-white); default: the preset's (`plain`: checker, `ycbv`: mixed).
    #[arg(long, value_parser = ["checker", "mixed"])]
    table_patterns: Option<String>,
    /// A directory of images (PNG/JPEG, e.g. photos of your robot's workspace without
    /// the objects) pasted behind the rendered objects: every pixel that shows no
    /// object or distractor takes a random crop of one of them (FFB6D's trick for its
    /// synthetic frames). Depth stays the rendered table's.
    #[arg(long)]
    backgrounds: Option<PathBuf>,
    /// Drop the objects with rigid-body physics (rapier3d) instead of upright placement.
    #[arg(long)]
    physics: bool,
    /// Maximum copies of one model per scene.
    #[arg(long, default_value_t = 1)]
    instances: usize,
    /// Random distractor primitives per scene (occlude, no ground truth; at most 64);
    /// default: the preset's (0 or 4).
    #[arg(long)]
    distractors: Option<usize>,
    /// Dataset root to write (camera.json, models/, <split>/).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value = "train")]
    split: String,
    #[arg(long, default_value_t = 10)]
    scenes: usize,
    #[arg(long, default_value_t = 4)]
    views: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Image width in pixels (the camera is the YCB-Video one, scaled).
    #[arg(long, default_value_t = 160)]
    width: usize,
    #[arg(long, default_value_t = 120)]
    height: usize,
    #[arg(long, default_value_t = 3)]
    min_objects: usize,
    #[arg(long, default_value_t = 6)]
    max_objects: usize,
}

pub(crate) fn cmd_objects(a: &ObjectsArgs) -> Result<()> {
    let out = &a.out;
    let bop = match &a.bop_models {
        Some(dir) => Some(
            dks_synth::models::load_bop_models(dir)
                .with_context(|| format!("loading BOP models from {}", dir.display()))?
                .into_iter()
                .map(|m| (format!("obj_{:06}", m.obj_id), m))
                .collect(),
        ),
        None => None,
    };
    let Some(models) = bop.or(a.obj.load()?) else {
        if !a.symmetric.is_empty() {
            bail!("--symmetric applies to --obj-models; the built-in objects set their own");
        }
        let objs = dks_synth::objects::write_builtin_objects(out)
            .with_context(|| format!("writing the built-in objects to {}", out.display()))?;
        println!("objects: wrote {} objects to {}", objs.len(), out.display());
        return Ok(());
    };
    if let Some(s) = a.symmetric.iter().find(|s| !models.iter().any(|(n, _)| n == *s)) {
        bail!("--symmetric: no model named '{s}'");
    }
    let named: Vec<dks_synth::objects::NamedModel> = models
        .into_iter()
        .map(|(name, model)| dks_synth::objects::NamedModel {
            symmetric: a.symmetric.contains(&name),
            name,
            model,
        })
        .collect();
    dks_synth::objects::write_objects_dir(out, &named, a.kp_seed)
        .with_context(|| format!("writing objects to {}", out.display()))?;
    // Reading it back checks the directory the way train/eval/predict will.
    let set = ObjectSet::load(out).with_context(|| format!("reading back {}", out.display()))?;
    for e in &set.entries {
        println!(
            "objects: {:>3} {:<24} diameter {:.3} m{}",
            e.obj_id,
            e.name,
            e.info.diameter,
            if e.symmetric { " (symmetric)" } else { "" }
        );
    }
    println!("objects: wrote {} objects to {}", set.entries.len(), out.display());
    Ok(())
}

/// The synthesis settings of `synth`'s options (preset, then the explicit options).
pub(crate) fn synth_config(a: &SynthArgs) -> Result<dks_synth::scene::SynthConfig> {
    use dks_synth::scene::SynthConfig;
    let base = SynthConfig::default();
    let cam = match &a.camera {
        Some(p) => rgbd_io::read_camera_json(p)
            .with_context(|| format!("reading camera {}", p.display()))?
            .intrinsics(),
        None => base.k,
    };
    let s = a.width as f64 / cam.width as f64;
    if ((cam.height as f64 * s) - a.height as f64).abs() > 1.0 {
        bail!(
            "--width {} --height {}: not the aspect ratio of the camera ({}×{}); scale both alike",
            a.width,
            a.height,
            cam.width,
            cam.height
        );
    }
    let k = cam.scaled(s);
    let base = if a.preset == "ycbv" { base.ycbv_like() } else { base };
    let mut cfg = SynthConfig {
        width: a.width,
        height: a.height,
        k: dks_geom::Intrinsics { width: a.width, height: a.height, ..k },
        n_scenes: a.scenes,
        views_per_scene: a.views,
        objects_per_scene: (a.min_objects, a.max_objects.max(a.min_objects)),
        seed: a.seed,
        instances_per_object: a.instances.max(1),
        ..base
    };
    if a.physics && cfg.physics.is_none() {
        cfg.physics = Some(dks_synth::physics::DropConfig::default());
    }
    if let Some(d) = a.distractors {
        cfg.distractors = d;
    }
    match a.sensor.as_deref() {
        Some("off") => cfg.sensor = Default::default(),
        Some(_) => cfg.sensor = dks_synth::sensor::SensorConfig::structured_light(),
        None => {}
    }
    if let Some(d) = &a.cam_distance {
        cfg.cam_distance = (d[0], d[1]);
    }
    if let Some(e) = &a.cam_elevation {
        cfg.cam_elevation_deg = (e[0], e[1]);
    }
    if let Some(r) = a.cam_roll {
        cfg.cam_roll_deg = r;
    }
    match a.table_patterns.as_deref() {
        Some("checker") => cfg.table_patterns = dks_synth::scene::TablePatterns::Checker,
        Some(_) => cfg.table_patterns = dks_synth::scene::TablePatterns::Mixed,
        None => {}
    }
    if let Some(dir) = &a.table_images {
        cfg.table_images = dks_synth::scene::ImageList::load_dir(dir)
            .with_context(|| format!("loading table images from {}", dir.display()))?;
    }
    if let Some(dir) = &a.backgrounds {
        cfg.backgrounds = dks_synth::scene::ImageList::load_dir(dir)
            .with_context(|| format!("loading background images from {}", dir.display()))?;
        if cfg.backgrounds.0.is_empty() {
            bail!("--backgrounds {}: no .png/.jpg/.jpeg images there", dir.display());
        }
    }
    cfg.validate().context("synth options")?;
    Ok(cfg)
}

pub(crate) fn cmd_synth(a: &SynthArgs) -> Result<()> {
    let models = match (&a.objects, &a.bop_models, a.obj.load()?) {
        (Some(dir), _, _) => ObjectSet::load(dir)
            .with_context(|| format!("loading objects from {}", dir.display()))?
            .models(),
        (None, Some(dir), _) => dks_synth::models::load_bop_models(dir)
            .with_context(|| format!("loading BOP models from {}", dir.display()))?,
        (None, None, Some(ms)) => ms.into_iter().map(|(_, m)| m).collect(),
        (None, None, None) => bail!("give --objects, --bop-models or --obj-models"),
    };
    let cfg = synth_config(a)?;
    dks_synth::scene::write_dataset_root(&a.out, &cfg, &models)
        .with_context(|| format!("writing dataset root {}", a.out.display()))?;
    let total = a.scenes * a.views;
    let b = bar(total, "synth", false);
    let split_dir = a.out.join(&a.split);
    let stats = dks_synth::scene::generate_dataset(&cfg, &models, &split_dir, &|done, _| {
        b.set_position(done as u64)
    })
    .with_context(|| format!("generating {}", split_dir.display()))?;
    b.finish_and_clear();
    println!("synth: {} → {:?}", split_dir.display(), stats);
    Ok(())
}

pub(crate) fn cmd_depth_stats(
    root: &Path,
    split: &str,
    list: Option<&str>,
    max_frames: Option<usize>,
    label: &str,
    out: Option<&Path>,
) -> Result<()> {
    let ds: Box<dyn rgbd_io::RgbdDataset> = match list {
        Some(l) => Box::new(
            rgbd_io::YcbDataset::open(root)
                .and_then(|d| d.with_list(l))
                .with_context(|| format!("opening YCB-Video {} with list {l}", root.display()))?,
        ),
        None => rgbd_io::open_dataset(root)
            .with_context(|| format!("opening dataset {}", root.display()))?,
    };
    let mut ids: Vec<_> = ds.frame_ids()?.into_iter().filter(|f| f.split == split).collect();
    if let Some(m) = max_frames {
        ids.truncate(m);
    }
    if ids.is_empty() {
        bail!("{}: split '{split}' has no frames", root.display());
    }
    let mut meshes = std::collections::HashMap::new();
    let mut acc = dkspose_app::depth_stats::DepthStatsAcc::default();
    let (mut skipped, mut unreadable) = (0, Vec::new());
    for id in &ids {
        // Sparse copies of datasets (a few images of a scene) list more frames in their
        // GT than they hold: count and name those, use the rest.
        let frame = match ds.load_frame(id) {
            Ok(f) => f,
            Err(e) => {
                unreadable.push(e.to_string());
                continue;
            }
        };
        for g in &frame.gt {
            if meshes.contains_key(&g.obj_id) {
                continue;
            }
            // YCB-Video's points.xyz has no faces: use the class's textured.obj.
            let textured = root
                .join("models")
                .join(
                    ds.model_path(g.obj_id)
                        .parent()
                        .and_then(|p| p.file_name())
                        .unwrap_or_default(),
                )
                .join("textured.obj");
            let mesh = if textured.is_file() {
                Some(rgbd_io::obj::read_obj(&textured, 1.0)?)
            } else {
                ds.model(g.obj_id).ok().filter(|m| !m.faces.is_empty())
            };
            if let Some(m) = mesh {
                meshes.insert(g.obj_id, m);
            }
        }
        if !acc.add(&frame, &meshes) {
            skipped += 1;
        }
    }
    let st = acc.finish();
    println!("{}", dkspose_app::depth_stats::DepthStats::markdown_header());
    println!("{}", st.markdown_row(label));
    if skipped > 0 {
        println!("depth-stats: {skipped} frames skipped (an object without a triangle mesh)");
    }
    if !unreadable.is_empty() {
        println!(
            "depth-stats: {} of {} frames unreadable, skipped (first: {})",
            unreadable.len(),
            ids.len(),
            unreadable[0]
        );
    }
    if st.frames == 0 {
        bail!("{}: no frame could be measured", root.display());
    }
    if let Some(p) = out {
        let json = serde_json::to_vec_pretty(&st).context("serialising the statistics")?;
        rgbd_io::atomic_write(p, &json)?;
    }
    Ok(())
}

pub(crate) fn cmd_keypoints(a: &KeypointsArgs) -> Result<()> {
    let models: Vec<(String, rgbd_io::ObjectModel)> = if let Some(dir) = &a.bop_models {
        dks_synth::models::load_bop_models(dir)
            .with_context(|| format!("loading BOP models from {}", dir.display()))?
            .into_iter()
            .map(|m| (format!("obj_{:06}", m.obj_id), m))
            .collect()
    } else if let Some(dir) = &a.obj_models {
        dks_synth::models::load_obj_models(dir, a.obj_scale)
            .with_context(|| format!("loading OBJ models from {}", dir.display()))?
    } else {
        bail!("give --bop-models or --obj-models");
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let b = bar(models.len(), "keypoints", false);
    for (name, m) in &models {
        let kps = match a.method.as_str() {
            "fps" => dks_synth::keypoints::surface_fps_keypoints(&m.mesh, a.n, a.seed),
            "texture" if m.mesh.faces.is_empty() => bail!(
                "model {name}: a point cloud (no faces) has no rendered views for texture \
                 keypoints; use --method fps"
            ),
            "texture" => dks_synth::keypoints::texture_keypoints(&m.mesh, a.n, a.seed),
            other => bail!("unknown --method {other:?} (fps or texture)"),
        };
        if kps.len() < a.n {
            bail!(
                "model {name}: only {} keypoints from {} points; need {}",
                kps.len(),
                m.mesh.vertices.len(),
                a.n
            );
        }
        dks_synth::keypoints::write_ffb6d_keypoint_files(&a.out, name, &m.mesh, &kps)
            .with_context(|| format!("writing keypoint files of {name}"))?;
        b.inc(1);
    }
    b.finish_and_clear();
    println!("keypoints: {} objects ({}) → {}", models.len(), a.method, a.out.display());
    Ok(())
}

pub(crate) fn cmd_dataset_check(root: &Path, max_frames: Option<usize>) -> Result<()> {
    let opts = rgbd_io::CheckOptions { max_frames };
    let report = rgbd_io::check_dataset_with(root, &opts)
        .with_context(|| format!("checking dataset {}", root.display()))?;
    println!("{report}");
    if !report.is_ok() {
        bail!("{}: {} problem(s) found", root.display(), report.problems.len());
    }
    Ok(())
}
