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
            let bw2 = bw * bw;
            let mut cells = Default::default();
            while out.len() < max_modes && !remaining.is_empty() {
                let soa = Soa::gather(points, &remaining);
                let Some(pos) = fast_mode(&soa, cfg, &mut cells) else { break };
                let inside = |k: usize| dist2(&soa.get(k), &pos) < bw2;
                let n_support = (0..remaining.len()).filter(|&k| inside(k)).count();
                if n_support < min_support && !out.is_empty() {
                    break;
                }
                let inliers: Vec<usize> = if n_support == 0 {
                    // The mean of a spread-out set can be far from every point: the
                    // nearest point is forced in (as FFB6D forces one inlier).
                    let k = nearest(&soa, &pos);
                    vec![remaining.remove(k)]
                } else {
                    let mut inl = Vec::with_capacity(n_support);
                    let mut k = 0usize;
                    remaining.retain(|&i| {
                        let keep = !inside(k);
                        if !keep {
                            inl.push(i);
                        }
                        k += 1;
                        keep
                    });
                    inl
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

/// [`meanshift`] with [`MeanShiftMode::Fast`] on the finite points collected in `soa`
/// (see [`Soa::push_finite`]), without computing inliers: the mode position (as
/// [`Mode::position`], f32 m) and the number of points of `soa` strictly within the
/// bandwidth of that f32 position. `None` when `soa` is empty or the bandwidth is
/// invalid. Equal to `meanshift` on the same points (the keypoint votes of
/// [`crate::vote_instances`] use it to skip the inlier lists).
pub(crate) fn fast_position(soa: &Soa, cfg: &MeanShiftConfig) -> Option<([f32; 3], usize)> {
    if !cfg.bandwidth_ok() {
        return None;
    }
    let pos = to_f32(&fast_mode(soa, cfg, &mut Default::default())?);
    let (p64, bw2) = (to_f64(&pos), (cfg.bandwidth as f64).powi(2));
    let within = (0..soa.len()).filter(|&k| dist2(&soa.get(k), &p64) < bw2).count();
    Some((pos, within))
}

/// Index of the point of `soa` nearest to `x` (ties → lowest index; 0 when empty).
fn nearest(soa: &Soa, x: &[f64; 3]) -> usize {
    let mut best = (0usize, f64::INFINITY);
    for k in 0..soa.len() {
        let d = dist2(&soa.get(k), x);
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

/// The fast single mode of the points in `soa`: voxel-grid start, then exact
/// non-blurring updates. `cells` is scratch space (per-point cell coordinates, one
/// array per axis), reused across calls.
fn fast_mode(soa: &Soa, cfg: &MeanShiftConfig, cells: &mut [Vec<u32>; 3]) -> Option<[f64; 3]> {
    if soa.len() == 0 {
        return None;
    }
    let bw = cfg.bandwidth as f64;
    let inv_2bw2 = 1.0 / (2.0 * bw * bw);
    let tol = cfg.tol_factor as f64 * bw;
    // Bounding box in f32 (the points are finite f32; plain comparisons vectorise),
    // then widened exactly to f64.
    let bounds = |v: &[f32]| {
        v.iter().fold((v[0], v[0]), |(lo, hi), &a| {
            (if a < lo { a } else { lo }, if a > hi { a } else { hi })
        })
    };
    let (bx, by, bz) = (bounds(&soa.x), bounds(&soa.y), bounds(&soa.z));
    let lo = [bx.0 as f64, by.0 as f64, bz.0 as f64];
    let hi = [bx.1 as f64, by.1 as f64, bz.1 as f64];
    let mut cell = bw / 2.0;
    let dims =
        |cell: f64| -> [f64; 3] { [0, 1, 2].map(|k| ((hi[k] - lo[k]) / cell).floor() + 1.0) };
    while dims(cell).iter().product::<f64>() > MAX_GRID_CELLS {
        cell *= 2.0;
    }
    let d = dims(cell).map(|v| v as usize);
    // Cell coordinates, one array per axis (a contiguous loop that vectorises). They
    // fit i32/u32: `0 ≤ (p − lo) / cell < d ≤ MAX_GRID_CELLS`.
    for (a, (v, out)) in [&soa.x, &soa.y, &soa.z].into_iter().zip(cells.iter_mut()).enumerate() {
        let (l, top) = (lo[a], (d[a] - 1) as u32);
        out.clear();
        out.extend(v.iter().map(|&p| (((p as f64 - l) / cell) as i32 as u32).min(top)));
    }
    let flat = |c: [usize; 3]| (c[2] * d[1] + c[1]) * d[0] + c[0];
    let mut count = vec![0u32; d[0] * d[1] * d[2]];
    let mut occupied = Vec::new();
    let [cx, cy, cz] = &*cells;
    for ((&x, &y), &z) in cx.iter().zip(cy).zip(cz) {
        let f = flat([x as usize, y as usize, z as usize]);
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
    let bc = best_c.map(|v| v as u32);
    for (k, ((&x, &y), &z)) in cx.iter().zip(cy).zip(cz).enumerate() {
        if x.abs_diff(bc[0]) <= 1 && y.abs_diff(bc[1]) <= 1 && z.abs_diff(bc[2]) <= 1 {
            n_in += 1;
            let p = soa.get(k);
            for a in 0..3 {
                best_s[a] += p[a];
            }
        }
    }
    let best_n = n_in;
    let mut x = best_s.map(|v| v / best_n.max(1) as f64);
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
/// relative error below 1e-5 (mostly the f32 rounding of the argument): `2^t` split
/// into an integer power `k = round(t)` (exponent bits) and a degree-7 Taylor
/// polynomial of `2^f`, `f ∈ [−½, ½]`. The rounding uses the float "magic number"
/// trick (adding 1.5·2²³ leaves `round(t)` in the low mantissa bits) instead of a
/// float→int conversion, so the function is branch-free and uses only operations
/// with packed SIMD forms on baseline x86-64 (SSE2): the kernel loop vectorises.
#[inline(always)]
fn exp_neg(e: f32) -> f32 {
    const LN2: f32 = std::f32::consts::LN_2;
    /// 1.5·2²³: for |t| < 2²², `t + MAGIC` has `round(t)` in its low mantissa bits.
    const MAGIC: f32 = 12_582_912.0;
    let t = (-e).max(-80.0) * std::f32::consts::LOG2_E; // ∈ [−115.5, 0]
    let shifted = t + MAGIC;
    let r = shifted - MAGIC; // round(t) as a float
                             // round(t) as an integer, ∈ [−115, 0], from the low mantissa bits.
    let k = (shifted.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
    let g = (t - r) * LN2; // ∈ [−ln2/2, ln2/2]
    let p = 1.0
        + g * (1.0
            + g * (0.5
                + g * (1.0 / 6.0
                    + g * (1.0 / 24.0
                        + g * (1.0 / 120.0 + g * (1.0 / 720.0 + g * (1.0 / 5040.0)))))));
    // 2^k via the exponent bits: k + 127 ∈ [12, 127] is a normal exponent.
    p * f32::from_bits((k.wrapping_add(127) as u32) << 23)
}

/// Structure-of-arrays f32 copy of a point set for the vectorised kernel sums of
/// [`MeanShiftMode::Fast`] and the blurring update.
pub(crate) struct Soa {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
}

/// Independent partial sums of the kernel loop (one AVX register of f32, two SSE
/// registers).
const LANES: usize = 8;

impl Soa {
    fn new(pts: &[[f64; 3]]) -> Self {
        Soa {
            x: pts.iter().map(|p| p[0] as f32).collect(),
            y: pts.iter().map(|p| p[1] as f32).collect(),
            z: pts.iter().map(|p| p[2] as f32).collect(),
        }
    }

    /// The points `points[idx[k]]`, k = 0..idx.len().
    fn gather(points: &[[f32; 3]], idx: &[usize]) -> Self {
        Soa {
            x: idx.iter().map(|&i| points[i][0]).collect(),
            y: idx.iter().map(|&i| points[i][1]).collect(),
            z: idx.iter().map(|&i| points[i][2]).collect(),
        }
    }

    fn len(&self) -> usize {
        self.x.len()
    }

    /// An empty set with room for `n` points.
    pub(crate) fn with_capacity(n: usize) -> Self {
        Soa { x: Vec::with_capacity(n), y: Vec::with_capacity(n), z: Vec::with_capacity(n) }
    }

    /// Appends `p` when all its coordinates are finite (non-finite points are dropped,
    /// as [`meanshift_modes`] drops them).
    pub(crate) fn push_finite(&mut self, p: [f32; 3]) {
        if p.iter().all(|v| v.is_finite()) {
            self.x.push(p[0]);
            self.y.push(p[1]);
            self.z.push(p[2]);
        }
    }

    /// Point `k` widened to f64.
    fn get(&self, k: usize) -> [f64; 3] {
        [self.x[k] as f64, self.y[k] as f64, self.z[k] as f64]
    }

    /// Gaussian-kernel mean around `c` (differences to `c` are accumulated in f32, in
    /// `LANES` independent partial sums, then combined in f64); `None` when every
    /// weight underflows. The main loop runs over fixed-size chunks of `LANES` points
    /// (no bounds checks, no cross-lane dependencies) so that it compiles to packed
    /// SIMD instructions.
    fn kernel_mean(&self, c: &[f64; 3], inv_2bw2: f32) -> Option<[f64; 3]> {
        let cf = [c[0] as f32, c[1] as f32, c[2] as f32];
        let (mut ws, mut ax, mut ay, mut az) =
            ([0f32; LANES], [0f32; LANES], [0f32; LANES], [0f32; LANES]);
        let (xs, xr) = self.x.as_chunks::<LANES>();
        let (ys, yr) = self.y.as_chunks::<LANES>();
        let (zs, zr) = self.z.as_chunks::<LANES>();
        for ((xc, yc), zc) in xs.iter().zip(ys).zip(zs) {
            for l in 0..LANES {
                let dx = xc[l] - cf[0];
                let dy = yc[l] - cf[1];
                let dz = zc[l] - cf[2];
                let w = exp_neg((dx * dx + dy * dy + dz * dz) * inv_2bw2);
                ws[l] += w;
                ax[l] += w * dx;
                ay[l] += w * dy;
                az[l] += w * dz;
            }
        }
        for ((x, y), z) in xr.iter().zip(yr).zip(zr) {
            let dx = x - cf[0];
            let dy = y - cf[1];
            let dz = z - cf[2];
            let w = exp_neg((dx * dx + dy * dy + dz * dz) * inv_2bw2);
            ws[0] += w;
            ax[0] += w * dx;
            ay[0] += w * dy;
            az[0] += w * dz;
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
    fn fast_position_equals_meanshift() {
        let mut pts: Vec<[f32; 3]> = (0..301)
            .map(|i| {
                let t = i as f32;
                [
                    0.1 + 0.03 * (t * 0.37).sin(),
                    0.02 * (t * 1.1).cos(),
                    0.8 + 0.05 * (t * 0.13).sin(),
                ]
            })
            .collect();
        pts[7] = [f32::NAN, 0.0, 0.8];
        pts[99] = [0.0, f32::INFINITY, 0.8];
        let cfg = MeanShiftConfig::default();
        let m = meanshift(&pts, &cfg).unwrap();
        let mut soa = Soa::with_capacity(pts.len());
        pts.iter().for_each(|p| soa.push_finite(*p));
        assert_eq!(soa.len(), 299);
        let (pos, within) = fast_position(&soa, &cfg).unwrap();
        assert_eq!(pos, m.position);
        let p64 = to_f64(&pos);
        let want = pts.iter().filter(|p| dist2(&to_f64(p), &p64) < 0.04f64 * 0.04).count();
        assert_eq!(within, want);
        assert!(within > 10);
        assert!(fast_position(&Soa::with_capacity(0), &cfg).is_none());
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
