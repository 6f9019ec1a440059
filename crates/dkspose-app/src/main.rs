//! The `dkspose` command line: built-in objects, synthetic datasets, training,
//! evaluation and prediction. Heavy work: run from a release build (`cargo xtask ...`).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use dkspose::prep::PrepConfig;
use dkspose::{ObjectSet, Predictor, PredictorConfig};
use dkspose_app::eval::{evaluate, EvalConfig, Source};
use dkspose_app::overlay;
use dkspose_app::train::{train, TrainOptions};
use fusion_net::DksConfig;
use hough_vote::VoteConfig;
use rgbd_io::BopDataset;

mod cli_ffb6d;

/// mimalloc rather than glibc's malloc: glibc's per-thread arenas return the rayon
/// workers' freed memory to the kernel between frames, and re-faulting it costs the
/// two-thread FFB6D preprocessing about a fifth of its time (docs/results.md, "Why
/// the binary uses mimalloc").
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser, Debug)]
#[command(name = "dkspose", version, about = "DKS-Net 6DoF pose estimation from RGB-D images")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Write an objects directory (PLY in mm, models_info.json, keypoints, objects.json):
    /// the built-in procedural objects, or your own OBJ meshes with `--obj-models`.
    Objects(ObjectsArgs),
    /// Render a synthetic BOP dataset split from an objects directory.
    Synth(SynthArgs),
    /// Train the small network on a BOP split.
    Train(TrainArgs),
    /// Train the full FFB6D / DKS-Net network (`--preset tiny|paper`) on a BOP split:
    /// Adam + CyclicLR, DKS weights, validation split, checkpoints, log and loss curve.
    TrainFfb6d(cli_ffb6d::Ffb6dTrainArgs),
    /// Evaluate a checkpoint (or ground-truth offsets) on a BOP split.
    Eval(EvalArgs),
    /// Estimate poses in one RGB-D frame (files) or in the frames of a BOP scene, and
    /// write them as a BOP results CSV.
    Predict(PredictArgs),
    /// Write FFB6D-format keypoint files (<name>_8_kps.txt, _corners, _center, _radius)
    /// for every mesh of a BOP models directory or a directory of OBJ files.
    Keypoints(KeypointsArgs),
    /// List the shipped models (data/models/, or $DKSPOSE_MODELS) and their objects;
    /// `models pack` makes a shipped model from a training run.
    Models {
        #[command(subcommand)]
        cmd: Option<ModelsCmd>,
    },
    /// Dataset tools.
    Dataset {
        #[command(subcommand)]
        cmd: DatasetCmd,
    },
}

#[derive(Subcommand, Debug)]
enum DatasetCmd {
    /// Validate a dataset (BOP, YCB-Video or LineMOD layout, detected) and list every
    /// problem found; exits with 1 when there is any.
    Check {
        root: PathBuf,
        /// Check at most this many frames (all when absent).
        #[arg(long)]
        max_frames: Option<usize>,
    },
    /// Depth-sensor statistics against the GT (holes at object outlines and inside,
    /// measured − rendered depth, background plane noise), e.g. to compare a sensor
    /// model's renders with a real camera's frames. Needs triangle meshes: BOP models,
    /// or YCB-Video's textured.obj (frames with an object without one are skipped).
    DepthStats {
        root: PathBuf,
        /// Split: BOP split name, YCB-Video `data` / `data_syn`, LineMOD `data`.
        #[arg(long, default_value = "test")]
        split: String,
        /// YCB-Video: only the frames of this list (relative to the root).
        #[arg(long)]
        list: Option<String>,
        #[arg(long)]
        max_frames: Option<usize>,
        /// Label of the markdown row.
        #[arg(long, default_value = "data")]
        label: String,
        /// Write the statistics as JSON here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Args, Debug)]
struct KeypointsArgs {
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
struct PredictArgs {
    /// A shipped model (`dkspose models` lists them: a name under data/models/, or a
    /// model directory holding model.safetensors and objects/).
    #[arg(long, required_unless_present = "checkpoint", conflicts_with = "checkpoint")]
    model: Option<String>,
    /// Checkpoint written by `dkspose train` (model.safetensors).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Objects directory; default: the `objects/` stored beside the checkpoint.
    #[arg(long)]
    objects: Option<PathBuf>,
    /// The objects' meshes, for a model shipped without them (`ycbv-synth`): a
    /// directory of `<name>/textured.obj` (e.g. YCB-Video's `models/`) or `<name>.obj`.
    #[arg(long)]
    meshes: Option<PathBuf>,
    /// RGB image (PNG/JPEG); with --depth and --camera.
    #[arg(long, requires_all = ["depth", "camera"], conflicts_with = "dataset")]
    rgb: Option<PathBuf>,
    /// Depth PNG (uint16); value × depth_scale of --camera = millimetres.
    #[arg(long)]
    depth: Option<PathBuf>,
    /// BOP camera JSON (fx, fy, cx, cy, width, height, depth_scale).
    #[arg(long)]
    camera: Option<PathBuf>,
    /// A BOP dataset root instead of single files; with --scene.
    #[arg(long, requires = "scene")]
    dataset: Option<PathBuf>,
    #[arg(long, default_value = "test")]
    split: String,
    #[arg(long)]
    scene: Option<u32>,
    /// One image of the scene (all when absent).
    #[arg(long)]
    image: Option<u32>,
    /// BOP results CSV to write (scene_id,im_id,obj_id,score,R,t,time; t in mm).
    #[arg(long)]
    out: PathBuf,
    /// Overlay picture of the (first) frame's estimates.
    #[arg(long)]
    overlay: Option<PathBuf>,
    /// Several instances per class (up to this many).
    #[arg(long, default_value_t = 1)]
    max_instances: usize,
    /// Fit with RANSAC over the keypoint correspondences instead of least squares.
    #[arg(long)]
    ransac: bool,
    /// Vote with every point, not only predicted foreground (FBP off).
    #[arg(long)]
    no_fbp: bool,
    /// Refine every pose by point-to-plane ICP against the frame's depth.
    #[arg(long)]
    icp: bool,
    #[arg(long, default_value_t = 1024)]
    points: usize,
}

#[derive(Subcommand, Debug)]
enum ModelsCmd {
    /// List the shipped models (the default).
    List,
    /// Package a `dkspose train` run as a shipped model directory: model.safetensors,
    /// a compact objects/ (geometry and keypoints, no textures) and manifest.json
    /// (training configuration and steps, data description, commit, sha256, the
    /// evaluations given).
    Pack {
        /// The run directory (model.safetensors, train_config.json, objects/).
        #[arg(long)]
        run: PathBuf,
        /// Model directory to write, e.g. data/models/ycbv-synth.
        #[arg(long)]
        out: PathBuf,
        /// One line on what the model is for.
        #[arg(long)]
        description: String,
        /// How the training data was made (the commands), for the manifest.
        #[arg(long)]
        data: String,
        /// An evaluation to record: LABEL=EVAL_DIR (the --out of `dkspose eval`).
        #[arg(long)]
        eval: Vec<String>,
        /// Ship no meshes (when their licence is not yours): users then give their copy
        /// with `--meshes` to predict / eval.
        #[arg(long)]
        no_meshes: bool,
    },
}

#[derive(Args, Debug)]
struct ObjectsArgs {
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    obj: ObjModelArgs,
    /// Names (as in the OBJ directory) of objects evaluated as symmetric (ADD-S),
    /// comma-separated, e.g. 061_foam_brick.
    #[arg(long, value_delimiter = ',')]
    symmetric: Vec<String>,
    /// Seed of the surface sampling behind the farthest-point keypoints.
    #[arg(long, default_value_t = 0)]
    kp_seed: u64,
}

/// Textured OBJ meshes as objects (for `objects` and `synth`).
#[derive(Args, Debug)]
struct ObjModelArgs {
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
struct SynthArgs {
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
    /// physics, 4 distractors, light strength and specular highlights, the
    /// structured-light sensor model). The options below override it.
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
    /// A directory of images tiled as table textures (instead of procedural checkers).
    #[arg(long)]
    table_images: Option<PathBuf>,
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

#[derive(Args, Debug)]
struct TrainArgs {
    #[arg(long)]
    dataset: PathBuf,
    #[arg(long)]
    objects: PathBuf,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value = "train")]
    split: String,
    #[arg(long, default_value_t = 2000)]
    steps: usize,
    /// Wall-clock budget in minutes (0 = none).
    #[arg(long, default_value_t = 0.0)]
    minutes: f64,
    #[arg(long, default_value_t = 4)]
    batch: usize,
    #[arg(long, default_value_t = 2e-3)]
    lr: f64,
    #[arg(long, default_value_t = 1e-4)]
    weight_decay: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// DKS: number of selected keypoints (paper: 25).
    #[arg(long, default_value_t = 25)]
    dks_k: usize,
    /// Train without DKS weights (FFB6D-style: 1 on foreground, 0 on background).
    #[arg(long)]
    no_dks: bool,
    /// The paper's FPS8 baseline (Table 4) instead of DKS: the point nearest each mesh
    /// keypoint weighs 2, other foreground 1, background 0.
    #[arg(long, conflicts_with = "no_dks")]
    fps8: bool,
    /// Points sampled per frame.
    #[arg(long, default_value_t = 1024)]
    points: usize,
    #[arg(long, default_value_t = 200)]
    ckpt_every: usize,
    /// Continue from the run directory's last checkpoint.
    #[arg(long)]
    resume: bool,
    #[arg(long)]
    max_frames: Option<usize>,
    /// Train-time augmentation: `basic` (colour gain/offset) or `strong` (plus colour,
    /// blur, noise, grey, random erasing and depth-sensor noise; for real frames).
    #[arg(long, default_value = "basic")]
    augment: dkspose_app::train::Augment,
    /// Network size: `tiny` (153 k parameters) or `base` (wider, 4 stages).
    #[arg(long, default_value = "tiny", value_parser = ["tiny", "base"])]
    net: String,
    #[arg(long)]
    quiet: bool,
}

#[derive(Args, Debug)]
struct EvalArgs {
    /// Dataset root: BOP, YCB-Video (native) or LineMOD (preprocessed) layout.
    #[arg(long)]
    dataset: PathBuf,
    /// Objects directory (models/, keypoints/, objects.json), e.g. data/objects.
    #[arg(long, required_unless_present = "ycb_keypoints", conflicts_with = "ycb_keypoints")]
    objects: Option<PathBuf>,
    /// The meshes of a model shipped without them (`<name>/textured.obj`, e.g.
    /// YCB-Video's models/), for `--icp`; without it ICP uses the dataset's models.
    #[arg(long)]
    meshes: Option<PathBuf>,
    /// YCB-Video: build the object set from the dataset's points.xyz and FFB6D's
    /// keypoint files (<class>_8_kps.txt, <class>_corners.txt) in this directory.
    #[arg(long)]
    ycb_keypoints: Option<PathBuf>,
    /// YCB-Video: evaluate only the frames of this list (relative to the dataset
    /// root), e.g. image_sets/keyframe.txt (the 2,949 test keyframes).
    #[arg(long)]
    list: Option<String>,
    /// BOP split (test, train_pbr, …); YCB-Video `data` or `data_syn`; LineMOD `data`.
    #[arg(long, default_value = "test")]
    split: String,
    /// Checkpoint written by `dkspose train` (model.safetensors).
    #[arg(long, required_unless_present_any = ["gt_sanity", "results"])]
    checkpoint: Option<PathBuf>,
    /// Evaluate a BOP results CSV (scene_id,im_id,obj_id,score,R,t,time) of any method.
    #[arg(long, conflicts_with_all = ["gt_sanity", "checkpoint"])]
    results: Option<PathBuf>,
    /// Several instances per class (up to this many) when evaluating a checkpoint.
    #[arg(long, default_value_t = 1)]
    max_instances: usize,
    /// Feed ground-truth segmentation and offsets into voting + fitting instead of the network.
    #[arg(long)]
    gt_sanity: bool,
    /// Vote without FBP: predicted-background points join every class's voting set
    /// (the paper's Table 3 "w/o FBP").
    #[arg(long)]
    no_fbp: bool,
    /// Refine every pose by point-to-plane ICP against the frame's depth.
    #[arg(long)]
    icp: bool,
    /// Skip BOP's VSD (two model renders per estimate); AR is then the mean of AR_MSSD
    /// and AR_MSPD only.
    #[arg(long)]
    no_vsd: bool,
    /// Directory for eval.json, eval.md and overlay PNGs.
    #[arg(long)]
    out: PathBuf,
    /// Number of overlay pictures to write.
    #[arg(long, default_value_t = 4)]
    overlays: usize,
    #[arg(long, default_value_t = 1024)]
    points: usize,
    #[arg(long)]
    max_frames: Option<usize>,
    #[arg(long, default_value_t = 0.1)]
    min_visib_fract: f64,
    #[arg(long)]
    quiet: bool,
}

/// Overlays of small frames are enlarged to about 640 px wide; larger frames keep their
/// own resolution.
fn overlay_scale(rgb: &dks_geom::Rgb8) -> usize {
    (640 / rgb.width.max(1)).clamp(1, 4)
}

fn bar(n: usize, what: &str, quiet: bool) -> indicatif::ProgressBar {
    let b = if quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(n as u64)
    };
    b.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{what} [{{elapsed_precise}}] {{bar:30}} {{pos}}/{{len}} {{per_sec}} eta {{eta}}"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    b
}

fn cmd_objects(a: &ObjectsArgs) -> Result<()> {
    let out = &a.out;
    let Some(models) = a.obj.load()? else {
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
fn synth_config(a: &SynthArgs) -> Result<dks_synth::scene::SynthConfig> {
    use dks_synth::scene::SynthConfig;
    let base = SynthConfig::default();
    let k = base.k.scaled(a.width as f64 / base.width as f64);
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
    if let Some(dir) = &a.table_images {
        cfg.table_images = dks_synth::scene::ImageList::load_dir(dir)
            .with_context(|| format!("loading table images from {}", dir.display()))?;
    }
    cfg.validate().context("synth options")?;
    Ok(cfg)
}

fn cmd_synth(a: &SynthArgs) -> Result<()> {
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

fn cmd_train(a: &TrainArgs) -> Result<()> {
    let prep = PrepConfig { n_points: a.points, ..PrepConfig::tiny() };
    let opts = TrainOptions {
        dataset: a.dataset.clone(),
        split: a.split.clone(),
        objects_dir: a.objects.clone(),
        out_dir: a.out.clone(),
        steps: a.steps,
        max_minutes: a.minutes,
        batch: a.batch,
        lr: a.lr,
        weight_decay: a.weight_decay,
        seed: a.seed,
        dks: (!a.no_dks && !a.fps8).then_some(DksConfig { k: a.dks_k, ..DksConfig::default() }),
        fps8: a.fps8,
        ckpt_every: a.ckpt_every,
        prep,
        net: (a.net == "base")
            .then(|| {
                let objects = ObjectSet::load(&a.objects)
                    .with_context(|| format!("loading objects from {}", a.objects.display()))?;
                let mut n = fusion_net::compact::NetConfig::base(objects.n_classes());
                n.n_kps = objects.n_kps();
                n.knn_k = prep.knn_k;
                anyhow::Ok(n)
            })
            .transpose()?,
        resume: a.resume,
        progress: !a.quiet,
        max_frames: a.max_frames,
        augment: a.augment,
    };
    let s = train(&opts).with_context(|| format!("training into {}", a.out.display()))?;
    println!(
        "train: {} steps in {:.0} s on {} frames, final loss {:.4}, {} parameters → {}",
        s.steps,
        s.elapsed_s,
        s.n_frames,
        s.final_loss,
        s.n_params,
        s.checkpoint.display()
    );
    Ok(())
}

fn cmd_eval(a: &EvalArgs) -> Result<()> {
    let open_ycb = || -> Result<rgbd_io::YcbDataset> {
        let ds = rgbd_io::YcbDataset::open(&a.dataset)
            .with_context(|| format!("opening YCB-Video dataset {}", a.dataset.display()))?;
        Ok(match &a.list {
            Some(l) => ds.with_list(l).with_context(|| format!("reading frame list {l}"))?,
            None => ds,
        })
    };
    let mut objects = match (&a.objects, &a.ycb_keypoints) {
        (Some(dir), _) => ObjectSet::load(dir)
            .with_context(|| format!("loading objects from {}", dir.display()))?,
        (None, Some(kp)) => ObjectSet::from_ycb(&open_ycb()?, kp).with_context(|| {
            format!("building YCB-Video objects with keypoints from {}", kp.display())
        })?,
        (None, None) => bail!("give --objects or --ycb-keypoints"),
    };
    let ds: Box<dyn rgbd_io::RgbdDataset> = if a.list.is_some() || a.ycb_keypoints.is_some() {
        Box::new(open_ycb()?)
    } else {
        rgbd_io::open_dataset(&a.dataset)
            .with_context(|| format!("opening dataset {}", a.dataset.display()))?
    };
    if ds.name() == "linemod" {
        let changed = objects.apply_linemod_symmetries();
        if !changed.is_empty() {
            println!("eval: LineMOD protocol: objects {changed:?} (eggbox, glue) use ADD-S");
        }
    }
    let prep = PrepConfig { n_points: a.points, ..PrepConfig::tiny() };
    let vote = VoteConfig {
        max_instances: a.max_instances.max(1),
        fbp: !a.no_fbp,
        ..VoteConfig::default()
    };
    let predictor;
    let results;
    let source = if let Some(csv) = &a.results {
        let rows = rgbd_io::read_results_csv(csv)?;
        dkspose_app::eval::check_results(csv, &rows, &ds.frame_ids()?, &a.split, &objects)?;
        results = dkspose_app::eval::results_by_frame(&rows);
        Source::Results(&results)
    } else if a.gt_sanity {
        Source::GtSanity { prep, vote, seed: 0 }
    } else {
        let Some(ck) = &a.checkpoint else { bail!("--checkpoint is required without --gt-sanity") };
        // A checkpoint with its own object set (a run or shipped model) predicts those
        // objects: score them by id against the dataset's, skip the dataset's others.
        let model_objects = match dkspose::objects::objects_beside(ck) {
            Some(dir) if a.objects.as_deref() != Some(dir.as_path()) => {
                // The dataset's models score the poses; the model's own meshes (or those
                // of --meshes, for a model shipped without them) serve ICP, else the
                // dataset's models do.
                let how = match &a.meshes {
                    Some(m) => dkspose::objects::Meshes::From(m),
                    None => dkspose::objects::Meshes::NotNeeded,
                };
                let m = ObjectSet::load_with(&dir, how)
                    .with_context(|| format!("loading the model's objects {}", dir.display()))?;
                objects = objects.restrict_to(&m).context("matching objects by id")?;
                println!(
                    "eval: the model predicts {} objects ({}); the dataset's others are skipped",
                    m.entries.len(),
                    dir.display()
                );
                if m.entries.iter().all(|e| !e.mesh.vertices.is_empty()) {
                    m
                } else {
                    objects.clone()
                }
            }
            _ => objects.clone(),
        };
        predictor = Predictor::new(
            ck,
            model_objects,
            PredictorConfig {
                prep,
                vote,
                refine: a.icp.then(Default::default),
                ..Default::default()
            },
        )
        .with_context(|| format!("loading checkpoint {}", ck.display()))?;
        Source::Network(&predictor)
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let cfg = EvalConfig {
        split: a.split.clone(),
        min_visib_fract: a.min_visib_fract,
        max_frames: a.max_frames,
        vsd: !a.no_vsd,
    };
    let mut b: Option<indicatif::ProgressBar> = None;
    let mut written = 0usize;
    let mut overlay_err: Option<anyhow::Error> = None;
    let report = evaluate(ds.as_ref(), &objects, &source, &cfg, |done, total, frame, est| {
        let bb = b.get_or_insert_with(|| bar(total, "eval", a.quiet));
        bb.set_position(done as u64);
        if written < a.overlays && frame.rgb.width > 0 {
            let gt: Vec<_> = frame.gt.iter().map(|g| (g.obj_id, g.pose)).collect();
            let img = overlay::draw_overlay(
                &frame.rgb,
                &frame.intrinsics,
                &objects,
                est,
                &gt,
                overlay_scale(&frame.rgb),
            );
            let p = a.out.join(format!("overlay_{:06}_{:06}.png", frame.scene_id, frame.im_id));
            if let Err(e) = rgbd_io::write_rgb_png(&p, &img) {
                overlay_err.get_or_insert(e.into());
            }
            written += 1;
        }
    })
    .with_context(|| format!("evaluating {} split '{}'", a.dataset.display(), a.split))?;
    if let Some(bb) = b {
        bb.finish_and_clear();
    }
    if let Some(e) = overlay_err {
        return Err(e.context("writing an overlay picture"));
    }
    let md = format!(
        "# Evaluation: {} ({}), split '{}'\n\n{} frames, {} instances. Mean time per frame: load {:.1} ms, preprocessing {:.1} ms, network {:.1} ms, pose {:.1} ms (median after the first frame: {:.1} ms in all).\n\n## YCB-Video protocol\n\n{}\n## LineMOD and BOP protocols\n\n{}\n![accuracy vs threshold](curves.png)\n",
        a.dataset.display(),
        report.mode,
        report.split,
        report.n_frames,
        report.n_instances,
        report.timings.load_ms,
        report.timings.prep_ms,
        report.timings.network_ms,
        report.timings.pose_ms,
        report.timings.median_total_ms,
        report.table.to_markdown(),
        report.recall.to_markdown()
    );
    let md = match &report.segmentation {
        Some(seg) => format!("{md}\n## Segmentation (Table 5)\n\n{}", seg.to_markdown()),
        None => md,
    };
    dkspose_app::eval::write_curves_png(&report, &objects, &a.out.join("curves.png"))
        .context("writing curves.png")?;
    println!("{md}");
    let json = serde_json::to_vec_pretty(&report).context("serialising the report")?;
    rgbd_io::atomic_write(&a.out.join("eval.json"), &json)?;
    rgbd_io::atomic_write(&a.out.join("eval.md"), md.as_bytes())?;
    let m = report.table.mean();
    println!(
        "eval: ADD-S AUC {:.2} ADD(S) AUC {:.2} ({} objects, {} test frames)",
        m.adds_auc,
        m.add_s_auc,
        report.table.rows().len(),
        report.n_frames
    );
    Ok(())
}

/// Where shipped models live: `$DKSPOSE_MODELS`, else `data/models` of the current
/// directory.
fn models_root() -> PathBuf {
    std::env::var_os("DKSPOSE_MODELS").map_or_else(|| PathBuf::from("data/models"), PathBuf::from)
}

/// The checkpoint of `--model NAME|DIR`.
fn model_checkpoint(name: &str) -> Result<PathBuf> {
    let direct = PathBuf::from(name);
    let dir =
        if direct.join("model.safetensors").is_file() { direct } else { models_root().join(name) };
    let ck = dir.join("model.safetensors");
    if !ck.is_file() {
        let known = list_models(&models_root()).unwrap_or_default();
        bail!(
            "no model '{name}': {} does not exist (shipped models in {}: {})",
            ck.display(),
            models_root().display(),
            if known.is_empty() { "none".into() } else { known.join(", ") }
        );
    }
    Ok(ck)
}

/// Names of the model directories under `root` (those with a model.safetensors).
fn list_models(root: &Path) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(root).with_context(|| format!("listing {}", root.display()))? {
        let p = e?.path();
        if p.join("model.safetensors").is_file() {
            out.push(p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default());
        }
    }
    out.sort();
    Ok(out)
}

fn cmd_depth_stats(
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

fn read_json(p: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: invalid JSON", p.display()))
}

fn cmd_models_pack(
    run: &Path,
    out: &Path,
    description: &str,
    data: &str,
    evals: &[String],
    no_meshes: bool,
) -> Result<()> {
    use sha2::Digest;
    let ck = dkspose_app::train::checkpoint_path(run);
    let bytes = std::fs::read(&ck).with_context(|| format!("reading {}", ck.display()))?;
    let sha = sha2::Sha256::digest(&bytes);
    let sha_hex: String = sha.iter().map(|b| format!("{b:02x}")).collect();
    let objects_dir = dkspose::objects::objects_beside(&ck)
        .with_context(|| format!("{}: no objects/ in the run", run.display()))?;
    let objects = ObjectSet::load(&objects_dir)
        .with_context(|| format!("loading {}", objects_dir.display()))?;
    // The checkpoint must load for its objects before it is shipped.
    Predictor::new(&ck, objects.clone(), PredictorConfig::default())
        .with_context(|| format!("checking {}", ck.display()))?;
    let train_config = read_json(&run.join("train_config.json"))?;
    let state = read_json(&run.join("state.json"))?;
    let mut evaluations = Vec::new();
    for e in evals {
        let (label, dir) = e.split_once('=').with_context(|| format!("--eval {e}: LABEL=DIR"))?;
        let r = read_json(&Path::new(dir).join("eval.json"))?;
        let mean = &r["table"]["mean"];
        evaluations.push(serde_json::json!({
            "label": label,
            "mode": r["mode"],
            "split": r["split"],
            "frames": r["n_frames"],
            "instances": r["n_instances"],
            "adds_auc_mean": mean["adds_auc"],
            "add_s_auc_mean": mean["add_s_auc"],
        }));
    }
    let commit = std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".into());
    let manifest = serde_json::json!({
        "description": description,
        "training_data": data,
        "train_config": train_config,
        "steps": state["step"],
        "training_seconds": state["elapsed_s"],
        "commit_when_packed": commit,
        "model_sha256": sha_hex,
        "model_bytes": bytes.len(),
        "objects": objects.entries.iter().map(|e| serde_json::json!({
            "obj_id": e.obj_id, "name": e.name, "symmetric": e.symmetric
        })).collect::<Vec<_>>(),
        "evaluations": evaluations,
    });
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    rgbd_io::atomic_write(&out.join("model.safetensors"), &bytes)?;
    objects
        .write_compact(&out.join("objects"), !no_meshes)
        .context("writing the compact objects")?;
    let text = serde_json::to_vec_pretty(&manifest).context("serialising the manifest")?;
    rgbd_io::atomic_write(&out.join("manifest.json"), &text)?;
    println!(
        "models: packed {} ({} bytes, sha256 {sha_hex}) → {}",
        ck.display(),
        bytes.len(),
        out.display()
    );
    Ok(())
}

fn cmd_models() -> Result<()> {
    let root = models_root();
    let names = list_models(&root)?;
    if names.is_empty() {
        println!("models: none in {}", root.display());
    }
    for n in names {
        let dir = root.join(&n);
        let manifest = std::fs::read_to_string(dir.join("manifest.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
        let what = manifest
            .as_ref()
            .and_then(|m| m.get("description").and_then(|d| d.as_str()).map(String::from))
            .unwrap_or_else(|| "(no manifest.json)".into());
        let objs = ObjectSet::load_with(&dir.join("objects"), dkspose::objects::Meshes::NotNeeded)
            .map(|o| o.entries.iter().map(|e| e.name.clone()).collect::<Vec<_>>().join(", "))
            .unwrap_or_else(|e| format!("objects unreadable: {e}"));
        println!("{n}: {what}\n  objects: {objs}");
    }
    Ok(())
}

fn cmd_predict(a: &PredictArgs) -> Result<()> {
    let checkpoint = match (&a.model, &a.checkpoint) {
        (Some(m), _) => model_checkpoint(m)?,
        (None, Some(c)) => c.clone(),
        (None, None) => bail!("give --model or --checkpoint"),
    };
    let objects_dir = match &a.objects {
        Some(d) => d.clone(),
        None => dkspose::objects::objects_beside(&checkpoint).with_context(|| {
            format!("no objects/ beside {}: give --objects", checkpoint.display())
        })?,
    };
    let objects = ObjectSet::load_with_meshes(&objects_dir, a.meshes.as_deref())
        .with_context(|| format!("loading objects from {}", objects_dir.display()))?;
    let prep = PrepConfig { n_points: a.points, ..PrepConfig::tiny() };
    let vote = VoteConfig {
        max_instances: a.max_instances.max(1),
        fbp: !a.no_fbp,
        ..VoteConfig::default()
    };
    let predictor = Predictor::new(
        &checkpoint,
        objects.clone(),
        PredictorConfig { prep, vote, refine: a.icp.then(Default::default), ..Default::default() },
    )
    .with_context(|| format!("loading checkpoint {}", checkpoint.display()))?;
    let ransac = a.ransac.then(pose_fit::RansacConfig::default);
    let mut frames: Vec<Box<dyn Fn() -> Result<rgbd_io::Frame>>> = Vec::new();
    if let (Some(rgb), Some(depth), Some(cam)) = (&a.rgb, &a.depth, &a.camera) {
        let (rgb, depth, cam) = (rgb.clone(), depth.clone(), cam.clone());
        frames.push(Box::new(move || Ok(rgbd_io::load_frame_files(&rgb, &depth, &cam)?)));
    } else if let (Some(root), Some(scene)) = (&a.dataset, a.scene) {
        let ds = std::rc::Rc::new(
            BopDataset::open(root)
                .with_context(|| format!("opening dataset {}", root.display()))?,
        );
        let ims = match a.image {
            Some(i) => vec![i],
            None => ds.image_ids(&a.split, scene)?,
        };
        for im in ims {
            let ds = ds.clone();
            let split = a.split.clone();
            frames.push(Box::new(move || Ok(ds.load_frame(&split, scene, im)?)));
        }
    } else {
        bail!("give either --rgb/--depth/--camera or --dataset/--scene");
    }
    let mut rows = Vec::new();
    for (i, load) in frames.iter().enumerate() {
        let frame = load()?;
        let t0 = std::time::Instant::now();
        let p = predictor.prepare(&frame)?;
        let net = predictor.network(&p)?;
        let mut est = if ransac.is_some() {
            let votes = hough_vote::vote_objects(
                &p.xyz,
                &net.labels,
                &net.ctr_of,
                &net.kp_of,
                objects.n_kps(),
                &predictor.cfg.vote,
            )
            .map_err(|e| anyhow::anyhow!("voting: {e}"))?;
            dkspose::predictor::fit_votes(&objects, &votes, ransac.as_ref())
        } else {
            predictor.poses(&p, &net)?
        };
        predictor.refine(&frame, &mut est);
        dkspose::predictor::flag_estimates(&objects, &frame.intrinsics, &mut est);
        let dt = t0.elapsed().as_secs_f64();
        println!(
            "frame {}/{}: {} poses in {:.1} ms",
            frame.scene_id,
            frame.im_id,
            est.len(),
            dt * 1e3
        );
        for e in &est {
            let name = objects.by_id(e.obj_id).map(|o| o.name.as_str()).unwrap_or("?");
            println!(
                "  obj {:>3} {:<14} inst {} score {:.3} votes {:>6} t = ({:+.4}, {:+.4}, {:+.4}) m  flags {}",
                e.obj_id, name, e.instance, e.score, e.n_votes, e.pose.t.x, e.pose.t.y, e.pose.t.z, e.flags
            );
            rows.push(rgbd_io::BopResult {
                scene_id: frame.scene_id,
                im_id: frame.im_id,
                obj_id: e.obj_id,
                score: f64::from(e.score),
                pose: e.pose,
                time_s: dt,
            });
        }
        if i == 0 {
            if let Some(path) = &a.overlay {
                let img = overlay::draw_overlay(
                    &frame.rgb,
                    &frame.intrinsics,
                    &objects,
                    &est,
                    &[],
                    overlay_scale(&frame.rgb),
                );
                rgbd_io::write_rgb_png(path, &img)
                    .with_context(|| format!("writing {}", path.display()))?;
            }
        }
    }
    rgbd_io::write_results_csv(&a.out, &rows)?;
    println!("predict: {} poses from {} frames → {}", rows.len(), frames.len(), a.out.display());
    Ok(())
}

fn cmd_keypoints(a: &KeypointsArgs) -> Result<()> {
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

fn cmd_dataset_check(root: &Path, max_frames: Option<usize>) -> Result<()> {
    let opts = rgbd_io::CheckOptions { max_frames };
    let report = rgbd_io::check_dataset_with(root, &opts)
        .with_context(|| format!("checking dataset {}", root.display()))?;
    println!("{report}");
    if !report.is_ok() {
        bail!("{}: {} problem(s) found", root.display(), report.problems.len());
    }
    Ok(())
}

fn run(cli: &Cli) -> Result<()> {
    match &cli.cmd {
        Cmd::Predict(a) => cmd_predict(a),
        Cmd::Keypoints(a) => cmd_keypoints(a),
        Cmd::Dataset { cmd: DatasetCmd::Check { root, max_frames } } => {
            cmd_dataset_check(root, *max_frames)
        }
        Cmd::Dataset {
            cmd: DatasetCmd::DepthStats { root, split, list, max_frames, label, out },
        } => cmd_depth_stats(root, split, list.as_deref(), *max_frames, label, out.as_deref()),
        Cmd::Objects(a) => cmd_objects(a),
        Cmd::Models { cmd: None | Some(ModelsCmd::List) } => cmd_models(),
        Cmd::Models {
            cmd: Some(ModelsCmd::Pack { run, out, description, data, eval, no_meshes }),
        } => cmd_models_pack(run, out, description, data, eval, *no_meshes),
        Cmd::Synth(a) => cmd_synth(a),
        Cmd::Train(a) => cmd_train(a),
        Cmd::TrainFfb6d(a) => cli_ffb6d::run_cli(a),
        Cmd::Eval(a) => cmd_eval(a),
    }
}

/// Prints the error chain on one line per cause (no backtrace) and exits with 1.
fn main() -> std::process::ExitCode {
    // candle's element-wise thread pool spins against the GEMM threads on small CPUs
    // (3.2× slower FFB6D steps measured); CANDLE_NUM_THREADS overrides.
    fusion_net::ffb6d::prefer_inline_elementwise();
    let cli = Cli::parse();
    // A misspelt DKSPOSE_SIMD would silently time the wrong kernels.
    if let Err(e) = ffb6d_prep::simd::env_cap() {
        eprintln!("error: {e}");
        return std::process::ExitCode::FAILURE;
    }
    match run(&cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
