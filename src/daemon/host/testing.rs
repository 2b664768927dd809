//! A test harness: an [`RtTask`] with the host's ends of its rings in the
//! test's hands, for tests that drive [`RtTask::tick`] themselves. Built
//! for the crate's own tests and with the `testing` feature (the
//! integration tests enable it); not part of the daemon's production surface.

use super::rings::{HostEnds, Refusal, Request, Rings};
use super::task::RtTask;
use crate::can::CanTransport;
use crate::config::Config;
use crate::daemon::core::{Command, CommandError};
use std::sync::atomic::Ordering;

/// A task with in-test ends of its rings: `(task, commands, telemetry)`.
/// For tests that drive [`RtTask::tick`] themselves.
pub fn test_task<T: CanTransport>(cfg: &Config, transport: T) -> (RtTask<T>, TestEnds) {
    // With the CAN frame ring, so tests cover the loop's busiest configuration.
    let (rt, host) = Rings::for_config(cfg, cfg.telemetry.can_ring_capacity).split();
    (RtTask::new(cfg, transport, rt), TestEnds { host, seq: 0 })
}

/// The other ends of a [`test_task`]'s rings.
pub struct TestEnds {
    host: HostEnds,
    seq: u64,
}

impl TestEnds {
    /// Queues a command for the next tick (no deadline).
    pub fn command(&mut self, cmd: Command) {
        self.command_until(cmd, u64::MAX);
    }

    /// Queues a command the loop must take by loop time `deadline_ns`.
    pub fn command_until(&mut self, cmd: Command, deadline_ns: u64) {
        let _ = self.try_command_until(cmd, deadline_ns);
    }

    /// As [`Self::command_until`]; false if the command ring was full (the
    /// last queued command stays the one the loop may execute).
    pub fn try_command_until(&mut self, cmd: Command, deadline_ns: u64) -> bool {
        if self.host.cmd_tx.is_full() {
            return false;
        }
        self.seq += 1;
        self.host.claim.store(self.seq, Ordering::Release);
        self.host
            .cmd_tx
            .push(Request {
                seq: self.seq,
                cmd,
                deadline_ns,
            })
            .is_ok()
    }

    /// Gives up on the last command, as a client whose wait timed out does;
    /// false if the loop had already claimed it.
    pub fn abandon(&mut self) -> bool {
        self.host
            .claim
            .compare_exchange(self.seq, 0, Ordering::AcqRel, Ordering::Acquire)
            .is_ok()
    }

    /// The verdicts of the commands answered so far, in order (`Err(None)`:
    /// expired; `Err(Some(e))`: refused by the core).
    pub fn replies(&mut self) -> Vec<Result<(), Option<CommandError>>> {
        let mut v = Vec::new();
        while let Ok(r) = self.host.reply_rx.pop() {
            v.push(r.result.map_err(|e| match e {
                Refusal::Rejected(c) => Some(c),
                Refusal::Expired => None,
            }));
        }
        v
    }

    /// Asks the loop to stop (an orderly stop: the safe-stop periods follow).
    pub fn request_stop(&self) {
        self.host.stop.store(true, Ordering::Relaxed);
    }

    /// Drains telemetry and snapshots (not the replies); returns the records drained.
    pub fn drain_telemetry(&mut self) -> usize {
        let mut n = 0;
        while self.host.telem_rx.pop().is_ok() {
            n += 1;
        }
        while self.host.snap_rx.pop().is_ok() {}
        n
    }

    /// Drains the rings (telemetry, snapshots, replies); returns the records drained.
    pub fn drain(&mut self) -> usize {
        let mut n = 0;
        while self.host.telem_rx.pop().is_ok() {
            n += 1;
        }
        while self.host.snap_rx.pop().is_ok() {}
        while self.host.reply_rx.pop().is_ok() {}
        n
    }

    /// Drains the CAN frame ring: `(tx, rx)` frames drained.
    pub fn drain_can(&mut self) -> (usize, usize) {
        let mut n = (0, 0);
        while let Some(Ok(f)) = self.host.can_rx.as_mut().map(|r| r.pop()) {
            if f.tx {
                n.0 += 1;
            } else {
                n.1 += 1;
            }
        }
        n
    }

    /// CAN frames the loop could not hand out (ring full).
    pub fn can_dropped(&self) -> u64 {
        self.host.can_dropped.load(Ordering::Relaxed)
    }
}
