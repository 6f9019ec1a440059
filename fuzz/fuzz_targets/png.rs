//! Image readers (RGB, 16-bit depth, masks, YCB-Video labels, LineMOD masks).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some(p) = rgbd_io_fuzz::scratch("img.png", data) else { return };
    let _ = rgbd_io::read_rgb(&p);
    let _ = rgbd_io::read_depth(&p, 1.0);
    let _ = rgbd_io::read_mask(&p);
    let _ = rgbd_io::ycb::read_label_png(&p);
    let _ = rgbd_io::linemod::read_linemod_mask(&p);
});
