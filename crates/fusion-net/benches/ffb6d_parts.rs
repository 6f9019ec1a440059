//! Parts of FFB6D at paper widths, timed as the PyTorch cases of
//! `../shared/docs/candle-notes.md` §1 (2 threads, this CPU), f32, CPU, B = 1:
//!
//! * image branch (ResNet34 stem + stages + PSP + up stages, [`ImageBranch`]): eval
//!   forward at 480×640 and 240×320; train step (train-mode forward, mean loss,
//!   backward, our Adam) at 120×160 and 240×320 — PyTorch's figures are SGD (120×160)
//!   and AdamW (240×320);
//! * one RandLA-Net dilated-residual block (`rndla_ds_stages.2` widths: d_in 128,
//!   d_out 128, K = 16, [`PointBlock`]): eval forward and train step on 12,000
//!   points, train step on 2,048 points.
//!
//! `cargo bench -p fusion-net --bench ffb6d_parts` (about 5 min on 2 cores). The full
//! network at `paper` is too slow for criterion: `cargo run --release -p fusion-net
//! --example net_profile -- step paper 3 1`.

use std::time::Duration;

use candle_core::{DType, Device, Tensor};
use criterion::{criterion_group, criterion_main, Criterion, SamplingMode};
use fusion_net::ffb6d::parts::{ImageBranch, PartTrainer, PointBlock, PointBlockInputs};
use fusion_net::ffb6d::Ffb6dConfig;

fn rgb(h: usize, w: usize) -> Tensor {
    // a smooth 0..255 pattern (values do not change the op count)
    let v: Vec<f32> = (0..3 * h * w).map(|i| ((i * 37) % 256) as f32).collect();
    Tensor::from_vec(v, (1, 3, h, w), &Device::Cpu).expect("rgb")
}

fn bench(c: &mut Criterion) {
    fusion_net::ffb6d::prof::prefer_inline_elementwise();
    let dev = Device::Cpu;
    let ib = ImageBranch::new(&Ffb6dConfig::paper(22), 0, DType::F32, &dev).expect("branch");
    let mut g = c.benchmark_group("ffb6d_parts");
    g.sample_size(10)
        .sampling_mode(SamplingMode::Flat)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(5));
    for (h, w) in [(480, 640), (240, 320)] {
        let x = rgb(h, w);
        g.bench_function(format!("image_{h}x{w}_eval_forward"), |b| {
            b.iter(|| ib.forward(&x, false).expect("forward"))
        });
    }
    for (h, w) in [(120, 160), (240, 320)] {
        let x = rgb(h, w);
        let mut tr = PartTrainer::new(ib.vars().to_vec(), 1e-4).expect("trainer");
        g.bench_function(format!("image_{h}x{w}_train_step_adam"), |b| {
            b.iter(|| tr.step(|| ib.forward(&x, true)).expect("step"))
        });
    }
    drop(ib);
    let pb = PointBlock::new(2, 128, 128, 0, DType::F32, &dev).expect("block");
    for (n, fwd) in [(12_000, true), (12_000, false), (2_048, false)] {
        let inp = PointBlockInputs::random(1, n, 16, 128, 1, DType::F32, &dev).expect("inputs");
        if fwd {
            g.bench_function(format!("point_block_{n}_eval_forward"), |b| {
                b.iter(|| pb.forward(&inp, false).expect("forward"))
            });
        } else {
            let mut tr = PartTrainer::new(pb.vars().to_vec(), 1e-4).expect("trainer");
            g.bench_function(format!("point_block_{n}_train_step_adam"), |b| {
                b.iter(|| tr.step(|| pb.forward(&inp, true)).expect("step"))
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
