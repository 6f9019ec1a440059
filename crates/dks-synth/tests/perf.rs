//! Render-speed measurement (ignored by default; run with
//! `cargo test --release -p dks-synth --test perf -- --ignored --nocapture`).
//! Set `DKS_SYNTH_PREVIEW=dir` to also write preview PNGs there.

use std::time::Instant;

use dks_synth::scene::{
    render_view, sample_layout, sample_view, ycbv_intrinsics, SceneLayout, ViewSample,
};
use dks_synth::{builtin_objects, SynthConfig};
use dks_synth::{render, render_full_masks, RenderInstance, RenderOptions};
use rgbd_io::ObjectModel;

#[allow(clippy::unwrap_used)] // a measurement workload: failing loudly is right
#[path = "../benches/common/ycb_workload.rs"]
mod ycb_workload;

/// The layout's objects (no distractors) as seen from `vs`, instance ids 1..=n.
fn object_instances<'a>(
    models: &'a [ObjectModel],
    lay: &SceneLayout,
    vs: &ViewSample,
) -> Vec<RenderInstance<'a>> {
    lay.objects
        .iter()
        .enumerate()
        .map(|(i, o)| RenderInstance {
            mesh: &models[o.model_index].mesh,
            pose: vs.world_to_cam.compose(&o.model_to_world),
            instance_id: i as u16 + 1,
        })
        .collect()
}

#[test]
#[ignore]
fn render_speed() {
    let models: Vec<_> = builtin_objects().iter().map(|o| o.to_object_model()).collect();
    for scale in [0.25, 1.0] {
        let k = ycbv_intrinsics().scaled(scale);
        let cfg = SynthConfig {
            width: k.width,
            height: k.height,
            k,
            objects_per_scene: (6, 6),
            ..Default::default()
        };
        let n = 20;
        let layouts: Vec<_> = (0..n).map(|s| sample_layout(&cfg, &models, s)).collect();
        let t0 = Instant::now();
        let mut instances = 0;
        let mut frames = Vec::new();
        for (s, lay) in layouts.iter().enumerate() {
            let f = render_view(&cfg, &models, lay, s as u32, 0);
            instances += f.gt.len();
            if s < 2 {
                frames.push(f);
            }
        }
        let dt = t0.elapsed().as_secs_f64() / n as f64;
        println!(
            "{}x{}: {:.2} ms per frame (render + full masks + GT, {:.1} objects avg, 1 thread)",
            k.width,
            k.height,
            dt * 1e3,
            instances as f64 / n as f64
        );
        // Breakdown: plain render (with table) vs full masks, same instances.
        let (mut t_render, mut t_masks, mut t_table) = (0.0, 0.0, 0.0);
        for (s, lay) in layouts.iter().enumerate() {
            let vs = sample_view(&cfg, lay, s as u32, 0);
            let insts = object_instances(&models, lay, &vs);
            let opts = RenderOptions { light: vs.light, ..Default::default() };
            let gp = dks_synth::raster::GroundPlane::checker(
                vs.world_to_cam,
                3.0,
                [200, 180, 160],
                [90, 80, 70],
                0.05,
                0.2,
                0.01,
                3,
            );
            let t = Instant::now();
            let table = render(&k, &[], &RenderOptions { background: Some(gp), ..opts });
            t_table += t.elapsed().as_secs_f64();
            assert!(table.depth.data[0] > 0.0);
            let t = Instant::now();
            let out = render(&k, &insts, &opts);
            t_render += t.elapsed().as_secs_f64();
            let t = Instant::now();
            let masks = render_full_masks(&k, &insts, &opts);
            t_masks += t.elapsed().as_secs_f64();
            assert_eq!(masks.len(), insts.len());
            assert!(out.instance.iter().any(|&i| i != 0));
        }
        println!(
            "  objects-only render {:.2} ms, full masks {:.2} ms, table-only render {:.2} ms",
            t_render / n as f64 * 1e3,
            t_masks / n as f64 * 1e3,
            t_table / n as f64 * 1e3
        );
        if let Ok(dir) = std::env::var("DKS_SYNTH_PREVIEW") {
            for (i, f) in frames.iter().enumerate() {
                let p = std::path::Path::new(&dir).join(format!("preview_{}_{i}.png", k.width));
                rgbd_io::write_rgb_png(&p, &f.rgb).unwrap();
            }
        }
    }
}

/// Breakdown of the YCB throughput bench (ignored; `--ignored --nocapture`): physics
/// per scene, render per view (supersample 1 and 2), BOP writing per frame.
#[test]
#[ignore]
fn ycb_breakdown() {
    // the throughput bench's own workload (models and config)
    let defaults = SynthConfig::default();
    let models = ycb_workload::ycb_models();
    let cfg = ycb_workload::ycb_config(defaults.n_scenes, defaults.views_per_scene);
    let k = cfg.k;
    let t = Instant::now();
    let lay = sample_layout(&cfg, &models, 0);
    println!(
        "physics layout: {:.1} ms ({} objects)",
        t.elapsed().as_secs_f64() * 1e3,
        lay.objects.len()
    );
    {
        let vs = sample_view(&cfg, &lay, 0, 0);
        let insts = object_instances(&models, &lay, &vs);
        let opts = RenderOptions { cull_backfaces: false, ..Default::default() };
        let t = Instant::now();
        let out = render(&k, &insts, &opts);
        let t1 = t.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        let m = render_full_masks(&k, &insts, &opts);
        assert_eq!(m.len(), insts.len());
        let t2 = t.elapsed().as_secs_f64() * 1e3;
        println!(
            "objects-only render {t1:.1} ms, full masks {t2:.1} ms ({} px drawn)",
            out.instance.iter().filter(|&&i| i > 0).count()
        );
    }
    for ss in [1, 2] {
        let c = SynthConfig { supersample: ss, ..cfg.clone() };
        let t = Instant::now();
        let f = render_view(&c, &models, &lay, 0, 0);
        println!("render_view ss={ss}: {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
        let dir = std::env::temp_dir().join(format!("dks-perf-{}-{ss}", std::process::id()));
        let mut w = rgbd_io::BopSceneWriter::create(&dir.join("io"), 0, c.depth_scale).unwrap();
        let t = Instant::now();
        w.write_frame(0, &f.rgb, &f.depth, &c.k, &f.gt).unwrap();
        w.finish().unwrap();
        println!(
            "write frame (WritePolicy::default, fsync): {:.1} ms",
            t.elapsed().as_secs_f64() * 1e3
        );
        let mut w = rgbd_io::BopSceneWriter::create_with(
            &dir.join("fast"),
            0,
            c.depth_scale,
            rgbd_io::WritePolicy::fast(),
        )
        .unwrap();
        let t = Instant::now();
        w.write_frame(0, &f.rgb, &f.depth, &c.k, &f.gt).unwrap();
        let t_img = t.elapsed().as_secs_f64() * 1e3;
        w.finish().unwrap();
        println!(
            "write frame (WritePolicy::fast): images {t_img:.1} ms, + JSON {:.1} ms",
            t.elapsed().as_secs_f64() * 1e3
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
