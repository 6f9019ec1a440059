//! Profilers and timers of the networks on CPU, f32, one subcommand each (the timing
//! of record is the criterion benches, `cargo bench -p fusion-net`):
//!
//! - `net-timing [runs] [--train]`: FFB6D's parameter count and the forward pass (and,
//!   with `--train`, one train-mode forward + loss + backward) at the parity fixture's
//!   size (B = 2, 120×160, 1,536 points, `../shared/parity/ffb6d_small.safetensors`).
//!   The convolutions and train-mode BatchNorms run as custom ops (`ffb6d::conv`,
//!   `ffb6d::bn`); the numbers are wall-clock medians, so compare builds back to back
//!   on the same machine state.
//! - `step [tiny|paper] [runs] [batch] [HxWxN]`: FFB6D training steps (train-mode
//!   forward, DKS weights, loss, backward, Adam) and eval forwards at a preset on random
//!   well-formed inputs. `HxWxN` replaces the preset's input size (image H × W, N
//!   points), e.g. `step paper 3 2 120x160x1536` times FFB6D's own widths on small
//!   inputs.
//! - `parts CASE [runs] [prof]`: the FFB6D parts of `benches/ffb6d_parts.rs` (image
//!   branch, one RandLA-Net block; B = 1) with a per-phase split (forward / backward /
//!   Adam) and, with `prof`, the profiler's scope totals of the last run; CASE one of
//!   `image_eval H W`, `image_train H W`, `point_eval N`, `point_train N`, e.g.
//!   `parts image_train 240 320 3 prof`.
//! - `ops [tiny|paper] [steps] [batch] [HxWxN] [eval]`: per-phase and per-module
//!   wall-clock profile of FFB6D training steps (train-mode forward, DKS, loss,
//!   backward, Adam) on random well-formed inputs (`HxWxN` as for `step`; `eval`
//!   profiles eval-mode forwards instead of steps). Scopes nest (see
//!   `fusion_net::ffb6d::prof`): `step.*` are the phases of one step, `fwd.*` the
//!   forward's modules (a RandLA block includes its attentive pooling and its 1×1
//!   convs), `op.*` the custom ops' forward and backward. Prints ms per step.
//! - `compact-step [steps]`: the compact network on the walking-skeleton size: B = 2,
//!   120×160 images, 1,536 points, k = 16, `NetConfig::tiny(7)`.
//! - `fbp [runs] [fg_fraction]`: the eval forward of FFB6D at paper size (33.8 M
//!   parameters, B = 1, 480×640, 12,800 points, random weights and well-formed random
//!   inputs) with the centre and keypoint heads on every point (FFB6D) and on a
//!   `fg_fraction` of them (DKS-Net's FBP; default 0.2, the share of valid-depth pixels
//!   on objects in YCB-Video frames 0000/000001–2) and on none (what the two offset
//!   heads cost at most), alternated run by run.
//!
//! `step`, `parts` and `ops` disable candle's element-wise barrier pool first
//! (`prof::prefer_inline_elementwise`); set `CANDLE_NUM_THREADS=2` to keep it.
//!
//! Run: `cargo run --release -p fusion-net --example net_profile -- <subcommand> [args]`,
//! e.g. `-- net-timing 7 --train`.

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use fusion_net::ffb6d::{prof, Ffb6dConfig};

mod common;
use common::median;

/// The subcommands' result: any error, printed by `main`.
type AnyResult<T = ()> = Result<T, Box<dyn std::error::Error>>;

const USAGE: &str = "usage: net_profile <subcommand> [args]
subcommands:
  net-timing [runs] [--train]        FFB6D at the parity fixture's size
  step [tiny|paper] [runs] [batch] [HxWxN]
                                     FFB6D training steps and eval forwards
  parts CASE [runs] [prof]           image branch or one RandLA block; CASE: image_eval H W,
                                     image_train H W, point_eval N or point_train N
  ops [tiny|paper] [steps] [batch] [HxWxN] [eval]
                                     per-phase and per-module profile of FFB6D steps
  compact-step [steps]               the compact network, NetConfig::tiny(7)
  fbp [runs] [fg_fraction]           FFB6D eval forward at paper size, heads on all points
                                     vs on the foreground only
  conv3x3 [runs]                     f32 3x3 convolution forwards of ResNet34's shapes
                                     (DKSPOSE_WINOGRAD=1: Winograd F(2x2,3x3); add prof)";

fn main() -> AnyResult {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let rest = args.get(1..).unwrap_or_default();
    match args.first().map(String::as_str) {
        Some("net-timing") => net_timing(rest),
        Some("step") => step(rest),
        Some("parts") => parts(rest),
        Some("ops") => ops(rest),
        Some("compact-step") => compact_step(rest),
        Some("fbp") => fbp(rest),
        Some("conv3x3") => conv3x3(rest),
        Some("-h" | "--help" | "help") => {
            println!("{USAGE}");
            Ok(())
        }
        Some(other) => usage_error(&format!("unknown subcommand {other:?}")),
        None => usage_error("missing subcommand"),
    }
}

/// Prints `msg` and the subcommands to stderr and exits with status 2.
fn usage_error(msg: &str) -> ! {
    eprintln!("profile: {msg}\n{USAGE}");
    std::process::exit(2)
}

/// `conv3x3 [runs]`: median forward time of `ffb6d::conv::conv2d` (f32, 3×3, stride
/// 1, padding 1) at the shapes of FFB6D's ResNet34 for a 120×160 input, B = 2.
fn conv3x3(args: &[String]) -> AnyResult {
    let runs: usize = args.first().and_then(|a| a.parse().ok()).unwrap_or(9).max(1);
    let dev = Device::Cpu;
    let shapes =
        [(64usize, 30usize, 40usize), (128, 15, 20), (256, 15, 20), (512, 15, 20), (64, 60, 80)];
    for (c, h, w) in shapes {
        let x = Tensor::randn(0f32, 1.0, (2, c, h, w), &dev)?;
        let k = Tensor::randn(0f32, 0.05, (c, c, 3, 3), &dev)?;
        fusion_net::ffb6d::conv::conv2d(&x, &k, 1, 1)?; // warm-up
        let mut t = Vec::with_capacity(runs);
        for _ in 0..runs {
            let s = Instant::now();
            let y = fusion_net::ffb6d::conv::conv2d(&x, &k, 1, 1)?;
            drop(y);
            t.push(s.elapsed().as_secs_f64() * 1e3);
        }
        let gmac = 2.0 * 9.0 * (c * c * h * w) as f64 / 1e9;
        let m = median(t);
        println!(
            "conv3x3 B=2 {c}->{c} {h}x{w}: {m:.2} ms ({:.1} direct-equivalent GMAC/s)",
            gmac / (m / 1e3)
        );
        if args.iter().any(|a| a == "prof") {
            prof::enable(true);
            fusion_net::ffb6d::conv::conv2d(&x, &k, 1, 1)?;
            prof::enable(false);
            for (name, ms, n) in prof::take() {
                println!("    {name}: {ms:.2} ms ({n}×)");
            }
        }
    }
    Ok(())
}

/// `net-timing [runs] [--train]`.
fn net_timing(args: &[String]) -> AnyResult {
    use fusion_net::ffb6d::{ffb6d_loss, Ffb6d, Ffb6dInputs, WeightSource};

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

/// `step [tiny|paper] [runs] [batch] [HxWxN]`.
fn step(args: &[String]) -> AnyResult {
    prof::prefer_inline_elementwise();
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

/// `parts CASE [runs] [prof]`.
fn parts(a: &[String]) -> AnyResult {
    use fusion_net::ffb6d::parts::{ImageBranch, PartTrainer, PointBlock, PointBlockInputs};

    prof::prefer_inline_elementwise();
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
            let (t, c) = (Instant::now(), common::cpu_ms());
            let split = f()?;
            tot.push(t.elapsed().as_secs_f64() * 1e3);
            cpu.push(common::cpu_ms() - c);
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

/// `ops [tiny|paper] [steps] [batch] [HxWxN] [eval]`.
fn ops(args: &[String]) -> AnyResult {
    prof::prefer_inline_elementwise();
    let preset = args.first().map(String::as_str).unwrap_or("tiny");
    let steps: usize = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(3).max(1);
    let b: usize = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(2).max(1);
    let cfg = Ffb6dConfig::preset(preset, 22)?;
    let ((h, w), n) = common::input_size(preset, args.get(3))?;
    let eval = args.get(4).map(String::as_str) == Some("eval");
    let (batch, mut tr) = common::random_trainer(preset, &cfg, (h, w), n, b)?;
    tr.step(&batch)?; // warm-up (allocations, thread pools)
    prof::enable(true);
    let t0 = Instant::now();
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

/// `compact-step [steps]`.
fn compact_step(args: &[String]) -> AnyResult {
    use fusion_net::compact::{Model, NetConfig, Sample, TrainConfig, Trainer};
    use fusion_net::synthetic::compact_scene as scene;

    let steps: usize = args.first().and_then(|s| s.parse().ok()).unwrap_or(10).max(1);
    let cfg = NetConfig::tiny(7);
    let samples: Vec<Sample> =
        (0..2).map(|s| scene(&cfg, 120, 160, 1536, s)).collect::<Result<_, _>>()?;
    let model = Model::new(cfg, 0)?;
    println!("NetConfig::tiny(7): {} trainable parameters", model.n_params());

    let mut fwd = Vec::new();
    for i in 0..=steps {
        let t = Instant::now();
        model.predict(&samples)?;
        if i > 0 {
            fwd.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let mut tr = Trainer::new(model, TrainConfig::default())?;
    let mut step = Vec::new();
    let mut last = None;
    for i in 0..=steps {
        let t = Instant::now();
        last = Some(tr.step(&samples)?);
        if i > 0 {
            step.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    println!("eval forward (predict), B=2: median {:.1} ms over {steps}", median(fwd));
    println!("training step, B=2:          median {:.1} ms over {steps}", median(step));
    println!("last loss: {last:?}");
    Ok(())
}

/// See the module docs: `fbp [runs] [fg_fraction]`.
fn fbp(args: &[String]) -> AnyResult {
    use fusion_net::ffb6d::train::Ffb6dBatch;
    use fusion_net::ffb6d::{synthetic::random_sample, Ffb6d, HeadPoints, WeightSource};
    let runs: usize = args.first().and_then(|a| a.parse().ok()).unwrap_or(5);
    let frac: f64 = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(0.2);
    if !(0.0..=1.0).contains(&frac) {
        usage_error("fg_fraction must be in 0..=1");
    }
    prof::prefer_inline_elementwise();
    let cfg = Ffb6dConfig::paper(22);
    let (h, w, n) = (480, 640, 12_800);
    let net = Ffb6d::new(&cfg, &WeightSource::Random { seed: 1 }, DType::F32, &Device::Cpu)?;
    let b = Ffb6dBatch::from_samples(&[random_sample(&cfg, h, w, n, 7)?], &cfg)?;
    // Every k-th point, k = 1/fraction: spread over the cloud like an object's points.
    let n_fg = ((n as f64) * frac).round() as usize;
    let fg: Vec<u32> = (0..n_fg).map(|i| (i * n / n_fg.max(1)) as u32).collect();
    let subset = HeadPoints::Given(vec![fg]);
    // No point at all bounds what the two offset heads cost.
    let none = HeadPoints::Given(vec![Vec::new()]);
    net.forward_with(&b.inputs, false, false, &subset)?; // warm-up
    let (mut all, mut sub, mut zero) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..runs.max(1) {
        for (heads, v) in [(&HeadPoints::All, &mut all), (&subset, &mut sub), (&none, &mut zero)] {
            let t = Instant::now();
            std::hint::black_box(net.forward_with(&b.inputs, false, false, heads)?);
            v.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    println!(
        "FFB6D paper size ({} params), B = 1, {h}x{w}, {n} points, {} threads, {} runs:",
        net.n_params(),
        rayon::current_num_threads(),
        all.len()
    );
    println!(
        "  heads on all points:        median {:.1} ms, min {:.1} ms",
        median(all.clone()),
        min(&all)
    );
    println!(
        "  heads on {n_fg} points ({:.0} %): median {:.1} ms, min {:.1} ms",
        100.0 * frac,
        median(sub.clone()),
        min(&sub)
    );
    println!(
        "  heads on no point:          median {:.1} ms, min {:.1} ms",
        median(zero.clone()),
        min(&zero)
    );
    Ok(())
}
