//! Profilers of FFB6D's preprocessing on the real YCB-Video frame 0000/000001, one
//! subcommand each:
//!
//! - `stages [iterations]` (default 100): per-stage timing, wall time and process CPU
//!   time (user + system, from `/proc/self/stat`, which other processes sharing the
//!   cores disturb less than wall time); `min` is the fastest single iteration's wall
//!   time. `TILING=1`: also a sweep of the k-NN strategies and tilings; `VOXEL=1`: a
//!   sweep of the voxel-grid searches.
//! - `knn [mode] [iterations] [per_cell] [sub|tile] [margin]`: runs one search of the
//!   pyramid repeatedly (for `perf record`); modes: self16, r2p, grid3200, grid800,
//!   grid200, p2r3200, p2r800 (the default; voxel index), self16ring, self16window,
//!   self16tiled, ring3200, ring800 (projected index), r2porg, scatter3200, scatter800
//!   (organised stride-2 grid: r2p_up_nei_idx2 and the pixel → point scatters), pyramid
//!   (the whole `IndexPyramid::build`), prepare (the whole `prepare_ffb6d`), calib.
//! - `repeat [N]` (default 3): the whole preprocessing `N` times and nothing else, a
//!   fixed workload for instruction counting (`valgrind --tool=cachegrind`,
//!   `RAYON_NUM_THREADS=1`), which the shared machine's timing noise does not disturb.
//! - `min [N]` (default 200): minimum, 10th percentile and median wall time of the
//!   whole preprocessing over `N` runs, for A/B comparisons of builds on a shared
//!   machine (the minimum is the least disturbed by other load).
//!
//! Every subcommand runs on mimalloc, the global allocator of the `dkspose` binary (the
//! former system-allocator variant of `min` is gone). These are profilers; the timing
//! of record is the criterion bench (`cargo bench -p ffb6d-prep --bench ffb6d_prep`).
//!
//! Run: `cargo run --release -p ffb6d-prep --example prep_profile -- <subcommand> [args]`

#![allow(clippy::unwrap_used, clippy::expect_used)] // profiling tool on fixed files

mod common;

use std::time::Instant;

use ffb6d_prep::{prepare_ffb6d, Ffb6dConfig};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const USAGE: &str = "usage: prep_profile <subcommand> [args]
subcommands:
  stages [iterations]    per-stage wall and CPU time (TILING=1, VOXEL=1: also sweeps)
  knn [mode] [iterations] [per_cell] [sub|tile] [margin]
                         one search of the pyramid, repeatedly (for perf record)
  repeat [N]             the whole preprocessing N times (for instruction counts)
  min [N]                min / p10 / median wall time of N whole-frame runs";

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let rest = args.get(1..).unwrap_or_default();
    match args.first().map(String::as_str) {
        Some("stages") => stages(rest),
        Some("knn") => knn(rest),
        Some("repeat") => repeat(rest),
        Some("min") => min(rest),
        Some("-h" | "--help" | "help") => println!("{USAGE}"),
        Some(other) => usage_error(&format!("unknown subcommand {other:?}")),
        None => usage_error("missing subcommand"),
    }
}

/// Prints `msg` and the subcommands to stderr and exits with status 2.
fn usage_error(msg: &str) -> ! {
    eprintln!("profile: {msg}\n{USAGE}");
    std::process::exit(2)
}

/// Process CPU time (user + system) in seconds; Linux only (clock ticks of 1/100 s).
fn cpu_s() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = s.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    // Fields after the command: state is index 0, utime index 11, stime index 12.
    let t = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (t(11) + t(12)) / 100.0
}

/// Times `iters` calls of `f` after one warm-up call and prints the mean wall and CPU
/// time per call and the fastest call's wall time.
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

/// `stages [iterations]`: the whole preprocessing, its stages and the pyramid's main
/// searches, each timed with [`time`].
fn stages(args: &[String]) {
    use ffb6d_prep::grid_knn::{
        knn_rows, knn_rows_ring, knn_rows_tiled, knn_self_rows, knn_self_rows_ring,
    };
    use ffb6d_prep::normalspeed::{depth_to_mm_ffb6d, normals_at_mm};
    use ffb6d_prep::{IndexPyramid, ProjectedIndex, Projection};
    use point_sampling::valid_pixels;

    let iters: usize = args.first().and_then(|a| a.parse().ok()).unwrap_or(100);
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

/// `knn [mode] [iterations] [per_cell] [sub|tile] [margin]`: one search of the pyramid,
/// `iterations` times; prints the mean wall and CPU time per iteration.
fn knn(args: &[String]) {
    use ffb6d_prep::voxel_knn::{knn_rows_voxel, knn_self_rows_voxel, nn_of_grid, VoxelIndex};

    let which = args.first().cloned().unwrap_or_else(|| "p2r800".into());
    let iters: usize = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(100);
    let per_cell: f64 = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(4.0);
    let sub: usize = args.get(3).and_then(|a| a.parse().ok()).unwrap_or(2);
    let margin: usize = args.get(4).and_then(|a| a.parse().ok()).unwrap_or(1);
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
    let t = Instant::now();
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

/// `repeat [N]`: the whole preprocessing of the frame `N` times (seeds 7, 8, …).
fn repeat(args: &[String]) {
    let n: usize = args.first().and_then(|a| a.parse().ok()).unwrap_or(3);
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

/// `min [N]`: times `N` whole-frame preprocessings (seeds 7, 8, …) and prints their
/// min, 10th percentile and median (ms).
fn min(args: &[String]) {
    let n: usize = args.first().and_then(|a| a.parse().ok()).unwrap_or(200);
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
