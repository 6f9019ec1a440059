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
