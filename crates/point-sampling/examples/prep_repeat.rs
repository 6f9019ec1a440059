//! Runs FFB6D's whole preprocessing of the real YCB-Video frame 0000/000001 `N` times
//! (default 3) and nothing else: a fixed workload for instruction counting
//! (`valgrind --tool=cachegrind`, `RAYON_NUM_THREADS=1`), which the shared machine's
//! timing noise does not disturb.
//!
//! Run: `cargo run --release -p point-sampling --example prep_repeat [N]`

#![allow(clippy::unwrap_used, clippy::expect_used)] // fixed workload on fixed files

use std::path::PathBuf;

use dks_geom::{DepthMap, Intrinsics, Rgb8};
use point_sampling::ffb6d::{prepare_ffb6d, Ffb6dConfig};

fn main() {
    let n: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(3);
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/ycbv/data/0000");
    assert!(dir.is_dir(), "YCB-Video frames missing at {}", dir.display());
    let c = image::open(dir.join("000001-color.png")).unwrap().to_rgb8();
    let rgb = Rgb8 { width: c.width() as usize, height: c.height() as usize, data: c.into_raw() };
    let d = image::open(dir.join("000001-depth.png")).unwrap().to_luma16();
    let depth = DepthMap {
        width: d.width() as usize,
        height: d.height() as usize,
        data: d.into_raw().into_iter().map(|v| v as f32 / 10000.0).collect(),
    };
    let k = Intrinsics {
        fx: 1066.778,
        fy: 1067.487,
        cx: 312.9869,
        cy: 241.3109,
        width: 640,
        height: 480,
    };
    let cfg = Ffb6dConfig::default();
    let mut total = 0usize;
    for i in 0..n {
        let inp = prepare_ffb6d(&depth, &rgb, &k, &cfg, 7 + i as u64).unwrap();
        total += inp.len() + inp.pyramid.ds.len();
    }
    println!("{n} frames prepared ({total})");
}
