//! The whole-frame cases of `ffb6d_prep` on mimalloc, the global allocator of the
//! `dkspose` binary. With glibc's malloc, the two-thread preprocessing spends about a
//! fifth of its time re-faulting pages that the rayon workers' arenas hand back to
//! the kernel between frames (`prep_min` against `prep_min_mimalloc`, docs/results.md).
//!
//! Run: `cargo bench -p point-sampling --bench ffb6d_prep_mimalloc -- --warm-up-time 1 --measurement-time 5`

#![allow(clippy::unwrap_used, clippy::expect_used)] // benchmark set-up on fixed files

use criterion::{criterion_group, criterion_main, Criterion};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

mod prep_common;

fn bench(c: &mut Criterion) {
    prep_common::bench(c, "_mimalloc", false);
}

criterion_group!(benches, bench);
criterion_main!(benches);
