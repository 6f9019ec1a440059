//! Voting and fitting from ground-truth offsets on two kinds of frames the network
//! tests do not cover: a generated scene with three copies of one object (instance
//! separation) and the real YCB-Video frames of `../shared/data/ycbv` (loader, FFB6D
//! keypoint files and the pose stage together).

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use dkspose::dks_geom::{Mesh, Pose};
use dkspose::dks_synth;
use dkspose::eval::{estimate_frame, score_frame, symmetry_sets, Source, Timings};
use dkspose::hough_vote::VoteConfig;
use dkspose::objects::ObjectEntry;
use dkspose::prep::PrepConfig;
use dkspose::rgbd_io::{self, BopDataset, ModelInfo, RgbdDataset};
use dkspose::ObjectSet;
use nalgebra::Vector3;

fn shared() -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared");
    assert!(
        p.join("data/ycbv").is_dir(),
        "../shared/data/ycbv not found next to the workspace ({}): the real-data tests need it",
        p.display()
    );
    p
}

#[test]
fn three_copies_of_one_object_give_three_poses() {
    let root = std::env::temp_dir().join(format!("dkspose-voting-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let objects_dir = root.join("objects");
    dks_synth::objects::write_builtin_objects(&objects_dir).unwrap();
    let objects = ObjectSet::load(&objects_dir).unwrap();
    // Only the striped box, up to three copies per scene, seen from far enough that
    // all copies are in view.
    let models: Vec<_> = objects.models().into_iter().filter(|m| m.obj_id == 3).collect();
    let cfg = dks_synth::scene::SynthConfig {
        n_scenes: 4,
        views_per_scene: 2,
        objects_per_scene: (3, 3),
        instances_per_object: 3,
        width: 320,
        height: 240,
        k: dks_synth::scene::ycbv_intrinsics().scaled(0.5),
        seed: 11,
        ..Default::default()
    };
    let ds_root = root.join("ds");
    dks_synth::scene::write_dataset_root(&ds_root, &cfg, &models).unwrap();
    dks_synth::scene::generate_dataset(&cfg, &models, &ds_root.join("test"), &|_, _| {}).unwrap();
    let ds = BopDataset::open(&ds_root).unwrap();
    let syms = symmetry_sets(&objects);
    let vote = VoteConfig { max_instances: 3, ..VoteConfig::default() };
    let prep = PrepConfig { n_points: 3072, ..PrepConfig::tiny() };
    let source = Source::GtSanity { prep, vote, seed: 1 };
    let mut frames_with_three = 0;
    for scene in ds.scenes("test").unwrap() {
        for im in ds.image_ids("test", scene).unwrap() {
            let frame = ds.load_frame("test", scene, im).unwrap();
            let visible = frame.gt.iter().filter(|g| g.visib_fract.unwrap_or(0.0) >= 0.5).count();
            if frame.gt.len() != 3 || visible != 3 {
                continue;
            }
            frames_with_three += 1;
            let est = estimate_frame(&frame, &objects, &source, &mut Timings::default()).unwrap();
            assert_eq!(est.len(), 3, "scene {scene} image {im}: {} poses for 3 copies", est.len());
            let mut inst: Vec<usize> = est.iter().map(|e| e.instance).collect();
            inst.sort_unstable();
            assert_eq!(inst, vec![0, 1, 2]);
            for r in score_frame(&frame, &objects, &syms, &est, 0.0) {
                let adds = r.adds.unwrap();
                assert!(
                    adds < 0.01,
                    "scene {scene} image {im}: copy {} ADD-S {adds} m",
                    r.gt_index
                );
            }
        }
    }
    assert!(frames_with_three >= 2, "only {frames_with_three} frames show three visible copies");
    let _ = std::fs::remove_dir_all(&root);
}

/// FFB6D's symmetric YCB-Video classes (`ycb_sym_cls_ids`): bowl, wood block, large
/// and extra-large clamps, foam brick.
const YCB_SYMMETRIC: [u32; 5] = [13, 16, 19, 20, 21];

/// An object set for YCB-Video classes from the real files: `points.xyz` for the
/// metrics, FFB6D's 8 keypoints, and the centre as the mean of its bbox corners.
fn ycb_objects(ycb: &Path, ds: &rgbd_io::YcbDataset, ids: &[u32]) -> ObjectSet {
    let entries = ids
        .iter()
        .map(|&id| {
            let name = ds.class_name(id).unwrap().to_string();
            let pts = rgbd_io::ycb::read_points_xyz(&ycb.join(format!("models/{name}/points.xyz")))
                .unwrap();
            let kps = rgbd_io::read_keypoints_txt(&ycb.join(format!("keypoints/{name}_8_kps.txt")))
                .unwrap();
            let corners =
                rgbd_io::read_corners_txt(&ycb.join(format!("keypoints/{name}_corners.txt")))
                    .unwrap();
            let center = corners.iter().map(|c| Vector3::from(*c)).sum::<Vector3<f64>>()
                / corners.len() as f64;
            let verts: Vec<[f32; 3]> = pts.iter().map(|p| p.map(|v| v as f32)).collect();
            let mesh = Mesh { vertices: verts.clone(), ..Default::default() };
            let (lo, hi) = mesh.bbox();
            ObjectEntry {
                obj_id: id,
                name,
                symmetric: YCB_SYMMETRIC.contains(&id),
                keypoints: kps.iter().map(|k| Vector3::from(*k)).collect(),
                center,
                metric_points: pts.iter().map(|p| Vector3::from(*p)).collect(),
                info: ModelInfo {
                    diameter: dkspose::dks_geom::points_diameter(&verts),
                    min: lo.map(f64::from),
                    size: [0, 1, 2].map(|k| f64::from(hi[k] - lo[k])),
                    symmetries_discrete: Vec::<Pose>::new(),
                    symmetries_continuous: Vec::new(),
                },
                mesh,
            }
        })
        .collect();
    ObjectSet { dir: ycb.to_path_buf(), entries }
}

#[test]
fn real_ycb_frames_give_every_object_back_from_gt_offsets() {
    let ycb = shared().join("data/ycbv");
    let ds = rgbd_io::YcbDataset::open(&ycb).unwrap();
    let ids = ds.frame_ids().unwrap();
    let real: Vec<_> = ids.iter().filter(|f| f.split == "data").collect();
    assert_eq!(real.len(), 2, "expected the two real frames of video 0000, got {ids:?}");
    let mut checked = 0;
    for id in real {
        let frame = ds.load_frame(id).unwrap();
        let classes: Vec<u32> = frame.gt.iter().map(|g| g.obj_id).collect();
        assert_eq!(classes.len(), 3, "{id}: {classes:?}");
        let objects = ycb_objects(&ycb, &ds, &classes);
        let syms = symmetry_sets(&objects);
        let prep = PrepConfig { n_points: 4096, ..PrepConfig::tiny() };
        let source = Source::GtSanity { prep, vote: VoteConfig::default(), seed: 0 };
        let est = estimate_frame(&frame, &objects, &source, &mut Timings::default()).unwrap();
        let recs = score_frame(&frame, &objects, &syms, &est, 0.0);
        assert_eq!(recs.len(), 3);
        for r in recs {
            let add = r.add.unwrap_or_else(|| panic!("{id}: object {} not found", r.obj_id));
            println!("{id}: class {:>2} ADD {:.3e} m", r.obj_id, add);
            assert!(add < 1e-3, "{id}: class {} ADD {add} m", r.obj_id);
            checked += 1;
        }
    }
    assert_eq!(checked, 6);
}
