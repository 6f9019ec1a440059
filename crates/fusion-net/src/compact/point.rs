//! Point branch: per-point stem and RandLA-flavoured KNN blocks.
//!
//! All tensors are row-major matrices over the B·N points of a batch ((B·N, C)); neighbour
//! indices are global rows (b·N + j), so one gather serves the whole batch.

use std::sync::Arc;

use candle_core::{Result, Tensor};

use crate::compact::layers::{MixBnRelu, ParamBuilder, RowBn};
use crate::compact::ops::KnnMaxPool;

/// Per-point input channels built by [`crate::compact::inputs`]: centred xyz · xyz_scale (3),
/// absolute xyz in m (3), rgb (3), normal (3).
pub(crate) const STEM_IN: usize = 12;
/// Relative-position code per neighbour: (x_j − x_i)·xyz_scale (3), its norm (1) and a
/// constant 1 (so the position weight also carries the MLP bias).
pub(crate) const REL_IN: usize = 5;

/// Local aggregation over the k self-neighbourhoods.
///
/// out_i = ReLU(BN(W_post · max_j ReLU(W_f f_j + W_p r_ij)) + W_sc f_i), where j runs over
/// the k neighbours of i (i itself first) and r_ij is the relative position code. This
/// equals a shared MLP on the concatenation [f_j, r_ij] followed by max pooling; `W_f f`
/// is computed once per point, and gather + add + ReLU + max run fused
/// ([`KnnMaxPool`]), without a (B·N·k, C) temporary.
#[derive(Debug, Clone)]
pub(crate) struct KnnBlock {
    feat: Tensor,
    pos: Tensor,
    post: Tensor,
    bn: RowBn,
    shortcut: Tensor,
    k: usize,
}

impl KnnBlock {
    pub(crate) fn new(
        p: &mut ParamBuilder,
        name: &str,
        din: usize,
        dout: usize,
        k: usize,
    ) -> Result<Self> {
        Ok(Self {
            feat: p.weight(&format!("{name}.feat"), din, dout, din + REL_IN)?,
            pos: p.weight(&format!("{name}.pos"), REL_IN, dout, din + REL_IN)?,
            post: p.weight(&format!("{name}.post"), dout, dout, dout)?,
            bn: p.batch_norm(&format!("{name}.bn"), dout)?,
            shortcut: p.weight(&format!("{name}.shortcut"), din, dout, din)?,
            k,
        })
    }

    /// `f` (B·N, din), `knn` B·N·k global rows (point-major), `rel` (B·N·k, 5) → (B·N, dout).
    pub(crate) fn forward_t(
        &self,
        f: &Tensor,
        knn: &Arc<Vec<u32>>,
        rel: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let g = f.matmul(&self.feat.t()?)?;
        let pooled = KnnMaxPool::apply(&g, rel, &self.pos, knn.clone(), self.k)?;
        let main = self.bn.forward_t(&pooled.matmul(&self.post.t()?)?, train)?;
        (main + f.matmul(&self.shortcut.t()?)?)?.relu()
    }
}

/// Stem (12 → point_channels[0]), Linear + BN + ReLU.
#[derive(Debug, Clone)]
pub(crate) struct Stem(MixBnRelu);

impl Stem {
    pub(crate) fn new(p: &mut ParamBuilder, dout: usize) -> Result<Self> {
        Ok(Self(MixBnRelu::new(p, "point.stem", &[STEM_IN], dout)?))
    }
    pub(crate) fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.0.forward_t(&[x], train)
    }
}
