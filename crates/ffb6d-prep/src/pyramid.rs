//! FFB6D's RandLA-Net index pyramid and the pixel ↔ point fusion indices
//! (`ffb6d/datasets/ycb/ycb_dataset.py::get_item`, FFB6D commit e90baf7).
//!
//! With `L = ds_strides.len()` levels (FFB6D: 4) and `N_0 = N` points:
//! * level `i` holds the first `N_i` points of the cloud, `N_{i+1} = N_i / sub_ratio`;
//! * `nei[i]`  `[N_i × k]`: k-NN of each level-`i` point among level `i` (self first);
//! * `sub[i]`  `[N_{i+1} × k]`: the first `N_{i+1}` rows of `nei[i]`;
//! * `interp[i]` `[N_i]`: nearest level-`i+1` point of each level-`i` point;
//! * `r2p_ds[i]` `[N_{i+1} × k]`: k nearest pixels of the stride-`ds_strides[i]` grid of
//!   each level-`i+1` point;
//! * `p2r_ds[i]` `[(H/s)·(W/s)]`: nearest level-`i+1` point of each grid pixel;
//! * decoder `j = 0..up_strides.len()`, level `l = L − 1 − j`:
//!   `r2p_up[j]` `[N_l × k]`: k nearest pixels of the stride-`up_strides[j]` grid of
//!   each level-`l` point; `p2r_up[j]` `[(H/s)·(W/s)]`: nearest level-`l` point of each
//!   grid pixel.
//!
//! The stride-`s` grid is the full-resolution xyz map sampled at `[::s, ::s]`: pixel
//! `(i, j)` of the `(H/s) × (W/s)` grid (row-major, index `i·(W/s) + j`) is full-res
//! pixel `(u, v) = (s·j, s·i)`, zero-xyz hole pixels included. All arrays are row-major
//! `u32`. The pixel → point 1-NN with many pixels per point use the image quadtree of
//! [`crate::voxel_knn::nn_of_grid`], a level's 1-NN at a stride that is a multiple of
//! another needed stride is read off that grid's result, and `interp` is read off the
//! `nei` rows (exact, see `interp_from_nei`). Searches are exact ([`crate::grid_knn`],
//! [`crate::voxel_knn`]: f64 distances of the f32 points,
//! nearest first, equal distances by ascending index with the query itself first in
//! self-queries), which is scipy `cKDTree` on float32 points up to the order of
//! equal-distance ties.

use dks_geom::Intrinsics;
use rayon::prelude::*;

use crate::grid_knn::{dist2_f64, knn_rows, knn_self_rows, IndexError, ProjectedIndex, Projection};
use crate::organized::OrganizedGrid;
use crate::voxel_knn::{nn_of_grid, VoxelIndex};
use point_sampling::SampleError;

/// Shape of the pyramid. [`Default`] is FFB6D's: k = 16, ratio 4,
/// `ds_strides = [4, 8, 8, 8]`, `up_strides = [4, 2, 2]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PyramidConfig {
    /// Neighbours per point (RandLA `k_n`, also the r2p pixel count).
    pub k: usize,
    /// Sub-sampling ratio between levels.
    pub sub_ratio: usize,
    /// Pixel stride of the fusion grid of each encoder level (its length is the number
    /// of levels).
    pub ds_strides: Vec<usize>,
    /// Pixel stride of the fusion grid of each decoder stage.
    pub up_strides: Vec<usize>,
}

impl Default for PyramidConfig {
    fn default() -> Self {
        PyramidConfig {
            k: 16,
            sub_ratio: 4,
            ds_strides: vec![4, 8, 8, 8],
            up_strides: vec![4, 2, 2],
        }
    }
}

/// Indices of one encoder level `i` (see the module docs for shapes).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DsLevel {
    /// `N_i`.
    pub n_points: usize,
    /// `nei`, `[N_i × k]`, into level `i`.
    pub nei_idx: Vec<u32>,
    /// `interp`, `[N_i]`, into level `i + 1`.
    pub interp_idx: Vec<u32>,
    /// Grid stride `s` of the fusion at this level.
    pub stride: usize,
    /// `r2p_ds`, `[N_{i+1} × k]`, into the stride-`s` grid.
    pub r2p_idx: Vec<u32>,
    /// `p2r_ds`, `[(H/s)·(W/s)]`, into level `i + 1`.
    pub p2r_idx: Vec<u32>,
}

/// Indices of one decoder stage `j` (see the module docs for shapes).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UpLevel {
    /// Point level `l = L − 1 − j` the stage works on.
    pub level: usize,
    /// Grid stride `s`.
    pub stride: usize,
    /// `r2p_up`, `[N_l × k]`, into the stride-`s` grid.
    pub r2p_idx: Vec<u32>,
    /// `p2r_up`, `[(H/s)·(W/s)]`, into level `l`.
    pub p2r_idx: Vec<u32>,
}

/// The full RandLA-Net + fusion index pyramid of one frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IndexPyramid {
    /// Neighbours per point.
    pub k: usize,
    /// Full-resolution image size the grids come from.
    pub width: usize,
    pub height: usize,
    /// `N_0 … N_L` (`L + 1` entries; the last is the size after the final
    /// sub-sampling).
    pub n_points: Vec<usize>,
    /// Encoder levels `0 … L − 1`.
    pub ds: Vec<DsLevel>,
    /// Decoder stages.
    pub up: Vec<UpLevel>,
}

impl IndexPyramid {
    /// `sub[i]` = the first `N_{i+1}` rows of `nei[i]`, `[N_{i+1} × k]`.
    pub fn sub_idx(&self, level: usize) -> &[u32] {
        let d = &self.ds[level];
        &d.nei_idx[..self.n_points[level + 1] * self.k]
    }

    /// Size `(H/s, W/s)` of the stride-`s` grid.
    pub fn grid_size(&self, stride: usize) -> (usize, usize) {
        (self.height / stride, self.width / stride)
    }

    /// Builds the pyramid of `cloud` (level-0 points, camera frame, m; FFB6D: the
    /// sampled points in sampling order) with the fusion grids taken from `xyz_map`
    /// (the full-resolution back-projected depth, row-major `height × width`, zero
    /// where depth is missing). `k` only speeds the searches up (see
    /// [`crate::grid_knn`]).
    ///
    /// Errors: `xyz_map` of the wrong length, invalid intrinsics, a zero stride or ratio,
    /// or too few points/pixels (every level must have at least `k` points, every level
    /// after sub-sampling at least one, and every grid at least `k` pixels).
    pub fn build(
        cloud: &[[f32; 3]],
        xyz_map: &[[f32; 3]],
        width: usize,
        height: usize,
        k: &Intrinsics,
        cfg: &PyramidConfig,
    ) -> Result<Self, SampleError> {
        let expected = width.checked_mul(height).ok_or(SampleError::ImageTooLarge(usize::MAX))?;
        if xyz_map.len() != expected {
            return Err(SampleError::DepthDataLength {
                width,
                height,
                expected,
                got: xyz_map.len(),
            });
        }
        Self::build_with(cloud, width, height, k, cfg, |u, v| xyz_map[v * width + u])
    }

    /// As [`IndexPyramid::build`], with the full-resolution xyz of pixel `(u, v)`
    /// (column, row) given by `pixel_xyz(u, v)` (called only for grid pixels, `u < W`,
    /// `v < H`).
    pub fn build_with<F>(
        cloud: &[[f32; 3]],
        width: usize,
        height: usize,
        k: &Intrinsics,
        cfg: &PyramidConfig,
        pixel_xyz: F,
    ) -> Result<Self, SampleError>
    where
        F: Fn(usize, usize) -> [f32; 3] + Sync,
    {
        if cfg.sub_ratio == 0 || cfg.ds_strides.contains(&0) || cfg.up_strides.contains(&0) {
            return Err(SampleError::InvalidPyramid("zero stride or sub-sampling ratio".into()));
        }
        if cfg.up_strides.len() > cfg.ds_strides.len() {
            return Err(SampleError::InvalidPyramid(format!(
                "{} decoder stages but only {} levels",
                cfg.up_strides.len(),
                cfg.ds_strides.len()
            )));
        }
        let proj = Projection::from_intrinsics(k);
        let n_levels = cfg.ds_strides.len();
        let mut n_points = vec![cloud.len()];
        for i in 0..n_levels {
            n_points.push(n_points[i] / cfg.sub_ratio);
        }
        for (i, &n) in n_points.iter().enumerate() {
            if (i < n_levels && n < cfg.k.max(1)) || n == 0 {
                return Err(SampleError::InvalidPyramid(format!(
                    "level {i} has {n} points, needs at least {}",
                    if i < n_levels { cfg.k.max(1) } else { 1 }
                )));
            }
        }
        // Grids of every distinct stride.
        let mut strides: Vec<usize> =
            cfg.ds_strides.iter().chain(&cfg.up_strides).copied().collect();
        strides.sort_unstable();
        strides.dedup();
        // A grid whose stride is a multiple of a smaller one's is that grid's sub-grid
        // (pixel (i, j) of the stride-s grid is pixel (i·s/s', j·s/s') of the
        // stride-s' grid): copied, not back-projected again.
        let mut grids: Vec<(usize, Vec<[f32; 3]>)> = Vec::with_capacity(strides.len());
        for &s in &strides {
            let (gh, gw) = (height / s, width / s);
            let mut g = vec![[0.0f32; 3]; gh * gw];
            let finer = grids.iter().find(|(f, _)| s % f == 0);
            g.par_chunks_mut(gw.max(1) * 8).enumerate().for_each(|(c, rows)| {
                for (r, row) in rows.chunks_mut(gw.max(1)).enumerate() {
                    let i = c * 8 + r;
                    match finer {
                        Some((f, fg)) => {
                            let (m, fw) = (s / f, width / f);
                            let frow = &fg[i * m * fw..];
                            for (j, o) in row.iter_mut().enumerate() {
                                *o = frow[j * m];
                            }
                        }
                        None => {
                            for (j, o) in row.iter_mut().enumerate() {
                                *o = pixel_xyz(j * s, i * s);
                            }
                        }
                    }
                }
            });
            grids.push((s, g));
        }
        for (s, g) in &grids {
            if g.len() < cfg.k.max(1) {
                return Err(SampleError::InvalidPyramid(format!(
                    "stride-{s} grid of {width}×{height} has {} pixels, needs at least {}",
                    g.len(),
                    cfg.k.max(1)
                )));
            }
        }
        let to_err = |e: IndexError| SampleError::InvalidPyramid(e.to_string());
        // Binned indices: point levels 0..=L, then the grids. Grids hold ~1 point per
        // s² pixels; 3 per cell keeps the rings short.
        let level_idx: Vec<ProjectedIndex> = (0..=n_levels)
            .into_par_iter()
            .map(|i| ProjectedIndex::new(&cloud[..n_points[i]], proj, 3.0))
            .collect::<Result<_, _>>()
            .map_err(to_err)?;
        // Pixel → point 1-NN of every (level, stride) pair the pyramid needs. A pair
        // whose stride is a multiple of another needed stride of the same level is a
        // sub-grid of that one's result (pixel (i, j) of the stride-s grid is pixel
        // (i·s/s', j·s/s') of the stride-s' grid) and is not searched again.
        let mut pairs: Vec<(usize, usize)> = (0..n_levels)
            .map(|i| (i + 1, cfg.ds_strides[i]))
            .chain((0..cfg.up_strides.len()).map(|j| (n_levels - 1 - j, cfg.up_strides[j])))
            .collect();
        pairs.sort_unstable();
        pairs.dedup();
        let base_of = |&(l, s): &(usize, usize)| {
            pairs.iter().copied().filter(|&(l2, s2)| l2 == l && s2 < s && s % s2 == 0).min()
        };
        let base: Vec<(usize, usize)> =
            pairs.iter().filter(|p| base_of(p).is_none()).copied().collect();
        // Each grid is searched directly when it is organised (it is when it comes
        // from a depth map, see `crate::organized`), else through a binned index.
        let grid_idx: Vec<GridIndex> = grids
            .par_iter()
            .map(|(s, g)| match OrganizedGrid::new(g, width / s, height / s, *s, proj) {
                Some(o) => {
                    // Several scatters may run on one grid at once below: their
                    // certificates first, where a base pair scatters to this grid.
                    if base.iter().any(|&(_, bs)| bs == *s) {
                        o.prepare_scatter();
                    }
                    Ok(GridIndex::Organized(o))
                }
                None => ProjectedIndex::new(g, proj, 4.0).map(GridIndex::Binned),
            })
            .collect::<Result<_, _>>()
            .map_err(to_err)?;
        let grid_of = |s: usize| {
            let p = strides.iter().position(|&t| t == s).unwrap_or(0);
            (&grids[p].1, &grid_idx[p])
        };
        let r2p = |s: usize, pts: &[[f32; 3]]| -> Result<Vec<u32>, SampleError> {
            match grid_of(s).1 {
                // The direct window search (queries in tiles, guesses carried) is as
                // fast as the binned window search on every grid and saves binning it
                // (YCB-Video frame, `prep_profile stages`, load ~6: 3,200 × 16-NN at stride 4:
                // 5.5 vs 5.5 + 1.3 binning CPU-ms; at stride 2: 6.0 vs 9.5 + 2.5).
                GridIndex::Organized(o) => o.knn_rows(pts, cfg.k).map_err(to_err),
                GridIndex::Binned(b) => Ok(knn_rows(b, pts, cfg.k)),
            }
        };
        let kk = cfg.k;
        // One scatter (pixel → point 1-NN of a base pair).
        let scatter = |l: usize, s: usize| -> Result<Vec<u32>, SampleError> {
            let (grid, gidx) = grid_of(s);
            if let GridIndex::Organized(o) = gidx {
                // Scatter window: 1.5× the mean point spacing over the valid
                // pixels (only the speed depends on it).
                let area = (grid.len() - o.n_holes()) as f64 * (s * s) as f64;
                let w = P2R_WINDOW_FACTOR * (area / n_points[l] as f64).sqrt();
                return Ok(o.nn_of_points(&cloud[..n_points[l]], &level_idx[l], w));
            }
            // The image quadtree wins with many pixels per point (on the YCB-Video
            // frame: 96 per point, 1.4× faster; at 24 per point the projected ring
            // search is as fast or faster, `prep_profile stages`).
            if grid.len() < 50 * n_points[l] {
                return Ok(knn_rows(&level_idx[l], grid, 1));
            }
            let vi = VoxelIndex::new(&cloud[..n_points[l]], 2.0)
                .map_err(|e| SampleError::InvalidPyramid(e.to_string()))?;
            Ok(nn_of_grid(&vi, grid, width / s, height / s))
        };
        // Every search of the pyramid is independent of the others once the indices
        // exist: all of them are tasks of one scope, a single barrier for the whole
        // frame (on the YCB-Video frame both cores stay busy to within ~0.5 ms of its
        // end; as fast as one barrier per kind of search).
        type Slot<T> = Option<Result<T, SampleError>>;
        let mut nei_interp: Vec<Option<(Vec<u32>, Vec<u32>)>> =
            (0..n_levels).map(|_| None).collect();
        let mut r2p_ds: Vec<Slot<Vec<u32>>> = (0..n_levels).map(|_| None).collect();
        let mut r2p_up: Vec<Slot<Vec<u32>>> = cfg.up_strides.iter().map(|_| None).collect();
        let mut base_slots: Vec<Slot<Vec<u32>>> = base.iter().map(|_| None).collect();
        {
            let (r2p, scatter, level_idx, np) = (&r2p, &scatter, &level_idx, &n_points);
            rayon::scope(|sc| {
                for (i, slot) in nei_interp.iter_mut().enumerate() {
                    sc.spawn(move |_| {
                        let nei_idx = knn_self_rows(&level_idx[i], kk);
                        let interp_idx = interp_from_nei(
                            &cloud[..np[i]],
                            &nei_idx,
                            kk,
                            np[i + 1],
                            &level_idx[i + 1],
                        );
                        *slot = Some((nei_idx, interp_idx));
                    });
                }
                for (slot, &(l, s)) in base_slots.iter_mut().zip(&base) {
                    sc.spawn(move |_| *slot = Some(scatter(l, s)));
                }
                for (j, slot) in r2p_up.iter_mut().enumerate() {
                    let (level, s) = (n_levels - 1 - j, cfg.up_strides[j]);
                    sc.spawn(move |_| *slot = Some(r2p(s, &cloud[..np[level]])));
                }
                for (i, slot) in r2p_ds.iter_mut().enumerate() {
                    let s = cfg.ds_strides[i];
                    sc.spawn(move |_| *slot = Some(r2p(s, &cloud[..np[i + 1]])));
                }
            });
        }
        // A scope runs all its tasks before it returns: an empty slot cannot occur,
        // and is an error rather than a panic all the same.
        let not_run = || SampleError::InvalidPyramid("a pyramid search did not run".into());
        let taken = |slot: Slot<Vec<u32>>| slot.unwrap_or_else(|| Err(not_run()));
        let base_nn: Vec<Vec<u32>> = base_slots.into_iter().map(taken).collect::<Result<_, _>>()?;
        let p2r_of = |l: usize, s: usize| -> Vec<u32> {
            if let Some(b) = base.iter().position(|&p| p == (l, s)) {
                return base_nn[b].clone();
            }
            let (lb, sb) = base_of(&(l, s)).unwrap_or((l, s));
            let b = base.iter().position(|&p| p == (lb, sb)).unwrap_or(0);
            let (m, gw_b) = (s / sb, width / sb);
            let (gh, gw) = (height / s, width / s);
            (0..gh * gw).map(|g| base_nn[b][(g / gw) * m * gw_b + (g % gw) * m]).collect()
        };
        let mut ds = Vec::with_capacity(n_levels);
        for (i, (ni, r2p_idx)) in nei_interp.into_iter().zip(r2p_ds).enumerate() {
            let (nei_idx, interp_idx) = ni.ok_or_else(not_run)?;
            let s = cfg.ds_strides[i];
            ds.push(DsLevel {
                n_points: n_points[i],
                nei_idx,
                interp_idx,
                stride: s,
                r2p_idx: taken(r2p_idx)?,
                p2r_idx: p2r_of(i + 1, s),
            });
        }
        let mut up = Vec::with_capacity(cfg.up_strides.len());
        for (j, r2p_idx) in r2p_up.into_iter().enumerate() {
            let (level, s) = (n_levels - 1 - j, cfg.up_strides[j]);
            up.push(UpLevel {
                level,
                stride: s,
                r2p_idx: taken(r2p_idx)?,
                p2r_idx: p2r_of(level, s),
            });
        }
        Ok(IndexPyramid { k: kk, width, height, n_points, ds, up })
    }
}

/// The search structure of one fusion grid.
#[allow(clippy::large_enum_variant)] // one per fusion stride and pyramid, never in bulk
enum GridIndex<'a> {
    Organized(OrganizedGrid<'a>),
    Binned(ProjectedIndex),
}

/// Scatter window of the pixel → point 1-NN in units of the mean point spacing over
/// the valid pixels (YCB-Video frame, `prep_profile knn pyramid`: 1.0 → 74.5, 1.5 → 70.5,
/// 2.0 → 78.5 CPU-ms per pyramid).
const P2R_WINDOW_FACTOR: f64 = 1.5;

/// `interp`: the nearest of the first `n_sub` points (lowest index among equal
/// distances) of every point of `pts`, read off its self-k-NN row in `nei`
/// (`[pts.len() × k]`, nearest first, ties by index after the point itself): the first
/// entry below `n_sub`, or a lower-index entry below `n_sub` at the same distance. All
/// sub-level points nearer than that entry precede it in the row, and points at its
/// distance cut off at the row's end have higher indices, so this is the exact 1-NN;
/// rows without such an entry are searched in `sub_idx` (the first `n_sub` points).
fn interp_from_nei(
    pts: &[[f32; 3]],
    nei: &[u32],
    k: usize,
    n_sub: usize,
    sub_idx: &ProjectedIndex,
) -> Vec<u32> {
    let row_nn = |q: usize| -> Option<u32> {
        let row = nei.get(q * k..(q + 1) * k)?;
        let j = row.iter().position(|&i| (i as usize) < n_sub)?;
        let d0 = dist2_f64(&pts[row[j] as usize], &pts[q]);
        let mut best = row[j];
        for &i in &row[j + 1..] {
            if dist2_f64(&pts[i as usize], &pts[q]) != d0 {
                break;
            }
            if (i as usize) < n_sub {
                best = best.min(i);
            }
        }
        Some(best)
    };
    (0..pts.len())
        .into_par_iter()
        .with_min_len(512)
        .map(|q| match row_nn(q) {
            Some(i) if k > 0 => i,
            _ => sub_idx.knn(&pts[q], 1).first().copied().unwrap_or(0),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid_knn::knn_brute_force;

    fn k(w: usize, h: usize) -> Intrinsics {
        Intrinsics {
            fx: 100.0,
            fy: 100.0,
            cx: w as f64 / 2.0,
            cy: h as f64 / 2.0,
            width: w,
            height: h,
        }
    }

    /// Back-projected bumpy surface with a hole.
    fn xyz_map(kk: &Intrinsics) -> Vec<[f32; 3]> {
        let (w, h) = (kk.width, kk.height);
        (0..w * h)
            .map(|p| {
                let (u, v) = (p % w, p / w);
                if (10..14).contains(&u) && (5..9).contains(&v) {
                    return [0.0; 3];
                }
                let z = 0.8 + 0.05 * ((u as f64) * 0.3).sin() + if v > 20 { 0.2 } else { 0.0 };
                let q = kk.backproject(u as f64, v as f64, z);
                [q.x as f32, q.y as f32, q.z as f32]
            })
            .collect()
    }

    /// Every `step`-th valid pixel of `map`, at most `n`, in a fixed permuted order.
    fn permuted_cloud(map: &[[f32; 3]], step: usize, n: usize) -> Vec<[f32; 3]> {
        let mut cloud: Vec<[f32; 3]> =
            map.iter().copied().filter(|p| p[2] > 0.0).step_by(step).take(n).collect();
        let n = cloud.len();
        for i in 0..n {
            cloud.swap(i, (i * 7919) % n);
        }
        cloud
    }

    #[test]
    fn shapes_and_brute_force_equality() {
        let (w, h) = (64, 48);
        let kk = k(w, h);
        let map = xyz_map(&kk);
        // 1200 points: every other valid pixel, permuted.
        let cloud = permuted_cloud(&map, 2, 1200);
        let cfg = PyramidConfig::default();
        let p = IndexPyramid::build(&cloud, &map, w, h, &kk, &cfg).unwrap();
        assert_eq!(p.n_points, vec![1200, 300, 75, 18, 4]);
        assert_eq!(p.ds.len(), 4);
        assert_eq!(p.up.len(), 3);
        for (i, d) in p.ds.iter().enumerate() {
            let (ni, ns) = (p.n_points[i], p.n_points[i + 1]);
            let (gh, gw) = p.grid_size(d.stride);
            let grid: Vec<[f32; 3]> =
                (0..gh * gw).map(|g| map[(g / gw) * d.stride * w + (g % gw) * d.stride]).collect();
            assert_eq!(d.nei_idx.len(), ni * 16);
            assert_eq!(p.sub_idx(i).len(), ns * 16);
            assert_eq!(d.interp_idx.len(), ni);
            assert_eq!(d.r2p_idx.len(), ns * 16);
            assert_eq!(d.p2r_idx.len(), gh * gw);
            let lvl = &cloud[..ni];
            let sub = &cloud[..ns];
            for q in 0..ni {
                assert_eq!(
                    &d.nei_idx[q * 16..][..16],
                    knn_brute_force(lvl, &lvl[q], 16, Some(q as u32))
                );
                assert_eq!(d.nei_idx[q * 16], q as u32);
                assert_eq!(d.interp_idx[q..=q], knn_brute_force(sub, &lvl[q], 1, None));
            }
            for q in 0..ns {
                assert_eq!(&d.r2p_idx[q * 16..][..16], knn_brute_force(&grid, &sub[q], 16, None));
            }
            for g in 0..gh * gw {
                assert_eq!(d.p2r_idx[g..=g], knn_brute_force(sub, &grid[g], 1, None));
            }
        }
        for (j, u) in p.up.iter().enumerate() {
            assert_eq!(u.level, 3 - j);
            assert_eq!(u.stride, [4, 2, 2][j]);
            let lvl = &cloud[..p.n_points[u.level]];
            let (gh, gw) = p.grid_size(u.stride);
            let grid: Vec<[f32; 3]> =
                (0..gh * gw).map(|g| map[(g / gw) * u.stride * w + (g % gw) * u.stride]).collect();
            assert_eq!(u.r2p_idx.len(), lvl.len() * 16);
            assert_eq!(u.p2r_idx.len(), gh * gw);
            for (q, row) in u.r2p_idx.chunks(16).enumerate() {
                assert_eq!(row, knn_brute_force(&grid, &lvl[q], 16, None));
            }
            for g in 0..gh * gw {
                assert_eq!(u.p2r_idx[g..=g], knn_brute_force(lvl, &grid[g], 1, None));
            }
        }
    }

    /// Every SIMD level this CPU supports ([`crate::simd`]: the AVX-512 kernels, the
    /// AVX2 and the baseline copies of the row kernels, the sort instead of the
    /// ranked top-k) gives the same pyramid, on a surface with quantised depth (exact
    /// ties) and holes.
    #[test]
    fn every_simd_level_gives_the_same_pyramid() {
        let (w, h) = (160, 120);
        let kk = k(w, h);
        let mut map = xyz_map(&kk);
        for p in &mut map {
            if p[2] > 0.0 {
                let z = (p[2] * 100.0).round() / 100.0;
                *p = [p[0] / p[2] * z, p[1] / p[2] * z, z];
            }
        }
        let cloud = permuted_cloud(&map, 3, 4000);
        let cfg = PyramidConfig::default();
        let build = || IndexPyramid::build(&cloud, &map, w, h, &kk, &cfg).unwrap();
        let reference = build();
        for level in crate::simd::SimdLevel::supported() {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(2)
                .start_handler(move |_| {
                    crate::simd::set_thread_cap(Some(level));
                })
                .build()
                .unwrap();
            let got = pool.install(|| {
                crate::simd::set_thread_cap(Some(level));
                build()
            });
            assert!(got == reference, "level {level}");
        }
    }

    #[test]
    fn too_small_inputs_are_errors() {
        let kk = k(64, 48);
        let map = xyz_map(&kk);
        let cloud: Vec<[f32; 3]> = map.iter().copied().filter(|p| p[2] > 0.0).take(300).collect();
        // 300 → 75 → 18 → 4 < 16 at level 3.
        let e = IndexPyramid::build(&cloud, &map, 64, 48, &kk, &PyramidConfig::default());
        assert!(matches!(e, Err(SampleError::InvalidPyramid(ref m)) if m.contains("level 3")));
        let e = IndexPyramid::build(&cloud, &map[1..], 64, 48, &kk, &PyramidConfig::default());
        assert!(matches!(e, Err(SampleError::DepthDataLength { .. })));
        let cfg = PyramidConfig { sub_ratio: 0, ..PyramidConfig::default() };
        assert!(IndexPyramid::build(&cloud, &map, 64, 48, &kk, &cfg).is_err());
    }
}
