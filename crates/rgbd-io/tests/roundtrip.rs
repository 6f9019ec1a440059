//! Write → read round trips of a synthetic BOP scene and of PLY meshes.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test

mod common;

use std::collections::BTreeMap;

use common::temp_dir;
use dks_geom::{DepthMap, Intrinsics, Mask, Mesh, Pose, Rgb8};
use nalgebra::{UnitQuaternion, Vector3};
use rgbd_io::*;

fn pose(ax: f64, ay: f64, az: f64, t: [f64; 3]) -> Pose {
    Pose::from_quat(&UnitQuaternion::from_euler_angles(ax, ay, az), Vector3::from(t))
}

/// One frame's GT as `BopSceneWriter::write_frame` takes it.
type FrameGt = Vec<(GtEntry, GtInfo, Mask, Mask)>;

fn synthetic_frame(w: usize, h: usize, seed: usize) -> (Rgb8, DepthMap, FrameGt) {
    let mut rgb = Rgb8::new(w, h);
    let mut depth = DepthMap::new(w, h);
    for v in 0..h {
        for u in 0..w {
            rgb.put(u, v, [(u * 7 + seed) as u8, (v * 11) as u8, ((u * v + seed * 3) % 256) as u8]);
            // 0.4–1.9 m with holes.
            let z = if (u + v + seed).is_multiple_of(9) {
                0.0
            } else {
                0.4 + 1.5 * ((u * 31 + v * 17) % 97) as f32 / 97.0
            };
            depth.data[v * w + u] = z;
        }
    }
    let mut gt = Vec::new();
    for (k, obj_id) in [3u32, 7].into_iter().enumerate() {
        let mut full = Mask::new(w, h);
        let mut visib = Mask::new(w, h);
        for v in 2 + k..h / 2 + k {
            for u in 3..w / 2 + 5 * k {
                full.data[v * w + u] = true;
                visib.data[v * w + u] = (u + v) % 3 != 0;
            }
        }
        let info = GtInfo {
            bbox_obj: full.bbox().unwrap(),
            bbox_visib: visib.bbox().unwrap(),
            px_count_all: full.count() as u64,
            px_count_valid: full.count() as u64 - 1,
            px_count_visib: visib.count() as u64,
            visib_fract: visib.count() as f64 / full.count() as f64,
        };
        let p = pose(
            0.3 + k as f64 + seed as f64,
            -1.1,
            2.9,
            [0.0123 * k as f64, -0.04567, 0.81234567891],
        );
        gt.push((GtEntry { obj_id, pose: p }, info, visib, full));
    }
    (rgb, depth, gt)
}

fn models_info() -> BTreeMap<u32, ModelInfo> {
    let mut m = BTreeMap::new();
    for id in [3u32, 7] {
        m.insert(
            id,
            ModelInfo {
                diameter: 0.1234567,
                min: [-0.05, -0.04, -0.03],
                size: [0.1, 0.08, 0.06],
                symmetries_discrete: if id == 3 {
                    vec![pose(0.0, 0.0, std::f64::consts::PI, [0.0, 0.0, 1e-4])]
                } else {
                    vec![]
                },
                symmetries_continuous: if id == 7 {
                    vec![ContinuousSym { axis: [0.0, 0.0, 1.0], offset: [0.0, 0.0, 0.002] }]
                } else {
                    vec![]
                },
            },
        );
    }
    m
}

#[test]
fn bop_scene_write_read_round_trip_and_resume() {
    let root = temp_dir("bop-rt");
    let (w, h) = (32, 24);
    let k = Intrinsics { fx: 40.123456789, fy: 41.5, cx: 15.75, cy: 11.25, width: w, height: h };
    let depth_scale = 0.1;
    write_models_info(&root.join("models/models_info.json"), &models_info()).unwrap();
    write_camera_json(&root.join("camera.json"), &CameraJson { intrinsics: k, depth_scale })
        .unwrap();

    let split = root.join("train_synt");
    let mut wr = BopSceneWriter::create(&split, 5, depth_scale).unwrap();
    assert!(!wr.has_frame(0));
    let frames: Vec<_> = (0..2).map(|s| synthetic_frame(w, h, s)).collect();
    let (rgb0, d0, gt0) = &frames[0];
    wr.write_frame(0, rgb0, d0, &k, gt0).unwrap();
    wr.finish().unwrap();
    assert!(wr.has_frame(0));
    drop(wr);

    // Resume: the existing JSON is loaded, a second frame is appended.
    let mut wr = BopSceneWriter::create(&split, 5, depth_scale).unwrap();
    assert!(wr.has_frame(0) && !wr.has_frame(1));
    let (rgb1, d1, gt1) = &frames[1];
    wr.write_frame(1, rgb1, d1, &k, gt1).unwrap();
    wr.finish().unwrap();
    // Resuming with another depth_scale would corrupt depth: refused.
    assert!(BopSceneWriter::create(&split, 5, 1.0).is_err());

    let ds = BopDataset::open(&root).unwrap();
    assert_eq!(ds.camera().unwrap().intrinsics(), k);
    assert_eq!(ds.models_info().unwrap(), &models_info_reread(&root));
    assert_eq!(ds.scenes("train_synt").unwrap(), vec![5]);
    assert_eq!(ds.image_ids("train_synt", 5).unwrap(), vec![0, 1]);
    for (im, (rgb, depth, gt)) in frames.iter().enumerate() {
        let f = ds.load_frame("train_synt", 5, im as u32).unwrap();
        assert_eq!((f.scene_id, f.im_id), (5, im as u32));
        assert_eq!(&f.rgb, rgb);
        assert_eq!(f.intrinsics, k);
        // Depth survives up to the quantisation of depth_scale mm (0.1 mm).
        let q = depth_scale / 1000.0;
        for (a, b) in f.depth.data.iter().zip(&depth.data) {
            assert!(((a - b) as f64).abs() <= q / 2.0 + 1e-7, "{a} vs {b}");
            assert_eq!(*a == 0.0, *b == 0.0);
        }
        assert_eq!(f.gt.len(), gt.len());
        for (i, (g, (e, info, visib, full))) in f.gt.iter().zip(gt).enumerate() {
            assert_eq!(g.obj_id, e.obj_id);
            assert_eq!(g.gt_index, i);
            assert!((g.pose.r - e.pose.r).abs().max() < 1e-14, "R differs");
            assert!((g.pose.t - e.pose.t).abs().max() < 1e-15, "t differs");
            assert_eq!(g.visib_fract, Some(info.visib_fract));
            assert_eq!(g.mask_visib.as_ref(), Some(visib));
            let dir = split.join("000005");
            let m = read_mask(&dir.join(format!("mask/{im:06}_{i:06}.png"))).unwrap();
            assert_eq!(&m, full);
            let infos = read_scene_gt_info(&dir.join("scene_gt_info.json")).unwrap();
            assert_eq!(&infos[&(im as u32)][i], info);
        }
    }
    std::fs::remove_dir_all(&root).unwrap();
}

fn models_info_reread(root: &std::path::Path) -> BTreeMap<u32, ModelInfo> {
    read_models_info(&root.join("models/models_info.json")).unwrap()
}

#[test]
fn models_info_round_trip_converts_mm() {
    let root = temp_dir("minfo");
    let p = root.join("models_info.json");
    write_models_info(&p, &models_info()).unwrap();
    let text = std::fs::read_to_string(&p).unwrap();
    assert!(text.contains("\"diameter\":123.4567"), "file must be in mm: {text}");
    let back = read_models_info(&p).unwrap();
    let orig = models_info();
    for (id, m) in &orig {
        let b = &back[id];
        assert!((b.diameter - m.diameter).abs() < 1e-15);
        assert_eq!(b.symmetries_discrete.len(), m.symmetries_discrete.len());
        for (x, y) in b.symmetries_discrete.iter().zip(&m.symmetries_discrete) {
            assert!((x.r - y.r).abs().max() < 1e-12 && (x.t - y.t).abs().max() < 1e-15);
        }
        assert_eq!(b.symmetries_continuous, m.symmetries_continuous);
    }
    std::fs::remove_dir_all(&root).unwrap();
}

fn test_mesh() -> Mesh {
    let vertices = vec![
        [0.0, 0.0, 0.0],
        [0.1, 0.0, 0.0],
        [0.1, 0.05, 0.0],
        [0.0, 0.05, 0.0123456],
        [0.05, 0.025, -0.03],
    ];
    let n = vertices.len();
    Mesh {
        vertices,
        faces: vec![[0, 1, 2], [0, 2, 3], [4, 1, 0]],
        colors: Some((0..n).map(|i| [i as u8 * 40, 255 - i as u8, 7]).collect()),
        normals: Some(
            (0..n).map(|i| [0.0, (i as f32 * 0.3).sin(), (i as f32 * 0.3).cos()]).collect(),
        ),
        uvs: Some((0..n).map(|i| [i as f32 / 5.0, 1.0 - i as f32 / 7.0]).collect()),
        texture: Some(Rgb8 { width: 2, height: 2, data: (0..12).map(|i| i * 20).collect() }),
    }
}

#[test]
fn ply_round_trips_all_formats_and_units() {
    let root = temp_dir("ply-rt");
    let mesh = test_mesh();
    for unit in [LengthUnit::Metre, LengthUnit::Millimetre] {
        for fmt in [PlyFormat::Ascii, PlyFormat::BinaryLittleEndian, PlyFormat::BinaryBigEndian] {
            let p = root.join(format!("m_{unit:?}_{fmt:?}.ply"));
            write_ply_with(&p, &mesh, unit, fmt).unwrap();
            let back = read_ply(&p, unit).unwrap();
            assert_eq!(back.faces, mesh.faces, "{unit:?} {fmt:?}");
            assert_eq!(back.colors, mesh.colors);
            assert_eq!(back.normals, mesh.normals);
            assert_eq!(back.uvs, mesh.uvs);
            assert_eq!(back.texture, mesh.texture);
            for (a, b) in back.vertices.iter().zip(&mesh.vertices) {
                for k in 0..3 {
                    let tol = if unit == LengthUnit::Metre { 0.0 } else { 1e-8 };
                    assert!((a[k] - b[k]).abs() <= tol, "{unit:?} {fmt:?}: {a:?} vs {b:?}");
                }
            }
            // Reading with the wrong unit is caught by the plausibility check only
            // for metres read as mm (extent 0.1 "mm" < 1 mm).
            if unit == LengthUnit::Metre {
                assert!(read_ply(&p, LengthUnit::Millimetre).is_err());
            }
        }
    }
    // write_ply is binary little endian.
    let p = root.join("default.ply");
    write_ply(&p, &mesh, LengthUnit::Metre).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    assert!(bytes.windows(32).any(|w| w == b"format binary_little_endian 1.0\n"));
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn keypoints_and_camera_round_trip_exactly() {
    let root = temp_dir("kps");
    let kps = vec![[0.019489389, -0.037152287, 1e-9], [1.0 / 3.0, -2.0f64.sqrt(), 0.0]];
    let p = root.join("obj_8_kps.txt");
    write_keypoints_txt(&p, &kps).unwrap();
    assert_eq!(read_keypoints_txt(&p).unwrap(), kps);
    let cam = CameraJson { intrinsics: ycb::ycb_camera(0), depth_scale: 0.1 };
    let cp = root.join("camera.json");
    write_camera_json(&cp, &cam).unwrap();
    assert_eq!(read_camera_json(&cp).unwrap(), cam);
    std::fs::remove_dir_all(&root).unwrap();
}
