//! Per-stage timing of FFB6D's preprocessing on the real YCB-Video frame 0000/000001:
//! wall time and process CPU time (user + system, from `/proc/self/stat`), which is
//! less sensitive than wall time to other processes sharing the cores.
//!
//! Run: `cargo run --release -p point-sampling --example ffb6d_timing [iterations]`
//! (`TILING=1`: also a sweep of the k-NN strategies and tilings; `min` is the fastest
//! single iteration's wall time).

#![allow(clippy::unwrap_used, clippy::expect_used)] // timing tool on fixed files

mod common;
use std::time::Instant;

use ffb6d_prep::grid_knn::{
    knn_rows, knn_rows_ring, knn_rows_tiled, knn_self_rows, knn_self_rows_ring,
};
use ffb6d_prep::normalspeed::{depth_to_mm_ffb6d, normals_at_mm};
use ffb6d_prep::{prepare_ffb6d, Ffb6dConfig};
use ffb6d_prep::{IndexPyramid, ProjectedIndex, Projection};
use point_sampling::valid_pixels;

/// Process CPU time (user + system) in seconds; Linux only (clock ticks of 1/100 s).
fn cpu_s() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = s.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    // Fields after the command: state is index 0, utime index 11, stime index 12.
    let t = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (t(11) + t(12)) / 100.0
}

fn time<T>(name: &str, iters: usize, mut f: impl FnMut() -> T) {
    let _ = f();
    let (w0, c0) = (Instant::now(), cpu_s());
    let mut best = f64::INFINITY;
    for _ in 0..iters {
        let t = Instant::now();
        std::hint::black_box(f());
        best = best.min(t.elapsed().as_secs_f64() * 1e3);
    }
    let wall = w0.elapsed().as_secs_f64() * 1e3 / iters as f64;
    let cpu = (cpu_s() - c0) * 1e3 / iters as f64;
    println!("{name:<44} wall {wall:8.3} ms (min {best:7.3})   cpu {cpu:8.3} ms");
}

fn main() {
    let iters: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(100);
    let read = common::read_frame;
    let (rgb, depth) = read();
    let k = common::intrinsics();
    let cfg = Ffb6dConfig::default();
    println!("threads: {}, iterations: {iters}", rayon::current_num_threads());
    time("read + decode color/depth PNG", iters.div_ceil(4), read);
    time("prepare_ffb6d (whole, 12,800 pts)", iters, || {
        prepare_ffb6d(&depth, &rgb, &k, &cfg, 7).unwrap()
    });
    let inp = prepare_ffb6d(&depth, &rgb, &k, &cfg, 7).unwrap();
    time("  valid pixels", iters, || valid_pixels(&depth, f32::INFINITY));
    time("  depth → mm", iters, || depth_to_mm_ffb6d(&depth));
    let mm = depth_to_mm_ffb6d(&depth);
    time("  normals at 12,800 pixels", iters, || {
        normals_at_mm(&mm, 640, 480, k.fx as f32, k.fy as f32, &cfg.normals, &inp.choose).unwrap()
    });
    let map = point_sampling::backproject_depth(&depth, &k).unwrap();
    time("  index pyramid", iters, || {
        IndexPyramid::build(&inp.xyz, &map, 640, 480, &k, &cfg.pyramid).unwrap()
    });
    // Its main searches.
    let proj = Projection::from_intrinsics(&k);
    let grid = |s: usize| -> Vec<[f32; 3]> {
        let (gh, gw) = (480 / s, 640 / s);
        (0..gh * gw).map(|g| map[(g / gw) * s * 640 + (g % gw) * s]).collect()
    };
    let (g2, g4) = (grid(2), grid(4));
    let lv = |n: usize| ProjectedIndex::new(&inp.xyz[..n], proj, 3.0).unwrap();
    let (l0, l1, l2) = (lv(12_800), lv(3_200), lv(800));
    let gi4 = ProjectedIndex::new(&g4, proj, 4.0).unwrap();
    time("    bin 12,800 points", iters, || lv(12_800));
    time("    bin stride-2 grid (76,800)", iters, || ProjectedIndex::new(&g2, proj, 4.0).unwrap());
    time("    cld_nei_idx0: 12,800 × 16-NN self", iters, || knn_self_rows(&l0, 16));
    time("    cld_interp_idx0: 12,800 × 1-NN in 3,200", iters, || knn_rows(&l1, &inp.xyz, 1));
    time("    r2p_ds_nei_idx0: 3,200 × 16-NN in stride-4", iters, || {
        knn_rows(&gi4, &inp.xyz[..3200], 16)
    });
    time("    p2r_ds_nei_idx0: 19,200 × 1-NN in 3,200", iters, || knn_rows(&l1, &g4, 1));
    time("    p2r_up_nei_idx2: 76,800 × 1-NN in 3,200", iters, || knn_rows(&l1, &g2, 1));
    time("    p2r_up_nei_idx1: 76,800 × 1-NN in 800", iters, || knn_rows(&l2, &g2, 1));
    // What the pyramid now runs for the pixel → point 1-NN (p2r_ds0 and p2r_ds1 are
    // read off the stride-2 results of the same level).
    {
        use ffb6d_prep::voxel_knn::{nn_of_grid, VoxelIndex};
        let vx = |n: usize| VoxelIndex::new(&inp.xyz[..n], 2.0).unwrap();
        time("    voxel-bin 3,200 points", iters, || vx(3200));
        let (v1, v2) = (vx(3200), vx(800));
        time("    nn_of_grid: stride-2 (76,800) in 3,200", iters, || {
            nn_of_grid(&v1, &g2, 320, 240)
        });
        time("    nn_of_grid: stride-2 (76,800) in 800", iters, || nn_of_grid(&v2, &g2, 320, 240));
        time("    nn_of_grid: stride-4 (19,200) in 3,200", iters, || {
            nn_of_grid(&v1, &g4, 160, 120)
        });
    }
    // What the pyramid runs since the organised-grid searches (`ffb6d_prep::organized`).
    {
        use ffb6d_prep::organized::OrganizedGrid;
        let og2 = OrganizedGrid::new(&g2, 320, 240, 2, proj).unwrap();
        let og4 = OrganizedGrid::new(&g4, 160, 120, 4, proj).unwrap();
        time("    organise stride-2 grid (76,800)", iters, || {
            OrganizedGrid::new(&g2, 320, 240, 2, proj).unwrap().size()
        });
        time("    r2p_ds_nei_idx0 organised: 3,200 × 16-NN s4", iters, || {
            og4.knn_rows(&inp.xyz[..3200], 16).unwrap()
        });
        time("    r2p_up_nei_idx2 organised: 3,200 × 16-NN s2", iters, || {
            og2.knn_rows(&inp.xyz[..3200], 16).unwrap()
        });
        time("    r2p_up_nei_idx2 ring: 3,200 × 16-NN s2", iters, || {
            knn_rows(&ProjectedIndex::new(&g2, proj, 4.0).unwrap(), &inp.xyz[..3200], 16)
        });
        // Scatter window as in the pyramid: 1.5 × the mean point spacing.
        let area = (g2.iter().filter(|p| **p != [0.0; 3]).count() * 4) as f64;
        time("    p2r scatter: stride-2 (76,800) in 3,200", iters, || {
            og2.nn_of_points(&inp.xyz[..3200], &l1, 1.5 * (area / 3200.0).sqrt())
        });
        time("    p2r scatter: stride-2 (76,800) in 800", iters, || {
            og2.nn_of_points(&inp.xyz[..800], &l2, 1.5 * (area / 800.0).sqrt())
        });
    }
    // Voxel-grid sweep (`VOXEL=1`).
    if std::env::var_os("VOXEL").is_some() {
        use ffb6d_prep::voxel_knn::{knn_rows_voxel, knn_self_rows_voxel, VoxelIndex};
        let g8 = grid(8);
        for per_cell in [1.0, 2.0, 4.0, 8.0] {
            let vx = |p: &[[f32; 3]]| VoxelIndex::new(p, per_cell).unwrap();
            let (v0, v1, v2, v3) =
                (vx(&inp.xyz), vx(&inp.xyz[..3200]), vx(&inp.xyz[..800]), vx(&inp.xyz[..200]));
            let (vg2, vg4) = (vx(&g2), vx(&g4));
            println!("voxel per_cell {per_cell}");
            time("    bin 12,800", iters, || vx(&inp.xyz));
            time("    bin stride-2", iters, || vx(&g2));
            for sub in [1, 2, 3] {
                println!("  sub {sub}");
                time("    16-NN self in 12,800", iters, || knn_self_rows_voxel(&v0, 16, sub));
                time("    16-NN of 3,200 in stride-4", iters, || {
                    knn_rows_voxel(&vg4, &inp.xyz[..3200], 16, sub)
                });
                time("    16-NN of 3,200 in stride-2", iters, || {
                    knn_rows_voxel(&vg2, &inp.xyz[..3200], 16, sub)
                });
                time("    1-NN of 12,800 in 3,200", iters, || {
                    knn_rows_voxel(&v1, &inp.xyz, 1, sub)
                });
                time("    1-NN of stride-2 in 3,200", iters, || knn_rows_voxel(&v1, &g2, 1, sub));
                time("    1-NN of stride-2 in 800", iters, || knn_rows_voxel(&v2, &g2, 1, sub));
                time("    1-NN of stride-4 in 200", iters, || knn_rows_voxel(&v3, &g4, 1, sub));
                time("    1-NN of stride-8 in 800", iters, || knn_rows_voxel(&v2, &g8, 1, sub));
            }
        }
    }
    // Tiling sweep (`TILING=1`): the result does not depend on it, the speed does.
    if std::env::var_os("TILING").is_some() {
        for per_cell in [1.0, 2.0, 3.0] {
            let lv = |n: usize| ProjectedIndex::new(&inp.xyz[..n], proj, per_cell).unwrap();
            let (l0, l1, l2) = (lv(12_800), lv(3_200), lv(800));
            let gi4 = ProjectedIndex::new(&g4, proj, per_cell + 1.0).unwrap();
            println!("per_cell {per_cell} (grid {}), ring search", per_cell + 1.0);
            time("    16-NN self in 12,800", iters, || knn_self_rows_ring(&l0, 16));
            time("    16-NN of 3,200 in stride-4", iters, || {
                knn_rows_ring(&gi4, &inp.xyz[..3200], 16)
            });
            time("    1-NN of 12,800 in 3,200", iters, || knn_rows_ring(&l1, &inp.xyz, 1));
            time("    1-NN of stride-2 in 3,200", iters, || knn_rows_ring(&l1, &g2, 1));
            time("    1-NN of stride-2 in 800", iters, || knn_rows_ring(&l2, &g2, 1));
            for (tile, margin) in [(1, 1), (2, 1), (2, 2), (3, 2)] {
                println!(
                    "per_cell {per_cell} (grid {}), tile {tile}, margin {margin}",
                    per_cell + 1.0
                );
                time("    16-NN self in 12,800", iters, || {
                    knn_rows_tiled(&l0, &[], true, 16, tile, margin)
                });
                time("    16-NN of 3,200 in stride-4", iters, || {
                    knn_rows_tiled(&gi4, &inp.xyz[..3200], false, 16, tile, margin)
                });
                if margin < 3 {
                    time("    1-NN of 12,800 in 3,200", iters, || {
                        knn_rows_tiled(&l1, &inp.xyz, false, 1, tile, margin)
                    });
                    time("    1-NN of stride-2 in 3,200", iters, || {
                        knn_rows_tiled(&l1, &g2, false, 1, tile, margin)
                    });
                    time("    1-NN of stride-2 in 800", iters, || {
                        knn_rows_tiled(&l2, &g2, false, 1, tile, margin)
                    });
                }
            }
        }
    }
}
