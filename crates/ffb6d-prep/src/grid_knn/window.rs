//! The window search: one window of cells per query, the queries in cell order, each
//! window sized from its predecessor's need (k > 1 and the self rows).

use super::{dist2_f64, floor_i64, ProjectedIndex};
use crate::kbest::{index_of, key_dist, key_rank, rank_of, Candidates, TopK};
use crate::pack::{pack_runs, smallest_sorted, PackSpec, PACK_SLACK, WINDOW_RUNS};

/// Per-thread scratch of [`ProjectedIndex::query_window`].
#[derive(Debug)]
struct WindowScratch {
    cand: Candidates,
    top: TopK,
    /// Fast-path keys (truncated distance bits | list position) and their slots.
    keys: Vec<u64>,
    slots: Vec<u32>,
    /// The k best keys when ranked ([`smallest_sorted`]), and its scratch.
    ranked: Vec<u64>,
    cut: Vec<u64>,
}

impl WindowScratch {
    fn new(k: usize) -> Self {
        WindowScratch {
            cand: Candidates::default(),
            top: TopK::new(k),
            keys: Vec::new(),
            slots: Vec::new(),
            ranked: Vec::new(),
            cut: Vec::new(),
        }
    }
}

/// List-position bits of the fast window path's keys (lists up to `2^FAST_BITS`).
const FAST_BITS: u32 = 10;
const FAST_MASK: u64 = (1 << FAST_BITS) - 1;

impl ProjectedIndex {
    /// Exact k-NN of `q` (`kk = min(k, len)` results written to `out`) from one
    /// window of cells around its projection, of half-width `w_px` (pixels) at first.
    /// The window's points (plus the unbinned ones) are ranked exactly
    /// ([`Candidates`]); the answer is accepted when the bound window of the k-th
    /// distance lies inside the gathered cells (or they are the whole grid), else the
    /// window grows to that bound (a few times) before the ring search answers.
    /// Only candidates within squared distance `d_guess` (m²) are ranked while at
    /// least `kk` of them are (exact: all others are farther than the k-th); a guess
    /// that leaves fewer is dropped. Returns the half-width the accepted answer needed
    /// and its k-th squared distance (the next nearby query's guesses), or `None`
    /// when the ring search or brute force answered.
    fn query_window(
        &self,
        q: &[f32; 3],
        self_idx: Option<u32>,
        kk: usize,
        w_px: f64,
        d_guess: f64,
        sc: &mut WindowScratch,
        out: &mut [u32],
    ) -> Option<(f64, f64)> {
        let si = self_idx.unwrap_or(0);
        let ring = |sc: &mut WindowScratch, out: &mut [u32]| {
            self.query(q, self_idx, &mut sc.top);
            sc.top.write(out, si);
            None
        };
        if kk == 0 || self.pts64.is_empty() {
            return ring(sc, out);
        }
        let Some(qp) = self.query_proj(q) else { return ring(sc, out) };
        let (cw, ch) = (self.cw as i64, self.ch as i64);
        let cell = self.cell;
        let cell_u = |u: f64| floor_i64(((u - self.u0) / cell).clamp(-1.0, cw as f64));
        let cell_v = |v: f64| floor_i64(((v - self.v0) / cell).clamp(-1.0, ch as f64));
        let q64 = [q[0] as f64, q[1] as f64, q[2] as f64];
        let dh = dist2_f64(&[0.0; 3], q);
        let mut w = if w_px.is_finite() { w_px.max(1e-3) } else { cell };
        let mut thr = if d_guess >= 0.0 { d_guess } else { f64::INFINITY };
        for _ in 0..5 {
            let (cu0, cu1) = (cell_u(qp.uq - w).max(0), cell_u(qp.uq + w).min(cw - 1));
            let (cv0, cv1) = (cell_v(qp.vq - w).max(0), cell_v(qp.vq + w).min(ch - 1));
            let whole = cu0 == 0 && cv0 == 0 && cu1 == cw - 1 && cv1 == ch - 1;
            let c = &mut sc.cand;
            c.clear();
            if cu0 <= cu1 {
                for v in cv0..=cv1 {
                    let row = (v * cw) as usize;
                    let a = self.start[row + cu0 as usize] as usize;
                    let b = self.start[row + cu1 as usize + 1] as usize;
                    let (pts, idx) = (&self.pts64[a..b], &self.idx[a..b]);
                    c.extend_within(
                        b - a,
                        thr,
                        |j| {
                            let p = &pts[j];
                            let (dx, dy, dz) = (p[0] - q64[0], p[1] - q64[1], p[2] - q64[2]);
                            dx * dx + dy * dy + dz * dz
                        },
                        |j| rank_of(idx[j], self_idx),
                    );
                }
            }
            // Unbinned points: tested without the threshold (NaN distances too).
            for (p, &i) in self.other_pts.iter().zip(&self.other_idx) {
                c.push(dist2_f64(p, q), rank_of(i, self_idx));
            }
            // All holes are at the same distance: only the k lowest indices can enter.
            for &i in self.holes.iter().take(kk) {
                c.push(dh, rank_of(i, self_idx));
            }
            if c.len() < kk {
                if thr < f64::INFINITY {
                    thr = f64::INFINITY;
                    continue;
                }
                if !whole {
                    w *= 2.0;
                    continue;
                }
            }
            let best = c.select(kk);
            let dk = best.last().map_or(f64::INFINITY, |&b| key_dist(b));
            // Filtered-out binned points are farther than `thr`: the list is the exact
            // k best only when its k-th is within `thr` (unbinned points may fill it
            // beyond).
            let within = dk <= thr;
            if thr < f64::INFINITY && !within {
                thr = f64::INFINITY;
                continue;
            }
            let (need, covered) = self.certify(&qp, dk, (cu0, cu1, cv0, cv1), whole);
            if covered {
                for (o, &b) in out.iter_mut().zip(best) {
                    *o = index_of(key_rank(b), si);
                }
                return Some((need.unwrap_or(w), dk));
            }
            match need {
                Some(n) if n.is_finite() => w = w.max(n * (1.0 + 1e-9) + 1e-6),
                _ => break,
            }
        }
        ring(sc, out)
    }

    /// The common case of [`ProjectedIndex::query_window`] (same arguments and
    /// result, the query itself first by its distance 0): a set without unbinned
    /// points, a query that uses the bins, and an answer without equal distances.
    /// Each window's candidates within the threshold get one `u64` key, the
    /// order-preserving bits of their (non-negative) f64 distance with the low
    /// [`FAST_BITS`] replaced by their list position, and are sorted; the order is
    /// exact unless two keys of the k best, or the k-th and a later one, agree in the
    /// other bits, and then (or when more than `2^FAST_BITS` candidates are in a
    /// window, or the window must grow past five passes) `None` is returned with
    /// nothing written, and the general path answers. Accepted with the
    /// certificate of [`ProjectedIndex::query_window`].
    fn query_window_fast(
        &self,
        q: &[f32; 3],
        kk: usize,
        w_px: f64,
        d_guess: f64,
        sc: &mut WindowScratch,
        out: &mut [u32],
    ) -> Option<(f64, f64)> {
        if kk == 0 || self.pts64.is_empty() || !self.holes.is_empty() || !self.other_pts.is_empty()
        {
            return None;
        }
        let qp = self.query_proj(q)?;
        let (cw, ch) = (self.cw as i64, self.ch as i64);
        let cell = self.cell;
        let cell_u = |u: f64| floor_i64(((u - self.u0) / cell).clamp(-1.0, cw as f64));
        let cell_v = |v: f64| floor_i64(((v - self.v0) / cell).clamp(-1.0, ch as f64));
        let q64 = [q[0] as f64, q[1] as f64, q[2] as f64];
        let mut w = if w_px.is_finite() { w_px.max(1e-3) } else { cell };
        let mut thr = if d_guess >= 0.0 { d_guess } else { f64::INFINITY };
        let WindowScratch { keys, slots, ranked, cut, .. } = sc;
        let [xs, ys, zs] = &self.planes;
        let planes = [&xs[..], &ys[..], &zs[..]];
        if ranked.len() < kk {
            ranked.resize(kk, 0);
        }
        for _ in 0..5 {
            let (cu0, cu1) = (cell_u(qp.uq - w).max(0), cell_u(qp.uq + w).min(cw - 1));
            let (cv0, cv1) = (cell_v(qp.vq - w).max(0), cell_v(qp.vq + w).min(ch - 1));
            let whole = cu0 == 0 && cv0 == 0 && cu1 == cw - 1 && cv1 == ch - 1;
            let mut len = 0usize;
            if cu0 <= cu1 {
                // The window's rows of cells (each a run of slots), up to
                // `WINDOW_RUNS` per kernel call.
                let mut runs = [(0usize, 0usize); WINDOW_RUNS];
                let mut v = cv0;
                while v <= cv1 {
                    let m = (cv1 + 1 - v).min(WINDOW_RUNS as i64);
                    let mut n = 0usize;
                    for (r, run) in runs[..m as usize].iter_mut().enumerate() {
                        let row = ((v + r as i64) * cw) as usize;
                        let a = self.start[row + cu0 as usize] as usize;
                        let b = self.start[row + cu1 as usize + 1] as usize;
                        *run = (a, b);
                        n += b - a;
                    }
                    if len + n > 1 << FAST_BITS {
                        return None;
                    }
                    if keys.len() < len + n + PACK_SLACK {
                        keys.resize(len + n + PACK_SLACK, 0);
                        slots.resize(len + n + PACK_SLACK, 0);
                    }
                    // Keys: the distance's bits (d ≥ 0 and finite, from finite f32
                    // coordinates: its bits order) with the list position in the low
                    // bits; ids: the slots.
                    let spec = PackSpec { and: !FAST_MASK, or: 0, base: 0 };
                    let rs = &runs[..m as usize];
                    len = pack_runs::<true, false>(&q64, planes, rs, thr, spec, keys, slots, len)?;
                    v += m;
                }
            }
            if len < kk {
                if thr < f64::INFINITY {
                    thr = f64::INFINITY;
                    continue;
                }
                if !whole {
                    w *= 2.0;
                    continue;
                }
                return None;
            }
            let ks = &mut keys[..len];
            let t = |x: u64| x & !FAST_MASK;
            // The k best, sorted: ranked in SIMD lanes where that applies, else sorted
            // (short lists: one sort, branch-free small sorts, beats selecting first).
            let top: &[u64] = if smallest_sorted(ks, kk, ranked, cut) {
                &ranked[..kk]
            } else {
                if len <= 48 {
                    ks.sort_unstable();
                } else {
                    ks.select_nth_unstable(kk - 1);
                    ks[..kk].sort_unstable();
                }
                &ks[..kk]
            };
            // Keys with equal truncated distances are in list order (cell order),
            // which need not be the order of their full distance and index: exact when
            // every such pair inside the k best, and the k-th against every later key
            // that shares its truncated distance, is in the right order. Ties at
            // distance 0 (a duplicate of the query, which may be the query's own
            // point and then comes first) go to the general path.
            let full = |x: u64| {
                let s = slots[(x & FAST_MASK) as usize] as usize;
                let p = &self.pts64[s];
                let (dx, dy, dz) = (p[0] - q64[0], p[1] - q64[1], p[2] - q64[2]);
                let d = dx * dx + dy * dy + dz * dz;
                (d.to_bits(), self.idx[s])
            };
            let in_order = |a: u64, b: u64| {
                let (fa, fb) = (full(a), full(b));
                fa.0 != 0 && fa < fb
            };
            let (kth, tk) = (top[kk - 1], t(top[kk - 1]));
            // (The counts first: branch-free scans; the order checks only on ties.)
            let top_ties = top.windows(2).filter(|p| t(p[0]) == t(p[1])).count() > 0;
            let kth_ties = ks.iter().filter(|&&x| t(x) == tk).count() > 1;
            if (top_ties && top.windows(2).any(|p| t(p[0]) == t(p[1]) && !in_order(p[0], p[1])))
                || (kth_ties && ks.iter().any(|&x| x > kth && t(x) == tk && !in_order(kth, x)))
            {
                return None;
            }
            // All candidates are within `thr`, so is the k-th: exact for the window.
            let pk = &self.pts64[slots[(top[kk - 1] & FAST_MASK) as usize] as usize];
            let (dx, dy, dz) = (pk[0] - q64[0], pk[1] - q64[1], pk[2] - q64[2]);
            let dk = dx * dx + dy * dy + dz * dz;
            let (need, covered) = self.certify(&qp, dk, (cu0, cu1, cv0, cv1), whole);
            if covered {
                for (o, &key) in out.iter_mut().zip(top) {
                    *o = self.idx[slots[(key & FAST_MASK) as usize] as usize];
                }
                return Some((need.unwrap_or(w), dk));
            }
            match need {
                Some(n) if n.is_finite() => w = w.max(n * (1.0 + 1e-9) + 1e-6),
                _ => return None,
            }
        }
        None
    }
}

/// Growth of a query's first window over the half-width its predecessor in cell
/// order needed.
const WINDOW_GUESS_GROWTH: f64 = 1.2;

/// Growth of a query's candidate threshold (squared distance) over its
/// predecessor's k-th squared distance.
const DIST_GUESS_GROWTH: f64 = 1.5;

/// Queries per parallel chunk of the window searches (in cell order: the chunk's
/// windows are neighbours).
const WINDOW_CHUNK: usize = 128;

/// Rows of the window search ([`ProjectedIndex::query_window`]) for the queries
/// `order` (query indices, in cell order so that each query's window guess comes from
/// a neighbour), written to row `order[j]` of the result (row-major
/// `n_rows × kk`). `query(i)` is query `i`, `self_query`: query `i` is point `i`.
fn window_rows<Q>(
    index: &ProjectedIndex,
    order: &[u32],
    n_rows: usize,
    kk: usize,
    self_query: bool,
    query: Q,
) -> Vec<u32>
where
    Q: Fn(u32) -> [f32; 3] + Sync,
{
    use rayon::prelude::*;
    let origin_row = if self_query { Vec::new() } else { index.knn(&[0.0; 3], kk) };
    // The first guess: about 2k points per window at the mean density.
    let w0 = index.cell * ((2.0 * kk as f64).sqrt() * 0.5).max(1.0);
    let mut sorted = vec![0u32; order.len() * kk];
    sorted.par_chunks_mut(kk * WINDOW_CHUNK).zip(order.par_chunks(WINDOW_CHUNK)).for_each(
        |(o, qs)| {
            let mut sc = WindowScratch::new(kk);
            let (mut w, mut dg) = (w0, f64::INFINITY);
            for (row, &qi) in o.chunks_mut(kk).zip(qs) {
                let q = query(qi);
                if !self_query && q == [0.0; 3] {
                    row.copy_from_slice(&origin_row);
                    continue;
                }
                let si = self_query.then_some(qi);
                let fast = index.query_window_fast(&q, kk, w, dg, &mut sc, row);
                let res = match fast {
                    Some(r) => Some(r),
                    None => index.query_window(&q, si, kk, w, dg, &mut sc, row),
                };
                if let Some((need, dk)) = res {
                    w = need * WINDOW_GUESS_GROWTH;
                    dg = dk * DIST_GUESS_GROWTH;
                }
            }
        },
    );
    let mut pos = vec![u32::MAX; n_rows];
    for (j, &qi) in order.iter().enumerate() {
        pos[qi as usize] = j as u32;
    }
    let mut out = vec![0u32; n_rows * kk];
    out.par_chunks_mut(kk * 256).enumerate().for_each(|(c, o)| {
        for (r, row) in o.chunks_mut(kk).enumerate() {
            let j = pos[c * 256 + r] as usize;
            row.copy_from_slice(&sorted[j * kk..(j + 1) * kk]);
        }
    });
    out
}

/// Self-k-NN rows as [`knn_self_rows`], by one window per point in cell order
/// (exact; [`ProjectedIndex::query_window`]).
///
/// [`knn_self_rows`]: super::knn_self_rows
pub fn knn_self_rows_window(index: &ProjectedIndex, k: usize) -> Vec<u32> {
    let kk = k.min(index.len());
    if kk == 0 {
        return Vec::new();
    }
    let order: Vec<u32> = index.cell_order().collect();
    window_rows(index, &order, index.len(), kk, true, |i| index.all[i as usize])
}

/// `k`-NN rows as [`knn_rows`], by one window per query, the queries taken in the
/// order of their projection's cell (exact; [`ProjectedIndex::query_window`]).
///
/// [`knn_rows`]: super::knn_rows
pub fn knn_rows_window(index: &ProjectedIndex, queries: &[[f32; 3]], k: usize) -> Vec<u32> {
    let kk = k.min(index.len());
    if kk == 0 || queries.is_empty() {
        return Vec::new();
    }
    let n_cells = index.cw * index.ch;
    // Counting sort of the queries by cell (`n_cells`: not projectable or off-grid).
    let cell_of: Vec<u32> = queries
        .iter()
        .map(|q| {
            index
                .query_proj(q)
                .and_then(|qp| {
                    let fu = ((qp.uq - index.u0) / index.cell).floor();
                    let fv = ((qp.vq - index.v0) / index.cell).floor();
                    (fu >= 0.0 && fv >= 0.0 && fu < index.cw as f64 && fv < index.ch as f64)
                        .then(|| fv as u32 * index.cw as u32 + fu as u32)
                })
                .unwrap_or(n_cells as u32)
        })
        .collect();
    let mut start = vec![0u32; n_cells + 2];
    for &c in &cell_of {
        start[c as usize + 1] += 1;
    }
    for c in 0..=n_cells {
        start[c + 1] += start[c];
    }
    let mut order = vec![0u32; queries.len()];
    for (qi, &c) in cell_of.iter().enumerate() {
        order[start[c as usize] as usize] = qi as u32;
        start[c as usize] += 1;
    }
    window_rows(index, &order, queries.len(), kk, false, |i| queries[i as usize])
}
