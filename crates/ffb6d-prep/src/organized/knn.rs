//! Point → k nearest grid pixels (FFB6D's `r2p`): growing windows around each query's
//! projection, the queries in 8 × 8 tiles carrying the previous window and threshold.

use rayon::prelude::*;

use super::grid::{OrganizedGrid, QProj};
use crate::grid_knn::{dist2_f64, IndexError};
use crate::kbest::{key_dist, key_rank, Candidates};
use crate::pack::WINDOW_RUNS;

/// Widest window half-width (pixels) the direct searches try before handing the query
/// to the general index.
const MAX_WINDOW_PX: f64 = 96.0;

/// Largest window (grid pixels) and number of windows per [`OrganizedGrid::knn_rows`]
/// call searched directly beyond [`MAX_WINDOW_PX`] (isolated queries: on the
/// YCB-Video frame about 10 of 3,200 at stride 2; building the general index instead
/// costs more than 10 such windows).
const BIG_WINDOW_PIXELS: f64 = 65_536.0;
const BIG_WINDOWS: usize = 64;

/// Pixels sampled for the threshold of [`OrganizedGrid::knn_whole_grid`].
const WHOLE_GRID_SAMPLE: usize = 1024;

/// Queries per [`OrganizedGrid::knn_rows`] call the direct search cannot answer that
/// are searched over the whole grid; beyond, the general index is built.
const BRUTE_QUERIES: usize = 4;

/// Queries per parallel chunk of [`OrganizedGrid::knn_rows`] (in tile order: each
/// takes its guesses from its predecessor).
const KNN_CHUNK: usize = 64;

impl OrganizedGrid<'_> {
    /// The `k` nearest grid pixels of every query (row-major `queries.len() × min(k,
    /// gw·gh)`, nearest first, ties by ascending pixel index), in parallel. Exact.
    pub fn knn_rows(&self, queries: &[[f32; 3]], k: usize) -> Result<Vec<u32>, IndexError> {
        let n = self.pts.len();
        let kk = k.min(n);
        if kk == 0 {
            return Ok(Vec::new());
        }
        if u32::try_from(n).is_err() {
            return Err(IndexError::TooManyPoints(n));
        }
        // Initial window: about 2·k pixels.
        let w0 = self.stride * ((2.0 * kk as f64).sqrt() * 0.5).ceil().max(1.0);
        // The queries in tiles of 8 × 8 grid pixels around their projection, so that
        // each query's window and distance guesses come from a neighbour.
        let (tw, th) = (self.gw.div_ceil(8), self.gh.div_ceil(8));
        let n_tiles = tw * th;
        let tile_of = |q: &[f32; 3]| -> usize {
            let Some(qp) = QProj::new(&self.proj, q) else { return n_tiles };
            let j = (qp.u / self.stride).round().clamp(0.0, (self.gw - 1) as f64) as usize;
            let i = (qp.v / self.stride).round().clamp(0.0, (self.gh - 1) as f64) as usize;
            (i / 8) * tw + j / 8
        };
        let tiles: Vec<u32> = queries.iter().map(|q| tile_of(q) as u32).collect();
        let mut start = vec![0u32; n_tiles + 2];
        for &t in &tiles {
            start[t as usize + 1] += 1;
        }
        for t in 0..=n_tiles {
            start[t + 1] += start[t];
        }
        let mut order = vec![0u32; queries.len()];
        for (qi, &t) in tiles.iter().enumerate() {
            order[start[t as usize] as usize] = qi as u32;
            start[t as usize] += 1;
        }
        let big = std::sync::atomic::AtomicUsize::new(0);
        let brute = std::sync::atomic::AtomicUsize::new(0);
        let mut sorted = vec![0u32; queries.len() * kk];
        sorted.par_chunks_mut(kk * KNN_CHUNK).zip(order.par_chunks(KNN_CHUNK)).try_for_each(
            |(o, qs)| -> Result<(), IndexError> {
                let mut c = Candidates::default();
                let (mut w, mut thr) = (w0, f64::INFINITY);
                for (row, &qi) in o.chunks_mut(kk).zip(qs) {
                    let q = &queries[qi as usize];
                    match self.knn_direct(q, kk, w, thr, &big, &mut c, row) {
                        Some((need, dk)) => {
                            w = (need * 1.2).clamp(w0 * 0.5, MAX_WINDOW_PX);
                            thr = dk * 1.5;
                        }
                        // A few queries per call are searched over the whole grid (about
                        // as fast as building the general index once; on the YCB-Video
                        // frame about one per frame comes here), the rest in the index.
                        None if brute.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
                            < BRUTE_QUERIES =>
                        {
                            self.knn_whole_grid(q, kk, &mut c, row)
                        }
                        None => row.copy_from_slice(&self.index()?.knn(q, kk)),
                    }
                }
                Ok(())
            },
        )?;
        let mut out = vec![0u32; queries.len() * kk];
        for (j, &qi) in order.iter().enumerate() {
            let qi = qi as usize;
            out[qi * kk..(qi + 1) * kk].copy_from_slice(&sorted[j * kk..(j + 1) * kk]);
        }
        Ok(out)
    }

    /// k-NN of `q` by growing windows (half-width `w0` pixels at first), written to
    /// `row` (`k` entries). Only pixels within squared distance `thr` (m², a guess;
    /// `+inf` for none) are ranked while the k-th is within it (exact: the others are
    /// farther than the k-th), else the guess is dropped. Returns the half-width the
    /// answer needed and its k-th squared distance, `None` when the general index
    /// must answer.
    fn knn_direct(
        &self,
        q: &[f32; 3],
        k: usize,
        w0: f64,
        thr: f64,
        big: &std::sync::atomic::AtomicUsize,
        c: &mut Candidates,
        row: &mut [u32],
    ) -> Option<(f64, f64)> {
        let qp = QProj::new(&self.proj, q)?;
        let [xs, ys, zs] = &self.planes;
        let (mut wu, mut wv) = (w0, w0);
        let mut thr = if thr >= 0.0 { thr } else { f64::INFINITY };
        let dh = dist2_f64(&[0.0; 3], q);
        let q64 = [q[0] as f64, q[1] as f64, q[2] as f64];
        loop {
            c.clear();
            if let (Some((j0, j1)), Some((i0, i1))) =
                (self.range(qp.u, wu, self.gw), self.range(qp.v, wv, self.gh))
            {
                // The window's rows, up to `WINDOW_RUNS` per kernel call. Pixels with
                // Z ≤ 0 are not candidates here: they are the holes and `other`, added
                // below.
                let mut runs = [(0usize, 0usize); WINDOW_RUNS];
                let mut i = i0;
                while i <= i1 {
                    let m = (i1 + 1 - i).min(WINDOW_RUNS);
                    for (r, run) in runs[..m].iter_mut().enumerate() {
                        let base = (i + r) * self.gw;
                        *run = (base + j0, base + j1 + 1);
                    }
                    c.extend_runs(&q64, [xs, ys, zs], &runs[..m], thr, 1);
                    i += m;
                }
            }
            // Pixels that are not binned: holes (all at distance |q|², only the k
            // lowest indices can enter; beyond the threshold like the others) and the
            // rest (checked one by one). Non-hole pixels with Z > 0 that are not finite
            // cannot occur here (they would be in `other`).
            if dh <= thr {
                for &h in self.holes.iter().take(k) {
                    c.push(dh, h + 1);
                }
            }
            for &o in &self.other {
                let d = dist2_f64(&self.pts[o as usize], q);
                if d.is_nan() {
                    return None;
                }
                c.push(d, o + 1);
            }
            if c.len() < k {
                if thr < f64::INFINITY {
                    thr = f64::INFINITY;
                    continue;
                }
                if wu >= MAX_WINDOW_PX && wv >= MAX_WINDOW_PX {
                    if !self.big_window(2.0 * wu, 2.0 * wv, big) {
                        return None;
                    }
                    (wu, wv) = (2.0 * wu, 2.0 * wv);
                } else {
                    wu = (wu * 2.0).min(MAX_WINDOW_PX);
                    wv = (wv * 2.0).min(MAX_WINDOW_PX);
                }
                continue;
            }
            let best = c.select(k);
            let dk = best.last().map_or(f64::INFINITY, |&b| key_dist(b));
            // Pixels left out by the threshold are farther than it: exact only when the
            // k-th is within it.
            if thr < f64::INFINITY && (dk > thr || dk.is_nan()) {
                thr = f64::INFINITY;
                continue;
            }
            let (nu, nv) = match qp.bound(dk) {
                Some((bu, bv)) => (bu + self.dev_u, bv + self.dev_v),
                // The k-th is as far as the camera (holes fill the list): only the
                // whole grid covers it; the window doubles.
                None => (2.0 * wu, 2.0 * wv),
            };
            // Covered by the window, or the window spans the whole grid.
            let (u_max, v_max) =
                (self.stride * (self.gw - 1) as f64, self.stride * (self.gh - 1) as f64);
            let u_ok = nu <= wu || (qp.u - wu <= 0.0 && qp.u + wu >= u_max);
            let v_ok = nv <= wv || (qp.v - wv <= 0.0 && qp.v + wv >= v_max);
            if u_ok && v_ok {
                for (o, &b) in row.iter_mut().zip(best) {
                    *o = key_rank(b) - 1;
                }
                return Some((nu.max(nv), dk));
            }
            // One more pass with the window of the current k-th distance: it holds
            // every pixel nearer than that, so it is covered after the pass. A wide
            // window (an isolated query) is searched directly a limited number of
            // times per call (`big`), ranking only the pixels within that k-th
            // distance; beyond, the general index answers.
            if nu > MAX_WINDOW_PX || nv > MAX_WINDOW_PX {
                if !self.big_window(nu, nv, big) {
                    return None;
                }
                thr = thr.min(dk);
            }
            wu = wu.max(nu * (1.0 + 1e-9) + 1e-6);
            wv = wv.max(nv * (1.0 + 1e-9) + 1e-6);
        }
    }

    /// The `k` nearest pixels of `q` (`k ≤ gw·gh`) among all of them, written to
    /// `row`: exact for any query (the answer of the general index).
    pub(super) fn knn_whole_grid(
        &self,
        q: &[f32; 3],
        k: usize,
        c: &mut Candidates,
        row: &mut [u32],
    ) {
        let q64 = q.map(f64::from);
        let [xs, ys, zs] = &self.planes;
        // A threshold: the k-th smallest distance of pixels with Z > 0 taken at even
        // steps (at least k pixels lie within it, so the k nearest do).
        let n = self.pts.len();
        let mut sample: Vec<f64> = (0..WHOLE_GRID_SAMPLE.min(n))
            .map(|i| i * n / WHOLE_GRID_SAMPLE.min(n))
            .filter(|&g| zs[g] > 0.0)
            .map(|g| dist2_f64(&self.pts[g], q))
            .collect();
        let thr = if sample.len() >= k {
            *sample.select_nth_unstable_by(k - 1, f64::total_cmp).1
        } else {
            f64::INFINITY
        };
        c.clear();
        // Pixels with Z > 0 (all finite in an organised grid), then the holes (all at
        // |q|²: the k lowest indices can enter) and the others (Z ≤ 0), each once.
        c.extend_runs(&q64, [xs, ys, zs], &[(0, n)], thr, 1);
        let dh = dist2_f64(&[0.0; 3], q);
        for &h in self.holes.iter().take(k) {
            c.push(dh, h + 1);
        }
        for &o in &self.other {
            c.push(dist2_f64(&self.pts[o as usize], q), o + 1);
        }
        for (o, &b) in row.iter_mut().zip(c.select(k)) {
            *o = key_rank(b) - 1;
        }
    }

    /// Whether a window of half-widths `(wu, wv)` pixels beyond [`MAX_WINDOW_PX`] may
    /// be searched directly (at most [`BIG_WINDOW_PIXELS`] grid pixels, and at most
    /// [`BIG_WINDOWS`] such passes per call, counted in `big`).
    fn big_window(&self, wu: f64, wv: f64, big: &std::sync::atomic::AtomicUsize) -> bool {
        let area = (2.0 * wu / self.stride + 1.0) * (2.0 * wv / self.stride + 1.0);
        area <= BIG_WINDOW_PIXELS
            && big.fetch_add(1, std::sync::atomic::Ordering::Relaxed) < BIG_WINDOWS
    }
}
