//! Real-time runtime: SCHED_FIFO loop thread, absolute deadlines, latency
//! statistics (design and host checklist: `docs/realtime.md`).
//!
//! - [`sched`]: SCHED_FIFO / affinity for the *current thread*, `mlockall`,
//!   stack pre-fault, permission check, and [`apply_current_thread`] with the
//!   `require_realtime` policy.
//! - [`clock`]: CLOCK_MONOTONIC ns, `clock_nanosleep(TIMER_ABSTIME)`, the
//!   [`Deadline`] grid and its overrun policy (skip, never burst).
//! - [`hist`]: allocation-free log-linear [`Histogram`] with percentiles.
//! - [`stats`]: [`LoopStats`] and the seqlock [`StatsCell`] to hand snapshots
//!   to non-RT threads without locks.
//! - [`runner`]: [`spawn`] the `proxgrip-rt` thread calling
//!   `FnMut(TickInfo) -> LoopControl` every period.
//! - [`alloc_count`]: a counting global allocator for zero-allocation tests.
//!
//! ```no_run
//! use proxgrip::rt::{self, LoopControl, RtConfig};
//! let cfg = RtConfig { priority: 80, cpu: Some(1), ..RtConfig::default() };
//! let handle = rt::spawn(&cfg, |t| {
//!     // read sensors, step the controller, queue CAN frames …
//!     if t.tick == 9_999 { LoopControl::Stop } else { LoopControl::Continue }
//! })?;
//! let beat = handle.heartbeat(); // supervisor: WATCHDOG=1 while beat.ticks() advances
//! # let _ = beat;
//! let report = handle.join()?;
//! println!("p99 wake-up latency {} ns", report.stats.latency.summary().p99);
//! # Ok::<(), rt::RtError>(())
//! ```

pub mod alloc_count;
pub mod clock;
pub mod config;
pub mod error;
pub mod hist;
pub mod runner;
pub mod sched;
pub mod stats;

/// Stack of the non-RT service threads (housekeeping, API, live view).
/// `mlockall` (MCL_FUTURE) makes every mapped stack resident, so they are
/// kept small.
pub const SERVICE_STACK: usize = 256 << 10;

pub use clock::{now_ns, sleep_until_ns, Deadline};
pub use config::{RtConfig, RtConfigError};
pub use error::RtError;
pub use hist::{Histogram, Summary};
pub use runner::{
    spawn, spawn_named, spawn_phased, spawn_self_paced, Heartbeat, LoopControl, LoopHandle,
    LoopReport, Stopper, TickInfo,
};
pub use sched::{apply_current_thread, realtime_permission, RtApplied, RtPermission};
pub use stats::{LoopStats, StatsCell};
