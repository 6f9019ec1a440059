//! Full (unoccluded) silhouettes: the pixel window an instance's projection can
//! cover, and the instance rendered alone into it.

use dks_geom::{Intrinsics, Mask};

use super::rasterize::{raster_instance, Prepared};
use super::target::Target;
use super::{FullMask, RenderInstance, RenderOptions};

/// Rasterizes one instance into a target without shading (full masks).
fn draw_instance(
    k: &Intrinsics,
    inst: &RenderInstance,
    cull_2d: bool,
    opts: &RenderOptions,
    t: &mut Target,
    cover: Option<&mut [bool]>,
) {
    raster_instance(&Prepared::new(k, inst), 0, cull_2d, opts, t, cover);
}

/// Where an instance's projection can cover pixel centres.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Window {
    /// Nothing in front of the near plane (or nothing within the 3W × 3H canvas).
    Empty,
    /// Every pixel centre it can cover lies inside the image.
    Inside,
    /// Pixel window `[ou, ou1] × [ov, ov1]` of the 3W × 3H canvas (image coordinates).
    Canvas { ou: i64, ov: i64, ou1: i64, ov1: i64 },
}

/// The pixel window covering the projections of the instance's vertices in front of
/// the near plane (triangles with a vertex behind it are skipped by the rasterizer,
/// so no covered pixel centre lies outside this window).
pub(super) fn projected_window(
    k: &Intrinsics,
    inst: &RenderInstance,
    opts: &RenderOptions,
) -> Window {
    let (w, h) = (k.width as i64, k.height as i64);
    let (mut u0, mut v0, mut u1, mut v1) =
        (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
    for p in &inst.mesh.vertices {
        let q = inst.pose.apply_f32(p);
        if q.z > opts.near {
            let (u, v) = (k.fx * q.x / q.z + k.cx, k.fy * q.y / q.z + k.cy);
            u0 = u0.min(u);
            v0 = v0.min(v);
            u1 = u1.max(u);
            v1 = v1.max(v);
        }
    }
    if !(u0.is_finite() && v0.is_finite() && u1.is_finite() && v1.is_finite()) {
        return Window::Empty;
    }
    let (cu0, cv0, fu1, fv1) =
        (u0.ceil() as i64, v0.ceil() as i64, u1.floor() as i64, v1.floor() as i64);
    if cu0 >= 0 && cv0 >= 0 && fu1 < w && fv1 < h {
        return Window::Inside;
    }
    let (ou, ov) = (cu0.max(-w), cv0.max(-h));
    let (ou1, ov1) = (fu1.min(2 * w - 1), fv1.min(2 * h - 1));
    if ou > ou1 || ov > ov1 {
        return Window::Empty;
    }
    Window::Canvas { ou, ov, ou1, ov1 }
}

/// The full silhouette of one instance rendered alone into `win`.
pub(super) fn full_mask_in(
    k: &Intrinsics,
    inst: &RenderInstance,
    cull_2d: bool,
    opts: &RenderOptions,
    win: Window,
) -> FullMask {
    let (w, h) = (k.width as i64, k.height as i64);
    let (ou, ov, ou1, ov1) = match win {
        Window::Empty => {
            return FullMask { mask: Mask::new(k.width, k.height), px_count_all: 0, bbox: None }
        }
        Window::Inside => (0, 0, w - 1, h - 1),
        Window::Canvas { ou, ov, ou1, ov1 } => (ou, ov, ou1, ov1),
    };
    let (tw, th) = ((ou1 - ou + 1) as usize, (ov1 - ov + 1) as usize);
    let mut t = Target::new(ou, ov, tw, th, false);
    let mut one = *inst;
    one.instance_id = 1;
    draw_instance(k, &one, cull_2d, opts, &mut t, None);
    let mut mask = Mask::new(k.width, k.height);
    let mut count = 0u64;
    let (mut x0, mut y0, mut x1, mut y1) = (i64::MAX, i64::MAX, i64::MIN, i64::MIN);
    for j in 0..th {
        for i in 0..tw {
            if t.id[j * tw + i] == 0 {
                continue;
            }
            count += 1;
            let (x, y) = (ou + i as i64, ov + j as i64);
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
            if (0..w).contains(&x) && (0..h).contains(&y) {
                mask.data[y as usize * k.width + x as usize] = true;
            }
        }
    }
    let bbox = (count > 0).then(|| [x0 as i32, y0 as i32, (x1 - x0) as i32, (y1 - y0) as i32]);
    FullMask { mask, px_count_all: count, bbox }
}
