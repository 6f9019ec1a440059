//! Throughput of the BOP generator: frames per second at 640×480 (YCB-Video camera)
//! with 6 textured YCB meshes per scene (the real textured models from
//! ../shared/data/ycbv/models), colour supersampled 2×, physics-settled clutter,
//! writing included (RGB, depth, 6 + 6 mask PNGs, JSON), rayon over scenes.
//!
//! `CARGO_TARGET_DIR=... cargo bench -p dks-synth --bench throughput`
//! One iteration writes 4 scenes × 2 views = 8 frames into a fresh directory; the
//! reported throughput is in frames (elements) per second.

#![allow(clippy::unwrap_used)] // a benchmark: failing loudly is the right behaviour

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use dks_synth::scene::{generate_dataset, ycbv_intrinsics, SynthConfig};
use dks_synth::DropConfig;
use rgbd_io::{ModelInfo, ObjectModel};

fn ycb_models() -> Vec<ObjectModel> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/ycbv/models");
    assert!(root.is_dir(), "shared YCB models missing at {}", root.display());
    let names = [
        "003_cracker_box",
        "004_sugar_box",
        "005_tomato_soup_can",
        "006_mustard_bottle",
        "009_gelatin_box",
        "010_potted_meat_can",
    ];
    names
        .iter()
        .enumerate()
        .map(|(i, n)| {
            let mesh = rgbd_io::obj::read_obj(&root.join(n).join("textured.obj"), 1.0).unwrap();
            let (lo, hi) = mesh.bbox();
            let info = ModelInfo {
                diameter: 0.0,
                min: lo.map(f64::from),
                size: [0, 1, 2].map(|k| (hi[k] - lo[k]) as f64),
                symmetries_discrete: vec![],
                symmetries_continuous: vec![],
            };
            ObjectModel { obj_id: i as u32 + 1, mesh, info }
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let models = ycb_models();
    let k = ycbv_intrinsics();
    let cfg = SynthConfig {
        width: k.width,
        height: k.height,
        k,
        n_scenes: 4,
        views_per_scene: 2,
        objects_per_scene: (6, 6),
        cam_distance: (0.7, 1.0),
        physics: Some(DropConfig {
            bin_wall_height_m: 0.1,
            half_extent_m: 0.15,
            ..Default::default()
        }),
        ..Default::default()
    };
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
