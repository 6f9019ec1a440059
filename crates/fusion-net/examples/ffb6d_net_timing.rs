//! Prints FFB6D's parameter count and times the forward pass (and, with `--train`, one
//! train-mode forward + loss + backward) at the parity fixture's size (B = 2,
//! 120×160, 1,536 points), float32, CPU.
//!
//! `cargo run --release -p fusion-net --example ffb6d_net_timing -- [runs] [--train]`
//!
//! The convolutions and train-mode BatchNorms run as custom ops (`ffb6d::conv`,
//! `ffb6d::bn`); the numbers are wall-clock medians, so compare builds back to back on
//! the same machine state.

use std::time::Instant;

use candle_core::{DType, Device};
use fusion_net::ffb6d::{ffb6d_loss, Ffb6d, Ffb6dConfig, Ffb6dInputs, WeightSource};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let runs: usize = args.iter().find_map(|a| a.parse().ok()).unwrap_or(3);
    let train = args.iter().any(|a| a == "--train");
    let dir = dkspose_shared::path("parity")?;
    let path = dir.join("ffb6d_small.safetensors");
    if !path.is_file() {
        return Err(format!("parity fixture missing: {}", path.display()).into());
    }
    let t = candle_core::safetensors::load(&path, &Device::Cpu)?;
    let inp = Ffb6dInputs::from_map(&t, "input.")?;
    let net =
        Ffb6d::new(&Ffb6dConfig::paper(22), &WeightSource::Formula, DType::F32, &Device::Cpu)?;
    println!(
        "FFB6D paper config: {} parameters (unique), {} state_dict entries",
        net.n_params(),
        net.state_dict_spec().len()
    );
    let mut times = Vec::new();
    for _ in 0..runs {
        let t0 = Instant::now();
        let out = net.forward(&inp, false, false)?;
        let _ = out.pred_rgbd_segs.sum_all()?.to_scalar::<f32>()?;
        times.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    println!(
        "eval forward (B=2, 120x160, N=1536, f32): median {:.0} ms over {runs} runs {times:.0?}",
        times[runs / 2]
    );
    if train {
        let mut tt = Vec::new();
        for _ in 0..runs {
            let t0 = Instant::now();
            let out = net.forward(&inp, true, false)?;
            let loss = ffb6d_loss(
                &out,
                &t["target.labels"],
                &t["target.kp_targ_ofst"],
                &t["target.ctr_targ_ofst"],
            )?;
            let t1 = Instant::now();
            let _g = loss.all.backward()?;
            tt.push(((t1 - t0).as_secs_f64() * 1e3, t1.elapsed().as_secs_f64() * 1e3));
        }
        println!("train_bn forward+loss / backward (ms): {tt:.0?}");
        let mut f: Vec<f64> = tt.iter().map(|t| t.0).collect();
        let mut b: Vec<f64> = tt.iter().map(|t| t.1).collect();
        let mut s: Vec<f64> = tt.iter().map(|t| t.0 + t.1).collect();
        for v in [&mut f, &mut b, &mut s] {
            v.sort_by(f64::total_cmp);
        }
        println!(
            "train_bn medians over {runs} runs: forward+loss {:.0} ms, backward {:.0} ms, \
             total {:.0} ms",
            f[runs / 2],
            b[runs / 2],
            s[runs / 2]
        );
    }
    Ok(())
}
