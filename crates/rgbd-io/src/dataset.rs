//! One interface over every dataset layout: [`RgbdDataset`], implemented by
//! [`BopDataset`](crate::BopDataset), [`YcbDataset`](crate::ycb::YcbDataset) and
//! [`LinemodDataset`](crate::linemod::LinemodDataset); [`open_dataset`] picks the
//! right one from the files under a root.
//!
//! Downstream code sees only [`Frame`]s (RGB, depth in metres, K, ground truth with
//! model→camera poses in metres and visible masks when the dataset has them),
//! object ids and model meshes in metres — never the file format.

use std::path::{Path, PathBuf};

use dks_geom::Mesh;

use crate::ply::{read_ply, LengthUnit};
use crate::{Frame, IoError, Result};

/// Identifies one frame of a dataset. The meaning of the numbers depends on the
/// layout: BOP `split/scene/image`; YCB-Video `data/video/frame` or
/// `data_syn/0/frame`; LineMOD `data/object/image`.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct FrameId {
    /// BOP split (`test`, `train_pbr`, …), or `data` / `data_syn` (YCB-Video), or
    /// `data` (LineMOD).
    pub split: String,
    /// BOP scene id, YCB-Video video number (0 for `data_syn`), LineMOD object id.
    pub scene: u32,
    /// Image / frame number.
    pub image: u32,
}

impl std::fmt::Display for FrameId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{:06}/{:06}", self.split, self.scene, self.image)
    }
}

/// The dataset layouts this crate reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// BOP (lm, lmo, ycbv, tless, … in the BOP release format).
    Bop,
    /// YCB-Video in its native (PoseCNN) layout.
    Ycb,
    /// LineMOD as preprocessed for DenseFusion / PVN3D / FFB6D.
    Linemod,
}

/// A dataset on disk. Frames come out in metres, OpenCV camera frame, H×W
/// row-major images; ground-truth poses model→camera in metres; models in metres.
pub trait RgbdDataset {
    /// Short name of the layout (`"bop"`, `"ycbv"`, `"linemod"`).
    fn name(&self) -> &str;
    /// The dataset root.
    fn root(&self) -> &Path;
    /// Every frame the dataset lists, sorted.
    fn frame_ids(&self) -> Result<Vec<FrameId>>;
    /// Loads one frame with its ground truth.
    fn load_frame(&self, id: &FrameId) -> Result<Frame>;
    /// The ground truth and intrinsics of a frame; layouts that can (BOP) leave the
    /// images out (0×0), so that scoring a results CSV needs no image files.
    fn load_gt_frame(&self, id: &FrameId) -> Result<Frame> {
        self.load_frame(id)
    }
    /// The object ids of the dataset (BOP obj_id, YCB-Video 1-based class id,
    /// LineMOD object number), sorted.
    fn object_ids(&self) -> Result<Vec<u32>>;
    /// The model of an object in metres, model frame. Point-only models (YCB-Video
    /// `points.xyz`) come back as a mesh without faces.
    fn model(&self, obj_id: u32) -> Result<Mesh>;
    /// The model file `model` reads (for messages and for other loaders, e.g. OBJ).
    fn model_path(&self, obj_id: u32) -> PathBuf;
}

/// Smallest plausible model extent (bounding-box diagonal), metres.
pub const MIN_MODEL_EXTENT_M: f64 = 1e-3;
/// Largest plausible model extent (bounding-box diagonal), metres.
pub const MAX_MODEL_EXTENT_M: f64 = 5.0;

/// Checks that a model already converted to metres has a plausible size for an
/// object (bounding-box diagonal within [1 mm, 5 m]); a model in the wrong unit
/// (a metre file read as mm, or the reverse) fails here instead of being scaled
/// silently. `unit` is the unit the file was declared to be in.
pub fn check_model_extent(path: &Path, vertices: &[[f32; 3]], unit: LengthUnit) -> Result<()> {
    if vertices.is_empty() {
        return Err(IoError::invalid(path, "model has no vertices"));
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for v in vertices {
        for k in 0..3 {
            let x = f64::from(v[k]);
            if !x.is_finite() {
                return Err(IoError::invalid(path, "model has a non-finite vertex"));
            }
            lo[k] = lo[k].min(x);
            hi[k] = hi[k].max(x);
        }
    }
    let ext = (0..3).map(|k| (hi[k] - lo[k]).powi(2)).sum::<f64>().sqrt();
    if !(MIN_MODEL_EXTENT_M..=MAX_MODEL_EXTENT_M).contains(&ext) {
        let (shown, u) = match unit {
            LengthUnit::Metre => (ext, "m"),
            LengthUnit::Millimetre => (ext * 1000.0, "mm"),
        };
        return Err(IoError::invalid(
            path,
            format!(
                "bad units: model extent is {shown:.6} {u} in its declared unit ({unit:?}), \
                 implausible for an object (expected {MIN_MODEL_EXTENT_M} m to \
                 {MAX_MODEL_EXTENT_M} m); is the file in another unit?"
            ),
        ));
    }
    Ok(())
}

/// Reads a PLY model declared to be in `unit` and checks its extent
/// ([`check_model_extent`]); returns the mesh in metres.
pub fn read_model_ply(path: &Path, unit: LengthUnit) -> Result<Mesh> {
    let m = read_ply(path, unit)?;
    check_model_extent(path, &m.vertices, unit)?;
    Ok(m)
}

/// Detects the layout of a dataset root: `data/` with `*-meta.mat` files or
/// `image_sets/` → YCB-Video; `data/NN/gt.yml` → LineMOD; `camera*.json`,
/// `models/models_info.json` or split folders of 6-digit scenes → BOP.
pub fn detect_layout(root: &Path) -> Result<Layout> {
    if !root.is_dir() {
        return Err(IoError::NotFound { path: root.to_path_buf() });
    }
    let data = root.join("data");
    if data.is_dir() {
        let mut subdirs = crate::bop::read_dir_sorted(&data)?;
        subdirs.retain(|p| p.is_dir());
        if subdirs.iter().any(|d| d.join("gt.yml").is_file()) {
            return Ok(Layout::Linemod);
        }
        if root.join("image_sets").is_dir()
            || root.join("data_syn").is_dir()
            || subdirs.iter().any(|d| {
                std::fs::read_dir(d).is_ok_and(|mut rd| {
                    rd.any(|e| {
                        e.is_ok_and(|e| e.file_name().to_string_lossy().ends_with("-meta.mat"))
                    })
                })
            })
        {
            return Ok(Layout::Ycb);
        }
    }
    if root.join("data_syn").is_dir() || root.join("image_sets").is_dir() {
        return Ok(Layout::Ycb);
    }
    let has_camera = crate::bop::read_dir_sorted(root)?.iter().any(|p| {
        p.file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with("camera") && n.ends_with(".json"))
    });
    if has_camera
        || root.join("models").join("models_info.json").is_file()
        || !crate::bop::BopDataset::find_splits(root)?.is_empty()
    {
        return Ok(Layout::Bop);
    }
    Err(IoError::invalid(
        root,
        "unknown dataset layout: expected BOP (camera.json, models/, split/NNNNNN/), \
         YCB-Video (data/VVVV/NNNNNN-meta.mat, image_sets/) or LineMOD \
         (data/NN/gt.yml)",
    ))
}

/// Opens the dataset under `root` with the loader of its detected layout.
pub fn open_dataset(root: &Path) -> Result<Box<dyn RgbdDataset>> {
    Ok(match detect_layout(root)? {
        Layout::Bop => Box::new(crate::BopDataset::open(root)?),
        Layout::Ycb => Box::new(crate::ycb::YcbDataset::open(root)?),
        Layout::Linemod => Box::new(crate::linemod::LinemodDataset::open(root)?),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn extent_check_catches_wrong_units() {
        let p = Path::new("m.ply");
        let box_m = [[0.0f32, 0.0, 0.0], [0.1, 0.05, 0.02]];
        assert!(check_model_extent(p, &box_m, LengthUnit::Metre).is_ok());
        // A metre model read as mm: 0.1 mm extent.
        let tiny: Vec<[f32; 3]> = box_m.iter().map(|v| v.map(|x| x / 1000.0)).collect();
        let e = check_model_extent(p, &tiny, LengthUnit::Millimetre).unwrap_err().to_string();
        assert!(e.contains("m.ply") && e.contains("bad units") && e.contains("mm"), "{e}");
        // A mm model read as metres: 112 m extent.
        let huge: Vec<[f32; 3]> = box_m.iter().map(|v| v.map(|x| x * 1000.0)).collect();
        assert!(check_model_extent(p, &huge, LengthUnit::Metre).is_err());
        assert!(check_model_extent(p, &[], LengthUnit::Metre).is_err());
    }
}
