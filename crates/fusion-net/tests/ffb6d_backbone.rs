//! `WeightSource::RandomWithBackbone`: a torchvision ResNet34 state dict (torchvision's
//! names, formula values) lands in FFB6D's `cnn_pre_stages` / `cnn_ds_stages.{0,1,2}`
//! entries unchanged; everything else is the seeded random initialisation.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use fusion_net::ffb6d::{
    is_resnet_entry, torchvision_resnet_name, Ffb6d, Ffb6dConfig, WeightSource,
};

/// torchvision's name for an FFB6D ResNet entry (written independently of the
/// library's forward mapping).
fn torchvision_of(ffb6d: &str) -> String {
    for (from, to) in [
        ("cnn_pre_stages.0.", "conv1."),
        ("cnn_pre_stages.1.", "bn1."),
        ("cnn_ds_stages.0.", "layer1."),
        ("cnn_ds_stages.1.", "layer2."),
        ("cnn_ds_stages.2.0.", "layer3."),
        ("cnn_ds_stages.2.1.", "layer4."),
    ] {
        if let Some(rest) = ffb6d.strip_prefix(from) {
            return format!("{to}{rest}");
        }
    }
    panic!("not a ResNet entry: {ffb6d}")
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().and_then(|t| t.to_vec1::<f32>()).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn torchvision_resnet34_initialises_the_backbone_and_nothing_else() {
    let cfg = Ffb6dConfig::paper(3);
    let dev = Device::Cpu;
    let formula = Ffb6d::new(&cfg, &WeightSource::Formula, DType::F32, &dev).unwrap();
    let random = Ffb6d::new(&cfg, &WeightSource::Random { seed: 5 }, DType::F32, &dev).unwrap();
    // A state dict in torchvision's layout: the formula network's ResNet entries under
    // torchvision's names, plus what torchvision has and FFB6D does not.
    let mut tv: HashMap<String, Tensor> = HashMap::new();
    for (name, t) in formula.state_tensors() {
        if is_resnet_entry(&name) {
            tv.insert(torchvision_of(&name), t);
        }
    }
    assert!(tv.contains_key("conv1.weight") && tv.contains_key("layer4.2.bn2.running_var"));
    assert!(tv.contains_key("layer2.0.downsample.0.weight"));
    tv.insert("fc.weight".into(), Tensor::zeros((1000, 512), DType::F32, &dev).unwrap());
    tv.insert("bn1.num_batches_tracked".into(), Tensor::new(&[7i64], &dev).unwrap());
    let dir = std::env::temp_dir().join(format!("ffb6d-backbone-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("resnet34.safetensors");
    candle_core::safetensors::save(&tv, &file).unwrap();

    let src = WeightSource::RandomWithBackbone { seed: 5, backbone: file.clone() };
    let net = Ffb6d::new(&cfg, &src, DType::F32, &dev).unwrap();
    let f: HashMap<String, Tensor> = formula.state_tensors().into_iter().collect();
    let r: HashMap<String, Tensor> = random.state_tensors().into_iter().collect();
    let (mut n_backbone, mut n_other) = (0, 0);
    for (name, t) in net.state_tensors() {
        let want = if is_resnet_entry(&name) { &f[&name] } else { &r[&name] };
        assert_eq!(values(&t), values(want), "{name}");
        if is_resnet_entry(&name) {
            n_backbone += 1;
        } else {
            n_other += 1;
        }
    }
    // ResNet34: stem conv + BN (5) + 16 blocks × 2 convs with BN, 3 downsamples.
    assert_eq!(n_backbone, 5 + 16 * 2 * 5 + 3 * 5);
    assert!(n_other > 100);
    assert_eq!(torchvision_resnet_name("fc.bias"), None);
    assert_eq!(
        torchvision_resnet_name("layer3.5.conv2.weight").as_deref(),
        Some("cnn_ds_stages.2.0.5.conv2.weight")
    );

    // A file missing one ResNet entry, or at other widths, is refused by name.
    tv.remove("layer1.1.bn1.weight");
    candle_core::safetensors::save(&tv, &file).unwrap();
    let e = Ffb6d::new(&cfg, &src, DType::F32, &dev).unwrap_err().to_string();
    assert!(e.contains("cnn_ds_stages.0.1.bn1.weight") && e.contains("resnet34"), "{e}");
    let e = Ffb6d::new(&Ffb6dConfig::tiny(3), &src, DType::F32, &dev).unwrap_err().to_string();
    assert!(e.contains("shape") || e.contains("missing"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}
