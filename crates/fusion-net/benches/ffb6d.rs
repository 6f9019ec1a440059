//! FFB6D forward (eval) and one training step (train-mode forward, DKS weights, loss,
//! backward, Adam) at the `tiny` preset (B = 2, 120×160, 1,536 points, f32, CPU), on
//! random well-formed inputs.
//!
//! `cargo bench -p fusion-net --bench ffb6d`. The `paper` preset (480×640, 12,800
//! points) takes tens of seconds per step on CPU; time it with
//! `cargo run --release -p fusion-net --example net_profile -- step paper`.

use candle_core::{DType, Device};
use criterion::{criterion_group, criterion_main, Criterion};
use fusion_net::ffb6d::synthetic::random_sample;
use fusion_net::ffb6d::train::{Ffb6dBatch, Ffb6dTrainConfig, Ffb6dTrainer};
use fusion_net::ffb6d::{Ffb6d, Ffb6dConfig, WeightSource, TINY_IMAGE, TINY_POINTS};

fn bench(c: &mut Criterion) {
    // candle's spinning element-wise pool off (see `prof::prefer_inline_elementwise`);
    // run with CANDLE_NUM_THREADS=2 to measure with it.
    fusion_net::ffb6d::prof::prefer_inline_elementwise();
    let cfg = Ffb6dConfig::tiny(22);
    let (h, w) = TINY_IMAGE;
    let samples: Vec<_> =
        (0..2).map(|i| random_sample(&cfg, h, w, TINY_POINTS, i).expect("sample")).collect();
    let batch = Ffb6dBatch::from_samples(&samples, &cfg).expect("batch");
    let net =
        Ffb6d::new(&cfg, &WeightSource::Random { seed: 0 }, DType::F32, &Device::Cpu).expect("net");
    let mut tr = Ffb6dTrainer::new(net, Ffb6dTrainConfig::ffb6d(10_000)).expect("trainer");
    let mut g = c.benchmark_group("ffb6d_tiny_b2");
    g.sample_size(10);
    g.bench_function("forward_eval", |b| {
        b.iter(|| tr.net().forward(&batch.inputs, false, false).expect("forward"))
    });
    g.bench_function("train_step", |b| b.iter(|| tr.step(&batch).expect("step")));
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
