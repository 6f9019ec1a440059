//! BOP results CSV, LineMOD (preprocessed) fixtures, BOP test targets, the dataset
//! trait and `check_dataset` on real and deliberately broken datasets.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use common::{shared, temp_dir};
use dks_geom::{DepthMap, Intrinsics, Mask, Mesh, Pose, Rgb8};
use nalgebra::{UnitQuaternion, Vector3};
use rgbd_io::*;

fn pose(ax: f64, ay: f64, az: f64, t: [f64; 3]) -> Pose {
    Pose::from_quat(&UnitQuaternion::from_euler_angles(ax, ay, az), Vector3::from(t))
}

#[test]
fn bop_results_csv_write_read_round_trip() {
    let d = temp_dir("csv");
    let p = d.join("dks_lmo-test.csv");
    let results: Vec<BopResult> = (0..40)
        .map(|i| BopResult {
            scene_id: 2,
            im_id: 3 + i / 8,
            obj_id: [1, 5, 6, 8, 9, 10, 11, 12][i as usize % 8],
            score: 1.0 / (1.0 + i as f64),
            pose: pose(0.1 * i as f64, -0.7 + 0.05 * i as f64, 2.0, [0.01 * i as f64, -0.1, 0.9]),
            time_s: if i % 3 == 0 { -1.0 } else { 0.0123 * i as f64 },
        })
        .collect();
    write_results_csv(&p, &results).unwrap();
    let text = std::fs::read_to_string(&p).unwrap();
    assert!(text.starts_with("scene_id,im_id,obj_id,score,R,t,time\n"));
    assert_eq!(text.lines().count(), 41);
    // t is written in millimetres.
    let first: Vec<&str> = text.lines().nth(1).unwrap().split(',').collect();
    assert_eq!(first[5], "0.0 -100.0 900.0");
    assert_eq!(first[6], "-1.0");
    let back = read_results_csv(&p).unwrap();
    assert_eq!(back.len(), results.len());
    for (a, b) in results.iter().zip(&back) {
        assert_eq!((a.scene_id, a.im_id, a.obj_id), (b.scene_id, b.im_id, b.obj_id));
        assert_eq!((a.score, a.time_s), (b.score, b.time_s));
        assert!((a.pose.r - b.pose.r).abs().max() < 1e-14);
        assert!((a.pose.t - b.pose.t).abs().max() < 1e-15);
    }
    // Once read, writing again gives the same file, byte for byte, and reading that
    // gives identical values.
    let p2 = d.join("again.csv");
    write_results_csv(&p2, &back).unwrap();
    let back2 = read_results_csv(&p2).unwrap();
    write_results_csv(&d.join("again2.csv"), &back2).unwrap();
    assert_eq!(
        std::fs::read(d.join("again.csv")).unwrap(),
        std::fs::read(d.join("again2.csv")).unwrap()
    );
    assert_eq!(back2, read_results_csv(&d.join("again2.csv")).unwrap());
}

#[test]
fn real_lmo_test_targets_and_linemod_models_info() {
    let lmo = shared().join("data/lmo");
    let ds = BopDataset::open(&lmo).unwrap();
    let t = ds.test_targets("test_targets_bop19.json").unwrap();
    assert_eq!(t[0], TestTarget { scene_id: 2, im_id: 3, obj_id: 1, inst_count: 1 });
    assert!(t.iter().all(|x| x.scene_id == 2 && x.inst_count >= 1));
    assert_eq!(ds.splits().unwrap(), vec!["test".to_string()]);

    let info = linemod::read_linemod_models_info(&lmo.join("linemod_models_info.yml")).unwrap();
    assert_eq!(info.len(), 15);
    assert!((info[&1].diameter - 0.10209865663).abs() < 1e-12);
    assert!((info[&8].size[0] - 0.229476).abs() < 1e-12);
    assert!((info[&12].min[2] + 0.0454).abs() < 1e-12);
    // Same objects as BOP's models_info.json (mm there, rounded).
    let bop = read_models_info(&lmo.join("models/models_info.json")).unwrap();
    for (id, b) in &bop {
        assert!((info[id].diameter - b.diameter).abs() < 1e-5, "obj {id}");
    }
}

#[test]
fn real_datasets_through_the_trait_and_check() {
    let ycb = shared().join("data/ycbv");
    assert_eq!(dataset::detect_layout(&ycb).unwrap(), Layout::Ycb);
    let lmo = shared().join("data/lmo");
    assert_eq!(dataset::detect_layout(&lmo).unwrap(), Layout::Bop);

    let ds = open_dataset(&lmo).unwrap();
    assert_eq!(ds.name(), "bop");
    assert_eq!(ds.object_ids().unwrap(), vec![1, 5, 6, 8, 9, 10, 11, 12]);
    let ids = ds.frame_ids().unwrap();
    assert_eq!(ids.len(), 200);
    let f = ds.load_frame(&FrameId { split: "test".into(), scene: 2, image: 3 }).unwrap();
    assert_eq!(f.gt.len(), 8);
    let m = ds.model(8).unwrap();
    assert!(m.diameter() > 0.2 && m.diameter() < 0.3, "driller in metres: {}", m.diameter());

    // The shared LM-O copy has only image 3's RGB-D: every other image is reported
    // missing (rgb and depth), and nothing else is wrong.
    let rep = check_dataset_with(&lmo, &CheckOptions { max_frames: Some(6) }).unwrap();
    assert_eq!((rep.frames_checked, rep.frames_ok, rep.models_checked), (6, 1, 8));
    assert_eq!(rep.problems.len(), 10, "{rep}");
    assert!(rep.problems.iter().all(|p| p.message.contains("file not found")), "{rep}");
    assert!(rep.to_string().contains("10 problems"));

    // The YCB-Video copy is complete and clean.
    let rep = check_dataset(&ycb).unwrap();
    assert_eq!((rep.frames_checked, rep.frames_ok), (3, 3), "{rep}");
    assert_eq!(rep.models_checked, 21);
    assert!(rep.is_ok(), "{rep}");
}

// ---------------------------------------------------------------- LineMOD fixture

fn put_rgb(p: &Path, w: usize, h: usize) {
    let mut img = Rgb8::new(w, h);
    for v in 0..h {
        for u in 0..w {
            img.put(u, v, [(u * 9) as u8, (v * 5) as u8, 77]);
        }
    }
    write_rgb_png(p, &img).unwrap();
}

fn put_depth(p: &Path, w: usize, h: usize, z: f32) {
    let mut d = DepthMap::new(w, h);
    d.data.iter_mut().for_each(|x| *x = z);
    write_depth_png(p, &d, 1.0).unwrap();
}

fn box_mesh_mm(half: [f32; 3]) -> Mesh {
    let mut vertices = Vec::new();
    for i in 0..8 {
        vertices.push([
            if i & 1 == 0 { -half[0] } else { half[0] },
            if i & 2 == 0 { -half[1] } else { half[1] },
            if i & 4 == 0 { -half[2] } else { half[2] },
        ]);
    }
    let faces = vec![[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5]];
    Mesh { vertices, faces, colors: None, normals: None, uvs: None, texture: None }
}

/// Writes a small dataset in the DenseFusion `Linemod_preprocessed` layout: object
/// 01 with images 0 and 1 (RGB mask), object 02 with image 0 listing two instances.
fn write_linemod_fixture(root: &Path) -> (usize, usize) {
    let (w, h) = (32, 24);
    for (obj, ims) in [(1u32, 2u32), (2, 1)] {
        let dir = root.join(format!("data/{obj:02}"));
        let mut gt = String::new();
        let mut info = String::new();
        for im in 0..ims {
            let stem = format!("{im:04}.png");
            std::fs::create_dir_all(dir.join("rgb")).unwrap();
            std::fs::create_dir_all(dir.join("depth")).unwrap();
            std::fs::create_dir_all(dir.join("mask")).unwrap();
            put_rgb(&dir.join("rgb").join(&stem), w, h);
            put_depth(&dir.join("depth").join(&stem), w, h, 0.8 + 0.1 * im as f32);
            // RGB mask, object = 255 in all channels, a 10×8 block.
            let mut m = Rgb8::new(w, h);
            for v in 4..12 {
                for u in 6..16 {
                    m.put(u, v, [255, 255, 255]);
                }
            }
            write_rgb_png(&dir.join("mask").join(&stem), &m).unwrap();
            gt.push_str(&format!(
                "{im}:\n- cam_R_m2c: [1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0]\n  cam_t_m2c: [{}, -20.5, {}]\n  obj_bb: [6, 4, 10, 8]\n  obj_id: {obj}\n",
                10 * im,
                800 + 100 * im
            ));
            if obj == 2 {
                gt.push_str("- cam_R_m2c: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n  cam_t_m2c: [30, 0, 900]\n  obj_bb: [0, 0, 5, 5]\n  obj_id: 1\n");
            }
            info.push_str(&format!(
                "{im}:\n  cam_K: [40.0, 0.0, 15.5, 0.0, 41.0, 11.5, 0.0, 0.0, 1.0]\n  depth_scale: 1.0\n"
            ));
        }
        std::fs::write(dir.join("gt.yml"), gt).unwrap();
        std::fs::write(dir.join("info.yml"), info).unwrap();
        std::fs::write(dir.join("train.txt"), "0000\n").unwrap();
        std::fs::write(dir.join("test.txt"), if ims > 1 { "0001\n" } else { "0000\n" }).unwrap();
        write_ply(
            &root.join(format!("models/obj_{obj:02}.ply")),
            &box_mesh_mm([0.04, 0.03, 0.02]),
            LengthUnit::Millimetre,
        )
        .unwrap();
    }
    std::fs::write(
        root.join("models/models_info.yml"),
        "1: {diameter: 100.0, min_x: -40.0, min_y: -30.0, min_z: -20.0, size_x: 80.0, size_y: 60.0, size_z: 40.0}\n\
         2: {diameter: 100.0, min_x: -40.0, min_y: -30.0, min_z: -20.0, size_x: 80.0, size_y: 60.0, size_z: 40.0}\n",
    )
    .unwrap();
    (w, h)
}

#[test]
fn linemod_preprocessed_fixture_loads_through_the_trait() {
    let root = temp_dir("linemod");
    let (w, h) = write_linemod_fixture(&root);
    assert_eq!(dataset::detect_layout(&root).unwrap(), Layout::Linemod);
    let ds = open_dataset(&root).unwrap();
    assert_eq!(ds.name(), "linemod");
    assert_eq!(ds.object_ids().unwrap(), vec![1, 2]);
    let ids: Vec<String> = ds.frame_ids().unwrap().iter().map(|i| i.to_string()).collect();
    assert_eq!(ids, ["data/000001/000000", "data/000001/000001", "data/000002/000000"]);

    let f = ds.load_frame(&FrameId { split: "data".into(), scene: 1, image: 1 }).unwrap();
    assert_eq!((f.rgb.width, f.rgb.height, f.depth.width), (w, h, w));
    assert_eq!(
        f.intrinsics,
        Intrinsics { fx: 40.0, fy: 41.0, cx: 15.5, cy: 11.5, width: w, height: h }
    );
    assert!(f.depth.data.iter().all(|z| (z - 0.9).abs() < 1e-6), "depth in metres");
    assert_eq!(f.gt.len(), 1);
    let g = &f.gt[0];
    assert_eq!(g.obj_id, 1);
    assert!((g.pose.t - Vector3::new(0.01, -0.0205, 0.9)).norm() < 1e-12, "t in metres");
    assert!((g.pose.r[(1, 2)] + 1.0).abs() < 1e-12, "R row-major");
    assert_eq!(g.mask_visib.as_ref().unwrap().count(), 80);

    // Object 02's image lists another object too: only its own instance gets the mask.
    let f = ds.load_frame(&FrameId { split: "data".into(), scene: 2, image: 0 }).unwrap();
    assert_eq!(f.gt.iter().map(|g| g.obj_id).collect::<Vec<_>>(), vec![2, 1]);
    assert!(f.gt[0].mask_visib.is_some() && f.gt[1].mask_visib.is_none());

    let m = ds.model(1).unwrap();
    assert!(
        (m.diameter() - (0.08f64.powi(2) + 0.06f64.powi(2) + 0.04f64.powi(2)).sqrt()).abs() < 1e-6
    );
    let lm = LinemodDataset::open(&root).unwrap().with_split("test");
    let t: Vec<u32> = lm.frame_ids().unwrap().iter().map(|i| i.image).collect();
    assert_eq!(t, vec![1, 0]);
    assert_eq!(lm.models_info().unwrap()[&2].size, [0.08, 0.06, 0.04]);

    let rep = check_dataset(&root).unwrap();
    assert!(rep.is_ok(), "{rep}");
    assert_eq!((rep.frames_checked, rep.frames_ok, rep.models_checked), (3, 3, 2));
}

// ---------------------------------------------------------------- broken BOP dataset

fn full_mask(w: usize, h: usize, on: bool) -> Mask {
    Mask { width: w, height: h, data: vec![on; w * h] }
}

/// A BOP dataset with 4 frames, then broken in several independent ways; the check
/// must list every one.
#[test]
fn check_lists_every_problem_of_a_broken_bop_dataset() {
    let root = temp_dir("check-bop");
    let (w, h) = (24, 16);
    let k = Intrinsics { fx: 30.0, fy: 30.0, cx: 11.5, cy: 7.5, width: w, height: h };
    write_camera_json(&root.join("camera.json"), &CameraJson { intrinsics: k, depth_scale: 1.0 })
        .unwrap();
    let mut infos = BTreeMap::new();
    for id in [1u32, 2] {
        infos.insert(
            id,
            ModelInfo {
                diameter: 0.1,
                min: [-0.04, -0.03, -0.02],
                size: [0.08, 0.06, 0.04],
                symmetries_discrete: vec![],
                symmetries_continuous: vec![],
            },
        );
    }
    write_models_info(&root.join("models/models_info.json"), &infos).unwrap();
    write_ply(
        &root.join("models/obj_000001.ply"),
        &box_mesh_mm([0.04, 0.03, 0.02]),
        LengthUnit::Millimetre,
    )
    .unwrap();
    // Model 2 is written in metres although BOP models are millimetres: 0.1 mm extent.
    write_ply(
        &root.join("models/obj_000002.ply"),
        &box_mesh_mm([0.04, 0.03, 0.02]),
        LengthUnit::Metre,
    )
    .unwrap();
    let mut wr = BopSceneWriter::create(&root.join("test"), 1, 1.0).unwrap();
    let mut rgb = Rgb8::new(w, h);
    rgb.data.iter_mut().enumerate().for_each(|(i, x)| *x = (i % 251) as u8);
    let mut depth = DepthMap::new(w, h);
    depth.data.iter_mut().for_each(|z| *z = 0.7);
    let info = GtInfo {
        bbox_obj: [0, 0, 4, 4],
        bbox_visib: [0, 0, 4, 4],
        px_count_all: 16,
        px_count_valid: 16,
        px_count_visib: 16,
        visib_fract: 1.0,
    };
    let good = pose(0.1, 0.2, 0.3, [0.0, 0.0, 0.7]);
    let outside = pose(0.1, 0.2, 0.3, [2.0, 0.0, 0.7]);
    let frames = [
        (0u32, good, full_mask(w, h, true)), // fine
        (1, good, full_mask(w, h, false)),   // empty visible mask
        (2, outside, full_mask(w, h, true)), // projects outside the image
        (3, good, full_mask(w, h, true)),    // rgb deleted below
        (4, good, full_mask(w, h, true)),    // depth replaced by a smaller image
    ];
    for (im, p, m) in &frames {
        let e = GtEntry { obj_id: 1, pose: *p };
        wr.write_frame(
            *im,
            &rgb,
            &depth,
            &k,
            &[(e, info.clone(), m.clone(), full_mask(w, h, true))],
        )
        .unwrap();
    }
    wr.finish().unwrap();
    let ds = BopDataset::open(&root).unwrap();
    assert_eq!(ds.load_mask("test", 1, 1, 0, false).unwrap().count(), w * h);
    assert_eq!(ds.load_mask("test", 1, 1, 0, true).unwrap().count(), 0);
    let scene = root.join("test/000001");
    std::fs::remove_file(scene.join("rgb/000003.png")).unwrap();
    write_depth_png(&scene.join("depth/000004.png"), &DepthMap::new(w - 1, h), 1.0).unwrap();

    let rep = check_dataset(&root).unwrap();
    println!("{rep}");
    assert_eq!(rep.layout, Layout::Bop);
    // Frame 2's object origin projects outside the image: a warning, not a problem.
    assert_eq!((rep.frames_checked, rep.frames_ok, rep.models_checked), (5, 2, 2));
    let find = |file: &str, words: &[&str]| {
        rep.problems.iter().any(|p| {
            p.path.to_string_lossy().ends_with(file) && words.iter().all(|w| p.message.contains(w))
        })
    };
    assert!(find("obj_000002.ply", &["extent"]), "{rep}");
    assert!(find("scene_gt.json", &["frame test/000001/000001", "visible mask is empty"]), "{rep}");
    assert!(!find("scene_gt.json", &["000002", "projects outside the image"]), "{rep}");
    assert!(
        rep.warnings
            .iter()
            .any(|w| w.message.contains("000002")
                && w.message.contains("projects outside the image")),
        "{rep}"
    );
    assert!(find("rgb/000003.png", &["file not found"]), "{rep}");
    assert!(find("depth/000004.png", &["size mismatch"]), "{rep}");
    assert_eq!(rep.problems.len(), 4, "{rep}");
}

/// FFB6D's synthetic LineMOD frames (`renders/<name>/N.pkl`, `fuse/<name>/N.pkl`,
/// pickled by numpy; the fixtures come from tests/data/make_ffb6d_pickles.py) load
/// through the trait as splits `renders` and `fuse`, with the values the script wrote.
#[test]
fn ffb6d_renders_and_fused_frames_load_from_their_pickles() {
    let root = temp_dir("linemod-pkl");
    write_linemod_fixture(&root);
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/ffb6d_linemod");
    for rel in ["renders/ape/0.pkl", "fuse/ape/3.pkl"] {
        std::fs::create_dir_all(root.join(rel).parent().unwrap()).unwrap();
        std::fs::copy(data.join(rel), root.join(rel)).unwrap();
    }
    let ds = open_dataset(&root).unwrap();
    let ids: Vec<String> = ds.frame_ids().unwrap().iter().map(|i| i.to_string()).collect();
    assert_eq!(ids[3..], ["renders/000001/000000", "fuse/000001/000003"]);
    let (h, w) = (6usize, 8usize);
    for (split, im) in [("renders", 0), ("fuse", 3)] {
        let f = ds.load_frame(&FrameId { split: split.into(), scene: 1, image: im }).unwrap();
        assert_eq!((f.rgb.width, f.rgb.height), (w, h));
        assert_eq!(
            f.intrinsics,
            Intrinsics {
                fx: 572.4114,
                fy: 573.57043,
                cx: 325.2611,
                cy: 242.04899,
                width: w,
                height: h
            }
        );
        assert_eq!(f.gt.len(), 1);
        let g = &f.gt[0];
        assert_eq!(g.obj_id, 1);
        assert!((g.pose.t - Vector3::new(0.05, -0.02, 0.8)).norm() < 1e-12);
        assert!((g.pose.r[(0, 1)] + 1.0).abs() < 1e-12 && (g.pose.r[(1, 0)] - 1.0).abs() < 1e-12);
        let m = g.mask_visib.as_ref().unwrap();
        for v in 0..h {
            for u in 0..w {
                let i = v * w + u;
                let on = (2..6).contains(&u);
                assert_eq!(f.rgb.data[i * 3..i * 3 + 3], [(u * 30) as u8, (v * 40) as u8, 77]);
                // Fused frames: only the pixels labelled with the object's own id.
                assert_eq!(m.data[i], on, "{split} mask at ({u}, {v})");
                let z = 0.5 + 0.01 * i as f64;
                let want = if on || (split == "fuse" && u >= 6) { z } else { 0.0 };
                assert!(
                    (f.depth.data[i] as f64 - want).abs() < 1e-6,
                    "{split} depth at ({u}, {v})"
                );
            }
        }
    }
    // A broken pickle and a missing entry are errors naming the file.
    std::fs::write(root.join("renders/ape/0.pkl"), b"\x80\x02}q\x00(X\x05\x00\x00\x00dep").unwrap();
    let e = ds
        .load_frame(&FrameId { split: "renders".into(), scene: 1, image: 0 })
        .unwrap_err()
        .to_string();
    assert!(e.contains("0.pkl") && e.contains("truncated"), "{e}");
    std::fs::write(root.join("renders/ape/0.pkl"), b"\x80\x02}q\x00.").unwrap();
    let e = ds
        .load_frame(&FrameId { split: "renders".into(), scene: 1, image: 0 })
        .unwrap_err()
        .to_string();
    assert!(e.contains("0.pkl") && e.contains("'depth'"), "{e}");
    std::fs::write(root.join("renders/ape/0.pkl"), b"\x80\x05}.").unwrap();
    let e = ds
        .load_frame(&FrameId { split: "renders".into(), scene: 1, image: 0 })
        .unwrap_err()
        .to_string();
    assert!(e.contains("protocol 5"), "{e}");
}
