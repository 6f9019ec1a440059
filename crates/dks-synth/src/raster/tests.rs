use super::sampling::{frac, sample_bilinear};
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
            let inside = (u as f64) > ua && (u as f64) < ub && (v as f64) > va && (v as f64) < vb;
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
        let opts = RenderOptions { cull_backfaces: false, supersample: ss, ..Default::default() };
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
        let plain = RenderOptions { cull_backfaces: false, supersample: ss, ..Default::default() };
        let culled = RenderOptions { cull_instances: &cull, ..plain };
        let a = render_with_full_masks(&k, &insts, &plain);
        let b = render_with_full_masks(&k, &insts, &culled);
        assert!(a.0.instance.contains(&1) && a.0.instance.contains(&3));
        assert_eq!(a, b, "ss {ss}");
        assert_eq!(render_full_masks(&k, &insts, &plain), render_full_masks(&k, &insts, &culled));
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
        let one = Mesh { vertices: mesh.vertices.clone(), faces: vec![*f], ..Default::default() };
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
