//! Per-thread time accumulators for the generator's stages (profiling only; read by
//! the `stage_profile` example). Off until [`enable`] is called: then times are this
//! thread's CPU time where Linux's `/proc/thread-self/schedstat` is readable (ns
//! resolution, insensitive to other processes competing for the cores), else wall
//! time. While off, a stamp is one wall-clock read and [`add`] does nothing.

use std::cell::RefCell;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

static ENABLED: AtomicBool = AtomicBool::new(false);

/// Turns the accumulators on (for all threads).
pub fn enable() {
    ENABLED.store(true, Ordering::Relaxed);
}

fn enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

/// A point in time for [`add`]: thread CPU time (s) or a wall-clock instant.
#[derive(Debug, Clone, Copy)]
pub enum Stamp {
    Cpu(f64),
    Wall(Instant),
}

/// This thread's CPU time (s) from `/proc/thread-self/schedstat`.
pub fn thread_cpu_s() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: u64 = s.split_whitespace().next()?.parse().ok()?;
    Some(ns as f64 * 1e-9)
}

/// The current [`Stamp`].
pub fn now() -> Stamp {
    if !enabled() {
        return Stamp::Wall(Instant::now());
    }
    thread_cpu_s().map_or_else(|| Stamp::Wall(Instant::now()), Stamp::Cpu)
}

impl Stamp {
    /// Seconds since this stamp (same clock).
    pub fn elapsed_s(&self) -> f64 {
        match self {
            Stamp::Cpu(t) => thread_cpu_s().map_or(0.0, |n| n - t),
            Stamp::Wall(t) => t.elapsed().as_secs_f64(),
        }
    }
}

/// Stages of one frame, in pipeline order.
pub const STAGES: [&str; 13] = [
    "plane depth",
    "project vertices",
    "raster (main pass)",
    "full masks (truncated)",
    "edge pixels",
    "shading (main)",
    "ss plane depth",
    "ss raster",
    "ss shading",
    "to rgb8/depth",
    "gt masks + info",
    "sensor",
    "ss setup (active, target)",
];

thread_local! {
    static ACC: RefCell<[f64; STAGES.len()]> = const { RefCell::new([0.0; STAGES.len()]) };
}

/// Adds the time since `since` (s) to stage `i`.
#[inline]
pub fn add(i: usize, since: Stamp) {
    if !enabled() {
        return;
    }
    let dt = since.elapsed_s();
    ACC.with(|a| {
        if let Some(x) = a.borrow_mut().get_mut(i) {
            *x += dt;
        }
    });
}

/// This thread's accumulated seconds per stage (in [`STAGES`] order), reset to 0.
pub fn take() -> [f64; STAGES.len()] {
    ACC.with(|a| std::mem::replace(&mut *a.borrow_mut(), [0.0; STAGES.len()]))
}
