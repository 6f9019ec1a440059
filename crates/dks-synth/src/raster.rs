//! A CPU z-buffer triangle rasterizer producing exact RGB-D + instance images.
//!
//! Conventions (see `dks-geom`): OpenCV camera frame (x right, y down, z forward),
//! metres, pixel `(u, v)` (column, row) is sampled at its centre, the integer point
//! `(u, v)` of the image plane, with `u = fx·x/z + cx` and no half-pixel offset.
//!
//! - **Coverage**: a pixel centre is covered when it lies strictly inside the
//!   projected triangle; centres exactly on an edge are resolved by a consistent tie
//!   rule (top-left style: for an edge shared by two triangles exactly one of them
//!   draws it). Edge functions are evaluated in a canonical vertex order, so the value
//!   computed for a shared edge is bit-exactly negated in the two triangles: no cracks
//!   and no double hits.
//! - **Back faces** are rasterized (the z-buffer resolves them) unless
//!   [`RenderOptions::cull_backfaces`] is on, or, per instance,
//!   [`RenderOptions::cull_instances`] is set for a mesh where
//!   [`is_closed_outward`] holds: there culling by the projected winding is exact
//!   (same silhouette, same visible surface) and halves the triangles set up.
//! - **Near plane**: triangles with any vertex at `z ≤ near` are skipped (no
//!   clipping); keep the objects farther than `near` (default 0.05 m).
//! - **Depth** is metric z-depth (not ray length), interpolated perspective-correctly
//!   (1/z is linear in screen space), hence exact for planar triangles up to rounding.
//!   `0` = nothing. Depth and instance ids are always sampled at the pixel centres,
//!   also when the colour is supersampled.
//! - **Colour**: albedo = per-vertex colour (sRGB bytes, default grey 180) × the UV
//!   texture (bilinear, wrapping, OBJ convention: origin bottom-left, texel row
//!   `(1 − v)·H`), all attributes interpolated perspective-correctly; shaded by
//!   Lambert: `ambient + Σ_lights colour·intensity·max(0, n·l)` with the interpolated
//!   vertex normals (rotated into the camera frame) when the mesh has them and
//!   [`RenderOptions::smooth_shading`] is on, else the face normal; normals are turned
//!   towards the camera. Lights: one directional light plus an optional point light
//!   (inverse-square fall-off, distance in m).
//! - **Anti-aliasing**: with [`RenderOptions::supersample`] `s > 1` the colour of
//!   *edge pixels* (an id or depth discontinuity in their 8-neighbourhood) is the box
//!   filter of `s × s` sub-samples rendered at `s×` resolution (intrinsics scaled with
//!   `(c + 0.5)·s − 0.5`, so sub-pixel centres are uniformly spread over each pixel);
//!   triangles away from every edge pixel are skipped in that pass. Other pixels keep
//!   the colour shaded at their centre, as with MSAA. Depth and ids always come from
//!   the exact pass at the pixel centres.
//! - **Deferred shading**: the rasterizer only resolves visibility (depth, id and,
//!   per pixel, the instance and face that won the depth test); colour is computed
//!   afterwards once per pixel (or sub-sample) from that triangle, with the
//!   barycentrics the depth test computed (kept per pixel), so hidden surfaces and
//!   overdrawn plane pixels are never shaded and no triangle is set up twice. Each triangle row is clipped to the span its edge functions allow (plus
//!   one pixel of margin) before the exact per-pixel test.
//! - **Background**: an optional ground plane (checker + noise, or a tiled image),
//!   intersected analytically per pixel (exact depth); rays that miss it or hit it
//!   beyond `max_depth` get depth 0 and the [`Backdrop`] colour.

use dks_geom::DepthMap;
use dks_geom::{Intrinsics, Mask, Mesh, Pose, Rgb8};
use nalgebra::Vector3;

/// One object to draw: a mesh (model frame, m), its model→camera pose and a non-zero
/// id written to [`RenderOutput::instance`].
#[derive(Debug, Clone, Copy)]
pub struct RenderInstance<'a> {
    pub mesh: &'a Mesh,
    pub pose: Pose,
    /// Must be ≥ 1 (0 is the background).
    pub instance_id: u16,
}

/// One directional light plus the ambient term (camera frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Light {
    /// Unit direction from the surface *towards* the light, camera frame.
    pub dir_cam: Vector3<f64>,
    /// Ambient factor (0–1), white.
    pub ambient: f64,
    /// Diffuse factor (0–1) of the directional light.
    pub diffuse: f64,
    /// RGB colour of the directional light (multiplies `diffuse`; 1 = white).
    pub color: [f64; 3],
    /// Blinn-Phong specular strength of the directional light on objects (0–255 units
    /// added at full highlight, tinted by `color`; 0 = matte). Not applied to the plane.
    pub specular: f64,
    /// Blinn-Phong exponent (larger = smaller, sharper highlights).
    pub shininess: f64,
}

impl Default for Light {
    fn default() -> Self {
        Light {
            dir_cam: Vector3::new(0.3, -0.5, -0.8).normalize(),
            ambient: 0.35,
            diffuse: 0.65,
            color: [1.0; 3],
            specular: 0.0,
            shininess: 32.0,
        }
    }
}

/// A point light (camera frame): contributes `intensity·color·max(0, n·l) / d²`
/// with `d` the distance in metres (clamped to ≥ 0.1 m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointLight {
    /// Position, camera frame (m).
    pub pos_cam: Vector3<f64>,
    /// Intensity at 1 m.
    pub intensity: f64,
    /// RGB colour (1 = white).
    pub color: [f64; 3],
}

/// How the ground plane is coloured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PlaneTexture<'a> {
    /// A checker of cells `cell_m` (m) in world xy, colours `color_a` / `color_b`.
    Checker { color_a: [u8; 3], color_b: [u8; 3], cell_m: f64 },
    /// An image tiled over world xy, one copy per `tile_m × tile_m` square (m),
    /// bilinear, image row 0 at the +y side of a tile.
    Image { image: &'a Rgb8, tile_m: f64 },
}

/// A textured ground plane `z = 0` of a world frame, with the [`PlaneTexture`]
/// modulated by a random brightness per small square tile of side `noise_cell_m`
/// (m), of relative amplitude `noise_amp`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundPlane<'a> {
    /// World→camera transform (m).
    pub world_to_cam: Pose,
    /// Plane points farther than this z-depth (m) are left empty (depth 0).
    pub max_depth: f64,
    pub texture: PlaneTexture<'a>,
    pub noise_amp: f64,
    pub noise_cell_m: f64,
    /// Seed of the noise pattern.
    pub noise_seed: u32,
}

impl<'a> GroundPlane<'a> {
    /// A checker plane (the original constructor's fields).
    pub fn checker(
        world_to_cam: Pose,
        max_depth: f64,
        color_a: [u8; 3],
        color_b: [u8; 3],
        cell_m: f64,
        noise_amp: f64,
        noise_cell_m: f64,
        noise_seed: u32,
    ) -> Self {
        GroundPlane {
            world_to_cam,
            max_depth,
            texture: PlaneTexture::Checker { color_a, color_b, cell_m },
            noise_amp,
            noise_cell_m,
            noise_seed,
        }
    }
}

/// Colour of pixels where nothing (no object, no plane) is drawn; depth stays 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Backdrop<'a> {
    /// One colour.
    Flat([u8; 3]),
    /// Value noise of two octaves, features of about `cell_px` pixels, blending
    /// `color_a` and `color_b`.
    Noise { color_a: [u8; 3], color_b: [u8; 3], cell_px: f64, seed: u32 },
    /// An image stretched over the whole frame (bilinear).
    Image(&'a Rgb8),
}

/// Rendering options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOptions<'a> {
    /// Triangles with any vertex at `z ≤ near` (m) are skipped. Default 0.05 m.
    pub near: f64,
    /// Skip triangles facing away from the camera (valid for closed meshes with
    /// outward faces). Default true.
    pub cull_backfaces: bool,
    /// Per instance (index into the instance slice): skip its back faces even when
    /// `cull_backfaces` is off. Set it only for meshes where [`is_closed_outward`]
    /// holds, for which culling is exact; missing entries count as `false`. The test
    /// is the sign of the projected area (back face: the corners appear clockwise in
    /// the image, with v down), the quantity that decides coverage. Default empty.
    pub cull_instances: &'a [bool],
    pub light: Light,
    /// Optional point light. Default none.
    pub point_light: Option<PointLight>,
    /// Interpolate vertex normals when the mesh has them. Default true.
    pub smooth_shading: bool,
    /// Colour supersampling factor per axis for edge pixels (1 = off). Default 1.
    pub supersample: u32,
    /// Optional ground plane drawn behind everything (its own depth test applies).
    pub background: Option<GroundPlane<'a>>,
    /// Colour of pixels where nothing is drawn. Default black.
    pub backdrop: Backdrop<'a>,
    /// Kept for compatibility: the colour of empty pixels when `backdrop` is
    /// `Flat` — `backdrop` wins when both are set to different colours.
    pub empty_rgb: [u8; 3],
}

impl Default for RenderOptions<'_> {
    fn default() -> Self {
        RenderOptions {
            near: 0.05,
            cull_backfaces: true,
            cull_instances: &[],
            light: Light::default(),
            point_light: None,
            smooth_shading: true,
            supersample: 1,
            background: None,
            backdrop: Backdrop::Flat([0, 0, 0]),
            empty_rgb: [0, 0, 0],
        }
    }
}

/// The rendered images, all `k.width × k.height`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOutput {
    pub rgb: Rgb8,
    /// Metric z-depth (m); 0 where nothing was drawn.
    pub depth: DepthMap,
    /// Per pixel: 0 = background or nothing, else the `instance_id` drawn there.
    pub instance: Vec<u16>,
}

/// The full (unoccluded) silhouette of one instance rendered alone.
#[derive(Debug, Clone, PartialEq)]
pub struct FullMask {
    /// In-image part of the silhouette (`k.width × k.height`).
    pub mask: Mask,
    /// Silhouette pixels on a canvas three times the image size in each direction
    /// (image in the middle), so truncated parts count too (as bop_toolkit's
    /// `px_count_all`).
    pub px_count_all: u64,
    /// Untruncated box `[x, y, w, h]` in image pixel coordinates (may extend outside
    /// the image), bop_toolkit style (`w = x_max − x_min`, no +1); `None` when empty.
    pub bbox: Option<[i32; 4]>,
}

/// No triangle in the visibility buffer ([`Target::prim`]).
const NO_PRIM: u64 = u64::MAX;

/// A rectangular window `[ou, ou + w) × [ov, ov + h)` of image pixel coordinates with
/// its buffers: the depth buffer, ids and, for shaded renders, the visibility buffer.
/// Colour is computed afterwards, once per pixel, from the triangle that won the
/// depth test (deferred shading), so hidden surfaces are never shaded.
struct Target {
    ou: i64,
    ov: i64,
    w: usize,
    h: usize,
    depth: Vec<f64>,
    id: Vec<u16>,
    /// Per pixel `instance index << 32 | swap bit << 31 | face index` of the visible
    /// triangle (swap bit: the setup swapped the face's 2nd and 3rd corners, see
    /// [`Tri::ci`]), or [`NO_PRIM`] (plane or nothing); empty when the target is not
    /// shaded.
    prim: Vec<u64>,
    /// Per pixel the barycentric weights of the visible triangle at the pixel centre
    /// (in [`Tri`] corner order), as the depth test computed them; meaningful where
    /// `prim` is not [`NO_PRIM`], empty when the target is not shaded.
    bary: Vec<[f64; 3]>,
    /// Supersampled colour pass restricted to some output pixels: only samples of
    /// active pixels are needed (others may be skipped or left unshaded).
    active: Option<ActivePixels>,
}

/// The output pixels of a supersampled pass that need their sub-samples (the edge
/// pixels), with a summed-area table for "any active pixel in this box" queries.
struct ActivePixels {
    /// Supersampling factor: sample `(x, y)` belongs to pixel `(x / ss, y / ss)`.
    ss: usize,
    /// Output image size.
    w: usize,
    h: usize,
    /// `w × h` flags, row-major.
    on: Vec<bool>,
    /// `(w + 1) × (h + 1)` prefix counts of `on`.
    sat: Vec<u32>,
}

impl ActivePixels {
    fn new(w: usize, h: usize, ss: usize, on: Vec<bool>) -> Self {
        let mut sat = vec![0u32; (w + 1) * (h + 1)];
        for y in 0..h {
            let mut run = 0u32;
            for x in 0..w {
                run += u32::from(on[y * w + x]);
                sat[(y + 1) * (w + 1) + x + 1] = sat[y * (w + 1) + x + 1] + run;
            }
        }
        ActivePixels { ss, w, h, on, sat }
    }

    /// Is the pixel of sample `(x, y)` (image sample coordinates, ≥ 0) active?
    #[inline]
    fn sample_on(&self, x: usize, y: usize) -> bool {
        let (px, py) = (x / self.ss, y / self.ss);
        px < self.w && py < self.h && self.on[py * self.w + px]
    }

    /// Any active pixel among those of the samples `[x0, x1] × [y0, y1]` (image sample
    /// coordinates, ≥ 0)?
    fn any(&self, x0: usize, y0: usize, x1: usize, y1: usize) -> bool {
        let (px0, py0) = (x0 / self.ss, y0 / self.ss);
        let (px1, py1) = ((x1 / self.ss).min(self.w - 1), (y1 / self.ss).min(self.h - 1));
        if px0 > px1 || py0 > py1 {
            return false;
        }
        let w1 = self.w + 1;
        let s = |x: usize, y: usize| self.sat[y * w1 + x] as i64;
        s(px1 + 1, py1 + 1) - s(px0, py1 + 1) - s(px1 + 1, py0) + s(px0, py0) > 0
    }

    /// Bounding box `[x0, y0, x1, y1]` (inclusive, output pixels) of the active pixels.
    fn bbox(&self) -> Option<[usize; 4]> {
        let mut b: Option<[usize; 4]> = None;
        for y in 0..self.h {
            for x in 0..self.w {
                if self.on[y * self.w + x] {
                    let r = b.get_or_insert([x, y, x, y]);
                    r[0] = r[0].min(x);
                    r[1] = r[1].min(y);
                    r[2] = r[2].max(x);
                    r[3] = r[3].max(y);
                }
            }
        }
        b
    }
}

impl Target {
    fn new(ou: i64, ov: i64, w: usize, h: usize, shaded: bool) -> Self {
        let n = w * h;
        Target {
            ou,
            ov,
            w,
            h,
            depth: vec![f64::INFINITY; n],
            id: vec![0; n],
            prim: if shaded { vec![NO_PRIM; n] } else { Vec::new() },
            bary: if shaded { vec![[0.0; 3]; n] } else { Vec::new() },
            active: None,
        }
    }
}

/// Projected vertex: pixel coordinates, camera z (m) and its inverse (1/m).
#[derive(Clone, Copy)]
struct PVert {
    u: f64,
    v: f64,
    z: f64,
    iz: f64,
}

/// Edge function `(b − a) × (p − a)` evaluated in a canonical order of `a` and `b`
/// (so the value for a shared edge is exactly negated between two triangles).
#[inline]
fn edge(a: PVert, b: PVert, pu: f64, pv: f64) -> f64 {
    if (a.u, a.v) <= (b.u, b.v) {
        (b.u - a.u) * (pv - a.v) - (b.v - a.v) * (pu - a.u)
    } else {
        -((a.u - b.u) * (pv - b.v) - (a.v - b.v) * (pu - b.u))
    }
}

/// Tie rule for a pixel centre exactly on the directed edge `a → b` of a triangle with
/// positive area: drawn iff the edge goes down (dv > 0) or is horizontal going left.
/// The reverse edge gets the opposite answer, so shared edges are drawn once.
#[inline]
fn owns_edge(a: PVert, b: PVert) -> bool {
    let (du, dv) = (b.u - a.u, b.v - a.v);
    dv > 0.0 || (dv == 0.0 && du < 0.0)
}

/// Edge function of the directed edge `p → q`, with its coefficients computed from
/// the canonically ordered endpoints only (so two triangles sharing the edge get
/// exactly negated values), split into a per-row and a per-pixel term.
#[derive(Clone, Copy)]
struct EdgeEq {
    su: f64,
    sv: f64,
    a: f64,
    b: f64,
    sign: f64,
    own: bool,
}

/// Triangles whose pixel box is at most this many columns wide skip the per-row span
/// clipping (for them it costs more than the per-pixel tests it saves).
const SPAN_MIN_WIDTH: f64 = 3.0;

impl EdgeEq {
    fn new(p: PVert, q: PVert) -> Self {
        let (s, e, sign) = if (p.u, p.v) <= (q.u, q.v) { (p, q, 1.0) } else { (q, p, -1.0) };
        EdgeEq { su: s.u, sv: s.v, a: -(e.v - s.v), b: e.u - s.u, sign, own: owns_edge(p, q) }
    }

    /// Row term at pixel row `pv`.
    #[inline]
    fn row(&self, pv: f64) -> f64 {
        self.b * (pv - self.sv)
    }

    /// Same value as [`edge`]`(p, q, pu, pv)`, bit for bit.
    #[inline]
    fn eval(&self, pu: f64, row: f64) -> f64 {
        self.sign * (self.a * (pu - self.su) + row)
    }
}

#[inline]
fn inside(w: f64, owns: bool) -> bool {
    w > 0.0 || (w == 0.0 && owns)
}

/// Bilinear sample of `tex` at OBJ-convention `(u, v)` (origin bottom-left, wrapping),
/// texel centres at `((i + 0.5)/W, 1 − (j + 0.5)/H)`. Returns 0–255 floats.
#[inline]
fn sample_bilinear(tex: &Rgb8, u: f64, v: f64) -> [f64; 3] {
    let (w, h) = (tex.width as i64, tex.height as i64);
    if w == 0 || h == 0 || tex.data.len() < (w * h * 3) as usize {
        return [255.0; 3];
    }
    if !(u.is_finite() && v.is_finite()) {
        return [255.0; 3];
    }
    // Wrap first (exact for any finite value), so that the texel index below stays
    // in range even for UVs far outside [0, 1] (|u·W| ≥ 2⁶³ would overflow it).
    let x = frac(u) * w as f64 - 0.5;
    let y = (1.0 - frac(v)) * h as f64 - 0.5;
    let (xf, yf) = (floor_i64(x), floor_i64(y));
    let (fx, fy) = (x - xf as f64, y - yf as f64);
    // xf ∈ [-1, w − 1] (and likewise yf), so wrapping is a comparison, not a
    // division.
    let wrap = |i: i64, n: i64| {
        if i < 0 {
            (i + n) as usize
        } else if i >= n {
            (i - n) as usize
        } else {
            i as usize
        }
    };
    let x0 = wrap(xf, w);
    let x1 = wrap(xf + 1, w);
    let y0 = wrap(yf, h);
    let y1 = wrap(yf + 1, h);
    let tw = tex.width;
    let px = |x: usize, y: usize| -> [f64; 3] {
        let i = 3 * (y * tw + x);
        [tex.data[i] as f64, tex.data[i + 1] as f64, tex.data[i + 2] as f64]
    };
    let (a, b, c, d) = (px(x0, y0), px(x1, y0), px(x0, y1), px(x1, y1));
    [0, 1, 2].map(|k| {
        let top = a[k] + (b[k] - a[k]) * fx;
        let bot = c[k] + (d[k] - c[k]) * fx;
        top + (bot - top) * fy
    })
}

/// Lambert shading factor per channel for unit normal `n` at camera point `p`.
#[inline]
fn shade(
    n: &Vector3<f64>,
    p: &Vector3<f64>,
    light: &Light,
    ldir: &Vector3<f64>,
    pl: &Option<PointLight>,
) -> [f64; 3] {
    let d = light.diffuse * n.dot(ldir).max(0.0);
    let mut s = [0, 1, 2].map(|k| light.ambient + d * light.color[k]);
    if let Some(pl) = pl {
        let to = pl.pos_cam - p;
        let d2 = to.norm_squared().max(0.01);
        let c = pl.intensity * (n.dot(&to) / d2.sqrt()).max(0.0) / d2;
        for k in 0..3 {
            s[k] += c * pl.color[k];
        }
    }
    s
}

/// An instance with its vertices in the camera frame and projected (for one set of
/// intrinsics).
struct Prepared<'a> {
    mesh: &'a Mesh,
    pose: Pose,
    instance_id: u16,
    /// Camera-frame vertices (m).
    cam: Vec<Vector3<f64>>,
    /// Projected vertices (pixels; NaN behind the camera).
    proj: Vec<PVert>,
}

fn project_all(k: &Intrinsics, cam: &[Vector3<f64>]) -> Vec<PVert> {
    cam.iter()
        .map(|p| {
            let (u, v) = if p.z > 0.0 {
                (k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy)
            } else {
                (f64::NAN, f64::NAN)
            };
            PVert { u, v, z: p.z, iz: 1.0 / p.z }
        })
        .collect()
}

impl<'a> Prepared<'a> {
    fn new(k: &Intrinsics, inst: &RenderInstance<'a>) -> Self {
        let cam: Vec<Vector3<f64>> =
            inst.mesh.vertices.iter().map(|p| inst.pose.apply_f32(p)).collect();
        let proj = project_all(k, &cam);
        Prepared { mesh: inst.mesh, pose: inst.pose, instance_id: inst.instance_id, cam, proj }
    }

    /// The same instance projected with other intrinsics (the supersampled pass).
    fn reprojected(&self, k: &Intrinsics) -> Self {
        Prepared {
            mesh: self.mesh,
            pose: self.pose,
            instance_id: self.instance_id,
            cam: self.cam.clone(),
            proj: project_all(k, &self.cam),
        }
    }
}

/// A triangle set up for rasterization: projected corners in counter-clockwise
/// (positive-area) order (the face's, with the 2nd and 3rd swapped when `swapped`),
/// the edge equations and the inverse corner depths (1/m).
struct Tri {
    v: [PVert; 3],
    swapped: bool,
    eq: [EdgeEq; 3],
    inv_area: f64,
    iz: [f64; 3],
}

impl Tri {
    /// Sets up face `f` of `p`; `None` when it is skipped (bad index, a vertex at or
    /// in front of the near plane, back face culled by the camera-frame normal
    /// (`cull`) or by the projected winding (`cull_2d`), zero or NaN area).
    #[inline]
    fn new(p: &Prepared, f: &[u32; 3], near: f64, cull: bool, cull_2d: bool) -> Option<Tri> {
        let nv = p.proj.len();
        let [i0, i1, i2] = f.map(|i| i as usize);
        if i0 >= nv || i1 >= nv || i2 >= nv {
            return None;
        }
        let (a, mut b, mut c) = (p.proj[i0], p.proj[i1], p.proj[i2]);
        if a.z <= near || b.z <= near || c.z <= near {
            return None;
        }
        if cull {
            let (pa, pb, pc) = (p.cam[i0], p.cam[i1], p.cam[i2]);
            // < 0: front face (normal towards the camera)
            if (pb - pa).cross(&(pc - pa)).dot(&pa) >= 0.0 {
                return None;
            }
        }
        let mut area = edge(a, b, c.u, c.v);
        // Front faces (outward normal towards the camera) have negative area here.
        let swapped = area < 0.0;
        if cull_2d && !swapped {
            return None;
        }
        if swapped {
            std::mem::swap(&mut b, &mut c);
            area = -area;
        }
        if area.is_nan() || area <= 0.0 {
            return None;
        }
        Some(Tri {
            v: [a, b, c],
            swapped,
            eq: [EdgeEq::new(b, c), EdgeEq::new(c, a), EdgeEq::new(a, b)],
            inv_area: 1.0 / area,
            iz: [a.iz, b.iz, c.iz],
        })
    }

    /// Barycentric weights and z-depth (m) at pixel centre `(pu, pv)` when it is
    /// covered (tie rule included); bit-identical for the rasterizer and the shader.
    #[inline]
    fn sample(&self, pu: f64, r: &[f64; 3]) -> Option<([f64; 3], f64)> {
        let eq = &self.eq;
        let w0 = eq[0].eval(pu, r[0]);
        if !inside(w0, eq[0].own) {
            return None;
        }
        let w1 = eq[1].eval(pu, r[1]);
        if !inside(w1, eq[1].own) {
            return None;
        }
        let w2 = eq[2].eval(pu, r[2]);
        if !inside(w2, eq[2].own) {
            return None;
        }
        let (b0, b1, b2) = (w0 * self.inv_area, w1 * self.inv_area, w2 * self.inv_area);
        let inv_z = b0 * self.iz[0] + b1 * self.iz[1] + b2 * self.iz[2];
        Some(([b0, b1, b2], 1.0 / inv_z))
    }

    #[inline]
    fn rows(&self, pv: f64) -> [f64; 3] {
        [self.eq[0].row(pv), self.eq[1].row(pv), self.eq[2].row(pv)]
    }

    /// Pixel columns `[lo, hi]` of row `pv` (row terms `r`) that can be covered: each
    /// edge function is linear in u, so its sign change is at `su − row/a`; the span
    /// is widened by one pixel on each side so that rounding never drops a covered
    /// centre (the exact per-pixel test decides).
    #[inline]
    fn span(&self, r: &[f64; 3], lo: f64, hi: f64) -> (f64, f64) {
        let (mut lo, mut hi) = (lo, hi);
        for (e, row) in self.eq.iter().zip(r) {
            let slope = e.sign * e.a;
            if slope == 0.0 {
                continue;
            }
            let cross = e.su - row / e.a;
            if slope > 0.0 {
                lo = lo.max(cross - 1.0); // max ignores a NaN crossing
            } else {
                hi = hi.min(cross + 1.0);
            }
        }
        (lo, hi)
    }
}

/// Rasterizes instance `ii` (its [`Prepared`] form `p`) into `t` (depth test against
/// what is there; the visibility buffer records the winning face). When `cover` is
/// given (one flag per target pixel), every pixel centre the instance covers is
/// flagged whatever the depth test says: the instance's silhouette as if drawn alone.
fn raster_instance(
    p: &Prepared,
    ii: usize,
    cull_2d: bool,
    opts: &RenderOptions,
    t: &mut Target,
    mut cover: Option<&mut [bool]>,
) {
    let (u_lo, v_lo) = (t.ou as f64, t.ov as f64);
    let (u_hi, v_hi) = ((t.ou + t.w as i64 - 1) as f64, (t.ov + t.h as i64 - 1) as f64);
    let with_prim = !t.prim.is_empty();
    let nv = p.proj.len();
    // Face indices must fit in 31 bits (the visibility-buffer code); a mesh with
    // more faces than that could not be held in memory anyway.
    for (fi, f) in p.mesh.faces.iter().enumerate().take(1 << 31) {
        if let Some(act) = &t.active {
            // Cheap rejection before the triangle setup: no active pixel under the
            // box of the projected corners (NaN corners are rejected by the setup).
            let [i0, i1, i2] = f.map(|i| i as usize);
            if i0 < nv && i1 < nv && i2 < nv {
                let (a, b, c) = (p.proj[i0], p.proj[i1], p.proj[i2]);
                let u0 = a.u.min(b.u).min(c.u).max(u_lo);
                let u1 = a.u.max(b.u).max(c.u).min(u_hi);
                let v0 = a.v.min(b.v).min(c.v).max(v_lo);
                let v1 = a.v.max(b.v).max(c.v).min(v_hi);
                if u0 <= u1
                    && v0 <= v1
                    && !act.any(
                        floor_i64(u0) as usize,
                        floor_i64(v0) as usize,
                        u1 as usize,
                        v1 as usize,
                    )
                {
                    continue;
                }
            }
        }
        {
            // No pixel centre in the box of the projected corners: nothing to draw
            // (checked before the setup; NaN corners fall through to it and are
            // rejected there).
            let [i0, i1, i2] = f.map(|i| i as usize);
            if i0 < nv && i1 < nv && i2 < nv {
                let (a, b, c) = (p.proj[i0], p.proj[i1], p.proj[i2]);
                let umin = a.u.min(b.u).min(c.u).ceil().max(u_lo);
                let umax = a.u.max(b.u).max(c.u).floor().min(u_hi);
                let vmin = a.v.min(b.v).min(c.v).ceil().max(v_lo);
                let vmax = a.v.max(b.v).max(c.v).floor().min(v_hi);
                if umin > umax || vmin > vmax {
                    continue;
                }
            }
        }
        let Some(tri) = Tri::new(p, f, opts.near, opts.cull_backfaces, cull_2d) else {
            continue;
        };
        let [a, b, c] = tri.v;
        let umin = a.u.min(b.u).min(c.u).ceil().max(u_lo);
        let umax = a.u.max(b.u).max(c.u).floor().min(u_hi);
        let vmin = a.v.min(b.v).min(c.v).ceil().max(v_lo);
        let vmax = a.v.max(b.v).max(c.v).floor().min(v_hi);
        if umin > umax || vmin > vmax {
            continue;
        }
        if let Some(act) = &t.active {
            if !act.any(umin as usize, vmin as usize, umax as usize, vmax as usize) {
                continue;
            }
        }
        let clip_rows = umax - umin >= SPAN_MIN_WIDTH;
        let code = ((ii as u64) << 32) | (u64::from(tri.swapped) << 31) | fi as u64;
        for v in vmin as i64..=vmax as i64 {
            let pv = v as f64;
            let row = (v - t.ov) as usize * t.w;
            let r = tri.rows(pv);
            let (s0, s1) = if clip_rows { tri.span(&r, umin, umax) } else { (umin, umax) };
            if s0 > s1 {
                continue;
            }
            for u in floor_i64(s0).max(umin as i64)..=floor_i64(s1).min(umax as i64) {
                let Some((bw, z)) = tri.sample(u as f64, &r) else { continue };
                let idx = row + (u - t.ou) as usize;
                if let Some(c) = cover.as_deref_mut() {
                    // Exactly the pixels that would be drawn into an empty target.
                    if z < f64::INFINITY {
                        c[idx] = true;
                    }
                }
                if z.is_nan() || z >= t.depth[idx] {
                    continue;
                }
                t.depth[idx] = z;
                t.id[idx] = p.instance_id;
                if with_prim {
                    t.prim[idx] = code;
                    t.bary[idx] = bw;
                }
            }
        }
    }
}

/// Per-instance shading inputs: vertex colours, UVs with their texture, rotated
/// vertex normals (each only when present and consistent).
struct ShadeData<'a> {
    colors: Option<&'a Vec<[u8; 3]>>,
    uvs: Option<&'a Vec<[f32; 2]>>,
    texture: Option<&'a Rgb8>,
    vnormals: Option<Vec<Vector3<f64>>>,
}

impl<'a> ShadeData<'a> {
    fn new(p: &Prepared<'a>, opts: &RenderOptions) -> Self {
        let mesh = p.mesh;
        let nv = mesh.vertices.len();
        let colors = mesh.colors.as_ref().filter(|c| c.len() == nv);
        let uvs = mesh.uvs.as_ref().filter(|c| c.len() == nv);
        let texture = mesh.texture.as_ref().filter(|_| uvs.is_some());
        let uvs = uvs.filter(|_| texture.is_some());
        let vnormals = mesh
            .normals
            .as_ref()
            .filter(|n| n.len() == nv && opts.smooth_shading)
            .map(|ns| ns.iter().map(|n| p.pose.r * dks_geom::v3(n)).collect());
        ShadeData { colors, uvs, texture, vnormals }
    }
}

/// The corners of a visible triangle as the shader needs them: mesh vertex indices
/// (in [`Tri`] order), their inverse camera depths (1/m) and the face normal turned
/// towards the camera (unnormalised, camera frame) — the same values [`Tri::new`]
/// computes, without the edge equations.
struct ShadeTri {
    ci: [usize; 3],
    iz: [f64; 3],
    n: Vector3<f64>,
}

impl ShadeTri {
    /// Face `fi` of `p`, corners swapped as the rasterizer did (`swapped`); `None`
    /// for a bad face or vertex index.
    fn new(p: &Prepared, fi: usize, swapped: bool) -> Option<Self> {
        let f = p.mesh.faces.get(fi)?;
        let [i0, i1, i2] = f.map(|i| i as usize);
        let (pa, pb, pc) = (p.cam.get(i0)?, p.cam.get(i1)?, p.cam.get(i2)?);
        let mut n = (pb - pa).cross(&(pc - pa));
        if n.dot(pa) > 0.0 {
            n = -n;
        }
        let ci = if swapped { [i0, i2, i1] } else { [i0, i1, i2] };
        let iz = ci.map(|i| p.proj[i].iz);
        Some(ShadeTri { ci, iz, n })
    }
}

/// Colour (0–255 scale, before rounding) of the visible triangle `tri` of an
/// instance at pixel centre `(pu, pv)` of intrinsics `k`, where the rasterizer found
/// barycentric weights `[b0, b1, b2]` and z-depth `z` (m): perspective-correct
/// albedo × texture, Lambert-shaded.
#[allow(clippy::too_many_arguments)]
fn shade_object(
    k: &Intrinsics,
    sd: &ShadeData,
    tri: &ShadeTri,
    opts: &RenderOptions,
    light_dir: &Vector3<f64>,
    (pu, pv): (f64, f64),
    [b0, b1, b2]: [f64; 3],
    z: f64,
) -> [f32; 3] {
    let face_n = tri.n.try_normalize(1e-30).unwrap_or_else(Vector3::zeros);
    // Depth-divided attributes per corner: albedo rgb, uv, normal.
    let at: [[f64; 8]; 3] = [0, 1, 2].map(|j| {
        let vi = tri.ci[j];
        let col = sd.colors.map_or([180u8; 3], |c| c[vi]);
        let uv = sd.uvs.map_or([0.0; 2], |u| u[vi]);
        let nn = sd.vnormals.as_ref().map_or(face_n, |ns| ns[vi]);
        let r = [
            col[0] as f64,
            col[1] as f64,
            col[2] as f64,
            uv[0] as f64,
            uv[1] as f64,
            nn.x,
            nn.y,
            nn.z,
        ];
        r.map(|x| x * tri.iz[j])
    });
    let it = |m: usize| (b0 * at[0][m] + b1 * at[1][m] + b2 * at[2][m]) * z;
    let mut alb = [it(0), it(1), it(2)];
    if let (Some(tex), true) = (sd.texture, sd.uvs.is_some()) {
        let tc = sample_bilinear(tex, it(3), it(4));
        for ch in 0..3 {
            alb[ch] *= tc[ch] * (1.0 / 255.0);
        }
    }
    let mut nn = if sd.vnormals.is_some() {
        Vector3::new(it(5), it(6), it(7)).try_normalize(1e-12).unwrap_or(face_n)
    } else {
        face_n
    };
    let p = Vector3::new((pu - k.cx) * (1.0 / k.fx) * z, (pv - k.cy) * (1.0 / k.fy) * z, z);
    if nn.dot(&p) > 0.0 {
        nn = -nn;
    }
    let s = shade(&nn, &p, &opts.light, light_dir, &opts.point_light);
    let spec = if opts.light.specular > 0.0 {
        // Half vector between the light and the view direction (towards the camera).
        let view = -p.try_normalize(1e-12).unwrap_or_else(Vector3::z);
        let h = (light_dir + view).try_normalize(1e-12).unwrap_or(view);
        opts.light.specular * nn.dot(&h).max(0.0).powf(opts.light.shininess)
    } else {
        0.0
    };
    [0, 1, 2].map(|ch| (alb[ch] * s[ch] + spec * opts.light.color[ch]) as f32)
}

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

/// `x.rem_euclid(1.0)` (in `[0, 1]`, bit for bit) without the libm `fmod` call: for
/// |x| < 2⁵² `x − ⌊x⌋` is the same exact value rounded once; larger finite values
/// are integers (→ 0).
#[inline]
fn frac(x: f64) -> f64 {
    if x.abs() < 4_503_599_627_370_496.0 {
        x - floor_i64(x) as f64
    } else {
        x.rem_euclid(1.0)
    }
}

/// `x.floor() as i64` without a libm call (the baseline x86-64 target has no
/// rounding instruction); exact for |x| < 2⁶³.
#[inline]
fn floor_i64(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x {
        i - 1
    } else {
        i
    }
}

/// Deterministic hash of an integer lattice point to [0, 1).
fn hash01(x: i64, y: i64, seed: u32) -> f64 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (seed as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Smooth value noise in [0, 1) at `(x, y)` (lattice units).
fn value_noise(x: f64, y: f64, seed: u32) -> f64 {
    let (xi, yi) = (floor_i64(x), floor_i64(y));
    let (fx, fy) = (x - xi as f64, y - yi as f64);
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (s(fx), s(fy));
    let a = hash01(xi, yi, seed);
    let b = hash01(xi + 1, yi, seed);
    let c = hash01(xi, yi + 1, seed);
    let d = hash01(xi + 1, yi + 1, seed);
    let top = a + (b - a) * sx;
    let bot = c + (d - c) * sx;
    top + (bot - top) * sy
}

/// The ground plane's ray geometry and shading for one set of intrinsics.
struct PlaneShade<'a> {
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
    fn new(k: &Intrinsics, gp: &'a GroundPlane<'a>, light: &Light) -> Self {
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
    fn color(&self, u: f64, v: f64, z: f64) -> [f32; 3] {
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
        };
        let inv_noise = self.inv_noise;
        let nz = hash01(floor_i64(px * inv_noise), floor_i64(py * inv_noise), self.gp.noise_seed);
        let m = 1.0 + self.gp.noise_amp * (2.0 * nz - 1.0);
        [0, 1, 2].map(|c| (base[c] * m * self.sh[c]) as f32)
    }
}

/// Writes the ground plane's depth into the whole target (before any object; only
/// the samples of active pixels in a restricted supersampled pass).
fn draw_plane_depth(k: &Intrinsics, gp: &GroundPlane, t: &mut Target) {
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
fn backdrop_color(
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
            let n = 0.65 * value_noise(x * s, y * s, seed)
                + 0.35 * value_noise(x * s * 4.0, y * s * 4.0, seed ^ 0x5bd1);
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

/// Deferred shading of a rendered target: the colour of target pixel `idx` from the
/// visibility buffer (object), the depth (plane) or the backdrop.
struct Shader<'a, 'b> {
    k: Intrinsics,
    opts: &'b RenderOptions<'a>,
    prepared: &'b [Prepared<'a>],
    shade: &'b [ShadeData<'a>],
    plane: Option<PlaneShade<'b>>,
    light_dir: Vector3<f64>,
    scale: f64,
    out_w: usize,
    out_h: usize,
    /// The last triangle set up (neighbouring pixels mostly share it).
    last: Option<(u64, Option<ShadeTri>)>,
}

impl Shader<'_, '_> {
    fn pixel(&mut self, t: &Target, idx: usize) -> [f32; 3] {
        let (i, j) = ((idx % t.w) as i64, (idx / t.w) as i64);
        let (x, y) = (t.ou + i, t.ov + j);
        let code = t.prim[idx];
        if code != NO_PRIM {
            let (ii, fi) = ((code >> 32) as usize, (code & 0x7FFF_FFFF) as usize);
            if self.last.as_ref().is_none_or(|(c, _)| *c != code) {
                let swapped = code & (1 << 31) != 0;
                let tri = self.prepared.get(ii).and_then(|p| ShadeTri::new(p, fi, swapped));
                self.last = Some((code, tri));
            }
            if let Some((_, Some(tri))) = &self.last {
                return shade_object(
                    &self.k,
                    &self.shade[ii],
                    tri,
                    self.opts,
                    &self.light_dir,
                    (x as f64, y as f64),
                    t.bary[idx],
                    t.depth[idx],
                );
            }
        }
        let z = t.depth[idx];
        match &self.plane {
            Some(ps) if z < f64::INFINITY => ps.color(x as f64, y as f64, z),
            _ => backdrop_color(
                &self.opts.backdrop,
                self.opts.empty_rgb,
                self.scale,
                self.out_w,
                self.out_h,
                x,
                y,
            ),
        }
    }
}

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

/// Renders the instances (and the optional ground plane) into `k.width × k.height`
/// images. Instances with `instance_id == 0` are drawn but indistinguishable from the
/// background in [`RenderOutput::instance`].
pub fn render(k: &Intrinsics, instances: &[RenderInstance], opts: &RenderOptions) -> RenderOutput {
    render_impl(k, instances, opts, None).0
}

/// [`render`] and [`render_full_masks`] in one go, with identical results: the full
/// silhouettes of instances whose projection lies inside the image are taken from the
/// coverage of the main pass (no extra rasterization); only truncated instances are
/// rendered again on the 3W × 3H canvas.
pub fn render_with_full_masks(
    k: &Intrinsics,
    instances: &[RenderInstance],
    opts: &RenderOptions,
) -> (RenderOutput, Vec<FullMask>) {
    let (out, masks) = render_impl(k, instances, opts, Some(instances.len()));
    (out, masks.unwrap_or_default())
}

/// As [`render_with_full_masks`], with full masks for the first `n_masked` instances
/// only (the others, e.g. distractors, are drawn and occlude but get no mask).
pub fn render_with_full_masks_of(
    k: &Intrinsics,
    instances: &[RenderInstance],
    n_masked: usize,
    opts: &RenderOptions,
) -> (RenderOutput, Vec<FullMask>) {
    let (out, masks) = render_impl(k, instances, opts, Some(n_masked.min(instances.len())));
    (out, masks.unwrap_or_default())
}

fn render_impl(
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

/// True when back-face culling is exact for `mesh`: after welding vertices with
/// bit-identical positions (texture seams duplicate them), every directed edge occurs
/// exactly once and its reverse exactly once (a closed, consistently oriented
/// surface), and every connected component encloses a positive signed volume
/// (outward-facing). For such a surface every camera ray that hits it enters through
/// a front face first, and the front faces' projections tile the silhouette (shared
/// edges are drawn once by the tie rule), so skipping the back faces changes neither
/// the silhouette nor the visible surface. Self-intersecting surfaces are not
/// detected. Cost: one sort of the 3·F directed edges.
pub fn is_closed_outward(mesh: &Mesh) -> bool {
    let nv = mesh.vertices.len();
    if mesh.faces.is_empty() || nv > u32::MAX as usize {
        return false;
    }
    // Weld: canonical index = first vertex with the same position bits.
    let mut by_pos: Vec<(u32, [u32; 3])> = mesh
        .vertices
        .iter()
        .enumerate()
        .map(|(i, p)| (i as u32, p.map(|c| if c == 0.0 { 0 } else { c.to_bits() })))
        .collect();
    by_pos.sort_unstable_by_key(|&(i, b)| (b, i));
    let mut canon = vec![0u32; nv];
    let mut first = 0usize;
    for j in 0..by_pos.len() {
        if by_pos[j].1 != by_pos[first].1 {
            first = j;
        }
        canon[by_pos[j].0 as usize] = by_pos[first].0;
    }
    // Undirected edge `(lo, hi)` with its direction bit (1: drawn lo → hi).
    let mut edges: Vec<(u32, u32, bool)> = Vec::with_capacity(3 * mesh.faces.len());
    for f in &mesh.faces {
        if f.iter().any(|&i| i as usize >= nv) {
            return false;
        }
        let [a, b, c] = f.map(|i| canon[i as usize]);
        if a == b || b == c || c == a {
            return false;
        }
        for (p, q) in [(a, b), (b, c), (c, a)] {
            edges.push((p.min(q), p.max(q), p < q));
        }
    }
    edges.sort_unstable();
    // Each undirected edge exactly twice, once in each direction.
    if !edges.len().is_multiple_of(2)
        || edges.chunks_exact(2).any(|e| (e[0].0, e[0].1) != (e[1].0, e[1].1) || e[0].2 == e[1].2)
    {
        return false;
    }
    // Connected components (union-find over welded vertices) and their volumes.
    let mut parent: Vec<u32> = (0..nv as u32).collect();
    fn root(parent: &mut [u32], mut x: u32) -> u32 {
        while parent[x as usize] != x {
            let g = parent[parent[x as usize] as usize];
            parent[x as usize] = g;
            x = g;
        }
        x
    }
    for &(a, b, _) in edges.iter().step_by(2) {
        let (ra, rb) = (root(&mut parent, a), root(&mut parent, b));
        if ra != rb {
            parent[ra.max(rb) as usize] = ra.min(rb);
        }
    }
    // Six times the signed volume per component root (`None`: no face there).
    let mut volume: Vec<Option<f64>> = vec![None; nv];
    let v = |i: u32| dks_geom::v3(&mesh.vertices[i as usize]);
    for f in &mesh.faces {
        let [a, b, c] = f.map(|i| canon[i as usize]);
        let r = root(&mut parent, a) as usize;
        *volume[r].get_or_insert(0.0) += v(a).dot(&v(b).cross(&v(c)));
    }
    volume.iter().all(|vol| vol.is_none_or(|x| x > 0.0))
}

/// Where an instance's projection can cover pixel centres.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Window {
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
fn projected_window(k: &Intrinsics, inst: &RenderInstance, opts: &RenderOptions) -> Window {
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
fn full_mask_in(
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

/// Full (unoccluded) silhouettes: each instance rendered alone, without the ground
/// plane and without shading, on a window of the 3W × 3H canvas (image in the middle)
/// that covers its projection. Same coverage rule as [`render`].
pub fn render_full_masks(
    k: &Intrinsics,
    instances: &[RenderInstance],
    opts: &RenderOptions,
) -> Vec<FullMask> {
    instances
        .iter()
        .enumerate()
        .map(|(ii, inst)| {
            let cull = opts.cull_instances.get(ii).copied().unwrap_or(false);
            full_mask_in(k, inst, cull, opts, projected_window(k, inst, opts))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::cube_sphere;
    use nalgebra::{Matrix3, Rotation3};

    fn k160() -> Intrinsics {
        // Deliberately off-centre principal point with fractional parts.
        Intrinsics { fx: 200.0, fy: 210.0, cx: 81.3, cy: 57.7, width: 160, height: 120 }
    }

    fn quad(x0: f32, y0: f32, x1: f32, y1: f32) -> Mesh {
        // Facing the camera (normal −z): (b − a) × (c − a) must point to −z.
        Mesh {
            vertices: vec![[x0, y0, 0.0], [x0, y1, 0.0], [x1, y1, 0.0], [x1, y0, 0.0]],
            faces: vec![[0, 1, 2], [0, 2, 3]],
            ..Default::default()
        }
    }

    fn translate(t: [f64; 3]) -> Pose {
        Pose::new(Matrix3::identity(), Vector3::new(t[0], t[1], t[2]))
    }

    #[test]
    fn fronto_parallel_square_is_exact() {
        let k = k160();
        let z0 = 0.6;
        let (x0, y0, x1, y1) = (-0.072f32, -0.05f32, 0.09f32, 0.06f32);
        let mesh = quad(x0, y0, x1, y1);
        let inst = RenderInstance { mesh: &mesh, pose: translate([0.0, 0.0, z0]), instance_id: 3 };
        let out = render(&k, &[inst], &RenderOptions::default());
        let (ua, ub) = (k.fx * x0 as f64 / z0 + k.cx, k.fx * x1 as f64 / z0 + k.cx);
        let (va, vb) = (k.fy * y0 as f64 / z0 + k.cy, k.fy * y1 as f64 / z0 + k.cy);
        // The edges really are at fractional pixel positions.
        for e in [ua, ub, va, vb] {
            assert!((e - e.round()).abs() > 0.05, "edge {e} too close to a pixel centre");
        }
        let mut covered = 0;
        for v in 0..k.height {
            for u in 0..k.width {
                let inside =
                    (u as f64) > ua && (u as f64) < ub && (v as f64) > va && (v as f64) < vb;
                let i = v * k.width + u;
                assert_eq!(out.instance[i] == 3, inside, "pixel ({u},{v})");
                if inside {
                    covered += 1;
                    assert!((out.depth.data[i] as f64 - z0).abs() < 1e-6);
                } else {
                    assert_eq!(out.depth.data[i], 0.0);
                }
            }
        }
        assert!(covered > 1000);
    }

    #[test]
    fn tilted_triangle_depth_matches_ray_plane_intersection() {
        let k = k160();
        let rot = Rotation3::from_euler_angles(0.6, -0.4, 0.3);
        let pose = Pose::new(*rot.matrix(), Vector3::new(0.01, -0.02, 0.5));
        let mesh = Mesh {
            vertices: vec![[-0.1, -0.08, 0.0], [0.12, -0.05, 0.0], [0.0, 0.1, 0.0]],
            faces: vec![[0, 1, 2]],
            ..Default::default()
        };
        let opts = RenderOptions { cull_backfaces: false, ..Default::default() };
        let out = render(&k, &[RenderInstance { mesh: &mesh, pose, instance_id: 1 }], &opts);
        let p: Vec<Vector3<f64>> = mesh.vertices.iter().map(|v| pose.apply_f32(v)).collect();
        let n = (p[1] - p[0]).cross(&(p[2] - p[0]));
        let mut covered = 0;
        for v in 0..k.height {
            for u in 0..k.width {
                let i = v * k.width + u;
                if out.instance[i] == 0 {
                    continue;
                }
                covered += 1;
                let d = Vector3::new((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy, 1.0);
                let z = n.dot(&p[0]) / n.dot(&d);
                assert!((out.depth.data[i] as f64 - z).abs() < 1e-5, "({u},{v})");
            }
        }
        assert!(covered > 500, "{covered}");
    }

    #[test]
    fn sphere_silhouette_matches_analytic_projection() {
        let k = k160();
        let r = 0.07;
        let c = Vector3::new(0.04, -0.03, 0.55);
        let mesh = cube_sphere(r, 24);
        let out = render(
            &k,
            &[RenderInstance { mesh: &mesh, pose: translate([c.x, c.y, c.z]), instance_id: 1 }],
            &RenderOptions::default(),
        );
        let (mut inter, mut uni) = (0usize, 0usize);
        let (mut sr, mut sa) = ([0.0f64; 2], [0.0f64; 2]);
        let (mut nr, mut na) = (0.0, 0.0);
        for v in 0..k.height {
            for u in 0..k.width {
                let d = Vector3::new((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy, 1.0);
                let disc = d.dot(&c).powi(2) - d.norm_squared() * (c.norm_squared() - r * r);
                let analytic = disc >= 0.0;
                let rendered = out.instance[v * k.width + u] == 1;
                inter += usize::from(analytic && rendered);
                uni += usize::from(analytic || rendered);
                if rendered {
                    sr[0] += u as f64;
                    sr[1] += v as f64;
                    nr += 1.0;
                    // Depth: the mesh lies inside the sphere, slightly behind it.
                    let z = (d.dot(&c) - disc.max(0.0).sqrt()) / d.norm_squared();
                    if analytic {
                        let dz = out.depth.data[v * k.width + u] as f64 - z;
                        assert!(dz > -1e-6, "mesh in front of the sphere at ({u},{v})");
                    }
                }
                if analytic {
                    sa[0] += u as f64;
                    sa[1] += v as f64;
                    na += 1.0;
                }
            }
        }
        let iou = inter as f64 / uni as f64;
        let off = ((sr[0] / nr - sa[0] / na).powi(2) + (sr[1] / nr - sa[1] / na).powi(2)).sqrt();
        assert!(iou >= 0.98, "IoU {iou}");
        assert!(off < 0.3, "centroid offset {off} px");
    }

    #[test]
    fn nearer_instance_wins_and_masks_agree() {
        let k = k160();
        let near = quad(-0.05, -0.05, 0.03, 0.03);
        let far = quad(-0.02, -0.03, 0.08, 0.06);
        let insts = [
            RenderInstance { mesh: &far, pose: translate([0.0, 0.0, 0.7]), instance_id: 2 },
            RenderInstance { mesh: &near, pose: translate([0.0, 0.0, 0.5]), instance_id: 1 },
        ];
        let opts = RenderOptions::default();
        let out = render(&k, &insts, &opts);
        let full = render_full_masks(&k, &insts, &opts);
        let mut overlap = 0;
        for i in 0..k.width * k.height {
            let (f_far, f_near) = (full[0].mask.data[i], full[1].mask.data[i]);
            let expect = if f_near {
                1
            } else if f_far {
                2
            } else {
                0
            };
            assert_eq!(out.instance[i], expect);
            let z = out.depth.data[i] as f64;
            match expect {
                1 => assert!((z - 0.5).abs() < 1e-6),
                2 => assert!((z - 0.7).abs() < 1e-6),
                _ => assert_eq!(z, 0.0),
            }
            overlap += usize::from(f_far && f_near);
        }
        assert!(overlap > 100);
        // Each full mask equals the instance rendered alone.
        for (j, inst) in insts.iter().enumerate() {
            let alone = render(&k, &[*inst], &opts);
            let m: Vec<bool> = alone.instance.iter().map(|&x| x != 0).collect();
            assert_eq!(m, full[j].mask.data);
            assert_eq!(full[j].px_count_all, full[j].mask.count() as u64);
        }
    }

    #[test]
    fn combined_render_equals_separate_render_and_full_masks() {
        let k = k160();
        let sphere = cube_sphere(0.06, 12);
        let near = quad(-0.05, -0.05, 0.03, 0.03);
        let insts = [
            // Inside the image, partly behind the quad.
            RenderInstance { mesh: &sphere, pose: translate([0.02, 0.0, 0.7]), instance_id: 1 },
            RenderInstance { mesh: &near, pose: translate([0.0, 0.0, 0.5]), instance_id: 2 },
            // Truncated by the left image border.
            RenderInstance { mesh: &sphere, pose: translate([-0.25, 0.01, 0.6]), instance_id: 3 },
            // Entirely outside the 3W × 3H canvas.
            RenderInstance { mesh: &sphere, pose: translate([3.0, 0.0, 0.6]), instance_id: 4 },
        ];
        for ss in [1, 2] {
            let opts =
                RenderOptions { cull_backfaces: false, supersample: ss, ..Default::default() };
            let (out, masks) = render_with_full_masks(&k, &insts, &opts);
            assert_eq!(out, render(&k, &insts, &opts));
            let sep = render_full_masks(&k, &insts, &opts);
            assert_eq!(masks, sep);
            assert!(masks[2].px_count_all > masks[2].mask.count() as u64, "truncated");
            assert!(masks[2].bbox.unwrap()[0] < 0);
            assert_eq!(masks[3].px_count_all, 0);
            assert!(masks[0].mask.count() > out.instance.iter().filter(|&&i| i == 1).count());
        }
    }

    #[test]
    fn closed_outward_test_accepts_closed_meshes_only() {
        let sphere = cube_sphere(0.06, 8);
        assert!(is_closed_outward(&sphere));
        // Inside out: closed but facing inwards.
        let mut inv = sphere.clone();
        inv.faces.iter_mut().for_each(|f| f.swap(1, 2));
        assert!(!is_closed_outward(&inv));
        // A seam: one face gets its own copy of a vertex (same position) → welded.
        let mut seam = sphere.clone();
        let v = seam.faces[0][0];
        seam.vertices.push(seam.vertices[v as usize]);
        seam.faces[0][0] = (seam.vertices.len() - 1) as u32;
        assert!(is_closed_outward(&seam));
        // A hole: one face removed.
        let mut open = sphere.clone();
        open.faces.pop();
        assert!(!is_closed_outward(&open));
        assert!(!is_closed_outward(&quad(-0.1, -0.1, 0.1, 0.1)));
        // Two closed components: fine; one of them inside out: not.
        let mut two = sphere.clone();
        let n = two.vertices.len() as u32;
        two.vertices.extend(sphere.vertices.iter().map(|p| [p[0] + 0.5, p[1], p[2]]));
        two.faces.extend(sphere.faces.iter().map(|f| f.map(|i| i + n)));
        assert!(is_closed_outward(&two));
        two.faces.iter_mut().skip(sphere.faces.len()).for_each(|f| f.swap(1, 2));
        assert!(!is_closed_outward(&two));
    }

    #[test]
    fn culling_closed_meshes_changes_nothing() {
        let k = k160();
        let sphere = cube_sphere(0.06, 12);
        let near = quad(-0.05, -0.05, 0.03, 0.03);
        let rot = Rotation3::from_euler_angles(0.4, -0.3, 0.9);
        let insts = [
            RenderInstance {
                mesh: &sphere,
                pose: Pose::new(*rot.matrix(), Vector3::new(0.02, 0.0, 0.7)),
                instance_id: 1,
            },
            RenderInstance { mesh: &near, pose: translate([0.0, 0.0, 0.5]), instance_id: 2 },
            // Truncated by the left image border (its full mask is rendered apart).
            RenderInstance { mesh: &sphere, pose: translate([-0.25, 0.01, 0.6]), instance_id: 3 },
        ];
        let cull = [true, false, true];
        for ss in [1, 2] {
            let plain =
                RenderOptions { cull_backfaces: false, supersample: ss, ..Default::default() };
            let culled = RenderOptions { cull_instances: &cull, ..plain };
            let a = render_with_full_masks(&k, &insts, &plain);
            let b = render_with_full_masks(&k, &insts, &culled);
            assert!(a.0.instance.contains(&1) && a.0.instance.contains(&3));
            assert_eq!(a, b, "ss {ss}");
            assert_eq!(
                render_full_masks(&k, &insts, &plain),
                render_full_masks(&k, &insts, &culled)
            );
        }
        // Culling an inside-out sphere keeps its far half: same silhouette, depth
        // one radius (at the centre) farther.
        let inv = {
            let mut m = sphere.clone();
            m.faces.iter_mut().for_each(|f| f.swap(1, 2));
            m
        };
        let one = [RenderInstance { mesh: &inv, pose: translate([0.0, 0.0, 0.7]), instance_id: 1 }];
        let wrong =
            RenderOptions { cull_backfaces: false, cull_instances: &[true], ..Default::default() };
        let far = render(&k, &one, &wrong);
        let near = render(&k, &one, &RenderOptions { cull_instances: &[], ..wrong });
        let mean = |o: &RenderOutput| {
            let z: Vec<f32> = o.depth.data.iter().copied().filter(|&z| z > 0.0).collect();
            z.iter().sum::<f32>() / z.len() as f32
        };
        assert_eq!(far.instance, near.instance);
        assert!(mean(&far) > mean(&near) + 0.05, "{} vs {}", mean(&far), mean(&near));
    }

    #[test]
    fn frac_equals_rem_euclid_bit_for_bit() {
        let mut vals = vec![0.0, -0.0, 1.0, -1.0, 0.5, -0.5, 1e-20, -1e-20, 2.5e15, -2.5e15, 1e300];
        vals.extend([4_503_599_627_370_495.5, -4_503_599_627_370_495.5, 4.6e18, -4.6e18]);
        let mut x = 0.123_456_789_f64;
        for _ in 0..10_000 {
            x = (x * 3.987_654_321 + 0.577).rem_euclid(1.0);
            vals.push((x - 0.5) * 37.0);
            vals.push((x - 0.5) * 1e-6);
            vals.push((x - 0.5) * 1e12);
        }
        for v in vals {
            let (a, b) = (frac(v), v.rem_euclid(1.0));
            // -0.0 and 0.0 are the same texel coordinate.
            assert!(a == b && (a != 0.0 || b == 0.0), "{v}: {a} vs {b}");
            assert_eq!(a.to_bits() & !(1 << 63), b.to_bits() & !(1 << 63), "{v}");
        }
    }

    #[test]
    fn texture_lookup_stays_in_range_for_far_out_uvs() {
        let tex = Rgb8 {
            width: 3,
            height: 2,
            data: vec![10, 20, 30, 200, 100, 50, 0, 255, 0, 90, 90, 90, 250, 5, 128, 60, 70, 80],
        };
        let (lo, hi) = (0.0, 255.0);
        for &(u, v) in &[
            (0.3, 0.6),
            (1.3, -0.4),
            (-7.25, 3.5),
            (1e20, 0.5),
            (-1e20, 0.5),
            (0.5, 3e19),
            (-9.3e18, -9.3e18),
        ] {
            let c = sample_bilinear(&tex, u, v);
            assert!(c.iter().all(|x| x.is_finite() && *x >= lo && *x <= hi), "({u}, {v}) → {c:?}");
        }
        // Wrapping: whole-number shifts of the UVs give the same texel mix.
        let a = sample_bilinear(&tex, 0.3, 0.6);
        let b = sample_bilinear(&tex, 4.3, -2.4);
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-9), "{a:?} {b:?}");
    }

    #[test]
    fn shared_edges_have_no_cracks_or_double_hits() {
        // A fan of thin triangles around a point; every covered pixel centre must be
        // hit exactly once, including centres exactly on the shared edges.
        let k = Intrinsics { fx: 100.0, fy: 100.0, cx: 40.0, cy: 30.0, width: 80, height: 60 };
        let n: u32 = 7;
        let mut vertices = vec![[0.0f32, 0.0, 0.0]];
        for i in 0..n {
            let a = std::f64::consts::TAU * i as f64 / n as f64;
            vertices.push([(0.2 * a.cos()) as f32, (0.2 * a.sin()) as f32, 0.0]);
        }
        // The edge to the vertex at angle 0 runs along the pixel-centre row v = 30.
        let faces: Vec<[u32; 3]> = (0..n).map(|i| [0, 1 + (i + 1) % n, 1 + i]).collect();
        let mesh = Mesh { vertices, faces, ..Default::default() };
        let pose = translate([0.0, 0.0, 1.0]);
        let opts = RenderOptions { cull_backfaces: false, ..Default::default() };
        let mut hits = vec![0u32; k.width * k.height];
        for f in &mesh.faces {
            let one =
                Mesh { vertices: mesh.vertices.clone(), faces: vec![*f], ..Default::default() };
            let out = render(&k, &[RenderInstance { mesh: &one, pose, instance_id: 1 }], &opts);
            for (h, &id) in hits.iter_mut().zip(&out.instance) {
                *h += u32::from(id != 0);
            }
        }
        let all = render(&k, &[RenderInstance { mesh: &mesh, pose, instance_id: 1 }], &opts);
        for (i, h) in hits.iter().enumerate() {
            assert!(*h <= 1, "pixel {i} drawn {h} times");
            assert_eq!(*h == 1, all.instance[i] != 0);
        }
        // The centre pixel (40, 30) is a vertex shared by all triangles: drawn once.
        assert_eq!(hits[30 * 80 + 40], 1);
    }

    #[test]
    fn ground_plane_depth_is_exact_and_textured() {
        let k = k160();
        // Camera 0.6 m above the plane, looking 50° down.
        let tilt = 50f64.to_radians();
        let eye = Vector3::new(0.0, -0.6 / tilt.tan(), 0.6);
        let f = (-eye).normalize();
        let right = f.cross(&Vector3::z()).normalize();
        let down = f.cross(&right);
        let r = Matrix3::from_rows(&[right.transpose(), down.transpose(), f.transpose()]);
        let w2c = Pose::new(r, -(r * eye));
        let gp = GroundPlane::checker(w2c, 3.0, [200, 200, 200], [60, 60, 60], 0.05, 0.1, 0.02, 7);
        let opts = RenderOptions { background: Some(gp), ..Default::default() };
        let out = render(&k, &[], &opts);
        let c2w = w2c.inverse();
        for v in (0..k.height).step_by(7) {
            for u in (0..k.width).step_by(5) {
                let z = out.depth.data[v * k.width + u] as f64;
                assert!(z > 0.0);
                let p = c2w.apply(&k.backproject(u as f64, v as f64, z));
                assert!(p.z.abs() < 1e-6, "point off the plane by {}", p.z);
            }
        }
        let mut cols: Vec<[u8; 3]> =
            (0..k.width * k.height).map(|i| out.rgb.get(i % k.width, i / k.width)).collect();
        cols.sort();
        cols.dedup();
        assert!(cols.len() > 20);
    }
}
