//! Gaussian MeanShift over 3-D votes in three variants (see [`MeanShiftMode`]).
//!
//! All positions are in the unit of the input (camera-frame metres by convention);
//! arithmetic is f64 internally. No I/O.

use rayon::prelude::*;

/// Which MeanShift update is run by [`meanshift`] and [`meanshift_modes`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MeanShiftMode {
    /// FFB6D's `MeanShiftTorch.fit` (ethnhe/FFB6D `ffb6d/utils/meanshift_pytorch.py`),
    /// a **blurring** MeanShift: every finite point is a seed and *all points move
    /// together*; each iteration computes the kernel against the current (moved)
    /// points, `C_i ← Σ_j k(C_i, C_j)·C_j / Σ_j k(C_i, C_j)`. It stops after the update
    /// whose largest shift is below `tol_factor · bandwidth`, or after `max_iter + 1`
    /// updates (FFB6D's counter test `it > max_iter`). The mode is the converged point
    /// with the most converged points strictly within the bandwidth (ties → lowest
    /// index); its inliers are the points whose *converged* position lies strictly
    /// within the bandwidth of the mode. O(M²) per iteration; `max_seeds` is ignored.
    Ffb6d,
    /// Non-blurring MeanShift from seeds: each seed (every point, or `max_seeds`
    /// evenly strided points) climbs the fixed density of the original points; the
    /// mode is the converged seed with most converged seeds within the bandwidth;
    /// inliers are seeds whose converged position and non-seed points whose original
    /// position lie within the bandwidth. O(S·M) per iteration.
    Seeded,
    /// Fast approximation (the default): one start from a voxel-grid density peak
    /// (cells of `bandwidth / 2`, the densest 3×3×3 block of cells, centred on a cell
    /// holding at least a quarter of the fullest cell's count; the mean of its points
    /// is the start), then at most `fast_iters` non-blurring Gaussian updates over the
    /// original points (f32 kernel sums, vectorised), stopping early on the `tol_factor · bandwidth` rule. The mode is
    /// the final position; inliers and support are the points whose original position
    /// lies strictly within the bandwidth of the mode. O(M) per iteration.
    #[default]
    Fast,
}

/// Parameters of [`meanshift`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeanShiftConfig {
    /// Gaussian kernel bandwidth σ (m): weights are `exp(−d²/(2σ²))`; also the radius
    /// that defines a mode's support and inliers. Default 0.04 (FFB6D).
    pub bandwidth: f32,
    /// Maximum number of MeanShift iterations ([`MeanShiftMode::Ffb6d`],
    /// [`MeanShiftMode::Seeded`]). Default 300.
    pub max_iter: usize,
    /// Stop once the largest shift of an iteration is below `tol_factor · bandwidth`.
    /// Default 1e-3.
    pub tol_factor: f32,
    /// Maximum number of seeds of [`MeanShiftMode::Seeded`] (`0` is treated as `1`).
    /// Default 2000.
    pub max_seeds: usize,
    /// The update rule. Default [`MeanShiftMode::Fast`].
    pub mode: MeanShiftMode,
    /// Maximum number of exact updates of [`MeanShiftMode::Fast`]. Default 8.
    pub fast_iters: usize,
}

impl Default for MeanShiftConfig {
    fn default() -> Self {
        MeanShiftConfig {
            bandwidth: 0.04,
            max_iter: 300,
            tol_factor: 1e-3,
            max_seeds: 2000,
            mode: MeanShiftMode::Fast,
            fast_iters: 8,
        }
    }
}

impl MeanShiftConfig {
    /// FFB6D's settings and blurring update ([`MeanShiftMode::Ffb6d`]).
    pub fn ffb6d() -> Self {
        MeanShiftConfig { mode: MeanShiftMode::Ffb6d, ..Default::default() }
    }

    pub(crate) fn bandwidth_ok(&self) -> bool {
        self.bandwidth.is_finite() && self.bandwidth > 0.0
    }
}

/// A mode found by [`meanshift`] / [`meanshift_modes`].
#[derive(Debug, Clone, PartialEq)]
pub struct Mode {
    /// Mode position (m, same frame as the input points).
    pub position: [f32; 3],
    /// Number of points supporting the mode (converged points for `Ffb6d`, converged
    /// seeds for `Seeded`, original points for `Fast`) strictly within `bandwidth`.
    pub n_support: usize,
    /// Ascending indices into the input of the points assigned to the mode (see
    /// [`MeanShiftMode`] for each variant's rule).
    pub inliers: Vec<usize>,
}

/// Kernel weights below `exp(-KERNEL_CUTOFF)` ≈ 2e-22 are skipped: next to a point's
/// self-weight of 1 they are far below f64 rounding.
const KERNEL_CUTOFF: f64 = 50.0;

pub(crate) fn dist2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

pub(crate) fn to_f64(p: &[f32; 3]) -> [f64; 3] {
    [p[0] as f64, p[1] as f64, p[2] as f64]
}

fn to_f32(p: &[f64; 3]) -> [f32; 3] {
    [p[0] as f32, p[1] as f32, p[2] as f32]
}

/// Gaussian-kernel mean of `pts` around `x`; `None` when every weight is negligible.
fn kernel_mean(pts: &[[f64; 3]], x: &[f64; 3], inv_2bw2: f64) -> Option<[f64; 3]> {
    let (mut acc, mut ws) = ([0.0f64; 3], 0.0f64);
    for p in pts {
        let e = dist2(x, p) * inv_2bw2;
        if e < KERNEL_CUTOFF {
            let w = (-e).exp();
            ws += w;
            for k in 0..3 {
                acc[k] += w * p[k];
            }
        }
    }
    (ws > 0.0).then(|| [acc[0] / ws, acc[1] / ws, acc[2] / ws])
}

/// The densest mode of `points`; `None` for an empty input (after dropping
/// non-finite points, which are never inliers) or a non-positive / non-finite
/// bandwidth. The variant is `cfg.mode` (see [`MeanShiftMode`]).
pub fn meanshift(points: &[[f32; 3]], cfg: &MeanShiftConfig) -> Option<Mode> {
    meanshift_modes(points, cfg, 1, 1).into_iter().next()
}

/// Up to `max_modes` modes of `points` in order of decreasing support, for separating
/// several instances: after each mode its inliers are removed and the next mode is
/// searched among the remaining points (FFB6D's `fit_multi_clus` for `Ffb6d`, which
/// reuses the converged points of one run; `Seeded` likewise reuses its converged
/// seeds; `Fast` runs again on the remaining points). A mode with fewer than
/// `min_support` (≥ 1) supporting points ends the search and is not returned, so the
/// first mode is always returned when any finite point exists. Inliers of different
/// modes are disjoint.
pub fn meanshift_modes(
    points: &[[f32; 3]],
    cfg: &MeanShiftConfig,
    max_modes: usize,
    min_support: usize,
) -> Vec<Mode> {
    if !cfg.bandwidth_ok() || max_modes == 0 {
        return Vec::new();
    }
    let finite: Vec<usize> =
        (0..points.len()).filter(|&i| points[i].iter().all(|v| v.is_finite())).collect();
    if finite.is_empty() {
        return Vec::new();
    }
    let bw = cfg.bandwidth as f64;
    let min_support = min_support.max(1);
    match cfg.mode {
        MeanShiftMode::Ffb6d => {
            let pts: Vec<[f64; 3]> = finite.iter().map(|&i| to_f64(&points[i])).collect();
            let c = blurring(&pts, cfg);
            // Every point is a seed and belongs to its own converged position.
            let modes = peel_converged(&c, bw, max_modes, min_support);
            modes
                .into_iter()
                .map(|(pos, members)| {
                    let mut inliers: Vec<usize> = members.iter().map(|&k| finite[k]).collect();
                    inliers.sort_unstable();
                    Mode { position: to_f32(&pos), n_support: members.len(), inliers }
                })
                .collect()
        }
        MeanShiftMode::Seeded => seeded_modes(points, &finite, cfg, max_modes, min_support),
        MeanShiftMode::Fast => {
            let mut remaining = finite;
            let mut out = Vec::new();
            while out.len() < max_modes && !remaining.is_empty() {
                let pts: Vec<[f64; 3]> = remaining.iter().map(|&i| to_f64(&points[i])).collect();
                let Some(pos) = fast_mode(&pts, cfg) else { break };
                let bw2 = bw * bw;
                let (inl, rest): (Vec<usize>, Vec<usize>) =
                    (0..pts.len()).partition(|&k| dist2(&pts[k], &pos) < bw2);
                let n_support = inl.len();
                if n_support < min_support && !out.is_empty() {
                    break;
                }
                let inliers: Vec<usize> = if inl.is_empty() {
                    // The mean of a spread-out set can be far from every point: the
                    // nearest point is forced in (as FFB6D forces one inlier).
                    let k = nearest(&pts, &pos);
                    vec![remaining.remove(k)]
                } else {
                    let v: Vec<usize> = inl.iter().map(|&k| remaining[k]).collect();
                    remaining = rest.iter().map(|&k| remaining[k]).collect();
                    v
                };
                out.push(Mode { position: to_f32(&pos), n_support, inliers });
                if n_support < min_support {
                    break;
                }
            }
            out
        }
    }
}

fn nearest(pts: &[[f64; 3]], x: &[f64; 3]) -> usize {
    let mut best = (0usize, f64::INFINITY);
    for (k, p) in pts.iter().enumerate() {
        let d = dist2(p, x);
        if d < best.1 {
            best = (k, d);
        }
    }
    best.0
}

/// FFB6D's blurring iteration on `pts`; returns the converged positions. Kernel sums
/// are computed in f32 like FFB6D's (torch, f32), positions are kept in f64.
fn blurring(pts: &[[f64; 3]], cfg: &MeanShiftConfig) -> Vec<[f64; 3]> {
    let bw = cfg.bandwidth as f64;
    let inv_2bw2 = 1.0 / (2.0 * bw * bw);
    let tol = cfg.tol_factor as f64 * bw;
    let mut c = pts.to_vec();
    let mut it = 0usize;
    loop {
        it += 1;
        // Kernel sums in f32 (as FFB6D's torch code), vectorised.
        let soa = Soa::new(&c);
        let next: Vec<[f64; 3]> =
            c.par_iter().map(|x| soa.kernel_mean(x, inv_2bw2 as f32).unwrap_or(*x)).collect();
        let max_shift = c.iter().zip(&next).map(|(a, b)| dist2(a, b)).fold(0.0f64, f64::max).sqrt();
        c = next;
        if max_shift < tol || it > cfg.max_iter {
            break;
        }
    }
    c
}

/// Repeatedly picks, among the not yet assigned converged positions `c`, the one with
/// most unassigned positions strictly within `bw` (ties → lowest index) and assigns
/// those to it. Returns `(mode position, member indices into c)`.
fn peel_converged(
    c: &[[f64; 3]],
    bw: f64,
    max_modes: usize,
    min_support: usize,
) -> Vec<([f64; 3], Vec<usize>)> {
    let bw2 = bw * bw;
    let mut free: Vec<usize> = (0..c.len()).collect();
    let mut out = Vec::new();
    while out.len() < max_modes && !free.is_empty() {
        let support: Vec<usize> = free
            .par_iter()
            .map(|&i| free.iter().filter(|&&j| dist2(&c[i], &c[j]) < bw2).count())
            .collect();
        let (best, n) =
            support
                .iter()
                .enumerate()
                .fold((0usize, 0usize), |acc, (k, &s)| if s > acc.1 { (k, s) } else { acc });
        if n < min_support && !out.is_empty() {
            break;
        }
        let m = c[free[best]];
        let (members, rest): (Vec<usize>, Vec<usize>) =
            free.iter().partition(|&&j| dist2(&c[j], &m) < bw2);
        out.push((m, members));
        free = rest;
        if n < min_support {
            break;
        }
    }
    out
}

/// Non-blurring MeanShift from (possibly subsampled) seeds; see [`MeanShiftMode::Seeded`].
fn seeded_modes(
    points: &[[f32; 3]],
    finite: &[usize],
    cfg: &MeanShiftConfig,
    max_modes: usize,
    min_support: usize,
) -> Vec<Mode> {
    let max_seeds = cfg.max_seeds.max(1);
    let m = finite.len();
    let subsampled = m > max_seeds;
    let seed_idx: Vec<usize> = if subsampled {
        (0..max_seeds).map(|i| finite[i * m / max_seeds]).collect()
    } else {
        finite.to_vec()
    };
    let bw = cfg.bandwidth as f64;
    let bw2 = bw * bw;
    let inv_2bw2 = 1.0 / (2.0 * bw2);
    let tol = cfg.tol_factor as f64 * bw;
    let pts: Vec<[f64; 3]> = finite.iter().map(|&i| to_f64(&points[i])).collect();
    let c: Vec<[f64; 3]> = seed_idx
        .par_iter()
        .map(|&i| {
            let mut x = to_f64(&points[i]);
            for _ in 0..cfg.max_iter {
                let Some(next) = kernel_mean(&pts, &x, inv_2bw2) else { break };
                let shift = dist2(&next, &x).sqrt();
                x = next;
                if shift < tol {
                    break;
                }
            }
            x
        })
        .collect();
    let mut is_seed = vec![false; points.len()];
    for &i in &seed_idx {
        is_seed[i] = true;
    }
    let mut taken = vec![false; points.len()];
    let mut out = Vec::new();
    for (pos, members) in peel_converged(&c, bw, max_modes, min_support) {
        let mut inliers: Vec<usize> = members.iter().map(|&k| seed_idx[k]).collect();
        if subsampled {
            inliers.extend(
                finite.iter().filter(|&&i| {
                    !is_seed[i] && !taken[i] && dist2(&to_f64(&points[i]), &pos) < bw2
                }),
            );
        }
        inliers.sort_unstable();
        for &i in &inliers {
            taken[i] = true;
        }
        out.push(Mode { position: to_f32(&pos), n_support: members.len(), inliers });
    }
    out
}

/// Cells of the density grid of [`MeanShiftMode::Fast`] hold at most this many cells;
/// wider point sets get coarser cells.
const MAX_GRID_CELLS: f64 = 32_768.0;

/// The fast single mode: voxel-grid start, then exact non-blurring updates.
fn fast_mode(pts: &[[f64; 3]], cfg: &MeanShiftConfig) -> Option<[f64; 3]> {
    let first = pts.first()?;
    let bw = cfg.bandwidth as f64;
    let inv_2bw2 = 1.0 / (2.0 * bw * bw);
    let tol = cfg.tol_factor as f64 * bw;
    let (mut lo, mut hi) = (*first, *first);
    for p in pts {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let mut cell = bw / 2.0;
    let dims =
        |cell: f64| -> [f64; 3] { [0, 1, 2].map(|k| ((hi[k] - lo[k]) / cell).floor() + 1.0) };
    while dims(cell).iter().product::<f64>() > MAX_GRID_CELLS {
        cell *= 2.0;
    }
    let d = dims(cell).map(|v| v as usize);
    let cell_of = |p: &[f64; 3]| -> [usize; 3] {
        [0, 1, 2].map(|k| (((p[k] - lo[k]) / cell) as usize).min(d[k] - 1))
    };
    let flat = |c: [usize; 3]| (c[2] * d[1] + c[1]) * d[0] + c[0];
    let mut count = vec![0u32; d[0] * d[1] * d[2]];
    let mut occupied = Vec::new();
    let cells: Vec<[usize; 3]> = pts.iter().map(cell_of).collect();
    for c in &cells {
        let f = flat(*c);
        if count[f] == 0 {
            occupied.push(f);
        }
        count[f] += 1;
    }
    // The densest 3×3×3 block of cells, centred on an occupied cell (ties → first
    // occupied); only cells holding at least a quarter of the fullest cell's count
    // are tried as centres.
    let max_count = occupied.iter().map(|&f| count[f]).max().unwrap_or(0);
    let unflat = |f: usize| [f % d[0], (f / d[0]) % d[1], f / (d[0] * d[1])];
    let block = |c: [usize; 3]| -> u32 {
        let mut n = 0u32;
        for z in c[2].saturating_sub(1)..=(c[2] + 1).min(d[2] - 1) {
            for y in c[1].saturating_sub(1)..=(c[1] + 1).min(d[1] - 1) {
                for x in c[0].saturating_sub(1)..=(c[0] + 1).min(d[0] - 1) {
                    n += count[flat([x, y, z])];
                }
            }
        }
        n
    };
    let (mut best_n, mut best_c) = (0u32, [0usize; 3]);
    for &f in occupied.iter().filter(|&&f| count[f] * 4 >= max_count) {
        let c = unflat(f);
        let n = block(c);
        if n > best_n {
            (best_n, best_c) = (n, c);
        }
    }
    // Start: the mean of the points in that block.
    let (mut best_s, mut n_in) = ([0.0f64; 3], 0usize);
    for (p, c) in pts.iter().zip(&cells) {
        if (0..3).all(|k| c[k].abs_diff(best_c[k]) <= 1) {
            n_in += 1;
            for k in 0..3 {
                best_s[k] += p[k];
            }
        }
    }
    let best_n = n_in;
    let mut x = best_s.map(|v| v / best_n.max(1) as f64);
    let soa = Soa::new(pts);
    for _ in 0..cfg.fast_iters {
        let Some(next) = soa.kernel_mean(&x, inv_2bw2 as f32) else { break };
        let shift = dist2(&next, &x).sqrt();
        x = next;
        if shift < tol {
            break;
        }
    }
    Some(x)
}

/// `exp(−e)` for `e ≥ 0` (larger arguments are clamped at 80, giving ≈ 2e-35), with a
/// relative error below 1e-5 (mostly the f32 rounding of the argument): `2^t` split into an integer power (exponent bits) and a
/// degree-7 Taylor polynomial of `2^f`, `f ∈ (−1, 0]`. Branch-free so that the kernel
/// loop vectorises.
#[inline(always)]
fn exp_neg(e: f32) -> f32 {
    const LN2: f32 = std::f32::consts::LN_2;
    let t = (-e).max(-80.0) * std::f32::consts::LOG2_E;
    let k = t as i32; // truncation towards zero: k ∈ [−115, 0]
    let g = (t - k as f32) * LN2; // ∈ (−ln 2, 0]
    let p = 1.0
        + g * (1.0
            + g * (0.5
                + g * (1.0 / 6.0
                    + g * (1.0 / 24.0
                        + g * (1.0 / 120.0 + g * (1.0 / 720.0 + g * (1.0 / 5040.0)))))));
    p * f32::from_bits(((k + 127) as u32) << 23)
}

/// Structure-of-arrays f32 copy of a point set for the vectorised kernel sums of
/// [`MeanShiftMode::Fast`].
struct Soa {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
}

const LANES: usize = 8;

impl Soa {
    fn new(pts: &[[f64; 3]]) -> Self {
        Soa {
            x: pts.iter().map(|p| p[0] as f32).collect(),
            y: pts.iter().map(|p| p[1] as f32).collect(),
            z: pts.iter().map(|p| p[2] as f32).collect(),
        }
    }

    /// Gaussian-kernel mean around `c` (differences to `c` are accumulated in f32, in
    /// `LANES` independent partial sums, then combined in f64); `None` when every
    /// weight underflows.
    fn kernel_mean(&self, c: &[f64; 3], inv_2bw2: f32) -> Option<[f64; 3]> {
        let cf = [c[0] as f32, c[1] as f32, c[2] as f32];
        let (mut ws, mut ax, mut ay, mut az) =
            ([0f32; LANES], [0f32; LANES], [0f32; LANES], [0f32; LANES]);
        let n = self.x.len();
        let full = n - n % LANES;
        let step = |i: usize,
                    l: usize,
                    ws: &mut [f32; LANES],
                    ax: &mut [f32; LANES],
                    ay: &mut [f32; LANES],
                    az: &mut [f32; LANES]| {
            let dx = self.x[i] - cf[0];
            let dy = self.y[i] - cf[1];
            let dz = self.z[i] - cf[2];
            let w = exp_neg((dx * dx + dy * dy + dz * dz) * inv_2bw2);
            ws[l] += w;
            ax[l] += w * dx;
            ay[l] += w * dy;
            az[l] += w * dz;
        };
        for base in (0..full).step_by(LANES) {
            for l in 0..LANES {
                step(base + l, l, &mut ws, &mut ax, &mut ay, &mut az);
            }
        }
        for i in full..n {
            step(i, 0, &mut ws, &mut ax, &mut ay, &mut az);
        }
        let sum = |a: &[f32; LANES]| a.iter().map(|v| *v as f64).sum::<f64>();
        let w = sum(&ws);
        // Differences were taken to the f32-rounded centre.
        let cr = [cf[0] as f64, cf[1] as f64, cf[2] as f64];
        (w > 0.0).then(|| [cr[0] + sum(&ax) / w, cr[1] + sum(&ay) / w, cr[2] + sum(&az) / w])
    }
}

#[cfg(test)]
mod fast_tests {
    use super::*;

    #[test]
    fn exp_neg_is_accurate() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let e = i as f32 * 80.0 / 200_000.0;
            let got = exp_neg(e) as f64;
            let want = (-(e as f64)).exp();
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 1e-5, "worst relative error {worst}");
        assert!(exp_neg(1e30) >= 0.0 && exp_neg(1e30) < 1e-34);
        assert_eq!(exp_neg(0.0), 1.0);
    }

    #[test]
    fn soa_kernel_mean_matches_f64() {
        let pts: Vec<[f64; 3]> = (0..37)
            .map(|i| {
                let t = i as f64;
                [0.3 + 0.01 * (t * 0.7).sin(), -0.1 + 0.02 * (t * 1.3).cos(), 0.9 + 0.001 * t]
            })
            .collect();
        let c = [0.305, -0.09, 0.91];
        let inv = 1.0 / (2.0 * 0.04f64 * 0.04);
        let a = Soa::new(&pts).kernel_mean(&c, inv as f32).unwrap_or([0.0; 3]);
        let b = kernel_mean(&pts, &c, inv).unwrap_or([1.0; 3]);
        assert!(dist2(&a, &b).sqrt() < 1e-7, "{a:?} vs {b:?}");
    }
}
