//! `predict` on a user's own frame files gives what the dataset path gives for the same
//! frame: on a synthetic BOP frame through the binary, and on a real YCB-Video frame of
//! ../shared through the library (files with a BOP camera.json vs the native loader).

#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions

use std::path::{Path, PathBuf};
use std::process::Command;

mod common;

use dkspose::prep::PrepConfig;
use dkspose::{ObjectSet, Predictor, PredictorConfig};
use dkspose_app::train::train;

fn tmp(name: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("dkspose-predict-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&p);
    std::fs::create_dir_all(&p).unwrap();
    p
}

/// A tiny dataset and a checkpoint trained for two steps on it (the poses are poor,
/// but files and dataset must give the same ones).
fn trained() -> (PathBuf, PathBuf) {
    static F: std::sync::OnceLock<(PathBuf, PathBuf)> = std::sync::OnceLock::new();
    F.get_or_init(train_fixture).clone()
}

fn train_fixture() -> (PathBuf, PathBuf) {
    let root = tmp("fixture");
    let objects_dir = root.join("objects");
    dks_synth::objects::write_builtin_objects(&objects_dir).unwrap();
    let models = ObjectSet::load(&objects_dir).unwrap().models();
    let ds = root.join("ds");
    for (split, seed) in [("train", 5u64), ("test", 99)] {
        let cfg = dks_synth::scene::SynthConfig {
            n_scenes: 1,
            views_per_scene: 2,
            seed,
            ..Default::default()
        };
        dks_synth::scene::write_dataset_root(&ds, &cfg, &models).unwrap();
        dks_synth::scene::generate_dataset(&cfg, &models, &ds.join(split), &|_, _| {}).unwrap();
    }
    let out = root.join("run");
    let opts = common::tiny_train_options(ds.clone(), objects_dir, out.clone(), 2);
    let s = train(&opts).unwrap();
    (s.checkpoint, ds)
}

/// The rows of a results CSV without the time column.
fn rows(csv: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(csv).unwrap();
    text.lines().skip(1).map(|l| l.rsplit_once(',').unwrap().0.to_string()).collect()
}

fn predict(args: &[&str], ck: &Path, out: &Path) {
    let o = Command::new(env!("CARGO_BIN_EXE_dkspose"))
        .arg("predict")
        .arg("--checkpoint")
        .arg(ck)
        .args(["--background-votes", "--points", "256", "--out"])
        .arg(out)
        .args(args)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "predict {args:?} failed:\n{err}");
}

#[test]
fn predict_on_files_equals_predict_on_the_dataset_image() {
    let (ck, ds) = trained();
    let dir = tmp("out");
    let s = |p: PathBuf| p.to_string_lossy().into_owned();
    let im = ds.join("test/000000");
    // No --objects: the run's objects/ beside the checkpoint are used.
    predict(
        &[
            "--rgb",
            &s(im.join("rgb/000000.png")),
            "--depth",
            &s(im.join("depth/000000.png")),
            "--camera",
            &s(ds.join("camera.json")),
        ],
        &ck,
        &dir.join("files.csv"),
    );
    predict(
        &["--dataset", &s(ds.clone()), "--scene", "0", "--image", "0"],
        &ck,
        &dir.join("dataset.csv"),
    );
    let (a, b) = (rows(&dir.join("files.csv")), rows(&dir.join("dataset.csv")));
    assert!(!a.is_empty(), "no poses");
    assert_eq!(a, b, "files and dataset image disagree");
    // The scene's objects are 0.45–0.75 m away; the old depth-unit bug put every pose
    // within 1 cm of the camera. t is the last field, "x y z" in mm.
    for r in &a {
        let t = r.rsplit(',').next().unwrap();
        let tz: f64 = t.split_whitespace().nth(2).unwrap().parse().unwrap();
        assert!(tz > 150.0 && tz < 3000.0, "t_z {tz} mm in {r}");
    }
}

#[test]
fn a_real_ycb_frame_from_files_equals_the_native_loader() {
    let root = dkspose_shared::require("data/ycbv");
    let ds = rgbd_io::YcbDataset::open(&root).unwrap();
    let id = rgbd_io::ycb::YcbFrameId::Real { video: 0, frame: 1 };
    let native = ds.load_ycb_frame(&id).unwrap();
    // The user's way: the colour and depth PNGs plus a BOP camera.json (YCB-Video's
    // depth PNG counts 0.1 mm, its factor_depth 10000).
    let dir = tmp("ycb");
    let k = native.intrinsics;
    let cam = format!(
        "{{\"fx\": {}, \"fy\": {}, \"cx\": {}, \"cy\": {}, \"width\": {}, \"height\": {}, \"depth_scale\": 0.1}}",
        k.fx, k.fy, k.cx, k.cy, k.width, k.height
    );
    std::fs::write(dir.join("camera.json"), cam).unwrap();
    let prefix = root.join("data/0000/000001");
    let files = rgbd_io::load_frame_files(
        &prefix.with_file_name("000001-color.png"),
        &prefix.with_file_name("000001-depth.png"),
        &dir.join("camera.json"),
    )
    .unwrap();
    assert_eq!(files.rgb, native.rgb);
    assert_eq!((files.depth.width, files.depth.height), (native.depth.width, native.depth.height));
    let max_err = files
        .depth
        .data
        .iter()
        .zip(&native.depth.data)
        .map(|(a, b)| (a - b).abs() / b.abs().max(1e-3))
        .fold(0f32, f32::max);
    assert!(max_err < 1e-6, "depth differs by {max_err} (relative)");
    let valid = native.depth.data.iter().filter(|z| **z > 0.3 && **z < 3.0).count();
    assert!(valid > native.depth.data.len() / 2, "depth not in metres: {valid} plausible");

    let (ck, _) = trained();
    let objects = ObjectSet::load(&dkspose::objects::objects_beside(&ck).unwrap()).unwrap();
    let vote = hough_vote::VoteConfig { fbp: false, ..Default::default() };
    let cfg = PredictorConfig {
        prep: PrepConfig { n_points: 256, ..PrepConfig::tiny() },
        vote,
        ..Default::default()
    };
    let p = Predictor::new(&ck, objects, cfg).unwrap();
    let (ea, eb) = (p.predict(&files).unwrap(), p.predict(&native).unwrap());
    assert!(!ea.is_empty());
    assert_eq!(ea.len(), eb.len());
    for (x, y) in ea.iter().zip(&eb) {
        assert_eq!(x.obj_id, y.obj_id);
        assert!((x.pose.t - y.pose.t).norm() < 1e-6, "{:?} vs {:?}", x.pose.t, y.pose.t);
        assert!((x.pose.r - y.pose.r).norm() < 1e-6);
        assert!(x.pose.t.z > 0.3, "t_z {} m", x.pose.t.z);
    }
}

#[test]
fn a_packed_model_lists_and_predicts_like_its_run() {
    let (ck, ds) = trained();
    let run = ck.parent().unwrap().to_path_buf();
    let root = tmp("models");
    let bin = env!("CARGO_BIN_EXE_dkspose");
    let o = Command::new(bin)
        .args(["models", "pack", "--description", "test model", "--data", "two frames"])
        .arg("--run")
        .arg(&run)
        .arg("--out")
        .arg(root.join("m"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("m/manifest.json")).unwrap())
            .unwrap();
    assert_eq!(manifest["steps"], 2);
    assert_eq!(manifest["model_sha256"].as_str().map(str::len), Some(64));
    let o = Command::new(bin).arg("models").env("DKSPOSE_MODELS", &root).output().unwrap();
    let listing = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && listing.contains("m: test model"), "{listing}");

    // A run fine-tuned from a shipped model: its manifest embeds the parent's; a parent
    // with nothing to record beside it is an error naming it.
    let pack_child = |init: &Path, out: &str| {
        let child = root.join(format!("run-{out}"));
        common::copy_dir(&run, &child);
        let cfg_path = child.join("train_config.json");
        let mut cfg: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&cfg_path).unwrap()).unwrap();
        cfg["init_from"] = init.to_string_lossy().into_owned().into();
        std::fs::write(&cfg_path, serde_json::to_vec(&cfg).unwrap()).unwrap();
        Command::new(bin)
            .args(["models", "pack", "--description", "fine-tuned", "--data", "more frames"])
            .arg("--run")
            .arg(&child)
            .arg("--out")
            .arg(root.join(out))
            .output()
            .unwrap()
    };
    let o = pack_child(&root.join("m/model.safetensors"), "m2");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let child: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("m2/manifest.json")).unwrap())
            .unwrap();
    assert_eq!(child["initialised_from"]["model_sha256"], manifest["model_sha256"]);
    assert_eq!(child["initialised_from"]["description"], "test model");
    // A run fine-tuned from that fine-tuned run: the history goes back two generations.
    let o = pack_child(&root.join("run-m2/model.safetensors"), "m5");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let grandchild: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("m5/manifest.json")).unwrap())
            .unwrap();
    let parent = &grandchild["initialised_from"];
    assert_eq!(parent["model_sha256"].as_str().map(str::len), Some(64));
    assert!(parent["train_config"]["init_from"]
        .as_str()
        .is_some_and(|p| p.ends_with("model.safetensors")));
    assert_eq!(parent["initialised_from"]["description"], "test model");
    let lone = root.join("lone");
    std::fs::create_dir_all(&lone).unwrap();
    std::fs::copy(root.join("m/model.safetensors"), lone.join("model.safetensors")).unwrap();
    let o = pack_child(&lone.join("model.safetensors"), "m3");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("lone") && err.contains("initialised"), "{err}");
    // A shipped parent whose file no longer is the one its manifest describes.
    let moved = root.join("moved");
    common::copy_dir(&root.join("m"), &moved);
    let mut b = std::fs::read(moved.join("model.safetensors")).unwrap();
    let last = b.len() - 1;
    b[last] ^= 1;
    std::fs::write(moved.join("model.safetensors"), b).unwrap();
    let o = pack_child(&moved.join("model.safetensors"), "m4");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("moved") && err.contains("sha256"), "{err}");
    let s = |p: PathBuf| p.to_string_lossy().into_owned();
    let im = ds.join("test/000000");
    let files = [
        "--rgb".to_string(),
        s(im.join("rgb/000000.png")),
        "--depth".into(),
        s(im.join("depth/000000.png")),
        "--camera".into(),
        s(ds.join("camera.json")),
    ];
    let run_predict = |model: &[&str], out: &Path| {
        let o = Command::new(bin)
            .arg("predict")
            .args(model)
            .args(["--background-votes", "--points", "256", "--out"])
            .arg(out)
            .args(&files)
            .env("DKSPOSE_MODELS", &root)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    run_predict(&["--model", "m"], &root.join("a.csv"));
    run_predict(&["--checkpoint", &s(ck.clone())], &root.join("b.csv"));
    let (a, b) = (rows(&root.join("a.csv")), rows(&root.join("b.csv")));
    assert!(!a.is_empty());
    assert_eq!(a, b);
    let o = Command::new(bin)
        .args(["predict", "--model", "nope", "--out"])
        .arg(root.join("c.csv"))
        .args(&files)
        .env("DKSPOSE_MODELS", &root)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("no model 'nope'") && err.contains("m"), "{err}");
}

/// A model of 3 of YCB-Video's 21 classes (ids from classes.txt) evaluates on the real
/// frames with `--ycb-keypoints`: its objects are matched by id, the others skipped.
#[test]
fn a_model_of_some_ycb_classes_evaluates_on_the_21_class_dataset() {
    let ycb = dkspose_shared::require("data/ycbv");
    let classes = rgbd_io::ycb::read_list_txt(&ycb.join("image_sets/classes.txt")).unwrap();
    let root = tmp("ycb-subset");
    let names = ["009_gelatin_box", "025_mug", "061_foam_brick"];
    let named: Vec<dks_synth::objects::NamedModel> = names
        .iter()
        .map(|n| {
            let mesh =
                rgbd_io::obj::read_obj(&ycb.join("models").join(n).join("textured.obj"), 1.0)
                    .unwrap();
            let id = classes.iter().position(|c| c == n).unwrap() as u32 + 1;
            let info = dks_synth::models::model_info_of(&mesh);
            dks_synth::objects::NamedModel {
                name: n.to_string(),
                symmetric: *n == "061_foam_brick",
                model: rgbd_io::ObjectModel { obj_id: id, mesh, info },
            }
        })
        .collect();
    let objects_dir = root.join("objects");
    dks_synth::objects::write_objects_dir(&objects_dir, &named, 0).unwrap();
    let models: Vec<_> = named.iter().map(|n| n.model.clone()).collect();
    let ds = root.join("ds");
    let cfg = dks_synth::scene::SynthConfig {
        n_scenes: 1,
        views_per_scene: 1,
        seed: 3,
        ..Default::default()
    };
    dks_synth::scene::write_dataset_root(&ds, &cfg, &models).unwrap();
    dks_synth::scene::generate_dataset(&cfg, &models, &ds.join("train"), &|_, _| {}).unwrap();
    let s = train(&common::tiny_train_options(ds, objects_dir, root.join("run"), 1)).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_dkspose"))
        .args(["eval", "--quiet", "--split", "data", "--points", "256", "--overlays", "0"])
        .arg("--dataset")
        .arg(&ycb)
        .arg("--ycb-keypoints")
        .arg(ycb.join("keypoints"))
        .arg("--checkpoint")
        .arg(&s.checkpoint)
        .arg("--out")
        .arg(root.join("eval"))
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}\n{}", out, String::from_utf8_lossy(&o.stderr));
    assert!(out.contains("the model predicts 3 objects"), "{out}");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("eval/eval.json")).unwrap())
            .unwrap();
    // Frames 1 and 2 of video 0000 show exactly these three objects.
    let ids: Vec<u64> =
        r["instances"].as_array().unwrap().iter().map(|i| i["obj_id"].as_u64().unwrap()).collect();
    assert_eq!(ids.len(), 6, "{ids:?}");
    assert!(ids.iter().all(|i| [8, 14, 21].contains(i)), "{ids:?}");
}

/// The shipped BOP camera files of YCB-Video's two cameras equal the loader's
/// intrinsics, with its 0.1 mm depth unit.
#[test]
fn shipped_ycb_camera_files_match_the_loader() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/cameras");
    for (file, video) in [("ycbv-camera1.json", 0), ("ycbv-camera2.json", 60)] {
        let c = rgbd_io::read_camera_json(&dir.join(file)).unwrap();
        assert_eq!(c.intrinsics, rgbd_io::ycb::ycb_camera(video), "{file}");
        assert_eq!(c.depth_scale, 0.1, "{file}");
    }
}
