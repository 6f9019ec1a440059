//! Profiling helper: runs one search of FFB6D's pyramid on the real YCB-Video frame
//! repeatedly (for `perf record`). `cargo run --release -p point-sampling --example
//! knn_prof -- <mode> [iterations] [per_cell] [sub|tile] [margin]`; modes: self16, r2p,
//! grid3200, grid800, grid200, p2r3200, p2r800 (voxel index), self16ring, self16window,
//! self16tiled,
//! ring3200, ring800 (projected index), r2porg, scatter3200, scatter800 (organised
//! stride-2 grid: r2p_up_nei_idx2 and the pixel → point scatters), pyramid (the whole `IndexPyramid::build`), prepare
//! (the whole `prepare_ffb6d`), calib.

#![allow(clippy::unwrap_used, clippy::expect_used)] // profiling tool on fixed files

mod common;

use ffb6d_prep::voxel_knn::{knn_rows_voxel, knn_self_rows_voxel, nn_of_grid, VoxelIndex};
use ffb6d_prep::{prepare_ffb6d, Ffb6dConfig};

/// Process CPU time (user + system, s) from `/proc/self/stat` (Linux, 1/100 s ticks).
fn cpu_s() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = s.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    let t = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (t(11) + t(12)) / 100.0
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let which = args.get(1).cloned().unwrap_or_else(|| "p2r800".into());
    let iters: usize = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(100);
    let per_cell: f64 = args.get(3).and_then(|a| a.parse().ok()).unwrap_or(4.0);
    let sub: usize = args.get(4).and_then(|a| a.parse().ok()).unwrap_or(2);
    let margin: usize = args.get(5).and_then(|a| a.parse().ok()).unwrap_or(1);
    let (rgb, depth) = common::read_frame();
    let k = common::intrinsics();
    let inp = prepare_ffb6d(&depth, &rgb, &k, &Ffb6dConfig::default(), 7).unwrap();
    let map = point_sampling::backproject_depth(&depth, &k).unwrap();
    let grid = |s: usize| -> Vec<[f32; 3]> {
        let (gh, gw) = (480 / s, 640 / s);
        (0..gh * gw).map(|g| map[(g / gw) * s * 640 + (g % gw) * s]).collect()
    };
    let g2 = grid(2);
    let proj = ffb6d_prep::Projection::from_intrinsics(&k);
    // Valid full-resolution area of the stride-2 grid (px²), for the scatter window.
    let valid_area = (g2.iter().filter(|p| **p != [0.0; 3]).count() * 4) as f64;
    // The projected index of `pts` (built inside each timed call, like the other indices).
    let projected = |pts: &[[f32; 3]], per_cell: f64| {
        ffb6d_prep::ProjectedIndex::new(pts, ffb6d_prep::Projection::from_intrinsics(&k), per_cell)
            .unwrap()
    };
    let t = std::time::Instant::now();
    let c0 = cpu_s();
    let mut sum = 0u64;
    for _ in 0..iters {
        let r = match which.as_str() {
            "self16" => knn_self_rows_voxel(&VoxelIndex::new(&inp.xyz, per_cell).unwrap(), 16, sub),
            "r2p" => {
                knn_rows_voxel(&VoxelIndex::new(&g2, per_cell).unwrap(), &inp.xyz[..3200], 16, sub)
            }
            "grid3200" => {
                nn_of_grid(&VoxelIndex::new(&inp.xyz[..3200], per_cell).unwrap(), &g2, 320, 240)
            }
            "grid800" => {
                nn_of_grid(&VoxelIndex::new(&inp.xyz[..800], per_cell).unwrap(), &g2, 320, 240)
            }
            "grid200" => {
                nn_of_grid(&VoxelIndex::new(&inp.xyz[..200], per_cell).unwrap(), &grid(4), 160, 120)
            }
            "calib" => {
                // 76,800 queries × 10 candidate distances, the work floor of a p2r search.
                let mut best = vec![0u32; g2.len()];
                for (q, b) in g2.iter().zip(best.iter_mut()) {
                    let mut m = (f64::INFINITY, 0u32);
                    for (j, p) in inp.xyz[..10].iter().enumerate() {
                        let d = ffb6d_prep::grid_knn::dist2_f64(p, q);
                        if d < m.0 {
                            m = (d, j as u32);
                        }
                    }
                    *b = m.1;
                }
                best
            }
            "prepare" => {
                prepare_ffb6d(&depth, &rgb, &k, &Ffb6dConfig::default(), 7).unwrap().choose
            }
            "pyramid" => {
                let p = ffb6d_prep::IndexPyramid::build(
                    &inp.xyz,
                    &map,
                    640,
                    480,
                    &k,
                    &ffb6d_prep::PyramidConfig::default(),
                )
                .unwrap();
                p.ds[0].p2r_idx.clone()
            }
            "self16window" => {
                ffb6d_prep::grid_knn::knn_self_rows_window(&projected(&inp.xyz, per_cell), 16)
            }
            "self16ring" => {
                ffb6d_prep::grid_knn::knn_self_rows_ring(&projected(&inp.xyz, per_cell), 16)
            }
            "self16tiled" => ffb6d_prep::grid_knn::knn_rows_tiled(
                &projected(&inp.xyz, per_cell),
                &[],
                true,
                16,
                sub,
                margin,
            ),
            // The organised-grid searches of the pyramid (`ffb6d_prep::organized`),
            // the grid wrapped inside the timed call as in the pyramid.
            "r2porg" => ffb6d_prep::organized::OrganizedGrid::new(&g2, 320, 240, 2, proj)
                .unwrap()
                .knn_rows(&inp.xyz[..3200], 16)
                .unwrap(),
            "scatter3200" | "scatter800" => {
                let n = if which == "scatter800" { 800 } else { 3200 };
                let og = ffb6d_prep::organized::OrganizedGrid::new(&g2, 320, 240, 2, proj).unwrap();
                let w = 1.5 * (valid_area / n as f64).sqrt();
                og.nn_of_points(&inp.xyz[..n], &projected(&inp.xyz[..n], 3.0), w)
            }
            "ring3200" => ffb6d_prep::grid_knn::knn_rows(&projected(&inp.xyz[..3200], 3.0), &g2, 1),
            "ring800" => ffb6d_prep::grid_knn::knn_rows(&projected(&inp.xyz[..800], 3.0), &g2, 1),
            "p2r3200" => {
                knn_rows_voxel(&VoxelIndex::new(&inp.xyz[..3200], per_cell).unwrap(), &g2, 1, sub)
            }
            _ => knn_rows_voxel(&VoxelIndex::new(&inp.xyz[..800], per_cell).unwrap(), &g2, 1, sub),
        };
        sum += r[r.len() / 2] as u64;
    }
    println!(
        "{which}: wall {:.3} ms/iter, cpu {:.3} ms/iter ({sum})",
        t.elapsed().as_secs_f64() * 1e3 / iters as f64,
        (cpu_s() - c0) * 1e3 / iters as f64
    );
}
