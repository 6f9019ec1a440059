//! `prep_min` on mimalloc (the global allocator of the `dkspose` binary).
//!
//! Run: `cargo run --release -p point-sampling --example prep_min_mimalloc [N]`

#![allow(clippy::unwrap_used, clippy::expect_used)] // timing tool on fixed files

mod prep_min_body;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    prep_min_body::run();
}
