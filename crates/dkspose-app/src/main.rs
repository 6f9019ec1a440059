//! The `dkspose` command line: built-in objects, synthetic datasets, training,
//! evaluation and prediction. Heavy work: run from a release build (`cargo xtask ...`).

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};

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
    /// Train the full FFB6D / DKS-Net network (`--preset ffb6d-tiny|paper`) on a BOP split:
    /// Adam + CyclicLR, DKS weights, validation split, checkpoints, log and loss curve.
    TrainFfb6d(cli::ffb6d::Ffb6dTrainArgs),
    /// Check the FFB6D network on a device (a GPU in a `--features cuda` build) against
    /// PyTorch's references (the parity fixture) and time it.
    DeviceCheck(cli::ffb6d::DeviceCheckArgs),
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

mod cli;

use cli::data::*;
use cli::learn::*;
use cli::models::*;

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
        Cmd::TrainFfb6d(a) => cli::ffb6d::run_cli(a),
        Cmd::DeviceCheck(a) => cli::ffb6d::device_check(a),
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
