//! Minimum, 10th percentile and median wall time of FFB6D's whole preprocessing of
//! the real YCB-Video frame 0000/000001 over `N` runs (default 200), on the system
//! allocator, for A/B comparisons of builds on a shared machine (the minimum is the
//! least disturbed by other load). `prep_min_mimalloc` is the same on mimalloc.
//!
//! Run: `cargo run --release -p point-sampling --example prep_min [N]`

#![allow(clippy::unwrap_used, clippy::expect_used)] // timing tool on fixed files

mod prep_min_body;

fn main() {
    prep_min_body::run();
}
