//! Network and training configuration.

use serde::{Deserialize, Serialize};

use crate::dks::DksConfig;
use crate::NetError;

/// Number of per-point input channels in [`crate::compact::Sample::points`]: xyz (m), rgb (0–1), unit normal.
pub const POINT_CHANNELS: usize = 9;

/// Widths and sizes of the network.
///
/// The image branch has one stage per entry of `img_channels` (stage `i` works at pixel
/// stride `2^(i+1)`); the point branch has one KNN block per entry of `point_channels`, and
/// block `i` is fused with image stage `i`. Both lists must therefore have the same length.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetConfig {
    /// Number of segmentation classes, background (class 0) included; ≥ 2.
    pub n_classes: usize,
    /// Number of keypoints per object (the centre is predicted separately); ≥ 1.
    pub n_kps: usize,
    /// Neighbours per point in [`crate::compact::Sample::knn`] (the point itself first); ≥ 1.
    pub knn_k: usize,
    /// Output channels of the image encoder stages (strides 2, 4, 8, …).
    pub img_channels: Vec<usize>,
    /// Output channels of the point-branch KNN blocks (the stem outputs `point_channels[0]`).
    pub point_channels: Vec<usize>,
    /// Image level where the decoder stops (0 = stride 2, 1 = stride 4, …; must be
    /// < the number of stages). Its output (img_channels[dec_level] channels) joins the
    /// final fusion.
    pub dec_level: usize,
    /// Width of the fused per-point feature ([`crate::Prediction::feature`]); 128 in FFB6D.
    pub feat_dim: usize,
    /// Hidden width of the three per-point heads.
    pub head_hidden: usize,
    /// Scale (1/m) applied to centred and relative xyz before they enter the network, so
    /// that object-sized distances (≈ 0.1 m) become O(1); the offset heads' raw outputs
    /// are divided by it (so they are in units of 1/xyz_scale m).
    pub xyz_scale: f32,
    /// Whether the network sees colour. `false`: a depth-only network, whose input
    /// image and point colours the preprocessing zeroes (at training and inference).
    /// Checkpoints written before this field existed saw colour.
    #[serde(default = "yes")]
    pub color: bool,
}

fn yes() -> bool {
    true
}

impl NetConfig {
    /// The walking-skeleton network: image 16/32/64 channels at strides 2/4/8 with the
    /// decoder back to stride 4, point blocks 32/64/64, 128-d fused feature, heads 64 wide,
    /// 8 keypoints, 16 neighbours.
    pub fn tiny(n_classes: usize) -> Self {
        Self {
            n_classes,
            n_kps: 8,
            knn_k: 16,
            img_channels: vec![16, 32, 64],
            point_channels: vec![32, 64, 64],
            dec_level: 1,
            feat_dim: 128,
            head_hidden: 64,
            xyz_scale: 10.0,
            color: true,
        }
    }

    /// A wider and deeper small network for many objects and real frames: image
    /// 32/64/96/128 channels at strides 2/4/8/16 (decoder back to stride 4), point blocks
    /// 64/96/128/128, 128-d fused feature, heads 128 wide (≈ 4× [`NetConfig::tiny`]'s
    /// compute).
    pub fn base(n_classes: usize) -> Self {
        Self {
            img_channels: vec![32, 64, 96, 128],
            point_channels: vec![64, 96, 128, 128],
            head_hidden: 128,
            ..Self::tiny(n_classes)
        }
    }

    /// Checks that every size is usable.
    pub fn validate(&self) -> Result<(), NetError> {
        let err = |m: String| Err(NetError::Config(m));
        if self.n_classes < 2 {
            return err(format!("n_classes must be ≥ 2 (background + 1), got {}", self.n_classes));
        }
        if self.n_kps == 0 || self.knn_k == 0 || self.feat_dim == 0 || self.head_hidden == 0 {
            return err(format!(
                "n_kps, knn_k, feat_dim and head_hidden must be > 0, got {}, {}, {}, {}",
                self.n_kps, self.knn_k, self.feat_dim, self.head_hidden
            ));
        }
        if self.img_channels.is_empty() || self.img_channels.len() != self.point_channels.len() {
            return err(format!(
                "img_channels ({}) and point_channels ({}) must be non-empty and of equal length",
                self.img_channels.len(),
                self.point_channels.len()
            ));
        }
        if self.img_channels.len() > 8 {
            return err(format!("at most 8 stages supported, got {}", self.img_channels.len()));
        }
        if self.dec_level >= self.img_channels.len() {
            return err(format!(
                "dec_level {} must be < the number of stages {}",
                self.dec_level,
                self.img_channels.len()
            ));
        }
        if self.img_channels.iter().chain(&self.point_channels).any(|&c| c == 0) {
            return err("channel widths must be > 0".into());
        }
        if !(self.xyz_scale.is_finite() && self.xyz_scale > 0.0) {
            return err(format!("xyz_scale must be finite and > 0, got {}", self.xyz_scale));
        }
        Ok(())
    }

    /// Number of image/point stages.
    pub fn n_stages(&self) -> usize {
        self.img_channels.len()
    }
}

/// Optimiser and loss settings of [`crate::compact::Trainer`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainConfig {
    /// AdamW learning rate.
    pub lr: f64,
    /// AdamW decoupled weight decay (0 = plain Adam, as in FFB6D).
    pub weight_decay: f64,
    /// Focal-loss exponent γ.
    pub focal_gamma: f32,
    /// Weight of the keypoint-offset L1 loss in the total.
    pub w_kp: f32,
    /// Weight of the centre-offset L1 loss in the total.
    pub w_ctr: f32,
    /// Weight of the focal segmentation loss in the total.
    pub w_seg: f32,
    /// Dynamic keypoint selection weights for the offset losses; `None` = FFB6D weights
    /// (1 on ground-truth foreground, 0 on background).
    pub dks: Option<DksConfig>,
    /// Per-class weights of the segmentation loss (length `n_classes`, class 0 =
    /// background; a weighted mean, so only their ratios matter); `None` = every point
    /// weighs the same. Counters the prior of the classes with most points.
    pub seg_class_weights: Option<Vec<f32>>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            weight_decay: 0.0,
            focal_gamma: 2.0,
            w_kp: 3.0,
            w_ctr: 1.0,
            w_seg: 1.0,
            dks: None,
            seg_class_weights: None,
        }
    }
}

impl TrainConfig {
    /// Checks that the values are finite and non-negative.
    pub fn validate(&self) -> Result<(), NetError> {
        let ok64 = |x: f64| x.is_finite() && x >= 0.0;
        let ok32 = |x: f32| x.is_finite() && x >= 0.0;
        if !ok64(self.lr) || !ok64(self.weight_decay) {
            return Err(NetError::TrainConfig(format!(
                "lr ({}) and weight_decay ({}) must be finite and ≥ 0",
                self.lr, self.weight_decay
            )));
        }
        if ![self.focal_gamma, self.w_kp, self.w_ctr, self.w_seg].into_iter().all(ok32) {
            return Err(NetError::TrainConfig(
                "focal_gamma and loss weights must be finite and ≥ 0".into(),
            ));
        }
        if let Some(w) = &self.seg_class_weights {
            if w.is_empty() || !w.iter().copied().all(ok32) || w.iter().all(|&x| x == 0.0) {
                return Err(NetError::TrainConfig(format!(
                    "segmentation class weights must be finite, ≥ 0 and not all 0 (got {w:?})"
                )));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiny_is_valid_and_bad_configs_are_rejected() {
        assert!(NetConfig::tiny(7).validate().is_ok());
        assert!(NetConfig::tiny(1).validate().is_err());
        let mut c = NetConfig::tiny(3);
        c.point_channels.pop();
        assert!(c.validate().is_err());
        let mut c = NetConfig::tiny(3);
        c.img_channels[1] = 0;
        assert!(c.validate().is_err());
        let mut c = NetConfig::tiny(3);
        c.dec_level = 3;
        assert!(c.validate().is_err());
        let mut c = NetConfig::tiny(3);
        c.xyz_scale = f32::NAN;
        assert!(c.validate().is_err());
        let t = TrainConfig { lr: -1.0, ..TrainConfig::default() };
        assert!(t.validate().is_err());
        for w in [vec![], vec![0.0, 0.0], vec![1.0, f32::NAN], vec![1.0, -1.0]] {
            let t = TrainConfig { seg_class_weights: Some(w), ..TrainConfig::default() };
            assert!(t.validate().is_err());
        }
        assert!(TrainConfig::default().validate().is_ok());
    }

    #[test]
    fn configs_roundtrip_through_json() {
        let c = NetConfig::tiny(5);
        let s = serde_json::to_string(&c).unwrap();
        let back: NetConfig = serde_json::from_str(&s).unwrap();
        assert_eq!(back, c);
        let t = TrainConfig { dks: Some(DksConfig::default()), ..TrainConfig::default() };
        let back: TrainConfig = serde_json::from_str(&serde_json::to_string(&t).unwrap()).unwrap();
        assert_eq!(back, t);
    }
}
