//! Training and evaluation: `train`, `eval` (`train-ffb6d` is in [`super::ffb6d`]).

use super::*;
use anyhow::{bail, Context, Result};
use clap::Args;
use dkspose::prep::PrepConfig;
use dkspose::{ObjectSet, Predictor, PredictorConfig};
use dkspose_app::eval::{evaluate, EvalConfig, Source};
use dkspose_app::overlay;
use dkspose_app::train::{train, TrainOptions};
use fusion_net::DksConfig;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub(crate) struct TrainArgs {
    #[command(flatten)]
    data: DataArgs,
    #[arg(long)]
    objects: PathBuf,
    #[arg(long)]
    out: PathBuf,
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
    /// Nearest-keypoint weights instead of DKS: the sampled point nearest each mesh
    /// keypoint weighs 2, other foreground 1, background 0. Not the paper's FPS8 row
    /// (that is FFB6D's own training, `--no-dks`). `--fps8` is its former name.
    #[arg(long = "nearest-kp-weights", alias = "fps8", conflicts_with = "no_dks")]
    fps8: bool,
    /// Points sampled per frame.
    #[arg(long, default_value_t = 1024)]
    points: usize,
    #[arg(long, default_value_t = 200)]
    ckpt_every: usize,
    /// Read the frames into memory when they take at most this many GiB (estimated),
    /// else read each frame from disk when it is drawn (datasets like YCB-Video's).
    #[arg(long, default_value_t = dkspose_app::train::default_memory_gb())]
    memory_gb: f64,
    /// Stop after this step (checkpointed; `--resume` continues) while the
    /// learning-rate schedule follows --steps: a long run in chunks.
    #[arg(long)]
    stop_at: Option<usize>,
    /// Continue from the run directory's last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Fine-tune: start from this checkpoint's weights (its network; fresh optimiser and
    /// learning-rate schedule) instead of a random initialisation.
    #[arg(long, conflicts_with_all = ["net", "depth_only"])]
    init_from: Option<PathBuf>,
    #[arg(long)]
    max_frames: Option<usize>,
    /// Train-time augmentation: `basic` (colour gain/offset), `strong` (plus colour,
    /// blur, noise, grey, random erasing and depth-sensor noise; for real frames),
    /// `wide` (strong plus GDRNPP-style wide saturation, brightness, contrast, gamma,
    /// channel gains/offsets, hue, inversion and coarse dropout; for renders meant to
    /// work on real cameras) or `ffb6d` (FFB6D's: ColorJitter on every frame; on the frames of
    /// `synthetic=1` datasets its synthetic-frame effects and a real frame's
    /// background pasted into colour and missing depth).
    #[arg(long, default_value = "basic")]
    augment: dkspose_app::train::Augment,
    /// Class balance of the segmentation loss: `none` (every point the same) or
    /// `inv-sqrt` (object class c weighs clamp(√(n̄/n_c), 0.25, 4) by its share of the
    /// sampled points in up to 256 training frames; written to seg_class_weights.json):
    /// keeps the biggest objects from becoming the answer for anything of their colour.
    #[arg(long, default_value = "none")]
    seg_balance: dkspose_app::train::SegBalance,
    /// Object colour randomisation: each object instance of a training frame is, with
    /// this probability, recoloured by a hue rotation of 0.15–0.85 turns (greys, whites
    /// and light-dark texture kept), so that colour alone cannot name an object.
    #[arg(long, default_value_t = 0.0)]
    object_hue: f64,
    /// Network size: `tiny` (153 k parameters) or `base` (wider, 4 stages).
    #[arg(long, default_value = "tiny", value_parser = ["tiny", "base"])]
    net: String,
    /// Depth-only input: the network sees no colour (image and point colours are
    /// zeros), only points and normals; recorded in the checkpoint.
    #[arg(long)]
    depth_only: bool,
    #[arg(long)]
    quiet: bool,
}

#[derive(Args, Debug)]
pub(crate) struct EvalArgs {
    /// Dataset root: BOP, YCB-Video (native) or LineMOD (preprocessed) layout.
    #[arg(long)]
    dataset: PathBuf,
    /// Objects directory (models/, keypoints/, objects.json), e.g. data/objects.
    /// Optional with a checkpoint that has its objects beside it (a run or shipped
    /// model) on a BOP dataset: the dataset's models/ then score the poses.
    #[arg(long, conflicts_with = "ycb_keypoints")]
    objects: Option<PathBuf>,
    /// The meshes of a model shipped without them (BOP `obj_ID.ply`, or
    /// `<name>/textured.obj`, e.g. YCB-Video's models/), for `--icp`; without it ICP
    /// uses the dataset's models.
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
    /// Feed ground-truth segmentation and offsets into voting + fitting instead of the network.
    #[arg(long)]
    gt_sanity: bool,
    #[command(flatten)]
    inference: InferenceArgs,
    /// BOP: evaluate only the images of a test-targets file (relative to the dataset
    /// root, e.g. test_targets_bop19.json, or a path), as the BOP challenge does.
    #[arg(long)]
    targets: Option<PathBuf>,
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
    #[arg(long)]
    max_frames: Option<usize>,
    #[arg(long, default_value_t = 0.1)]
    min_visib_fract: f64,
    #[arg(long)]
    quiet: bool,
}

pub(crate) fn cmd_train(a: &TrainArgs) -> Result<()> {
    let prep = PrepConfig { n_points: a.points, color: !a.depth_only, ..PrepConfig::tiny() };
    let opts = TrainOptions {
        data: a.data.sources()?,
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
        stop_at: a.stop_at,
        memory_gb: a.memory_gb,
        init_from: a.init_from.clone(),
        seg_balance: a.seg_balance,
        object_hue: a.object_hue,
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

pub(crate) fn cmd_eval(a: &EvalArgs) -> Result<()> {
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
        // A model with its own objects on a BOP dataset: the dataset's models score it.
        (None, None) => match a.checkpoint.as_deref().and_then(dkspose::objects::objects_beside) {
            Some(dir) => {
                let m = ObjectSet::load_with(&dir, dkspose::objects::Meshes::NotNeeded)
                    .with_context(|| format!("loading the model's objects {}", dir.display()))?;
                ObjectSet::from_bop_models(&a.dataset, &m).with_context(|| {
                    format!("the models of {} for {}", a.dataset.display(), dir.display())
                })?
            }
            None => bail!(
                "give --objects or --ycb-keypoints (or a checkpoint with its objects beside it)"
            ),
        },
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
    let PredictorConfig { prep, vote, .. } = a.inference.predictor_config();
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
        predictor = Predictor::new(ck, model_objects, a.inference.predictor_config_for(Some(ck)))
            .with_context(|| format!("loading checkpoint {}", ck.display()))?;
        Source::Network(&predictor)
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let frames = match &a.targets {
        Some(t) => {
            let bop = rgbd_io::BopDataset::open(&a.dataset).with_context(|| {
                format!("--targets needs a BOP dataset: {}", a.dataset.display())
            })?;
            let list = bop.test_targets(&t.to_string_lossy())?;
            Some(list.iter().map(|t| (t.scene_id, t.im_id)).collect())
        }
        None => None,
    };
    let cfg = EvalConfig {
        split: a.split.clone(),
        min_visib_fract: a.min_visib_fract,
        max_frames: a.max_frames,
        vsd: !a.no_vsd,
        frames,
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
