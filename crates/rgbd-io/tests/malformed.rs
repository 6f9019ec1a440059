//! A corpus of malformed inputs, generated here. Every case must be an error whose
//! message names the file and the problem (and nothing may panic).

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test

mod common;

use std::path::{Path, PathBuf};

use common::{assert_err, temp_dir};
use dks_geom::{DepthMap, Intrinsics, Mask, Mesh, Pose, Rgb8};
use rgbd_io::*;

fn put(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

const GOOD_R: &str = "[1, 0, 0, 0, 1, 0, 0, 0, 1]";

fn gt_json(r: &str, t: &str) -> String {
    format!(
        r#"{{"3": [{{"cam_R_m2c": {GOOD_R}, "cam_t_m2c": [1, 2, 500], "obj_id": 1}}, {{"cam_R_m2c": {r}, "cam_t_m2c": {t}, "obj_id": 5}}]}}"#
    )
}

#[test]
fn malformed_json_files() {
    let d = temp_dir("bad-json");
    assert_err(
        read_scene_gt(&d.join("absent_scene_gt.json")),
        "absent_scene_gt.json",
        &["not found"],
    );
    let p = put(&d, "syntax.json", br#"{"3": [{"cam_R_m2c": [1, 0, 0,}"#);
    assert_err(read_scene_gt(&p), "syntax.json", &["JSON syntax error"]);
    let p =
        put(&d, "k8.json", br#"{"0": {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0], "depth_scale": 1.0}}"#);
    assert_err(read_scene_camera(&p), "k8.json", &["entry 0", "cam_K has 8 values, expected 9"]);
    let p = put(
        &d,
        "kskew.json",
        br#"{"0": {"cam_K": [500, 0, 320, 0, 500, 240, 0, 1, 1], "depth_scale": 1.0}}"#,
    );
    assert_err(read_scene_camera(&p), "kskew.json", &["cam_K", "pinhole"]);
    let p = put(&d, "r8.json", gt_json("[1, 0, 0, 0, 1, 0, 0, 0]", "[0, 0, 1]").as_bytes());
    assert_err(
        read_scene_gt(&p),
        "r8.json",
        &["entry 3, gt 1, obj 5: cam_R_m2c has 8 values, expected 9"],
    );
    let p = put(&d, "rscaled.json", gt_json("[2, 0, 0, 0, 2, 0, 0, 0, 2]", "[0, 0, 1]").as_bytes());
    assert_err(read_scene_gt(&p), "rscaled.json", &["obj 5", "not a rotation"]);
    let p =
        put(&d, "rmirror.json", gt_json("[-1, 0, 0, 0, 1, 0, 0, 0, 1]", "[0, 0, 1]").as_bytes());
    assert_err(read_scene_gt(&p), "rmirror.json", &["not a rotation", "det"]);
    let p = put(&d, "tnull.json", gt_json(GOOD_R, "[0, null, 1]").as_bytes());
    assert_err(read_scene_gt(&p), "tnull.json", &["cam_t_m2c[1] is null"]);
    let p = put(&d, "tstr.json", gt_json(GOOD_R, r#"[0, 1, "900"]"#).as_bytes());
    assert_err(read_scene_gt(&p), "tstr.json", &["cam_t_m2c[2] is a string"]);
    let p = put(&d, "badkey.json", br#"{"three": []}"#);
    assert_err(read_scene_gt(&p), "badkey.json", &["\"three\"", "integer id"]);
    let p = put(
        &d,
        "noobj.json",
        format!(r#"{{"3": [{{"cam_R_m2c": {GOOD_R}, "cam_t_m2c": [0, 0, 1]}}]}}"#).as_bytes(),
    );
    assert_err(read_scene_gt(&p), "noobj.json", &["missing key \"obj_id\""]);
    let p = put(
        &d,
        "vf.json",
        br#"{"0": [{"bbox_obj": [1,2,3,4], "bbox_visib": [1,2,3,4], "px_count_all": 5, "px_count_valid": 5, "px_count_visib": 5, "visib_fract": 1.5}]}"#,
    );
    assert_err(read_scene_gt_info(&p), "vf.json", &["visib_fract is 1.5"]);
    let p = put(
        &d,
        "minfo.json",
        br#"{"1": {"min_x": 0, "min_y": 0, "min_z": 0, "size_x": 1, "size_y": 1, "size_z": 1}}"#,
    );
    assert_err(read_models_info(&p), "minfo.json", &["obj 1", "missing key \"diameter\""]);
    let p = put(
        &d,
        "cam.json",
        br#"{"fx": 500, "fy": 500, "cx": 320, "cy": 240, "width": -640, "height": 480}"#,
    );
    assert_err(read_camera_json(&p), "cam.json", &["width"]);
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn malformed_images() {
    let d = temp_dir("bad-img");
    let mut depth = DepthMap::new(8, 6);
    depth.data.iter_mut().enumerate().for_each(|(i, z)| *z = 0.5 + i as f32 * 0.01);
    let good = d.join("good_depth.png");
    write_depth_png(&good, &depth, 1.0).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let p = put(&d, "trunc_depth.png", &bytes[..bytes.len() / 2]);
    assert_err(read_depth(&p, 1.0), "trunc_depth.png", &["cannot decode image"]);
    let mut corrupt = bytes.clone();
    for b in corrupt.iter_mut().skip(40) {
        *b ^= 0x5a;
    }
    let p = put(&d, "corrupt_rgb.png", &corrupt);
    assert_err(read_rgb(&p), "corrupt_rgb.png", &["cannot decode image"]);
    let p = put(&d, "garbage.png", b"this is not an image at all");
    assert_err(read_rgb(&p), "garbage.png", &["cannot decode image"]);
    let p = put(&d, "empty_mask.png", b"");
    assert_err(read_mask(&p), "empty_mask.png", &["empty"]);
    let mask = Mask { width: 8, height: 6, data: (0..48).map(|i| i % 3 == 0).collect() };
    let p8 = d.join("eight_bit.png");
    write_mask_png(&p8, &mask).unwrap();
    assert_err(read_depth(&p8, 1.0), "eight_bit.png", &["16-bit"]);
    let prgb = d.join("colour.png");
    write_rgb_png(&prgb, &Rgb8::new(8, 6)).unwrap();
    assert_err(read_depth(&prgb, 1.0), "colour.png", &["16-bit", "rgb"]);
    assert_err(read_mask(&good), "good_depth.png", &["8-bit"]);
    assert_err(read_rgb(&good), "good_depth.png", &["8-bit"]);
    assert_err(read_depth(&d.join("nope.png"), 1.0), "nope.png", &["not found"]);
    // Writing: 70 m does not fit 16 bits at 1 mm per unit.
    depth.data[5] = 70.0;
    assert_err(write_depth_png(&d.join("far.png"), &depth, 1.0), "far.png", &["16-bit range"]);
    let bad = Rgb8 { width: 4, height: 4, data: vec![0; 10] };
    assert_err(write_rgb_png(&d.join("short.png"), &bad), "short.png", &["size mismatch"]);
    std::fs::remove_dir_all(&d).unwrap();
}

const PLY_HEAD: &str = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n";

#[test]
fn malformed_ply() {
    let d = temp_dir("bad-ply");
    let verts = "0 0 0\n100 0 0\n100 50 0\n0 50 20\n";
    let good = format!("{PLY_HEAD}{verts}3 0 1 2\n4 0 1 2 3\n");
    let p = put(&d, "good.ply", good.as_bytes());
    let m = read_ply(&p, LengthUnit::Millimetre).unwrap();
    assert_eq!(m.faces.len(), 3, "triangle + quad fan");

    let p =
        put(&d, "garbage_head.ply", b"ply\nformat ascii 1.0\nelement vertex four\nend_header\n");
    assert_err(
        read_ply(&p, LengthUnit::Millimetre),
        "garbage_head.ply",
        &["bad PLY header", "count"],
    );
    let p = put(&d, "not_ply.ply", b"solid cube\nfacet normal 0 0 1\n");
    assert_err(read_ply(&p, LengthUnit::Millimetre), "not_ply.ply", &["bad PLY header"]);
    let p = put(&d, "noend.ply", b"ply\nformat ascii 1.0\nelement vertex 3\n");
    assert_err(read_ply(&p, LengthUnit::Millimetre), "noend.ply", &["end_header"]);
    let p = put(&d, "few_verts.ply", format!("{PLY_HEAD}0 0 0\n100 0 0\n").as_bytes());
    assert_err(read_ply(&p, LengthUnit::Millimetre), "few_verts.ply", &["element vertex", "fewer"]);
    let p = put(
        &d,
        "short_line.ply",
        format!("{PLY_HEAD}0 0 0\n100 0\n100 50 0\n0 50 20\n3 0 1 2\n3 0 2 3\n").as_bytes(),
    );
    assert_err(
        read_ply(&p, LengthUnit::Millimetre),
        "short_line.ply",
        &["element vertex 1", "values"],
    );
    let p = put(&d, "ascii_index.ply", format!("{PLY_HEAD}{verts}3 0 1 2\n3 0 2 9\n").as_bytes());
    assert_err(
        read_ply(&p, LengthUnit::Millimetre),
        "ascii_index.ply",
        &["face 1", "out of range"],
    );
    let p = put(
        &d,
        "nan.ply",
        format!("{PLY_HEAD}0 0 0\nnan 0 0\n100 50 0\n0 50 20\n3 0 1 2\n3 0 2 3\n").as_bytes(),
    );
    assert_err(read_ply(&p, LengthUnit::Millimetre), "nan.ply", &["not finite"]);
    // Declared mm but the coordinates are metres (a 10 cm object).
    let p = put(
        &d,
        "metres.ply",
        format!("{PLY_HEAD}0 0 0\n0.1 0 0\n0.1 0.05 0\n0 0.05 0.02\n3 0 1 2\n3 0 2 3\n").as_bytes(),
    );
    assert_err(read_ply(&p, LengthUnit::Millimetre), "metres.ply", &["implausible", "millimetres"]);
    assert_err(
        read_ply(&d.join("good.ply"), LengthUnit::Metre),
        "good.ply",
        &["implausible", "metres"],
    );

    // Binary: write a valid mesh, then damage it.
    let mesh = Mesh {
        vertices: vec![[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.05, 0.0], [0.0, 0.05, 0.02]],
        faces: vec![[0, 1, 2], [0, 2, 3]],
        ..Default::default()
    };
    let bin = d.join("bin.ply");
    write_ply(&bin, &mesh, LengthUnit::Millimetre).unwrap();
    assert_eq!(read_ply(&bin, LengthUnit::Millimetre).unwrap().faces, mesh.faces);
    let bytes = std::fs::read(&bin).unwrap();
    let head_len = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let p = put(&d, "bin_trunc.ply", &bytes[..head_len + 20]);
    assert_err(
        read_ply(&p, LengthUnit::Millimetre),
        "bin_trunc.ply",
        &["element vertex 1 of 4", "truncated"],
    );
    let p = put(&d, "bin_facetrunc.ply", &bytes[..bytes.len() - 3]);
    assert_err(
        read_ply(&p, LengthUnit::Millimetre),
        "bin_facetrunc.ply",
        &["element face 1 of 2", "truncated"],
    );
    let mut bad_idx = bytes.clone();
    let n = bad_idx.len();
    bad_idx[n - 4..].copy_from_slice(&77u32.to_le_bytes());
    let p = put(&d, "bin_index.ply", &bad_idx);
    assert_err(
        read_ply(&p, LengthUnit::Millimetre),
        "bin_index.ply",
        &["face 1", "vertex index 77 out of range"],
    );
    let mut huge_list = bytes.clone();
    huge_list[head_len + 4 * 12] = 255; // first face claims 255 indices
    let p = put(&d, "bin_list.ply", &huge_list);
    assert_err(read_ply(&p, LengthUnit::Millimetre), "bin_list.ply", &["truncated"]);
    let lying = String::from_utf8_lossy(&bytes[..head_len])
        .replace("element vertex 4", "element vertex 4000000000");
    let mut lie = lying.into_bytes();
    lie.extend_from_slice(&bytes[head_len..]);
    let p = put(&d, "bin_lie.ply", &lie);
    assert_err(read_ply(&p, LengthUnit::Millimetre), "bin_lie.ply", &["truncated"]);
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn malformed_keypoints() {
    let d = temp_dir("bad-kps");
    let p = put(&d, "two_cols_8_kps.txt", b"0.1 0.2 0.3\n0.1 0.2\n");
    assert_err(read_keypoints_txt(&p), "two_cols_8_kps.txt", &["line 2", "expected 3"]);
    let p = put(&d, "word_8_kps.txt", b"0.1 abc 0.3\n");
    assert_err(read_keypoints_txt(&p), "word_8_kps.txt", &["\"abc\"", "not a finite number"]);
    let p = put(&d, "empty_8_kps.txt", b"\n\n");
    assert_err(read_keypoints_txt(&p), "empty_8_kps.txt", &["empty"]);
    std::fs::remove_dir_all(&d).unwrap();
}

/// A one-frame dataset (objects 1 and 5 in models_info) to damage.
fn tiny_dataset(tag: &str) -> (PathBuf, PathBuf) {
    let root = temp_dir(tag);
    let mut info = std::collections::BTreeMap::new();
    for id in [1u32, 5] {
        info.insert(
            id,
            ModelInfo {
                diameter: 0.1,
                min: [-0.05; 3],
                size: [0.1; 3],
                symmetries_discrete: vec![],
                symmetries_continuous: vec![],
            },
        );
    }
    write_models_info(&root.join("models/models_info.json"), &info).unwrap();
    let (w, h) = (10, 8);
    let k = Intrinsics { fx: 20.0, fy: 20.0, cx: 4.5, cy: 3.5, width: w, height: h };
    let mut depth = DepthMap::new(w, h);
    depth.data.iter_mut().for_each(|z| *z = 0.8);
    let mut m = Mask::new(w, h);
    m.data[12] = true;
    let entry = GtEntry {
        obj_id: 5,
        pose: Pose::new(nalgebra::Matrix3::identity(), nalgebra::Vector3::new(0.0, 0.0, 0.8)),
    };
    let info = GtInfo {
        bbox_obj: m.bbox().unwrap(),
        bbox_visib: m.bbox().unwrap(),
        px_count_all: 1,
        px_count_valid: 1,
        px_count_visib: 1,
        visib_fract: 1.0,
    };
    let mut wr = BopSceneWriter::create(&root.join("test"), 1, 1.0).unwrap();
    wr.write_frame(0, &Rgb8::new(w, h), &depth, &k, &[(entry, info, m.clone(), m)]).unwrap();
    wr.finish().unwrap();
    let scene = root.join("test/000001");
    (root, scene)
}

#[test]
fn malformed_datasets() {
    let (root, scene) = tiny_dataset("bad-ds");
    let ds = BopDataset::open(&root).unwrap();
    assert_eq!(ds.load_frame("test", 1, 0).unwrap().gt.len(), 1);

    // Unknown object id in scene_gt.json.
    let gt_path = scene.join("scene_gt.json");
    let text = std::fs::read_to_string(&gt_path).unwrap();
    std::fs::write(&gt_path, text.replace("\"obj_id\":5", "\"obj_id\":42")).unwrap();
    assert_err(ds.load_frame("test", 1, 0), "scene_gt.json", &["unknown obj_id 42"]);
    std::fs::write(&gt_path, &text).unwrap();

    // Instance count mismatch between scene_gt and scene_gt_info.
    let info_path = scene.join("scene_gt_info.json");
    let info_text = std::fs::read_to_string(&info_path).unwrap();
    std::fs::write(&info_path, "{\"0\": []}").unwrap();
    assert_err(ds.load_frame("test", 1, 0), "scene_gt_info.json", &["count mismatch"]);
    std::fs::write(&info_path, &info_text).unwrap();

    // Depth of another size than the RGB.
    write_depth_png(&scene.join("depth/000000.png"), &DepthMap::new(12, 8), 1.0).unwrap();
    assert_err(ds.load_frame("test", 1, 0), "depth/000000.png", &["size mismatch", "12×8", "10×8"]);

    // Missing rgb file.
    std::fs::remove_file(scene.join("rgb/000000.png")).unwrap();
    assert_err(ds.load_frame("test", 1, 0), "rgb/000000.png", &["not found"]);

    // Broken models_info.json makes open fail.
    std::fs::write(root.join("models/models_info.json"), "{\"1\": {\"diameter\": ").unwrap();
    assert_err(BopDataset::open(&root), "models_info.json", &["JSON syntax error"]);
    assert_err(BopDataset::open(&root.join("nothing_here")), "nothing_here", &["not found"]);
    std::fs::remove_dir_all(&root).unwrap();
}

// ---------------------------------------------------------------- .mat / YCB-Video

/// A valid single-instance YCB-Video meta as (name, dims, column-major values).
fn meta_arrays(pose: [f64; 12], cls: f64) -> Vec<(&'static str, Vec<usize>, Vec<f64>)> {
    vec![
        ("cls_indexes", vec![1, 1], vec![cls]),
        ("factor_depth", vec![1, 1], vec![10000.0]),
        (
            "intrinsic_matrix",
            vec![3, 3],
            vec![1066.778, 0.0, 0.0, 0.0, 1067.487, 0.0, 312.9869, 241.3109, 1.0],
        ),
        ("poses", vec![3, 4], pose.to_vec()),
    ]
}

/// Identity rotation, t = (0.01, 0.02, 0.6) m, column-major 3×4.
const GOOD_POSE: [f64; 12] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.01, 0.02, 0.6];

fn mat_file(
    dir: &Path,
    name: &str,
    arrays: &[(&'static str, Vec<usize>, Vec<f64>)],
    z: bool,
) -> PathBuf {
    let a: Vec<(&str, &[usize], &[f64])> =
        arrays.iter().map(|(n, d, v)| (*n, d.as_slice(), v.as_slice())).collect();
    put(dir, name, &mat::mat_v5_bytes(&a, z))
}

#[test]
fn malformed_mat_and_ycb_meta_files() {
    let d = temp_dir("bad-mat");
    let ok = mat_file(&d, "ok-meta.mat", &meta_arrays(GOOD_POSE, 3.0), true);
    let m = read_meta(&ok).unwrap();
    assert_eq!(m.poses[0].0, 3);
    assert!((m.poses[0].1.t.z - 0.6).abs() < 1e-15);

    let real = std::fs::read(common::shared().join("data/ycbv/data/0000/000001-meta.mat")).unwrap();
    let p = put(&d, "trunc-meta.mat", &real[..real.len() / 3]);
    assert_err(read_mat(&p), "trunc-meta.mat", &["truncated compressed element", "claims"]);
    let p = put(&d, "header-only.mat", &real[..100]);
    assert_err(read_mat(&p), "header-only.mat", &["truncated", "128"]);
    let mut bad = real.clone();
    bad[..6].copy_from_slice(b"NOTMAT");
    let p = put(&d, "magic.mat", &bad);
    assert_err(read_mat(&p), "magic.mat", &["wrong magic"]);
    let mut bad = real.clone();
    bad[126..128].copy_from_slice(b"XX");
    let p = put(&d, "endian.mat", &bad);
    assert_err(read_mat(&p), "endian.mat", &["endian indicator"]);
    let mut bad = real.clone();
    for b in bad.iter_mut().skip(200).take(64) {
        *b ^= 0xa5;
    }
    let p = put(&d, "zlib.mat", &bad);
    assert_err(read_mat(&p), "zlib.mat", &["compressed"]);
    // An uncompressed element claiming more bytes than the file holds.
    let mut bytes =
        std::fs::read(mat_file(&d, "u.mat", &meta_arrays(GOOD_POSE, 3.0), false)).unwrap();
    bytes[132..136].copy_from_slice(&0x7fff_fff0u32.to_le_bytes());
    let p = put(&d, "claim.mat", &bytes);
    assert_err(read_mat(&p), "claim.mat", &["truncated", "claims"]);
    let mut hdf = vec![b' '; 200];
    hdf[..11].copy_from_slice(b"MATLAB 7.3 ");
    hdf[..4].copy_from_slice(b"\x89HDF");
    let p = put(&d, "v73.mat", &hdf);
    assert_err(read_mat(&p), "v73.mat", &["HDF5", "v5"]);

    // Content errors of the meta.
    let mut a = meta_arrays(GOOD_POSE, 3.0);
    a.retain(|x| x.0 != "poses");
    let p = mat_file(&d, "noposes-meta.mat", &a, true);
    assert_err(read_meta(&p), "noposes-meta.mat", &["'poses' is missing", "cls_indexes"]);
    let mut a = meta_arrays(GOOD_POSE, 3.0);
    a[3] = ("poses", vec![4, 3], GOOD_POSE.to_vec());
    let p = mat_file(&d, "dims-meta.mat", &a, false);
    assert_err(read_meta(&p), "dims-meta.mat", &["'poses'", "[4, 3]", "3×4×n"]);
    let mut a = meta_arrays(GOOD_POSE, 3.0);
    a[2] = ("intrinsic_matrix", vec![2, 3], vec![1.0; 6]);
    let p = mat_file(&d, "kdims-meta.mat", &a, false);
    assert_err(read_meta(&p), "kdims-meta.mat", &["intrinsic_matrix", "3×3"]);
    let mut nan = GOOD_POSE;
    nan[4] = f64::NAN;
    let p = mat_file(&d, "nan-meta.mat", &meta_arrays(nan, 3.0), true);
    assert_err(read_meta(&p), "nan-meta.mat", &["poses(:, :, 1)", "NaN"]);
    let mut scaled = GOOD_POSE;
    scaled[0] = 2.0;
    let p = mat_file(&d, "rot-meta.mat", &meta_arrays(scaled, 3.0), true);
    assert_err(read_meta(&p), "rot-meta.mat", &["not a rotation"]);
    let p = mat_file(&d, "cls0-meta.mat", &meta_arrays(GOOD_POSE, 0.0), true);
    assert_err(read_meta(&p), "cls0-meta.mat", &["cls_indexes[0] is 0", "1-based"]);
    let mut a = meta_arrays(GOOD_POSE, 3.0);
    a[0] = ("cls_indexes", vec![2, 1], vec![3.0, 4.0]);
    let p = mat_file(&d, "count-meta.mat", &a, true);
    assert_err(read_meta(&p), "count-meta.mat", &["2 values", "1 poses", "count mismatch"]);
    let mut a = meta_arrays(GOOD_POSE, 3.0);
    a[1] = ("factor_depth", vec![1, 1], vec![0.0]);
    let p = mat_file(&d, "fd-meta.mat", &a, true);
    assert_err(read_meta(&p), "fd-meta.mat", &["factor_depth is 0"]);
    let mut a = meta_arrays(GOOD_POSE, 3.0);
    a[2].2[1] = 5.0;
    let p = mat_file(&d, "skew-meta.mat", &a, true);
    assert_err(read_meta(&p), "skew-meta.mat", &["intrinsic_matrix", "pinhole"]);
    std::fs::remove_dir_all(&d).unwrap();
}

/// A one-frame YCB-Video root: classes.txt with 3 classes, frame 0000/000001.
fn tiny_ycb(tag: &str, cls: f64) -> PathBuf {
    let root = temp_dir(tag);
    std::fs::create_dir_all(root.join("image_sets")).unwrap();
    std::fs::write(root.join("image_sets/classes.txt"), "a\nb\nc\n").unwrap();
    let dir = root.join("data/0000");
    std::fs::create_dir_all(&dir).unwrap();
    mat_file(&dir, "000001-meta.mat", &meta_arrays(GOOD_POSE, cls), true);
    write_rgb_png(&dir.join("000001-color.png"), &Rgb8::new(8, 6)).unwrap();
    let mut depth = DepthMap::new(8, 6);
    depth.data.iter_mut().for_each(|z| *z = 0.6);
    write_depth_png(&dir.join("000001-depth.png"), &depth, 0.1).unwrap();
    let mut label = Mask::new(8, 6);
    label.data[9] = true;
    write_mask_png(&dir.join("000001-label.png"), &label).unwrap();
    root
}

#[test]
fn malformed_ycb_frames() {
    let id = FrameId { split: "data".into(), scene: 0, image: 1 };
    let root = tiny_ycb("ycb-unknown", 7.0);
    let ds = YcbDataset::open(&root).unwrap();
    assert_err(ds.load_frame(&id), "000001-meta.mat", &["unknown class id 7", "1..=3"]);
    let root = tiny_ycb("ycb-size", 3.0);
    write_mask_png(&root.join("data/0000/000001-label.png"), &Mask::new(8, 5)).unwrap();
    let ds = YcbDataset::open(&root).unwrap();
    assert_err(ds.load_frame(&id), "000001-label.png", &["size mismatch", "8×5", "8×6"]);
    let root = tiny_ycb("ycb-nolabel", 3.0);
    std::fs::remove_file(root.join("data/0000/000001-label.png")).unwrap();
    let ds = YcbDataset::open(&root).unwrap();
    assert_err(ds.load_frame(&id), "000001-label.png", &["not found"]);
    let rep = check_dataset(&root).unwrap();
    // The missing label and the three missing models/<class>/points.xyz.
    assert_eq!(rep.problems.len(), 4, "{rep}");
    assert_eq!(rep.problems.iter().filter(|p| p.path.ends_with("points.xyz")).count(), 3);
    assert!(rep.problems[3].path.ends_with("000001-label.png"), "{rep}");
    // Empty classes list, bad list lines, bad radius.
    std::fs::write(root.join("image_sets/classes.txt"), "\n \n").unwrap();
    assert_err(YcbDataset::open(&root).map(|_| ()), "classes.txt", &["empty"]);
    let p = put(&root, "keyframe.txt", b"0048/000001\n48-000002\n");
    assert_err(ycb::read_frame_list(&p), "keyframe.txt", &["line 2", "48-000002"]);
    let p = put(&root, "radius.txt", b"0.07\n-0.1\n");
    assert_err(ycb::read_radius_txt(&p), "radius.txt", &["line 2", "positive radius"]);
    let p = put(&root, "x_corners.txt", b"0 0 0\n1 1 1\n");
    assert_err(read_corners_txt(&p), "x_corners.txt", &["2 points", "expected 8"]);
    let p = put(&root, "farthest12.txt", b"0 0 0\n");
    assert_err(read_farthest_txt(&p), "farthest12.txt", &["1 points", "expected 12"]);
    let p = put(&root, "points.xyz", b"0.1 0.2\n");
    assert_err(ycb::read_points_xyz(&p), "points.xyz", &["line 1", "expected 3"]);
}

// ---------------------------------------------------------------- YAML (LineMOD)

#[test]
fn malformed_linemod_yaml() {
    let d = temp_dir("bad-yml");
    let good_r = "[1, 0, 0, 0, 1, 0, 0, 0, 1]";
    let gt = |r: &str, t: &str, id: &str| {
        format!("0:\n- cam_R_m2c: {r}\n  cam_t_m2c: {t}\n  obj_bb: [1, 2, 3, 4]\n  obj_id: {id}\n")
    };
    let p = put(&d, "syntax_gt.yml", b"0:\n- cam_R_m2c: [1, 0, 0\n  obj_id: 1\n");
    assert_err(linemod::read_linemod_gt(&p), "syntax_gt.yml", &["YAML syntax error"]);
    let p = put(&d, "r8_gt.yml", gt("[1, 0, 0, 0, 1, 0, 0, 0]", "[0, 0, 900]", "1").as_bytes());
    assert_err(
        linemod::read_linemod_gt(&p),
        "r8_gt.yml",
        &["image 0, gt 0, obj 1", "cam_R_m2c has 8 values"],
    );
    let p = put(&d, "tstr_gt.yml", gt(good_r, "[0, zero, 900]", "1").as_bytes());
    assert_err(linemod::read_linemod_gt(&p), "tstr_gt.yml", &["cam_t_m2c[1] is a string"]);
    let p = put(&d, "nan_gt.yml", gt(good_r, "[0, .nan, 900]", "1").as_bytes());
    assert_err(linemod::read_linemod_gt(&p), "nan_gt.yml", &["cam_t_m2c[1]", "finite"]);
    let p =
        put(&d, "mirror_gt.yml", gt("[-1, 0, 0, 0, 1, 0, 0, 0, 1]", "[0, 0, 900]", "1").as_bytes());
    assert_err(linemod::read_linemod_gt(&p), "mirror_gt.yml", &["not a rotation"]);
    let p = put(&d, "id0_gt.yml", gt(good_r, "[0, 0, 900]", "0").as_bytes());
    assert_err(linemod::read_linemod_gt(&p), "id0_gt.yml", &["obj_id", "≥ 1"]);
    let p = put(&d, "nor_gt.yml", b"0:\n- cam_t_m2c: [0, 0, 900]\n  obj_id: 1\n");
    assert_err(linemod::read_linemod_gt(&p), "nor_gt.yml", &["missing key \"cam_R_m2c\""]);
    let p = put(&d, "list_gt.yml", b"- 1\n- 2\n");
    assert_err(linemod::read_linemod_gt(&p), "list_gt.yml", &["top level is a list"]);
    let p = put(&d, "key_gt.yml", b"first: []\n");
    assert_err(linemod::read_linemod_gt(&p), "key_gt.yml", &["image key", "integer id"]);
    let p = put(&d, "empty.yml", b"");
    assert_err(linemod::read_linemod_gt(&p), "empty.yml", &["empty YAML"]);
    let p = put(
        &d,
        "k_info.yml",
        b"0:\n  cam_K: [500, 0, 320, 0, 500, 240, 0, 0, 2]\n  depth_scale: 1.0\n",
    );
    assert_err(linemod::read_linemod_info(&p), "k_info.yml", &["cam_K", "pinhole"]);
    let p = put(
        &d,
        "ds_info.yml",
        b"0:\n  cam_K: [500, 0, 320, 0, 500, 240, 0, 0, 1]\n  depth_scale: -1\n",
    );
    assert_err(linemod::read_linemod_info(&p), "ds_info.yml", &["depth_scale"]);
    let p = put(&d, "models_info.yml", b"1: {diameter: 102.0, min_x: -37.9, min_y: -38.8, size_x: 75.9, size_y: 77.6, size_z: 91.8}\n");
    assert_err(
        linemod::read_linemod_models_info(&p),
        "models_info.yml",
        &["object 1", "missing key \"min_z\""],
    );
    std::fs::remove_dir_all(&d).unwrap();
}

// ---------------------------------------------------------------- BOP results CSV

#[test]
fn malformed_results_csv() {
    let d = temp_dir("bad-csv");
    let head = "scene_id,im_id,obj_id,score,R,t,time\n";
    let row = |r: &str, t: &str| format!("{head}2,3,5,0.9,{r},{t},-1\n");
    let eye = "1 0 0 0 1 0 0 0 1";
    let p = put(&d, "header.csv", b"scene,im,obj,score,R,t,time\n");
    assert_err(read_results_csv(&p), "header.csv", &["line 1", "header"]);
    let p = put(&d, "empty.csv", b"");
    assert_err(read_results_csv(&p), "empty.csv", &["empty"]);
    let p = put(&d, "fields.csv", format!("{head}2,3,5,0.9,{eye},0 0 1\n").as_bytes());
    assert_err(read_results_csv(&p), "fields.csv", &["line 2", "6 comma-separated fields"]);
    let p = put(&d, "r8.csv", row("1 0 0 0 1 0 0 0", "0 0 900").as_bytes());
    assert_err(read_results_csv(&p), "r8.csv", &["line 2", "R has 8 numbers"]);
    let p = put(&d, "tnan.csv", row(eye, "0 NaN 900").as_bytes());
    assert_err(read_results_csv(&p), "tnan.csv", &["line 2", "t value \"NaN\"", "finite"]);
    let p = put(&d, "rot.csv", row("2 0 0 0 2 0 0 0 2", "0 0 900").as_bytes());
    assert_err(read_results_csv(&p), "rot.csv", &["line 2", "not a rotation"]);
    let p = put(&d, "id.csv", format!("{head}2,-3,5,0.9,{eye},0 0 1,-1\n").as_bytes());
    assert_err(read_results_csv(&p), "id.csv", &["line 2", "im_id \"-3\""]);
    let bad = BopResult {
        scene_id: 1,
        im_id: 1,
        obj_id: 1,
        score: f64::NAN,
        pose: Pose::identity(),
        time_s: -1.0,
    };
    assert_err(
        write_results_csv(&d.join("out.csv"), &[bad]),
        "out.csv",
        &["result 0", "non-finite"],
    );
    assert!(!d.join("out.csv").exists(), "nothing written on error");
    std::fs::remove_dir_all(&d).unwrap();
}
