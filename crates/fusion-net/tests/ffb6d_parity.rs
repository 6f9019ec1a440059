//! Parity of `fusion_net::ffb6d` with PyTorch FFB6D on the fixture
//! `../shared/parity/ffb6d_small.*` (see its README): weights from the formula, every
//! output, activation, the loss and the gradients against the stored references.
//!
//! Run with `--nocapture` to see the per-key errors.

// Test helpers outside `#[test]` functions unwrap too (fixture data is checked by the
// assertions themselves).
#![allow(clippy::unwrap_used)]

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use fusion_net::ffb6d::{
    ffb6d_loss, formula_state_dict, with_portable, Ffb6d, Ffb6dConfig, Ffb6dInputs, Ffb6dOutputs,
    ParamKind, WeightSource,
};
use serde_json::Value;

fn parity_dir() -> PathBuf {
    let dir = dkspose_shared::require("parity");
    assert!(
        dir.join("ffb6d_small.safetensors").is_file() && dir.join("ffb6d_small.json").is_file(),
        "the FFB6D parity fixture is missing: expected {}/ffb6d_small.{{json,safetensors}} \
         (../shared/parity beside the workspace root)",
        dir.display()
    );
    dir
}

fn fixture() -> (Value, HashMap<String, Tensor>) {
    let dir = parity_dir();
    let json: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("ffb6d_small.json")).unwrap())
            .unwrap();
    let tensors =
        candle_core::safetensors::load(dir.join("ffb6d_small.safetensors"), &Device::Cpu).unwrap();
    (json, tensors)
}

fn cfg() -> Ffb6dConfig {
    Ffb6dConfig::paper(22)
}

fn f64s(t: &Tensor) -> Vec<f64> {
    t.flatten_all().unwrap().to_dtype(DType::F64).unwrap().to_vec1::<f64>().unwrap()
}

/// max |a − r| / max |r|.
fn rel_err(a: &[f64], r: &[f64]) -> f64 {
    assert_eq!(a.len(), r.len());
    let m = r.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let d = a.iter().zip(r).fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
    if m == 0.0 {
        d
    } else {
        d / m
    }
}

fn outputs(o: &Ffb6dOutputs) -> [(&'static str, &Tensor); 3] {
    [
        ("pred_rgbd_segs", &o.pred_rgbd_segs),
        ("pred_kp_ofs", &o.pred_kp_ofs),
        ("pred_ctr_ofs", &o.pred_ctr_ofs),
    ]
}

#[test]
fn state_dict_names_and_formula_match_the_fixture() {
    let (json, _) = fixture();
    let net = Ffb6d::new(&cfg(), &WeightSource::Zeros, DType::F32, &Device::Cpu).unwrap();
    let specs = net.state_dict_spec();
    let sd = json["state_dict"].as_array().unwrap();
    assert_eq!(specs.len(), sd.len(), "number of state_dict entries");
    for (s, e) in specs.iter().zip(sd) {
        assert_eq!(s.name, e["name"].as_str().unwrap(), "entry {}", s.index);
        let shape: Vec<usize> =
            e["shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
        assert_eq!(s.shape, shape, "{}", s.name);
        assert_eq!(s.kind.as_str(), e["kind"].as_str().unwrap(), "{}", s.name);
        assert_eq!(s.alias_of.as_deref(), e.get("alias_of").and_then(|v| v.as_str()), "{}", s.name);
    }
    // BN eps per module
    for (m, v) in json["batchnorm"].as_object().unwrap() {
        let eps = v["eps"].as_f64().unwrap();
        let want = if m.starts_with("rndla_") {
            fusion_net::ffb6d::RANDLA_BN_EPS
        } else {
            fusion_net::ffb6d::BN_EPS
        };
        assert_eq!(eps, want, "BN eps of {m}");
    }
    let vals = formula_state_dict(specs);
    let (mut total, mut total_l2) = (0.0f64, 0.0f64);
    for ((s, v), e) in specs.iter().zip(&vals).zip(sd) {
        if s.kind == ParamKind::NumBatchesTracked {
            continue;
        }
        let sum: f64 = v.iter().map(|&x| x as f64).sum();
        let l2 = v.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>().sqrt();
        let want_sum = e["value_sum"].as_f64().unwrap();
        let want_l2 = e["value_l2"].as_f64().unwrap();
        let abs: f64 = v.iter().map(|&x| (x as f64).abs()).sum();
        assert!(
            (sum - want_sum).abs() <= 1e-12 * abs.max(1.0),
            "{}: sum {sum} vs {want_sum}",
            s.name
        );
        assert!((l2 - want_l2).abs() <= 1e-12 * want_l2, "{}: l2 {l2} vs {want_l2}", s.name);
        let first4: Vec<f64> =
            e["value_first4"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        let mine: Vec<f64> = v.iter().take(first4.len()).map(|&x| x as f64).collect();
        for (a, b) in mine.iter().zip(&first4) {
            // the JSON prints the f32 values with limited digits
            assert!(
                (a - b).abs() <= 1e-7 * b.abs().max(1e-30),
                "{}: first values {mine:?} vs {first4:?}",
                s.name
            );
        }
        total += sum;
        total_l2 += l2;
    }
    let wf = &json["weight_formula"];
    let want = wf["checksum_sum_of_all_float_entries"].as_f64().unwrap();
    let want_l2 = wf["checksum_sum_of_value_l2"].as_f64().unwrap();
    assert!((total - want).abs() < 1e-9 * want.abs(), "checksum {total} vs {want}");
    assert!((total_l2 - want_l2).abs() < 1e-9 * want_l2, "l2 checksum {total_l2} vs {want_l2}");
    // the paper-config parameter count (FFB6D: 33.8 M)
    let n = net.n_params();
    println!("FFB6D parameters (unique): {n}");
    assert_eq!(n as u64, json["model"]["n_parameters_unique"].as_u64().unwrap());
}

/// Compares recorded activations with the fixture's `<mode>.act.*` / `<mode>.probe.*`
/// (f32 values, tolerance `tol_f32` of max |ref|) and, for an f64 run, their sum and L2
/// norm with the JSON's float64-run statistics (relative `tol_stats`).
fn check_activations(
    mode: &str,
    out: &Ffb6dOutputs,
    json: &Value,
    tensors: &HashMap<String, Tensor>,
    tol_f32: f64,
    tol_stats: Option<f64>,
) -> Vec<String> {
    let acts = json["modes"][mode]["activations"].as_object().unwrap();
    let mut failures = Vec::new();
    let mut worst_val = 0.0f64;
    let mut worst_stat = 0.0f64;
    for (key, info) in acts {
        let name = key.replacen(':', ".", 1);
        let Some(mine) = out.activations.get(&name) else {
            failures.push(format!("{mode}: activation {name} not recorded"));
            continue;
        };
        let mine = f64s(mine);
        let numel: usize = info["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .product();
        if mine.len() != numel {
            failures.push(format!("{mode}: {name} has {} elements, reference {numel}", mine.len()));
            continue;
        }
        let stored = info["stored_as"].as_str().unwrap();
        let reference = f64s(&tensors[stored]);
        let sampled: Vec<f64> = match info.get("probe_stride").and_then(|v| v.as_u64()) {
            Some(s) => mine.iter().step_by(s as usize).take(reference.len()).copied().collect(),
            None => mine.clone(),
        };
        let e = rel_err(&sampled, &reference);
        worst_val = worst_val.max(e);
        let line = format!("{mode}: {name:45} vs f32 ref {e:.2e}");
        if e > tol_f32 {
            failures.push(format!("{line} > {tol_f32:e}"));
        }
        if let Some(tol) = tol_stats {
            let sum: f64 = mine.iter().sum();
            let abs: f64 = mine.iter().map(|x| x.abs()).sum();
            let l2 = mine.iter().map(|x| x * x).sum::<f64>().sqrt();
            let rs = info["sum_float64_run"].as_f64().unwrap();
            let rl = info["l2_float64_run"].as_f64().unwrap();
            let es = (sum - rs).abs() / abs.max(f64::MIN_POSITIVE);
            let el = (l2 - rl).abs() / rl.max(f64::MIN_POSITIVE);
            worst_stat = worst_stat.max(es).max(el);
            println!("{line}; f64 stats: sum {es:.2e} l2 {el:.2e}");
            if es > tol || el > tol {
                failures
                    .push(format!("{mode}: {name} f64 stats sum {es:.2e} l2 {el:.2e} > {tol:e}"));
            }
        } else {
            println!("{line}");
        }
    }
    println!("{mode}: {} activations, worst vs f32 values {worst_val:.2e}, worst f64 stat {worst_stat:.2e}", acts.len());
    failures
}

fn run_eval(dtype: DType) {
    let (json, tensors) = fixture();
    let net = Ffb6d::new(&cfg(), &WeightSource::Formula, dtype, &Device::Cpu).unwrap();
    let inp = Ffb6dInputs::from_map(&tensors, "input.").unwrap();
    let t0 = std::time::Instant::now();
    let out = net.forward(&inp, false, true).unwrap();
    println!("eval forward {dtype:?}: {:.2} s", t0.elapsed().as_secs_f64());
    let (prefix, tol) = if dtype == DType::F64 { ("eval_f64", 1e-9) } else { ("eval", 1e-4) };
    let mut failures = Vec::new();
    for (k, t) in outputs(&out) {
        let e = rel_err(&f64s(t), &f64s(&tensors[&format!("{prefix}.{k}")]));
        println!("{prefix}.{k}: max rel err {e:.3e} (tol {tol:e})");
        if e > tol {
            failures.push(format!("{prefix}.{k}: {e:.3e} > {tol:e}"));
        }
    }
    let stats = if dtype == DType::F64 { Some(1e-9) } else { None };
    failures.extend(check_activations("eval", &out, &json, &tensors, 1e-4, stats));
    assert!(failures.is_empty(), "parity failures:\n{}", failures.join("\n"));
}

#[test]
fn eval_f64_matches_pytorch_f64() {
    run_eval(DType::F64);
}

#[test]
fn eval_f32_matches_pytorch_f32() {
    run_eval(DType::F32);
}

/// The portable path (candle's own ops in place of the host kernels: what runs on a
/// CUDA device), taken on the CPU, against the same PyTorch references.
#[test]
fn eval_f64_portable_path_matches_pytorch_f64() {
    with_portable(|| run_eval(DType::F64));
}

fn run_train_bn(dtype: DType) {
    let (json, tensors) = fixture();
    let net = Ffb6d::new(&cfg(), &WeightSource::Formula, dtype, &Device::Cpu).unwrap();
    let inp = Ffb6dInputs::from_map(&tensors, "input.").unwrap();
    let t0 = std::time::Instant::now();
    let out = net.forward(&inp, true, true).unwrap();
    let loss = ffb6d_loss(
        &out,
        &tensors["target.labels"],
        &tensors["target.kp_targ_ofst"],
        &tensors["target.ctr_targ_ofst"],
    )
    .unwrap();
    let t1 = std::time::Instant::now();
    let grads = loss.all.backward().unwrap();
    println!(
        "train_bn {dtype:?}: forward + loss {:.2} s, backward {:.2} s",
        (t1 - t0).as_secs_f64(),
        t1.elapsed().as_secs_f64()
    );
    let f64run = dtype == DType::F64;
    let (prefix, tol_out, tol_loss, tol_grad) =
        if f64run { ("train_bn_f64", 1e-9, 1e-9, 1e-8) } else { ("train_bn", 2e-3, 1e-4, 0.10) };
    let mut failures = Vec::new();
    for (k, t) in outputs(&out) {
        let e = rel_err(&f64s(t), &f64s(&tensors[&format!("{prefix}.{k}")]));
        println!("{prefix}.{k}: max rel err {e:.3e} (tol {tol_out:e})");
        if e > tol_out {
            failures.push(format!("{prefix}.{k}: {e:.3e} > {tol_out:e}"));
        }
    }
    let ref_loss = f64s(&tensors[&format!("{prefix}.loss")]);
    let mine: Vec<f64> = [&loss.all, &loss.seg, &loss.kp, &loss.ctr]
        .iter()
        .map(|t| t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap())
        .collect();
    for (i, name) in ["loss_all", "loss_rgbd_seg", "loss_kp_of", "loss_ctr_of"].iter().enumerate() {
        let e = (mine[i] - ref_loss[i]).abs() / ref_loss[i].abs();
        println!("{prefix}.loss {name}: {} vs {} rel {e:.3e}", mine[i], ref_loss[i]);
        if e > tol_loss {
            failures.push(format!("{prefix}.loss {name}: {e:.3e} > {tol_loss:e}"));
        }
    }
    // the stored activations are f32 values: compare both runs at the f32 tolerance
    let tol_act = 2e-3;
    failures.extend(check_activations(
        "train_bn",
        &out,
        &json,
        &tensors,
        tol_act,
        if f64run { Some(1e-9) } else { None },
    ));
    // full gradients of the stored parameters
    let vars: HashMap<&str, &candle_core::Var> =
        net.named_vars().iter().map(|(n, v)| (n.as_str(), v)).collect();
    for key in tensors.keys().filter(|k| k.starts_with(&format!("{prefix}.grad."))) {
        let name = &key[prefix.len() + 6..];
        let g = grads.get(vars[name]).unwrap();
        let e = rel_err(&f64s(g), &f64s(&tensors[key]));
        // f32: PyTorch's own f32 gradients differ from f64 by up to 3.9 % (README)
        let tol = if f64run { tol_grad } else { 0.10 };
        println!("{key}: max rel err {e:.3e}");
        if e > tol {
            failures.push(format!("{key}: {e:.3e} > {tol:e}"));
        }
    }
    // L2 norm and sum of every parameter gradient (aliases: one tensor, summed uses)
    let gj = json["modes"]["train_bn"]["grads"].as_object().unwrap();
    let near_zero: Vec<&str> = json["modes"]["train_bn"]["grad_summary"]["near_zero_exact_grad"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    let mut alias = HashMap::new();
    for s in net.state_dict_spec() {
        if let Some(of) = &s.alias_of {
            alias.insert(s.name.clone(), of.clone());
        }
    }
    let mut worst = (0.0f64, String::new());
    for (name, info) in gj {
        let base = alias.get(name).cloned().unwrap_or(name.clone());
        let Some(v) = vars.get(base.as_str()) else {
            failures.push(format!("no parameter {name}"));
            continue;
        };
        let g = f64s(grads.get(v).unwrap());
        let l2 = g.iter().map(|x| x * x).sum::<f64>().sqrt();
        let (rl, key) = if f64run {
            (info["l2_float64_run"].as_f64().unwrap(), "f64")
        } else {
            (info["l2"].as_f64().unwrap(), "f32")
        };
        if near_zero.contains(&name.as_str()) {
            // exact gradient 0 (bias before a train-mode BN): only noise
            let scale = 1e-9
                * gj["cnn_up_stages.0.0.conv.2.bias"]["l2_float64_run"].as_f64().unwrap_or(1.0);
            if f64run && l2 > scale.max(1e-10) {
                failures.push(format!("grad {name}: {l2:e} should be ≈ 0"));
            }
            continue;
        }
        let e = (l2 - rl).abs() / rl;
        if e > worst.0 {
            worst = (e, name.clone());
        }
        if e > tol_grad {
            failures
                .push(format!("grad L2 ({key}) {name}: {l2} vs {rl}, rel {e:.3e} > {tol_grad:e}"));
        }
    }
    println!(
        "{prefix}: {} parameter gradient L2 norms, worst rel err {:.3e} ({})",
        gj.len(),
        worst.0,
        worst.1
    );
    assert!(failures.is_empty(), "parity failures:\n{}", failures.join("\n"));
}

// Ignored in CI: the float64 backward of the full network takes ≈ 3 min on 2 cores
// (forward 40 s, backward 184 s measured). Run it with
// `cargo test -p fusion-net --test ffb6d_parity train_bn_f64 -- --ignored --nocapture`.
#[test]
#[ignore]
fn train_bn_f64_matches_pytorch_f64() {
    run_train_bn(DType::F64);
}

// Ignored in CI for the same reason: the f32 backward takes ≈ 3 min on 2 cores
// (forward 29 s, backward 187 s measured); run with `-- --ignored`.
#[test]
#[ignore]
fn train_bn_f32_matches_pytorch_f32() {
    run_train_bn(DType::F32);
}

/// The portable path's train-mode outputs, loss and every parameter gradient (what a
/// CUDA device runs), in f64 against PyTorch's f64 run: ≈ 25 s on 2 cores (candle's
/// own f64 ops are faster here than the host kernels' backward), so it runs in CI.
#[test]
fn train_bn_f64_portable_path_matches_pytorch_f64() {
    with_portable(|| run_train_bn(DType::F64));
}

/// Weights written as an FFB6D-named safetensors state dict (with the alias and a
/// DataParallel `module.` prefix) load back bit-identically; a missing tensor gives an
/// error naming the file and the tensor.
#[test]
fn safetensors_state_dict_round_trip_and_missing_tensor_error() {
    let dev = Device::Cpu;
    let a = Ffb6d::new(&cfg(), &WeightSource::Formula, DType::F32, &dev).unwrap();
    let mut map: HashMap<String, Tensor> = HashMap::new();
    for (n, v) in a.named_vars() {
        map.insert(format!("module.{n}"), v.as_tensor().clone());
    }
    for s in a.state_dict_spec() {
        if let Some(of) = &s.alias_of {
            let t = map[&format!("module.{of}")].clone();
            map.insert(format!("module.{}", s.name), t);
        }
    }
    // running statistics are buffers: write the formula's values
    let vals = formula_state_dict(a.state_dict_spec());
    for (s, v) in a.state_dict_spec().iter().zip(vals) {
        if matches!(s.kind, ParamKind::RunningMean | ParamKind::RunningVar) {
            map.insert(
                format!("module.{}", s.name),
                Tensor::from_vec(v, s.shape.as_slice(), &dev).unwrap(),
            );
        }
    }
    let dir = std::env::temp_dir().join(format!("ffb6d-st-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("ffb6d.safetensors");
    candle_core::safetensors::save(&map, &path).unwrap();
    let b = Ffb6d::new(&cfg(), &WeightSource::Safetensors(path.clone()), DType::F64, &dev).unwrap();
    for ((na, va), (nb, vb)) in a.named_vars().iter().zip(b.named_vars()) {
        assert_eq!(na, nb);
        let d = va
            .as_tensor()
            .to_dtype(DType::F64)
            .unwrap()
            .sub(vb.as_tensor())
            .unwrap()
            .abs()
            .unwrap();
        assert_eq!(d.max_all().unwrap().to_scalar::<f64>().unwrap(), 0.0, "{na}");
    }
    map.remove("module.kp_ofst_layer.3.conv.bias");
    candle_core::safetensors::save(&map, &path).unwrap();
    let err = Ffb6d::new(&cfg(), &WeightSource::Safetensors(path.clone()), DType::F32, &dev)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("kp_ofst_layer.3.conv.bias") && err.contains("ffb6d.safetensors"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
