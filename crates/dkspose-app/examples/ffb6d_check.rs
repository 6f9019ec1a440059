//! Diagnostics of an FFB6D checkpoint, one subcommand each:
//!
//! - `bn CKPT DATASET OBJECTS N_POINTS`: the loss on 4 train and 4 test frames with the
//!   running BatchNorm statistics (eval mode) vs each batch's own statistics, then after
//!   setting the running statistics to the train batch's. A large gap between the two
//!   modes on the train frames means the running statistics, not generalisation, are
//!   off.
//! - `frame CKPT DATASET OBJECTS SPLIT N`: the first `N` frames of a split —
//!   segmentation accuracy, foreground recall, mean keypoint / centre offset error on
//!   GT-foreground points (m), and the ADD of the poses voted from the GT offsets vs the
//!   network's.
//!
//! `cargo run --release -p dkspose-app --example ffb6d_check -- bn|frame ARGS…`
use std::path::PathBuf;

use dkspose::predictor::{gt_offsets, poses_from_offsets};
use dkspose::prep_ffb6d::prepare_ffb6d;
use dkspose_app::train_ffb6d::frame_sample;
use fusion_net::ffb6d::train::{Ffb6dBatch, Ffb6dTrainer};

const BN_USAGE: &str = "bn CKPT DATASET OBJECTS N_POINTS";
const FRAME_USAGE: &str = "frame CKPT DATASET OBJECTS SPLIT N";

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let rest = args.get(1..).unwrap_or_default();
    match args.first().map(String::as_str) {
        Some("bn") => bn(rest),
        Some("frame") => frame(rest),
        _ => anyhow::bail!("usage: ffb6d_check {BN_USAGE}\n       ffb6d_check {FRAME_USAGE}"),
    }
}

/// `bn CKPT DATASET OBJECTS N_POINTS`.
fn bn(a: &[String]) -> anyhow::Result<()> {
    let [ck, ds, ob, n] = a else { anyhow::bail!("usage: ffb6d_check {BN_USAGE}") };
    let (ck, ds, ob) = (PathBuf::from(ck), PathBuf::from(ds), PathBuf::from(ob));
    let n: usize = n.parse()?;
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

/// `frame CKPT DATASET OBJECTS SPLIT N`.
fn frame(a: &[String]) -> anyhow::Result<()> {
    let [ckpt, dataset, objects_dir, split, n_frames] = a else {
        anyhow::bail!("usage: ffb6d_check {FRAME_USAGE}")
    };
    let objects = dkspose::ObjectSet::load(&PathBuf::from(objects_dir))?;
    let pred = dkspose::Predictor::new(&PathBuf::from(ckpt), objects.clone(), Default::default())?;
    let Some(prep) = pred.ffb6d_prep else { anyhow::bail!("not an FFB6D checkpoint") };
    let d = rgbd_io::BopDataset::open(&PathBuf::from(dataset))?;
    let frames = dkspose_app::train::load_split(&d, split, Some(n_frames.parse()?))?;
    for f in &frames {
        let p = prepare_ffb6d(f, &objects, &prep, true, 0)?;
        let out = pred.network(&p)?;
        let (labels, ctr, kp) = gt_offsets(&p);
        let n = labels.len();
        let nk = objects.n_kps();
        let acc = labels.iter().zip(&out.labels).filter(|(a, b)| a == b).count() as f64 / n as f64;
        let fg: Vec<usize> = (0..n).filter(|&i| labels[i] > 0).collect();
        let rec = fg.iter().filter(|&&i| out.labels[i] == labels[i]).count() as f64
            / fg.len().max(1) as f64;
        let dist = |x: &[f32; 3], y: &[f32; 3]| {
            ((x[0] - y[0]).powi(2) + (x[1] - y[1]).powi(2) + (x[2] - y[2]).powi(2)).sqrt()
        };
        let kpe: f32 = fg
            .iter()
            .map(|&i| (0..nk).map(|k| dist(&kp[i * nk + k], &out.kp_of[i * nk + k])).sum::<f32>())
            .sum::<f32>()
            / (fg.len() * nk).max(1) as f32;
        let ce: f32 =
            fg.iter().map(|&i| dist(&ctr[i], &out.ctr_of[i])).sum::<f32>() / fg.len().max(1) as f32;
        let kpn: f32 = fg
            .iter()
            .map(|&i| (0..nk).map(|k| dist(&kp[i * nk + k], &[0.0; 3])).sum::<f32>())
            .sum::<f32>()
            / (fg.len() * nk).max(1) as f32;
        let gt_est = poses_from_offsets(&objects, &p.xyz, &labels, &ctr, &kp, &pred.cfg.vote)?;
        let est = pred.poses(&p, &out)?;
        println!(
            "frame {}/{}: {} pts, {} fg; seg acc {acc:.3}, fg recall {rec:.3}; kp err {kpe:.4} m (|target| {kpn:.4}), ctr err {ce:.4} m; poses: GT offsets {}, network {}",
            f.scene_id,
            f.im_id,
            n,
            fg.len(),
            gt_est.len(),
            est.len()
        );
        for e in &est {
            if let Some(g) = f.gt.iter().find(|g| g.obj_id == e.obj_id) {
                let dt = (e.pose.t - g.pose.t).norm();
                println!("  obj {}: |t - t_gt| = {dt:.4} m", e.obj_id);
            }
        }
    }
    Ok(())
}
