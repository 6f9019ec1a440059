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
