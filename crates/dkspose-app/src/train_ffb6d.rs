//! Training driver of the full FFB6D network (`fusion_net::ffb6d`) on a BOP split.
//!
//! Frames are resampled once to the network's image size (RGB bilinear, depth and
//! masks nearest, intrinsics scaled), then every step draws fresh FFB6D inputs per
//! frame (`ffb6d_prep::prepare_ffb6d`: FFB6D's `choose`, normals, index pyramid),
//! per-point targets from the visible masks and GT poses, and colour augmentation.
//! The next batch is prepared on a worker thread while the network runs.
//!
//! Determinism and resume: the frame order of epoch `e` is a shuffle seeded with
//! `seed + e`, sample `s = step·batch + j` uses frame `order(s / n)[s mod n]` and a
//! preparation seed derived from `(seed, s)`; the trainer's checkpoint holds weights,
//! running statistics, Adam's moments, the step and its RNG, so `--resume` continues
//! exactly where the last checkpoint left off. A validation split (`val_frames`
//! frames held out from the training split, disjoint from it) is evaluated in eval
//! mode every `val_every` steps; its loss picks `best.safetensors`.
//!
//! Files in `out_dir`: `ffb6d_config.json` (network config), `train_ffb6d.json` (these
//! options), `checkpoints/ckpt-<step>.safetensors` (last `keep`),
//! `checkpoints/best.safetensors`, `log.jsonl` (one line per step, plus validation
//! lines) and `loss.png`.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Instant;

use dks_geom::Rgb8;
use fusion_net::ffb6d::optim::{AdamConfig, CyclicLr};
use fusion_net::ffb6d::train::{
    BnMomentum, CheckpointDir, Ffb6dBatch, Ffb6dSample, Ffb6dTrainConfig, Ffb6dTrainer, LrSchedule,
};
use fusion_net::ffb6d::{Ffb6dConfig, LossWeights};
use fusion_net::DksConfig;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use rgbd_io::Frame;
use serde::{Deserialize, Serialize};

use crate::data::{open_sources, DataSource, Sampler, TrainFrames};
use crate::plot::{LineChart, Series, PALETTE};
use crate::train::{io_err, write_json};
use anyhow::Result;
use dkspose::objects::ObjectSet;
use dkspose::prep::fps8_weights;
use dkspose::prep_ffb6d::{prepare_resized, resize_frame, Ffb6dPrepConfig};
use fusion_net::NetSample;

/// Options of an FFB6D training run (saved as `train_ffb6d.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Ffb6dTrainOptions {
    /// The datasets to train on (validation frames are held out of them).
    pub data: Vec<DataSource>,
    /// Object set directory.
    pub objects_dir: PathBuf,
    /// Run directory.
    pub out_dir: PathBuf,
    /// Network preset (`ffb6d-tiny` / `paper`) unless `net` is given.
    pub preset: String,
    /// Full network config (overrides `preset`; `n_classes`/`n_kps` are always taken
    /// from the object set).
    pub net: Option<Ffb6dConfig>,
    /// Network image size (H, W), multiples of 8.
    pub image: (usize, usize),
    /// Points per frame.
    pub n_points: usize,
    /// Total optimiser steps (also sets the CyclicLR period: total/6 per half cycle).
    pub steps: u64,
    /// Stop this call after this step (checkpointed; `--resume` continues), while the
    /// schedule still follows `steps`.
    pub stop_at: Option<u64>,
    /// Frames per batch.
    pub batch: usize,
    /// Frames held out for validation.
    pub val_frames: usize,
    /// Validate (and checkpoint) every this many steps (0: only at the end).
    pub val_every: u64,
    /// Step checkpoints to keep.
    pub keep: usize,
    /// Constant learning rate instead of FFB6D's CyclicLR.
    pub lr: Option<f64>,
    /// CyclicLR bounds (FFB6D: 1e-5, 1e-3).
    pub lr_range: (f64, f64),
    /// DKS-Net loss weights (K = 25, 2/0/1); false: FFB6D's foreground mask.
    pub dks: bool,
    /// DKS-selected points per frame (the paper's K; Table 4 tries 10 / 25 / 50).
    #[serde(default = "default_dks_k")]
    pub dks_k: usize,
    /// Batches of training frames over which the final network's BatchNorm statistics
    /// are re-estimated (precise BN; 0: keep FFB6D's running statistics).
    #[serde(default = "default_recal")]
    pub bn_recal_batches: usize,
    /// The paper's FPS8 baseline weights instead of DKS (Table 4).
    #[serde(default)]
    pub fps8: bool,
    /// Loss term weights.
    pub loss: LossWeights,
    /// Seed of initialisation, data order, sampling and augmentation.
    pub seed: u64,
    /// Continue from the newest checkpoint in `out_dir/checkpoints`.
    pub resume: bool,
    /// Show a progress bar.
    pub progress: bool,
    /// Use at most this many frames of the split.
    pub max_frames: Option<usize>,
    /// Colour jitter and pixel noise on training frames.
    pub augment: bool,
    /// FFB6D's own treatment instead ([`crate::augment`]): ColorJitter on every
    /// frame, its synthetic-frame effects and real-background paste on the frames of
    /// `synthetic` sources.
    #[serde(default)]
    pub augment_ffb6d: bool,
    /// Frames are read into memory when they take at most this many GiB (estimated
    /// from each source's first frame), else read from disk each time one is drawn.
    #[serde(default = "crate::train::default_memory_gb")]
    pub memory_gb: f64,
    /// A torchvision ResNet34 state dict (`.pth` or safetensors) for the ResNet of a
    /// fresh run (ImageNet initialisation, as in the paper); the rest is random.
    #[serde(default)]
    pub init_backbone: Option<PathBuf>,
    /// Where the network trains: the CPU or a CUDA GPU (a `--features cuda` build).
    /// Data preparation and DKS stay on the CPU; a checkpoint resumes on any device.
    #[serde(default)]
    pub device: fusion_net::ComputeDevice,
    /// Data-parallel training: the number of processes (one per GPU, each with its own
    /// `device`), 1 for a plain run. Each step draws `batch` frames per rank.
    #[serde(default = "one")]
    pub world_size: usize,
    /// This process's rank, `0..world_size`; rank 0 alone validates and writes logs,
    /// checkpoints and plots.
    #[serde(default)]
    pub rank: usize,
    /// The file through which the ranks of a data-parallel run find each other (rank
    /// 0 writes NCCL's id there): a fresh path that every rank can read.
    #[serde(default)]
    pub dist_init: Option<PathBuf>,
}

fn one() -> usize {
    1
}

impl Ffb6dTrainOptions {
    /// Defaults for a preset: `ffb6d-tiny` 120×160 / 1,536 points, `paper` 480×640 /
    /// 12,800.
    pub fn new(dataset: &Path, objects_dir: &Path, out_dir: &Path, preset: &str) -> Self {
        let (image, n_points) = if preset == "paper" {
            ((480, 640), 12_800)
        } else {
            (fusion_net::ffb6d::TINY_IMAGE, fusion_net::ffb6d::TINY_POINTS)
        };
        Self {
            data: vec![DataSource::bop(dataset, "train")],
            objects_dir: objects_dir.to_path_buf(),
            out_dir: out_dir.to_path_buf(),
            preset: preset.into(),
            net: None,
            image,
            n_points,
            steps: 1000,
            stop_at: None,
            batch: 2,
            val_frames: 4,
            val_every: 100,
            keep: 3,
            lr: None,
            lr_range: (1e-5, 1e-3),
            dks: true,
            dks_k: 25,
            fps8: false,
            bn_recal_batches: 25,
            loss: LossWeights::paper(),
            seed: 0,
            resume: false,
            progress: true,
            max_frames: None,
            augment: true,
            augment_ffb6d: false,
            memory_gb: crate::train::default_memory_gb(),
            init_backbone: None,
            device: fusion_net::ComputeDevice::Cpu,
            world_size: 1,
            rank: 0,
            dist_init: None,
        }
    }
}

fn default_dks_k() -> usize {
    25
}

fn default_recal() -> usize {
    25
}

/// What a run reports (also written as `summary.json` in the run directory).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Ffb6dTrainSummary {
    /// Steps completed in total (resumed runs included).
    pub steps: u64,
    /// Steps run by this call.
    pub new_steps: u64,
    /// Last training loss.
    pub final_loss: f64,
    /// Last validation loss.
    pub val_loss: Option<f64>,
    /// Best validation loss.
    pub best_val_loss: Option<f64>,
    /// Mean seconds per step of this call (data preparation overlapped).
    pub s_per_step: f64,
    /// Wall time of this call (s), data loading and BatchNorm re-estimation included.
    #[serde(default)]
    pub elapsed_s: f64,
    /// Training / validation frames.
    pub n_train: usize,
    pub n_val: usize,
    /// Parameters of the network.
    pub n_params: usize,
    /// Newest checkpoint.
    pub checkpoint: PathBuf,
}

/// Batches of `batch` frames of `ids` (in order) with targets and no augmentation; the
/// sample at position `(batch index, slot)` of frame `fi` is prepared with
/// `seed_of(batch index, slot, fi)`.
#[allow(clippy::too_many_arguments)]
fn fixed_batches(
    frames: &TrainFrames,
    ids: &[usize],
    objects: &ObjectSet,
    opts: &Ffb6dTrainOptions,
    k_n: usize,
    net_cfg: &Ffb6dConfig,
    seed_of: impl Fn(usize, usize, usize) -> u64 + Sync,
) -> Result<Vec<Ffb6dBatch>> {
    ids.chunks(opts.batch)
        .enumerate()
        .map(|(bi, c)| {
            let s = c
                .par_iter()
                .enumerate()
                .map(|(j, &fi)| {
                    let f = frames.frame(fi)?;
                    frame_sample(&f, objects, opts.n_points, k_n, seed_of(bi, j, fi))
                })
                .collect::<Result<Vec<_>>>()?;
            Ok(Ffb6dBatch::from_samples(&s, net_cfg)?)
        })
        .collect()
}

/// Augmentation of a training frame's RGB, in place: with probability 0.3 a synthetic
/// background pasted behind the objects (every pixel outside the GT visible masks gets
/// a random smooth colour field with stripes; depth is untouched), then random
/// per-channel gain/offset and per-pixel noise, and with probability 0.3 a 3×3 box blur.
fn augment(frame: &mut Frame, rng: &mut ChaCha8Rng) {
    if rng.random_bool(0.3) {
        paste_background(frame, rng);
    }
    jitter_noise(&mut frame.rgb, rng);
    if rng.random_bool(0.3) {
        box_blur3(&mut frame.rgb);
    }
}

/// Replaces the pixels outside every GT visible mask with a random background: a
/// bilinear blend of four random corner colours plus sinusoidal stripes of random
/// direction, period and contrast.
fn paste_background(frame: &mut Frame, rng: &mut ChaCha8Rng) {
    let (w, h) = (frame.rgb.width, frame.rgb.height);
    let mut object = vec![false; w * h];
    for g in &frame.gt {
        if let Some(m) = g.mask_visib.as_ref().filter(|m| m.data.len() == w * h) {
            for (o, &v) in object.iter_mut().zip(&m.data) {
                *o |= v;
            }
        }
    }
    let corners: [[f32; 3]; 4] =
        std::array::from_fn(|_| std::array::from_fn(|_| rng.random_range(0.0..255.0)));
    let angle = rng.random_range(0.0..std::f32::consts::PI);
    let period = rng.random_range(4.0f32..40.0);
    let contrast = rng.random_range(0.0f32..60.0);
    let (ca, sa) = (angle.cos(), angle.sin());
    for v in 0..h {
        for u in 0..w {
            let i = v * w + u;
            if object[i] {
                continue;
            }
            let (x, y) = (u as f32 / w.max(2) as f32, v as f32 / h.max(2) as f32);
            let phase = (u as f32 * ca + v as f32 * sa) / period * std::f32::consts::TAU;
            let stripe = contrast * phase.sin();
            for c in 0..3 {
                let top = corners[0][c] * (1.0 - x) + corners[1][c] * x;
                let bot = corners[2][c] * (1.0 - x) + corners[3][c] * x;
                let val = top * (1.0 - y) + bot * y + stripe;
                frame.rgb.data[i * 3 + c] = val.clamp(0.0, 255.0) as u8;
            }
        }
    }
}

/// 3×3 box blur (edge pixels average their in-image neighbours), in place.
fn box_blur3(rgb: &mut Rgb8) {
    let (w, h) = (rgb.width, rgb.height);
    let src = rgb.data.clone();
    for v in 0..h {
        for u in 0..w {
            for c in 0..3 {
                let (mut sum, mut cnt) = (0u32, 0u32);
                for y in v.saturating_sub(1)..(v + 2).min(h) {
                    for x in u.saturating_sub(1)..(u + 2).min(w) {
                        sum += u32::from(src[(y * w + x) * 3 + c]);
                        cnt += 1;
                    }
                }
                rgb.data[(v * w + u) * 3 + c] = ((sum + cnt / 2) / cnt) as u8;
            }
        }
    }
}

/// Random per-channel gain/offset and per-pixel noise, in place.
fn jitter_noise(rgb: &mut Rgb8, rng: &mut ChaCha8Rng) {
    let gain: [f32; 3] = std::array::from_fn(|_| rng.random_range(0.8..1.2));
    let off: [f32; 3] = std::array::from_fn(|_| rng.random_range(-12.0..12.0));
    let noise = rng.random_range(0.0f32..6.0);
    for px in rgb.data.chunks_exact_mut(3) {
        for c in 0..3 {
            let n = if noise > 0.0 { rng.random_range(-noise..noise) } else { 0.0 };
            px[c] = (px[c] as f32 * gain[c] + off[c] + n).clamp(0.0, 255.0) as u8;
        }
    }
}

/// One frame (already at the network size) → an FFB6D sample with targets.
pub fn frame_sample(
    frame: &Frame,
    objects: &ObjectSet,
    n_points: usize,
    k_n: usize,
    seed: u64,
) -> Result<Ffb6dSample> {
    Ok(frame_sample_weighted(frame, objects, n_points, k_n, seed, false)?.0)
}

/// [`frame_sample`] plus, with `fps8`, the paper's FPS8 baseline weights (the point
/// nearest to each GT keypoint 2, other foreground 1, background 0; N values; empty
/// without `fps8`).
pub fn frame_sample_weighted(
    frame: &Frame,
    objects: &ObjectSet,
    n_points: usize,
    k_n: usize,
    seed: u64,
    fps8: bool,
) -> Result<(Ffb6dSample, Vec<f32>)> {
    let (w, h) = (frame.depth.width, frame.depth.height);
    let cfg = Ffb6dPrepConfig { n_points, k_n, height: h, width: w };
    let p = prepare_resized(frame, (w, h), objects, &cfg, true, seed)?;
    let weights =
        if fps8 { fps8_weights(&p, frame, objects, &DksConfig::default())? } else { Vec::new() };
    match p.input {
        NetSample::Ffb6d(s) => Ok((*s, weights)),
        NetSample::Compact(_) => {
            Err(crate::data_err("FFB6D preparation gave a small-network input".into()))
        }
    }
}

/// SplitMix64 of `x` (seed derivation).
fn mix(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[derive(Debug, Serialize)]
struct LogLine {
    step: u64,
    all: f64,
    seg: f64,
    kp: f64,
    ctr: f64,
    acc: f64,
    lr: f64,
    n_selected: usize,
    s_per_step: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    val: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    val_acc: Option<f64>,
}

/// Runs (or resumes) a training run; see the module docs.
pub fn train_ffb6d(opts: &Ffb6dTrainOptions) -> Result<Ffb6dTrainSummary> {
    if opts.batch == 0 || opts.steps == 0 {
        return Err(crate::data_err(format!(
            "train-ffb6d: batch {} and steps {} must be positive",
            opts.batch, opts.steps
        )));
    }
    let t_call = Instant::now();
    std::fs::create_dir_all(&opts.out_dir).map_err(io_err(&opts.out_dir))?;
    let objects = ObjectSet::load(&opts.objects_dir)?;
    let mut net_cfg = match &opts.net {
        Some(c) => c.clone(),
        None => Ffb6dConfig::preset(&opts.preset, objects.n_classes())?,
    };
    net_cfg.n_classes = objects.n_classes();
    net_cfg.n_kps = objects.n_kps();
    net_cfg.validate()?;
    let (h, w) = opts.image;
    let data = open_sources(&opts.data, &objects, opts.max_frames, opts.memory_gb)?;
    let n_frames = data.len();
    if n_frames <= opts.val_frames {
        return Err(crate::data_err(format!(
            "{} frames with objects in {}; need more than the {} validation frames",
            n_frames,
            opts.data.iter().map(DataSource::describe).collect::<Vec<_>>().join(" + "),
            opts.val_frames
        )));
    }
    let ranges = data.ranges.clone();
    let frames = data.map_frames(Box::new(move |f| resize_frame(&f, w, h)));
    // Disjoint validation split: a seeded shuffle, the first `val_frames` held out.
    let mut ids: Vec<usize> = (0..frames.len()).collect();
    ids.shuffle(&mut ChaCha8Rng::seed_from_u64(opts.seed ^ 0x0005_EED0_F7A1));
    let val_ids: Vec<usize> = ids[..opts.val_frames].to_vec();
    let mut train_ids: Vec<usize> = ids[opts.val_frames..].to_vec();
    train_ids.sort_unstable();
    // Per source, its training frames (global indices), for the weighted sampler.
    let train_by_source: Vec<Vec<usize>> = ranges
        .iter()
        .map(|r| train_ids.iter().copied().filter(|i| r.contains(i)).collect())
        .collect();
    if let Some(s) = train_by_source.iter().position(Vec::is_empty) {
        return Err(crate::data_err(format!(
            "{}: every frame went to validation; lower --val-frames",
            opts.data[s].describe()
        )));
    }
    let sizes: Vec<usize> = train_by_source.iter().map(Vec::len).collect();
    let weights: Vec<f64> = opts.data.iter().map(|d| d.weight).collect();
    let sampler = Sampler::new(&sizes, &weights, opts.seed)?;
    let k_n = net_cfg.k_n;
    // Fail early, naming the frame, if a frame cannot be prepared.
    frame_sample(&*frames.frame(train_ids[0])?, &objects, opts.n_points, k_n, 0)?;
    let val_batches =
        fixed_batches(&frames, &val_ids, &objects, opts, k_n, &net_cfg, |_, _, fi| mix(fi as u64))?;

    if opts.world_size == 0 || opts.rank >= opts.world_size {
        return Err(crate::data_err(format!(
            "train-ffb6d: rank {} of a world of {} processes",
            opts.rank, opts.world_size
        )));
    }
    let (world, rank) = (opts.world_size as u64, opts.rank as u64);
    let lead = rank == 0;
    if lead {
        write_json(&opts.out_dir.join("ffb6d_config.json"), &net_cfg)?;
        // The options as run: the network config with the object set's class and
        // keypoint counts filled in, not the preset's placeholders.
        let as_run = Ffb6dTrainOptions { net: Some(net_cfg.clone()), rank: 0, ..opts.clone() };
        write_json(&opts.out_dir.join("train_ffb6d.json"), &as_run)?;
    }

    let cdir = CheckpointDir::new(&opts.out_dir.join("checkpoints"), opts.keep)?;
    let mut recalibrated = false;
    let mut trainer = match (opts.resume, cdir.latest()?) {
        (true, Some(p)) => {
            let (t, extra) = Ffb6dTrainer::load_on(&p, opts.device)?;
            recalibrated = extra["bn_recalibrated"].as_bool() == Some(true);
            if t.net().config() != &net_cfg {
                return Err(crate::data_err(format!(
                    "{}: checkpoint network config differs from this run's",
                    p.display()
                )));
            }
            t
        }
        _ => {
            let lr = match opts.lr {
                Some(l) => LrSchedule::Constant(l),
                None => LrSchedule::Cyclic(CyclicLr {
                    base_lr: opts.lr_range.0,
                    max_lr: opts.lr_range.1,
                    ..CyclicLr::ffb6d(opts.steps)
                }),
            };
            let tcfg = Ffb6dTrainConfig {
                loss: opts.loss,
                dks: (opts.dks && !opts.fps8)
                    .then(|| DksConfig { k: opts.dks_k, ..DksConfig::default() }),
                lr,
                adam: AdamConfig::default(),
                bn_momentum: BnMomentum::Ffb6d,
                seed: opts.seed,
            };
            match &opts.init_backbone {
                None => Ffb6dTrainer::new_on(
                    &net_cfg,
                    tcfg,
                    &fusion_net::ffb6d::WeightSource::Random { seed: opts.seed },
                    opts.device,
                )?,
                Some(b) => {
                    let src = fusion_net::ffb6d::WeightSource::RandomWithBackbone {
                        seed: opts.seed,
                        backbone: b.clone(),
                    };
                    Ffb6dTrainer::new_on(&net_cfg, tcfg, &src, opts.device)?
                }
            }
        }
    };
    // a group of one rank through NCCL too when --dist-init is given (to test it)
    let group = if opts.world_size > 1 || opts.dist_init.is_some() {
        let init = opts.dist_init.as_deref().ok_or_else(|| {
            crate::data_err("train-ffb6d: a data-parallel run needs --dist-init FILE".into())
        })?;
        trainer.nccl_group(opts.rank, opts.world_size, init, 600.0)?
    } else {
        fusion_net::ffb6d::dist::Collective::single()
    };
    let n_params = trainer.net().n_params();
    let start = trainer.step_count();
    let log_path = opts.out_dir.join("log.jsonl");
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(io_err(&log_path))?;

    let bar = if opts.progress && lead {
        indicatif::ProgressBar::new(opts.steps)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "ffb6d [{elapsed_precise}] {bar:25} {pos}/{len} {per_sec} {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_position(start);

    let evaluate = |tr: &Ffb6dTrainer| -> Result<(f64, f64)> {
        let mut l = 0.0;
        let mut a = 0.0;
        for b in &val_batches {
            let s = tr.evaluate(b)?;
            l += s.all;
            a += s.acc;
        }
        let n = val_batches.len().max(1) as f64;
        Ok((l / n, a / n))
    };

    let (tx, rx) = mpsc::sync_channel::<Result<Vec<(Ffb6dSample, Vec<f32>)>>>(2);
    let t0 = Instant::now();
    let mut last = None;
    let mut last_val = None;
    let end = opts.stop_at.map_or(opts.steps, |s| s.min(opts.steps));
    let (batch, seed, n_pts, aug, fps8) =
        (opts.batch, opts.seed, opts.n_points, opts.augment, opts.fps8);
    let ffb6d_aug = opts.augment_ffb6d;
    // Backgrounds come from training frames only, never from validation frames.
    let mut backgrounds = crate::train::Backgrounds::new(frames.len(), &ranges, &opts.data);
    backgrounds.retain_real(|i| train_ids.binary_search(&i).is_ok());
    let result = std::thread::scope(|scope| -> Result<()> {
        let frames = &frames;
        let backgrounds = &backgrounds;
        let objects = &objects;
        let train_by_source = &train_by_source;
        let mut sampler = sampler;
        // rank r of W takes samples (step·W + r)·batch … + batch − 1 of the sequence
        let b64 = batch as u64;
        sampler.skip((start * world + rank) * b64);
        scope.spawn(move || {
            for step in start..end {
                let picks: Vec<(u64, usize)> = (0..b64)
                    .map(|j| {
                        let (src, i) = sampler.next_frame();
                        ((step * world + rank) * b64 + j, train_by_source[src][i])
                    })
                    .collect();
                sampler.skip((world - 1) * b64);
                let samples = picks
                    .par_iter()
                    .map(|&(s, fi)| {
                        let ps = mix(seed ^ mix(s));
                        let mut rng = ChaCha8Rng::seed_from_u64(ps);
                        let frame = frames.frame(fi)?;
                        if ffb6d_aug {
                            let mut f = frame.into_owned();
                            backgrounds.apply(frames, fi, &mut f, &mut rng)?;
                            frame_sample_weighted(&f, objects, n_pts, k_n, rng.random(), fps8)
                        } else if aug {
                            let mut f = frame.into_owned();
                            augment(&mut f, &mut rng);
                            frame_sample_weighted(&f, objects, n_pts, k_n, rng.random(), fps8)
                        } else {
                            frame_sample_weighted(&frame, objects, n_pts, k_n, rng.random(), fps8)
                        }
                    })
                    .collect::<Result<Vec<_>>>();
                if tx.send(samples).is_err() {
                    return; // the trainer stopped
                }
            }
        });
        for step in start..end {
            let samples = rx
                .recv()
                .map_err(|_| crate::data_err("train-ffb6d: the data worker stopped".into()))??;
            let (samples, weights): (Vec<_>, Vec<_>) = samples.into_iter().unzip();
            let mut b = Ffb6dBatch::from_samples(&samples, &net_cfg)?;
            if fps8 {
                b.loss_weights = Some(weights);
            }
            let ts = Instant::now();
            let s = trainer.step_synced(&b, &group)?;
            let dt = ts.elapsed().as_secs_f64();
            let done = step + 1;
            last = Some(s.all);
            if !lead {
                continue;
            }
            let validate = (opts.val_every > 0 && done % opts.val_every == 0) || done == end;
            let (val, val_acc) = if validate && !val_batches.is_empty() {
                let (l, a) = evaluate(&trainer)?;
                (Some(l), Some(a))
            } else {
                (None, None)
            };
            let line = LogLine {
                step: done,
                all: s.all,
                seg: s.seg,
                kp: s.kp,
                ctr: s.ctr,
                acc: s.acc,
                lr: s.lr,
                n_selected: s.n_selected,
                s_per_step: dt,
                val,
                val_acc,
            };
            if let Ok(j) = serde_json::to_string(&line) {
                writeln!(log, "{j}").map_err(io_err(&log_path))?;
            }
            if validate {
                cdir.save(&trainer, val, serde_json::json!({ "val_loss": val }))?;
                if val.is_some() {
                    last_val = val;
                }
            }
            bar.set_position(done);
            bar.set_message(format!(
                "loss {:.3} seg {:.3} kp {:.4} ctr {:.4} lr {:.1e}",
                s.all, s.seg, s.kp, s.ctr, s.lr
            ));
        }
        drop(rx);
        Ok(())
    });
    result?;
    bar.finish_and_clear();
    // A resumed checkpoint's re-estimation counts only if no step ran since.
    let recalibrated = recalibrated && trainer.step_count() == start;
    if lead && trainer.step_count() == opts.steps && opts.bn_recal_batches > 0 && !recalibrated {
        // Precise BN for the final network: running statistics averaged over training
        // batches (no augmentation, fixed seeds) with the final weights.
        let picks: Vec<usize> = (0..opts.bn_recal_batches * opts.batch)
            .map(|i| train_ids[i % train_ids.len()])
            .collect();
        let batches = fixed_batches(&frames, &picks, &objects, opts, k_n, &net_cfg, |bi, j, _| {
            mix((bi * 64 + j) as u64)
        })?;
        trainer.recalibrate_bn(&batches)?;
        let val = if val_batches.is_empty() { None } else { Some(evaluate(&trainer)?.0) };
        cdir.save(&trainer, val, serde_json::json!({ "val_loss": val, "bn_recalibrated": true }))?;
        let line = serde_json::json!({
            "step": trainer.step_count(),
            "bn_recalibrated_batches": opts.bn_recal_batches,
            "val_before_recal": last_val,
            "val": val,
        });
        writeln!(log, "{line}").map_err(io_err(&log_path))?;
        eprintln!(
            "train-ffb6d: BatchNorm statistics re-estimated over {} batches: validation loss {:?} -> {:?}",
            opts.bn_recal_batches, last_val, val
        );
        if val.is_some() {
            last_val = val;
        }
    }
    let new_steps = trainer.step_count() - start;
    if lead {
        plot_log(&log_path, &opts.out_dir.join("loss.png"))?;
    }
    let checkpoint = cdir.latest()?.unwrap_or_else(|| cdir.path_of(trainer.step_count()));
    let summary = Ffb6dTrainSummary {
        steps: trainer.step_count(),
        new_steps,
        final_loss: last.unwrap_or(f64::NAN),
        val_loss: last_val,
        best_val_loss: cdir.best_loss(),
        s_per_step: if new_steps > 0 { t0.elapsed().as_secs_f64() / new_steps as f64 } else { 0.0 },
        elapsed_s: t_call.elapsed().as_secs_f64(),
        n_train: train_ids.len(),
        n_val: val_ids.len(),
        n_params,
        checkpoint,
    };
    if lead {
        write_json(&opts.out_dir.join("summary.json"), &summary)?;
    }
    Ok(summary)
}

/// Draws `loss.png` from a run's `log.jsonl`: training loss (log scale) and
/// validation loss against the step.
pub fn plot_log(log: &Path, png: &Path) -> Result<()> {
    let text = std::fs::read_to_string(log).map_err(io_err(log))?;
    let mut train = Vec::new();
    let mut val = Vec::new();
    for (i, l) in text.lines().enumerate() {
        let v: serde_json::Value = serde_json::from_str(l)
            .map_err(|e| crate::data_err(format!("{} line {}: {e}", log.display(), i + 1)))?;
        let step = v["step"].as_f64().unwrap_or(0.0);
        if let Some(a) = v["all"].as_f64() {
            train.push((step, a));
        }
        if let Some(a) = v["val"].as_f64() {
            val.push((step, a));
        }
    }
    let chart = LineChart {
        title: "FFB6D training loss".into(),
        x_label: "step".into(),
        y_label: "loss".into(),
        log_y: true,
        series: vec![
            Series { name: "train".into(), color: PALETTE[0], points: train },
            Series { name: "validation".into(), color: PALETTE[1], points: val },
        ],
        ..Default::default()
    };
    chart.write_png(png, 640, 400)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rgbd_io::BopDataset;

    fn tmp(name: &str) -> PathBuf {
        let p = std::env::temp_dir().join(format!("dkspose-ffb6d-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        p
    }

    /// Every index tensor of a training sample prepared from a rendered frame, checked
    /// by brute force: points are their pixels back-projected, each level is a prefix of
    /// the one above, self neighbours are k-nearest, pooling rows are the neighbours of
    /// the kept points, interpolation is 1-NN into the next level, and the fusion
    /// indices (pixel → nearest point, point → k nearest pixels) use the stride-s grid
    /// of pixels `(r·s, c·s)` at every encoder stage.
    #[test]
    fn ffb6d_sample_indices_agree_with_brute_force() {
        let root = tmp("idx");
        let objects_dir = root.join("objects");
        dks_synth::objects::write_builtin_objects(&objects_dir).unwrap();
        let objects = ObjectSet::load(&objects_dir).unwrap();
        let ds = root.join("ds");
        let cfg = dks_synth::scene::SynthConfig {
            n_scenes: 1,
            views_per_scene: 1,
            seed: 11,
            ..Default::default()
        };
        dks_synth::scene::write_dataset_root(&ds, &cfg, &objects.models()).unwrap();
        dks_synth::scene::generate_dataset(&cfg, &objects.models(), &ds.join("train"), &|_, _| {})
            .unwrap();
        let f = BopDataset::open(&ds).unwrap().load_frame("train", 0, 0).unwrap();
        let f = resize_frame(&f, 160, 120);
        let (k, n0) = (8usize, 512usize);
        let s = frame_sample(&f, &objects, n0, k, 3).unwrap();
        let (h, w) = (s.height, s.width);
        let n: Vec<usize> = (0..5).map(|l| n0 >> (2 * l)).collect();
        let d2 = |a: &[f32], b: &[f32]| -> f64 {
            (0..3).map(|c| (f64::from(a[c]) - f64::from(b[c])).powi(2)).sum()
        };
        let kk = f.intrinsics;
        let px = |p: usize| -> [f32; 3] {
            let z = f64::from(f.depth.data[p]);
            if z <= 0.0 {
                return [0.0; 3];
            }
            let (u, v) = ((p % w) as f64, (p / w) as f64);
            [((u - kk.cx) * z / kk.fx) as f32, ((v - kk.cy) * z / kk.fy) as f32, z as f32]
        };
        for (i, &p) in s.choose.iter().enumerate() {
            let q = px(p as usize);
            assert!(d2(&s.cld_xyz[0][i * 3..i * 3 + 3], &q) < 1e-12, "point {i} vs its pixel");
            for c in 0..3 {
                assert_eq!(s.cld_rgb_nrm[c * n0 + i], s.cld_xyz[0][i * 3 + c]);
            }
        }
        // Level l's points; level 4 is the prefix of level 3.
        let level = |l: usize| -> &[f32] { &s.cld_xyz[l.min(3)][..n[l] * 3] };
        // Is `got` among the k nearest of `q` in `pts` (distance ≤ the k-th smallest)?
        let in_knn = |q: &[f32], pts: &[f32], got: usize, k: usize| -> bool {
            let mut d: Vec<f64> = pts.chunks_exact(3).map(|p| d2(q, p)).collect();
            let dg = d[got];
            d.sort_by(f64::total_cmp);
            dg <= d[k - 1]
        };
        for l in 0..4 {
            let (x, xn) = (level(l), level(l + 1));
            assert_eq!(&x[..n[l + 1] * 3], xn, "level {} is a prefix of level {l}", l + 1);
            for i in 0..n[l] {
                let q = &x[i * 3..i * 3 + 3];
                let row = &s.cld_nei_idx[l][i * k..(i + 1) * k];
                assert!(row.iter().all(|&j| in_knn(q, x, j as usize, k)), "nei l{l} p{i}");
                let j = s.cld_interp_idx[l][i] as usize;
                assert!(in_knn(q, xn, j, 1), "interp l{l} p{i}");
            }
            assert_eq!(s.cld_sub_idx[l], s.cld_nei_idx[l][..n[l + 1] * k]);
            // Encoder fusion l: the stride-[4, 8, 8, 8] grid against level l + 1.
            let st = if l == 0 { 4 } else { 8 };
            let (gh, gw) = (h / st, w / st);
            let grid: Vec<f32> =
                (0..gh * gw).flat_map(|g| px((g / gw) * st * w + (g % gw) * st)).collect();
            for g in 0..gh * gw {
                let j = s.p2r_ds_nei_idx[l][g] as usize;
                assert!(in_knn(&grid[g * 3..g * 3 + 3], xn, j, 1), "p2r l{l} pixel {g}");
            }
            for j in 0..n[l + 1] {
                let row = &s.r2p_ds_nei_idx[l][j * k..(j + 1) * k];
                let q = &xn[j * 3..j * 3 + 3];
                assert!(row.iter().all(|&g| in_knn(q, &grid, g as usize, k)), "r2p l{l} p{j}");
            }
        }
        std::fs::remove_dir_all(&root).unwrap();
    }

    /// A small generated dataset, a micro network: a run, its files, and a resumed run
    /// that continues to the same weights as an uninterrupted one.
    #[test]
    fn runs_logs_checkpoints_and_resumes_exactly() {
        let root = tmp("run");
        let objects_dir = root.join("objects");
        dks_synth::objects::write_builtin_objects(&objects_dir).unwrap();
        let objects = ObjectSet::load(&objects_dir).unwrap();
        let ds = root.join("ds");
        let cfg = dks_synth::scene::SynthConfig {
            n_scenes: 2,
            views_per_scene: 3,
            seed: 4,
            ..Default::default()
        };
        dks_synth::scene::write_dataset_root(&ds, &cfg, &objects.models()).unwrap();
        dks_synth::scene::generate_dataset(&cfg, &objects.models(), &ds.join("train"), &|_, _| {})
            .unwrap();
        // 512 points: levels 512/128/32/8/2, so k = 8 neighbours.
        let micro = Ffb6dConfig {
            k_n: 8,
            d_out: [4, 4, 8, 8],
            width_div: 8,
            resnet_blocks: [1, 1, 1, 1],
            ..Ffb6dConfig::tiny(2)
        };
        let base = Ffb6dTrainOptions {
            net: Some(micro),
            n_points: 512,
            steps: 4,
            val_frames: 2,
            val_every: 2,
            keep: 2,
            progress: false,
            seed: 3,
            bn_recal_batches: 2,
            ..Ffb6dTrainOptions::new(&ds, &objects_dir, &root.join("a"), "ffb6d-tiny")
        };
        // Background paste keeps every object pixel and changes the background.
        {
            let f0 = BopDataset::open(&ds).unwrap().load_frame("train", 0, 1).unwrap();
            let mut f1 = f0.clone();
            paste_background(&mut f1, &mut ChaCha8Rng::seed_from_u64(2));
            let mut obj = vec![false; f0.rgb.width * f0.rgb.height];
            for g in &f0.gt {
                for (o, &v) in obj.iter_mut().zip(&g.mask_visib.as_ref().unwrap().data) {
                    *o |= v;
                }
            }
            let px = |f: &Frame, i: usize| -> [u8; 3] {
                [f.rgb.data[i * 3], f.rgb.data[i * 3 + 1], f.rgb.data[i * 3 + 2]]
            };
            assert!(obj
                .iter()
                .enumerate()
                .filter(|(_, &o)| o)
                .all(|(i, _)| px(&f0, i) == px(&f1, i)));
            let changed = obj.iter().enumerate().filter(|(i, &o)| !o && px(&f0, *i) != px(&f1, *i));
            assert!(changed.count() > obj.iter().filter(|&&o| !o).count() / 2);
            assert_eq!(f0.depth, f1.depth);
        }
        // FPS8 weights: 2 on at most 8 points per GT instance, 0 exactly on background.
        let f0 = BopDataset::open(&ds).unwrap().load_frame("train", 0, 0).unwrap();
        let f0 = resize_frame(&f0, 160, 120);
        let (smp, w) = frame_sample_weighted(&f0, &objects, 512, 8, 1, true).unwrap();
        assert_eq!(w.len(), 512);
        let n2 = w.iter().filter(|&&x| x == 2.0).count();
        assert!((1..=8 * f0.gt.len()).contains(&n2), "{n2} selected for {} instances", f0.gt.len());
        for (l, x) in smp.labels.iter().zip(&w) {
            assert_eq!(*l == 0, *x == 0.0, "label {l} weight {x}");
        }
        let a = train_ffb6d(&base).unwrap();
        assert_eq!((a.steps, a.new_steps, a.n_val), (4, 4, 2));
        assert!(a.final_loss.is_finite() && a.val_loss.is_some_and(f64::is_finite));
        let log = std::fs::read_to_string(base.out_dir.join("log.jsonl")).unwrap();
        // 4 steps + the BatchNorm re-estimation; validation at 2, 4 and after it.
        assert_eq!(log.lines().count(), 5);
        assert_eq!(log.lines().filter(|l| l.contains("\"val\"")).count(), 3);
        assert!(log.lines().last().unwrap().contains("bn_recalibrated_batches"));
        assert!(base.out_dir.join("loss.png").is_file());
        assert!(base.out_dir.join("ffb6d_config.json").is_file());
        // The options file records the network as run (class count of the object set).
        let saved: Ffb6dTrainOptions = serde_json::from_str(
            &std::fs::read_to_string(base.out_dir.join("train_ffb6d.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(saved.net.map(|n| n.n_classes), Some(objects.n_classes()));
        let sj: Ffb6dTrainSummary = serde_json::from_str(
            &std::fs::read_to_string(base.out_dir.join("summary.json")).unwrap(),
        )
        .unwrap();
        assert_eq!((sj.steps, sj.checkpoint.clone()), (4, a.checkpoint.clone()));
        assert!(base.out_dir.join("checkpoints/best.safetensors").is_file());

        // Same run in two halves: stop after 2 steps, resume to 4.
        let b_opts = Ffb6dTrainOptions { out_dir: root.join("b"), ..base.clone() };
        let first = train_ffb6d(&Ffb6dTrainOptions { stop_at: Some(2), ..b_opts.clone() }).unwrap();
        assert_eq!((first.steps, first.new_steps), (2, 2));
        // Stopping at 2 as the end of the run re-estimates the statistics there; going
        // on to 4 must re-estimate them again for the final network.
        let first = train_ffb6d(&Ffb6dTrainOptions { steps: 2, resume: true, ..b_opts.clone() });
        assert_eq!(first.unwrap().new_steps, 0);
        let b = train_ffb6d(&Ffb6dTrainOptions { resume: true, ..b_opts.clone() }).unwrap();
        assert_eq!((b.steps, b.new_steps), (4, 2));
        let log_b = std::fs::read_to_string(b_opts.out_dir.join("log.jsonl")).unwrap();
        let last: serde_json::Value = serde_json::from_str(log_b.lines().last().unwrap()).unwrap();
        assert_eq!(
            (last["step"].as_u64(), last["bn_recalibrated_batches"].as_u64()),
            (Some(4), Some(2))
        );
        let (ta, _) = Ffb6dTrainer::load_cpu(&a.checkpoint).unwrap();
        let (tb, _) = Ffb6dTrainer::load_cpu(&b.checkpoint).unwrap();
        for ((n, x), (_, y)) in
            ta.state_values().unwrap().iter().zip(tb.state_values().unwrap().iter())
        {
            assert!(x == y, "{n} differs between the straight and the resumed run");
        }

        // Data-parallel options: a rank outside the world, and (without the `nccl`
        // feature) a multi-rank run, are errors that say what is wrong.
        let bad =
            Ffb6dTrainOptions { out_dir: root.join("d"), world_size: 2, rank: 2, ..base.clone() };
        let e = train_ffb6d(&bad).unwrap_err().to_string();
        assert!(e.contains("rank 2 of a world of 2"), "{e}");
        let dp = Ffb6dTrainOptions {
            out_dir: root.join("d"),
            world_size: 2,
            dist_init: Some(root.join("nccl-id")),
            ..base.clone()
        };
        let e = format!("{:#}", train_ffb6d(&dp).unwrap_err());
        if !cfg!(feature = "nccl") {
            assert!(e.contains("--features nccl"), "{e}");
        }

        // FPS8 weights reach the trainer (its selected-point count is theirs).
        let c = train_ffb6d(&Ffb6dTrainOptions {
            out_dir: root.join("c"),
            fps8: true,
            steps: 1,
            val_every: 0,
            ..base.clone()
        })
        .unwrap();
        assert_eq!(c.steps, 1);
        let line = std::fs::read_to_string(root.join("c/log.jsonl")).unwrap();
        let v: serde_json::Value = serde_json::from_str(line.lines().next().unwrap()).unwrap();
        let sel = v["n_selected"].as_u64().unwrap();
        assert!((1..=8 * 2 * 6).contains(&sel), "FPS8 run selected {sel} points");

        // The checkpoint drives the predictor: FFB6D network, the run's input sizes.
        let all_heads = dkspose::PredictorConfig { foreground_heads: false, ..Default::default() };
        let pred = dkspose::Predictor::new(&a.checkpoint, objects.clone(), all_heads).unwrap();
        assert_eq!(pred.network.kind(), fusion_net::NetKind::Ffb6d);
        let prep = pred.ffb6d_prep.unwrap();
        assert_eq!((prep.n_points, prep.k_n, prep.height, prep.width), (512, 8, 120, 160));
        let frame = BopDataset::open(&ds).unwrap().load_frame("train", 0, 0).unwrap();
        let p = pred.prepare(&frame).unwrap();
        assert_eq!(p.xyz.len(), 512);
        let out = pred.network(&p).unwrap();
        assert_eq!(out.kp_of.len(), 512 * pred.objects.n_kps());
        // Poses (possibly none from an untrained net) without errors.
        pred.poses(&p, &out).unwrap();
        // FBP inside the network: the foreground points keep their offsets (to f32
        // rounding), the background ones are 0, and the labels are the same.
        let fh = dkspose::PredictorConfig { foreground_heads: true, ..Default::default() };
        let pred_fh = dkspose::Predictor::new(&a.checkpoint, objects, fh).unwrap();
        let out_fh = pred_fh.network(&p).unwrap();
        assert_eq!(out.labels, out_fh.labels);
        let k = pred.objects.n_kps();
        for (i, &l) in out.labels.iter().enumerate() {
            for (a, b) in
                out.kp_of[i * k..(i + 1) * k].iter().zip(&out_fh.kp_of[i * k..(i + 1) * k])
            {
                for d in 0..3 {
                    let want = if l == 0 { 0.0 } else { a[d] };
                    assert!((b[d] - want).abs() <= 1e-5, "point {i} label {l}: {} vs {want}", b[d]);
                }
            }
        }
        std::fs::remove_dir_all(&root).unwrap();
    }
}
