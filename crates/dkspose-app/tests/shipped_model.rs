//! The shipped `data/models/ycbv-synth` model, as a user runs it: its manifest's sha256
//! matches the checkpoint, and on the real YCB-Video frames of ../shared (never used for
//! training or choosing) it keeps what docs/sim-to-real.md reports — the objects it
//! finds have ADD-S < 2 cm with ICP. A regression guard for the shipped file and for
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
    let found: Vec<f64> = r.instances.iter().filter_map(|i| i.adds).collect();
    // docs/sim-to-real.md: 3 of 6 found, ADD-S 0.39–1.34 cm.
    assert!(found.len() >= 3, "found {} instances: {found:?}", found.len());
    assert!(found.iter().all(|d| *d < 0.02), "ADD-S (m) {found:?}");
}
