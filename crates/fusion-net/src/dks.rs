//! Dynamic keypoint selection (DKS-Net) loss weights, computed without gradient from the
//! fused feature via crate `dks-select`.

pub use dks_select::DksConfig;

use crate::NetError;

/// DKS loss weights of one sample.
#[derive(Debug, Clone, PartialEq)]
pub struct DksWeights {
    /// N per-point offset-loss weights: `cfg.w_selected` on selected foreground points,
    /// `cfg.w_background` on background, `cfg.w_foreground` on the other foreground points.
    pub weights: Vec<f32>,
    /// Selected point indices (all ground-truth foreground), by descending channel votes.
    pub selected: Vec<usize>,
}

/// Selects the dynamic keypoints of one sample and returns its offset-loss weights.
///
/// `feature` is the N×feat_dim fused feature (point-major), `labels` the N ground-truth
/// class ids; candidates are the foreground points (label > 0). With no foreground point
/// nothing is selected and all weights are `cfg.w_background`.
pub fn dks_weights(
    feature: &[f32],
    labels: &[u32],
    n_points: usize,
    feat_dim: usize,
    cfg: &DksConfig,
) -> Result<DksWeights, NetError> {
    if labels.len() != n_points {
        return Err(NetError::Dks(format!(
            "labels has {} entries, expected {n_points}",
            labels.len()
        )));
    }
    let fg: Vec<bool> = labels.iter().map(|&l| l > 0).collect();
    let selected = if fg.iter().any(|&f| f) {
        dks_select::select_keypoints(feature, n_points, feat_dim, Some(&fg), cfg.k)
            .map_err(|e| NetError::Dks(e.to_string()))?
    } else {
        Vec::new()
    };
    let weights = dks_select::loss_weights(n_points, &selected, &fg, cfg);
    Ok(DksWeights { weights, selected })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn selected_points_weigh_two_background_zero() {
        // 6 points × 3 channels. Background points 0 and 5 hold the largest values but are
        // not candidates; among foreground 1–4, channel winners are 2, 2, 4.
        #[rustfmt::skip]
        let f = [
            9.0, 9.0, 9.0,
            0.1, 0.2, 0.3,
            0.9, 0.8, 0.1,
            0.2, 0.1, 0.2,
            0.0, 0.0, 0.7,
            8.0, 8.0, 8.0f32,
        ];
        let labels = [0, 1, 1, 2, 1, 0];
        let cfg = DksConfig { k: 25, ..DksConfig::default() };
        let w = dks_weights(&f, &labels, 6, 3, &cfg).unwrap();
        assert_eq!(w.selected, vec![2, 4]);
        assert_eq!(w.weights, vec![0.0, 1.0, 2.0, 1.0, 2.0, 0.0]);
        let cfg1 = DksConfig { k: 1, ..cfg };
        let w1 = dks_weights(&f, &labels, 6, 3, &cfg1).unwrap();
        assert_eq!(w1.weights, vec![0.0, 1.0, 2.0, 1.0, 1.0, 0.0]);
        let none = dks_weights(&f, &[0; 6], 6, 3, &cfg).unwrap();
        assert!(none.selected.is_empty() && none.weights.iter().all(|&x| x == 0.0));
        assert!(dks_weights(&f, &labels[..5], 6, 3, &cfg).is_err());
        assert!(dks_weights(&f[..17], &labels, 6, 3, &cfg).is_err());
    }
}
