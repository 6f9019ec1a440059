//! [`nn_of_grid`]: the exact pixel → point 1-NN of an organised grid, by a quadtree over
//! the image whose blocks narrow their parent's candidate list to their own box.

use rayon::prelude::*;

use super::{knn_rows_voxel, maxdist2, mindist2, Scratch, VoxelIndex};
use crate::grid_knn::dist2_f64;
use crate::kbest::TopK;

/// A candidate of the grid 1-NN: position and index.
#[derive(Debug, Clone, Copy)]
struct Cand {
    p: [f32; 3],
    i: u32,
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

/// The nearest point (1-NN, exact, equal distances by lowest index; see the [module
/// docs](super)) of every pixel of an organised `gh × gw` grid of query positions (row-major,
/// `grid.len() = gw·gh`; zero-xyz hole pixels share one answer): the same result as
/// [`knn_rows_voxel`] with `k = 1`, computed by a quadtree over the image. A
/// `tile × tile` block of pixels gets the candidate list of its 3-D bounding box from
/// the voxel grid (see the [module docs](super)); each quadrant of a block narrows its parent's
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
