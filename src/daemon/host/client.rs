//! The client side of the loop: what API threads and the signal handler
//! hold. [`ControlHandle`] submits commands through the command ring and
//! reads the latest snapshot; the [`EStopLine`] is the e-stop path that
//! needs no queue and no lock.

use super::estop::EStopLine;
use super::latch::LatchFile;
use super::rings::{LiveSnapshot, Refusal, Reply, Request, TAKEN};
use crate::daemon::api::{LatchStatus, Persistence};
use crate::daemon::core::{Command, CommandError, Snapshot};
use crate::rt::stats::StatsCell;
use crate::rt::{self, LoopStats};
use crate::telemetry::LiveCounters;
use rtrb::{Consumer, Producer};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Why a submitted command got no verdict.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum SubmitError {
    /// The core refused it.
    #[error("{0}")]
    Rejected(CommandError),
    /// The loop did not answer in time (overloaded or stopped).
    #[error("the real-time loop did not answer within {0:?}")]
    Timeout(Duration),
    /// The deadline passed before the loop took it; it was not executed.
    #[error("the request expired before the real-time loop took it; not executed")]
    Expired,
    /// The daemon is shutting down.
    #[error("shutting down")]
    ShuttingDown,
}

/// How API threads reach the loop.
pub struct ControlHandle {
    pub(super) link: Mutex<(Producer<Request>, Consumer<Reply>, u64)>,
    pub(super) claim: Arc<AtomicU64>,
    pub(super) latest: Mutex<Option<LiveSnapshot>>,
    pub(super) initial: Snapshot,
    pub(super) applied: rt::RtApplied,
    pub(super) stats: Arc<StatsCell>,
    pub(super) telem_dropped: Arc<AtomicU64>,
    pub(super) can_dropped: Arc<AtomicU64>,
    pub(super) live: Option<Arc<LiveCounters>>,
    pub(super) stopping: Arc<AtomicBool>,
    pub(super) started: Instant,
    pub(super) estop: Arc<EStopLine>,
    pub(super) latch: Option<Arc<LatchFile>>,
    pub(super) period: Duration,
}

impl ControlHandle {
    /// Submits a command and waits for the loop's verdict (effective at the
    /// tick that answers). Serialised: one command in flight at a time (the
    /// e-stop has its own path, [`ControlHandle::estop`]).
    ///
    /// The request carries the deadline `now + timeout`: the loop refuses it
    /// once that has passed ([`SubmitError::Expired`]), so a command the
    /// client was told timed out is never executed later.
    pub fn submit(&self, cmd: Command, timeout: Duration) -> Result<(), SubmitError> {
        if cmd == Command::EStop {
            // The loop's verdict only; persistence: `estop`, `latch_status`.
            return self.estop(timeout).map(|_| ());
        }
        if self.stopping.load(Ordering::Relaxed) {
            return Err(SubmitError::ShuttingDown);
        }
        let t0 = Instant::now();
        let deadline_ns = rt::clock::now_ns().saturating_add(timeout.as_nanos() as u64);
        let mut g = self.link.lock().unwrap_or_else(|p| p.into_inner());
        let (tx, rx, seq) = &mut *g;
        *seq = (*seq + 1) & !TAKEN;
        let want = *seq;
        self.claim.store(want, Ordering::Release);
        if tx
            .push(Request {
                seq: want,
                cmd,
                deadline_ns,
            })
            .is_err()
        {
            self.claim.store(0, Ordering::Release);
            return Err(SubmitError::Timeout(timeout));
        }
        let verdict = |r: Reply| {
            r.result.map_err(|e| match e {
                Refusal::Rejected(c) => SubmitError::Rejected(c),
                Refusal::Expired => SubmitError::Expired,
            })
        };
        // Past the deadline the loop refuses the request and says so within a
        // tick; wait that long too, so the verdict is known when it can be.
        let wait = timeout + 3 * self.period;
        let mut abandoned = false;
        loop {
            while let Ok(r) = rx.pop() {
                if r.seq == want {
                    return verdict(r);
                }
                // A reply to an earlier request that was abandoned: drop it.
            }
            if !abandoned && t0.elapsed() > wait {
                // Give up, unless the loop has claimed it this very moment:
                // then it runs now and its reply follows within the tick.
                if self
                    .claim
                    .compare_exchange(want, 0, Ordering::AcqRel, Ordering::Acquire)
                    .is_ok()
                {
                    return Err(SubmitError::Timeout(timeout));
                }
                abandoned = true;
            }
            if abandoned && t0.elapsed() > wait + Duration::from_secs(1) {
                // Claimed but no reply: the loop stalled inside the tick.
                return Err(SubmitError::Timeout(timeout));
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }

    /// Emergency stop: posted on the [`EStopLine`] (no queue, no lock), then
    /// waits up to `timeout` for the loop to confirm it acted. A timeout
    /// leaves the request posted: the loop acts on it when it next runs.
    /// Returns whether the latch file has it.
    pub fn estop(&self, timeout: Duration) -> Result<Persistence, SubmitError> {
        // Persisted before the answer: an acknowledged e-stop survives a hung
        // loop (watchdog restart) or a crash right after.
        let (seq, persisted) = self.post_estop();
        let t0 = Instant::now();
        while !self.estop.taken(seq) {
            if t0.elapsed() > timeout {
                return Err(SubmitError::Timeout(timeout));
            }
            std::thread::sleep(Duration::from_micros(50));
        }
        Ok(persisted)
    }

    /// Posts an e-stop, then persists it; returns its sequence number and
    /// whether the latch file has it, without waiting for the loop (which
    /// takes it at its next tick). The post comes first: a slow or failing
    /// disk never delays the e-stop itself.
    pub fn post_estop(&self) -> (u64, Persistence) {
        let seq = self.estop.post();
        let persisted = match &self.latch {
            None => Persistence::NotConfigured,
            Some(l) => match l.ensure("requested through the API") {
                Ok(()) => Persistence::Persisted,
                Err(e) => Persistence::Failed(e.to_string()),
            },
        };
        (seq, persisted)
    }

    /// The e-stop latch file, if one is configured.
    pub fn latch_status(&self) -> Option<LatchStatus> {
        self.latch.as_ref().map(|l| l.status())
    }

    /// The e-stop line (for a signal handler: [`EStopLine::signal_flag`]).
    pub fn estop_line(&self) -> Arc<EStopLine> {
        self.estop.clone()
    }

    /// The latest snapshot (at most ~10 ms old), once the loop has published one.
    pub fn snapshot(&self) -> Option<LiveSnapshot> {
        *self.latest.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Loop timing statistics.
    pub fn loop_stats(&self) -> LoopStats {
        self.stats.read()
    }

    /// Telemetry records dropped because the writer fell behind.
    pub fn telemetry_dropped(&self) -> u64 {
        self.telem_dropped.load(Ordering::Relaxed)
    }

    /// Time since start.
    pub fn uptime(&self) -> Duration {
        self.started.elapsed()
    }

    /// Loop timing, frame and error counters as JSON (the API's `stats`).
    pub fn stats_json(&self) -> serde_json::Value {
        let s = self.loop_stats();
        let hist = |h: &rt::Histogram| {
            let m = h.summary();
            let us = |v: u64| v as f64 / 1e3;
            serde_json::json!({
                "count": m.count, "min_us": us(m.min), "mean_us": us(m.mean), "p50_us": us(m.p50),
                "p99_us": us(m.p99), "p999_us": us(m.p999), "max_us": us(m.max), "overflow": m.overflow,
            })
        };
        let live = self.snapshot();
        let t = live.map(|l| l.transport).unwrap_or_default();
        serde_json::json!({
            "uptime_s": self.uptime().as_secs_f64(),
            "loop": {
                "ticks": s.ticks, "overruns": s.overruns, "skipped_periods": s.skipped_periods,
                "wakeup_latency": hist(&s.latency), "tick_compute": hist(&s.compute),
                "fifo_priority": self.applied.fifo_priority, "cpu": self.applied.cpu,
                "memory_locked": self.applied.memory_locked,
                "cpu_dma_latency_us": self.applied.cpu_dma_latency_us,
            },
            "transport": {
                "tx": t.tx, "rx": t.rx, "tx_dropped_backpressure": t.tx_dropped_backpressure,
                "tx_dropped_bus_off": t.tx_dropped_bus_off, "error_frames": t.error_frames,
                "rx_overflow": t.rx_overflow, "rx_errors": live.map_or(0, |l| l.rx_errors),
            },
            "cycle": live.map(|l| {
                let c = l.cycle;
                let us = |v: u64| v as f64 / 1e3;
                serde_json::json!({
                    "mode": c.mode, "cycles": c.cycles, "complete": c.complete,
                    "incomplete": c.incomplete, "missed": c.missed,
                    "inputs_after_sync_p50_us": us(c.inputs_after_sync_ns[0]),
                    "inputs_after_sync_p99_us": us(c.inputs_after_sync_ns[1]),
                    "inputs_after_sync_max_us": us(c.inputs_after_sync_ns[2]),
                })
            }),
            "telemetry_dropped": self.telemetry_dropped(),
            "can_frames_dropped": self.can_dropped.load(Ordering::Relaxed),
            "live": self.live.as_ref().map(|l| {
                let n = |a: &AtomicU64| a.load(Ordering::Relaxed);
                serde_json::json!({"clients": n(&l.clients), "connected": n(&l.connected),
                    "slow_dropped": n(&l.slow_dropped), "refused": n(&l.refused),
                    "sent": n(&l.sent), "queue_full": n(&l.queue_full)})
            }),
        })
    }
}

impl From<SubmitError> for crate::daemon::api::BackendError {
    fn from(e: SubmitError) -> Self {
        use crate::daemon::api::BackendError;
        match e {
            SubmitError::Rejected(c) => BackendError::Rejected(c),
            SubmitError::Timeout(_) => BackendError::Timeout,
            SubmitError::Expired => BackendError::Expired,
            SubmitError::ShuttingDown => BackendError::ShuttingDown,
        }
    }
}

impl crate::daemon::api::Backend for ControlHandle {
    fn command(
        &self,
        cmd: Command,
        timeout: Duration,
    ) -> Result<(), crate::daemon::api::BackendError> {
        // The request carries `now + timeout` into the loop, which refuses
        // it past that (`submit`).
        Ok(self.submit(cmd, timeout)?)
    }

    fn estop(&self) -> Result<Persistence, crate::daemon::api::BackendError> {
        // Runs on the e-stop socket's only thread: answers once the e-stop is
        // posted on the lock-free line and persisted; the loop acts on it at
        // its next tick (seen on the bus, not waited for here, so a stalled
        // loop cannot delay the answer or the next client).
        // Not refused while shutting down: the stop is zero torque anyway.
        Ok(self.post_estop().1)
    }

    fn latch_status(&self) -> Option<LatchStatus> {
        ControlHandle::latch_status(self)
    }

    fn snapshot(&self) -> Snapshot {
        ControlHandle::snapshot(self).map_or(self.initial, |l| l.core)
    }

    fn stats(&self) -> serde_json::Value {
        self.stats_json()
    }
}
