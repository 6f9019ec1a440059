//! The ring search: cells visited in Chebyshev rings around the query's projection until
//! the bound window of the k-th distance is covered; the other searches' last resort.

use super::{dist2_f64, floor_i64, ProjectedIndex};
use crate::kbest::TopK;

impl ProjectedIndex {
    pub(super) fn query(&self, q: &[f32; 3], self_idx: Option<u32>, top: &mut TopK) {
        top.clear();
        self.query_from(q, self_idx, top);
    }

    /// [`ProjectedIndex::query`] into a list that may already hold candidates of
    /// this index (each at its exact distance).
    pub(super) fn query_from(&self, q: &[f32; 3], self_idx: Option<u32>, top: &mut TopK) {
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

/// `k`-NN rows as [`knn_rows`], by one ring search per query (no tiling).
///
/// [`knn_rows`]: super::knn_rows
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
///
/// [`knn_self_rows`]: super::knn_self_rows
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
