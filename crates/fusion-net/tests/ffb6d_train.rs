//! Training pipeline of `fusion_net::ffb6d`: presets, the weighted loss, BatchNorm
//! running statistics, checkpoints (exact resume, keep-last-k, best) at a micro config.

// Test helpers outside `#[test]` functions unwrap too.
#![allow(clippy::unwrap_used)]

use candle_core::{DType, Device};
use fusion_net::ffb6d::optim::CyclicLr;
use fusion_net::ffb6d::synthetic::random_sample;
use fusion_net::ffb6d::train::{
    BnMomentum, CheckpointDir, Ffb6dBatch, Ffb6dTrainConfig, Ffb6dTrainer, LrSchedule,
};
use fusion_net::ffb6d::{
    ffb6d_loss, ffb6d_loss_weighted, with_portable, Ffb6d, Ffb6dConfig, LossWeights, WeightSource,
};
use fusion_net::DksConfig;

/// A very small FFB6D (ResNet 1 block per stage at 1/8 width, RandLA 2/2/4/4).
fn micro() -> Ffb6dConfig {
    Ffb6dConfig {
        n_kps: 2,
        d_out: [2, 2, 4, 4],
        k_n: 4,
        width_div: 8,
        resnet_blocks: [1, 1, 1, 1],
        ..Ffb6dConfig::paper(3)
    }
}

const H: usize = 48;
const W: usize = 64;
const N: usize = 256;

fn batch(cfg: &Ffb6dConfig, seed: u64) -> Ffb6dBatch {
    let s: Vec<_> = (0..2).map(|i| random_sample(cfg, H, W, N, seed * 10 + i).unwrap()).collect();
    Ffb6dBatch::from_samples(&s, cfg).unwrap()
}

fn train_cfg() -> Ffb6dTrainConfig {
    Ffb6dTrainConfig {
        lr: LrSchedule::Cyclic(CyclicLr { base_lr: 1e-4, max_lr: 1e-2, step_size: 2 }),
        dks: Some(DksConfig { k: 25, ..DksConfig::default() }),
        seed: 7,
        ..Ffb6dTrainConfig::ffb6d(12)
    }
}

fn weights(tr: &Ffb6dTrainer) -> Vec<(String, Vec<f32>)> {
    tr.net()
        .state_tensors()
        .into_iter()
        .map(|(n, t)| (n, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect()
}

fn tmpdir(tag: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("ffb6d-train-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn presets_keep_paper_shapes_and_shrink_tiny() {
    let dev = Device::Cpu;
    let paper =
        Ffb6d::new(&Ffb6dConfig::paper(22), &WeightSource::Zeros, DType::F32, &dev).unwrap();
    assert_eq!(paper.n_params(), 33_852_972, "paper parameter count");
    assert_eq!(paper.state_dict_spec().len(), 684);
    let tiny = Ffb6d::new(&Ffb6dConfig::tiny(22), &WeightSource::Zeros, DType::F32, &dev).unwrap();
    assert!(tiny.n_params() < paper.n_params() / 20, "tiny has {} parameters", tiny.n_params());
    assert_eq!(Ffb6dConfig::tiny(22).feature_dim(), 32);
    assert_eq!(Ffb6dConfig::paper(22).feature_dim(), 128);
    let json = serde_json::to_string(&Ffb6dConfig::tiny(5)).unwrap();
    let back: Ffb6dConfig = serde_json::from_str(&json).unwrap();
    assert_eq!(back, Ffb6dConfig::tiny(5));
    // Configs written before the width fields existed read as FFB6D's widths.
    let old = r#"{"n_classes":22,"n_kps":8,"d_out":[32,64,128,256],"in_c":9,"k_n":16,"mode":"Ffb6dCompatible"}"#;
    assert_eq!(serde_json::from_str::<Ffb6dConfig>(old).unwrap(), Ffb6dConfig::paper(22));
    assert!(Ffb6dConfig::preset("huge", 3).is_err());
    let bad = Ffb6dConfig { width_div: 3, ..Ffb6dConfig::paper(3) };
    assert!(Ffb6d::new(&bad, &WeightSource::Zeros, DType::F32, &dev).is_err());
}

#[test]
fn weighted_loss_reduces_to_ffb6d_loss_and_counts_dks_weights() {
    let cfg = micro();
    let b = batch(&cfg, 1);
    let net =
        Ffb6d::new(&cfg, &WeightSource::Random { seed: 1 }, DType::F64, &Device::Cpu).unwrap();
    let out = net.forward(&b.inputs, true, false).unwrap();
    let want = ffb6d_loss(&out, &b.labels, &b.kp_targ_ofst, &b.ctr_targ_ofst).unwrap();
    let got = ffb6d_loss_weighted(
        &out,
        &b.labels,
        &b.kp_targ_ofst,
        &b.ctr_targ_ofst,
        None,
        &LossWeights::ffb6d_code(),
    )
    .unwrap();
    let s = |t: &candle_core::Tensor| t.to_scalar::<f64>().unwrap();
    // Same maths; FFB6D's denominator is rounded to float32, ours stays f64.
    assert!(
        (s(&got.all) - s(&want.all)).abs() <= 1e-6 * s(&want.all).abs(),
        "{} vs {}",
        s(&got.all),
        s(&want.all)
    );
    // Doubling every weight of the foreground leaves the offset losses almost unchanged
    // (w/(Σw + 1e-3) normalisation) but zero weights give zero offset loss.
    let fg = b.labels.to_dtype(DType::F64).unwrap().gt(0.5).unwrap().to_dtype(DType::F64).unwrap();
    let two = (&fg * 2.0).unwrap();
    let l2 = ffb6d_loss_weighted(
        &out,
        &b.labels,
        &b.kp_targ_ofst,
        &b.ctr_targ_ofst,
        Some(&two),
        &LossWeights::paper(),
    )
    .unwrap();
    assert!((s(&l2.kp) - s(&want.kp)).abs() < 1e-4 * s(&want.kp));
    let zero = fg.zeros_like().unwrap();
    let l0 = ffb6d_loss_weighted(
        &out,
        &b.labels,
        &b.kp_targ_ofst,
        &b.ctr_targ_ofst,
        Some(&zero),
        &LossWeights::paper(),
    )
    .unwrap();
    assert_eq!(s(&l0.kp), 0.0);
    assert!((s(&l0.all) - s(&l0.seg)).abs() < 1e-15, "paper weights: seg counts once");
}

#[test]
fn train_mode_updates_running_statistics_with_the_momentum() {
    let cfg = micro();
    let b = batch(&cfg, 2);
    let net =
        Ffb6d::new(&cfg, &WeightSource::Random { seed: 3 }, DType::F64, &Device::Cpu).unwrap();
    let read = |net: &Ffb6d| -> Vec<f64> {
        net.named_buffers()
            .iter()
            .find(|(n, _)| n == "cnn_pre_stages.1.running_mean")
            .unwrap()
            .1
            .as_tensor()
            .to_vec1::<f64>()
            .unwrap()
    };
    assert!(read(&net).iter().all(|&v| v == 0.0));
    net.set_bn_momentum(0.0);
    net.forward(&b.inputs, true, false).unwrap();
    assert!(read(&net).iter().all(|&v| v == 0.0), "momentum 0 freezes the statistics");
    net.set_bn_momentum(1.0);
    net.forward(&b.inputs, true, false).unwrap();
    let m1 = read(&net);
    net.set_bn_momentum(0.5);
    net.forward(&b.inputs, true, false).unwrap();
    let m2 = read(&net);
    // Same batch, same weights → same batch mean: 0.5·m1 + 0.5·m1 = m1.
    assert!(m1.iter().any(|&v| v.abs() > 1e-6));
    for (a, b) in m1.iter().zip(&m2) {
        assert!((a - b).abs() <= 1e-12 * a.abs().max(1.0), "{a} vs {b}");
    }
    // Eval forward does not touch them.
    net.forward(&b.inputs, false, false).unwrap();
    assert_eq!(read(&net), m2);
}

/// N steps straight vs N/2, checkpoint, drop everything, load, N/2 more: bit-identical
/// weights, Adam moments, step and RNG.
#[test]
fn resume_from_checkpoint_is_bit_identical() {
    let cfg = micro();
    let dev = Device::Cpu;
    let batches: Vec<Ffb6dBatch> = (0..4).map(|i| batch(&cfg, 100 + i)).collect();
    let fresh = || {
        let net = Ffb6d::new(&cfg, &WeightSource::Random { seed: 11 }, DType::F32, &dev).unwrap();
        Ffb6dTrainer::new(net, train_cfg()).unwrap()
    };
    let mut a = fresh();
    let mut losses = Vec::new();
    for b in &batches {
        losses.push(a.step(b).unwrap().all);
    }
    assert!(losses.iter().all(|l| l.is_finite()));
    let dir = tmpdir("resume");
    let path = dir.join("half.safetensors");
    {
        let mut b = fresh();
        for bt in &batches[..2] {
            b.step(bt).unwrap();
        }
        let _: u64 = rand::Rng::random(b.rng()); // the RNG state travels too
        b.save(&path, serde_json::json!({"cursor": 2})).unwrap();
    }
    let (mut c, extra) = Ffb6dTrainer::load(&path, &dev).unwrap();
    assert_eq!(extra["cursor"], 2);
    assert_eq!(c.step_count(), 2);
    assert_eq!(c.config(), &train_cfg());
    for bt in &batches[2..] {
        c.step(bt).unwrap();
    }
    assert_eq!(c.step_count(), 4);
    let (wa, wc) = (weights(&a), weights(&c));
    assert_eq!(wa.len(), wc.len());
    let mut changed = 0;
    let init = weights(&fresh());
    for ((na, va), (nc, vc)) in wa.iter().zip(&wc) {
        assert_eq!(na, nc);
        assert!(va == vc, "{na} differs after resume");
        if init.iter().any(|(n, v)| n == na && v != va) {
            changed += 1;
        }
    }
    assert!(changed > wa.len() / 2, "training changed only {changed} of {} tensors", wa.len());
    let (ma, ta) = a.optimizer().state();
    let (mc, tc) = c.optimizer().state();
    assert_eq!(ta, tc);
    for ((n, x), (_, y)) in ma.iter().zip(&mc) {
        let (x, y) = (
            x.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            y.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        assert!(x == y, "Adam {n} differs");
    }
    let _: u64 = rand::Rng::random(a.rng());
    assert_eq!(rand::Rng::random::<u64>(a.rng()), rand::Rng::random::<u64>(c.rng()));
    // Evaluation uses the running statistics and leaves the trainer unchanged.
    let e1 = c.evaluate(&batches[0]).unwrap();
    let e2 = c.evaluate(&batches[0]).unwrap();
    assert_eq!(e1, e2);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn checkpoint_dir_keeps_last_k_and_best_and_rejects_bad_files() {
    let cfg = micro();
    let dev = Device::Cpu;
    let net = Ffb6d::new(&cfg, &WeightSource::Random { seed: 5 }, DType::F32, &dev).unwrap();
    let tcfg = Ffb6dTrainConfig {
        lr: LrSchedule::Constant(1e-3),
        dks: None,
        bn_momentum: BnMomentum::Constant(0.1),
        ..Ffb6dTrainConfig::ffb6d(10)
    };
    let mut tr = Ffb6dTrainer::new(net, tcfg).unwrap();
    let b = batch(&cfg, 9);
    let dir = tmpdir("ckdir");
    let cd = CheckpointDir::new(&dir, 2).unwrap();
    let vals = [5.0, 3.0, 4.0, 2.5];
    let mut bests = Vec::new();
    for v in vals {
        let s = tr.step(&b).unwrap();
        assert_eq!(s.lr, 1e-3);
        assert_eq!(s.n_selected, 0);
        bests.push(cd.save(&tr, Some(v), serde_json::Value::Null).unwrap());
    }
    assert_eq!(bests, vec![true, true, false, true]);
    let steps: Vec<u64> = cd.list().unwrap().into_iter().map(|(s, _)| s).collect();
    assert_eq!(steps, vec![3, 4]);
    assert_eq!(cd.best_loss(), Some(2.5));
    let best = Ffb6dTrainer::read_meta(&dir.join("best.safetensors")).unwrap();
    assert_eq!(best.step, 4);
    assert_eq!(cd.latest().unwrap().unwrap(), cd.path_of(4));
    // Corrupt and foreign files give errors naming the file.
    let junk = dir.join("junk.safetensors");
    std::fs::write(&junk, b"not a checkpoint").unwrap();
    let err = Ffb6dTrainer::load(&junk, &dev).unwrap_err().to_string();
    assert!(err.contains("junk.safetensors"), "{err}");
    let missing = Ffb6dTrainer::load(&dir.join("nope.safetensors"), &dev).unwrap_err().to_string();
    assert!(missing.contains("nope.safetensors"), "{missing}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn batches_reject_mismatched_samples() {
    let cfg = micro();
    let a = random_sample(&cfg, H, W, N, 1).unwrap();
    let mut b = random_sample(&cfg, H, W, N, 2).unwrap();
    b.labels.pop();
    let err = Ffb6dBatch::from_samples(&[a.clone(), b], &cfg).unwrap_err().to_string();
    assert!(err.contains("labels"), "{err}");
    let mut c = a.clone();
    c.labels[0] = 7;
    assert!(Ffb6dBatch::from_samples(&[c], &cfg).is_err());
    assert!(Ffb6dBatch::from_samples(&[], &cfg).is_err());
    let mut d = a;
    d.cld_nei_idx[0][0] = N as u32; // out of range
    assert!(Ffb6dBatch::from_samples(&[d], &cfg).is_err());
    assert!(random_sample(&cfg, 47, W, N, 0).is_err());
}

/// FBP inside the network: the heads on a subset of the points give those points the
/// offsets of the full forward (the heads are per point in eval mode) and the others 0;
/// `Predicted` runs them exactly on the points segmented as foreground.
#[test]
fn foreground_heads_match_the_full_forward_on_their_points() {
    use fusion_net::ffb6d::HeadPoints;
    let cfg = micro();
    let net =
        Ffb6d::new(&cfg, &WeightSource::Random { seed: 5 }, DType::F64, &Device::Cpu).unwrap();
    let b = batch(&cfg, 3);
    let full = net.forward(&b.inputs, false, false).unwrap();
    let to3 = |t: &candle_core::Tensor| t.to_vec3::<f64>().unwrap();
    let to4 = |t: &candle_core::Tensor| t.to_vec3::<f64>().unwrap(); // [B, K, N·3] view below
    let given: Vec<Vec<u32>> = vec![(0..N as u32).step_by(3).collect(), vec![5, 17, 200]];
    let sub = net.forward_with(&b.inputs, false, false, &HeadPoints::Given(given.clone())).unwrap();
    assert_eq!(to3(&full.pred_rgbd_segs), to3(&sub.pred_rgbd_segs), "segmentation unchanged");
    // kp: [B, K, N, 3], ctr: [B, 1, N, 3].
    for (name, f, s) in [
        ("kp", &full.pred_kp_ofs, &sub.pred_kp_ofs),
        ("ctr", &full.pred_ctr_ofs, &sub.pred_ctr_ofs),
    ] {
        let (bs, k, n, _) = f.dims4().unwrap();
        let f = to4(&f.reshape((bs, k, n * 3)).unwrap());
        let s = to4(&s.reshape((bs, k, n * 3)).unwrap());
        for bi in 0..bs {
            for ki in 0..k {
                for p in 0..n {
                    let on = given[bi].contains(&(p as u32));
                    for d in 0..3 {
                        let (a, c) = (f[bi][ki][p * 3 + d], s[bi][ki][p * 3 + d]);
                        if on {
                            assert!(
                                (a - c).abs() <= 1e-12 * a.abs().max(1.0),
                                "{name} {bi} {ki} {p}: {a} vs {c}"
                            );
                        } else {
                            assert_eq!(c, 0.0, "{name} off-subset point {p} must be 0");
                        }
                    }
                }
            }
        }
    }
    // Predicted = the points whose argmax class is not background.
    let pred = net.forward_with(&b.inputs, false, false, &HeadPoints::Predicted).unwrap();
    let labels = full.pred_rgbd_segs.argmax(1).unwrap().to_vec2::<u32>().unwrap();
    let fg: Vec<Vec<u32>> =
        labels.iter().map(|l| (0..N as u32).filter(|&i| l[i as usize] != 0).collect()).collect();
    let again = net.forward_with(&b.inputs, false, false, &HeadPoints::Given(fg)).unwrap();
    assert_eq!(
        to4(&pred.pred_kp_ofs.flatten_from(2).unwrap()),
        to4(&again.pred_kp_ofs.flatten_from(2).unwrap())
    );
    // Train mode needs every point (BatchNorm batch statistics).
    assert!(net.forward_with(&b.inputs, true, false, &HeadPoints::Predicted).is_err());
    assert!(net
        .forward_with(&b.inputs, false, false, &HeadPoints::Given(vec![vec![N as u32]; 2]))
        .is_err());
}

/// The portable path (candle's own ops, what a CUDA device runs), taken on the CPU in
/// f64, trains like the host kernels: the same losses step by step and the same
/// parameters, running statistics and Adam moments after three steps (DKS, BatchNorm
/// in train mode, the cyclic learning rate), and the same eval-mode forward.
#[test]
fn portable_path_trains_like_the_host_kernels() {
    let cfg = micro();
    let dev = Device::Cpu;
    let batches: Vec<Ffb6dBatch> = (0..3).map(|i| batch(&cfg, 200 + i)).collect();
    let fresh = || {
        let net = Ffb6d::new(&cfg, &WeightSource::Random { seed: 5 }, DType::F64, &dev).unwrap();
        Ffb6dTrainer::new(net, train_cfg()).unwrap()
    };
    let run = |tr: &mut Ffb6dTrainer| -> Vec<(f64, usize)> {
        batches
            .iter()
            .map(|b| {
                let s = tr.step(b).unwrap();
                (s.all, s.n_selected)
            })
            .collect()
    };
    let (mut host, mut port) = (fresh(), fresh());
    let lh = run(&mut host);
    let lp = with_portable(|| run(&mut port));
    for (i, ((a, na), (b, nb))) in lh.iter().zip(&lp).enumerate() {
        assert_eq!(na, nb, "step {i}: DKS selected {na} vs {nb} points");
        assert!((a - b).abs() <= 1e-9 * a.abs(), "step {i}: loss {a} vs {b}");
    }
    let f64s = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f64>().unwrap();
    let close = |what: &str, x: &[f64], y: &[f64]| {
        let scale = x.iter().fold(1e-12f64, |m, v| m.max(v.abs()));
        let d = x.iter().zip(y).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(d <= 1e-8 * scale, "{what}: max difference {d:e} (scale {scale:e})");
    };
    // Running statistics follow the batches alone: equal to rounding. Parameters and
    // moments went through Adam, which scales even rounding noise of a near-zero
    // gradient up to a step of size lr: equal to 1e-7 absolute (lr ≤ 1e-2).
    for ((n, a), (_, b)) in host.net().state_tensors().iter().zip(port.net().state_tensors()) {
        if n.contains("running") {
            close(n, &f64s(a), &f64s(&b));
        } else {
            let d = f64s(a).iter().zip(f64s(&b)).fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
            assert!(d <= 1e-7, "{n}: parameters differ by {d:e} after 3 steps");
        }
    }
    let ((_, th), (_, tp)) = (host.optimizer().state(), port.optimizer().state());
    assert_eq!(th, tp);
    // gradients of one train-mode forward, and one Adam update from equal states
    let grads_of = |net: &Ffb6d| {
        let b = &batches[1];
        let out = net.forward(&b.inputs, true, false).unwrap();
        let l = ffb6d_loss(&out, &b.labels, &b.kp_targ_ofst, &b.ctr_targ_ofst).unwrap();
        l.all.backward().unwrap()
    };
    let net = Ffb6d::new(&cfg, &WeightSource::Random { seed: 9 }, DType::F64, &dev).unwrap();
    let (gh, gp) = (grads_of(&net), with_portable(|| grads_of(&net)));
    let scale = net
        .named_vars()
        .iter()
        .filter_map(|(_, v)| gh.get(v))
        .fold(0.0f64, |m, g| f64s(g).iter().fold(m, |m, v| m.max(v.abs())));
    let mut n_grads = 0;
    for (n, v) in net.named_vars() {
        let (Some(a), Some(b)) = (gh.get(v), gp.get(v)) else { continue };
        let d = f64s(a).iter().zip(f64s(b)).fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
        assert!(
            d <= 1e-10 * scale,
            "gradient of {n}: differs by {d:e} (largest gradient {scale:e})"
        );
        n_grads += 1;
    }
    assert_eq!(n_grads, net.named_vars().len(), "every parameter gets a gradient on both paths");
    let init = net.state_tensors();
    // two Adam updates from equal nets and gradients, host kernels vs portable
    let adam = |portable: bool| {
        let net = Ffb6d::new(&cfg, &WeightSource::Random { seed: 9 }, DType::F64, &dev).unwrap();
        let g = grads_of(&net);
        let mut opt = fusion_net::ffb6d::optim::Adam::new(
            net.named_vars().to_vec(),
            fusion_net::ffb6d::optim::AdamConfig { weight_decay: 1e-3, ..Default::default() },
        )
        .unwrap();
        let mut steps = || {
            opt.step(&g, 1e-3).unwrap();
            opt.step(&g, 1e-3).unwrap();
        };
        if portable {
            with_portable(steps)
        } else {
            steps()
        }
        (net.state_tensors(), opt.state().0)
    };
    let ((wh, mh), (wp, mp)) = (adam(false), adam(true));
    let moved = wh.iter().zip(&init).filter(|((_, a), (_, b))| f64s(a) != f64s(b)).count();
    assert!(moved > wh.len() / 2, "Adam moved only {moved} of {} tensors", wh.len());
    for ((n, a), (_, b)) in wh.iter().zip(&wp).chain(mh.iter().zip(&mp)) {
        close(n, &f64s(a), &f64s(b));
    }
    let (eh, ep) = (
        host.evaluate(&batches[0]).unwrap(),
        with_portable(|| port.evaluate(&batches[0]).unwrap()),
    );
    assert!((eh.all - ep.all).abs() <= 1e-9 * eh.all.abs(), "eval loss {} vs {}", eh.all, ep.all);
}

/// Data-parallel steps (two ranks as threads): with the same batch on both ranks the
/// run equals a single-process run bit for bit (the average of two equal gradients is
/// exact); with different batches the ranks stay identical to each other and differ
/// from either rank alone.
#[test]
fn data_parallel_ranks_average_gradients_and_stay_in_step() {
    use fusion_net::ffb6d::dist::Collective;
    let cfg = micro();
    let dev = Device::Cpu;
    let batches: Vec<Ffb6dBatch> = (0..4).map(|i| batch(&cfg, 300 + i)).collect();
    let fresh = || {
        let net = Ffb6d::new(&cfg, &WeightSource::Random { seed: 3 }, DType::F32, &dev).unwrap();
        Ffb6dTrainer::new(net, train_cfg()).unwrap()
    };
    let single = Collective::single();
    assert_eq!((single.rank(), single.world_size()), (0, 1));
    let alone = |ids: &[usize]| {
        let mut t = fresh();
        for &i in ids {
            t.step(&batches[i]).unwrap();
        }
        weights(&t)
    };
    // rank r steps on batches[pick(r, step)]
    let parallel = |pick: fn(usize, usize) -> usize| {
        let group = Collective::threads(2);
        std::thread::scope(|s| {
            let hs: Vec<_> = group
                .into_iter()
                .map(|g| {
                    let batches = &batches;
                    s.spawn(move || {
                        let mut t = fresh();
                        let mut losses = Vec::new();
                        for step in 0..2 {
                            losses.push(
                                t.step_synced(&batches[pick(g.rank(), step)], &g).unwrap().all,
                            );
                        }
                        (weights(&t), losses)
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect::<Vec<_>>()
        })
    };
    let same = parallel(|_, step| step);
    let reference = alone(&[0, 1]);
    for (w, _) in &same {
        assert!(*w == reference, "equal batches on both ranks must equal one process");
    }
    let diff = parallel(|rank, step| 2 * step + rank);
    assert!(diff[0].0 == diff[1].0, "ranks drifted apart");
    assert_eq!(diff[0].1, diff[1].1, "both ranks report the mean loss");
    assert!(diff[0].0 != alone(&[0, 2]) && diff[0].0 != alone(&[1, 3]));
}
