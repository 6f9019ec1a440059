//! Exact pixel ↔ point searches that use the organisation of FFB6D's fusion grids.
//!
//! A stride-`s` grid is the back-projected depth sampled at `[::s, ::s]`: grid pixel
//! `(i, j)` (row-major index `i·gw + j`) holds the camera-frame xyz (m) of full-res
//! pixel `(u, v) = (s·j, s·i)`, or `[0, 0, 0]` where depth is missing. Re-projecting
//! its xyz (`u = fx·X/Z + cx`) lands within a tiny, measured distance (`dev`, pixels)
//! of the nominal `(s·j, s·i)`, so the grid itself is a projection bin with one pixel
//! per cell and needs no index:
//!
//! * [`OrganizedGrid::knn_rows`] (FFB6D's `r2p`: the k nearest grid pixels of each
//!   point) visits the grid pixels whose nominal position lies in a window around the
//!   query's projection, the queries taken in 8 × 8-pixel tiles so that each one's
//!   window and distance threshold come from its predecessor (YCB-Video frame,
//!   `prep_profile stages`, load ~3: 3,200 × 16-NN at stride 2: 8.0 → 5.5 CPU-ms, at
//!   stride 4: 7.0 → 5.0);
//! * [`OrganizedGrid::nn_of_points`] (FFB6D's `p2r`: the nearest point of each grid
//!   pixel) scatters every point to the grid pixels within a window around its
//!   projection and keeps, per pixel, the nearest.
//!
//! Both are exact with the bound of [`crate::grid_knn`]: a point `c` with
//! `|c − q| ≤ r < Z_q` projects within `B_u = fx·r·√(X_q² + Z_q²) / ((Z_q − r)·Z_q)`
//! of `q`'s projection in `u` (and `B_v` with `fy`, `Y_q` in `v`). A result is
//! accepted only when that window, widened by `dev` and a margin, lies inside the
//! searched window; every other query is answered by the general
//! [`ProjectedIndex`] (exact). Semantics are those of [`crate::grid_knn`]: squared
//! distances in f64 from the f32 coordinates, `(dx² + dy²) + dz²`, nearest first,
//! equal distances by ascending index; zero-xyz hole pixels and points are ordinary
//! candidates (all at the same distance `|q|²` from a query `q`).
//!
//! [`ProjectedIndex`]: crate::grid_knn::ProjectedIndex

mod grid;
mod kernels;
mod knn;
mod scatter;

#[cfg(test)]
mod tests;

pub use grid::OrganizedGrid;
// The scatter's row kernel, for the tests of `crate::pack` (its only user outside).
#[cfg(test)]
pub(crate) use kernels::scatter_row;
