//! The binned point set: [`Projection`], [`ProjectedIndex`] (its construction, and the
//! projection bound of a query's k-th distance that every search certifies with).

use super::{dist2_f64, floor_i64};
use crate::kbest::TopK;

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

/// A query's projection data for the window bound (see [`ProjectedIndex::window`]).
#[derive(Debug, Clone, Copy)]
pub(super) struct QueryProj {
    z: f64,
    pub(super) uq: f64,
    pub(super) vq: f64,
    ku: f64,
    kv: f64,
    margin: f64,
}

/// A point set binned by image projection for exact k-NN queries (see the [module
/// docs](super) for the semantics). Point indices are positions in the slice given to
/// [`ProjectedIndex::new`]; at most `u32::MAX` points.
#[derive(Debug, Clone)]
pub struct ProjectedIndex {
    pub(super) proj: Projection,
    pub(super) n: usize,
    /// Cell size in projected pixels.
    pub(super) cell: f64,
    pub(super) u0: f64,
    pub(super) v0: f64,
    pub(super) cw: usize,
    pub(super) ch: usize,
    /// CSR cell offsets, `cw·ch + 1` entries.
    pub(super) start: Vec<u32>,
    /// Binned points in cell order (within a cell by ascending index), as f64.
    pub(super) pts64: Vec<[f64; 3]>,
    /// The same as three coordinate planes (x, y, z), for the window kernel.
    pub(super) planes: [Vec<f64>; 3],
    pub(super) idx: Vec<u32>,
    /// Indices of the points exactly at the origin (hole pixels), ascending.
    pub(super) holes: Vec<u32>,
    /// Other points with `Z ≤ 0` or non-finite coordinates, ascending index.
    pub(super) other_pts: Vec<[f32; 3]>,
    pub(super) other_idx: Vec<u32>,
    /// All points, in index order (for brute-force queries).
    pub(super) all: Vec<[f32; 3]>,
}

/// Error of [`ProjectedIndex::new`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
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

    /// The `k` nearest points of `q`, nearest first (see [module docs](super)); returns
    /// `min(k, len)` indices.
    pub fn knn(&self, q: &[f32; 3], k: usize) -> Vec<u32> {
        let mut top = TopK::new(k);
        let mut out = vec![0u32; k.min(self.n)];
        self.query(q, None, &mut top);
        top.write(&mut out, 0);
        out
    }

    #[inline(always)]
    pub(super) fn rank(i: u32, self_idx: Option<u32>) -> u64 {
        if Some(i) == self_idx {
            0
        } else {
            i as u64 + 1
        }
    }

    pub(super) fn brute(&self, q: &[f32; 3], self_idx: Option<u32>, top: &mut TopK) {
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

    /// Projection of query `q` for the window bound: `(uq, vq, ku, kv, margin)`, or
    /// `None` when `q` cannot use the bins (non-finite, `Z ≤ 0`, projection not finite).
    #[inline(always)]
    pub(super) fn query_proj(&self, q: &[f32; 3]) -> Option<QueryProj> {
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
    /// every binned point within squared distance `r2` of the query (see the [module
    /// docs](super) for the bound); the whole grid when `r ≥ Z` or `r2` is not finite.
    #[inline(always)]
    pub(super) fn window(&self, qp: &QueryProj, r2: f64) -> (i64, i64, i64, i64) {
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
    pub(super) fn certify(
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

    /// Points in cell order: `(binned slot order → point index)`; the unbinned points
    /// follow in ascending index.
    pub(super) fn cell_order(&self) -> impl Iterator<Item = u32> + '_ {
        self.idx.iter().chain(&self.holes).chain(&self.other_idx).copied()
    }

    /// Adds the unbinned points (holes, `Z ≤ 0`, non-finite) to `top`.
    #[inline(always)]
    pub(super) fn push_unbinned(&self, q: &[f32; 3], self_idx: Option<u32>, top: &mut TopK) {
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
}
