//! FFB6D's whole test-time preprocessing of one real 480×640 YCB-Video frame
//! (`../shared/data/ycbv/data/0000/000001-{color,depth}.png`) at paper config: from
//! decoded images to 12,800 points with normalSpeed normals and the full RandLA-Net +
//! fusion index pyramid; plus file reading/decoding separately and the main stages.
//! On the system allocator (glibc malloc on Linux); `ffb6d_prep_mimalloc` runs the
//! whole-frame cases on mimalloc, the allocator of the `dkspose` binary.
//!
//! Run: `cargo bench -p point-sampling --bench ffb6d_prep -- --warm-up-time 1 --measurement-time 5`

#![allow(clippy::unwrap_used, clippy::expect_used)] // benchmark set-up on fixed files

use criterion::{criterion_group, criterion_main, Criterion};

mod prep_common;

fn bench(c: &mut Criterion) {
    prep_common::bench(c, "", true);
}

criterion_group!(benches, bench);
criterion_main!(benches);
