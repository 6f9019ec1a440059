//! FFB6D parameter names, the deterministic `sin_hash` weight formula of the parity
//! fixture (`../shared/parity/README.md`) and the parameter store used while building
//! the network.
//!
//! The network is built by walking FFB6D's module tree in registration order; every
//! `state_dict` entry is requested from a [`Builder`], which records its name, shape and
//! kind ([`ParamSpec`]) in that order. The position in that list is the formula's `k`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicU64;
use std::sync::Arc;

use candle_core::{DType, Device, Tensor, Var};
use rayon::prelude::*;

use crate::NetError;

/// What a `state_dict` entry is (the fixture JSON's `kind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ParamKind {
    /// Conv1d / Conv2d weight (ndim ≥ 2).
    ConvWeight,
    /// BatchNorm γ or PReLU slope (1-D `*.weight`).
    AffineWeight,
    /// BatchNorm β or a conv bias (1-D `*.bias`).
    Bias,
    /// BatchNorm running mean (buffer).
    RunningMean,
    /// BatchNorm running variance (buffer).
    RunningVar,
    /// BatchNorm `num_batches_tracked` (0-d int64 buffer, not stored by this crate).
    NumBatchesTracked,
}

impl ParamKind {
    /// The JSON's spelling of the kind.
    pub fn as_str(self) -> &'static str {
        match self {
            ParamKind::ConvWeight => "conv_weight",
            ParamKind::AffineWeight => "affine_weight",
            ParamKind::Bias => "bias",
            ParamKind::RunningMean => "running_mean",
            ParamKind::RunningVar => "running_var",
            ParamKind::NumBatchesTracked => "int_counter",
        }
    }

    /// Whether the entry is a trainable parameter (not a buffer).
    pub fn is_parameter(self) -> bool {
        matches!(self, ParamKind::ConvWeight | ParamKind::AffineWeight | ParamKind::Bias)
    }
}

/// One `state_dict` entry, in FFB6D's order.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamSpec {
    /// Position in FFB6D's `state_dict()` (the formula's `k`).
    pub index: usize,
    /// FFB6D's name, e.g. `cnn_ds_stages.0.0.conv1.weight`.
    pub name: String,
    /// Shape (empty for the 0-d counters).
    pub shape: Vec<usize>,
    /// What it is.
    pub kind: ParamKind,
    /// For the second name of a shared tensor (`PSPNet.final[0]`): the first name.
    pub alias_of: Option<String>,
}

impl ParamSpec {
    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// The fixture's `sin_hash` phase: a value in [-1, 1] for entry `k`, flat element `j`.
///
/// SplitMix64's output function of `(k << 32) | j`, mapped to [0, 1) with 53 bits and
/// then `sin(2π u)` in IEEE f64.
pub fn sin_hash(k: u64, j: u64) -> f64 {
    let x = (k << 32) | (j & 0xFFFF_FFFF);
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    let u = ((z >> 11) as f64) * (1.0 / 9_007_199_254_740_992.0);
    (u * std::f64::consts::TAU).sin() // TAU = 6.283185307179586
}

/// The formula's values of one entry (computed in f64, rounded once to f32), using `k`
/// for the hash. Empty for `num_batches_tracked`.
pub fn formula_values(spec: &ParamSpec, k: usize) -> Vec<f32> {
    let n = spec.numel();
    let k = k as u64;
    match spec.kind {
        ParamKind::NumBatchesTracked => Vec::new(),
        ParamKind::ConvWeight => {
            let fan_in = (n / spec.shape.first().copied().unwrap_or(1).max(1)) as f64;
            let scale = 2.0 / fan_in.sqrt();
            (0..n).into_par_iter().map(|j| (scale * sin_hash(k, j as u64)) as f32).collect()
        }
        ParamKind::RunningVar => {
            (0..n).map(|j| (1.0 + 0.5 * sin_hash(k, j as u64).abs()) as f32).collect()
        }
        ParamKind::RunningMean | ParamKind::Bias => {
            (0..n).map(|j| (0.05 * sin_hash(k, j as u64)) as f32).collect()
        }
        ParamKind::AffineWeight => {
            (0..n).map(|j| (1.0 + 0.1 * sin_hash(k, j as u64)) as f32).collect()
        }
    }
}

/// Gain on the He-uniform bound of a freshly drawn conv weight: [`OFFSET_HEAD_GAIN`] for
/// the last conv of the keypoint and centre offset heads, 1 elsewhere.
fn random_init_gain(name: &str) -> f64 {
    let offset_out = ["kp_ofst_layer.3.", "ctr_ofst_layer.3."];
    if offset_out.iter().any(|p| name.starts_with(p)) {
        OFFSET_HEAD_GAIN
    } else {
        1.0
    }
}

/// Scale of the offset heads' last conv at initialisation (relative to He-uniform). At
/// full He scale the initial offsets are ≈ 1 m per coordinate against targets of a few
/// centimetres; the first steps' gradients are then ≈ 25× the later ones, Adam's
/// second-moment estimate (β₂ = 0.999) keeps them for hundreds of steps and the
/// effective step size of the whole network collapses. At 1 % the initial offsets are
/// ≈ 1 cm.
pub const OFFSET_HEAD_GAIN: f64 = 0.01;

/// [`WeightSource::Random`]'s values of one entry.
fn random_values(spec: &ParamSpec, seed: u64) -> Vec<f32> {
    use rand::{Rng, SeedableRng};
    let n = spec.numel();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
        seed ^ (spec.index as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15),
    );
    match spec.kind {
        ParamKind::NumBatchesTracked => Vec::new(),
        ParamKind::ConvWeight => {
            let fan_in = (n / spec.shape.first().copied().unwrap_or(1).max(1)).max(1) as f64;
            let bound = (6.0 / fan_in).sqrt() * random_init_gain(&spec.name);
            (0..n).map(|_| rng.random_range(-bound..bound) as f32).collect()
        }
        ParamKind::RunningVar => vec![1.0; n],
        ParamKind::RunningMean | ParamKind::Bias => vec![0.0; n],
        ParamKind::AffineWeight => {
            // PReLU slopes (`….conv.3.weight`, one element) start at PyTorch's 0.25.
            let v = if spec.name.ends_with(".conv.3.weight") && n == 1 { 0.25 } else { 1.0 };
            vec![v; n]
        }
    }
}

/// Where the weights of an [`crate::ffb6d::Ffb6d`] come from.
#[derive(Debug, Clone)]
pub enum WeightSource {
    /// The parity fixture's `sin_hash` formula (no file needed).
    Formula,
    /// Zeros (running variances 1): only for building the structure, e.g. to list names.
    Zeros,
    /// A fresh network for training from scratch, drawn from ChaCha8 seeded with `seed`
    /// and the entry index: conv weights He-uniform `U(±√(6 / fan_in))`, BatchNorm
    /// γ = 1, β = 0, conv biases 0, PReLU slopes 0.25, running mean 0, variance 1.
    Random {
        /// The seed.
        seed: u64,
    },
    /// Tensors by FFB6D name (any dtype; converted). Every entry must be present.
    Tensors(HashMap<String, Tensor>),
    /// A safetensors file holding FFB6D's `state_dict` (a `module.` prefix is accepted).
    Safetensors(PathBuf),
    /// A PyTorch zip checkpoint (`torch.save`, ≥ 1.6), e.g. FFB6D's released ones; the
    /// weights are read from under `key` (FFB6D: `"model_state"`). Pickle is parsed, never
    /// executed.
    Pth {
        /// The checkpoint file.
        path: PathBuf,
        /// The dictionary key holding the state dict (`None`: the top level).
        key: Option<String>,
    },
    /// [`WeightSource::Random`] everywhere except the ResNet34 (`cnn_pre_stages.*`,
    /// `cnn_ds_stages.{0,1,2}.*`), which comes from a torchvision ResNet34 state dict
    /// (`.pth` as torchvision saves it, or safetensors with torchvision's names), the
    /// way the paper initialises from ImageNet. Every ResNet entry must be in the file
    /// with FFB6D's shape (full widths); `fc.*` is ignored.
    RandomWithBackbone {
        /// Seed of the non-backbone weights.
        seed: u64,
        /// The torchvision `resnet34` state dict.
        backbone: PathBuf,
    },
}

/// FFB6D's name for a torchvision ResNet34 state-dict entry (`conv1.weight` →
/// `cnn_pre_stages.0.weight`, `layer3.0.conv1.weight` → `cnn_ds_stages.2.0.0.conv1.weight`,
/// …); `None` for what FFB6D does not have (`fc.*`, `num_batches_tracked`).
pub fn torchvision_resnet_name(name: &str) -> Option<String> {
    if name.ends_with("num_batches_tracked") || name.starts_with("fc.") {
        return None;
    }
    if let Some(rest) = name.strip_prefix("conv1.") {
        return Some(format!("cnn_pre_stages.0.{rest}"));
    }
    if let Some(rest) = name.strip_prefix("bn1.") {
        return Some(format!("cnn_pre_stages.1.{rest}"));
    }
    let (layer, rest) = name.split_once('.')?;
    let stage = match layer {
        "layer1" => "cnn_ds_stages.0",
        "layer2" => "cnn_ds_stages.1",
        "layer3" => "cnn_ds_stages.2.0",
        "layer4" => "cnn_ds_stages.2.1",
        _ => return None,
    };
    Some(format!("{stage}.{rest}"))
}

/// Is `name` one of FFB6D's ResNet34 entries (what [`torchvision_resnet_name`] fills)?
pub fn is_resnet_entry(name: &str) -> bool {
    name.starts_with("cnn_pre_stages.")
        || ["cnn_ds_stages.0.", "cnn_ds_stages.1.", "cnn_ds_stages.2."]
            .iter()
            .any(|p| name.starts_with(p))
}

/// Loaded tensors plus where they came from (for error messages).
struct Loaded {
    tensors: HashMap<String, Tensor>,
    origin: PathBuf,
}

fn strip_module(map: HashMap<String, Tensor>) -> HashMap<String, Tensor> {
    map.into_iter()
        .map(|(k, v)| match k.strip_prefix("module.") {
            Some(s) => (s.to_string(), v),
            None => (k, v),
        })
        .collect()
}

fn load_source(src: &WeightSource) -> Result<Option<Loaded>, NetError> {
    let ckpt =
        |path: &Path, reason: String| NetError::Checkpoint { path: path.to_path_buf(), reason };
    Ok(match src {
        WeightSource::Formula | WeightSource::Zeros | WeightSource::Random { .. } => None,
        WeightSource::RandomWithBackbone { backbone, .. } => {
            let is_pth = backbone
                .extension()
                .is_some_and(|x| x.eq_ignore_ascii_case("pth") || x.eq_ignore_ascii_case("pt"));
            let raw = if is_pth {
                WeightSource::Pth { path: backbone.clone(), key: None }
            } else {
                WeightSource::Safetensors(backbone.clone())
            };
            let Some(l) = load_source(&raw)? else { return Ok(None) };
            let mut m = HashMap::new();
            for (k, v) in l.tensors {
                if let Some(n) = torchvision_resnet_name(&k) {
                    m.insert(n, v);
                }
            }
            if m.is_empty() {
                return Err(ckpt(
                    backbone,
                    "no torchvision ResNet entries (conv1, layer1…)".into(),
                ));
            }
            Some(Loaded { tensors: m, origin: backbone.clone() })
        }
        WeightSource::Tensors(m) => {
            Some(Loaded { tensors: m.clone(), origin: PathBuf::from("<tensors>") })
        }
        WeightSource::Safetensors(path) => {
            let m = candle_core::safetensors::load(path, &Device::Cpu)
                .map_err(|e| ckpt(path, format!("cannot read safetensors: {e}")))?;
            Some(Loaded { tensors: strip_module(m), origin: path.clone() })
        }
        WeightSource::Pth { path, key } => {
            let pth = candle_core::pickle::PthTensors::new(path, key.as_deref())
                .map_err(|e| ckpt(path, format!("cannot read PyTorch checkpoint: {e}")))?;
            let mut m = HashMap::new();
            let names: Vec<String> = pth.tensor_infos().keys().cloned().collect();
            for name in names {
                match pth.get(&name) {
                    Ok(Some(t)) => {
                        m.insert(name, t);
                    }
                    Ok(None) => {}
                    Err(e) => return Err(ckpt(path, format!("tensor {name}: {e}"))),
                }
            }
            if m.is_empty() {
                let under = key
                    .as_deref()
                    .map_or("at the top level".to_string(), |k| format!("under key {k:?}"));
                return Err(ckpt(path, format!("no tensors {under}: not a PyTorch state dict")));
            }
            Some(Loaded { tensors: strip_module(m), origin: path.clone() })
        }
    })
}

/// Collects FFB6D's `state_dict` entries while the network is built, and hands out
/// their values in the network's dtype.
pub(crate) struct Builder {
    loaded: Option<Loaded>,
    formula: bool,
    random: Option<u64>,
    /// `loaded` holds only the ResNet entries; the others come from `random`.
    partial: bool,
    pub(crate) dtype: DType,
    pub(crate) device: Device,
    pub(crate) specs: Vec<ParamSpec>,
    /// Trainable parameters by name (aliases not repeated).
    pub(crate) vars: Vec<(String, Var)>,
    /// Running statistics by name.
    pub(crate) buffers: Vec<(String, Var)>,
    /// BatchNorm momentum (f64 bits) shared by every BatchNorm.
    pub(crate) bn_momentum: Arc<AtomicU64>,
}

impl Builder {
    pub(crate) fn new(src: &WeightSource, dtype: DType, device: &Device) -> Result<Self, NetError> {
        if !matches!(dtype, DType::F32 | DType::F64) {
            return Err(NetError::Config(format!("FFB6D supports F32 and F64, not {dtype:?}")));
        }
        Ok(Self {
            loaded: load_source(src)?,
            formula: matches!(src, WeightSource::Formula),
            random: match src {
                WeightSource::Random { seed } | WeightSource::RandomWithBackbone { seed, .. } => {
                    Some(*seed)
                }
                _ => None,
            },
            partial: matches!(src, WeightSource::RandomWithBackbone { .. }),
            dtype,
            device: device.clone(),
            specs: Vec::new(),
            vars: Vec::new(),
            buffers: Vec::new(),
            bn_momentum: Arc::new(AtomicU64::new(0.1f64.to_bits())),
        })
    }

    fn record(&mut self, name: &str, shape: &[usize], kind: ParamKind) -> ParamSpec {
        let spec = ParamSpec {
            index: self.specs.len(),
            name: name.to_string(),
            shape: shape.to_vec(),
            kind,
            alias_of: None,
        };
        self.specs.push(spec.clone());
        spec
    }

    fn value(&self, spec: &ParamSpec) -> Result<Tensor, NetError> {
        let cand = |source: candle_core::Error| NetError::Candle {
            context: "building an FFB6D weight",
            source: source.into(),
        };
        let from_file = !self.partial || is_resnet_entry(&spec.name);
        if let (Some(l), true) = (&self.loaded, from_file) {
            let t = l.tensors.get(&spec.name).ok_or_else(|| NetError::Checkpoint {
                path: l.origin.clone(),
                reason: format!("missing tensor {} (shape {:?})", spec.name, spec.shape),
            })?;
            if t.dims() != spec.shape.as_slice() {
                return Err(NetError::Checkpoint {
                    path: l.origin.clone(),
                    reason: format!(
                        "tensor {} has shape {:?}, FFB6D expects {:?}",
                        spec.name,
                        t.dims(),
                        spec.shape
                    ),
                });
            }
            return t.to_dtype(self.dtype).and_then(|t| t.to_device(&self.device)).map_err(cand);
        }
        let vals: Vec<f32> = if self.formula {
            formula_values(spec, spec.index)
        } else if let Some(seed) = self.random {
            random_values(spec, seed)
        } else {
            let v = if spec.kind == ParamKind::RunningVar { 1.0 } else { 0.0 };
            vec![v; spec.numel()]
        };
        Tensor::from_vec(vals, spec.shape.as_slice(), &self.device)
            .and_then(|t| t.to_dtype(self.dtype))
            .map_err(cand)
    }

    /// A new variable `name` of `shape`, initialised from the weight source.
    fn new_var(&mut self, name: &str, shape: &[usize], kind: ParamKind) -> Result<Var, NetError> {
        let spec = self.record(name, shape, kind);
        let t = self.value(&spec)?;
        Var::from_tensor(&t)
            .map_err(|source| NetError::Candle { context: "creating a Var", source: source.into() })
    }

    /// A trainable parameter.
    pub(crate) fn param(
        &mut self,
        name: &str,
        shape: &[usize],
        kind: ParamKind,
    ) -> Result<Var, NetError> {
        let v = self.new_var(name, shape, kind)?;
        self.vars.push((name.to_string(), v.clone()));
        Ok(v)
    }

    /// A 1-D buffer of `c` values (running statistic); `num_batches_tracked` is only
    /// recorded.
    pub(crate) fn buffer(
        &mut self,
        name: &str,
        c: usize,
        kind: ParamKind,
    ) -> Result<Var, NetError> {
        let v = self.new_var(name, &[c], kind)?;
        self.buffers.push((name.to_string(), v.clone()));
        Ok(v)
    }

    /// Records the counter `num_batches_tracked` (not used by the forward).
    pub(crate) fn counter(&mut self, name: &str) {
        self.record(name, &[], ParamKind::NumBatchesTracked);
    }

    /// A second name for an already created parameter (shared module).
    pub(crate) fn alias(&mut self, name: &str, of: &str) -> Result<Var, NetError> {
        let (spec, var) = {
            let first = self.specs.iter().find(|s| s.name == of).cloned();
            let var = self.vars.iter().find(|(n, _)| n == of).map(|(_, v)| v.clone());
            match (first, var) {
                (Some(s), Some(v)) => (s, v),
                _ => return Err(NetError::Config(format!("alias {name}: no parameter {of}"))),
            }
        };
        let mut s = self.record(name, &spec.shape, spec.kind);
        s.alias_of = Some(of.to_string());
        if let Some(last) = self.specs.last_mut() {
            last.alias_of = Some(of.to_string());
        }
        Ok(var)
    }
}

/// The formula's values of every entry in `specs` (aliases get the values of the entry
/// they alias, i.e. computed with the first name's `k`). Counters give empty vectors.
pub fn formula_state_dict(specs: &[ParamSpec]) -> Vec<Vec<f32>> {
    specs
        .iter()
        .map(|s| {
            let k = match &s.alias_of {
                Some(of) => {
                    specs.iter().find(|o| &o.name == of).map(|o| o.index).unwrap_or(s.index)
                }
                None => s.index,
            };
            formula_values(s, k)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sin_hash_is_in_range_and_varies() {
        let a = sin_hash(0, 0);
        let b = sin_hash(0, 1);
        let c = sin_hash(1, 0);
        assert!((-1.0..=1.0).contains(&a));
        assert!(a != b && a != c && b != c);
    }

    #[test]
    fn formula_kinds_follow_the_rules() {
        let spec = |kind, shape: Vec<usize>| ParamSpec {
            index: 3,
            name: "x".into(),
            shape,
            kind,
            alias_of: None,
        };
        let v = formula_values(&spec(ParamKind::RunningVar, vec![50]), 3);
        assert!(v.iter().all(|x| (1.0..=1.5).contains(x)));
        let w = formula_values(&spec(ParamKind::ConvWeight, vec![4, 9, 1, 1]), 3);
        assert!(w.iter().all(|x| x.abs() <= 2.0 / 3.0 + 1e-6));
        assert_eq!(w[1], ((2.0 / 3.0) * sin_hash(3, 1)) as f32);
        assert!(formula_values(&spec(ParamKind::NumBatchesTracked, vec![]), 3).is_empty());
    }
}
