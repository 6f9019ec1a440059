//! Diagnostic: the loss of an FFB6D checkpoint on 4 train and 4 test frames with its
//! running BatchNorm statistics (eval mode) vs each batch's own statistics, then after
//! setting the running statistics to the train batch's. A large gap between the two
//! modes on the train frames means the running statistics, not generalisation, are off.
//!
//! `cargo run --release -p dkspose --example ffb6d_bn_check -- CKPT DATASET OBJECTS N_POINTS`
use std::path::PathBuf;

use dkspose_app::train_ffb6d::frame_sample;
use fusion_net::ffb6d::train::{Ffb6dBatch, Ffb6dTrainer};

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    if a.len() != 5 {
        anyhow::bail!("usage: ffb6d_bn_check CKPT DATASET OBJECTS N_POINTS");
    }
    let (ck, ds, ob) = (PathBuf::from(&a[1]), PathBuf::from(&a[2]), PathBuf::from(&a[3]));
    let n: usize = a[4].parse()?;
    let (t, _) = Ffb6dTrainer::load_cpu(&ck)?;
    let objects = dkspose::ObjectSet::load(&ob)?;
    let d = rgbd_io::BopDataset::open(&ds)?;
    let mut batches = Vec::new();
    for split in ["train", "test"] {
        let frames = dkspose_app::train::load_split(&d, split, Some(8))?;
        let s: Vec<_> = frames
            .iter()
            .take(4)
            .enumerate()
            .map(|(i, f)| frame_sample(f, &objects, n, t.net().config().k_n, i as u64))
            .collect::<Result<_, _>>()?;
        let b = Ffb6dBatch::from_samples(&s, t.net().config())?;
        println!("{split}: eval-mode {:?}", t.evaluate(&b)?);
        println!("{split}: batch-stats {:?}", t.evaluate_batch_stats(&b)?);
        batches.push(b);
    }
    // Running statistics = exactly the train batch's (momentum 1), then eval mode.
    t.net().set_bn_momentum(1.0);
    t.net().forward(&batches[0].inputs, true, false)?;
    println!("after momentum-1 refresh on train batch:");
    println!("train: eval-mode {:?}", t.evaluate(&batches[0])?);
    println!("test: eval-mode {:?}", t.evaluate(&batches[1])?);
    Ok(())
}
