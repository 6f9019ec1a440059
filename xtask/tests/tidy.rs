//! Tidy checks of the whole workspace (in the spirit of rust-analyzer's `tidy.rs`): the
//! rules of ARCHITECTURE.md that the compiler does not enforce.
//!
//! - dependency direction: only fusion-net knows candle; the algorithm crates do no I/O
//!   (no file-format or image crates) and depend on no project crate above them; no
//!   library depends on the facade or the application; the shared-data locator is a
//!   dev-dependency only;
//! - every member inherits version, edition, license, rust-version and lints from the
//!   workspace, and every dependency comes from `[workspace.dependencies]`;
//! - no absolute machine paths in tracked files;
//! - no `unwrap()` / `expect(` in library code outside `#[cfg(test)]` modules;
//! - docs and comments cite docs/results.md by topic, not by past session or round.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

fn root() -> PathBuf {
    dkspose_shared::workspace_root()
}

/// `cargo metadata --no-deps` of the workspace.
fn metadata() -> Value {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args(["metadata", "--format-version", "1", "--no-deps", "--offline"])
        .current_dir(root())
        .output()
        .expect("cargo metadata runs");
    assert!(out.status.success(), "cargo metadata: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("cargo metadata prints JSON")
}

/// Package name → (normal deps, dev deps, build deps) by name.
type Deps = BTreeMap<String, [BTreeSet<String>; 3]>;

fn deps(meta: &Value) -> Deps {
    let mut m = Deps::new();
    for p in meta["packages"].as_array().expect("packages") {
        let name = p["name"].as_str().expect("name").to_string();
        let mut d: [BTreeSet<String>; 3] = Default::default();
        for dep in p["dependencies"].as_array().expect("dependencies") {
            let i = match dep["kind"].as_str() {
                None => 0,
                Some("dev") => 1,
                Some(_) => 2,
            };
            d[i].insert(dep["name"].as_str().expect("dep name").to_string());
        }
        m.insert(name, d);
    }
    m
}

/// The algorithm crates: pure computation on in-memory data.
const ALGORITHM: &[&str] = &[
    "dks-geom",
    "point-sampling",
    "ffb6d-prep",
    "dks-select",
    "hough-vote",
    "pose-fit",
    "metrics",
];

/// Crates that read or write files or decode images: not for algorithm crates.
const IO_CRATES: &[&str] = &["image", "tobj", "safetensors", "flate2", "yaml-rust2", "serde_json"];

/// Project crates from the bottom up; a crate may depend only on crates before it.
const LAYERS: &[&str] = &[
    "dks-geom",
    "point-sampling",
    "ffb6d-prep",
    "dks-select",
    "hough-vote",
    "pose-fit",
    "metrics",
    "rgbd-io",
    "dks-synth",
    "fusion-net",
    "dkspose",
    "dkspose-app",
];

#[test]
fn dependencies_point_down() {
    let d = deps(&metadata());
    let mut bad = Vec::new();
    for (name, [normal, _dev, _build]) in &d {
        for dep in normal {
            if dep.starts_with("candle") && name != "fusion-net" {
                bad.push(format!("{name} depends on {dep}: only fusion-net may know candle"));
            }
            if ALGORITHM.contains(&name.as_str()) && IO_CRATES.contains(&dep.as_str()) {
                bad.push(format!("{name} is an algorithm crate (no I/O) but depends on {dep}"));
            }
            if dep == "dkspose-shared" && name != "xtask" {
                bad.push(format!("{name} depends on dkspose-shared outside dev-dependencies"));
            }
            let (Some(a), Some(b)) =
                (LAYERS.iter().position(|l| l == name), LAYERS.iter().position(|l| l == dep))
            else {
                continue;
            };
            if b >= a {
                bad.push(format!("{name} depends on {dep}, which sits above it"));
            }
        }
    }
    for name in d.keys() {
        let listed = LAYERS.contains(&name.as_str())
            || ["dkspose-shared", "dkspose-benches", "xtask"].contains(&name.as_str());
        if !listed {
            bad.push(format!("{name} is a new workspace member: place it in LAYERS"));
        }
    }
    assert!(bad.is_empty(), "dependency rules broken:\n{}", bad.join("\n"));
}

#[test]
fn members_inherit_from_the_workspace() {
    let meta = metadata();
    let mut bad = Vec::new();
    for p in meta["packages"].as_array().expect("packages") {
        let manifest = PathBuf::from(p["manifest_path"].as_str().expect("manifest_path"));
        let text = std::fs::read_to_string(&manifest).expect("manifest readable");
        let rel = manifest.strip_prefix(root()).unwrap_or(&manifest).display().to_string();
        for key in ["version", "edition", "license", "rust-version"] {
            if !text.contains(&format!("\n{key}.workspace = true")) {
                bad.push(format!("{rel}: `{key}.workspace = true` missing"));
            }
        }
        if !text.contains("[lints]\nworkspace = true") {
            bad.push(format!("{rel}: `[lints] workspace = true` missing"));
        }
        let mut section = String::new();
        for line in text.lines() {
            let line = line.trim();
            if line.starts_with('[') {
                section = line.to_string();
                continue;
            }
            let is_dep_section = section.ends_with("dependencies]");
            if is_dep_section && !line.is_empty() && !line.starts_with('#') {
                // `x.workspace = true` and `x = { workspace = true, … }` both.
                let inherited = line.contains("workspace = true");
                if !inherited {
                    bad.push(format!(
                        "{rel} {section}: `{line}` is not from [workspace.dependencies]"
                    ));
                }
            }
        }
    }
    assert!(bad.is_empty(), "workspace inheritance broken:\n{}", bad.join("\n"));
}

/// Tracked files, relative to the root.
fn tracked() -> Vec<PathBuf> {
    let out = Command::new("git")
        .args(["ls-files", "-z"])
        .current_dir(root())
        .output()
        .expect("git ls-files runs");
    assert!(out.status.success(), "git ls-files failed");
    out.stdout
        .split(|&b| b == 0)
        .filter(|s| !s.is_empty())
        .map(|s| PathBuf::from(String::from_utf8_lossy(s).into_owned()))
        .collect()
}

fn text_of(rel: &Path) -> Option<String> {
    std::fs::read(root().join(rel)).ok().and_then(|b| String::from_utf8(b).ok())
}

#[test]
fn no_absolute_machine_paths_in_tracked_files() {
    // The `.pth` safety fixture carries a /tmp marker on purpose: its pickle would touch
    // that file if anything ran it.
    let allowed = |rel: &str, line: &str| {
        line.contains("/tmp/dkspose_pickle_was_executed") || rel == "xtask/tests/tidy.rs"
    };
    let mut bad = Vec::new();
    for rel in tracked() {
        let Some(text) = text_of(&rel) else { continue };
        let r = rel.display().to_string();
        for (i, line) in text.lines().enumerate() {
            let hit = ["/work/", "/root/", "/home/", "/tmp/", "/Users/", "C:\\"]
                .iter()
                .any(|p| line.contains(p));
            if hit && !allowed(&r, line) {
                bad.push(format!("{r}:{}: {}", i + 1, line.trim()));
            }
        }
    }
    assert!(bad.is_empty(), "absolute machine paths:\n{}", bad.join("\n"));
}

/// Library sources: `crates/*/src/**/*.rs`, without the binary's `main.rs`.
fn library_sources() -> Vec<PathBuf> {
    tracked()
        .into_iter()
        .filter(|p| {
            let s = p.to_string_lossy();
            s.starts_with("crates/")
                && s.contains("/src/")
                && s.ends_with(".rs")
                && !s.ends_with("/main.rs")
        })
        .collect()
}

#[test]
fn no_unwrap_in_library_code() {
    let mut bad = Vec::new();
    for rel in library_sources() {
        let name = rel.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        if name == "tests.rs" {
            continue; // `#[cfg(test)] mod tests;` bodies
        }
        let Some(text) = text_of(&rel) else { continue };
        for (i, line) in text.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            if line.trim_start().starts_with("#[cfg(test)]") {
                break; // the test module closes the file, by convention
            }
            if code.contains(".unwrap()") || code.contains(".expect(") {
                bad.push(format!("{}:{}: {}", rel.display(), i + 1, line.trim()));
            }
        }
    }
    assert!(bad.is_empty(), "unwrap/expect in library code:\n{}", bad.join("\n"));
}

#[test]
fn results_are_cited_by_topic_not_by_session() {
    let mut bad = Vec::new();
    for rel in tracked() {
        let r = rel.display().to_string();
        if r == "xtask/tests/tidy.rs" {
            continue;
        }
        let Some(text) = text_of(&rel) else { continue };
        for (i, line) in text.lines().enumerate() {
            let l = line.to_lowercase();
            let numbered = |w: &str| {
                l.match_indices(w).any(|(i, _)| {
                    let word_start = !l[..i].chars().next_back().is_some_and(char::is_alphanumeric);
                    word_start
                        && l[i + w.len()..].chars().next().is_some_and(|c| c.is_ascii_digit())
                })
            };
            let cites = (l.contains("results.md")
                && (l.contains("session") || l.contains("round")))
                || numbered("session ")
                || numbered("round ");
            if cites {
                bad.push(format!("{r}:{}: {}", i + 1, line.trim()));
            }
        }
    }
    assert!(bad.is_empty(), "results cited by session or round:\n{}", bad.join("\n"));
}
