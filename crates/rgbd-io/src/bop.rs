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
    read_depth, read_mask, read_rgb, write_depth_png, write_mask_png, write_rgb_png,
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
        let depth = read_depth(&depth_path, cam.depth_scale)?;
        if (depth.width, depth.height) != (rgb.width, rgb.height) {
            return Err(IoError::invalid(
                &depth_path,
                format!(
                    "size mismatch: depth is {}×{} but rgb is {}×{}",
                    depth.width, depth.height, rgb.width, rgb.height
                ),
            ));
        }
        let intrinsics = cam.intrinsics(rgb.width, rgb.height);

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
            let mask_visib = if mpath.exists() {
                let m = read_mask(&mpath)?;
                if (m.width, m.height) != (rgb.width, rgb.height) {
                    return Err(IoError::invalid(
                        &mpath,
                        format!(
                            "size mismatch: mask is {}×{} but rgb is {}×{}",
                            m.width, m.height, rgb.width, rgb.height
                        ),
                    ));
                }
                Some(m)
            } else {
                None
            };
            gt.push(GtInstance {
                obj_id: e.obj_id,
                gt_index: i,
                pose: e.pose,
                mask_visib,
                visib_fract: infos.as_ref().map(|l| l[i].visib_fract),
            });
        }
        Ok(Frame { scene_id: scene, im_id, rgb, depth, intrinsics, gt })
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

/// Writes one BOP scene directory `split_dir/{scene_id:06}/` with `rgb/`, `depth/`,
/// `mask/`, `mask_visib/` and the three scene JSONs. Images are written atomically
/// by [`write_frame`](Self::write_frame); the JSONs only by
/// [`finish`](Self::finish), which may be called after every frame (dropping the
/// writer does not write them).
#[derive(Debug)]
pub struct BopSceneWriter {
    dir: PathBuf,
    depth_scale: f64,
    cameras: BTreeMap<u32, SceneCamera>,
    gt: BTreeMap<u32, Vec<GtEntry>>,
    gt_info: BTreeMap<u32, Vec<GtInfo>>,
}

impl BopSceneWriter {
    /// Creates `split_dir/{scene_id:06}` (and parents). If its JSONs exist they are
    /// loaded so that writing resumes; their `depth_scale` must equal `depth_scale`
    /// (PNG value × `depth_scale` = mm).
    pub fn create(split_dir: &Path, scene_id: u32, depth_scale: f64) -> Result<Self> {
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
        Ok(BopSceneWriter { dir, depth_scale, cameras, gt, gt_info })
    }

    /// The scene directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Writes `rgb/IMID.png`, `depth/IMID.png` (depth in metres), and per instance
    /// `i` the masks `mask_visib/IMID_i.png` (third tuple field, visible part) and
    /// `mask/IMID_i.png` (fourth, full silhouette), then records K and the GT in
    /// memory (replacing any earlier record of `im_id`). All images and `k` must have
    /// the same size.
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
        write_rgb_png(&rgb_path, rgb)?;
        write_depth_png(&depth_path, depth, self.depth_scale)?;
        for (i, (_, _, mv, mf)) in gt.iter().enumerate() {
            write_mask_png(&self.dir.join("mask_visib").join(format!("{stem}_{i:06}.png")), mv)?;
            write_mask_png(&self.dir.join("mask").join(format!("{stem}_{i:06}.png")), mf)?;
        }
        self.cameras.insert(im_id, SceneCamera::from_intrinsics(k, self.depth_scale));
        self.gt.insert(im_id, gt.iter().map(|g| g.0.clone()).collect());
        self.gt_info.insert(im_id, gt.iter().map(|g| g.1.clone()).collect());
        Ok(())
    }

    /// True when `im_id` is recorded (written by this writer or loaded on resume).
    pub fn has_frame(&self, im_id: u32) -> bool {
        self.cameras.contains_key(&im_id)
            && self.gt.contains_key(&im_id)
            && self.gt_info.contains_key(&im_id)
    }

    /// Writes `scene_camera.json`, `scene_gt.json` and `scene_gt_info.json`
    /// atomically from everything recorded so far.
    pub fn finish(&mut self) -> Result<()> {
        write_scene_camera(&self.dir.join("scene_camera.json"), &self.cameras)?;
        write_scene_gt(&self.dir.join("scene_gt.json"), &self.gt)?;
        write_scene_gt_info(&self.dir.join("scene_gt_info.json"), &self.gt_info)
    }
}
