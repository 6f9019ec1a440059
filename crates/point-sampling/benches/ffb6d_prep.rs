//! FFB6D's whole test-time preprocessing of one real 480×640 YCB-Video frame
//! (`../shared/data/ycbv/data/0000/000001-{color,depth}.png`) at paper config: from
//! decoded images to 12,800 points with normalSpeed normals and the full RandLA-Net +
//! fusion index pyramid; plus file reading/decoding separately and the main stages.
//!
//! Run: `CARGO_TARGET_DIR=… cargo bench -p point-sampling -- --warm-up-time 1 --measurement-time 5`

#![allow(clippy::unwrap_used, clippy::expect_used)] // benchmark set-up on fixed files

use std::path::{Path, PathBuf};

use criterion::{criterion_group, criterion_main, Criterion};
use dks_geom::{DepthMap, Intrinsics, Rgb8};
use point_sampling::ffb6d::{prepare_ffb6d, Ffb6dConfig};
use point_sampling::{backproject_depth, IndexPyramid};

fn frame_dir() -> PathBuf {
    let d = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/ycbv/data/0000");
    assert!(
        d.is_dir(),
        "YCB-Video frames missing at {} (../shared next to the workspace)",
        d.display()
    );
    d
}

/// Reads and decodes the colour and depth PNGs (depth in m, YCB `factor_depth` 10000).
fn read_frame(dir: &Path) -> (Rgb8, DepthMap) {
    let c = image::open(dir.join("000001-color.png")).unwrap().to_rgb8();
    let (w, h) = (c.width() as usize, c.height() as usize);
    let rgb = Rgb8 { width: w, height: h, data: c.into_raw() };
    let d = image::open(dir.join("000001-depth.png")).unwrap().to_luma16();
    let depth = DepthMap {
        width: d.width() as usize,
        height: d.height() as usize,
        data: d.into_raw().into_iter().map(|v| v as f32 / 10000.0).collect(),
    };
    (rgb, depth)
}

fn intrinsics() -> Intrinsics {
    Intrinsics { fx: 1066.778, fy: 1067.487, cx: 312.9869, cy: 241.3109, width: 640, height: 480 }
}

fn bench(c: &mut Criterion) {
    let dir = frame_dir();
    let (rgb, depth) = read_frame(&dir);
    let k = intrinsics();
    let cfg = Ffb6dConfig::default();
    c.bench_function("ycbv_read_decode_color_depth_png", |b| b.iter(|| read_frame(&dir)));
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
        b.iter(|| point_sampling::normal_map_ffb6d(&depth, &k, &cfg.normals).unwrap())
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
