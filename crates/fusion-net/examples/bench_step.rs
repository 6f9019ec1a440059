//! Times the network on the walking-skeleton size: B = 2, 120×160 images, 1,536 points,
//! k = 16, `NetConfig::tiny(7)`. Run with
//! `cargo run --release -p fusion-net --example bench_step [steps]`.

use std::time::Instant;

use fusion_net::compact::{Model, NetConfig, Sample, TrainConfig, Trainer};
use fusion_net::synthetic::compact_scene as scene;
use fusion_net::NetError;

mod common;
use common::median;

fn main() -> Result<(), NetError> {
    let steps: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(10).max(1);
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
