//! FFB6D's whole test-time preprocessing of one real 480×640 YCB-Video frame
//! (`../shared/data/ycbv/data/0000/000001-{color,depth}.png`) at paper config: from
//! decoded images to 12,800 points with normalSpeed normals and the full RandLA-Net +
//! fusion index pyramid, at two threads and at one; plus file reading/decoding
//! separately and the main stages. The timing of record for the preprocessing.
//!
//! On mimalloc, the global allocator of the `dkspose` binary. With glibc's malloc, the
//! two-thread preprocessing spends about a fifth of its time re-faulting pages that the
//! rayon workers' arenas hand back to the kernel between frames (docs/results.md, "Why
//! the binary uses mimalloc").
//!
//! Run: `cargo bench -p ffb6d-prep --bench ffb6d_prep -- --warm-up-time 1 --measurement-time 5`

#![allow(clippy::unwrap_used, clippy::expect_used)] // benchmark set-up on fixed files

use criterion::{criterion_group, criterion_main, Criterion};
use ffb6d_prep::IndexPyramid;
use ffb6d_prep::{prepare_ffb6d, Ffb6dConfig};
use point_sampling::backproject_depth;

#[path = "../examples/common/mod.rs"]
mod frame;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn bench(c: &mut Criterion) {
    // The figures depend on the CPU class: say which kernels ran (DKSPOSE_SIMD caps it).
    eprintln!(
        "simd: {} (this CPU: {})",
        ffb6d_prep::simd::active(),
        ffb6d_prep::simd::SimdLevel::detected()
    );
    let (rgb, depth) = frame::read_frame();
    let k = frame::intrinsics();
    let cfg = Ffb6dConfig::default();
    c.bench_function("ycbv_read_decode_color_depth_png", |b| b.iter(frame::read_frame));
    c.bench_function("ffb6d_prep_480x640_12800pts_full_pyramid", |b| {
        b.iter(|| prepare_ffb6d(&depth, &rgb, &k, &cfg, 7).unwrap())
    });
    // The same on one thread: its CPU cost, which other processes on the machine
    // disturb less than the two-thread wall time (a shared 2-core VM spreads the
    // latter over ±15 %).
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    c.bench_function("ffb6d_prep_480x640_12800pts_full_pyramid_1thread", |b| {
        b.iter(|| one.install(|| prepare_ffb6d(&depth, &rgb, &k, &cfg, 7).unwrap()))
    });
    // Stages, for profiling.
    c.bench_function("stage_normal_map_full", |b| {
        b.iter(|| ffb6d_prep::normal_map_ffb6d(&depth, &k, &cfg.normals).unwrap())
    });
    let inp = prepare_ffb6d(&depth, &rgb, &k, &cfg, 7).unwrap();
    let map = backproject_depth(&depth, &k).unwrap();
    c.bench_function("stage_backproject_full", |b| {
        b.iter(|| backproject_depth(&depth, &k).unwrap())
    });
    c.bench_function("stage_index_pyramid", |b| {
        b.iter(|| IndexPyramid::build(&inp.xyz, &map, 640, 480, &k, &cfg.pyramid).unwrap())
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
