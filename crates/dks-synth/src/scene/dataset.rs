//! The dataset writer: parallel, deterministic, resumable generation of BOP scenes,
//! and the dataset-level files.

use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

use rayon::prelude::*;
use rgbd_io::{BopSceneWriter, CameraJson, ObjectModel};

use super::layout::sample_layout;
use super::render::{closed_models, render_view_with};
use super::{GenStats, SynthConfig, SynthFrame};
use crate::SynthError;

// Doc links only.
#[cfg(doc)]
use rgbd_io::WritePolicy;

/// Generates `cfg.n_scenes × cfg.views_per_scene` frames into
/// `out_split_dir/{scene:06}` (BOP layout, scene ids 0.., image ids 0..), rayon-parallel
/// over scenes and over the views of each scene. Deterministic for a seed; resumable: frames the scene writer already
/// has are skipped. Files go through [`BopSceneWriter`] with `cfg.write_policy`:
/// every image is complete or absent when the process dies (temporary file +
/// rename); the scene JSON files are rewritten (fsynced) every
/// [`WritePolicy::json_flush_every`] frames and at the end of each scene, so an
/// interrupted run loses at most that many frames per scene in flight (they are
/// rendered again on resume). `progress(done, total)` is called after each frame
/// (from worker threads).
pub fn generate_dataset(
    cfg: &SynthConfig,
    models: &[ObjectModel],
    out_split_dir: &Path,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<GenStats, SynthError> {
    cfg.validate()?;
    if models.is_empty() {
        return Err(SynthError::NoModels);
    }
    let total = cfg.n_scenes * cfg.views_per_scene;
    let done = AtomicUsize::new(0);
    let closed = closed_models(models);
    let per_scene: Vec<Result<GenStats, SynthError>> = (0..cfg.n_scenes)
        .into_par_iter()
        .map(|s| {
            let scene = s as u32;
            let mut writer = BopSceneWriter::create_with(
                out_split_dir,
                scene,
                cfg.depth_scale,
                cfg.write_policy,
            )?;
            let recorded = recorded_instances(writer.dir())?;
            let mut stats = GenStats::default();
            let mut todo = Vec::new();
            for view in 0..cfg.views_per_scene as u32 {
                let complete = writer.has_frame(view)
                    && recorded
                        .get(&view)
                        .is_some_and(|&n| frame_files_exist(writer.dir(), view, n));
                if complete {
                    stats.frames_skipped += 1;
                    progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
                } else {
                    todo.push(view);
                }
            }
            if !todo.is_empty() {
                let layout = sample_layout(cfg, models, scene);
                // Views are rendered in parallel too (a view depends only on the
                // layout, the scene and its own index, so the files do not depend on
                // the order); they are written in view order, a few at a time so that
                // only that many frames are held in memory.
                for chunk in todo.chunks(2 * rayon::current_num_threads().max(1)) {
                    let frames: Vec<SynthFrame> = chunk
                        .par_iter()
                        .map(|&view| render_view_with(cfg, models, &closed, &layout, scene, view))
                        .collect();
                    for (&view, frame) in chunk.iter().zip(frames) {
                        writer.write_frame(view, &frame.rgb, &frame.depth, &cfg.k, &frame.gt)?;
                        stats.frames_written += 1;
                        stats.instances_written += frame.gt.len();
                        progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
                    }
                }
            }
            if writer.pending_frames() > 0 {
                writer.finish()?;
            }
            Ok(stats)
        })
        .collect();
    let mut stats = GenStats::default();
    for r in per_scene {
        let s = r?;
        stats.frames_written += s.frames_written;
        stats.frames_skipped += s.frames_skipped;
        stats.instances_written += s.instances_written;
    }
    Ok(stats)
}

/// Number of GT instances per image recorded in `scene_dir/scene_gt.json` (empty
/// when the file does not exist yet).
fn recorded_instances(
    scene_dir: &Path,
) -> Result<std::collections::BTreeMap<u32, usize>, SynthError> {
    let p = scene_dir.join("scene_gt.json");
    if !p.is_file() {
        return Ok(Default::default());
    }
    Ok(rgbd_io::read_scene_gt(&p)?.into_iter().map(|(k, v)| (k, v.len())).collect())
}

/// True when every image file of frame `im` with `n` instances is on disk (the writer
/// writes each file atomically, so existing files are complete).
fn frame_files_exist(scene_dir: &Path, im: u32, n: usize) -> bool {
    let stem = format!("{im:06}");
    scene_dir.join("rgb").join(format!("{stem}.png")).is_file()
        && scene_dir.join("depth").join(format!("{stem}.png")).is_file()
        && (0..n).all(|i| {
            ["mask", "mask_visib"]
                .iter()
                .all(|d| scene_dir.join(d).join(format!("{stem}_{i:06}.png")).is_file())
        })
}

/// Writes the dataset-level files: `root/camera.json` (intrinsics and depth_scale)
/// and `root/models/` (`obj_%06d.ply` in mm + `models_info.json`).
pub fn write_dataset_root(
    root: &Path,
    cfg: &SynthConfig,
    models: &[ObjectModel],
) -> Result<(), SynthError> {
    cfg.validate()?;
    let cam = CameraJson { intrinsics: cfg.k, depth_scale: cfg.depth_scale };
    rgbd_io::write_camera_json(&root.join("camera.json"), &cam)?;
    crate::objects::write_models_dir(&root.join("models"), models)?;
    Ok(())
}
