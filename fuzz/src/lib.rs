//! Helpers shared by the fuzz targets.

use std::path::PathBuf;

/// Writes `data` to a per-process scratch file named `name` (the readers take
/// paths, and some — PLY textures, format detection — look at the file name) and
/// returns its path. Each call overwrites the previous content.
pub fn scratch(name: &str, data: &[u8]) -> Option<PathBuf> {
    let dir = std::env::temp_dir().join(format!("rgbd-io-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&dir).ok()?;
    let p = dir.join(name);
    std::fs::write(&p, data).ok()?;
    Some(p)
}
