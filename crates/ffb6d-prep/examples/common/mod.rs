//! The real YCB-Video frame 0000/000001 the `profile` example and the `ffb6d_prep`
//! bench run on (not an example itself).

use dks_geom::{DepthMap, Intrinsics, Rgb8};

/// Reads and decodes the frame's colour and depth PNGs (depth in m, YCB-Video's
/// `factor_depth` 10000). Panics with the path when `../shared` is missing.
pub fn read_frame() -> (Rgb8, DepthMap) {
    let dir = dkspose_shared::require("data/ycbv/data/0000");
    let c = image::open(dir.join("000001-color.png")).unwrap().to_rgb8();
    let rgb = Rgb8 { width: c.width() as usize, height: c.height() as usize, data: c.into_raw() };
    let d = image::open(dir.join("000001-depth.png")).unwrap().to_luma16();
    let depth = DepthMap {
        width: d.width() as usize,
        height: d.height() as usize,
        data: d.into_raw().into_iter().map(|v| v as f32 / 10000.0).collect(),
    };
    (rgb, depth)
}

/// The frame's camera (YCB-Video's camera of videos < 60).
pub fn intrinsics() -> Intrinsics {
    Intrinsics { fx: 1066.778, fy: 1067.487, cx: 312.9869, cy: 241.3109, width: 640, height: 480 }
}
