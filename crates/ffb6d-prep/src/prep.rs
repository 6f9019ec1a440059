//! FFB6D's test-time input pipeline (`ffb6d/datasets/ycb/ycb_dataset.py::get_item`,
//! without depth completion) from decoded images to the network's point inputs:
//! normals ([`crate::normalspeed`]), back-projection, `choose` sampling, the 9-channel
//! point features and the index pyramid ([`crate::pyramid`]).
//!
//! **`choose` semantics.** FFB6D takes the valid-depth pixels (`depth > 0`) in
//! ascending `v·W + u` order; a frame with fewer than 400 is skipped. With more than
//! `N` valid pixels it keeps a uniformly random subset of `N` (a shuffled 0/1 mask) and
//! then shuffles their order; otherwise it wrap-pads the ascending list to `N`
//! (`np.pad(…, 'wrap')`: the first `N mod n_valid` pixels appear once more than the
//! others) and shuffles. We reproduce exactly these distributions, but not numpy's
//! random stream: our draws come from a seeded ChaCha8 generator, so a given `seed`
//! does not give FFB6D's points. Use [`prepare_ffb6d_from_choose`] to replay a known
//! `choose`.

use dks_geom::{DepthMap, Intrinsics, Rgb8};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::normalspeed::{depth_to_mm_ffb6d, normals_at_mm, NormalSpeedParams};
use crate::pyramid::{IndexPyramid, PyramidConfig};
use point_sampling::{check_depth, check_rgb, valid_pixels, SampleError};

/// FFB6D skips frames with fewer valid-depth pixels than this.
pub const FFB6D_MIN_VALID_PIXELS: usize = 400;

/// Configuration of [`prepare_ffb6d`]. [`Default`] is FFB6D's YCB-Video test
/// configuration: 12,800 points (480·640/24), the normalSpeed call
/// `(5, 2000, 20, False)` and the 4-level pyramid.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ffb6dConfig {
    /// Points per frame `N`.
    pub n_points: usize,
    /// Frames with fewer valid-depth pixels are rejected.
    pub min_valid_pixels: usize,
    /// Normal estimation parameters.
    pub normals: NormalSpeedParams,
    /// Index pyramid shape.
    pub pyramid: PyramidConfig,
}

impl Default for Ffb6dConfig {
    fn default() -> Self {
        Ffb6dConfig {
            n_points: 12_800,
            min_valid_pixels: FFB6D_MIN_VALID_PIXELS,
            normals: NormalSpeedParams::default(),
            pyramid: PyramidConfig::default(),
        }
    }
}

/// One frame prepared like FFB6D's loader; every per-point vector has `N` entries in
/// sampling order (level `i` of the pyramid = the first `N_i` points).
#[derive(Debug, Clone, PartialEq)]
pub struct Ffb6dInput {
    /// Source pixel `v·W + u` of each point (FFB6D `choose`).
    pub choose: Vec<u32>,
    /// Camera-frame position (m), `x = (u − cx)·z/fx`, `y = (v − cy)·z/fy`.
    pub xyz: Vec<[f32; 3]>,
    /// Colour R, G, B as raw 0–255 values (FFB6D does not normalise).
    pub rgb: Vec<[f32; 3]>,
    /// normalSpeed normal (camera frame; 0 at borders, beyond 2 m and at
    /// discontinuities; not exactly unit after the median blur).
    pub normals: Vec<[f32; 3]>,
    /// RandLA-Net and fusion indices.
    pub pyramid: IndexPyramid,
}

impl Ffb6dInput {
    /// Number of points `N`.
    pub fn len(&self) -> usize {
        self.choose.len()
    }

    /// True when there are no points.
    pub fn is_empty(&self) -> bool {
        self.choose.is_empty()
    }

    /// FFB6D's `cld_rgb_nrm`: `[9 × N]` row-major, rows x, y, z (m), r, g, b (0–255),
    /// nx, ny, nz.
    pub fn cld_rgb_nrm(&self) -> Vec<f32> {
        let n = self.len();
        let mut out = vec![0f32; 9 * n];
        for i in 0..n {
            for c in 0..3 {
                out[c * n + i] = self.xyz[i][c];
                out[(3 + c) * n + i] = self.rgb[i][c];
                out[(6 + c) * n + i] = self.normals[i][c];
            }
        }
        out
    }
}

/// FFB6D's sampling of `n` entries of `valid` (see the module docs): a uniformly random
/// ordered subset when `valid.len() > n`, else the wrap-padded list, shuffled.
/// Returns nothing when `valid` is empty or `n = 0`.
pub fn ffb6d_choose<R: Rng + ?Sized>(valid: &[u32], n: usize, rng: &mut R) -> Vec<u32> {
    if valid.len() > n && n > 0 {
        return choose_subset(valid.to_vec(), n, rng);
    }
    choose_wrapped(valid, n, rng)
}

/// [`ffb6d_choose`] of an owned `valid` (no copy of it).
fn ffb6d_choose_owned<R: Rng + ?Sized>(valid: Vec<u32>, n: usize, rng: &mut R) -> Vec<u32> {
    if valid.len() > n && n > 0 {
        return choose_subset(valid, n, rng);
    }
    choose_wrapped(&valid, n, rng)
}

/// `n < valid.len()` entries: a partial Fisher–Yates shuffle is a uniform subset in
/// uniform random order, the same distribution as FFB6D's mask shuffle followed by
/// an order shuffle.
fn choose_subset<R: Rng + ?Sized>(mut valid: Vec<u32>, n: usize, rng: &mut R) -> Vec<u32> {
    let (picked, _) = valid.partial_shuffle(rng, n);
    picked.to_vec()
}

/// `n ≥ valid.len()` entries: the wrap-padded list, shuffled.
fn choose_wrapped<R: Rng + ?Sized>(valid: &[u32], n: usize, rng: &mut R) -> Vec<u32> {
    if valid.is_empty() || n == 0 {
        return Vec::new();
    }
    let mut v: Vec<u32> = (0..n).map(|i| valid[i % valid.len()]).collect();
    v.shuffle(rng);
    v
}

/// The whole preprocessing of one frame (depth in m, RGB, intrinsics of the same
/// size): valid pixels, `choose` ([`ffb6d_choose`], ChaCha8 seeded with `seed`),
/// back-projection, normalSpeed normals, RGB, and the index pyramid.
///
/// Errors: size mismatches, invalid intrinsics, fewer than `cfg.min_valid_pixels`
/// valid pixels (or none), `n_points = 0`, and a pyramid that cannot be built
/// (too few points per level).
pub fn prepare_ffb6d(
    depth: &DepthMap,
    rgb: &Rgb8,
    k: &Intrinsics,
    cfg: &Ffb6dConfig,
    seed: u64,
) -> Result<Ffb6dInput, SampleError> {
    check_depth(depth, k)?;
    check_rgb(depth, rgb)?;
    if cfg.n_points == 0 {
        return Err(SampleError::ZeroPoints);
    }
    let valid = valid_pixels(depth, f32::INFINITY);
    if valid.is_empty() {
        return Err(SampleError::NoValidDepth);
    }
    if valid.len() < cfg.min_valid_pixels {
        return Err(SampleError::TooFewValidPixels { got: valid.len(), min: cfg.min_valid_pixels });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let choose = ffb6d_choose_owned(valid, cfg.n_points, &mut rng);
    prepare_ffb6d_from_choose(depth, rgb, k, cfg, choose)
}

/// As [`prepare_ffb6d`] with a given `choose` (pixel indices `v·W + u`, e.g. FFB6D's
/// own); `cfg.n_points` and `cfg.min_valid_pixels` are not used.
///
/// Errors: size mismatches, invalid intrinsics, a pixel outside the image, a pixel
/// without valid depth, too few points for the pyramid.
pub fn prepare_ffb6d_from_choose(
    depth: &DepthMap,
    rgb: &Rgb8,
    k: &Intrinsics,
    cfg: &Ffb6dConfig,
    choose: Vec<u32>,
) -> Result<Ffb6dInput, SampleError> {
    check_depth(depth, k)?;
    check_rgb(depth, rgb)?;
    let (w, h) = (depth.width, depth.height);
    let n_pixels = w * h;
    for &c in &choose {
        let z = *depth
            .data
            .get(c as usize)
            .ok_or(SampleError::CandidateOutOfRange { index: c, n_pixels })?;
        if !DepthMap::is_valid_value(z) {
            return Err(SampleError::NoValidDepth);
        }
    }
    // Back-projection exactly as `backproject_depth`, but only where needed (the
    // sampled pixels and the fusion grids).
    let pixel_xyz = |u: usize, v: usize| {
        let z = depth.data[v * w + u];
        if DepthMap::is_valid_value(z) {
            let q = k.backproject(u as f64, v as f64, z as f64);
            [q.x as f32, q.y as f32, q.z as f32]
        } else {
            [0.0; 3]
        }
    };
    let xyz: Vec<[f32; 3]> =
        choose.iter().map(|&c| pixel_xyz(c as usize % w, c as usize / w)).collect();
    let (normals, pyramid) = rayon::join(
        || {
            let mm = depth_to_mm_ffb6d(depth);
            normals_at_mm(&mm, w, h, k.fx as f32, k.fy as f32, &cfg.normals, &choose)
        },
        || IndexPyramid::build_with(&xyz, w, h, k, &cfg.pyramid, pixel_xyz),
    );
    let (normals, pyramid) = (normals?, pyramid?);
    let rgb_f: Vec<[f32; 3]> = choose
        .iter()
        .map(|&c| {
            let i = c as usize * 3;
            [0, 1, 2].map(|ch| f32::from(rgb.data[i + ch]))
        })
        .collect();
    Ok(Ffb6dInput { choose, xyz, rgb: rgb_f, normals, pyramid })
}

#[cfg(test)]
mod tests {
    use super::*;
    use point_sampling::backproject_depth;

    #[test]
    fn choose_subset_and_wrap_padding() {
        let valid: Vec<u32> = (0..50).map(|i| i * 3).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let c = ffb6d_choose(&valid, 20, &mut rng);
        let mut s = c.clone();
        s.sort_unstable();
        s.dedup();
        assert_eq!(s.len(), 20);
        assert!(s.iter().all(|p| valid.contains(p)));
        // Wrap padding: 120 = 2·50 + 20, so the first 20 valid pixels appear 3 times.
        let c = ffb6d_choose(&valid, 120, &mut rng);
        for (i, v) in valid.iter().enumerate() {
            let cnt = c.iter().filter(|&&x| x == *v).count();
            assert_eq!(cnt, if i < 20 { 3 } else { 2 }, "pixel {v}");
        }
        // … in shuffled order (not the periodic sequence).
        assert_ne!(c[..50], valid[..]);
        assert!(ffb6d_choose(&[], 5, &mut rng).is_empty());
    }

    #[test]
    fn prepare_small_frame() {
        let (w, h) = (80, 60);
        let k = Intrinsics { fx: 70.0, fy: 70.0, cx: 39.5, cy: 29.5, width: w, height: h };
        let mut d = DepthMap::new(w, h);
        let mut rgb = Rgb8::new(w, h);
        for v in 0..h {
            for u in 0..w {
                d.data[v * w + u] = if (u + v) % 11 == 0 { 0.0 } else { 0.9 + 0.002 * v as f32 };
                rgb.put(u, v, [u as u8, v as u8, 7]);
            }
        }
        let cfg = Ffb6dConfig { n_points: 1536, ..Ffb6dConfig::default() };
        let a = prepare_ffb6d(&d, &rgb, &k, &cfg, 5).unwrap();
        assert_eq!(a, prepare_ffb6d(&d, &rgb, &k, &cfg, 5).unwrap());
        assert_eq!(a.len(), 1536);
        assert_eq!(a.pyramid.n_points, vec![1536, 384, 96, 24, 6]);
        let all = backproject_depth(&d, &k).unwrap();
        let nm = crate::normalspeed::normal_map_ffb6d(&d, &k, &cfg.normals).unwrap();
        let f = a.cld_rgb_nrm();
        for (i, &c) in a.choose.iter().enumerate() {
            let c = c as usize;
            assert!(d.data[c] > 0.0);
            assert_eq!(a.xyz[i], all[c]);
            assert_eq!(a.normals[i], nm[c]);
            assert_eq!(a.rgb[i], [(c % w) as f32, (c / w) as f32, 7.0]);
            assert_eq!(f[i], all[c][0]);
            assert_eq!(f[4 * 1536 + i], (c / w) as f32);
            assert_eq!(f[8 * 1536 + i], nm[c][2]);
        }
        let few = Ffb6dConfig { min_valid_pixels: 10_000, ..cfg.clone() };
        assert!(matches!(
            prepare_ffb6d(&d, &rgb, &k, &few, 5),
            Err(SampleError::TooFewValidPixels { .. })
        ));
        let bad = prepare_ffb6d_from_choose(&d, &rgb, &k, &cfg, vec![0; 1536]);
        assert_eq!(bad.unwrap_err(), SampleError::NoValidDepth);
    }
}
