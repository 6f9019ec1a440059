//! The training loop: frames of one or more datasets → fresh point samples every step (a new
//! random subset of points each time, plus colour jitter) → DKS-weighted losses →
//! AdamW with warm-up and cosine decay. Checkpoints (weights, optimiser state, step)
//! are written atomically; a rerun with `resume` continues from the last checkpoint
//! exactly: same weights, AdamW moments, data order and per-step randomness.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use fusion_net::compact::{Model, NetConfig, Sample, TrainConfig, Trainer};
use fusion_net::DksConfig;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use rgbd_io::{BopDataset, Frame};

use crate::data::{open_sources, DataSource, Sampler, TrainFrames};
use serde::{Deserialize, Serialize};

use anyhow::Result;
use dkspose::objects::ObjectSet;
use dkspose::prep::{fps8_weights, prepare, PrepConfig};
use fusion_net::NetSample;

/// Everything a training run needs; saved as `train_config.json` beside the checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainOptions {
    /// The datasets to train on, with their splits, lists and weights.
    pub data: Vec<DataSource>,
    pub objects_dir: PathBuf,
    pub out_dir: PathBuf,
    /// Optimiser steps (upper bound).
    pub steps: usize,
    /// Wall-clock budget in minutes (upper bound; the learning-rate schedule follows
    /// whichever of steps and time runs out first).
    pub max_minutes: f64,
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub seed: u64,
    /// DKS loss weights (`None` = FFB6D-style: 1 on foreground, 0 on background).
    pub dks: Option<DksConfig>,
    pub ckpt_every: usize,
    pub prep: PrepConfig,
    /// Network config; `None` = `NetConfig::tiny(n_classes)`.
    pub net: Option<NetConfig>,
    pub resume: bool,
    pub progress: bool,
    /// Maximum frames used per dataset (all when `None`).
    pub max_frames: Option<usize>,
    /// FPS8 baseline weights (paper Table 4) instead of DKS: the point nearest each mesh
    /// keypoint weighs 2 (used only when `dks` is `None`).
    #[serde(default)]
    pub fps8: bool,
    /// Train-time augmentation on top of the colour jitter (default: none).
    #[serde(default)]
    pub augment: Augment,
    /// Stop this call after this step (checkpointed; `resume` continues) while the
    /// learning-rate schedule still follows `steps`.
    #[serde(default)]
    pub stop_at: Option<usize>,
    /// Frames are read into memory when they take at most this many GiB (estimated
    /// from each source's first frame), else read from disk each time one is drawn.
    #[serde(default = "default_memory_gb")]
    pub memory_gb: f64,
    /// Start from this checkpoint's weights (fine-tuning: its network config, a fresh
    /// optimiser and schedule from step 0) instead of a random initialisation. Ignored
    /// when `resume` finds a checkpoint in `out_dir`.
    #[serde(default)]
    pub init_from: Option<PathBuf>,
    /// Class balance of the segmentation loss (default: none, every point the same).
    #[serde(default)]
    pub seg_balance: SegBalance,
    /// Probability that each GT instance of a training frame is recoloured by a large
    /// hue rotation ([`crate::augment::object_hue`]) before the other augmentation; 0 =
    /// never (and no random numbers drawn for it).
    #[serde(default)]
    pub object_hue: f64,
}

/// Class balance of the segmentation loss.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SegBalance {
    /// Every sampled point weighs the same: a class's share of the loss is its share of
    /// the points (in the YCB renders a cracker box has 4× a mug's).
    #[default]
    None,
    /// Object class c weighs clamp(√(n̄ / n_c), 0.25, 4), with n_c its sampled points in
    /// up to [`SEG_BALANCE_FRAMES`] training frames and n̄ the mean over the object
    /// classes that occur; background (and classes that never occur) weigh 1. Keeps the
    /// biggest objects from becoming the default answer for anything of their colour.
    InvSqrt,
}

/// Frames (spread evenly over the training set) whose sampled labels estimate the
/// class frequencies of [`SegBalance::InvSqrt`].
pub const SEG_BALANCE_FRAMES: usize = 256;

impl std::str::FromStr for SegBalance {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "none" => Ok(SegBalance::None),
            "inv-sqrt" => Ok(SegBalance::InvSqrt),
            _ => Err(format!("unknown segmentation balance '{s}' (none, inv-sqrt)")),
        }
    }
}

/// [`SegBalance::InvSqrt`]'s weights from per-class point counts (`counts[0]` =
/// background); length = `counts.len()`.
pub fn inv_sqrt_class_weights(counts: &[u64]) -> Vec<f32> {
    let seen: Vec<u64> = counts.iter().skip(1).copied().filter(|&n| n > 0).collect();
    if seen.is_empty() {
        return vec![1.0; counts.len()];
    }
    let mean = seen.iter().sum::<u64>() as f64 / seen.len() as f64;
    counts
        .iter()
        .enumerate()
        .map(
            |(c, &n)| {
                if c == 0 || n == 0 {
                    1.0
                } else {
                    (mean / n as f64).sqrt().clamp(0.25, 4.0) as f32
                }
            },
        )
        .collect()
}

/// Counts the sampled point labels of up to [`SEG_BALANCE_FRAMES`] frames, evenly
/// spread over `frames`, prepared without augmentation and with fixed seeds (so a
/// resumed run computes the same weights).
fn class_point_counts(
    frames: &TrainFrames,
    objects: &ObjectSet,
    prep: &PrepConfig,
) -> Result<Vec<u64>> {
    let n = frames.len();
    let take = n.min(SEG_BALANCE_FRAMES);
    let idx: Vec<usize> = (0..take).map(|i| i * n / take.max(1)).collect();
    let per_frame: Vec<Vec<u32>> = idx
        .par_iter()
        .map(|&fi| {
            let f = frames.frame(fi)?;
            let p = prepare(&f, objects, prep, true, fi as u64)?;
            match p.input {
                NetSample::Compact(s) => Ok(s.labels),
                NetSample::Ffb6d(_) => Err(crate::data_err("prepare gave an FFB6D input".into())),
            }
        })
        .collect::<Result<_>>()?;
    let mut counts = vec![0u64; objects.n_classes()];
    for labels in per_frame {
        for l in labels {
            if let Some(c) = counts.get_mut(l as usize) {
                *c += 1;
            }
        }
    }
    Ok(counts)
}

/// Default of [`TrainOptions::memory_gb`].
pub fn default_memory_gb() -> f64 {
    4.0
}

/// Train-time augmentation of each frame before its points are sampled.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Augment {
    /// Per-channel gain and offset only.
    #[default]
    Basic,
    /// Basic plus, each with its own probability: colour / contrast / saturation jitter
    /// (0.8), Gaussian blur σ 0.3–1.5 px (0.3), RGB noise σ 2–8 (0.5), grey (0.1),
    /// 1–3 random erasing boxes of 5–25 % of the image side in RGB (0.3), and depth noise
    /// of a structured-light sensor (0.8: σ 0.5–1.5 mm + 1.2 mm·z², smooth ±1–4 mm,
    /// 0–2 % blob holes, edge dropout).
    Strong,
    /// Strong plus, with p = 0.8, GDRNPP-style wide photometric changes
    /// ([`crate::augment::photometric_wide`]: saturation ×0.3–2, brightness ×0.5–1.6,
    /// contrast ×0.5–2, gamma 0.6–1.6, per-channel gains and offsets, hue shift,
    /// channel inversion, coarse dropout): a real camera's colours (YCB-Video's Xtion
    /// saturates red strongly) lie far outside the scanned textures' range.
    Wide,
    /// FFB6D's treatment ([`crate::augment`]): ColorJitter(0.2, 0.2, 0.2, 0.05) on
    /// every frame instead of the gain/offset; frames of `synthetic` sources also get
    /// FFB6D's synthetic-frame effects and a real frame's background.
    Ffb6d,
}

impl std::str::FromStr for Augment {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "basic" => Ok(Augment::Basic),
            "strong" => Ok(Augment::Strong),
            "wide" => Ok(Augment::Wide),
            "ffb6d" => Ok(Augment::Ffb6d),
            _ => Err(format!("unknown augmentation '{s}' (basic, strong, wide, ffb6d)")),
        }
    }
}

/// Applies [`Augment::Strong`]'s extra effects to a frame in place (RGB and depth;
/// ground truth untouched). Deterministic for a seeded `rng`.
pub fn augment_strong(f: &mut Frame, rng: &mut ChaCha8Rng) {
    use dks_synth::sensor::{apply_depth, apply_rgb, SensorConfig};
    let mut rgb_cfg = SensorConfig::default();
    if rng.random::<f64>() < 0.8 {
        rgb_cfg.color_jitter = rng.random_range(0.05..0.3);
    }
    if rng.random::<f64>() < 0.3 {
        rgb_cfg.blur_sigma_px = rng.random_range(0.3..1.5);
    }
    if rng.random::<f64>() < 0.5 {
        rgb_cfg.rgb_noise_std = rng.random_range(2.0..8.0);
    }
    apply_rgb(&rgb_cfg, &mut f.rgb, rng);
    if rng.random::<f64>() < 0.1 {
        for px in f.rgb.data.chunks_exact_mut(3) {
            let g = (0.299 * px[0] as f32 + 0.587 * px[1] as f32 + 0.114 * px[2] as f32) as u8;
            px.fill(g);
        }
    }
    if rng.random::<f64>() < 0.3 {
        let (w, h) = (f.rgb.width, f.rgb.height);
        for _ in 0..rng.random_range(1..=3) {
            let bw = ((w as f64 * rng.random_range(0.05..0.25)) as usize).max(1);
            let bh = ((h as f64 * rng.random_range(0.05..0.25)) as usize).max(1);
            let (x0, y0) = (rng.random_range(0..w.max(1)), rng.random_range(0..h.max(1)));
            let c: [u8; 3] = std::array::from_fn(|_| rng.random());
            for y in y0..(y0 + bh).min(h) {
                for x in x0..(x0 + bw).min(w) {
                    f.rgb.put(x, y, c);
                }
            }
        }
    }
    if rng.random::<f64>() < 0.8 {
        let d = SensorConfig {
            depth_noise_std_m: rng.random_range(0.0005..0.0015),
            depth_noise_z2: 0.0012,
            smooth_noise_m: rng.random_range(0.001..0.004),
            hole_fraction: rng.random_range(0.0..0.02),
            noise_cell_px: rng.random_range(4.0..24.0),
            edge_dropout: rng.random_range(0.0..0.5),
            edge_threshold_m: 0.02,
            ..Default::default()
        };
        apply_depth(&d, &mut f.depth, f.intrinsics.fx, rng);
    }
}

/// What a finished run reports.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainSummary {
    pub steps: usize,
    pub final_loss: f32,
    /// Training wall time (s), summed over the sessions of a resumed run (the time a
    /// killed session spent after its last checkpoint is not counted).
    pub elapsed_s: f64,
    pub checkpoint: PathBuf,
    pub n_frames: usize,
    pub n_params: usize,
}

#[derive(Debug, Serialize, Deserialize)]
struct RunState {
    step: usize,
    /// Training wall time up to `step`, summed over the sessions of a resumed run (s).
    #[serde(default)]
    elapsed_s: f64,
}

/// Path of the optimiser state (AdamW moments) of a run's latest checkpoint.
pub fn optimizer_path(out_dir: &Path) -> PathBuf {
    out_dir.join("optimizer.safetensors")
}

/// Path of the latest checkpoint of a run directory.
pub fn checkpoint_path(out_dir: &Path) -> PathBuf {
    out_dir.join("model.safetensors")
}

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> anyhow::Error + '_ {
    move |source| dkspose::Error::File { path: path.to_path_buf(), source }.into()
}

/// Writes `v` as pretty JSON to `p`, atomically.
pub(crate) fn write_json(p: &Path, v: &impl serde::Serialize) -> Result<()> {
    let bytes = serde_json::to_vec_pretty(v)
        .map_err(|e| crate::data_err(format!("{}: {e}", p.display())))?;
    rgbd_io::atomic_write(p, &bytes)?;
    Ok(())
}

/// Loads every frame of a split (in parallel), keeping those with at least one GT object.
pub fn load_split(ds: &BopDataset, split: &str, max: Option<usize>) -> Result<Vec<Frame>> {
    let mut ids = Vec::new();
    for scene in ds.scenes(split)? {
        for im in ds.image_ids(split, scene)? {
            ids.push((scene, im));
        }
    }
    if let Some(m) = max {
        ids.truncate(m);
    }
    let frames: Vec<Frame> = ids
        .par_iter()
        .map(|&(s, i)| ds.load_frame(split, s, i).map_err(anyhow::Error::from))
        .collect::<Result<Vec<_>>>()?;
    Ok(frames.into_iter().filter(|f| !f.gt.is_empty()).collect())
}

/// Random per-channel gain and offset (colour jitter), in place.
fn jitter(rgb: &mut dks_geom::Rgb8, rng: &mut ChaCha8Rng) {
    let gain: [f32; 3] = std::array::from_fn(|_| rng.random_range(0.8..1.2));
    let off: [f32; 3] = std::array::from_fn(|_| rng.random_range(-12.0..12.0));
    for px in rgb.data.chunks_exact_mut(3) {
        for c in 0..3 {
            px[c] = (px[c] as f32 * gain[c] + off[c]).clamp(0.0, 255.0) as u8;
        }
    }
}

/// What FFB6D's treatment needs besides the frame: which frames are synthetic, and
/// the real frames whose backgrounds are pasted (their object masks are made when a
/// frame is drawn: storing them would cost a W×H mask per real frame).
pub(crate) struct Backgrounds {
    synthetic: Vec<bool>,
    real: Vec<usize>,
}

impl Backgrounds {
    /// `frames` in the source ranges `ranges` of `sources`.
    pub(crate) fn new(
        n_frames: usize,
        ranges: &[std::ops::Range<usize>],
        sources: &[DataSource],
    ) -> Self {
        let mut synthetic = vec![false; n_frames];
        let mut real = Vec::new();
        for (r, src) in ranges.iter().zip(sources) {
            for i in r.clone() {
                synthetic[i] = src.synthetic;
                if !src.synthetic {
                    real.push(i);
                }
            }
        }
        Backgrounds { synthetic, real }
    }

    /// Keeps only the real frames whose index passes `keep`.
    pub(crate) fn retain_real(&mut self, keep: impl Fn(usize) -> bool) {
        self.real.retain(|&i| keep(i));
    }

    /// FFB6D's treatment of frame `fi` (a copy of `frames[fi]` in `f`).
    pub(crate) fn apply(
        &self,
        frames: &TrainFrames,
        fi: usize,
        f: &mut Frame,
        rng: &mut ChaCha8Rng,
    ) -> Result<()> {
        crate::augment::color_jitter(&mut f.rgb, rng);
        if self.synthetic.get(fi) == Some(&true) {
            if self.real.is_empty() {
                crate::augment::ffb6d_synthetic(f, None, rng);
            } else {
                let bg = frames.frame(self.real[rng.random_range(0..self.real.len())])?;
                let mask = crate::augment::object_mask(&bg);
                crate::augment::ffb6d_synthetic(f, Some((&bg, mask.as_ref())), rng);
            }
        }
        Ok(())
    }
}

#[allow(clippy::too_many_arguments)]
fn make_batch(
    frames: &TrainFrames,
    idx: &[usize],
    objects: &ObjectSet,
    prep: &PrepConfig,
    seed: u64,
    fps8: bool,
    augment: Augment,
    object_hue: f64,
    backgrounds: &Backgrounds,
) -> Result<Vec<Sample>> {
    idx.par_iter()
        .enumerate()
        .map(|(j, &fi)| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ ((j as u64 + 1) << 40));
            let mut f = frames.frame(fi)?.into_owned();
            if object_hue > 0.0 {
                crate::augment::object_hue(&mut f, object_hue, &mut rng);
            }
            match augment {
                Augment::Basic => jitter(&mut f.rgb, &mut rng),
                Augment::Strong => {
                    jitter(&mut f.rgb, &mut rng);
                    augment_strong(&mut f, &mut rng);
                }
                Augment::Wide => {
                    jitter(&mut f.rgb, &mut rng);
                    if rng.random::<f64>() < 0.8 {
                        crate::augment::photometric_wide(&mut f.rgb, &mut rng);
                    }
                    augment_strong(&mut f, &mut rng);
                }
                Augment::Ffb6d => backgrounds.apply(frames, fi, &mut f, &mut rng)?,
            }
            let p = prepare(&f, objects, prep, true, rng.random())?;
            let w = if fps8 {
                fps8_weights(&p, &f, objects, &fusion_net::DksConfig::default())?
            } else {
                Vec::new()
            };
            match p.input {
                NetSample::Compact(mut sample) => {
                    sample.loss_weights = w;
                    Ok(sample)
                }
                NetSample::Ffb6d(_) => Err(crate::data_err("prepare gave an FFB6D input".into())),
            }
        })
        .collect()
}

/// Drops the log lines of steps after `step` (written by a run killed after its last
/// checkpoint), so a resumed run's log has every step once. Lines that do not parse are
/// kept. The rewrite is atomic.
fn truncate_log(path: &Path, step: usize) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else { return Ok(()) };
    let keep: Vec<&str> = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_none_or(|s| s as usize <= step)
        })
        .collect();
    if keep.len() != text.lines().count() {
        let mut out = keep.join("\n");
        if !out.is_empty() {
            out.push('\n');
        }
        rgbd_io::atomic_write(path, out.as_bytes())?;
    }
    Ok(())
}

/// Path of the summary a finished run writes (its presence marks the run as done).
pub fn summary_path(out_dir: &Path) -> PathBuf {
    out_dir.join("summary.json")
}

/// Learning rate at progress `p` ∈ [0, 1]: linear warm-up over the first 3 %, then
/// cosine decay to 5 % of `lr`.
pub fn lr_at(lr: f64, p: f64) -> f64 {
    let p = p.clamp(0.0, 1.0);
    if p < 0.03 {
        lr * (0.1 + 0.9 * p / 0.03)
    } else {
        let q = (p - 0.03) / 0.97;
        lr * (0.05 + 0.95 * 0.5 * (1.0 + (std::f64::consts::PI * q).cos()))
    }
}

/// Trains a model; see [`TrainOptions`].
pub fn train(opts: &TrainOptions) -> Result<TrainSummary> {
    let t_start = Instant::now();
    if !(0.0..=1.0).contains(&opts.object_hue) {
        return Err(crate::data_err(format!(
            "object hue probability {} is not in [0, 1]",
            opts.object_hue
        )));
    }
    std::fs::create_dir_all(&opts.out_dir).map_err(io_err(&opts.out_dir))?;
    let objects = ObjectSet::load(&opts.objects_dir)?;
    let data = open_sources(&opts.data, &objects, opts.max_frames, opts.memory_gb)?;
    if data.dropped_instances > 0 && opts.progress {
        eprintln!(
            "train: {} instances of objects outside the set are background",
            data.dropped_instances
        );
    }
    if data.is_streaming() && opts.progress {
        eprintln!(
            "train: {} frames are more than --memory-gb holds; reading them from disk as drawn",
            data.len()
        );
    }
    let frames = &data;
    let backgrounds = Backgrounds::new(frames.len(), &data.ranges, &opts.data);
    // Fail early, naming the frame, if any frame cannot be prepared.
    for i in 0..frames.len().min(4) {
        prepare(&*frames.frame(i)?, &objects, &opts.prep, true, 0)?;
    }
    write_json(&opts.out_dir.join("train_config.json"), opts)?;
    // The run carries its object set, so eval/predict need no --objects.
    objects.snapshot_to(&opts.out_dir.join("objects"))?;

    let ckpt = checkpoint_path(&opts.out_dir);
    let state_path = opts.out_dir.join("state.json");
    let (model, start_step, prior_s) = if opts.resume && ckpt.exists() && state_path.exists() {
        let text = std::fs::read_to_string(&state_path).map_err(io_err(&state_path))?;
        let st: RunState = serde_json::from_str(&text).map_err(|e| {
            crate::data_err(format!("{}: invalid run state: {e}", state_path.display()))
        })?;
        let model = Model::load(&ckpt)?;
        if model.config().color != opts.prep.color {
            return Err(crate::data_err(format!(
                "{}: the run was trained {} colour; resume it {}",
                ckpt.display(),
                if model.config().color { "with" } else { "without" },
                if model.config().color { "without --depth-only" } else { "with --depth-only" }
            )));
        }
        (model, st.step, st.elapsed_s)
    } else if let Some(init) = &opts.init_from {
        let model = Model::load(init)?;
        let c = model.config();
        if c.n_classes != objects.n_classes() || c.n_kps != objects.n_kps() {
            return Err(crate::data_err(format!(
                "{}: a network of {} classes and {} keypoints cannot start a run on {} ({} classes, {} keypoints)",
                init.display(),
                c.n_classes,
                c.n_kps,
                opts.objects_dir.display(),
                objects.n_classes(),
                objects.n_kps()
            )));
        }
        if c.color != opts.prep.color || c.knn_k != opts.prep.knn_k {
            return Err(crate::data_err(format!(
                "{}: trained {} colour and {} neighbours; this run prepares {} colour and {}",
                init.display(),
                if c.color { "with" } else { "without" },
                c.knn_k,
                if opts.prep.color { "with" } else { "without" },
                opts.prep.knn_k
            )));
        }
        (model, 0, 0.0)
    } else {
        let net = opts.net.clone().unwrap_or_else(|| {
            let mut n = NetConfig::tiny(objects.n_classes());
            n.n_kps = objects.n_kps();
            n.knn_k = opts.prep.knn_k;
            n
        });
        // The checkpoint records whether the network sees colour, so eval and predict
        // prepare frames the way it was trained.
        let net = NetConfig { color: opts.prep.color, ..net };
        (Model::new(net, opts.seed)?, 0, 0.0)
    };
    let n_params = model.n_params();
    let seg_class_weights = match opts.seg_balance {
        SegBalance::None => None,
        SegBalance::InvSqrt => {
            let counts = class_point_counts(frames, &objects, &opts.prep)?;
            let w = inv_sqrt_class_weights(&counts);
            let record = serde_json::json!({
                "balance": opts.seg_balance,
                "frames": frames.len().min(SEG_BALANCE_FRAMES),
                "point_counts": counts,
                "class_weights": w,
            });
            write_json(&opts.out_dir.join("seg_class_weights.json"), &record)?;
            if opts.progress {
                eprintln!(
                    "train: segmentation class weights {:?} (from the point counts {counts:?})",
                    w.iter().map(|x| (x * 100.0).round() / 100.0).collect::<Vec<_>>()
                );
            }
            Some(w)
        }
    };
    let tcfg = TrainConfig {
        lr: opts.lr,
        weight_decay: opts.weight_decay,
        dks: opts.dks,
        seg_class_weights,
        ..TrainConfig::default()
    };
    let tcfg_again = tcfg.clone();
    let mut trainer = Trainer::new(model, tcfg)?;
    // The AdamW moments of the checkpoint's step, so that a resumed run continues
    // exactly (runs written before the state was saved resume with fresh moments).
    let opt_path = optimizer_path(&opts.out_dir);
    if start_step > 0 && opt_path.exists() {
        // A run killed between writing the optimiser state and the run state leaves
        // them a checkpoint apart: then the moments restart (rare, and only slower).
        let t = trainer.load_optimizer(&opt_path)?;
        if t != start_step {
            eprintln!(
                "train: {} is of step {t}, the run state of step {start_step}; AdamW restarts its moments",
                opt_path.display()
            );
            trainer = Trainer::new(trainer.into_model(), tcfg_again)?;
        }
    } else if start_step > 0 && opts.progress {
        eprintln!("train: no optimiser state beside the checkpoint; AdamW restarts its moments");
    }
    let log_path = opts.out_dir.join("log.jsonl");
    truncate_log(&log_path, start_step)?;
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(io_err(&log_path))?;

    let bar = if opts.progress {
        indicatif::ProgressBar::new(opts.steps as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "train [{elapsed_precise}] {bar:30} {pos}/{len} {per_sec} {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_position(start_step as u64);

    let budget_s = opts.max_minutes * 60.0;
    let t_loop = Instant::now();
    let sizes: Vec<usize> = data.ranges.iter().map(|r| r.len()).collect();
    let weights: Vec<f64> = opts.data.iter().map(|d| d.weight).collect();
    let mut sampler = Sampler::new(&sizes, &weights, opts.seed)?;
    sampler.skip((start_step * opts.batch) as u64);
    let mut step = start_step;
    let mut last_loss = f32::NAN;
    let save = |trainer: &Trainer, step: usize| -> Result<()> {
        trainer.save_optimizer(&opt_path)?;
        trainer.model().save(&ckpt)?;
        let elapsed_s = prior_s + t_start.elapsed().as_secs_f64();
        let st = serde_json::to_vec(&RunState { step, elapsed_s })
            .map_err(|e| crate::data_err(format!("{}: {e}", state_path.display())))?;
        rgbd_io::atomic_write(&state_path, &st)?;
        Ok(())
    };
    let end = opts.stop_at.map_or(opts.steps, |s| s.min(opts.steps));
    let mut out_of_time = false;
    while step < end {
        let elapsed = t_loop.elapsed().as_secs_f64();
        if budget_s > 0.0 && elapsed >= budget_s {
            out_of_time = true;
            break;
        }
        let p_steps = step as f64 / opts.steps as f64;
        let p_time = if budget_s > 0.0 { elapsed / budget_s } else { 0.0 };
        trainer.set_lr(lr_at(opts.lr, p_steps.max(p_time)));
        let idx: Vec<usize> = (0..opts.batch)
            .map(|_| {
                let (s, i) = sampler.next_frame();
                data.ranges[s].start + i
            })
            .collect();
        let batch = make_batch(
            frames,
            &idx,
            &objects,
            &opts.prep,
            opts.seed.wrapping_mul(0x9E37_79B9).wrapping_add(step as u64),
            opts.fps8 && opts.dks.is_none(),
            opts.augment,
            opts.object_hue,
            &backgrounds,
        )?;
        let l = trainer.step(&batch)?;
        if !l.total.is_finite() {
            return Err(crate::data_err(format!(
                "step {step}: loss is not finite (seg {}, ctr {}, kp {}); lower the learning rate",
                l.seg, l.ctr, l.kp
            )));
        }
        last_loss = l.total;
        step += 1;
        let _ = writeln!(
            log,
            "{{\"step\":{step},\"loss\":{:.6},\"seg\":{:.6},\"ctr\":{:.6},\"kp\":{:.6},\"n_selected\":{},\"lr\":{:.3e},\"t\":{:.2}}}",
            l.total,
            l.seg,
            l.ctr,
            l.kp,
            l.n_selected,
            lr_at(opts.lr, p_steps.max(p_time)),
            prior_s + t_start.elapsed().as_secs_f64()
        );
        bar.set_position(step as u64);
        bar.set_message(format!(
            "loss {:.3} (seg {:.3} ctr {:.4} kp {:.4})",
            l.total, l.seg, l.ctr, l.kp
        ));
        if opts.ckpt_every > 0 && step % opts.ckpt_every == 0 {
            save(&trainer, step)?;
        }
    }
    save(&trainer, step)?;
    bar.finish_and_clear();
    let summary = TrainSummary {
        steps: step,
        final_loss: last_loss,
        elapsed_s: prior_s + t_start.elapsed().as_secs_f64(),
        checkpoint: ckpt,
        n_frames: frames.len(),
        n_params,
    };
    // The summary marks a finished run: not one stopped early by `stop_at`.
    if step >= opts.steps || out_of_time {
        write_json(&summary_path(&opts.out_dir), &summary)?;
    }
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inv_sqrt_weights_favour_rare_classes_within_bounds() {
        // Objects: 400, 100, 0 (absent), 25 points; mean of the present ones 175.
        let w = inv_sqrt_class_weights(&[5000, 400, 100, 0, 25]);
        assert_eq!(w.len(), 5);
        assert_eq!((w[0], w[3]), (1.0, 1.0));
        assert!((w[1] - (175f32 / 400.0).sqrt()).abs() < 1e-6);
        assert!((w[2] - (175f32 / 100.0).sqrt()).abs() < 1e-6);
        assert!((w[4] - (175f32 / 25.0).sqrt()).abs() < 1e-6);
        assert!(w[4] > w[2] && w[2] > w[1]);
        // Extreme ratios are clamped to [0.25, 4].
        // (one class of 10⁶ points among 19 of 1: mean ≈ 5·10⁴.)
        let mut counts = vec![1u64; 21];
        counts[1] = 1_000_000;
        let w = inv_sqrt_class_weights(&counts);
        assert_eq!((w[1], w[2]), (0.25, 4.0));
        // No object points: uniform.
        assert_eq!(inv_sqrt_class_weights(&[10, 0, 0]), vec![1.0; 3]);
        assert_eq!("inv-sqrt".parse::<SegBalance>(), Ok(SegBalance::InvSqrt));
        assert!("sqrt".parse::<SegBalance>().unwrap_err().contains("inv-sqrt"));
    }

    fn frame() -> Frame {
        let k = dks_geom::Intrinsics {
            fx: 100.0,
            fy: 100.0,
            cx: 39.5,
            cy: 29.5,
            width: 80,
            height: 60,
        };
        let mut rgb = dks_geom::Rgb8::new(80, 60);
        for (i, px) in rgb.data.chunks_exact_mut(3).enumerate() {
            px.copy_from_slice(&[(i % 200) as u8, 120, 60]);
        }
        let depth = DepthMap { width: 80, height: 60, data: vec![0.8; 80 * 60] };
        Frame { scene_id: 0, im_id: 0, rgb, depth, intrinsics: k, gt: Vec::new() }
    }
    use dks_geom::DepthMap;

    #[test]
    fn strong_augmentation_is_seeded_and_changes_images_not_geometry_scale() {
        let base = frame();
        let run = |seed| {
            let mut f = base.clone();
            augment_strong(&mut f, &mut ChaCha8Rng::seed_from_u64(seed));
            f
        };
        assert_eq!(run(3).rgb, run(3).rgb);
        assert_eq!(run(3).depth, run(3).depth);
        let (mut rgb_changed, mut holes, mut noisy) = (0, 0, 0);
        for seed in 0..20 {
            let f = run(seed);
            assert_eq!(f.intrinsics, base.intrinsics);
            rgb_changed += usize::from(f.rgb != base.rgb);
            let valid: Vec<f32> = f.depth.data.iter().copied().filter(|z| *z > 0.0).collect();
            holes += usize::from(valid.len() < base.depth.data.len());
            noisy += usize::from(valid.iter().any(|z| (z - 0.8).abs() > 1e-4));
            // Depth noise stays at the millimetre level.
            assert!(valid.iter().all(|z| (z - 0.8).abs() < 0.02), "seed {seed}");
        }
        assert!(rgb_changed >= 15, "{rgb_changed}/20 frames with changed colour");
        assert!(noisy >= 10 && holes >= 5, "noisy {noisy}, with holes {holes}");
        assert_eq!("strong".parse::<Augment>(), Ok(Augment::Strong));
        assert_eq!("wide".parse::<Augment>(), Ok(Augment::Wide));
        assert!("wild".parse::<Augment>().is_err());
    }
}
