//! The AVX-512 kernels of the searches, each behind a safe wrapper that checks every
//! length its masked loads and stores rely on, with the scalar code (or the sort) as
//! the path of other CPUs and as the reference:
//!
//! * [`pack_runs`], the candidate kernel of the window searches: squared distances
//!   from a query to runs of points held as f64 coordinate planes, and a left-pack of
//!   the candidates within a threshold into a list (one entry per kept candidate, in
//!   point order; eight candidates per step, `vcompress` for the pack). A window's
//!   rows go to one call, so the set-up and the dispatch are paid once per window;
//! * [`smallest_sorted`], the ranked top-k of a candidate list: each key's rank (the
//!   number of smaller keys) counted eight keys per compare, the key stored at its
//!   rank; long lists are cut by a sampled threshold first;
//! * [`scatter_block`], one point's block of the pixel → point scatter.
//!
//! Every copy gives the reference's result bit for bit: the distance is
//! `(dx² + dy²) + dz²` with separate multiplies and adds in that order (Rust never
//! fuses them into an FMA, and neither do these intrinsics), and the comparisons are
//! the same. The property tests below hold the copies equal.

/// What [`pack_runs`] writes for a kept candidate, point `g` of the planes (distance
/// `d`, list position `p`): `key = (d.to_bits() & and) | or`, plus `p` when `POS`;
/// `id = base + g`. With `ZPOS` only points with `z > 0` are candidates.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PackSpec {
    pub and: u64,
    pub or: u64,
    pub base: u32,
}

/// Runs (window rows) the window searches pass to one [`pack_runs`] call at most
/// (their run lists live on the stack).
pub(crate) const WINDOW_RUNS: usize = 32;

/// Slack [`pack_runs`] needs beyond `len + n` in both output lists (the vector copy
/// stores whole registers).
pub(crate) const PACK_SLACK: usize = 8;

/// Appends the candidates of the runs `runs` (index ranges `a..b` into the planes
/// `x`, `y`, `z`, in order) whose squared distance `d` to `q` is `≤ thr` (NaN never
/// is) to the lists `keys` / `ids` from position `len` on, as [`PackSpec`] says;
/// returns the new length. Entries from the new length on are scratch.
///
/// With `n` the runs' total length, `keys` and `ids` must hold at least
/// `len + n + PACK_SLACK` entries, every run must lie inside the planes and every id
/// must fit `u32`; otherwise nothing is written and `None` is returned.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn pack_runs<const POS: bool, const ZPOS: bool>(
    q: &[f64; 3],
    [x, y, z]: [&[f64]; 3],
    runs: &[(usize, usize)],
    thr: f64,
    spec: PackSpec,
    keys: &mut [u64],
    ids: &mut [u32],
    len: usize,
) -> Option<usize> {
    let np = x.len().min(y.len()).min(z.len());
    let (x, y, z) = (&x[..np], &y[..np], &z[..np]);
    let mut n = 0usize;
    let mut end = 0usize;
    for &(a, b) in runs {
        if a > b || b > np {
            return None;
        }
        n += b - a;
        end = end.max(b);
    }
    let need = len.checked_add(n)?.checked_add(PACK_SLACK)?;
    let id_ok = (spec.base as usize).checked_add(end).is_some_and(|e| e <= u32::MAX as usize);
    if keys.len() < need || ids.len() < need || !id_ok {
        return None;
    }
    #[cfg(target_arch = "x86_64")]
    if has_avx512() {
        // SAFETY: the CPU has AVX-512F and AVX-512VL (checked at run time); every run
        // lies inside the planes and the lists hold `len + n + PACK_SLACK` entries
        // (checked above), all the kernel reads and writes.
        #[allow(unsafe_code)]
        return Some(unsafe {
            pack_runs_avx512::<POS, ZPOS>(q, [x, y, z], runs, thr, spec, keys, ids, len)
        });
    }
    Some(pack_runs_scalar::<POS, ZPOS>(q, [x, y, z], runs, thr, spec, keys, ids, len))
}

/// Whether the AVX-512 copies run ([`crate::simd::active`]).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn has_avx512() -> bool {
    crate::simd::active() == crate::simd::SimdLevel::Avx512
}

/// The scalar loop of [`pack_runs`] (the reference, and the path of CPUs without
/// AVX-512). Branch-free: every candidate is written, the length grows when it
/// passes.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn pack_runs_scalar<const POS: bool, const ZPOS: bool>(
    q: &[f64; 3],
    [x, y, z]: [&[f64]; 3],
    runs: &[(usize, usize)],
    thr: f64,
    spec: PackSpec,
    keys: &mut [u64],
    ids: &mut [u32],
    mut len: usize,
) -> usize {
    for &(a, b) in runs {
        for g in a..b {
            let (dx, dy, dz) = (x[g] - q[0], y[g] - q[1], z[g] - q[2]);
            let d = dx * dx + dy * dy + dz * dz;
            let pos = if POS { len as u64 } else { 0 };
            keys[len] = (d.to_bits() & spec.and) | spec.or | pos;
            ids[len] = spec.base + g as u32;
            let keep = (d <= thr) & (!ZPOS | (z[g] > 0.0));
            len += usize::from(keep);
        }
    }
    len
}

/// The AVX-512 copy of [`pack_runs`]: per run, eight candidates per step (the last
/// step masked), compared, and the kept ones compressed to the front of a register
/// that is stored whole at the list's end.
///
/// # Safety
/// The CPU must support AVX-512F and AVX-512VL; every run must lie inside the planes;
/// with `n` the runs' total length, `keys` and `ids` must hold at least
/// `len + n + PACK_SLACK` entries.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512vl")]
unsafe fn pack_runs_avx512<const POS: bool, const ZPOS: bool>(
    q: &[f64; 3],
    [x, y, z]: [&[f64]; 3],
    runs: &[(usize, usize)],
    thr: f64,
    spec: PackSpec,
    keys: &mut [u64],
    ids: &mut [u32],
    mut len: usize,
) -> usize {
    use std::arch::x86_64::*;
    let (qx, qy, qz) = (_mm512_set1_pd(q[0]), _mm512_set1_pd(q[1]), _mm512_set1_pd(q[2]));
    let thr_v = _mm512_set1_pd(thr);
    let zero = _mm512_setzero_pd();
    let and_v = _mm512_set1_epi64(spec.and as i64);
    let or_v = _mm512_set1_epi64(spec.or as i64);
    let iota64 = _mm512_set_epi64(7, 6, 5, 4, 3, 2, 1, 0);
    let iota32 = _mm256_set_epi32(7, 6, 5, 4, 3, 2, 1, 0);
    let (kp, ip) = (keys.as_mut_ptr(), ids.as_mut_ptr());
    for &(a, b) in runs {
        let mut c = a;
        while c < b {
            let rem = b - c;
            let m_in: __mmask8 = if rem >= 8 { 0xff } else { (1u8 << rem) - 1 };
            // SAFETY (all pointer use below): lanes outside `m_in` (beyond the run's
            // end, inside the planes by the caller's guarantee) are neither read nor
            // faulted; the stores write 8 entries from `len`, which is at most `len₀`
            // plus the candidates before this step, so up to `len₀ + n + 7`.
            let xv = _mm512_maskz_loadu_pd(m_in, x.as_ptr().add(c));
            let yv = _mm512_maskz_loadu_pd(m_in, y.as_ptr().add(c));
            let zv = _mm512_maskz_loadu_pd(m_in, z.as_ptr().add(c));
            let (dx, dy, dz) =
                (_mm512_sub_pd(xv, qx), _mm512_sub_pd(yv, qy), _mm512_sub_pd(zv, qz));
            let d = _mm512_add_pd(
                _mm512_add_pd(_mm512_mul_pd(dx, dx), _mm512_mul_pd(dy, dy)),
                _mm512_mul_pd(dz, dz),
            );
            let mut m = _mm512_mask_cmp_pd_mask::<_CMP_LE_OQ>(m_in, d, thr_v);
            if ZPOS {
                m &= _mm512_mask_cmp_pd_mask::<_CMP_GT_OQ>(m_in, zv, zero);
            }
            let bits = _mm512_or_si512(_mm512_and_si512(_mm512_castpd_si512(d), and_v), or_v);
            let mut packed = _mm512_maskz_compress_epi64(m, bits);
            if POS {
                let pos = _mm512_add_epi64(_mm512_set1_epi64(len as i64), iota64);
                packed = _mm512_or_si512(packed, pos);
            }
            _mm512_storeu_si512(kp.add(len).cast(), packed);
            let id0 = spec.base.wrapping_add(c as u32) as i32;
            let idv = _mm256_add_epi32(_mm256_set1_epi32(id0), iota32);
            _mm256_storeu_si256(ip.add(len).cast(), _mm256_maskz_compress_epi32(m, idv));
            len += m.count_ones() as usize;
            c += 8;
        }
    }
    len
}

/// One block of [`crate::organized::OrganizedGrid::nn_of_points`]'s scatter: point
/// `pi` at `p` replaces the best so far of every pixel of a `rows × cols` block when
/// it is nearer, or as near with a lower index. Pixel `(r, j)` of the block has its
/// coordinates at index `g0 + r·g_stride + j` of the planes and its best distance²
/// and index at `b0 + r·b_stride + j` of `bd` / `bi`. The AVX-512 copy when the CPU
/// has it (`scatter_block_avx512`), else `row` (the scalar update, or its SIMD
/// copies) on each row; the results are the same bit for bit (the update's
/// `(dx² + dy²) + dz²`, no FMA). Returns false, writing nothing, when the block does
/// not lie inside the planes and lists.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn scatter_block(
    p: &[f64; 3],
    pi: u32,
    [x, y, z]: [&[f64]; 3],
    (g0, g_stride): (usize, usize),
    bd: &mut [f64],
    bi: &mut [u32],
    (b0, b_stride): (usize, usize),
    (rows, cols): (usize, usize),
    row: impl Fn(&[f64; 3], u32, [&[f64]; 3], &mut [f64], &mut [u32]),
) -> bool {
    if rows == 0 || cols == 0 {
        return true;
    }
    let end = |o: usize, st: usize| {
        (rows - 1).checked_mul(st).and_then(|v| v.checked_add(o)).and_then(|v| v.checked_add(cols))
    };
    let (Some(ge), Some(be)) = (end(g0, g_stride), end(b0, b_stride)) else { return false };
    let np = x.len().min(y.len()).min(z.len());
    if ge > np || be > bd.len() || be > bi.len() {
        return false;
    }
    #[cfg(target_arch = "x86_64")]
    if has_avx512() {
        // SAFETY: the CPU has AVX-512F/VL (checked at run time), and every pixel of
        // the block lies inside the planes and the lists (checked above).
        #[allow(unsafe_code)]
        unsafe {
            scatter_block_avx512(
                p,
                pi,
                [x, y, z],
                (g0, g_stride),
                bd,
                bi,
                (b0, b_stride),
                (rows, cols),
            );
        }
        return true;
    }
    for r in 0..rows {
        let (g, b) = (g0 + r * g_stride, b0 + r * b_stride);
        row(
            p,
            pi,
            [&x[g..g + cols], &y[g..g + cols], &z[g..g + cols]],
            &mut bd[b..b + cols],
            &mut bi[b..b + cols],
        );
    }
    true
}

/// The AVX-512 copy of [`scatter_block`]: per row, eight pixels per step (the last
/// step masked); the pixels `pi` wins are stored.
///
/// # Safety
/// The CPU must support AVX-512F and AVX-512VL; every pixel of the block must lie
/// inside the planes and `bd` / `bi`.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512vl")]
unsafe fn scatter_block_avx512(
    p: &[f64; 3],
    pi: u32,
    [x, y, z]: [&[f64]; 3],
    (g0, g_stride): (usize, usize),
    bd: &mut [f64],
    bi: &mut [u32],
    (b0, b_stride): (usize, usize),
    (rows, cols): (usize, usize),
) {
    use std::arch::x86_64::*;
    let (px, py, pz) = (_mm512_set1_pd(p[0]), _mm512_set1_pd(p[1]), _mm512_set1_pd(p[2]));
    let piv = _mm256_set1_epi32(pi as i32);
    let (dp, ip) = (bd.as_mut_ptr(), bi.as_mut_ptr());
    for r in 0..rows {
        let (g, b) = (g0 + r * g_stride, b0 + r * b_stride);
        let mut c = 0usize;
        while c < cols {
            let rem = cols - c;
            let m: __mmask8 = if rem >= 8 { 0xff } else { (1u8 << rem) - 1 };
            // SAFETY (all pointer use below): only the lanes of `m`, pixels of the
            // block, are read or written.
            let xv = _mm512_maskz_loadu_pd(m, x.as_ptr().add(g + c));
            let yv = _mm512_maskz_loadu_pd(m, y.as_ptr().add(g + c));
            let zv = _mm512_maskz_loadu_pd(m, z.as_ptr().add(g + c));
            let bdv = _mm512_maskz_loadu_pd(m, dp.add(b + c));
            let biv = _mm256_maskz_loadu_epi32(m, ip.add(b + c).cast());
            let (dx, dy, dz) =
                (_mm512_sub_pd(px, xv), _mm512_sub_pd(py, yv), _mm512_sub_pd(pz, zv));
            let d = _mm512_add_pd(
                _mm512_add_pd(_mm512_mul_pd(dx, dx), _mm512_mul_pd(dy, dy)),
                _mm512_mul_pd(dz, dz),
            );
            let lt = _mm512_mask_cmp_pd_mask::<_CMP_LT_OQ>(m, d, bdv);
            let eq = _mm512_mask_cmp_pd_mask::<_CMP_EQ_OQ>(m, d, bdv);
            let better = lt | (eq & _mm256_mask_cmplt_epu32_mask(m, piv, biv));
            _mm512_mask_storeu_pd(dp.add(b + c), better, d);
            _mm256_mask_storeu_epi32(ip.add(b + c).cast(), better, piv);
            c += 8;
        }
    }
}

/// Longest list [`smallest_sorted`] ranks.
pub(crate) const RANK_MAX: usize = 64;

/// The `k` smallest of `keys` in ascending order (as a sort's first `k`), written
/// to `out[..k]`, by counting for every key how many keys are smaller (its rank) and
/// storing it at that rank: the AVX-512 copy only (eight ranks per compare), for
/// `k ≤ RANK_MAX`.
///
/// A list longer than `RANK_MAX` is cut first, into `scratch`: the keys `≤ t` are
/// kept, `t` the k-th smallest of `RANK_MAX` keys taken at even steps through the
/// list (at least `k` keys are `≤ t`, so the k smallest are all kept); each cut
/// leaves about `k·n / RANK_MAX` of `n` keys, and cuts repeat until the list is
/// short enough to rank.
///
/// Returns false, with `out[..k]` unspecified, when it does not apply (another CPU,
/// `k` out of range, a cut that keeps everything, `out` too short, a key equal to
/// `u64::MAX`) or when equal keys leave a rank below `k − 1` empty; the caller then
/// sorts. (The window searches' keys are distinct by construction.)
#[inline(always)]
pub(crate) fn smallest_sorted(
    keys: &[u64],
    k: usize,
    out: &mut [u64],
    scratch: &mut Vec<u64>,
) -> bool {
    let n = keys.len();
    if k == 0 || k > n || k > RANK_MAX || out.len() < k {
        return false;
    }
    if n <= RANK_MAX {
        return ranked(keys, k, out);
    }
    #[cfg(target_arch = "x86_64")]
    if !has_avx512() {
        return false;
    }
    let mut cur: &[u64] = keys;
    let mut first = true;
    loop {
        let m = cur.len();
        if m <= RANK_MAX {
            return ranked(cur, k, out);
        }
        let mut sample = [0u64; RANK_MAX];
        for (i, s) in sample.iter_mut().enumerate() {
            *s = cur[i * m / RANK_MAX];
        }
        if !ranked(&sample, k, out) {
            return false;
        }
        let t = out[k - 1];
        if first {
            scratch.clear();
            scratch.extend(keys.iter().copied().filter(|&x| x <= t));
            first = false;
        } else {
            scratch.retain(|&x| x <= t);
        }
        if scratch.len() >= m {
            return false;
        }
        cur = scratch;
    }
}

/// [`smallest_sorted`] of at most `RANK_MAX` keys.
#[inline(always)]
fn ranked(keys: &[u64], k: usize, out: &mut [u64]) -> bool {
    let n = keys.len();
    if k == 0 || k > n || n > RANK_MAX || out.len() < k {
        return false;
    }
    #[cfg(target_arch = "x86_64")]
    if has_avx512() {
        // SAFETY: the CPU has AVX-512F/VL (checked at run time); `n ≤ RANK_MAX` and
        // `out` holds `k` entries, the only ones written (ranks < k).
        #[allow(unsafe_code)]
        return unsafe {
            match n.div_ceil(8) {
                1 => ranks_avx512::<1>(keys, k, out),
                2 => ranks_avx512::<2>(keys, k, out),
                3 => ranks_avx512::<3>(keys, k, out),
                4 => ranks_avx512::<4>(keys, k, out),
                5 => ranks_avx512::<5>(keys, k, out),
                6 => ranks_avx512::<6>(keys, k, out),
                7 => ranks_avx512::<7>(keys, k, out),
                _ => ranks_avx512::<8>(keys, k, out),
            }
        };
    }
    false
}

/// The AVX-512 copy of [`smallest_sorted`] for `8·(NV − 1) < n ≤ 8·NV` keys: the
/// keys in `NV` registers, one rank counter per key, every key compared with all
/// of them; keys of rank `< k` are scattered to `out[rank]`, which was filled with
/// `u64::MAX` first. Every slot is written when the keys are distinct; equal keys
/// share a rank and leave the next ones empty, which shows as a `u64::MAX` left in
/// `out[..k]` unless the shared rank is `k − 1` (then the result is right as it
/// is). A key equal to `u64::MAX` would hide that: such lists are refused.
///
/// # Safety
/// The CPU must support AVX-512F and AVX-512VL; `keys.len() ≤ 8·NV`, `out.len() ≥ k`.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
#[target_feature(enable = "avx512f,avx512vl")]
unsafe fn ranks_avx512<const NV: usize>(keys: &[u64], k: usize, out: &mut [u64]) -> bool {
    use std::arch::x86_64::*;
    let n = keys.len().min(8 * NV);
    let out = &mut out[..k];
    out.fill(u64::MAX);
    let one = _mm512_set1_epi64(1);
    let max = _mm512_set1_epi64(-1);
    let mut v = [_mm512_setzero_si512(); NV];
    let mut rank = [_mm512_setzero_si512(); NV];
    let mut valid = [0 as __mmask8; NV];
    for (r, (vr, m)) in v.iter_mut().zip(valid.iter_mut()).enumerate() {
        let rem = n.saturating_sub(8 * r);
        *m = if rem >= 8 { 0xff } else { ((1u16 << rem) - 1) as u8 };
        // SAFETY: only the lanes of `m` (inside `keys`) are read.
        *vr = _mm512_maskz_loadu_epi64(*m, keys.as_ptr().add(8 * r).cast());
        if _mm512_mask_cmpeq_epu64_mask(*m, *vr, max) != 0 {
            return false;
        }
    }
    for &key in &keys[..n] {
        let b = _mm512_set1_epi64(key as i64);
        for r in 0..NV {
            // Lanes whose key is greater than `key` count it.
            let gt = _mm512_cmpgt_epu64_mask(v[r], b);
            rank[r] = _mm512_mask_add_epi64(rank[r], gt, rank[r], one);
        }
    }
    let kv = _mm512_set1_epi64(k as i64);
    for r in 0..NV {
        let m = valid[r] & _mm512_cmplt_epu64_mask(rank[r], kv);
        // SAFETY: the scattered lanes have ranks `< k ≤ out.len()`.
        _mm512_mask_i64scatter_epi64::<8>(out.as_mut_ptr().cast(), m, rank[r], v[r]);
    }
    !out.contains(&u64::MAX)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::simd::{set_thread_cap, SimdLevel};
    use proptest::prelude::*;

    /// `n` test points: the origin (a hole), a point behind the camera, NaN
    /// coordinates in front of and behind it, the point `[0.25, −0.5, 0.75]` the
    /// tests query (distance 0), and points on a 1/256 lattice (exact ties).
    fn test_points(rng: &mut impl rand::Rng, n: usize) -> Vec<[f64; 3]> {
        (0..n)
            .map(|_| match rng.random_range(0..9) {
                0 => [0.0; 3],
                1 => [0.1, -0.2, -0.5],
                2 => [f64::NAN, 0.1, 0.5],
                3 => [f64::NAN, 0.1, -0.5],
                4 => [0.25, -0.5, 0.75],
                _ => [0, 1, 2].map(|_| f64::from(rng.random_range(-300i32..300)) / 256.0),
            })
            .collect()
    }

    /// `(a − b)²` summed as the kernels do, `(dx² + dy²) + dz²`.
    fn d2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
        let (dx, dy, dz) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
        dx * dx + dy * dy + dz * dz
    }

    /// The f64 coordinate planes of `pts`.
    fn planes_of(pts: &[[f64; 3]]) -> [Vec<f64>; 3] {
        [0, 1, 2].map(|c| pts.iter().map(|p| p[c]).collect())
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]
        /// Whichever copy runs gives the scalar reference's list bit for bit (keys,
        /// ids, length), with exact ties, zero distances, NaN and `z ≤ 0` points,
        /// every tail length and both kinds of key.
        #[test]
        fn pack_equals_scalar(
            seed in 0u64..100_000,
            n in 0usize..60,
            len in 0usize..20,
            thr_q in 0usize..7,
            pos in any::<bool>(),
            zpos in any::<bool>(),
        ) {
            use rand::{Rng, SeedableRng};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let pts = test_points(&mut rng, n);
            // Runs: up to five ordered, possibly empty, possibly overlapping ranges.
            let runs: Vec<(usize, usize)> = (0..rng.random_range(0..6))
                .map(|_| {
                    let a = rng.random_range(0..=n);
                    (a, rng.random_range(a..=n.min(a + 20)))
                })
                .collect();
            let q = [0.25, -0.5, 0.75];
            // Thresholds: fixed ones, and one exactly at a candidate's distance (a tie).
            let d_of = |p: &[f64; 3]| d2(p, &q);
            let tie = pts.last().map_or(0.5, d_of);
            let thr = [0.0, 0.1, 0.5, 1.0, 3.0, f64::INFINITY, tie][thr_q];
            let planes = planes_of(&pts);
            let [x, y, z] = &planes;
            let spec = if pos {
                PackSpec { and: !1023, or: 0, base: 17 }
            } else {
                PackSpec { and: !0, or: 1 << 63, base: 5 }
            };
            let total: usize = runs.iter().map(|(a, b)| b - a).sum();
            let size = len + total + PACK_SLACK;
            let run = |f: &dyn Fn(&mut [u64], &mut [u32]) -> usize| {
                let (mut k, mut i) = (vec![7u64; size], vec![9u32; size]);
                let l = f(&mut k, &mut i);
                (k[..l].to_vec(), i[..l].to_vec(), l)
            };
            let r = &runs[..];
            let want = run(&|k, i| match (pos, zpos) {
                (true, true) => pack_runs_scalar::<true, true>(&q, [x, y, z], r, thr, spec, k, i, len),
                (true, false) => pack_runs_scalar::<true, false>(&q, [x, y, z], r, thr, spec, k, i, len),
                (false, true) => pack_runs_scalar::<false, true>(&q, [x, y, z], r, thr, spec, k, i, len),
                (false, false) => pack_runs_scalar::<false, false>(&q, [x, y, z], r, thr, spec, k, i, len),
            });
            // Every copy this CPU can run.
            for level in SimdLevel::supported() {
                set_thread_cap(Some(level));
                let got = run(&|k, i| match (pos, zpos) {
                    (true, true) => pack_runs::<true, true>(&q, [x, y, z], r, thr, spec, k, i, len),
                    (true, false) => pack_runs::<true, false>(&q, [x, y, z], r, thr, spec, k, i, len),
                    (false, true) => pack_runs::<false, true>(&q, [x, y, z], r, thr, spec, k, i, len),
                    (false, false) => pack_runs::<false, false>(&q, [x, y, z], r, thr, spec, k, i, len),
                }
                .unwrap_or(usize::MAX));
                set_thread_cap(None);
                prop_assert_eq!(&got, &want, "level {}", level);
            }
            // And the reference itself against the plain definition.
            let mut l = len;
            for &(a, b) in &runs {
                for g in a..b {
                    let (p, d) = (&pts[g], d_of(&pts[g]));
                    if d <= thr && (!zpos || p[2] > 0.0) {
                        let key = (d.to_bits() & spec.and) | spec.or | if pos { l as u64 } else { 0 };
                        prop_assert_eq!(want.0[l], key);
                        prop_assert_eq!(want.1[l], spec.base + g as u32);
                        l += 1;
                    }
                }
            }
            prop_assert_eq!(l, want.2);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]
        /// The ranked k smallest equal a sort's, for short lists and for long ones
        /// (cut first), every k; with equal keys the answer is a sort's or refused.
        #[test]
        fn smallest_sorted_equals_sort(seed in 0u64..100_000, n in 1usize..1100, kf in 0.0f64..1.0) {
            use rand::{Rng, SeedableRng};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let k = ((n.min(40) as f64 * kf) as usize).max(1);
            let mut scratch = Vec::new();
            // Distinct keys: random high bits (few values, so many share them, or many),
            // the position in the low bits, as the window searches build them.
            let few = seed % 2 == 0;
            let keys: Vec<u64> = (0..n)
                .map(|j| {
                    let high = if few {
                        (rng.random_range(0..4u64) << 62) | (rng.random_range(0..4u64) << 20)
                    } else {
                        rng.random_range(0..1u64 << 50) << 12
                    };
                    high | j as u64
                })
                .collect();
            for level in SimdLevel::supported() {
                set_thread_cap(Some(level));
                let mut out = vec![0u64; k];
                let done = smallest_sorted(&keys, k, &mut out, &mut scratch);
                let mut want = keys.clone();
                want.sort_unstable();
                if done {
                    prop_assert_eq!(&out[..], &want[..k]);
                } else {
                    // Distinct keys are refused only without AVX-512.
                    prop_assert!(level < SimdLevel::Avx512);
                }
                // With equal keys the answer is a sort's or refused, never wrong.
                for (a, b) in [(0, n - 1), (n / 2, n / 2 + 1), (0, 1)] {
                    if b >= n || a == b {
                        continue;
                    }
                    let mut dup = keys.clone();
                    dup[b] = dup[a];
                    let mut out = vec![0u64; k];
                    let mut want = dup.clone();
                    want.sort_unstable();
                    if smallest_sorted(&dup, k, &mut out, &mut scratch) {
                        prop_assert_eq!(&out[..], &want[..k]);
                    }
                }
                let mut with_max = keys.clone();
                with_max[n / 2] = u64::MAX;
                if n <= RANK_MAX {
                    prop_assert!(!smallest_sorted(&with_max, k, &mut out, &mut scratch));
                }
            }
            set_thread_cap(None);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]
        /// The block scatter (whichever copy runs) equals the scalar one-pixel update
        /// on every pixel of the block and leaves the others alone: ties on distance
        /// and index, infinite and NaN bests, holes, NaN pixels.
        #[test]
        fn scatter_block_equals_the_scalar_update(
            seed in 0u64..100_000,
            rows in 0usize..5,
            cols in 0usize..20,
            pi in 0u32..40,
        ) {
            use rand::{Rng, SeedableRng};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let (gs, bs) = (cols + rng.random_range(0..4), cols + rng.random_range(0..4));
            let (g0, b0) = (rng.random_range(0..3), rng.random_range(0..3));
            let np = g0 + rows * gs + 2;
            let nb = b0 + rows * bs + 2;
            let pts = test_points(&mut rng, np);
            let p = [0.25, -0.5, 0.75];
            let planes = planes_of(&pts);
            let [x, y, z] = &planes;
            let d_of = |q: &[f64; 3]| d2(&p, q);
            // Bests: infinite, exact ties with the new point (either index order), or
            // random.
            let mut bd: Vec<f64> = vec![f64::INFINITY; nb];
            let mut bi: Vec<u32> = vec![u32::MAX; nb];
            for j in 0..nb {
                match rng.random_range(0..4) {
                    0 => {}
                    1 => {
                        let q = &pts[(j % np).min(np - 1)];
                        (bd[j], bi[j]) = (d_of(q), rng.random_range(0..80));
                    }
                    _ => (bd[j], bi[j]) = (rng.random_range(0.0..2.0), rng.random_range(0..80)),
                }
            }
            let (mut bd_ref, mut bi_ref) = (bd.clone(), bi.clone());
            for r in 0..rows {
                for j in 0..cols {
                    let (g, b) = (g0 + r * gs + j, b0 + r * bs + j);
                    let d = d_of(&pts[g]);
                    if d < bd_ref[b] || (d == bd_ref[b] && pi < bi_ref[b]) {
                        (bd_ref[b], bi_ref[b]) = (d, pi);
                    }
                }
            }
            // Every copy this CPU can run: the block kernel, or the row update the
            // scatter passes (itself in every copy).
            let row = crate::organized::scatter_row;
            for level in SimdLevel::supported() {
                set_thread_cap(Some(level));
                let (mut bd, mut bi) = (bd.clone(), bi.clone());
                let ok = scatter_block(&p, pi, [x, y, z], (g0, gs), &mut bd, &mut bi, (b0, bs), (rows, cols), row);
                // A block reaching past the lists is refused.
                let (mut bd2, mut bi2) = (vec![0.0; 3], vec![0u32; 3]);
                let refused = rows == 0 || cols <= 3
                    || !scatter_block(&p, pi, [x, y, z], (g0, gs), &mut bd2, &mut bi2, (0, bs), (rows, cols), row);
                set_thread_cap(None);
                prop_assert!(ok && refused, "level {}", level);
                prop_assert_eq!(bd.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    bd_ref.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), "level {}", level);
                prop_assert_eq!(&bi, &bi_ref, "level {}", level);
            }
        }
    }

    #[test]
    fn bad_runs_and_short_lists_are_refused() {
        let p = [vec![0.0; 4], vec![0.0; 4], vec![1.0; 4]];
        let [x, y, z] = &p;
        let spec = PackSpec { and: !0, or: 0, base: 0 };
        let (mut k, mut i) = (vec![0u64; 4 + PACK_SLACK - 1], vec![0u32; 4 + PACK_SLACK]);
        let pack = |runs: &[(usize, usize)], k: &mut [u64], i: &mut [u32], spec: PackSpec| {
            pack_runs::<false, false>(&[0.0; 3], [x, y, z], runs, 1.0, spec, k, i, 0)
        };
        assert_eq!(pack(&[(0, 4)], &mut k, &mut i, spec), None);
        k.push(0);
        assert_eq!(pack(&[(0, 4)], &mut k, &mut i, spec), Some(4));
        assert_eq!(pack(&[(1, 3), (2, 4)], &mut k, &mut i, spec), Some(4));
        assert_eq!(pack(&[(0, 5)], &mut k, &mut i, spec), None);
        assert_eq!(pack(&[(3, 2)], &mut k, &mut i, spec), None);
        let high = PackSpec { base: u32::MAX - 2, ..spec };
        assert_eq!(pack(&[(0, 4)], &mut k, &mut i, high), None);
        assert_eq!(pack(&[(0, 2)], &mut k, &mut i, high), Some(2));
    }
}
