//! PyTorch `.pth` checkpoints (zip format, as `torch.save` writes them): the fixtures in
//! `tests/data` were written by PyTorch itself (`scripts/make_pth_fixture.py`; the
//! weights are the parity formula's for a micro configuration, laid out as FFB6D's
//! `train_ycb.py` saves them: `model_state` with DataParallel `module.` prefixes and
//! int64 `num_batches_tracked` counters, beside `epoch`, `it`, `best_prec` and
//! `optimizer_state: None`).

use std::path::PathBuf;

use candle_core::{DType, Device};
use fusion_net::ffb6d::{Ffb6d, Ffb6dConfig, WeightSource};

#[path = "common/pth_fixture.rs"]
mod pth_fixture;
use pth_fixture::micro;

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(name)
}

fn pth(path: PathBuf, key: Option<&str>) -> WeightSource {
    WeightSource::Pth { path, key: key.map(str::to_string) }
}

#[test]
fn a_torch_save_checkpoint_loads_every_tensor_exactly() {
    let cfg = micro();
    let from_pth = Ffb6d::new(
        &cfg,
        &pth(data("ffb6d_micro.pth"), Some("model_state")),
        DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    let reference = Ffb6d::new(&cfg, &WeightSource::Formula, DType::F32, &Device::Cpu).unwrap();
    let (a, b) = (from_pth.state_tensors(), reference.state_tensors());
    assert_eq!(a.len(), b.len());
    assert!(a.len() > 400, "{} tensors", a.len());
    for ((na, ta), (nb, tb)) in a.iter().zip(&b) {
        assert_eq!(na, nb);
        let (va, vb): (Vec<f32>, Vec<f32>) = (
            ta.flatten_all().unwrap().to_vec1().unwrap(),
            tb.flatten_all().unwrap().to_vec1().unwrap(),
        );
        assert_eq!(va, vb, "{na}");
    }
    // Also loadable in float64 (converted on load).
    let f64net = Ffb6d::new(
        &cfg,
        &pth(data("ffb6d_micro.pth"), Some("model_state")),
        DType::F64,
        &Device::Cpu,
    )
    .unwrap();
    assert_eq!(f64net.n_params(), reference.n_params());
}

#[test]
fn a_pickle_that_would_run_code_is_refused_and_never_executed() {
    // evil.pth's pickle calls os.system("touch /tmp/dkspose_pickle_was_executed") when
    // a loader executes it.
    let marker = PathBuf::from("/tmp/dkspose_pickle_was_executed");
    let _ = std::fs::remove_file(&marker);
    let r =
        Ffb6d::new(&micro(), &pth(data("evil.pth"), Some("model_state")), DType::F32, &Device::Cpu);
    let e = r.expect_err("a pickle without tensors must not load").to_string();
    assert!(e.contains("evil.pth") && e.contains("no tensors"), "{e}");
    assert!(!marker.exists(), "the pickle's code was executed");
}

#[test]
fn wrong_key_wrong_network_and_truncated_files_are_clear_errors() {
    let p = data("ffb6d_micro.pth");
    // A key that is not there: nothing to load.
    let e = Ffb6d::new(&micro(), &pth(p.clone(), Some("state")), DType::F32, &Device::Cpu)
        .expect_err("wrong key")
        .to_string();
    assert!(e.contains("ffb6d_micro.pth"), "{e}");
    // A network whose shapes differ from the checkpoint's.
    let other = Ffb6dConfig { width_div: 16, ..micro() };
    let e = Ffb6d::new(&other, &pth(p.clone(), Some("model_state")), DType::F32, &Device::Cpu)
        .expect_err("shape mismatch")
        .to_string();
    assert!(e.contains("ffb6d_micro.pth") && e.contains("shape"), "{e}");
    // The archive cut in half.
    let bytes = std::fs::read(&p).unwrap();
    let dir = std::env::temp_dir().join(format!("ffb6d-pth-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cut = dir.join("cut.pth");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = Ffb6d::new(&micro(), &pth(cut, Some("model_state")), DType::F32, &Device::Cpu)
        .expect_err("truncated")
        .to_string();
    assert!(e.contains("cut.pth"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
