//! The whole network: image branch, point branch with stage fusions, final fusion, heads.

use candle_core::{Result, Tensor};

use crate::compact::fusion::{FinalFusion, StageFusion};
use crate::compact::heads::Head;
use crate::compact::image::ImageBranch;
use crate::compact::inputs::NetInputs;
use crate::compact::layers::ParamBuilder;
use crate::compact::point::{KnnBlock, Stem};
use crate::compact::NetConfig;

/// Raw network outputs for a batch of B samples × N points (rows b·N + i).
#[derive(Debug)]
pub(crate) struct NetOutput {
    /// Segmentation logits, (B·N, n_classes).
    pub(crate) seg: Tensor,
    /// Centre offsets point − centre (m), (B·N, 3).
    pub(crate) ctr: Tensor,
    /// Keypoint offsets point − keypoint_k (m), (B·N, n_kps·3), keypoint-major per row.
    pub(crate) kp: Tensor,
    /// Fused per-point feature, (B·N, feat_dim).
    pub(crate) feature: Tensor,
}

#[derive(Debug, Clone)]
pub(crate) struct Net {
    image: ImageBranch,
    stem: Stem,
    blocks: Vec<KnnBlock>,
    fusions: Vec<StageFusion>,
    final_fusion: FinalFusion,
    seg: Head,
    ctr: Head,
    kp: Head,
    /// Metres per unit of the offset heads' raw output (1 / xyz_scale), so that offsets
    /// start at object scale.
    offset_unit: f64,
    dec_level: usize,
}

impl Net {
    /// Builds the network; variable names are prefixed `image.`, `point.`, `fusion.`,
    /// `head_seg.`, `head_ctr.`, `head_kp.`.
    pub(crate) fn new(p: &mut ParamBuilder, cfg: &NetConfig) -> Result<Self> {
        let image = ImageBranch::new(p, cfg)?;
        let pc = &cfg.point_channels;
        let stem = Stem::new(p, pc[0])?;
        let mut blocks = Vec::with_capacity(pc.len());
        let mut fusions = Vec::with_capacity(pc.len());
        let mut cin = pc[0];
        for (i, &c) in pc.iter().enumerate() {
            blocks.push(KnnBlock::new(p, &format!("point.block{i}"), cin, c, cfg.knn_k)?);
            fusions.push(StageFusion::new(p, &format!("fusion.stage{i}"), c, cfg.img_channels[i])?);
            cin = c;
        }
        let final_fusion = FinalFusion::new(p, cin, cfg.img_channels[cfg.dec_level], cfg.feat_dim)?;
        let (f, h) = (cfg.feat_dim, cfg.head_hidden);
        Ok(Self {
            image,
            stem,
            blocks,
            fusions,
            final_fusion,
            seg: Head::new(p, "head_seg", f, h, cfg.n_classes)?,
            ctr: Head::new(p, "head_ctr", f, h, 3)?,
            kp: Head::new(p, "head_kp", f, h, cfg.n_kps * 3)?,
            offset_unit: 1.0 / cfg.xyz_scale as f64,
            dec_level: cfg.dec_level,
        })
    }

    /// Forward pass; `train` selects BatchNorm batch statistics (and updates the running ones).
    pub(crate) fn forward_t(&self, x: &NetInputs, train: bool) -> Result<NetOutput> {
        let img = self.image.forward_t(&x.rgb, &x.geometry, train)?;
        let mut f = self.stem.forward_t(&x.point_feats, train)?;
        for (i, (block, fusion)) in self.blocks.iter().zip(&self.fusions).enumerate() {
            f = block.forward_t(&f, &x.knn, &x.rel, train)?;
            let g = img.enc[i].index_select(&x.pix[i], 0)?;
            f = fusion.forward_t(&f, &g, train)?;
        }
        let g = img.dec.index_select(&x.pix[self.dec_level], 0)?;
        let feature = self.final_fusion.forward_t(&f, &g, &x.row_sample, x.b, x.n, train)?;
        Ok(NetOutput {
            seg: self.seg.forward_t(&feature, train)?,
            ctr: (self.ctr.forward_t(&feature, train)? * self.offset_unit)?,
            kp: (self.kp.forward_t(&feature, train)? * self.offset_unit)?,
            feature,
        })
    }
}
