//! Training from every dataset layout through `DataSource`: a few steps from a small
//! fixture of each (BOP and LineMOD preprocessed: written by the test from rendered
//! frames; YCB-Video native: the real frames of ../shared, read as training data for
//! this loader test only — the model is thrown away), with the per-point targets
//! checked against brute force from the layout's own files (mask and label PNGs, GT
//! poses, depth back-projected).

#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions

use std::path::{Path, PathBuf};

mod common;

use dks_geom::{Mesh, Rgb8};
use dkspose::prep::{prepare, PrepConfig};
use dkspose::ObjectSet;
use dkspose_app::data::{load_sources, open_sources, DataSource, TrainFrames};
use dkspose_app::train::{train, TrainOptions};
use rgbd_io::{Frame, LengthUnit};

/// Every frame of `d`, owned.
fn frames_of(d: &TrainFrames) -> Vec<Frame> {
    (0..d.len()).map(|i| d.frame(i).unwrap().into_owned()).collect()
}

fn tmp(name: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("dkspose-layouts-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&p);
    std::fs::create_dir_all(&p).unwrap();
    p
}

/// Prepares `frame` with targets and checks every point against brute force:
/// `owner(pixel)` is the object id whose mask/label covers the pixel (0: none), read
/// by the caller from the layout's files. Returns (points, foreground points).
fn check_targets(
    frame: &Frame,
    objects: &ObjectSet,
    owner: &dyn Fn(usize) -> u32,
) -> (usize, usize) {
    let prep = PrepConfig { n_points: 512, ..PrepConfig::tiny() };
    let p = prepare(frame, objects, &prep, true, 11).unwrap();
    let (labels, ctr, kp) = p.gt_flat();
    let n_kps = objects.n_kps();
    let k = &frame.intrinsics;
    let w = frame.depth.width;
    let mut fg = 0;
    for (i, &pix) in p.pixel.iter().enumerate() {
        let (u, v) = ((pix as usize % w) as f64, (pix as usize / w) as f64);
        let z = frame.depth.data[pix as usize] as f64;
        let xyz = [(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z];
        for d in 0..3 {
            assert!((p.xyz[i][d] as f64 - xyz[d]).abs() < 1e-5, "point {i}: back-projection");
        }
        let obj = owner(pix as usize);
        let class = if obj == 0 { 0 } else { objects.class_of(obj).unwrap_or(0) };
        assert_eq!(labels[i], class, "point {i} at pixel {pix}: label");
        let g = frame.gt.iter().find(|g| g.obj_id == obj).filter(|_| class > 0);
        let Some(g) = g else {
            assert!(ctr[i * 3..i * 3 + 3].iter().all(|&c| c == 0.0), "background offset");
            continue;
        };
        fg += 1;
        let e = objects.by_id(obj).unwrap();
        let off = |m: &nalgebra::Vector3<f64>| {
            let c = g.pose.r * m + g.pose.t;
            [xyz[0] - c.x, xyz[1] - c.y, xyz[2] - c.z]
        };
        let c = off(&e.center);
        for d in 0..3 {
            assert!((ctr[i * 3 + d] as f64 - c[d]).abs() < 1e-5, "point {i}: centre offset");
        }
        for (j, kpt) in e.keypoints.iter().enumerate() {
            let o = off(kpt);
            for d in 0..3 {
                let got = kp[(i * n_kps + j) * 3 + d] as f64;
                assert!((got - o[d]).abs() < 1e-5, "point {i}: keypoint {j} offset");
            }
        }
    }
    (p.pixel.len(), fg)
}

/// A few training steps on `data`; the run resumes to the same step count.
fn train_a_few_steps(data: Vec<DataSource>, objects_dir: &Path, out: &Path) {
    let opts = TrainOptions {
        data,
        batch: 2,
        ..common::tiny_train_options(PathBuf::new(), objects_dir.into(), out.into(), 3)
    };
    let s = train(&opts).unwrap();
    assert_eq!(s.steps, 3);
    assert!(s.final_loss.is_finite());
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("train_config.json")).unwrap())
            .unwrap();
    assert_eq!(cfg["data"].as_array().map(Vec::len), Some(opts.data.len()));
}

/// Rendered frames of the built-in objects (160×120), with their objects directory.
fn rendered(root: &Path) -> (ObjectSet, Vec<dks_synth::scene::SynthFrame>) {
    let objects_dir = root.join("objects");
    dks_synth::objects::write_builtin_objects(&objects_dir).unwrap();
    let objects = ObjectSet::load(&objects_dir).unwrap();
    let models = objects.models();
    let cfg = dks_synth::scene::SynthConfig { seed: 4, ..Default::default() };
    let lay = dks_synth::scene::sample_layout(&cfg, &models, 0);
    let frames = (0..3).map(|v| dks_synth::scene::render_view(&cfg, &models, &lay, 0, v)).collect();
    (objects, frames)
}

#[test]
fn linemod_preprocessed_trains_with_targets_from_its_masks_and_poses() {
    let root = tmp("linemod");
    let (objects, frames) = rendered(&root);
    let cfg = dks_synth::scene::SynthConfig::default();
    let ds = root.join("lm");
    // DenseFusion's layout: data/NN/{rgb,depth,mask}/IIII.png, gt.yml, info.yml,
    // train.txt; models/obj_NN.ply (mm) and models_info.yml. Each object's folder
    // holds the frames it is visible in, with its own instance only.
    let mut folders: std::collections::BTreeMap<u32, Vec<usize>> = Default::default();
    for (fi, f) in frames.iter().enumerate() {
        for (gt, _, visib, _) in &f.gt {
            if visib.count() < 50 {
                continue;
            }
            let dir = ds.join(format!("data/{:02}", gt.obj_id));
            for sub in ["rgb", "depth", "mask"] {
                std::fs::create_dir_all(dir.join(sub)).unwrap();
            }
            let stem = format!("{fi:04}.png");
            rgbd_io::write_rgb_png(&dir.join("rgb").join(&stem), &f.rgb).unwrap();
            rgbd_io::write_depth_png(&dir.join("depth").join(&stem), &f.depth, 1.0).unwrap();
            let mut m = Rgb8::new(f.rgb.width, f.rgb.height);
            for (px, &on) in m.data.chunks_exact_mut(3).zip(&visib.data) {
                if on {
                    px.copy_from_slice(&[255, 255, 255]);
                }
            }
            rgbd_io::write_rgb_png(&dir.join("mask").join(&stem), &m).unwrap();
            folders.entry(gt.obj_id).or_default().push(fi);
        }
    }
    assert!(folders.len() >= 2, "need two objects visible");
    let k = cfg.k;
    let mut models_info = String::new();
    for (&obj, fis) in &folders {
        let dir = ds.join(format!("data/{obj:02}"));
        let (mut gt_yml, mut info_yml, mut list) = (String::new(), String::new(), String::new());
        for &fi in fis {
            let g = frames[fi].gt.iter().find(|g| g.0.obj_id == obj).unwrap();
            let (r, t) = (g.0.pose.r, g.0.pose.t * 1000.0);
            let rm: Vec<String> = (0..9).map(|i| format!("{:.17e}", r[(i / 3, i % 3)])).collect();
            let bb = g.1.bbox_visib;
            gt_yml.push_str(&format!(
                "{fi}:\n- cam_R_m2c: [{}]\n  cam_t_m2c: [{:.17e}, {:.17e}, {:.17e}]\n  obj_bb: [{}, {}, {}, {}]\n  obj_id: {obj}\n",
                rm.join(", "), t.x, t.y, t.z, bb[0], bb[1], bb[2], bb[3]
            ));
            info_yml.push_str(&format!(
                "{fi}:\n  cam_K: [{:.17e}, 0.0, {:.17e}, 0.0, {:.17e}, {:.17e}, 0.0, 0.0, 1.0]\n  depth_scale: 1.0\n",
                k.fx, k.cx, k.fy, k.cy
            ));
            list.push_str(&format!("{fi:04}\n"));
        }
        std::fs::write(dir.join("gt.yml"), gt_yml).unwrap();
        std::fs::write(dir.join("info.yml"), info_yml).unwrap();
        std::fs::write(dir.join("train.txt"), list).unwrap();
        let e = objects.by_id(obj).unwrap();
        let mesh = Mesh {
            vertices: e.mesh.vertices.clone(),
            faces: e.mesh.faces.clone(),
            ..Default::default()
        };
        rgbd_io::write_ply(
            &ds.join(format!("models/obj_{obj:02}.ply")),
            &mesh,
            LengthUnit::Millimetre,
        )
        .unwrap();
        let (i, mm) = (&e.info, 1000.0);
        models_info.push_str(&format!(
            "{obj}: {{diameter: {}, min_x: {}, min_y: {}, min_z: {}, size_x: {}, size_y: {}, size_z: {}}}\n",
            i.diameter * mm, i.min[0] * mm, i.min[1] * mm, i.min[2] * mm, i.size[0] * mm, i.size[1] * mm, i.size[2] * mm
        ));
    }
    std::fs::write(ds.join("models/models_info.yml"), models_info).unwrap();

    let src = DataSource::parse(&format!("{}:list=train", ds.display())).unwrap();
    let src = src.with_default_split(None).unwrap();
    let data = load_sources(std::slice::from_ref(&src), &objects, None).unwrap();
    let n_listed: usize = folders.values().map(Vec::len).sum();
    assert_eq!(data.len(), n_listed);
    let mut fg_total = 0;
    for f in &frames_of(&data) {
        let obj = f.scene_id; // LineMOD: the folder is the object
        assert_eq!(f.gt.len(), 1);
        let mask = rgbd_io::linemod::read_linemod_mask(
            &ds.join(format!("data/{obj:02}/mask/{:04}.png", f.im_id)),
        )
        .unwrap();
        let (_, fg) = check_targets(f, &objects, &|p| if mask.data[p] { obj } else { 0 });
        fg_total += fg;
    }
    assert!(fg_total > 20, "{fg_total} foreground points in all");
    train_a_few_steps(vec![src.clone()], &root.join("objects"), &root.join("run"));

    // FFB6D's synthetic LineMOD frames beside data/: renders/ape/0.pkl and
    // fuse/ape/3.pkl (rgbd-io's numpy-written fixtures, 8×6, the ape = object 1 in
    // columns 2..6), trained on with FFB6D's augmentation beside the real frames.
    let pkl = Path::new(env!("CARGO_MANIFEST_DIR")).join("../rgbd-io/tests/data/ffb6d_linemod");
    for rel in ["renders/ape/0.pkl", "fuse/ape/3.pkl"] {
        std::fs::create_dir_all(ds.join(rel).parent().unwrap()).unwrap();
        std::fs::copy(pkl.join(rel), ds.join(rel)).unwrap();
    }
    let mut mix = vec![src];
    for split in ["renders", "fuse"] {
        let s = DataSource::parse(&format!("{}:split={split},synthetic=1", ds.display())).unwrap();
        let d = load_sources(std::slice::from_ref(&s), &objects, None).unwrap();
        assert_eq!(d.len(), 1, "{split}");
        let ape_columns = |p: usize| if (2..6).contains(&(p % 8)) { 1 } else { 0 };
        let (_, fg) = check_targets(&d.frame(0).unwrap(), &objects, &ape_columns);
        assert!(fg > 0, "{split}");
        mix.push(s);
    }
    let opts = TrainOptions {
        data: mix,
        batch: 2,
        augment: dkspose_app::train::Augment::Ffb6d,
        ..common::tiny_train_options(PathBuf::new(), root.join("objects"), root.join("run-mix"), 3)
    };
    assert_eq!(train(&opts).unwrap().steps, 3);
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn bop_and_a_mix_of_sources_train_with_targets_from_the_masks() {
    let root = tmp("bop");
    let (objects, _) = rendered(&root);
    let cfg = dks_synth::scene::SynthConfig {
        n_scenes: 1,
        views_per_scene: 3,
        seed: 8,
        ..Default::default()
    };
    let models = objects.models();
    let ds = root.join("ds");
    dks_synth::scene::write_dataset_root(&ds, &cfg, &models).unwrap();
    dks_synth::scene::generate_dataset(&cfg, &models, &ds.join("train_pbr"), &|_, _| {}).unwrap();
    let bop = DataSource::parse(&format!("{}:split=train_pbr", ds.display())).unwrap();
    let data = load_sources(std::slice::from_ref(&bop), &objects, None).unwrap();
    assert_eq!(data.len(), 3);
    let reader = rgbd_io::BopDataset::open(&ds).unwrap();
    for f in &frames_of(&data) {
        let masks: Vec<_> = (0..f.gt.len())
            .map(|i| reader.load_mask("train_pbr", f.scene_id, f.im_id, i, true).unwrap())
            .collect();
        let ids: Vec<u32> = f.gt.iter().map(|g| g.obj_id).collect();
        let owner = |p: usize| {
            masks
                .iter()
                .zip(&ids)
                .filter(|(m, _)| m.data[p])
                .map(|(_, &id)| id)
                .next_back()
                .unwrap_or(0)
        };
        let (_, fg) = check_targets(f, &objects, &owner);
        assert!(fg > 0);
    }
    // Streamed from disk (a memory budget of 0) the run sees the same frames, and
    // trains to a byte-identical checkpoint.
    let streamed = open_sources(std::slice::from_ref(&bop), &objects, None, 0.0).unwrap();
    assert!(streamed.is_streaming() && !data.is_streaming());
    assert_eq!(frames_of(&streamed), frames_of(&data));
    let in_memory = open_sources(std::slice::from_ref(&bop), &objects, None, 1.0).unwrap();
    assert!(!in_memory.is_streaming());
    let run = |out: &str, memory_gb: f64| {
        let o = TrainOptions {
            data: vec![bop.clone()],
            batch: 2,
            memory_gb,
            ..common::tiny_train_options(PathBuf::new(), root.join("objects"), root.join(out), 3)
        };
        train(&o).unwrap();
        std::fs::read(root.join(out).join("model.safetensors")).unwrap()
    };
    assert!(run("mem", 4.0) == run("disk", 0.0), "streaming changed the training");
    // Without a split a BOP source is refused; with the default it is `train`.
    assert!(DataSource::parse(&ds.display().to_string()).unwrap().open().is_err());
    let d = DataSource::parse(&ds.display().to_string()).unwrap().with_default_split(None).unwrap();
    assert_eq!(d.split.as_deref(), Some("train"));
    // A mix: the same frames twice at weights 1 and 3 (a real + synthetic mix in
    // miniature), and a source with no usable frame is an error naming it.
    let heavy = DataSource { weight: 3.0, ..bop.clone() };
    train_a_few_steps(vec![bop.clone(), heavy], &root.join("objects"), &root.join("run"));
    // The full FFB6D network (a micro config) on a real + synthetic mix with FFB6D's
    // own augmentation: the synthetic frames get the other source's backgrounds.
    let micro = fusion_net::ffb6d::Ffb6dConfig {
        k_n: 8,
        d_out: [4, 4, 8, 8],
        width_div: 8,
        resnet_blocks: [1, 1, 1, 1],
        ..fusion_net::ffb6d::Ffb6dConfig::tiny(2)
    };
    let synthetic = DataSource { synthetic: true, ..bop.clone() };
    let f = dkspose_app::train_ffb6d::train_ffb6d(&dkspose_app::train_ffb6d::Ffb6dTrainOptions {
        data: vec![bop.clone(), synthetic],
        net: Some(micro),
        n_points: 512,
        steps: 2,
        batch: 2,
        val_frames: 1,
        val_every: 0,
        progress: false,
        bn_recal_batches: 0,
        augment_ffb6d: true,
        ..dkspose_app::train_ffb6d::Ffb6dTrainOptions::new(
            &ds,
            &root.join("objects"),
            &root.join("ffb6d"),
            "ffb6d-tiny",
        )
    })
    .unwrap();
    assert_eq!(f.steps, 2);
    let empty = DataSource { split: Some("test".into()), ..bop };
    let err = load_sources(&[empty], &objects, None).unwrap_err();
    assert!(format!("{err:#}").contains("ds"), "{err:#}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn ycbv_native_and_a_mixed_run_train_resume_exactly_and_evaluate() {
    let ycb = dkspose_shared::require("data/ycbv");
    let root = tmp("ycbv");
    // Two of the three objects of the real frames (gelatin box 8, mug 14): the foam
    // brick (21) is background to this model.
    let mut named = Vec::new();
    for (id, name) in [(8u32, "009_gelatin_box"), (14, "025_mug")] {
        let mesh = rgbd_io::obj::read_obj(&ycb.join("models").join(name).join("textured.obj"), 1.0)
            .unwrap();
        let info = dks_synth::models::model_info_of(&mesh);
        named.push(dks_synth::objects::NamedModel {
            name: name.into(),
            symmetric: false,
            model: rgbd_io::ObjectModel { obj_id: id, mesh, info },
        });
    }
    let objects_dir = root.join("objects");
    dks_synth::objects::write_objects_dir(&objects_dir, &named, 0).unwrap();
    let objects = ObjectSet::load(&objects_dir).unwrap();
    // Real frames by split, data_syn by a list file (absolute: lists are relative to
    // the root, and ../shared is read-only).
    let list = root.join("syn-list.txt");
    std::fs::write(&list, "data_syn/000000\n").unwrap();
    let real = DataSource::parse(&format!("{}:split=data", ycb.display())).unwrap();
    let syn =
        DataSource::parse(&format!("{}:list={},weight=2", ycb.display(), list.display())).unwrap();
    let data = load_sources(&[real.clone(), syn.clone()], &objects, None).unwrap();
    assert_eq!(data.ranges, vec![0..2, 2..3]);
    // Every instance of another class (the foam brick in the real frames, the other
    // objects of data_syn) is dropped: count them from the dataset itself.
    let raw = rgbd_io::open_dataset(&ycb).unwrap();
    let others: usize = raw
        .frame_ids()
        .unwrap()
        .iter()
        .map(|id| {
            raw.load_frame(id).unwrap().gt.iter().filter(|g| ![8, 14].contains(&g.obj_id)).count()
        })
        .sum();
    assert!(others >= 3, "{others}");
    assert_eq!(data.dropped_instances, others);
    for (i, f) in frames_of(&data).iter().enumerate() {
        let prefix = if data.ranges[1].contains(&i) {
            ycb.join(format!("data_syn/{:06}", f.im_id))
        } else {
            ycb.join(format!("data/{:04}/{:06}", f.scene_id, f.im_id))
        };
        let (w, _, label) =
            rgbd_io::ycb::read_label_png(&PathBuf::from(format!("{}-label.png", prefix.display())))
                .unwrap();
        assert_eq!(w, f.depth.width);
        let kept: Vec<u32> = f.gt.iter().map(|g| g.obj_id).collect();
        let owner = |p: usize| Some(label[p] as u32).filter(|c| kept.contains(c)).unwrap_or(0);
        let (_, fg) = check_targets(f, &objects, &owner);
        assert!(fg > 0, "frame {}: no foreground point", prefix.display());
    }

    // The mixed smoke run: the real frames, the data_syn frame and `dkspose synth`
    // output of the same two objects. Four steps straight, and two plus two resumed,
    // end in byte-identical checkpoints and optimiser states; then it evaluates on
    // the real frames (objects matched by id: 2 of the dataset's 21).
    let cfg = dks_synth::scene::SynthConfig {
        n_scenes: 1,
        views_per_scene: 2,
        objects_per_scene: (1, 2),
        seed: 2,
        ..Default::default()
    };
    let synth = root.join("synth");
    dks_synth::scene::write_dataset_root(&synth, &cfg, &objects.models()).unwrap();
    dks_synth::scene::generate_dataset(&cfg, &objects.models(), &synth.join("train"), &|_, _| {})
        .unwrap();
    let rendered = DataSource { synthetic: true, ..DataSource::bop(&synth, "train") };
    let syn = DataSource { synthetic: true, ..syn };
    let mix = vec![real, syn, rendered];
    let run = |out: &str, stop_at: Option<usize>, resume: bool| {
        let opts = TrainOptions {
            data: mix.clone(),
            batch: 2,
            ckpt_every: 1,
            stop_at,
            resume,
            augment: dkspose_app::train::Augment::Ffb6d,
            ..common::tiny_train_options(PathBuf::new(), objects_dir.clone(), root.join(out), 4)
        };
        train(&opts).unwrap()
    };
    let straight = run("straight", None, false);
    assert_eq!(straight.steps, 4);
    assert_eq!(run("chunked", Some(2), false).steps, 2);
    assert!(!dkspose_app::train::summary_path(&root.join("chunked")).exists(), "not finished");
    assert_eq!(run("chunked", None, true).steps, 4);
    for f in ["model.safetensors", "optimizer.safetensors"] {
        let a = std::fs::read(root.join("straight").join(f)).unwrap();
        let b = std::fs::read(root.join("chunked").join(f)).unwrap();
        assert!(a == b, "{f}: a resumed run differs from an uninterrupted one");
    }
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_dkspose"))
        .args(["eval", "--quiet", "--no-vsd", "--split", "data", "--dataset"])
        .arg(&ycb)
        .arg("--ycb-keypoints")
        .arg(ycb.join("keypoints"))
        .arg("--checkpoint")
        .arg(&straight.checkpoint)
        .arg("--out")
        .arg(root.join("eval"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("eval/eval.json")).unwrap())
            .unwrap();
    assert_eq!(j["n_instances"].as_u64(), Some(4), "gelatin box and mug in two real frames");
    let _ = std::fs::remove_dir_all(&root);
}
