//! A BOP scene writer tuned for generation throughput.
//!
//! Same layout, file names, pixel values and JSON as [`rgbd_io::BopSceneWriter`]
//! (`rgb/IMID.png` 8-bit RGB, `depth/IMID.png` 16-bit `round(1000·z/depth_scale)`,
//! `mask_visib/IMID_i.png` and `mask/IMID_i.png` 8-bit 0/255, and the three scene
//! JSON files), with two differences that make it several times faster:
//!
//! - PNGs are encoded with the fast deflate setting (`CompressionType::Fast`):
//!   lossless and readable by every PNG decoder, files somewhat larger; the `Sub`
//!   row filter for RGB and depth, none for the 0/255 masks (instead of the costly
//!   adaptive per-row filter choice).
//! - Image files are written to a temporary file in the same directory and renamed
//!   over the target **without fsync**. The rename keeps every file complete or
//!   absent when the *process* dies (kill, panic, OOM), which is what resuming
//!   relies on; after an OS crash or power loss recently written images may be lost
//!   or empty (the OS has not flushed them yet). The scene JSON files still go
//!   through `rgbd_io`'s fsynced atomic write, and are written by
//!   [`FastSceneWriter::finish`] only, which the caller calls every few frames.
//!   A frame whose images exist but whose JSON record is missing is simply rendered
//!   again on resume.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use dks_geom::{DepthMap, Intrinsics, Mask, Rgb8};
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder};
use rgbd_io::{GtEntry, GtInfo, SceneCamera};

use crate::SynthError;

const MM_PER_M: f64 = 1000.0;

fn write_err(path: &Path, msg: impl Into<String>) -> SynthError {
    SynthError::Write { path: path.to_path_buf(), msg: msg.into() }
}

/// Encodes a `w × h` image (`bytes` row-major; 16-bit samples in native byte order,
/// as `image` expects) as PNG with fast compression and the row filter `filter`.
fn encode_png(
    path: &Path,
    bytes: &[u8],
    w: usize,
    h: usize,
    ct: ExtendedColorType,
    filter: FilterType,
) -> Result<Vec<u8>, SynthError> {
    let mut out = Vec::with_capacity(bytes.len() / 2 + 1024);
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, filter)
        .write_image(bytes, w as u32, h as u32, ct)
        .map_err(|e| write_err(path, format!("cannot encode PNG: {e}")))?;
    Ok(out)
}

/// Writes `bytes` to `path` via a temporary file in the same directory and a rename,
/// without fsync (see the module docs). Creates missing parent directories.
pub fn write_no_sync(path: &Path, bytes: &[u8]) -> Result<(), SynthError> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir).map_err(|e| write_err(&dir, e.to_string()))?;
    let name = path
        .file_name()
        .ok_or_else(|| write_err(path, "path has no file name"))?
        .to_string_lossy()
        .into_owned();
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let tmp = dir.join(format!(".{name}.tmp{}-{n}", std::process::id()));
    let res = (|| {
        let mut f = std::fs::File::create(&tmp).map_err(|e| write_err(&tmp, e.to_string()))?;
        f.write_all(bytes).map_err(|e| write_err(&tmp, e.to_string()))?;
        drop(f);
        std::fs::rename(&tmp, path).map_err(|e| write_err(path, e.to_string()))
    })();
    if res.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    res
}

/// Writes an 8-bit RGB PNG (fast compression, no fsync).
pub fn write_rgb_png_fast(path: &Path, img: &Rgb8) -> Result<(), SynthError> {
    if img.data.len() != img.width * img.height * 3 {
        return Err(write_err(path, "rgb buffer size does not match width × height × 3"));
    }
    let png = encode_png(
        path,
        &img.data,
        img.width,
        img.height,
        ExtendedColorType::Rgb8,
        FilterType::Sub,
    )?;
    write_no_sync(path, &png)
}

/// Writes depth (m, row-major H×W) as a 16-bit PNG of `round(1000·z/depth_scale)`
/// (NaN, zero and negative → 0; values beyond 16 bits are an error), fast, no fsync.
pub fn write_depth_png_fast(
    path: &Path,
    depth: &DepthMap,
    depth_scale: f64,
) -> Result<(), SynthError> {
    if !(depth_scale.is_finite() && depth_scale > 0.0) {
        return Err(write_err(path, format!("depth_scale is {depth_scale}, expected > 0")));
    }
    if depth.data.len() != depth.width * depth.height {
        return Err(write_err(path, "depth buffer size does not match width × height"));
    }
    let mut ne = Vec::with_capacity(depth.data.len() * 2);
    for (i, &z) in depth.data.iter().enumerate() {
        let q = if z.is_nan() || z <= 0.0 {
            0u16
        } else {
            let q = (z as f64 * MM_PER_M / depth_scale).round();
            if q > u16::MAX as f64 {
                return Err(write_err(
                    path,
                    format!(
                        "depth {z} m at pixel ({}, {}) is out of the 16-bit range for depth_scale {depth_scale}",
                        i % depth.width,
                        i / depth.width
                    ),
                ));
            }
            q as u16
        };
        ne.extend_from_slice(&q.to_ne_bytes());
    }
    let png =
        encode_png(path, &ne, depth.width, depth.height, ExtendedColorType::L16, FilterType::Sub)?;
    write_no_sync(path, &png)
}

/// Writes a mask as an 8-bit gray PNG (255 = object), fast, no fsync.
pub fn write_mask_png_fast(path: &Path, mask: &Mask) -> Result<(), SynthError> {
    if mask.data.len() != mask.width * mask.height {
        return Err(write_err(path, "mask buffer size does not match width × height"));
    }
    let px: Vec<u8> = mask.data.iter().map(|&b| if b { 255 } else { 0 }).collect();
    let png = encode_png(
        path,
        &px,
        mask.width,
        mask.height,
        ExtendedColorType::L8,
        FilterType::NoFilter,
    )?;
    write_no_sync(path, &png)
}

/// Writer of one BOP scene directory `split_dir/{scene_id:06}`; resumes from the
/// scene JSON files already there. See the module docs for durability.
#[derive(Debug)]
pub struct FastSceneWriter {
    dir: PathBuf,
    depth_scale: f64,
    cameras: BTreeMap<u32, SceneCamera>,
    gt: BTreeMap<u32, Vec<GtEntry>>,
    gt_info: BTreeMap<u32, Vec<GtInfo>>,
}

impl FastSceneWriter {
    /// Opens (creating) the scene directory and loads its existing JSON records.
    /// Refuses to resume a scene written with another `depth_scale`.
    pub fn create(split_dir: &Path, scene_id: u32, depth_scale: f64) -> Result<Self, SynthError> {
        let dir = split_dir.join(format!("{scene_id:06}"));
        if !(depth_scale.is_finite() && depth_scale > 0.0) {
            return Err(write_err(&dir, format!("depth_scale is {depth_scale}, expected > 0")));
        }
        std::fs::create_dir_all(&dir).map_err(|e| write_err(&dir, e.to_string()))?;
        let cam_path = dir.join("scene_camera.json");
        let cameras = if cam_path.is_file() {
            rgbd_io::read_scene_camera(&cam_path)?
        } else {
            BTreeMap::new()
        };
        if let Some((im, c)) = cameras.iter().find(|(_, c)| c.depth_scale != depth_scale) {
            return Err(write_err(
                &cam_path,
                format!(
                    "cannot resume: image {im} has depth_scale {}, writer uses {depth_scale}",
                    c.depth_scale
                ),
            ));
        }
        let gt_path = dir.join("scene_gt.json");
        let gt =
            if gt_path.is_file() { rgbd_io::read_scene_gt(&gt_path)? } else { BTreeMap::new() };
        let info_path = dir.join("scene_gt_info.json");
        let gt_info = if info_path.is_file() {
            rgbd_io::read_scene_gt_info(&info_path)?
        } else {
            BTreeMap::new()
        };
        Ok(FastSceneWriter { dir, depth_scale, cameras, gt, gt_info })
    }

    /// The scene directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// True when `im_id` is recorded (written by this writer or loaded on resume).
    pub fn has_frame(&self, im_id: u32) -> bool {
        self.cameras.contains_key(&im_id)
            && self.gt.contains_key(&im_id)
            && self.gt_info.contains_key(&im_id)
    }

    /// Writes the frame's images (rgb, depth, per instance `i` the visible mask (third
    /// tuple field) and the full mask (fourth)) and records K and the GT in memory;
    /// [`FastSceneWriter::finish`] writes the JSON. All sizes must equal `k`'s.
    pub fn write_frame(
        &mut self,
        im_id: u32,
        rgb: &Rgb8,
        depth: &DepthMap,
        k: &Intrinsics,
        gt: &[(GtEntry, GtInfo, Mask, Mask)],
    ) -> Result<(), SynthError> {
        let size = (rgb.width, rgb.height);
        let stem = format!("{im_id:06}");
        let rgb_path = self.dir.join("rgb").join(format!("{stem}.png"));
        let depth_path = self.dir.join("depth").join(format!("{stem}.png"));
        let mismatch = |p: &Path, what: &str, w: usize, h: usize| {
            write_err(
                p,
                format!("size mismatch: {what} is {w}×{h} but rgb is {}×{}", size.0, size.1),
            )
        };
        if (depth.width, depth.height) != size {
            return Err(mismatch(&depth_path, "depth", depth.width, depth.height));
        }
        if !k.is_valid() || (k.width, k.height) != size {
            return Err(mismatch(
                &rgb_path,
                "invalid or differently sized intrinsics",
                k.width,
                k.height,
            ));
        }
        for (i, (e, _, mv, mf)) in gt.iter().enumerate() {
            let mp = self.dir.join("mask_visib").join(format!("{stem}_{i:06}.png"));
            if (mv.width, mv.height) != size {
                return Err(mismatch(&mp, "visible mask", mv.width, mv.height));
            }
            if (mf.width, mf.height) != size {
                return Err(mismatch(&mp, "full mask", mf.width, mf.height));
            }
            if !e.pose.is_valid(1e-3) {
                return Err(write_err(
                    &mp,
                    format!("gt {i}: pose is not finite or not a rotation"),
                ));
            }
        }
        write_rgb_png_fast(&rgb_path, rgb)?;
        write_depth_png_fast(&depth_path, depth, self.depth_scale)?;
        for (i, (_, _, mv, mf)) in gt.iter().enumerate() {
            let name = format!("{stem}_{i:06}.png");
            write_mask_png_fast(&self.dir.join("mask_visib").join(&name), mv)?;
            write_mask_png_fast(&self.dir.join("mask").join(&name), mf)?;
        }
        self.cameras.insert(im_id, SceneCamera::from_intrinsics(k, self.depth_scale));
        self.gt.insert(im_id, gt.iter().map(|g| g.0.clone()).collect());
        self.gt_info.insert(im_id, gt.iter().map(|g| g.1.clone()).collect());
        Ok(())
    }

    /// Writes `scene_camera.json`, `scene_gt.json` and `scene_gt_info.json`
    /// (atomically, fsynced) from everything recorded so far.
    pub fn finish(&mut self) -> Result<(), SynthError> {
        rgbd_io::write_scene_camera(&self.dir.join("scene_camera.json"), &self.cameras)?;
        rgbd_io::write_scene_gt(&self.dir.join("scene_gt.json"), &self.gt)?;
        rgbd_io::write_scene_gt_info(&self.dir.join("scene_gt_info.json"), &self.gt_info)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(tag: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("dks-synth-fastwrite-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn fast_pngs_read_back_exactly_with_rgbd_io() {
        let d = tmp("rt");
        let (w, h) = (37, 23);
        let rgb = Rgb8 {
            width: w,
            height: h,
            data: (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect(),
        };
        let depth = DepthMap {
            width: w,
            height: h,
            data: (0..w * h)
                .map(|i| if i % 5 == 0 { 0.0 } else { 0.3 + i as f32 * 1e-3 })
                .collect(),
        };
        let mask = Mask { width: w, height: h, data: (0..w * h).map(|i| i % 3 == 0).collect() };
        write_rgb_png_fast(&d.join("a/rgb.png"), &rgb).unwrap();
        write_depth_png_fast(&d.join("depth.png"), &depth, 0.1).unwrap();
        write_mask_png_fast(&d.join("mask.png"), &mask).unwrap();
        assert_eq!(rgbd_io::read_rgb(&d.join("a/rgb.png")).unwrap(), rgb);
        assert_eq!(rgbd_io::read_mask(&d.join("mask.png")).unwrap(), mask);
        let back = rgbd_io::read_depth(&d.join("depth.png"), 0.1).unwrap();
        for (a, b) in back.data.iter().zip(&depth.data) {
            assert!((a - b).abs() <= 0.5e-4 + 1e-6, "{a} vs {b}");
        }
        // Same pixel values as rgbd-io's own writer.
        rgbd_io::write_depth_png(&d.join("depth_ref.png"), &depth, 0.1).unwrap();
        assert_eq!(rgbd_io::read_depth(&d.join("depth_ref.png"), 0.1).unwrap(), back);
        // No temporary files left behind.
        let stray: Vec<_> = std::fs::read_dir(&d)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
            .collect();
        assert!(stray.is_empty());
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn bad_inputs_are_errors_naming_the_file() {
        let d = tmp("bad");
        let depth = DepthMap { width: 2, height: 1, data: vec![0.5, 1e6] };
        let e = write_depth_png_fast(&d.join("far.png"), &depth, 1.0).unwrap_err().to_string();
        assert!(e.contains("far.png") && e.contains("16-bit"), "{e}");
        let mask = Mask { width: 3, height: 3, data: vec![true; 4] };
        let e = write_mask_png_fast(&d.join("m.png"), &mask).unwrap_err().to_string();
        assert!(e.contains("m.png"), "{e}");
        assert!(FastSceneWriter::create(&d, 0, 0.0).is_err());
        let _ = std::fs::remove_dir_all(&d);
    }
}
