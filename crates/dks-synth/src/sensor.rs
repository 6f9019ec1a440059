//! Sensor realism applied to a rendered frame, each effect switchable (0 = off).
//!
//! Depth (metres, 0 = missing), in this order: lateral edge warping (a depth-edge pixel
//! takes the depth of a random pixel within `edge_warp_px`), edge dropout (a pixel whose
//! 4-neighbour depth differs by more than `edge_threshold_m` is set to 0 with
//! probability `edge_dropout`), grazing-angle dropout (surface normal from the depth
//! gradient more than `grazing_deg` from the viewing ray), smooth blob-shaped holes
//! (`hole_fraction` of the valid pixels, blobs about `noise_cell_px` wide), Gaussian
//! noise with standard deviation `depth_noise_std_m + depth_noise_z2 · z²` (z in m,
//! `depth_noise_z2` in 1/m, e.g. 0.0015 ≈ a Kinect-like 1.5 mm at 1 m), smooth
//! (value-noise) offsets up to ±`smooth_noise_m`, quantisation to steps of
//! `depth_quant_mm` (mm). [`SensorConfig::structured_light`] is a preset for the
//! Kinect / Xtion-class cameras of YCB-Video and LineMOD. RGB: colour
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
    /// Amplitude (m) of smooth, spatially correlated depth offsets (value noise with
    /// cells of `noise_cell_px`); each pixel moves by at most this much.
    pub smooth_noise_m: f64,
    /// Expected fraction of valid depth pixels removed as smooth blob-shaped holes.
    pub hole_fraction: f64,
    /// Cell size (pixels) of the smooth noise and the holes; 0 → 16.
    pub noise_cell_px: f64,
    /// Drop pixels whose surface normal is more than this many degrees from the viewing
    /// ray (0 = off; real structured-light sensors lose such pixels beyond ≈ 75–85°).
    pub grazing_deg: f64,
    /// A depth-edge pixel takes the depth of a random pixel at most this many pixels
    /// away (lateral noise at silhouettes; 0 = off).
    pub edge_warp_px: f64,
}

impl SensorConfig {
    /// A structured-light (Kinect v1 / Asus Xtion) sensor as documented in the
    /// sim-to-real literature: σ = 0.5 mm + 1.2 mm·z², smooth offsets of ±2 mm, 1 % blob
    /// holes, edge dropout and 1-px edge warping, grazing-angle loss beyond 80°, 1 mm
    /// quantisation; mild RGB blur, noise and colour jitter.
    pub fn structured_light() -> Self {
        SensorConfig {
            depth_noise_std_m: 0.0005,
            depth_noise_z2: 0.0012,
            edge_dropout: 0.5,
            edge_threshold_m: 0.02,
            depth_quant_mm: 1.0,
            rgb_noise_std: 2.0,
            blur_sigma_px: 0.5,
            color_jitter: 0.1,
            smooth_noise_m: 0.002,
            hole_fraction: 0.01,
            noise_cell_px: 16.0,
            grazing_deg: 80.0,
            edge_warp_px: 1.0,
        }
    }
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
            self.smooth_noise_m,
            self.hole_fraction,
            self.noise_cell_px,
            self.grazing_deg,
            self.edge_warp_px,
        ];
        if all.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
            return Err("sensor parameters must be finite and >= 0".into());
        }
        if self.edge_dropout > 1.0 || self.color_jitter >= 1.0 || self.hole_fraction > 1.0 {
            return Err(
                "sensor edge_dropout and hole_fraction must be <= 1, color_jitter < 1".into()
            );
        }
        if self.grazing_deg >= 90.0 || self.edge_warp_px > 16.0 {
            return Err("sensor grazing_deg must be < 90 and edge_warp_px <= 16".into());
        }
        Ok(())
    }
}

/// Per pixel: valid and a 4-neighbour is missing or more than `thr` (m) away in depth.
fn edge_pixels(d: &[f32], w: usize, h: usize, thr: f32) -> Vec<bool> {
    let mut out = vec![false; d.len()];
    for v in 0..h {
        for u in 0..w {
            let z = d[v * w + u];
            if z <= 0.0 {
                continue;
            }
            for (du, dv) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                let (x, y) = (u as i64 + du, v as i64 + dv);
                if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
                    continue;
                }
                let zn = d[y as usize * w + x as usize];
                if zn <= 0.0 || (zn - z).abs() > thr {
                    out[v * w + u] = true;
                }
            }
        }
    }
    out
}

/// Smooth value noise in [0, 1] over a `w × h` image: uniform values on a grid of
/// `cell`-pixel cells, interpolated bilinearly with a smoothstep (row-major H×W).
pub fn value_noise<R: Rng + ?Sized>(w: usize, h: usize, cell: f64, rng: &mut R) -> Vec<f32> {
    let cell = if cell > 0.0 { cell } else { 16.0 };
    let (gw, gh) = ((w as f64 / cell).ceil() as usize + 2, (h as f64 / cell).ceil() as usize + 2);
    let grid: Vec<f32> = (0..gw * gh).map(|_| rng.random::<f32>()).collect();
    let mut out = Vec::with_capacity(w * h);
    let s = |t: f64| (t * t * (3.0 - 2.0 * t)) as f32;
    for v in 0..h {
        let gy = v as f64 / cell;
        let (y0, ty) = (gy.floor() as usize, s(gy.fract()));
        for u in 0..w {
            let gx = u as f64 / cell;
            let (x0, tx) = (gx.floor() as usize, s(gx.fract()));
            let g = |x: usize, y: usize| grid[y * gw + x];
            let a = g(x0, y0) + (g(x0 + 1, y0) - g(x0, y0)) * tx;
            let b = g(x0, y0 + 1) + (g(x0 + 1, y0 + 1) - g(x0, y0 + 1)) * tx;
            out.push(a + (b - a) * ty);
        }
    }
    out
}

/// Applies the depth effects in place; `fx` is the focal length in pixels (for the
/// grazing-angle test).
pub fn apply_depth<R: Rng + ?Sized>(
    cfg: &SensorConfig,
    depth: &mut DepthMap,
    fx: f64,
    rng: &mut R,
) {
    let (w, h) = (depth.width, depth.height);
    if w == 0 || h == 0 {
        return;
    }
    let thr = if cfg.edge_threshold_m > 0.0 { cfg.edge_threshold_m } else { 0.01 } as f32;
    if cfg.edge_warp_px > 0.0 {
        let d = depth.data.clone();
        let r = cfg.edge_warp_px.round().max(1.0) as i64;
        for (i, e) in edge_pixels(&d, w, h, thr).into_iter().enumerate() {
            if e {
                let (u, v) = ((i % w) as i64, (i / w) as i64);
                let x = (u + rng.random_range(-r..=r)).clamp(0, w as i64 - 1) as usize;
                let y = (v + rng.random_range(-r..=r)).clamp(0, h as i64 - 1) as usize;
                depth.data[i] = d[y * w + x];
            }
        }
    }
    if cfg.edge_dropout > 0.0 {
        for (i, e) in edge_pixels(&depth.data.clone(), w, h, thr).into_iter().enumerate() {
            if e && rng.random::<f64>() < cfg.edge_dropout {
                depth.data[i] = 0.0;
            }
        }
    }
    if cfg.grazing_deg > 0.0 {
        // A pixel spans z / fx metres, so the surface slope is |∇z| · fx / z: the tangent
        // of the normal's angle to the optical axis (close to the viewing ray's angle
        // near the image centre).
        let tan_max = cfg.grazing_deg.to_radians().tan() as f32;
        let f = fx as f32;
        let d = depth.data.clone();
        for v in 1..h.saturating_sub(1) {
            for u in 1..w - 1 {
                let i = v * w + u;
                let (z, l, r, t, b) = (d[i], d[i - 1], d[i + 1], d[i - w], d[i + w]);
                if z <= 0.0 || l <= 0.0 || r <= 0.0 || t <= 0.0 || b <= 0.0 {
                    continue;
                }
                let (gx, gy) = ((r - l) * 0.5, (b - t) * 0.5);
                // Depth jumps are edges, not surfaces.
                if gx.abs() > thr || gy.abs() > thr {
                    continue;
                }
                if (gx * gx + gy * gy).sqrt() * f / z > tan_max {
                    depth.data[i] = 0.0;
                }
            }
        }
    }
    if cfg.hole_fraction > 0.0 {
        let n = value_noise(w, h, cfg.noise_cell_px, rng);
        // Bilinear value noise is not uniform; map the fraction through its empirical
        // quantile so that the expected hole fraction is as asked.
        let mut sorted = n.clone();
        sorted.sort_by(f32::total_cmp);
        let q = ((cfg.hole_fraction * sorted.len() as f64) as usize).min(sorted.len() - 1);
        let cut = if cfg.hole_fraction >= 1.0 { f32::INFINITY } else { sorted[q] };
        for (z, x) in depth.data.iter_mut().zip(&n) {
            if *x < cut {
                *z = 0.0;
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
    if cfg.smooth_noise_m > 0.0 {
        let n = value_noise(w, h, cfg.noise_cell_px, rng);
        let a = cfg.smooth_noise_m as f32;
        for (z, x) in depth.data.iter_mut().zip(&n) {
            if *z > 0.0 {
                *z = (*z + a * (2.0 * x - 1.0)).max(1e-4);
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
        apply_depth(&cfg, &mut d, 100.0, &mut ChaCha8Rng::seed_from_u64(1));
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
        apply_depth(&cfg, &mut d, 100.0, &mut ChaCha8Rng::seed_from_u64(2));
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
        apply_depth(&off, &mut e, 100.0, &mut ChaCha8Rng::seed_from_u64(3));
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

    fn plane(w: usize, h: usize, z: impl Fn(usize, usize) -> f32) -> DepthMap {
        let data = (0..w * h).map(|i| z(i % w, i / w)).collect();
        DepthMap { width: w, height: h, data }
    }

    #[test]
    fn holes_have_the_asked_fraction_and_are_blobs() {
        let cfg = SensorConfig { hole_fraction: 0.1, noise_cell_px: 8.0, ..Default::default() };
        let (w, h) = (160, 120);
        let mut d = plane(w, h, |_, _| 0.8);
        apply_depth(&cfg, &mut d, 100.0, &mut ChaCha8Rng::seed_from_u64(4));
        let holes = d.data.iter().filter(|z| **z == 0.0).count() as f64 / (w * h) as f64;
        assert!((holes - 0.1).abs() < 0.01, "hole fraction {holes}");
        // Blobs: the right neighbour of a hole is mostly a hole too (0.1 if independent).
        let (mut both, mut n) = (0usize, 0usize);
        for i in 0..w * h - 1 {
            if d.data[i] == 0.0 && i % w != w - 1 {
                n += 1;
                both += usize::from(d.data[i + 1] == 0.0);
            }
        }
        assert!(both as f64 / n as f64 > 0.7, "{both}/{n}");
        assert!(d.data.iter().all(|z| *z == 0.0 || *z == 0.8));
    }

    #[test]
    fn grazing_surfaces_are_dropped_and_frontal_ones_kept() {
        let cfg = SensorConfig { grazing_deg: 80.0, edge_threshold_m: 0.05, ..Default::default() };
        let fx = 1000.0;
        for (deg, dropped) in [(30.0f64, false), (70.0, false), (86.0, true)] {
            // A plane whose depth grows by tan(deg) · z / fx per pixel along u.
            let slope = deg.to_radians().tan() / fx;
            let mut d = plane(40, 30, |u, _| (0.5 * (1.0 + slope).powi(u as i32)) as f32);
            apply_depth(&cfg, &mut d, fx, &mut ChaCha8Rng::seed_from_u64(5));
            let inner = (1..29).flat_map(|v| (1..39).map(move |u| v * 40 + u));
            let zeros = inner.clone().filter(|&i| d.data[i] == 0.0).count();
            let all = inner.count();
            if dropped {
                assert_eq!(zeros, all, "{deg}°");
            } else {
                assert_eq!(zeros, 0, "{deg}°");
            }
        }
    }

    #[test]
    fn smooth_noise_is_bounded_and_correlated() {
        let cfg = SensorConfig { smooth_noise_m: 0.004, ..Default::default() };
        let mut d = plane(64, 48, |_, _| 1.0);
        apply_depth(&cfg, &mut d, 100.0, &mut ChaCha8Rng::seed_from_u64(6));
        let off: Vec<f32> = d.data.iter().map(|z| z - 1.0).collect();
        assert!(off.iter().all(|o| o.abs() <= 0.004 + 1e-6));
        let spread = off.iter().fold(0f32, |a, o| a.max(o.abs()));
        assert!(spread > 0.001, "{spread}");
        let step = off
            .chunks_exact(64)
            .flat_map(|row| row.windows(2).map(|p| (p[1] - p[0]).abs()))
            .fold(0f32, f32::max);
        assert!(step < 0.0015, "neighbour step {step}");
    }

    #[test]
    fn edge_warp_moves_only_edge_pixels_to_nearby_depths() {
        let cfg = SensorConfig { edge_warp_px: 2.0, ..Default::default() };
        let base = step_depth();
        let mut d = base.clone();
        apply_depth(&cfg, &mut d, 100.0, &mut ChaCha8Rng::seed_from_u64(8));
        let w = d.width;
        let mut changed = 0;
        for (i, (a, b)) in d.data.iter().zip(&base.data).enumerate() {
            if a != b {
                changed += 1;
                let u = i % w;
                assert!(u == w / 2 - 1 || u == w / 2, "non-edge pixel {i} changed");
                assert!(*a == 0.5 || *a == 1.0);
            }
        }
        assert!(changed > 0);
        assert!(SensorConfig::structured_light().validate().is_ok());
        assert!(SensorConfig { grazing_deg: 95.0, ..Default::default() }.validate().is_err());
    }
}
