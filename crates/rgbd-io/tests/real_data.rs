//! Tests on real LM-O (BOP) and FFB6D files from the shared data folder.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test

mod common;

use common::shared;
use dks_geom::v3;
use rgbd_io::{read_keypoints_txt, read_models_info, read_ply, BopDataset, LengthUnit};

fn lmo() -> std::path::PathBuf {
    shared().join("data/lmo")
}

#[test]
fn lmo_frame_loads_with_gt_and_metric_depth() {
    let ds = BopDataset::open(&lmo()).unwrap();
    assert_eq!(ds.scenes("test").unwrap(), vec![2]);
    let ids = ds.image_ids("test", 2).unwrap();
    assert_eq!(ids.len(), 200);
    assert!(ids.contains(&3));
    let cam = ds.camera().unwrap();
    assert_eq!((cam.intrinsics.width, cam.intrinsics.height), (640, 480));

    let f = ds.load_frame("test", 2, 3).unwrap();
    assert_eq!((f.rgb.width, f.rgb.height, f.rgb.data.len()), (640, 480, 640 * 480 * 3));
    assert_eq!((f.depth.width, f.depth.height), (640, 480));
    assert_eq!((f.intrinsics.width, f.intrinsics.height), (640, 480));
    assert!(
        (f.intrinsics.fx - 572.4114).abs() < 1e-9 && (f.intrinsics.cy - 242.04899).abs() < 1e-9
    );
    let obj_ids: Vec<u32> = f.gt.iter().map(|g| g.obj_id).collect();
    assert_eq!(obj_ids, vec![1, 5, 6, 8, 9, 10, 11, 12]);
    for (i, g) in f.gt.iter().enumerate() {
        assert_eq!(g.gt_index, i);
        assert!(g.pose.is_valid(1e-9), "pose {i} not re-orthonormalised");
        assert!(g.pose.t.z > 0.5 && g.pose.t.z < 1.5, "t in metres, got {}", g.pose.t);
        assert!(g.mask_visib.is_none(), "lmo has no mask folders");
        let vf = g.visib_fract.unwrap();
        assert!((0.0..=1.0).contains(&vf));
    }
    // visib_fract of the ape (first instance) as stored in scene_gt_info.json.
    assert!((f.gt[0].visib_fract.unwrap() - 0.19964507542147295).abs() < 1e-15);
    let mut valid: Vec<f32> = f.depth.data.iter().copied().filter(|z| *z > 0.0).collect();
    assert!(valid.len() > 640 * 480 / 2, "too few valid depth pixels: {}", valid.len());
    valid.sort_by(f32::total_cmp);
    let med = valid[valid.len() / 2];
    assert!((0.5..1.5).contains(&med), "median depth {med} m is not plausible");
}

#[test]
fn lmo_images_without_files_give_missing_file_errors() {
    let ds = BopDataset::open(&lmo()).unwrap();
    let e = ds.load_frame("test", 2, 8).unwrap_err().to_string();
    assert!(e.contains("000008.png") && e.contains("not found"), "{e}");
    let e = ds.load_frame("test", 2, 4).unwrap_err().to_string();
    assert!(e.contains("scene_camera.json") && e.contains("no entry for image 4"), "{e}");
    let e = ds.load_frame("test", 7, 3).unwrap_err().to_string();
    assert!(e.contains("000007") && e.contains("not found"), "{e}");
}

#[test]
fn lmo_models_info_in_metres_with_symmetries() {
    let info = read_models_info(&lmo().join("models/models_info.json")).unwrap();
    assert_eq!(info.keys().copied().collect::<Vec<_>>(), vec![1, 5, 6, 8, 9, 10, 11, 12]);
    assert!((info[&1].diameter - 0.102099).abs() < 1e-12);
    assert!((info[&1].min[2] + 0.0458845).abs() < 1e-12);
    assert!((info[&8].size[0] - 0.229476).abs() < 1e-12);
    for id in [10, 11] {
        let s = &info[&id].symmetries_discrete;
        assert_eq!(s.len(), 1, "obj {id}");
        assert!(s[0].is_valid(1e-9));
        // Both are 180° turns about (nearly) the model z axis, translation under 1 mm.
        assert!(s[0].rotation_error_deg(&dks_geom::Pose::identity()) > 178.0);
        assert!(s[0].r[(2, 2)] > 0.999);
        assert!(s[0].t.norm() < 1e-3);
    }
    assert!(info[&1].symmetries_discrete.is_empty());
    assert!(info.values().all(|m| m.symmetries_continuous.is_empty()));
}

#[test]
fn lmo_ply_models_are_metric_and_match_models_info() {
    let info = read_models_info(&lmo().join("models/models_info.json")).unwrap();
    for dir in ["models", "models_eval"] {
        let m = read_ply(&lmo().join(dir).join("obj_000001.ply"), LengthUnit::Millimetre).unwrap();
        assert!(m.faces.len() > 1000, "{dir}");
        assert!(m.faces.iter().flatten().all(|&i| (i as usize) < m.vertices.len()));
        let (lo, hi) = m.bbox();
        for k in 0..3 {
            assert!((lo[k] as f64 - info[&1].min[k]).abs() < 1e-3, "{dir} min {k}: {}", lo[k]);
            assert!(((hi[k] - lo[k]) as f64 - info[&1].size[k]).abs() < 1e-3, "{dir} size {k}");
        }
        if dir == "models" {
            assert_eq!(m.vertices.len(), 5841);
            let n = m.normals.as_ref().unwrap();
            assert!(n
                .iter()
                .all(|v| ((v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt() - 1.0).abs() < 1e-3));
            // The ape is brown: red dominates.
            let c = m.colors.as_ref().unwrap();
            assert_eq!(c.len(), 5841);
            assert_eq!(c[0], [148, 57, 57]);
        } else {
            assert!(m.normals.is_none() && m.colors.is_none());
        }
    }
}

/// Renders the GT models of a frame into one z-buffer (m) with the id of the nearest
/// instance per pixel. Triangles are scan-converted at pixel centres with
/// perspective-correct depth (1/z interpolated linearly in the image).
fn render_gt(
    f: &rgbd_io::Frame,
    models: &std::collections::BTreeMap<u32, rgbd_io::ObjectModel>,
) -> (Vec<f64>, Vec<usize>) {
    let (w, h) = (f.depth.width, f.depth.height);
    let mut zbuf = vec![f64::INFINITY; w * h];
    let mut owner = vec![usize::MAX; w * h];
    for (gi, g) in f.gt.iter().enumerate() {
        let mesh = &models[&g.obj_id].mesh;
        let proj: Vec<Option<[f64; 3]>> = mesh
            .vertices
            .iter()
            .map(|v| {
                let p = g.pose.apply(&v3(v));
                f.intrinsics.project(&p).map(|[u, v]| [u, v, 1.0 / p.z])
            })
            .collect();
        for tri in &mesh.faces {
            let (Some(a), Some(b), Some(c)) =
                (proj[tri[0] as usize], proj[tri[1] as usize], proj[tri[2] as usize])
            else {
                continue;
            };
            let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
            if area.abs() < 1e-12 {
                continue;
            }
            let u0 = a[0].min(b[0]).min(c[0]).ceil().max(0.0) as usize;
            let v0 = a[1].min(b[1]).min(c[1]).ceil().max(0.0) as usize;
            let u1 = (a[0].max(b[0]).max(c[0]).floor() as i64).min(w as i64 - 1);
            let v1 = (a[1].max(b[1]).max(c[1]).floor() as i64).min(h as i64 - 1);
            for v in v0 as i64..=v1 {
                for u in u0 as i64..=u1 {
                    let (x, y) = (u as f64, v as f64);
                    let wa = ((b[0] - x) * (c[1] - y) - (b[1] - y) * (c[0] - x)) / area;
                    let wb = ((c[0] - x) * (a[1] - y) - (c[1] - y) * (a[0] - x)) / area;
                    let wc = 1.0 - wa - wb;
                    if wa < 0.0 || wb < 0.0 || wc < 0.0 {
                        continue;
                    }
                    let z = 1.0 / (wa * a[2] + wb * b[2] + wc * c[2]);
                    let i = v as usize * w + u as usize;
                    if z < zbuf[i] {
                        zbuf[i] = z;
                        owner[i] = gi;
                    }
                }
            }
        }
    }
    (zbuf, owner)
}

/// Renders all GT models at their poses (one shared z-buffer, so occlusions between
/// them are respected) and compares with the measured depth where both exist.
/// Measured on this frame: the driller (most pixels) has a median of ~3.9 mm; a pure
/// nearest-vertex z-buffer gives ~5.4 mm (back-face vertices leak through the gaps
/// between front vertices), hence the triangle raster.
#[test]
fn lmo_gt_model_depth_matches_measured_depth() {
    let ds = BopDataset::open(&lmo()).unwrap();
    let f = ds.load_frame("test", 2, 3).unwrap();
    let models = ds.load_models("models").unwrap();
    let (zbuf, owner) = render_gt(&f, &models);
    let mut diffs: Vec<Vec<f64>> = vec![Vec::new(); f.gt.len()];
    for (i, &zm) in f.depth.data.iter().enumerate() {
        if owner[i] != usize::MAX && zm > 0.0 {
            diffs[owner[i]].push((zbuf[i] - zm as f64).abs());
        }
    }
    diffs.iter_mut().for_each(|d| d.sort_by(f64::total_cmp));
    let best = (0..f.gt.len()).max_by_key(|&g| diffs[g].len()).unwrap();
    let d = &diffs[best];
    assert!(d.len() > 500, "too few pixels: {}", d.len());
    let med = d[d.len() / 2];
    assert!(med < 0.005, "obj {}: median |z_model − z_measured| = {med} m", f.gt[best].obj_id);
}

#[test]
fn ffb6d_keypoint_files() {
    let ape = read_keypoints_txt(&lmo().join("keypoints/ape_8_kps.txt")).unwrap();
    assert_eq!(ape.len(), 8);
    assert!((ape[0][0] - 0.019489389).abs() < 1e-12);
    let corners = read_keypoints_txt(&lmo().join("keypoints/ape_corners.txt")).unwrap();
    assert_eq!(corners.len(), 8);
    let mut n = 0;
    for e in std::fs::read_dir(shared().join("data/ycbv/keypoints")).unwrap() {
        let p = e.unwrap().path();
        if p.to_string_lossy().ends_with("_8_kps.txt") {
            let k = read_keypoints_txt(&p).unwrap();
            assert_eq!(k.len(), 8, "{}", p.display());
            // Keypoints lie on objects of at most ~0.3 m: metres, not mm.
            assert!(k.iter().flatten().all(|c| c.abs() < 0.3), "{}", p.display());
            n += 1;
        }
    }
    assert_eq!(n, 21);
}

/// Model vertices projected at the GT pose into one shared z-buffer (nearest visible
/// vertex per pixel, all 8 objects together so they occlude each other; vertices
/// whose normal faces away from the camera are dropped so that back faces do not
/// leak through gaps between front vertices), compared with the measured depth at
/// those pixels, per object. Medians measured (run with `--nocapture`) are printed.
#[test]
fn lmo_projected_vertices_match_measured_depth_per_object() {
    use rgbd_io::RgbdDataset;
    let ds = BopDataset::open(&lmo()).unwrap();
    let f = ds.load_frame("test", 2, 3).unwrap();
    let (w, h) = (f.depth.width, f.depth.height);
    let mut zbuf = vec![f64::INFINITY; w * h];
    let mut owner = vec![usize::MAX; w * h];
    for (gi, g) in f.gt.iter().enumerate() {
        let mesh = ds.model(g.obj_id).unwrap();
        let normals = mesh.normals.as_ref().unwrap();
        for (v, n) in mesh.vertices.iter().zip(normals) {
            let p = g.pose.apply(&v3(v));
            let nc = g.pose.r * v3(n);
            if nc.dot(&p) >= 0.0 {
                continue; // back-facing
            }
            let Some([u, vv]) = f.intrinsics.project(&p) else { continue };
            let (u, vv) = (u.round(), vv.round());
            if u < 0.0 || vv < 0.0 || u >= w as f64 || vv >= h as f64 {
                continue;
            }
            let i = vv as usize * w + u as usize;
            if p.z < zbuf[i] {
                zbuf[i] = p.z;
                owner[i] = gi;
            }
        }
    }
    // Pixels where the measured surface is more than 20 mm in front of the model
    // are occluded by something that is not annotated (LM-O's clutter): excluded,
    // and their share must agree with BOP's own visib_fract from scene_gt_info.json.
    const OCCLUDER_M: f64 = 0.02;
    let mut diffs: Vec<Vec<f64>> = vec![Vec::new(); f.gt.len()];
    let mut total = vec![0usize; f.gt.len()];
    for (i, &zm) in f.depth.data.iter().enumerate() {
        if owner[i] == usize::MAX || zm <= 0.0 {
            continue;
        }
        total[owner[i]] += 1;
        let d = zbuf[i] - zm as f64;
        if d <= OCCLUDER_M {
            diffs[owner[i]].push(d.abs());
        }
    }
    let mut pooled = Vec::new();
    for ((g, d), n) in f.gt.iter().zip(diffs.iter_mut()).zip(&total) {
        d.sort_by(f64::total_cmp);
        assert!(d.len() > 30, "obj {}: only {} pixels", g.obj_id, d.len());
        let med = d[d.len() / 2];
        let kept = d.len() as f64 / *n as f64;
        let vf = g.visib_fract.unwrap();
        println!(
            "obj {:2}: {:5} of {:5} pixels unoccluded ({kept:.2}; BOP visib_fract {vf:.2}), median |z_vertex − z_measured| = {:.2} mm",
            g.obj_id,
            d.len(),
            n,
            med * 1000.0
        );
        // The can (5), the cat (6) and the mostly hidden ape (1) sit 5–7 mm from the
        // measured depth even with the exact triangle raster above (signed median
        // −6.7 mm for the can: its GT is nearer than the sensor surface), so the
        // per-object bound is 8 mm and the 5 mm bound applies to the pooled median.
        assert!(med < 0.008, "obj {}: median {med} m", g.obj_id);
        if vf > 0.5 {
            assert!((kept - vf).abs() < 0.1, "obj {}: unoccluded share {kept} vs {vf}", g.obj_id);
        }
        pooled.extend_from_slice(d);
    }
    pooled.sort_by(f64::total_cmp);
    let med = pooled[pooled.len() / 2];
    println!("all objects: {} pixels, median {:.2} mm", pooled.len(), med * 1000.0);
    assert!(med < 0.005, "pooled median {med} m");
}
