//! The e-stop line: the e-stop path that needs no queue and no lock, shared
//! by the loop, the API threads, the SIGUSR1 handler and housekeeping.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

/// The e-stop path that nothing can block: API threads and the SIGUSR1
/// handler only touch atomics; the loop reads them at the top of every tick,
/// before it reads the bus or the command queue.
#[derive(Debug, Default)]
pub struct EStopLine {
    /// Requests posted (API).
    requested: AtomicU64,
    /// Requests the loop has acted on (the highest `requested` value seen).
    taken: AtomicU64,
    /// E-stops the loop has taken, posted or signalled (each counted after
    /// the record that shows it was published): housekeeping's "nothing
    /// happened meanwhile" ([`EStopMark`]).
    takes: AtomicU64,
    /// The loop took a signalled e-stop and has not acknowledged it yet:
    /// still pending for housekeeping (the signal flag is already cleared).
    acting: AtomicBool,
    /// Set by the signal handler (async-signal-safe: one atomic store).
    signal: Arc<AtomicBool>,
}

/// The e-stops the loop had taken at some instant ([`EStopLine::mark`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EStopMark(pub(super) u64);

impl EStopLine {
    /// Posts an e-stop; returns its sequence number.
    pub fn post(&self) -> u64 {
        self.requested.fetch_add(1, Ordering::AcqRel) + 1
    }

    /// Whether the loop has acted on request `seq`.
    pub fn taken(&self, seq: u64) -> bool {
        self.taken.load(Ordering::Acquire) >= seq
    }

    /// The flag a signal handler sets (`signal_hook::flag::register`).
    pub fn signal_flag(&self) -> Arc<AtomicBool> {
        self.signal.clone()
    }

    /// A line whose signal flag is `signal` (registered before the loop
    /// exists, so a signal during start-up is not lost).
    pub fn with_signal(signal: Arc<AtomicBool>) -> Self {
        Self {
            signal,
            ..Self::default()
        }
    }

    /// Whether a post or a signal waits for the loop.
    pub fn pending(&self) -> bool {
        self.signal.load(Ordering::Acquire)
            || self.acting.load(Ordering::Acquire)
            || self.requested.load(Ordering::Acquire) != self.taken.load(Ordering::Acquire)
    }

    /// The e-stops taken so far. Every record published before them is
    /// visible to whoever reads this (the loop counts a take after its record).
    pub fn mark(&self) -> EStopMark {
        EStopMark(self.takes.load(Ordering::Acquire))
    }

    /// Whether the loop took no e-stop since `mark` and none is pending.
    pub fn quiet_since(&self, mark: EStopMark) -> bool {
        !self.pending() && self.mark() == mark
    }

    /// The loop reads the line: the posts so far, and whether a signal came
    /// (its flag cleared; pending stays visible until [`Self::ack`]).
    pub(super) fn take(&self) -> (u64, bool) {
        let posted = self.requested.load(Ordering::Acquire);
        let signalled = self.signal.load(Ordering::Acquire) && {
            self.acting.store(true, Ordering::Release);
            self.signal.swap(false, Ordering::AcqRel)
        };
        (posted, signalled)
    }

    /// The loop acted on post `seq` (or a signal), its record published.
    pub(super) fn ack(&self, seq: u64) {
        self.taken.store(seq, Ordering::Release);
        self.takes.fetch_add(1, Ordering::AcqRel);
        self.acting.store(false, Ordering::Release);
    }
}
