//! Exact k-nearest-neighbour search for camera-frame point sets, accelerated by binning
//! the points by their image projection.
//!
//! Every point set FFB6D searches (sampled points, sub-sampled levels, the stride-`s`
//! xyz grids) is seen by one camera, so a point's projection `u = fx·X/Z + cx`,
//! `v = fy·Y/Z + cy` locates it in a 2-D bucket grid ("cells" of `cell × cell`
//! projected pixels). A query with `Z > 0` visits cells in Chebyshev rings around its
//! own projection and stops once its current k-th distance `r` is provably covered:
//! any point `c` with `|c − q| ≤ r < Z_q` has
//! `|u_c − u_q| ≤ fx·r·√(X_q² + Z_q²) / ((Z_q − r)·Z_q)` (and the same in `v` with
//! `fy`, `Y_q`), by Cauchy–Schwarz on `X_c/Z_c − X_q/Z_q`. The bound holds for any
//! positive `fx`, `fy`, so the intrinsics only affect speed, never the result.
//!
//! Three exact strategies share this bound: one window of cells per query
//! ([`knn_rows_window`], [`knn_self_rows_window`]: the queries in cell order, each
//! window sized by its predecessor's need, its points ranked exactly by
//! `crate::kbest` and accepted when the bound window of the k-th distance lies
//! inside it, else grown, with the ring search as the last resort), one ring search
//! per query ([`knn_rows_ring`]), and a tiled search ([`knn_rows_tiled`]) in which the queries
//! falling into a tile of cells share one gathered candidate list (the tile's cells
//! widened by a margin), screened in f32 (a point can be among the exact k best only
//! if its f32 distance is within a factor `1 + 4·10⁻⁶` of the k-th smallest f32
//! distance; the f32 and f64 distances differ by at most ~5·2⁻²⁴ relative), re-ranked
//! with the exact f64 distances, and accepted only when the bound window of the exact
//! k-th distance lies inside the gathered cells (else the ring search answers).
//!
//! Semantics (those of scipy's `cKDTree.query` on float32-rounded points):
//! * distance: squared Euclidean, evaluated in f64 from the f32 coordinates as
//!   `(dx² + dy²) + dz²`;
//! * order: nearest first; equal distances are ordered by ascending point index,
//!   except that in a self-query ([`knn_self_rows`]) the query point
//!   itself comes first among the points at distance 0;
//! * points exactly at the origin `[0, 0, 0]` (FFB6D's zero-xyz hole pixels) are
//!   ordinary candidates; points with `Z ≤ 0` or non-finite coordinates are checked by
//!   brute force for every query (non-finite distances sort last, `f64::total_cmp`);
//! * a query with `Z ≤ 0` (e.g. a hole pixel) is answered by brute force;
//! * when the set has fewer than `k` points the result holds all of them.

use crate::kbest::{index_of, key_dist, key_rank, rank_of, Candidates, TopK};
use crate::pack::{pack_runs, smallest_sorted, PackSpec, PACK_SLACK, WINDOW_RUNS};

/// Pinhole projection used to bin points: `u = fx·X/Z + cx`, `v = fy·Y/Z + cy`
/// (pixels). `fx`, `fy` must be finite and positive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Projection {
    /// The projection of camera intrinsics `k`.
    pub fn from_intrinsics(k: &dks_geom::Intrinsics) -> Self {
        Projection { fx: k.fx, fy: k.fy, cx: k.cx, cy: k.cy }
    }

    fn is_valid(&self) -> bool {
        self.fx.is_finite()
            && self.fy.is_finite()
            && self.cx.is_finite()
            && self.cy.is_finite()
            && self.fx > 0.0
            && self.fy > 0.0
    }
}

/// Squared distance in f64 from f32 coordinates, summed as `(dx² + dy²) + dz²`.
#[inline(always)]
pub fn dist2_f64(a: &[f32; 3], b: &[f32; 3]) -> f64 {
    let dx = a[0] as f64 - b[0] as f64;
    let dy = a[1] as f64 - b[1] as f64;
    let dz = a[2] as f64 - b[2] as f64;
    dx * dx + dy * dy + dz * dz
}

/// `x.floor() as i64` for `x` within ±2⁵³ (without a libm call on plain x86-64); NaN
/// gives 0 like the cast.
#[inline(always)]
pub(crate) fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    if (t as f64) > x {
        t - 1
    } else {
        t
    }
}

/// Per-thread scratch of [`ProjectedIndex::knn_tiled`].
#[derive(Debug, Default)]
struct TileScratch {
    pos: Vec<u32>,
    cx: Vec<f32>,
    cy: Vec<f32>,
    cz: Vec<f32>,
    d32: Vec<f32>,
    sel: Vec<(f32, u32)>,
}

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

/// A query's projection data for the window bound (see [`ProjectedIndex::window`]).
#[derive(Debug, Clone, Copy)]
struct QueryProj {
    z: f64,
    uq: f64,
    vq: f64,
    ku: f64,
    kv: f64,
    margin: f64,
}

/// A point set binned by image projection for exact k-NN queries (see the module
/// docs for the semantics). Point indices are positions in the slice given to
/// [`ProjectedIndex::new`]; at most `u32::MAX` points.
#[derive(Debug, Clone)]
pub struct ProjectedIndex {
    proj: Projection,
    n: usize,
    /// Cell size in projected pixels.
    cell: f64,
    u0: f64,
    v0: f64,
    cw: usize,
    ch: usize,
    /// CSR cell offsets, `cw·ch + 1` entries.
    start: Vec<u32>,
    /// Binned points in cell order (within a cell by ascending index), as f64.
    pts64: Vec<[f64; 3]>,
    /// The same as three coordinate planes (x, y, z), for the window kernel.
    planes: [Vec<f64>; 3],
    idx: Vec<u32>,
    /// Indices of the points exactly at the origin (hole pixels), ascending.
    holes: Vec<u32>,
    /// Other points with `Z ≤ 0` or non-finite coordinates, ascending index.
    other_pts: Vec<[f32; 3]>,
    other_idx: Vec<u32>,
    /// All points, in index order (for brute-force queries).
    all: Vec<[f32; 3]>,
}

/// Error of [`ProjectedIndex::new`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IndexError {
    /// More points than `u32` indices can address.
    #[error("point set of {0} points is too large for u32 indices")]
    TooManyPoints(usize),
    /// The projection has a non-finite value or a non-positive focal length.
    #[error("projection is not valid (non-finite values or non-positive focal length)")]
    InvalidProjection,
}

impl ProjectedIndex {
    /// Bins `points` (camera frame, m) by projection with about `per_cell` points per
    /// occupied cell on average (≥ 1). O(n).
    pub fn new(points: &[[f32; 3]], proj: Projection, per_cell: f64) -> Result<Self, IndexError> {
        if u32::try_from(points.len()).is_err() {
            return Err(IndexError::TooManyPoints(points.len()));
        }
        if !proj.is_valid() {
            return Err(IndexError::InvalidProjection);
        }
        let mut uv: Vec<(f64, f64, u32)> = Vec::with_capacity(points.len());
        let mut other_pts = Vec::new();
        let mut other_idx = Vec::new();
        let mut holes = Vec::new();
        let (mut umin, mut umax, mut vmin, mut vmax) =
            (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        for (i, p) in points.iter().enumerate() {
            let finite = p.iter().all(|c| c.is_finite());
            if finite && p[2] > 0.0 {
                let z = p[2] as f64;
                let u = proj.fx * p[0] as f64 / z + proj.cx;
                let v = proj.fy * p[1] as f64 / z + proj.cy;
                if u.is_finite() && v.is_finite() {
                    umin = umin.min(u);
                    umax = umax.max(u);
                    vmin = vmin.min(v);
                    vmax = vmax.max(v);
                    uv.push((u, v, i as u32));
                    continue;
                }
            }
            if *p == [0.0; 3] {
                holes.push(i as u32);
            } else {
                other_pts.push(*p);
                other_idx.push(i as u32);
            }
        }
        let nb = uv.len();
        let (cell, cw, ch) = if nb == 0 {
            (1.0, 1, 1)
        } else {
            let span_u = (umax - umin).max(1.0);
            let span_v = (vmax - vmin).max(1.0);
            let mut cell = (span_u * span_v * per_cell.max(1.0) / nb as f64).sqrt().max(1e-9);
            // Keep the number of cells O(n).
            let max_cells = (4 * nb + 16) as f64;
            let cells = |c: f64| ((span_u / c).floor() + 1.0) * ((span_v / c).floor() + 1.0);
            while cells(cell) > max_cells {
                cell *= 1.5;
            }
            (cell, (span_u / cell).floor() as usize + 1, (span_v / cell).floor() as usize + 1)
        };
        let (u0, v0) = if nb == 0 { (0.0, 0.0) } else { (umin, vmin) };
        let cell_of = |u: f64, v: f64| {
            let cu = (floor_i64((u - u0) / cell).max(0) as usize).min(cw - 1);
            let cv = (floor_i64((v - v0) / cell).max(0) as usize).min(ch - 1);
            cv * cw + cu
        };
        let mut count = vec![0u32; cw * ch + 1];
        let cells: Vec<usize> = uv.iter().map(|&(u, v, _)| cell_of(u, v)).collect();
        for &c in &cells {
            count[c + 1] += 1;
        }
        for c in 0..cw * ch {
            count[c + 1] += count[c];
        }
        let start = count.clone();
        let mut fill = count;
        let mut pts64 = vec![[0f64; 3]; nb];
        let mut idx = vec![0u32; nb];
        for (&(_, _, i), &c) in uv.iter().zip(&cells) {
            let slot = fill[c] as usize;
            fill[c] += 1;
            let p = points[i as usize];
            pts64[slot] = [p[0] as f64, p[1] as f64, p[2] as f64];
            idx[slot] = i;
        }
        let planes = [0, 1, 2].map(|c| pts64.iter().map(|p| p[c]).collect());
        Ok(ProjectedIndex {
            proj,
            n: points.len(),
            cell,
            u0,
            v0,
            cw,
            ch,
            start,
            pts64,
            planes,
            idx,
            holes,
            other_pts,
            other_idx,
            all: points.to_vec(),
        })
    }

    /// Number of points in the set.
    pub fn len(&self) -> usize {
        self.n
    }

    /// True when the set is empty.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The `k` nearest points of `q`, nearest first (see module docs); returns
    /// `min(k, len)` indices.
    pub fn knn(&self, q: &[f32; 3], k: usize) -> Vec<u32> {
        let mut top = TopK::new(k);
        let mut out = vec![0u32; k.min(self.n)];
        self.query(q, None, &mut top);
        top.write(&mut out, 0);
        out
    }

    #[inline(always)]
    fn rank(i: u32, self_idx: Option<u32>) -> u64 {
        if Some(i) == self_idx {
            0
        } else {
            i as u64 + 1
        }
    }

    fn brute(&self, q: &[f32; 3], self_idx: Option<u32>, top: &mut TopK) {
        for (i, p) in self.all.iter().enumerate() {
            top.push(dist2_f64(p, q), Self::rank(i as u32, self_idx));
        }
    }

    /// The exact nearest point of `q` (lowest index among equal distances), given
    /// one candidate: point `i0` at squared distance `d0` (m², exactly
    /// `dist2_f64(point i0, q)`). The search starts with it as its bound, which
    /// saves the rings that would first find any point.
    pub fn nn_seeded(&self, q: &[f32; 3], d0: f64, i0: u32) -> u32 {
        let mut top = TopK::new(1);
        top.push(d0, i0 as u64 + 1);
        self.query_from(q, None, &mut top);
        let mut out = [i0];
        top.write(&mut out, 0);
        out[0]
    }

    fn query(&self, q: &[f32; 3], self_idx: Option<u32>, top: &mut TopK) {
        top.clear();
        self.query_from(q, self_idx, top);
    }

    /// [`ProjectedIndex::query`] into a list that may already hold candidates of
    /// this index (each at its exact distance).
    fn query_from(&self, q: &[f32; 3], self_idx: Option<u32>, top: &mut TopK) {
        if !self.query_binned(q, self_idx, top) {
            return; // answered by brute force over all points
        }
        // Holes and other unbinned points join at the end: the binned search above is
        // exact for the binned points, and the union of exact lists is exact.
        for (p, &i) in self.other_pts.iter().zip(&self.other_idx) {
            top.push(dist2_f64(p, q), Self::rank(i, self_idx));
        }
        // All holes are at the same distance: only the k lowest indices can enter.
        let dh = dist2_f64(&[0.0; 3], q);
        for &i in self.holes.iter().take(top.k()) {
            top.push(dh, Self::rank(i, self_idx));
        }
    }

    /// Projection of query `q` for the window bound: `(uq, vq, ku, kv, margin)`, or
    /// `None` when `q` cannot use the bins (non-finite, `Z ≤ 0`, projection not finite).
    #[inline(always)]
    fn query_proj(&self, q: &[f32; 3]) -> Option<QueryProj> {
        if !q.iter().all(|c| c.is_finite()) || q[2] <= 0.0 {
            return None;
        }
        let (x, y, z) = (q[0] as f64, q[1] as f64, q[2] as f64);
        let uq = self.proj.fx * x / z + self.proj.cx;
        let vq = self.proj.fy * y / z + self.proj.cy;
        if !uq.is_finite() || !vq.is_finite() {
            return None;
        }
        Some(QueryProj {
            z,
            uq,
            vq,
            ku: self.proj.fx * (x * x + z * z).sqrt() / z,
            kv: self.proj.fy * (y * y + z * z).sqrt() / z,
            margin: 1e-3 + 1e-9 * (uq.abs() + vq.abs() + self.cell),
        })
    }

    /// Cell rectangle `(cu_lo, cu_hi, cv_lo, cv_hi)` (clamped to the grid) that holds
    /// every binned point within squared distance `r2` of the query (see the module
    /// docs for the bound); the whole grid when `r ≥ Z` or `r2` is not finite.
    #[inline(always)]
    fn window(&self, qp: &QueryProj, r2: f64) -> (i64, i64, i64, i64) {
        let (cw, ch) = (self.cw as i64, self.ch as i64);
        let r = r2.sqrt();
        if r.is_nan() || r >= qp.z {
            return (0, cw - 1, 0, ch - 1);
        }
        let cell = self.cell;
        let cell_u = |u: f64| floor_i64(((u - self.u0) / cell).clamp(-1.0, cw as f64));
        let cell_v = |v: f64| floor_i64(((v - self.v0) / cell).clamp(-1.0, ch as f64));
        let bu = r * qp.ku / (qp.z - r) + qp.margin;
        let bv = r * qp.kv / (qp.z - r) + qp.margin;
        (
            cell_u(qp.uq - bu).max(0),
            cell_u(qp.uq + bu).min(cw - 1),
            cell_v(qp.vq - bv).max(0),
            cell_v(qp.vq + bv).min(ch - 1),
        )
    }

    /// The certificate of a window answer whose k-th squared distance is `dk`: the
    /// half-width (pixels) a window needs to hold every binned point within `√dk`
    /// (`None` when that is unbounded, `√dk ≥ Z`), and whether the searched cells
    /// `(cu0, cu1, cv0, cv1)` (or the whole grid) already hold them.
    #[inline(always)]
    fn certify(
        &self,
        qp: &QueryProj,
        dk: f64,
        (cu0, cu1, cv0, cv1): (i64, i64, i64, i64),
        whole: bool,
    ) -> (Option<f64>, bool) {
        let r = dk.sqrt();
        let need = if r < qp.z {
            let f = r / (qp.z - r);
            Some((f * qp.ku + qp.margin).max(f * qp.kv + qp.margin))
        } else {
            None
        };
        let covered = whole || {
            let (a, b, c, d) = self.window(qp, dk);
            need.is_some() && a >= cu0 && b <= cu1 && c >= cv0 && d <= cv1
        };
        (need, covered)
    }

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

    /// Points in cell order: `(binned slot order → point index)`; the unbinned points
    /// follow in ascending index.
    fn cell_order(&self) -> impl Iterator<Item = u32> + '_ {
        self.idx.iter().chain(&self.holes).chain(&self.other_idx).copied()
    }

    /// Adds the unbinned points (holes, `Z ≤ 0`, non-finite) to `top`.
    #[inline(always)]
    fn push_unbinned(&self, q: &[f32; 3], self_idx: Option<u32>, top: &mut TopK) {
        for (p, &i) in self.other_pts.iter().zip(&self.other_idx) {
            top.push(dist2_f64(p, q), Self::rank(i, self_idx));
        }
        if !self.holes.is_empty() {
            let dh = dist2_f64(&[0.0; 3], q);
            for &i in self.holes.iter().take(top.k()) {
                top.push(dh, Self::rank(i, self_idx));
            }
        }
    }

    /// Batched exact k-NN: rows of `min(k, len)` indices for every query (row-major),
    /// the same as [`ProjectedIndex::knn`] per query (with the self rule for self-queries).
    ///
    /// Queries are grouped into tiles of `tile × tile` cells by their projection; a
    /// tile gathers once the binned points of its cells widened by `margin` cells, and
    /// each of its queries takes its k best among those plus the unbinned points. The
    /// answer is exact when the bound window of its k-th distance lies inside the
    /// gathered cells (every closer or tied binned point then is among them); other
    /// queries (and those that cannot use the bins) fall back to the ring search.
    /// `self_query`: the queries are the set's own points, query `i` is point `i`
    /// (placed first among the points at distance 0). Parallel over tiles (rayon).
    pub(crate) fn knn_tiled(
        &self,
        queries: &[[f32; 3]],
        self_query: bool,
        k: usize,
        tile: usize,
        margin: usize,
    ) -> Vec<u32> {
        use rayon::prelude::*;
        let kk = k.min(self.n);
        if kk == 0 || queries.is_empty() {
            return Vec::new();
        }
        let tile = tile.max(1);
        let (cw, ch) = (self.cw, self.ch);
        let (tw, th) = (cw.div_ceil(tile), ch.div_ceil(tile));
        let n_tiles = tw * th;
        // Tile of every query (`n_tiles` = not binnable: fallback).
        let tile_of: Vec<u32> = queries
            .par_iter()
            .with_min_len(4096)
            .map(|q| {
                if self.pts64.is_empty() {
                    return n_tiles as u32;
                }
                let Some(qp) = self.query_proj(q) else { return n_tiles as u32 };
                let fu = ((qp.uq - self.u0) / self.cell).floor();
                let fv = ((qp.vq - self.v0) / self.cell).floor();
                if fu >= 0.0 && fv >= 0.0 && fu < cw as f64 && fv < ch as f64 {
                    let (cu, cv) = (fu as usize, fv as usize);
                    ((cv / tile) * tw + cu / tile) as u32
                } else {
                    n_tiles as u32
                }
            })
            .collect();
        // Counting sort of the queries by tile.
        let mut start = vec![0u32; n_tiles + 2];
        for &t in &tile_of {
            start[t as usize + 1] += 1;
        }
        for t in 0..=n_tiles {
            start[t + 1] += start[t];
        }
        let mut fill = start.clone();
        let mut order = vec![0u32; queries.len()];
        for (qi, &t) in tile_of.iter().enumerate() {
            order[fill[t as usize] as usize] = qi as u32;
            fill[t as usize] += 1;
        }
        let origin_row: Vec<u32> = if queries.contains(&[0.0; 3]) {
            let mut top = TopK::new(kk);
            let mut row = vec![0u32; kk];
            self.query(&[0.0; 3], None, &mut top);
            top.write(&mut row, 0);
            row
        } else {
            Vec::new()
        };
        let rows: Vec<Vec<u32>> = (0..=n_tiles)
            .into_par_iter()
            .filter(|&t| start[t + 1] > start[t])
            .map_init(TileScratch::default, |sc, t| {
                let qs = &order[start[t] as usize..start[t + 1] as usize];
                let mut out = vec![0u32; qs.len() * kk];
                let mut top = TopK::new(kk);
                if t == n_tiles {
                    for (&qi, row) in qs.iter().zip(out.chunks_mut(kk)) {
                        let q = &queries[qi as usize];
                        let si = self_query.then_some(qi);
                        if si.is_none() && *q == [0.0; 3] && !origin_row.is_empty() {
                            row.copy_from_slice(&origin_row);
                            continue;
                        }
                        self.query(q, si, &mut top);
                        top.write(row, qi);
                    }
                    return out;
                }
                let (tu, tv) = ((t % tw) as i64, (t / tw) as i64);
                let (ti, m) = (tile as i64, margin as i64);
                let ru_lo = (tu * ti - m).max(0);
                let ru_hi = ((tu + 1) * ti - 1 + m).min(cw as i64 - 1);
                let rv_lo = (tv * ti - m).max(0);
                let rv_hi = ((tv + 1) * ti - 1 + m).min(ch as i64 - 1);
                // The region's binned points (one contiguous run per cell row), copied
                // as f32 SoA for the screening pass.
                let TileScratch { pos, cx, cy, cz, d32, sel } = sc;
                pos.clear();
                for v in rv_lo..=rv_hi {
                    let row = v as usize * cw;
                    let a = self.start[row + ru_lo as usize];
                    let b = self.start[row + ru_hi as usize + 1];
                    pos.extend(a..b);
                }
                let m_c = pos.len();
                // Padded to a multiple of 8 with far points (never selected: their
                // distance is +inf).
                let m_pad = m_c.div_ceil(8) * 8;
                cx.clear();
                cy.clear();
                cz.clear();
                for &s in pos.iter() {
                    let p = &self.pts64[s as usize];
                    cx.push(p[0] as f32);
                    cy.push(p[1] as f32);
                    cz.push(p[2] as f32);
                }
                cx.resize(m_pad, f32::INFINITY);
                cy.resize(m_pad, 0.0);
                cz.resize(m_pad, 0.0);
                d32.resize(m_pad, 0.0);
                let mut prev_t = f32::INFINITY;
                for (&qi, row) in qs.iter().zip(out.chunks_mut(kk)) {
                    let q = &queries[qi as usize];
                    let si = self_query.then_some(qi);
                    top.clear();
                    // Screening in f32: |d32 − d64| ≤ 5·2⁻²⁴·d (one rounding per
                    // operation), so every point that can be among the exact k best has
                    // d32 ≤ t·(1 + 1e-6)², t = the k-th smallest d32.
                    let (qx, qy, qz) = (q[0], q[1], q[2]);
                    let mut lanes = [f32::INFINITY; 8];
                    for (((d, x), y), z) in d32
                        .chunks_exact_mut(8)
                        .zip(cx.chunks_exact(8))
                        .zip(cy.chunks_exact(8))
                        .zip(cz.chunks_exact(8))
                    {
                        for l in 0..8 {
                            let (dx, dy, dz) = (x[l] - qx, y[l] - qy, z[l] - qz);
                            let e = dx * dx + dy * dy + dz * dz;
                            d[l] = e;
                            lanes[l] = if e < lanes[l] { e } else { lanes[l] };
                        }
                    }
                    let q64 = [q[0] as f64, q[1] as f64, q[2] as f64];
                    let rerank = |j: usize, top: &mut TopK| {
                        let s = pos[j] as usize;
                        let p = &self.pts64[s];
                        let (dx, dy, dz) = (p[0] - q64[0], p[1] - q64[1], p[2] - q64[2]);
                        top.push(dx * dx + dy * dy + dz * dz, Self::rank(self.idx[s], si));
                    };
                    if m_c <= kk {
                        (0..m_c).for_each(|j| rerank(j, &mut top));
                    } else if kk == 1 {
                        let t = lanes.iter().fold(f32::INFINITY, |a, &b| if b < a { b } else { a });
                        let tau = t * (1.0 + 4e-6) + 1e-37;
                        for (j, &d) in d32[..m_c].iter().enumerate() {
                            if d <= tau || !t.is_finite() {
                                rerank(j, &mut top);
                            }
                        }
                    } else {
                        // The k-th smallest f32 distance t: among the candidates within
                        // a guess `thr` (4× the previous query's t, the queries of a
                        // tile are neighbours), or among all when fewer than k are
                        // within it or the screening bound tau exceeds it.
                        let collect = |thr: f32, sel: &mut Vec<(f32, u32)>| {
                            sel.clear();
                            for (j, &d) in d32[..m_c].iter().enumerate() {
                                if d <= thr {
                                    sel.push((d, j as u32));
                                }
                            }
                        };
                        let mut thr = prev_t * 4.0;
                        collect(thr, sel);
                        let t = loop {
                            let t = if sel.len() >= kk {
                                let (_, nth, _) =
                                    sel.select_nth_unstable_by(kk - 1, |a, b| a.0.total_cmp(&b.0));
                                nth.0
                            } else {
                                f32::INFINITY
                            };
                            if thr == f32::INFINITY || t * (1.0 + 4e-6) + 1e-37 <= thr {
                                break t;
                            }
                            thr = f32::INFINITY;
                            collect(thr, sel);
                        };
                        prev_t = if t.is_finite() { t } else { f32::INFINITY };
                        let tau =
                            if t.is_finite() { t * (1.0 + 4e-6) + 1e-37 } else { f32::INFINITY };
                        for &(d, j) in sel.iter() {
                            if d <= tau {
                                rerank(j as usize, &mut top);
                            }
                        }
                    }
                    self.push_unbinned(q, si, &mut top);
                    let covered = match self.query_proj(q) {
                        Some(qp) if top.full() => {
                            let (a, b, c, d) = self.window(&qp, top.worst());
                            a >= ru_lo && b <= ru_hi && c >= rv_lo && d <= rv_hi
                        }
                        _ => false,
                    };
                    if !covered {
                        self.query(q, si, &mut top);
                    }
                    top.write(row, qi);
                }
                out
            })
            .collect();
        // Scatter the tile rows back to query order.
        let mut out = vec![0u32; queries.len() * kk];
        let mut pos = 0usize;
        for (t, r) in (0..=n_tiles).filter(|&t| start[t + 1] > start[t]).zip(&rows) {
            let _ = t;
            for (j, row) in r.chunks(kk).enumerate() {
                let qi = order[pos + j] as usize;
                out[qi * kk..(qi + 1) * kk].copy_from_slice(row);
            }
            pos += r.len() / kk;
        }
        out
    }

    /// k-NN among the binned points only (true), or, for a query that cannot use the
    /// bins, brute force over all points (false).
    fn query_binned(&self, q: &[f32; 3], self_idx: Option<u32>, top: &mut TopK) -> bool {
        if top.k() == 0 || self.n == 0 {
            return false;
        }
        let finite = q.iter().all(|c| c.is_finite());
        if !finite || q[2] <= 0.0 || self.pts64.is_empty() {
            self.brute(q, self_idx, top);
            return false;
        }
        let (x, y, z) = (q[0] as f64, q[1] as f64, q[2] as f64);
        let uq = self.proj.fx * x / z + self.proj.cx;
        let vq = self.proj.fy * y / z + self.proj.cy;
        if !uq.is_finite() || !vq.is_finite() {
            top.clear();
            self.brute(q, self_idx, top);
            return false;
        }
        // Projection-bound factors: B_u = r·ku/(Z − r), B_v = r·kv/(Z − r).
        let ku = self.proj.fx * (x * x + z * z).sqrt() / z;
        let kv = self.proj.fy * (y * y + z * z).sqrt() / z;
        let cell = self.cell;
        // Query cell (may lie outside the grid), clamped to a sane range (the floor of
        // the clamped value: the bounds are integers).
        let lim = (self.cw.max(self.ch) + 2) as f64;
        let qcu = floor_i64(((uq - self.u0) / cell).clamp(-lim, lim));
        let qcv = floor_i64(((vq - self.v0) / cell).clamp(-lim, lim));
        let (cw, ch) = (self.cw as i64, self.ch as i64);
        let r_max = [qcu, cw - 1 - qcu, qcv, ch - 1 - qcv].into_iter().map(i64::abs).max();
        let r_max = r_max.unwrap_or(0) + 1;
        let margin = 1e-3 + 1e-9 * (uq.abs() + vq.abs() + cell);
        // Phase 1: rings around the query cell until k candidates are known.
        let mut ring: i64 = 0;
        loop {
            self.visit_ring(q, qcu, qcv, ring, self_idx, top);
            if top.full() || ring >= r_max {
                break;
            }
            ring += 1;
        }
        if ring >= r_max {
            return true;
        }
        // Phase 2: every point within the current k-th distance r lies in the
        // projected window uq ± B_u, vq ± B_v. Visit further rings, clipped to the
        // window (which shrinks as r does), until the window is covered.
        let cell_u = |u: f64| floor_i64(((u - self.u0) / cell).clamp(-1.0, cw as f64));
        let cell_v = |v: f64| floor_i64(((v - self.v0) / cell).clamp(-1.0, ch as f64));
        loop {
            let r = top.worst().sqrt();
            let (cu_lo, cu_hi, cv_lo, cv_hi) = if r < z {
                let bu = r * ku / (z - r) + margin;
                let bv = r * kv / (z - r) + margin;
                (
                    cell_u(uq - bu).max(0),
                    cell_u(uq + bu).min(cw - 1),
                    cell_v(vq - bv).max(0),
                    cell_v(vq + bv).min(ch - 1),
                )
            } else {
                (0, cw - 1, 0, ch - 1)
            };
            // Covered: every window cell is within the rings visited so far.
            if cu_lo >= qcu - ring
                && cu_hi <= qcu + ring
                && cv_lo >= qcv - ring
                && cv_hi <= qcv + ring
            {
                break;
            }
            ring += 1;
            if ring > r_max {
                break;
            }
            let (rv_lo, rv_hi) = (qcv - ring, qcv + ring);
            let (ru_lo, ru_hi) = (qcu - ring, qcu + ring);
            // Top and bottom rows of the ring.
            for v in [rv_lo, rv_hi] {
                if v < cv_lo || v > cv_hi {
                    continue;
                }
                for u in ru_lo.max(cu_lo)..=ru_hi.min(cu_hi) {
                    self.visit_cell(q, (v * cw + u) as usize, self_idx, top);
                }
            }
            // Left and right columns (without the corners).
            for u in [ru_lo, ru_hi] {
                if u < cu_lo || u > cu_hi {
                    continue;
                }
                for v in (rv_lo + 1).max(cv_lo)..=(rv_hi - 1).min(cv_hi) {
                    self.visit_cell(q, (v * cw + u) as usize, self_idx, top);
                }
            }
        }
        true
    }

    #[inline(always)]
    fn visit_cell(&self, q: &[f32; 3], c: usize, self_idx: Option<u32>, top: &mut TopK) {
        let q64 = [q[0] as f64, q[1] as f64, q[2] as f64];
        let (a, b) = (self.start[c] as usize, self.start[c + 1] as usize);
        for s in a..b {
            let p = &self.pts64[s];
            let (dx, dy, dz) = (p[0] - q64[0], p[1] - q64[1], p[2] - q64[2]);
            let d = dx * dx + dy * dy + dz * dz;
            if d <= top.worst() {
                top.push(d, Self::rank(self.idx[s], self_idx));
            }
        }
    }

    fn visit_ring(
        &self,
        q: &[f32; 3],
        qcu: i64,
        qcv: i64,
        ring: i64,
        self_idx: Option<u32>,
        top: &mut TopK,
    ) {
        let (cw, ch) = (self.cw as i64, self.ch as i64);
        let row = |v: i64, top: &mut TopK| {
            if v < 0 || v >= ch {
                return;
            }
            let lo = (qcu - ring).max(0);
            let hi = (qcu + ring).min(cw - 1);
            for u in lo..=hi {
                self.visit_cell(q, (v * cw + u) as usize, self_idx, top);
            }
        };
        if ring == 0 {
            if qcu >= 0 && qcu < cw && qcv >= 0 && qcv < ch {
                self.visit_cell(q, (qcv * cw + qcu) as usize, self_idx, top);
            }
            return;
        }
        row(qcv - ring, top);
        row(qcv + ring, top);
        let vlo = (qcv - ring + 1).max(0);
        let vhi = (qcv + ring - 1).min(ch - 1);
        for u in [qcu - ring, qcu + ring] {
            if u < 0 || u >= cw {
                continue;
            }
            for v in vlo..=vhi {
                self.visit_cell(q, (v * cw + u) as usize, self_idx, top);
            }
        }
    }
}

/// Brute-force reference with the same semantics as [`ProjectedIndex`] (distance
/// `(dx² + dy²) + dz²` in f64, ties by index, `self_idx` first among equals).
pub fn knn_brute_force(
    points: &[[f32; 3]],
    q: &[f32; 3],
    k: usize,
    self_idx: Option<u32>,
) -> Vec<u32> {
    let mut d: Vec<(f64, u64)> = points
        .iter()
        .enumerate()
        .map(|(i, p)| (dist2_f64(p, q), ProjectedIndex::rank(i as u32, self_idx)))
        .collect();
    d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    d.into_iter()
        .take(k)
        .map(|(_, r)| if r == 0 { self_idx.unwrap_or(0) } else { (r - 1) as u32 })
        .collect()
}

/// `k`-NN rows of many queries, row-major `queries.len() × min(k, len)`, in parallel
/// (exact). Queries exactly at the origin (hole pixels) share one answer.
///
/// Many 1-NN queries per point (FFB6D's pixel → point searches) use the tiled search
/// ([`knn_rows_tiled`]), other 1-NN queries one ring search each ([`knn_rows_ring`]),
/// k > 1 one window per query ([`knn_rows_window`]). On the YCB-Video frame
/// (`ffb6d_timing`, `knn_prof self16window` vs `self16ring`) the window search wins
/// for k = 16 (12,800 × 16 self-query: 16–18 vs 28–30 CPU-ms; 3,200 × 16 in the
/// stride-4 grid: 6 vs 8.5) and loses for k = 1 (12,800 × 1 in 3,200 points: 7 vs
/// 4). All give the same rows. With the fast path of sets without unbinned points
/// (`query_window_fast`) the 12,800 × 16 self-query takes 14 CPU-ms (`ffb6d_timing`,
/// 2 threads, load ~3; 18 before, same run).
pub fn knn_rows(index: &ProjectedIndex, queries: &[[f32; 3]], k: usize) -> Vec<u32> {
    if k <= 1 && queries.len() >= 5 * index.len() {
        index.knn_tiled(queries, false, k, 1, 1)
    } else if k <= 1 {
        knn_rows_ring(index, queries, k)
    } else {
        knn_rows_window(index, queries, k)
    }
}

/// Self-k-NN rows of every point of the set (the point itself first), row-major
/// `len × min(k, len)`, in parallel ([`knn_self_rows_window`]).
pub fn knn_self_rows(index: &ProjectedIndex, k: usize) -> Vec<u32> {
    knn_self_rows_window(index, k)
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

/// `k`-NN rows as [`knn_rows`], by one ring search per query (no tiling).
pub fn knn_rows_ring(index: &ProjectedIndex, queries: &[[f32; 3]], k: usize) -> Vec<u32> {
    use rayon::prelude::*;
    let kk = k.min(index.len());
    if kk == 0 {
        return Vec::new();
    }
    let origin_row = if queries.contains(&[0.0; 3]) { index.knn(&[0.0; 3], kk) } else { vec![] };
    let mut out = vec![0u32; queries.len() * kk];
    out.par_chunks_mut(kk * 64).zip(queries.par_chunks(64)).for_each(|(o, qs)| {
        let mut top = TopK::new(kk);
        for (row, q) in o.chunks_mut(kk).zip(qs) {
            if *q == [0.0; 3] {
                row.copy_from_slice(&origin_row);
            } else {
                index.query(q, None, &mut top);
                top.write(row, 0);
            }
        }
    });
    out
}

/// Self-k-NN rows as [`knn_self_rows`], by one ring search per point (no tiling).
pub fn knn_self_rows_ring(index: &ProjectedIndex, k: usize) -> Vec<u32> {
    use rayon::prelude::*;
    let kk = k.min(index.len());
    if kk == 0 {
        return Vec::new();
    }
    let mut out = vec![0u32; index.len() * kk];
    out.par_chunks_mut(kk * 64).enumerate().for_each(|(c, o)| {
        let mut top = TopK::new(kk);
        for (j, row) in o.chunks_mut(kk).enumerate() {
            let i = (c * 64 + j) as u32;
            let q = index.all[i as usize];
            index.query(&q, Some(i), &mut top);
            top.write(row, i);
        }
    });
    out
}

/// `k`-NN rows as [`knn_rows`] with an explicit tiling (`tile × tile` cells per tile,
/// `margin` cells gathered around it); the result does not depend on the tiling, only
/// the speed does. `self_query` as in [`knn_self_rows`] (then `queries` is ignored).
pub fn knn_rows_tiled(
    index: &ProjectedIndex,
    queries: &[[f32; 3]],
    self_query: bool,
    k: usize,
    tile: usize,
    margin: usize,
) -> Vec<u32> {
    if self_query {
        index.knn_tiled(&index.all, true, k, tile, margin)
    } else {
        index.knn_tiled(queries, false, k, tile, margin)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn proj() -> Projection {
        Projection { fx: 500.0, fy: 480.0, cx: 40.0, cy: 30.0 }
    }

    /// Points on a wavy surface seen by `proj()`, with some holes, a few duplicates,
    /// some behind the camera and a few far outliers.
    fn scene(seed: u64, n: usize) -> Vec<[f32; 3]> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut v = Vec::with_capacity(n);
        for _ in 0..n {
            let r: f64 = rng.random();
            if r < 0.08 {
                v.push([0.0; 3]);
                continue;
            }
            if r < 0.12 && !v.is_empty() {
                let j = rng.random_range(0..v.len());
                let p = v[j];
                v.push(p);
                continue;
            }
            if r < 0.13 {
                v.push([rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), -0.5]);
                continue;
            }
            let u = rng.random_range(0.0..80.0f64);
            let w = rng.random_range(0.0..60.0f64);
            let mut z = 0.8 + 0.1 * (u / 7.0).sin() + if u > 50.0 { 0.3 } else { 0.0 };
            if r > 0.98 {
                z = rng.random_range(0.05..5.0);
            }
            // Quantise to get exact ties (equal-distance neighbours on a grid).
            let z = (z * 200.0).round() / 200.0;
            let x = (u.round() - 40.0) * z / 500.0;
            let y = (w.round() - 30.0) * z / 480.0;
            v.push([x as f32, y as f32, z as f32]);
        }
        v
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        #[test]
        fn projected_knn_equals_brute_force(seed in 0u64..10_000, n in 1usize..400, k in 1usize..20, per_cell in 1.0f64..8.0) {
            let pts = scene(seed, n);
            let queries = scene(seed + 77, 60);
            let idx = ProjectedIndex::new(&pts, proj(), per_cell).unwrap();
            let rows = knn_rows(&idx, &queries, k);
            let kk = k.min(n);
            for (q, row) in queries.iter().zip(rows.chunks(kk)) {
                prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, q, kk, None));
            }
            let selfr = knn_self_rows(&idx, k);
            for (i, row) in selfr.chunks(kk).enumerate() {
                prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, &pts[i], kk, Some(i as u32)));
                prop_assert_eq!(row[0], i as u32);
            }
            // Every strategy, whatever `knn_rows` picks for this size.
            prop_assert_eq!(knn_rows_ring(&idx, &queries, k), rows.clone());
            prop_assert_eq!(knn_rows_window(&idx, &queries, k), rows.clone());
            prop_assert_eq!(knn_self_rows_window(&idx, k), selfr.clone());
            prop_assert_eq!(knn_self_rows_ring(&idx, k), selfr.clone());
            prop_assert_eq!(knn_rows_tiled(&idx, &queries, false, k, 1, 1), rows);
            prop_assert_eq!(knn_rows_tiled(&idx, &[], true, k, 2, 1), selfr);
        }

        #[test]
        fn tiling_only_changes_speed(seed in 0u64..10_000, n in 1usize..300, k in 1usize..18, tile in 1usize..5, margin in 0usize..4) {
            let pts = scene(seed, n);
            let queries = scene(seed + 5, 50);
            let idx = ProjectedIndex::new(&pts, proj(), 2.0).unwrap();
            let kk = k.min(n);
            let rows = knn_rows_tiled(&idx, &queries, false, k, tile, margin);
            for (q, row) in queries.iter().zip(rows.chunks(kk)) {
                prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, q, kk, None));
            }
            let selfr = knn_rows_tiled(&idx, &[], true, k, tile, margin);
            for (i, row) in selfr.chunks(kk).enumerate() {
                prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, &pts[i], kk, Some(i as u32)));
            }
        }

        /// Sets without unbinned points (the fast window path): exact ties from the
        /// quantised surface and duplicates, far outliers, correct and wrong
        /// projections.
        #[test]
        fn window_fast_path_equals_brute_force(seed in 0u64..10_000, n in 1usize..400, k in 1usize..20, per_cell in 1.0f64..6.0, wrong in proptest::bool::ANY) {
            let pts: Vec<[f32; 3]> = scene(seed, n).into_iter().filter(|p| p[2] > 0.0).collect();
            prop_assume!(!pts.is_empty());
            let queries: Vec<[f32; 3]> = scene(seed + 3, 40).into_iter().filter(|p| p[2] > 0.0).collect();
            let p = if wrong { Projection { fx: 60.0, fy: 2000.0, cx: -30.0, cy: 90.0 } } else { proj() };
            let idx = ProjectedIndex::new(&pts, p, per_cell).unwrap();
            let kk = k.min(pts.len());
            for (i, row) in knn_self_rows_window(&idx, k).chunks(kk).enumerate() {
                prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, &pts[i], kk, Some(i as u32)));
            }
            for (q, row) in queries.iter().zip(knn_rows_window(&idx, &queries, k).chunks(kk)) {
                prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, q, kk, None));
            }
        }

        #[test]
        fn wrong_projection_only_changes_speed(seed in 0u64..1000, fx in 1.0f64..5000.0, cx in -500.0f64..500.0) {
            let pts = scene(seed, 300);
            let queries = scene(seed + 1, 40);
            let p = Projection { fx, fy: fx * 0.7, cx, cy: -cx };
            let idx = ProjectedIndex::new(&pts, p, 3.0).unwrap();
            let rows = knn_rows_window(&idx, &queries, 16);
            for (q, row) in queries.iter().zip(rows.chunks(16)) {
                prop_assert_eq!(idx.knn(q, 16), knn_brute_force(&pts, q, 16, None));
                prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, q, 16, None));
            }
            for (i, row) in knn_self_rows_window(&idx, 16).chunks(16).enumerate() {
                prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, &pts[i], 16, Some(i as u32)));
            }
        }
    }

    #[test]
    fn ties_order_by_index_and_self_first() {
        // Four points at the same position, one query there.
        let pts = vec![[0.1, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.0, 1.0], [0.1, 0.0, 1.0]];
        let idx = ProjectedIndex::new(&pts, proj(), 2.0).unwrap();
        assert_eq!(idx.knn(&[0.1, 0.0, 1.0], 4), vec![0, 1, 3, 2]);
        assert_eq!(knn_self_rows(&idx, 3), vec![0, 1, 3, 1, 0, 3, 2, 0, 1, 3, 0, 1]);
    }

    #[test]
    fn holes_and_small_sets() {
        let pts = vec![[0.0; 3], [0.0, 0.0, 1.0], [0.0; 3]];
        let idx = ProjectedIndex::new(&pts, proj(), 2.0).unwrap();
        // Origin query: the two holes at distance 0 first.
        assert_eq!(knn_rows(&idx, &[[0.0; 3]], 5), vec![0, 2, 1]);
        assert_eq!(idx.knn(&[0.0, 0.0, 0.9], 2), vec![1, 0]);
        let empty = ProjectedIndex::new(&[], proj(), 2.0).unwrap();
        assert!(empty.knn(&[0.0, 0.0, 1.0], 3).is_empty());
        assert!(knn_rows(&empty, &[[0.0; 3]], 3).is_empty());
        let bad = Projection { fx: 0.0, ..proj() };
        assert_eq!(ProjectedIndex::new(&pts, bad, 2.0).unwrap_err(), IndexError::InvalidProjection);
    }
}
