//! Keypoints for any mesh (model frame, metres) and FFB6D-format keypoint files.
//!
//! - [`surface_fps_keypoints`]: farthest point sampling over points sampled
//!   uniformly (area-weighted) on the surface, seeded (PVN3D style, but on the
//!   surface rather than the vertices).
//! - [`texture_keypoints`]: the texture-aware variant FFB6D uses: render the textured
//!   mesh from 9 views (3 longitudes × 3 latitudes), detect corner features (Harris),
//!   back-project them with the rendered depth into the model frame and run FPS over
//!   them from a seeded random start (FFB6D uses ORB and an unseeded start).
//! - [`write_ffb6d_keypoint_files`]: `<name>_<n>_kps.txt`, `<name>_corners.txt`,
//!   `<name>_center.txt` and `<name>_radius.txt` (half the bbox diagonal, m).

use std::path::Path;

use dks_geom::{Intrinsics, Mesh};
use nalgebra::Vector3;
use point_sampling::farthest_point_sampling;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::objects::bbox_corners;
use crate::raster::{render, Light, RenderInstance, RenderOptions};
use crate::scene::look_at;
use crate::SynthError;

/// `n` points (m) sampled uniformly on the mesh surface (probability ∝ triangle
/// area), seeded. Empty when the mesh has no non-degenerate triangle.
pub fn sample_surface(mesh: &Mesh, n: usize, seed: u64) -> Vec<[f32; 3]> {
    let nv = mesh.vertices.len();
    let tris: Vec<[Vector3<f64>; 3]> = mesh
        .faces
        .iter()
        .filter(|f| f.iter().all(|&i| (i as usize) < nv))
        .map(|f| f.map(|i| dks_geom::v3(&mesh.vertices[i as usize])))
        .collect();
    let mut cum = Vec::with_capacity(tris.len());
    let mut total = 0.0;
    for t in &tris {
        total += 0.5 * (t[1] - t[0]).cross(&(t[2] - t[0])).norm();
        cum.push(total);
    }
    if total.is_nan() || total <= 0.0 || n == 0 {
        return Vec::new();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let x = rng.random::<f64>() * total;
            let i = cum.partition_point(|&c| c < x).min(tris.len() - 1);
            let (mut a, mut b) = (rng.random::<f64>(), rng.random::<f64>());
            if a + b > 1.0 {
                a = 1.0 - a;
                b = 1.0 - b;
            }
            let t = &tris[i];
            let p = t[0] + (t[1] - t[0]) * a + (t[2] - t[0]) * b;
            [p.x as f32, p.y as f32, p.z as f32]
        })
        .collect()
}

fn fps_from_random_start(points: &[[f32; 3]], n: usize, seed: u64) -> Vec<[f64; 3]> {
    if points.is_empty() {
        return Vec::new();
    }
    let start = ChaCha8Rng::seed_from_u64(seed ^ 0x5EED).random_range(0..points.len());
    farthest_point_sampling(points, n, start)
        .into_iter()
        .map(|i| points[i].map(|x| x as f64))
        .collect()
}

/// `n` keypoints (model frame, m): FPS over 4,000 seeded surface samples, starting at
/// a seeded random sample; for a point cloud (no faces, or zero area), FPS over its
/// vertices. Deterministic for a seed. Fewer than `n` only when the mesh has fewer
/// points.
pub fn surface_fps_keypoints(mesh: &Mesh, n: usize, seed: u64) -> Vec<[f64; 3]> {
    let surface = sample_surface(mesh, 4000, seed);
    if surface.is_empty() {
        return fps_from_random_start(&mesh.vertices, n, seed);
    }
    fps_from_random_start(&surface, n, seed)
}

/// Harris corner response of a grey image (row-major `w × h`), Sobel gradients and a
/// 5 × 5 box window, `k = 0.04`.
fn harris(grey: &[f32], w: usize, h: usize) -> Vec<f32> {
    let at = |x: usize, y: usize| grey[y * w + x];
    let mut ixx = vec![0f32; w * h];
    let mut iyy = vec![0f32; w * h];
    let mut ixy = vec![0f32; w * h];
    for y in 1..h.saturating_sub(1) {
        for x in 1..w.saturating_sub(1) {
            let gx = (at(x + 1, y - 1) + 2.0 * at(x + 1, y) + at(x + 1, y + 1))
                - (at(x - 1, y - 1) + 2.0 * at(x - 1, y) + at(x - 1, y + 1));
            let gy = (at(x - 1, y + 1) + 2.0 * at(x, y + 1) + at(x + 1, y + 1))
                - (at(x - 1, y - 1) + 2.0 * at(x, y - 1) + at(x + 1, y - 1));
            let i = y * w + x;
            ixx[i] = gx * gx;
            iyy[i] = gy * gy;
            ixy[i] = gx * gy;
        }
    }
    let mut r = vec![0f32; w * h];
    for y in 2..h.saturating_sub(2) {
        for x in 2..w.saturating_sub(2) {
            let (mut a, mut b, mut c) = (0.0, 0.0, 0.0);
            for yy in y - 2..=y + 2 {
                for xx in x - 2..=x + 2 {
                    let i = yy * w + xx;
                    a += ixx[i];
                    b += iyy[i];
                    c += ixy[i];
                }
            }
            r[y * w + x] = a * b - c * c - 0.04 * (a + b) * (a + b);
        }
    }
    r
}

/// Texture-aware keypoints (model frame, m): Harris corners of 9 rendered views (3
/// longitudes × 3 latitudes at 20°, 45°, 70° elevation, the mesh filling about 60 %
/// of a 640 × 480 image at f = 700 px) that lie on the object and more than 2 px
/// inside its silhouette (so silhouette corners against the background do not count),
/// back-projected with the rendered depth, then FPS to `n` from a seeded random start.
/// Falls back to [`surface_fps_keypoints`] when fewer than `n` features are found
/// (e.g. an untextured mesh).
pub fn texture_keypoints(mesh: &Mesh, n: usize, seed: u64) -> Vec<[f64; 3]> {
    let (lo, hi) = mesh.bbox();
    let c = Vector3::from_fn(|k, _| 0.5 * (lo[k] as f64 + hi[k] as f64));
    let rad = 0.5 * Vector3::from_fn(|k, _| (hi[k] - lo[k]) as f64).norm();
    if !(rad.is_finite() && rad > 0.0) {
        return Vec::new();
    }
    let k = Intrinsics { fx: 700.0, fy: 700.0, cx: 319.5, cy: 239.5, width: 640, height: 480 };
    let dist = k.fy * rad / (0.3 * k.height as f64);
    let (w, h) = (k.width, k.height);
    let mut feats: Vec<[f32; 3]> = Vec::new();
    for lon in 0..3 {
        for &el_deg in &[20.0f64, 45.0, 70.0] {
            let az = std::f64::consts::TAU * lon as f64 / 3.0 + 0.3;
            let el = el_deg.to_radians();
            let eye = c + dist * Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
            let Some(pose) = look_at(&eye, &c) else { continue };
            let opts = RenderOptions {
                cull_backfaces: false,
                light: Light {
                    dir_cam: -Vector3::z(),
                    ambient: 0.5,
                    diffuse: 0.5,
                    color: [1.0; 3],
                    ..Default::default()
                },
                ..Default::default()
            };
            let out = render(&k, &[RenderInstance { mesh, pose, instance_id: 1 }], &opts);
            let grey: Vec<f32> = out
                .rgb
                .data
                .chunks_exact(3)
                .map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32)
                .collect();
            let resp = harris(&grey, w, h);
            let max = resp.iter().cloned().fold(0.0f32, f32::max);
            if max <= 0.0 {
                continue;
            }
            let inside = |x: usize, y: usize| {
                (y.saturating_sub(2)..=(y + 2).min(h - 1)).all(|yy| {
                    (x.saturating_sub(2)..=(x + 2).min(w - 1))
                        .all(|xx| out.instance[yy * w + xx] == 1)
                })
            };
            let inv = pose.inverse();
            let mut cands: Vec<(f32, usize, usize)> = Vec::new();
            for y in 3..h - 3 {
                for x in 3..w - 3 {
                    let r = resp[y * w + x];
                    if r < 0.01 * max || !inside(x, y) {
                        continue;
                    }
                    let is_max =
                        (y - 2..=y + 2).all(|yy| (x - 2..=x + 2).all(|xx| resp[yy * w + xx] <= r));
                    if is_max {
                        cands.push((r, x, y));
                    }
                }
            }
            cands.sort_by(|a, b| b.0.total_cmp(&a.0).then((a.1, a.2).cmp(&(b.1, b.2))));
            for &(_, x, y) in cands.iter().take(300) {
                let z = out.depth.data[y * w + x] as f64;
                let p = inv.apply(&k.backproject(x as f64, y as f64, z));
                feats.push([p.x as f32, p.y as f32, p.z as f32]);
            }
        }
    }
    if feats.len() < n {
        return surface_fps_keypoints(mesh, n, seed);
    }
    fps_from_random_start(&feats, n, seed)
}

/// Writes FFB6D-format keypoint files for object `name` into `dir` (metres, model
/// frame, one `x y z` row per point): `<name>_<n>_kps.txt` (the given keypoints),
/// `<name>_corners.txt` (the 8 bbox corners), `<name>_center.txt` (their mean) and
/// `<name>_radius.txt` (half the bbox diagonal, FFB6D's radius).
pub fn write_ffb6d_keypoint_files(
    dir: &Path,
    name: &str,
    mesh: &Mesh,
    kps: &[[f64; 3]],
) -> Result<(), SynthError> {
    if name.is_empty() || name.contains(['/', '\\']) {
        return Err(SynthError::InvalidConfig(format!(
            "bad object name for keypoint files: {name:?}"
        )));
    }
    if mesh.vertices.is_empty() {
        return Err(SynthError::InvalidConfig(format!("{name}: empty mesh")));
    }
    let n = kps.len();
    rgbd_io::write_keypoints_txt(&dir.join(format!("{name}_{n}_kps.txt")), kps)?;
    let corners = bbox_corners(mesh);
    rgbd_io::write_keypoints_txt(&dir.join(format!("{name}_corners.txt")), &corners)?;
    let mut center = [0.0; 3];
    for c in &corners {
        for k in 0..3 {
            center[k] += c[k] / 8.0;
        }
    }
    rgbd_io::write_keypoints_txt(&dir.join(format!("{name}_center.txt")), &[center])?;
    let d = Vector3::from_fn(|k, _| corners[7][k] - corners[0][k]).norm() * 0.5;
    rgbd_io::atomic_write(&dir.join(format!("{name}_radius.txt")), format!("{d:.6}\n").as_bytes())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::builtin_objects;

    #[test]
    fn surface_samples_lie_on_the_mesh_and_fps_is_seeded() {
        let o = &builtin_objects()[0];
        let pts = sample_surface(&o.mesh, 500, 3);
        assert_eq!(pts.len(), 500);
        let (lo, hi) = o.mesh.bbox();
        for p in &pts {
            for k in 0..3 {
                assert!(p[k] >= lo[k] - 1e-6 && p[k] <= hi[k] + 1e-6);
            }
        }
        let a = surface_fps_keypoints(&o.mesh, 8, 11);
        assert_eq!(a, surface_fps_keypoints(&o.mesh, 8, 11));
        assert_ne!(a, surface_fps_keypoints(&o.mesh, 8, 12));
        assert_eq!(a.len(), 8);
        // Spread: the keypoints are far apart relative to the object size.
        let dmin = (0..8)
            .flat_map(|i| (0..i).map(move |j| (i, j)))
            .map(|(i, j)| (0..3).map(|k| (a[i][k] - a[j][k]).powi(2)).sum::<f64>().sqrt())
            .fold(f64::INFINITY, f64::min);
        assert!(dmin > 0.15 * o.mesh.diameter(), "{dmin}");
    }

    #[test]
    fn harris_fires_on_a_corner_not_on_an_edge() {
        let (w, h) = (40, 40);
        let img: Vec<f32> =
            (0..w * h).map(|i| if i % w >= 20 && i / w >= 20 { 255.0 } else { 0.0 }).collect();
        let r = harris(&img, w, h);
        let corner = r[20 * w + 20].max(r[19 * w + 19]).max(r[20 * w + 19]).max(r[19 * w + 20]);
        let edge = r[30 * w + 20];
        // Harris: positive at corners, negative along straight edges.
        assert!(corner > 0.0 && edge < 0.0 && corner > edge.abs(), "corner {corner} edge {edge}");
    }

    #[test]
    fn texture_keypoints_lie_on_the_surface() {
        // A textured builtin object (vertex-colour pattern).
        let o = &builtin_objects()[0];
        let kps = texture_keypoints(&o.mesh, 8, 5);
        assert_eq!(kps.len(), 8);
        assert_eq!(kps, texture_keypoints(&o.mesh, 8, 5));
        let surf = sample_surface(&o.mesh, 20000, 1);
        for kp in &kps {
            let d = surf
                .iter()
                .map(|p| (0..3).map(|k| (p[k] as f64 - kp[k]).powi(2)).sum::<f64>().sqrt())
                .fold(f64::INFINITY, f64::min);
            assert!(d < 0.004, "keypoint {kp:?} is {d} m off the surface");
        }
        let dir = std::env::temp_dir().join(format!("dks-kps-{}", std::process::id()));
        write_ffb6d_keypoint_files(&dir, "obj", &o.mesh, &kps).unwrap();
        let back = rgbd_io::read_keypoints_txt(&dir.join("obj_8_kps.txt")).unwrap();
        assert_eq!(back.len(), 8);
        assert!(dir.join("obj_corners.txt").is_file() && dir.join("obj_radius.txt").is_file());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn point_clouds_get_fps_keypoints_over_their_vertices() {
        let vertices: Vec<[f32; 3]> =
            (0..200).map(|i| [(i % 10) as f32 * 0.01, (i / 10) as f32 * 0.005, 0.0]).collect();
        let cloud = Mesh { vertices: vertices.clone(), ..Default::default() };
        let kps = surface_fps_keypoints(&cloud, 8, 1);
        assert_eq!(kps.len(), 8);
        for k in &kps {
            assert!(vertices.iter().any(|v| (0..3).all(|a| (v[a] as f64 - k[a]).abs() < 1e-9)));
        }
        assert!(surface_fps_keypoints(&Mesh::default(), 8, 1).is_empty());
    }
}
