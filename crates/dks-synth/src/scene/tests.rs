use super::*;
use crate::objects::builtin_objects;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

use nalgebra::Vector3;
use rgbd_io::ObjectModel;

use crate::physics::DropConfig;
use crate::SynthError;

fn models() -> Vec<ObjectModel> {
    builtin_objects().iter().map(|o| o.to_object_model()).collect()
}

#[test]
fn default_config_is_the_scaled_ycbv_camera() {
    let c = SynthConfig::default();
    assert!(c.validate().is_ok());
    assert_eq!((c.width, c.height), (160, 120));
    assert!((c.k.fx - 1066.778 / 4.0).abs() < 1e-9);
    assert!((c.k.cx - ((312.9869 + 0.5) / 4.0 - 0.5)).abs() < 1e-9);
    let mut bad = c.clone();
    bad.width = 161;
    assert!(matches!(bad.validate(), Err(SynthError::InvalidConfig(_))));
    let mut bad = c;
    bad.objects_per_scene = (4, 2);
    assert!(bad.validate().is_err());
}

#[test]
fn look_at_is_opencv_and_centres_the_target() {
    let eye = Vector3::new(0.3, -0.2, 0.4);
    let target = Vector3::new(0.01, 0.02, 0.0);
    let p = look_at(&eye, &target).unwrap();
    assert!(p.is_valid(1e-9));
    let tc = p.apply(&target);
    assert!(tc.x.abs() < 1e-12 && tc.y.abs() < 1e-12 && tc.z > 0.0);
    // World up (+z) appears upwards in the image (negative camera y).
    let up = p.apply(&(target + Vector3::z() * 0.05));
    assert!(up.y < 0.0);
}

#[test]
fn layout_objects_rest_on_the_table_without_overlap() {
    let ms = models();
    let cfg = SynthConfig { objects_per_scene: (5, 6), ..Default::default() };
    for scene in 0..5 {
        let lay = sample_layout(&cfg, &ms, scene);
        assert!(lay.objects.len() >= 4, "scene {scene}: {}", lay.objects.len());
        let mut circles = Vec::new();
        for o in &lay.objects {
            assert!(o.model_to_world.is_valid(1e-9));
            let pts: Vec<Vector3<f64>> = ms[o.model_index]
                .mesh
                .vertices
                .iter()
                .map(|v| o.model_to_world.apply_f32(v))
                .collect();
            let zmin = pts.iter().map(|p| p.z).fold(f64::INFINITY, f64::min);
            assert!(zmin.abs() < 1e-9, "lowest vertex at {zmin}");
            let c = o.model_to_world.t;
            let r = pts.iter().map(|p| (p.x - c.x).hypot(p.y - c.y)).fold(0.0, f64::max);
            circles.push((c, r));
            // Rests on a bbox face: one model axis is vertical.
            let vertical =
                (0..3).any(|a| (o.model_to_world.r.column(a).z.abs() - 1.0).abs() < 1e-9);
            assert!(vertical);
        }
        for i in 0..circles.len() {
            for j in 0..i {
                let d = (circles[i].0 - circles[j].0).xy().norm();
                assert!(d > circles[i].1 + circles[j].1, "objects {i},{j} overlap");
            }
        }
        let ids: std::collections::BTreeSet<u32> = lay.objects.iter().map(|o| o.obj_id).collect();
        assert_eq!(ids.len(), lay.objects.len());
    }
}

#[test]
fn frames_are_deterministic_and_gt_is_consistent() {
    let ms = models();
    let cfg = SynthConfig { seed: 42, ..Default::default() };
    let lay = sample_layout(&cfg, &ms, 3);
    let a = render_view(&cfg, &ms, &lay, 3, 1);
    let b = render_view(&cfg, &ms, &sample_layout(&cfg, &ms, 3), 3, 1);
    assert_eq!(a.rgb, b.rgb);
    assert_eq!(
        a.depth.data.iter().map(|z| z.to_bits()).collect::<Vec<_>>(),
        b.depth.data.iter().map(|z| z.to_bits()).collect::<Vec<_>>()
    );
    let c = render_view(&cfg, &ms, &lay, 3, 2);
    assert_ne!(a.rgb, c.rgb, "another view must differ");
    let other = SynthConfig { seed: 43, ..Default::default() };
    let d = render_view(&other, &ms, &sample_layout(&other, &ms, 3), 3, 1);
    assert_ne!(a.rgb, d.rgb, "another seed must differ");
    // Every pixel sees the table or an object.
    assert!(a.depth.data.iter().all(|z| *z > 0.0));
    let mut any_visible = false;
    for (e, info, visib, full) in &a.gt {
        assert!(e.pose.is_valid(1e-9));
        // Visible ⊆ full, counts match the masks.
        assert!(visib.data.iter().zip(&full.data).all(|(v, f)| !v || *f));
        assert_eq!(info.px_count_visib, visib.count() as u64);
        assert!(info.px_count_all >= full.count() as u64);
        assert!((0.0..=1.0).contains(&info.visib_fract));
        if info.px_count_visib > 0 {
            any_visible = true;
            let px: Vec<(i32, i32)> = (0..160 * 120)
                .filter(|&i| visib.data[i])
                .map(|i| ((i % 160) as i32, (i / 160) as i32))
                .collect();
            let xs = px.iter().map(|p| p.0);
            let ys = px.iter().map(|p| p.1);
            let (x0, x1) = (xs.clone().min().unwrap(), xs.max().unwrap());
            let (y0, y1) = (ys.clone().min().unwrap(), ys.max().unwrap());
            assert_eq!(info.bbox_visib, [x0, y0, x1 - x0, y1 - y0]);
        } else {
            assert_eq!(info.bbox_visib, [-1; 4]);
        }
        // The model centre projects near the instance's silhouette.
        let c = cfg.k.project(&e.pose.t).unwrap();
        assert!(c[0] > -50.0 && c[0] < 210.0 && c[1] > -50.0 && c[1] < 170.0);
    }
    assert!(any_visible);
}

#[test]
fn depth_noise_changes_depth_only() {
    let ms = models();
    let cfg = SynthConfig { seed: 5, ..Default::default() };
    let noisy = SynthConfig { depth_noise_std_m: 0.002, ..cfg.clone() };
    let lay = sample_layout(&cfg, &ms, 0);
    let a = render_view(&cfg, &ms, &lay, 0, 0);
    let b = render_view(&noisy, &ms, &lay, 0, 0);
    assert_eq!(a.rgb, b.rgb);
    let diffs: Vec<f64> =
        a.depth.data.iter().zip(&b.depth.data).map(|(x, y)| (*x - *y) as f64).collect();
    let rms = (diffs.iter().map(|d| d * d).sum::<f64>() / diffs.len() as f64).sqrt();
    assert!((rms - 0.002).abs() < 0.0003, "rms {rms}");
}

fn unique_temp_dir(tag: &str) -> std::path::PathBuf {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    std::env::temp_dir().join(format!("dks-synth-{tag}-{}-{nanos}", std::process::id()))
}

fn files_with_mtimes(dir: &Path) -> Vec<(std::path::PathBuf, std::time::SystemTime, Vec<u8>)> {
    let read = |p: std::path::PathBuf| {
        let mtime = std::fs::metadata(&p).unwrap().modified().unwrap();
        let bytes = std::fs::read(&p).unwrap();
        (p, mtime, bytes)
    };
    rgbd_io::files_below(dir).unwrap().into_iter().map(read).collect()
}

#[test]
fn generate_dataset_writes_resumes_and_is_thread_independent() {
    let ms = models();
    let cfg = SynthConfig {
        n_scenes: 2,
        views_per_scene: 2,
        seed: 9,
        objects_per_scene: (3, 4),
        ..Default::default()
    };
    let root = unique_temp_dir("gen");
    let split = root.join("train_synt");
    write_dataset_root(&root, &cfg, &ms).unwrap();
    assert!(root.join("camera.json").is_file());
    assert!(root.join("models/models_info.json").is_file());
    assert!(root.join("models/obj_000001.ply").is_file());
    let calls = AtomicUsize::new(0);
    let s1 = generate_dataset(&cfg, &ms, &split, &|_, total| {
        assert_eq!(total, 4);
        calls.fetch_add(1, Ordering::Relaxed);
    })
    .unwrap();
    assert_eq!(calls.load(Ordering::Relaxed), 4);
    assert_eq!((s1.frames_written, s1.frames_skipped), (4, 0));
    for scene in ["000000", "000001"] {
        let d = split.join(scene);
        for f in [
            "scene_gt.json",
            "scene_gt_info.json",
            "scene_camera.json",
            "rgb/000000.png",
            "depth/000001.png",
        ] {
            assert!(d.join(f).is_file(), "{scene}/{f} missing");
        }
        assert!(d.join("mask_visib/000000_000000.png").is_file());
        assert!(d.join("mask/000001_000000.png").is_file());
    }
    let before = files_with_mtimes(&split);
    let s2 = generate_dataset(&cfg, &ms, &split, &|_, _| {}).unwrap();
    assert_eq!((s2.frames_written, s2.frames_skipped), (0, 4));
    assert_eq!(before, files_with_mtimes(&split), "resume rewrote files");
    // Same seed on one thread gives identical bytes.
    let split1 = root.join("one_thread");
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    pool.install(|| generate_dataset(&cfg, &ms, &split1, &|_, _| {})).unwrap();
    let a: Vec<_> = before
        .iter()
        .map(|(p, _, b)| (p.strip_prefix(&split).unwrap().to_path_buf(), b.clone()))
        .collect();
    let b: Vec<_> = files_with_mtimes(&split1)
        .into_iter()
        .map(|(p, _, b)| (p.strip_prefix(&split1).unwrap().to_path_buf(), b))
        .collect();
    assert_eq!(a, b);
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn killed_generation_resumes_without_corrupt_or_duplicated_frames() {
    let ms = models();
    let cfg = SynthConfig {
        n_scenes: 2,
        views_per_scene: 3,
        seed: 21,
        objects_per_scene: (2, 3),
        ..Default::default()
    };
    let root = unique_temp_dir("resume");
    // Reference: a complete run.
    let full = root.join("full");
    generate_dataset(&cfg, &ms, &full, &|_, _| {}).unwrap();
    // "Killed" run: only the first 2 views of each scene...
    let part = root.join("part");
    let first = SynthConfig { views_per_scene: 2, ..cfg.clone() };
    generate_dataset(&first, &ms, &part, &|_, _| {}).unwrap();
    // ...and frame 1 of scene 0 interrupted half-way: its RGB and one mask gone,
    // plus a stray temporary file from the interrupted atomic write.
    let s0 = part.join("000000");
    std::fs::remove_file(s0.join("rgb/000001.png")).unwrap();
    std::fs::remove_file(s0.join("mask_visib/000001_000000.png")).unwrap();
    std::fs::write(s0.join("rgb/.000001.png.tmp1-0"), b"partial").unwrap();
    let st = generate_dataset(&cfg, &ms, &part, &|_, _| {}).unwrap();
    assert_eq!((st.frames_written, st.frames_skipped), (3, 3));
    // Same JSON and images as the uninterrupted run (the stray temp file aside).
    let strip = |root: &Path| -> Vec<(std::path::PathBuf, Vec<u8>)> {
        files_with_mtimes(root)
            .into_iter()
            .filter(|(p, _, _)| !p.to_string_lossy().contains(".tmp"))
            .map(|(p, _, b)| (p.strip_prefix(root).unwrap().to_path_buf(), b))
            .collect()
    };
    let (a, b) = (strip(&full), strip(&part));
    let names =
        |v: &[(std::path::PathBuf, Vec<u8>)]| v.iter().map(|x| x.0.clone()).collect::<Vec<_>>();
    assert_eq!(names(&a), names(&b));
    for (x, y) in a.iter().zip(&b) {
        if x.0.extension().is_some_and(|e| e == "png") || x.0.ends_with("scene_camera.json") {
            assert!(x.1 == y.1, "{} differs after resuming", x.0.display());
        }
    }
    // The JSON of frames re-read on resume goes through mm→m→mm, which may change
    // the last printed digit: compare values, not bytes.
    for scene in ["000000", "000001"] {
        let ga = rgbd_io::read_scene_gt(&full.join(scene).join("scene_gt.json")).unwrap();
        let gb = rgbd_io::read_scene_gt(&part.join(scene).join("scene_gt.json")).unwrap();
        assert_eq!(ga.keys().collect::<Vec<_>>(), gb.keys().collect::<Vec<_>>());
        for (im, ea) in &ga {
            let eb = &gb[im];
            assert_eq!(ea.len(), eb.len());
            for (x, y) in ea.iter().zip(eb) {
                assert_eq!(x.obj_id, y.obj_id);
                assert!((x.pose.t - y.pose.t).norm() < 1e-9 && (x.pose.r - y.pose.r).norm() < 1e-9);
            }
        }
        let info = |r: &Path| {
            rgbd_io::read_scene_gt_info(&r.join(scene).join("scene_gt_info.json")).unwrap()
        };
        assert_eq!(info(&full), info(&part));
    }
    let gt = rgbd_io::read_scene_gt(&s0.join("scene_gt.json")).unwrap();
    assert_eq!(gt.keys().cloned().collect::<Vec<_>>(), vec![0, 1, 2]);
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn physics_layouts_rest_and_allow_repeated_objects() {
    let ms = models();
    let cfg = SynthConfig {
        objects_per_scene: (6, 6),
        instances_per_object: 3,
        physics: Some(DropConfig { bin_wall_height_m: 0.08, ..Default::default() }),
        seed: 4,
        ..Default::default()
    };
    let mut repeated = false;
    for scene in 0..2 {
        let lay = sample_layout(&cfg, &ms[..2], scene);
        assert_eq!(lay, sample_layout(&cfg, &ms[..2], scene));
        assert!(lay.objects.len() >= 5, "{}", lay.objects.len());
        let ids: std::collections::BTreeSet<u32> = lay.objects.iter().map(|o| o.obj_id).collect();
        repeated |= ids.len() < lay.objects.len();
        for o in &lay.objects {
            let zmin = ms[o.model_index]
                .mesh
                .vertices
                .iter()
                .map(|v| o.model_to_world.apply_f32(v).z)
                .fold(f64::INFINITY, f64::min);
            assert!(zmin > -0.005 && zmin < 0.25, "zmin {zmin}");
        }
        let f = render_view(&cfg, &ms[..2], &lay, scene, 0);
        assert_eq!(f.gt.len(), lay.objects.len());
    }
    assert!(repeated);
}

#[test]
fn distractors_occlude_but_get_no_ground_truth() {
    let ms = models();
    let bin = DropConfig { bin_wall_height_m: 0.08, ..Default::default() };
    for physics in [None, Some(bin)] {
        let cfg = SynthConfig {
            seed: 8,
            objects_per_scene: (4, 5),
            distractors: 6,
            physics,
            ..Default::default()
        };
        assert!(cfg.validate().is_ok());
        let plain = SynthConfig { distractors: 0, ..cfg.clone() };
        let (mut cut, mut distractor_px) = (0usize, 0usize);
        for scene in 0..4 {
            let lay = sample_layout(&cfg, &ms, scene);
            assert!(lay.distractors.len() >= 3, "{}", lay.distractors.len());
            assert_eq!(lay, sample_layout(&cfg, &ms, scene), "deterministic");
            let bare = SceneLayout { distractors: Vec::new(), ..lay.clone() };
            if physics.is_none() {
                // Distractors have their own random stream: same objects, same spots.
                assert_eq!(bare, sample_layout(&plain, &ms, scene));
            }
            for view in 0..3 {
                let a = render_view(&cfg, &ms, &lay, scene, view);
                let b = render_view(&cfg, &ms, &bare, scene, view);
                assert_eq!(a.gt.len(), lay.objects.len(), "no GT for distractors");
                assert_eq!(a.gt.len(), b.gt.len());
                let (za, zb) = (&a.depth.data, &b.depth.data);
                for (x, y) in za.iter().zip(zb) {
                    // Distractors only add surfaces: nearer, or where nothing was.
                    assert!(*y == 0.0 || *x <= *y, "{x} behind {y}");
                    distractor_px += usize::from(x != y);
                }
                for ((ea, ia, va, fa), (eb, ib, vb, fb)) in a.gt.iter().zip(&b.gt) {
                    assert_eq!(ea.obj_id, eb.obj_id);
                    assert_eq!(ea.pose, eb.pose);
                    // The full silhouette ignores distractors...
                    assert_eq!(fa, fb);
                    assert_eq!(ia.px_count_all, ib.px_count_all);
                    assert_eq!(ia.px_count_visib, va.count() as u64);
                    // ...the visible mask loses exactly the pixels where a
                    // distractor is in front, and never gains any.
                    for i in 0..va.data.len() {
                        if va.data[i] {
                            assert!(vb.data[i] && za[i] == zb[i], "pixel {i}");
                        } else if vb.data[i] {
                            assert!(za[i] <= zb[i]);
                            cut += 1;
                        }
                    }
                    assert!(ia.visib_fract <= ib.visib_fract);
                }
            }
        }
        println!(
            "physics {}: {distractor_px} px changed by distractors, {cut} object px cut",
            physics.is_some()
        );
        assert!(distractor_px > 200, "distractors barely visible: {distractor_px} px");
        assert!(cut > 20, "distractors never occlude an object: {cut} px");
    }
    let bad = SynthConfig { distractors: 65, ..Default::default() };
    assert!(bad.validate().is_err());
}

#[test]
fn roll_lights_and_specular_follow_their_options_and_defaults_stay_put() {
    let ms = models();
    let base = SynthConfig { seed: 9, ..Default::default() };
    let lay = sample_layout(&base, &ms, 0);
    // World up seen from the camera: no roll means it has no x component.
    let roll_of = |v: &ViewSample| {
        let up = v.world_to_cam.r * Vector3::z();
        up.x.atan2(-up.y).to_degrees()
    };
    let centre = |v: &ViewSample| -(v.world_to_cam.r.transpose() * v.world_to_cam.t);
    let rolled = SynthConfig { cam_roll_deg: 30.0, ..base.clone() };
    let mut rolls = Vec::new();
    for view in 0..12 {
        let (v0, v1) = (sample_view(&base, &lay, 0, view), sample_view(&rolled, &lay, 0, view));
        assert!(roll_of(&v0).abs() < 1e-9);
        let r = roll_of(&v1);
        assert!(r.abs() <= 30.0 + 1e-9, "roll {r}");
        rolls.push(r);
        // Same camera centre and the same light in the world.
        assert!((centre(&v0) - centre(&v1)).norm() < 1e-9);
        let l0 = v0.world_to_cam.r.transpose() * v0.light.dir_cam;
        let l1 = v1.world_to_cam.r.transpose() * v1.light.dir_cam;
        assert!((l0 - l1).norm() < 1e-9);
        assert_eq!(v0.light.specular, 0.0);
    }
    assert!(rolls.iter().any(|r| r.abs() > 5.0), "{rolls:?}");
    let lit = SynthConfig { light_scale: (0.5, 0.5), specular: (40.0, 40.0), ..base.clone() };
    let (v0, v2) = (sample_view(&base, &lay, 0, 0), sample_view(&lit, &lay, 0, 0));
    assert!((v2.light.ambient - 0.5 * v0.light.ambient).abs() < 1e-12);
    assert_eq!(v2.light.specular, 40.0);
    // Highlights brighten some object pixels, never darken any.
    let f0 = render_view(&base, &ms, &lay, 0, 0);
    let shiny = SynthConfig { specular: (120.0, 120.0), ..base.clone() };
    let f1 = render_view(&shiny, &ms, &lay, 0, 0);
    let (mut brighter, mut darker) = (0, 0);
    for (a, b) in f0.rgb.data.iter().zip(&f1.rgb.data) {
        brighter += usize::from(b > a);
        darker += usize::from(b < a);
    }
    assert!(brighter > 20 && darker == 0, "brighter {brighter} darker {darker}");
    assert!(SynthConfig::default().ycbv_like().validate().is_ok());
    assert!(SynthConfig { cam_roll_deg: 200.0, ..Default::default() }.validate().is_err());
    assert!(SynthConfig { light_scale: (0.0, 1.0), ..Default::default() }.validate().is_err());
    assert!(SynthConfig { specular: (5.0, 1.0), ..Default::default() }.validate().is_err());
}

#[test]
fn projected_model_vertices_fall_inside_the_written_visible_masks() {
    let ms = models();
    let k = ycbv_intrinsics().scaled(0.5);
    let cfg = SynthConfig {
        width: k.width,
        height: k.height,
        k,
        n_scenes: 2,
        views_per_scene: 2,
        seed: 77,
        objects_per_scene: (4, 6),
        ..Default::default()
    };
    let root = unique_temp_dir("vtx");
    write_dataset_root(&root, &cfg, &ms).unwrap();
    generate_dataset(&cfg, &ms, &root.join("train"), &|_, _| {}).unwrap();
    let plys: std::collections::BTreeMap<u32, dks_geom::Mesh> = ms
        .iter()
        .map(|m| {
            let p = root.join(format!("models/obj_{:06}.ply", m.obj_id));
            (m.obj_id, rgbd_io::read_ply(&p, rgbd_io::LengthUnit::Millimetre).unwrap())
        })
        .collect();
    let (w, h) = (cfg.k.width as i64, cfg.k.height as i64);
    let (mut vis, mut inside, mut inside_dil) = (0usize, 0usize, 0usize);
    // Visible vertices whose nearest pixel centre the object's own (written, full)
    // silhouette covers, and how many of those are in mask_visib.
    let (mut in_sil, mut in_sil_visib) = (0usize, 0usize);
    // Depth-consistent vertices within the depth tolerance of the table plane, and
    // how many of those are in mask_visib.
    let (mut contact, mut contact_inside) = (0usize, 0usize);
    const TOL_M: f64 = 0.003;
    for scene in 0..2 {
        let d = root.join(format!("train/{scene:06}"));
        let gt = rgbd_io::read_scene_gt(&d.join("scene_gt.json")).unwrap();
        let layout = sample_layout(&cfg, &ms, scene);
        for (im, entries) in &gt {
            let depth = rgbd_io::read_depth(&d.join(format!("depth/{im:06}.png")), cfg.depth_scale)
                .unwrap();
            // The table plane is world z = 0; the camera pose is regenerated from
            // the seed (deterministic), not read from the masks.
            let cam_to_world = sample_view(&cfg, &layout, scene, *im).world_to_cam.inverse();
            for (i, e) in entries.iter().enumerate() {
                let m =
                    rgbd_io::read_mask(&d.join(format!("mask_visib/{im:06}_{i:06}.png"))).unwrap();
                let full = rgbd_io::read_mask(&d.join(format!("mask/{im:06}_{i:06}.png"))).unwrap();
                for v in &plys[&e.obj_id].vertices {
                    let p = e.pose.apply_f32(v);
                    let Some([u, vv]) = cfg.k.project(&p) else { continue };
                    let (x, y) = (u.round() as i64, vv.round() as i64);
                    if x < 0 || y < 0 || x >= w || y >= h {
                        continue;
                    }
                    let z = depth.data[(y * w + x) as usize] as f64;
                    if z <= 0.0 || (z - p.z).abs() > TOL_M {
                        continue; // occluded or self-occluded vertex
                    }
                    let hit = m.get(x as usize, y as usize);
                    if cam_to_world.apply(&p).z.abs() <= TOL_M {
                        // Within the depth tolerance of the table: the depth test
                        // cannot tell whether the pixel shows the object or the
                        // table it stands on (a bottom-rim vertex whose nearest
                        // pixel centre lies just off the silhouette passes it on
                        // the table's depth), so "visible" is undecided here.
                        contact += 1;
                        contact_inside += usize::from(hit);
                    } else {
                        vis += 1;
                        inside += usize::from(hit);
                    }
                    if full.get(x as usize, y as usize) {
                        in_sil += 1;
                        in_sil_visib += usize::from(hit);
                    }
                    // 1-px dilation, as the reference measurement in
                    // rendering-notes.md §4.
                    let near = (-1i64..=1).any(|dy| {
                        (-1i64..=1).any(|dx| {
                            let (xx, yy) = (x + dx, y + dy);
                            xx >= 0
                                && yy >= 0
                                && xx < w
                                && yy < h
                                && m.get(xx as usize, yy as usize)
                        })
                    });
                    inside_dil += usize::from(near);
                }
            }
        }
    }
    // Every depth-consistent vertex (contact ones included).
    let all = vis + contact;
    let frac = inside as f64 / vis as f64;
    let frac_all = (inside + contact_inside) as f64 / all as f64;
    let frac_dil = inside_dil as f64 / all as f64;
    let frac_sil = in_sil as f64 / all as f64;
    let frac_sil_visib = in_sil_visib as f64 / in_sil as f64;
    println!(
        "{vis} visible vertices off the table: {frac:.4} inside mask_visib; {contact} more \
         within {TOL_M} m of the table (of those {contact_inside} inside mask_visib); all \
         {all}: {frac_all:.4} inside mask_visib, {frac_dil:.4} inside it dilated by 1 px; \
         {frac_sil:.4} land on a pixel of their own full mask, and of those \
         {frac_sil_visib:.4} are inside mask_visib"
    );
    assert!(vis > 500 && contact > 20, "{vis} {contact}");
    // Vertices whose visibility the depth test decides: ≥ 99 % in mask_visib, with
    // no dilation. The contact vertices left out are bottom-rim vertices: about half
    // of them round to a pixel centre just off the object's own silhouette, where
    // the table shows at the same depth, so they are counted by the dilated check
    // below instead (the reference renderers reach 99.6–99.8 % against the
    // 1-px-dilated mask, rendering-notes.md §4).
    assert!(frac >= 0.99, "{frac} of {vis} visible vertices inside mask_visib");
    assert!(frac_dil >= 0.99, "{frac_dil} of {all} vertices inside dilated mask_visib");
    // Poses, full masks and depth agree: almost every depth-consistent vertex
    // projects into its object's written full silhouette (a pose or half-pixel
    // error would move many of them off it)...
    assert!(frac_sil >= 0.98, "{frac_sil} of {all} vertices inside their full mask");
    // ...and visibility is right: those are in mask_visib unless occluded.
    assert!(
        frac_sil_visib >= 0.99,
        "{frac_sil_visib} of {in_sil} silhouette vertices inside mask_visib"
    );
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn pasted_backgrounds_cover_exactly_the_pixels_without_objects() {
    use std::sync::Arc;
    let ms = models();
    let cfg = SynthConfig { seed: 3, ..Default::default() };
    // Left half magenta, right half cyan: which half shows depends on crop and flip.
    let (iw, ih) = (400, 300);
    let mut img = dks_geom::Rgb8::new(iw, ih);
    for y in 0..ih {
        for x in 0..iw {
            let c = if x < iw / 2 { [255, 0, 255] } else { [0, 255, 255] };
            img.data[(y * iw + x) * 3..(y * iw + x) * 3 + 3].copy_from_slice(&c);
        }
    }
    let pasted = SynthConfig { backgrounds: ImageList(vec![Arc::new(img)]), ..cfg.clone() };
    pasted.validate().unwrap();
    let lay = sample_layout(&cfg, &ms, 0);
    let (w, h) = (cfg.width, cfg.height);
    let mut seen = std::collections::BTreeSet::new();
    for view in 0..4 {
        let plain = render_view(&cfg, &ms, &lay, 0, view);
        let f = render_view(&pasted, &ms, &lay, 0, view);
        assert_eq!(f.depth.data, plain.depth.data, "depth must stay the rendered scene's");
        assert_eq!(f.gt.len(), plain.gt.len());
        let on_object = |i: usize| f.gt.iter().any(|g| g.2.data[i]);
        let (mut bg, mut obj_same) = (0, 0);
        for i in 0..w * h {
            let px = &f.rgb.data[i * 3..i * 3 + 3];
            if on_object(i) {
                // Objects keep their rendered colours.
                obj_same += usize::from(px == &plain.rgb.data[i * 3..i * 3 + 3]);
            } else {
                bg += 1;
                // Bilinear sampling blends the two halves only along the seam.
                assert!(px[1] > 120 || px[0] > 120, "pixel {i}: {px:?} is not from the image");
                assert!(px[2] == 255, "pixel {i}: {px:?}");
                seen.insert(px[0] > 127);
            }
        }
        let n_obj = w * h - bg;
        assert!(bg > 0 && n_obj > 0);
        assert_eq!(obj_same, n_obj, "view {view}: object pixels changed");
    }
    assert_eq!(seen.len(), 2, "four views should show both halves of the image");
    // Deterministic per view.
    let again = render_view(&pasted, &ms, &lay, 0, 1);
    assert_eq!(again.rgb, render_view(&pasted, &ms, &lay, 0, 1).rgb);
    // An empty image is refused by validation.
    let bad =
        SynthConfig { backgrounds: ImageList(vec![Arc::new(dks_geom::Rgb8::new(0, 0))]), ..cfg };
    assert!(bad.validate().is_err());
}

#[test]
fn mixed_table_patterns_change_only_the_table() {
    let ms = models();
    let checker = SynthConfig { seed: 4, ..Default::default() };
    let mixed = SynthConfig { table_patterns: TablePatterns::Mixed, ..checker.clone() };
    let mut seen = [0usize; 4];
    for scene in 0..40 {
        let (a, b) = (sample_layout(&checker, &ms, scene), sample_layout(&mixed, &ms, scene));
        assert_eq!(a.table.pattern, TablePattern::Checker);
        // The objects, distractors and view are those of the checker layout.
        assert_eq!((&a.objects, &a.distractors, a.center), (&b.objects, &b.distractors, b.center));
        assert_eq!(b, sample_layout(&mixed, &ms, scene), "deterministic");
        seen[match b.table.pattern {
            TablePattern::Checker => {
                assert_eq!(a.table, b.table);
                0
            }
            TablePattern::Plain => 1,
            TablePattern::Noise => 2,
            TablePattern::Grain { .. } => 3,
        }] += 1;
    }
    assert!(seen.iter().all(|&n| n >= 3), "patterns drawn {seen:?}");
    assert_eq!(SynthConfig::default().ycbv_like().table_patterns, TablePatterns::Mixed);

    // Rendered: the same depth and masks; without objects and tile brightness noise
    // the plain table shows one colour (flat shading), noise and grain vary.
    let spread = |f: &SynthFrame| {
        let (mut lo, mut hi) = (255u8, 0u8);
        for (i, px) in f.rgb.data.chunks_exact(3).enumerate() {
            if f.depth.data[i] > 0.0 {
                lo = lo.min(px[1]);
                hi = hi.max(px[1]);
            }
        }
        hi.saturating_sub(lo)
    };
    for want in [0, 1, 2] {
        let scene = (0..40)
            .find(|&s| {
                let p = sample_layout(&mixed, &ms, s).table.pattern;
                matches!(
                    (want, p),
                    (0, TablePattern::Plain)
                        | (1, TablePattern::Noise)
                        | (2, TablePattern::Grain { .. })
                )
            })
            .unwrap_or_default();
        let (f, g) = (
            render_view(&mixed, &ms, &sample_layout(&mixed, &ms, scene), scene, 0),
            render_view(&checker, &ms, &sample_layout(&checker, &ms, scene), scene, 0),
        );
        assert_eq!(f.depth.data, g.depth.data);
        assert_eq!(
            f.gt.iter().map(|x| &x.3).collect::<Vec<_>>(),
            g.gt.iter().map(|x| &x.3).collect::<Vec<_>>()
        );
        let mut lay = sample_layout(&mixed, &ms, scene);
        lay.objects.clear();
        lay.distractors.clear();
        lay.table.noise_amp = 0.0;
        if want > 0 {
            (lay.table.color_a, lay.table.color_b) = ([40, 40, 40], [220, 220, 220]);
        }
        let s = spread(&render_view(&mixed, &ms, &lay, scene, 0));
        if want == 0 {
            assert!(s <= 2, "plain table spread {s}");
        } else {
            assert!(s > 60, "pattern {:?}: spread {s}", lay.table.pattern);
        }
    }
}
