//! The grid and its coordinate planes: [`OrganizedGrid`] (its construction, window
//! ranges and the general index it falls back to) and [`QProj`], one query's bound.

use std::sync::OnceLock;

use rayon::prelude::*;

use super::kernels::row_planes_dev;
use super::scatter::PixCerts;
use crate::grid_knn::{floor_i64, IndexError, ProjectedIndex, Projection};

/// Projection data of one query for the window bound.
#[derive(Debug, Clone, Copy)]
pub(super) struct QProj {
    pub(super) z: f64,
    pub(super) u: f64,
    pub(super) v: f64,
    pub(super) ku: f64,
    pub(super) kv: f64,
    pub(super) margin: f64,
}

impl QProj {
    /// `None` for a query that cannot use the bound (non-finite, `Z ≤ 0`).
    #[inline(always)]
    pub(super) fn new(p: &Projection, q: &[f32; 3]) -> Option<Self> {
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
    pub(super) fn bound(&self, r2: f64) -> Option<(f64, f64)> {
        let r = r2.sqrt();
        if r.is_nan() || r >= self.z {
            return None;
        }
        let f = r / (self.z - r);
        Some((f * self.ku + self.margin, f * self.kv + self.margin))
    }
}

/// A stride-`s` fusion grid (see the [module docs](super)) prepared for the direct searches.
/// Indices are grid pixel indices `i·gw + j`.
#[derive(Debug)]
pub struct OrganizedGrid<'a> {
    pub(super) pts: &'a [[f32; 3]],
    pub(super) gw: usize,
    pub(super) gh: usize,
    pub(super) stride: f64,
    pub(super) proj: Projection,
    /// Largest `|u − s·j|`, `|v − s·i|` (pixels) over the projectable pixels.
    pub(super) dev_u: f64,
    pub(super) dev_v: f64,
    /// Pixels exactly at the origin (holes), ascending.
    pub(super) holes: Vec<u32>,
    /// Other pixels that do not project (`Z ≤ 0`, non-finite), ascending.
    pub(super) other: Vec<u32>,
    /// The general index over all pixels, built on first need (fallback queries).
    index: OnceLock<Result<ProjectedIndex, IndexError>>,
    /// Per-pixel data of the scatter certificate, built on first need.
    pub(super) cert: OnceLock<PixCerts>,
    /// The pixels' coordinates as three f64 planes (x, y, z; m): the searches' inner
    /// loops run on them in SIMD lanes.
    pub(super) planes: [Vec<f64>; 3],
}

/// Grid rows per parallel task of the per-pixel passes of [`OrganizedGrid`].
pub(super) const ROWS_PER_TASK: usize = 16;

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
    pub(super) fn range(&self, c: f64, w: f64, n: usize) -> Option<(usize, usize)> {
        // `ceil(a).max(0)` and `floor(b).min(n − 1)` (NaN: 0 and n − 1, as `max` / `min`
        // give) without libm calls; beyond ±10¹⁵ the range is empty or whole either way.
        let (a, b, last) = ((c - w) / self.stride, (c + w) / self.stride, n as f64 - 1.0);
        let lo = if a > 0.0 { -(floor_i64(-a.min(1e15)) as f64) } else { 0.0 };
        let hi = if b < last { floor_i64(b.max(-1e15)) as f64 } else { last };
        (lo <= hi).then_some((lo as usize, hi as usize))
    }
}
