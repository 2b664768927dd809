//! The OS side of the daemon: drives the sans-IO [`Core`] from a CAN
//! transport on the SCHED_FIFO loop thread, and everything that must stay
//! out of it.
//!
//! Threads:
//! - `proxgrip-rt` (SCHED_FIFO, [`crate::rt::spawn`]): each period drains at most
//!   [`MAX_RX_PER_TICK`] frames, applies queued commands, ticks the core and
//!   sends its frames ([`task`]). It talks to the rest only through lock-free
//!   SPSC rings (`rings`): commands in, replies / telemetry records /
//!   snapshots out. It never allocates, locks, blocks or logs
//!   (`tests/noalloc/daemon_no_alloc.rs`).
//! - `proxgrip-hk` (normal priority, [`housekeeping`]): drains telemetry into
//!   the CSV file and the MCAP recording / live view ([`crate::telemetry`]),
//!   keeps the latest snapshot for the API, logs state and fault changes
//!   through `tracing`, keeps the e-stop latch file ([`latch`]) in step, and
//!   speaks `sd_notify`.
//! - API client threads submit commands through [`ControlHandle`] ([`client`]).
//!
//! [`Daemon`] ([`daemon`]) starts and stops them.
//!
//! [`Core`]: crate::daemon::Core

pub mod client;
pub mod daemon;
pub mod estop;
pub mod housekeeping;
pub mod latch;
pub(crate) mod rings;
pub mod task;
#[cfg(any(test, feature = "testing"))]
pub mod testing;

/// Stack of the non-RT service threads ([`crate::rt::SERVICE_STACK`]).
pub use crate::rt::SERVICE_STACK;
pub use client::{ControlHandle, SubmitError};
pub use daemon::{Daemon, RuntimeError, Shutdown, StartOptions};
pub use estop::{EStopLine, EStopMark};
pub use housekeeping::{HousekeepingReport, TELEMETRY_HEADER};
pub use latch::{LatchError, LatchFile};
pub use rings::{CycleView, LiveSnapshot};
pub use task::{receive, RtTask, MAX_RX_PER_TICK, MAX_RX_STARTUP, SAFE_STOP_TICKS, SNAPSHOT_EVERY};
#[cfg(any(test, feature = "testing"))]
pub use testing::{test_task, TestEnds};

#[cfg(test)]
mod tests;
