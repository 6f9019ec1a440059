//! BOP dataset reading ([`BopDataset`]) and scene writing ([`BopSceneWriter`]).
//!
//! Layout (BOP): `root/{camera*.json, models/, models_eval/, <split>/<scene:06>/}`
//! with each scene holding `rgb/` (PNG or JPEG), `depth/` (16-bit PNG),
//! `mask/` and `mask_visib/` (`<im:06>_<gt:06>.png`) and the JSON files
//! `scene_camera.json`, `scene_gt.json`, `scene_gt_info.json`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dks_geom::{DepthMap, Intrinsics, Mask, Mesh, Pose, Rgb8};

use crate::images::{
    depth_png_bytes, mask_png_bytes, read_depth, read_mask, read_rgb, rgb_png_bytes,
};
use crate::json::{
    read_camera_json, read_models_info, read_scene_camera, read_scene_gt, read_scene_gt_info,
    write_scene_camera, write_scene_gt, write_scene_gt_info, CameraJson, GtEntry, GtInfo,
    ModelInfo, SceneCamera,
};
use crate::ply::LengthUnit;
use crate::{IoError, Result};

/// One annotated object instance of a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct GtInstance {
    pub obj_id: u32,
    /// Index of this instance in `scene_gt[im_id]` (and in the mask file names).
    pub gt_index: usize,
    /// Model→camera pose, metres.
    pub pose: Pose,
    /// Visible-part mask (`mask_visib/IMID_GTID.png`, H×W), when the file exists.
    pub mask_visib: Option<Mask>,
    /// Visible fraction from `scene_gt_info.json`, when that file exists.
    pub visib_fract: Option<f64>,
}

/// One RGB-D frame with its ground truth. `rgb`, `depth` and `intrinsics` share the
/// same `width × height`.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub scene_id: u32,
    pub im_id: u32,
    pub rgb: Rgb8,
    /// Z-depth, metres (0 = missing).
    pub depth: DepthMap,
    pub intrinsics: Intrinsics,
    pub gt: Vec<GtInstance>,
}

/// An object's mesh (metres, model frame) and its `models_info.json` entry.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectModel {
    pub obj_id: u32,
    pub mesh: Mesh,
    pub info: ModelInfo,
}

/// [`read_depth`], with an error naming the file when the image is not `size` (W, H),
/// the size of `what` (the RGB image, the camera).
fn read_depth_sized(
    path: &Path,
    depth_scale: f64,
    size: (usize, usize),
    what: &str,
) -> Result<DepthMap> {
    let d = read_depth(path, depth_scale)?;
    if (d.width, d.height) != size {
        return Err(IoError::invalid(
            path,
            format!(
                "size mismatch: depth is {}×{} but {what} is {}×{}",
                d.width, d.height, size.0, size.1
            ),
        ));
    }
    Ok(d)
}

/// Loads one frame from single files, the way a user's own camera frame comes: an
/// 8-bit colour image, a 16-bit depth PNG and a BOP `camera.json` (fx, fy, cx, cy,
/// width, height and `depth_scale`: PNG value × `depth_scale` = mm). The images must
/// be the camera's size. The frame has no ground truth; `scene_id` and `im_id` are 0.
pub fn load_frame_files(rgb: &Path, depth: &Path, camera: &Path) -> Result<Frame> {
    let cam = read_camera_json(camera)?;
    let rgb_img = read_rgb(rgb)?;
    let depth_map = read_depth(depth, cam.depth_scale)?;
    let k = cam.intrinsics;
    for (path, w, h) in
        [(rgb, rgb_img.width, rgb_img.height), (depth, depth_map.width, depth_map.height)]
    {
        if (w, h) != (k.width, k.height) {
            return Err(IoError::invalid(
                path,
                format!("image is {w}×{h} but {} says {}×{}", camera.display(), k.width, k.height),
            ));
        }
    }
    Ok(Frame {
        scene_id: 0,
        im_id: 0,
        rgb: rgb_img,
        depth: depth_map,
        intrinsics: k,
        gt: Vec::new(),
    })
}

/// A BOP dataset root.
#[derive(Debug, Clone)]
pub struct BopDataset {
    root: PathBuf,
    camera: Option<CameraJson>,
    models_info: Option<BTreeMap<u32, ModelInfo>>,
}

fn scene_dir(root: &Path, split: &str, scene: u32) -> PathBuf {
    root.join(split).join(format!("{scene:06}"))
}

pub(crate) fn read_dir_sorted(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| IoError::io(dir, e))?;
    let mut out = Vec::new();
    for e in rd {
        out.push(e.map_err(|e| IoError::io(dir, e))?.path());
    }
    out.sort();
    Ok(out)
}

/// Every file below `dir` (recursively; directories themselves are not listed), sorted
/// by path. For comparing written dataset trees (e.g. that a resumed run rewrote nothing).
pub fn files_below(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for p in read_dir_sorted(&d)? {
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

impl BopDataset {
    /// Opens a dataset root: reads `camera.json` (or the first `camera*.json`) and
    /// `models/models_info.json` when they exist. The root must be a directory.
    pub fn open(root: &Path) -> Result<Self> {
        if !root.is_dir() {
            return Err(IoError::NotFound { path: root.to_path_buf() });
        }
        let cam_path = if root.join("camera.json").is_file() {
            Some(root.join("camera.json"))
        } else {
            read_dir_sorted(root)?.into_iter().find(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("camera") && n.ends_with(".json"))
            })
        };
        let camera = cam_path.map(|p| read_camera_json(&p)).transpose()?;
        let info_path = root.join("models").join("models_info.json");
        let models_info =
            if info_path.is_file() { Some(read_models_info(&info_path)?) } else { None };
        Ok(BopDataset { root: root.to_path_buf(), camera, models_info })
    }

    /// The dataset root directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The dataset-level camera, when a `camera*.json` exists.
    pub fn camera(&self) -> Option<&CameraJson> {
        self.camera.as_ref()
    }

    /// `models/models_info.json` (metres), when it exists.
    pub fn models_info(&self) -> Option<&BTreeMap<u32, ModelInfo>> {
        self.models_info.as_ref()
    }

    /// Scene ids of a split: its subdirectories named by 6 decimal digits, sorted.
    pub fn scenes(&self, split: &str) -> Result<Vec<u32>> {
        let dir = self.root.join(split);
        let mut out = Vec::new();
        for p in read_dir_sorted(&dir)? {
            let Some(name) = p.file_name().and_then(|n| n.to_str()) else { continue };
            if p.is_dir() && name.len() == 6 && name.bytes().all(|b| b.is_ascii_digit()) {
                if let Ok(id) = name.parse::<u32>() {
                    out.push(id);
                }
            }
        }
        out.sort_unstable();
        Ok(out)
    }

    /// The split folders under `root` (`test`, `train_pbr`, `train_real`, `val`, …):
    /// every subdirectory other than `models*` that holds at least one scene folder
    /// named by 6 digits, sorted by name.
    pub fn find_splits(root: &Path) -> Result<Vec<String>> {
        let mut out = Vec::new();
        for p in read_dir_sorted(root)? {
            let Some(name) = p.file_name().and_then(|n| n.to_str()) else { continue };
            if !p.is_dir() || name.starts_with("models") {
                continue;
            }
            let Ok(rd) = std::fs::read_dir(&p) else { continue };
            let has_scene = rd.flatten().any(|e| {
                let n = e.file_name();
                let n = n.to_string_lossy();
                n.len() == 6 && n.bytes().all(|b| b.is_ascii_digit()) && e.path().is_dir()
            });
            if has_scene {
                out.push(name.to_string());
            }
        }
        Ok(out)
    }

    /// The split folders of this dataset (see [`find_splits`](Self::find_splits)).
    pub fn splits(&self) -> Result<Vec<String>> {
        Self::find_splits(&self.root)
    }

    /// `test_targets_bop19.json` (or another targets file under the root), when it
    /// exists: the (scene, image, object, instance count) tuples to evaluate.
    pub fn test_targets(&self, file_name: &str) -> Result<Vec<crate::json::TestTarget>> {
        crate::json::read_test_targets(&self.root.join(file_name))
    }

    /// Image ids of a scene (the keys of its `scene_camera.json`), sorted.
    pub fn image_ids(&self, split: &str, scene: u32) -> Result<Vec<u32>> {
        let path = scene_dir(&self.root, split, scene).join("scene_camera.json");
        Ok(read_scene_camera(&path)?.into_keys().collect())
    }

    /// Loads one frame: RGB (`rgb/IMID.png`, else `.jpg`), depth (`depth/IMID.png`,
    /// converted with the image's `depth_scale` to metres), K from
    /// `scene_camera.json`, GT from `scene_gt.json` (object ids checked against
    /// `models_info.json` when the dataset has one), plus `visib_fract` from
    /// `scene_gt_info.json` and `mask_visib/IMID_GTID.png` when those exist.
    /// A missing image file is a [`IoError::NotFound`]; a missing mask is `None`.
    pub fn load_frame(&self, split: &str, scene: u32, im_id: u32) -> Result<Frame> {
        let dir = scene_dir(&self.root, split, scene);
        let cam_path = dir.join("scene_camera.json");
        let cam = read_scene_camera(&cam_path)?
            .remove(&im_id)
            .ok_or_else(|| IoError::invalid(&cam_path, format!("no entry for image {im_id}")))?;

        let stem = format!("{im_id:06}");
        // T-LESS has gray/ instead of rgb/ in some splits; gray images read as RGB.
        let img_dir = if !dir.join("rgb").is_dir() && dir.join("gray").is_dir() {
            dir.join("gray")
        } else {
            dir.join("rgb")
        };
        let png = img_dir.join(format!("{stem}.png"));
        let jpg = img_dir.join(format!("{stem}.jpg"));
        let tif = img_dir.join(format!("{stem}.tif"));
        let rgb = if png.exists() {
            read_rgb(&png)?
        } else if jpg.exists() {
            read_rgb(&jpg)?
        } else if tif.exists() {
            read_rgb(&tif)?
        } else {
            read_rgb(&png)?
        };
        let depth_path = dir.join("depth").join(format!("{stem}.png"));
        let depth = read_depth_sized(&depth_path, cam.depth_scale, (rgb.width, rgb.height), "rgb")?;
        let intrinsics = cam.intrinsics(rgb.width, rgb.height);
        let gt = self.load_gt(&dir, im_id, Some((rgb.width, rgb.height)))?;
        Ok(Frame { scene_id: scene, im_id, rgb, depth, intrinsics, gt })
    }

    /// The GT instances of image `im_id` of scene directory `dir`: `scene_gt.json`
    /// (ids checked against `models_info.json`), `visib_fract` from `scene_gt_info.json`,
    /// and, when `size` (W, H) is given, the visible masks.
    fn load_gt(
        &self,
        dir: &Path,
        im_id: u32,
        size: Option<(usize, usize)>,
    ) -> Result<Vec<GtInstance>> {
        let stem = format!("{im_id:06}");
        let gt_path = dir.join("scene_gt.json");
        let entries = read_scene_gt(&gt_path)?
            .remove(&im_id)
            .ok_or_else(|| IoError::invalid(&gt_path, format!("no entry for image {im_id}")))?;
        if let Some(info) = &self.models_info {
            for (i, e) in entries.iter().enumerate() {
                if !info.contains_key(&e.obj_id) {
                    let known: Vec<String> = info.keys().map(|k| k.to_string()).collect();
                    return Err(IoError::invalid(
                        &gt_path,
                        format!(
                            "entry {im_id}, gt {i}: unknown obj_id {} (models_info.json has {})",
                            e.obj_id,
                            known.join(", ")
                        ),
                    ));
                }
            }
        }
        let info_path = dir.join("scene_gt_info.json");
        let infos = if info_path.is_file() {
            let list = read_scene_gt_info(&info_path)?.remove(&im_id).ok_or_else(|| {
                IoError::invalid(&info_path, format!("no entry for image {im_id}"))
            })?;
            if list.len() != entries.len() {
                return Err(IoError::invalid(
                    &info_path,
                    format!(
                        "entry {im_id}: {} instances but scene_gt.json has {} (count mismatch)",
                        list.len(),
                        entries.len()
                    ),
                ));
            }
            Some(list)
        } else {
            None
        };
        let mut gt = Vec::with_capacity(entries.len());
        for (i, e) in entries.into_iter().enumerate() {
            let mpath = dir.join("mask_visib").join(format!("{stem}_{i:06}.png"));
            let mask_visib = match size {
                Some((w, h)) if mpath.exists() => {
                    let m = read_mask(&mpath)?;
                    if (m.width, m.height) != (w, h) {
                        return Err(IoError::invalid(
                            &mpath,
                            format!(
                                "size mismatch: mask is {}×{} but rgb is {w}×{h}",
                                m.width, m.height
                            ),
                        ));
                    }
                    Some(m)
                }
                _ => None,
            };
            gt.push(GtInstance {
                obj_id: e.obj_id,
                gt_index: i,
                pose: e.pose,
                mask_visib,
                visib_fract: infos.as_ref().map(|l| l[i].visib_fract),
            });
        }
        Ok(gt)
    }

    /// The ground truth and intrinsics of one frame without its RGB image (`rgb` is
    /// 0×0, no masks): all that scoring a results CSV needs, so a test set of only
    /// `scene_gt.json`, `scene_camera.json` (and `scene_gt_info.json`) works. The depth
    /// image is read when `depth/IMID.png` exists (for VSD), else left 0×0.
    /// The image size comes from the dataset's `camera.json`, else from the frame's
    /// RGB image; an error names both when neither exists.
    pub fn load_gt_frame(&self, split: &str, scene: u32, im_id: u32) -> Result<Frame> {
        let dir = scene_dir(&self.root, split, scene);
        let cam_path = dir.join("scene_camera.json");
        let cam = read_scene_camera(&cam_path)?
            .remove(&im_id)
            .ok_or_else(|| IoError::invalid(&cam_path, format!("no entry for image {im_id}")))?;
        let (w, h) = match &self.camera {
            Some(c) => (c.intrinsics.width, c.intrinsics.height),
            None => {
                let png = dir.join("rgb").join(format!("{im_id:06}.png"));
                if !png.exists() {
                    return Err(IoError::invalid(
                        &self.root.join("camera.json"),
                        format!("missing, and no {} to take the image size from", png.display()),
                    ));
                }
                let img = read_rgb(&png)?;
                (img.width, img.height)
            }
        };
        let gt = self.load_gt(&dir, im_id, None)?;
        // Depth only where the split has it (VSD needs it; the other errors do not).
        let depth_path = dir.join("depth").join(format!("{im_id:06}.png"));
        let depth = if depth_path.is_file() {
            read_depth_sized(&depth_path, cam.depth_scale, (w, h), "the camera")?
        } else {
            DepthMap::new(0, 0)
        };
        Ok(Frame {
            scene_id: scene,
            im_id,
            rgb: Rgb8::new(0, 0),
            depth,
            intrinsics: cam.intrinsics(w, h),
            gt,
        })
    }

    /// Reads one instance mask of a frame: `mask/IMID_GTID.png` (full silhouette,
    /// `visible == false`) or `mask_visib/IMID_GTID.png` (`visible == true`), H×W.
    pub fn load_mask(
        &self,
        split: &str,
        scene: u32,
        im_id: u32,
        gt_index: usize,
        visible: bool,
    ) -> Result<Mask> {
        let dir =
            scene_dir(&self.root, split, scene).join(if visible { "mask_visib" } else { "mask" });
        read_mask(&dir.join(format!("{im_id:06}_{gt_index:06}.png")))
    }

    /// Loads every object listed in `root/models_dir/models_info.json` from
    /// `obj_OBJID.ply` (millimetres), returning meshes in metres.
    pub fn load_models(&self, models_dir: &str) -> Result<BTreeMap<u32, ObjectModel>> {
        let dir = self.root.join(models_dir);
        let info = read_models_info(&dir.join("models_info.json"))?;
        let mut out = BTreeMap::new();
        for (id, info) in info {
            let mesh = crate::dataset::read_model_ply(
                &dir.join(format!("obj_{id:06}.ply")),
                LengthUnit::Millimetre,
            )?;
            out.insert(id, ObjectModel { obj_id: id, mesh, info });
        }
        Ok(out)
    }
}

impl crate::dataset::RgbdDataset for BopDataset {
    fn name(&self) -> &str {
        "bop"
    }

    fn root(&self) -> &Path {
        &self.root
    }

    /// Every image of every scene of every split (keys of `scene_camera.json`).
    fn frame_ids(&self) -> Result<Vec<crate::dataset::FrameId>> {
        let mut out = Vec::new();
        for split in self.splits()? {
            for scene in self.scenes(&split)? {
                for image in self.image_ids(&split, scene)? {
                    out.push(crate::dataset::FrameId { split: split.clone(), scene, image });
                }
            }
        }
        Ok(out)
    }

    fn load_frame(&self, id: &crate::dataset::FrameId) -> Result<Frame> {
        BopDataset::load_frame(self, &id.split, id.scene, id.image)
    }

    fn load_gt_frame(&self, id: &crate::dataset::FrameId) -> Result<Frame> {
        BopDataset::load_gt_frame(self, &id.split, id.scene, id.image)
    }

    /// The keys of `models/models_info.json`.
    fn object_ids(&self) -> Result<Vec<u32>> {
        match &self.models_info {
            Some(m) => Ok(m.keys().copied().collect()),
            None => Err(IoError::NotFound { path: self.root.join("models/models_info.json") }),
        }
    }

    /// `models/obj_OBJID.ply` (millimetres in the file), extent-checked.
    fn model(&self, obj_id: u32) -> Result<Mesh> {
        crate::dataset::read_model_ply(&self.model_path(obj_id), LengthUnit::Millimetre)
    }

    fn model_path(&self, obj_id: u32) -> PathBuf {
        self.root.join("models").join(format!("obj_{obj_id:06}.ply"))
    }
}

/// How the PNGs of a [`BopSceneWriter`] are encoded. All settings are lossless and
/// give the same pixel values; they trade file size for encoding time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PngEncoding {
    /// The `image` crate's default encoder (adaptive per-row filter choice), byte for
    /// byte what [`crate::write_rgb_png`], [`crate::write_depth_png`] and
    /// [`crate::write_mask_png`] write.
    #[default]
    Standard,
    /// Fast deflate with fixed row filters (`Sub` for RGB and depth, none for the 0/255
    /// masks): several times quicker to encode, files somewhat larger.
    Fast,
    /// Strongest deflate, adaptive filters: smallest files, slowest.
    Small,
}

impl PngEncoding {
    /// Encoder settings for an image kind (`mask` = 0/255 masks).
    fn settings(self, mask: bool) -> crate::images::PngSettings {
        use image::codecs::png::{CompressionType, FilterType};
        match self {
            PngEncoding::Standard => None,
            PngEncoding::Fast => Some((
                CompressionType::Fast,
                if mask { FilterType::NoFilter } else { FilterType::Sub },
            )),
            PngEncoding::Small => Some((CompressionType::Best, FilterType::Adaptive)),
        }
    }
}

/// Durability and speed settings of a [`BopSceneWriter`]. [`Default`] is the safe
/// behaviour (fsynced images, JSON only when [`BopSceneWriter::finish`] is called);
/// [`WritePolicy::fast`] is the generator's throughput setting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WritePolicy {
    /// PNG encoder settings.
    pub png: PngEncoding,
    /// fsync every image file before renaming it into place. Without it every file is
    /// still complete or absent when the *process* dies (temporary file + rename),
    /// which is what resuming relies on, but recently written images may be lost or
    /// empty after an OS crash or power loss. The scene JSON files are always fsynced.
    pub fsync_images: bool,
    /// Rewrite the three scene JSON files automatically after this many
    /// [`write_frame`](BopSceneWriter::write_frame) calls since the last write
    /// (0 = only in [`finish`](BopSceneWriter::finish)). A frame whose images are on
    /// disk but whose JSON record is not is unknown to a resuming writer
    /// ([`has_frame`](BopSceneWriter::has_frame) is false) and is written again.
    pub json_flush_every: usize,
}

impl Default for WritePolicy {
    fn default() -> Self {
        WritePolicy { png: PngEncoding::Standard, fsync_images: true, json_flush_every: 0 }
    }
}

impl WritePolicy {
    /// Fast PNGs, no image fsync, JSON every 4 frames: for bulk generation, where a
    /// frame lost to an OS crash is simply rendered again.
    pub fn fast() -> Self {
        WritePolicy { png: PngEncoding::Fast, fsync_images: false, json_flush_every: 4 }
    }
}

/// Writes one BOP scene directory `split_dir/{scene_id:06}/` with `rgb/`, `depth/`,
/// `mask/`, `mask_visib/` and the three scene JSONs. Images are written atomically
/// (temporary file + rename) by [`write_frame`](Self::write_frame); the JSONs by
/// [`finish`](Self::finish), which may be called after every frame, and, with
/// [`WritePolicy::json_flush_every`] > 0, automatically every that many frames
/// (dropping the writer does not write them).
#[derive(Debug)]
pub struct BopSceneWriter {
    dir: PathBuf,
    depth_scale: f64,
    policy: WritePolicy,
    /// Frames recorded since the JSON files were last written.
    unflushed: usize,
    cameras: BTreeMap<u32, SceneCamera>,
    gt: BTreeMap<u32, Vec<GtEntry>>,
    gt_info: BTreeMap<u32, Vec<GtInfo>>,
}

impl BopSceneWriter {
    /// Creates `split_dir/{scene_id:06}` (and parents) with the default (safe)
    /// [`WritePolicy`]. If its JSONs exist they are loaded so that writing resumes;
    /// their `depth_scale` must equal `depth_scale` (PNG value × `depth_scale` = mm).
    pub fn create(split_dir: &Path, scene_id: u32, depth_scale: f64) -> Result<Self> {
        Self::create_with(split_dir, scene_id, depth_scale, WritePolicy::default())
    }

    /// [`create`](Self::create) with an explicit write policy.
    pub fn create_with(
        split_dir: &Path,
        scene_id: u32,
        depth_scale: f64,
        policy: WritePolicy,
    ) -> Result<Self> {
        let dir = split_dir.join(format!("{scene_id:06}"));
        if !(depth_scale.is_finite() && depth_scale > 0.0) {
            return Err(IoError::invalid(
                &dir,
                format!("depth_scale is {depth_scale}, expected > 0"),
            ));
        }
        std::fs::create_dir_all(&dir).map_err(|e| IoError::io(&dir, e))?;
        let load = |name: &str| dir.join(name);
        let cam_path = load("scene_camera.json");
        let cameras =
            if cam_path.is_file() { read_scene_camera(&cam_path)? } else { BTreeMap::new() };
        if let Some((im, c)) = cameras.iter().find(|(_, c)| c.depth_scale != depth_scale) {
            return Err(IoError::invalid(
                &cam_path,
                format!(
                    "cannot resume: image {im} has depth_scale {}, writer uses {depth_scale}",
                    c.depth_scale
                ),
            ));
        }
        let gt_path = load("scene_gt.json");
        let gt = if gt_path.is_file() { read_scene_gt(&gt_path)? } else { BTreeMap::new() };
        let info_path = load("scene_gt_info.json");
        let gt_info =
            if info_path.is_file() { read_scene_gt_info(&info_path)? } else { BTreeMap::new() };
        Ok(BopSceneWriter { dir, depth_scale, policy, unflushed: 0, cameras, gt, gt_info })
    }

    /// The scene directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The write policy in use.
    pub fn policy(&self) -> WritePolicy {
        self.policy
    }

    /// Writes one image file under the policy (`bytes` = a complete PNG).
    fn put(&self, path: &Path, bytes: &[u8]) -> Result<()> {
        crate::atomic_write_with(path, bytes, self.policy.fsync_images)
    }

    /// Writes `rgb/IMID.png`, `depth/IMID.png` (depth in metres), and per instance
    /// `i` the masks `mask_visib/IMID_i.png` (third tuple field, visible part) and
    /// `mask/IMID_i.png` (fourth, full silhouette), then records K and the GT in
    /// memory (replacing any earlier record of `im_id`), and writes the JSON files
    /// when [`WritePolicy::json_flush_every`] frames are pending. All images and `k`
    /// must have the same size.
    pub fn write_frame(
        &mut self,
        im_id: u32,
        rgb: &Rgb8,
        depth: &DepthMap,
        k: &Intrinsics,
        gt: &[(GtEntry, GtInfo, Mask, Mask)],
    ) -> Result<()> {
        let size = (rgb.width, rgb.height);
        let stem = format!("{im_id:06}");
        let rgb_path = self.dir.join("rgb").join(format!("{stem}.png"));
        let depth_path = self.dir.join("depth").join(format!("{stem}.png"));
        let mismatch = |p: &Path, what: &str, w: usize, h: usize| {
            IoError::invalid(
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
                return Err(IoError::invalid(
                    &mp,
                    format!("gt {i}: pose is not finite or not a rotation"),
                ));
            }
        }
        let png = self.policy.png;
        self.put(&rgb_path, &rgb_png_bytes(&rgb_path, rgb, png.settings(false))?)?;
        let d = depth_png_bytes(&depth_path, depth, self.depth_scale, png.settings(false))?;
        self.put(&depth_path, &d)?;
        for (i, (_, _, mv, mf)) in gt.iter().enumerate() {
            let name = format!("{stem}_{i:06}.png");
            for (sub, m) in [("mask_visib", mv), ("mask", mf)] {
                let p = self.dir.join(sub).join(&name);
                self.put(&p, &mask_png_bytes(&p, m, png.settings(true))?)?;
            }
        }
        self.cameras.insert(im_id, SceneCamera::from_intrinsics(k, self.depth_scale));
        self.gt.insert(im_id, gt.iter().map(|g| g.0.clone()).collect());
        self.gt_info.insert(im_id, gt.iter().map(|g| g.1.clone()).collect());
        self.unflushed += 1;
        if self.policy.json_flush_every > 0 && self.unflushed >= self.policy.json_flush_every {
            self.finish()?;
        }
        Ok(())
    }

    /// True when `im_id` is recorded (written by this writer or loaded on resume).
    pub fn has_frame(&self, im_id: u32) -> bool {
        self.cameras.contains_key(&im_id)
            && self.gt.contains_key(&im_id)
            && self.gt_info.contains_key(&im_id)
    }

    /// Frames recorded in memory but not yet in the JSON files.
    pub fn pending_frames(&self) -> usize {
        self.unflushed
    }

    /// Writes `scene_camera.json`, `scene_gt.json` and `scene_gt_info.json`
    /// atomically (fsynced) from everything recorded so far.
    pub fn finish(&mut self) -> Result<()> {
        write_scene_camera(&self.dir.join("scene_camera.json"), &self.cameras)?;
        write_scene_gt(&self.dir.join("scene_gt.json"), &self.gt)?;
        write_scene_gt_info(&self.dir.join("scene_gt_info.json"), &self.gt_info)?;
        self.unflushed = 0;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dks_geom::Pose;
    use nalgebra::{Matrix3, Vector3};

    fn tmp(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("rgbd-io-bop-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    type TestFrame = (Rgb8, DepthMap, Vec<(GtEntry, GtInfo, Mask, Mask)>);

    fn frame(w: usize, h: usize, seed: usize) -> TestFrame {
        let rgb = Rgb8 {
            width: w,
            height: h,
            data: (0..w * h * 3).map(|i| ((i * 7 + seed * 13) % 251) as u8).collect(),
        };
        let depth = DepthMap {
            width: w,
            height: h,
            data: (0..w * h)
                .map(|i| if i % 5 == 0 { 0.0 } else { 0.3 + (i + seed) as f32 * 1e-3 })
                .collect(),
        };
        let mv = Mask { width: w, height: h, data: (0..w * h).map(|i| i % 3 == 0).collect() };
        let mf = Mask { width: w, height: h, data: (0..w * h).map(|i| i % 3 != 2).collect() };
        let e = GtEntry {
            obj_id: 3,
            pose: Pose::new(Matrix3::identity(), Vector3::new(0.01, -0.02, 0.5 + seed as f64)),
        };
        let info = GtInfo {
            bbox_obj: [0, 0, w as i32 - 1, h as i32 - 1],
            bbox_visib: [0, 0, w as i32 - 1, h as i32 - 1],
            px_count_all: mf.count() as u64,
            px_count_valid: mf.count() as u64,
            px_count_visib: mv.count() as u64,
            visib_fract: mv.count() as f64 / mf.count() as f64,
        };
        (rgb, depth, vec![(e, info, mv, mf)])
    }

    fn k(w: usize, h: usize) -> Intrinsics {
        Intrinsics { fx: 50.0, fy: 51.0, cx: 10.3, cy: 8.7, width: w, height: h }
    }

    fn files(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
        let read =
            |p: PathBuf| (p.strip_prefix(dir).unwrap().to_path_buf(), std::fs::read(&p).unwrap());
        files_below(dir).unwrap().into_iter().map(read).collect()
    }

    #[test]
    fn every_policy_writes_the_same_pixels_and_json() {
        let (w, h) = (23, 17);
        let frames: Vec<_> = (0..3).map(|s| frame(w, h, s)).collect();
        let root = tmp("policy");
        let policies = [
            WritePolicy::default(),
            WritePolicy::fast(),
            WritePolicy { png: PngEncoding::Small, fsync_images: true, json_flush_every: 1 },
        ];
        let mut listings = Vec::new();
        for (pi, pol) in policies.iter().enumerate() {
            let split = root.join(format!("p{pi}"));
            let mut wr = BopSceneWriter::create_with(&split, 2, 0.1, *pol).unwrap();
            assert_eq!(wr.policy(), *pol);
            for (im, (rgb, d, gt)) in frames.iter().enumerate() {
                wr.write_frame(im as u32, rgb, d, &k(w, h), gt).unwrap();
            }
            wr.finish().unwrap();
            let dir = split.join("000002");
            for (im, (rgb, d, gt)) in frames.iter().enumerate() {
                let stem = format!("{im:06}");
                assert_eq!(&read_rgb(&dir.join(format!("rgb/{stem}.png"))).unwrap(), rgb);
                let back = read_depth(&dir.join(format!("depth/{stem}.png")), 0.1).unwrap();
                for (a, b) in back.data.iter().zip(&d.data) {
                    assert!((a - b).abs() <= 0.5e-4 + 1e-6, "{a} vs {b}");
                }
                let mv = read_mask(&dir.join(format!("mask_visib/{stem}_000000.png"))).unwrap();
                let mf = read_mask(&dir.join(format!("mask/{stem}_000000.png"))).unwrap();
                assert_eq!((&mv, &mf), (&gt[0].2, &gt[0].3));
            }
            let listing = files(&split);
            assert!(listing.iter().all(|(p, _)| !p.to_string_lossy().contains(".tmp")));
            listings.push(listing);
        }
        // Same files; identical JSON; decoded images equal (checked above).
        let names = |l: &[(PathBuf, Vec<u8>)]| l.iter().map(|x| x.0.clone()).collect::<Vec<_>>();
        for l in &listings[1..] {
            assert_eq!(names(l), names(&listings[0]));
            for (a, b) in l.iter().zip(&listings[0]) {
                if a.0.extension().is_some_and(|e| e == "json") {
                    assert_eq!(a.1, b.1, "{}", a.0.display());
                }
            }
        }
        // The default policy writes exactly the bytes of the standalone writers.
        let d0 = root.join("p0/000002");
        let (rgb, d, gt) = &frames[0];
        let solo = root.join("solo");
        crate::write_rgb_png(&solo.join("rgb.png"), rgb).unwrap();
        crate::write_depth_png(&solo.join("depth.png"), d, 0.1).unwrap();
        crate::write_mask_png(&solo.join("mask.png"), &gt[0].2).unwrap();
        let rd = |p: PathBuf| std::fs::read(p).unwrap();
        assert_eq!(rd(d0.join("rgb/000000.png")), rd(solo.join("rgb.png")));
        assert_eq!(rd(d0.join("depth/000000.png")), rd(solo.join("depth.png")));
        assert_eq!(rd(d0.join("mask_visib/000000_000000.png")), rd(solo.join("mask.png")));
        // Fast encoding really differs (otherwise the policy would do nothing).
        let d1 = root.join("p1/000002");
        assert_ne!(rd(d1.join("rgb/000000.png")), rd(d0.join("rgb/000000.png")));
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn json_is_flushed_every_n_frames_and_resume_sees_only_flushed_frames() {
        let (w, h) = (9, 7);
        let root = tmp("flush");
        let pol = WritePolicy { json_flush_every: 2, ..WritePolicy::fast() };
        let mut wr = BopSceneWriter::create_with(&root, 0, 1.0, pol).unwrap();
        let gt_path = wr.dir().join("scene_gt.json");
        let (rgb, d, gt) = frame(w, h, 0);
        wr.write_frame(0, &rgb, &d, &k(w, h), &gt).unwrap();
        assert_eq!(wr.pending_frames(), 1);
        assert!(!gt_path.exists(), "JSON written before the flush interval");
        wr.write_frame(1, &rgb, &d, &k(w, h), &gt).unwrap();
        assert_eq!(wr.pending_frames(), 0);
        wr.write_frame(2, &rgb, &d, &k(w, h), &gt).unwrap();
        // "Killed" here: frame 2's images exist but its JSON record does not.
        drop(wr);
        assert!(root.join("000000/rgb/000002.png").is_file());
        let wr = BopSceneWriter::create_with(&root, 0, 1.0, pol).unwrap();
        assert!(wr.has_frame(0) && wr.has_frame(1) && !wr.has_frame(2));
        let gt = read_scene_gt(&gt_path).unwrap();
        assert_eq!(gt.keys().copied().collect::<Vec<_>>(), vec![0, 1]);
        // The default policy never writes JSON by itself.
        let mut wr = BopSceneWriter::create(&root, 1, 1.0).unwrap();
        for im in 0..5 {
            wr.write_frame(im, &rgb, &d, &k(w, h), &frame(w, h, 0).2).unwrap();
        }
        assert!(!wr.dir().join("scene_gt.json").exists());
        assert_eq!(wr.pending_frames(), 5);
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn bad_inputs_name_the_file() {
        let root = tmp("bad");
        let mut wr = BopSceneWriter::create_with(&root, 0, 1.0, WritePolicy::fast()).unwrap();
        let (rgb, mut d, gt) = frame(4, 3, 0);
        d.data[5] = 1e6;
        let e = wr.write_frame(0, &rgb, &d, &k(4, 3), &gt).unwrap_err().to_string();
        assert!(e.contains("depth/000000.png") && e.contains("16-bit"), "{e}");
        let bad_mask = Mask { width: 4, height: 2, data: vec![false; 8] };
        let gt2 = vec![(gt[0].0.clone(), gt[0].1.clone(), bad_mask, gt[0].3.clone())];
        let (_, d, _) = frame(4, 3, 0);
        let e = wr.write_frame(0, &rgb, &d, &k(4, 3), &gt2).unwrap_err().to_string();
        assert!(e.contains("mask_visib/000000_000000.png") && e.contains("size mismatch"), "{e}");
        assert!(BopSceneWriter::create_with(&root, 0, 0.0, WritePolicy::fast()).is_err());
        let _ = std::fs::remove_dir_all(&root);
    }
}
