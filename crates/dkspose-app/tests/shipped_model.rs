//! The shipped `data/models/ycbv-synth` model, as a user runs it: its manifest's sha256
//! matches the checkpoint, and on the real YCB-Video frames of ../shared (never used for
//! training or choosing) it keeps what docs/sim-to-real.md reports — it finds frame 2's
//! mug, and what it finds has ADD-S < 2 cm with ICP. A regression guard for the shipped file and for
//! everything between it and a pose (loading, objects by id, prediction, ICP, scoring).

#![allow(clippy::unwrap_used)] // test setup

use std::path::{Path, PathBuf};

use dkspose::objects::{Meshes, ObjectSet};
use dkspose::{Predictor, PredictorConfig};
use dkspose_app::eval::{evaluate, EvalConfig, Source};
use sha2::Digest;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn shared_ycb() -> PathBuf {
    dkspose_shared::require("data/ycbv")
}

#[test]
fn manifest_names_the_checkpoint_it_ships() {
    let dir = root().join("data/models/ycbv-synth");
    let bytes = std::fs::read(dir.join("model.safetensors")).unwrap();
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    let sha: String = sha2::Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect();
    assert_eq!(manifest["model_sha256"], sha.as_str());
    assert_eq!(manifest["model_bytes"], bytes.len());
    // No third-party meshes are shipped.
    let models = dir.join("objects/models");
    let plys = std::fs::read_dir(&models)
        .unwrap()
        .filter(|e| e.as_ref().is_ok_and(|e| e.path().extension().is_some_and(|x| x == "ply")))
        .count();
    assert_eq!(plys, 0, "{} holds meshes", models.display());
}

#[test]
fn shipped_model_on_the_real_ycbv_frames() {
    let ycb = shared_ycb();
    let dir = root().join("data/models/ycbv-synth");
    let model_objects =
        ObjectSet::load_with(&dir.join("objects"), Meshes::From(&ycb.join("models"))).unwrap();
    let ds = rgbd_io::YcbDataset::open(&ycb).unwrap();
    let objects = ObjectSet::from_ycb(&ds, &ycb.join("keypoints"))
        .unwrap()
        .restrict_to(&ObjectSet::load_with(&dir.join("objects"), Meshes::NotNeeded).unwrap())
        .unwrap();
    let predictor = Predictor::new(
        &dir.join("model.safetensors"),
        model_objects,
        PredictorConfig { refine: Some(Default::default()), ..Default::default() },
    )
    .unwrap();
    let cfg = EvalConfig { split: "data".into(), ..Default::default() };
    let r = evaluate(&ds, &objects, &Source::Network(&predictor), &cfg, |_, _, _, _| {}).unwrap();
    assert_eq!(r.n_frames, 2);
    assert_eq!(r.n_instances, 6, "gelatin box, mug, foam brick in both frames");
    let found: Vec<(u32, u32, f64)> =
        r.instances.iter().filter_map(|i| Some((i.im_id, i.obj_id, i.adds?))).collect();
    // Measured with the shipped model (docs/sim-to-real.md): 1 of 6 found, frame 2's
    // mug at ADD-S 1.25 cm; the model before it found 3 (both mugs, one foam brick).
    assert!(found.iter().any(|&(im, id, _)| (im, id) == (2, 14)), "found {found:?}");
    assert!(found.iter().all(|f| f.2 < 0.02), "ADD-S (m) {found:?}");
}

/// The user's first command: `dkspose predict --model ycbv-synth` on a real frame's
/// files, with no meshes (the model ships without them) and no training step.
#[test]
fn predict_runs_the_shipped_model_on_a_real_frame_without_meshes() {
    let ycb = shared_ycb();
    let frame = ycb.join("data/0000");
    let out = std::env::temp_dir().join(format!("dkspose-shipped-{}.csv", std::process::id()));
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_dkspose"))
        .current_dir(root())
        .args(["predict", "--model", "ycbv-synth", "--rgb"])
        .arg(frame.join("000002-color.png"))
        .arg("--depth")
        .arg(frame.join("000002-depth.png"))
        .args(["--camera", "data/cameras/ycbv-camera1.json", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(st.status.success(), "predict failed: {}", String::from_utf8_lossy(&st.stderr));
    let csv = std::fs::read_to_string(&out).unwrap();
    let _ = std::fs::remove_file(&out);
    // docs/sim-to-real.md: in frame 000002 the mug (YCB-Video class 14) is found (in
    // frame 000001 the shipped model misses it). 5 cm guards the prediction path from
    // regressing to a miss (YCB-Video's AUC counts up to 10 cm).
    let gt_t_mm = mug_translation_mm(&ycb);
    let mug = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect::<Vec<_>>())
        .find(|f| f.get(2) == Some(&"14"))
        .unwrap_or_else(|| panic!("no mug in\n{csv}"));
    let t: Vec<f64> = mug[5].split_whitespace().map(|v| v.parse().unwrap()).collect();
    let d = (0..3).map(|i| (t[i] - gt_t_mm[i]).powi(2)).sum::<f64>().sqrt();
    assert!(d < 50.0, "mug centre {d:.1} mm from the ground truth: {t:?} vs {gt_t_mm:?}");
}

/// `--device`: an unknown name and, in a build without the `cuda` feature, `cuda` are
/// errors before any work, saying what to do; the shipped (compact) model on a GPU is an
/// error in any build, since that network's kernels are host code.
#[test]
fn predict_device_errors_say_what_to_do() {
    let frame = shared_ycb().join("data/0000");
    let run = |device: &str| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_dkspose"))
            .current_dir(root())
            .args(["predict", "--model", "ycbv-synth", "--device", device, "--rgb"])
            .arg(frame.join("000001-color.png"))
            .arg("--depth")
            .arg(frame.join("000001-depth.png"))
            .args(["--camera", "data/cameras/ycbv-camera1.json", "--out"])
            .arg(std::env::temp_dir().join("dkspose-device-never-written.csv"))
            .output()
            .unwrap();
        assert!(!o.status.success(), "--device {device} succeeded");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let e = run("tpu");
    assert!(e.contains("unknown device") && e.contains("cuda:N"), "{e}");
    let e = run("cuda");
    let expected = if cfg!(feature = "cuda") {
        "the compact network runs on the CPU only" // or no GPU: "no usable CUDA device"
    } else {
        "rebuild with `--features cuda`"
    };
    assert!(e.contains(expected) || e.contains("no usable CUDA device"), "{e}");
}

/// The mug's ground-truth translation (mm) in real frame 0000/000002.
fn mug_translation_mm(ycb: &Path) -> [f64; 3] {
    let ds = rgbd_io::YcbDataset::open(ycb).unwrap();
    let f = ds.load_ycb_frame(&rgbd_io::ycb::YcbFrameId::Real { video: 0, frame: 2 }).unwrap();
    let g = f.gt.iter().find(|g| g.obj_id == 14).expect("the mug is in the frame");
    std::array::from_fn(|i| g.pose.t[i] * 1000.0)
}

/// The shipped `data/models/lmo-synth` model: its manifest names the checkpoint, it
/// ships no meshes, and from a fresh clone `dkspose eval` scores it on the real LM-O
/// frame of ../shared (test only) with no `--objects` (LM-O's models score it, and
/// serve ICP through `--meshes`) and no training step, keeping what
/// docs/sim-to-real.md reports.
#[test]
fn shipped_lmo_model_on_the_real_lmo_frame() {
    let dir = root().join("data/models/lmo-synth");
    let bytes = std::fs::read(dir.join("model.safetensors")).unwrap();
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    let sha: String = sha2::Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect();
    assert_eq!(manifest["model_sha256"], sha.as_str());
    assert!(!dir.join("objects/models/obj_000001.ply").exists(), "no meshes shipped");
    let lmo = dkspose_shared::require("data/lmo");
    let out = std::env::temp_dir().join(format!("dkspose-lmo-shipped-{}", std::process::id()));
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_dkspose"))
        .current_dir(root())
        .args(["eval", "--quiet", "--no-vsd", "--max-frames", "1", "--overlays", "0", "--dataset"])
        .arg(&lmo)
        .args(["--icp", "--meshes"])
        .arg(lmo.join("models"))
        .args(["--checkpoint", "data/models/lmo-synth/model.safetensors", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("eval.json")).unwrap()).unwrap();
    let _ = std::fs::remove_dir_all(&out);
    assert_eq!((j["n_frames"].as_u64(), j["n_instances"].as_u64()), (Some(1), Some(8)));
    let found: Vec<f64> =
        j["instances"].as_array().unwrap().iter().filter_map(|i| i["adds"].as_f64()).collect();
    // docs/sim-to-real.md: 6 of the 8 objects get an estimate (not ape, eggbox), 4 of
    // them (can, cat, duck, hole puncher) with ADD-S under 2 cm after ICP.
    assert!(found.len() >= 6, "found {}: {found:?}", found.len());
    assert!(found.iter().filter(|d| **d < 0.02).count() >= 4, "ADD-S (m) {found:?}");
}
