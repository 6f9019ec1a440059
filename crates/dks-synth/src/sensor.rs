//! Sensor realism applied to a rendered frame, each effect switchable (0 = off).
//!
//! Depth (metres, 0 = missing), in this order: Gaussian noise with standard deviation
//! `depth_noise_std_m + depth_noise_z2 · z²` (z in m, `depth_noise_z2` in 1/m, e.g.
//! 0.0015 ≈ a Kinect-like 1.5 mm at 1 m), edge dropout (a pixel whose 4-neighbour
//! depth differs by more than `edge_threshold_m` is set to 0 with probability
//! `edge_dropout`), quantisation to steps of `depth_quant_mm` (mm). RGB: colour
//! jitter (brightness, contrast, saturation and per-channel gains drawn uniformly
//! within ±`color_jitter`), Gaussian blur of `blur_sigma_px`, additive Gaussian noise
//! of `rgb_noise_std` (0–255 units). All random draws come from the given RNG, so a
//! seeded RNG gives reproducible frames. Ground truth (masks, poses) is not touched.

use dks_geom::{DepthMap, Rgb8};
use rand::Rng;
use rand_distr::{Distribution, Normal};

/// Switchable sensor effects; `Default` switches everything off.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SensorConfig {
    /// z-independent depth noise σ (m).
    pub depth_noise_std_m: f64,
    /// Depth noise σ growth: σ(z) = depth_noise_std_m + depth_noise_z2 · z² (1/m).
    pub depth_noise_z2: f64,
    /// Probability of dropping a depth-edge pixel.
    pub edge_dropout: f64,
    /// Depth jump (m) that makes a pixel an edge pixel; 0 → 0.01 m.
    pub edge_threshold_m: f64,
    /// Quantisation step (mm) of the depth (0 = off; the BOP writer still rounds to
    /// `depth_scale`).
    pub depth_quant_mm: f64,
    /// Additive RGB noise σ (0–255 units).
    pub rgb_noise_std: f64,
    /// Gaussian blur σ (pixels).
    pub blur_sigma_px: f64,
    /// Colour jitter amplitude (relative, e.g. 0.1).
    pub color_jitter: f64,
}

impl SensorConfig {
    /// True when every effect is off.
    pub fn is_off(&self) -> bool {
        *self == SensorConfig { edge_threshold_m: self.edge_threshold_m, ..Default::default() }
    }

    /// Checks that every parameter is finite and ≥ 0 and `edge_dropout` ≤ 1.
    pub fn validate(&self) -> Result<(), String> {
        let all = [
            self.depth_noise_std_m,
            self.depth_noise_z2,
            self.edge_dropout,
            self.edge_threshold_m,
            self.depth_quant_mm,
            self.rgb_noise_std,
            self.blur_sigma_px,
            self.color_jitter,
        ];
        if all.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
            return Err("sensor parameters must be finite and >= 0".into());
        }
        if self.edge_dropout > 1.0 || self.color_jitter >= 1.0 {
            return Err("sensor edge_dropout must be <= 1 and color_jitter < 1".into());
        }
        Ok(())
    }
}

/// Applies the depth effects in place.
pub fn apply_depth<R: Rng + ?Sized>(cfg: &SensorConfig, depth: &mut DepthMap, rng: &mut R) {
    let (w, h) = (depth.width, depth.height);
    if cfg.edge_dropout > 0.0 && w > 0 && h > 0 {
        let thr = if cfg.edge_threshold_m > 0.0 { cfg.edge_threshold_m } else { 0.01 } as f32;
        let d = depth.data.clone();
        for v in 0..h {
            for u in 0..w {
                let z = d[v * w + u];
                if z <= 0.0 {
                    continue;
                }
                let mut edge = false;
                for (du, dv) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                    let (x, y) = (u as i64 + du, v as i64 + dv);
                    if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
                        continue;
                    }
                    let zn = d[y as usize * w + x as usize];
                    if zn <= 0.0 || (zn - z).abs() > thr {
                        edge = true;
                    }
                }
                if edge && rng.random::<f64>() < cfg.edge_dropout {
                    depth.data[v * w + u] = 0.0;
                }
            }
        }
    }
    if cfg.depth_noise_std_m > 0.0 || cfg.depth_noise_z2 > 0.0 {
        if let Ok(unit) = Normal::new(0.0f64, 1.0) {
            for z in depth.data.iter_mut().filter(|z| **z > 0.0) {
                let zf = *z as f64;
                let s = cfg.depth_noise_std_m + cfg.depth_noise_z2 * zf * zf;
                // Keep valid pixels valid.
                *z = (zf + s * unit.sample(rng)).max(1e-4) as f32;
            }
        }
    }
    if cfg.depth_quant_mm > 0.0 {
        let q = cfg.depth_quant_mm * 1e-3;
        for z in depth.data.iter_mut().filter(|z| **z > 0.0) {
            *z = (((*z as f64 / q).round() * q).max(q)) as f32;
        }
    }
}

/// Separable Gaussian blur of an interleaved `w × h × 3` float image (clamped edges).
fn blur(img: &mut [f32], w: usize, h: usize, sigma: f64) {
    let r = (3.0 * sigma).ceil().max(1.0) as i64;
    let kern: Vec<f32> =
        (-r..=r).map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32).collect();
    let sum: f32 = kern.iter().sum();
    let kern: Vec<f32> = kern.iter().map(|k| k / sum).collect();
    let mut tmp = vec![0f32; img.len()];
    let (wi, hi) = (w as i64, h as i64);
    // horizontal pass img → tmp, then vertical pass tmp → img
    blur_pass(img, &mut tmp, w, h, &kern, |u, v, d| {
        v * w + (u as i64 + d).clamp(0, wi - 1) as usize
    });
    blur_pass(&tmp, img, w, h, &kern, |u, v, d| (v as i64 + d).clamp(0, hi - 1) as usize * w + u);
}

/// One 1-D pass of [`blur`] over an interleaved `w × h × 3` image:
/// `dst[(v·w + u)·3 + c] = Σ_j kern[j] · src[at(u, v, j − r)·3 + c]` with
/// `r = (kern.len() − 1) / 2` and `at` the (clamped) pixel index at offset `d` along the
/// pass's axis.
fn blur_pass(
    src: &[f32],
    dst: &mut [f32],
    w: usize,
    h: usize,
    kern: &[f32],
    at: impl Fn(usize, usize, i64) -> usize,
) {
    let r = (kern.len() / 2) as i64;
    for v in 0..h {
        for u in 0..w {
            for c in 0..3 {
                let mut a = 0.0;
                for (j, k) in kern.iter().enumerate() {
                    a += k * src[at(u, v, j as i64 - r) * 3 + c];
                }
                dst[(v * w + u) * 3 + c] = a;
            }
        }
    }
}

/// Applies the RGB effects in place.
pub fn apply_rgb<R: Rng + ?Sized>(cfg: &SensorConfig, rgb: &mut Rgb8, rng: &mut R) {
    if cfg.color_jitter <= 0.0 && cfg.blur_sigma_px <= 0.0 && cfg.rgb_noise_std <= 0.0 {
        return;
    }
    let (w, h) = (rgb.width, rgb.height);
    let mut img: Vec<f32> = rgb.data.iter().map(|&x| x as f32).collect();
    if cfg.color_jitter > 0.0 {
        let j = cfg.color_jitter;
        let mut draw = || 1.0 + rng.random_range(-j..=j) as f32;
        let (bright, contrast, sat) = (draw(), draw(), draw());
        let gains = [draw(), draw(), draw()];
        for px in img.chunks_exact_mut(3) {
            let grey = 0.299 * px[0] + 0.587 * px[1] + 0.114 * px[2];
            for c in 0..3 {
                let s = grey + (px[c] - grey) * sat;
                px[c] = ((s - 128.0) * contrast + 128.0) * bright * gains[c];
            }
        }
    }
    if cfg.blur_sigma_px > 0.0 {
        blur(&mut img, w, h, cfg.blur_sigma_px);
    }
    if cfg.rgb_noise_std > 0.0 {
        if let Ok(n) = Normal::new(0.0f32, cfg.rgb_noise_std as f32) {
            for x in img.iter_mut() {
                *x += n.sample(rng);
            }
        }
    }
    for (o, x) in rgb.data.iter_mut().zip(&img) {
        *o = x.round().clamp(0.0, 255.0) as u8;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn step_depth() -> DepthMap {
        // Left half at 0.5 m, right half at 1.0 m.
        let (w, h) = (40, 30);
        let data = (0..w * h).map(|i| if i % w < w / 2 { 0.5 } else { 1.0 }).collect();
        DepthMap { width: w, height: h, data }
    }

    #[test]
    fn depth_noise_grows_with_z_squared() {
        let cfg = SensorConfig { depth_noise_z2: 0.004, ..Default::default() };
        let mut d = step_depth();
        apply_depth(&cfg, &mut d, &mut ChaCha8Rng::seed_from_u64(1));
        let (w, base) = (d.width, step_depth());
        let rms = |near: bool| {
            let e: Vec<f64> = (0..d.data.len())
                .filter(|i| (i % w < w / 2) == near)
                .map(|i| (d.data[i] - base.data[i]) as f64)
                .collect();
            (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt()
        };
        let (r_near, r_far) = (rms(true), rms(false));
        // Expected σ: 0.004·0.25 = 1 mm and 0.004·1 = 4 mm.
        assert!((r_near - 0.001).abs() < 0.0003, "{r_near}");
        assert!((r_far - 0.004).abs() < 0.001, "{r_far}");
    }

    #[test]
    fn edge_dropout_only_hits_edges_and_quantisation_rounds() {
        let cfg = SensorConfig { edge_dropout: 1.0, depth_quant_mm: 2.0, ..Default::default() };
        let mut d = step_depth();
        for z in d.data.iter_mut() {
            *z += 0.0013;
        }
        apply_depth(&cfg, &mut d, &mut ChaCha8Rng::seed_from_u64(2));
        let w = d.width;
        for (i, z) in d.data.iter().enumerate() {
            let u = i % w;
            if u == w / 2 - 1 || u == w / 2 {
                assert_eq!(*z, 0.0, "edge pixel {i} kept");
            } else {
                let mm = *z as f64 * 1000.0;
                assert!((mm / 2.0 - (mm / 2.0).round()).abs() < 1e-3, "{mm} not on a 2 mm step");
                assert!(*z > 0.0);
            }
        }
        let off = SensorConfig::default();
        assert!(off.is_off());
        let mut e = step_depth();
        apply_depth(&off, &mut e, &mut ChaCha8Rng::seed_from_u64(3));
        assert_eq!(e, step_depth());
    }

    #[test]
    fn rgb_effects_are_seeded_and_blur_smooths() {
        let mut img = Rgb8::new(20, 10);
        for v in 0..10 {
            for u in 10..20 {
                img.put(u, v, [200, 100, 50]);
            }
        }
        let cfg = SensorConfig { blur_sigma_px: 1.0, ..Default::default() };
        let mut b = img.clone();
        apply_rgb(&cfg, &mut b, &mut ChaCha8Rng::seed_from_u64(0));
        let r = b.get(10, 5)[0];
        assert!(r > 50 && r < 180, "edge after blur {r}");
        assert_eq!(b.get(0, 5), [0, 0, 0]);
        let cfg = SensorConfig { rgb_noise_std: 5.0, color_jitter: 0.2, ..Default::default() };
        let (mut x, mut y) = (img.clone(), img.clone());
        apply_rgb(&cfg, &mut x, &mut ChaCha8Rng::seed_from_u64(7));
        apply_rgb(&cfg, &mut y, &mut ChaCha8Rng::seed_from_u64(7));
        assert_eq!(x, y);
        assert_ne!(x, img);
        assert!(cfg.validate().is_ok());
        assert!(SensorConfig { edge_dropout: 2.0, ..Default::default() }.validate().is_err());
    }
}
