//! FFB6D / PVN3D / YCB-Video text files: keypoints, corners, farthest points,
//! radius.txt, frame lists, points.xyz.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some(p) = rgbd_io_fuzz::scratch("farthest8.txt", data) else { return };
    let _ = rgbd_io::read_keypoints_txt(&p);
    let _ = rgbd_io::read_corners_txt(&p);
    let _ = rgbd_io::read_farthest_txt(&p);
    let _ = rgbd_io::ycb::read_radius_txt(&p);
    let _ = rgbd_io::ycb::read_frame_list(&p);
    let _ = rgbd_io::ycb::read_points_xyz(&p);
});
