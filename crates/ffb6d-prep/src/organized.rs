//! Exact pixel ↔ point searches that use the organisation of FFB6D's fusion grids.
//!
//! A stride-`s` grid is the back-projected depth sampled at `[::s, ::s]`: grid pixel
//! `(i, j)` (row-major index `i·gw + j`) holds the camera-frame xyz (m) of full-res
//! pixel `(u, v) = (s·j, s·i)`, or `[0, 0, 0]` where depth is missing. Re-projecting
//! its xyz (`u = fx·X/Z + cx`) lands within a tiny, measured distance (`dev`, pixels)
//! of the nominal `(s·j, s·i)`, so the grid itself is a projection bin with one pixel
//! per cell and needs no index:
//!
//! * [`OrganizedGrid::knn_rows`] (FFB6D's `r2p`: the k nearest grid pixels of each
//!   point) visits the grid pixels whose nominal position lies in a window around the
//!   query's projection, the queries taken in 8 × 8-pixel tiles so that each one's
//!   window and distance threshold come from its predecessor (YCB-Video frame,
//!   `ffb6d_timing`, load ~3: 3,200 × 16-NN at stride 2: 8.0 → 5.5 CPU-ms, at
//!   stride 4: 7.0 → 5.0);
//! * [`OrganizedGrid::nn_of_points`] (FFB6D's `p2r`: the nearest point of each grid
//!   pixel) scatters every point to the grid pixels within a window around its
//!   projection and keeps, per pixel, the nearest.
//!
//! Both are exact with the bound of [`crate::grid_knn`]: a point `c` with
//! `|c − q| ≤ r < Z_q` projects within `B_u = fx·r·√(X_q² + Z_q²) / ((Z_q − r)·Z_q)`
//! of `q`'s projection in `u` (and `B_v` with `fy`, `Y_q` in `v`). A result is
//! accepted only when that window, widened by `dev` and a margin, lies inside the
//! searched window; every other query is answered by the general
//! [`ProjectedIndex`] (exact). Semantics are those of [`crate::grid_knn`]: squared
//! distances in f64 from the f32 coordinates, `(dx² + dy²) + dz²`, nearest first,
//! equal distances by ascending index; zero-xyz hole pixels and points are ordinary
//! candidates (all at the same distance `|q|²` from a query `q`).

use std::sync::OnceLock;

use rayon::prelude::*;

use crate::grid_knn::{dist2_f64, floor_i64, IndexError, ProjectedIndex, Projection};
use crate::kbest::{key_dist, key_rank, Candidates};
use crate::pack::{scatter_block, WINDOW_RUNS};
use crate::simd::simd_copies;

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

/// Projection data of one query for the window bound.
#[derive(Debug, Clone, Copy)]
struct QProj {
    z: f64,
    u: f64,
    v: f64,
    ku: f64,
    kv: f64,
    margin: f64,
}

impl QProj {
    /// `None` for a query that cannot use the bound (non-finite, `Z ≤ 0`).
    #[inline(always)]
    fn new(p: &Projection, q: &[f32; 3]) -> Option<Self> {
        if !q.iter().all(|c| c.is_finite()) || q[2] <= 0.0 {
            return None;
        }
        let (x, y, z) = (q[0] as f64, q[1] as f64, q[2] as f64);
        let u = p.fx * x / z + p.cx;
        let v = p.fy * y / z + p.cy;
        if !u.is_finite() || !v.is_finite() {
            return None;
        }
        Some(QProj {
            z,
            u,
            v,
            ku: p.fx * (x * x + z * z).sqrt() / z,
            kv: p.fy * (y * y + z * z).sqrt() / z,
            margin: 1e-3 + 1e-9 * (u.abs() + v.abs()),
        })
    }

    /// Half-widths `(B_u, B_v)` (pixels, margin included) of the projected window
    /// holding every point within squared distance `r2`; `None` when `r ≥ Z` or not
    /// finite.
    #[inline(always)]
    fn bound(&self, r2: f64) -> Option<(f64, f64)> {
        let r = r2.sqrt();
        if r.is_nan() || r >= self.z {
            return None;
        }
        let f = r / (self.z - r);
        Some((f * self.ku + self.margin, f * self.kv + self.margin))
    }
}

/// A stride-`s` fusion grid (see the module docs) prepared for the direct searches.
/// Indices are grid pixel indices `i·gw + j`.
#[derive(Debug)]
pub struct OrganizedGrid<'a> {
    pts: &'a [[f32; 3]],
    gw: usize,
    gh: usize,
    stride: f64,
    proj: Projection,
    /// Largest `|u − s·j|`, `|v − s·i|` (pixels) over the projectable pixels.
    dev_u: f64,
    dev_v: f64,
    /// Pixels exactly at the origin (holes), ascending.
    holes: Vec<u32>,
    /// Other pixels that do not project (`Z ≤ 0`, non-finite), ascending.
    other: Vec<u32>,
    /// The general index over all pixels, built on first need (fallback queries).
    index: OnceLock<Result<ProjectedIndex, IndexError>>,
    /// Per-pixel data of the scatter certificate, built on first need.
    cert: OnceLock<PixCerts>,
    /// The pixels' coordinates as three f64 planes (x, y, z; m): the searches' inner
    /// loops run on them in SIMD lanes.
    planes: [Vec<f64>; 3],
}

/// Per-pixel data of the certificate of [`OrganizedGrid::nn_of_points`], one plane
/// per field (row-major like the grid): the pixel's `Z`, its re-projection's offsets
/// `|u − s·j|`, `|v − s·i|` (pixels) from the nominal position, `1/k_u`, `1/k_v` and
/// the margin of [`QProj`]; `z = 0` (and all other fields 0) for a pixel that does
/// not project.
#[derive(Debug, Clone, Default)]
struct PixCerts {
    z: Vec<f64>,
    du: Vec<f64>,
    dv: Vec<f64>,
    iku: Vec<f64>,
    ikv: Vec<f64>,
    margin: Vec<f64>,
}

impl PixCerts {
    /// True when every point within squared distance `d2` of pixel `g` projects
    /// within `w` pixels (Chebyshev) of its nominal position: the test
    /// `B_a(r) + d_a ≤ w` of both axes ([`QProj::bound`], `B = f·k + margin`,
    /// `f = r/(Z − r)`) solved for `r`: `f ≤ F = min_a (w − margin − d_a)/k_a`, i.e.
    /// `r ≤ F·Z/(1 + F)` (which implies `r < Z`), shrunk by a relative `10⁻¹²`
    /// against rounding (the margin of the bound is far larger).
    #[inline(always)]
    fn covers(&self, g: usize, d2: f64, w: f64) -> bool {
        let (z, m) = (self.z[g], self.margin[g]);
        let f = ((w - m - self.du[g]) * self.iku[g]).min((w - m - self.dv[g]) * self.ikv[g]);
        let t = f * z / (1.0 + f);
        z > 0.0 && f >= 0.0 && d2 <= t * t * (1.0 - 1e-12)
    }
}

/// Grid rows per parallel task of the per-pixel passes of [`OrganizedGrid`].
const ROWS_PER_TASK: usize = 16;

impl<'a> OrganizedGrid<'a> {
    /// Wraps the row-major `gh × gw` grid `pts` of stride `stride` (pixel `(i, j)` is
    /// full-res pixel `(s·j, s·i)` seen by `proj`). Returns `None` when `pts` does not
    /// have `gw·gh` entries, the projection is invalid, or the grid is not organised
    /// enough for the direct searches to pay (a pixel re-projects more than `s`
    /// pixels off its nominal position, or more than 64 non-hole pixels do not
    /// project); the results never depend on this, only the speed does.
    pub fn new(
        pts: &'a [[f32; 3]],
        gw: usize,
        gh: usize,
        stride: usize,
        proj: Projection,
    ) -> Option<Self> {
        let valid_proj = proj.fx.is_finite()
            && proj.fy.is_finite()
            && proj.cx.is_finite()
            && proj.cy.is_finite()
            && proj.fx > 0.0
            && proj.fy > 0.0;
        if pts.len() != gw.checked_mul(gh)? || stride == 0 || !valid_proj {
            return None;
        }
        let s = stride as f64;
        // The coordinate planes and, per chunk of rows, (dev_u, dev_v, holes, other).
        type Part = (f64, f64, Vec<u32>, Vec<u32>);
        let n = pts.len();
        let mut planes = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
        let chunk = gw.max(1) * ROWS_PER_TASK;
        let [xs, ys, zs] = &mut planes;
        let parts: Vec<Part> = pts
            .par_chunks(chunk)
            .zip(xs.par_chunks_mut(chunk))
            .zip(ys.par_chunks_mut(chunk))
            .zip(zs.par_chunks_mut(chunk))
            .enumerate()
            .map(|(c, (((p, x), y), z))| {
                let mut part: Part = (0.0, 0.0, Vec::new(), Vec::new());
                let mut ok = vec![false; gw];
                let rows = p.chunks(gw).zip(x.chunks_mut(gw)).zip(y.chunks_mut(gw));
                for (r, (((p, x), y), z)) in rows.zip(z.chunks_mut(gw)).enumerate() {
                    let i = c * ROWS_PER_TASK + r;
                    let (du, dv, n_ok) =
                        row_planes_dev(&proj, s, s * i as f64, p, [x, y, z], &mut ok);
                    part.0 = part.0.max(du);
                    part.1 = part.1.max(dv);
                    if n_ok == p.len() {
                        continue;
                    }
                    for (j, (q, &ok)) in p.iter().zip(&ok).enumerate() {
                        if !ok {
                            let g = (i * gw + j) as u32;
                            if *q == [0.0; 3] {
                                part.2.push(g);
                            } else {
                                part.3.push(g);
                            }
                        }
                    }
                }
                part
            })
            .collect();
        let mut grid = OrganizedGrid {
            pts,
            gw,
            gh,
            stride: s,
            proj,
            dev_u: 0.0,
            dev_v: 0.0,
            holes: Vec::new(),
            other: Vec::new(),
            index: OnceLock::new(),
            cert: OnceLock::new(),
            planes,
        };
        for (du, dv, h, o) in parts {
            grid.dev_u = grid.dev_u.max(du);
            grid.dev_v = grid.dev_v.max(dv);
            grid.holes.extend(h);
            grid.other.extend(o);
        }
        // Non-projecting pixels with Z > 0 (non-finite coordinates) would be visited
        // by the windows.
        let organised = grid.other.iter().all(|&o| pts[o as usize][2] <= 0.0)
            && grid.dev_u.is_finite()
            && grid.dev_v.is_finite()
            && grid.dev_u <= s
            && grid.dev_v <= s
            && grid.other.len() <= 64;
        organised.then_some(grid)
    }

    /// Number of hole pixels (`[0, 0, 0]`).
    pub fn n_holes(&self) -> usize {
        self.holes.len()
    }

    /// Grid size `(gw, gh)`.
    pub fn size(&self) -> (usize, usize) {
        (self.gw, self.gh)
    }

    /// The general binned index of the grid's pixels (built on the first call).
    pub fn index(&self) -> Result<&ProjectedIndex, IndexError> {
        self.index
            .get_or_init(|| ProjectedIndex::new(self.pts, self.proj, 4.0))
            .as_ref()
            .map_err(|e| e.clone())
    }

    /// Grid column/row range `[lo, hi]` whose nominal coordinate `s·j` lies in
    /// `[c − w, c + w]`, clamped to `0..n`; `None` when empty.
    #[inline(always)]
    fn range(&self, c: f64, w: f64, n: usize) -> Option<(usize, usize)> {
        // `ceil(a).max(0)` and `floor(b).min(n − 1)` (NaN: 0 and n − 1, as `max` / `min`
        // give) without libm calls; beyond ±10¹⁵ the range is empty or whole either way.
        let (a, b, last) = ((c - w) / self.stride, (c + w) / self.stride, n as f64 - 1.0);
        let lo = if a > 0.0 { -(floor_i64(-a.min(1e15)) as f64) } else { 0.0 };
        let hi = if b < last { floor_i64(b.max(-1e15)) as f64 } else { last };
        (lo <= hi).then_some((lo as usize, hi as usize))
    }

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

    /// Builds the certificates of [`OrganizedGrid::nn_of_points`] now (in parallel)
    /// rather than on first need. They are built behind a `OnceLock`, and a thread
    /// that needs them while another builds them waits outside rayon. So a caller that
    /// starts several scatters on one grid at once (the index pyramid) builds them
    /// first.
    pub fn prepare_scatter(&self) {
        self.cert.get_or_init(|| self.pixel_certs());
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
    fn knn_whole_grid(&self, q: &[f32; 3], k: usize, c: &mut Candidates, row: &mut [u32]) {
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

    /// [`PixCerts`] of every pixel, in parallel.
    fn pixel_certs(&self) -> PixCerts {
        let n = self.pts.len();
        let mut c = PixCerts {
            z: vec![0.0; n],
            du: vec![0.0; n],
            dv: vec![0.0; n],
            iku: vec![0.0; n],
            ikv: vec![0.0; n],
            margin: vec![0.0; n],
        };
        let (gw, s, chunk) = (self.gw, self.stride, self.gw.max(1) * ROWS_PER_TASK);
        let [xs, ys, zs] = &self.planes;
        let PixCerts { z, du, dv, iku, ikv, margin } = &mut c;
        let outs = z
            .par_chunks_mut(chunk)
            .zip(du.par_chunks_mut(chunk))
            .zip(dv.par_chunks_mut(chunk))
            .zip(iku.par_chunks_mut(chunk))
            .zip(ikv.par_chunks_mut(chunk))
            .zip(margin.par_chunks_mut(chunk));
        outs.enumerate().for_each(|(c, (((((z, du), dv), iku), ikv), margin))| {
            for (r, o) in z.chunks_mut(gw).enumerate() {
                let i = c * ROWS_PER_TASK + r;
                let (a, b) = (i * gw, i * gw + o.len());
                let ro = r * gw..r * gw + o.len();
                cert_row(
                    &self.proj,
                    s,
                    s * i as f64,
                    [&xs[a..b], &ys[a..b], &zs[a..b]],
                    [
                        o,
                        &mut du[ro.clone()],
                        &mut dv[ro.clone()],
                        &mut iku[ro.clone()],
                        &mut ikv[ro.clone()],
                        &mut margin[ro],
                    ],
                );
            }
        });
        c
    }

    /// The nearest of `points` (ties: lowest index) of every grid pixel, `gw·gh`
    /// entries, in parallel, by scattering each point to the grid pixels whose nominal
    /// position lies within `w_px` pixels (Chebyshev) of its projection. `index` must
    /// be a [`ProjectedIndex`] of `points` (it answers the pixels the scatter does not
    /// cover). Exact for any `w_px`; FFB6D's levels want about 1.5× the point spacing.
    /// An empty `points` gives an empty result.
    pub fn nn_of_points(&self, points: &[[f32; 3]], index: &ProjectedIndex, w_px: f64) -> Vec<u32> {
        if points.is_empty() || index.len() != points.len() || self.pts.is_empty() {
            return Vec::new();
        }
        let w = if w_px.is_finite() { w_px.max(0.0) } else { 0.0 };
        // Projectable points sorted by v; the rest is checked by brute force per pixel.
        let mut proj_pts: Vec<(f64, f64, u32)> = Vec::with_capacity(points.len());
        let mut extra: Vec<u32> = Vec::new();
        for (i, p) in points.iter().enumerate() {
            match QProj::new(&self.proj, p) {
                Some(qp) => proj_pts.push((qp.v, qp.u, i as u32)),
                None => extra.push(i as u32),
            }
        }
        proj_pts.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
        let cert = self.cert.get_or_init(|| self.pixel_certs());
        let [xs, ys, zs] = &self.planes;
        let origin_nn = OnceLock::new();
        let gw = self.gw;
        let band = 8usize;
        let mut out = vec![0u32; self.pts.len()];
        out.par_chunks_mut(gw * band).enumerate().for_each(|(b, o)| {
            let (i_lo, i_hi) = (b * band, b * band + o.len() / gw - 1);
            let mut bd = vec![f64::INFINITY; o.len()];
            let mut bi = vec![u32::MAX; o.len()];
            let (v_lo, v_hi) = (self.stride * i_lo as f64 - w, self.stride * i_hi as f64 + w);
            let a = proj_pts.partition_point(|p| p.0 < v_lo);
            for &(vc, uc, pi) in proj_pts[a..].iter().take_while(|p| p.0 <= v_hi) {
                let (Some((r0, r1)), Some((c0, c1))) =
                    (self.range(vc, w, self.gh), self.range(uc, w, gw))
                else {
                    continue;
                };
                let p = points[pi as usize].map(f64::from);
                let (i0, i1) = (r0.max(i_lo), r1.min(i_hi));
                if i0 <= i1 {
                    // The window's rows in this band: one block (in range by
                    // construction; `scatter_block` checks it all the same).
                    scatter_block(
                        &p,
                        pi,
                        [xs, ys, zs],
                        (i0 * gw + c0, gw),
                        &mut bd,
                        &mut bi,
                        ((i0 - i_lo) * gw + c0, gw),
                        (i1 + 1 - i0, c1 + 1 - c0),
                        scatter_row,
                    );
                }
            }
            let g0 = i_lo * gw;
            for (o_g, (g, q)) in o.iter_mut().zip(self.pts[g0..].iter().enumerate()) {
                *o_g = if cert.z[g0 + g] > 0.0 {
                    if bi[g] != u32::MAX && cert.covers(g0 + g, bd[g], w) {
                        let (mut d0, mut i0) = (bd[g], bi[g]);
                        for &e in &extra {
                            let d = dist2_f64(&points[e as usize], q);
                            if d.total_cmp(&d0).then(e.cmp(&i0)).is_lt() {
                                (d0, i0) = (d, e);
                            }
                        }
                        i0
                    } else if bi[g] != u32::MAX {
                        // The window's best bounds the search (≈ 3 % of the pixels
                        // of the YCB-Video frame's stride-2 grid come here).
                        index.nn_seeded(q, bd[g], bi[g])
                    } else {
                        index.knn(q, 1).first().copied().unwrap_or(0)
                    }
                } else if *q == [0.0; 3] {
                    *origin_nn.get_or_init(|| index.knn(&[0.0; 3], 1).first().copied().unwrap_or(0))
                } else {
                    index.knn(q, 1).first().copied().unwrap_or(0)
                };
            }
        });
        out
    }
}

/// The projection `(u, v)` (pixels) of one pixel's xyz for the grid's bounds, and
/// whether it projects (finite coordinates, `Z > 0`, finite `u`, `v`: `QProj`'s
/// test). One division: `x·(1/z)` rounds a few ulp off `QProj`'s `x/z`, far inside
/// the bounds' margin (≥ 10⁻³ pixels). Without branches (`&`, not `&&`), for the
/// SIMD row loops.
#[inline(always)]
fn project_lane(proj: &Projection, x: f64, y: f64, z: f64) -> (f64, f64, bool) {
    let rz = 1.0 / z;
    let u = proj.fx * x * rz + proj.cx;
    let v = proj.fy * y * rz + proj.cy;
    let ok = (x.abs() < f64::INFINITY)
        & (y.abs() < f64::INFINITY)
        & (z < f64::INFINITY)
        & (z > 0.0)
        & (u.abs() < f64::INFINITY)
        & (v.abs() < f64::INFINITY);
    (u, v, ok)
}

simd_copies! {
/// One grid row of [`OrganizedGrid::new`]: the f64 coordinate planes of the row's
/// pixels `p` (nominal `u = s·j`, `v = v_nom`) into `x`, `y`, `z`, and the largest
/// `|u − s·j|`, `|v − v_nom|` (pixels) of their re-projections ([`QProj`]'s
/// formulas) over the pixels that project; `ok[j]`: whether pixel `j` projects, and
/// their number. Without branches, so the divisions run two per instruction
/// (baseline and AVX2 copies, [`crate::simd`]).
fn row_planes_dev(
    proj: &Projection,
    s: f64,
    v_nom: f64,
    p: &[[f32; 3]],
    planes: [&mut [f64]; 3],
    ok_out: &mut [bool],
) -> (f64, f64, usize) = row_planes_dev_body for [Avx2];
}

#[inline(always)]
fn row_planes_dev_body(
    proj: &Projection,
    s: f64,
    v_nom: f64,
    p: &[[f32; 3]],
    [x, y, z]: [&mut [f64]; 3],
    ok_out: &mut [bool],
) -> (f64, f64, usize) {
    let n = p.len().min(x.len()).min(y.len()).min(z.len()).min(ok_out.len());
    let (p, x, y, z) = (&p[..n], &mut x[..n], &mut y[..n], &mut z[..n]);
    let ok_out = &mut ok_out[..n];
    let (mut du, mut dv, mut n_ok) = (0.0f64, 0.0f64, 0usize);
    for j in 0..n {
        let (xj, yj, zj) = (f64::from(p[j][0]), f64::from(p[j][1]), f64::from(p[j][2]));
        (x[j], y[j], z[j]) = (xj, yj, zj);
        let (u, v, ok) = project_lane(proj, xj, yj, zj);
        let (eu, ev) = ((u - s * j as f64).abs(), (v - v_nom).abs());
        du = if ok && eu > du { eu } else { du };
        dv = if ok && ev > dv { ev } else { dv };
        ok_out[j] = ok;
        n_ok += usize::from(ok);
    }
    (du, dv, n_ok)
}

simd_copies! {
/// One grid row of [`OrganizedGrid::pixel_certs`] from the row's coordinate planes
/// (nominal `u = s·j`, `v = v_nom`): `[z, du, dv, iku, ikv, margin]` of
/// [`PixCerts`], all 0 for a pixel that does not project. [`QProj`]'s formulas,
/// without branches (baseline and AVX2 copies, [`crate::simd`]).
fn cert_row(
    proj: &Projection,
    s: f64,
    v_nom: f64,
    planes: [&[f64]; 3],
    out: [&mut [f64]; 6],
) = cert_row_body for [Avx2];
}

#[inline(always)]
fn cert_row_body(
    proj: &Projection,
    s: f64,
    v_nom: f64,
    [x, y, z]: [&[f64]; 3],
    [oz, odu, odv, oiku, oikv, om]: [&mut [f64]; 6],
) {
    let n = x.len().min(y.len()).min(z.len()).min(oz.len()).min(odu.len()).min(odv.len());
    let n = n.min(oiku.len()).min(oikv.len()).min(om.len());
    let (x, y, z) = (&x[..n], &y[..n], &z[..n]);
    let (oz, odu, odv) = (&mut oz[..n], &mut odu[..n], &mut odv[..n]);
    let (oiku, oikv, om) = (&mut oiku[..n], &mut oikv[..n], &mut om[..n]);
    for j in 0..n {
        let (xj, yj, zj) = (x[j], y[j], z[j]);
        let (u, v, ok) = project_lane(proj, xj, yj, zj);
        // `1/k_u = Z / (f_x·√(X² + Z²))` in one division (a few ulp off `1/QProj::ku`,
        // as above).
        let iku = zj / (proj.fx * (xj * xj + zj * zj).sqrt());
        let ikv = zj / (proj.fy * (yj * yj + zj * zj).sqrt());
        let sel = |a: f64| if ok { a } else { 0.0 };
        oz[j] = sel(zj);
        odu[j] = sel((u - s * j as f64).abs());
        odv[j] = sel((v - v_nom).abs());
        oiku[j] = sel(iku);
        oikv[j] = sel(ikv);
        om[j] = sel(1e-3 + 1e-9 * (u.abs() + v.abs()));
    }
}

simd_copies! {
/// One row of the scatter of [`OrganizedGrid::nn_of_points`]: for every pixel `j` of
/// the row (coordinates `x[j]`, `y[j]`, `z[j]`, m), point `pi` at `p` replaces the
/// best so far (`bd[j]`, squared m; `bi[j]`) when it is nearer, or as near with a
/// lower index (a NaN best or distance is never replaced / never wins). Branch-free
/// (the winner changes unpredictably) and on equal-length slices, so the compiler
/// runs it in SIMD lanes; baseline, AVX2 and AVX-512 copies ([`crate::simd`]).
pub(crate) fn scatter_row(
    p: &[f64; 3],
    pi: u32,
    planes: [&[f64]; 3],
    bd: &mut [f64],
    bi: &mut [u32],
) = scatter_row_body for [Avx512, Avx2];
}

#[inline(always)]
fn scatter_row_body(p: &[f64; 3], pi: u32, [x, y, z]: [&[f64]; 3], bd: &mut [f64], bi: &mut [u32]) {
    let n = bd.len().min(bi.len()).min(x.len()).min(y.len()).min(z.len());
    let (x, y, z, bd, bi) = (&x[..n], &y[..n], &z[..n], &mut bd[..n], &mut bi[..n]);
    for j in 0..n {
        let (dx, dy, dz) = (p[0] - x[j], p[1] - y[j], p[2] - z[j]);
        let d = dx * dx + dy * dy + dz * dz;
        let better = (d < bd[j]) | ((d == bd[j]) & (pi < bi[j]));
        // A select, not `min`: `min` would replace a NaN best.
        bd[j] = if better { d } else { bd[j] };
        bi[j] = if better { pi } else { bi[j] };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid_knn::knn_brute_force;
    use proptest::prelude::*;

    fn proj() -> Projection {
        Projection { fx: 120.0, fy: 110.0, cx: 31.3, cy: 22.7 }
    }

    /// A back-projected `gh × gw` stride-`s` grid of a bumpy two-layer surface with
    /// holes, plus quantised depths for exact ties.
    fn grid(seed: u64, gw: usize, gh: usize, s: usize) -> Vec<[f32; 3]> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let p = proj();
        (0..gw * gh)
            .map(|g| {
                let (u, v) = ((g % gw * s) as f64, (g / gw * s) as f64);
                if rng.random::<f64>() < 0.1 || (u > 20.0 && u < 30.0 && v < 12.0) {
                    return [0.0; 3];
                }
                let mut z = 0.7
                    + 0.1 * (u / 3.0).sin()
                    + 0.05 * (v / 4.0).cos()
                    + if v > 25.0 { 0.25 } else { 0.0 };
                if rng.random::<f64>() < 0.02 {
                    z = rng.random_range(0.2..3.0);
                }
                let z = (z * 100.0).round() / 100.0;
                [((u - p.cx) * z / p.fx) as f32, ((v - p.cy) * z / p.fy) as f32, z as f32]
            })
            .collect()
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        #[test]
        fn direct_searches_equal_brute_force(
            seed in 0u64..10_000,
            s in 1usize..4,
            k in 1usize..20,
            n in 1usize..150,
            w in 0.0f64..8.0,
        ) {
            let (gw, gh) = (60 / s, 45 / s);
            let g = grid(seed, gw, gh, s);
            let og = OrganizedGrid::new(&g, gw, gh, s, proj()).unwrap();
            // Points: grid pixels of the full-res surface (some holes), permuted,
            // plus a duplicate and an off-surface point.
            use rand::{Rng, SeedableRng};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
            let full = grid(seed, 60, 45, 1);
            let mut pts: Vec<[f32; 3]> = (0..n)
                .map(|_| {
                    let mut p = full[rng.random_range(0..full.len())];
                    if rng.random::<f64>() < 0.3 {
                        p = p.map(|c| c * rng.random_range(0.97..1.03f32));
                    }
                    p
                })
                .collect();
            pts.push(pts[0]);
            pts.push([0.01, -0.02, 0.5]);
            let rows = og.knn_rows(&pts, k).unwrap();
            let kk = k.min(g.len());
            for (q, row) in pts.iter().zip(rows.chunks(kk)) {
                prop_assert_eq!(row.to_vec(), knn_brute_force(&g, q, kk, None));
            }
            let idx = ProjectedIndex::new(&pts, proj(), 3.0).unwrap();
            let nn = og.nn_of_points(&pts, &idx, w);
            prop_assert_eq!(nn.len(), g.len());
            for (q, &i) in g.iter().zip(&nn) {
                prop_assert_eq!(vec![i], knn_brute_force(&pts, q, 1, None));
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]
        /// The k-NN rows with the queries' guesses (window, distance threshold) carried
        /// from neighbour to neighbour: clustered queries with exact ties, queries
        /// inside a large hole (wide windows, lists filled by holes) and off-surface
        /// ones, pixels behind the camera, against brute force.
        #[test]
        fn knn_rows_with_carried_guesses_equal_brute_force(
            seed in 0u64..10_000,
            s in 1usize..3,
            k in 1usize..24,
            hole in 0usize..3,
        ) {
            use rand::{Rng, SeedableRng};
            let (gw, gh) = (64 / s, 48 / s);
            let mut g = grid(seed, gw, gh, s);
            // A large hole: the left third, the upper half or nearly everything.
            for (q, p) in g.iter_mut().enumerate() {
                let (j, i) = (q % gw * s, q / gw * s);
                let inside = match hole {
                    0 => j < 22,
                    1 => i < 24,
                    _ => !(j > 56 && i > 40),
                };
                if inside {
                    *p = [0.0; 3];
                }
            }
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xa11);
            // Pixels behind the camera (not binned, always candidates).
            for _ in 0..24 {
                let q = rng.random_range(0..g.len());
                g[q] = [rng.random_range(-0.2..0.2f32), rng.random_range(-0.2..0.2f32), -0.3];
            }
            let og = OrganizedGrid::new(&g, gw, gh, s, proj()).unwrap();
            let full = grid(seed, 64, 48, 1);
            let mut pts: Vec<[f32; 3]> = Vec::new();
            for _ in 0..60 {
                let p = full[rng.random_range(0..full.len())];
                // Clusters of exact duplicates and near copies.
                for _ in 0..rng.random_range(1..4) {
                    let f = if rng.random::<f64>() < 0.5 { 1.0 } else { rng.random_range(0.9..1.1f32) };
                    pts.push(p.map(|c| c * f));
                }
            }
            for _ in 0..6 {
                let z = rng.random_range(0.3..3.0f32);
                pts.push([rng.random_range(-0.3..0.3f32) * z, rng.random_range(-0.3..0.3f32) * z, z]);
            }
            let rows = og.knn_rows(&pts, k).unwrap();
            let kk = k.min(g.len());
            for (q, row) in pts.iter().zip(rows.chunks(kk)) {
                prop_assert_eq!(row.to_vec(), knn_brute_force(&g, q, kk, None));
            }
            // The whole-grid search of the queries the windows cannot answer.
            let mut c = Candidates::default();
            let mut row = vec![0u32; kk];
            for q in pts.iter().step_by(7).chain([[0.0f32; 3], [0.05, 0.02, -0.4]].iter()) {
                og.knn_whole_grid(q, kk, &mut c, &mut row);
                prop_assert_eq!(row.clone(), knn_brute_force(&g, q, kk, None));
            }
        }
    }

    /// A pixel whose only scattered candidate is not its nearest point: the nearer
    /// one lies just outside the scatter window and must still be found.
    #[test]
    fn nearest_point_outside_the_window_is_found() {
        let p = Projection { fx: 100.0, fy: 100.0, cx: 0.0, cy: 0.0 };
        let (gw, gh) = (12, 3);
        // A plane at z = 1 m seen by pixels (u, v) = (j, i).
        let g: Vec<[f32; 3]> =
            (0..gw * gh).map(|q| [(q % gw) as f32 / 100.0, (q / gw) as f32 / 100.0, 1.0]).collect();
        let og = OrganizedGrid::new(&g, gw, gh, 1, p).unwrap();
        // Point 0: 1 px off pixel (0, 1) but 5 cm behind the plane; point 1: on the
        // plane 5 px off (4.2 cm away, nearer).
        let pts = vec![[0.0105, 0.01, 1.05], [0.05, 0.01, 1.0]];
        let idx = ProjectedIndex::new(&pts, p, 1.0).unwrap();
        for w in [0.0, 3.0, 5.5, 20.0] {
            let nn = og.nn_of_points(&pts, &idx, w);
            assert_eq!(nn[gw], 1, "window {w}");
            for (q, &i) in g.iter().zip(&nn) {
                assert_eq!(vec![i], knn_brute_force(&pts, q, 1, None));
            }
        }
        // The k-NN of a query between the rows, from the first window on.
        let rows = og.knn_rows(&pts, 5).unwrap();
        for (q, row) in pts.iter().zip(rows.chunks(5)) {
            assert_eq!(row, knn_brute_force(&g, q, 5, None));
        }
    }

    #[test]
    fn unorganised_grids_are_refused() {
        let g = grid(1, 20, 15, 1);
        assert!(OrganizedGrid::new(&g, 20, 15, 1, proj()).is_some());
        assert!(OrganizedGrid::new(&g, 20, 14, 1, proj()).is_none());
        // The same xyz claimed to be a stride-3 grid re-projects far off.
        assert!(OrganizedGrid::new(&g, 20, 15, 3, proj()).is_none());
        let bad = Projection { fx: -1.0, ..proj() };
        assert!(OrganizedGrid::new(&g, 20, 15, 1, bad).is_none());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        /// The per-pixel kernels of `new` and of the certificates (whichever CPU path
        /// runs) against `QProj`: the same pixels project, `1/k` and the margins agree
        /// to a relative 10⁻¹⁴ and the offsets to 10⁻¹² of the pixel coordinates (one
        /// division instead of two rounds a few ulp apart; the bounds' margin is
        /// ≥ 10⁻³ pixels), on pixels with holes, NaN, ±∞, `Z ≤ 0` and tiny `Z`.
        #[test]
        fn pixel_kernels_match_qproj(seed in 0u64..10_000, n in 0usize..70, s in 1usize..5) {
            use rand::{Rng, SeedableRng};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let p = proj();
            let v_nom = (s * rng.random_range(0..40)) as f64;
            let pts: Vec<[f32; 3]> = (0..n)
                .map(|j| match rng.random_range(0..12) {
                    0 => [0.0; 3],
                    1 => [0.1, -0.2, -0.5],
                    2 => [f32::NAN, 0.1, 1.0],
                    3 => [0.1, f32::INFINITY, 1.0],
                    4 => [0.1, 0.2, f32::INFINITY],
                    5 => [1e30, 0.2, 1e-30],
                    _ => {
                        let z = rng.random_range(0.2..3.0f64);
                        let (u, v) = ((s * j) as f64 + rng.random_range(-0.5..0.5), v_nom);
                        [((u - p.cx) * z / p.fx) as f32, ((v - p.cy) * z / p.fy) as f32, z as f32]
                    }
                })
                .collect();
            // Both kernels at one SIMD level; every copy must give the baseline's bits.
            let kernels = |level: crate::simd::SimdLevel| {
                crate::simd::set_thread_cap(Some(level));
                let mut planes = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
                let mut ok = vec![false; n];
                let [x, y, z] = &mut planes;
                let (du, dv, n_ok) =
                    row_planes_dev(&p, s as f64, v_nom, &pts, [x, y, z], &mut ok);
                let mut certs = [0, 1, 2, 3, 4, 5].map(|_| vec![f64::NAN; n]);
                {
                    let [cz, cdu, cdv, ciku, cikv, cm] = &mut certs;
                    let [x, y, z] = &planes;
                    cert_row(&p, s as f64, v_nom, [x, y, z], [cz, cdu, cdv, ciku, cikv, cm]);
                }
                crate::simd::set_thread_cap(None);
                (du, dv, n_ok, planes, ok, certs)
            };
            // Every output as raw bits, so NaNs compare too.
            let bits = |level| {
                let (du, dv, n_ok, planes, ok, certs) = kernels(level);
                let mut b = vec![du.to_bits(), dv.to_bits(), n_ok as u64];
                b.extend(planes.iter().chain(&certs).flatten().map(|v: &f64| v.to_bits()));
                b.extend(ok.iter().map(|&o| u64::from(o)));
                b
            };
            let base_bits = bits(crate::simd::SimdLevel::Scalar);
            for level in crate::simd::SimdLevel::supported() {
                prop_assert_eq!(bits(level), base_bits.clone(), "level {}", level);
            }
            let (du, dv, n_ok, planes, ok, certs) = kernels(crate::simd::SimdLevel::Scalar);
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-14 * a.abs().max(b.abs()).max(1.0);
            let near = |a: f64, b: f64, px: f64| (a - b).abs() <= 1e-12 * (1.0 + px);
            let (mut du_ref, mut dv_ref, mut px_max) = (0.0f64, 0.0f64, 0.0f64);
            for (j, q) in pts.iter().enumerate() {
                prop_assert_eq!(planes[0][j].to_bits(), f64::from(q[0]).to_bits());
                prop_assert_eq!(planes[2][j].to_bits(), f64::from(q[2]).to_bits());
                let qp = QProj::new(&p, q);
                prop_assert_eq!(ok[j], qp.is_some(), "pixel {:?}", q);
                match qp {
                    Some(qp) => {
                        let (eu, ev) = ((qp.u - (s * j) as f64).abs(), (qp.v - v_nom).abs());
                        du_ref = du_ref.max(eu);
                        dv_ref = dv_ref.max(ev);
                        let px = qp.u.abs() + qp.v.abs();
                        px_max = px_max.max(px);
                        prop_assert_eq!(certs[0][j], qp.z);
                        prop_assert!(near(certs[1][j], eu, px) && near(certs[2][j], ev, px));
                        prop_assert!(close(certs[3][j], 1.0 / qp.ku));
                        prop_assert!(close(certs[4][j], 1.0 / qp.kv));
                        prop_assert!(close(certs[5][j], qp.margin));
                    }
                    None => {
                        for c in &certs {
                            prop_assert_eq!(c[j], 0.0);
                        }
                    }
                }
            }
            prop_assert_eq!(n_ok, ok.iter().filter(|&&o| o).count());
            prop_assert!(near(du, du_ref, px_max) && near(dv, dv_ref, px_max));
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        /// Every copy of the scatter's row kernel gives bit for bit what the scalar
        /// one-pixel update gives: ties, holes, NaN pixels and NaN or infinite bests.
        #[test]
        fn scatter_row_equals_the_scalar_update(
            seed in 0u64..10_000,
            n in 0usize..70,
            pi in 0u32..50,
        ) {
            use rand::{Rng, SeedableRng};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let pts: Vec<[f32; 3]> = (0..n)
                .map(|_| match rng.random_range(0..7) {
                    0 => [0.0; 3],
                    1 => [0.1, -0.2, -0.5],
                    2 => [f32::NAN, 0.1, 0.5],
                    _ => [0, 1, 2].map(|_| (rng.random_range(-300..300) as f32) / 256.0),
                })
                .collect();
            let q: [f32; 3] = [0.25, 0.5, 0.75];
            let planes: [Vec<f64>; 3] =
                [0, 1, 2].map(|c| pts.iter().map(|p| f64::from(p[c])).collect());
            let [x, y, z] = &planes;
            let q64 = q.map(f64::from);
            let bd: Vec<f64> = (0..n)
                .map(|j| match j % 4 {
                    0 => f64::INFINITY,
                    1 => f64::NAN,
                    _ => dist2_f64(&pts[j], &q),
                })
                .collect();
            let bi: Vec<u32> = (0..n).map(|_| rng.random_range(0..100)).collect();
            let (mut bd_ref, mut bi_ref) = (bd.clone(), bi.clone());
            for j in 0..n {
                let dj = dist2_f64(&q, &pts[j]);
                if dj < bd_ref[j] || (dj == bd_ref[j] && pi < bi_ref[j]) {
                    (bd_ref[j], bi_ref[j]) = (dj, pi);
                }
            }
            for level in crate::simd::SimdLevel::supported() {
                crate::simd::set_thread_cap(Some(level));
                let (mut bd, mut bi) = (bd.clone(), bi.clone());
                scatter_row(&q64, pi, [x, y, z], &mut bd, &mut bi);
                crate::simd::set_thread_cap(None);
                prop_assert_eq!(bd.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    bd_ref.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), "level {}", level);
                prop_assert_eq!(&bi, &bi_ref, "level {}", level);
            }
        }
    }
}
