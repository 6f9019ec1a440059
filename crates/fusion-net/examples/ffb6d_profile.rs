//! Per-phase and per-module wall-clock profile of FFB6D training steps (train-mode
//! forward, DKS, loss, backward, Adam) on random well-formed inputs, f32, CPU.
//!
//! `cargo run --release -p fusion-net --example ffb6d_profile -- [tiny|paper] [steps] [batch] [HxWxN] [eval]`
//! (`HxWxN`: see `ffb6d_step`; `eval` profiles eval-mode forwards instead of steps)
//!
//! Scopes nest (see `fusion_net::ffb6d::prof`): `step.*` are the phases of one step,
//! `fwd.*` the forward's modules (a RandLA block includes its attentive pooling and
//! its 1×1 convs), `op.*` the custom ops' forward and backward. Prints ms per step.
//! candle's element-wise barrier pool is disabled first
//! (`prof::prefer_inline_elementwise`); set `CANDLE_NUM_THREADS=2` to keep it.

use fusion_net::ffb6d::{prof, Ffb6dConfig};

mod common;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    prof::prefer_inline_elementwise();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let preset = args.first().map(String::as_str).unwrap_or("tiny");
    let steps: usize = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(3).max(1);
    let b: usize = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(2).max(1);
    let cfg = Ffb6dConfig::preset(preset, 22)?;
    let ((h, w), n) = common::input_size(preset, args.get(3))?;
    let eval = args.get(4).map(String::as_str) == Some("eval");
    let (batch, mut tr) = common::random_trainer(preset, &cfg, (h, w), n, b)?;
    tr.step(&batch)?; // warm-up (allocations, thread pools)
    prof::enable(true);
    let t0 = std::time::Instant::now();
    for _ in 0..steps {
        if eval {
            tr.net().forward(&batch.inputs, false, false)?;
        } else {
            tr.step(&batch)?;
        }
    }
    prof::enable(false);
    let what = if eval { "eval forward" } else { "training step" };
    println!(
        "{what}: {:.1} ms each (mean of {steps})",
        t0.elapsed().as_secs_f64() * 1e3 / steps as f64
    );
    println!("{:<24} {:>10} {:>8}", "scope", "ms/step", "calls");
    for (name, ms, calls) in prof::take() {
        println!("{name:<24} {:>10.1} {:>8}", ms / steps as f64, calls / steps as u64);
    }
    Ok(())
}
