//! `cargo xtask ablate`: the paper's ablations (Tables 3, 4, 5 and 6) on a BOP dataset.
//!
//! As in the paper: FBP off is FFB6D's inference (offset heads on every point), FBP on
//! runs the FFB6D network's offset heads on the predicted foreground only, and only
//! predicted-foreground points vote in both; the FPS8 row of Table 4 is FFB6D's own
//! training (its 8 FPS keypoints, uniform foreground weights, no DKS).
//!
//! Every configuration is trained by the release `dkspose train` into its own run
//! directory and evaluated by `dkspose eval`; a run whose `summary.json` records the
//! requested step count is not trained again, and an evaluation whose `eval.json` is
//! newer than the run's summary is not redone, so a killed ablation continues where it
//! stopped (an interrupted training resumes from its last checkpoint with `--resume`).
//! The tables are written as Markdown plus JSON holding every number, the exact
//! commands, the seeds, the hardware and the time taken.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde_json::{json, Value};

use crate::{build_release, root, run, s};

/// One training configuration of the ablations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Variant {
    /// FFB6D's training: offset-loss weights 1 on foreground, 0 on background, the
    /// mesh's 8 FPS keypoints (the paper's "FFB6D" of Table 3 and "FPS8" of Table 4).
    Ffb6d,
    /// DKS with K selected points (weights 2 / 0 / 1).
    Dks(usize),
}

impl Variant {
    fn name(self) -> String {
        match self {
            Variant::Ffb6d => "ffb6d".into(),
            Variant::Dks(k) => format!("dks{k}"),
        }
    }

    fn label(self) -> String {
        match self {
            Variant::Ffb6d => "FFB6D (no DKS)".into(),
            Variant::Dks(k) => format!("DKS-{k}"),
        }
    }

    fn train_args(self) -> Vec<String> {
        match self {
            Variant::Ffb6d => s(&["--no-dks"]),
            Variant::Dks(k) => vec!["--dks-k".into(), k.to_string()],
        }
    }
}

/// Which network and input size an ablation trains (`--preset`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Net {
    /// `tiny`: the small FFB6D-shaped network (`dkspose train`), 160×120, 1,024 points.
    Small,
    /// `ffb6d-tiny` / `paper`: the full FFB6D network (`dkspose train-ffb6d`) at its
    /// `tiny` (120×160, 1,536 points, narrow) or `paper` (480×640, 12,800 points,
    /// ResNet34, 33.8 M parameters) preset.
    Ffb6d { paper: bool },
}

impl Net {
    /// Parses `--preset`.
    pub fn from_preset(p: &str) -> Result<Self> {
        match p {
            "tiny" => Ok(Net::Small),
            "ffb6d-tiny" => Ok(Net::Ffb6d { paper: false }),
            "paper" => Ok(Net::Ffb6d { paper: true }),
            _ => bail!("--preset {p}: expected tiny, ffb6d-tiny or paper"),
        }
    }
}

/// Options of `cargo xtask ablate`.
#[derive(Debug, Clone)]
pub struct AblateOptions {
    /// Tables to produce (3, 4, 6).
    pub tables: Vec<u32>,
    pub preset: String,
    /// BOP dataset root with `train` and `test` splits; `None` = the synthetic dataset
    /// of the built-in objects, generated under `out/synthetic` when absent.
    pub dataset: Option<PathBuf>,
    /// Objects directory (models/, keypoints/, objects.json) of the dataset's objects.
    pub objects: PathBuf,
    pub seeds: Vec<u64>,
    /// Optimiser steps per training run.
    pub steps: usize,
    /// Batch size of every training run.
    pub batch: usize,
    /// Work directory for datasets and runs.
    pub out: PathBuf,
    /// Where the tables go (default docs/results).
    pub results: PathBuf,
}

fn abs(p: &Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        root().join(p)
    }
}

fn read_json(p: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
}

fn write_atomic(p: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(d) = p.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let tmp = p.with_extension("tmp");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, p)
        .with_context(|| format!("renaming {} to {}", tmp.display(), p.display()))
}

fn mtime(p: &Path) -> Option<std::time::SystemTime> {
    std::fs::metadata(p).and_then(|m| m.modified()).ok()
}

/// The variants each table needs.
fn variants_for(tables: &[u32]) -> Vec<Variant> {
    let mut v = Vec::new();
    for t in tables {
        match t {
            3 => v.extend([Variant::Ffb6d, Variant::Dks(25)]),
            4 => v.extend([Variant::Ffb6d, Variant::Dks(10), Variant::Dks(25), Variant::Dks(50)]),
            5 => v.extend([Variant::Ffb6d, Variant::Dks(25)]),
            6 => v.extend([Variant::Ffb6d, Variant::Dks(25)]),
            _ => {}
        }
    }
    v.sort();
    v.dedup();
    v
}

/// The CPU's model name from /proc/cpuinfo ("unknown" where there is none).
pub(crate) fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|x| x.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into())
}

/// Hardware and load, for the reports.
fn hardware() -> Value {
    let cpu = cpu_model();
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0);
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    json!({ "cpu": cpu, "cores": cores, "loadavg_at_report": load.trim(), "gpu": "none (CPU only)" })
}

struct Ctx {
    net: Net,
    bin: PathBuf,
    data: PathBuf,
    objects: PathBuf,
    runs: PathBuf,
    steps: usize,
    batch: usize,
    commands: Vec<String>,
}

/// A command as the reports record it: `dkspose <args>` with paths relative to the
/// project root (no machine paths in tracked files).
fn recorded(args: &[String]) -> String {
    // Made relative where the tables are written (`write_table`), with every command.
    format!("dkspose {}", args.join(" "))
}

/// `text` with the project root's path removed, so reports name no machine paths.
fn relative(text: &str) -> String {
    text.replace(&format!("{}/", crate::root().display()), "")
}

impl Ctx {
    fn exec(&mut self, args: Vec<String>) -> Result<()> {
        self.commands.push(recorded(&args));
        run(&self.bin, &args)
    }

    fn run_dir(&self, v: Variant, seed: u64) -> PathBuf {
        // The step count is part of the name, so runs of different lengths never mix.
        self.runs.join(format!("{}-s{seed}-{}steps", v.name(), self.steps))
    }

    /// Trains `v` with `seed` unless a finished run with the same step count exists.
    fn train(&mut self, v: Variant, seed: u64) -> Result<Value> {
        let dir = self.run_dir(v, seed);
        let summary = dir.join("summary.json");
        let args = self.train_args(v, seed, &dir);
        if summary.exists() {
            let j = read_json(&summary)?;
            if j["steps"].as_u64() == Some(self.steps as u64) {
                eprintln!(
                    "xtask ablate: skip training {} (finished: {})",
                    v.name(),
                    summary.display()
                );
                self.skipped(&args);
                return Ok(j);
            }
        }
        self.exec(args)?;
        read_json(&summary)
    }

    /// Records the command that produced a result kept from an earlier invocation.
    fn skipped(&mut self, args: &[String]) {
        self.commands.push(format!("{}  # done by an earlier invocation", recorded(args)));
    }

    fn train_args(&self, v: Variant, seed: u64, dir: &Path) -> Vec<String> {
        let mut args = match self.net {
            Net::Small => s(&["train", "--dataset"]),
            Net::Ffb6d { .. } => s(&["train-ffb6d", "--dataset"]),
        };
        args.push(self.data.to_string_lossy().into());
        args.push("--objects".into());
        args.push(self.objects.to_string_lossy().into());
        args.push("--out".into());
        args.push(dir.to_string_lossy().into());
        args.extend(["--steps".into(), self.steps.to_string()]);
        args.extend(["--batch".into(), self.batch.to_string()]);
        args.extend(["--seed".into(), seed.to_string()]);
        match self.net {
            Net::Small => args.extend(["--ckpt-every".into(), "50".into()]),
            Net::Ffb6d { paper } => {
                let preset = if paper { "paper" } else { "ffb6d-tiny" };
                args.extend(s(&["--preset", preset, "--val-every", "50", "--quiet"]));
            }
        }
        args.push("--resume".into());
        args.extend(v.train_args());
        args
    }

    /// The checkpoint a finished run is evaluated with.
    fn checkpoint(&self, dir: &Path) -> Result<PathBuf> {
        match self.net {
            Net::Small => Ok(dir.join("model.safetensors")),
            Net::Ffb6d { .. } => {
                let j = read_json(&dir.join("summary.json"))?;
                j["checkpoint"].as_str().map(PathBuf::from).with_context(|| {
                    format!("{}: no checkpoint recorded", dir.join("summary.json").display())
                })
            }
        }
    }

    /// Evaluates a finished run on the test split (FBP on or off) unless done.
    fn eval(&mut self, v: Variant, seed: u64, fbp: bool) -> Result<Value> {
        let dir = self.run_dir(v, seed);
        let out = dir.join(if fbp { "eval-fbp" } else { "eval-nofbp" });
        let report = out.join("eval.json");
        let fresh = match (mtime(&report), mtime(&dir.join("summary.json"))) {
            (Some(r), Some(s)) => r >= s,
            _ => false,
        };
        let mut args = s(&["eval", "--dataset"]);
        args.push(self.data.to_string_lossy().into());
        args.push("--objects".into());
        args.push(self.objects.to_string_lossy().into());
        args.extend(s(&["--split", "test", "--quiet", "--overlays", "2", "--checkpoint"]));
        args.push(self.checkpoint(&dir)?.to_string_lossy().into());
        args.push("--out".into());
        args.push(out.to_string_lossy().into());
        if !fbp {
            args.push("--no-fbp".into());
        }
        if fresh {
            eprintln!("xtask ablate: skip eval {} seed {seed} fbp={fbp} (done)", v.name());
            self.skipped(&args);
        } else {
            self.exec(args)?;
        }
        read_json(&report)
    }
}

/// Numbers of one evaluation that the tables use.
fn metrics_of(e: &Value) -> Value {
    let mean = &e["table"]["mean"];
    let t = &e["timings"];
    json!({
        "adds_auc": mean["adds_auc"],
        "add_s_auc": mean["add_s_auc"],
        "kp_err_cm": e["mean_kp_err"].as_f64().map(|m| m * 100.0),
        // Test instances without an estimate: the keypoint error is over the others.
        "n_missed": e["instances"].as_array().map(|v| v.iter().filter(|i| i["adds"].is_null()).count()),
        "miou": e["segmentation"]["miou"],
        "ms_total": t["median_total_ms"],
        "ms_prep": t["median_prep_ms"],
        "ms_network": t["median_network_ms"],
        "ms_pose": t["median_pose_ms"],
        "ms_load": t["median_load_ms"],
        "n_params": e["n_params"],
        "n_frames": e["n_frames"],
        "n_instances": e["n_instances"],
    })
}

/// Mean and half of the range of `key` over the per-seed metrics (`None` when no seed
/// has it), with the per-seed values.
fn stat(per_seed: &[Value], key: &str) -> Option<(f64, f64, Vec<f64>)> {
    let xs: Vec<f64> = per_seed.iter().filter_map(|m| m[key].as_f64()).collect();
    if xs.is_empty() {
        return None;
    }
    let mean = xs.iter().sum::<f64>() / xs.len() as f64;
    let lo = xs.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = xs.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    Some((mean, (hi - lo) / 2.0, xs))
}

/// "mean ± half-range [per-seed values]" of `key` over the per-seed metrics.
fn agg(per_seed: &[Value], key: &str, digits: usize) -> (Option<f64>, String) {
    match stat(per_seed, key) {
        None => (None, "–".into()),
        Some((mean, _, xs)) if xs.len() == 1 => (Some(mean), format!("{mean:.digits$}")),
        Some((mean, half, xs)) => {
            let each: Vec<String> = xs.iter().map(|x| format!("{x:.digits$}")).collect();
            (Some(mean), format!("{mean:.digits$} ± {half:.digits$} [{}]", each.join(", ")))
        }
    }
}

/// Means of `key` over seeds for runs `a` and `b`, and the [`verdict`] on `b` vs `a`.
fn compare(a: &[Value], b: &[Value], key: &str) -> Option<(f64, f64, &'static str)> {
    let (ma, sa, _) = stat(a, key)?;
    let (mb, sb, _) = stat(b, key)?;
    Some((ma, mb, verdict(ma, sa, mb, sb)))
}

/// Compares two aggregated values against their seed spreads, in words.
fn verdict(a: f64, sa: f64, b: f64, sb: f64) -> &'static str {
    let d = b - a;
    if d.abs() <= sa + sb {
        "within the seed spread (no clear difference)"
    } else if d > 0.0 {
        "higher, beyond the seed spread"
    } else {
        "lower, beyond the seed spread"
    }
}

/// Runs the ablation; see [`AblateOptions`].
pub fn ablate(o: &AblateOptions) -> Result<()> {
    let t0 = Instant::now();
    let net = Net::from_preset(&o.preset)?;
    if o.seeds.is_empty() {
        bail!("--seeds is empty");
    }
    if o.steps == 0 {
        bail!("--steps must be positive");
    }
    let bin = build_release()?;
    let out = abs(&o.out);
    let objects = abs(&o.objects);
    let mut commands = Vec::new();
    if !objects.join("models/models_info.json").exists() {
        let a = vec!["objects".into(), "--out".into(), objects.to_string_lossy().to_string()];
        commands.push(recorded(&a));
        run(&bin, &a)?;
    }
    let (data, dataset_name) = match &o.dataset {
        Some(d) => {
            let d = abs(d);
            let name = d
                .file_name()
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_else(|| "dataset".into());
            (d, name)
        }
        None => {
            let d = out.join("synthetic");
            commands.extend(crate::synth_default(&bin, &objects, &d, 1)?);
            (d, "synthetic".to_string())
        }
    };
    let mut cx = Ctx {
        net,
        bin,
        data: data.clone(),
        objects,
        runs: out.join(format!("{dataset_name}-{}", o.preset)),
        steps: o.steps,
        batch: o.batch,
        commands,
    };

    // Train and evaluate every (variant, seed) the tables need.
    let variants = variants_for(&o.tables);
    let needs_nofbp = |v: Variant| {
        (o.tables.contains(&3) && matches!(v, Variant::Ffb6d | Variant::Dks(25)))
            || (o.tables.contains(&6) && v == Variant::Ffb6d)
    };
    let mut m: BTreeMap<(Variant, bool), Vec<Value>> = BTreeMap::new();
    let mut train_s: BTreeMap<Variant, Vec<f64>> = BTreeMap::new();
    let n_jobs = variants.len() * o.seeds.len();
    let mut job = 0;
    for &seed in &o.seeds {
        for &v in &variants {
            job += 1;
            eprintln!("xtask ablate: [{job}/{n_jobs}] {} seed {seed}", v.label());
            let summary = cx.train(v, seed)?;
            train_s.entry(v).or_default().push(summary["elapsed_s"].as_f64().unwrap_or(0.0));
            let mut e = metrics_of(&cx.eval(v, seed, true)?);
            e["seed"] = json!(seed);
            m.entry((v, true)).or_default().push(e);
            if needs_nofbp(v) {
                let mut e = metrics_of(&cx.eval(v, seed, false)?);
                e["seed"] = json!(seed);
                m.entry((v, false)).or_default().push(e);
            }
        }
    }

    let results = abs(&o.results);
    let stem = format!("{dataset_name}-{}", o.preset);
    let seeds_s: Vec<String> = o.seeds.iter().map(|x| x.to_string()).collect();
    let header = format!(
        "Dataset `{}` ({}), preset `{}`, {} training steps × batch {} per run, seeds {}. \
         Each cell: mean ± half the range over seeds [per-seed values]. ADD-S / ADD(S): \
         class-mean AUC (YCB-Video protocol, max 0.1 m) on the test split. Timings: median \
         per frame after the first, on this CPU while the machine may be shared (see \
         hardware in the JSON).\n",
        relative(&data.display().to_string()),
        dataset_name,
        o.preset,
        o.steps,
        o.batch,
        seeds_s.join(", ")
    );
    let common = json!({
        "dataset": relative(&data.display().to_string()), "preset": o.preset, "steps": o.steps, "batch": o.batch,
        "seeds": o.seeds, "hardware": hardware(),
        "elapsed_s_total": t0.elapsed().as_secs_f64(),
        "train_elapsed_s": train_s.iter().map(|(v, t)| (v.name(), json!(t))).collect::<BTreeMap<_, _>>(),
    });
    let get = |v: Variant, fbp: bool| m.get(&(v, fbp)).cloned().unwrap_or_default();

    if o.tables.contains(&3) {
        let mut md = format!("# Table 3 — background-point filtering (FBP) on / off\n\n{header}\n");
        md.push_str("| method | FBP | ADD-S AUC | ADD(S) AUC | ms/frame (prep+net+pose) |\n|---|---|---:|---:|---:|\n");
        let mut rows = Vec::new();
        for v in [Variant::Ffb6d, Variant::Dks(25)] {
            for fbp in [false, true] {
                let ps = get(v, fbp);
                let (_, a) = agg(&ps, "adds_auc", 2);
                let (_, b) = agg(&ps, "add_s_auc", 2);
                let (_, t) = agg(&ps, "ms_total", 1);
                md.push_str(&format!(
                    "| {} | {} | {a} | {b} | {t} |\n",
                    v.label(),
                    if fbp { "yes" } else { "no" }
                ));
                rows.push(json!({ "variant": v.name(), "fbp": fbp, "per_seed": ps }));
            }
        }
        md.push_str("\nWhat this shows on this data (computed from the numbers above; the paper reports that FBP raises accuracy and lowers run time):\n\n");
        for v in [Variant::Ffb6d, Variant::Dks(25)] {
            let (off, on) = (get(v, false), get(v, true));
            for (key, what) in [("adds_auc", "ADD-S"), ("add_s_auc", "ADD(S)")] {
                if let Some((a, b, word)) = compare(&off, &on, key) {
                    md.push_str(&format!(
                        "- {}: {what} with FBP {b:.2} vs without {a:.2} — {word}.\n",
                        v.label()
                    ));
                }
            }
        }
        md.push_str("- FBP on and off vote with the same points (the predicted foreground); FBP on runs the FFB6D network's centre and keypoint heads only on them, so the offsets of the voting points, and the poses, are the same by construction (tested), and only the network time can differ. The compact network (`--preset tiny`) runs its heads on every point in both rows.\n");
        let (d, f) = (get(Variant::Dks(25), true), get(Variant::Ffb6d, true));
        if let Some((a, b, word)) = compare(&f, &d, "add_s_auc") {
            md.push_str(&format!(
                "- DKS-25 vs FFB6D-style training (both with FBP), ADD(S): {b:.2} vs {a:.2} — {word}.\n"
            ));
        }
        let j = json!({ "table": 3, "common": common, "rows": rows });
        write_table(&results, &stem, 3, &md, &j, &cx.commands)?;
    }

    if o.tables.contains(&4) {
        let mut md = format!("# Table 4 — keypoint selection: FPS8 vs DKS-10/25/50\n\n{header}\n");
        md.push_str("FPS8 is FFB6D's training (the mesh's 8 FPS keypoints, offset-loss weight 1 on every foreground point), as in the paper. Keypoint error: mean distance between the voted and the ground-truth keypoints (the 8 mesh keypoints at the GT pose, smallest over the object's symmetries), over the test instances with an estimate; the instances without one are counted in `missed`. All rows with FBP.\n\n");
        md.push_str(
            "| keypoints | kp error (cm) | missed | ADD-S AUC | ADD(S) AUC |\n|---|---:|---:|---:|---:|\n",
        );
        let mut rows = Vec::new();
        let vs = [Variant::Ffb6d, Variant::Dks(10), Variant::Dks(25), Variant::Dks(50)];
        let label =
            |v: Variant| if v == Variant::Ffb6d { "FPS8 (FFB6D)".to_string() } else { v.label() };
        for v in vs {
            let ps = get(v, true);
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} |\n",
                label(v),
                agg(&ps, "kp_err_cm", 3).1,
                agg(&ps, "n_missed", 1).1,
                agg(&ps, "adds_auc", 2).1,
                agg(&ps, "add_s_auc", 2).1
            ));
            rows.push(json!({ "variant": v.name(), "per_seed": ps }));
        }
        let best = vs
            .iter()
            .filter_map(|&v| agg(&get(v, true), "add_s_auc", 2).0.map(|x| (v, x)))
            .max_by(|a, b| a.1.total_cmp(&b.1));
        md.push_str("\nWhat this shows on this data (the paper finds DKS-25 best, ahead of FPS8, DKS-10 and DKS-50):\n\n");
        if let Some((bv, bx)) = best {
            md.push_str(&format!("- Highest ADD(S): {} ({bx:.2}).\n", label(bv)));
            let f = get(Variant::Ffb6d, true);
            let d = get(Variant::Dks(25), true);
            if let Some((a, b, word)) = compare(&f, &d, "add_s_auc") {
                md.push_str(&format!("- DKS-25 vs FPS8, ADD(S): {b:.2} vs {a:.2} — {word}.\n"));
            }
        }
        let j = json!({ "table": 4, "common": common, "rows": rows });
        write_table(&results, &stem, 4, &md, &j, &cx.commands)?;
    }

    if o.tables.contains(&5) {
        let mut md = format!("# Table 5 — point segmentation mIoU\n\n{header}\n");
        md.push_str("mIoU: mean over the objects of the per-point segmentation IoU on the test split (background not in the mean), with FBP. The paper reports DKS-Net's segmentation above FFB6D's.\n\n");
        md.push_str("| method | mIoU (%) |\n|---|---:|\n");
        let mut rows = Vec::new();
        for v in [Variant::Ffb6d, Variant::Dks(25)] {
            let ps = get(v, true);
            md.push_str(&format!("| {} | {} |\n", v.label(), agg(&ps, "miou", 2).1));
            rows.push(json!({ "variant": v.name(), "per_seed": ps }));
        }
        if let Some((a, b, word)) =
            compare(&get(Variant::Ffb6d, true), &get(Variant::Dks(25), true), "miou")
        {
            md.push_str(&format!(
                "\nWhat this shows on this data: DKS-25 vs FFB6D mIoU {b:.2} vs {a:.2} — {word}.\n"
            ));
        }
        let j = json!({ "table": 5, "common": common, "rows": rows });
        write_table(&results, &stem, 5, &md, &j, &cx.commands)?;
    }

    if o.tables.contains(&6) {
        let mut md = format!("# Table 6 — parameters and run time per frame\n\n{header}\n");
        md.push_str("| method | parameters | network forward (ms) | pose estimation (ms) | total (ms) |\n|---|---:|---:|---:|---:|\n");
        let mut rows = Vec::new();
        for (v, fbp) in [(Variant::Ffb6d, false), (Variant::Dks(25), true)] {
            let ps = get(v, fbp);
            let params = ps.first().and_then(|p| p["n_params"].as_u64()).unwrap_or(0);
            let tot: Vec<Value> = ps
                .iter()
                .map(|p| {
                    json!({ "net_pose": p["ms_network"].as_f64().unwrap_or(0.0) + p["ms_pose"].as_f64().unwrap_or(0.0) })
                })
                .collect();
            md.push_str(&format!(
                "| {}{} | {params} | {} | {} | {} |\n",
                v.label(),
                if fbp { " + FBP" } else { "" },
                agg(&ps, "ms_network", 1).1,
                agg(&ps, "ms_pose", 1).1,
                agg(&tot, "net_pose", 1).1
            ));
            rows.push(json!({ "variant": v.name(), "fbp": fbp, "per_seed": ps }));
        }
        let d = get(Variant::Dks(25), true);
        md.push_str(&format!(
            "\nPreprocessing on its own line (depth → sampled points, normals, neighbour indices, image resize; `tiny` preset): {} ms per frame; file reading {} ms. Total in the table = network + pose, as in the paper.\n",
            agg(&d, "ms_prep", 1).1,
            agg(&d, "ms_load", 1).1
        ));
        md.push_str("\nThe paper's figures (RTX 2080, full FFB6D network): 35 ms network + 70 ms pose = 105 ms. Ours are CPU figures of the `tiny` network, so only the split between network and pose is comparable, not the totals.\n");
        let j = json!({ "table": 6, "common": common, "rows": rows });
        write_table(&results, &stem, 6, &md, &j, &cx.commands)?;
    }
    eprintln!("xtask ablate: done in {:.1} min", t0.elapsed().as_secs_f64() / 60.0);
    Ok(())
}

fn write_table(
    dir: &Path,
    stem: &str,
    table: u32,
    md: &str,
    j: &Value,
    commands: &[String],
) -> Result<()> {
    let commands: Vec<String> = commands.iter().map(|c| relative(c)).collect();
    let mut md = md.to_string();
    md.push_str("\n## Commands\n\n```\n");
    for c in &commands {
        md.push_str(c);
        md.push('\n');
    }
    md.push_str("```\n");
    let mut j = j.clone();
    j["commands"] = json!(commands);
    let base = dir.join(format!("{stem}-table{table}"));
    write_atomic(&base.with_extension("md"), md.as_bytes())?;
    write_atomic(
        &base.with_extension("json"),
        &serde_json::to_vec_pretty(&j).context("serialising the table")?,
    )?;
    println!("{md}");
    eprintln!("xtask ablate: wrote {}.md and .json", base.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tables_need_the_right_variants() {
        assert_eq!(variants_for(&[3]), vec![Variant::Ffb6d, Variant::Dks(25)]);
        assert_eq!(
            variants_for(&[3, 4, 5, 6]),
            vec![Variant::Ffb6d, Variant::Dks(10), Variant::Dks(25), Variant::Dks(50)]
        );
        assert_eq!(variants_for(&[5]), vec![Variant::Ffb6d, Variant::Dks(25)]);
    }

    #[test]
    fn aggregation_and_verdicts() {
        let ps = vec![json!({"x": 1.0}), json!({"x": 3.0})];
        let (m, text) = agg(&ps, "x", 1);
        assert_eq!(m, Some(2.0));
        assert_eq!(text, "2.0 ± 1.0 [1.0, 3.0]");
        assert_eq!(stat(&ps, "x").map(|s| s.1), Some(1.0));
        let other = vec![json!({"x": 6.0}), json!({"x": 8.0})];
        assert_eq!(compare(&ps, &other, "x"), Some((2.0, 7.0, "higher, beyond the seed spread")));
        assert_eq!(agg(&[], "x", 1), (None, "–".into()));
        assert!(verdict(50.0, 1.0, 51.5, 1.0).starts_with("within"));
        assert!(verdict(50.0, 1.0, 53.0, 1.0).starts_with("higher"));
        assert!(verdict(50.0, 0.0, 49.0, 0.0).starts_with("lower"));
    }
}
