//! Readers and writers of RGB-D pose datasets, BOP format first.
//!
//! Everything returned is in metres, in the OpenCV camera frame, with images row-major
//! H×W (see `dks-geom`). Millimetres appear only inside the files: BOP JSON
//! translations, `models_info.json`, BOP PLY models and depth PNGs (`value ·
//! depth_scale = mm`). Every error names the offending file and the problem; no input
//! bytes make these functions panic.
//!
//! Layouts: BOP ([`BopDataset`], results CSV in [`bop_csv`]), YCB-Video native
//! ([`ycb`], with the MAT v5 reader [`mat`]), LineMOD as preprocessed for
//! DenseFusion / PVN3D / FFB6D ([`linemod`]). Each implements [`RgbdDataset`], so
//! code that takes a `&dyn RgbdDataset` (see [`open_dataset`]) gets the same
//! [`Frame`]s whatever the format; [`check_dataset`] lists every problem of a root.

use std::path::{Path, PathBuf};

mod bop;
pub mod bop_csv;
pub mod check;
pub mod dataset;
mod images;
mod json;
mod keypoints;
pub mod linemod;
pub mod mat;
pub mod obj;
pub mod pickle;
mod ply;
pub mod ycb;

pub use bop::{
    files_below, load_frame_files, BopDataset, BopSceneWriter, Frame, GtInstance, ObjectModel,
    PngEncoding, WritePolicy,
};
pub use bop_csv::{read_results_csv, write_results_csv, BopResult};
pub use check::{check_dataset, check_dataset_with, CheckOptions, CheckReport, Problem};
pub use dataset::{open_dataset, FrameId, Layout, RgbdDataset};
pub use images::{read_depth, read_mask, read_rgb, write_depth_png, write_mask_png, write_rgb_png};
pub use json::{
    read_camera_json, read_models_info, read_scene_camera, read_scene_gt, read_scene_gt_info,
    read_test_targets, write_camera_json, write_models_info, write_scene_camera, write_scene_gt,
    write_scene_gt_info, CameraJson, ContinuousSym, GtEntry, GtInfo, ModelInfo, SceneCamera,
    TestTarget,
};
pub use keypoints::{
    read_corners_txt, read_farthest_txt, read_keypoints_txt, read_kps8_txt, write_keypoints_txt,
};
pub use linemod::LinemodDataset;
pub use mat::{read_mat, MatArray, MatFile};
pub use ply::{read_ply, write_ply, write_ply_with, LengthUnit, PlyFormat};
pub use ycb::YcbDataset;
pub use ycb::{read_meta, YcbMeta};

/// Errors of this crate. The `Display` text always starts with the file path.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum IoError {
    /// The file (or directory) does not exist.
    #[error("{}: file not found", path.display())]
    NotFound { path: PathBuf },
    /// Any other operating-system I/O failure.
    #[error("{}: I/O error: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The bytes are not valid syntax for the format (JSON, PLY header, PNG stream...).
    #[error("{}: parse error: {msg}", path.display())]
    Parse { path: PathBuf, msg: String },
    /// The file parses but its content is wrong (bad values, shapes, ranges, ids).
    #[error("{}: {msg}", path.display())]
    Invalid { path: PathBuf, msg: String },
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, IoError>;

impl IoError {
    /// Maps an OS error on `path`, turning "not found" into [`IoError::NotFound`].
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        if source.kind() == std::io::ErrorKind::NotFound {
            IoError::NotFound { path: path.to_path_buf() }
        } else {
            IoError::Io { path: path.to_path_buf(), source }
        }
    }
    pub(crate) fn parse(path: &Path, msg: impl Into<String>) -> Self {
        IoError::Parse { path: path.to_path_buf(), msg: msg.into() }
    }
    pub(crate) fn invalid(path: &Path, msg: impl Into<String>) -> Self {
        IoError::Invalid { path: path.to_path_buf(), msg: msg.into() }
    }
    /// The file this error is about.
    pub fn path(&self) -> &Path {
        match self {
            IoError::NotFound { path }
            | IoError::Io { path, .. }
            | IoError::Parse { path, .. }
            | IoError::Invalid { path, .. } => path,
        }
    }
}

/// Reads a whole file.
pub(crate) fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| IoError::io(path, e))
}

/// Writes `bytes` to `path` atomically: first to a temporary file in the same
/// directory, fsynced, then renamed over `path`. Creates missing parent directories.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<()> {
    atomic_write_with(path, bytes, true)
}

/// [`atomic_write`] with the fsync of the temporary file optional: without it the
/// file is still complete or absent when the process dies, but may be lost or empty
/// after an OS crash or power loss.
pub(crate) fn atomic_write_with(path: &Path, bytes: &[u8], sync: bool) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir).map_err(|e| IoError::io(&dir, e))?;
    let name = path
        .file_name()
        .ok_or_else(|| IoError::invalid(path, "path has no file name"))?
        .to_string_lossy()
        .into_owned();
    static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = dir.join(format!(".{name}.tmp{}-{n}", std::process::id()));
    let res = (|| {
        use std::io::Write;
        let mut f = std::fs::File::create(&tmp).map_err(|e| IoError::io(&tmp, e))?;
        f.write_all(bytes).map_err(|e| IoError::io(&tmp, e))?;
        if sync {
            f.sync_all().map_err(|e| IoError::io(&tmp, e))?;
        }
        drop(f);
        std::fs::rename(&tmp, path).map_err(|e| IoError::io(path, e))
    })();
    if res.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    res
}
