//! Which SIMD copy of this crate's kernels runs.
//!
//! The hot kernels (the AVX-512 candidate, top-k and scatter kernels of the window
//! searches, and the row kernels of the grids and of normalSpeed, compiled for AVX2
//! and AVX-512 as well as the baseline) exist in up to three copies that give the
//! same results bit for bit. The copy that runs is the best the CPU supports
//! ([`SimdLevel::detected`]), capped by
//!
//! * the environment variable `DKSPOSE_SIMD` (`scalar`, `avx2` or `avx512`), read
//!   once, for the whole process — to time or check another CPU class's path;
//! * in this crate's unit tests, a per-thread cap (`set_thread_cap`), with which
//!   the tests run every copy the CPU has side by side (a per-thread read in the
//!   kernels' dispatch costs time, so release builds have only the process-wide cap).
//!
//! A cap above what the CPU has changes nothing. [`active`] is the level in force.

#[cfg(test)]
use std::cell::Cell;
use std::sync::atomic::{AtomicU8, Ordering};

/// The name of the environment variable that caps the SIMD level.
pub const ENV_VAR: &str = "DKSPOSE_SIMD";

/// A class of x86-64 CPU, as far as this crate's kernels care. Ordered: a CPU that
/// supports a level supports every lower one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum SimdLevel {
    /// Baseline x86-64 (SSE2), or any other architecture.
    Scalar = 0,
    /// AVX2 (Haswell, AMD Zen 1–3 and later).
    Avx2 = 1,
    /// AVX-512 F, VL and BW (Skylake-SP, Ice Lake, Sapphire Rapids, AMD Zen 4+).
    Avx512 = 2,
}

impl SimdLevel {
    /// Every level, lowest first.
    pub const ALL: [SimdLevel; 3] = [SimdLevel::Scalar, SimdLevel::Avx2, SimdLevel::Avx512];

    /// `scalar`, `avx2` or `avx512`.
    pub fn name(self) -> &'static str {
        match self {
            SimdLevel::Scalar => "scalar",
            SimdLevel::Avx2 => "avx2",
            SimdLevel::Avx512 => "avx512",
        }
    }

    /// The level named `s` (as [`SimdLevel::name`] writes it, case-insensitive).
    pub fn parse(s: &str) -> Option<SimdLevel> {
        SimdLevel::ALL.into_iter().find(|l| l.name().eq_ignore_ascii_case(s.trim()))
    }

    /// The best level this CPU supports.
    pub fn detected() -> SimdLevel {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx512f") && has!("avx512vl") && has!("avx512bw") {
                return SimdLevel::Avx512;
            }
            if has!("avx2") {
                return SimdLevel::Avx2;
            }
        }
        SimdLevel::Scalar
    }

    /// The levels this CPU can run, lowest first (always includes `Scalar`).
    pub fn supported() -> impl Iterator<Item = SimdLevel> {
        let best = SimdLevel::detected();
        SimdLevel::ALL.into_iter().filter(move |l| *l <= best)
    }

    fn from_u8(v: u8) -> SimdLevel {
        match v {
            0 => SimdLevel::Scalar,
            1 => SimdLevel::Avx2,
            _ => SimdLevel::Avx512,
        }
    }
}

impl std::fmt::Display for SimdLevel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// `DKSPOSE_SIMD` names no level.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{ENV_VAR}={value:?} is not a SIMD level (use scalar, avx2 or avx512)")]
pub struct SimdEnvError {
    /// The variable's value.
    pub value: String,
}

/// The cap `DKSPOSE_SIMD` asks for: `None` when it is unset or empty, an error when
/// it names no level (the kernels then ignore it; binaries should refuse to start).
pub fn env_cap() -> Result<Option<SimdLevel>, SimdEnvError> {
    match std::env::var(ENV_VAR) {
        Ok(v) if v.trim().is_empty() => Ok(None),
        Ok(v) => SimdLevel::parse(&v).map(Some).ok_or(SimdEnvError { value: v }),
        Err(_) => Ok(None),
    }
}

const UNSET: u8 = u8::MAX;

/// The process-wide level: detected, capped by `DKSPOSE_SIMD` (`UNSET` until first
/// asked).
static PROCESS: AtomicU8 = AtomicU8::new(UNSET);

#[cfg(test)]
thread_local! {
    /// This thread's cap (`UNSET`: none).
    static THREAD_CAP: Cell<u8> = const { Cell::new(UNSET) };
}

#[cold]
fn init_process() -> u8 {
    let mut level = SimdLevel::detected();
    if let Ok(Some(cap)) = env_cap() {
        level = level.min(cap);
    }
    PROCESS.store(level as u8, Ordering::Relaxed);
    level as u8
}

/// The level the kernels run at: the CPU's best, capped by `DKSPOSE_SIMD` (and, in
/// this crate's tests, by the thread's cap).
#[inline(always)]
pub fn active() -> SimdLevel {
    let mut p = PROCESS.load(Ordering::Relaxed);
    if p == UNSET {
        p = init_process();
    }
    #[cfg(test)]
    let p = p.min(THREAD_CAP.with(Cell::get));
    SimdLevel::from_u8(p)
}

/// Caps the level on the calling thread (`None`: no cap); returns the previous cap.
/// Work this thread hands to other threads (rayon) is not affected: give a rayon
/// pool's threads the cap in its `start_handler`.
#[cfg(test)]
pub(crate) fn set_thread_cap(cap: Option<SimdLevel>) -> Option<SimdLevel> {
    let new = cap.map_or(UNSET, |l| l as u8);
    let old = THREAD_CAP.with(|c| c.replace(new));
    (old != UNSET).then(|| SimdLevel::from_u8(old))
}

/// Runs `f` once per level this CPU supports, with the calling thread capped at that
/// level, and restores the previous cap. For tests that check every copy.
#[cfg(test)]
pub(crate) fn for_each_supported(mut f: impl FnMut(SimdLevel)) {
    for level in SimdLevel::supported() {
        let old = set_thread_cap(Some(level));
        f(level);
        set_thread_cap(old);
    }
}

/// Defines `$name`, which runs `$body` (an `#[inline(always)]` function with the
/// same signature) compiled for the baseline and for each listed level (highest
/// first), the copy picked by [`active`] on every call: the highest listed level
/// not above it. The copies give the same results as long as the body does (Rust
/// never fuses `a·b + c` into an FMA, and IEEE `+ − × ÷ √` are correctly rounded in
/// every lane).
macro_rules! simd_copies {
    (
        $(#[$m:meta])*
        $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)?
            = $body:ident for [$($level:ident),+];
    ) => {
        $(#[$m])*
        #[allow(unsafe_code)]
        #[inline]
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                let level = $crate::simd::active();
                simd_copies!(@copies level, [$($level),+], $body, ($($arg: $ty),*) $(-> $ret)?);
            }
            $body($($arg),*)
        }
    };
    (@copies $l:ident, [$first:ident $(, $rest:ident)*], $body:ident, $args:tt $(-> $ret:ty)?) => {
        simd_copies!(@copy $l, $first, $body, $args $(-> $ret)?);
        simd_copies!(@copies $l, [$($rest),*], $body, $args $(-> $ret)?);
    };
    (@copies $l:ident, [], $($t:tt)*) => {};
    (@copy $l:ident, Avx2, $body:ident, ($($arg:ident: $ty:ty),*) $(-> $ret:ty)?) => {
        if $l >= $crate::simd::SimdLevel::Avx2 {
            #[target_feature(enable = "avx2")]
            unsafe fn avx2($($arg: $ty),*) $(-> $ret)? { $body($($arg),*) }
            // SAFETY: the CPU has AVX2 (`active` never exceeds the detected level).
            return unsafe { avx2($($arg),*) };
        }
    };
    (@copy $l:ident, Avx512, $body:ident, ($($arg:ident: $ty:ty),*) $(-> $ret:ty)?) => {
        if $l == $crate::simd::SimdLevel::Avx512 {
            #[target_feature(enable = "avx512f,avx512vl,avx512bw")]
            unsafe fn avx512($($arg: $ty),*) $(-> $ret)? { $body($($arg),*) }
            // SAFETY: the CPU has AVX-512 F/VL/BW (`active` never exceeds the
            // detected level).
            return unsafe { avx512($($arg),*) };
        }
    };
}
pub(crate) use simd_copies;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn caps_lower_the_level_and_restore() {
        let best = SimdLevel::detected();
        assert!(active() <= best);
        let old = set_thread_cap(Some(SimdLevel::Scalar));
        assert_eq!(active(), SimdLevel::Scalar);
        set_thread_cap(Some(SimdLevel::Avx512));
        assert!(active() <= best);
        set_thread_cap(old);
        let mut seen = Vec::new();
        for_each_supported(|l| {
            assert_eq!(active(), l);
            seen.push(l);
        });
        assert_eq!(seen.first(), Some(&SimdLevel::Scalar));
        assert_eq!(seen.last(), Some(&best));
    }

    #[test]
    fn names_round_trip() {
        for l in SimdLevel::ALL {
            assert_eq!(SimdLevel::parse(l.name()), Some(l));
            assert_eq!(SimdLevel::parse(&l.name().to_uppercase()), Some(l));
        }
        assert_eq!(SimdLevel::parse("sse9"), None);
    }
}
