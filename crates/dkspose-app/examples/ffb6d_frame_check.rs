//! Diagnostic: one FFB6D checkpoint on the first frames of a split — segmentation
//! accuracy, foreground recall, mean keypoint / centre offset error on GT-foreground
//! points (m), and the ADD of the poses voted from the GT offsets vs the network's.
//!
//! `cargo run --release -p dkspose --example ffb6d_frame_check -- CKPT DATASET OBJECTS SPLIT N`
use std::path::PathBuf;

use dkspose::predictor::{gt_offsets, poses_from_offsets};
use dkspose::prep_ffb6d::prepare_ffb6d;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    if a.len() != 6 {
        anyhow::bail!("usage: ffb6d_frame_check CKPT DATASET OBJECTS SPLIT N");
    }
    let objects = dkspose::ObjectSet::load(&PathBuf::from(&a[3]))?;
    let pred = dkspose::Predictor::new(&PathBuf::from(&a[1]), objects.clone(), Default::default())?;
    let Some(prep) = pred.ffb6d_prep else { anyhow::bail!("not an FFB6D checkpoint") };
    let d = rgbd_io::BopDataset::open(&PathBuf::from(&a[2]))?;
    let frames = dkspose_app::train::load_split(&d, &a[4], Some(a[5].parse()?))?;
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
