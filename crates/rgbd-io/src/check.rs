//! Dataset validation: [`check_dataset`] detects the layout of a root (BOP,
//! YCB-Video, LineMOD) and lists every problem it finds — missing files, unreadable
//! or corrupt files, size mismatches between RGB / depth / masks, models in an
//! implausible unit, unknown object ids, NaN or non-rotation poses, poses behind the
//! camera, empty masks, frames without valid depth — without stopping at the first.
//! An object whose origin projects outside the image is a warning only (objects cut
//! by the image border are common in real test sets).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use crate::dataset::{detect_layout, FrameId, Layout, RgbdDataset};
use crate::{BopDataset, Frame, IoError, LinemodDataset, Result, YcbDataset};

/// One problem found in a dataset.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    /// The file (or directory) the problem is about.
    pub path: PathBuf,
    pub message: String,
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.message)
    }
}

impl From<IoError> for Problem {
    fn from(e: IoError) -> Self {
        let path = e.path().to_path_buf();
        let full = e.to_string();
        let prefix = format!("{}: ", path.display());
        let message = full.strip_prefix(&prefix).map(str::to_string).unwrap_or(full);
        Problem { path, message }
    }
}

/// What [`check_dataset`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckReport {
    pub root: PathBuf,
    pub layout: Layout,
    /// Frames examined.
    pub frames_checked: usize,
    /// Frames that loaded and passed every check.
    pub frames_ok: usize,
    /// Object models examined.
    pub models_checked: usize,
    /// Every problem, in the order found.
    pub problems: Vec<Problem>,
    /// Things worth a look that are not errors (e.g. an object whose origin projects
    /// outside the image: real test sets have objects cut by the border).
    pub warnings: Vec<Problem>,
}

impl CheckReport {
    /// True when no problem was found.
    pub fn is_ok(&self) -> bool {
        self.problems.is_empty()
    }
}

impl std::fmt::Display for CheckReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "{} ({:?} layout): {} frames checked, {} ok; {} models checked; {} problem{}",
            self.root.display(),
            self.layout,
            self.frames_checked,
            self.frames_ok,
            self.models_checked,
            self.problems.len(),
            if self.problems.len() == 1 { "" } else { "s" }
        )?;
        for p in &self.problems {
            writeln!(f, "  {p}")?;
        }
        for w in &self.warnings {
            writeln!(f, "  warning: {w}")?;
        }
        Ok(())
    }
}

/// Options of [`check_dataset_with`].
#[derive(Debug, Clone, Default)]
pub struct CheckOptions {
    /// Check at most this many frames (all when `None`).
    pub max_frames: Option<usize>,
}

/// Checks the dataset under `root` (all frames). Errors only when the root does not
/// exist or its layout cannot be recognised; everything else is a [`Problem`].
pub fn check_dataset(root: &Path) -> Result<CheckReport> {
    check_dataset_with(root, &CheckOptions::default())
}

/// [`check_dataset`] with options.
pub fn check_dataset_with(root: &Path, opts: &CheckOptions) -> Result<CheckReport> {
    let layout = detect_layout(root)?;
    let mut rep = CheckReport {
        root: root.to_path_buf(),
        layout,
        frames_checked: 0,
        frames_ok: 0,
        models_checked: 0,
        problems: Vec::new(),
        warnings: Vec::new(),
    };
    let ds: Box<dyn RgbdDataset> = match layout {
        Layout::Bop => match BopDataset::open(root) {
            Ok(d) => Box::new(d),
            Err(e) => {
                rep.problems.push(e.into());
                return Ok(rep);
            }
        },
        Layout::Ycb => match YcbDataset::open(root) {
            Ok(d) => Box::new(d),
            Err(e) => {
                rep.problems.push(e.into());
                return Ok(rep);
            }
        },
        Layout::Linemod => match LinemodDataset::open(root) {
            Ok(d) => Box::new(d),
            Err(e) => {
                rep.problems.push(e.into());
                return Ok(rep);
            }
        },
    };

    // Models: each must load and have a plausible extent for its unit.
    let objects: BTreeSet<u32> = match ds.object_ids() {
        Ok(ids) => ids.into_iter().collect(),
        Err(e) => {
            rep.problems.push(e.into());
            BTreeSet::new()
        }
    };
    for &id in &objects {
        rep.models_checked += 1;
        if let Err(e) = ds.model(id) {
            rep.problems.push(e.into());
        }
    }

    // Frames: enumerate (per scene for BOP, so one bad scene file does not hide the
    // others), then check each.
    let ids = match layout {
        Layout::Bop => bop_frame_ids(root, &mut rep.problems),
        _ => ds.frame_ids().unwrap_or_else(|e| {
            rep.problems.push(e.into());
            Vec::new()
        }),
    };
    for id in ids.iter().take(opts.max_frames.unwrap_or(usize::MAX)) {
        rep.frames_checked += 1;
        let missing = missing_files(layout, root, id);
        let had_missing = !missing.is_empty();
        for p in missing {
            rep.problems.push(Problem { path: p, message: format!("frame {id}: file not found") });
        }
        if had_missing {
            continue;
        }
        match ds.load_frame(id) {
            Err(e) => rep.problems.push(e.into()),
            Ok(f) => {
                let before = rep.problems.len();
                let gt = gt_file(layout, root, id);
                check_frame(&f, &gt, id, &objects, &mut rep.problems, &mut rep.warnings);
                if rep.problems.len() == before {
                    rep.frames_ok += 1;
                }
            }
        }
    }
    Ok(rep)
}

fn bop_frame_ids(root: &Path, problems: &mut Vec<Problem>) -> Vec<FrameId> {
    let Ok(ds) = BopDataset::open(root) else { return Vec::new() };
    let splits = match ds.splits() {
        Ok(s) => s,
        Err(e) => {
            problems.push(e.into());
            return Vec::new();
        }
    };
    let mut out = Vec::new();
    for split in splits {
        let scenes = match ds.scenes(&split) {
            Ok(s) => s,
            Err(e) => {
                problems.push(e.into());
                continue;
            }
        };
        for scene in scenes {
            let dir = root.join(&split).join(format!("{scene:06}"));
            // Parse the scene files once here so that their own errors are reported.
            let gt = crate::json::read_scene_gt(&dir.join("scene_gt.json"));
            let cam = crate::json::read_scene_camera(&dir.join("scene_camera.json"));
            let info_p = dir.join("scene_gt_info.json");
            if info_p.is_file() {
                if let Err(e) = crate::json::read_scene_gt_info(&info_p) {
                    problems.push(e.into());
                }
            }
            match (cam, gt) {
                (Ok(cam), Ok(gt)) => {
                    for im in gt.keys().filter(|k| !cam.contains_key(k)) {
                        problems.push(Problem {
                            path: dir.join("scene_camera.json"),
                            message: format!("no entry for image {im} listed in scene_gt.json"),
                        });
                    }
                    out.extend(cam.keys().map(|&image| FrameId {
                        split: split.clone(),
                        scene,
                        image,
                    }));
                }
                (c, g) => {
                    for e in [c.err(), g.err()].into_iter().flatten() {
                        problems.push(e.into());
                    }
                }
            }
        }
    }
    out
}

/// The files a frame needs (missing ones only).
fn missing_files(layout: Layout, root: &Path, id: &FrameId) -> Vec<PathBuf> {
    let need: Vec<PathBuf> = match layout {
        Layout::Bop => {
            let dir = root.join(&id.split).join(format!("{:06}", id.scene));
            let stem = format!("{:06}", id.image);
            let img_dir = if !dir.join("rgb").is_dir() && dir.join("gray").is_dir() {
                dir.join("gray")
            } else {
                dir.join("rgb")
            };
            let has_img =
                ["png", "jpg", "tif"].iter().any(|e| img_dir.join(format!("{stem}.{e}")).is_file());
            let mut v = vec![dir.join("depth").join(format!("{stem}.png"))];
            if !has_img {
                v.push(img_dir.join(format!("{stem}.png")));
            }
            v
        }
        Layout::Ycb => {
            let pre = if id.split == "data_syn" {
                root.join("data_syn").join(format!("{:06}", id.image))
            } else {
                root.join("data").join(format!("{:04}", id.scene)).join(format!("{:06}", id.image))
            };
            let pre = pre.to_string_lossy().into_owned();
            ["color.png", "depth.png", "label.png", "meta.mat"]
                .iter()
                .map(|s| PathBuf::from(format!("{pre}-{s}")))
                .collect()
        }
        Layout::Linemod => {
            let dir = root.join("data").join(format!("{:02}", id.scene));
            let stem = format!("{:04}.png", id.image);
            ["rgb", "depth", "mask"].iter().map(|d| dir.join(d).join(&stem)).collect()
        }
    };
    need.into_iter().filter(|p| !p.is_file()).collect()
}

/// The file holding a frame's ground truth (named in per-frame problems).
fn gt_file(layout: Layout, root: &Path, id: &FrameId) -> PathBuf {
    match layout {
        Layout::Bop => root.join(&id.split).join(format!("{:06}", id.scene)).join("scene_gt.json"),
        Layout::Ycb if id.split == "data_syn" => {
            root.join("data_syn").join(format!("{:06}-meta.mat", id.image))
        }
        Layout::Ycb => root
            .join("data")
            .join(format!("{:04}", id.scene))
            .join(format!("{:06}-meta.mat", id.image)),
        Layout::Linemod => root.join("data").join(format!("{:02}", id.scene)).join("gt.yml"),
    }
}

/// Content checks of a loaded frame.
fn check_frame(
    f: &Frame,
    gt_path: &Path,
    id: &FrameId,
    objects: &BTreeSet<u32>,
    problems: &mut Vec<Problem>,
    warnings: &mut Vec<Problem>,
) {
    let mut push = |m: String| problems.push(Problem { path: gt_path.to_path_buf(), message: m });
    let mut warn = |m: String| warnings.push(Problem { path: gt_path.to_path_buf(), message: m });
    if !f.depth.data.iter().any(|z| z.is_finite() && *z > 0.0) {
        push(format!("frame {id}: depth has no valid pixel (all zero)"));
    }
    let k = &f.intrinsics;
    for g in &f.gt {
        let who = format!("frame {id}, gt {}, obj {}", g.gt_index, g.obj_id);
        if !objects.is_empty() && !objects.contains(&g.obj_id) {
            push(format!("{who}: unknown object id {} (the dataset has no such model)", g.obj_id));
        }
        if !g.pose.is_valid(1e-6) {
            push(format!("{who}: pose is not finite or not a rotation"));
            continue;
        }
        if g.pose.t.z <= 0.0 {
            push(format!("{who}: pose puts the object behind the camera (t_z = {} m)", g.pose.t.z));
        } else if let Some([u, v]) = k.project(&g.pose.t) {
            let inside =
                u >= -0.5 && v >= -0.5 && u < k.width as f64 - 0.5 && v < k.height as f64 - 0.5;
            if !inside {
                warn(format!(
                    "{who}: pose projects outside the image (object origin at pixel ({u:.1}, {v:.1}), image {}×{})",
                    k.width, k.height
                ));
            }
        }
        if let Some(m) = &g.mask_visib {
            let visible = g.visib_fract.is_none_or(|v| v > 0.0);
            if visible && m.count() == 0 {
                push(format!("{who}: visible mask is empty"));
            }
        }
    }
}
