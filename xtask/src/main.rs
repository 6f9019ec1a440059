//! `cargo xtask <command>`: project automation. The alias builds this crate in debug;
//! every heavy step builds the release `dkspose` binary and calls it.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};

mod ablate;
mod bench_net;
mod recipe;

#[derive(Parser, Debug)]
#[command(name = "xtask", about = "dkspose project tasks")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// The main job: synthetic train/test sets from data/objects, train the `tiny`
    /// model for a bounded time, evaluate on held-out scenes, write tables and overlays.
    Demo {
        /// Training budget in minutes.
        #[arg(long, default_value_t = 8.0)]
        minutes: f64,
        /// Output directory (datasets, run, results).
        #[arg(long, default_value = "runs/demo")]
        out: PathBuf,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Regenerate the built-in objects in data/objects.
    Objects,
    /// `dkspose synth ...` from the release build.
    Synth {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// `dkspose train ...` from the release build; with `--recipe ycbv|linemod` the
    /// paper's recipe for the full network (`--root`, `--objects`, `--out`,
    /// `--backbone`, `--scale full|cpu`, `--dry-run`; see xtask/src/recipe.rs).
    Train {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// `dkspose train-ffb6d ...` from the release build: the full FFB6D / DKS-Net
    /// network (`--preset ffb6d-tiny|paper`).
    TrainFfb6d {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// `dkspose eval ...` from the release build.
    Eval {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// `dkspose dataset check ...` from the release build: validate a dataset root.
    Prepare {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// `dkspose keypoints ...` from the release build: FFB6D keypoint files for meshes.
    Keypoints {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// `dkspose predict ...` from the release build.
    Predict {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// The paper's ablations (Tables 3, 4, 5, 6): trains every configuration a table
    /// needs (resumable, finished runs skipped), evaluates each on the test split and
    /// writes docs/results/<dataset>-<preset>-table{3,4,5,6}.md and .json.
    Ablate {
        /// 3, 4, 5, 6 or all.
        #[arg(long, default_value = "all")]
        table: String,
        /// tiny (the small network, 160×120, 1,024 points), ffb6d-tiny (the full FFB6D
        /// network, narrow, 120×160, 1,536 points) or paper (FFB6D at 480×640, 12,800
        /// points: for a GPU machine, days on a CPU).
        #[arg(long, default_value = "tiny")]
        preset: String,
        /// BOP dataset root with train and test splits (default: the synthetic dataset
        /// of the built-in objects, generated when absent).
        #[arg(long)]
        dataset: Option<PathBuf>,
        /// Objects directory of the dataset's objects.
        #[arg(long, default_value = "data/objects")]
        objects: PathBuf,
        /// Comma-separated training seeds.
        #[arg(long, default_value = "1,2")]
        seeds: String,
        /// Optimiser steps per training run. `--table all` trains 4 variants per seed
        /// (docs/results.md, "Ablations", has the wall time of a run at the default).
        #[arg(long, default_value_t = 500)]
        steps: usize,
        #[arg(long, default_value_t = 4)]
        batch: usize,
        /// Work directory (datasets, runs).
        #[arg(long, default_value = "runs/ablate")]
        out: PathBuf,
        /// Directory of the result tables.
        #[arg(long, default_value = "docs/results")]
        results: PathBuf,
    },
    /// The recipe of the shipped `ycbv-synth` model: an objects directory from the 14
    /// textured YCB meshes of ../shared (YCB-Video class ids); stage 1: `synth --preset
    /// ycbv --table-patterns checker` train (600 scenes × 5 views, seed 1) and held-out
    /// test (40 × 2, seed 999) sets at 320×240, `train --net base --augment strong` for
    /// `--minutes`; stage 2 (`--finetune-minutes` > 0): new renders with the mixed
    /// table patterns (seed 2, held out: seed 999) and `train --init-from` stage 1
    /// `--augment wide --lr 0.001`; stage 3 (`--balance-steps` > 0): two rounds of
    /// `train --init-from` the previous round on stage 2's renders with `--seg-balance
    /// inv-sqrt --lr 0.0005` (seeds 3 and 4);
    /// evaluation on the held-out renders of both render sets, `models pack` of the last
    /// stage into `--ship` when given. Resumable: finished steps are skipped, training
    /// resumes.
    YcbvSynth {
        /// Stage-1 training budget in minutes.
        #[arg(long, default_value_t = 95.0)]
        minutes: f64,
        /// Stage-2 (fine-tuning) budget in minutes; 0 = no stage 2.
        #[arg(long, default_value_t = 80.0)]
        finetune_minutes: f64,
        /// Steps of each of stage 3's two class-balanced fine-tuning rounds; 0 = no
        /// stage 3.
        #[arg(long, default_value_t = 1500)]
        balance_steps: usize,
        #[arg(long, default_value = "runs/ycbv")]
        out: PathBuf,
        /// Model directory to write at the end, e.g. data/models/ycbv-synth.
        #[arg(long)]
        ship: Option<PathBuf>,
    },
    /// The recipe of the `lmo-synth` model: the same as `ycbv-synth` for the 8 LM-O
    /// objects of ../shared/data/lmo/models (BOP ids, vertex colours, eggbox and glue
    /// symmetric from models_info.json), rendered with LM-O's camera (scaled to
    /// 320×240), 2,048 points per frame (LM-O's objects cover a quarter of the pixels
    /// YCB-Video's do at the same distance: half the focal length).
    LmoSynth {
        /// Stage-1 training budget in minutes (the shipped model: 85).
        #[arg(long, default_value_t = 85.0)]
        minutes: f64,
        /// Stage-2 (fine-tuning) budget in minutes; 0 = no stage 2.
        #[arg(long, default_value_t = 60.0)]
        finetune_minutes: f64,
        #[arg(long, default_value = "runs/lmo")]
        out: PathBuf,
        /// Model directory to write at the end, e.g. data/models/lmo-synth.
        #[arg(long)]
        ship: Option<PathBuf>,
    },
    /// Run the per-frame criterion benchmarks (`benches/benches/pipeline.rs`, bench profile);
    /// extra arguments go to criterion, e.g. `-- --warm-up-time 1 --measurement-time 3`.
    /// `bench net [REPS]`: the FFB6D network's forward and training step beside PyTorch's
    /// (benches/reference/pytorch-ffb6d-cpu.json).
    Bench {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
}

/// A shipped-model recipe: which models, how they are rendered and trained.
struct SynthRecipe {
    /// `dkspose objects` arguments naming the models (without `--out`).
    objects: Vec<String>,
    /// `dkspose synth` arguments naming the models and camera.
    synth: Vec<String>,
    /// Points per frame for training.
    points: &'static str,
    /// Stage 2's step count (its schedule; the time budget may end it first).
    finetune_steps: &'static str,
    description: &'static str,
    data: &'static str,
}

impl SynthRecipe {
    fn ycbv() -> Result<Self> {
        let shared = dkspose_shared::path("data/ycbv")
            .map_err(|e| anyhow::anyhow!("{e} (the textured YCB meshes live there)"))?;
        let models = p(&shared.join("models"));
        let classes = p(&shared.join("image_sets/classes.txt"));
        Ok(SynthRecipe {
            objects: s(&["--obj-models", &models, "--classes", &classes, "--symmetric", "061_foam_brick"]),
            synth: s(&["--obj-models", &models, "--classes", &classes]),
            points: "1024",
            finetune_steps: "6500",
            description: "DKS-Net (small base network, 830 k parameters) for the 14 textured YCB-Video objects, trained only on dkspose synth renders: 95 min on checker-table renders, 80 min fine-tuning on mixed-table renders with --augment wide, then 2 x 1,500 steps on the same renders with a class-balanced segmentation loss; use predict --icp --meshes YCB_MODELS",
            data: "cargo xtask ycbv-synth: stage 1 dkspose synth --preset ycbv --table-patterns checker 320x240, 600 scenes x 5 views (seed 1), dkspose train --net base --augment strong --minutes 95 --seed 1 (the former ycbv-synth, recorded in initialised_from); stage 2 dkspose synth --preset ycbv (mixed table patterns) 320x240, 600 x 5 (seed 2), dkspose train --init-from stage 1 --augment wide --lr 0.001 --steps 6500 --minutes 80 --seed 2 (recorded in initialised_from); stage 3 two rounds of dkspose train --init-from the previous round on stage 2's renders --augment wide --seg-balance inv-sqrt --lr 0.0005 --steps 1500 --seed 3, then --seed 4",
        })
    }

    fn lmo() -> Result<Self> {
        let shared = dkspose_shared::path("data/lmo")
            .map_err(|e| anyhow::anyhow!("{e} (LM-O's models live there)"))?;
        let models = p(&shared.join("models"));
        let camera = p(&shared.join("camera.json"));
        Ok(SynthRecipe {
            objects: s(&["--bop-models", &models]),
            synth: s(&["--bop-models", &models, "--camera", &camera]),
            points: "2048",
            finetune_steps: "4000",
            description: "DKS-Net (small base network, 829 k parameters) for the 8 LM-O objects, trained only on dkspose synth renders: 85 min on checker-table renders, then 60 min fine-tuning on mixed-table renders with --augment wide; use predict --icp --meshes LMO_MODELS",
            data: "cargo xtask lmo-synth: dkspose objects --bop-models lmo/models; stage 1 dkspose synth --preset ycbv --table-patterns checker --camera lmo/camera.json 320x240, 600 scenes x 5 views (seed 1), dkspose train --net base --augment strong --points 2048 --minutes 85 --seed 1 (the former lmo-synth, recorded in initialised_from); stage 2 dkspose synth --preset ycbv (mixed table patterns) --camera lmo/camera.json 320x240, 600 x 5 (seed 2), dkspose train --init-from stage 1 --augment wide --points 2048 --lr 0.001 --steps 4000 --minutes 60 --seed 2",
        })
    }
}

fn p(x: &Path) -> String {
    x.to_string_lossy().into_owned()
}

/// See [`Cmd::YcbvSynth`] and [`Cmd::LmoSynth`].
fn synth_recipe(
    r: &SynthRecipe,
    minutes: f64,
    finetune_minutes: f64,
    balance_steps: usize,
    out: &Path,
    ship: Option<&Path>,
) -> Result<()> {
    if balance_steps > 0 && finetune_minutes <= 0.0 {
        bail!("stage 3 (--balance-steps) fine-tunes stage 2: give --finetune-minutes > 0");
    }
    let bin = build_release()?;
    let objects = out.join("objects");
    if !objects.join("objects.json").is_file() {
        let mut a = s(&["objects"]);
        a.extend(r.objects.iter().cloned());
        a.extend(s(&["--out", &p(&objects)]));
        run(&bin, &a)?;
    }
    // Stage 1 renders checker tables (the look the stage was trained on before the
    // mixed patterns existed); stage 2 the `ycbv` preset's mixed ones; stage 3 trains
    // on stage 2's renders again with a class-balanced segmentation loss.
    struct Stage {
        ds: &'static str,
        run: &'static str,
        /// Seed of the renders (when the stage renders its own) and of the training.
        data_seed: &'static str,
        seed: &'static str,
        tables: &'static str,
        augment: &'static str,
        budget: f64,
        /// Step count of the stage's schedule.
        steps: String,
        /// A fine-tuning stage's parent run and learning rate.
        init: Option<(&'static str, &'static str)>,
        extra: &'static [&'static str],
    }
    // Stage 3: a class-balanced fine-tuning round on stage 2's renders; a step budget,
    // the minutes only cap a slow machine.
    let balanced = |run, seed, parent| Stage {
        ds: "ds2",
        run,
        data_seed: "2",
        seed,
        tables: "mixed",
        augment: "wide",
        budget: if balance_steps > 0 { 60.0 } else { 0.0 },
        steps: balance_steps.to_string(),
        init: Some((parent, "0.0005")),
        extra: &["--seg-balance", "inv-sqrt"],
    };
    let stages = [
        Stage {
            ds: "ds",
            run: "run",
            data_seed: "1",
            seed: "1",
            tables: "checker",
            augment: "strong",
            budget: minutes,
            steps: "100000".into(),
            init: None,
            extra: &[],
        },
        Stage {
            ds: "ds2",
            run: "run2",
            data_seed: "2",
            seed: "2",
            tables: "mixed",
            augment: "wide",
            budget: finetune_minutes,
            steps: r.finetune_steps.into(),
            init: Some(("run", "0.001")),
            extra: &[],
        },
        // The shipped model had two such rounds (seeds 3 and 4), each chosen on the
        // held-out renders over its alternative.
        balanced("run3", "3", "run2"),
        balanced("run4", "4", "run3"),
    ];
    let mut last = None;
    let mut evals: Vec<(&str, PathBuf)> = Vec::new();
    for Stage {
        ds: ds_name,
        run: run_name,
        data_seed,
        seed,
        tables,
        augment,
        budget,
        steps,
        init,
        extra,
    } in stages
    {
        if budget <= 0.0 {
            continue;
        }
        let ds = out.join(ds_name);
        for (split, scenes, views, seed) in
            [("train", "600", "5", data_seed), ("test", "40", "2", "999")]
        {
            if ds.join(split).join(".done").is_file() {
                continue;
            }
            let mut a = s(&["synth"]);
            a.extend(r.synth.iter().cloned());
            a.extend(s(&[
                "--preset",
                "ycbv",
                "--table-patterns",
                tables,
                "--width",
                "320",
                "--height",
                "240",
                "--min-objects",
                "3",
                "--max-objects",
                "7",
                "--scenes",
                scenes,
                "--views",
                views,
                "--seed",
                seed,
                "--split",
                split,
                "--out",
                &p(&ds),
            ]));
            run(&bin, &a)?;
            std::fs::write(ds.join(split).join(".done"), b"")
                .with_context(|| format!("marking {split} done"))?;
        }
        let run_dir = out.join(run_name);
        let mut a = s(&[
            "train",
            "--dataset",
            &p(&ds),
            "--objects",
            &p(&objects),
            "--out",
            &p(&run_dir),
            "--minutes",
            &budget.to_string(),
            "--batch",
            "4",
            "--points",
            r.points,
            "--augment",
            augment,
            "--ckpt-every",
            "500",
            "--seed",
            seed,
            "--resume",
        ]);
        a.extend(s(&["--steps", &steps]));
        match init {
            None => a.extend(s(&["--net", "base"])),
            Some((parent, lr)) => {
                let ck = out.join(parent).join("model.safetensors");
                a.extend(s(&["--lr", lr, "--init-from", &p(&ck)]));
            }
        }
        a.extend(s(extra));
        run(&bin, &a)?;
        last = Some(run_dir);
        if !evals.iter().any(|(n, _)| *n == ds_name) {
            evals.push((ds_name, ds));
        }
    }
    let Some(run_dir) = last else { bail!("no training stage has a budget") };
    let mut eval_args = Vec::new();
    for (name, ds) in &evals {
        let held = out.join(format!("eval-held-out-{name}"));
        run(
            &bin,
            &s(&[
                "eval",
                "--dataset",
                &p(ds),
                "--objects",
                &p(&objects),
                "--checkpoint",
                &p(&run_dir.join("model.safetensors")),
                "--out",
                &p(&held),
                "--quiet",
            ]),
        )?;
        let tables = if *name == "ds" { "checker" } else { "mixed" };
        eval_args.push("--eval".to_string());
        eval_args.push(format!(
            "own held-out renders, {tables} tables (40 scenes x 2 views, seed 999)={}",
            p(&held)
        ));
    }
    if let Some(dir) = ship {
        // The meshes' licences are not ours: predict --meshes takes the user's copy.
        let mut a = s(&["models", "pack", "--run", &p(&run_dir), "--out", &p(dir), "--no-meshes"]);
        a.extend(s(&["--description", r.description, "--data", r.data]));
        a.extend(eval_args);
        run(&bin, &a)?;
    }
    Ok(())
}

pub(crate) fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().map(Path::to_path_buf).unwrap_or_default()
}

fn cargo() -> String {
    std::env::var("CARGO").unwrap_or_else(|_| "cargo".into())
}

/// Builds the release binary and returns its path.
pub(crate) fn build_release() -> Result<PathBuf> {
    let t = Instant::now();
    eprintln!("xtask: building the release dkspose binary (first build takes a few minutes)");
    let st = Command::new(cargo())
        .current_dir(root())
        .args(["build", "--release", "-p", "dkspose-app", "--bin", "dkspose"])
        .status()
        .context("running cargo build --release")?;
    if !st.success() {
        bail!("cargo build --release -p dkspose-app failed ({st})");
    }
    eprintln!("xtask: release build ready in {:.0} s", t.elapsed().as_secs_f64());
    let target = std::env::var("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|_| root().join("target"));
    Ok(target.join("release").join("dkspose"))
}

pub(crate) fn run(bin: &Path, args: &[String]) -> Result<()> {
    eprintln!("xtask: {} {}", bin.display(), args.join(" "));
    let st = Command::new(bin)
        .current_dir(root())
        .args(args)
        .status()
        .with_context(|| format!("starting {}", bin.display()))?;
    if !st.success() {
        bail!("{} {} failed ({st})", bin.display(), args.join(" "));
    }
    Ok(())
}

pub(crate) fn s(v: &[&str]) -> Vec<String> {
    v.iter().map(|x| x.to_string()).collect()
}

/// The default synthetic dataset of the built-in objects (train: 80 scenes × 5 views,
/// test: 12 × 2), generated under `data` (resumable); returns the commands it ran.
pub(crate) fn synth_default(
    bin: &Path,
    objects: &Path,
    data: &Path,
    seed: u64,
) -> Result<Vec<String>> {
    let (o, d) = (objects.to_string_lossy().to_string(), data.to_string_lossy().to_string());
    let mut cmds = Vec::new();
    for (split, scenes, views, sd) in
        [("train", "80", "5", seed), ("test", "12", "2", seed + 1_000_000)]
    {
        let sd = sd.to_string();
        let args = s(&[
            "synth",
            "--objects",
            &o,
            "--out",
            &d,
            "--split",
            split,
            "--scenes",
            scenes,
            "--views",
            views,
            "--seed",
            &sd,
        ]);
        cmds.push(format!("{} {}", bin.display(), args.join(" ")));
        run(bin, &args)?;
    }
    Ok(cmds)
}

fn demo(minutes: f64, out: &Path, seed: u64) -> Result<()> {
    let t0 = Instant::now();
    let bin = build_release()?;
    let objects = root().join("data/objects");
    if !objects.join("models/models_info.json").exists() {
        run(&bin, &s(&["objects", "--out", &objects.to_string_lossy()]))?;
    }
    let out = if out.is_absolute() { out.to_path_buf() } else { root().join(out) };
    let data = out.join("dataset");
    let (o, d) = (objects.to_string_lossy().to_string(), data.to_string_lossy().to_string());
    let seed_s = seed.to_string();
    synth_default(&bin, &objects, &data, seed)?;
    let run_dir = out.join("run").to_string_lossy().to_string();
    let mins = minutes.to_string();
    run(
        &bin,
        &s(&[
            "train",
            "--dataset",
            &d,
            "--objects",
            &o,
            "--out",
            &run_dir,
            "--steps",
            "100000",
            "--minutes",
            &mins,
            "--seed",
            &seed_s,
            "--resume",
        ]),
    )?;
    let results = out.join("results");
    let r = results.to_string_lossy().to_string();
    let ck = out.join("run/model.safetensors").to_string_lossy().to_string();
    run(
        &bin,
        &s(&[
            "eval",
            "--dataset",
            &d,
            "--objects",
            &o,
            "--split",
            "test",
            "--checkpoint",
            &ck,
            "--out",
            &r,
        ]),
    )?;
    let json_path = results.join("eval.json");
    let text = std::fs::read_to_string(&json_path)
        .with_context(|| format!("reading {}", json_path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", json_path.display()))?;
    let mean = &v["table"]["mean"];
    let (Some(adds), Some(ad)) = (mean["adds_auc"].as_f64(), mean["add_s_auc"].as_f64()) else {
        bail!("{}: no class-mean AUCs in the report", json_path.display());
    };
    let n_obj = v["table"]["rows"].as_array().map_or(0, |r| r.len());
    let n_frames = v["n_frames"].as_u64().unwrap_or(0);
    eprintln!(
        "xtask: demo finished in {:.1} min; results in {} (eval.md, eval.json, overlay_*.png)",
        t0.elapsed().as_secs_f64() / 60.0,
        results.display()
    );
    println!(
        "demo: ADD-S AUC {adds:.2} ADD(S) AUC {ad:.2} ({n_obj} objects, {n_frames} test frames)"
    );
    Ok(())
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Demo { minutes, out, seed } => demo(minutes, &out, seed),
        Cmd::YcbvSynth { minutes, finetune_minutes, balance_steps, out, ship } => synth_recipe(
            &SynthRecipe::ycbv()?,
            minutes,
            finetune_minutes,
            balance_steps,
            &out,
            ship.as_deref(),
        ),
        Cmd::LmoSynth { minutes, finetune_minutes, out, ship } => {
            synth_recipe(&SynthRecipe::lmo()?, minutes, finetune_minutes, 0, &out, ship.as_deref())
        }
        Cmd::Objects => {
            let bin = build_release()?;
            run(&bin, &s(&["objects", "--out", &root().join("data/objects").to_string_lossy()]))
        }
        Cmd::Synth { args } => run(&build_release()?, &[vec!["synth".into()], args].concat()),
        Cmd::Train { args }
            if args.iter().any(|a| a == "--recipe" || a.starts_with("--recipe=")) =>
        {
            #[derive(Parser)]
            struct RecipeCli {
                #[command(flatten)]
                r: recipe::RecipeArgs,
            }
            let r =
                RecipeCli::try_parse_from(std::iter::once("xtask train".to_string()).chain(args))
                    .map_err(|e| anyhow::anyhow!("{e}"))?
                    .r;
            let (launcher, cmd) = recipe::launch(&r)?;
            match (launcher, r.dry_run) {
                (None, true) => {
                    println!("dkspose {}", cmd.join(" "));
                    Ok(())
                }
                (None, false) => run(&build_release()?, &cmd),
                (Some(l), true) => {
                    println!("bash {l} {}", cmd.join(" "));
                    Ok(())
                }
                // the launcher runs the CUDA build (scripts/cuda-toolchain.sh)
                (Some(l), false) => run(
                    std::path::Path::new("bash"),
                    &[vec![root().join(l).to_string_lossy().into_owned()], cmd].concat(),
                ),
            }
        }
        Cmd::Train { args } => run(&build_release()?, &[vec!["train".into()], args].concat()),
        Cmd::TrainFfb6d { args } => {
            run(&build_release()?, &[vec!["train-ffb6d".into()], args].concat())
        }
        Cmd::Eval { args } => run(&build_release()?, &[vec!["eval".into()], args].concat()),
        Cmd::Prepare { args } => {
            run(&build_release()?, &[vec!["dataset".into(), "check".into()], args].concat())
        }
        Cmd::Keypoints { args } => {
            run(&build_release()?, &[vec!["keypoints".into()], args].concat())
        }
        Cmd::Predict { args } => run(&build_release()?, &[vec!["predict".into()], args].concat()),
        Cmd::Ablate { table, preset, dataset, objects, seeds, steps, batch, out, results } => {
            let tables = match table.as_str() {
                "all" => vec![3, 4, 5, 6],
                t => vec![t
                    .parse::<u32>()
                    .ok()
                    .filter(|x| [3, 4, 5, 6].contains(x))
                    .with_context(|| format!("--table {t}: expected 3, 4, 5, 6 or all"))?],
            };
            let seeds = seeds
                .split(',')
                .map(|x| {
                    x.trim().parse::<u64>().with_context(|| format!("--seeds: '{x}' is not a seed"))
                })
                .collect::<Result<Vec<_>>>()?;
            ablate::ablate(&ablate::AblateOptions {
                tables,
                preset,
                dataset,
                objects,
                seeds,
                steps,
                batch,
                out,
                results,
            })
        }
        Cmd::Bench { args } if args.first().map(String::as_str) == Some("net") => {
            let reps = match args.get(1) {
                Some(r) => r.parse().with_context(|| format!("bench net {r}: repetitions"))?,
                None => 3,
            };
            bench_net::bench_net(reps, &root().join("target/bench-net"))
        }
        Cmd::Bench { args } => {
            let st = Command::new(cargo())
                .current_dir(root())
                .args(["bench", "-p", "dkspose-benches", "--bench", "pipeline"])
                .args(if args.is_empty() || args[0] == "--" { None } else { Some("--") })
                .args(&args)
                .status()
                .context("running cargo bench")?;
            if !st.success() {
                bail!("cargo bench failed ({st})");
            }
            Ok(())
        }
    }
}
