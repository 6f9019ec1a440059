//! A tiny synthetic RGB-D scene generator for tests, benchmarks and smoke runs: one
//! sphere "object" in front of a background plane, seen by a pinhole camera.
//!
//! Not a data set: it exists so the network can be exercised end to end (shapes, a short
//! training run, timings) without any file. Everything is deterministic in `seed`.

use rand::Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::compact::{NetConfig, Sample};
use crate::NetError;

/// Sphere radius (m).
const RADIUS: f32 = 0.08;
/// Depth of the background plane (m).
const PLANE_Z: f32 = 1.2;

/// Object-frame keypoint directions (cube corners); keypoint k = centre + 0.06 m · dir_k.
fn keypoint(c: [f32; 3], k: usize) -> [f32; 3] {
    let s = 0.06 / 3f32.sqrt();
    let sx = if k & 1 == 0 { -s } else { s };
    let sy = if k & 2 == 0 { -s } else { s };
    let sz = if k & 4 == 0 { -s } else { s };
    // Beyond 8 keypoints repeat the corners at a larger radius.
    let m = 1.0 + (k / 8) as f32;
    [c[0] + m * sx, c[1] + m * sy, c[2] + m * sz]
}

/// One synthetic frame of `height`×`width` pixels with `n_points` sampled points,
/// `cfg.knn_k` brute-force neighbours (self first) and all training targets.
///
/// The sphere has class `1 + seed % (n_classes − 1)`; its centre moves with `seed`.
/// RGB is normalised as (c − 0.5)/0.25.
pub fn scene(
    cfg: &NetConfig,
    height: usize,
    width: usize,
    n_points: usize,
    seed: u64,
) -> Result<Sample, NetError> {
    cfg.validate()?;
    if height == 0 || width == 0 || n_points == 0 {
        return Err(NetError::Batch(format!(
            "empty toy scene {height}×{width}, {n_points} points"
        )));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let class = 1 + (seed % (cfg.n_classes as u64 - 1)) as u32;
    let (fx, cx, cy) = (0.9 * width as f32, width as f32 / 2.0, height as f32 / 2.0);
    let c: [f32; 3] =
        [rng.random_range(-0.08..0.08), rng.random_range(-0.06..0.06), rng.random_range(0.8..1.0)];
    let tint: [f32; 3] = [0.8, 0.25 + 0.1 * class as f32 % 0.6, 0.2];

    // Casts the ray of pixel (u, v): (point, normal, colour, is_object).
    let cast = |u: f32, v: f32| -> ([f32; 3], [f32; 3], [f32; 3], bool) {
        let d = [(u - cx) / fx, (v - cy) / fx, 1.0];
        let a = d[0] * d[0] + d[1] * d[1] + 1.0;
        let b = -2.0 * (d[0] * c[0] + d[1] * c[1] + d[2] * c[2]);
        let cc = c[0] * c[0] + c[1] * c[1] + c[2] * c[2] - RADIUS * RADIUS;
        let disc = b * b - 4.0 * a * cc;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / (2.0 * a);
            let p = [t * d[0], t * d[1], t * d[2]];
            let nrm = [(p[0] - c[0]) / RADIUS, (p[1] - c[1]) / RADIUS, (p[2] - c[2]) / RADIUS];
            let shade = 0.6 + 0.4 * (-nrm[2]).max(0.0);
            (p, nrm, tint.map(|x| x * shade), true)
        } else {
            let p = [PLANE_Z * d[0], PLANE_Z * d[1], PLANE_Z];
            let checker = ((p[0] * 20.0).floor() as i64 + (p[1] * 20.0).floor() as i64) & 1;
            let g = if checker == 0 { 0.35 } else { 0.55 };
            (p, [0.0, 0.0, -1.0], [g, g, g + 0.05], false)
        }
    };

    let hw = height * width;
    let mut rgb = vec![0f32; 3 * hw];
    for v in 0..height {
        for u in 0..width {
            let (_, _, col, _) = cast(u as f32 + 0.5, v as f32 + 0.5);
            for ch in 0..3 {
                rgb[ch * hw + v * width + u] = (col[ch] - 0.5) / 0.25;
            }
        }
    }

    let nk = cfg.n_kps;
    let mut points = Vec::with_capacity(n_points * 9);
    let mut pix = Vec::with_capacity(n_points);
    let mut labels = Vec::with_capacity(n_points);
    let mut ctr_of = Vec::with_capacity(n_points * 3);
    let mut kp_of = Vec::with_capacity(n_points * nk * 3);
    for i in 0..n_points {
        // Every third point is drawn inside the object's image disc so it is well covered.
        let (u, v) = if i % 3 == 0 {
            let r = RADIUS * fx / c[2];
            let (pu, pv) = (c[0] / c[2] * fx + cx, c[1] / c[2] * fx + cy);
            (
                (pu + rng.random_range(-r..r)).clamp(0.0, width as f32 - 1.0) as usize,
                (pv + rng.random_range(-r..r)).clamp(0.0, height as f32 - 1.0) as usize,
            )
        } else {
            (rng.random_range(0..width), rng.random_range(0..height))
        };
        let (p, nrm, col, obj) = cast(u as f32 + 0.5, v as f32 + 0.5);
        points.extend_from_slice(&p);
        points.extend_from_slice(&col);
        points.extend_from_slice(&nrm);
        pix.push((v * width + u) as u32);
        labels.push(if obj { class } else { 0 });
        if obj {
            ctr_of.extend((0..3).map(|j| p[j] - c[j]));
            for k in 0..nk {
                let kp = keypoint(c, k);
                kp_of.extend((0..3).map(|j| p[j] - kp[j]));
            }
        } else {
            ctr_of.extend([0.0; 3]);
            kp_of.extend(std::iter::repeat_n(0.0, nk * 3));
        }
    }
    let knn = brute_force_knn(&points, n_points, cfg.knn_k);
    Ok(Sample {
        height,
        width,
        rgb,
        points,
        pix,
        knn,
        labels,
        ctr_of,
        kp_of,
        loss_weights: Vec::new(),
    })
}

/// k nearest neighbours of every point (itself first, then by distance, ties by index);
/// when N < k the list is padded by repeating the farthest one. `points` is N×9.
pub fn brute_force_knn(points: &[f32], n: usize, k: usize) -> Vec<u32> {
    let mut out = Vec::with_capacity(n * k);
    let mut order: Vec<(f32, u32)> = Vec::with_capacity(n);
    for i in 0..n {
        let p = &points[i * 9..i * 9 + 3];
        order.clear();
        for j in 0..n {
            let q = &points[j * 9..j * 9 + 3];
            let d = if i == j {
                -1.0
            } else {
                (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)
            };
            order.push((d, j as u32));
        }
        let cmp = |a: &(f32, u32), b: &(f32, u32)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        let kk = k.min(n);
        if kk < n {
            order.select_nth_unstable_by(kk, cmp);
        }
        order[..kk].sort_by(cmp);
        out.extend(order[..kk].iter().map(|x| x.1));
        let last = order[kk - 1].1;
        out.extend(std::iter::repeat_n(last, k - kk));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn toy_scene_is_valid_and_has_both_classes() {
        let mut cfg = NetConfig::tiny(3);
        cfg.knn_k = 8;
        let s = scene(&cfg, 24, 32, 90, 7).unwrap();
        s.validate(&cfg, true).unwrap();
        let fg = s.labels.iter().filter(|&&l| l > 0).count();
        assert!(fg > 5 && fg < 90, "{fg} foreground points");
        // Self first, neighbours sorted by distance.
        for i in 0..90 {
            assert_eq!(s.knn[i * 8] as usize, i);
        }
        // Offsets are consistent: point − ctr_of is the same centre for every fg point.
        let fgi: Vec<usize> = (0..90).filter(|&i| s.labels[i] > 0).collect();
        let centre = |i: usize| [0, 1, 2].map(|j| s.points[i * 9 + j] - s.ctr_of[i * 3 + j]);
        let c0 = centre(fgi[0]);
        for &i in &fgi {
            let ci = centre(i);
            assert!((0..3).all(|j| (ci[j] - c0[j]).abs() < 1e-5));
        }
        assert_eq!(scene(&cfg, 24, 32, 90, 7).unwrap(), s);
        assert!(scene(&cfg, 0, 32, 90, 7).is_err());
    }

    #[test]
    fn knn_pads_small_clouds() {
        let pts: Vec<f32> =
            (0..3).flat_map(|i| [i as f32, 0., 0., 0., 0., 0., 0., 0., 1.]).collect();
        assert_eq!(brute_force_knn(&pts, 3, 4), vec![0, 1, 2, 2, 1, 0, 2, 2, 2, 1, 0, 0]);
    }
}
