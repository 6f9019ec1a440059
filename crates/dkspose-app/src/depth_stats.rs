//! Statistics of a depth sensor, measured on frames with ground truth: how much depth
//! is missing at object outlines and inside objects, how far the measured depth lies
//! from the depth rendered from the GT poses, and how noisy flat background is. They
//! compare a sensor model (dks-synth's) with the real cameras of a dataset.
//!
//! Per frame, every GT object is rendered at its GT pose with the frame's intrinsics
//! (dks-synth's rasteriser). Pixels within [`BAND_PX`] (Chebyshev) of an object's
//! rendered outline form the edge band (both sides of the outline); object pixels
//! outside it are the interior. Residuals are `measured − rendered` on interior pixels
//! where both have depth, so they include GT pose errors on real data. Plane noise:
//! least-squares planes `z = a·u + b·v + c` over 7×7 windows (stride 7) of background
//! pixels that all have depth; the RMS residual of each window, median over windows.

use std::collections::HashMap;

use dks_geom::Mesh;
use dks_synth::raster::{render, RenderInstance, RenderOptions};
use rgbd_io::Frame;
use serde::Serialize;

/// Half-width (pixels) of the band around object outlines.
pub const BAND_PX: usize = 2;
/// Side (pixels) of the plane-fit windows.
pub const PLANE_WIN: usize = 7;

/// Pooled statistics over frames. Fractions in [0, 1]; lengths in millimetres.
#[derive(Debug, Clone, Default, Serialize)]
pub struct DepthStats {
    pub frames: usize,
    /// Fraction of all pixels without depth.
    pub hole_fraction: f64,
    /// Fraction of edge-band pixels without depth.
    pub edge_hole_fraction: f64,
    /// Fraction of interior object pixels without depth.
    pub interior_hole_fraction: f64,
    /// Median of `measured − rendered` on interior pixels (mm).
    pub residual_median_mm: f64,
    /// Robust standard deviation (1.4826 · median absolute deviation) of it (mm).
    pub residual_sigma_mm: f64,
    /// Median RMS residual of background plane fits (mm).
    pub plane_noise_mm: f64,
    /// Pixels behind each figure: edge band, interior, residual samples, windows.
    pub n_edge: usize,
    pub n_interior: usize,
    pub n_residual: usize,
    pub n_windows: usize,
}

/// Accumulates [`DepthStats`] frame by frame.
#[derive(Debug, Default)]
pub struct DepthStatsAcc {
    frames: usize,
    pixels: usize,
    holes: usize,
    edge: (usize, usize),
    interior: (usize, usize),
    residuals: Vec<f64>,
    plane_rms: Vec<f64>,
}

/// [`crate::eval::median`], `NaN` when empty.
fn median(v: &mut [f64]) -> f64 {
    crate::eval::median(v).unwrap_or(f64::NAN)
}

/// RMS residual (m) of the least-squares plane through `(u, v, z)` samples.
fn plane_rms(s: &[(f64, f64, f64)]) -> Option<f64> {
    let n = s.len() as f64;
    let (mu, mv, mz) = s.iter().fold((0.0, 0.0, 0.0), |a, p| (a.0 + p.0, a.1 + p.1, a.2 + p.2));
    let (mu, mv, mz) = (mu / n, mv / n, mz / n);
    let (mut suu, mut suv, mut svv, mut suz, mut svz) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for &(u, v, z) in s {
        let (du, dv, dz) = (u - mu, v - mv, z - mz);
        suu += du * du;
        suv += du * dv;
        svv += dv * dv;
        suz += du * dz;
        svz += dv * dz;
    }
    let det = suu * svv - suv * suv;
    if det.abs() < 1e-12 {
        return None;
    }
    let a = (suz * svv - svz * suv) / det;
    let b = (svz * suu - suz * suv) / det;
    let ss: f64 = s
        .iter()
        .map(|&(u, v, z)| {
            let r = z - mz - a * (u - mu) - b * (v - mv);
            r * r
        })
        .sum();
    // Three fitted parameters.
    Some((ss / (n - 3.0).max(1.0)).sqrt())
}

impl DepthStatsAcc {
    /// Adds one frame; `meshes` maps object ids to their meshes (model frame, m).
    /// Returns `false` (frame skipped) when a GT object has no mesh.
    pub fn add(&mut self, frame: &Frame, meshes: &HashMap<u32, Mesh>) -> bool {
        let k = &frame.intrinsics;
        let mut inst = Vec::new();
        for (i, g) in frame.gt.iter().enumerate() {
            let Some(mesh) = meshes.get(&g.obj_id) else { return false };
            inst.push(RenderInstance { mesh, pose: g.pose, instance_id: (i + 1) as u16 });
        }
        let opts = RenderOptions { cull_backfaces: false, ..Default::default() };
        let r = render(k, &inst, &opts);
        let (w, h) = (k.width, k.height);
        let d = &frame.depth.data;
        if d.len() != w * h || r.instance.len() != w * h {
            return false;
        }
        let id = &r.instance;
        let mut outline = vec![false; w * h];
        for v in 0..h {
            for u in 0..w {
                let i = v * w + u;
                if id[i] == 0 {
                    continue;
                }
                let nb = [(u > 0).then(|| i - 1), (u + 1 < w).then(|| i + 1)]
                    .into_iter()
                    .chain([(v > 0).then(|| i - w), (v + 1 < h).then(|| i + w)])
                    .flatten();
                if nb.into_iter().any(|j| id[j] != id[i]) {
                    outline[i] = true;
                }
            }
        }
        let mut band = vec![false; w * h];
        let b = BAND_PX as i64;
        for (i, _) in outline.iter().enumerate().filter(|(_, o)| **o) {
            let (u, v) = ((i % w) as i64, (i / w) as i64);
            for y in (v - b).max(0)..=(v + b).min(h as i64 - 1) {
                for x in (u - b).max(0)..=(u + b).min(w as i64 - 1) {
                    band[y as usize * w + x as usize] = true;
                }
            }
        }
        self.frames += 1;
        self.pixels += w * h;
        for i in 0..w * h {
            let hole = d[i] <= 0.0;
            self.holes += usize::from(hole);
            if band[i] {
                self.edge.0 += usize::from(hole);
                self.edge.1 += 1;
            } else if id[i] > 0 {
                self.interior.0 += usize::from(hole);
                self.interior.1 += 1;
                if !hole && r.depth.data[i] > 0.0 {
                    self.residuals.push(f64::from(d[i] - r.depth.data[i]) * 1e3);
                }
            }
        }
        let s = PLANE_WIN;
        for v0 in (0..h.saturating_sub(s - 1)).step_by(s) {
            for u0 in (0..w.saturating_sub(s - 1)).step_by(s) {
                let mut pts = Vec::with_capacity(s * s);
                for v in v0..v0 + s {
                    for u in u0..u0 + s {
                        let i = v * w + u;
                        if id[i] == 0 && !band[i] && d[i] > 0.0 {
                            pts.push((u as f64, v as f64, f64::from(d[i])));
                        }
                    }
                }
                if pts.len() == s * s {
                    if let Some(rms) = plane_rms(&pts) {
                        self.plane_rms.push(rms * 1e3);
                    }
                }
            }
        }
        true
    }

    /// The pooled statistics so far.
    pub fn finish(&self) -> DepthStats {
        let frac = |(a, n): (usize, usize)| if n > 0 { a as f64 / n as f64 } else { f64::NAN };
        let mut res = self.residuals.clone();
        let med = median(&mut res);
        let mut dev: Vec<f64> = res.iter().map(|r| (r - med).abs()).collect();
        let mut planes = self.plane_rms.clone();
        DepthStats {
            frames: self.frames,
            hole_fraction: frac((self.holes, self.pixels)),
            edge_hole_fraction: frac(self.edge),
            interior_hole_fraction: frac(self.interior),
            residual_median_mm: med,
            residual_sigma_mm: 1.4826 * median(&mut dev),
            plane_noise_mm: median(&mut planes),
            n_edge: self.edge.1,
            n_interior: self.interior.1,
            n_residual: self.residuals.len(),
            n_windows: self.plane_rms.len(),
        }
    }
}

impl DepthStats {
    /// One markdown table row: `| label | … |`.
    pub fn markdown_row(&self, label: &str) -> String {
        format!(
            "| {label} | {} | {:.3} | {:.3} | {:.3} | {:+.2} | {:.2} | {:.2} |",
            self.frames,
            self.hole_fraction,
            self.edge_hole_fraction,
            self.interior_hole_fraction,
            self.residual_median_mm,
            self.residual_sigma_mm,
            self.plane_noise_mm
        )
    }

    /// The header matching [`DepthStats::markdown_row`].
    pub fn markdown_header() -> &'static str {
        "| data | frames | holes (all) | holes (edge band) | holes (object interior) | residual median (mm) | residual σ (mm) | plane noise (mm) |\n|---|---:|---:|---:|---:|---:|---:|---:|"
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dks_geom::{DepthMap, Intrinsics, Pose, Rgb8};
    use nalgebra::{Matrix3, Vector3};
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    #[test]
    fn known_noise_and_holes_are_measured() {
        let k = Intrinsics { fx: 200.0, fy: 200.0, cx: 79.5, cy: 59.5, width: 160, height: 120 };
        let cube = dks_synth::objects::cube_sphere(0.05, 1);
        let pose = Pose::new(Matrix3::identity(), Vector3::new(0.0, 0.0, 0.6));
        let opts = RenderOptions { cull_backfaces: false, ..Default::default() };
        let r = render(&k, &[RenderInstance { mesh: &cube, pose, instance_id: 1 }], &opts);
        // Background: a plane at 1 m; 2 mm Gaussian noise everywhere; every 10th
        // interior pixel missing.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let n = Normal::new(0.0f32, 0.002).unwrap_or_else(|e| panic!("{e}"));
        let data: Vec<f32> = (0..160 * 120)
            .map(|i| {
                let z = if r.instance[i] > 0 { r.depth.data[i] } else { 1.0 };
                if r.instance[i] > 0 && i % 10 == 0 {
                    0.0
                } else {
                    z + n.sample(&mut rng)
                }
            })
            .collect();
        let frame = Frame {
            scene_id: 0,
            im_id: 0,
            rgb: Rgb8::new(160, 120),
            depth: DepthMap { width: 160, height: 120, data },
            intrinsics: k,
            gt: vec![rgbd_io::GtInstance {
                obj_id: 7,
                gt_index: 0,
                pose,
                mask_visib: None,
                visib_fract: None,
            }],
        };
        let mut acc = DepthStatsAcc::default();
        assert!(!acc.add(&frame, &HashMap::new()), "a frame without meshes is skipped");
        let meshes: HashMap<u32, Mesh> = [(7, cube.clone())].into();
        assert!(acc.add(&frame, &meshes));
        let s = acc.finish();
        assert_eq!(s.frames, 1);
        assert!((s.residual_sigma_mm - 2.0).abs() < 0.2, "σ {}", s.residual_sigma_mm);
        assert!(s.residual_median_mm.abs() < 0.2, "median {}", s.residual_median_mm);
        // RMS about a fitted plane: σ·sqrt((49 − 3)/49) ... divided by (n − 3) → ≈ σ.
        assert!((s.plane_noise_mm - 2.0).abs() < 0.3, "plane {}", s.plane_noise_mm);
        assert!((s.interior_hole_fraction - 0.1).abs() < 0.03, "{}", s.interior_hole_fraction);
        assert!(s.n_windows > 100 && s.n_edge > 50 && s.n_interior > 100);
        assert!(DepthStats::markdown_header().contains("plane noise"));
    }
}
