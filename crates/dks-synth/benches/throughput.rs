//! Throughput of the BOP generator: frames per second at 640×480 (YCB-Video camera)
//! with 6 textured YCB meshes per scene (the real textured models from
//! ../shared/data/ycbv/models), colour supersampled 2×, physics-settled clutter,
//! writing included (RGB, depth, 6 + 6 mask PNGs, JSON), rayon over scenes.
//!
//! `CARGO_TARGET_DIR=... cargo bench -p dks-synth --bench throughput`
//! One iteration writes 4 scenes × 2 views = 8 frames into a fresh directory; the
//! reported throughput is in frames (elements) per second.

#![allow(clippy::unwrap_used)] // a benchmark: failing loudly is the right behaviour

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use dks_synth::scene::{generate_dataset, SynthConfig};

#[path = "common/ycb_workload.rs"]
mod ycb_workload;
use ycb_workload::{ycb_config, ycb_models};

fn bench(c: &mut Criterion) {
    let models = ycb_models();
    let cfg = ycb_config(4, 2);
    let base = std::env::temp_dir().join(format!("dks-synth-bench-{}", std::process::id()));
    let mut run = 0u64;
    let mut g = c.benchmark_group("bop_generation_640x480_6_ycb_objects");
    g.sample_size(10);
    g.throughput(Throughput::Elements((cfg.n_scenes * cfg.views_per_scene) as u64));
    g.bench_function("frames", |b| {
        b.iter(|| {
            run += 1;
            let dir = base.join(format!("run{run}"));
            let cfg = SynthConfig { seed: run, ..cfg.clone() };
            let st = generate_dataset(&cfg, &models, &dir, &|_, _| {}).unwrap();
            assert_eq!(st.frames_written, 8);
            let _ = std::fs::remove_dir_all(&dir);
        })
    });
    g.finish();
    let _ = std::fs::remove_dir_all(&base);
}

criterion_group!(benches, bench);
criterion_main!(benches);
