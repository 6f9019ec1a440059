//! The timing loop of `prep_min` and `prep_min_mimalloc`, which differ only in their
//! global allocator (not an example itself).

use std::time::Instant;

use ffb6d_prep::{prepare_ffb6d, Ffb6dConfig};

#[path = "../common/mod.rs"]
mod common;

/// Times `N` (the first argument, default 200) whole-frame preprocessings of the real
/// frame and prints their min, 10th percentile and median (ms).
pub fn run() {
    let n: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(200);
    let (rgb, depth) = common::read_frame();
    let k = common::intrinsics();
    let cfg = Ffb6dConfig::default();
    let mut t: Vec<f64> = (0..n.max(1))
        .map(|i| {
            let s = Instant::now();
            std::hint::black_box(prepare_ffb6d(&depth, &rgb, &k, &cfg, 7 + i as u64).unwrap());
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    println!(
        "threads {} runs {}: min {:.3} ms, p10 {:.3} ms, median {:.3} ms",
        rayon::current_num_threads(),
        t.len(),
        t[0],
        t[t.len() / 10],
        t[t.len() / 2]
    );
}
