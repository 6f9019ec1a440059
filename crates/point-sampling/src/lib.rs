//! Depth → point cloud, seeded point sampling, surface normals, farthest point sampling
//! and k-nearest-neighbour search.
//!
//! Conventions (see `dks-geom`): metres, OpenCV camera frame (x right, y down,
//! z forward), pixel centres at integer coordinates (`x = (u − cx)·z/fx`), images
//! row-major H×W with pixel index `v·W + u`. No file I/O.

use std::num::NonZero;

use dks_geom::{DepthMap, Intrinsics, Rgb8};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// Search radius (pixels) of the normals computed by [`sample_points`].
pub const DEFAULT_NORMAL_RADIUS_PX: usize = 2;
/// Largest depth difference (m) to the centre pixel for a neighbour to enter a
/// normal fit in [`sample_points`].
pub const DEFAULT_NORMAL_MAX_DEPTH_JUMP: f32 = 0.02;

/// A sampled point cloud; all four vectors have the same length `n` (one entry per
/// sampled point, in sampling order).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    /// Camera-frame positions (m).
    pub xyz: Vec<[f32; 3]>,
    /// Colour of the source pixel, channels R, G, B in `[0, 1]`.
    pub rgb: Vec<[f32; 3]>,
    /// Unit surface normals in the camera frame, oriented towards the camera
    /// (`n·p < 0`); `[0, 0, 0]` where not estimable.
    pub normals: Vec<[f32; 3]>,
    /// Source pixel index `v·W + u` of each point.
    pub pixel: Vec<u32>,
}

impl PointCloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.xyz.len()
    }

    /// True when the cloud has no points.
    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }
}

/// Errors of the sampling functions.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SampleError {
    /// The depth buffer length is not `width·height`.
    #[error("depth map holds {got} values, expected {width}×{height} = {expected}")]
    DepthDataLength { width: usize, height: usize, expected: usize, got: usize },
    /// The RGB buffer length is not `width·height·3`.
    #[error("rgb image holds {got} bytes, expected {width}×{height}×3 = {expected}")]
    RgbDataLength { width: usize, height: usize, expected: usize, got: usize },
    /// Depth map and RGB image differ in size.
    #[error("depth map is {depth_w}×{depth_h} but rgb image is {rgb_w}×{rgb_h}")]
    RgbSizeMismatch { depth_w: usize, depth_h: usize, rgb_w: usize, rgb_h: usize },
    /// Depth map and intrinsics differ in image size.
    #[error("depth map is {depth_w}×{depth_h} but intrinsics are for {k_w}×{k_h}")]
    IntrinsicsSizeMismatch { depth_w: usize, depth_h: usize, k_w: usize, k_h: usize },
    /// Intrinsics with non-finite values or non-positive focal lengths.
    #[error("intrinsics are not valid (non-finite values or non-positive focal length)")]
    InvalidIntrinsics,
    /// The image has more pixels than a `u32` pixel index can address.
    #[error("image of {0} pixels is too large for u32 pixel indices")]
    ImageTooLarge(usize),
    /// A candidate pixel index lies outside the image.
    #[error("candidate pixel index {index} is outside the image of {n_pixels} pixels")]
    CandidateOutOfRange { index: u32, n_pixels: usize },
    /// No (candidate) pixel has a valid depth.
    #[error("no pixel with valid depth to sample from")]
    NoValidDepth,
    /// `n = 0` points were requested.
    #[error("the number of points to sample must be positive")]
    ZeroPoints,
    /// Fewer valid-depth pixels than FFB6D's minimum (it skips such frames).
    #[error("only {got} pixels have valid depth, at least {min} are needed")]
    TooFewValidPixels { got: usize, min: usize },
    /// The index pyramid cannot be built with this configuration and input.
    #[error("index pyramid: {0}")]
    InvalidPyramid(String),
}

/// Checks that the depth buffer matches its declared size and the intrinsics.
pub fn check_depth(depth: &DepthMap, k: &Intrinsics) -> Result<(), SampleError> {
    let (w, h) = (depth.width, depth.height);
    let expected = w.checked_mul(h).ok_or(SampleError::ImageTooLarge(usize::MAX))?;
    if depth.data.len() != expected {
        return Err(SampleError::DepthDataLength {
            width: w,
            height: h,
            expected,
            got: depth.data.len(),
        });
    }
    if u32::try_from(expected).is_err() {
        return Err(SampleError::ImageTooLarge(expected));
    }
    if !k.is_valid() {
        return Err(SampleError::InvalidIntrinsics);
    }
    if k.width != w || k.height != h {
        return Err(SampleError::IntrinsicsSizeMismatch {
            depth_w: w,
            depth_h: h,
            k_w: k.width,
            k_h: k.height,
        });
    }
    Ok(())
}

/// Checks that the RGB image matches the depth map size and its own buffer length.
pub fn check_rgb(depth: &DepthMap, rgb: &Rgb8) -> Result<(), SampleError> {
    if rgb.width != depth.width || rgb.height != depth.height {
        return Err(SampleError::RgbSizeMismatch {
            depth_w: depth.width,
            depth_h: depth.height,
            rgb_w: rgb.width,
            rgb_h: rgb.height,
        });
    }
    let expected = depth.data.len() * 3;
    if rgb.data.len() != expected {
        return Err(SampleError::RgbDataLength {
            width: rgb.width,
            height: rgb.height,
            expected,
            got: rgb.data.len(),
        });
    }
    Ok(())
}

/// Back-projection of pixel `pix` (index `v·W + u`) with depth `z` (m), in f64.
fn backproject_pixel(k: &Intrinsics, width: usize, pix: usize, z: f32) -> Vector3<f64> {
    let (u, v) = (pix % width, pix / width);
    k.backproject(u as f64, v as f64, z as f64)
}

fn to_f32(p: &Vector3<f64>) -> [f32; 3] {
    [p.x as f32, p.y as f32, p.z as f32]
}

/// Back-projects every pixel of `depth` into the camera frame (m).
///
/// Returns `W·H` points, row-major (index `v·W + u`); pixels whose depth is invalid
/// (0, negative, NaN or infinite) give `[0, 0, 0]`. `k` must describe an image of the
/// depth map's size.
pub fn backproject_depth(depth: &DepthMap, k: &Intrinsics) -> Result<Vec<[f32; 3]>, SampleError> {
    check_depth(depth, k)?;
    let w = depth.width;
    Ok(depth
        .data
        .par_iter()
        .enumerate()
        .map(|(pix, &z)| {
            if DepthMap::is_valid_value(z) {
                to_f32(&backproject_pixel(k, w, pix, z))
            } else {
                [0.0; 3]
            }
        })
        .collect())
}

/// Indices `v·W + u` (ascending) of the pixels with valid depth `0 < z ≤ max_depth`
/// (m, finite). Pass `f32::INFINITY` for no upper limit; a NaN `max_depth` selects
/// nothing. Only the first `W·H` values of `depth.data` are considered.
pub fn valid_pixels(depth: &DepthMap, max_depth: f32) -> Vec<u32> {
    let n = depth.width.saturating_mul(depth.height).min(depth.data.len()).min(u32::MAX as usize);
    // Parallel over rows of pixels; rayon's collect keeps the ascending order.
    depth.data[..n]
        .par_iter()
        .with_min_len(16_384)
        .enumerate()
        .filter(|(_, &z)| DepthMap::is_valid_value(z) && z <= max_depth)
        .map(|(i, _)| i as u32)
        .collect()
}

/// Estimates unit surface normals (camera frame) at the given pixels (indices `v·W + u`)
/// of an organised depth map.
///
/// For each pixel, the neighbours in the `(2·radius_px + 1)²` window around it whose
/// depth is valid and differs from the centre depth by less than `max_depth_jump` (m)
/// are back-projected, and a plane is fitted by least squares (smallest eigenvector of
/// their covariance). The normal is oriented towards the camera (`n·p < 0`, `p` the
/// back-projected centre pixel).
///
/// Returns one normal per entry of `pixels`; the zero vector where it cannot be
/// estimated: invalid centre depth, pixel index outside the image, fewer than 3 usable
/// neighbours, (nearly) collinear neighbours, `radius_px = 0`, or a depth map whose size
/// does not match its buffer or `k`.
pub fn estimate_normals(
    depth: &DepthMap,
    k: &Intrinsics,
    pixels: &[u32],
    radius_px: usize,
    max_depth_jump: f32,
) -> Vec<[f32; 3]> {
    if check_depth(depth, k).is_err() {
        return vec![[0.0; 3]; pixels.len()];
    }
    pixels
        .par_iter()
        .map(|&pix| {
            normal_at(depth, k, pix as usize, radius_px, max_depth_jump).unwrap_or([0.0; 3])
        })
        .collect()
}

/// Plane-fit normal at one pixel; `None` when not estimable. Assumes `check_depth` passed.
fn normal_at(
    depth: &DepthMap,
    k: &Intrinsics,
    pix: usize,
    radius: usize,
    max_jump: f32,
) -> Option<[f32; 3]> {
    let (w, h) = (depth.width, depth.height);
    let z0 = *depth.data.get(pix)?;
    if !DepthMap::is_valid_value(z0) || radius == 0 {
        return None;
    }
    let (u0, v0) = (pix % w, pix / w);
    let (ulo, uhi) = (u0.saturating_sub(radius), (u0 + radius).min(w - 1));
    let (vlo, vhi) = (v0.saturating_sub(radius), (v0 + radius).min(h - 1));
    // Neighbourhood points in f64, relative to the centre point for conditioning.
    let p0 = backproject_pixel(k, w, pix, z0);
    let mut pts: Vec<Vector3<f64>> = Vec::with_capacity((2 * radius + 1).pow(2));
    for v in vlo..=vhi {
        for u in ulo..=uhi {
            let z = depth.data[v * w + u];
            if DepthMap::is_valid_value(z) && (z - z0).abs() < max_jump {
                pts.push(k.backproject(u as f64, v as f64, z as f64) - p0);
            }
        }
    }
    if pts.len() < 3 {
        return None;
    }
    let inv_n = 1.0 / pts.len() as f64;
    let mean: Vector3<f64> = pts.iter().sum::<Vector3<f64>>() * inv_n;
    let mut cov = Matrix3::<f64>::zeros();
    for p in &pts {
        let d = p - mean;
        cov += d * d.transpose();
    }
    cov *= inv_n;
    let eig = SymmetricEigen::new(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let (l0, l1, l2) =
        (eig.eigenvalues[order[0]], eig.eigenvalues[order[1]], eig.eigenvalues[order[2]]);
    // Collinear (or coincident) neighbours: the plane is not determined.
    if l2.is_nan() || l2 <= 0.0 || l1 <= 1e-6 * l2 || !l0.is_finite() {
        return None;
    }
    let mut n: Vector3<f64> = eig.eigenvectors.column(order[0]).into_owned();
    let norm = n.norm();
    if !norm.is_finite() || norm <= 0.0 {
        return None;
    }
    n /= norm;
    if n.dot(&p0) > 0.0 {
        n = -n;
    }
    Some(to_f32(&n))
}

/// Samples `n` points uniformly without replacement from the pixels with valid depth
/// and gathers position (m, camera frame), colour (0–1), normal and pixel index.
///
/// The draw is deterministic per `seed` (ChaCha8). When fewer than `n` pixels are
/// valid, the shuffled list of valid pixels is repeated (wrap padding, as FFB6D).
/// Normals use [`estimate_normals`] with radius [`DEFAULT_NORMAL_RADIUS_PX`] and depth
/// jump [`DEFAULT_NORMAL_MAX_DEPTH_JUMP`].
///
/// Errors: size mismatch between depth, RGB and intrinsics, invalid intrinsics,
/// `n = 0`, no valid depth.
pub fn sample_points(
    depth: &DepthMap,
    rgb: &Rgb8,
    k: &Intrinsics,
    n: usize,
    seed: u64,
) -> Result<PointCloud, SampleError> {
    check_depth(depth, k)?;
    check_rgb(depth, rgb)?;
    let candidates = valid_pixels(depth, f32::INFINITY);
    sample_from_valid(depth, rgb, k, candidates, n, seed)
}

/// As [`sample_points`], but samples from the given pixel indices (`v·W + u`), e.g.
/// the valid pixels inside a region of interest. Candidates without valid depth are
/// dropped first; duplicate candidates are kept (and so weigh more).
///
/// Errors: as [`sample_points`], plus [`SampleError::CandidateOutOfRange`] for an
/// index outside the image, and [`SampleError::NoValidDepth`] when no candidate has
/// valid depth.
pub fn sample_points_in(
    depth: &DepthMap,
    rgb: &Rgb8,
    k: &Intrinsics,
    candidates: &[u32],
    n: usize,
    seed: u64,
) -> Result<PointCloud, SampleError> {
    check_depth(depth, k)?;
    check_rgb(depth, rgb)?;
    let n_pixels = depth.data.len();
    let mut valid = Vec::with_capacity(candidates.len());
    for &c in candidates {
        let z = *depth
            .data
            .get(c as usize)
            .ok_or(SampleError::CandidateOutOfRange { index: c, n_pixels })?;
        if DepthMap::is_valid_value(z) {
            valid.push(c);
        }
    }
    sample_from_valid(depth, rgb, k, valid, n, seed)
}

/// Shared sampling back end; `valid` holds in-range pixels with valid depth.
fn sample_from_valid(
    depth: &DepthMap,
    rgb: &Rgb8,
    k: &Intrinsics,
    mut valid: Vec<u32>,
    n: usize,
    seed: u64,
) -> Result<PointCloud, SampleError> {
    if n == 0 {
        return Err(SampleError::ZeroPoints);
    }
    if valid.is_empty() {
        return Err(SampleError::NoValidDepth);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let chosen: Vec<u32> = if valid.len() >= n {
        let (picked, _) = valid.partial_shuffle(&mut rng, n);
        picked.to_vec()
    } else {
        valid.shuffle(&mut rng);
        valid.iter().cycle().take(n).copied().collect()
    };
    let w = depth.width;
    let xyz = chosen
        .iter()
        .map(|&p| to_f32(&backproject_pixel(k, w, p as usize, depth.data[p as usize])))
        .collect();
    let rgb_f = chosen
        .iter()
        .map(|&p| {
            let i = p as usize * 3;
            [0, 1, 2].map(|c| f32::from(rgb.data[i + c]) / 255.0)
        })
        .collect();
    let normals = estimate_normals(
        depth,
        k,
        &chosen,
        DEFAULT_NORMAL_RADIUS_PX,
        DEFAULT_NORMAL_MAX_DEPTH_JUMP,
    );
    Ok(PointCloud { xyz, rgb: rgb_f, normals, pixel: chosen })
}

/// Farthest point sampling: greedily picks `k` indices of `points` (m), starting at
/// `start` (clamped to the last index), each maximising its distance to those already
/// picked (ties → smallest index). Returns fewer than `k` when `points` has fewer
/// elements, and nothing when either is empty/zero. O(n·k).
pub fn farthest_point_sampling(points: &[[f32; 3]], k: usize, start: usize) -> Vec<usize> {
    let n = points.len();
    if n == 0 || k == 0 {
        return Vec::new();
    }
    let d2 =
        |a: &[f32; 3], b: &[f32; 3]| (0..3).map(|i| (a[i] - b[i]) * (a[i] - b[i])).sum::<f32>();
    let mut picked = Vec::with_capacity(k.min(n));
    picked.push(start.min(n - 1));
    let mut dist = vec![f32::INFINITY; n];
    while picked.len() < k.min(n) {
        let last = points[picked[picked.len() - 1]];
        // Fused pass: update the distance to the picked set and track its argmax.
        let (mut best, mut best_d) = (0usize, f32::NEG_INFINITY);
        for (i, (p, d)) in points.iter().zip(dist.iter_mut()).enumerate() {
            *d = d.min(d2(p, &last));
            if *d > best_d {
                best = i;
                best_d = *d;
            }
        }
        picked.push(best);
    }
    picked
}

/// Brute-force k-NN for one query (fallback when a tree cannot be built).
fn knn_brute(points: &[[f32; 3]], q: &[f32; 3], k: usize) -> Vec<u32> {
    let mut d: Vec<(f32, u32)> = points
        .iter()
        .enumerate()
        .map(|(i, p)| ((0..3).map(|c| (p[c] - q[c]).powi(2)).sum::<f32>(), i as u32))
        .collect();
    d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    d.into_iter().take(k).map(|(_, i)| i).collect()
}

/// Pads (repeating the last entry) or truncates `row` to exactly `k` entries.
fn fit_row(mut row: Vec<u32>, k: usize) -> Vec<u32> {
    let last = row.last().copied().unwrap_or(0);
    row.resize(k, last);
    row
}

/// For each query, the indices of its `k` nearest `points` (squared Euclidean
/// distance, KD-tree), nearest first. Layout: row-major `queries.len() × k`
/// (`out[q·k + j]` = j-th neighbour of query `q`). When there are fewer than `k`
/// points, each row is padded by repeating its last neighbour. Ties between equal
/// distances are broken arbitrarily. Returns an empty vector when `points` is empty,
/// `k = 0`, or `points` has more than `u32::MAX` entries. Parallel over queries (rayon). Points are expected to be finite;
/// a non-finite query gets arbitrary (but in-range) indices.
pub fn knn_indices(points: &[[f32; 3]], queries: &[[f32; 3]], k: usize) -> Vec<u32> {
    let Some(kk) = NonZero::new(k.min(points.len())) else {
        return Vec::new();
    };
    if u32::try_from(points.len()).is_err() {
        return Vec::new();
    }
    let rows: Vec<Vec<u32>> = match ImmutableKdTree::<f32, 3>::new_from_slice(points) {
        Ok(tree) => queries
            .par_iter()
            .map(|q| {
                let res = tree.query(q).nearest_n::<SquaredEuclidean<f32>>(kk).execute();
                let row: Vec<u32> = res.into_iter().map(|r| r.item).collect();
                fit_row(row, k)
            })
            .collect(),
        Err(_) => queries.par_iter().map(|q| fit_row(knn_brute(points, q, kk.get()), k)).collect(),
    };
    rows.into_iter().flatten().collect()
}

/// The `k` nearest neighbours of every point among `points` (itself first, then by
/// increasing distance); row-major `points.len() × k`. See [`knn_indices`].
pub fn knn_self(points: &[[f32; 3]], k: usize) -> Vec<u32> {
    let mut out = knn_indices(points, points, k);
    if k == 0 {
        return out;
    }
    for (i, row) in out.chunks_mut(k).enumerate() {
        let me = i as u32;
        if row[0] == me {
            continue;
        }
        // With duplicates the tree may list an identical point before the query itself.
        match row.iter().position(|&j| j == me) {
            Some(pos) => row[..=pos].rotate_right(1),
            None => {
                row.rotate_right(1);
                row[0] = me;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests;
