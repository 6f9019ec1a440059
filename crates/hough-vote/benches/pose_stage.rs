//! Pose stage per frame: centre clustering + keypoint MeanShift + rigid fit.
//!
//! Input (fixed seed): 12,800 points = 5 objects × 2,048 points + 2,560 background
//! points (label 0, garbage offsets; dropped by FBP). Every object point casts 9 votes
//! (8 keypoints + centre): vote = true target + Gaussian noise σ = 1 cm per
//! coordinate, except 15 % outlier votes drawn uniformly within ±10 cm of the target.
//! Objects are ~10 cm, their centres 15 cm apart at 0.8–1.0 m depth.
//!
//! Run: `cargo bench -p hough-vote -- --warm-up-time 1 --measurement-time 3`.
//! The FFB6D-semantics path (blurring O(N²) MeanShift) takes seconds per frame: it is
//! timed once per run with `Instant` and printed (`ffb6d_path_one_frame`), and
//! criterion measures one blurring MeanShift over one object's 2,048 votes.

#![allow(clippy::unwrap_used)] // benchmark set-up on generated data

use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion};
use hough_vote::{MeanShiftConfig, VoteConfig, VoteInput};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

const N_OBJ: usize = 5;
const PER_OBJ: usize = 2048;
const N_BG: usize = 12_800 - N_OBJ * PER_OBJ;
const N_KPS: usize = 8;

struct Frame {
    xyz: Vec<[f32; 3]>,
    labels: Vec<u32>,
    ctr: Vec<[f32; 3]>,
    kp: Vec<[f32; 3]>,
    /// Per object: model keypoints then centre (model frame = camera frame shifted).
    model: Vec<Vec<[f32; 3]>>,
    radius: Vec<(u32, f32)>,
}

fn frame() -> Frame {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let noise = Normal::new(0.0f32, 0.01).unwrap();
    let (mut xyz, mut labels, mut ctr, mut kp, mut model) =
        (vec![], vec![], vec![], vec![], vec![]);
    let vote = |p: &[f32; 3], t: &[f32; 3], rng: &mut ChaCha8Rng| -> [f32; 3] {
        let outlier = rng.random_bool(0.15);
        std::array::from_fn(|d| {
            let e = if outlier { rng.random_range(-0.1..0.1) } else { noise.sample(rng) };
            p[d] - (t[d] + e)
        })
    };
    for o in 0..N_OBJ {
        let c = [0.15 * o as f32 - 0.3, 0.05 * (o % 2) as f32, 0.8 + 0.05 * o as f32];
        let kps: Vec<[f32; 3]> = (0..N_KPS)
            .map(|_| std::array::from_fn(|d| c[d] + rng.random_range(-0.05..0.05)))
            .collect();
        let mut m: Vec<[f32; 3]> = kps.clone();
        m.push(c);
        model.push(m);
        for _ in 0..PER_OBJ {
            let p: [f32; 3] = std::array::from_fn(|d| c[d] + rng.random_range(-0.05..0.05));
            xyz.push(p);
            labels.push(o as u32 + 1);
            ctr.push(vote(&p, &c, &mut rng));
            for t in &kps {
                kp.push(vote(&p, t, &mut rng));
            }
        }
    }
    for _ in 0..N_BG {
        let p: [f32; 3] = std::array::from_fn(|d| rng.random_range(-0.5..0.5) + [0.0, 0.0, 1.0][d]);
        xyz.push(p);
        labels.push(0);
        ctr.push(std::array::from_fn(|_| rng.random_range(-1.0..1.0)));
        for _ in 0..N_KPS {
            kp.push(std::array::from_fn(|_| rng.random_range(-1.0..1.0)));
        }
    }
    let radius = (1..=N_OBJ as u32).map(|c| (c, 0.087)).collect();
    Frame { xyz, labels, ctr, kp, model, radius }
}

/// Votes and fits every object; returns the number of poses.
fn pose_stage(f: &Frame, cfg: &VoteConfig, ransac: bool) -> usize {
    let input = VoteInput {
        xyz: &f.xyz,
        labels: &f.labels,
        ctr_offsets: &f.ctr,
        kp_offsets: &f.kp,
        n_kps: N_KPS,
        class_radius: &f.radius,
    };
    let votes = hough_vote::vote_instances(&input, cfg).unwrap();
    votes
        .iter()
        .filter(|v| {
            let mut scene = v.keypoints.clone();
            scene.push(v.center);
            let model = &f.model[v.class_id as usize - 1];
            if ransac {
                let m: Vec<_> = model.iter().map(dks_geom::v3).collect();
                let s: Vec<_> = scene.iter().map(dks_geom::v3).collect();
                pose_fit::fit_rigid_ransac(&m, &s, None, &pose_fit::RansacConfig::default()).is_ok()
            } else {
                pose_fit::fit_rigid_f32(model, &scene, None).is_ok()
            }
        })
        .count()
}

fn bench(c: &mut Criterion) {
    let f = frame();
    let fast = VoteConfig::default();
    assert_eq!(pose_stage(&f, &fast, false), N_OBJ);
    let mut g = c.benchmark_group("pose_stage_12800pts_5obj_9votes");
    g.sample_size(20);
    g.bench_function("fast", |b| b.iter(|| pose_stage(&f, &fast, false)));
    let filt = VoteConfig { center_filter: Some(0.8), ..fast };
    g.bench_function("fast_centre_filter", |b| b.iter(|| pose_stage(&f, &filt, false)));
    let multi = VoteConfig { max_instances: 4, ..fast };
    g.bench_function("fast_up_to_4_instances", |b| b.iter(|| pose_stage(&f, &multi, false)));
    g.bench_function("fast_ransac_fit", |b| b.iter(|| pose_stage(&f, &fast, true)));
    g.finish();

    // One blurring (FFB6D) MeanShift over one object's 2,048 keypoint-0 votes.
    let votes: Vec<[f32; 3]> =
        (0..PER_OBJ).map(|i| std::array::from_fn(|d| f.xyz[i][d] - f.kp[i * N_KPS][d])).collect();
    let mut g = c.benchmark_group("meanshift_2048_votes");
    g.sample_size(10);
    let ffb6d = MeanShiftConfig::ffb6d();
    g.bench_function("ffb6d_blurring", |b| b.iter(|| hough_vote::meanshift(&votes, &ffb6d)));
    let fast_ms = MeanShiftConfig::default();
    g.bench_function("fast", |b| b.iter(|| hough_vote::meanshift(&votes, &fast_ms)));
    g.finish();

    // CPU time (all threads) per frame of the fast path: independent of how busy the
    // machine is, unlike criterion's wall time.
    if let Some(t0) = cpu_seconds() {
        let frames = 200;
        let w0 = Instant::now();
        for _ in 0..frames {
            std::hint::black_box(pose_stage(&f, &fast, false));
        }
        let wall = w0.elapsed().as_secs_f64();
        if let Some(t1) = cpu_seconds() {
            println!(
                "fast_path_cpu_time: {:.3} ms CPU per frame (all threads; {frames} frames; wall {:.3} ms per frame)",
                (t1 - t0) * 1e3 / frames as f64,
                wall * 1e3 / frames as f64
            );
        }
    }

    // The whole FFB6D-semantics pose stage, once (seconds per frame).
    if std::env::var_os("DKSPOSE_SKIP_FFB6D_FRAME").is_none() {
        let ffb6d_cfg = VoteConfig::ffb6d();
        let t0 = Instant::now();
        let n = pose_stage(&f, &ffb6d_cfg, false);
        println!(
            "ffb6d_path_one_frame: {:.3} s for {n} poses (blurring MeanShift + centre filter, 1 run)",
            t0.elapsed().as_secs_f64()
        );
    }
}

/// User + system CPU seconds of this process (all threads) from `/proc/self/stat`,
/// assuming the usual 100 clock ticks per second (`getconf CLK_TCK`).
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14, 15.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

criterion_group!(benches, bench);
criterion_main!(benches);
