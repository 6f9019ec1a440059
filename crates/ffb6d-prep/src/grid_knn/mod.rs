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

mod index;
mod ring;
mod tiled;
mod window;

#[cfg(test)]
mod tests;

pub use index::{IndexError, ProjectedIndex, Projection};
pub use ring::{knn_rows_ring, knn_self_rows_ring};
pub use tiled::knn_rows_tiled;
pub use window::{knn_rows_window, knn_self_rows_window};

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
/// (`examples/prep_profile.rs stages`, `knn self16window` vs `self16ring`) the window search wins
/// for k = 16 (12,800 × 16 self-query: 16–18 vs 28–30 CPU-ms; 3,200 × 16 in the
/// stride-4 grid: 6 vs 8.5) and loses for k = 1 (12,800 × 1 in 3,200 points: 7 vs
/// 4). All give the same rows. With the fast path of sets without unbinned points
/// (`query_window_fast`) the 12,800 × 16 self-query takes 14 CPU-ms (`prep_profile stages`,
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
