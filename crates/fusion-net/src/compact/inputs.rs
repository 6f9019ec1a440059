//! Samples (the caller's view of one frame), predictions, and their conversion to tensors.

use std::sync::Arc;

use candle_core::{Device, Result as CResult, Tensor};

use crate::compact::config::POINT_CHANNELS;
use crate::compact::image::ImageGeometry;
use crate::compact::point::{REL_IN, STEM_IN};
use crate::compact::NetConfig;
use crate::NetError;

/// One RGB-D frame prepared by the caller.
///
/// All arrays are flat, row-major `Vec`s; N = `points.len() / 9`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Sample {
    /// Image height H (pixels).
    pub height: usize,
    /// Image width W (pixels).
    pub width: usize,
    /// 3×H×W channel-major image, normalised by the caller.
    pub rgb: Vec<f32>,
    /// N×9 point-major: xyz (camera frame, m), rgb (0–1), unit normal.
    pub points: Vec<f32>,
    /// N: index v·W + u of each point's pixel in this H×W image.
    pub pix: Vec<u32>,
    /// N×knn_k point-major neighbour indices into the N points (the point itself first).
    pub knn: Vec<u32>,
    /// N class ids (0 = background); training target, empty for inference.
    pub labels: Vec<u32>,
    /// N×3 point − object centre (m), 0 on background; training target, empty for inference.
    pub ctr_of: Vec<f32>,
    /// N×n_kps×3 point − keypoint_k (m), 0 on background; training target, empty for inference.
    pub kp_of: Vec<f32>,
    /// N per-point offset-loss weights chosen by the caller (e.g. the FPS8 baseline of the
    /// paper's Table 4: 2 on the points nearest each mesh keypoint, 1 on the other
    /// foreground points, 0 on background). Empty = the trainer's rule (DKS weights, or
    /// 1 on foreground / 0 on background). Used only when the trainer runs without DKS.
    pub loss_weights: Vec<f32>,
}

impl Sample {
    /// Number of points N (`points.len() / 9`).
    pub fn n_points(&self) -> usize {
        self.points.len() / POINT_CHANNELS
    }

    /// Checks every length against `cfg`, that all indices are in range and that all
    /// values are finite. `with_targets` also checks `labels`, `ctr_of` and `kp_of`.
    pub fn validate(&self, cfg: &NetConfig, with_targets: bool) -> Result<(), NetError> {
        self.validate_impl(cfg, with_targets)
            .map_err(|reason| NetError::Sample { index: 0, reason })
    }

    fn validate_impl(&self, cfg: &NetConfig, with_targets: bool) -> Result<(), String> {
        let (h, w) = (self.height, self.width);
        if h == 0 || w == 0 {
            return Err(format!("image size {h}×{w} is empty"));
        }
        let hw = h.checked_mul(w).filter(|&x| x <= u32::MAX as usize).ok_or("image too large")?;
        check_len("rgb", self.rgb.len(), 3 * hw)?;
        check_finite("rgb", &self.rgb)?;
        if self.points.is_empty() || self.n_points() * POINT_CHANNELS != self.points.len() {
            return Err(format!(
                "points has {} values, expected a positive multiple of {POINT_CHANNELS}",
                self.points.len()
            ));
        }
        check_finite("points", &self.points)?;
        let n = self.n_points();
        check_len("pix", self.pix.len(), n)?;
        if let Some((i, &p)) = self.pix.iter().enumerate().find(|(_, &p)| p as usize >= hw) {
            return Err(format!("pix[{i}] = {p} is outside the {h}×{w} image"));
        }
        check_len("knn", self.knn.len(), n * cfg.knn_k)?;
        if let Some((i, &j)) = self.knn.iter().enumerate().find(|(_, &j)| j as usize >= n) {
            return Err(format!("knn[{i}] = {j} is not a point index (N = {n})"));
        }
        if with_targets {
            check_len("labels", self.labels.len(), n)?;
            if let Some((i, &l)) =
                self.labels.iter().enumerate().find(|(_, &l)| l as usize >= cfg.n_classes)
            {
                return Err(format!("labels[{i}] = {l} ≥ n_classes = {}", cfg.n_classes));
            }
            check_len("ctr_of", self.ctr_of.len(), n * 3)?;
            check_finite("ctr_of", &self.ctr_of)?;
            check_len("kp_of", self.kp_of.len(), n * cfg.n_kps * 3)?;
            check_finite("kp_of", &self.kp_of)?;
            if !self.loss_weights.is_empty() {
                check_len("loss_weights", self.loss_weights.len(), n)?;
                if let Some((i, &w)) = self
                    .loss_weights
                    .iter()
                    .enumerate()
                    .find(|(_, &w)| !(w.is_finite() && w >= 0.0))
                {
                    return Err(format!("loss_weights[{i}] = {w} is not a finite weight ≥ 0"));
                }
            }
        }
        Ok(())
    }
}

fn check_len(name: &str, got: usize, want: usize) -> Result<(), String> {
    if got == want {
        Ok(())
    } else {
        Err(format!("{name} has {got} values, expected {want}"))
    }
}

fn check_finite(name: &str, v: &[f32]) -> Result<(), String> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(format!("{name}[{i}] = {} is not finite", v[i])),
        None => Ok(()),
    }
}

/// Validates a batch: non-empty, every sample valid, all of the same H, W and N.
pub(crate) fn validate_batch(
    samples: &[Sample],
    cfg: &NetConfig,
    with_targets: bool,
) -> Result<(), NetError> {
    let first = samples.first().ok_or_else(|| NetError::Batch("empty batch".into()))?;
    for (index, s) in samples.iter().enumerate() {
        s.validate_impl(cfg, with_targets).map_err(|reason| NetError::Sample { index, reason })?;
        if (s.height, s.width, s.n_points()) != (first.height, first.width, first.n_points()) {
            return Err(NetError::Batch(format!(
                "sample {index} is {}×{} with {} points, sample 0 is {}×{} with {} points",
                s.height,
                s.width,
                s.n_points(),
                first.height,
                first.width,
                first.n_points()
            )));
        }
    }
    Ok(())
}

/// Network input tensors for a batch of B samples × N points.
#[derive(Debug)]
pub(crate) struct NetInputs {
    pub(crate) b: usize,
    pub(crate) n: usize,
    /// (B·H·W, 3) image, pixel-major (row b·H·W + v·W + u).
    pub(crate) rgb: Tensor,
    /// Gather indices of the image branch.
    pub(crate) geometry: ImageGeometry,
    /// (B·N, 12) stem inputs, see [`STEM_IN`].
    pub(crate) point_feats: Tensor,
    /// B·N·k neighbour rows b·N + j, point-major.
    pub(crate) knn: Arc<Vec<u32>>,
    /// (B·N) u32: sample index b of every row.
    pub(crate) row_sample: Tensor,
    /// (B·N·k, 5) relative position codes, see [`REL_IN`].
    pub(crate) rel: Tensor,
    /// Per image stage i: (B·N) u32 rows b·h_i·w_i + (v ≫ (i+1))·w_i + (u ≫ (i+1)).
    pub(crate) pix: Vec<Tensor>,
}

/// Builds the input tensors of an already validated batch.
pub(crate) fn build_inputs(samples: &[Sample], cfg: &NetConfig) -> CResult<NetInputs> {
    let dev = Device::Cpu;
    let b = samples.len();
    let (h, w) = samples.first().map(|s| (s.height, s.width)).unwrap_or((0, 0));
    let n = samples.first().map(Sample::n_points).unwrap_or(0);
    let k = cfg.knn_k;
    let scale = cfg.xyz_scale;
    let geometry = ImageGeometry::new(b, h, w, cfg.n_stages(), cfg.dec_level)?;
    let sizes = geometry.sizes.clone();

    let mut rgb = Vec::with_capacity(b * 3 * h * w);
    let mut feats = Vec::with_capacity(b * n * STEM_IN);
    let mut knn = Vec::with_capacity(b * n * k);
    let mut rel = Vec::with_capacity(b * n * k * REL_IN);
    let mut pix: Vec<Vec<u32>> = vec![Vec::with_capacity(b * n); sizes.len()];
    for (bi, s) in samples.iter().enumerate() {
        let hw = h * w;
        for px in 0..hw {
            rgb.extend_from_slice(&[s.rgb[px], s.rgb[hw + px], s.rgb[2 * hw + px]]);
        }
        let pts = |i: usize| &s.points[i * POINT_CHANNELS..(i + 1) * POINT_CHANNELS];
        let mut mean = [0f64; 3];
        for i in 0..n {
            for c in 0..3 {
                mean[c] += pts(i)[c] as f64;
            }
        }
        let mean = mean.map(|m| (m / n as f64) as f32);
        for i in 0..n {
            let p = pts(i);
            feats.extend((0..3).map(|c| (p[c] - mean[c]) * scale));
            feats.extend_from_slice(&p[0..3]);
            feats.extend_from_slice(&p[3..9]);
            for &j in &s.knn[i * k..(i + 1) * k] {
                knn.push((bi * n) as u32 + j);
                let q = pts(j as usize);
                let d = [(q[0] - p[0]) * scale, (q[1] - p[1]) * scale, (q[2] - p[2]) * scale];
                rel.extend_from_slice(&d);
                rel.push((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt());
                rel.push(1.0);
            }
            let (v, u) = (s.pix[i] as usize / w, s.pix[i] as usize % w);
            for (si, &(hs, ws)) in sizes.iter().enumerate() {
                let sh = si + 1;
                pix[si].push((bi * hs * ws + (v >> sh) * ws + (u >> sh)) as u32);
            }
        }
    }
    Ok(NetInputs {
        b,
        n,
        rgb: Tensor::from_vec(rgb, (b * h * w, 3), &dev)?,
        geometry,
        point_feats: Tensor::from_vec(feats, (b * n, STEM_IN), &dev)?,
        knn: Arc::new(knn),
        row_sample: Tensor::from_vec(
            (0..b * n).map(|r| (r / n) as u32).collect::<Vec<_>>(),
            b * n,
            &dev,
        )?,
        rel: Tensor::from_vec(rel, (b * n * k, REL_IN), &dev)?,
        pix: pix.into_iter().map(|p| Tensor::from_vec(p, b * n, &dev)).collect::<CResult<_>>()?,
    })
}
