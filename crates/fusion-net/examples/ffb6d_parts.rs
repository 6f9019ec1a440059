//! Times the FFB6D parts of `benches/ffb6d_parts.rs` (image branch, one RandLA-Net
//! block; f32, CPU, B = 1) with a per-phase split (forward / backward / Adam) and,
//! with `prof`, the profiler's scope totals of the last run.
//!
//! `cargo run --release -p fusion-net --example ffb6d_parts -- CASE [runs] [prof]`
//! with CASE one of `image_eval H W`, `image_train H W`, `point_eval N`,
//! `point_train N`; e.g. `-- image_train 240 320 3 prof`.

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use fusion_net::ffb6d::parts::{ImageBranch, PartTrainer, PointBlock, PointBlockInputs};
use fusion_net::ffb6d::{prof, Ffb6dConfig};

/// This process's user + system CPU time in ms (`/proc/self/stat`, 100 Hz ticks;
/// 0 where unreadable): on a loaded machine the wall clock shows the share of the
/// cores the run got, the CPU time the work done.
fn cpu_ms() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let f: Vec<&str> = s.rsplit(')').next().unwrap_or("").split_whitespace().collect();
    let t = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (t(11) + t(12)) * 10.0
}

mod common;
use common::median;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    prof::prefer_inline_elementwise();
    let a: Vec<String> = std::env::args().skip(1).collect();
    let num = |i: usize, d: usize| a.get(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let case = a.first().map(String::as_str).unwrap_or("image_eval");
    let image = case.starts_with("image");
    let train = case.ends_with("train");
    let (h, w, n) = if image { (num(1, 240), num(2, 320), 0) } else { (0, 0, num(1, 12_000)) };
    let rest = if image { 3 } else { 2 };
    let runs = num(rest, 3).max(1);
    let profile = a.get(rest + 1).is_some_and(|s| s == "prof");
    let dev = Device::Cpu;
    let (mut tot, mut cpu, mut fwd, mut bwd, mut opt) = (vec![], vec![], vec![], vec![], vec![]);
    let mut run = |f: &mut dyn FnMut() -> Result<Option<[f64; 3]>, fusion_net::NetError>| {
        for i in 0..runs {
            if profile && i + 1 == runs {
                let _ = prof::take();
                prof::enable(true);
            }
            let (t, c) = (Instant::now(), cpu_ms());
            let split = f()?;
            tot.push(t.elapsed().as_secs_f64() * 1e3);
            cpu.push(cpu_ms() - c);
            if let Some([a, b, c]) = split {
                fwd.push(a);
                bwd.push(b);
                opt.push(c);
            }
        }
        prof::enable(false);
        Ok::<_, fusion_net::NetError>(())
    };
    if image {
        let ib = ImageBranch::new(&Ffb6dConfig::paper(22), 0, DType::F32, &dev)?;
        let v: Vec<f32> = (0..3 * h * w).map(|i| ((i * 37) % 256) as f32).collect();
        let x = Tensor::from_vec(v, (1, 3, h, w), &dev)?;
        let mut tr = PartTrainer::new(ib.vars().to_vec(), 1e-4)?;
        run(&mut || {
            if train {
                let s = tr.step(|| ib.forward(&x, true))?;
                Ok(Some([s.forward_ms, s.backward_ms, s.optim_ms]))
            } else {
                ib.forward(&x, false).map(|_| None)
            }
        })?;
        println!(
            "image branch {h}x{w}, {}",
            if train { "train step (Adam)" } else { "eval forward" }
        );
    } else {
        let pb = PointBlock::new(2, 128, 128, 0, DType::F32, &dev)?;
        let inp = PointBlockInputs::random(1, n, 16, 128, 1, DType::F32, &dev)?;
        let mut tr = PartTrainer::new(pb.vars().to_vec(), 1e-4)?;
        run(&mut || {
            if train {
                let s = tr.step(|| pb.forward(&inp, true))?;
                Ok(Some([s.forward_ms, s.backward_ms, s.optim_ms]))
            } else {
                pb.forward(&inp, false).map(|_| None)
            }
        })?;
        println!(
            "point block d_in 128 d_out 128, N {n}, K 16, {}",
            if train { "train step (Adam)" } else { "eval forward" }
        );
    }
    println!("  total median {:.0} ms {tot:.0?}", median(tot.clone()));
    println!("  process CPU time median {:.0} ms {cpu:.0?}", median(cpu.clone()));
    if !fwd.is_empty() {
        println!(
            "  forward {:.0} / backward {:.0} / adam {:.0} ms (medians)",
            median(fwd),
            median(bwd),
            median(opt)
        );
    }
    if profile {
        println!("  profile of the last run (ms, calls; scopes nest):");
        for (name, ms, calls) in prof::take() {
            println!("    {name:<28} {ms:>9.1} {calls:>6}");
        }
    }
    Ok(())
}
