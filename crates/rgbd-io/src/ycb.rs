//! YCB-Video in its native layout: `-meta.mat` files ([`read_meta`]), class and
//! image lists, and the [`YcbDataset`] loader.
//!
//! Layout (root = the `YCB_Video_Dataset` directory):
//! `data/VVVV/NNNNNN-{color.png, depth.png, label.png, meta.mat}` (real videos),
//! `data_syn/NNNNNN-*` (synthetic), `image_sets/{classes.txt, train.txt,
//! keyframe.txt, …}` (lines like `0048/000001`), `models/<class>/{points.xyz,
//! textured.obj}`; FFB6D's copy of the lists may sit in `dataset_config/`.
//! Depth PNG value / `factor_depth` = metres. The label PNG holds the 1-based class
//! id per pixel (0 = background). Cameras: videos 0000–0059 were taken with the
//! first Asus camera (fx 1066.778), 0060–0091 with the second (fx 1077.836); both
//! are given by every real frame's `intrinsic_matrix`, which this loader uses (as
//! does the synthetic data, whose meta holds its own K).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dks_geom::{DepthMap, Intrinsics, Mask, Pose};
use nalgebra::Vector3;

use crate::json::rotation;
use crate::mat::{read_mat, MatArray, MatFile};
use crate::{read_bytes, IoError, Result};

/// Image size of every YCB-Video frame (pixels).
pub const YCB_WIDTH: usize = 640;
/// Image size of every YCB-Video frame (pixels).
pub const YCB_HEIGHT: usize = 480;

/// The content of one `NNNNNN-meta.mat`.
#[derive(Debug, Clone, PartialEq)]
pub struct YcbMeta {
    /// Per instance: the class id (1-based line number in `classes.txt`, as in
    /// `cls_indexes`) and the object→camera pose in metres (from `poses`, 3×4×n,
    /// re-orthonormalised to the nearest rotation).
    pub poses: Vec<(u32, Pose)>,
    /// Depth PNG value / `factor_depth` = metres (10000 in YCB-Video).
    pub factor_depth: f64,
    /// `intrinsic_matrix`, with the YCB-Video image size 640×480.
    pub intrinsics: Intrinsics,
    /// `center` (n×2, pixels `[u, v]`): the projected object centres, when stored.
    pub center: Option<Vec<[f64; 2]>>,
}

fn scalar(m: &MatFile, name: &str) -> Result<f64> {
    let a = m.numeric(name)?;
    if a.numel() != 1 {
        return Err(IoError::invalid(
            m.path(),
            format!("variable '{name}' has dimensions {:?}, expected a scalar", a.dims),
        ));
    }
    Ok(a.real[0])
}

fn expect_dims(m: &MatFile, a: &MatArray, ok: bool, want: &str) -> Result<()> {
    if ok {
        Ok(())
    } else {
        Err(IoError::invalid(
            m.path(),
            format!("variable '{}' has dimensions {:?}, expected {want}", a.name, a.dims),
        ))
    }
}

/// Reads a YCB-Video `-meta.mat`: `poses` (3×4 or 3×4×n), `cls_indexes` (n values,
/// integers ≥ 1), `factor_depth` (scalar > 0) and `intrinsic_matrix` (3×3 pinhole);
/// `center` when present. Errors name the file and the variable.
pub fn read_meta(path: &Path) -> Result<YcbMeta> {
    let m = read_mat(path)?;
    meta_from_mat(&m)
}

/// [`read_meta`] on an already parsed MAT-file.
pub fn meta_from_mat(m: &MatFile) -> Result<YcbMeta> {
    let path = m.path();
    let factor_depth = scalar(m, "factor_depth")?;
    if !(factor_depth.is_finite() && factor_depth > 0.0) {
        return Err(IoError::invalid(
            path,
            format!("factor_depth is {factor_depth}, expected > 0"),
        ));
    }
    let k = m.numeric("intrinsic_matrix")?;
    expect_dims(m, k, k.dims == [3, 3], "3×3")?;
    let kv = |i: usize, j: usize| k.real[i + 3 * j];
    let (fx, fy, cx, cy) = (kv(0, 0), kv(1, 1), kv(0, 2), kv(1, 2));
    let pinhole = [kv(1, 0), kv(2, 0), kv(0, 1), kv(2, 1)].iter().all(|v| *v == 0.0)
        && (kv(2, 2) - 1.0).abs() < 1e-9;
    if !pinhole || ![fx, fy, cx, cy].iter().all(|v| v.is_finite()) || fx <= 0.0 || fy <= 0.0 {
        return Err(IoError::invalid(
            path,
            format!(
                "intrinsic_matrix is not a pinhole K with fx, fy > 0: {:?} (column-major)",
                k.real
            ),
        ));
    }
    let intrinsics = Intrinsics { fx, fy, cx, cy, width: YCB_WIDTH, height: YCB_HEIGHT };

    let p = m.numeric("poses")?;
    let n = match p.dims.as_slice() {
        [3, 4] => 1,
        [3, 4, n] => *n,
        _ => {
            return Err(IoError::invalid(
                path,
                format!("variable 'poses' has dimensions {:?}, expected 3×4×n", p.dims),
            ))
        }
    };
    let c = m.numeric("cls_indexes")?;
    if c.numel() != n {
        return Err(IoError::invalid(
            path,
            format!(
                "cls_indexes has {} values but poses holds {n} poses (count mismatch)",
                c.numel()
            ),
        ));
    }
    let mut poses = Vec::with_capacity(n);
    for i in 0..n {
        let cls = c.real[i];
        if !(cls.is_finite() && cls >= 1.0 && cls.fract() == 0.0 && cls <= u32::MAX as f64) {
            return Err(IoError::invalid(
                path,
                format!("cls_indexes[{i}] is {cls}, expected a class id ≥ 1 (1-based)"),
            ));
        }
        let at = |r: usize, col: usize| p.real[r + 3 * col + 12 * i];
        let rm: Vec<f64> = (0..3)
            .flat_map(|r| (0..3).map(move |col| (r, col)))
            .map(|(r, col)| at(r, col))
            .collect();
        let t = Vector3::new(at(0, 3), at(1, 3), at(2, 3));
        let ctx = format!("poses(:, :, {}) (class {cls}): ", i + 1);
        if !rm.iter().chain(t.iter()).all(|v| v.is_finite()) {
            return Err(IoError::invalid(
                path,
                format!("{ctx}pose has non-finite (NaN/inf) values"),
            ));
        }
        let r = rotation(path, &rm, &ctx, "rotation")?;
        poses.push((cls as u32, Pose::new(r, t)));
    }
    let center = match m.get("center") {
        Some(a) if a.class.is_numeric() && a.dims == [n, 2] => {
            Some((0..n).map(|i| [a.real[i], a.real[i + n]]).collect())
        }
        _ => None,
    };
    Ok(YcbMeta { poses, factor_depth, intrinsics, center })
}

/// Reads a list file with one entry per line (`classes.txt`, `keyframe.txt`,
/// `train.txt`, …): trimmed, blank lines skipped. An empty list is an error.
pub fn read_list_txt(path: &Path) -> Result<Vec<String>> {
    let bytes = read_bytes(path)?;
    let text = std::str::from_utf8(&bytes)
        .map_err(|_| IoError::parse(path, "list file is not valid UTF-8 text"))?;
    let out: Vec<String> =
        text.lines().map(str::trim).filter(|l| !l.is_empty()).map(str::to_string).collect();
    if out.is_empty() {
        return Err(IoError::invalid(path, "list file is empty"));
    }
    Ok(out)
}

/// Reads FFB6D's `radius.txt`: one radius (metres) per class line, in
/// `classes.txt` order; every value finite and > 0.
pub fn read_radius_txt(path: &Path) -> Result<Vec<f64>> {
    let lines = read_list_txt(path)?;
    lines
        .iter()
        .enumerate()
        .map(|(i, l)| match l.parse::<f64>() {
            Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
            _ => Err(IoError::parse(
                path,
                format!("line {}: \"{l}\" is not a positive radius in metres", i + 1),
            )),
        })
        .collect()
}

/// Reads `points.xyz`: rows of `x y z` (metres, model frame).
pub fn read_points_xyz(path: &Path) -> Result<Vec<[f64; 3]>> {
    crate::keypoints::read_keypoints_txt(path)
}

/// A YCB-Video frame id: `"0048/000001"` (real video 48, frame 1) or
/// `"data_syn/000000"` (synthetic).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum YcbFrameId {
    /// Real video and frame number.
    Real { video: u32, frame: u32 },
    /// Synthetic frame number in `data_syn/`.
    Syn { frame: u32 },
}

impl YcbFrameId {
    /// Parses `VVVV/NNNNNN`, `data/VVVV/NNNNNN` or `data_syn/NNNNNN`.
    pub fn parse(s: &str) -> Option<YcbFrameId> {
        let s = s.trim().trim_start_matches("data/");
        let digits = |x: &str| !x.is_empty() && x.bytes().all(|b| b.is_ascii_digit());
        let (a, b) = s.split_once('/')?;
        if a == "data_syn" && digits(b) {
            return Some(YcbFrameId::Syn { frame: b.parse().ok()? });
        }
        if digits(a) && digits(b) {
            return Some(YcbFrameId::Real { video: a.parse().ok()?, frame: b.parse().ok()? });
        }
        None
    }

    /// The file prefix below the root, e.g. `data/0048/000001` (append `-color.png`).
    pub fn prefix(&self, root: &Path) -> PathBuf {
        match self {
            YcbFrameId::Real { video, frame } => {
                root.join("data").join(format!("{video:04}")).join(format!("{frame:06}"))
            }
            YcbFrameId::Syn { frame } => root.join("data_syn").join(format!("{frame:06}")),
        }
    }
}

impl std::fmt::Display for YcbFrameId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            YcbFrameId::Real { video, frame } => write!(f, "{video:04}/{frame:06}"),
            YcbFrameId::Syn { frame } => write!(f, "data_syn/{frame:06}"),
        }
    }
}

/// Per-instance masks from a label image (class id per pixel): for each class id in
/// `classes`, the pixels equal to it.
pub fn masks_from_label(label: &[u8], width: usize, height: usize, classes: &[u32]) -> Vec<Mask> {
    classes
        .iter()
        .map(|&c| Mask { width, height, data: label.iter().map(|&l| u32::from(l) == c).collect() })
        .collect()
}

/// Reads an 8-bit label PNG (class id per pixel, row-major H×W).
pub fn read_label_png(path: &Path) -> Result<(usize, usize, Vec<u8>)> {
    let bytes = read_bytes(path)?;
    let img = image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
        .map_err(|e| IoError::parse(path, format!("cannot decode label PNG: {e}")))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let data = match img {
        image::DynamicImage::ImageLuma8(b) => b.into_raw(),
        other => {
            return Err(IoError::invalid(
                path,
                format!(
                    "label image is {:?}, expected 8-bit gray (class id per pixel)",
                    other.color()
                ),
            ))
        }
    };
    Ok((w, h, data))
}

/// Reads a 16-bit depth PNG and divides by `factor_depth` (→ metres; 0 stays 0).
pub fn read_ycb_depth(path: &Path, factor_depth: f64) -> Result<DepthMap> {
    // BOP's reader multiplies by depth_scale (mm per unit) and divides by 1000.
    crate::images::read_depth(path, 1000.0 / factor_depth)
}

/// Class names of `classes.txt` keyed by their 1-based id.
pub fn class_map(names: &[String]) -> BTreeMap<u32, String> {
    names.iter().enumerate().map(|(i, n)| (i as u32 + 1, n.clone())).collect()
}
