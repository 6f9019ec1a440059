//! The top-k lists of every exact k-NN search of the crate: [`Candidates`], the exact
//! selection of the `k` best from a gathered candidate list (the window searches of
//! [`crate::grid_knn`] and [`crate::organized`]), and [`TopK`], the incremental list
//! of the ring and tiled searches ([`crate::grid_knn`]) and of [`crate::voxel_knn`].
//!
//! A candidate is a squared distance `d` (f64, non-negative or NaN) and a rank: `0`
//! for the query itself in self-queries, `index + 1` otherwise, so that sorting by
//! `(d, rank)` gives "nearest first, equal distances by ascending index, the query
//! itself first". Both are packed into one `u128` key whose integer order is
//! `f64::total_cmp` on the distance, then the rank (the brute-force reference's
//! order, NaN of either sign included).

use crate::pack::{pack_runs, smallest_sorted, PackSpec, PACK_SLACK};

/// Rank of point `i` (`0` for the query itself, else `i + 1`; fits `u32` for the at
/// most `u32::MAX` points an index holds, whose indices are `< u32::MAX`).
#[inline(always)]
pub(crate) fn rank_of(i: u32, self_idx: Option<u32>) -> u32 {
    if Some(i) == self_idx {
        0
    } else {
        i.wrapping_add(1)
    }
}

/// Point index of a rank (inverse of [`rank_of`]).
#[inline(always)]
pub(crate) fn index_of(rank: u32, self_idx: u32) -> u32 {
    if rank == 0 {
        self_idx
    } else {
        rank - 1
    }
}

/// Per-thread scratch list of `(d, rank)` candidates.
///
/// [`Candidates::select`] ranks `u64` keys (cheap to move, so the standard library's
/// branch-free small sorts apply): the order-preserving bits of `d` with their low
/// [`SLOT_BITS`] replaced by the candidate's slot. That order is exact except among
/// candidates whose distances agree in all the other bits (exact ties, or
/// distances within a relative ~2⁻⁴² of each other); when such a group touches the
/// selected k, all candidates are ranked again by the full `u128` key.
#[derive(Debug, Default, Clone)]
pub(crate) struct Candidates {
    /// Number of candidates.
    n: usize,
    /// Order-preserving distance bits ([`dist_bits`]) and rank of each candidate
    /// (the first `n` entries; the rest is scratch the lists keep, so that adding
    /// candidates does not zero-fill).
    m: Vec<u64>,
    r: Vec<u32>,
    keys: Vec<u64>,
    /// The k best keys when ranked ([`smallest_sorted`]), and its scratch.
    ranked: Vec<u64>,
    cut: Vec<u64>,
    wide: Vec<u128>,
    best: Vec<u128>,
}

/// Slot bits of the fast keys (lists up to `2^SLOT_BITS` candidates).
const SLOT_BITS: u32 = 10;
const SLOT_MASK: u64 = (1 << SLOT_BITS) - 1;

impl Candidates {
    #[inline(always)]
    pub(crate) fn clear(&mut self) {
        self.n = 0;
    }

    #[inline(always)]
    pub(crate) fn len(&self) -> usize {
        self.n
    }

    /// Makes room for `extra` more entries after the candidates.
    #[inline(always)]
    fn reserve(&mut self, extra: usize) {
        let need = self.n + extra;
        if self.m.len() < need {
            let size = need.max(2 * self.m.len()).max(64);
            self.m.resize(size, 0);
            self.r.resize(size, 0);
        }
    }

    /// Adds a candidate.
    #[inline(always)]
    pub(crate) fn push(&mut self, d: f64, rank: u32) {
        self.reserve(1);
        self.m[self.n] = dist_bits(d);
        self.r[self.n] = rank;
        self.n += 1;
    }

    /// Adds the candidates `(d(j), rank(j))`, `j = 0..n`, whose distance is `≤ thr`,
    /// without a branch per candidate.
    #[inline(always)]
    pub(crate) fn extend_within(
        &mut self,
        n: usize,
        thr: f64,
        mut d: impl FnMut(usize) -> f64,
        mut rank: impl FnMut(usize) -> u32,
    ) {
        self.reserve(n);
        let mut len = self.n;
        let (m, r) = (&mut self.m[..len + n], &mut self.r[..len + n]);
        for j in 0..n {
            let dj = d(j);
            m[len] = dist_bits(dj);
            r[len] = rank(j);
            len += usize::from(dj <= thr);
        }
        self.n = len;
    }

    /// Adds the points `g` of the runs `runs` (index ranges into the coordinate
    /// planes) with `z[g] > 0` whose squared distance to `q`
    /// ([`crate::grid_knn::dist2_f64`]'s expression) is `≤ thr`, with rank
    /// `rank0 + g` ([`crate::pack`]'s kernel). Runs outside the planes, or ranks
    /// beyond `u32`, add nothing (callers pass neither).
    #[inline(always)]
    pub(crate) fn extend_runs(
        &mut self,
        q: &[f64; 3],
        planes: [&[f64]; 3],
        runs: &[(usize, usize)],
        thr: f64,
        rank0: u32,
    ) {
        let n: usize = runs.iter().map(|&(a, b)| b.saturating_sub(a)).sum();
        self.reserve(n + PACK_SLACK);
        // The kept distances are ≥ +0 and not NaN: their `dist_bits` is the bits with
        // the sign bit set.
        let spec = PackSpec { and: !0, or: 1 << 63, base: rank0 };
        let len = self.n;
        let (m, r) = (&mut self.m, &mut self.r);
        self.n = pack_runs::<false, true>(q, planes, runs, thr, spec, m, r, len).unwrap_or(len);
    }

    /// The `min(k, len)` best candidates as keys ([`key`]), sorted.
    pub(crate) fn select(&mut self, k: usize) -> &[u128] {
        let n = self.n;
        let k = k.min(n);
        self.best.clear();
        if k == 0 {
            return &self.best;
        }
        if n <= 1 << SLOT_BITS && self.select_fast(k) {
            return &self.best;
        }
        self.wide.clear();
        let (m, r) = (&self.m[..n], &self.r[..n]);
        self.wide.extend(m.iter().zip(r).map(|(&m, &r)| (m as u128) << 32 | r as u128));
        if n > k {
            self.wide.select_nth_unstable(k - 1);
        }
        self.wide[..k].sort_unstable();
        self.best.extend_from_slice(&self.wide[..k]);
        &self.best
    }

    /// The fast path of [`Candidates::select`]; false when a group of equal
    /// truncated distances touches the selection out of order (then nothing is
    /// written).
    fn select_fast(&mut self, k: usize) -> bool {
        let n = self.n;
        self.keys.clear();
        self.keys.extend(self.m[..n].iter().enumerate().map(|(j, &m)| (m & !SLOT_MASK) | j as u64));
        if self.ranked.len() < k {
            self.ranked.resize(k, 0);
        }
        // The k best, sorted: ranked in SIMD lanes where that applies (the keys are
        // distinct: slots), else sorted (short lists: one sort, branch-free small
        // sorts, beats selecting first).
        let top: &[u64] = if smallest_sorted(&self.keys, k, &mut self.ranked, &mut self.cut) {
            &self.ranked[..k]
        } else {
            if n <= 48 {
                self.keys.sort_unstable();
            } else if n > k {
                self.keys.select_nth_unstable(k - 1);
                self.keys[..k].sort_unstable();
            }
            &self.keys[..k]
        };
        let t = |x: u64| x & !SLOT_MASK;
        // Keys with equal truncated distances are in list order, which need not be
        // the order of their full `(d, rank)`: exact when every such pair inside the
        // k best, and the k-th against every later key that shares its truncated
        // distance, is in the right order (exact ties are common: pixels of equal
        // depth either side of a query).
        let full = |x: u64| {
            let j = (x & SLOT_MASK) as usize;
            (self.m[j], self.r[j])
        };
        let (kth, tk) = (top[k - 1], t(top[k - 1]));
        // (The counts first: branch-free scans; the order checks only on ties.)
        let top_ties = top.windows(2).filter(|w| t(w[0]) == t(w[1])).count() > 0;
        let kth_ties = self.keys.iter().filter(|&&x| t(x) == tk).count() > 1;
        if (top_ties && top.windows(2).any(|w| t(w[0]) == t(w[1]) && full(w[0]) >= full(w[1])))
            || (kth_ties
                && self.keys.iter().any(|&x| x > kth && t(x) == tk && full(x) <= full(kth)))
        {
            return false;
        }
        self.best.extend(top.iter().map(|&x| {
            let j = (x & SLOT_MASK) as usize;
            (self.m[j] as u128) << 32 | self.r[j] as u128
        }));
        true
    }
}

/// The bits of `d` mapped so that unsigned order is `f64::total_cmp` (negative
/// values: all bits flipped; others: sign bit set).
#[inline(always)]
fn dist_bits(d: f64) -> u64 {
    let b = d.to_bits();
    if b >> 63 == 1 {
        !b
    } else {
        b | 1 << 63
    }
}

/// The key of `(d, rank)`: [`dist_bits`] of `d`, then the rank.
#[cfg(test)]
#[inline(always)]
pub(crate) fn key(d: f64, rank: u32) -> u128 {
    (dist_bits(d) as u128) << 32 | rank as u128
}

/// Distance of a key.
#[inline(always)]
pub(crate) fn key_dist(key: u128) -> f64 {
    let m = (key >> 32) as u64;
    f64::from_bits(if m >> 63 == 1 { m & !(1 << 63) } else { !m })
}

/// Rank of a key.
#[inline(always)]
pub(crate) fn key_rank(key: u128) -> u32 {
    key as u32
}

/// The k best `(distance², rank)` of one query, ascending by `(d, rank)` in the
/// `f64::total_cmp` order (the one top-k list of the incremental searches: the ring
/// search of [`crate::grid_knn`] and the group scans of [`crate::voxel_knn`]);
/// `rank` as [`rank_of`] (widened). With an admission bound (see [`TopK::reset`])
/// candidates beyond it are never admitted.
#[derive(Debug, Clone, Default)]
pub(crate) struct TopK {
    k: usize,
    len: usize,
    d: Vec<f64>,
    r: Vec<u64>,
    /// Admission bound: the initial bound until full, then the k-th distance.
    worst: f64,
}

impl TopK {
    /// An empty list of `k` entries without admission bound.
    pub(crate) fn new(k: usize) -> Self {
        let mut t = TopK::default();
        t.reset(k, f64::INFINITY);
        t
    }

    /// Empties the list for `k` entries; candidates with distance² `> bound` are not
    /// admitted by [`TopK::push`] (pass `+inf` for none).
    #[inline(always)]
    pub(crate) fn reset(&mut self, k: usize, bound: f64) {
        self.k = k;
        self.len = 0;
        if self.d.len() < k {
            self.d.resize(k, 0.0);
            self.r.resize(k, 0);
        }
        self.worst = bound;
    }

    /// Empties the list (same `k`, no admission bound).
    #[inline(always)]
    pub(crate) fn clear(&mut self) {
        self.reset(self.k, f64::INFINITY);
    }

    /// Capacity `k`.
    #[inline(always)]
    pub(crate) fn k(&self) -> usize {
        self.k
    }

    /// True when `k` entries are held.
    #[inline(always)]
    pub(crate) fn full(&self) -> bool {
        self.len >= self.k
    }

    /// The admission bound: the k-th distance once full (`+inf`, or the bound of
    /// [`TopK::reset`], before).
    #[inline(always)]
    pub(crate) fn worst(&self) -> f64 {
        self.worst
    }

    /// Admits `(d, rank)` when it is among the k best and within the admission
    /// bound. NaN distances (and a NaN k-th) take [`TopK::push_total`].
    #[inline(always)]
    pub(crate) fn push(&mut self, d: f64, rank: u64) {
        if d > self.worst {
            return;
        }
        if d.is_nan() || self.worst.is_nan() {
            return self.push_total(d, rank);
        }
        if self.k == 0 {
            return;
        }
        let mut i = if self.len < self.k {
            self.len += 1;
            self.len - 1
        } else {
            let last = self.k - 1;
            if d == self.d[last] && rank > self.r[last] {
                return;
            }
            last
        };
        while i > 0 {
            let (pd, pr) = (self.d[i - 1], self.r[i - 1]);
            if pd < d || (pd == d && pr < rank) {
                break;
            }
            self.d[i] = pd;
            self.r[i] = pr;
            i -= 1;
        }
        self.d[i] = d;
        self.r[i] = rank;
        if self.len == self.k {
            self.worst = self.d[self.k - 1];
        }
    }

    /// As [`TopK::push`] in the `f64::total_cmp` order, for any distance (NaN too)
    /// and without the admission bound.
    pub(crate) fn push_total(&mut self, d: f64, rank: u64) {
        use std::cmp::Ordering;
        if self.k == 0 {
            return;
        }
        let key = |a: f64, ra: u64, b: f64, rb: u64| a.total_cmp(&b).then(ra.cmp(&rb));
        let mut i = if self.len < self.k {
            self.len += 1;
            self.len - 1
        } else {
            let last = self.k - 1;
            if key(d, rank, self.d[last], self.r[last]) != Ordering::Less {
                return;
            }
            last
        };
        while i > 0 && key(self.d[i - 1], self.r[i - 1], d, rank) == Ordering::Greater {
            self.d[i] = self.d[i - 1];
            self.r[i] = self.r[i - 1];
            i -= 1;
        }
        self.d[i] = d;
        self.r[i] = rank;
        if self.len == self.k {
            self.worst = self.d[self.k - 1];
        }
    }

    /// Writes the held indices (rank → index, `self_idx` for rank 0) into `out`.
    pub(crate) fn write(&self, out: &mut [u32], self_idx: u32) {
        for (o, &r) in out.iter_mut().zip(&self.r[..self.len]) {
            *o = if r == 0 { self_idx } else { (r - 1) as u32 };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn selection_orders_by_distance_then_rank() {
        let mut c = Candidates::default();
        for (d, r) in [(0.5, 9), (0.25, 4), (0.5, 2), (0.0, 7), (f64::NAN, 1), (0.0, 3)] {
            c.push(d, r);
        }
        let best: Vec<(f64, u32)> =
            c.select(4).iter().map(|&k| (key_dist(k), key_rank(k))).collect();
        assert_eq!(best, vec![(0.0, 3), (0.0, 7), (0.25, 4), (0.5, 2)]);
        // NaN sorts last, a negative NaN first (`total_cmp`).
        assert_eq!(key_rank(c.select(6)[5]), 1);
        assert_eq!(c.select(10).len(), 6);
        c.push(-f64::NAN, 11);
        assert_eq!(key_rank(c.select(1)[0]), 11);
        for d in [0.0, 1e-300, 0.3, 7.5e10, f64::INFINITY] {
            assert_eq!(key_dist(key(d, 3)), d);
        }
        let mut v = [3.0, -1.0, 0.0, f64::NAN, -f64::NAN, 1e-9, f64::INFINITY];
        let mut by_key = v;
        by_key.sort_by_key(|&d| key(d, 0));
        v.sort_by(f64::total_cmp);
        assert_eq!(by_key.map(f64::to_bits), v.map(f64::to_bits));
        assert_eq!(index_of(rank_of(5, Some(5)), 5), 5);
        assert_eq!(index_of(rank_of(5, Some(2)), 2), 5);
    }

    #[test]
    fn topk_matches_a_full_sort() {
        let ds = [0.5, 0.25, f64::NAN, 0.5, 0.0, -f64::NAN, 0.25, 1.0, 0.5, f64::INFINITY];
        for k in 0..=ds.len() + 1 {
            let mut t = TopK::new(k);
            for (i, &d) in ds.iter().enumerate() {
                t.push(d, i as u64 + 1);
            }
            let mut all: Vec<(f64, u64)> =
                ds.iter().enumerate().map(|(i, &d)| (d, i as u64 + 1)).collect();
            all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let mut out = vec![u32::MAX; k.min(ds.len())];
            t.write(&mut out, 0);
            let want: Vec<u32> = all.iter().take(k).map(|p| p.1 as u32 - 1).collect();
            assert_eq!(out, want, "k = {k}");
        }
    }
}
