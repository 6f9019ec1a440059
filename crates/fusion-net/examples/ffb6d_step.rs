//! Times FFB6D training steps (train-mode forward, DKS weights, loss, backward, Adam)
//! and eval forwards at a preset on random well-formed inputs, f32, CPU.
//!
//! `cargo run --release -p fusion-net --example ffb6d_step -- [tiny|paper] [runs] [batch] [HxWxN]`
//!
//! `HxWxN` replaces the preset's input size (image H × W, N points), e.g. `paper 3 2
//! 120x160x1536` times FFB6D's own widths on small inputs.

use std::time::Instant;

use fusion_net::ffb6d::Ffb6dConfig;

mod common;
use common::median;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    fusion_net::ffb6d::prof::prefer_inline_elementwise();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let preset = args.first().map(String::as_str).unwrap_or("tiny");
    let runs: usize = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(3).max(1);
    let b: usize = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(2).max(1);
    let cfg = Ffb6dConfig::preset(preset, 22)?;
    let ((h, w), n) = common::input_size(preset, args.get(3))?;
    let (batch, mut tr) = common::random_trainer(preset, &cfg, (h, w), n, b)?;
    let mut fwd = Vec::new();
    let mut step = Vec::new();
    for _ in 0..runs {
        let t = Instant::now();
        tr.net().forward(&batch.inputs, false, false)?;
        fwd.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        let s = tr.step(&batch)?;
        step.push(t.elapsed().as_secs_f64() * 1e3);
        println!("  step loss {:.4} (seg {:.4} kp {:.4} ctr {:.4})", s.all, s.seg, s.kp, s.ctr);
    }
    println!("eval forward: median {:.0} ms {fwd:.0?}", median(fwd.clone()));
    println!("train step:   median {:.0} ms {step:.0?}", median(step.clone()));
    Ok(())
}
