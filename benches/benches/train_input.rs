//! The training input pipeline of the full FFB6D network at paper size (640×480,
//! 12,800 points, k = 16), per frame, on the real YCB-Video frame 0000/000001 of
//! ../shared (timing only; nothing is trained on it): FFB6D's preprocessing with the
//! training targets, and the same after FFB6D's synthetic-frame augmentation with a
//! real background pasted in (frame 000002), which is what a `data_syn` frame costs.
//! A training step takes a batch of these from a worker thread, so the input keeps up
//! while batch × this time stays below the network step time.
//!
//! Run: `cargo bench -p dkspose-benches --bench train_input`.

#![allow(clippy::unwrap_used)] // benchmark set-up on the shared frames

use criterion::{criterion_group, criterion_main, Criterion};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rgbd_io::RgbdDataset;

fn bench_train_input(c: &mut Criterion) {
    let root = dkspose_shared::require("data/ycbv");
    let ds = rgbd_io::YcbDataset::open(&root).unwrap();
    let objects = dkspose::ObjectSet::from_ycb(&ds, &root.join("keypoints")).unwrap();
    let id = |f: u32| rgbd_io::FrameId { split: "data".into(), scene: 0, image: f };
    let frame = ds.load_frame(&id(1)).unwrap();
    let bg = ds.load_frame(&id(2)).unwrap();
    let bg_mask = dkspose_app::augment::object_mask(&bg);
    let mut g = c.benchmark_group("train_input");
    g.sample_size(10);
    let mut seed = 0u64;
    g.bench_function("ffb6d_paper/prepare", |b| {
        b.iter(|| {
            seed += 1;
            dkspose_app::train_ffb6d::frame_sample(&frame, &objects, 12_800, 16, seed).unwrap()
        })
    });
    g.bench_function("ffb6d_paper/synthetic_augment_and_prepare", |b| {
        b.iter(|| {
            seed += 1;
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut f = frame.clone();
            dkspose_app::augment::color_jitter(&mut f.rgb, &mut rng);
            dkspose_app::augment::ffb6d_synthetic(&mut f, Some((&bg, bg_mask.as_ref())), &mut rng);
            dkspose_app::train_ffb6d::frame_sample(&f, &objects, 12_800, 16, seed).unwrap()
        })
    });
    g.finish();
}

criterion_group!(benches, bench_train_input);
criterion_main!(benches);
