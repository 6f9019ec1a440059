//! Image branch: a small strided CNN encoder with a nearest-upsampling decoder.
//!
//! Feature maps are stored **pixel-major** as (B·h·w, C) matrices (row b·h·w + y·w + x),
//! the same layout as the point features, so per-point pixel gathers are a plain
//! `index_select`. 3×3 convolutions are computed as gather (im2col via `index_select`
//! with precomputed tap indices, out-of-image taps reading an appended zero row) followed
//! by a matmul. Compared with candle 0.11's `conv2d` this is several times faster on CPU
//! for these narrow maps (its stride-1 input gradient via `conv_transpose2d` took
//! 0.4–0.9 s for a 48→16-channel 60×80 layer), and it sidesteps two candle gaps: the
//! stride-2 backward bug on maps whose height and width differ in parity (15×20 from
//! 120×160) and the missing backward of bilinear/non-integer upsampling.
//!
//! Encoder stage `i` (3×3 stride 2, padding 1, + BN + ReLU) gives img_channels[i]
//! channels at h_i × w_i, h_0 = ⌈H/2⌉, h_{i+1} = ⌈h_i/2⌉ (pixel stride 2^(i+1)). The
//! decoder walks back up: d_last = e_last, d_i = Conv3×3BnRelu(cat(up2(d_{i+1}), e_i)) (the concatenation is never built:
//! one weight per part),
//! img_channels[i] channels, ending at level `dec_level` (stride 2^(dec_level+1)). `up2` is nearest-neighbour ×2,
//! cropped to h_i × w_i.

use candle_core::{Device, Result, Tensor};

use crate::compact::layers::{Conv3x3BnRelu, ParamBuilder};
use crate::compact::NetConfig;

/// Precomputed gather indices of the image branch for B images of H×W pixels.
#[derive(Debug)]
pub(crate) struct ImageGeometry {
    /// (h_i, w_i) of encoder stage i.
    pub(crate) sizes: Vec<(usize, usize)>,
    /// Stride-2 taps of encoder stage i: (B·h_i·w_i·9) rows into the zero-padded input
    /// (B·h_{i−1}·w_{i−1} + 1 rows, h_{−1} = H).
    enc: Vec<Tensor>,
    /// Stride-1 taps at level dec_level + i: (B·h·w·9) rows into B·h·w + 1.
    dec: Vec<Tensor>,
    /// Nearest ×2 upsampling from level dec_level + i + 1 to dec_level + i: (B·h·w) rows
    /// into the coarser map.
    up: Vec<Tensor>,
}

/// 3×3, padding 1 tap indices: for output pixel (b, y, x) and tap t = 3·(dy+1) + (dx+1),
/// the row b·h·w + (s·y+dy)·w + (s·x+dx) of the input, or B·h·w (the zero row) outside
/// the image. Returns the indices and the output size (⌊(h−1)/s⌋+1, ⌊(w−1)/s⌋+1).
pub(crate) fn conv_taps(b: usize, h: usize, w: usize, s: usize) -> (Vec<u32>, usize, usize) {
    let (ho, wo) = ((h - 1) / s + 1, (w - 1) / s + 1);
    let zero = (b * h * w) as u32;
    let mut idx = Vec::with_capacity(b * ho * wo * 9);
    for bi in 0..b {
        for y in 0..ho {
            for x in 0..wo {
                for dy in [-1i64, 0, 1] {
                    for dx in [-1i64, 0, 1] {
                        let (iy, ix) = ((s * y) as i64 + dy, (s * x) as i64 + dx);
                        idx.push(if iy < 0 || ix < 0 || iy >= h as i64 || ix >= w as i64 {
                            zero
                        } else {
                            (bi * h * w + iy as usize * w + ix as usize) as u32
                        });
                    }
                }
            }
        }
    }
    (idx, ho, wo)
}

/// Nearest ×2 upsampling rows: fine pixel (b, y, x) of an h×w map reads coarse pixel
/// (b, y/2, x/2) of an hc×wc map.
fn up_rows(b: usize, h: usize, w: usize, hc: usize, wc: usize) -> Vec<u32> {
    let mut idx = Vec::with_capacity(b * h * w);
    for bi in 0..b {
        for y in 0..h {
            for x in 0..w {
                idx.push((bi * hc * wc + (y / 2).min(hc - 1) * wc + (x / 2).min(wc - 1)) as u32);
            }
        }
    }
    idx
}

impl ImageGeometry {
    pub(crate) fn new(
        b: usize,
        height: usize,
        width: usize,
        n_stages: usize,
        dec_level: usize,
    ) -> Result<Self> {
        let dev = Device::Cpu;
        let t = |v: Vec<u32>| {
            let n = v.len();
            Tensor::from_vec(v, n, &dev)
        };
        let (mut h, mut w) = (height, width);
        let mut sizes = Vec::with_capacity(n_stages);
        let mut enc = Vec::with_capacity(n_stages);
        for _ in 0..n_stages {
            let (idx, ho, wo) = conv_taps(b, h, w, 2);
            enc.push(t(idx)?);
            sizes.push((ho, wo));
            (h, w) = (ho, wo);
        }
        let mut dec = Vec::new();
        let mut up = Vec::new();
        for i in dec_level..n_stages.saturating_sub(1) {
            let ((h, w), (hc, wc)) = (sizes[i], sizes[i + 1]);
            dec.push(t(conv_taps(b, h, w, 1).0)?);
            up.push(t(up_rows(b, h, w, hc, wc))?);
        }
        Ok(Self { sizes, enc, dec, up })
    }
}

/// Encoder and decoder feature maps of one batch, pixel-major.
#[derive(Debug)]
pub(crate) struct ImageFeatures {
    /// Encoder maps e_i, (B·h_i·w_i, img_channels[i]).
    pub(crate) enc: Vec<Tensor>,
    /// Decoder output at level dec_level, (B·h·w, img_channels[dec_level]).
    pub(crate) dec: Tensor,
}

#[derive(Debug, Clone)]
pub(crate) struct ImageBranch {
    enc: Vec<Conv3x3BnRelu>,
    /// `dec[i]` produces d_{dec_level + i}.
    dec: Vec<Conv3x3BnRelu>,
    dec_level: usize,
}

impl ImageBranch {
    pub(crate) fn new(p: &mut ParamBuilder, cfg: &NetConfig) -> Result<Self> {
        let ch = &cfg.img_channels;
        let mut enc = Vec::with_capacity(ch.len());
        let mut cin = 3;
        for (i, &c) in ch.iter().enumerate() {
            enc.push(Conv3x3BnRelu::new(p, &format!("image.enc{i}"), &[cin], c)?);
            cin = c;
        }
        let mut dec = Vec::with_capacity(ch.len().saturating_sub(1));
        for i in cfg.dec_level..ch.len().saturating_sub(1) {
            dec.push(Conv3x3BnRelu::new(p, &format!("image.dec{i}"), &[ch[i + 1], ch[i]], ch[i])?);
        }
        Ok(Self { enc, dec, dec_level: cfg.dec_level })
    }

    /// `rgb` (B·H·W, 3) pixel-major → encoder and decoder maps.
    pub(crate) fn forward_t(
        &self,
        rgb: &Tensor,
        geo: &ImageGeometry,
        train: bool,
    ) -> Result<ImageFeatures> {
        let mut enc = Vec::with_capacity(self.enc.len());
        let mut x = rgb.clone();
        for (stage, taps) in self.enc.iter().zip(&geo.enc) {
            x = stage.forward_t(&[&x], taps, train)?;
            enc.push(x.clone());
        }
        let mut d = x;
        for i in (0..self.dec.len()).rev() {
            let up = d.index_select(&geo.up[i], 0)?;
            let skip = &enc[self.dec_level + i];
            d = self.dec[i].forward_t(&[&up, skip], &geo.dec[i], train)?;
        }
        Ok(ImageFeatures { enc, dec: d })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::compact::layers::im2col_conv;
    use candle_core::Var;

    /// Reference: candle's conv2d on (B, C, H, W); ours on the pixel-major matrix.
    fn compare_with_candle(h: usize, w: usize, s: usize) {
        let dev = Device::Cpu;
        let (b, cin, cout) = (2, 3, 4);
        let x = Tensor::rand(-1f32, 1f32, (b, cin, h, w), &dev).unwrap();
        let k = Tensor::rand(-1f32, 1f32, (cout, cin, 3, 3), &dev).unwrap();
        let want = x.conv2d(&k, 1, s, 1, 1).unwrap(); // (B, cout, ho, wo)
        let xp = x.permute((0, 2, 3, 1)).unwrap().reshape((b * h * w, cin)).unwrap();
        // Our weight layout: (cout, 9·cin), column tap·cin + c.
        let wk = k.permute((0, 2, 3, 1)).unwrap().reshape((cout, 9 * cin)).unwrap();
        let (taps, ho, wo) = conv_taps(b, h, w, s);
        let taps = Tensor::from_vec(taps, b * ho * wo * 9, &dev).unwrap();
        let got = im2col_conv(&xp, &taps, &wk).unwrap(); // (B·ho·wo, cout)
        let want = want.permute((0, 2, 3, 1)).unwrap().reshape((b * ho * wo, cout)).unwrap();
        let diff = (got - want).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-5, "{h}×{w} stride {s}");
    }

    #[test]
    fn gather_convolution_matches_candle_conv2d() {
        for &(h, w) in &[(15, 20), (8, 8), (7, 5), (1, 3)] {
            compare_with_candle(h, w, 2);
            compare_with_candle(h, w, 1);
        }
    }

    /// The conv is linear in its input: the gradient of Σ r ⊙ conv(x) at element j is
    /// exactly f(e_j). Checked on the 15×20 shape of candle's stride-2 backward bug.
    #[test]
    fn gather_convolution_gradient_is_exact_on_odd_even_maps() {
        let dev = Device::Cpu;
        let (h, w, c) = (15usize, 20usize, 2usize);
        let (taps, ho, wo) = conv_taps(1, h, w, 2);
        let taps = Tensor::from_vec(taps, ho * wo * 9, &dev).unwrap();
        let wk = Tensor::rand(-1f32, 1f32, (3, 9 * c), &dev).unwrap();
        let r = Tensor::rand(-1f32, 1f32, (ho * wo, 3), &dev).unwrap();
        let f = |x: &Tensor| (im2col_conv(x, &taps, &wk).unwrap() * &r).unwrap().sum_all().unwrap();
        let x = Var::from_tensor(&Tensor::rand(-1f32, 1f32, (h * w, c), &dev).unwrap()).unwrap();
        let g = f(x.as_tensor()).backward().unwrap();
        let g = g.get(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for &j in &[0usize, 1, 39, 40, 20 * 14 * 2 + 1, h * w * c - 1] {
            let mut e = vec![0f32; h * w * c];
            e[j] = 1.0;
            let fj = f(&Tensor::from_vec(e, (h * w, c), &dev).unwrap()).to_scalar::<f32>().unwrap();
            assert!((fj - g[j]).abs() < 1e-4, "element {j}: {fj} vs {}", g[j]);
        }
    }

    #[test]
    fn upsampling_rows_repeat_and_crop() {
        // Coarse 2×3 → fine 3×5 (odd target: cropped ×2).
        assert_eq!(up_rows(1, 3, 5, 2, 3), vec![0, 0, 1, 1, 2, 0, 0, 1, 1, 2, 3, 3, 4, 4, 5]);
        let g = ImageGeometry::new(2, 120, 160, 3, 0).unwrap();
        assert_eq!(g.sizes, vec![(60, 80), (30, 40), (15, 20)]);
        assert_eq!(g.enc[2].dims(), &[2 * 15 * 20 * 9]);
        assert_eq!(g.up[1].dims(), &[2 * 30 * 40]);
        assert_eq!(g.dec[0].dims(), &[2 * 60 * 80 * 9]);
        let g = ImageGeometry::new(2, 120, 160, 3, 1).unwrap();
        assert_eq!((g.dec.len(), g.up.len()), (1, 1));
        assert_eq!(g.up[0].dims(), &[2 * 30 * 40]);
    }
}
