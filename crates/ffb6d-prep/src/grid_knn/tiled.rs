//! The tiled search: the queries of a tile of cells share one gathered candidate list,
//! screened in f32 and re-ranked in f64 (many 1-NN queries per point).

use super::ProjectedIndex;
use crate::kbest::TopK;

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

impl ProjectedIndex {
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
}

/// `k`-NN rows as [`knn_rows`] with an explicit tiling (`tile × tile` cells per tile,
/// `margin` cells gathered around it); the result does not depend on the tiling, only
/// the speed does. `self_query` as in [`knn_self_rows`] (then `queries` is ignored).
///
/// [`knn_rows`]: super::knn_rows
/// [`knn_self_rows`]: super::knn_self_rows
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
