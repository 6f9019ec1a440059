//! Tests on the real YCB-Video files in ../shared/data/ycbv.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test

mod common;

use common::shared;
use rgbd_io::{read_mat, read_meta};

fn ycbv() -> std::path::PathBuf {
    shared().join("data/ycbv")
}

/// Golden values computed once, independently of this crate, with
/// `scipy.io.loadmat(...)['poses'][:, :, i]` and `['cls_indexes']` (SciPy 1.x,
/// printed with Python's round-trip `repr(float(v))`), for data/0000/000001-meta.mat.
const POSES_0000_000001: [(u32, [[f64; 4]; 3]); 3] = [
    (
        8,
        [
            [0.023388461238133155, -0.6309259097300829, 0.7754917946168369, -0.030632231140806272],
            [0.9331277258632086, -0.2646079492419404, -0.24342225948802707, -0.00803169956929697],
            [0.35878191775210355, 0.7293255835844041, 0.5825453120678373, 0.5926409962060182],
        ],
    ),
    (
        14,
        [
            [0.5596066810828834, -0.8238361552774054, 0.09019791120233563, 0.05854422693862422],
            [-0.4048153183723089, -0.36668932120355346, -0.8376536032712047, -0.02146404567317504],
            [0.7231633184918785, 0.43224267730153954, -0.5387032002166867, 0.6168090183158172],
        ],
    ),
    (
        21,
        [
            [-0.8971677453222506, 0.11799638268654739, -0.42563812015196795, 0.07523607483356512],
            [0.1429716181504066, -0.8341936884002696, -0.5326155391237936, 0.037916445749276655],
            [-0.41791093157378145, -0.5386999273190123, 0.7315406634802615, 0.5342229880488572],
        ],
    ),
];

/// Same source, data/0000/000002-meta.mat.
const POSES_0000_000002: [(u32, [[f64; 4]; 3]); 3] = [
    (
        8,
        [
            [0.023728689408390954, -0.630560703036521, 0.7757781615453593, -0.030958847310268475],
            [0.9329746819884097, -0.2648170960302899, -0.243782423913597, -0.0077727835367356396],
            [0.3591571265738656, 0.7295658975162317, 0.5820133929836623, 0.5924974912924775],
        ],
    ),
    (
        14,
        [
            [0.5599468170149412, -0.8236512555578535, 0.08977216810913333, 0.0582289654626724],
            [-0.4052016067295661, -0.36674541320181536, -0.8374426096340086, -0.021228675867113585],
            [0.7226841510427613, 0.43254765011933016, -0.5391017735044559, 0.6166104023620117],
        ],
    ),
    (
        21,
        [
            [-0.897377834285755, 0.1175711535886004, -0.42531226729852367, 0.07488392577687583],
            [0.14328143131694113, -0.8339868909771349, -0.5328566485167534, 0.03818376809823134],
            [-0.41735322610180275, -0.5391124989237528, 0.7315554784519955, 0.5340398037703525],
        ],
    ),
];

#[test]
fn real_meta_poses_match_scipy_golden_values() {
    for (name, gold) in [("000001", &POSES_0000_000001), ("000002", &POSES_0000_000002)] {
        let p = ycbv().join(format!("data/0000/{name}-meta.mat"));
        // Raw MAT values are bit-identical to SciPy's.
        let m = read_mat(&p).unwrap();
        let raw = m.numeric("poses").unwrap();
        assert_eq!(raw.dims, vec![3, 4, 3]);
        for (k, (_, g)) in gold.iter().enumerate() {
            for (i, row) in g.iter().enumerate() {
                for (j, v) in row.iter().enumerate() {
                    assert_eq!(raw.at(&[i, j, k]), Some(*v), "{name} pose {k} ({i},{j})");
                }
            }
        }
        let meta = read_meta(&p).unwrap();
        assert_eq!(meta.factor_depth, 10000.0);
        let k = meta.intrinsics;
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (1066.778, 1067.487, 312.9869, 241.3109));
        assert_eq!(meta.poses.len(), 3);
        for ((cls, pose), (gcls, g)) in meta.poses.iter().zip(gold.iter()) {
            assert_eq!(cls, gcls);
            for i in 0..3 {
                for j in 0..3 {
                    // Re-orthonormalised: within 1e-6 of the stored rotation.
                    assert!((pose.r[(i, j)] - g[i][j]).abs() < 1e-6, "{name} cls {cls}");
                }
                assert_eq!(pose.t[i], g[i][3], "{name} cls {cls} t (metres, unchanged)");
            }
            assert!(pose.is_valid(1e-12));
        }
        let c = meta.center.unwrap();
        assert_eq!(c.len(), 3);
        // Each stored centre is the projection of the object origin (pose t).
        for ((_, pose), c) in meta.poses.iter().zip(&c) {
            let uv = k.project(&pose.t).unwrap();
            assert!((uv[0] - c[0]).abs() < 1.0 && (uv[1] - c[1]).abs() < 1.0, "{uv:?} vs {c:?}");
        }
    }
}

/// data_syn stores single-precision poses and float class ids; values from
/// SciPy as above (`cls_indexes` = [20, 6, 2, 16, 8, 4], first pose's t).
#[test]
fn synthetic_meta_with_float32_arrays() {
    let p = ycbv().join("data_syn/000000-meta.mat");
    let meta = read_meta(&p).unwrap();
    let cls: Vec<u32> = meta.poses.iter().map(|(c, _)| *c).collect();
    assert_eq!(cls, vec![20, 6, 2, 16, 8, 4]);
    let t = meta.poses[0].1.t;
    assert!((t.x - -0.120289).abs() < 1e-7 && (t.y - -0.052031).abs() < 1e-7);
    assert!((t.z - 0.847734).abs() < 1e-7);
    assert_eq!(meta.factor_depth, 10000.0);
    let m = read_mat(&p).unwrap();
    let vm = m.numeric("vertmap").unwrap();
    assert_eq!(vm.dims, vec![480, 640, 3]);
}

/// Projects every `points.xyz` point of each object with its meta pose and counts the
/// points landing on pixels whose label is the object's own class id, and those
/// landing on an object nearer to the camera (an occluder). Measured (run with
/// `--nocapture`), both frames: 009_gelatin_box 0.98, 061_foam_brick 0.99 on their
/// own label; 025_mug 0.74 on its own and 0.25 on the foam brick in front of it.
#[test]
fn model_points_fall_on_their_own_label_pixels() {
    use rgbd_io::{RgbdDataset, YcbDataset};
    let ds = YcbDataset::open(&ycbv()).unwrap();
    let ids = ds.frame_ids().unwrap();
    let names: Vec<String> = ids.iter().map(|i| i.to_string()).collect();
    assert_eq!(names, ["data/000000/000001", "data/000000/000002", "data_syn/000000/000000"]);
    for id in &ids[..2] {
        let f = ds.load_frame(id).unwrap();
        assert_eq!(
            (f.rgb.width, f.rgb.height, f.depth.width, f.depth.height),
            (640, 480, 640, 480)
        );
        let label = rgbd_io::ycb::read_label_png(
            &ycbv().join(format!("data/0000/{:06}-label.png", id.image)),
        )
        .unwrap()
        .2;
        assert_eq!(f.gt.len(), 3);
        let mut unoccluded = 0;
        for g in &f.gt {
            let name = ds.class_name(g.obj_id).unwrap();
            let pts = ds.model(g.obj_id).unwrap().vertices;
            assert!(pts.len() > 2000, "{name}");
            let nearer: Vec<u32> =
                f.gt.iter()
                    .filter(|o| o.obj_id != g.obj_id && o.pose.t.z < g.pose.t.z)
                    .map(|o| o.obj_id)
                    .collect();
            let (mut own, mut behind) = (0usize, 0usize);
            for p in &pts {
                let c = g.pose.apply(&dks_geom::v3(p));
                let [u, v] = f.intrinsics.project(&c).unwrap();
                let (u, v) = (u.round() as i64, v.round() as i64);
                if !((0..640).contains(&u) && (0..480).contains(&v)) {
                    continue;
                }
                let l = u32::from(label[(v * 640 + u) as usize]);
                if l == g.obj_id {
                    own += 1;
                } else if nearer.contains(&l) {
                    behind += 1;
                }
            }
            let n = pts.len() as f64;
            let (fo, fb) = (own as f64 / n, behind as f64 / n);
            println!(
                "frame {id}: {name} (class {}): {fo:.4} of {} points on own label, {fb:.4} on a nearer object",
                g.obj_id,
                pts.len()
            );
            if fb < 0.01 {
                // Unoccluded: ≥ 90 % on its own label.
                assert!(fo >= 0.9, "frame {id}: {name}: only {fo:.3} of the points on its label");
                unoccluded += 1;
            } else {
                // Occluded: its points fall on itself or on what hides it.
                assert!(fo + fb >= 0.9, "frame {id}: {name}: {fo:.3} + {fb:.3}");
            }
            // The mask the loader derives from the label is that same set of pixels.
            let m = g.mask_visib.as_ref().unwrap();
            assert_eq!(m.count(), label.iter().filter(|&&l| u32::from(l) == g.obj_id).count());
            assert!(m.count() > 500);
        }
        assert_eq!(unoccluded, 2, "gelatin box and foam brick are unoccluded");
        // Depth in metres: the objects are ~0.55–0.62 m away.
        let mut z: Vec<f32> = f.depth.data.iter().copied().filter(|z| *z > 0.0).collect();
        z.sort_by(f32::total_cmp);
        assert!((0.3..1.5).contains(&z[z.len() / 2]));
    }
}

#[test]
fn class_lists_radius_cameras_and_textured_obj_paths() {
    use rgbd_io::ycb::{read_frame_list, read_radius_txt, ycb_camera, YcbFrameId};
    use rgbd_io::YcbDataset;
    let ds = YcbDataset::open(&ycbv()).unwrap();
    assert_eq!(ds.classes().len(), 21);
    assert_eq!(ds.class_name(1).unwrap(), "002_master_chef_can");
    assert_eq!(ds.class_name(21).unwrap(), "061_foam_brick");
    assert!(ds.class_name(22).is_err() && ds.class_name(0).is_err());
    let kf = read_frame_list(&ycbv().join("image_sets/keyframe.txt")).unwrap();
    assert_eq!(kf.len(), 2949);
    assert_eq!(kf[0], YcbFrameId::Real { video: 48, frame: 1 });
    let tl = read_frame_list(&ycbv().join("dataset_config/test_data_list.txt")).unwrap();
    assert_eq!(tl[0], YcbFrameId::Real { video: 48, frame: 1 });
    let r = read_radius_txt(&ycbv().join("dataset_config/radius.txt")).unwrap();
    assert_eq!(r.len(), 21);
    assert!((r[0] - 0.07005500048398972).abs() < 1e-15);
    // Video < 60: first camera, as in the real metas; ≥ 60: the second.
    let meta = rgbd_io::read_meta(&ycbv().join("data/0000/000001-meta.mat")).unwrap();
    assert_eq!(ycb_camera(0), meta.intrinsics);
    assert_eq!(ycb_camera(60).fx, 1077.836);
    assert_eq!(ycb_camera(59).fx, 1066.778);
    let p = ds.textured_obj_path(14).unwrap();
    assert!(p.ends_with("models/025_mug/textured.obj") && p.is_file());
}

#[test]
fn ycb_keypoint_and_corner_files() {
    let dir = ycbv().join("keypoints");
    let mut n = 0;
    for name in rgbd_io::ycb::read_list_txt(&ycbv().join("image_sets/classes.txt")).unwrap() {
        let kps = rgbd_io::read_kps8_txt(&dir.join(format!("{name}_8_kps.txt"))).unwrap();
        let corners = rgbd_io::read_corners_txt(&dir.join(format!("{name}_corners.txt"))).unwrap();
        // Keypoints lie inside the bounding box spanned by the corners (metres).
        for k in 0..3 {
            let lo = corners.iter().map(|c| c[k]).fold(f64::INFINITY, f64::min);
            let hi = corners.iter().map(|c| c[k]).fold(f64::NEG_INFINITY, f64::max);
            assert!(hi - lo > 0.005 && hi - lo < 0.5, "{name}");
            assert!(kps.iter().all(|p| p[k] >= lo - 1e-3 && p[k] <= hi + 1e-3), "{name}");
        }
        n += 1;
    }
    assert_eq!(n, 21);
}
