//! Opt-in wall-clock profiler for the FFB6D network and trainer, plus the CPU
//! thread-pool setting that matters on small machines.
//!
//! [`enable`] turns the named scopes on (off by default: one relaxed atomic load per
//! scope); [`take`] returns and clears the totals. Scopes nest (a module's time
//! includes its ops'), so the table is read per level: trainer phases (`step.*`), forward
//! stages (`fwd.*`) and the custom ops' forward / backward (`op.*`). Times are in
//! milliseconds of wall clock on the calling thread.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::Instant;

static ON: AtomicBool = AtomicBool::new(false);
static TOTALS: Mutex<BTreeMap<&'static str, (f64, u64)>> = Mutex::new(BTreeMap::new());

/// Turns the profiler on or off (process-wide).
pub fn enable(on: bool) {
    ON.store(on, Ordering::Relaxed);
}

/// `(scope, total ms, calls)` since the last call, sorted by name; clears the totals.
pub fn take() -> Vec<(String, f64, u64)> {
    let mut g = match TOTALS.lock() {
        Ok(g) => g,
        Err(p) => p.into_inner(),
    };
    let out = g.iter().map(|(k, &(ms, n))| (k.to_string(), ms, n)).collect();
    g.clear();
    out
}

/// Times the rest of the enclosing block under `name` when profiling is on.
pub(crate) struct Scope {
    name: &'static str,
    t0: Option<Instant>,
}

impl Drop for Scope {
    fn drop(&mut self) {
        if let Some(t0) = self.t0 {
            let ms = t0.elapsed().as_secs_f64() * 1e3;
            let mut g = match TOTALS.lock() {
                Ok(g) => g,
                Err(p) => p.into_inner(),
            };
            let e = g.entry(self.name).or_insert((0.0, 0));
            e.0 += ms;
            e.1 += 1;
        }
    }
}

/// Starts a scope (see [`Scope`]).
pub(crate) fn scope(name: &'static str) -> Scope {
    Scope { name, t0: ON.load(Ordering::Relaxed).then(Instant::now) }
}

/// Makes candle run its element-wise ops on the calling thread instead of its
/// spinning barrier pool, unless `CANDLE_NUM_THREADS` is already set. Call it at the
/// start of `main`, before any tensor op and before other threads exist (it sets an
/// environment variable).
///
/// Why: candle 0.11 splits element-wise ops of ≥ 64 Ki elements over a private
/// barrier pool whose waiter busy-spins (no parking) while its worker spins 25,000
/// iterations between ops; on a 2-core machine this competes with the rayon pool
/// that runs the GEMMs and the custom ops, and under load the spinning thread waits
/// for a descheduled worker. Measured on the tiny preset (B = 2, 120×160, load ≈ 6.5):
/// train step 8160 ms with the pool vs 2548 ms without (`examples/net_profile.rs step`).
/// GEMMs and the custom ops keep their rayon parallelism.
pub fn prefer_inline_elementwise() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scopes_accumulate_only_when_enabled() {
        // one test owns the global state in this binary
        let _ = take();
        {
            let _s = scope("test.off");
        }
        enable(true);
        for _ in 0..3 {
            let _s = scope("test.on");
        }
        enable(false);
        let t = take();
        assert!(t.iter().all(|(n, _, _)| n != "test.off"), "{t:?}");
        let on = t.iter().find(|(n, _, _)| n == "test.on").expect("scope recorded");
        assert_eq!(on.2, 3);
    }
}
