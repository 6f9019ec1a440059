//! Helpers of the `profile` example (not an example itself).

use candle_core::{DType, Device};
use fusion_net::ffb6d::synthetic::random_sample;
use fusion_net::ffb6d::train::{Ffb6dBatch, Ffb6dTrainConfig, Ffb6dTrainer};
use fusion_net::ffb6d::{Ffb6d, Ffb6dConfig, WeightSource};

/// This process's user + system CPU time in ms (`/proc/self/stat`, 100 Hz ticks;
/// 0 where unreadable): on a loaded machine the wall clock shows the share of the
/// cores the run got, the CPU time the work done.
pub fn cpu_ms() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let f: Vec<&str> = s.rsplit(')').next().unwrap_or("").split_whitespace().collect();
    let t = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (t(11) + t(12)) * 10.0
}

/// The median of the timings `v` (the upper middle one for an even count); `v` must not
/// be empty.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The input size of an example run: `HxWxN` from the command line (image H × W, N
/// points), else the preset's (`paper`: 480×640, 12,800; otherwise 120×160, 1,536).
pub fn input_size(
    preset: &str,
    arg: Option<&String>,
) -> Result<((usize, usize), usize), Box<dyn std::error::Error>> {
    match arg {
        Some(size) => {
            let v: Vec<usize> = size.split('x').filter_map(|t| t.parse().ok()).collect();
            match v[..] {
                [h, w, n] => Ok(((h, w), n)),
                _ => Err(format!("size {size:?}: expected HxWxN, e.g. 120x160x1536").into()),
            }
        }
        None if preset == "paper" => Ok(((480, 640), 12_800)),
        None => Ok((fusion_net::ffb6d::TINY_IMAGE, fusion_net::ffb6d::TINY_POINTS)),
    }
}

/// A batch of `b` random well-formed samples (an `h × w` image, `n` points each) and a
/// trainer (FFB6D's Adam schedule) on a randomly initialised (seed 0) f32 CPU network of
/// `cfg`; prints a header line naming `preset`.
pub fn random_trainer(
    preset: &str,
    cfg: &Ffb6dConfig,
    (h, w): (usize, usize),
    n: usize,
    b: usize,
) -> Result<(Ffb6dBatch, Ffb6dTrainer), Box<dyn std::error::Error>> {
    let samples =
        (0..b).map(|i| random_sample(cfg, h, w, n, i as u64)).collect::<Result<Vec<_>, _>>()?;
    let batch = Ffb6dBatch::from_samples(&samples, cfg)?;
    let net = Ffb6d::new(cfg, &WeightSource::Random { seed: 0 }, DType::F32, &Device::Cpu)?;
    println!("{preset}: {} parameters, B = {b}, {h}x{w}, N = {n}", net.n_params());
    let tr = Ffb6dTrainer::new(net, Ffb6dTrainConfig::ffb6d(10_000))?;
    Ok((batch, tr))
}
