//! Deterministic random streams: one RNG per `(seed, tag, a, b)`, e.g. per scene or
//! per view, independent of threads and resumption.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// SplitMix64 finaliser.
fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// An RNG determined by `(seed, tag, a, b)` only.
pub(super) fn rng_for(seed: u64, tag: u64, a: u64, b: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(mix64(mix64(mix64(seed ^ mix64(tag)) ^ a) ^ b))
}

pub(super) const TAG_LAYOUT: u64 = 1;
pub(super) const TAG_VIEW: u64 = 2;
pub(super) const TAG_DISTRACTOR: u64 = 3;
pub(super) const TAG_BACKGROUND: u64 = 4;
pub(super) const TAG_TABLE: u64 = 5;

pub(super) fn uniform(rng: &mut ChaCha8Rng, (lo, hi): (f64, f64)) -> f64 {
    if hi > lo {
        rng.random_range(lo..hi)
    } else {
        lo
    }
}
