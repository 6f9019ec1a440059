//! Commands on trained models: `predict`, `models` (list, pack).

use super::*;
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use dkspose::{ObjectSet, Predictor, PredictorConfig};
use dkspose_app::overlay;
use rgbd_io::BopDataset;
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub(crate) struct PredictArgs {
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
    /// The objects' meshes, for a model shipped without them (`ycbv-synth`,
    /// `lmo-synth`): a BOP models directory (`obj_ID.ply`, e.g. LM-O's `models/`) or a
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
    /// Fit with RANSAC over the keypoint correspondences instead of least squares.
    #[arg(long)]
    ransac: bool,
    #[command(flatten)]
    inference: InferenceArgs,
}

#[derive(Subcommand, Debug)]
pub(crate) enum ModelsCmd {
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

/// Where shipped models live: `$DKSPOSE_MODELS`, else `data/models` of the current
/// directory.
pub(crate) fn models_root() -> PathBuf {
    std::env::var_os("DKSPOSE_MODELS").map_or_else(|| PathBuf::from("data/models"), PathBuf::from)
}

/// The checkpoint of `--model NAME|DIR`.
pub(crate) fn model_checkpoint(name: &str) -> Result<PathBuf> {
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
pub(crate) fn list_models(root: &Path) -> Result<Vec<String>> {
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

pub(crate) fn read_json(p: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: invalid JSON", p.display()))
}

pub(crate) fn cmd_models_pack(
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
    // A fine-tuned run records where its weights started, so the manifest keeps the
    // whole training history.
    let parent = match train_config.get("init_from").and_then(|v| v.as_str()) {
        Some(init) => Some(parent_record(Path::new(init), 0)?),
        None => None,
    };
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
        "initialised_from": parent,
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

/// What a run's `init_from` checkpoint was: the manifest of a shipped model, or the
/// configuration, steps and time of a training run, with the checkpoint's sha256.
/// A manifest is taken only when its sha256 is that of the checkpoint: a shipped
/// model replaced since the run started would otherwise lend the run a false history.
/// A run that was itself fine-tuned records its own parent the same way (`depth`:
/// how many generations up this is; the chain is cut, with an error, at 16).
fn parent_record(ck: &Path, depth: usize) -> Result<serde_json::Value> {
    if depth >= 16 {
        bail!("{}: more than 16 generations of init_from (a cycle?)", ck.display());
    }
    use sha2::Digest;
    let dir = ck.parent().unwrap_or(Path::new("."));
    let bytes = std::fs::read(ck).with_context(|| {
        format!("reading {}, the checkpoint the run was initialised from", ck.display())
    })?;
    let sha: String = sha2::Sha256::digest(&bytes).iter().map(|x| format!("{x:02x}")).collect();
    if dir.join("manifest.json").is_file() {
        let mut m = read_json(&dir.join("manifest.json"))?;
        let listed = m.get("model_sha256").and_then(|v| v.as_str()).unwrap_or("none");
        if listed != sha {
            bail!(
                "{}: the run was initialised from this checkpoint, but its manifest.json lists                  sha256 {listed} and the file is {sha} (replaced since?); pack from a run whose                  starting checkpoint is still in place",
                ck.display()
            );
        }
        m["checkpoint"] = ck.display().to_string().into();
        return Ok(m);
    }
    if dir.join("train_config.json").is_file() && dir.join("state.json").is_file() {
        let state = read_json(&dir.join("state.json"))?;
        let train_config = read_json(&dir.join("train_config.json"))?;
        let grandparent = match train_config.get("init_from").and_then(|v| v.as_str()) {
            Some(init) => Some(parent_record(Path::new(init), depth + 1)?),
            None => None,
        };
        return Ok(serde_json::json!({
            "checkpoint": ck.display().to_string(),
            "model_sha256": sha,
            "train_config": train_config,
            "steps": state["step"],
            "training_seconds": state["elapsed_s"],
            "initialised_from": grandparent,
        }));
    }
    bail!(
        "{}: the run was initialised from this checkpoint, which has no manifest.json or \
         train_config.json + state.json beside it to record",
        ck.display()
    )
}

pub(crate) fn cmd_models() -> Result<()> {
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

pub(crate) fn cmd_predict(a: &PredictArgs) -> Result<()> {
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
    // Meshes are needed only by ICP and the overlay: a model shipped without them
    // (ycbv-synth) predicts from its keypoints alone.
    let how = match (&a.meshes, a.inference.icp || a.overlay.is_some()) {
        (Some(m), _) => dkspose::Meshes::From(m),
        (None, true) => dkspose::Meshes::Here,
        (None, false) => dkspose::Meshes::NotNeeded,
    };
    let objects = ObjectSet::load_with(&objects_dir, how)
        .with_context(|| format!("loading objects from {}", objects_dir.display()))?;
    let cfg = a.inference.predictor_config_for(Some(&checkpoint));
    let predictor = Predictor::new(&checkpoint, objects.clone(), cfg)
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
