//! BOP JSON readers: camera, scene_camera, scene_gt, scene_gt_info, models_info,
//! test targets.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some(p) = rgbd_io_fuzz::scratch("scene.json", data) else { return };
    let _ = rgbd_io::read_camera_json(&p);
    let _ = rgbd_io::read_scene_camera(&p);
    let _ = rgbd_io::read_scene_gt(&p);
    let _ = rgbd_io::read_scene_gt_info(&p);
    let _ = rgbd_io::read_models_info(&p);
    let _ = rgbd_io::read_test_targets(&p);
});
