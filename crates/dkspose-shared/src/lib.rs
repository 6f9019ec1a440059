//! Where the project's shared reference material lives: real YCB-Video and LM-O frames,
//! textured meshes, FFB6D keypoints, parity fixtures and BOP-toolkit values.
//!
//! It is `../shared` beside the workspace root, or the directory named by the
//! environment variable [`ENV_VAR`] (read at run time). It is test and reference data,
//! never shipped: only tests, benchmarks, examples and `xtask` depend on this crate.

use std::path::{Path, PathBuf};

/// Environment variable that overrides the location of the shared directory.
pub const ENV_VAR: &str = "DKSPOSE_SHARED";

/// The shared directory, or one of its entries, is missing.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Missing {
    /// The path that was looked for.
    pub path: PathBuf,
}

impl std::fmt::Display for Missing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} is missing: the shared reference data must sit in ../shared beside the \
             workspace root, or in the directory named by ${ENV_VAR}",
            self.path.display()
        )
    }
}

impl std::error::Error for Missing {}

/// The workspace root (the directory of the top-level `Cargo.toml`).
pub fn workspace_root() -> PathBuf {
    // This crate sits at <root>/crates/dkspose-shared.
    let here = Path::new(env!("CARGO_MANIFEST_DIR"));
    here.parent().and_then(Path::parent).map(Path::to_path_buf).unwrap_or_else(|| here.into())
}

/// The shared directory: `$DKSPOSE_SHARED` when set, else `../shared` beside the
/// workspace root. Errors when it is not a directory.
pub fn root() -> Result<PathBuf, Missing> {
    let p = match std::env::var_os(ENV_VAR) {
        Some(v) if !v.is_empty() => PathBuf::from(v),
        _ => workspace_root().join("..").join("shared"),
    };
    if p.is_dir() {
        Ok(p)
    } else {
        Err(Missing { path: p })
    }
}

/// `rel` (e.g. `"data/ycbv"`) inside the shared directory; errors when it does not exist.
pub fn path(rel: &str) -> Result<PathBuf, Missing> {
    let p = root()?.join(rel);
    if p.exists() {
        Ok(p)
    } else {
        Err(Missing { path: p })
    }
}

/// [`path`] for tests and tools on fixed data: panics with the missing path and how to
/// provide it.
pub fn require(rel: &str) -> PathBuf {
    match path(rel) {
        Ok(p) => p,
        Err(e) => panic!("{e}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_entries_are_errors_naming_the_path() {
        // Runs with the real shared directory (CI has it); a made-up entry is missing.
        let e = path("no/such/entry").unwrap_err();
        assert!(e.path.ends_with("no/such/entry"), "{e}");
        assert!(e.to_string().contains(ENV_VAR), "{e}");
    }

    #[test]
    fn workspace_root_holds_the_workspace_manifest() {
        let m = std::fs::read_to_string(workspace_root().join("Cargo.toml"));
        assert!(m.is_ok_and(|t| t.contains("[workspace]")));
    }
}
