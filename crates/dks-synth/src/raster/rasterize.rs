//! Triangle setup (projection, canonical edge equations, tie rule) and z-buffer
//! rasterization of one instance into a [`Target`].

use dks_geom::{Intrinsics, Mesh, Pose};
use nalgebra::Vector3;

use super::sampling::floor_i64;
use super::target::Target;
use super::{RenderInstance, RenderOptions};

/// Projected vertex: pixel coordinates, camera z (m) and its inverse (1/m).
#[derive(Clone, Copy)]
pub(super) struct PVert {
    u: f64,
    v: f64,
    z: f64,
    pub(super) iz: f64,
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

/// An instance with its vertices in the camera frame and projected (for one set of
/// intrinsics).
pub(super) struct Prepared<'a> {
    pub(super) mesh: &'a Mesh,
    pub(super) pose: Pose,
    instance_id: u16,
    /// Camera-frame vertices (m).
    pub(super) cam: Vec<Vector3<f64>>,
    /// Projected vertices (pixels; NaN behind the camera).
    pub(super) proj: Vec<PVert>,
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
    pub(super) fn new(k: &Intrinsics, inst: &RenderInstance<'a>) -> Self {
        let cam: Vec<Vector3<f64>> =
            inst.mesh.vertices.iter().map(|p| inst.pose.apply_f32(p)).collect();
        let proj = project_all(k, &cam);
        Prepared { mesh: inst.mesh, pose: inst.pose, instance_id: inst.instance_id, cam, proj }
    }

    /// The same instance projected with other intrinsics (the supersampled pass).
    pub(super) fn reprojected(&self, k: &Intrinsics) -> Self {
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
pub(super) struct Tri {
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
pub(super) fn raster_instance(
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
