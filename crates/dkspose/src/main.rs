//! The `dkspose` command line: built-in objects, synthetic datasets, training,
//! evaluation and prediction. Heavy work: run from a release build (`cargo xtask ...`).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use dkspose::dks_synth;
use dkspose::eval::{evaluate, EvalConfig, Source};
use dkspose::fusion_net::DksConfig;
use dkspose::hough_vote::VoteConfig;
use dkspose::prep::PrepConfig;
use dkspose::rgbd_io::{self, BopDataset};
use dkspose::train::{train, TrainOptions};
use dkspose::{overlay, ObjectSet, Predictor, PredictorConfig};

#[derive(Parser, Debug)]
#[command(name = "dkspose", version, about = "DKS-Net 6DoF pose estimation from RGB-D images")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Write the built-in procedural objects (PLY in mm, models_info.json, keypoints).
    Objects {
        #[arg(long)]
        out: PathBuf,
    },
    /// Render a synthetic BOP dataset split from an objects directory.
    Synth(SynthArgs),
    /// Train a network on a BOP split.
    Train(TrainArgs),
    /// Evaluate a checkpoint (or ground-truth offsets) on a BOP split.
    Eval(EvalArgs),
}

#[derive(Args, Debug)]
struct SynthArgs {
    /// Objects directory (models/, keypoints/), e.g. data/objects.
    #[arg(long)]
    objects: PathBuf,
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
    #[arg(long)]
    quiet: bool,
}

#[derive(Args, Debug)]
struct EvalArgs {
    #[arg(long)]
    dataset: PathBuf,
    #[arg(long)]
    objects: PathBuf,
    #[arg(long, default_value = "test")]
    split: String,
    /// Checkpoint written by `dkspose train` (model.safetensors).
    #[arg(long, required_unless_present = "gt_sanity")]
    checkpoint: Option<PathBuf>,
    /// Feed ground-truth segmentation and offsets into voting + fitting instead of the network.
    #[arg(long)]
    gt_sanity: bool,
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

fn cmd_objects(out: &Path) -> Result<()> {
    let objs = dks_synth::objects::write_builtin_objects(out)
        .with_context(|| format!("writing the built-in objects to {}", out.display()))?;
    println!("objects: wrote {} objects to {}", objs.len(), out.display());
    Ok(())
}

fn cmd_synth(a: &SynthArgs) -> Result<()> {
    let objects = ObjectSet::load(&a.objects)
        .with_context(|| format!("loading objects from {}", a.objects.display()))?;
    let models = objects.models();
    let base = dks_synth::scene::SynthConfig::default();
    let k = base.k.scaled(a.width as f64 / base.width as f64);
    let cfg = dks_synth::scene::SynthConfig {
        width: a.width,
        height: a.height,
        k: dkspose::dks_geom::Intrinsics { width: a.width, height: a.height, ..k },
        n_scenes: a.scenes,
        views_per_scene: a.views,
        objects_per_scene: (a.min_objects, a.max_objects.max(a.min_objects)),
        seed: a.seed,
        ..base
    };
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
        dks: (!a.no_dks).then_some(DksConfig { k: a.dks_k, ..DksConfig::default() }),
        ckpt_every: a.ckpt_every,
        prep,
        net: None,
        resume: a.resume,
        progress: !a.quiet,
        max_frames: a.max_frames,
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
    let objects = ObjectSet::load(&a.objects)
        .with_context(|| format!("loading objects from {}", a.objects.display()))?;
    let ds = BopDataset::open(&a.dataset)
        .with_context(|| format!("opening dataset {}", a.dataset.display()))?;
    let prep = PrepConfig { n_points: a.points, ..PrepConfig::tiny() };
    let predictor;
    let source = if a.gt_sanity {
        Source::GtSanity { prep, vote: VoteConfig::default(), seed: 0 }
    } else {
        let Some(ck) = &a.checkpoint else { bail!("--checkpoint is required without --gt-sanity") };
        predictor =
            Predictor::new(ck, objects.clone(), PredictorConfig { prep, ..Default::default() })
                .with_context(|| format!("loading checkpoint {}", ck.display()))?;
        Source::Network(&predictor)
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let cfg = EvalConfig {
        split: a.split.clone(),
        min_visib_fract: a.min_visib_fract,
        max_frames: a.max_frames,
    };
    let mut b: Option<indicatif::ProgressBar> = None;
    let mut written = 0usize;
    let mut overlay_err: Option<anyhow::Error> = None;
    let report = evaluate(&ds, &objects, &source, &cfg, |done, total, frame, est| {
        let bb = b.get_or_insert_with(|| bar(total, "eval", a.quiet));
        bb.set_position(done as u64);
        if written < a.overlays {
            let gt: Vec<_> = frame.gt.iter().map(|g| (g.obj_id, g.pose)).collect();
            let img = overlay::draw_overlay(&frame.rgb, &frame.intrinsics, &objects, est, &gt, 4);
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
        "# Evaluation: {} ({}), split '{}'\n\n{} frames, {} instances. Mean time per frame: load {:.1} ms, preprocessing {:.1} ms, network {:.1} ms, pose {:.1} ms.\n\n## YCB-Video protocol\n\n{}\n## LineMOD and BOP protocols\n\n{}\n![accuracy vs threshold](curves.png)\n",
        a.dataset.display(),
        report.mode,
        report.split,
        report.n_frames,
        report.n_instances,
        report.timings.load_ms,
        report.timings.prep_ms,
        report.timings.network_ms,
        report.timings.pose_ms,
        report.table.to_markdown(),
        report.recall.to_markdown()
    );
    dkspose::eval::write_curves_png(&report, &objects, &a.out.join("curves.png"))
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

fn run(cli: &Cli) -> Result<()> {
    match &cli.cmd {
        Cmd::Objects { out } => cmd_objects(out),
        Cmd::Synth(a) => cmd_synth(a),
        Cmd::Train(a) => cmd_train(a),
        Cmd::Eval(a) => cmd_eval(a),
    }
}

/// Prints the error chain on one line per cause (no backtrace) and exits with 1.
fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    match run(&cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
