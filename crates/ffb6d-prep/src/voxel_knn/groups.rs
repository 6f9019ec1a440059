//! The batched group search of [`knn_rows_voxel`](super::knn_rows_voxel): per group of
//! queries the bound `U`, the candidate list within it, and one scan per query.

use rayon::prelude::*;

use super::{floor_i64, maxdist2, mindist2, rank_of, Scratch, VoxelIndex};
use crate::grid_knn::dist2_f64;
use crate::kbest::TopK;

impl VoxelIndex {
    /// `U²` (widened, see the [module docs](super)) of the box `[blo, bhi]`: the k-th smallest
    /// `maxdist²(box, p)` over the binned points, `+inf` when fewer than k are binned.
    pub(super) fn upper_bound(
        &self,
        blo: &[f64; 3],
        bhi: &[f64; 3],
        k: usize,
        sc: &mut Scratch,
    ) -> f64 {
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
    pub(super) fn gather(&self, blo: &[f64; 3], bhi: &[f64; 3], u2: f64, sc: &mut Scratch) {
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

    pub(super) fn rows(
        &self,
        queries: &[[f32; 3]],
        self_q: bool,
        k: usize,
        sub: usize,
    ) -> Vec<u32> {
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
