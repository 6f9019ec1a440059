//! Helpers shared by the facade's integration tests (each test file is its own crate;
//! `mod common;` pulls this in, so not every file uses every helper).

#![allow(dead_code, clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use dkspose::prep::PrepConfig;
use dkspose_app::train::TrainOptions;

/// Copies the directory tree `src` to `dst`.
pub fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), &to).unwrap();
        }
    }
}

/// Options of a tiny training run (small network, batch 1, 256 points, no
/// checkpoints on the way, seed 1) of `steps` steps on the `train` split.
pub fn tiny_train_options(
    dataset: PathBuf,
    objects_dir: PathBuf,
    out_dir: PathBuf,
    steps: usize,
) -> TrainOptions {
    TrainOptions {
        data: vec![dkspose_app::data::DataSource::bop(&dataset, "train")],
        objects_dir,
        out_dir,
        steps,
        max_minutes: 0.0,
        batch: 1,
        lr: 1e-3,
        weight_decay: 0.0,
        seed: 1,
        dks: Some(Default::default()),
        ckpt_every: 0,
        prep: PrepConfig { n_points: 256, ..PrepConfig::tiny() },
        net: None,
        resume: false,
        progress: false,
        max_frames: None,
        fps8: false,
        augment: Default::default(),
        stop_at: None,
        memory_gb: dkspose_app::train::default_memory_gb(),
        init_from: None,
        seg_balance: Default::default(),
        object_hue: 0.0,
    }
}
