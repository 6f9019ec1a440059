//! Runs FFB6D's whole preprocessing of the real YCB-Video frame 0000/000001 `N` times
//! (default 3) and nothing else: a fixed workload for instruction counting
//! (`valgrind --tool=cachegrind`, `RAYON_NUM_THREADS=1`), which the shared machine's
//! timing noise does not disturb.
//!
//! Run: `cargo run --release -p point-sampling --example prep_repeat [N]`

#![allow(clippy::unwrap_used, clippy::expect_used)] // fixed workload on fixed files

mod common;

use ffb6d_prep::{prepare_ffb6d, Ffb6dConfig};

fn main() {
    let n: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(3);
    let (rgb, depth) = common::read_frame();
    let k = common::intrinsics();
    let cfg = Ffb6dConfig::default();
    let mut total = 0usize;
    for i in 0..n {
        let inp = prepare_ffb6d(&depth, &rgb, &k, &cfg, 7 + i as u64).unwrap();
        total += inp.len() + inp.pyramid.ds.len();
    }
    println!("{n} frames prepared ({total})");
}
