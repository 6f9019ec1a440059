//! RGB → point fusion.
//!
//! Stage fusion: the image feature at each point's pixel (gathered at the stage's stride)
//! and the point feature go through a shared MLP on their concatenation,
//! (B·N, c_pt) ⊕ (B·N, c_img) → (B·N, c_pt). Final fusion: [last point feature, its
//! per-sample max over all points (global context, broadcast back to every point),
//! decoder image feature at level dec_level] → (B·N, feat_dim).

use candle_core::{Result, Tensor};

use crate::compact::layers::{MixBnRelu, ParamBuilder};

/// One encoder-stage fusion, (B·N, c_pt) ⊕ (B·N, c_img) → (B·N, c_pt).
#[derive(Debug, Clone)]
pub(crate) struct StageFusion(MixBnRelu);

impl StageFusion {
    pub(crate) fn new(p: &mut ParamBuilder, name: &str, c_pt: usize, c_img: usize) -> Result<Self> {
        Ok(Self(MixBnRelu::new(p, name, &[c_pt, c_img], c_pt)?))
    }

    pub(crate) fn forward_t(&self, pt: &Tensor, img: &Tensor, train: bool) -> Result<Tensor> {
        self.0.forward_t(&[pt, img], train)
    }
}

/// Final fusion to the `feat_dim`-wide per-point feature.
#[derive(Debug, Clone)]
pub(crate) struct FinalFusion(MixBnRelu);

impl FinalFusion {
    pub(crate) fn new(
        p: &mut ParamBuilder,
        c_pt: usize,
        c_img: usize,
        feat_dim: usize,
    ) -> Result<Self> {
        Ok(Self(MixBnRelu::new(p, "fusion.final", &[c_pt, c_pt, c_img], feat_dim)?))
    }

    /// `pt` (B·N, c_pt), `img` (B·N, c_img); `row_sample` (B·N) u32 = sample of each row;
    /// `b` samples of `n` points → (B·N, feat_dim).
    pub(crate) fn forward_t(
        &self,
        pt: &Tensor,
        img: &Tensor,
        row_sample: &Tensor,
        b: usize,
        n: usize,
        train: bool,
    ) -> Result<Tensor> {
        let c = pt.dim(1)?;
        let global = pt.reshape((b, n, c))?.max(1)?; // (B, C)
                                                     // Mix the B global vectors first, then copy them to the rows (cheaper than mixing
                                                     // B·N copies; the copy's backward is an index_add).
        let g = self.0.term(1, &global)?.index_select(row_sample, 0)?;
        let pre = ((self.0.term(0, pt)? + self.0.term(2, img)?)? + g)?;
        self.0.finish(&pre, train)
    }
}
