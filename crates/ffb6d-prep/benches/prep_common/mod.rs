//! The cases of the `ffb6d_prep` benches (shared by `ffb6d_prep`, on the system
//! allocator, and `ffb6d_prep_mimalloc`, on mimalloc; not a bench itself).

use criterion::Criterion;
use ffb6d_prep::IndexPyramid;
use ffb6d_prep::{prepare_ffb6d, Ffb6dConfig};
use point_sampling::backproject_depth;

#[path = "../../examples/common/mod.rs"]
mod frame;

/// Registers the cases; `tag` is appended to the whole-frame cases' names
/// (`""` or `"_mimalloc"`), `stages`: also the file reading and the main stages.
pub fn bench(c: &mut Criterion, tag: &str, stages: bool) {
    // The figures depend on the CPU class: say which kernels ran (DKSPOSE_SIMD caps it).
    eprintln!(
        "simd: {} (this CPU: {})",
        ffb6d_prep::simd::active(),
        ffb6d_prep::simd::SimdLevel::detected()
    );
    let (rgb, depth) = frame::read_frame();
    let k = frame::intrinsics();
    let cfg = Ffb6dConfig::default();
    if stages {
        c.bench_function("ycbv_read_decode_color_depth_png", |b| b.iter(frame::read_frame));
    }
    c.bench_function(&format!("ffb6d_prep_480x640_12800pts_full_pyramid{tag}"), |b| {
        b.iter(|| prepare_ffb6d(&depth, &rgb, &k, &cfg, 7).unwrap())
    });
    // The same on one thread: its CPU cost, which other processes on the machine
    // disturb less than the two-thread wall time (a shared 2-core VM spreads the
    // latter over ±15 %).
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    c.bench_function(&format!("ffb6d_prep_480x640_12800pts_full_pyramid_1thread{tag}"), |b| {
        b.iter(|| one.install(|| prepare_ffb6d(&depth, &rgb, &k, &cfg, 7).unwrap()))
    });
    if !stages {
        return;
    }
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
