//! ffb6d-prep: FFB6D's input pipeline, exact and fast — decoded RGB-D frame → the
//! FFB6D network's point inputs: normalSpeed normals, `choose` sampling, the 9-channel
//! point features and the RandLA-Net index pyramid (k-NN neighbours, sub-sampling and
//! up-sampling indices) with the image↔point fusion indices.
//!
//! - [`prepare_ffb6d`] / [`prepare_ffb6d_from_choose`] → [`Ffb6dInput`];
//! - [`IndexPyramid`]: the pyramid alone, from any point cloud;
//! - [`normal_map_ffb6d`]: normalSpeed's normals of a depth map;
//! - [`simd`]: the kernel level (`DKSPOSE_SIMD=scalar|avx2|avx512` caps it).
//!
//! Invariants: every search is exact — the same neighbour sets as brute force (ties
//! broken by index), checked against [`knn_brute_force`] in the tests at every SIMD
//! level the CPU has; results do not depend on the number of threads. Generic point
//! sampling, normals and farthest point sampling are in `point-sampling`, on which this
//! crate builds. Conventions: metres, OpenCV camera frame, pixel centres at integers,
//! images row-major H×W. No file I/O.
//!
//! # How the searches work
//!
//! - `grid_knn`: points bucketed by image position; the self k-NN rows and the k > 1
//!   rows use one window of cells per query, sized from the previous query and accepted
//!   only when the k-th distance's bound window lies inside it (else a ring search);
//!   many-query 1-NN cases use a tiled search with f32 screening and f64 re-ranking.
//! - `organized`: searches straight on the organised stride-s pixel grids of the fusion
//!   indices — point → k nearest pixels by growing windows (queries walked in 8×8 tiles
//!   carrying the previous window and threshold), pixel → nearest point by scattering
//!   the points — each checked against an exact bound with a fallback to the binned
//!   index. `voxel_knn`: an exact quadtree pixel → point 1-NN.
//! - `kbest`: the one shared exact top-k every search ranks its candidates with
//!   (distance in f64 `total_cmp` order, then ascending index, the query itself first).
//! - `pack`: the AVX-512 kernels (window candidates left-packed within a threshold, the
//!   ranked top-k, the scatter of one window block); other CPUs run the scalar loops,
//!   the sort and the AVX2 or baseline copy of the row update.
//! - `pyramid`: all searches of a frame are the tasks of one `rayon::scope`; grids
//!   build their coordinate planes and scatter certificates before the scope (a thread
//!   waiting on a `OnceLock` sits outside rayon); a grid whose stride is a multiple of a
//!   smaller one's is copied from it.

mod kbest;
mod pack;
mod prep;
mod pyramid;

// The search engine's building blocks, public for the crate's tests, benchmarks and
// profiler; not part of the supported API.
#[doc(hidden)]
pub mod grid_knn;
#[doc(hidden)]
pub mod normalspeed;
#[doc(hidden)]
pub mod organized;
#[doc(hidden)]
pub mod voxel_knn;

pub mod simd;

pub use grid_knn::{knn_brute_force, ProjectedIndex, Projection};
pub use normalspeed::{normal_map_ffb6d, normals_at_ffb6d, NormalSpeedParams};
pub use prep::{
    ffb6d_choose, prepare_ffb6d, prepare_ffb6d_from_choose, Ffb6dConfig, Ffb6dInput,
    FFB6D_MIN_VALID_PIXELS,
};
pub use pyramid::{DsLevel, IndexPyramid, PyramidConfig, UpLevel};
