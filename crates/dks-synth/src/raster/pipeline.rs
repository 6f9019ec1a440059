//! The render pass: visibility, deferred shading, the supersampled colour pass over
//! edge pixels, full masks from coverage, and the 8-bit output.

use dks_geom::{DepthMap, Intrinsics, Mask, Rgb8};
use nalgebra::Vector3;

use super::background::{draw_plane_depth, PlaneShade};
use super::masks::{full_mask_in, projected_window, Window};
use super::rasterize::{raster_instance, Prepared};
use super::shading::{ShadeData, Shader};
use super::target::{ActivePixels, Target};
use super::{FullMask, RenderInstance, RenderOptions, RenderOutput};

fn to_rgb8(w: usize, h: usize, buf: &[[f32; 3]]) -> Rgb8 {
    let mut rgb = Rgb8::new(w, h);
    for (px, c) in rgb.data.chunks_exact_mut(3).zip(buf) {
        for ch in 0..3 {
            // Round half up; `as` saturates (NaN → 0).
            px[ch] = (c[ch] + 0.5) as u8;
        }
    }
    rgb
}

pub(super) fn render_impl(
    k: &Intrinsics,
    instances: &[RenderInstance],
    opts: &RenderOptions,
    n_masked: Option<usize>,
) -> (RenderOutput, Option<Vec<FullMask>>) {
    let (w, h) = (k.width, k.height);
    let ss = opts.supersample.max(1) as usize;
    use crate::stage_timer as Clock;
    use crate::stage_timer::add as tadd;
    let c0 = Clock::now();
    let mut t = Target::new(0, 0, w, h, true);
    if let Some(gp) = &opts.background {
        draw_plane_depth(k, gp, &mut t);
    }
    tadd(0, c0);
    let c0 = Clock::now();
    let prepared: Vec<Prepared> = instances.iter().map(|i| Prepared::new(k, i)).collect();
    tadd(1, c0);
    let cull = |ii: usize| opts.cull_instances.get(ii).copied().unwrap_or(false);
    let mut masks = n_masked.map(Vec::with_capacity);
    let n_masked = n_masked.unwrap_or(0);
    for (ii, (inst, p)) in instances.iter().zip(&prepared).enumerate() {
        match masks.as_mut().filter(|_| ii < n_masked) {
            Some(ms) => match projected_window(k, inst, opts) {
                Window::Inside => {
                    let c0 = Clock::now();
                    let mut cover = vec![false; w * h];
                    raster_instance(p, ii, cull(ii), opts, &mut t, Some(&mut cover));
                    let mask = Mask { width: w, height: h, data: cover };
                    let count = mask.count() as u64;
                    let bbox = mask.bbox().map(|[x, y, bw, bh]| [x, y, bw - 1, bh - 1]);
                    ms.push(FullMask { mask, px_count_all: count, bbox });
                    tadd(2, c0);
                }
                win => {
                    let c0 = Clock::now();
                    raster_instance(p, ii, cull(ii), opts, &mut t, None);
                    tadd(2, c0);
                    let c0 = Clock::now();
                    ms.push(full_mask_in(k, inst, cull(ii), opts, win));
                    tadd(3, c0);
                }
            },
            None => {
                let c0 = Clock::now();
                raster_instance(p, ii, cull(ii), opts, &mut t, None);
                tadd(2, c0);
            }
        }
    }
    let c0 = Clock::now();
    let depth = DepthMap {
        width: w,
        height: h,
        data: t.depth.iter().map(|&z| if z.is_finite() { z as f32 } else { 0.0 }).collect(),
    };
    // Edge pixels get their colour from the supersampled pass below.
    let edges = (ss > 1).then(|| edge_pixels(w, h, &t.id, &depth.data));
    tadd(4, c0);
    let c0 = Clock::now();
    let shade: Vec<ShadeData> = prepared.iter().map(|p| ShadeData::new(p, opts)).collect();
    let light_dir = opts.light.dir_cam.try_normalize(1e-12).unwrap_or_else(Vector3::zeros);
    let mut color = vec![[0f32; 3]; w * h];
    {
        let mut sh = Shader {
            k: *k,
            opts,
            prepared: &prepared,
            shade: &shade,
            plane: opts.background.as_ref().map(|gp| PlaneShade::new(k, gp, &opts.light)),
            light_dir,
            scale: 1.0,
            out_w: w,
            out_h: h,
            last: None,
        };
        for (idx, c) in color.iter_mut().enumerate() {
            if edges.as_ref().is_some_and(|e| e[idx]) {
                continue;
            }
            *c = sh.pixel(&t, idx);
        }
    }
    tadd(5, c0);
    if let Some(edges) = edges {
        // Edge pixels only: a pass at ss× resolution over the window of the pixels
        // next to an id or depth discontinuity, box-filtered into them; elsewhere the
        // colour shaded at the pixel centre stays (as MSAA: coverage supersampled,
        // interior shading once per pixel).
        let c0 = Clock::now();
        let ks = k.scaled(ss as f64);
        let act = ActivePixels::new(w, h, ss, edges);
        if let Some([x0, y0, x1, y1]) = act.bbox() {
            let (ou, ov) = ((x0 * ss) as i64, (y0 * ss) as i64);
            let (tw, th) = ((x1 - x0 + 1) * ss, (y1 - y0 + 1) * ss);
            let mut ts = Target::new(ou, ov, tw, th, true);
            ts.active = Some(act);
            tadd(12, c0);
            let c0 = Clock::now();
            if let Some(gp) = &opts.background {
                draw_plane_depth(&ks, gp, &mut ts);
            }
            tadd(6, c0);
            let c0 = Clock::now();
            let prep_s: Vec<Prepared> = prepared.iter().map(|p| p.reprojected(&ks)).collect();
            for (ii, p) in prep_s.iter().enumerate() {
                raster_instance(p, ii, cull(ii), opts, &mut ts, None);
            }
            tadd(7, c0);
            let c0 = Clock::now();
            let mut sh = Shader {
                k: ks,
                opts,
                prepared: &prep_s,
                shade: &shade,
                plane: opts.background.as_ref().map(|gp| PlaneShade::new(&ks, gp, &opts.light)),
                light_dir,
                scale: ss as f64,
                out_w: w,
                out_h: h,
                last: None,
            };
            let norm = 1.0 / (ss * ss) as f32;
            let on = ts.active.as_ref().map(|a| a.on.clone()).unwrap_or_default();
            for (p, c) in color.iter_mut().enumerate() {
                if !on[p] {
                    continue;
                }
                let (x, y) = (p % w, p / w);
                let mut acc = [0f32; 3];
                for sy in y * ss..(y + 1) * ss {
                    for sx in x * ss..(x + 1) * ss {
                        let si = (sy - ov as usize) * tw + (sx - ou as usize);
                        let sc = sh.pixel(&ts, si);
                        for ch in 0..3 {
                            acc[ch] += sc[ch] * norm;
                        }
                    }
                }
                *c = acc;
            }
            tadd(8, c0);
        }
    }
    let c0 = Clock::now();
    let rgb = to_rgb8(w, h, &color);
    tadd(9, c0);
    (RenderOutput { rgb, depth, instance: t.id }, masks)
}

/// Pixels whose 8-neighbourhood holds another id, or a depth jump (one side empty,
/// or a relative difference above 1 %): where the supersampled colour pass is needed.
fn edge_pixels(w: usize, h: usize, id: &[u16], depth: &[f32]) -> Vec<bool> {
    let mut on = vec![false; w * h];
    let differ = |a: usize, b: usize| {
        let (za, zb) = (depth[a], depth[b]);
        id[a] != id[b] || (za > 0.0) != (zb > 0.0) || (za - zb).abs() > 0.01 * za.max(zb)
    };
    for y in 0..h {
        for x in 0..w {
            let a = y * w + x;
            // Right, down-left, down, down-right neighbours: each pair once.
            let mut mark = |b: usize| {
                if differ(a, b) {
                    on[a] = true;
                    on[b] = true;
                }
            };
            if x + 1 < w {
                mark(a + 1);
            }
            if y + 1 < h {
                if x > 0 {
                    mark(a + w - 1);
                }
                mark(a + w);
                if x + 1 < w {
                    mark(a + w + 1);
                }
            }
        }
    }
    on
}
