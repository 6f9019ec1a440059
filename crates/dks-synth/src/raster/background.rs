//! The ground plane (analytic per-pixel depth; checker, noise, grain or image texture,
//! with brightness noise)
//! and the backdrop colour of empty pixels.

use dks_geom::Intrinsics;
use nalgebra::Vector3;

use super::sampling::{fbm, floor_i64, hash01, sample_bilinear, value_noise};
use super::target::Target;
use super::{Backdrop, GroundPlane, Light, PlaneTexture};

/// The ground plane's ray geometry and shading for one set of intrinsics.
pub(super) struct PlaneShade<'a> {
    gp: &'a GroundPlane<'a>,
    /// Camera centre in the world (m).
    cw: Vector3<f64>,
    /// Change of the world ray direction per pixel column / row, and the direction
    /// at pixel (0, 0).
    ex: Vector3<f64>,
    ey: Vector3<f64>,
    e0: Vector3<f64>,
    /// Lambert factor per channel (the plane is flat).
    sh: [f64; 3],
    inv_noise: f64,
}

impl<'a> PlaneShade<'a> {
    pub(super) fn new(k: &Intrinsics, gp: &'a GroundPlane<'a>, light: &Light) -> Self {
        let w2c = &gp.world_to_cam;
        let c2w = w2c.inverse();
        // Camera centre in the world; the ray of pixel (u, v) has camera direction
        // d = ((u − cx)/fx, (v − cy)/fy, 1), i.e. world direction R_c2w·d, so the
        // plane z_w = 0 is hit at camera z-depth z = −C_z / (R_c2w·d)_z.
        let cw = c2w.t;
        let rc = c2w.r;
        let ex = rc.column(0) / k.fx;
        let ey = rc.column(1) / k.fy;
        let e0 = rc.column(2) - ex * k.cx - ey * k.cy;
        // Plane normal facing the camera, in the camera frame, for shading.
        let n_cam = w2c.r.column(2).into_owned();
        let nn = if cw.z >= 0.0 { n_cam } else { -n_cam };
        let l = light.dir_cam.try_normalize(1e-12).unwrap_or_else(Vector3::zeros);
        let d = light.diffuse * nn.dot(&l).max(0.0);
        let sh = [0, 1, 2].map(|c| light.ambient + d * light.color[c]);
        PlaneShade { gp, cw, ex, ey, e0, sh, inv_noise: 1.0 / gp.noise_cell_m }
    }

    /// Colour at pixel centre `(u, v)` where the plane is at z-depth `z` (m).
    #[inline]
    pub(super) fn color(&self, u: f64, v: f64, z: f64) -> [f32; 3] {
        let (cw, ex) = (&self.cw, &self.ex);
        let row_dir = self.e0 + self.ey * v;
        let px = cw.x + z * (row_dir.x + ex.x * u);
        let py = cw.y + z * (row_dir.y + ex.y * u);
        let base = match self.gp.texture {
            PlaneTexture::Checker { color_a, color_b, cell_m } => {
                let inv_cell = 1.0 / cell_m;
                let checker = (floor_i64(px * inv_cell) + floor_i64(py * inv_cell)) & 1;
                (if checker == 0 { color_a } else { color_b }).map(f64::from)
            }
            PlaneTexture::Image { image, tile_m } => {
                sample_bilinear(image, px / tile_m, py / tile_m)
            }
            PlaneTexture::Noise { color_a, color_b, cell_m, seed } => {
                let s = 1.0 / cell_m;
                let n = fbm(
                    px * s,
                    py * s,
                    seed,
                    &[(1.0, 0.57, 0), (2.7, 0.29, 0x51ed), (7.3, 0.14, 0x2c1b)],
                );
                blend(color_a, color_b, n)
            }
            PlaneTexture::Stripes { color_a, color_b, period_m, angle, seed } => {
                let (sa, ca) = angle.sin_cos();
                let across = (px * ca + py * sa) / period_m;
                let along = (-px * sa + py * ca) / period_m;
                // Grain: bands along one direction, bent by slow noise.
                let warp = 1.5 * value_noise(along * 0.25, across * 0.25, seed);
                let t = 0.5 + 0.5 * (std::f64::consts::TAU * (across + warp)).sin();
                blend(color_a, color_b, t * t)
            }
        };
        let inv_noise = self.inv_noise;
        let nz = hash01(floor_i64(px * inv_noise), floor_i64(py * inv_noise), self.gp.noise_seed);
        let m = 1.0 + self.gp.noise_amp * (2.0 * nz - 1.0);
        [0, 1, 2].map(|c| (base[c] * m * self.sh[c]) as f32)
    }
}

/// `a + (b − a)·t` per channel.
#[inline]
fn blend(a: [u8; 3], b: [u8; 3], t: f64) -> [f64; 3] {
    [0, 1, 2].map(|c| a[c] as f64 + (b[c] as f64 - a[c] as f64) * t)
}

/// Writes the ground plane's depth into the whole target (before any object; only
/// the samples of active pixels in a restricted supersampled pass).
pub(super) fn draw_plane_depth(k: &Intrinsics, gp: &GroundPlane, t: &mut Target) {
    let c2w = gp.world_to_cam.inverse();
    let cw = c2w.t;
    let rc = c2w.r;
    let ex = rc.column(0) / k.fx;
    let ey = rc.column(1) / k.fy;
    let e0 = rc.column(2) - ex * k.cx - ey * k.cy;
    for j in 0..t.h {
        let v = (t.ov + j as i64) as f64;
        let row_dir = e0 + ey * v;
        for i in 0..t.w {
            let (x, y) = ((t.ou + i as i64) as usize, (t.ov + j as i64) as usize);
            if t.active.as_ref().is_some_and(|a| !a.sample_on(x, y)) {
                continue;
            }
            let u = (t.ou + i as i64) as f64;
            let dz = row_dir.z + ex.z * u;
            let z = -cw.z / dz;
            if !(z > 0.0 && z <= gp.max_depth) {
                continue;
            }
            let idx = j * t.w + i;
            t.depth[idx] = z;
            t.id[idx] = 0;
        }
    }
}

/// Backdrop colour at sample `(x, y)` (image sample coordinates) of a render at
/// `scale`× the `w × h` output size.
pub(super) fn backdrop_color(
    bd: &Backdrop,
    empty: [u8; 3],
    scale: f64,
    w: usize,
    h: usize,
    x: i64,
    y: i64,
) -> [f32; 3] {
    let (x, y) = (x as f64 / scale, y as f64 / scale);
    let c: [f64; 3] = match *bd {
        Backdrop::Flat(c) => if c == [0, 0, 0] { empty } else { c }.map(f64::from),
        Backdrop::Noise { color_a, color_b, cell_px, seed } => {
            let s = 1.0 / cell_px.max(1.0);
            let n = fbm(x * s, y * s, seed, &[(1.0, 0.65, 0), (4.0, 0.35, 0x5bd1)]);
            [0, 1, 2].map(|k| color_a[k] as f64 + (color_b[k] as f64 - color_a[k] as f64) * n)
        }
        Backdrop::Image(img) => {
            let w = (w as f64).max(1.0);
            let h = (h as f64).max(1.0);
            // Map pixel centres to the image's texel centres (no wrap at edges:
            // clamp by mapping into [0, 1]).
            let uu = ((x + 0.5) / w).clamp(0.0, 1.0);
            let vv = ((y + 0.5) / h).clamp(0.0, 1.0);
            let xs = (uu * img.width as f64 - 0.5).clamp(0.0, img.width as f64 - 1.0);
            let ys = (vv * img.height as f64 - 0.5).clamp(0.0, img.height as f64 - 1.0);
            sample_bilinear(
                img,
                (xs + 0.5) / img.width as f64,
                1.0 - (ys + 0.5) / img.height as f64,
            )
        }
    };
    c.map(|x| x as f32)
}
