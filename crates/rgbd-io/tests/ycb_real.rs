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
