//! Writes the state_dict of the micro FFB6D configuration used by
//! `tests/ffb6d_pth.rs` — weights from the parity fixture's formula
//! ([`WeightSource::Formula`]), FFB6D's names, f32 — as safetensors. Step 1 of
//! regenerating `tests/data/ffb6d_micro.pth` (step 2: `scripts/make_pth_fixture.py`).
//!
//! `cargo run -p fusion-net --example ffb6d_export_formula -- OUT.safetensors`
use candle_core::{DType, Device};
use fusion_net::ffb6d::{Ffb6d, WeightSource};

#[path = "../tests/common/pth_fixture.rs"]
mod pth_fixture;
use pth_fixture::micro;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::env::args().nth(1).ok_or("usage: ffb6d_export_formula OUT.safetensors")?;
    let cfg = micro();
    let net = Ffb6d::new(&cfg, &WeightSource::Formula, DType::F32, &Device::Cpu)?;
    let t = net.state_tensors();
    println!("{} tensors, {} parameters", t.len(), net.n_params());
    candle_core::safetensors::save(&t.into_iter().collect(), &out)?;
    Ok(())
}
