//! The throughput bench's workload, shared by `benches/throughput.rs` and
//! `examples/stage_profile.rs`: the 6 textured YCB meshes of ../shared/data/ycbv and a
//! 640×480 YCB-Video camera looking at them dropped into a bin.

use std::path::PathBuf;

use dks_synth::scene::{ycbv_intrinsics, SynthConfig};
use dks_synth::DropConfig;
use rgbd_io::{ModelInfo, ObjectModel};

/// The six textured YCB meshes (ids 1..=6), metres; panics when ../shared is missing.
pub fn ycb_models() -> Vec<ObjectModel> {
    let root: PathBuf = dkspose_shared::require("data/ycbv/models");
    let names = [
        "003_cracker_box",
        "004_sugar_box",
        "005_tomato_soup_can",
        "006_mustard_bottle",
        "009_gelatin_box",
        "010_potted_meat_can",
    ];
    names
        .iter()
        .enumerate()
        .map(|(i, n)| {
            let mesh = rgbd_io::obj::read_obj(&root.join(n).join("textured.obj"), 1.0).unwrap();
            let (lo, hi) = mesh.bbox();
            let info = ModelInfo {
                diameter: 0.0,
                min: lo.map(f64::from),
                size: [0, 1, 2].map(|k| (hi[k] - lo[k]) as f64),
                symmetries_discrete: vec![],
                symmetries_continuous: vec![],
            };
            ObjectModel { obj_id: i as u32 + 1, mesh, info }
        })
        .collect()
}

/// `n_scenes × views_per_scene` frames, 6 objects per scene, physics drop into a bin,
/// the crate's default seed and supersampling.
pub fn ycb_config(n_scenes: usize, views_per_scene: usize) -> SynthConfig {
    let k = ycbv_intrinsics();
    SynthConfig {
        width: k.width,
        height: k.height,
        k,
        n_scenes,
        views_per_scene,
        objects_per_scene: (6, 6),
        cam_distance: (0.7, 1.0),
        physics: Some(DropConfig {
            bin_wall_height_m: 0.1,
            half_extent_m: 0.15,
            ..Default::default()
        }),
        ..Default::default()
    }
}
