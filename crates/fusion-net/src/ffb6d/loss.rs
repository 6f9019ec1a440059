//! FFB6D's training loss, exactly as `train_ycb.py::model_fn` builds it:
//! `2·FocalLoss(γ=2)(seg) + OFLoss(kp).sum() + OFLoss(ctr).sum()`.

use candle_core::{DType, Result, Tensor};
use serde::{Deserialize, Serialize};

use super::ops;
use super::Ffb6dOutputs;
use crate::NetError;

/// The loss terms (scalars in the network dtype; `all` is differentiable).
#[derive(Debug, Clone)]
pub struct Ffb6dLoss {
    /// `2·seg + kp + ctr`.
    pub all: Tensor,
    /// Focal loss (γ = 2, mean over points); the `(1 − p_t)²` factor has no gradient.
    pub seg: Tensor,
    /// OFLoss of the keypoint offsets, summed over batch and keypoints.
    pub kp: Tensor,
    /// OFLoss of the centre offsets, summed over the batch.
    pub ctr: Tensor,
}

/// Focal loss with γ = 2: logits `[B, C, N]`, labels `[B, N]` (integer) → scalar.
fn focal(logits: &Tensor, labels: &Tensor) -> Result<Tensor> {
    let (b, c, n) = logits.dims3()?;
    let x = logits.transpose(1, 2)?.contiguous()?.reshape((b * n, c))?;
    let lp = ops::log_softmax(&x, 1)?;
    let t = labels.to_dtype(DType::U32)?.reshape((b * n, 1))?;
    let logpt = lp.gather(&t, 1)?.reshape(b * n)?;
    let pt = logpt.detach().exp()?;
    let f = pt.affine(-1.0, 1.0)?.sqr()?; // (1 − pt)², no gradient
    f.mul(&logpt)?.neg()?.mean_all()
}

/// OFLoss: `pred` `[B, K, N, 3]`, `targ` `[B, N, K, 3]`, labels `[B, N]` → per (b, k)
/// `Σ_{n, xyz} w·|pred − targ| / (Σ_n w + 1e-3)` with w = (label > 0), summed. The
/// denominator is evaluated in float32, as in PyTorch (its mask is float32).
fn of_loss(pred: &Tensor, targ: &Tensor, labels: &Tensor) -> Result<Tensor> {
    let (b, k, n, _) = pred.dims4()?;
    let dt = pred.dtype();
    let targ = targ.to_dtype(dt)?.reshape((b, n, k, 3))?.permute((0, 2, 1, 3))?;
    let w = labels.to_dtype(DType::F64)?.gt(1e-8)?.to_dtype(dt)?.reshape((b, 1, n, 1))?;
    let num = pred.sub(&targ)?.abs()?.broadcast_mul(&w)?.reshape((b, k, n * 3))?.sum(2)?; // [B, K]
    let counts = labels.to_dtype(DType::F64)?.gt(1e-8)?.to_dtype(DType::F32)?.sum(1)?; // [B] f32
    let den = (counts + 1e-3)?.to_dtype(dt)?.reshape((b, 1))?;
    num.broadcast_div(&den)?.sum_all()
}

/// train_ycb.py's loss for FFB6D's outputs against `labels` `[B, N]`, `kp_targ_ofst`
/// `[B, N, n_kps, 3]` and `ctr_targ_ofst` `[B, N, 3]` (metres).
pub fn ffb6d_loss(
    out: &Ffb6dOutputs,
    labels: &Tensor,
    kp_targ_ofst: &Tensor,
    ctr_targ_ofst: &Tensor,
) -> std::result::Result<Ffb6dLoss, NetError> {
    let inner = || -> Result<Ffb6dLoss> {
        // Evaluated in f64 (then cast back): long f32 sums in candle are sequential,
        // PyTorch's are pairwise; f64 keeps the f32 loss within PyTorch's noise.
        let dt = out.pred_rgbd_segs.dtype();
        let f = |t: &Tensor| t.to_dtype(DType::F64);
        let seg = focal(&f(&out.pred_rgbd_segs)?, labels)?;
        let kp = of_loss(&f(&out.pred_kp_ofs)?, kp_targ_ofst, labels)?;
        let (b, n, _) = ctr_targ_ofst.dims3()?;
        let ctr = of_loss(&f(&out.pred_ctr_ofs)?, &ctr_targ_ofst.reshape((b, n, 1, 3))?, labels)?;
        let all = ((&seg * 2.0)?.add(&kp)?).add(&ctr)?;
        let c = |t: Tensor| t.to_dtype(dt);
        Ok(Ffb6dLoss { all: c(all)?, seg: c(seg)?, kp: c(kp)?, ctr: c(ctr)? })
    };
    inner().map_err(|source| NetError::Candle {
        context: "computing the FFB6D loss",
        source: source.into(),
    })
}

/// Weights of the three loss terms: `all = seg·L_seg + kp·L_kp + ctr·L_ctr`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LossWeights {
    /// Focal segmentation loss weight.
    pub seg: f64,
    /// Keypoint offset loss weight.
    pub kp: f64,
    /// Centre offset loss weight.
    pub ctr: f64,
}

impl LossWeights {
    /// The paper's weights (FFB6D §4.3: λ1 = 3 keypoints, λ2 = 1 segmentation, λ3 = 1
    /// centre).
    pub fn paper() -> Self {
        Self { seg: 1.0, kp: 3.0, ctr: 1.0 }
    }

    /// The weights of FFB6D's released `train_ycb.py` (2·seg + kp + ctr).
    pub fn ffb6d_code() -> Self {
        Self { seg: 2.0, kp: 1.0, ctr: 1.0 }
    }
}

impl Default for LossWeights {
    fn default() -> Self {
        Self::paper()
    }
}

/// OFLoss with per-point weights `w` `[B, N]` (f64): per (b, k)
/// `Σ_{n, xyz} w·|pred − targ| / (Σ_n w + 1e-3)`, summed over b and k.
fn of_loss_w(pred: &Tensor, targ: &Tensor, w: &Tensor) -> Result<Tensor> {
    let (b, k, n, _) = pred.dims4()?;
    let dt = pred.dtype();
    let targ = targ.to_dtype(dt)?.reshape((b, n, k, 3))?.permute((0, 2, 1, 3))?;
    let wd = w.to_dtype(dt)?;
    let num = pred
        .sub(&targ)?
        .abs()?
        .broadcast_mul(&wd.reshape((b, 1, n, 1))?)?
        .reshape((b, k, n * 3))?
        .sum(2)?;
    let den = (wd.sum(1)? + 1e-3)?.reshape((b, 1))?;
    num.broadcast_div(&den)?.sum_all()
}

/// The training loss with configurable term weights and, optionally, per-point offset
/// weights `point_w` `[B, N]` (DKS-Net: 2 on selected, 1 on other foreground, 0 on
/// background points; `None`: FFB6D's foreground mask). Shapes as [`ffb6d_loss`];
/// evaluated in f64 and returned in the network dtype. The terms are unweighted
/// (`all` holds the weighted sum).
pub fn ffb6d_loss_weighted(
    out: &Ffb6dOutputs,
    labels: &Tensor,
    kp_targ_ofst: &Tensor,
    ctr_targ_ofst: &Tensor,
    point_w: Option<&Tensor>,
    weights: &LossWeights,
) -> std::result::Result<Ffb6dLoss, NetError> {
    let inner = || -> Result<Ffb6dLoss> {
        let dt = out.pred_rgbd_segs.dtype();
        let f = |t: &Tensor| t.to_dtype(DType::F64);
        let seg = focal(&f(&out.pred_rgbd_segs)?, labels)?;
        let w = match point_w {
            Some(w) => w.to_dtype(DType::F64)?,
            None => labels.to_dtype(DType::F64)?.gt(1e-8)?.to_dtype(DType::F64)?,
        };
        let kp = of_loss_w(&f(&out.pred_kp_ofs)?, kp_targ_ofst, &w)?;
        let (b, n, _) = ctr_targ_ofst.dims3()?;
        let ctr = of_loss_w(&f(&out.pred_ctr_ofs)?, &ctr_targ_ofst.reshape((b, n, 1, 3))?, &w)?;
        let all = (((&seg * weights.seg)? + (&kp * weights.kp)?)? + (&ctr * weights.ctr)?)?;
        let c = |t: Tensor| t.to_dtype(dt);
        Ok(Ffb6dLoss { all: c(all)?, seg: c(seg)?, kp: c(kp)?, ctr: c(ctr)? })
    };
    inner().map_err(|source| NetError::Candle {
        context: "computing the FFB6D loss",
        source: source.into(),
    })
}
