//! `cargo xtask bench net`: the FFB6D network's eval forward and training step on this
//! CPU (the release binary's `device-check --no-parity --time …`, f32, 2 threads unless
//! RAYON_NUM_THREADS says otherwise), printed beside PyTorch's times for FFB6D's own
//! model code from `benches/reference/pytorch-ffb6d-cpu.json` (measured once outside
//! the repository; the file records the machine, versions, threads and command).
//! Ratios mean something only when the reference's machine is this one.

use std::path::Path;

use anyhow::{bail, Context, Result};
use serde_json::Value;

use crate::ablate::cpu_model;
use crate::{build_release, root, run};

/// The sizes of the reference: FFB6D's widths at the parity fixture's size and at the
/// paper's, B = 2 (PyTorch's train-mode BatchNorm of the 1×1 PSP pool needs B ≥ 2).
const SIZES: &str = "2,120,160,1536;2,480,640,12800";

/// Runs the benchmark with `reps` repetitions per operation and prints the table.
pub fn bench_net(reps: usize, out: &Path) -> Result<()> {
    let reference_path = root().join("benches/reference/pytorch-ffb6d-cpu.json");
    let reference: Value = serde_json::from_str(
        &std::fs::read_to_string(&reference_path)
            .with_context(|| format!("reading {}", reference_path.display()))?,
    )
    .with_context(|| format!("parsing {}", reference_path.display()))?;
    let bin = build_release()?;
    let args: Vec<String> = [
        "device-check",
        "--device",
        "cpu",
        "--no-parity",
        "--time",
        SIZES,
        "--reps",
        &reps.to_string(),
        "--out",
        &out.to_string_lossy(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    run(&bin, &args)?;
    let report_path = out.join("report.json");
    let report: Value = serde_json::from_str(
        &std::fs::read_to_string(&report_path)
            .with_context(|| format!("reading {}", report_path.display()))?,
    )?;
    let timing = report["timing"].as_array().cloned().unwrap_or_default();
    let ours = |size: &str, prefix: &str| {
        timing
            .iter()
            .find(|t| {
                t["size"] == size && t["what"].as_str().is_some_and(|w| w.starts_with(prefix))
            })
            .and_then(|t| t["median_ms"].as_f64())
    };
    let rows = reference["rows"].as_array().cloned().unwrap_or_default();
    if rows.is_empty() {
        bail!("{}: no rows", reference_path.display());
    }
    println!(
        "\nFFB6D, f32. Here: {} ({} reps, median). PyTorch {} ({} threads, {}): {}",
        cpu_model(),
        reps,
        reference["torch"].as_str().unwrap_or("?"),
        reference["threads"],
        reference["date"].as_str().unwrap_or("?"),
        reference["machine"].as_str().unwrap_or("?"),
    );
    if reference["cpu_model"].as_str() != Some(cpu_model().as_str()) {
        println!("(the reference was measured on another CPU model: compare ratios with care)");
    }
    println!("\n| size | | ours (ms) | PyTorch (ms) | ours / PyTorch |\n|---|---|---:|---:|---:|");
    for r in &rows {
        let size = r["size"].as_str().unwrap_or("");
        for (label, ref_key, prefix) in [
            ("eval forward", "eval_ms", "eval forward, heads on all"),
            ("training step", "train_step_ms", "training step"),
        ] {
            let theirs = r[ref_key].as_f64();
            let mine = ours(size, prefix);
            let ratio = match (mine, theirs) {
                (Some(m), Some(t)) if t > 0.0 => format!("{:.2}×", m / t),
                _ => "—".into(),
            };
            let f = |v: Option<f64>| v.map_or("—".into(), |x| format!("{x:.0}"));
            println!("| {size} | {label} | {} | {} | {ratio} |", f(mine), f(theirs));
        }
    }
    println!(
        "\nOurs: training step = host batch in, train-mode forward, DKS weights, loss, backward, \
         Adam; PyTorch: forward, FFB6D's loss, backward, Adam ({}).",
        reference["command"].as_str().unwrap_or("")
    );
    Ok(())
}
