//! Training losses: focal loss on the segmentation, FFB6D `of_l1_loss` on the offsets.

use candle_core::{Result, Tensor, D};

/// Focal loss, mean over rows: mean_p −(1 − p_t)^γ · log p_t with p_t = softmax(logits_p)[label_p].
///
/// `logits` (R, C); `onehot` (R, C) with a single 1 per row at the label.
pub(crate) fn focal_loss(logits: &Tensor, onehot: &Tensor, gamma: f32) -> Result<Tensor> {
    focal_terms(logits, onehot, gamma)?.mean_all()
}

/// Class-weighted focal loss: Σ_p w_{l_p} · f_p / Σ_p w_{l_p}, with f_p the focal term
/// of row p and `class_weights` (C) indexed by the row's label. The normalisation keeps
/// the loss's scale, so only the balance between classes changes.
pub(crate) fn weighted_focal_loss(
    logits: &Tensor,
    onehot: &Tensor,
    gamma: f32,
    class_weights: &Tensor,
) -> Result<Tensor> {
    let w = onehot.broadcast_mul(&class_weights.unsqueeze(0)?)?.sum(D::Minus1)?; // (R)
    let num = (focal_terms(logits, onehot, gamma)? * &w)?.sum_all()?;
    num / (w.sum_all()?.to_scalar::<f32>()? as f64).max(1e-12)
}

/// Per-row focal terms −(1 − p_t)^γ · log p_t, shape (R).
fn focal_terms(logits: &Tensor, onehot: &Tensor, gamma: f32) -> Result<Tensor> {
    let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    let logp_t = (logp * onehot)?.sum(D::Minus1)?; // (R)
    let p_t = logp_t.exp()?;
    // (1 − p_t)^γ; clamp keeps powf's log away from 0 when p_t rounds to 1.
    let one_minus = p_t.affine(-1.0, 1.0)?.clamp(0f32, 1f32)?;
    let modulating = if gamma == 2.0 {
        one_minus.sqr()?
    } else if gamma == 0.0 {
        one_minus.ones_like()?
    } else {
        (one_minus + 1e-12)?.powf(gamma as f64)?
    };
    (modulating * logp_t)?.neg()
}

/// FFB6D's `of_l1_loss`, averaged: for each sample b and offset set k,
/// L_bk = Σ_p w_bp · ‖pred_bpk − target_bpk‖₁ / (Σ_p w_bp + 1e-3), then mean over b and k.
///
/// `pred`, `target` (B, N, K, 3) in m; `weights` (B, N).
pub(crate) fn offset_l1_loss(pred: &Tensor, target: &Tensor, weights: &Tensor) -> Result<Tensor> {
    let abs = (pred - target)?.abs()?.sum(D::Minus1)?; // (B, N, K)
    let weighted = abs.broadcast_mul(&weights.unsqueeze(D::Minus1)?)?.sum(1)?; // (B, K)
    let norm = (weights.sum_keepdim(1)? + 1e-3)?; // (B, 1)
    weighted.broadcast_div(&norm)?.mean_all()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn focal_loss_matches_hand_computation() {
        let dev = Device::Cpu;
        // Two points, two classes: logits (2, 0) with label 0, (0, 1) with label 1.
        let logits = Tensor::new(&[[2f32, 0.0], [0.0, 1.0]], &dev).unwrap();
        let onehot = Tensor::new(&[[1f32, 0.0], [0.0, 1.0]], &dev).unwrap();
        let got = focal_loss(&logits, &onehot, 2.0).unwrap().to_scalar::<f32>().unwrap();
        // p_t = e²/(e²+1) = 0.8807971 and e/(e+1) = 0.7310586;
        // losses (1−p)²·(−ln p) = 0.0142094·0.1269280 = 0.0018036 and
        // 0.0723295·0.3132617 = 0.0226581; mean 0.0122308.
        assert!((got - 0.0122308).abs() < 1e-6, "{got}");
        // γ = 0 is plain cross-entropy: (0.1269280 + 0.3132617)/2.
        let ce = focal_loss(&logits, &onehot, 0.0).unwrap().to_scalar::<f32>().unwrap();
        assert!((ce - 0.2200949).abs() < 1e-6, "{ce}");
        // A non-integer γ goes through powf: (1−p)^1.5.
        let g15 = focal_loss(&logits, &onehot, 1.5).unwrap().to_scalar::<f32>().unwrap();
        let want = (0.1192029f64.powf(1.5) * 0.1269280 + 0.2689414f64.powf(1.5) * 0.3132617) / 2.0;
        assert!((g15 as f64 - want).abs() < 1e-6, "{g15} vs {want}");
    }

    #[test]
    fn class_weights_rebalance_the_focal_loss() {
        let dev = Device::Cpu;
        let logits = Tensor::new(&[[2f32, 0.0], [0.0, 1.0]], &dev).unwrap();
        let onehot = Tensor::new(&[[1f32, 0.0], [0.0, 1.0]], &dev).unwrap();
        let f = |w: [f32; 2]| {
            let w = Tensor::new(&w, &dev).unwrap();
            weighted_focal_loss(&logits, &onehot, 2.0, &w).unwrap().to_scalar::<f32>().unwrap()
        };
        // Equal weights of any scale give the plain mean.
        assert!((f([1.0, 1.0]) - 0.0122308).abs() < 1e-6);
        assert!((f([3.0, 3.0]) - 0.0122308).abs() < 1e-6);
        // (1·0.0018036 + 3·0.0226581) / 4: the class-1 row counts three times.
        let want = (0.0018036 + 3.0 * 0.0226581) / 4.0;
        assert!((f([1.0, 3.0]) - want).abs() < 1e-6, "{}", f([1.0, 3.0]));
        // A zero weight removes a class.
        assert!((f([0.0, 1.0]) - 0.0226581).abs() < 1e-6);
    }

    #[test]
    fn offset_loss_matches_hand_computation() {
        let dev = Device::Cpu;
        // B = 1, N = 3, K = 1. Point errors (L1): 0.3, 0.6, 10 (background, weight 0).
        let pred =
            Tensor::new(&[[[[0.1f32, 0.1, 0.1]], [[0.2, -0.2, 0.2]], [[5.0, 5.0, 0.0]]]], &dev)
                .unwrap();
        let target = pred.zeros_like().unwrap();
        let w = Tensor::new(&[[1f32, 2.0, 0.0]], &dev).unwrap();
        let got = offset_l1_loss(&pred, &target, &w).unwrap().to_scalar::<f32>().unwrap();
        let want = (1.0 * 0.3 + 2.0 * 0.6) / (3.0 + 1e-3);
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        // Two samples are averaged: the second has no foreground → 0.
        let pred2 = Tensor::cat(&[&pred, &pred], 0).unwrap();
        let w2 = Tensor::new(&[[1f32, 2.0, 0.0], [0.0, 0.0, 0.0]], &dev).unwrap();
        let got2 = offset_l1_loss(&pred2, &pred2.zeros_like().unwrap(), &w2)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((got2 - want / 2.0).abs() < 1e-6, "{got2}");
    }
}
