//! End-to-end tests of the public API on small toy scenes (48×64 images, 256 points, k = 8).

use std::path::PathBuf;

use fusion_net::compact::{Model, NetConfig, Sample, TrainConfig, Trainer};
use fusion_net::synthetic::compact_scene as scene;
use fusion_net::{DksConfig, NetError};

const H: usize = 48;
const W: usize = 64;
const N: usize = 256;

fn small_cfg() -> NetConfig {
    NetConfig { knn_k: 8, ..NetConfig::tiny(3) }
}

fn batch(cfg: &NetConfig, seeds: &[u64]) -> Vec<Sample> {
    seeds.iter().map(|&s| scene(cfg, H, W, N, s).expect("toy scene")).collect()
}

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fusion-net-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).expect("temporary directory");
    d
}

#[test]
fn outputs_have_the_documented_shapes() {
    let cfg = small_cfg();
    let model = Model::new(cfg.clone(), 1).unwrap();
    let samples = batch(&cfg, &[1, 2]);
    let preds = model.predict(&samples).unwrap();
    assert_eq!(preds.len(), 2);
    for p in &preds {
        assert_eq!(p.labels.len(), N);
        assert_eq!(p.fg_prob.len(), N);
        assert_eq!(p.ctr_of.len(), N);
        assert_eq!(p.kp_of.len(), N * cfg.n_kps);
        assert_eq!(p.feature.len(), N * cfg.feat_dim);
        assert!(p.labels.iter().all(|&l| (l as usize) < cfg.n_classes));
        assert!(p.fg_prob.iter().all(|&x| (0.0..=1.0).contains(&x)));
        assert!(p.feature.iter().all(|x| x.is_finite() && *x >= 0.0)); // after ReLU
    }
    // Samples are independent in eval mode: predicting one alone gives the same result.
    let alone = model.predict(&samples[1..]).unwrap();
    let max_diff = alone[0]
        .feature
        .iter()
        .zip(&preds[1].feature)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(max_diff < 1e-4, "{max_diff}");
    assert!(model.predict(&[]).unwrap().is_empty());
    // A decoder reaching stride 2 and a two-stage network give the same output shapes.
    for c in [
        NetConfig { dec_level: 0, ..cfg.clone() },
        NetConfig {
            img_channels: vec![8, 8],
            point_channels: vec![16, 16],
            dec_level: 0,
            ..cfg.clone()
        },
    ] {
        let p = Model::new(c.clone(), 1).unwrap().predict(&samples).unwrap();
        assert_eq!(p[0].kp_of.len(), N * c.n_kps);
        assert_eq!(p[1].feature.len(), N * c.feat_dim);
    }
    // Inference ignores (and does not need) targets.
    let mut bare = samples[0].clone();
    bare.labels.clear();
    bare.ctr_of.clear();
    bare.kp_of.clear();
    assert_eq!(model.predict(&[bare]).unwrap(), model.predict(&samples[..1]).unwrap());
}

#[test]
fn validate_rejects_bad_samples() {
    let cfg = small_cfg();
    let good = scene(&cfg, H, W, N, 3).unwrap();
    good.validate(&cfg, true).unwrap();
    type Mutation = Box<dyn Fn(&mut Sample)>;
    let bad: Vec<(&str, Mutation)> = vec![
        ("rgb length", Box::new(|s| s.rgb.pop().map(drop).unwrap_or(()))),
        ("points length", Box::new(|s| s.points.push(0.0))),
        ("pix out of range", Box::new(|s| s.pix[5] = (H * W) as u32)),
        ("pix length", Box::new(|s| s.pix.truncate(10))),
        ("knn out of range", Box::new(|s| s.knn[17] = N as u32)),
        ("knn length", Box::new(|s| s.knn.truncate(N * 4))),
        ("NaN point", Box::new(|s| s.points[40] = f32::NAN)),
        ("inf rgb", Box::new(|s| s.rgb[3] = f32::INFINITY)),
        ("label range", Box::new(|s| s.labels[0] = 3)),
        ("labels length", Box::new(|s| s.labels.truncate(3))),
        ("ctr length", Box::new(|s| s.ctr_of.push(0.0))),
        ("kp length", Box::new(|s| s.kp_of.truncate(N * 3))),
        ("NaN kp", Box::new(|s| s.kp_of[7] = f32::NAN)),
        ("empty image", Box::new(|s| s.height = 0)),
    ];
    for (what, f) in &bad {
        let mut s = good.clone();
        f(&mut s);
        let err = s.validate(&cfg, true);
        assert!(matches!(err, Err(NetError::Sample { .. })), "{what}: {err:?}");
    }
    // Without targets, empty target arrays are fine but a bad index is not.
    let mut s = good.clone();
    s.labels.clear();
    s.kp_of.clear();
    s.ctr_of.clear();
    assert!(s.validate(&cfg, false).is_ok());
    assert!(s.validate(&cfg, true).is_err());
    s.knn[0] = 9999;
    assert!(s.validate(&cfg, false).is_err());

    // Batches: the failing sample is named, and mixed sizes are rejected.
    let model = Model::new(cfg.clone(), 0).unwrap();
    let mut second = good.clone();
    second.pix[0] = u32::MAX;
    match model.predict(&[good.clone(), second]) {
        Err(NetError::Sample { index: 1, reason }) => {
            assert!(reason.contains("pix[0]"), "{reason}")
        }
        other => panic!("{other:?}"),
    }
    let other = scene(&cfg, H, W, N - 1, 4).unwrap();
    assert!(matches!(model.predict(&[good, other]), Err(NetError::Batch(_))));
}

#[test]
fn same_seed_gives_identical_weights_and_predictions() {
    let cfg = small_cfg();
    let dir = tmp_dir("seed");
    let (a, b, c) = (
        Model::new(cfg.clone(), 42).unwrap(),
        Model::new(cfg.clone(), 42).unwrap(),
        Model::new(cfg.clone(), 43).unwrap(),
    );
    for (m, f) in [(&a, "a"), (&b, "b"), (&c, "c")] {
        m.save(&dir.join(f)).unwrap();
    }
    let bytes = |f: &str| std::fs::read(dir.join(f)).unwrap();
    assert_eq!(bytes("a"), bytes("b"));
    assert_ne!(bytes("a"), bytes("c"));
    let s = batch(&cfg, &[5]);
    let (pa, pb, pc) = (a.predict(&s).unwrap(), b.predict(&s).unwrap(), c.predict(&s).unwrap());
    assert_eq!(pa, pb);
    assert_ne!(pa[0].feature, pc[0].feature);
    assert_eq!(a.n_params(), c.n_params());
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn save_load_roundtrip_keeps_weights_and_bn_statistics() {
    let cfg = small_cfg();
    let samples = batch(&cfg, &[1, 2]);
    let mut tr = Trainer::new(Model::new(cfg.clone(), 9).unwrap(), TrainConfig::default()).unwrap();
    for _ in 0..3 {
        tr.step(&samples).unwrap();
    }
    let model = tr.into_model();
    let dir = tmp_dir("roundtrip");
    let path = dir.join("net.safetensors");
    model.save(&path).unwrap();
    // The atomic write leaves no temporary file behind.
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
    let loaded = Model::load(&path).unwrap();
    assert_eq!(loaded.config(), model.config());
    let (p1, p2) = (model.predict(&samples).unwrap(), loaded.predict(&samples).unwrap());
    assert_eq!(p1, p2);
    // Training changed the weights/statistics, so the fresh model differs.
    let fresh = Model::new(cfg, 9).unwrap().predict(&samples).unwrap();
    assert_ne!(fresh[0].feature, p1[0].feature);
    std::fs::remove_dir_all(dir).unwrap();
}

/// A run stopped after step 2 and resumed from its checkpoint and optimiser state
/// ends bit-identical to one that ran 4 steps straight; without the optimiser state
/// (fresh AdamW moments) it does not.
#[test]
fn resuming_with_the_optimiser_state_continues_exactly() {
    let cfg = small_cfg();
    let samples = batch(&cfg, &[4, 5]);
    let tc = TrainConfig::default();
    let mut straight = Trainer::new(Model::new(cfg.clone(), 3).unwrap(), tc.clone()).unwrap();
    for _ in 0..4 {
        straight.step(&samples).unwrap();
    }
    let dir = tmp_dir("resume-exact");
    let mut first = Trainer::new(Model::new(cfg.clone(), 3).unwrap(), tc.clone()).unwrap();
    for _ in 0..2 {
        first.step(&samples).unwrap();
    }
    first.model().save(&dir.join("model.safetensors")).unwrap();
    first.save_optimizer(&dir.join("optimizer.safetensors")).unwrap();
    let resume = |with_state: bool| {
        let m = Model::load(&dir.join("model.safetensors")).unwrap();
        let mut t = Trainer::new(m, tc.clone()).unwrap();
        if with_state {
            assert_eq!(t.load_optimizer(&dir.join("optimizer.safetensors")).unwrap(), 2);
            assert_eq!(t.steps(), 2);
        }
        for _ in 0..2 {
            t.step(&samples).unwrap();
        }
        t.into_model().predict(&samples).unwrap()
    };
    let want = straight.into_model().predict(&samples).unwrap();
    assert_eq!(resume(true), want);
    assert_ne!(resume(false)[0].feature, want[0].feature);

    // A model's checkpoint is not an optimiser state; another network's state does not fit.
    let mut t = Trainer::new(Model::new(cfg.clone(), 3).unwrap(), tc.clone()).unwrap();
    let e = t.load_optimizer(&dir.join("model.safetensors")).unwrap_err().to_string();
    assert!(e.contains("model.safetensors") && e.contains("not an optimiser"), "{e}");
    let other = NetConfig { feat_dim: cfg.feat_dim * 2, ..cfg.clone() };
    let mut t = Trainer::new(Model::new(other, 3).unwrap(), tc).unwrap();
    let e = t.load_optimizer(&dir.join("optimizer.safetensors")).unwrap_err().to_string();
    assert!(e.contains("optimizer.safetensors"), "{e}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn bad_checkpoints_give_errors_naming_the_file() {
    let dir = tmp_dir("badckpt");
    let missing = dir.join("missing.safetensors");
    let err = Model::load(&missing).unwrap_err();
    assert!(matches!(err, NetError::Io { .. }));
    assert!(err.to_string().contains("missing.safetensors"), "{err}");

    let good = dir.join("good.safetensors");
    Model::new(small_cfg(), 1).unwrap().save(&good).unwrap();
    let bytes = std::fs::read(&good).unwrap();

    let truncated = dir.join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let err = Model::load(&truncated).unwrap_err();
    assert!(matches!(err, NetError::Checkpoint { .. }), "{err:?}");
    assert!(err.to_string().contains("truncated.safetensors"), "{err}");

    let garbage = dir.join("garbage.safetensors");
    std::fs::write(&garbage, b"definitely not a checkpoint").unwrap();
    let err = Model::load(&garbage).unwrap_err();
    assert!(err.to_string().contains("garbage.safetensors"), "{err}");

    // Same tensors, but the metadata claims 4 classes: the segmentation head mismatches.
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut meta = meta.metadata().clone().unwrap();
    let cfg4 = NetConfig { knn_k: 8, ..NetConfig::tiny(4) };
    let header = serde_json::json!({ "format": "dkspose-fusion-net/1", "net_config": cfg4 });
    meta.insert("fusion_net".into(), header.to_string());
    let tensors: Vec<(String, safetensors::tensor::TensorView)> =
        st.tensors().into_iter().collect();
    let wrong = dir.join("wrong-config.safetensors");
    std::fs::write(&wrong, safetensors::serialize(tensors, Some(meta)).unwrap()).unwrap();
    let msg = Model::load(&wrong).unwrap_err().to_string();
    assert!(msg.contains("wrong-config.safetensors") && msg.contains("head_seg.out"), "{msg}");

    // No metadata at all (e.g. a plain VarMap::save file).
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let bare = dir.join("bare.safetensors");
    std::fs::write(&bare, safetensors::serialize(st.tensors(), None).unwrap()).unwrap();
    let msg = Model::load(&bare).unwrap_err().to_string();
    assert!(msg.contains("bare.safetensors") && msg.contains("metadata"), "{msg}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn training_on_a_fixed_toy_problem_reduces_the_loss() {
    let cfg = small_cfg();
    let samples = batch(&cfg, &[11, 12]);
    let tc = TrainConfig { lr: 3e-3, ..TrainConfig::default() };
    let mut tr = Trainer::new(Model::new(cfg, 5).unwrap(), tc).unwrap();
    let losses: Vec<_> = (0..60).map(|_| tr.step(&samples).unwrap()).collect();
    let first = losses[0];
    let last_avg = losses[55..].iter().map(|l| l.total).sum::<f32>() / 5.0;
    eprintln!("first {first:?}\nlast {:?}", losses[59]);
    assert!(first.total.is_finite() && first.total > 0.0);
    assert!(last_avg < 0.5 * first.total, "loss {} → {last_avg}", first.total);
    let l = losses[59];
    assert!(l.kp < first.kp && l.ctr < first.ctr && l.seg < first.seg, "{first:?} → {l:?}");
    assert!((l.total - (3.0 * l.kp + l.ctr + l.seg)).abs() < 1e-4);
    assert_eq!(l.n_selected, 0);
    assert_eq!(tr.steps(), 60);
    // Eval mode (BatchNorm running statistics) has learnt the segmentation too.
    let preds = tr.model().predict(&samples).unwrap();
    for (p, s) in preds.iter().zip(&samples) {
        let right = p.labels.iter().zip(&s.labels).filter(|(a, b)| a == b).count();
        assert!(right as f32 > 0.9 * N as f32, "eval accuracy {right}/{N}");
    }
}

#[test]
fn dks_training_selects_foreground_points() {
    let cfg = small_cfg();
    let samples = batch(&cfg, &[21, 22]);
    let dks = DksConfig { k: 10, ..DksConfig::default() };
    let tc = TrainConfig { dks: Some(dks), ..TrainConfig::default() };
    let mut tr = Trainer::new(Model::new(cfg.clone(), 5).unwrap(), tc).unwrap();
    let l = tr.step(&samples).unwrap();
    assert!(l.n_selected > 0 && l.n_selected <= 2 * dks.k, "{l:?}");
    assert!(l.total.is_finite());
    // The same selection through the public helper on the model's own features.
    let p = tr.model().predict(&samples[..1]).unwrap();
    let w =
        fusion_net::dks_weights(&p[0].feature, &samples[0].labels, N, cfg.feat_dim, &dks).unwrap();
    assert!(!w.selected.is_empty() && w.selected.len() <= dks.k);
    for (i, (&wi, &li)) in w.weights.iter().zip(&samples[0].labels).enumerate() {
        let want = if li == 0 {
            0.0
        } else if w.selected.contains(&i) {
            2.0
        } else {
            1.0
        };
        assert_eq!(wi, want, "point {i}");
    }
}

/// 120×160 gives 15×20 maps at stride 8, the shape of candle's stride-2 backward bug.
#[test]
fn full_120x160_image_runs_forward_and_backward() {
    let cfg = NetConfig { knn_k: 8, ..NetConfig::tiny(2) };
    let samples: Vec<Sample> =
        [1u64, 2].iter().map(|&s| scene(&cfg, 120, 160, 512, s).unwrap()).collect();
    let mut tr = Trainer::new(Model::new(cfg, 3).unwrap(), TrainConfig::default()).unwrap();
    let a = tr.step(&samples).unwrap();
    let b = tr.step(&samples).unwrap();
    assert!(a.total.is_finite() && b.total.is_finite());
    assert_ne!(a.total, b.total, "the first step must have changed the weights");
    let p = tr.model().predict(&samples).unwrap();
    assert_eq!(p[1].labels.len(), 512);
}

#[test]
fn segmentation_class_weights_change_only_the_segmentation_term() {
    let cfg = small_cfg();
    let samples = batch(&cfg, &[31, 32]);
    let step = |w: Option<Vec<f32>>| {
        let tc = TrainConfig { seg_class_weights: w, ..TrainConfig::default() };
        Trainer::new(Model::new(cfg.clone(), 5).unwrap(), tc).unwrap().step(&samples).unwrap()
    };
    let plain = step(None);
    // Uniform weights of any scale are the plain mean.
    let ones = step(Some(vec![2.0; cfg.n_classes]));
    assert!((ones.seg - plain.seg).abs() < 1e-6, "{ones:?} vs {plain:?}");
    // Background weight 0: the segmentation loss is that of the object points alone,
    // and the offset terms (same weights, same forward) are untouched.
    let mut w = vec![1.0; cfg.n_classes];
    w[0] = 0.0;
    let objects_only = step(Some(w));
    assert!((objects_only.seg - plain.seg).abs() > 1e-6, "{objects_only:?} vs {plain:?}");
    assert_eq!((objects_only.kp, objects_only.ctr), (plain.kp, plain.ctr));
    // A weight vector of the wrong length is refused with the counts.
    let tc = TrainConfig { seg_class_weights: Some(vec![1.0; 2]), ..TrainConfig::default() };
    let msg = Trainer::new(Model::new(cfg.clone(), 5).unwrap(), tc).unwrap_err().to_string();
    assert!(msg.contains("2 segmentation class weights"), "{msg}");
}
