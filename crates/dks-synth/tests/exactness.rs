//! Exactness of the rasterizer against analytic geometry (rendering-notes.md §4):
//! a 6 m plane `z = 0` (a triangulated mesh, not the analytic ground plane) and a
//! sphere (centre (0.04, −0.03, 0.07) m, r = 0.07 m) seen by 5 cameras at 0.55–0.8 m,
//! elevation 35–70°, with an off-centre principal point. Targets: depth MAE ≤ 0.05 mm
//! on each surface (pixels valid in both images, eroded by 2 px), sphere-mask IoU ≥
//! 0.999 against the analytic silhouette, mask-centroid offset ≤ 0.05 px.

use dks_geom::{Intrinsics, Mesh, Pose};
use dks_synth::objects::cube_sphere;
use dks_synth::scene::look_at;
use dks_synth::{render, RenderInstance, RenderOptions};
use nalgebra::Vector3;

fn camera() -> Intrinsics {
    Intrinsics { fx: 600.0, fy: 600.0, cx: 318.7, cy: 243.2, width: 640, height: 480 }
}

/// A square grid mesh of side `side` (m) on z = 0, normal +z, `n × n` quads.
fn plane_mesh(side: f64, n: usize) -> Mesh {
    let mut vertices = Vec::new();
    for j in 0..=n {
        for i in 0..=n {
            let x = -side / 2.0 + side * i as f64 / n as f64;
            let y = -side / 2.0 + side * j as f64 / n as f64;
            vertices.push([x as f32, y as f32, 0.0]);
        }
    }
    let mut faces = Vec::new();
    let id = |i: usize, j: usize| (j * (n + 1) + i) as u32;
    for j in 0..n {
        for i in 0..n {
            // Counter-clockwise seen from +z: normal +z.
            faces.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
            faces.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
        }
    }
    Mesh { vertices, faces, ..Default::default() }
}

/// Erodes a boolean image by `r` pixels (square structuring element).
fn erode(m: &[bool], w: usize, h: usize, r: usize) -> Vec<bool> {
    let mut out = vec![false; w * h];
    for v in r..h.saturating_sub(r) {
        for u in r..w.saturating_sub(r) {
            out[v * w + u] = (v - r..=v + r).all(|y| (u - r..=u + r).all(|x| m[y * w + x]));
        }
    }
    out
}

#[test]
fn plane_and_sphere_match_the_analytic_depth_and_silhouette() {
    let k = camera();
    let c_world = Vector3::new(0.04, -0.03, 0.07);
    let r = 0.07;
    let sphere = cube_sphere(r, 48);
    let plane = plane_mesh(6.0, 8);
    let cams = [
        (0.55, 35.0, 10.0),
        (0.6, 45.0, 100.0),
        (0.68, 55.0, 190.0),
        (0.74, 62.0, 250.0),
        (0.8, 70.0, 320.0),
    ];
    let (w, h) = (k.width, k.height);
    for (ci, &(dist, el_deg, az_deg)) in cams.iter().enumerate() {
        let (el, az) = (f64::to_radians(el_deg), f64::to_radians(az_deg));
        let target = Vector3::new(0.01, 0.0, 0.03);
        let eye = target + dist * Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
        let w2c = look_at(&eye, &target).unwrap();
        let sphere_pose = w2c.compose(&Pose::new(nalgebra::Matrix3::identity(), c_world));
        let insts = [
            RenderInstance { mesh: &plane, pose: w2c, instance_id: 1 },
            RenderInstance { mesh: &sphere, pose: sphere_pose, instance_id: 2 },
        ];
        let out = render(&k, &insts, &RenderOptions::default());
        // Analytic: plane through p0 with normal n (camera frame), sphere centre c.
        let n = w2c.r * Vector3::z();
        let p0 = w2c.t;
        let c = w2c.apply(&c_world);
        let mut z_an = vec![0.0f64; w * h];
        let mut sph_an = vec![false; w * h];
        for v in 0..h {
            for u in 0..w {
                let d = Vector3::new((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy, 1.0);
                let zp = p0.dot(&n) / d.dot(&n);
                let (a2, b, cc) = (d.norm_squared(), d.dot(&c), c.norm_squared() - r * r);
                let disc = b * b - a2 * cc;
                let zs = if disc >= 0.0 { (b - disc.sqrt()) / a2 } else { f64::INFINITY };
                let i = v * w + u;
                if zs < zp || (zs.is_finite() && zp <= 0.0) {
                    sph_an[i] = true;
                    z_an[i] = zs;
                } else if zp > 0.0 {
                    z_an[i] = zp;
                }
            }
        }
        let sph_r: Vec<bool> = out.instance.iter().map(|&id| id == 2).collect();
        let pl_r: Vec<bool> = out.instance.iter().map(|&id| id == 1).collect();
        let pl_an: Vec<bool> = (0..w * h).map(|i| !sph_an[i] && z_an[i] > 0.0).collect();
        // IoU and centroid of the sphere mask.
        let inter = (0..w * h).filter(|&i| sph_r[i] && sph_an[i]).count();
        let uni = (0..w * h).filter(|&i| sph_r[i] || sph_an[i]).count();
        let iou = inter as f64 / uni as f64;
        let centroid = |m: &[bool]| {
            let (mut s, mut nn) = ([0.0; 2], 0.0);
            for i in 0..w * h {
                if m[i] {
                    s[0] += (i % w) as f64;
                    s[1] += (i / w) as f64;
                    nn += 1.0;
                }
            }
            [s[0] / nn, s[1] / nn]
        };
        let (cr, ca) = (centroid(&sph_r), centroid(&sph_an));
        let off = (cr[0] - ca[0]).hypot(cr[1] - ca[1]);
        // Depth MAE per surface on eroded masks valid in both.
        let mae = |mr: &[bool], ma: &[bool]| {
            let both: Vec<bool> = (0..w * h).map(|i| mr[i] && ma[i]).collect();
            let er = erode(&both, w, h, 2);
            let (mut s, mut nn) = (0.0, 0usize);
            for i in 0..w * h {
                if er[i] {
                    s += (out.depth.data[i] as f64 - z_an[i]).abs();
                    nn += 1;
                }
            }
            assert!(nn > 1000, "camera {ci}: only {nn} pixels to compare");
            s / nn as f64 * 1000.0
        };
        let (mae_p, mae_s) = (mae(&pl_r, &pl_an), mae(&sph_r, &sph_an));
        println!(
            "camera {ci}: plane MAE {mae_p:.5} mm, sphere MAE {mae_s:.5} mm, IoU {iou:.5}, centroid offset {off:.4} px ({} px)",
            sph_an.iter().filter(|x| **x).count()
        );
        assert!(mae_p <= 0.05, "camera {ci}: plane MAE {mae_p} mm");
        assert!(mae_s <= 0.05, "camera {ci}: sphere MAE {mae_s} mm");
        assert!(iou >= 0.999, "camera {ci}: IoU {iou}");
        assert!(off <= 0.05, "camera {ci}: centroid offset {off} px");
    }
}

/// The same half-pixel check on a real convention error: shifting the principal point
/// by 0.5 px must break the centroid bound (guards the test itself).
#[test]
fn a_half_pixel_shift_is_detected() {
    let k = camera();
    let r = 0.07;
    let sphere = cube_sphere(r, 32);
    let c = Vector3::new(0.02, -0.01, 0.6);
    let pose = Pose::new(nalgebra::Matrix3::identity(), c);
    let shifted = Intrinsics { cx: k.cx + 0.5, cy: k.cy + 0.5, ..k };
    let out = render(
        &shifted,
        &[RenderInstance { mesh: &sphere, pose, instance_id: 1 }],
        &RenderOptions::default(),
    );
    let (w, h) = (k.width, k.height);
    let (mut s, mut nn) = ([0.0; 2], 0.0);
    let (mut sa, mut na) = ([0.0; 2], 0.0);
    for v in 0..h {
        for u in 0..w {
            let d = Vector3::new((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy, 1.0);
            let disc = d.dot(&c).powi(2) - d.norm_squared() * (c.norm_squared() - r * r);
            if disc >= 0.0 {
                sa[0] += u as f64;
                sa[1] += v as f64;
                na += 1.0;
            }
            if out.instance[v * w + u] == 1 {
                s[0] += u as f64;
                s[1] += v as f64;
                nn += 1.0;
            }
        }
    }
    let off = (s[0] / nn - sa[0] / na).hypot(s[1] / nn - sa[1] / na);
    assert!(off > 0.5, "offset {off}");
}
