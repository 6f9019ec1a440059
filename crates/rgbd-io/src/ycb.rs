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

use dks_geom::{DepthMap, Intrinsics, Mask, Mesh, Pose};

use crate::Frame;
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

/// The two real YCB-Video cameras: `(fx, fy, cx, cy)` of videos 0000–0059
/// (`asus-uw.json`) and 0060–0091 (`asus-cmu.json`).
pub const YCB_CAMERAS: [(f64, f64, f64, f64); 2] =
    [(1066.778, 1067.487, 312.9869, 241.3109), (1077.836, 1078.189, 323.7872, 279.6921)];

/// The camera of a real video: the first for videos < 60, the second otherwise
/// (640×480). Synthetic frames carry their own K in the meta file.
pub fn ycb_camera(video: u32) -> Intrinsics {
    let (fx, fy, cx, cy) = YCB_CAMERAS[usize::from(video >= 60)];
    Intrinsics { fx, fy, cx, cy, width: YCB_WIDTH, height: YCB_HEIGHT }
}

/// Reads a frame list (`image_sets/keyframe.txt`, `train.txt`, FFB6D's
/// `test_data_list.txt`): one `VVVV/NNNNNN`, `data/VVVV/NNNNNN` or
/// `data_syn/NNNNNN` per line.
pub fn read_frame_list(path: &Path) -> Result<Vec<YcbFrameId>> {
    read_list_txt(path)?
        .iter()
        .enumerate()
        .map(|(i, l)| {
            YcbFrameId::parse(l).ok_or_else(|| {
                IoError::parse(
                    path,
                    format!("line {}: \"{l}\" is not a frame id like 0048/000001", i + 1),
                )
            })
        })
        .collect()
}

/// A YCB-Video dataset in its native layout (see the module documentation).
#[derive(Debug, Clone)]
pub struct YcbDataset {
    root: PathBuf,
    classes: Vec<String>,
    list: Option<Vec<YcbFrameId>>,
}

fn frame_id_of(id: &YcbFrameId) -> crate::dataset::FrameId {
    match *id {
        YcbFrameId::Real { video, frame } => {
            crate::dataset::FrameId { split: "data".into(), scene: video, image: frame }
        }
        YcbFrameId::Syn { frame } => {
            crate::dataset::FrameId { split: "data_syn".into(), scene: 0, image: frame }
        }
    }
}

fn ycb_id_of(root: &Path, id: &crate::dataset::FrameId) -> Result<YcbFrameId> {
    match id.split.as_str() {
        "data" => Ok(YcbFrameId::Real { video: id.scene, frame: id.image }),
        "data_syn" => Ok(YcbFrameId::Syn { frame: id.image }),
        s => Err(IoError::invalid(
            root,
            format!("frame {id}: split \"{s}\" is not a YCB-Video split (data, data_syn)"),
        )),
    }
}

fn meta_frames(dir: &Path) -> Result<Vec<u32>> {
    let mut out = Vec::new();
    for p in crate::bop::read_dir_sorted(dir)? {
        let Some(n) = p.file_name().and_then(|n| n.to_str()) else { continue };
        if let Some(stem) = n.strip_suffix("-meta.mat") {
            if let Ok(f) = stem.parse::<u32>() {
                out.push(f);
            }
        }
    }
    out.sort_unstable();
    Ok(out)
}

impl YcbDataset {
    /// Opens a root; reads `image_sets/classes.txt` (else `dataset_config/classes.txt`).
    /// [`frame_ids`](crate::RgbdDataset::frame_ids) lists every frame with a
    /// `-meta.mat` under `data/` and `data_syn/`; see [`with_list`](Self::with_list).
    pub fn open(root: &Path) -> Result<Self> {
        if !root.is_dir() {
            return Err(IoError::NotFound { path: root.to_path_buf() });
        }
        let a = root.join("image_sets").join("classes.txt");
        let b = root.join("dataset_config").join("classes.txt");
        let classes = read_list_txt(if a.is_file() || !b.is_file() { &a } else { &b })?;
        Ok(YcbDataset { root: root.to_path_buf(), classes, list: None })
    }

    /// Restricts the frames to a list file relative to the root, e.g.
    /// `image_sets/keyframe.txt`.
    pub fn with_list(mut self, rel: &str) -> Result<Self> {
        self.list = Some(read_frame_list(&self.root.join(rel))?);
        Ok(self)
    }

    /// Class names, index `i` = class id `i + 1`.
    pub fn classes(&self) -> &[String] {
        &self.classes
    }

    /// Name of a 1-based class id.
    pub fn class_name(&self, obj_id: u32) -> Result<&str> {
        obj_id
            .checked_sub(1)
            .and_then(|i| self.classes.get(i as usize))
            .map(String::as_str)
            .ok_or_else(|| {
                IoError::invalid(
                    &self.root.join("image_sets/classes.txt"),
                    format!(
                        "unknown class id {obj_id} (classes.txt has 1..={})",
                        self.classes.len()
                    ),
                )
            })
    }

    /// `models/<class>/textured.obj` of a class (read it with the OBJ loader).
    pub fn textured_obj_path(&self, obj_id: u32) -> Result<PathBuf> {
        Ok(self.root.join("models").join(self.class_name(obj_id)?).join("textured.obj"))
    }

    /// Every frame of the native layout (or of the list given to `with_list`).
    pub fn ycb_frame_ids(&self) -> Result<Vec<YcbFrameId>> {
        if let Some(l) = &self.list {
            return Ok(l.clone());
        }
        let mut out = Vec::new();
        let data = self.root.join("data");
        if data.is_dir() {
            for d in crate::bop::read_dir_sorted(&data)? {
                let Some(n) = d.file_name().and_then(|n| n.to_str()) else { continue };
                let Ok(video) = n.parse::<u32>() else { continue };
                if d.is_dir() {
                    out.extend(
                        meta_frames(&d)?.into_iter().map(|frame| YcbFrameId::Real { video, frame }),
                    );
                }
            }
        }
        let syn = self.root.join("data_syn");
        if syn.is_dir() {
            out.extend(meta_frames(&syn)?.into_iter().map(|frame| YcbFrameId::Syn { frame }));
        }
        Ok(out)
    }

    /// Loads a frame: `-color.png` (RGB), `-depth.png` / `factor_depth` (metres),
    /// `-meta.mat` (poses, K) and `-label.png`, whose pixels equal to an
    /// instance's class id give its visible mask. All images must be the same size
    /// and every class id must be in `classes.txt`.
    pub fn load_ycb_frame(&self, id: &YcbFrameId) -> Result<Frame> {
        let pre = id.prefix(&self.root).to_string_lossy().into_owned();
        let color = PathBuf::from(format!("{pre}-color.png"));
        let depth_p = PathBuf::from(format!("{pre}-depth.png"));
        let label_p = PathBuf::from(format!("{pre}-label.png"));
        let meta_p = PathBuf::from(format!("{pre}-meta.mat"));
        let meta = read_meta(&meta_p)?;
        for (cls, _) in &meta.poses {
            if *cls as usize > self.classes.len() {
                return Err(IoError::invalid(
                    &meta_p,
                    format!(
                        "unknown class id {cls} in cls_indexes (classes.txt has 1..={})",
                        self.classes.len()
                    ),
                ));
            }
        }
        let rgb = crate::images::read_rgb(&color)?;
        let depth = read_ycb_depth(&depth_p, meta.factor_depth)?;
        let (lw, lh, label) = read_label_png(&label_p)?;
        let size = (rgb.width, rgb.height);
        for (p, w, h) in [(&depth_p, depth.width, depth.height), (&label_p, lw, lh)] {
            if (w, h) != size {
                return Err(IoError::invalid(
                    p,
                    format!(
                        "size mismatch: image is {w}×{h} but the colour image is {}×{}",
                        size.0, size.1
                    ),
                ));
            }
        }
        let mut intrinsics = meta.intrinsics;
        intrinsics.width = rgb.width;
        intrinsics.height = rgb.height;
        let classes: Vec<u32> = meta.poses.iter().map(|(c, _)| *c).collect();
        let masks = masks_from_label(&label, lw, lh, &classes);
        let gt = meta
            .poses
            .into_iter()
            .zip(masks)
            .enumerate()
            .map(|(i, ((obj_id, pose), m))| crate::GtInstance {
                obj_id,
                gt_index: i,
                pose,
                mask_visib: Some(m),
                visib_fract: None,
            })
            .collect();
        let (scene_id, im_id) = match *id {
            YcbFrameId::Real { video, frame } => (video, frame),
            YcbFrameId::Syn { frame } => (0, frame),
        };
        Ok(Frame { scene_id, im_id, rgb, depth, intrinsics, gt })
    }
}

impl crate::dataset::RgbdDataset for YcbDataset {
    fn name(&self) -> &str {
        "ycbv"
    }

    fn root(&self) -> &Path {
        &self.root
    }

    /// `data/VVVV/NNNNNN` → split `data`, scene = video, image = frame;
    /// `data_syn/NNNNNN` → split `data_syn`, scene 0.
    fn frame_ids(&self) -> Result<Vec<crate::dataset::FrameId>> {
        Ok(self.ycb_frame_ids()?.iter().map(frame_id_of).collect())
    }

    fn load_frame(&self, id: &crate::dataset::FrameId) -> Result<Frame> {
        self.load_ycb_frame(&ycb_id_of(&self.root, id)?)
    }

    /// 1..=number of lines of classes.txt.
    fn object_ids(&self) -> Result<Vec<u32>> {
        Ok((1..=self.classes.len() as u32).collect())
    }

    /// `models/<class>/points.xyz` (metres) as a mesh without faces, extent-checked.
    fn model(&self, obj_id: u32) -> Result<Mesh> {
        let p = self.model_path(obj_id);
        self.class_name(obj_id)?;
        let pts = read_points_xyz(&p)?;
        let vertices: Vec<[f32; 3]> =
            pts.iter().map(|v| [v[0] as f32, v[1] as f32, v[2] as f32]).collect();
        crate::dataset::check_model_extent(&p, &vertices, crate::LengthUnit::Metre)?;
        Ok(Mesh {
            vertices,
            faces: Vec::new(),
            colors: None,
            normals: None,
            uvs: None,
            texture: None,
        })
    }

    fn model_path(&self, obj_id: u32) -> PathBuf {
        let name = self.class_name(obj_id).unwrap_or("unknown_class");
        self.root.join("models").join(name).join("points.xyz")
    }
}
