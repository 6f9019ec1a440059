//! Voting and fitting from ground-truth offsets on two kinds of frames the network
//! tests do not cover: a generated scene with three copies of one object (instance
//! separation) and the real YCB-Video frames of `../shared/data/ycbv` (loader, FFB6D
//! keypoint files and the pose stage together).

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use dkspose::prep::PrepConfig;
use dkspose::ObjectSet;
use dkspose_app::eval::{estimate_frame, score_frame, symmetry_sets, Source, Timings};
use hough_vote::VoteConfig;
use rgbd_io::{self, BopDataset, RgbdDataset};

fn shared() -> PathBuf {
    dkspose_shared::require("data/ycbv");
    dkspose_shared::require("")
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
            for r in score_frame(&frame, &objects, &syms, &est, 0.0, true) {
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
        let objects = ObjectSet::from_ycb(&ds, &ycb.join("keypoints")).unwrap();
        let syms = symmetry_sets(&objects);
        let prep = PrepConfig { n_points: 4096, ..PrepConfig::tiny() };
        let source = Source::GtSanity { prep, vote: VoteConfig::default(), seed: 0 };
        let est = estimate_frame(&frame, &objects, &source, &mut Timings::default()).unwrap();
        let recs = score_frame(&frame, &objects, &syms, &est, 0.0, true);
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
