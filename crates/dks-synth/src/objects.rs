//! Procedurally generated, textured test objects and their BOP/FFB6D side files.
//!
//! Every mesh is in metres, in its model frame with the origin at the centre of its
//! axis-aligned bounding box, a closed surface (every edge shared by exactly two
//! faces, consistently oriented) with outward counter-clockwise faces (the
//! right-hand normal `(b − a) × (c − a)` points out of the solid). Colours are
//! per-vertex sRGB values computed from procedural patterns of the vertex position,
//! on a densely tessellated surface, so the colour varies across the surface.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use dks_geom::{Mesh, Pose};
use nalgebra::{Matrix3, Vector3};
use point_sampling::farthest_point_sampling;
use rgbd_io::{ContinuousSym, LengthUnit, ModelInfo, ObjectModel};

use crate::SynthError;

/// One built-in object: its BOP id, a short name, the mesh (m, origin at the bbox
/// centre) and its symmetries (model frame, used for `models_info.json`).
#[derive(Debug, Clone)]
pub struct BuiltinObject {
    pub obj_id: u32,
    pub name: &'static str,
    pub mesh: Mesh,
    /// True when the object (shape *and* texture) has a symmetry.
    pub symmetric: bool,
    /// Discrete symmetry transforms (model frame, metres).
    pub symmetries_discrete: Vec<Pose>,
    /// Continuous symmetries: rotation axis and a point on it (model frame, metres).
    pub symmetries_continuous: Vec<ContinuousSym>,
}

impl BuiltinObject {
    /// The BOP `models_info.json` entry of this object (metres).
    pub fn model_info(&self) -> ModelInfo {
        let (lo, hi) = self.mesh.bbox();
        ModelInfo {
            diameter: self.mesh.diameter(),
            min: [lo[0] as f64, lo[1] as f64, lo[2] as f64],
            size: [(hi[0] - lo[0]) as f64, (hi[1] - lo[1]) as f64, (hi[2] - lo[2]) as f64],
            symmetries_discrete: self.symmetries_discrete.clone(),
            symmetries_continuous: self.symmetries_continuous.clone(),
        }
    }

    /// This object as an [`ObjectModel`] (mesh plus `models_info` entry).
    pub fn to_object_model(&self) -> ObjectModel {
        ObjectModel { obj_id: self.obj_id, mesh: self.mesh.clone(), info: self.model_info() }
    }
}

/// The built-in objects (ids 1..=7), all 5–15 cm across: an L-shaped block, a mug with
/// a handle, a striped box, a wedge, a dumbbell with a bump, a ring and a plain
/// uniformly coloured can (the only symmetric one: continuous about z, plus the
/// 180° flip about x). Deterministic.
pub fn builtin_objects() -> Vec<BuiltinObject> {
    let asym = |obj_id, name, mesh| BuiltinObject {
        obj_id,
        name,
        mesh,
        symmetric: false,
        symmetries_discrete: Vec::new(),
        symmetries_continuous: Vec::new(),
    };
    let flip_x =
        Pose::new(Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0), Vector3::zeros());
    vec![
        asym(1, "l_block", l_block()),
        asym(2, "mug", mug()),
        asym(3, "striped_box", striped_box()),
        asym(4, "wedge", wedge()),
        asym(5, "dumbbell", dumbbell()),
        asym(6, "ring", ring()),
        BuiltinObject {
            obj_id: 7,
            name: "can",
            mesh: can(),
            symmetric: true,
            symmetries_discrete: vec![flip_x],
            symmetries_continuous: vec![ContinuousSym { axis: [0.0, 0.0, 1.0], offset: [0.0; 3] }],
        },
    ]
}

/// `n` keypoints (model frame, m) by farthest point sampling over the mesh vertices,
/// starting at the vertex farthest from the bbox centre (first such index on ties).
/// Deterministic; fewer than `n` when the mesh has fewer vertices.
pub fn fps_keypoints(mesh: &Mesh, n: usize) -> Vec<[f64; 3]> {
    if mesh.vertices.is_empty() || n == 0 {
        return Vec::new();
    }
    let c = bbox_center(mesh);
    let mut start = 0usize;
    let mut best = f64::NEG_INFINITY;
    for (i, v) in mesh.vertices.iter().enumerate() {
        let d = (0..3).map(|k| (v[k] as f64 - c[k]).powi(2)).sum::<f64>();
        if d > best {
            best = d;
            start = i;
        }
    }
    farthest_point_sampling(&mesh.vertices, n, start)
        .into_iter()
        .map(|i| {
            let v = mesh.vertices[i];
            [v[0] as f64, v[1] as f64, v[2] as f64]
        })
        .collect()
}

/// The 8 corners of the mesh's axis-aligned bounding box (m); corner `i` takes the
/// max along x if bit 0 of `i` is set, along y for bit 1 and along z for bit 2.
pub fn bbox_corners(mesh: &Mesh) -> [[f64; 3]; 8] {
    let (lo, hi) = mesh.bbox();
    let mut out = [[0.0; 3]; 8];
    for (i, c) in out.iter_mut().enumerate() {
        for k in 0..3 {
            c[k] = if (i >> k) & 1 == 1 { hi[k] as f64 } else { lo[k] as f64 };
        }
    }
    out
}

fn bbox_center(mesh: &Mesh) -> [f64; 3] {
    let (lo, hi) = mesh.bbox();
    [0, 1, 2].map(|k| 0.5 * (lo[k] as f64 + hi[k] as f64))
}

/// Writes the built-in objects under `dir`:
/// `models/obj_%06d.ply` (mm, with vertex colours), `models/models_info.json`,
/// `keypoints/obj_%06d_8_kps.txt` (8 FPS keypoints, m), `keypoints/obj_%06d_corners.txt`
/// (8 bbox corners, m), `keypoints/obj_%06d_center.txt` (mean of the corners, m) and
/// `objects.json` (`[{"obj_id", "name", "symmetric"}]`). Returns the objects as models.
pub fn write_builtin_objects(dir: &Path) -> Result<Vec<ObjectModel>, SynthError> {
    let objects = builtin_objects();
    let models: Vec<ObjectModel> = objects.iter().map(BuiltinObject::to_object_model).collect();
    write_models_dir(&dir.join("models"), &models)?;
    let kp_dir = dir.join("keypoints");
    for o in &objects {
        let id = o.obj_id;
        let kps = fps_keypoints(&o.mesh, 8);
        rgbd_io::write_keypoints_txt(&kp_dir.join(format!("obj_{id:06}_8_kps.txt")), &kps)?;
        let corners = bbox_corners(&o.mesh);
        rgbd_io::write_keypoints_txt(&kp_dir.join(format!("obj_{id:06}_corners.txt")), &corners)?;
        let mut center = [0.0; 3];
        for c in &corners {
            for k in 0..3 {
                center[k] += c[k] / 8.0;
            }
        }
        rgbd_io::write_keypoints_txt(&kp_dir.join(format!("obj_{id:06}_center.txt")), &[center])?;
    }
    let list: Vec<serde_json::Value> = objects
        .iter()
        .map(|o| serde_json::json!({"obj_id": o.obj_id, "name": o.name, "symmetric": o.symmetric}))
        .collect();
    let text = serde_json::to_string_pretty(&list)?;
    rgbd_io::atomic_write(&dir.join("objects.json"), text.as_bytes())?;
    Ok(models)
}

/// One object of an objects directory written by [`write_objects_dir`].
#[derive(Debug, Clone)]
pub struct NamedModel {
    pub name: String,
    pub symmetric: bool,
    pub model: ObjectModel,
}

/// Writes an objects directory (the layout `dkspose` reads: `models/obj_%06d.ply` in mm
/// and `models_info.json`, `keypoints/obj_%06d_{8_kps,corners,center}.txt` in metres,
/// `objects.json` with names and symmetry flags) for any meshes. Keypoints are 8
/// farthest points of a dense surface sample ([`crate::keypoints::surface_fps_keypoints`],
/// seed `kp_seed`); the centre is the mean of the bounding-box corners, as in FFB6D.
/// Errors name a mesh without faces (keypoints need a surface).
pub fn write_objects_dir(
    dir: &Path,
    objects: &[NamedModel],
    kp_seed: u64,
) -> Result<(), SynthError> {
    if let Some(o) = objects.iter().find(|o| o.model.mesh.faces.is_empty()) {
        return Err(SynthError::InvalidConfig(format!(
            "object '{}' has no faces: an objects directory needs triangle meshes",
            o.name
        )));
    }
    let models: Vec<ObjectModel> = objects.iter().map(|o| o.model.clone()).collect();
    write_models_dir(&dir.join("models"), &models)?;
    let kp_dir = dir.join("keypoints");
    for o in objects {
        let (id, mesh) = (o.model.obj_id, &o.model.mesh);
        let kps = crate::keypoints::surface_fps_keypoints(mesh, 8, kp_seed);
        rgbd_io::write_keypoints_txt(&kp_dir.join(format!("obj_{id:06}_8_kps.txt")), &kps)?;
        let corners = bbox_corners(mesh);
        rgbd_io::write_keypoints_txt(&kp_dir.join(format!("obj_{id:06}_corners.txt")), &corners)?;
        let center = [0, 1, 2].map(|k| corners.iter().map(|c| c[k]).sum::<f64>() / 8.0);
        rgbd_io::write_keypoints_txt(&kp_dir.join(format!("obj_{id:06}_center.txt")), &[center])?;
    }
    let list: Vec<serde_json::Value> = objects
        .iter()
        .map(|o| {
            serde_json::json!({"obj_id": o.model.obj_id, "name": o.name, "symmetric": o.symmetric})
        })
        .collect();
    let text = serde_json::to_string_pretty(&list)?;
    rgbd_io::atomic_write(&dir.join("objects.json"), text.as_bytes())?;
    Ok(())
}

/// Writes `models_dir/obj_%06d.ply` (mm, binary) and `models_dir/models_info.json`.
pub(crate) fn write_models_dir(
    models_dir: &Path,
    models: &[ObjectModel],
) -> Result<(), SynthError> {
    let mut infos = BTreeMap::new();
    for m in models {
        let path = models_dir.join(format!("obj_{:06}.ply", m.obj_id));
        rgbd_io::write_ply(&path, &m.mesh, LengthUnit::Millimetre)?;
        infos.insert(m.obj_id, m.info.clone());
    }
    rgbd_io::write_models_info(&models_dir.join("models_info.json"), &infos)?;
    Ok(())
}

// ---------------------------------------------------------------------------------
// Surface builders. Each returns a closed, outward-oriented triangle surface.
// ---------------------------------------------------------------------------------

/// A mesh under construction: vertices (m, f64) and faces.
#[derive(Default)]
struct Builder {
    v: Vec<[f64; 3]>,
    f: Vec<[u32; 3]>,
}

impl Builder {
    /// Appends another closed surface (a separate component).
    fn append(&mut self, other: Builder) {
        let off = self.v.len() as u32;
        self.v.extend(other.v);
        self.f.extend(other.f.into_iter().map(|t| t.map(|i| i + off)));
    }

    /// Applies `p ↦ r·p + t` to every vertex (r must be a proper rotation).
    fn transform(&mut self, r: &Matrix3<f64>, t: [f64; 3]) {
        for p in &mut self.v {
            let q = r * Vector3::new(p[0], p[1], p[2]);
            *p = [q.x + t[0], q.y + t[1], q.z + t[2]];
        }
    }

    /// Finishes the mesh: colours from `color(p)` at the original positions, then
    /// the vertices are shifted so that the bbox centre is the origin.
    fn finish(self, color: impl Fn([f64; 3]) -> [u8; 3]) -> Mesh {
        let colors: Vec<[u8; 3]> = self.v.iter().map(|p| color(*p)).collect();
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in &self.v {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let c = [0, 1, 2].map(|k| 0.5 * (lo[k] + hi[k]));
        let vertices =
            self.v.iter().map(|p| [0, 1, 2].map(|k| (p[k] - c[k]) as f32)).collect::<Vec<_>>();
        Mesh { vertices, faces: self.f, colors: Some(colors), ..Default::default() }
    }
}

/// Boundary surface of a union of lattice cells: cell `(i, j, k)` (`i < n[0]` …) is
/// solid when `occ(i, j, k)`; lattice point `(i, j, k)` (`i ≤ n[0]` …) is placed at
/// `map([i, j, k])`. Shared lattice points give a watertight surface as long as no
/// two solid cells touch only along an edge or a corner.
fn voxel_surface(
    n: [usize; 3],
    occ: impl Fn(usize, usize, usize) -> bool,
    map: impl Fn([f64; 3]) -> [f64; 3],
) -> Builder {
    let solid = |c: [i64; 3]| {
        (0..3).all(|a| c[a] >= 0 && (c[a] as usize) < n[a])
            && occ(c[0] as usize, c[1] as usize, c[2] as usize)
    };
    let mut b = Builder::default();
    let mut index: HashMap<[i64; 3], u32> = HashMap::new();
    let mut vid = |p: [i64; 3], b: &mut Builder| -> u32 {
        *index.entry(p).or_insert_with(|| {
            b.v.push(map([p[0] as f64, p[1] as f64, p[2] as f64]));
            (b.v.len() - 1) as u32
        })
    };
    for i in 0..n[0] as i64 {
        for j in 0..n[1] as i64 {
            for k in 0..n[2] as i64 {
                let c = [i, j, k];
                if !solid(c) {
                    continue;
                }
                for a in 0..3 {
                    for s in [1i64, -1] {
                        let mut nb = c;
                        nb[a] += s;
                        if solid(nb) {
                            continue;
                        }
                        let (ab, ac) = ((a + 1) % 3, (a + 2) % 3);
                        let mut corners = [[0i64; 3]; 4];
                        for (q, (db, dc)) in
                            [(0, 0), (1, 0), (1, 1), (0, 1)].into_iter().enumerate()
                        {
                            let mut p = c;
                            p[a] += i64::from(s > 0);
                            p[ab] += db;
                            p[ac] += dc;
                            corners[q] = p;
                        }
                        let id = corners.map(|p| vid(p, &mut b));
                        if s > 0 {
                            b.f.push([id[0], id[1], id[2]]);
                            b.f.push([id[0], id[2], id[3]]);
                        } else {
                            b.f.push([id[0], id[2], id[1]]);
                            b.f.push([id[0], id[3], id[2]]);
                        }
                    }
                }
            }
        }
    }
    b
}

/// Surface of revolution about z. `profile` = `(r, z)` points from the bottom pole
/// (`r = 0`) to the top pole (`r = 0`), traversed so that the solid is on the left
/// when going up the outside; `nseg` segments around; the radius of ring `i` at angle
/// `φ` is scaled by `radial(i, φ)`.
fn lathe(profile: &[(f64, f64)], nseg: usize, radial: impl Fn(usize, f64) -> f64) -> Builder {
    let m = profile.len();
    let mut b = Builder::default();
    b.v.push([0.0, 0.0, profile[0].1]);
    for (i, &(r, z)) in profile.iter().enumerate().take(m - 1).skip(1) {
        for j in 0..nseg {
            let phi = std::f64::consts::TAU * j as f64 / nseg as f64;
            let rr = r * radial(i, phi);
            b.v.push([rr * phi.cos(), rr * phi.sin(), z]);
        }
    }
    b.v.push([0.0, 0.0, profile[m - 1].1]);
    let ring = |i: usize, j: usize| (1 + (i - 1) * nseg + j % nseg) as u32;
    let top = (b.v.len() - 1) as u32;
    for j in 0..nseg {
        b.f.push([0, ring(1, j + 1), ring(1, j)]);
        b.f.push([top, ring(m - 2, j), ring(m - 2, j + 1)]);
    }
    for i in 1..m - 2 {
        for j in 0..nseg {
            let (a, bb, c, d) = (ring(i, j), ring(i, j + 1), ring(i + 1, j + 1), ring(i + 1, j));
            b.f.push([a, bb, c]);
            b.f.push([a, c, d]);
        }
    }
    b
}

/// Torus in the xy plane about z: major radius `big`, tube radius `small` (m).
fn torus(big: f64, small: f64, nu: usize, nv: usize) -> Builder {
    let mut b = Builder::default();
    for i in 0..nu {
        let u = std::f64::consts::TAU * i as f64 / nu as f64;
        for j in 0..nv {
            let w = std::f64::consts::TAU * j as f64 / nv as f64;
            let rr = big + small * w.cos();
            b.v.push([rr * u.cos(), rr * u.sin(), small * w.sin()]);
        }
    }
    let id = |i: usize, j: usize| ((i % nu) * nv + j % nv) as u32;
    for i in 0..nu {
        for j in 0..nv {
            let (a, bb, c, d) = (id(i, j), id(i + 1, j), id(i + 1, j + 1), id(i, j + 1));
            b.f.push([a, bb, c]);
            b.f.push([a, c, d]);
        }
    }
    b
}

/// A closed profile for [`lathe`]: flat bottom cap, straight side, flat top cap.
fn cylinder_profile(r: f64, z0: f64, z1: f64, n_cap: usize, n_side: usize) -> Vec<(f64, f64)> {
    let mut p = Vec::new();
    for i in 0..n_cap {
        p.push((r * i as f64 / n_cap as f64, z0));
    }
    for i in 0..=n_side {
        p.push((r, z0 + (z1 - z0) * i as f64 / n_side as f64));
    }
    for i in (0..n_cap).rev() {
        p.push((r * i as f64 / n_cap as f64, z1));
    }
    p
}

/// A closed cube-sphere of radius `r` (m) centred at the origin with `n × n` quads per
/// cube face; every vertex lies exactly on the sphere. Used by tests and examples.
pub fn cube_sphere(r: f64, n: usize) -> Mesh {
    let h = n as f64 / 2.0;
    let b = voxel_surface(
        [n, n, n],
        |_, _, _| true,
        |p| {
            let q = [p[0] - h, p[1] - h, p[2] - h];
            let len = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
            q.map(|x| r * x / len)
        },
    );
    let verts = b.v.iter().map(|p| p.map(|x| x as f32)).collect();
    Mesh { vertices: verts, faces: b.f, colors: None, ..Default::default() }
}

fn mix(a: [u8; 3], b: [u8; 3], t: f64) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    [0, 1, 2].map(|k| (a[k] as f64 * (1.0 - t) + b[k] as f64 * t).round() as u8)
}

fn scale(c: [u8; 3], s: f64) -> [u8; 3] {
    c.map(|x| (x as f64 * s).round().clamp(0.0, 255.0) as u8)
}

/// HSV (h in turns, s, v ∈ [0, 1]) to sRGB bytes.
pub(crate) fn hsv(h: f64, s: f64, v: f64) -> [u8; 3] {
    hsv_to_rgb(h, s, v).map(|ch| ch.round().clamp(0.0, 255.0) as u8)
}

/// HSV (h in turns, s, v ∈ [0, 1]) to RGB in 0–255, unrounded.
pub fn hsv_to_rgb(h: f64, s: f64, v: f64) -> [f64; 3] {
    let h6 = h.rem_euclid(1.0) * 6.0;
    let c = v * s;
    let x = c * (1.0 - ((h6 % 2.0) - 1.0).abs());
    let (r, g, b) = match h6 as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r, g, b].map(|ch| (ch + m) * 255.0)
}

/// A random distractor primitive (m, origin at the bbox centre, closed and outward
/// like the built-in objects): a box of sides 3–12 cm or a cylinder of radius
/// 1.5–4.5 cm and height 3–14 cm, coloured per vertex with a random pattern (plain,
/// stripes, checker or a vertical gradient) of two random colours.
pub fn random_distractor(rng: &mut impl rand::Rng) -> Mesh {
    let hue = rng.random::<f64>();
    let ca = hsv(hue, rng.random_range(0.2..1.0), rng.random_range(0.3..1.0));
    let cb = hsv(
        hue + rng.random_range(0.2..0.8),
        rng.random_range(0.0..1.0),
        rng.random_range(0.1..1.0),
    );
    let pattern = rng.random_range(0..4u32);
    let cell = rng.random_range(0.008..0.03);
    let dir =
        [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
    let (b, height) = if rng.random::<bool>() {
        let l = [0, 1, 2].map(|_| rng.random_range(0.03..0.12));
        // About 5 mm cells, so the pattern has vertices to show on.
        let n = l.map(|x: f64| ((x / 0.005).round() as usize).max(2));
        let b = voxel_surface(n, |_, _, _| true, |p| [0, 1, 2].map(|k| p[k] / n[k] as f64 * l[k]));
        (b, l[2])
    } else {
        let r: f64 = rng.random_range(0.015..0.045);
        let h: f64 = rng.random_range(0.03..0.14);
        let n_side = ((h / 0.005).round() as usize).max(2);
        (lathe(&cylinder_profile(r, 0.0, h, 6, n_side), 48, |_, _| 1.0), h)
    };
    b.finish(move |p| match pattern {
        0 => ca,
        1 => {
            let s = (p[0] * dir[0] + p[1] * dir[1] + p[2] * dir[2]) / cell;
            if s.floor() as i64 % 2 == 0 {
                ca
            } else {
                cb
            }
        }
        2 => {
            let c = (p[0] / cell).floor() as i64
                + (p[1] / cell).floor() as i64
                + (p[2] / cell).floor() as i64;
            if c.rem_euclid(2) == 0 {
                ca
            } else {
                cb
            }
        }
        _ => mix(ca, cb, p[2] / height),
    })
}

/// L-shaped block, 10 × 7 × 4 cm: an orange/blue checker with a gradient along x.
fn l_block() -> Mesh {
    let (lx, ly, lz) = (0.10, 0.07, 0.04);
    let n = [25usize, 18, 10];
    let b = voxel_surface(
        n,
        |i, j, _| i < 10 || j < 7, // long arm along y at small x, short foot along x
        |p| [p[0] / n[0] as f64 * lx, p[1] / n[1] as f64 * ly, p[2] / n[2] as f64 * lz],
    );
    b.finish(|p| {
        let cell = 0.015;
        let odd =
            ((p[0] / cell).floor() + (p[1] / cell).floor() + (p[2] / cell).floor()) as i64 % 2;
        let base = if odd == 0 { [235, 130, 30] } else { [40, 80, 200] };
        scale(base, 0.55 + 0.45 * p[0] / lx)
    })
}

/// Mug: a 6.4 cm wide, 8.5 cm tall red cylinder with a white band near the rim, a
/// blue stripe opposite the handle, and a yellow torus handle on +x.
fn mug() -> Mesh {
    let (r, h) = (0.032, 0.085);
    let mut b = lathe(&cylinder_profile(r, 0.0, h, 6, 24), 56, |_, _| 1.0);
    let mut handle = torus(0.022, 0.0055, 40, 12);
    let rx90 = Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0);
    handle.transform(&rx90, [r, 0.0, 0.5 * h]);
    b.append(handle);
    b.finish(|p| {
        let rad = (p[0] * p[0] + p[1] * p[1]).sqrt();
        if rad > r + 1e-4 {
            return [240, 210, 40];
        }
        let phi = p[1].atan2(p[0]);
        if (phi.abs() - std::f64::consts::PI).abs() < 0.35 && p[2] > 0.01 {
            return [30, 60, 200];
        }
        if p[2] > h - 0.022 && p[2] < h - 0.01 {
            return [245, 245, 245];
        }
        mix([200, 30, 30], [120, 10, 20], p[2] / h)
    })
}

/// Box 12 × 6 × 5 cm with diagonal yellow/black stripes and a green tint rising with z.
fn striped_box() -> Mesh {
    let (lx, ly, lz) = (0.12, 0.06, 0.05);
    let n = [24usize, 12, 10];
    let b = voxel_surface(
        n,
        |_, _, _| true,
        |p| [p[0] / n[0] as f64 * lx, p[1] / n[1] as f64 * ly, p[2] / n[2] as f64 * lz],
    );
    b.finish(|p| {
        let s = (p[0] + 2.0 * p[1] + 3.0 * p[2]) / 0.02;
        let stripe = if s.floor() as i64 % 2 == 0 { [245, 220, 40] } else { [25, 25, 25] };
        mix(stripe, [40, 190, 90], 0.6 * p[2] / lz)
    })
}

/// Wedge (ramp) 11 × 6 cm, 1.5 cm tall at x = 0 rising to 6 cm at x = 11 cm: green
/// with a grid of white dots, darker at the thin end.
fn wedge() -> Mesh {
    let (lx, ly, h0, h1) = (0.11, 0.06, 0.015, 0.06);
    let n = [22usize, 12, 12];
    let b = voxel_surface(
        n,
        |_, _, _| true,
        |p| {
            let s = p[0] / n[0] as f64;
            [s * lx, p[1] / n[1] as f64 * ly, p[2] / n[2] as f64 * (h0 + (h1 - h0) * s)]
        },
    );
    b.finish(|p| {
        let sp = 0.015;
        let dx = p[0] - (p[0] / sp).round() * sp;
        let dy = p[1] - (p[1] / sp).round() * sp;
        let dz = p[2] - (p[2] / sp).round() * sp;
        let dots = [dx * dx + dy * dy, dx * dx + dz * dz, dy * dy + dz * dz];
        if dots.iter().any(|d| *d < 0.004f64.powi(2)) {
            [250, 250, 250]
        } else {
            scale([40, 170, 60], 0.5 + 0.5 * p[0] / lx)
        }
    })
}

/// Dumbbell along z, 12.4 cm long: two 2.2 cm balls (cyan at the bottom, purple at
/// the top) on a 1 cm grey bar with dark rings, and a white bump on the top ball at +x.
fn dumbbell() -> Mesh {
    let (rb, zc, rbar) = (0.022f64, 0.04f64, 0.01f64);
    let half_pi = std::f64::consts::FRAC_PI_2;
    // Ball latitude where its radius equals the bar radius.
    let t_end = (rbar / rb).acos();
    let n_ball = 16;
    let mut profile = Vec::new();
    for i in 0..=n_ball {
        let t = -half_pi + (t_end + half_pi) * i as f64 / n_ball as f64;
        profile.push((rb * t.cos(), -zc + rb * t.sin()));
    }
    let z_lo = -zc + rb * t_end.sin();
    let n_bar = 10;
    for i in 1..n_bar {
        profile.push((rbar, z_lo - 2.0 * z_lo * i as f64 / n_bar as f64));
    }
    for i in 0..=n_ball {
        let t = -t_end + (t_end + half_pi) * i as f64 / n_ball as f64;
        profile.push((rb * t.cos(), zc + rb * t.sin()));
    }
    if let Some(last) = profile.last_mut() {
        last.0 = 0.0;
    }
    if let Some(first) = profile.first_mut() {
        first.0 = 0.0;
    }
    let start_top = 1 + n_ball + n_bar - 1;
    let m = profile.len();
    let b = lathe(&profile, 48, |i, phi| {
        if i > start_top && i + 2 < m {
            let d = phi.sin().atan2(phi.cos()); // angle from +x in (−π, π]
            let zt = profile[i].1 - zc;
            1.0 + 0.35 * (-(d / 0.35).powi(2) - (zt / 0.008).powi(2)).exp()
        } else {
            1.0
        }
    });
    b.finish(|p| {
        let rad = (p[0] * p[0] + p[1] * p[1]).sqrt();
        if p[2] > zc - 0.012 && p[2] < zc + 0.012 && p[0] > 0.0 && rad > rb * 1.04 {
            return [250, 250, 250];
        }
        if p[2] < -zc + rb * 0.5 && rad > rbar * 1.01 || p[2] < -zc {
            return mix([30, 200, 210], [10, 90, 120], (-zc - p[2]) / rb);
        }
        if p[2] > zc - rb * 0.5 && rad > rbar * 1.01 || p[2] > zc {
            return mix([150, 40, 190], [70, 10, 100], (p[2] - zc) / rb);
        }
        if ((p[2] / 0.008).floor() as i64) % 2 == 0 {
            [150, 150, 150]
        } else {
            [60, 60, 60]
        }
    })
}

/// Ring (torus) 11.4 cm across, tube radius 1.2 cm, with a rainbow hue around the
/// ring and a darker inner side.
fn ring() -> Mesh {
    let (big, small) = (0.045, 0.012);
    let b = torus(big, small, 72, 20);
    b.finish(|p| {
        let u = p[1].atan2(p[0]) / std::f64::consts::TAU;
        let rad = (p[0] * p[0] + p[1] * p[1]).sqrt();
        let v = if rad < big { 0.6 } else { 0.95 };
        hsv(0.85 * u.rem_euclid(1.0), 0.85, v)
    })
}

/// Can: a plain, uniformly coloured cylinder, radius 3.3 cm, height 10 cm, axis z.
fn can() -> Mesh {
    let b = lathe(&cylinder_profile(0.033, 0.0, 0.10, 6, 26), 56, |_, _| 1.0);
    b.finish(|_| [70, 160, 200])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn objects_dir_of_any_meshes_reads_back_and_rejects_point_clouds() {
        let dir = std::env::temp_dir().join(format!("dks-objdir-{}", std::process::id()));
        let b = &builtin_objects()[0];
        let named = vec![NamedModel {
            name: "thing".into(),
            symmetric: true,
            model: ObjectModel { obj_id: 14, ..b.to_object_model() },
        }];
        write_objects_dir(&dir, &named, 3).unwrap();
        let kps = rgbd_io::read_keypoints_txt(&dir.join("keypoints/obj_000014_8_kps.txt")).unwrap();
        assert_eq!(kps.len(), 8);
        // Keypoints lie on the surface: within the box, spread over the object.
        let (lo, hi) = b.mesh.bbox();
        for k in &kps {
            for a in 0..3 {
                assert!(k[a] >= lo[a] as f64 - 1e-6 && k[a] <= hi[a] as f64 + 1e-6);
            }
        }
        let json = std::fs::read_to_string(dir.join("objects.json")).unwrap();
        assert!(json.contains("\"thing\"") && json.contains("true"), "{json}");
        let info = rgbd_io::read_models_info(&dir.join("models/models_info.json")).unwrap();
        assert!(info.contains_key(&14));
        let cloud = NamedModel {
            name: "cloud".into(),
            symmetric: false,
            model: ObjectModel {
                obj_id: 1,
                mesh: Mesh { vertices: b.mesh.vertices.clone(), ..Default::default() },
                info: b.model_info(),
            },
        };
        let e = write_objects_dir(&dir.join("x"), &[cloud], 0).unwrap_err();
        assert!(e.to_string().contains("'cloud' has no faces"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn random_distractors_are_closed_varied_and_sized() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut sizes = Vec::new();
        for i in 0..12 {
            let m = random_distractor(&mut rng);
            assert_closed(&m, &format!("distractor {i}"));
            assert!(signed_volume(&m) > 0.0, "distractor {i} is inside out");
            let (lo, hi) = m.bbox();
            let ext = [0, 1, 2].map(|k| hi[k] - lo[k]);
            assert!(ext.iter().all(|e| (0.029..=0.141).contains(e)), "{ext:?}");
            assert!(m.colors.as_ref().is_some_and(|c| c.len() == m.vertices.len()));
            sizes.push(ext);
        }
        sizes.dedup();
        assert!(sizes.len() > 6, "distractors must differ");
    }

    /// (closed, consistently oriented): every directed edge appears once and its
    /// reverse exactly once.
    pub(crate) fn assert_closed(mesh: &Mesh, name: &str) {
        let mut directed: HashMap<(u32, u32), usize> = HashMap::new();
        for f in &mesh.faces {
            assert!(f[0] != f[1] && f[1] != f[2] && f[0] != f[2], "{name}: degenerate face");
            for e in [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])] {
                *directed.entry(e).or_default() += 1;
            }
        }
        for (&(a, b), &n) in &directed {
            assert_eq!(n, 1, "{name}: directed edge {a}->{b} used {n} times");
            assert_eq!(directed.get(&(b, a)), Some(&1), "{name}: edge {a}-{b} is a boundary");
        }
    }

    fn signed_volume(mesh: &Mesh) -> f64 {
        mesh.faces
            .iter()
            .map(|f| {
                let [a, b, c] = f.map(|i| dks_geom::v3(&mesh.vertices[i as usize]));
                a.dot(&b.cross(&c)) / 6.0
            })
            .sum()
    }

    #[test]
    fn builtin_objects_are_closed_sized_and_distinct() {
        let objs = builtin_objects();
        assert!(objs.len() >= 6);
        assert!(objs.iter().any(|o| o.symmetric && !o.symmetries_continuous.is_empty()));
        let mut ids: Vec<u32> = objs.iter().map(|o| o.obj_id).collect();
        ids.dedup();
        assert_eq!(ids.len(), objs.len());
        for o in &objs {
            let m = &o.mesh;
            assert_closed(m, o.name);
            assert!(signed_volume(m) > 0.0, "{}: faces not outward", o.name);
            let d = m.diameter();
            assert!((0.05..=0.15).contains(&d), "{}: diameter {d}", o.name);
            assert!(
                (500..=5000).contains(&m.vertices.len()),
                "{}: {} vertices",
                o.name,
                m.vertices.len()
            );
            let (lo, hi) = m.bbox();
            for k in 0..3 {
                assert!((lo[k] + hi[k]).abs() < 1e-6, "{}: origin not at bbox centre", o.name);
            }
            let colors = m.colors.as_ref().map(|c| c.len());
            assert_eq!(colors, Some(m.vertices.len()));
            let kps = fps_keypoints(m, 8);
            assert_eq!(kps.len(), 8);
            for i in 0..8 {
                for j in 0..i {
                    let dist = (0..3).map(|k| (kps[i][k] - kps[j][k]).powi(2)).sum::<f64>().sqrt();
                    assert!(dist > 0.01, "{}: keypoints {i},{j} only {dist} m apart", o.name);
                }
            }
        }
        // Asymmetric objects are textured (several colours); the can is uniform.
        for o in &objs {
            let mut cols: Vec<[u8; 3]> = o.mesh.colors.clone().unwrap_or_default();
            cols.sort();
            cols.dedup();
            if o.symmetric {
                assert_eq!(cols.len(), 1, "{}", o.name);
            } else {
                assert!(cols.len() >= 3, "{}: only {} colours", o.name, cols.len());
            }
        }
    }

    #[test]
    fn builtin_objects_are_deterministic() {
        let a = builtin_objects();
        let b = builtin_objects();
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.mesh, y.mesh);
        }
    }

    #[test]
    fn fps_starts_at_farthest_vertex() {
        let m = cube_sphere(0.05, 4);
        let mut m2 = m.clone();
        m2.vertices.push([0.0, 0.0, 0.2]);
        m2.vertices.push([0.0, 0.0, -0.06]); // keep the bbox centre near 0
        let kps = fps_keypoints(&m2, 3);
        assert_eq!(kps[0], [0.0, 0.0, 0.2f32 as f64]);
        // The second keypoint is the vertex farthest from the first.
        let far = m2
            .vertices
            .iter()
            .map(|v| {
                (v[0] as f64).powi(2)
                    + (v[1] as f64).powi(2)
                    + (v[2] as f64 - 0.2f32 as f64).powi(2)
            })
            .fold(0.0, f64::max);
        let d1 = kps[1][0].powi(2) + kps[1][1].powi(2) + (kps[1][2] - 0.2f32 as f64).powi(2);
        assert!((d1 - far).abs() < 1e-12);
    }

    #[test]
    fn write_builtin_objects_writes_readable_files() {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        let dir =
            std::env::temp_dir().join(format!("dks-synth-objs-{}-{nanos}", std::process::id()));
        let models = write_builtin_objects(&dir).unwrap();
        let objs = builtin_objects();
        assert_eq!(models.len(), objs.len());
        let info = rgbd_io::read_models_info(&dir.join("models/models_info.json")).unwrap();
        for o in &objs {
            let id = o.obj_id;
            let mesh = rgbd_io::read_ply(
                &dir.join(format!("models/obj_{id:06}.ply")),
                LengthUnit::Millimetre,
            )
            .unwrap();
            assert_eq!(mesh.faces, o.mesh.faces);
            assert_eq!(mesh.colors, o.mesh.colors);
            let err = mesh
                .vertices
                .iter()
                .zip(&o.mesh.vertices)
                .map(|(a, b)| (0..3).map(|k| (a[k] - b[k]).abs()).fold(0.0, f32::max))
                .fold(0.0, f32::max);
            assert!(err < 1e-6, "PLY round trip error {err} m");
            assert!((info[&id].diameter - o.mesh.diameter()).abs() < 1e-6);
            assert_eq!(info[&id].symmetries_continuous.len(), o.symmetries_continuous.len());
            let kp =
                rgbd_io::read_keypoints_txt(&dir.join(format!("keypoints/obj_{id:06}_8_kps.txt")))
                    .unwrap();
            let expect = fps_keypoints(&o.mesh, 8);
            assert_eq!(kp.len(), 8);
            for (a, b) in kp.iter().zip(&expect) {
                assert!((0..3).all(|k| (a[k] - b[k]).abs() < 1e-6));
            }
            let corners = rgbd_io::read_keypoints_txt(
                &dir.join(format!("keypoints/obj_{id:06}_corners.txt")),
            )
            .unwrap();
            assert_eq!(corners.len(), 8);
            let center =
                rgbd_io::read_keypoints_txt(&dir.join(format!("keypoints/obj_{id:06}_center.txt")))
                    .unwrap();
            assert_eq!(center.len(), 1);
            assert!(
                center[0].iter().all(|c| c.abs() < 1e-6),
                "centre {:?} not at the origin",
                center[0]
            );
        }
        let list: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("objects.json")).unwrap()).unwrap();
        assert_eq!(list.as_array().map(|a| a.len()), Some(objs.len()));
        assert_eq!(list[6]["name"], "can");
        assert_eq!(list[6]["symmetric"], true);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn cube_sphere_is_closed_and_on_the_sphere() {
        let m = cube_sphere(0.07, 6);
        assert_closed(&m, "sphere");
        assert!(signed_volume(&m) > 0.0);
        for v in &m.vertices {
            let r = dks_geom::v3(v).norm();
            assert!((r - 0.07).abs() < 1e-6);
        }
    }
}
