//! Random but well-formed FFB6D samples (images, clouds, index pyramids, targets) for
//! tests and benchmarks: every index lies in its valid range, so the network runs, but
//! nothing is geometrically meaningful.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::train::Ffb6dSample;
use super::Ffb6dConfig;
use crate::NetError;

/// A random sample of `h × w` pixels (multiples of 8) and `n` points (`n ≥ 256`, a
/// multiple of 256 keeps every level exact) for `cfg`, drawn from ChaCha8(`seed`).
/// About a third of the points get a random foreground class, the rest background;
/// offsets are uniform in ±0.1 m.
pub fn random_sample(
    cfg: &Ffb6dConfig,
    h: usize,
    w: usize,
    n: usize,
    seed: u64,
) -> Result<Ffb6dSample, NetError> {
    if !h.is_multiple_of(8) || !w.is_multiple_of(8) || h == 0 || w == 0 || n / 256 == 0 {
        return Err(NetError::Config(format!(
            "random FFB6D sample: {h}x{w} must be positive multiples of 8 and N = {n} ≥ 256"
        )));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let k = cfg.k_n;
    let ni = super::level_sizes(n);
    let mut idx = |len: usize, bound: usize| -> Vec<u32> {
        (0..len).map(|_| rng.random_range(0..bound as u32)).collect()
    };
    let choose = idx(n, h * w);
    let mut cld_nei_idx = Vec::new();
    let mut cld_sub_idx = Vec::new();
    let mut cld_interp_idx = Vec::new();
    let mut r2p_ds = Vec::new();
    let mut p2r_ds = Vec::new();
    let ds = [4usize, 8, 8, 8];
    for i in 0..4 {
        cld_nei_idx.push(idx(ni[i] * k, ni[i]));
        cld_sub_idx.push(idx(ni[i + 1] * k, ni[i]));
        cld_interp_idx.push(idx(ni[i], ni[i + 1]));
        let g = (h / ds[i]) * (w / ds[i]);
        r2p_ds.push(idx(ni[i + 1] * k, g));
        p2r_ds.push(idx(g, ni[i + 1]));
    }
    let us = [4usize, 2, 2];
    let mut r2p_up = Vec::new();
    let mut p2r_up = Vec::new();
    for j in 0..3 {
        let g = (h / us[j]) * (w / us[j]);
        r2p_up.push(idx(ni[3 - j] * k, g));
        p2r_up.push(idx(g, ni[3 - j]));
    }
    let rgb: Vec<f32> = (0..3 * h * w).map(|_| rng.random_range(0.0f32..255.0)).collect();
    let xyz0: Vec<f32> =
        (0..n * 3)
            .map(|i| {
                if i % 3 == 2 {
                    rng.random_range(0.5f32..1.5)
                } else {
                    rng.random_range(-0.3..0.3)
                }
            })
            .collect();
    let mut cld = vec![0f32; cfg.in_c * n];
    for p in 0..n {
        for c in 0..3 {
            cld[c * n + p] = xyz0[p * 3 + c];
        }
        for c in 3..cfg.in_c {
            cld[c * n + p] =
                if c < 6 { rng.random_range(0.0..255.0) } else { rng.random_range(-1.0..1.0) };
        }
    }
    // Level i holds the first N_i points (FFB6D's sub-sampling keeps a prefix).
    let cld_xyz: Vec<Vec<f32>> = (0..4).map(|i| xyz0[..ni[i] * 3].to_vec()).collect();
    let labels: Vec<u32> = (0..n)
        .map(|_| {
            if cfg.n_classes > 1 && rng.random_range(0..3) == 0 {
                rng.random_range(1..cfg.n_classes as u32)
            } else {
                0
            }
        })
        .collect();
    let kp_targ_ofst: Vec<f32> =
        (0..n * cfg.n_kps * 3).map(|_| rng.random_range(-0.1f32..0.1)).collect();
    let ctr_targ_ofst: Vec<f32> = (0..n * 3).map(|_| rng.random_range(-0.1f32..0.1)).collect();
    Ok(Ffb6dSample {
        height: h,
        width: w,
        rgb,
        cld_rgb_nrm: cld,
        choose,
        cld_xyz,
        cld_nei_idx,
        cld_sub_idx,
        cld_interp_idx,
        r2p_ds_nei_idx: r2p_ds,
        p2r_ds_nei_idx: p2r_ds,
        r2p_up_nei_idx: r2p_up,
        p2r_up_nei_idx: p2r_up,
        labels,
        kp_targ_ofst,
        ctr_targ_ofst,
    })
}
