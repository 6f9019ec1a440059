//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};

/// The shared directory ([`dkspose_shared`]); panics when it or its `data/` is missing.
pub fn shared() -> PathBuf {
    dkspose_shared::require("data");
    dkspose_shared::require("")
}

/// A fresh, unique, empty directory under the system temp dir.
pub fn temp_dir(tag: &str) -> PathBuf {
    static N: AtomicU64 = AtomicU64::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let d = std::env::temp_dir().join(format!(
        "rgbd-io-{tag}-{}-{nanos}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Asserts `r` is an error whose message names `file` and contains every keyword
/// (case-insensitive).
pub fn assert_err<T: std::fmt::Debug>(r: rgbd_io::Result<T>, file: &str, keywords: &[&str]) {
    let e = match r {
        Ok(v) => panic!("expected an error mentioning {file} / {keywords:?}, got Ok({v:?})"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains(file), "error does not name the file {file}: {e}");
    let low = e.to_lowercase();
    for k in keywords {
        assert!(low.contains(&k.to_lowercase()), "error lacks keyword {k:?}: {e}");
    }
}
