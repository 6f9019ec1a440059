//! Per-stage wall time of the BOP generator on the throughput bench's workload
//! (640×480 YCB-Video camera, the 6 textured YCB meshes of ../shared/data/ycbv,
//! physics drop into a bin, 2× edge supersampling, fast PNG writing), one thread.
//!
//! `CARGO_TARGET_DIR=... cargo run --profile dev -p dks-synth --example stage_profile -- [SCENES] [VIEWS]`
//!
//! Prints ms per frame for: physics layout (amortised over the views of a scene),
//! rendering (`render_view`: rasterization, shading, supersampling, full masks and
//! GT), and writing (`BopSceneWriter::write_frame`: PNG encoding + file writes +
//! JSON flushes).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a measurement tool

use std::path::PathBuf;

use dks_synth::scene::{closed_models, render_view_with, sample_layout, SynthConfig};
use rgbd_io::BopSceneWriter;

#[path = "../benches/common/ycb_workload.rs"]
mod ycb_workload;
use ycb_workload::{ycb_config, ycb_models};

fn main() {
    let mut argv: Vec<String> = std::env::args().skip(1).collect();
    // `--write DIR`: generate the dataset with `generate_dataset` into DIR instead
    // (for comparing outputs of two builds byte for byte).
    let write_to = argv.iter().position(|a| a == "--write").map(|i| {
        let d = argv.get(i + 1).cloned().expect("--write needs a directory");
        argv.drain(i..i + 2);
        PathBuf::from(d)
    });
    let args: Vec<usize> = argv.iter().map(|a| a.parse().unwrap()).collect();
    let scenes = args.first().copied().unwrap_or(8);
    let views = args.get(1).copied().unwrap_or(2);
    dks_synth::stage_timer::enable();
    let models = ycb_models();
    for m in &models {
        let t = dks_synth::stage_timer::now();
        let closed = dks_synth::raster::is_closed_outward(&m.mesh);
        println!("obj {}: closed and outward: {closed} ({:.1} ms)", m.obj_id, t.elapsed_s() * 1e3);
    }
    let cfg = SynthConfig { seed: 1, ..ycb_config(scenes, views) };
    if let Some(out) = write_to {
        let st = dks_synth::generate_dataset(&cfg, &models, &out, &|_, _| {}).unwrap();
        println!("{st:?} → {}", out.display());
        return;
    }
    let dir = std::env::temp_dir().join(format!("dks-synth-profile-{}", std::process::id()));
    let closed = closed_models(&models);
    let (mut t_phys, mut t_render, mut t_write) = (0.0, 0.0, 0.0);
    let mut frames = 0usize;
    for s in 0..scenes as u32 {
        let t = dks_synth::stage_timer::now();
        let layout = sample_layout(&cfg, &models, s);
        t_phys += t.elapsed_s();
        let mut w =
            BopSceneWriter::create_with(&dir, s, cfg.depth_scale, cfg.write_policy).unwrap();
        for v in 0..views as u32 {
            let t = dks_synth::stage_timer::now();
            let f = render_view_with(&cfg, &models, &closed, &layout, s, v);
            t_render += t.elapsed_s();
            let t = dks_synth::stage_timer::now();
            w.write_frame(v, &f.rgb, &f.depth, &cfg.k, &f.gt).unwrap();
            t_write += t.elapsed_s();
            frames += 1;
        }
        let t = dks_synth::stage_timer::now();
        w.finish().unwrap();
        t_write += t.elapsed_s();
    }
    let _ = std::fs::remove_dir_all(&dir);
    let ms = |x: f64| 1e3 * x / frames as f64;
    println!("{frames} frames ({scenes} scenes × {views} views), ms per frame, 1 thread (thread CPU time):");
    println!("  physics layout  {:8.2}", ms(t_phys));
    println!("  render_view     {:8.2}", ms(t_render));
    println!("  write_frame     {:8.2}", ms(t_write));
    println!("  total           {:8.2}", ms(t_phys + t_render + t_write));
    println!("render_view stages (ms per frame):");
    for (name, t) in dks_synth::stage_timer::STAGES.iter().zip(dks_synth::stage_timer::take()) {
        println!("  {name:24} {:8.2}", ms(t));
    }
}
