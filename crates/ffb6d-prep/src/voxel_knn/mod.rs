//! Exact k-nearest-neighbour search on a 3-D uniform voxel grid, batched by query
//! cell: the queries falling into one (sub-)cell share one candidate list.
//!
//! For a group of queries with (tight, axis-aligned) bounding box `B`, let
//! `U = ` the k-th smallest `maxdist(B, p)` over the binned points `p`. Every query
//! `q ∈ B` then has its k-th nearest distance `≤ U` (the k points achieving the
//! smallest `maxdist` are all within `U` of `q`), so each of its k nearest points has
//! `mindist(B, p) ≤ |q − p| ≤ U`: the list `{p : mindist(B, p) ≤ U}` holds the exact
//! answer of every query of the group, which then only scans that list. `U` and the
//! list come from one shell search each over the point grid. All bounds are widened
//! by a relative `10⁻⁹` (plus an absolute term) against rounding, which only adds
//! candidates, never removes a true neighbour.
//!
//! Semantics are those of [`crate::grid_knn`] (and of [`crate::knn_brute_force`]):
//! squared distance in f64 from the f32 coordinates, `(dx² + dy²) + dz²`; nearest
//! first, equal distances by ascending index, the query itself first in self-queries;
//! points exactly at the origin (hole pixels) and non-finite points are kept apart and
//! checked for every query; non-finite queries are answered by brute force, queries at
//! the origin share one answer. Distances of finite points are finite, so the
//! `f64::total_cmp` order of the brute force is the plain `<` order for them.

mod grid_nn;
mod groups;

#[cfg(test)]
mod tests;

pub use grid_nn::nn_of_grid;

use crate::grid_knn::dist2_f64;
use crate::kbest::TopK;

/// A point set (camera frame or any frame, m) binned in a 3-D uniform voxel grid for
/// exact k-NN queries ([`knn_rows_voxel`], [`knn_self_rows_voxel`]). Point indices
/// are positions in the slice given to [`VoxelIndex::new`]; at most `u32::MAX`
/// points (more are refused by [`VoxelIndex::new`]).
#[derive(Debug, Clone)]
pub struct VoxelIndex {
    n: usize,
    /// Cell edge (m) and its inverse.
    h: f64,
    inv_h: f64,
    /// Lower corner of cell (0, 0, 0) (m).
    origin: [f64; 3],
    /// Cells per axis `[nx, ny, nz]`; cell `(x, y, z)` has index `(z·ny + y)·nx + x`.
    dims: [usize; 3],
    /// Rounding allowance (m) of the cell-box bounds.
    eps: f64,
    /// CSR cell offsets, `nx·ny·nz + 1` entries.
    start: Vec<u32>,
    /// Binned points in cell order (ascending index within a cell), SoA.
    px: Vec<f32>,
    py: Vec<f32>,
    pz: Vec<f32>,
    pidx: Vec<u32>,
    /// Points exactly at the origin, ascending index.
    holes: Vec<u32>,
    /// Non-finite points, ascending index.
    others: Vec<([f32; 3], u32)>,
    /// All points in index order (brute-force queries).
    all: Vec<[f32; 3]>,
}

/// Error of [`VoxelIndex::new`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum VoxelError {
    /// More points than `u32` indices can address.
    #[error("point set of {0} points is too large for u32 indices")]
    TooManyPoints(usize),
}

#[inline(always)]
fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    if (t as f64) > x {
        t - 1
    } else {
        t
    }
}

/// Per-thread scratch of the group search.
#[derive(Debug, Default)]
struct Scratch {
    /// k smallest maxdist² (ascending) while computing `U`.
    best: Vec<f64>,
    cx: Vec<f32>,
    cy: Vec<f32>,
    cz: Vec<f32>,
    cr: Vec<u32>,
    top: TopK,
}

#[inline(always)]
fn rank_of(i: u32, self_idx: Option<u32>) -> u64 {
    if Some(i) == self_idx {
        0
    } else {
        i as u64 + 1
    }
}

impl VoxelIndex {
    /// Bins `points` into a uniform grid whose cell edge is chosen so that occupied
    /// cells hold about `per_cell` points on average (for points on surfaces; `≥ 0.25`),
    /// with at most about `8·n` cells. O(n).
    pub fn new(points: &[[f32; 3]], per_cell: f64) -> Result<Self, VoxelError> {
        let n = points.len();
        if u32::try_from(n).is_err() {
            return Err(VoxelError::TooManyPoints(n));
        }
        let mut holes = Vec::new();
        let mut others = Vec::new();
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        let mut nb = 0usize;
        for (i, p) in points.iter().enumerate() {
            if !p.iter().all(|c| c.is_finite()) {
                others.push((*p, i as u32));
            } else if *p == [0.0; 3] {
                holes.push(i as u32);
            } else {
                nb += 1;
                for a in 0..3 {
                    lo[a] = lo[a].min(p[a] as f64);
                    hi[a] = hi[a].max(p[a] as f64);
                }
            }
        }
        let binned = |p: &[f32; 3]| p.iter().all(|c| c.is_finite()) && *p != [0.0; 3];
        if nb == 0 {
            lo = [0.0; 3];
            hi = [0.0; 3];
        }
        let ext: Vec<f64> = (0..3).map(|a| (hi[a] - lo[a]).max(0.0)).collect();
        let scale = ext.iter().fold(0.0f64, |m, &e| m.max(e)).max(1e-6);
        let per_cell = per_cell.max(0.25);
        let max_cells = (8 * nb + 64) as f64;
        let dims_of = |h: f64| -> [usize; 3] {
            [0, 1, 2].map(|a| ((ext[a] / h).floor() as usize).saturating_add(1))
        };
        let n_cells = |h: f64| dims_of(h).iter().map(|&d| d as f64).product::<f64>();
        // First guess from the volume, then corrected for surface-like data from the
        // occupancy it gives.
        let vol: f64 = ext.iter().map(|&e| e.max(scale * 1e-3)).product();
        let mut h = (vol * per_cell / nb.max(1) as f64).cbrt().max(scale * 1e-6);
        while n_cells(h) > max_cells {
            h *= 1.26;
        }
        if nb > 0 {
            let d = dims_of(h);
            let mut seen = vec![false; d[0] * d[1] * d[2]];
            let mut occ = 0usize;
            for p in points.iter().filter(|p| binned(p)) {
                let c = Self::cell_with(p, lo, 1.0 / h, d);
                if !seen[c] {
                    seen[c] = true;
                    occ += 1;
                }
            }
            let have = nb as f64 / occ.max(1) as f64;
            let h2 = h * (per_cell / have).sqrt();
            h = h2.max(scale * 1e-6);
            while n_cells(h) > max_cells {
                h *= 1.26;
            }
        }
        let dims = dims_of(h);
        let inv_h = 1.0 / h;
        let nc = dims[0] * dims[1] * dims[2];
        let mut start = vec![0u32; nc + 1];
        let cells: Vec<u32> = points
            .iter()
            .map(|p| if binned(p) { Self::cell_with(p, lo, inv_h, dims) as u32 } else { u32::MAX })
            .collect();
        for &c in &cells {
            if c != u32::MAX {
                start[c as usize + 1] += 1;
            }
        }
        for c in 0..nc {
            start[c + 1] += start[c];
        }
        let mut fill = start.clone();
        let (mut px, mut py, mut pz) = (vec![0f32; nb], vec![0f32; nb], vec![0f32; nb]);
        let mut pidx = vec![0u32; nb];
        for (i, &c) in cells.iter().enumerate() {
            if c == u32::MAX {
                continue;
            }
            let s = fill[c as usize] as usize;
            fill[c as usize] += 1;
            let p = &points[i];
            px[s] = p[0];
            py[s] = p[1];
            pz[s] = p[2];
            pidx[s] = i as u32;
        }
        Ok(VoxelIndex {
            n,
            h,
            inv_h,
            origin: lo,
            dims,
            eps: 1e-9 * (scale + lo.iter().fold(0.0f64, |m, &v| m.max(v.abs())) + h) + 1e-30,
            start,
            px,
            py,
            pz,
            pidx,
            holes,
            others,
            all: points.to_vec(),
        })
    }

    #[inline(always)]
    fn cell_with(p: &[f32; 3], lo: [f64; 3], inv_h: f64, dims: [usize; 3]) -> usize {
        let c = [0, 1, 2].map(|a| {
            let f = floor_i64((p[a] as f64 - lo[a]) * inv_h).max(0) as usize;
            f.min(dims[a] - 1)
        });
        (c[2] * dims[1] + c[1]) * dims[0] + c[0]
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.n
    }

    /// True when the set is empty.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Cell edge (m).
    pub fn cell_size(&self) -> f64 {
        self.h
    }

    /// Unclamped cell coordinate of `x` on axis `a`.
    #[inline(always)]
    fn coord(&self, x: f64, a: usize) -> i64 {
        floor_i64(((x - self.origin[a]) * self.inv_h).clamp(-4.0e15, 4.0e15))
    }

    /// Clamped cell range `[lo, hi]` per axis of the box `[blo − r, bhi + r]`.
    #[inline(always)]
    fn range(&self, blo: &[f64; 3], bhi: &[f64; 3], r: f64) -> [(i64, i64); 3] {
        [0, 1, 2].map(|a| {
            let top = self.dims[a] as i64 - 1;
            let l = self.coord(blo[a] - r - self.eps, a).clamp(0, top);
            let h = self.coord(bhi[a] + r + self.eps, a).clamp(0, top);
            (l, h)
        })
    }

    /// Squared gap between interval `[a0, a1]` and cell `c` on axis `ax`, shrunk by
    /// the rounding allowance (a lower bound of the distance of any of the cell's
    /// points to the interval).
    #[inline(always)]
    fn gap2(&self, a0: f64, a1: f64, c: i64, ax: usize) -> f64 {
        let c0 = self.origin[ax] + c as f64 * self.h;
        let c1 = c0 + self.h;
        let g = (c0 - a1).max(a0 - c1) - self.eps;
        if g > 0.0 {
            g * g
        } else {
            0.0
        }
    }

    /// Brute force in the `total_cmp` order (non-finite queries).
    fn brute_row(&self, q: &[f32; 3], si: Option<u32>, kk: usize, top: &mut TopK, row: &mut [u32]) {
        top.reset(kk, f64::INFINITY);
        for (i, p) in self.all.iter().enumerate() {
            top.push_total(dist2_f64(p, q), rank_of(i as u32, si));
        }
        top.write(row, si.unwrap_or(0));
    }

    /// The `k` nearest points of `q` (nearest first, see the module docs); returns
    /// `min(k, len)` indices.
    pub fn knn(&self, q: &[f32; 3], k: usize) -> Vec<u32> {
        knn_rows_voxel(self, std::slice::from_ref(q), k, 1)
    }
}

/// `max(a, b)` for finite values (no NaN handling).
#[inline(always)]
fn fmax(a: f64, b: f64) -> f64 {
    if a > b {
        a
    } else {
        b
    }
}

/// `maxdist²` of box `[blo, bhi]` (finite, `blo ≤ bhi`) to `p`: per axis the larger of
/// `x − lo` and `hi − x`, which is the larger distance to the two faces.
#[inline(always)]
fn maxdist2(blo: &[f64; 3], bhi: &[f64; 3], p: &[f32; 3]) -> f64 {
    let mut m = 0.0;
    for a in 0..3 {
        let x = p[a] as f64;
        let e = fmax(x - blo[a], bhi[a] - x);
        m += e * e;
    }
    m
}

/// `mindist²` of box `[blo, bhi]` (finite, `blo ≤ bhi`) to `p`.
#[inline(always)]
fn mindist2(blo: &[f64; 3], bhi: &[f64; 3], p: &[f32; 3]) -> f64 {
    let mut m = 0.0;
    for a in 0..3 {
        let x = p[a] as f64;
        let g = fmax(fmax(blo[a] - x, x - bhi[a]), 0.0);
        m += g * g;
    }
    m
}

/// `k`-NN rows of many queries (row-major `queries.len() × min(k, len)`), exact, in
/// parallel; queries are grouped by the cells of a grid `sub` times finer than the
/// index's (`1..=8`; it only changes speed).
pub fn knn_rows_voxel(index: &VoxelIndex, queries: &[[f32; 3]], k: usize, sub: usize) -> Vec<u32> {
    index.rows(queries, false, k, sub)
}

/// Self-k-NN rows of every point of the set (the point itself first among the points
/// at distance 0), row-major `len × min(k, len)`, exact, in parallel.
pub fn knn_self_rows_voxel(index: &VoxelIndex, k: usize, sub: usize) -> Vec<u32> {
    index.rows(&index.all, true, k, sub)
}
