//! Per-frame run time at the `tiny` (160×120, 1,024 points) and `paper` (640×480,
//! 12,800 points) input sizes: point preprocessing, the pose stage (voting + fitting on
//! noisy votes with 20 % background points; foreground-only votes, and background
//! votes too), the forward of the `tiny` network, and the total per frame.
//!
//! Run: `cargo bench -p dkspose-benches` (or `cargo xtask bench`).

#![allow(clippy::unwrap_used)] // benchmark set-up on generated data

use criterion::{criterion_group, criterion_main, Criterion};
use dks_geom::{DepthMap, Intrinsics, Rgb8};
use hough_vote::VoteConfig;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn intrinsics(w: usize) -> Intrinsics {
    let s = w as f64 / 640.0;
    rgbd_io::ycb::ycb_camera(0).scaled(s)
}

/// A tilted plane with a few boxes on it: every pixel has depth.
fn scene_depth(w: usize, h: usize) -> (DepthMap, Rgb8) {
    let mut d = DepthMap::new(w, h);
    let mut rgb = Rgb8::new(w, h);
    for v in 0..h {
        for u in 0..w {
            let z = 0.8 + 0.3 * v as f32 / h as f32
                - if (u / 20 + v / 20) % 5 == 0 { 0.05 } else { 0.0 };
            d.data[v * w + u] = z;
            rgb.put(u, v, [(u % 255) as u8, (v % 255) as u8, 128]);
        }
    }
    (d, rgb)
}

/// A network input size: `tiny` (160×120, 1,024 points) or `paper` (640×480, 12,800).
#[derive(Clone, Copy)]
struct Preset {
    name: &'static str,
    w: usize,
    h: usize,
    n: usize,
}

const PRESETS: [Preset; 2] = [
    Preset { name: "tiny", w: 160, h: 120, n: 1024 },
    Preset { name: "paper", w: 640, h: 480, n: 12_800 },
];

fn prep(p: Preset, d: &DepthMap, rgb: &Rgb8, k: &Intrinsics) -> (Vec<[f32; 3]>, Vec<u32>) {
    let cloud = point_sampling::sample_points(d, rgb, k, p.n, 7).unwrap();
    let knn = point_sampling::knn_self(&cloud.xyz, 16);
    (cloud.xyz, knn)
}

fn bench_prep(c: &mut Criterion) {
    let mut g = c.benchmark_group("prep");
    g.sample_size(10);
    for p in PRESETS {
        let (d, rgb) = scene_depth(p.w, p.h);
        let k = intrinsics(p.w);
        g.bench_function(format!("{}_{}x{}_{}pts_knn16", p.name, p.w, p.h, p.n), |b| {
            b.iter(|| prep(p, &d, &rgb, &k))
        });
    }
    g.finish();
}

/// Votes of `n_obj` objects with `per_obj` points each: Gaussian noise σ = 1 cm around
/// the true keypoints plus 20 % outliers up to 10 cm away.
struct Votes {
    xyz: Vec<[f32; 3]>,
    labels: Vec<u32>,
    ctr: Vec<[f32; 3]>,
    kp: Vec<[f32; 3]>,
    /// Per object: its keypoints and centre relative to the centre (the "model").
    model: Vec<Vec<[f32; 3]>>,
}

/// `n_obj` objects × `per_obj` points (see [`Votes`]) plus `n_bg` background points
/// (label 0) whose offsets point anywhere within ±20 cm.
fn noisy_votes(n_obj: usize, per_obj: usize, n_kps: usize, n_bg: usize) -> Votes {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut xyz = Vec::new();
    let mut labels = Vec::new();
    let mut ctr = Vec::new();
    let mut kp = Vec::new();
    let mut model = Vec::new();
    for o in 0..n_obj {
        let center = [0.1 * o as f32 - 0.2, 0.0, 0.8];
        let kps: Vec<[f32; 3]> = (0..n_kps)
            .map(|_| std::array::from_fn(|d| center[d] + rng.random_range(-0.05..0.05)))
            .collect();
        let mut m: Vec<[f32; 3]> =
            kps.iter().map(|k| std::array::from_fn(|d| k[d] - center[d])).collect();
        m.push([0.0; 3]);
        model.push(m);
        for _ in 0..per_obj {
            let p: [f32; 3] = std::array::from_fn(|d| center[d] + rng.random_range(-0.04..0.04));
            let noisy = |t: [f32; 3], rng: &mut ChaCha8Rng| -> [f32; 3] {
                let out = rng.random_bool(0.2);
                std::array::from_fn(|d| {
                    let e = if out {
                        rng.random_range(-0.1..0.1)
                    } else {
                        0.01 * (rng.random::<f32>() - 0.5) * 3.4
                    };
                    p[d] - (t[d] + e)
                })
            };
            xyz.push(p);
            labels.push(o as u32 + 1);
            ctr.push(noisy(center, &mut rng));
            for t in &kps {
                kp.push(noisy(*t, &mut rng));
            }
        }
    }
    for _ in 0..n_bg {
        let p: [f32; 3] = [rng.random_range(-0.4..0.4), rng.random_range(-0.3..0.3), 0.9];
        xyz.push(p);
        labels.push(0);
        ctr.push(std::array::from_fn(|_| rng.random_range(-0.2..0.2)));
        for _ in 0..n_kps {
            kp.push(std::array::from_fn(|_| rng.random_range(-0.2..0.2)));
        }
    }
    Votes { xyz, labels, ctr, kp, model }
}

/// Voting + fitting of every object (the pose stage); returns the number of poses.
fn pose_stage(v: &Votes, cfg: &VoteConfig) -> usize {
    let votes = hough_vote::vote_objects(&v.xyz, &v.labels, &v.ctr, &v.kp, 8, cfg).unwrap();
    votes
        .iter()
        .filter_map(|o| {
            let mut scene = o.keypoints.clone();
            scene.push(o.center);
            pose_fit::fit_rigid_f32(&v.model[o.class_id as usize - 1], &scene, None).ok()
        })
        .count()
}

/// Pose-stage votes for a preset: 5 objects sharing 80 % of the points, 20 % background.
fn preset_votes(p: Preset) -> Votes {
    let bg = p.n / 5;
    noisy_votes(5, (p.n - bg) / 5, 8, bg)
}

fn bench_vote(c: &mut Criterion) {
    let mut g = c.benchmark_group("pose_stage");
    g.sample_size(10);
    for p in PRESETS {
        let v = preset_votes(p);
        for fbp in [true, false] {
            let cfg = VoteConfig { fbp, ..VoteConfig::default() };
            let name =
                format!("{}_{}pts_5obj_{}", p.name, p.n, if fbp { "fg_votes" } else { "bg_votes" });
            g.bench_function(name, |b| b.iter(|| pose_stage(&v, &cfg)));
        }
    }
    g.finish();
}

/// The network forward of the `tiny` network (the one `dkspose train` trains) at both
/// input sizes; and the total per frame = preprocessing + forward + pose stage (the pose
/// stage on realistic noisy votes of the same size, since an untrained network's votes
/// are not realistic), with foreground-only votes and with background votes too.
fn bench_network(c: &mut Criterion) {
    let cfg = fusion_net::compact::NetConfig::tiny(7);
    let model = fusion_net::compact::Model::new(cfg.clone(), 0).unwrap();
    let mut g = c.benchmark_group("network");
    g.sample_size(10);
    for p in PRESETS {
        let sample = fusion_net::synthetic::compact_scene(&cfg, p.h, p.w, p.n, 2).unwrap();
        g.bench_function(format!("forward_{}_{}x{}_{}pts", p.name, p.h, p.w, p.n), |b| {
            b.iter(|| model.predict(std::slice::from_ref(&sample)).unwrap())
        });
    }
    g.finish();
    let mut g = c.benchmark_group("total");
    g.sample_size(10);
    for p in PRESETS {
        let (d, rgb) = scene_depth(p.w, p.h);
        let kk = intrinsics(p.w);
        let sample = fusion_net::synthetic::compact_scene(&cfg, p.h, p.w, p.n, 2).unwrap();
        let v = preset_votes(p);
        for fbp in [true, false] {
            let vcfg = VoteConfig { fbp, ..VoteConfig::default() };
            let name =
                format!("{}_{}pts_{}", p.name, p.n, if fbp { "fg_votes" } else { "bg_votes" });
            g.bench_function(name, |b| {
                b.iter(|| {
                    let (xyz, _) = prep(p, &d, &rgb, &kk);
                    let out = model.predict(std::slice::from_ref(&sample)).unwrap();
                    (xyz.len(), out.len(), pose_stage(&v, &vcfg))
                })
            });
        }
    }
    g.finish();
}

/// `dkspose predict` work per real 640×480 frame with the shipped `ycbv-synth` model
/// (preprocessing, network, voting and fit; file loading apart), on YCB-Video frame
/// 0000/000001 of ../shared. Skipped with a message when either is missing.
fn bench_shipped_model(c: &mut Criterion) {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let model = root.join("data/models/ycbv-synth");
    let ycb = match dkspose_shared::path("data/ycbv") {
        Ok(p) if model.join("model.safetensors").is_file() => p,
        Ok(_) => return eprintln!("shipped_model: skipped ({} missing)", model.display()),
        Err(e) => return eprintln!("shipped_model: skipped ({e})"),
    };
    // The shipped model carries no meshes (their licence is not ours): the textured
    // YCB meshes of ../shared stand in for the user's YCB-Video models/.
    let objects =
        dkspose::ObjectSet::load_with_meshes(&model.join("objects"), Some(&ycb.join("models")))
            .unwrap();
    let predictor = dkspose::Predictor::new(
        &model.join("model.safetensors"),
        objects,
        dkspose::PredictorConfig::default(),
    )
    .unwrap();
    let ds = rgbd_io::YcbDataset::open(&ycb).unwrap();
    let frame = ds.load_ycb_frame(&rgbd_io::ycb::YcbFrameId::Real { video: 0, frame: 1 }).unwrap();
    let mut g = c.benchmark_group("shipped_model");
    g.sample_size(20);
    g.bench_function("ycbv-synth/predict_640x480", |b| {
        b.iter(|| predictor.predict(&frame).unwrap())
    });
    let icp = dkspose::Predictor {
        cfg: dkspose::PredictorConfig { refine: Some(Default::default()), ..predictor.cfg },
        ..predictor
    };
    g.bench_function("ycbv-synth/predict_640x480_icp", |b| b.iter(|| icp.predict(&frame).unwrap()));
    g.finish();
}

criterion_group!(benches, bench_prep, bench_vote, bench_network, bench_shipped_model);
criterion_main!(benches);
