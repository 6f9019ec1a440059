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

use rayon::prelude::*;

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

    /// `U²` (widened, see the module docs) of the box `[blo, bhi]`: the k-th smallest
    /// `maxdist²(box, p)` over the binned points, `+inf` when fewer than k are binned.
    fn upper_bound(&self, blo: &[f64; 3], bhi: &[f64; 3], k: usize, sc: &mut Scratch) -> f64 {
        if self.px.len() < k {
            return f64::INFINITY;
        }
        let c = [0, 1, 2].map(|a| 0.5 * (blo[a] + bhi[a]));
        let top = self.dims.map(|d| d as i64 - 1);
        let qc = [0, 1, 2].map(|a| self.coord(c[a], a).clamp(0, top[a]));
        let best = &mut sc.best;
        best.clear();
        let mut worst = f64::INFINITY;
        let (nx, ny) = (self.dims[0], self.dims[1]);
        let mut r: i64 = 0;
        loop {
            // Shell r of the cube around qc, clipped to the grid.
            let zr = ((qc[2] - r).max(0), (qc[2] + r).min(top[2]));
            let yr = ((qc[1] - r).max(0), (qc[1] + r).min(top[1]));
            let xr = ((qc[0] - r).max(0), (qc[0] + r).min(top[0]));
            for z in zr.0..=zr.1 {
                let gz = self.gap2(c[2], c[2], z, 2);
                if gz > worst {
                    continue;
                }
                let z_edge = (z - qc[2]).abs() == r;
                for y in yr.0..=yr.1 {
                    let gy = gz + self.gap2(c[1], c[1], y, 1);
                    if gy > worst {
                        continue;
                    }
                    let edge = z_edge || (y - qc[1]).abs() == r;
                    let row = (z as usize * ny + y as usize) * nx;
                    let visit = |x: i64, best: &mut Vec<f64>, worst: &mut f64| {
                        if gy + self.gap2(c[0], c[0], x, 0) > *worst {
                            return;
                        }
                        let cell = row + x as usize;
                        let (s0, s1) = (self.start[cell] as usize, self.start[cell + 1] as usize);
                        for s in s0..s1 {
                            let m = maxdist2(blo, bhi, &[self.px[s], self.py[s], self.pz[s]]);
                            if m < *worst || best.len() < k {
                                let pos = best.partition_point(|&b| b <= m);
                                if best.len() == k {
                                    best.pop();
                                }
                                best.insert(pos, m);
                                if best.len() == k {
                                    *worst = best[k - 1];
                                }
                            }
                        }
                    };
                    if edge {
                        for x in xr.0..=xr.1 {
                            visit(x, best, &mut worst);
                        }
                    } else {
                        for x in [qc[0] - r, qc[0] + r] {
                            if x >= xr.0 && x <= xr.1 {
                                visit(x, best, &mut worst);
                            }
                        }
                    }
                }
            }
            // Unvisited cells lie in the slabs outside the cube; maxdist ≥ dist to the
            // box centre ≥ the gap from the centre to each non-empty slab.
            let mut lb = f64::INFINITY;
            for a in 0..3 {
                if qc[a] - r > 0 {
                    let face = self.origin[a] + (qc[a] - r) as f64 * self.h;
                    lb = lb.min((c[a] - face - self.eps).max(0.0));
                }
                if qc[a] + r < top[a] {
                    let face = self.origin[a] + (qc[a] + r + 1) as f64 * self.h;
                    lb = lb.min((face - c[a] - self.eps).max(0.0));
                }
            }
            if lb == f64::INFINITY || lb * lb >= worst {
                break;
            }
            r += 1;
        }
        worst * (1.0 + 1e-9) + 1e-300
    }

    /// Gathers into the scratch lists every binned point with `mindist²(box, p) ≤ u2`.
    fn gather(&self, blo: &[f64; 3], bhi: &[f64; 3], u2: f64, sc: &mut Scratch) {
        sc.cx.clear();
        sc.cy.clear();
        sc.cz.clear();
        sc.cr.clear();
        if self.px.is_empty() {
            return;
        }
        let u = u2.sqrt();
        let rg = self.range(blo, bhi, if u.is_finite() { u } else { f64::INFINITY });
        let (nx, ny) = (self.dims[0], self.dims[1]);
        for z in rg[2].0..=rg[2].1 {
            let gz = self.gap2(blo[2], bhi[2], z, 2);
            if gz > u2 {
                continue;
            }
            for y in rg[1].0..=rg[1].1 {
                let gy = gz + self.gap2(blo[1], bhi[1], y, 1);
                if gy > u2 {
                    continue;
                }
                let row = (z as usize * ny + y as usize) * nx;
                // Contiguous x-run of cells, trimmed by the x gap.
                let (mut x0, mut x1) = (rg[0].0, rg[0].1);
                while x0 <= x1 && gy + self.gap2(blo[0], bhi[0], x0, 0) > u2 {
                    x0 += 1;
                }
                while x1 >= x0 && gy + self.gap2(blo[0], bhi[0], x1, 0) > u2 {
                    x1 -= 1;
                }
                if x0 > x1 {
                    continue;
                }
                let s0 = self.start[row + x0 as usize] as usize;
                let s1 = self.start[row + x1 as usize + 1] as usize;
                for s in s0..s1 {
                    let m = mindist2(blo, bhi, &[self.px[s], self.py[s], self.pz[s]]);
                    if m <= u2 {
                        sc.cx.push(self.px[s]);
                        sc.cy.push(self.py[s]);
                        sc.cz.push(self.pz[s]);
                        sc.cr.push(self.pidx[s]);
                    }
                }
            }
        }
    }

    /// Answers the queries `qs` (indices into `queries`; self-queries when `self_q`)
    /// of one group with bounding box `[blo, bhi]`, writing `kk` indices per query into
    /// `out` (in the order of `qs`).
    fn answer_group(
        &self,
        queries: &[[f32; 3]],
        qs: &[u32],
        self_q: bool,
        kk: usize,
        sc: &mut Scratch,
        out: &mut [u32],
    ) {
        let mut blo = [f64::INFINITY; 3];
        let mut bhi = [f64::NEG_INFINITY; 3];
        for &qi in qs {
            let q = &queries[qi as usize];
            for a in 0..3 {
                blo[a] = blo[a].min(q[a] as f64);
                bhi[a] = bhi[a].max(q[a] as f64);
            }
        }
        let u2 = self.upper_bound(&blo, &bhi, kk, sc);
        self.gather(&blo, &bhi, u2, sc);
        let mut top = std::mem::take(&mut sc.top);
        for (&qi, row) in qs.iter().zip(out.chunks_mut(kk)) {
            let q = &queries[qi as usize];
            let si = self_q.then_some(qi);
            self.scan(q, si, kk, u2, sc, &mut top);
            top.write(row, qi);
        }
        sc.top = top;
    }

    /// One query against the gathered candidates, the holes and the other points.
    #[inline(always)]
    fn scan(
        &self,
        q: &[f32; 3],
        si: Option<u32>,
        kk: usize,
        u2: f64,
        sc: &Scratch,
        top: &mut TopK,
    ) {
        top.reset(kk, u2);
        let (qx, qy, qz) = (q[0] as f64, q[1] as f64, q[2] as f64);
        for j in 0..sc.cr.len() {
            let dx = sc.cx[j] as f64 - qx;
            let dy = sc.cy[j] as f64 - qy;
            let dz = sc.cz[j] as f64 - qz;
            let d = dx * dx + dy * dy + dz * dz;
            if d <= top.worst() {
                top.push(d, rank_of(sc.cr[j], si));
            }
        }
        if !self.holes.is_empty() {
            // All holes are at the same distance: only the kk lowest indices (and the
            // query itself, in a self-query of a hole) can enter.
            let dh = dist2_f64(&[0.0; 3], q);
            for &i in self.holes.iter().filter(|&&i| Some(i) != si).take(kk) {
                top.push(dh, i as u64 + 1);
            }
            if let Some(s) = si {
                if self.all[s as usize] == [0.0; 3] {
                    top.push(dh, 0);
                }
            }
        }
        for (p, i) in &self.others {
            top.push_total(dist2_f64(p, q), rank_of(*i, si));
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

    fn rows(&self, queries: &[[f32; 3]], self_q: bool, k: usize, sub: usize) -> Vec<u32> {
        let kk = k.min(self.n);
        if kk == 0 || queries.is_empty() {
            return Vec::new();
        }
        let sub = sub.clamp(1, 8) as i64;
        let dims = self.dims.map(|d| d as i64);
        let nc = self.start.len() - 1;
        let (n_sub, n_keys) = ((sub * sub * sub) as usize, nc);
        // Group key of every query: point cell (dense) and sub-cell; special classes
        // after the cells: origin queries (`nc`), brute force (`nc + 1`), and queries
        // outside the grid (`nc + 2`, one group each).
        let (k_origin, k_brute, k_single) = (n_keys as u32, n_keys as u32 + 1, n_keys as u32 + 2);
        let keys: Vec<(u32, u32)> = queries
            .par_iter()
            .enumerate()
            .with_min_len(4096)
            .map(|(qi, q)| {
                if !q.iter().all(|c| c.is_finite()) {
                    return (k_brute, 0);
                }
                if *q == [0.0; 3] && !self_q {
                    return (k_origin, 0);
                }
                let g = [0, 1, 2].map(|a| {
                    floor_i64(
                        ((q[a] as f64 - self.origin[a]) * self.inv_h * sub as f64)
                            .clamp(-1.0, 1e15),
                    )
                });
                if (0..3).any(|a| g[a] < 0 || g[a] >= dims[a] * sub) || self.px.is_empty() {
                    return (k_single, qi as u32);
                }
                let c = [0, 1, 2].map(|a| g[a] / sub);
                let s = [0, 1, 2].map(|a| g[a] % sub);
                let cell = (c[2] * dims[1] + c[1]) * dims[0] + c[0];
                (cell as u32, ((s[2] * sub + s[1]) * sub + s[0]) as u32)
            })
            .collect();
        // Counting sort by key, then by sub-cell within a cell.
        let mut start = vec![0u32; n_keys + 4];
        for &(c, _) in &keys {
            start[c as usize + 1] += 1;
        }
        for c in 0..n_keys + 3 {
            start[c + 1] += start[c];
        }
        let mut fill = start.clone();
        let mut order = vec![0u32; queries.len()];
        for (qi, &(c, _)) in keys.iter().enumerate() {
            order[fill[c as usize] as usize] = qi as u32;
            fill[c as usize] += 1;
        }
        // Groups: (begin, end) ranges of `order`.
        let mut groups: Vec<(u32, u32)> = Vec::new();
        let mut tmp: Vec<(u32, u32)> = Vec::new();
        for c in 0..n_keys {
            let (a, b) = (start[c] as usize, start[c + 1] as usize);
            if a == b {
                continue;
            }
            if n_sub == 1 || b - a == 1 {
                groups.push((a as u32, b as u32));
                continue;
            }
            tmp.clear();
            tmp.extend(order[a..b].iter().map(|&qi| (keys[qi as usize].1, qi)));
            tmp.sort_unstable();
            let mut g0 = a;
            for (j, &(s, qi)) in tmp.iter().enumerate() {
                order[a + j] = qi;
                if j > 0 && s != tmp[j - 1].0 {
                    groups.push((g0 as u32, (a + j) as u32));
                    g0 = a + j;
                }
            }
            groups.push((g0 as u32, b as u32));
        }
        let (so, sb, ss, se) = (
            start[k_origin as usize] as usize,
            start[k_brute as usize] as usize,
            start[k_single as usize] as usize,
            start[k_single as usize + 1] as usize,
        );
        for j in ss..se {
            groups.push((j as u32, j as u32 + 1));
        }
        let order_ref = &order;
        let rows: Vec<Vec<u32>> = groups
            .par_chunks(16)
            .map_init(Scratch::default, |sc, gs| {
                let n: usize = gs.iter().map(|&(a, b)| (b - a) as usize).sum();
                let mut out = vec![0u32; n * kk];
                let mut o = 0;
                for &(a, b) in gs {
                    let qs = &order_ref[a as usize..b as usize];
                    let len = qs.len() * kk;
                    self.answer_group(queries, qs, self_q, kk, sc, &mut out[o..o + len]);
                    o += len;
                }
                out
            })
            .collect();
        let mut out = vec![0u32; queries.len() * kk];
        let mut pos = 0usize;
        let scatter = |row: &[u32], pos: usize, out: &mut [u32]| {
            let qi = order[pos] as usize;
            out[qi * kk..(qi + 1) * kk].copy_from_slice(row);
        };
        // `groups` lists the cell groups in `order` position order, then the singles.
        for r in &rows {
            for row in r.chunks(kk) {
                // Skip the origin / brute ranges, which sit between cells and singles.
                if pos == so {
                    pos = ss;
                }
                scatter(row, pos, &mut out);
                pos += 1;
            }
        }
        let mut sc = Scratch::default();
        if sb > so {
            let mut row = vec![0u32; kk];
            let origin = [[0.0f32; 3]];
            self.answer_group(&origin, &[0], false, kk, &mut sc, &mut row);
            for j in so..sb {
                let qi = order[j] as usize;
                out[qi * kk..(qi + 1) * kk].copy_from_slice(&row);
            }
        }
        let mut top = TopK::default();
        for j in sb..ss {
            let qi = order[j] as usize;
            let si = self_q.then_some(qi as u32);
            self.brute_row(&queries[qi], si, kk, &mut top, &mut out[qi * kk..(qi + 1) * kk]);
        }
        out
    }
}

/// A candidate of the grid 1-NN: position and index.
#[derive(Debug, Clone, Copy)]
struct Cand {
    p: [f32; 3],
    i: u32,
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

/// A grid pixel that is searched for (finite and not a hole).
#[inline(always)]
fn regular(q: &[f32; 3]) -> bool {
    q.iter().all(|c| c.is_finite()) && *q != [0.0; 3]
}

/// Rectangle of grid pixels: rows `r0..r1`, columns `c0..c1`.
#[derive(Debug, Clone, Copy)]
struct Rect {
    r0: usize,
    r1: usize,
    c0: usize,
    c1: usize,
}

/// Per-band state of [`nn_of_grid`].
struct GridCtx<'a> {
    grid: &'a [[f32; 3]],
    gw: usize,
    /// First grid row of the band (`out` starts there).
    row0: usize,
}

impl GridCtx<'_> {
    /// Bounding box of the regular pixels of `r` (`None` when there are none).
    fn bbox(&self, r: Rect) -> Option<([f64; 3], [f64; 3])> {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        let mut any = false;
        for row in r.r0..r.r1 {
            for q in &self.grid[row * self.gw + r.c0..row * self.gw + r.c1] {
                if regular(q) {
                    any = true;
                    for a in 0..3 {
                        lo[a] = lo[a].min(q[a]);
                        hi[a] = hi[a].max(q[a]);
                    }
                }
            }
        }
        any.then(|| (lo.map(|v| v as f64), hi.map(|v| v as f64)))
    }

    /// Answers the regular pixels of `r` from the candidates `arena[a..b]`, which hold
    /// every possible nearest point of every regular pixel of `r`.
    fn solve(&self, r: Rect, arena: &mut Vec<Cand>, a: usize, b: usize, out: &mut [u32]) {
        let n_c = b - a;
        let area = (r.r1 - r.r0) * (r.c1 - r.c0);
        if n_c == 1 || area <= 4 || n_c <= 2 {
            for row in r.r0..r.r1 {
                for col in r.c0..r.c1 {
                    let q = &self.grid[row * self.gw + col];
                    if !regular(q) {
                        continue;
                    }
                    let mut best = (f64::INFINITY, u32::MAX);
                    if n_c == 1 {
                        best.1 = arena[a].i;
                    } else {
                        for c in &arena[a..b] {
                            let d = dist2_f64(&c.p, q);
                            if d < best.0 || (d == best.0 && c.i < best.1) {
                                best = (d, c.i);
                            }
                        }
                    }
                    out[(row - self.row0) * self.gw + col] = best.1;
                }
            }
            return;
        }
        let (rm, cm) = ((r.r0 + r.r1) / 2, (r.c0 + r.c1) / 2);
        let rows: &[(usize, usize)] =
            if r.r1 - r.r0 >= 2 { &[(r.r0, rm), (rm, r.r1)] } else { &[(r.r0, r.r1)] };
        let cols: &[(usize, usize)] =
            if r.c1 - r.c0 >= 2 { &[(r.c0, cm), (cm, r.c1)] } else { &[(r.c0, r.c1)] };
        for &(r0, r1) in rows {
            for &(c0, c1) in cols {
                let sub = Rect { r0, r1, c0, c1 };
                let Some((lo, hi)) = self.bbox(sub) else { continue };
                let mut u2 = f64::INFINITY;
                for c in &arena[a..b] {
                    u2 = u2.min(maxdist2(&lo, &hi, &c.p));
                }
                let u2 = u2 * (1.0 + 1e-9) + 1e-300;
                let a2 = arena.len();
                for j in a..b {
                    let c = arena[j];
                    if mindist2(&lo, &hi, &c.p) <= u2 {
                        arena.push(c);
                    }
                }
                let b2 = arena.len();
                self.solve(sub, arena, a2, b2, out);
                arena.truncate(a2);
            }
        }
    }
}

/// The nearest point (1-NN, exact, equal distances by lowest index; see the module
/// docs) of every pixel of an organised `gh × gw` grid of query positions (row-major,
/// `grid.len() = gw·gh`; zero-xyz hole pixels share one answer): the same result as
/// [`knn_rows_voxel`] with `k = 1`, computed by a quadtree over the image. A
/// `tile × tile` block of pixels gets the candidate list of its 3-D bounding box from
/// the voxel grid (see the module docs); each quadrant of a block narrows its parent's
/// list to its own box, down to blocks with a single possible nearest point, which
/// then need no distance at all. Parallel over bands of `tile` rows.
pub fn nn_of_grid(index: &VoxelIndex, grid: &[[f32; 3]], gw: usize, gh: usize) -> Vec<u32> {
    if index.n == 0 || grid.is_empty() {
        return Vec::new();
    }
    if grid.len() != gw * gh
        || !index.holes.is_empty()
        || !index.others.is_empty()
        || index.px.is_empty()
    {
        return knn_rows_voxel(index, grid, 1, 2);
    }
    // Blocks of about one point spacing (in pixels) keep the top-level lists short.
    let tile = ((2.0 * (grid.len() as f64 / index.px.len() as f64).sqrt()) as usize).clamp(2, 32);
    let origin_nn = if grid.contains(&[0.0; 3]) { index.knn(&[0.0; 3], 1)[0] } else { 0 };
    let mut out = vec![0u32; grid.len()];
    out.par_chunks_mut(tile * gw).enumerate().for_each_init(
        || (Scratch::default(), Vec::<Cand>::new()),
        |(sc, arena), (band, o)| {
            let row0 = band * tile;
            let row1 = (row0 + tile).min(gh);
            let ctx = GridCtx { grid, gw, row0 };
            let mut top = TopK::default();
            for row in row0..row1 {
                for col in 0..gw {
                    let q = &grid[row * gw + col];
                    let slot = &mut o[(row - row0) * gw + col];
                    if *q == [0.0; 3] {
                        *slot = origin_nn;
                    } else if !q.iter().all(|c| c.is_finite()) {
                        let mut r = [0u32];
                        index.brute_row(q, None, 1, &mut top, &mut r);
                        *slot = r[0];
                    }
                }
            }
            for c0 in (0..gw).step_by(tile) {
                let r = Rect { r0: row0, r1: row1, c0, c1: (c0 + tile).min(gw) };
                let Some((lo, hi)) = ctx.bbox(r) else { continue };
                let u2 = index.upper_bound(&lo, &hi, 1, sc);
                index.gather(&lo, &hi, u2, sc);
                arena.clear();
                for j in 0..sc.cr.len() {
                    arena.push(Cand { p: [sc.cx[j], sc.cy[j], sc.cz[j]], i: sc.cr[j] });
                }
                let n = arena.len();
                ctx.solve(r, arena, 0, n, o);
            }
        },
    );
    out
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid_knn::knn_brute_force;
    use proptest::prelude::*;

    /// Points on a wavy surface with holes, duplicates, points behind the camera, a few
    /// far outliers, and (optionally) non-finite points.
    fn scene(seed: u64, n: usize, nonfinite: bool) -> Vec<[f32; 3]> {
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
            if nonfinite && r < 0.14 {
                v.push([f32::NAN, 0.0, 1.0]);
                continue;
            }
            if nonfinite && r < 0.145 {
                v.push([f32::INFINITY, 0.0, 1.0]);
                continue;
            }
            let u = rng.random_range(0.0..80.0f64);
            let w = rng.random_range(0.0..60.0f64);
            let mut z = 0.8 + 0.1 * (u / 7.0).sin() + if u > 50.0 { 0.3 } else { 0.0 };
            if r > 0.98 {
                z = rng.random_range(0.05..5.0);
            }
            let z = (z * 200.0).round() / 200.0;
            let x = (u.round() - 40.0) * z / 500.0;
            let y = (w.round() - 30.0) * z / 480.0;
            v.push([x as f32, y as f32, z as f32]);
        }
        v
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]
        #[test]
        fn voxel_knn_equals_brute_force(
            seed in 0u64..10_000,
            n in 1usize..400,
            k in 1usize..20,
            per_cell in 0.3f64..12.0,
            sub in 1usize..4,
            nonfinite in proptest::bool::ANY,
        ) {
            let pts = scene(seed, n, nonfinite);
            let mut queries = scene(seed + 77, 80, nonfinite);
            // Queries far outside the points' box too.
            queries.push([3.0, -2.0, 9.0]);
            queries.push([0.0, 0.0, -7.0]);
            let idx = VoxelIndex::new(&pts, per_cell).unwrap();
            let kk = k.min(n);
            let rows = knn_rows_voxel(&idx, &queries, k, sub);
            prop_assert_eq!(rows.len(), queries.len() * kk);
            for (q, row) in queries.iter().zip(rows.chunks(kk)) {
                prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, q, kk, None));
            }
            let selfr = knn_self_rows_voxel(&idx, k, sub);
            for (i, row) in selfr.chunks(kk).enumerate() {
                prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, &pts[i], kk, Some(i as u32)));
            }
        }

        #[test]
        fn dense_many_queries_equal_brute_force(seed in 0u64..10_000, n in 20usize..300, sub in 1usize..5) {
            // The p2r shape: many queries (a dense surface) against few points.
            let pts = scene(seed, n, false);
            let queries = scene(seed + 3, 1500, false);
            let idx = VoxelIndex::new(&pts, 2.0).unwrap();
            let rows = knn_rows_voxel(&idx, &queries, 1, sub);
            for (q, r) in queries.iter().zip(&rows) {
                prop_assert_eq!(vec![*r], knn_brute_force(&pts, q, 1, None));
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        #[test]
        fn grid_nn_equals_brute_force(seed in 0u64..10_000, n in 1usize..300, gw in 1usize..70, gh in 1usize..40, holes in proptest::bool::ANY) {
            // Organised queries: a back-projected wavy surface with a step, holes and
            // (sometimes) non-finite pixels; points: a scene (with or without holes).
            use rand::{Rng, SeedableRng};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let grid: Vec<[f32; 3]> = (0..gw * gh)
                .map(|p| {
                    let (u, v) = ((p % gw) as f64, (p / gw) as f64);
                    let r: f64 = rng.random();
                    if r < 0.05 {
                        return [0.0; 3];
                    }
                    if r < 0.06 {
                        return [f32::NAN, 0.0, 1.0];
                    }
                    let z = 0.8 + 0.1 * (u / 7.0).sin() + if u > 30.0 { 0.3 } else { 0.0 };
                    let z = (z * 200.0).round() / 200.0;
                    [((u - 35.0) * z / 500.0) as f32, ((v - 20.0) * z / 480.0) as f32, z as f32]
                })
                .collect();
            let mut pts = scene(seed + 9, n, false);
            if !holes {
                pts.retain(|p| *p != [0.0; 3]);
                if pts.is_empty() {
                    pts.push([0.01, 0.02, 0.9]);
                }
            }
            let idx = VoxelIndex::new(&pts, 2.0).unwrap();
            let rows = nn_of_grid(&idx, &grid, gw, gh);
            prop_assert_eq!(rows.len(), grid.len());
            for (q, r) in grid.iter().zip(&rows) {
                prop_assert_eq!(vec![*r], knn_brute_force(&pts, q, 1, None));
            }
        }
    }

    #[test]
    fn ties_holes_and_empty_sets() {
        let pts = vec![[0.1, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.0, 1.0], [0.1, 0.0, 1.0]];
        let idx = VoxelIndex::new(&pts, 2.0).unwrap();
        assert_eq!(idx.knn(&[0.1, 0.0, 1.0], 4), vec![0, 1, 3, 2]);
        assert_eq!(knn_self_rows_voxel(&idx, 3, 1), vec![0, 1, 3, 1, 0, 3, 2, 0, 1, 3, 0, 1]);
        let pts = vec![[0.0; 3], [0.0, 0.0, 1.0], [0.0; 3]];
        let idx = VoxelIndex::new(&pts, 2.0).unwrap();
        assert_eq!(knn_rows_voxel(&idx, &[[0.0; 3]], 5, 1), vec![0, 2, 1]);
        assert_eq!(idx.knn(&[0.0, 0.0, 0.9], 2), vec![1, 0]);
        let empty = VoxelIndex::new(&[], 2.0).unwrap();
        assert!(empty.knn(&[0.0, 0.0, 1.0], 3).is_empty());
        assert!(knn_rows_voxel(&empty, &[[0.0; 3]], 3, 1).is_empty());
        let only_holes = VoxelIndex::new(&[[0.0; 3]; 3], 1.0).unwrap();
        assert_eq!(knn_rows_voxel(&only_holes, &[[1.0, 0.0, 0.0]], 2, 2), vec![0, 1]);
    }
}
