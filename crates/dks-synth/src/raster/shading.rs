//! Deferred shading: per-instance shading inputs, the Lambert / Blinn-Phong colour
//! of a visible triangle, and the per-pixel shader over a visibility buffer.

use dks_geom::{Intrinsics, Rgb8};
use nalgebra::Vector3;

use super::background::{backdrop_color, PlaneShade};
use super::rasterize::Prepared;
use super::sampling::sample_bilinear;
use super::target::{Target, NO_PRIM};
use super::{Light, PointLight, RenderOptions};

// Doc links only.
#[cfg(doc)]
use super::rasterize::Tri;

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

/// Per-instance shading inputs: vertex colours, UVs with their texture, rotated
/// vertex normals (each only when present and consistent).
pub(super) struct ShadeData<'a> {
    colors: Option<&'a Vec<[u8; 3]>>,
    uvs: Option<&'a Vec<[f32; 2]>>,
    texture: Option<&'a Rgb8>,
    vnormals: Option<Vec<Vector3<f64>>>,
}

impl<'a> ShadeData<'a> {
    pub(super) fn new(p: &Prepared<'a>, opts: &RenderOptions) -> Self {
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
pub(super) struct ShadeTri {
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

/// Deferred shading of a rendered target: the colour of target pixel `idx` from the
/// visibility buffer (object), the depth (plane) or the backdrop.
pub(super) struct Shader<'a, 'b> {
    pub(super) k: Intrinsics,
    pub(super) opts: &'b RenderOptions<'a>,
    pub(super) prepared: &'b [Prepared<'a>],
    pub(super) shade: &'b [ShadeData<'a>],
    pub(super) plane: Option<PlaneShade<'b>>,
    pub(super) light_dir: Vector3<f64>,
    pub(super) scale: f64,
    pub(super) out_w: usize,
    pub(super) out_h: usize,
    /// The last triangle set up (neighbouring pixels mostly share it).
    pub(super) last: Option<(u64, Option<ShadeTri>)>,
}

impl Shader<'_, '_> {
    pub(super) fn pixel(&mut self, t: &Target, idx: usize) -> [f32; 3] {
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
