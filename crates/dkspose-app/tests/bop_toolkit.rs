//! `dkspose eval --results` against the BOP toolkit itself, on a fixture this test
//! builds: two models of > 5,000 vertices (a bumpy ellipsoid, a cylinder with a
//! continuous symmetry), two images with occlusion, a noisy test depth with holes, a
//! results CSV with duplicates (BOP keeps the top-scored), a far-off estimate (sphere
//! gates) and a miss. Every per-case add/adi/mssd/mspd/vsd must equal what
//! `bop_toolkit_lib` computes on the same files to 1e-6 (relative), and the recalls, AR
//! and AUC to 0.01.
//!
//! The reference (`tests/data/bop_toolkit_reference.json`) comes from
//! `scripts/bop-toolkit-reference.py`, run on the files this test writes when
//! `DKSPOSE_BOP_FIXTURE_OUT=DIR` is set (the VSD renders are the project's
//! rasteriser's, as the issue asks; the toolkit computes everything else itself from
//! the PLYs, JSONs, depth PNGs and CSV). How to regenerate: see the script's header.

#![allow(clippy::unwrap_used)] // fixture builders outside #[test] functions

use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};

mod common;

use dks_geom::{DepthMap, Intrinsics, Mesh, Pose};
use dkspose::objects::ObjectSet;
use dkspose_app::eval::{evaluate, render_model_depth, results_by_frame, EvalConfig, Source};
use nalgebra::{Rotation3, Unit, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rgbd_io::{BopResult, CameraJson, ContinuousSym, GtEntry, ObjectModel, SceneCamera};

const DEPTH_SCALE: f64 = 0.1;

fn k() -> Intrinsics {
    Intrinsics { fx: 1066.778, fy: 1067.487, cx: 312.9869, cy: 241.3109, width: 640, height: 480 }
}

/// A closed surface from a (θ, φ) grid: `nlat` rings between two poles.
fn grid_surface(nlat: usize, nlon: usize, f: impl Fn(f64, f64) -> [f64; 3]) -> Mesh {
    let mut v: Vec<[f32; 3]> = Vec::new();
    let p = |q: [f64; 3]| q.map(|x| x as f32);
    v.push(p(f(0.0, 0.0)));
    for i in 1..=nlat {
        let th = std::f64::consts::PI * i as f64 / (nlat + 1) as f64;
        for j in 0..nlon {
            v.push(p(f(th, std::f64::consts::TAU * j as f64 / nlon as f64)));
        }
    }
    v.push(p(f(std::f64::consts::PI, 0.0)));
    let ring = |i: usize, j: usize| (1 + i * nlon + j % nlon) as u32;
    let last = (v.len() - 1) as u32;
    let mut faces = Vec::new();
    for j in 0..nlon {
        faces.push([0, ring(0, j), ring(0, j + 1)]);
        for i in 0..nlat - 1 {
            faces.push([ring(i, j), ring(i + 1, j), ring(i + 1, j + 1)]);
            faces.push([ring(i, j), ring(i + 1, j + 1), ring(i, j + 1)]);
        }
        faces.push([ring(nlat - 1, j), last, ring(nlat - 1, j + 1)]);
    }
    Mesh { vertices: v, faces, ..Default::default() }
}

/// Object 1: an asymmetric bumpy ellipsoid, 64 × 80 + 2 = 5,122 vertices.
fn bumpy() -> Mesh {
    grid_surface(64, 80, |th, ph| {
        let s = 1.0 + 0.08 * (3.0 * ph).sin() * (2.0 * th).sin().powi(2) + 0.05 * th.cos();
        [0.05 * s * th.sin() * ph.cos(), 0.035 * s * th.sin() * ph.sin(), 0.025 * s * th.cos()]
    })
}

/// Object 2: a cylinder (r 30 mm, h 80 mm, axis z), 40 × 128 + 2 = 5,122 vertices; the
/// poles are the cap centres.
fn cylinder() -> Mesh {
    grid_surface(40, 128, |th, ph| {
        if th == 0.0 || th == std::f64::consts::PI {
            return [0.0, 0.0, 0.04 * th.cos()];
        }
        // Rings evenly spaced in z from +40 mm to −40 mm.
        let z = 0.04 - 0.08 * (th / std::f64::consts::PI - 1.0 / 41.0) * 41.0 / 39.0;
        [0.03 * ph.cos(), 0.03 * ph.sin(), z]
    })
}

fn rot(rx: f64, ry: f64, rz: f64) -> nalgebra::Matrix3<f64> {
    *Rotation3::from_euler_angles(rx, ry, rz).matrix()
}

/// `(R, t)` poses with t in metres.
fn pose(r: nalgebra::Matrix3<f64>, t: [f64; 3]) -> Pose {
    Pose { r, t: Vector3::from(t) }
}

/// Perturbs `p` by `deg` about a random axis and by `mm` along a random direction.
fn perturb(p: &Pose, deg: f64, mm: f64, rng: &mut ChaCha8Rng) -> Pose {
    let mut dir = || {
        let v = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        Unit::new_normalize(v)
    };
    let axis = dir();
    let d = dir();
    let r = Rotation3::from_axis_angle(&axis, deg.to_radians()).matrix() * p.r;
    Pose { r, t: p.t + d.into_inner() * (mm / 1000.0) }
}

struct Fixture {
    objects_dir: PathBuf,
    ds: PathBuf,
    csv: PathBuf,
}

fn build(root: &Path) -> Fixture {
    let _ = std::fs::remove_dir_all(root);
    let objects_dir = root.join("objects");
    let mut cyl_info = dks_synth::models::model_info_of(&cylinder());
    cyl_info.symmetries_continuous =
        vec![ContinuousSym { axis: [0.0, 0.0, 1.0], offset: [0.0; 3] }];
    let named = vec![
        dks_synth::objects::NamedModel {
            name: "bumpy".into(),
            symmetric: false,
            model: ObjectModel {
                obj_id: 1,
                info: dks_synth::models::model_info_of(&bumpy()),
                mesh: bumpy(),
            },
        },
        dks_synth::objects::NamedModel {
            name: "cylinder".into(),
            symmetric: true,
            model: ObjectModel { obj_id: 2, info: cyl_info, mesh: cylinder() },
        },
    ];
    dks_synth::objects::write_objects_dir(&objects_dir, &named, 1).unwrap();
    let ds = root.join("ds");
    let models = ds.join("models");
    std::fs::create_dir_all(&models).unwrap();
    for e in std::fs::read_dir(objects_dir.join("models")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), models.join(e.file_name())).unwrap();
    }
    rgbd_io::write_camera_json(
        &ds.join("camera.json"),
        &CameraJson { intrinsics: k(), depth_scale: DEPTH_SCALE },
    )
    .unwrap();

    // GT: image 0 has obj 1 twice and obj 2; image 1 has obj 2 in front of obj 1 and a
    // second obj 1 that gets no estimate (a miss).
    let gts: BTreeMap<u32, Vec<GtEntry>> = BTreeMap::from([
        (
            0,
            vec![
                GtEntry { obj_id: 1, pose: pose(rot(0.3, 0.5, 0.1), [-0.09, 0.02, 0.70]) },
                GtEntry { obj_id: 2, pose: pose(rot(1.2, 0.2, 0.0), [0.08, -0.02, 0.75]) },
                GtEntry { obj_id: 1, pose: pose(rot(-0.4, 2.0, 0.7), [0.03, 0.10, 0.85]) },
            ],
        ),
        (
            1,
            vec![
                GtEntry { obj_id: 1, pose: pose(rot(2.5, -0.3, 1.0), [0.0, 0.0, 0.62]) },
                GtEntry { obj_id: 2, pose: pose(rot(0.1, 0.1, 0.4), [0.035, 0.01, 0.52]) },
                GtEntry { obj_id: 1, pose: pose(rot(0.9, 0.4, -0.6), [-0.12, -0.07, 0.80]) },
            ],
        ),
    ]);
    let scene = ds.join("test").join("000001");
    let cams: BTreeMap<u32, SceneCamera> =
        gts.keys().map(|&i| (i, SceneCamera::from_intrinsics(&k(), DEPTH_SCALE))).collect();
    rgbd_io::write_scene_camera(&scene.join("scene_camera.json"), &cams).unwrap();
    rgbd_io::write_scene_gt(&scene.join("scene_gt.json"), &gts).unwrap();

    // Test depth: the GT scene over a tilted backdrop at ~1 m, Gaussian noise σ 1.5 mm,
    // 3 % random holes and a 30 × 20 px hole block on the first object.
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let noise = Normal::new(0.0, 0.0015).unwrap();
    let meshes = [bumpy(), cylinder()];
    for (im, g) in &gts {
        let inst: Vec<_> = g
            .iter()
            .enumerate()
            .map(|(i, e)| dks_synth::raster::RenderInstance {
                mesh: &meshes[e.obj_id as usize - 1],
                pose: e.pose,
                instance_id: i as u16 + 1,
            })
            .collect();
        let opts = dks_synth::raster::RenderOptions { cull_backfaces: false, ..Default::default() };
        let mut depth = dks_synth::raster::render(&k(), &inst, &opts).depth;
        let (w, h) = (depth.width, depth.height);
        let c = g[0].pose.t;
        let (u0, v0) =
            ((k().fx * c.x / c.z + k().cx) as usize, (k().fy * c.y / c.z + k().cy) as usize);
        for y in 0..h {
            for x in 0..w {
                let d = &mut depth.data[y * w + x];
                if *d == 0.0 {
                    *d = (1.0 + 0.0002 * (y as f64 - 240.0)) as f32;
                }
                *d += noise.sample(&mut rng) as f32;
                let block = x.abs_diff(u0) < 15 && y.abs_diff(v0) < 10;
                if block || rng.random_bool(0.03) {
                    *d = 0.0;
                }
            }
        }
        rgbd_io::write_depth_png(
            &scene.join("depth").join(format!("{im:06}.png")),
            &depth,
            DEPTH_SCALE,
        )
        .unwrap();
    }

    // Estimates (scores unique; they key the reference cases).
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let g = |im: u32, i: usize| gts[&im][i].pose;
    let mut far = g(1, 1);
    far.t.x += 0.25;
    let ests: Vec<(u32, u32, f64, Pose)> = vec![
        (0, 1, 0.90, perturb(&g(0, 0), 2.0, 3.0, &mut rng)),
        (0, 1, 0.80, perturb(&g(0, 2), 25.0, 15.0, &mut rng)),
        (0, 1, 0.30, perturb(&g(0, 0), 1.0, 1.0, &mut rng)), // beyond the top 2 of obj 1
        (0, 2, 0.95, perturb(&g(0, 1), 10.0, 8.0, &mut rng)),
        (0, 2, 0.50, perturb(&g(0, 1), 0.5, 0.5, &mut rng)), // beyond the top 1 of obj 2
        (1, 1, 0.60, perturb(&g(1, 0), 5.0, 30.0, &mut rng)),
        (1, 2, 0.70, far), // sphere gates fail
    ];
    let rows: Vec<BopResult> = ests
        .iter()
        .map(|&(im, obj, score, pose)| BopResult {
            scene_id: 1,
            im_id: im,
            obj_id: obj,
            score,
            pose,
            time_s: -1.0,
        })
        .collect();
    let csv = root.join("results.csv");
    rgbd_io::write_results_csv(&csv, &rows).unwrap();
    Fixture { objects_dir, ds, csv }
}

fn write_f32(path: &Path, d: &DepthMap) {
    let mut f = std::fs::File::create(path).unwrap();
    for v in &d.data {
        f.write_all(&v.to_le_bytes()).unwrap();
    }
}

/// Writes the VSD renders (raw little-endian f32 metres, 640 × 480) of every GT and
/// every CSV row, for scripts/bop-toolkit-reference.py.
fn export_renders(fx: &Fixture, out: &Path, objects: &ObjectSet) {
    let r = out.join("renders");
    std::fs::create_dir_all(&r).unwrap();
    let ds = rgbd_io::BopDataset::open(&fx.ds).unwrap();
    for im in 0..2 {
        let frame = ds.load_gt_frame("test", 1, im).unwrap();
        for (i, g) in frame.gt.iter().enumerate() {
            let mesh = &objects.by_id(g.obj_id).unwrap().mesh;
            write_f32(
                &r.join(format!("gt_1_{im}_{i}.f32")),
                &render_model_depth(&k(), mesh, &g.pose),
            );
        }
    }
    for (i, row) in rgbd_io::read_results_csv(&fx.csv).unwrap().iter().enumerate() {
        let mesh = &objects.by_id(row.obj_id).unwrap().mesh;
        write_f32(&r.join(format!("est_{i}.f32")), &render_model_depth(&k(), mesh, &row.pose));
    }
}

fn close(ours: f64, theirs: f64, rel: f64) -> bool {
    if ours.is_infinite() || theirs.is_infinite() {
        return ours == theirs;
    }
    (ours - theirs).abs() <= rel * theirs.abs().max(1e-12)
}

#[test]
fn eval_results_matches_the_bop_toolkit_per_case_and_in_summary() {
    let root = std::env::temp_dir().join(format!("dkspose-bop-toolkit-{}", std::process::id()));
    let fx = build(&root);
    let objects = ObjectSet::load(&fx.objects_dir).unwrap();
    for o in &objects.entries {
        assert!(o.metric_points.len() >= 5000, "{}: {} points", o.name, o.metric_points.len());
    }
    if let Some(out) = std::env::var_os("DKSPOSE_BOP_FIXTURE_OUT") {
        let out = PathBuf::from(out);
        let _ = std::fs::remove_dir_all(&out);
        std::fs::create_dir_all(&out).unwrap();
        for sub in ["ds", "objects"] {
            common::copy_dir(&root.join(sub), &out.join(sub));
        }
        std::fs::copy(&fx.csv, out.join("results.csv")).unwrap();
        export_renders(&fx, &out, &objects);
    }

    let ds = rgbd_io::BopDataset::open(&fx.ds).unwrap();
    let rows = rgbd_io::read_results_csv(&fx.csv).unwrap();
    let map = results_by_frame(&rows);
    let cfg = EvalConfig { split: "test".into(), ..Default::default() };
    let report = evaluate(&ds, &objects, &Source::Results(&map), &cfg, |_, _, _, _| {}).unwrap();

    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/bop_toolkit_reference.json"),
    )
    .expect("tests/data/bop_toolkit_reference.json: run scripts/bop-toolkit-reference.py");
    let reference: serde_json::Value = serde_json::from_str(&text).unwrap();
    let num = |v: &serde_json::Value| match v {
        serde_json::Value::String(s) if s == "inf" => f64::INFINITY,
        v => v.as_f64().unwrap(),
    };

    // Per case: our matched (GT, estimate) pairs against the toolkit's errors of the
    // same pair (the toolkit computes every same-object pair; cases are keyed by GT and
    // estimate score).
    let cases = reference["cases"].as_array().unwrap();
    let mut compared = 0;
    assert_eq!(report.instances.len(), 6);
    for r in &report.instances {
        let Some(score) = r.score else {
            // The miss (the toolkit pairs it with image 1's obj-1 estimate too, but that
            // one matches GT 0 there, at every threshold).
            assert_eq!((r.im_id, r.gt_index), (1, 2), "only the planned miss");
            assert!(r.add.is_none() && r.vsd.is_none());
            continue;
        };
        let c = cases
            .iter()
            .find(|c| {
                c["im_id"] == r.im_id
                    && c["gt_id"] == r.gt_index
                    && (num(&c["score"]) - score as f64).abs() < 1e-6
            })
            .unwrap_or_else(|| panic!("no toolkit case for {r:?}"));
        let ctx = format!("image {} gt {} score {score}", r.im_id, r.gt_index);
        let mm = |v: Option<f64>| v.unwrap() * 1000.0;
        for (name, ours, theirs) in [
            ("add", mm(r.add), num(&c["add"])),
            ("adi", mm(r.adds), num(&c["adi"])),
            ("mssd", mm(r.mssd), num(&c["mssd"])),
            ("mspd", r.mspd.unwrap(), num(&c["mspd"])),
        ] {
            assert!(close(ours, theirs, 1e-6), "{ctx}: {name} ours {ours} toolkit {theirs}");
        }
        let vsd = r.vsd.as_ref().expect("VSD computed");
        let tv: Vec<f64> = c["vsd"].as_array().unwrap().iter().map(num).collect();
        assert_eq!(vsd.len(), tv.len());
        for (a, b) in vsd.iter().zip(&tv) {
            assert!(close(*a, *b, 1e-6), "{ctx}: vsd ours {vsd:?} toolkit {tv:?}");
        }
        compared += 1;
    }
    assert_eq!(compared, 5, "five matched estimates (top-scored per object), one miss");

    // Summaries: BOP recalls (the toolkit's matching per threshold), AR, and the
    // YCB-Video AUC of the same errors.
    let s = &reference["summary"];
    let all = report.recall.all();
    for (name, ours, theirs) in [
        ("AR_VSD", all.ar_vsd.unwrap(), num(&s["ar_vsd"])),
        ("AR_MSSD", all.ar_mssd, num(&s["ar_mssd"])),
        ("AR_MSPD", all.ar_mspd, num(&s["ar_mspd"])),
        ("AR", all.ar, num(&s["ar"])),
        ("ADD-S AUC", report.table.all().adds_auc, num(&s["auc_adds"])),
        ("ADD(S) AUC", report.table.all().add_s_auc, num(&s["auc_add_s"])),
    ] {
        assert!((ours - theirs).abs() < 0.01, "{name}: ours {ours} toolkit {theirs}");
    }
    let _ = std::fs::remove_dir_all(&root);
}
