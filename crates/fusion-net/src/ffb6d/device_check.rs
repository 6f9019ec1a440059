//! The FFB6D network on a compute device, checked against PyTorch and timed: what
//! `dkspose device-check` runs (and `scripts/gpu-check.sh` on a GPU machine).
//!
//! * [`parity`]: the parity fixture (`../shared/parity/ffb6d_small.*`, FFB6D's paper
//!   widths at B = 2, 120×160, 1,536 points, formula weights) on the device: eval and
//!   train-mode outputs, the loss and the stored full gradients against PyTorch's f32
//!   and f64 references, with the fixture README's tolerances (max |a − r| / max |r|).
//! * [`timing`]: eval forward (heads on every point, and on a given foreground only:
//!   FBP) and a whole training step at any size, median over repetitions, the device
//!   synchronised around each.

use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use serde::Serialize;

use super::train::{Ffb6dBatch, Ffb6dTrainConfig, Ffb6dTrainer};
use super::{ffb6d_loss, Ffb6d, Ffb6dConfig, Ffb6dInputs, Ffb6dOutputs, HeadPoints, WeightSource};
use crate::{ComputeDevice, NetError};

fn cand(context: &'static str) -> impl Fn(candle_core::Error) -> NetError {
    move |source| NetError::Candle { context, source: source.into() }
}

/// One compared quantity: its error (max |a − r| / max |r|, or relative for scalars)
/// and the tolerance it must stay within.
#[derive(Debug, Clone, Serialize)]
pub struct CheckRow {
    /// What was compared (fixture key or loss name).
    pub what: String,
    /// The error.
    pub error: f64,
    /// The tolerance.
    pub tol: f64,
    /// `error <= tol` (and finite).
    pub pass: bool,
}

/// One timed operation.
#[derive(Debug, Clone, Serialize)]
pub struct TimingRow {
    /// What was timed.
    pub what: String,
    /// Batch, image and point sizes.
    pub size: String,
    /// Median of the repetitions (ms).
    pub median_ms: f64,
    /// Fastest repetition (ms).
    pub min_ms: f64,
    /// Timed repetitions (after one untimed warm-up).
    pub reps: usize,
}

fn f64s(t: &Tensor) -> Result<Vec<f64>, NetError> {
    t.flatten_all()
        .and_then(|t| t.to_dtype(DType::F64))
        .and_then(|t| t.to_vec1::<f64>())
        .map_err(cand("reading a tensor back"))
}

/// max |a − r| / max |r| (|a − r| when r is all zero); ∞ for a length mismatch.
fn rel_err(a: &[f64], r: &[f64]) -> f64 {
    if a.len() != r.len() {
        return f64::INFINITY;
    }
    let m = r.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let d = a.iter().zip(r).fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
    if m == 0.0 {
        d
    } else {
        d / m
    }
}

fn row(what: String, error: f64, tol: f64) -> CheckRow {
    CheckRow { what, error, tol, pass: error.is_finite() && error <= tol }
}

fn outputs(o: &Ffb6dOutputs) -> [(&'static str, &Tensor); 3] {
    [
        ("pred_rgbd_segs", &o.pred_rgbd_segs),
        ("pred_kp_ofs", &o.pred_kp_ofs),
        ("pred_ctr_ofs", &o.pred_ctr_ofs),
    ]
}

fn reference<'a>(refs: &'a HashMap<String, Tensor>, key: &str) -> Result<&'a Tensor, NetError> {
    refs.get(key).ok_or_else(|| NetError::Config(format!("parity fixture: no tensor {key}")))
}

/// The parity fixture in `dir` on `device`: eval forward in f32 and f64, and (when
/// `train`) the train-mode forward, loss and stored gradients in f32 and f64.
pub fn parity(dir: &Path, device: ComputeDevice, train: bool) -> Result<Vec<CheckRow>, NetError> {
    let file = dir.join("ffb6d_small.safetensors");
    if !file.is_file() {
        return Err(NetError::Io {
            path: file,
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "parity fixture missing"),
        });
    }
    let refs = candle_core::safetensors::load(&file, &Device::Cpu)
        .map_err(|e| NetError::Checkpoint { path: file.clone(), reason: e.to_string() })?;
    let dev = device.candle()?;
    let inputs = Ffb6dInputs::from_map(&refs, "input.")?;
    let cfg = Ffb6dConfig::paper(22);
    let mut rows = Vec::new();
    for dtype in [DType::F32, DType::F64] {
        let f64run = dtype == DType::F64;
        let tag = if f64run { "f64" } else { "f32" };
        let net = Ffb6d::new(&cfg, &WeightSource::Formula, dtype, &dev)?;
        let out = net.forward(&inputs, false, false)?;
        let (prefix, tol) = if f64run { ("eval_f64", 1e-9) } else { ("eval", 1e-4) };
        for (k, t) in outputs(&out) {
            let e = rel_err(&f64s(t)?, &f64s(reference(&refs, &format!("{prefix}.{k}"))?)?);
            rows.push(row(format!("{tag} eval {k}"), e, tol));
        }
        if !train {
            continue;
        }
        // a fresh network: the train-mode forward updates the running statistics
        let net = Ffb6d::new(&cfg, &WeightSource::Formula, dtype, &dev)?;
        let out = net.forward(&inputs, true, false)?;
        let on = |k: &str| reference(&refs, k)?.to_device(&dev).map_err(cand("fixture targets"));
        let loss = ffb6d_loss(
            &out,
            &on("target.labels")?,
            &on("target.kp_targ_ofst")?,
            &on("target.ctr_targ_ofst")?,
        )?;
        let grads = loss.all.backward().map_err(cand("the backward pass"))?;
        let (prefix, tol_out, tol_loss, tol_grad) = if f64run {
            ("train_bn_f64", 1e-9, 1e-9, 1e-8)
        } else {
            ("train_bn", 2e-3, 1e-4, 0.10)
        };
        for (k, t) in outputs(&out) {
            let e = rel_err(&f64s(t)?, &f64s(reference(&refs, &format!("{prefix}.{k}"))?)?);
            rows.push(row(format!("{tag} train-mode {k}"), e, tol_out));
        }
        let ref_loss = f64s(reference(&refs, &format!("{prefix}.loss"))?)?;
        for (i, (name, t)) in [
            ("loss_all", &loss.all),
            ("loss_rgbd_seg", &loss.seg),
            ("loss_kp_of", &loss.kp),
            ("loss_ctr_of", &loss.ctr),
        ]
        .iter()
        .enumerate()
        {
            let mine = f64s(t)?.first().copied().unwrap_or(f64::NAN);
            let r = ref_loss.get(i).copied().unwrap_or(f64::NAN);
            rows.push(row(format!("{tag} {name}"), (mine - r).abs() / r.abs(), tol_loss));
        }
        let vars: HashMap<&str, &candle_core::Var> =
            net.named_vars().iter().map(|(n, v)| (n.as_str(), v)).collect();
        let gprefix = format!("{prefix}.grad.");
        let mut keys: Vec<&String> = refs.keys().filter(|k| k.starts_with(&gprefix)).collect();
        keys.sort();
        for key in keys {
            let name = &key[gprefix.len()..];
            let g = vars.get(name).and_then(|v| grads.get(v.as_tensor()));
            let e = match g {
                Some(g) => rel_err(&f64s(g)?, &f64s(&refs[key])?),
                None => f64::INFINITY,
            };
            rows.push(row(format!("{tag} gradient {name}"), e, tol_grad));
        }
    }
    Ok(rows)
}

/// Median and minimum of `reps` timed runs of `f` (after one warm-up), the device
/// synchronised before and after each.
fn time<F: FnMut() -> Result<(), NetError>>(
    dev: &Device,
    reps: usize,
    mut f: F,
) -> Result<(f64, f64), NetError> {
    let sync = || dev.synchronize().map_err(cand("synchronising the device"));
    f()?;
    sync()?;
    let mut ms = Vec::with_capacity(reps);
    for _ in 0..reps.max(1) {
        sync()?;
        let t0 = Instant::now();
        f()?;
        sync()?;
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    Ok((ms[ms.len() / 2], ms[0]))
}

/// Times `cfg` on `device` at `batch` × `h`×`w` with `n` points (random weights and a
/// random sample, f32): eval forward with the heads on every point and on the sample's
/// labelled-foreground points only (FBP), and one training step (host batch in, DKS on).
pub fn timing(
    device: ComputeDevice,
    cfg: &Ffb6dConfig,
    (batch, h, w, n): (usize, usize, usize, usize),
    reps: usize,
) -> Result<Vec<TimingRow>, NetError> {
    let dev = device.candle()?;
    let samples = (0..batch.max(1))
        .map(|i| super::synthetic::random_sample(cfg, h, w, n, 17 + i as u64))
        .collect::<Result<Vec<_>, _>>()?;
    let b = Ffb6dBatch::from_samples(&samples, cfg)?;
    let inputs = b.inputs.to_device(&dev).map_err(cand("copying the inputs"))?;
    let fg: Vec<Vec<u32>> = samples
        .iter()
        .map(|s| (0..n as u32).filter(|&i| s.labels[i as usize] != 0).collect())
        .collect();
    let fg_frac = fg.iter().map(Vec::len).sum::<usize>() as f64 / (n * samples.len()) as f64;
    let size = format!("B={} {h}x{w} N={n}", samples.len());
    let mut rows = Vec::new();
    let net = Ffb6d::new(cfg, &WeightSource::Random { seed: 1 }, DType::F32, &dev)?;
    let heads = [
        ("eval forward, heads on all points".to_string(), HeadPoints::All),
        (format!("eval forward, heads on {:.0} % (FBP)", 100.0 * fg_frac), HeadPoints::Given(fg)),
    ];
    for (what, hp) in heads {
        let (median_ms, min_ms) =
            time(&dev, reps, || net.forward_with(&inputs, false, false, &hp).map(|_| ()))?;
        rows.push(TimingRow { what, size: size.clone(), median_ms, min_ms, reps });
    }
    drop(net);
    let mut tr = Ffb6dTrainer::new_on(
        cfg,
        Ffb6dTrainConfig::ffb6d(1000),
        &WeightSource::Random { seed: 1 },
        device,
    )?;
    let (median_ms, min_ms) = time(&dev, reps, || tr.step(&b).map(|_| ()))?;
    rows.push(TimingRow {
        what: "training step (host batch, forward, DKS, loss, backward, Adam)".into(),
        size,
        median_ms,
        min_ms,
        reps,
    });
    Ok(rows)
}
