//! `dkspose train-ffb6d`: the command line of [`dkspose_app::train_ffb6d`].

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use dkspose_app::train_ffb6d::{train_ffb6d, Ffb6dTrainOptions};
use fusion_net::ffb6d::{Ffb6dConfig, Ffb6dMode, LossWeights};

/// `dkspose train-ffb6d`: command-line options (every config field overridable).
#[derive(Debug, Clone, clap::Args)]
pub struct Ffb6dTrainArgs {
    /// The training data (validation frames are held out of it).
    #[command(flatten)]
    pub data: super::DataArgs,
    /// Object set directory (`dkspose objects`).
    #[arg(long)]
    pub objects: PathBuf,
    /// Network preset: ffb6d-tiny (120×160, 1,536 points; `tiny` is accepted too) or
    /// paper (480×640, 12,800).
    #[arg(long, default_value = "ffb6d-tiny")]
    pub preset: String,
    /// Run directory (checkpoints, log.jsonl, loss.png, configs).
    #[arg(long)]
    pub out: PathBuf,
    /// Total optimiser steps (sets the CyclicLR period).
    #[arg(long, default_value_t = 1000)]
    pub steps: u64,
    /// Stop this call at this step (resume later with --resume).
    #[arg(long)]
    pub stop_at: Option<u64>,
    /// Frames per batch.
    #[arg(long, default_value_t = 2)]
    pub batch: usize,
    /// Frames held out of the split for validation.
    #[arg(long, default_value_t = 4)]
    pub val_frames: usize,
    /// Validate and checkpoint every N steps.
    #[arg(long, default_value_t = 100)]
    pub val_every: u64,
    /// Step checkpoints to keep.
    #[arg(long, default_value_t = 3)]
    pub keep: usize,
    /// Constant learning rate instead of FFB6D's CyclicLR.
    #[arg(long)]
    pub lr: Option<f64>,
    /// CyclicLR lower bound.
    #[arg(long, default_value_t = 1e-5)]
    pub lr_min: f64,
    /// CyclicLR upper bound.
    #[arg(long, default_value_t = 1e-3)]
    pub lr_max: f64,
    /// FFB6D's foreground mask instead of DKS-Net weights.
    #[arg(long)]
    pub no_dks: bool,
    /// DKS-selected points per frame (K).
    #[arg(long, default_value_t = 25)]
    pub dks_k: usize,
    /// Nearest-keypoint weights instead of DKS's selection: the points nearest to the
    /// mesh's 8 keypoints weigh 2. Not the paper's FPS8 row (that is FFB6D's own
    /// training, no DKS). `--fps8` is its former name.
    #[arg(long = "nearest-kp-weights", alias = "fps8")]
    pub fps8: bool,
    /// Batches over which the final network's BatchNorm statistics are re-estimated
    /// (0: keep the running statistics of training).
    #[arg(long, default_value_t = 25)]
    pub bn_recal: usize,
    /// Loss weights seg,kp,ctr (paper: 1,3,1; FFB6D's code: 2,1,1).
    #[arg(long, value_delimiter = ',', num_args = 3)]
    pub loss_weights: Option<Vec<f64>>,
    /// Points per frame (preset default when absent).
    #[arg(long)]
    pub points: Option<usize>,
    /// Image height (preset default when absent).
    #[arg(long)]
    pub height: Option<usize>,
    /// Image width (preset default when absent).
    #[arg(long)]
    pub width: Option<usize>,
    /// RandLA-Net widths d_out, 4 values.
    #[arg(long, value_delimiter = ',', num_args = 4)]
    pub d_out: Option<Vec<usize>>,
    /// Divisor of the CNN widths.
    #[arg(long)]
    pub width_div: Option<usize>,
    /// ResNet blocks per stage, 4 values.
    #[arg(long, value_delimiter = ',', num_args = 4)]
    pub resnet_blocks: Option<Vec<usize>>,
    /// Neighbours per point.
    #[arg(long)]
    pub k_n: Option<usize>,
    /// ffb6d (FFB6D's behaviour and quirks: raw 0..255 RGB, LogSoftmax on the decoder
    /// features; loads its released weights) or clean (normalised input, no LogSoftmax).
    #[arg(long, default_value = "ffb6d")]
    pub mode: String,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Continue from the newest checkpoint in OUT/checkpoints.
    #[arg(long)]
    pub resume: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Use at most this many frames.
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// No colour jitter / pixel noise.
    #[arg(long)]
    pub no_augment: bool,
    /// FFB6D's own augmentation instead: ColorJitter(0.2, 0.2, 0.2, 0.05) on every
    /// frame; on the frames of `synthetic=1` datasets HSV scaling, sharpen, motion
    /// and Gaussian blur, noise and a real training frame's background pasted into
    /// colour and missing depth.
    #[arg(long, conflicts_with = "no_augment")]
    pub augment_ffb6d: bool,
    /// Read the frames into memory when they take at most this many GiB (estimated),
    /// else read each frame from disk when it is drawn (datasets like YCB-Video's).
    #[arg(long, default_value_t = dkspose_app::train::default_memory_gb())]
    pub memory_gb: f64,
    /// Initialise the ResNet34 from torchvision's ImageNet weights: the state dict file
    /// torchvision downloads (`resnet34-b627a593.pth`, a zip `torch.save` file), or a
    /// safetensors file with torchvision's names. Files in PyTorch's pre-1.6 format are
    /// not readable: re-save them with a current `torch.save`. Needs full CNN widths
    /// (`--preset paper` or `--width-div 1`) and ResNet34 depth (3,4,6,3).
    #[arg(long)]
    pub init_backbone: Option<std::path::PathBuf>,
    /// Where the network trains: cpu, cuda or cuda:N (a build with `--features cuda`;
    /// see scripts/cuda-toolchain.sh). Resuming may change the device.
    #[arg(long, default_value = "cpu")]
    pub device: fusion_net::ComputeDevice,
    /// Data-parallel training over this many processes, one per GPU (a build with
    /// `--features nccl`); start one process per rank with its own `--rank` and
    /// `--device`, the same `--dist-init` and the same other flags, e.g. with
    /// `scripts/train-multi-gpu.sh`. The batch is per rank.
    #[arg(long, default_value_t = 1)]
    pub world_size: usize,
    /// This process's rank in `0..world-size` (rank 0 writes logs and checkpoints).
    #[arg(long, default_value_t = 0)]
    pub rank: usize,
    /// A fresh file path every rank can read, through which the ranks meet (with
    /// `--world-size 1` it runs the one rank through NCCL too, as a check).
    #[arg(long)]
    pub dist_init: Option<std::path::PathBuf>,
}

/// Runs `dkspose train-ffb6d` and prints the summary.
pub fn run_cli(a: &Ffb6dTrainArgs) -> Result<()> {
    let mut o = Ffb6dTrainOptions::new(Path::new(""), &a.objects, &a.out, &a.preset);
    o.data = a.data.sources()?;
    let mut net = Ffb6dConfig::preset(&a.preset, 2)?;
    if let Some(d) = &a.d_out {
        net.d_out = [d[0], d[1], d[2], d[3]];
    }
    if let Some(b) = &a.resnet_blocks {
        net.resnet_blocks = [b[0], b[1], b[2], b[3]];
    }
    if let Some(w) = a.width_div {
        net.width_div = w;
    }
    if let Some(k) = a.k_n {
        net.k_n = k;
    }
    net.mode = match a.mode.as_str() {
        "ffb6d" => Ffb6dMode::Ffb6dCompatible,
        "clean" => Ffb6dMode::Clean,
        m => anyhow::bail!("--mode {m}: expected ffb6d or clean"),
    };
    o.net = Some(net);
    o.steps = a.steps;
    o.stop_at = a.stop_at;
    o.batch = a.batch;
    o.val_frames = a.val_frames;
    o.val_every = a.val_every;
    o.keep = a.keep;
    o.lr = a.lr;
    o.lr_range = (a.lr_min, a.lr_max);
    o.dks = !a.no_dks;
    o.dks_k = a.dks_k;
    o.fps8 = a.fps8;
    o.bn_recal_batches = a.bn_recal;
    if let Some(w) = &a.loss_weights {
        o.loss = LossWeights { seg: w[0], kp: w[1], ctr: w[2] };
    }
    o.n_points = a.points.unwrap_or(o.n_points);
    o.image = (a.height.unwrap_or(o.image.0), a.width.unwrap_or(o.image.1));
    o.seed = a.seed;
    o.resume = a.resume;
    o.progress = !a.quiet;
    o.max_frames = a.max_frames;
    o.augment = !a.no_augment;
    o.augment_ffb6d = a.augment_ffb6d;
    o.memory_gb = a.memory_gb;
    o.init_backbone = a.init_backbone.clone();
    o.device = a.device;
    o.world_size = a.world_size;
    o.rank = a.rank;
    o.dist_init = a.dist_init.clone();
    let s = train_ffb6d(&o).with_context(|| format!("training FFB6D into {}", a.out.display()))?;
    let num =
        |v: Option<f64>| v.filter(|x| x.is_finite()).map_or("—".into(), |x| format!("{x:.4}"));
    let last = if s.new_steps > 0 { num(Some(s.final_loss)) } else { "— (no new steps)".into() };
    println!(
        "train-ffb6d: {} steps ({} new, {:.3} s/step), {} train / {} val frames, final loss {last}, \
         val {}, best val {}, {} parameters → {}",
        s.steps,
        s.new_steps,
        s.s_per_step,
        s.n_train,
        s.n_val,
        num(s.val_loss),
        num(s.best_val_loss),
        s.n_params,
        s.checkpoint.display()
    );
    Ok(())
}

/// `dkspose device-check`: the FFB6D network on a device, against PyTorch and timed.
#[derive(Debug, Clone, clap::Args)]
pub struct DeviceCheckArgs {
    /// The device to check: cpu, cuda or cuda:N.
    #[arg(long, default_value = "cuda")]
    pub device: fusion_net::ComputeDevice,
    /// The parity fixture's directory (FFB6D's PyTorch references: ffb6d_small.*).
    #[arg(long, required_unless_present = "no_parity")]
    pub parity: Option<PathBuf>,
    /// Timing only, no parity check.
    #[arg(long)]
    pub no_parity: bool,
    /// Only the eval-mode forward (skip the train-mode loss and gradients).
    #[arg(long)]
    pub no_train: bool,
    /// Sizes to time, `B,H,W,N` each (repeatable); none: no timing.
    #[arg(long, value_delimiter = ';')]
    pub time: Vec<String>,
    /// Timed repetitions per operation.
    #[arg(long, default_value_t = 10)]
    pub reps: usize,
    /// On the CPU, take the portable path (candle's own ops: what a GPU runs).
    #[arg(long)]
    pub portable: bool,
    /// Write report.json and report.md here.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs the check, prints the report, and fails when any comparison is out of
/// tolerance.
pub fn device_check(a: &DeviceCheckArgs) -> Result<()> {
    use fusion_net::ffb6d::device_check::{parity, timing};
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let run = || -> Result<_> {
        let t0 = std::time::Instant::now();
        let rows = match (&a.parity, a.no_parity) {
            (Some(dir), false) => parity(dir, a.device, !a.no_train)
                .with_context(|| format!("parity on {}", a.device))?,
            _ => Vec::new(),
        };
        let parity_s = t0.elapsed().as_secs_f64();
        let mut times = Vec::new();
        for spec in &a.time {
            let v: Vec<usize> = spec
                .split(',')
                .map(|x| x.trim().parse::<usize>())
                .collect::<Result<_, _>>()
                .with_context(|| format!("--time {spec}: expected B,H,W,N"))?;
            let [b, h, w, n] = v[..] else { anyhow::bail!("--time {spec}: expected B,H,W,N") };
            let cfg = Ffb6dConfig::paper(22);
            times.extend(
                timing(a.device, &cfg, (b, h, w, n), a.reps)
                    .with_context(|| format!("timing {spec} on {}", a.device))?,
            );
        }
        Ok((rows, parity_s, times))
    };
    let (rows, parity_s, times) =
        if a.portable { fusion_net::ffb6d::with_portable(run)? } else { run()? };
    let failed: Vec<&str> = rows.iter().filter(|r| !r.pass).map(|r| r.what.as_str()).collect();
    let mut md = format!(
        "# device check: {}{}\n",
        a.device,
        if a.portable { " (portable path)" } else { "" }
    );
    if !rows.is_empty() {
        md += &format!(
            "\nParity with PyTorch FFB6D (fixture B = 2, 120×160, 1,536 points, paper widths; \
             error = max |a − r| / max |r|), {parity_s:.1} s:\n\n| compared | error | tolerance \
             | |\n|---|---:|---:|---|\n"
        );
    }
    for r in &rows {
        md += &format!(
            "| {} | {:.3e} | {:.0e} | {} |\n",
            r.what,
            r.error,
            r.tol,
            if r.pass { "ok" } else { "FAIL" }
        );
    }
    if !times.is_empty() {
        md += "\n| timed (f32, random weights) | size | median ms | min ms | reps |\n|---|---|---:|---:|---:|\n";
        for t in &times {
            md += &format!(
                "| {} | {} | {:.1} | {:.1} | {} |\n",
                t.what, t.size, t.median_ms, t.min_ms, t.reps
            );
        }
    }
    print!("{md}");
    let json = serde_json::json!({
        "device": a.device.to_string(),
        "portable": a.portable,
        "parity": rows,
        "parity_s": parity_s,
        "timing": times,
    });
    std::fs::write(a.out.join("report.md"), &md)
        .with_context(|| format!("writing {}", a.out.display()))?;
    std::fs::write(a.out.join("report.json"), serde_json::to_string_pretty(&json)?)
        .with_context(|| format!("writing {}", a.out.display()))?;
    if !failed.is_empty() {
        anyhow::bail!(
            "{} of {} comparisons out of tolerance: {}",
            failed.len(),
            rows.len(),
            failed.join(", ")
        );
    }
    Ok(())
}
