//! The lock-free SPSC rings (`rtrb`) between the loop thread and the rest,
//! created and split in one place: [`Rings::split`] hands the loop its
//! [`RtEnds`] and the host threads their [`HostEnds`].

use super::estop::EStopLine;
use crate::can::TransportStats;
use crate::config::Config;
use crate::daemon::core::Snapshot;
use crate::daemon::core::{Command, CommandError, Record};
use crate::daemon::cycle::{CycleCounters, CycleMode};
use crate::drive::DriveEvent;
use crate::telemetry::CanLog;
use rtrb::{Consumer, Producer, RingBuffer};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

/// Commands (and their replies) in flight at most.
const COMMAND_RING: usize = 16;
/// Snapshots waiting for housekeeping at most.
const SNAPSHOT_RING: usize = 64;
/// Drive backend events (start-up steps, faults, EMCYs) on their way to the
/// housekeeping thread's log.
const DRIVE_EVENT_RING: usize = 256;

#[derive(Debug, Clone, Copy)]
pub(crate) struct Request {
    pub(crate) seq: u64,
    pub(crate) cmd: Command,
    /// Loop time (CLOCK_MONOTONIC) after which the loop refuses it.
    pub(crate) deadline_ns: u64,
}

/// Marks a request the loop has claimed in the shared `claim` word.
pub(crate) const TAKEN: u64 = 1 << 63;

/// Why the loop did not execute a request.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Refusal {
    Rejected(CommandError),
    Expired,
}

#[derive(Debug, Clone, Copy)]
pub(crate) struct Reply {
    pub(crate) seq: u64,
    pub(crate) result: Result<(), Refusal>,
}

/// The sizes of the rings and what is shared between their ends.
pub(crate) struct Rings {
    /// Telemetry records.
    pub(crate) telemetry: usize,
    /// Raw CAN frames for the MCAP recording / live view (0: none).
    pub(crate) can_frames: usize,
    /// Drive events go to housekeeping (false: they stay queued in the core
    /// for whoever drives it, [`crate::daemon::Core::pop_drive_event`]).
    pub(crate) drive_events: bool,
    /// The e-stop line both ends share.
    pub(crate) estop: Arc<EStopLine>,
}

/// The loop's ends of the rings.
pub(crate) struct RtEnds {
    pub(crate) cmd_rx: Consumer<Request>,
    pub(crate) reply_tx: Producer<Reply>,
    pub(crate) telem_tx: Producer<Record>,
    pub(crate) snap_tx: Producer<LiveSnapshot>,
    pub(crate) telem_dropped: Arc<AtomicU64>,
    /// Raw CAN frames (`None`: not wanted).
    pub(crate) can_tx: Option<Producer<CanLog>>,
    pub(crate) can_dropped: Arc<AtomicU64>,
    /// Drive backend events for the housekeeping log (`None`: left in the core).
    pub(crate) drive_events_tx: Option<Producer<(usize, DriveEvent)>>,
    pub(crate) drive_events_dropped: Arc<AtomicU64>,
    /// The one request in flight: its `seq` while the client waits, `seq |
    /// TAKEN` once the loop claimed it, 0 after the client gave up.
    pub(crate) claim: Arc<AtomicU64>,
    /// An orderly stop was asked for.
    pub(crate) stop: Arc<AtomicBool>,
    pub(crate) estop: Arc<EStopLine>,
}

/// The host threads' ends of the rings.
pub(crate) struct HostEnds {
    pub(crate) cmd_tx: Producer<Request>,
    pub(crate) reply_rx: Consumer<Reply>,
    pub(crate) telem_rx: Consumer<Record>,
    pub(crate) snap_rx: Consumer<LiveSnapshot>,
    pub(crate) telem_dropped: Arc<AtomicU64>,
    pub(crate) can_rx: Option<Consumer<CanLog>>,
    pub(crate) can_dropped: Arc<AtomicU64>,
    pub(crate) drive_events_rx: Option<Consumer<(usize, DriveEvent)>>,
    pub(crate) drive_events_dropped: Arc<AtomicU64>,
    pub(crate) claim: Arc<AtomicU64>,
    pub(crate) stop: Arc<AtomicBool>,
    pub(crate) estop: Arc<EStopLine>,
}

impl Rings {
    /// The daemon's rings for `cfg`, with a CAN frame ring of `can_frames`
    /// frames unless 0.
    pub(crate) fn for_config(cfg: &Config, can_frames: usize) -> Self {
        Self {
            telemetry: cfg.telemetry.ring_capacity,
            can_frames,
            drive_events: true,
            estop: Arc::new(EStopLine::default()),
        }
    }

    /// Creates the rings and hands out both ends.
    pub(crate) fn split(self) -> (RtEnds, HostEnds) {
        let (cmd_tx, cmd_rx) = RingBuffer::new(COMMAND_RING);
        let (reply_tx, reply_rx) = RingBuffer::new(COMMAND_RING);
        let (telem_tx, telem_rx) = RingBuffer::new(self.telemetry);
        let (snap_tx, snap_rx) = RingBuffer::new(SNAPSHOT_RING);
        let (can_tx, can_rx) = match self.can_frames {
            0 => (None, None),
            n => {
                let (t, r) = RingBuffer::new(n);
                (Some(t), Some(r))
            }
        };
        let (drive_events_tx, drive_events_rx) = if self.drive_events {
            let (t, r) = RingBuffer::new(DRIVE_EVENT_RING);
            (Some(t), Some(r))
        } else {
            (None, None)
        };
        let telem_dropped = Arc::new(AtomicU64::new(0));
        let can_dropped = Arc::new(AtomicU64::new(0));
        let drive_events_dropped = Arc::new(AtomicU64::new(0));
        let claim = Arc::new(AtomicU64::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        (
            RtEnds {
                cmd_rx,
                reply_tx,
                telem_tx,
                snap_tx,
                telem_dropped: telem_dropped.clone(),
                can_tx,
                can_dropped: can_dropped.clone(),
                drive_events_tx,
                drive_events_dropped: drive_events_dropped.clone(),
                claim: claim.clone(),
                stop: stop.clone(),
                estop: self.estop.clone(),
            },
            HostEnds {
                cmd_tx,
                reply_rx,
                telem_rx,
                snap_rx,
                telem_dropped,
                can_rx,
                can_dropped,
                drive_events_rx,
                drive_events_dropped,
                claim,
                stop,
                estop: self.estop,
            },
        )
    }
}

impl RtEnds {
    /// Hands a frame to the CAN frame ring: push or count the drop, never wait.
    #[inline]
    pub(crate) fn log_can(&mut self, frame: crate::can::Frame, tx: bool, tick_ns: u64) {
        if let Some(ring) = &mut self.can_tx {
            if ring.push(CanLog { frame, tx, tick_ns }).is_err() {
                self.can_dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Publishes a tick's record: push or count the drop, never wait.
    #[inline]
    pub(crate) fn publish(&mut self, rec: Record) {
        if self.telem_tx.push(rec).is_err() {
            self.telem_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// What the loop publishes besides the core's snapshot.
#[derive(Debug, Clone, Copy)]
pub struct LiveSnapshot {
    /// The core.
    pub core: Snapshot,
    /// Transport counters.
    pub transport: TransportStats,
    /// Receive errors of the transport (other than "nothing waiting").
    pub rx_errors: u64,
    /// The control cycle (SYNC mode; zero when free-running).
    pub cycle: CycleView,
}

/// The cycle's counters as the API reports them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CycleView {
    /// `"sync"` or `"free"`.
    pub mode: CycleMode,
    /// SYNCs sent.
    pub cycles: u64,
    /// Cycles with all four inputs in before the deadline.
    pub complete: u64,
    /// Cycles that ticked at the deadline with an input missing.
    pub incomplete: u64,
    /// Cycles missed per input (sensor 0, sensor 1, drive 0, drive 1).
    pub missed: [u64; 4],
    /// SYNC → all inputs in: p50, p99, max [ns] (complete cycles).
    pub inputs_after_sync_ns: [u64; 3],
}

impl CycleView {
    pub(super) fn of(mode: CycleMode, c: &CycleCounters) -> Self {
        let h = c.inputs_after_sync.summary();
        Self {
            mode,
            cycles: c.cycles,
            complete: c.complete,
            incomplete: c.incomplete,
            missed: c.missed,
            inputs_after_sync_ns: [h.p50, h.p99, h.max],
        }
    }
}
