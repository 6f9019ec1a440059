//! Per-frame run time of the stages that do not need a trained model: point
//! preprocessing, voting + fitting on noisy votes, and the network forward at `tiny`.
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
    Intrinsics { fx: 1066.778, fy: 1067.487, cx: 312.9869, cy: 241.3109, width: 640, height: 480 }
        .scaled(s)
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

fn bench_prep(c: &mut Criterion) {
    let (d, rgb) = scene_depth(160, 120);
    let k = intrinsics(160);
    c.bench_function("prep_tiny_160x120_1024pts_knn16", |b| {
        b.iter(|| {
            let cloud = point_sampling::sample_points(&d, &rgb, &k, 1024, 7).unwrap();
            point_sampling::knn_self(&cloud.xyz, 16)
        })
    });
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

fn noisy_votes(n_obj: usize, per_obj: usize, n_kps: usize) -> Votes {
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
    Votes { xyz, labels, ctr, kp, model }
}

fn bench_vote(c: &mut Criterion) {
    let mut g = c.benchmark_group("pose_stage");
    g.sample_size(10);
    let v = noisy_votes(5, 200, 8);
    let cfg = VoteConfig::default();
    g.bench_function("vote_fit_5obj_200pts", |b| {
        b.iter(|| {
            let votes =
                hough_vote::vote_objects(&v.xyz, &v.labels, &v.ctr, &v.kp, 8, &cfg).unwrap();
            votes
                .iter()
                .map(|o| {
                    let mut scene = o.keypoints.clone();
                    scene.push(o.center);
                    pose_fit::fit_rigid_f32(&v.model[o.class_id as usize - 1], &scene, None)
                        .unwrap()
                })
                .count()
        })
    });
    g.finish();
}

fn bench_network(c: &mut Criterion) {
    let n = 1024;
    let cfg = fusion_net::NetConfig::tiny(7);
    let k = cfg.knn_k;
    let model = fusion_net::Model::new(cfg.clone(), 0).unwrap();
    let (h, w) = (120, 160);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let sample = fusion_net::Sample {
        height: h,
        width: w,
        rgb: (0..3 * h * w).map(|_| rng.random_range(-1.0..1.0)).collect(),
        points: (0..n * 9).map(|_| rng.random_range(-0.5..0.5)).collect(),
        pix: (0..n).map(|_| rng.random_range(0..(h * w) as u32)).collect(),
        knn: (0..n * k).map(|_| rng.random_range(0..n as u32)).collect(),
        labels: Vec::new(),
        ctr_of: Vec::new(),
        kp_of: Vec::new(),
    };
    let mut g = c.benchmark_group("network");
    g.sample_size(10);
    g.bench_function("forward_tiny_120x160_1024pts", |b| {
        b.iter(|| model.predict(std::slice::from_ref(&sample)).unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench_prep, bench_vote, bench_network);
criterion_main!(benches);
