//! Rendering one view of a scene with its BOP ground truth (poses, visible and full
//! masks, boxes, pixel counts).

use dks_geom::{Mask, Rgb8};
use rand::Rng;
use rgbd_io::{GtEntry, GtInfo, ObjectModel};

use super::rng::{rng_for, uniform, TAG_BACKGROUND, TAG_VIEW};
use super::view::sample_view;
use super::{PlacedObject, SceneLayout, SynthConfig, SynthFrame, TablePattern};
use crate::raster::{self, Backdrop, GroundPlane, PlaneTexture, RenderInstance, RenderOptions};
use crate::sensor::SensorConfig;

/// Renders view `view` of a scene with its ground truth.
///
/// GT per object (bop_toolkit conventions): `px_count_all` counts the full
/// silhouette on a 3W×3H canvas (truncated parts included), `bbox_obj` is its
/// unclipped box; the visible mask is where the object wins the z-buffer;
/// `px_count_valid` = in-image silhouette pixels with depth > 0; `visib_fract` =
/// visible / all (0 if all = 0); both boxes are `[-1; 4]` when nothing is visible.
///
/// Back faces are culled for the models where [`raster::is_closed_outward`] holds
/// (exact there, see [`RenderOptions::cull_instances`]); that test is run here for
/// every model, so when rendering many views use [`render_view_with`] with the flags
/// computed once ([`closed_models`]).
pub fn render_view(
    cfg: &SynthConfig,
    models: &[ObjectModel],
    layout: &SceneLayout,
    scene: u32,
    view: u32,
) -> SynthFrame {
    render_view_with(cfg, models, &closed_models(models), layout, scene, view)
}

/// Per model: is back-face culling exact for its mesh ([`raster::is_closed_outward`])?
pub fn closed_models(models: &[ObjectModel]) -> Vec<bool> {
    models.iter().map(|m| raster::is_closed_outward(&m.mesh)).collect()
}

/// [`render_view`] with the per-model culling flags given (`closed[i]` for
/// `models[i]`, as [`closed_models`] computes them; missing entries = no culling).
/// Identical output to [`render_view`] when `closed` is [`closed_models`]`(models)`.
pub fn render_view_with(
    cfg: &SynthConfig,
    models: &[ObjectModel],
    closed: &[bool],
    layout: &SceneLayout,
    scene: u32,
    view: u32,
) -> SynthFrame {
    let vs = sample_view(cfg, layout, scene, view);
    let t = &layout.table;
    let texture = match t.image.and_then(|i| cfg.table_images.0.get(i)) {
        Some(img) => PlaneTexture::Image { image: img, tile_m: t.tile_m },
        None => {
            let (color_a, color_b, cell_m) = (t.color_a, t.color_b, t.cell_m);
            match t.pattern {
                TablePattern::Checker => PlaneTexture::Checker { color_a, color_b, cell_m },
                TablePattern::Plain => PlaneTexture::Checker { color_a, color_b: color_a, cell_m },
                TablePattern::Noise => {
                    PlaneTexture::Noise { color_a, color_b, cell_m, seed: t.noise_seed ^ 0x7e57 }
                }
                TablePattern::Grain { angle } => PlaneTexture::Stripes {
                    color_a,
                    color_b,
                    period_m: cell_m,
                    angle,
                    seed: t.noise_seed ^ 0x9a17,
                },
            }
        }
    };
    let placed: Vec<(&PlacedObject, &ObjectModel)> =
        layout.objects.iter().filter_map(|p| models.get(p.model_index).map(|m| (p, m))).collect();
    // Culling flags in instance order: objects, then distractors (small meshes,
    // tested here).
    let cull: Vec<bool> = placed
        .iter()
        .map(|(p, _)| closed.get(p.model_index).copied().unwrap_or(false))
        .chain(layout.distractors.iter().map(|d| raster::is_closed_outward(&d.mesh)))
        .collect();
    let opts = RenderOptions {
        // Arbitrary (scanned, possibly open) meshes: let the z-buffer resolve
        // back faces instead of culling them, except where that is exact.
        cull_backfaces: false,
        cull_instances: &cull,
        light: vs.light,
        point_light: vs.point_light,
        supersample: cfg.supersample,
        background: Some(GroundPlane {
            world_to_cam: vs.world_to_cam,
            max_depth: cfg.plane_max_depth_m,
            texture,
            noise_amp: t.noise_amp,
            noise_cell_m: t.noise_cell_m,
            noise_seed: t.noise_seed,
        }),
        backdrop: Backdrop::Noise {
            color_a: t.color_a,
            color_b: t.color_b,
            cell_px: 40.0,
            seed: t.noise_seed ^ 0xA5A5,
        },
        ..Default::default()
    };
    // Objects get ids 1..=n, distractors the ids after them (no masks, no GT).
    let instances: Vec<RenderInstance> = placed
        .iter()
        .map(|(p, m)| (&m.mesh, &p.model_to_world))
        .chain(layout.distractors.iter().map(|d| (d.mesh.as_ref(), &d.model_to_world)))
        .enumerate()
        .map(|(i, (mesh, m2w))| RenderInstance {
            mesh,
            pose: vs.world_to_cam.compose(m2w),
            instance_id: (i + 1) as u16,
        })
        .collect();
    let (mut out, full) =
        raster::render_with_full_masks_of(&cfg.k, &instances, placed.len(), &opts);
    if !cfg.backgrounds.0.is_empty() {
        let mut brng = rng_for(cfg.seed, TAG_BACKGROUND, scene as u64, view as u64);
        paste_background(&mut out.rgb, &out.instance, &cfg.backgrounds, &mut brng);
    }
    // Sensor effects first, so px_count_valid sees the final depth.
    let c0 = crate::stage_timer::now();
    let mut srng = rng_for(cfg.seed, TAG_VIEW, scene as u64, view as u64 ^ (1 << 62));
    let sensor = SensorConfig {
        depth_noise_std_m: cfg.sensor.depth_noise_std_m + cfg.depth_noise_std_m,
        ..cfg.sensor
    };
    crate::sensor::apply_depth(&sensor, &mut out.depth, cfg.k.fx, &mut srng);
    crate::sensor::apply_rgb(&sensor, &mut out.rgb, &mut srng);
    crate::stage_timer::add(11, c0);
    let c0 = crate::stage_timer::now();
    let (w, h) = (cfg.k.width, cfg.k.height);
    // One pass over the id image: every object's visible mask, pixel count and box
    // (objects have ids 1..=placed.len()); boxes are BOP-style `[x, y, w, h]` with
    // `w = x_max − x_min` (no +1, as bop_toolkit's `calc_2d_bbox`).
    let n_obj = placed.len();
    let mut visib: Vec<Mask> = (0..n_obj).map(|_| Mask::new(w, h)).collect();
    let mut vis_count = vec![0u64; n_obj];
    let mut vis_box = vec![[usize::MAX, usize::MAX, 0, 0]; n_obj];
    for (y, row) in out.instance.chunks_exact(w.max(1)).enumerate() {
        for (x, &id) in row.iter().enumerate() {
            let Some(o) = (id as usize).checked_sub(1).filter(|&o| o < n_obj) else { continue };
            visib[o].data[y * w + x] = true;
            vis_count[o] += 1;
            let b = &mut vis_box[o];
            *b = [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)];
        }
    }
    let gt = full
        .into_iter()
        .zip(&placed)
        .zip(instances.iter().zip(visib))
        .enumerate()
        .map(|(o, ((fm, (p, _)), (inst, visib)))| {
            let n_visib = vis_count[o];
            // Full-mask pixels with depth, over the full mask's in-image box only.
            let n_valid = match fm.bbox {
                Some([bx, by, bw, bh]) => {
                    let x0 = (bx.max(0) as usize).min(w);
                    let x1 = ((bx as i64 + bw as i64 + 1).clamp(0, w as i64)) as usize;
                    let y0 = (by.max(0) as usize).min(h);
                    let y1 = ((by as i64 + bh as i64 + 1).clamp(0, h as i64)) as usize;
                    (y0..y1)
                        .map(|y| {
                            let r = y * w + x0..y * w + x1.max(x0);
                            fm.mask.data[r.clone()]
                                .iter()
                                .zip(&out.depth.data[r])
                                .filter(|(m, z)| **m && **z > 0.0)
                                .count() as u64
                        })
                        .sum()
                }
                None => 0,
            };
            let none = [-1; 4];
            let [x0, y0, x1, y1] = vis_box[o];
            let info = GtInfo {
                bbox_obj: if n_visib > 0 { fm.bbox.unwrap_or(none) } else { none },
                bbox_visib: if n_visib > 0 {
                    [x0 as i32, y0 as i32, (x1 - x0) as i32, (y1 - y0) as i32]
                } else {
                    none
                },
                px_count_all: fm.px_count_all,
                px_count_valid: n_valid,
                px_count_visib: n_visib,
                visib_fract: if fm.px_count_all > 0 {
                    n_visib as f64 / fm.px_count_all as f64
                } else {
                    0.0
                },
            };
            (GtEntry { obj_id: p.obj_id, pose: inst.pose }, info, visib, fm.mask)
        })
        .collect();
    crate::stage_timer::add(10, c0);
    SynthFrame { rgb: out.rgb, depth: out.depth, gt }
}

/// Replaces the pixels of `rgb` whose `instance` id is 0 (nothing but table and
/// backdrop) by a random image of `images` (see [`SynthConfig::backgrounds`]), sampled
/// bilinearly at pixel centres. `instance` is row-major, one id per pixel of `rgb`.
pub(crate) fn paste_background(
    rgb: &mut Rgb8,
    instance: &[u16],
    images: &super::ImageList,
    rng: &mut rand_chacha::ChaCha8Rng,
) {
    let Some(img) = images.0.get(rng.random_range(0..images.0.len().max(1))) else { return };
    let (w, h) = (rgb.width, rgb.height);
    if img.width == 0 || img.height == 0 || instance.len() != w * h {
        return;
    }
    // Frame pixel (x, y) ↦ image point (x0 + x·step, y0 + y·step): the frame covers a
    // random window of the image, 1/zoom of the largest window of the frame's shape.
    let cover = (img.width as f64 / w as f64).min(img.height as f64 / h as f64);
    let step = cover / uniform(rng, (1.0, 1.5));
    let x0 = uniform(rng, (0.0, (img.width as f64 - w as f64 * step).max(0.0)));
    let y0 = uniform(rng, (0.0, (img.height as f64 - h as f64 * step).max(0.0)));
    let flip = rng.random_bool(0.5);
    let (iw, ih) = (img.width, img.height);
    let px = |x: usize, y: usize, c: usize| img.data[(y * iw + x) * 3 + c] as f64;
    for y in 0..h {
        let fy = (y0 + (y as f64 + 0.5) * step - 0.5).clamp(0.0, (ih - 1) as f64);
        let (ya, ay) = (fy.floor() as usize, fy - fy.floor());
        let yb = (ya + 1).min(ih - 1);
        for x in 0..w {
            if instance[y * w + x] != 0 {
                continue;
            }
            let xs = if flip { w - 1 - x } else { x };
            let fx = (x0 + (xs as f64 + 0.5) * step - 0.5).clamp(0.0, (iw - 1) as f64);
            let (xa, ax) = (fx.floor() as usize, fx - fx.floor());
            let xb = (xa + 1).min(iw - 1);
            for c in 0..3 {
                let top = px(xa, ya, c) * (1.0 - ax) + px(xb, ya, c) * ax;
                let bot = px(xa, yb, c) * (1.0 - ax) + px(xb, yb, c) * ax;
                rgb.data[(y * w + x) * 3 + c] = (top * (1.0 - ay) + bot * ay).round() as u8;
            }
        }
    }
}
