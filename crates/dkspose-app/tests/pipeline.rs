//! End-to-end tests on a tiny generated dataset: GT-sanity (voting + fitting from
//! ground-truth offsets), a few training steps followed by evaluation, and clear
//! errors for corrupt dataset files.

#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

mod common;

use dkspose::prep::PrepConfig;
use dkspose::{ObjectSet, Predictor, PredictorConfig};
use dkspose_app::eval::{evaluate, EvalConfig, Source};
use dkspose_app::train::{train, TrainOptions};
use hough_vote::VoteConfig;
use rgbd_io::BopDataset;

fn tmp(name: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("dkspose-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&p);
    std::fs::create_dir_all(&p).unwrap();
    p
}

/// A tiny dataset (objects + train/test splits), generated once per test binary.
fn fixture() -> &'static (PathBuf, PathBuf) {
    static F: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    F.get_or_init(|| {
        let root = tmp("fixture");
        let objects_dir = root.join("objects");
        dks_synth::objects::write_builtin_objects(&objects_dir).unwrap();
        let objects = ObjectSet::load(&objects_dir).unwrap();
        let models = objects.models();
        let ds = root.join("ds");
        for (split, scenes, seed) in [("train", 3, 5u64), ("test", 2, 99)] {
            let cfg = dks_synth::scene::SynthConfig {
                n_scenes: scenes,
                views_per_scene: 2,
                seed,
                ..Default::default()
            };
            dks_synth::scene::write_dataset_root(&ds, &cfg, &models).unwrap();
            dks_synth::scene::generate_dataset(&cfg, &models, &ds.join(split), &|_, _| {}).unwrap();
        }
        (objects_dir, ds)
    })
}

#[test]
fn gt_sanity_gives_near_perfect_auc() {
    let (objects_dir, ds_root) = fixture();
    let objects = ObjectSet::load(objects_dir).unwrap();
    let ds = BopDataset::open(ds_root).unwrap();
    for split in ["train", "test"] {
        let source =
            Source::GtSanity { prep: PrepConfig::tiny(), vote: VoteConfig::default(), seed: 3 };
        let cfg = EvalConfig { split: split.into(), ..Default::default() };
        let r = evaluate(&ds, &objects, &source, &cfg, |_, _, _, _| {}).unwrap();
        assert!(r.n_instances >= 4, "{split}: only {} instances", r.n_instances);
        let all = r.table.all();
        let mean = r.table.mean();
        assert!(all.adds_auc >= 99.9, "{split}: GT-sanity ADD-S AUC (ALL) {}", all.adds_auc);
        assert!(all.add_s_auc >= 99.9, "{split}: ADD(S) AUC (ALL) {}", all.add_s_auc);
        assert!(mean.adds_auc >= 99.9, "{split}: ADD-S AUC (mean) {}", mean.adds_auc);
        assert!(mean.add_s_auc >= 99.9, "{split}: ADD(S) AUC (mean) {}", mean.add_s_auc);
    }
}

#[test]
fn smoke_train_few_steps_then_evaluate() {
    let (objects_dir, ds_root) = fixture();
    let out = tmp("smoke-run");
    let prep = PrepConfig { n_points: 384, ..PrepConfig::tiny() };
    let opts = TrainOptions {
        batch: 2,
        ckpt_every: 3,
        prep,
        ..common::tiny_train_options(ds_root.clone(), objects_dir.clone(), out.clone(), 6)
    };
    let s = train(&opts).unwrap();
    assert_eq!(s.steps, 6);
    assert!(s.final_loss.is_finite());
    assert!(s.checkpoint.exists());
    assert!(dkspose_app::train::summary_path(&out).exists());
    let log = std::fs::read_to_string(out.join("log.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 6);

    // A run killed after its step-3 checkpoint left log lines of steps 4–6 behind:
    // resuming drops them and logs those steps once, and the reported training time
    // adds the first session's time up to its checkpoint (1000 s here) to its own.
    std::fs::write(out.join("state.json"), b"{\"step\":3,\"elapsed_s\":1000.0}").unwrap();
    let s3 = train(&TrainOptions { resume: true, ..opts.clone() }).unwrap();
    assert_eq!(s3.steps, 6);
    assert!(s3.elapsed_s > 1000.0 && s3.elapsed_s < 1000.0 + 10.0 * s.elapsed_s + 60.0);
    let log = std::fs::read_to_string(out.join("log.jsonl")).unwrap();
    let steps: Vec<u64> = log
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["step"].as_u64().unwrap())
        .collect();
    assert_eq!(steps, vec![1, 2, 3, 4, 5, 6]);

    // Resuming a finished run does no further steps and keeps the checkpoint.
    let s2 = train(&TrainOptions { resume: true, ..opts.clone() }).unwrap();
    assert_eq!(s2.steps, 6);

    let objects = ObjectSet::load(objects_dir).unwrap();
    let predictor = Predictor::new(
        &s.checkpoint,
        objects.clone(),
        PredictorConfig { prep, ..Default::default() },
    )
    .unwrap();
    let ds = BopDataset::open(ds_root).unwrap();
    let mut frames = 0;
    let r = evaluate(
        &ds,
        &objects,
        &Source::Network(&predictor),
        &EvalConfig::default(),
        |_, _, _, _| frames += 1,
    )
    .unwrap();
    assert_eq!(frames, r.n_frames);
    assert!(r.n_instances > 0);
    let m = r.table.mean();
    assert!((0.0..=100.0).contains(&m.adds_auc));
    assert!(r.timings.network_ms > 0.0);
    // Segmentation IoU from the same points: every frame has masks here.
    let seg = r.segmentation.as_ref().unwrap();
    assert_eq!(seg.frames, r.n_frames);
    assert!(!seg.per_object.is_empty());
    assert!(seg.per_object.iter().all(|(_, _, iou)| (0.0..=100.0).contains(iou)));
    assert!((0.0..=100.0).contains(&seg.miou) && (0.0..=100.0).contains(&seg.background));

    // The CLI on a BOP dataset without --objects: the run's objects name what the model
    // predicts, the dataset's models/ score it.
    let o = Command::new(env!("CARGO_BIN_EXE_dkspose"))
        .args(["eval", "--quiet", "--no-vsd", "--dataset"])
        .arg(ds_root)
        .arg("--checkpoint")
        .arg(&s.checkpoint)
        .arg("--out")
        .arg(out.join("eval-cli"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("eval-cli/eval.json")).unwrap())
            .unwrap();
    assert_eq!(j["n_instances"].as_u64(), Some(r.n_instances as u64));
}

/// `train --depth-only`: the checkpoint records that the network takes no colour, the
/// predictor prepares frames without it, and resuming with colour is refused.
#[test]
fn a_depth_only_run_predicts_without_colour() {
    let (objects_dir, ds_root) = fixture();
    let out = tmp("depth-only-run");
    let prep = PrepConfig { n_points: 256, color: false, ..PrepConfig::tiny() };
    let opts = TrainOptions {
        prep,
        ..common::tiny_train_options(ds_root.clone(), objects_dir.clone(), out.clone(), 2)
    };
    let s = train(&opts).unwrap();
    let objects = ObjectSet::load(objects_dir).unwrap();
    // The caller's PredictorConfig says colour; the checkpoint overrides it.
    let predictor = Predictor::new(&s.checkpoint, objects, PredictorConfig::default()).unwrap();
    assert!(!predictor.cfg.prep.color);
    let frame = BopDataset::open(ds_root).unwrap().load_frame("train", 0, 0).unwrap();
    let p = predictor.prepare(&frame).unwrap();
    assert!(p.compact_sample().unwrap().rgb.iter().all(|&x| x == 0.0));
    predictor.predict(&frame).unwrap();
    let with_colour =
        TrainOptions { resume: true, steps: 3, prep: PrepConfig { color: true, ..prep }, ..opts };
    let e = train(&with_colour).unwrap_err().to_string();
    assert!(e.contains("without colour"), "{e}");
}

/// `train --init-from`: a fine-tuning run starts from the checkpoint's weights (with
/// a zero learning rate its checkpoint is the starting one, bit for bit), with its own
/// step count, and a checkpoint of other objects is refused naming the file.
#[test]
fn a_run_initialised_from_a_checkpoint_starts_from_its_weights() {
    let (objects_dir, ds_root) = fixture();
    let root = tmp("init-from");
    let base = common::tiny_train_options(ds_root.clone(), objects_dir.clone(), root.join("a"), 2);
    let a = train(&base).unwrap();
    // The learned parameters (BatchNorm's running statistics move in any training step).
    let read = |p: &Path| {
        let b = std::fs::read(p).unwrap();
        let t = safetensors::SafeTensors::deserialize(&b).unwrap();
        let mut v: Vec<(String, Vec<u8>)> = t
            .tensors()
            .into_iter()
            .filter(|(n, _)| !n.contains("running_"))
            .map(|(n, x)| (n, x.data().to_vec()))
            .collect();
        v.sort();
        assert!(v.len() > 10);
        v
    };
    let same = |a: &[(String, Vec<u8>)], b: &[(String, Vec<u8>)]| {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x == y)
    };
    let ft = TrainOptions {
        out_dir: root.join("b"),
        steps: 1,
        lr: 0.0,
        init_from: Some(a.checkpoint.clone()),
        ..base.clone()
    };
    let b = train(&ft).unwrap();
    assert_eq!(b.steps, 1);
    assert!(same(&read(&a.checkpoint), &read(&b.checkpoint)), "the zero-lr run moved its weights");
    // With a learning rate it moves away from the start.
    let c = train(&TrainOptions { out_dir: root.join("c"), lr: 1e-3, ..ft.clone() }).unwrap();
    assert!(!same(&read(&a.checkpoint), &read(&c.checkpoint)), "the run did not train");

    // Objects with another class count: refused, naming the checkpoint.
    let other = root.join("objects-2");
    common::copy_dir(objects_dir, &other);
    let info = other.join("models/models_info.json");
    let mut j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info).unwrap()).unwrap();
    let map = j.as_object_mut().unwrap();
    let last = map.keys().next_back().unwrap().clone();
    map.remove(&last);
    assert!(!map.is_empty());
    std::fs::write(&info, serde_json::to_vec(&j).unwrap()).unwrap();
    let e = train(&TrainOptions { out_dir: root.join("d"), objects_dir: other, ..ft })
        .map(|_| ())
        .unwrap_err();
    let e = format!("{e:#}");
    assert!(e.contains("model.safetensors") && e.contains("classes"), "{e}");
}

/// `train --seg-balance inv-sqrt`: the weights come from the run's own frames, are
/// written beside the checkpoint, and a resumed run computes the same ones.
#[test]
fn a_class_balanced_run_records_its_segmentation_weights() {
    let (objects_dir, ds_root) = fixture();
    let out = tmp("seg-balance");
    let opts = TrainOptions {
        seg_balance: dkspose_app::train::SegBalance::InvSqrt,
        ckpt_every: 1,
        stop_at: Some(1),
        ..common::tiny_train_options(ds_root.clone(), objects_dir.clone(), out.clone(), 2)
    };
    train(&opts).unwrap();
    let read = || -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(out.join("seg_class_weights.json")).unwrap())
            .unwrap()
    };
    let first = read();
    let n_classes = ObjectSet::load(objects_dir).unwrap().n_classes();
    let w: Vec<f64> =
        first["class_weights"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    let counts: Vec<u64> =
        first["point_counts"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap()).collect();
    assert_eq!((w.len(), counts.len()), (n_classes, n_classes));
    assert_eq!(w[0], 1.0);
    assert!(counts[1..].iter().any(|&n| n > 0), "{counts:?}");
    assert!(w.iter().all(|&x| (0.25..=4.0).contains(&x)), "{w:?}");
    // The class with the most object points weighs least among the present ones.
    let most = (1..n_classes).max_by_key(|&c| counts[c]).unwrap();
    assert!((1..n_classes).filter(|&c| counts[c] > 0).all(|c| w[c] >= w[most]), "{w:?}");
    let s = train(&TrainOptions { resume: true, stop_at: None, ..opts }).unwrap();
    assert_eq!(s.steps, 2);
    assert_eq!(read(), first);
}

#[test]
fn fps8_weights_mark_the_points_nearest_the_mesh_keypoints() {
    let (objects_dir, ds_root) = fixture();
    let objects = ObjectSet::load(objects_dir).unwrap();
    let ds = BopDataset::open(ds_root).unwrap();
    let frame = ds.load_frame("train", 0, 0).unwrap();
    let p = dkspose::prep::prepare(&frame, &objects, &PrepConfig::tiny(), true, 7).unwrap();
    let w = dkspose::prep::fps8_weights(&p, &frame, &objects, &Default::default()).unwrap();
    let t = p.targets.as_ref().unwrap();
    assert_eq!(w.len(), p.xyz.len());
    let mut n_sel = 0;
    for (i, &wi) in w.iter().enumerate() {
        let fg = t.labels[i] > 0;
        if !fg {
            assert_eq!(wi, 0.0, "background point {i}");
        } else if wi == 2.0 {
            n_sel += 1;
            // It is, for some keypoint of its instance, the nearest point of that instance.
            let g = &frame.gt[t.instance[i]];
            let obj = objects.by_id(g.obj_id).unwrap();
            let d2 = |j: usize, c: &nalgebra::Vector3<f64>| {
                (0..3).map(|a| (p.xyz[j][a] as f64 - c[a]).powi(2)).sum::<f64>()
            };
            let nearest_for_some = obj.keypoints.iter().any(|kp| {
                let c = g.pose.apply(kp);
                (0..p.xyz.len())
                    .filter(|&j| t.instance[j] == t.instance[i])
                    .all(|j| d2(i, &c) <= d2(j, &c) + 1e-9)
            });
            assert!(nearest_for_some, "point {i} is not nearest to any keypoint");
        } else {
            assert_eq!(wi, 1.0, "foreground point {i}");
        }
    }
    let n_inst = (0..frame.gt.len()).filter(|gi| t.instance.contains(gi)).count();
    assert!(n_inst > 0);
    assert!(n_sel >= n_inst && n_sel <= 8 * n_inst, "{n_sel} selected for {n_inst} instances");
}

/// Runs `dkspose eval --gt-sanity` on a dataset and returns its output.
fn eval_gt_sanity(ds: &Path, objects_dir: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_dkspose"))
        .args(["eval", "--gt-sanity", "--quiet", "--dataset"])
        .arg(ds)
        .arg("--objects")
        .arg(objects_dir)
        .arg("--out")
        .arg(ds.join("eval-out"))
        .output()
        .unwrap()
}

#[test]
fn corrupt_bop_files_give_clear_errors_and_nonzero_exit() {
    let (objects_dir, ds_root) = fixture();
    let cases: [(&str, &[u8]); 3] = [
        ("test/000000/scene_gt.json", b"{\"0\": [{\"obj_id\": 1, \"cam_R_m2c\": [1, 0"),
        ("test/000000/depth/000000.png", b"\x89PNG\r\n\x1a\n truncated"),
        ("test/000000/scene_camera.json", b"{\"0\": {\"cam_K\": [1, 2, 3], \"depth_scale\": 0.1}}"),
    ];
    for (i, (file, bytes)) in cases.iter().enumerate() {
        let ds = tmp(&format!("corrupt-{i}"));
        common::copy_dir(ds_root, &ds);
        std::fs::write(ds.join(file), bytes).unwrap();
        let out = eval_gt_sanity(&ds, objects_dir);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{file}: exit status {:?}", out.status);
        let name = Path::new(file).file_name().unwrap().to_string_lossy();
        assert!(stderr.contains(&*name), "{file}: error does not name the file:\n{stderr}");
        assert!(!stderr.contains("panicked"), "{file}: panicked:\n{stderr}");
    }
    // A missing file.
    let ds = tmp("missing");
    common::copy_dir(ds_root, &ds);
    std::fs::remove_file(ds.join("test/000000/rgb/000000.png")).unwrap();
    let out = eval_gt_sanity(&ds, objects_dir);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("000000.png"), "missing file not named:\n{stderr}");
}

/// The committed built-in objects are exactly what the generator writes today.
#[test]
fn committed_objects_match_the_generator() {
    let committed = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/objects");
    assert!(
        committed.join("models/models_info.json").exists(),
        "{} is missing; run `cargo xtask objects`",
        committed.display()
    );
    let fresh = tmp("objects-fresh");
    dks_synth::objects::write_builtin_objects(&fresh).unwrap();
    let mut n = 0;
    for sub in ["models", "keypoints"] {
        for e in std::fs::read_dir(fresh.join(sub)).unwrap() {
            let e = e.unwrap();
            let a = std::fs::read(e.path()).unwrap();
            let b = std::fs::read(committed.join(sub).join(e.file_name()))
                .unwrap_or_else(|_| panic!("data/objects/{sub}/{:?} missing", e.file_name()));
            assert!(
                a == b,
                "data/objects/{sub}/{:?} differs from the generator; run `cargo xtask objects`",
                e.file_name()
            );
            n += 1;
        }
    }
    assert!(n >= 12);
}

/// `eval --results` needs only what the protocol needs: GT, cameras and models. A test
/// split stripped of rgb/, depth/ and masks, with the GT poses as the results, scores
/// 100 (a quarter-centimetre shift of every estimate scores less).
#[test]
fn results_csv_evaluates_on_a_split_without_images() {
    let (objects_dir, ds_root) = fixture();
    let ds = tmp("gt-only");
    common::copy_dir(ds_root, &ds);
    for scene in std::fs::read_dir(ds.join("test")).unwrap() {
        let scene = scene.unwrap().path();
        for sub in ["rgb", "depth", "mask", "mask_visib"] {
            let _ = std::fs::remove_dir_all(scene.join(sub));
        }
    }
    let full = BopDataset::open(ds_root).unwrap();
    let mut rows = Vec::new();
    let mut shifted = Vec::new();
    for scene in full.scenes("test").unwrap() {
        for im in full.image_ids("test", scene).unwrap() {
            for g in full.load_frame("test", scene, im).unwrap().gt {
                let r = rgbd_io::BopResult {
                    scene_id: scene,
                    im_id: im,
                    obj_id: g.obj_id,
                    score: 1.0,
                    pose: g.pose,
                    time_s: 0.0,
                };
                let mut s = r.clone();
                s.pose.t.x += 0.0025;
                rows.push(r);
                shifted.push(s);
            }
        }
    }
    let eval_rows = |name: &str, rs: &[rgbd_io::BopResult]| {
        rgbd_io::write_results_csv(&ds.join(name), rs).unwrap();
        Command::new(env!("CARGO_BIN_EXE_dkspose"))
            .args(["eval", "--quiet", "--dataset"])
            .arg(&ds)
            .arg("--objects")
            .arg(objects_dir)
            .arg("--results")
            .arg(ds.join(name))
            .arg("--out")
            .arg(ds.join(format!("eval-{name}")))
            .output()
            .unwrap()
    };
    let mut aucs = Vec::new();
    for (name, rs) in [("gt.csv", &rows), ("shifted.csv", &shifted)] {
        let o = eval_rows(name, rs);
        assert!(o.status.success(), "{name}: {}", String::from_utf8_lossy(&o.stderr));
        let p = ds.join(format!("eval-{name}")).join("eval.json");
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap();
        assert!(r["n_instances"].as_u64().unwrap() >= 4);
        aucs.push(r["table"]["all"]["add_s_auc"].as_f64().unwrap());
    }
    assert!(aucs[0] > 99.99, "{aucs:?}");
    assert!(aucs[1] < 99.0 && aucs[1] > 90.0, "{aucs:?}");

    // Duplicates: per object, only the highest-scored estimates count (BOP's rule).
    let auc_of = |name: &str| {
        let p = ds.join(format!("eval-{name}")).join("eval.json");
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap();
        r["table"]["all"]["add_s_auc"].as_f64().unwrap()
    };
    let worse = |score: f64| -> Vec<rgbd_io::BopResult> {
        rows.iter()
            .flat_map(|r| {
                let mut w = r.clone();
                w.pose.t.x += 0.05;
                w.score = score;
                [r.clone(), w]
            })
            .collect()
    };
    assert!(eval_rows("dup-low.csv", &worse(0.5)).status.success());
    assert!(auc_of("dup-low.csv") > 99.99);
    assert!(eval_rows("dup-high.csv", &worse(2.0)).status.success());
    assert!(auc_of("dup-high.csv") < 60.0, "{}", auc_of("dup-high.csv"));
    // Rows naming frames or objects the dataset does not have are errors.
    for (name, scene, obj, words) in
        [("bad-frame.csv", 77, 1, "not in split 'test'"), ("bad-obj.csv", 0, 99, "obj_id 99")]
    {
        let mut rs = rows.clone();
        rs[0].scene_id = scene;
        rs[0].obj_id = obj;
        let o = eval_rows(name, &rs);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(name) && err.contains(words), "{err}");
    }
}

/// `objects --bop-models` and `synth --camera` on LM-O's models and camera: ids and
/// symmetries from models_info.json, colours kept, the camera scaled to the size asked.
#[test]
fn objects_and_synth_from_bop_models_with_their_camera() {
    let lmo = dkspose_shared::require("data/lmo");
    let root = tmp("bop-models");
    let bin = env!("CARGO_BIN_EXE_dkspose");
    let o = Command::new(bin)
        .args(["objects", "--bop-models"])
        .arg(lmo.join("models"))
        .arg("--out")
        .arg(root.join("objects"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let set = ObjectSet::load(&root.join("objects")).unwrap();
    let ids: Vec<u32> = set.entries.iter().map(|e| e.obj_id).collect();
    assert_eq!(ids, [1, 5, 6, 8, 9, 10, 11, 12]);
    let sym: Vec<u32> = set.entries.iter().filter(|e| e.symmetric).map(|e| e.obj_id).collect();
    assert_eq!(sym, [10, 11], "eggbox and glue carry BOP symmetries");
    for e in &set.entries {
        assert_eq!(e.keypoints.len(), 8, "{}", e.name);
        assert!(e.mesh.colors.is_some(), "{}: vertex colours lost", e.name);
        assert!(e.info.diameter > 0.09 && e.info.diameter < 0.3, "{}: {}", e.name, e.info.diameter);
    }

    let synth = |w: &str, h: &str, camera: &Path, out: &str| {
        Command::new(bin)
            .args(["synth", "--objects"])
            .arg(root.join("objects"))
            .arg("--camera")
            .arg(camera)
            .args(["--width", w, "--height", h, "--scenes", "1", "--views", "1", "--out"])
            .arg(root.join(out))
            .output()
            .unwrap()
    };
    let o = synth("160", "120", &lmo.join("camera.json"), "ds");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cam = rgbd_io::read_camera_json(&lmo.join("camera.json")).unwrap().intrinsics();
    let got = rgbd_io::read_camera_json(&root.join("ds/camera.json")).unwrap().intrinsics();
    assert_eq!((got.width, got.height), (160, 120));
    assert!((got.fx - cam.fx / 4.0).abs() < 1e-9 && (got.fy - cam.fy / 4.0).abs() < 1e-9);
    assert!((got.cx - ((cam.cx + 0.5) / 4.0 - 0.5)).abs() < 1e-9, "{got:?}");
    assert!((got.cy - ((cam.cy + 0.5) / 4.0 - 0.5)).abs() < 1e-9, "{got:?}");
    let ds = BopDataset::open(&root.join("ds")).unwrap();
    let frame = ds.load_frame("train", 0, 0).unwrap();
    assert!(!frame.gt.is_empty() && frame.gt.iter().all(|g| ids.contains(&g.obj_id)));

    // eval --targets: LM-O's BOP19 targets list its 200 test images; a targets file of
    // image 3 alone (the one whose RGB-D the shared copy holds) evaluates that image.
    // A results CSV of its GT poses scores 100 there and, with the BOP19 targets,
    // counts the other 199 images' instances as misses.
    let bop = BopDataset::open(&lmo).unwrap();
    let gt = bop.load_gt_frame("test", 2, 3).unwrap();
    let rows: Vec<rgbd_io::BopResult> = gt
        .gt
        .iter()
        .map(|g| rgbd_io::BopResult {
            scene_id: 2,
            im_id: 3,
            obj_id: g.obj_id,
            score: 1.0,
            pose: g.pose,
            time_s: 0.0,
        })
        .collect();
    rgbd_io::write_results_csv(&root.join("gt.csv"), &rows).unwrap();
    let targets: Vec<serde_json::Value> = rows
        .iter()
        .map(
            |r| serde_json::json!({"scene_id": 2, "im_id": 3, "obj_id": r.obj_id, "inst_count": 1}),
        )
        .collect();
    std::fs::write(root.join("targets-im3.json"), serde_json::to_vec(&targets).unwrap()).unwrap();
    let csv_eval = |targets: bool, out: &str| {
        let mut c = Command::new(bin);
        c.args(["eval", "--quiet", "--no-vsd", "--dataset"])
            .arg(&lmo)
            .arg("--objects")
            .arg(root.join("objects"))
            .arg("--results")
            .arg(root.join("gt.csv"))
            .arg("--out")
            .arg(root.join(out));
        c.arg("--targets");
        if targets {
            c.arg(root.join("targets-im3.json"));
        } else {
            c.arg("test_targets_bop19.json");
        }
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let p = root.join(out).join("eval.json");
        serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    let j = csv_eval(true, "lmo-targets");
    assert_eq!((j["n_frames"].as_u64(), j["n_instances"].as_u64()), (Some(1), Some(8)));
    assert!(j["table"]["mean"]["add_s_auc"].as_f64().unwrap() > 99.9, "{j}");
    let j = csv_eval(false, "lmo-all");
    assert_eq!(j["n_frames"].as_u64(), Some(200));
    assert!(j["table"]["mean"]["add_s_auc"].as_f64().unwrap() < 10.0);

    // --backgrounds: a one-colour photo shows wherever no object is; a corrupt image
    // or an empty directory is an error naming it.
    let bg = root.join("backgrounds");
    std::fs::create_dir_all(&bg).unwrap();
    let mut img = dks_geom::Rgb8::new(64, 48);
    img.data.chunks_exact_mut(3).for_each(|p| p.copy_from_slice(&[7, 201, 99]));
    rgbd_io::write_rgb_png(&bg.join("a.png"), &img).unwrap();
    let with_bg = |out: &str| {
        Command::new(bin)
            .args(["synth", "--objects"])
            .arg(root.join("objects"))
            .arg("--backgrounds")
            .arg(&bg)
            .args(["--width", "160", "--height", "120", "--scenes", "1", "--views", "1", "--out"])
            .arg(root.join(out))
            .output()
            .unwrap()
    };
    let o = with_bg("ds-bg");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let f = BopDataset::open(&root.join("ds-bg")).unwrap().load_frame("train", 0, 0).unwrap();
    let masks: Vec<_> = (0..f.gt.len())
        .map(|i| {
            BopDataset::open(&root.join("ds-bg"))
                .unwrap()
                .load_mask("train", 0, 0, i, true)
                .unwrap()
        })
        .collect();
    let (mut bg_px, mut photo) = (0, 0);
    for i in 0..160 * 120 {
        if masks.iter().any(|m| m.data[i]) {
            continue;
        }
        bg_px += 1;
        photo += usize::from(f.rgb.data[i * 3..i * 3 + 3] == [7, 201, 99]);
    }
    assert!(bg_px > 0 && photo == bg_px, "{photo} of {bg_px} background pixels from the photo");
    std::fs::write(bg.join("b.png"), b"\x89PNG\r\n\x1a\n broken").unwrap();
    let o = with_bg("ds-bg2");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("b.png"), "{err}");
    std::fs::remove_file(bg.join("a.png")).unwrap();
    std::fs::remove_file(bg.join("b.png")).unwrap();
    let o = with_bg("ds-bg3");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("no .png"), "{err}");

    // Another aspect ratio than the camera's, and a missing camera: clear errors.
    let o = synth("160", "100", &lmo.join("camera.json"), "ds2");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("aspect ratio"), "{err}");
    let o = synth("160", "120", &root.join("nope.json"), "ds3");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("nope.json"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}
