//! The real-time runtime: drives the sans-IO [`Core`] from a CAN transport on
//! the SCHED_FIFO loop thread, and everything that must stay out of it.
//!
//! Threads:
//! - `proxgrip-rt` (SCHED_FIFO, [`crate::rt::spawn`]): each period drains at most
//!   [`MAX_RX_PER_TICK`] frames, applies queued commands, ticks the core and
//!   sends its frames. It talks to the rest only through lock-free SPSC rings
//!   (`rtrb`): commands in, replies / telemetry records / snapshots out. It
//!   never allocates, locks, blocks or logs (`tests/daemon_no_alloc.rs`).
//! - `proxgrip-hk` (normal priority): drains telemetry into the CSV file and
//!   the MCAP recording / live view ([`crate::telemetry`]), keeps
//!   the latest snapshot for the API, logs state and fault changes through
//!   `tracing`, and speaks `sd_notify` (READY, STATUS, WATCHDOG only while the
//!   loop advances).
//! - API client threads submit commands through [`ControlHandle`].

use super::api::{LatchStatus, Persistence};
use super::core::{state_name, Command, CommandError, Core, Record, Snapshot};
use super::cycle::{Cycle, CycleCounters, CycleMode};
use super::fault::{FaultCode, FaultSet};
use crate::can::{CanTransport, Rx, TransportStats};
use crate::config::{Config, ConfigError};
use crate::drive::DriveEvent;
use crate::rt::stats::StatsCell;
use crate::rt::{self, LoopControl, LoopHandle, LoopStats, RtError};
use crate::telemetry::{CanLog, LiveCounters, Telemetry, TelemetryError, TelemetryReport};
use rtrb::{Consumer, Producer, RingBuffer};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Reads per tick at most (data and error frames alike), so a flooded bus
/// or an error storm cannot starve the loop.
pub const MAX_RX_PER_TICK: usize = 64;
/// Periods of zero-torque commands sent on an orderly stop before the loop ends.
pub const SAFE_STOP_TICKS: u32 = 3;
/// Frames read per tick until the core is ready: the backlog queued between
/// opening the socket and the first tick is drained at once, so the streams'
/// newest frames (not stale ones) decide readiness and timeouts.
pub const MAX_RX_STARTUP: usize = 4096;
/// Snapshots are published every this many ticks (100 Hz at 1 kHz).
pub const SNAPSHOT_EVERY: u64 = 10;
const COMMAND_RING: usize = 16;
/// Stack of the non-RT service threads (housekeeping, API). `mlockall`
/// (MCL_FUTURE) makes every mapped stack resident, so they are kept small.
pub const SERVICE_STACK: usize = 256 << 10;
const SNAPSHOT_RING: usize = 64;
/// Drive backend events (start-up steps, faults, EMCYs) on their way to the
/// housekeeping thread's log.
const DRIVE_EVENT_RING: usize = 256;
/// Drive events moved from the core to the ring per tick at most.
const DRIVE_EVENTS_PER_TICK: usize = 16;

/// Why the daemon could not start.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// The real-time loop could not be set up.
    #[error("real-time loop: {0}")]
    Rt(#[from] RtError),
    /// The telemetry file could not be created.
    #[error("cannot create telemetry file {path}: {source}")]
    Telemetry {
        /// File.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// A thread could not be spawned. If the loop already ran, it was
    /// stopped as in an orderly exit (zero torque, drives disabled) first.
    #[error("cannot spawn thread {thread}: {source}")]
    Spawn {
        /// The thread's name.
        thread: &'static str,
        /// OS error.
        source: std::io::Error,
    },
    /// The MCAP recording or the live view could not start.
    #[error("telemetry: {0}")]
    Sink(#[from] TelemetryError),
    /// The configuration does not validate ([`Config::validate`]): nothing
    /// was started.
    #[error("invalid configuration: {0}")]
    Config(#[from] ConfigError),
    /// The e-stop latch file cannot be created, so no e-stop would survive
    /// a restart; nothing was started (`safety.require_latch_file`).
    #[error("{0}; an e-stop would not survive a restart (set safety.require_latch_file = false to start anyway)")]
    Latch(#[source] LatchError),
}

/// Why the e-stop latch file could not be written or prepared.
#[derive(Debug, thiserror::Error)]
pub enum LatchError {
    /// Its directory is missing and could not be created.
    #[error("cannot create the directory {dir} of the e-stop latch file {path}: {source}")]
    CreateDir {
        /// The latch file.
        path: PathBuf,
        /// Its directory.
        dir: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// The file could not be written and synced.
    #[error("cannot write the e-stop latch file {path}: {source}")]
    Write {
        /// The latch file.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// At start, a probe file beside it could not be written and synced
    /// (read-only or full file system).
    #[error("cannot write a file beside the e-stop latch file {path} ({probe}): {source}")]
    Probe {
        /// The latch file.
        path: PathBuf,
        /// The probe written (removed again).
        probe: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
}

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

#[derive(Debug, Clone, Copy)]
struct Request {
    seq: u64,
    cmd: Command,
    /// Loop time (CLOCK_MONOTONIC) after which the loop refuses it.
    deadline_ns: u64,
}

/// Marks a request the loop has claimed in [`RtTask`]'s `claim` word.
const TAKEN: u64 = 1 << 63;

/// Why the loop did not execute a request.
#[derive(Debug, Clone, Copy)]
enum Refusal {
    Rejected(CommandError),
    Expired,
}

#[derive(Debug, Clone, Copy)]
struct Reply {
    seq: u64,
    result: Result<(), Refusal>,
}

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
pub struct EStopMark(u64);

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

    /// The loop acted on post `seq` (or a signal), its record published.
    fn ack(&self, seq: u64) {
        self.taken.store(seq, Ordering::Release);
        self.takes.fetch_add(1, Ordering::AcqRel);
        self.acting.store(false, Ordering::Release);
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
    fn of(mode: CycleMode, c: &CycleCounters) -> Self {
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

/// The loop body: owns the core and the transport. Public so the
/// zero-allocation test runs exactly this code.
pub struct RtTask<T: CanTransport> {
    core: Core,
    transport: T,
    cmd_rx: Consumer<Request>,
    reply_tx: Producer<Reply>,
    telem_tx: Producer<Record>,
    snap_tx: Producer<LiveSnapshot>,
    telem_dropped: Arc<AtomicU64>,
    /// Raw CAN frames for the MCAP recording / live view (`None`: not wanted).
    can_tx: Option<Producer<CanLog>>,
    can_dropped: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    rx_errors: u64,
    estop: Arc<EStopLine>,
    estop_seen: u64,
    /// Safe-stop periods sent so far once `stop` was seen.
    stopping: u32,
    /// The one request in flight: its `seq` while the client waits, `seq |
    /// TAKEN` once the loop claimed it, 0 after the client gave up.
    claim: Arc<AtomicU64>,
    /// SYNC production and "are this cycle's inputs in".
    cycle: Cycle,
    /// Loop time the current tick began [ns].
    now_ns: u64,
    /// Reads left in this tick's budget (shared by both phases).
    rx_left: usize,
    /// When this tick's compute began (its inputs were in) [ns].
    inputs_ns: u64,
    /// Drive backend events for the housekeeping log.
    drive_events_tx: Producer<(usize, DriveEvent)>,
    drive_events_dropped: Arc<AtomicU64>,
}

impl<T: CanTransport> RtTask<T> {
    /// One period at loop time `now_ns`: [`Self::begin`] then [`Self::finish`].
    pub fn tick(&mut self, tick: u64, now_ns: u64) -> LoopControl {
        match self.begin(now_ns) {
            Some(done) => done,
            None => self.finish(tick),
        }
    }

    /// The top of a tick: an orderly stop first (`Some`: the tick is done;
    /// an e-stop posted now is still taken). In SYNC mode then: read what
    /// is waiting (it belongs to earlier cycles) and send this cycle's SYNC.
    /// Single-threaded drivers let their simulated nodes answer the SYNC
    /// between this and [`Self::finish`]. The e-stop line is read in
    /// [`Self::finish`], after the command queue and right before the core's
    /// tick, the first point where frames leave.
    pub fn begin(&mut self, now_ns: u64) -> Option<LoopControl> {
        if self.stopping > 0 || self.stop.load(Ordering::Relaxed) {
            self.inputs_ns = now_ns;
            let taken = self.take_estop(now_ns);
            let c = self.safe_stop_tick(now_ns);
            self.ack_estop(taken);
            return Some(c);
        }
        self.now_ns = now_ns;
        self.rx_left = if self.core.ready() {
            MAX_RX_PER_TICK
        } else {
            MAX_RX_STARTUP
        };
        if self.cycle.mode() == CycleMode::Sync {
            self.read(false);
            let sync_ns = self.transport.now_ns().max(now_ns);
            if let Some(f) = self.cycle.open(sync_ns) {
                // Backpressure and bus-off are counted by the transport.
                if self.transport.try_send(&f).is_ok() {
                    self.log_can(f, true, now_ns);
                }
                self.transport.flush();
            }
        }
        None
    }

    fn read(&mut self, wait: bool) {
        let now = self.now_ns;
        let (can_tx, can_dropped) = (&mut self.can_tx, &self.can_dropped);
        let errors = receive(
            &mut self.transport,
            &mut self.core,
            &mut self.cycle,
            self.now_ns,
            &mut self.rx_left,
            wait,
            &mut |f| push_can(can_tx, can_dropped, *f, false, now),
        );
        self.rx_errors += errors;
    }

    /// The rest of a tick after [`Self::begin`] returned `None`: receive
    /// (SYNC mode: wait for this cycle's inputs), queued commands, the core's
    /// tick at the time the inputs were in, and the frames it sends.
    pub fn finish(&mut self, tick: u64) -> LoopControl {
        let sync = self.cycle.mode() == CycleMode::Sync;
        self.read(sync);
        let now_ns = if sync {
            self.cycle.close();
            // The tick runs when the inputs are in: its timeouts, records
            // and command deadlines are judged at that time.
            self.transport.now_ns().max(self.now_ns)
        } else {
            self.now_ns
        };
        self.inputs_ns = now_ns;
        self.core.handle_bus_state(self.transport.bus_state());
        while let Ok(req) = self.cmd_rx.pop() {
            // Executed only if the client still waits for it: the claim
            // (a compare-exchange against the client's abandon) decides, so
            // a request the client was told "timeout" never runs late, also
            // when this thread was preempted past the deadline.
            let claimed = self
                .claim
                .compare_exchange(
                    req.seq,
                    req.seq | TAKEN,
                    Ordering::AcqRel,
                    Ordering::Acquire,
                )
                .is_ok();
            // The deadline against loop time (sans-IO: virtual in tests); a
            // preemption past it is covered by the claim.
            let result = if !claimed || now_ns > req.deadline_ns {
                self.core.note_expired();
                Err(Refusal::Expired)
            } else {
                self.core
                    .handle_command(now_ns, req.cmd)
                    .map_err(Refusal::Rejected)
            };
            let _ = self.reply_tx.push(Reply {
                seq: req.seq,
                result,
            });
        }
        // The e-stop line after the queue and right before the tick that
        // produces the frames: a `clear` queued in the same tick can never
        // undo it, and the latency is the same (frames only leave below).
        let taken = self.take_estop(now_ns);
        let (frames, rec) = self.core.tick(now_ns);
        for f in frames.iter() {
            // Backpressure and bus-off are counted by the transport; never retry here.
            if self.transport.try_send(f).is_ok() {
                self.log_can(*f, true, now_ns);
            }
        }
        if !sync {
            // In SYNC mode the commands ride with the next SYNC's wake-up:
            // the nodes act on them at that SYNC, and the in-process link
            // saves one wake-up of its peer per period.
            self.transport.flush();
        }
        if self.telem_tx.push(rec).is_err() {
            self.telem_dropped.fetch_add(1, Ordering::Relaxed);
        }
        self.move_drive_events();
        self.ack_estop(taken);
        if tick.is_multiple_of(SNAPSHOT_EVERY) {
            let _ = self.snap_tx.push(LiveSnapshot {
                core: self.core.snapshot(),
                transport: self.transport.stats(),
                rx_errors: self.rx_errors,
                cycle: CycleView::of(self.cycle.mode(), self.cycle.counters()),
            });
        }
        LoopControl::Continue
    }

    /// Moves the drive backends' queued events to the housekeeping ring
    /// (copies; a full ring counts the loss). Bounded per tick.
    fn move_drive_events(&mut self) {
        for _ in 0..DRIVE_EVENTS_PER_TICK {
            let Some(e) = self.core.pop_drive_event() else {
                break;
            };
            if self.drive_events_tx.push(e).is_err() {
                self.drive_events_dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Latches an e-stop posted on the line (API) or signalled (SIGUSR1);
    /// returns the post to acknowledge once this tick's record is published
    /// (so housekeeping never sees "taken" without the record that shows it).
    fn take_estop(&mut self, now_ns: u64) -> Option<u64> {
        let posted = self.estop.requested.load(Ordering::Acquire);
        // Pending stays visible from the signal flag to the acknowledgement.
        let signalled = self.estop.signal.load(Ordering::Acquire) && {
            self.estop.acting.store(true, Ordering::Release);
            self.estop.signal.swap(false, Ordering::AcqRel)
        };
        if posted != self.estop_seen || signalled {
            let _ = self.core.handle_command(now_ns, Command::EStop);
            self.estop_seen = posted;
            return Some(posted);
        }
        None
    }

    fn ack_estop(&self, taken: Option<u64>) {
        if let Some(seq) = taken {
            self.estop.ack(seq);
        }
    }

    /// An orderly stop: zero-torque, disabled commands for
    /// [`SAFE_STOP_TICKS`] periods, then the loop ends. Each period still
    /// publishes a record, so an e-stop taken now reaches the latch file.
    fn safe_stop_tick(&mut self, now_ns: u64) -> LoopControl {
        let (frames, rec) = self.core.safe_stop(now_ns);
        for f in frames.iter() {
            if self.transport.try_send(f).is_ok() {
                self.log_can(*f, true, now_ns);
            }
        }
        if self.core.drives_need_sync() && self.cycle.mode() == CycleMode::Sync {
            // A CiA 402 drive acts on its RPDO at the next SYNC: without it
            // the disable would wait for the drive's own RPDO timeout.
            self.cycle.close();
            if let Some(f) = self.cycle.open(now_ns) {
                if self.transport.try_send(&f).is_ok() {
                    self.log_can(f, true, now_ns);
                }
            }
        }
        if self.telem_tx.push(rec).is_err() {
            self.telem_dropped.fetch_add(1, Ordering::Relaxed);
        }
        self.transport.flush();
        self.stopping += 1;
        if self.stopping >= SAFE_STOP_TICKS {
            LoopControl::Stop
        } else {
            LoopControl::Continue
        }
    }

    /// When the last tick's compute began [ns]: the wake time when
    /// free-running, the end of the input wait in SYNC mode.
    pub fn inputs_ns(&self) -> u64 {
        self.inputs_ns
    }

    /// The cycle (SYNC mode state and counters).
    pub fn cycle(&self) -> &Cycle {
        &self.cycle
    }

    /// The e-stop line of this task.
    pub fn estop_line(&self) -> Arc<EStopLine> {
        self.estop.clone()
    }

    /// Hands a frame to the telemetry ring: push or count the drop, never wait.
    #[inline]
    fn log_can(&mut self, frame: crate::can::Frame, tx: bool, tick_ns: u64) {
        push_can(&mut self.can_tx, &self.can_dropped, frame, tx, tick_ns);
    }

    /// The core (for tests).
    pub fn core(&self) -> &Core {
        &self.core
    }

    /// The transport (for tests).
    pub fn transport_mut(&mut self) -> &mut T {
        &mut self.transport
    }
}

/// Reads from `transport` into `core` within the budget `rx_left` (every
/// `recv` call counts: data, error, empty), until nothing is waiting — or,
/// with `wait` (SYNC mode), until `cycle`'s inputs are in or its deadline
/// passed, sleeping in [`CanTransport::wait_readable`] in between (bounded
/// by the deadline: never a spin). Frames go to [`Core::handle_frame`] with
/// loop time `now_ns` (and, while waiting, to [`Cycle::note`]). Returns the
/// receive errors seen. The RT loop and the virtual-time driver
/// ([`crate::sim::inloop`]) both read through this.
#[allow(clippy::too_many_arguments)]
pub fn receive<T: CanTransport>(
    transport: &mut T,
    core: &mut Core,
    cycle: &mut Cycle,
    now_ns: u64,
    rx_left: &mut usize,
    wait: bool,
    on_frame: &mut impl FnMut(&crate::can::Frame),
) -> u64 {
    let deadline = cycle.deadline_ns();
    let mut waited_out = !wait;
    while *rx_left > 0 {
        *rx_left -= 1;
        match transport.recv() {
            Ok(Rx::Data(f)) => {
                core.handle_frame(now_ns, &f);
                on_frame(&f);
                if wait {
                    cycle.note(&f);
                }
            }
            Ok(Rx::Error) => {} // bus state and counters updated; read on
            Ok(Rx::Empty) => {
                if waited_out || cycle.complete() {
                    break;
                }
                match transport.wait_readable(deadline) {
                    Ok(true) => waited_out = transport.now_ns() >= deadline,
                    Ok(false) => break,
                    Err(_) => return 1,
                }
            }
            Err(_) => return 1,
        }
    }
    0
}

/// Hands a frame to the telemetry ring: push or count the drop, never wait.
#[inline]
fn push_can(
    ring: &mut Option<Producer<CanLog>>,
    dropped: &AtomicU64,
    frame: crate::can::Frame,
    tx: bool,
    tick_ns: u64,
) {
    if let Some(ring) = ring {
        if ring.push(CanLog { frame, tx, tick_ns }).is_err() {
            dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// The non-RT ends of the rings.
struct Outer {
    cmd_tx: Producer<Request>,
    reply_rx: Consumer<Reply>,
    telem_rx: Consumer<Record>,
    snap_rx: Consumer<LiveSnapshot>,
    claim: Arc<AtomicU64>,
    can_rx: Option<Consumer<CanLog>>,
    can_dropped: Arc<AtomicU64>,
    drive_events_rx: Consumer<(usize, DriveEvent)>,
    drive_events_dropped: Arc<AtomicU64>,
}

/// Builds an [`RtTask`] and the other ends of its rings (a CAN frame ring
/// of `can_ring` frames unless 0).
fn task<T: CanTransport>(
    cfg: &Config,
    transport: T,
    stop: Arc<AtomicBool>,
    can_ring: usize,
) -> (RtTask<T>, Outer, Arc<AtomicU64>) {
    let (cmd_tx, cmd_rx) = RingBuffer::new(COMMAND_RING);
    let (reply_tx, reply_rx) = RingBuffer::new(COMMAND_RING);
    let (telem_tx, telem_rx) = RingBuffer::new(cfg.telemetry.ring_capacity);
    let (snap_tx, snap_rx) = RingBuffer::new(SNAPSHOT_RING);
    let dropped = Arc::new(AtomicU64::new(0));
    let claim = Arc::new(AtomicU64::new(0));
    let (can_tx, can_rx) = match can_ring {
        0 => (None, None),
        n => {
            let (t, r) = RingBuffer::new(n);
            (Some(t), Some(r))
        }
    };
    let can_dropped = Arc::new(AtomicU64::new(0));
    let (drive_events_tx, drive_events_rx) = RingBuffer::new(DRIVE_EVENT_RING);
    let drive_events_dropped = Arc::new(AtomicU64::new(0));
    (
        RtTask {
            core: Core::new(cfg),
            transport,
            cmd_rx,
            reply_tx,
            telem_tx,
            snap_tx,
            telem_dropped: dropped.clone(),
            can_tx,
            can_dropped: can_dropped.clone(),
            stop,
            rx_errors: 0,
            estop: Arc::new(EStopLine::default()),
            estop_seen: 0,
            stopping: 0,
            claim: claim.clone(),
            cycle: Cycle::for_config(&cfg.cycle, &cfg.can, &cfg.drive),
            now_ns: 0,
            rx_left: 0,
            inputs_ns: 0,
            drive_events_tx,
            drive_events_dropped: drive_events_dropped.clone(),
        },
        Outer {
            cmd_tx,
            reply_rx,
            telem_rx,
            snap_rx,
            claim,
            can_rx,
            can_dropped,
            drive_events_rx,
            drive_events_dropped,
        },
        dropped,
    )
}

/// A task with in-test ends of its rings: `(task, commands, telemetry)`.
/// For tests that drive [`RtTask::tick`] themselves.
pub fn test_task<T: CanTransport>(cfg: &Config, transport: T) -> (RtTask<T>, TestEnds) {
    let stop = Arc::new(AtomicBool::new(false));
    // With the CAN frame ring, so tests cover the loop's busiest configuration.
    let ring = cfg.telemetry.can_ring_capacity;
    let (t, o, _) = task(cfg, transport, stop.clone(), ring);
    (
        t,
        TestEnds {
            cmd_tx: o.cmd_tx,
            telem_rx: o.telem_rx,
            snap_rx: o.snap_rx,
            reply_rx: o.reply_rx,
            stop,
            claim: o.claim,
            seq: 0,
            can_rx: o.can_rx,
            can_dropped: o.can_dropped,
        },
    )
}

/// The other ends of a [`test_task`]'s rings.
pub struct TestEnds {
    cmd_tx: Producer<Request>,
    reply_rx: Consumer<Reply>,
    telem_rx: Consumer<Record>,
    snap_rx: Consumer<LiveSnapshot>,
    stop: Arc<AtomicBool>,
    claim: Arc<AtomicU64>,
    seq: u64,
    can_rx: Option<Consumer<CanLog>>,
    can_dropped: Arc<AtomicU64>,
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
        if self.cmd_tx.is_full() {
            return false;
        }
        self.seq += 1;
        self.claim.store(self.seq, Ordering::Release);
        self.cmd_tx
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
        self.claim
            .compare_exchange(self.seq, 0, Ordering::AcqRel, Ordering::Acquire)
            .is_ok()
    }

    /// The verdicts of the commands answered so far, in order (`Err(None)`:
    /// expired; `Err(Some(e))`: refused by the core).
    pub fn replies(&mut self) -> Vec<Result<(), Option<CommandError>>> {
        let mut v = Vec::new();
        while let Ok(r) = self.reply_rx.pop() {
            v.push(r.result.map_err(|e| match e {
                Refusal::Rejected(c) => Some(c),
                Refusal::Expired => None,
            }));
        }
        v
    }

    /// Asks the loop to stop (an orderly stop: the safe-stop periods follow).
    pub fn request_stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }

    /// Drains telemetry and snapshots (not the replies); returns the records drained.
    pub fn drain_telemetry(&mut self) -> usize {
        let mut n = 0;
        while self.telem_rx.pop().is_ok() {
            n += 1;
        }
        while self.snap_rx.pop().is_ok() {}
        n
    }

    /// Drains the rings (telemetry, snapshots, replies); returns the records drained.
    pub fn drain(&mut self) -> usize {
        let mut n = 0;
        while self.telem_rx.pop().is_ok() {
            n += 1;
        }
        while self.snap_rx.pop().is_ok() {}
        while self.reply_rx.pop().is_ok() {}
        n
    }

    /// Drains the CAN frame ring: `(tx, rx)` frames drained.
    pub fn drain_can(&mut self) -> (usize, usize) {
        let mut n = (0, 0);
        while let Some(Ok(f)) = self.can_rx.as_mut().map(|r| r.pop()) {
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
        self.can_dropped.load(Ordering::Relaxed)
    }
}

/// How API threads reach the loop.
pub struct ControlHandle {
    link: Mutex<(Producer<Request>, Consumer<Reply>, u64)>,
    claim: Arc<AtomicU64>,
    latest: Mutex<Option<LiveSnapshot>>,
    initial: Snapshot,
    applied: rt::RtApplied,
    stats: Arc<StatsCell>,
    telem_dropped: Arc<AtomicU64>,
    can_dropped: Arc<AtomicU64>,
    live: Option<Arc<LiveCounters>>,
    stopping: Arc<AtomicBool>,
    started: Instant,
    estop: Arc<EStopLine>,
    latch: Option<Arc<LatchFile>>,
    period: Duration,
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

impl From<SubmitError> for super::api::BackendError {
    fn from(e: SubmitError) -> Self {
        use super::api::BackendError;
        match e {
            SubmitError::Rejected(c) => BackendError::Rejected(c),
            SubmitError::Timeout(_) => BackendError::Timeout,
            SubmitError::Expired => BackendError::Expired,
            SubmitError::ShuttingDown => BackendError::ShuttingDown,
        }
    }
}

impl super::api::Backend for ControlHandle {
    fn command(&self, cmd: Command, timeout: Duration) -> Result<(), super::api::BackendError> {
        // The request carries `now + timeout` into the loop, which refuses
        // it past that (`submit`).
        Ok(self.submit(cmd, timeout)?)
    }

    fn estop(&self) -> Result<Persistence, super::api::BackendError> {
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

/// Options of [`Daemon::start`].
#[derive(Debug, Clone, Default)]
pub struct StartOptions {
    /// Write every tick's record here (CSV); overrides `telemetry.csv`.
    pub telemetry_csv: Option<PathBuf>,
    /// Keep every record in memory too (for `--sim --grasp` reports).
    pub capture: bool,
    /// Speak sd_notify (READY, STATUS, WATCHDOG) when `NOTIFY_SOCKET` is set.
    pub notify: bool,
    /// Persist a latched e-stop here (created when one latches, removed by
    /// the clear that ends it); a file present at start latches the e-stop
    /// before the first tick. None: not persisted.
    pub latch_file: Option<PathBuf>,
    /// The e-stop signal flag, registered with the signal handler before the
    /// daemon starts (`signal_hook::flag::register(SIGUSR1, …)`); a signal
    /// that came before the loop existed latches on its first tick.
    pub estop_signal: Option<Arc<AtomicBool>>,
    /// Record MCAP here; overrides `telemetry.mcap`.
    pub mcap: Option<PathBuf>,
}

/// Starts the housekeeping thread.
fn spawn_housekeeping(hk: Housekeeping) -> std::io::Result<JoinHandle<HousekeepingReport>> {
    #[cfg(test)]
    if tests::FAIL_HOUSEKEEPING_SPAWN.with(std::cell::Cell::get) {
        return Err(std::io::Error::other("spawn failure injected by a test"));
    }
    std::thread::Builder::new()
        .name("proxgrip-hk".into())
        .stack_size(SERVICE_STACK)
        .spawn(move || hk.run())
}

/// Header of the telemetry CSV.
pub const TELEMETRY_HEADER: &str =
    "t_s,state,fault,x1,x2,v1,v2,xi1,xi2,l1,l2,u1,u2,k_i,d_i,f_s,f_p1,f_p2,f_pd,gate,held,causes";

fn write_record(w: &mut impl Write, r: &Record) -> std::io::Result<()> {
    let c = &r.c;
    writeln!(
        w,
        "{:.6},{},{},{:.7},{:.7},{:.6},{:.6},{:.6e},{:.6e},{:.6},{:.6},{:.5},{:.5},{:.4},{:.4},{:.5},{:.5},{:.5},{:.4},{},{},{}",
        r.t_ns as f64 * 1e-9, r.state, r.fault, r.x[0], r.x[1], r.v[0], r.v[1], r.xi[0], r.xi[1],
        r.l[0], r.l[1], r.u[0], r.u[1], c.k_i, c.d_i, c.f_s, c.f_p[0], c.f_p[1], c.f_pd, u8::from(c.gate), c.held,
        r.causes
    )
}

/// What the housekeeping thread hands back at the end.
#[derive(Debug, Default)]
pub struct HousekeepingReport {
    /// Records written to the CSV.
    pub written: u64,
    /// Records kept in memory (with `capture`).
    pub captured: Vec<Record>,
    /// The MCAP recording / live view, if any.
    pub telemetry: Option<TelemetryReport>,
}

struct Housekeeping {
    telem_rx: Consumer<Record>,
    snap_rx: Consumer<LiveSnapshot>,
    csv: Option<BufWriter<File>>,
    can_rx: Option<Consumer<CanLog>>,
    sink: Option<Telemetry>,
    capture: bool,
    notify: bool,
    heartbeat: rt::runner::Heartbeat,
    latest: Arc<ControlHandle>,
    /// Set after the loop has ended: a final drain, then the thread ends.
    stop: Arc<AtomicBool>,
    latch: Option<LatchKeeper>,
    drive_events_rx: Consumer<(usize, DriveEvent)>,
    drive_events_dropped: Arc<AtomicU64>,
}

/// The persisted e-stop latch. Created by the API thread before it answers
/// an e-stop (so an `ok` is persisted even if the loop hangs or the process
/// dies right after), and kept in step with the loop by housekeeping: created
/// when a record shows an e-stop (SIGUSR1, or a post whose write failed) or a
/// post is pending; removed only when the loop shows none and no post is
/// pending. A failed write is retried every second, logged once per second,
/// counted and kept for `status` ([`LatchStatus`]).
#[derive(Debug)]
pub struct LatchFile {
    path: PathBuf,
    /// Held across "is it there / write it" and "may it go / remove it", so
    /// the API's write and housekeeping's removal never interleave.
    io: Mutex<()>,
    last_error_log: Mutex<Option<Instant>>,
    write_failures: AtomicU64,
    last_error: Mutex<Option<String>>,
}

impl LatchFile {
    fn new(path: PathBuf) -> Self {
        Self {
            path,
            io: Mutex::new(()),
            last_error_log: Mutex::new(None),
            write_failures: AtomicU64::new(0),
            last_error: Mutex::new(None),
        }
    }

    /// The file's path.
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }

    /// Whether the file exists now.
    pub fn present(&self) -> bool {
        self.path.exists()
    }

    /// At start: creates the directory if missing (0750, like the API
    /// socket's) and proves it takes a synced file (a probe beside the latch
    /// file, written and removed), so a read-only, full or impossible
    /// location is found before an e-stop depends on it.
    fn prepare(&self) -> Result<(), LatchError> {
        let dir = match self.path.parent().filter(|d| !d.as_os_str().is_empty()) {
            Some(d) => d.to_path_buf(),
            None => PathBuf::from("."),
        };
        if !dir.is_dir() {
            use std::os::unix::fs::DirBuilderExt;
            std::fs::DirBuilder::new()
                .recursive(true)
                .mode(0o750)
                .create(&dir)
                .map_err(|source| LatchError::CreateDir {
                    path: self.path.clone(),
                    dir: dir.clone(),
                    source,
                })?;
        }
        let name = self
            .path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let probe = dir.join(format!(".{name}.probe.{}", std::process::id()));
        let written = write_latch(&probe, "start-up probe");
        let _ = std::fs::remove_file(&probe);
        written.map_err(|source| LatchError::Probe {
            path: self.path.clone(),
            probe,
            source,
        })
    }

    /// Creates the file (fsync'ed, with its directory) unless it exists.
    fn ensure(&self, why: &str) -> Result<(), LatchError> {
        let _io = self.io.lock().unwrap_or_else(|p| p.into_inner());
        if self.present() {
            return Ok(());
        }
        match write_latch(&self.path, why) {
            Ok(()) => {
                tracing::info!(file = %self.path.display(), why, "e-stop latch file written");
                Ok(())
            }
            Err(source) => {
                let e = LatchError::Write {
                    path: self.path.clone(),
                    source,
                };
                self.write_failures.fetch_add(1, Ordering::Relaxed);
                self.note_error(&e, "a restart would not remember this e-stop (retrying)");
                Err(e)
            }
        }
    }

    /// Removes the file if it exists and `still` holds (checked under the
    /// lock [`Self::ensure`] takes).
    fn remove_if(&self, still: impl FnOnce() -> bool) {
        let _io = self.io.lock().unwrap_or_else(|p| p.into_inner());
        if !self.present() || !still() {
            return;
        }
        match std::fs::remove_file(&self.path) {
            Ok(()) => {
                tracing::info!(file = %self.path.display(), "e-stop latch file removed (cleared)")
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(source) => self.note_error(
                &format!(
                    "cannot remove the e-stop latch file {}: {source}",
                    self.path.display()
                ),
                "a restart would start latched",
            ),
        }
    }

    /// What `status` shows.
    fn status(&self) -> LatchStatus {
        LatchStatus {
            file: self.path.clone(),
            present: self.present(),
            write_failures: self.write_failures.load(Ordering::Relaxed),
            last_error: self
                .last_error
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .clone(),
        }
    }

    /// Keeps the error for `status`; logs it at most once a second.
    fn note_error(&self, e: &dyn std::fmt::Display, consequence: &'static str) {
        let text = e.to_string();
        let mut last = self
            .last_error_log
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        if last.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
            *last = Some(Instant::now());
            tracing::error!(file = %self.path.display(), error = %text, "{consequence}");
        }
        *self.last_error.lock().unwrap_or_else(|p| p.into_inner()) = Some(text);
    }
}

fn write_latch(path: &std::path::Path, why: &str) -> std::io::Result<()> {
    let mut f = File::create(path)?;
    writeln!(f, "e-stop latched ({why}); `proxgripctl clear` ends it")?;
    f.sync_all()?;
    // The directory entry too, so the file survives a power cut right after.
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        File::open(dir)?.sync_all()?;
    }
    Ok(())
}

/// Housekeeping's half of the latch file: kept in step with the e-stop the
/// loop's records show and the posts still pending on the line.
struct LatchKeeper {
    file: Arc<LatchFile>,
    line: Arc<EStopLine>,
    /// Whether the newest record drained so far shows an e-stop (`None`
    /// before the first record).
    latched: Option<bool>,
    /// The last write attempt (retried once a second while it fails).
    last_try: Option<Instant>,
}

impl LatchKeeper {
    fn new(file: Arc<LatchFile>, line: Arc<EStopLine>) -> Self {
        Self {
            file,
            line,
            latched: None,
            last_try: None,
        }
    }

    /// Runs `drain` (the telemetry drain: the newest record's e-stop bit,
    /// `None` without records), then creates or removes the file.
    ///
    /// The line is marked before the drain: an e-stop the loop takes after
    /// the drain (its record not drained) changes the mark, so it keeps the
    /// file until a later drain shows it. The removal re-checks under the
    /// file's lock, which the API's write takes too: a post after that check
    /// writes the file again after the removal.
    fn sync(&mut self, drain: impl FnOnce() -> Option<bool>) {
        let mark = self.line.mark();
        if let Some(l) = drain() {
            self.latched = Some(l);
        }
        let Some(loop_latched) = self.latched else {
            return;
        };
        let pending = self.line.pending();
        if loop_latched || !self.line.quiet_since(mark) {
            if !self.file.present()
                && self
                    .last_try
                    .is_none_or(|t| t.elapsed() >= Duration::from_secs(1))
            {
                self.last_try = Some(Instant::now());
                let why = if pending {
                    "requested"
                } else {
                    "latched by the loop"
                };
                // Failures are counted and logged inside.
                let _ = self.file.ensure(why);
            }
        } else {
            let line = &self.line;
            self.file.remove_if(|| line.quiet_since(mark));
        }
    }
}

impl Housekeeping {
    /// Drains the telemetry ring into the log, CSV, sink and capture;
    /// returns whether the newest record shows an e-stop (`None`: no record).
    fn drain_telemetry(
        &mut self,
        rep: &mut HousekeepingReport,
        last: &mut (u8, u8, u32),
    ) -> Option<bool> {
        let mut newest_causes = None;
        while let Ok(r) = self.telem_rx.pop() {
            newest_causes = Some(r.causes);
            if (r.state, r.fault, r.causes) != *last {
                log_change(*last, &r);
                *last = (r.state, r.fault, r.causes);
                if self.notify {
                    let text = status_text(&r);
                    let _ = sd_notify::notify(false, &[sd_notify::NotifyState::Status(&text)]);
                }
            }
            if let Some(w) = &mut self.csv {
                if write_record(w, &r).is_ok() {
                    rep.written += 1;
                }
            }
            if let Some(t) = &mut self.sink {
                t.record(&r);
            }
            if self.capture {
                rep.captured.push(r);
            }
        }
        newest_causes.map(|c| FaultSet::from_bits(c).contains(FaultCode::EStop))
    }

    fn run(mut self) -> HousekeepingReport {
        let mut rep = HousekeepingReport::default();
        let mut last = (u8::MAX, u8::MAX, u32::MAX);
        let mut keeper = self.latch.take();
        let mut ready_sent = false;
        let mut last_bus = None;
        let mut beat = (self.heartbeat.ticks(), Instant::now());
        let watchdog = if self.notify {
            let mut usec = 0;
            sd_notify::watchdog_enabled(false, &mut usec).then(|| Duration::from_micros(usec / 2))
        } else {
            None
        };
        let mut last_watchdog = Instant::now();
        let mut drive_text: [Option<&'static str>; 2] = [None; 2];
        let mut drive_events_lost = 0;
        let mut drive_bad = (
            0u64,
            Instant::now()
                .checked_sub(Duration::from_secs(1))
                .unwrap_or_else(Instant::now),
        );
        loop {
            let stopping = self.stop.load(Ordering::Acquire);
            // Drive configuration steps, faults, EMCYs: one line each, here.
            while let Ok((finger, e)) = self.drive_events_rx.pop() {
                e.log(finger);
            }
            let lost = self.drive_events_dropped.load(Ordering::Relaxed);
            if lost != drive_events_lost {
                tracing::warn!(
                    dropped = lost - drive_events_lost,
                    "drive events dropped (ring to housekeeping full)"
                );
                drive_events_lost = lost;
            }
            match &mut keeper {
                Some(k) => k.sync(|| self.drain_telemetry(&mut rep, &mut last)),
                None => {
                    self.drain_telemetry(&mut rep, &mut last);
                }
            }
            while let Some(Ok(f)) = self.can_rx.as_mut().map(|c| c.pop()) {
                if let Some(t) = &mut self.sink {
                    t.can(&f);
                }
            }
            if let Some(t) = &mut self.sink {
                t.maintain();
            }
            let mut newest = None;
            while let Ok(s) = self.snap_rx.pop() {
                newest = Some(s);
            }
            if let Some(s) = newest {
                if last_bus != Some(s.core.bus) {
                    if last_bus.is_some() || s.core.bus != crate::can::BusState::ErrorActive {
                        tracing::warn!(bus = ?s.core.bus, error_frames = s.transport.error_frames, "CAN bus state");
                    }
                    last_bus = Some(s.core.bus);
                }
                if s.core.ready && !ready_sent {
                    ready_sent = true;
                    tracing::info!("bus up and first valid frames received: ready");
                    if self.notify {
                        let _ = sd_notify::notify(false, &[sd_notify::NotifyState::Ready]);
                    }
                }
                let bad = s.core.counters.drive_bad_frames;
                if bad != drive_bad.0 && drive_bad.1.elapsed() >= Duration::from_secs(1) {
                    tracing::warn!(
                        new = bad - drive_bad.0,
                        total = bad,
                        "unusable frames on the drives' COB-IDs (counted, ignored)"
                    );
                    drive_bad = (bad, Instant::now());
                }
                for (j, view) in s.core.drives.iter().enumerate() {
                    let text = view.text();
                    if text != drive_text[j] {
                        let starting = matches!(
                            view.state,
                            Some(crate::drive::DriveState::NotReady(
                                crate::drive::NotReady::Configuring { .. }
                                    | crate::drive::NotReady::NoResponse
                            ))
                        ) && view.latched.is_none();
                        match text {
                            Some(t) if starting => {
                                tracing::info!(finger = j, state = ?view.state, "{t}")
                            }
                            Some(t) => tracing::warn!(finger = j, state = ?view.state, "{t}"),
                            None if drive_text[j].is_some() => {
                                tracing::info!(finger = j, state = ?view.state, "drive ready")
                            }
                            None => {}
                        }
                        drive_text[j] = text;
                        if self.notify {
                            let status = match text {
                                Some(t) => format!("finger {j}: {t}"),
                                None => "drives ready".to_string(),
                            };
                            let _ = sd_notify::notify(
                                false,
                                &[sd_notify::NotifyState::Status(&status)],
                            );
                        }
                    }
                }
                *self.latest.latest.lock().unwrap_or_else(|p| p.into_inner()) = Some(s);
            }
            // WATCHDOG=1 only while the loop advances: a hung loop lets systemd act.
            let ticks = self.heartbeat.ticks();
            if ticks != beat.0 {
                beat = (ticks, Instant::now());
            }
            if let Some(half) = watchdog {
                if beat.1.elapsed() < half && last_watchdog.elapsed() >= half / 2 {
                    let _ = sd_notify::notify(false, &[sd_notify::NotifyState::Watchdog]);
                    last_watchdog = Instant::now();
                }
            }
            if stopping {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        if let Some(w) = &mut self.csv {
            let _ = w.flush();
        }
        rep.telemetry = self.sink.take().map(Telemetry::finish);
        rep
    }
}

fn status_text(r: &Record) -> String {
    match r.fault {
        0 => format!("{}, K_i {:.1} N/m", state_name_u8(r.state), r.c.k_i),
        f => format!("fault {f} ({})", fault_name(f)),
    }
}

fn fault_name(code: u8) -> &'static str {
    super::fault::FaultCode::from_code(code).map_or("unknown", |c| c.name())
}

fn state_name_u8(s: u8) -> &'static str {
    crate::can::codec::DaemonState::from_raw(s).map_or("unknown", state_name)
}

fn log_change(prev: (u8, u8, u32), r: &Record) {
    let (was, now) = (FaultSet::from_bits(prev.2), FaultSet::from_bits(r.causes));
    if prev.2 != u32::MAX {
        for c in now.iter().filter(|c| !was.contains(*c)) {
            tracing::error!(
                cause = c.name(),
                code = c.code(),
                t_s = r.t_ns as f64 * 1e-9,
                "fault cause latched"
            );
        }
    }
    if r.fault != prev.1 && r.fault != 0 {
        tracing::error!(
            fault = fault_name(r.fault),
            code = r.fault,
            t_s = r.t_ns as f64 * 1e-9,
            "fault latched: safe state commanded"
        );
    } else if r.fault == 0 && prev.1 != 0 && prev.1 != u8::MAX {
        tracing::warn!("fault cleared");
    }
    if r.state != prev.0 {
        tracing::info!(
            state = state_name_u8(r.state),
            k_i = r.c.k_i,
            "state change"
        );
    }
}

/// A running daemon: the RT loop, housekeeping, and the control handle.
pub struct Daemon {
    loop_handle: Option<LoopHandle>,
    housekeeping: Option<JoinHandle<HousekeepingReport>>,
    control: Arc<ControlHandle>,
    stop: Arc<AtomicBool>,
    hk_stop: Arc<AtomicBool>,
}

/// What [`Daemon::shutdown`] returns.
pub struct Shutdown {
    /// Final loop statistics.
    pub loop_stats: LoopStats,
    /// Telemetry.
    pub housekeeping: HousekeepingReport,
    /// Last snapshot.
    pub last: Option<LiveSnapshot>,
}

impl Daemon {
    /// Starts the loop on `transport`. The configuration is validated here
    /// too ([`Config::validate`]; a file read with [`Config::from_file`] already
    /// was), so a programmatic `Config` that skipped it is refused with
    /// [`RuntimeError::Config`] before anything runs.
    pub fn start<T>(cfg: &Config, transport: T, opts: StartOptions) -> Result<Daemon, RuntimeError>
    where
        T: CanTransport + Send + 'static,
    {
        cfg.validate()?;
        // Before anything is opened or started: a latch file that cannot be
        // created refuses the start with nothing to undo.
        let latch = opts.latch_file.clone().map(|p| Arc::new(LatchFile::new(p)));
        if let Some(l) = &latch {
            if let Err(e) = l.prepare() {
                if cfg.safety.require_latch_file {
                    return Err(RuntimeError::Latch(e));
                }
                tracing::error!(error = %e, file = %l.path().display(),
                    "E-STOPS WILL NOT BE PERSISTED: the latch file cannot be created (safety.require_latch_file = false); \
                     a restart after an e-stop would come up unlatched");
            }
        }
        let csv_path = opts
            .telemetry_csv
            .clone()
            .or_else(|| cfg.telemetry.csv.clone());
        let csv = match &csv_path {
            Some(p) => {
                let f = File::create(p).map_err(|source| RuntimeError::Telemetry {
                    path: p.clone(),
                    source,
                })?;
                let mut w = BufWriter::with_capacity(1 << 16, f);
                let _ = writeln!(w, "{TELEMETRY_HEADER}");
                Some(w)
            }
            None => None,
        };
        let rtc = cfg.rt_config();
        let period = Duration::from_nanos(rtc.period_ns);
        let sink = Telemetry::start(&cfg.telemetry, opts.mcap.clone(), period)?;
        let wants_can = cfg.telemetry.can_frames && sink.is_some();
        let can_ring = if wants_can {
            cfg.telemetry.can_ring_capacity
        } else {
            0
        };
        let live = sink.as_ref().and_then(|s| s.live()).map(|l| l.1);
        let stop = Arc::new(AtomicBool::new(false));
        let (mut task, outer, dropped) = task(cfg, transport, stop.clone(), can_ring);
        if let Some(flag) = &opts.estop_signal {
            task.estop = Arc::new(EStopLine::with_signal(flag.clone()));
        }
        if let Some(l) = latch.as_ref().filter(|l| l.present()) {
            tracing::warn!(file = %l.path().display(),
                "an e-stop was latched before this start: starting latched at zero torque until `clear`");
            task.core.restore_estop(0);
        }
        let estop = task.estop_line();
        let hk_stop = Arc::new(AtomicBool::new(false));
        let loop_handle = rt::spawn_phased(rt::runner::THREAD_NAME, &rtc, move |t| {
            let c = task.tick(t.tick, t.wake_ns);
            (c, task.inputs_ns())
        })?;
        let control = Arc::new(ControlHandle {
            link: Mutex::new((outer.cmd_tx, outer.reply_rx, 0)),
            claim: outer.claim,
            latest: Mutex::new(None),
            initial: Core::new(cfg).snapshot(),
            applied: loop_handle.applied(),
            stats: loop_handle.stats_cell(),
            telem_dropped: dropped,
            can_dropped: outer.can_dropped.clone(),
            live,
            stopping: stop.clone(),
            started: Instant::now(),
            estop: estop.clone(),
            latch: latch.clone(),
            period: Duration::from_nanos(rtc.period_ns),
        });
        let hk = Housekeeping {
            telem_rx: outer.telem_rx,
            snap_rx: outer.snap_rx,
            csv,
            can_rx: outer.can_rx,
            sink,
            capture: opts.capture,
            notify: opts.notify,
            heartbeat: loop_handle.heartbeat(),
            latest: control.clone(),
            stop: hk_stop.clone(),
            latch: latch.map(|f| LatchKeeper::new(f, estop.clone())),
            drive_events_rx: outer.drive_events_rx,
            drive_events_dropped: outer.drive_events_dropped,
        };
        let housekeeping = match spawn_housekeeping(hk) {
            Ok(h) => h,
            Err(source) => {
                // The loop runs already: stop it as an orderly exit does
                // (safe-stop periods), never leave it running detached.
                stop.store(true, Ordering::Relaxed);
                if let Err(e) = loop_handle.join() {
                    tracing::error!(error = %e, "real-time loop after the failed start");
                }
                // No housekeeping to persist an e-stop the loop took meanwhile.
                if let Some(l) = control
                    .latch
                    .as_ref()
                    .filter(|_| estop.mark() != EStopMark(0))
                {
                    let _ = l.ensure("taken while the daemon failed to start");
                }
                return Err(RuntimeError::Spawn {
                    thread: "proxgrip-hk",
                    source,
                });
            }
        };
        let applied = loop_handle.applied();
        tracing::info!(
            ?applied,
            period_ns = rtc.period_ns,
            "real-time loop running"
        );
        Ok(Daemon {
            loop_handle: Some(loop_handle),
            housekeeping: Some(housekeeping),
            control,
            stop,
            hk_stop,
        })
    }

    /// The handle API threads use.
    pub fn control(&self) -> Arc<ControlHandle> {
        self.control.clone()
    }

    /// Whether the loop thread is still running.
    pub fn is_running(&self) -> bool {
        self.loop_handle.as_ref().is_some_and(|h| !h.is_finished())
    }

    /// Asks the loop to stop: it sends the safe-stop frames for
    /// [`SAFE_STOP_TICKS`] periods and ends. Returns at once.
    pub fn request_stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }

    /// Waits until the core reports ready, or `timeout`.
    pub fn wait_ready(&self, timeout: Duration) -> bool {
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            if self.control.snapshot().is_some_and(|s| s.core.ready) {
                return true;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        false
    }

    /// Stops the loop (after [`SAFE_STOP_TICKS`] periods of zero-torque
    /// commands), then the housekeeping thread after a final drain; returns
    /// the final figures.
    pub fn shutdown(mut self) -> Result<Shutdown, RuntimeError> {
        let (report, housekeeping) = self.stop_threads();
        Ok(Shutdown {
            loop_stats: report?.stats,
            housekeeping: housekeeping.unwrap_or_default(),
            last: self.control.snapshot(),
        })
    }

    fn stop_threads(
        &mut self,
    ) -> (
        Result<rt::runner::LoopReport, RtError>,
        Option<HousekeepingReport>,
    ) {
        self.stop.store(true, Ordering::Relaxed);
        let report = match self.loop_handle.take() {
            Some(h) => h.join(),
            None => Err(RtError::Panicked),
        };
        // Housekeeping ends after the loop: it sees the last records (an
        // e-stop taken during the safe stop reaches the latch file).
        self.hk_stop.store(true, Ordering::Release);
        let hk = self.housekeeping.take().and_then(|h| h.join().ok());
        (report, hk)
    }
}

impl Drop for Daemon {
    /// An error path that never calls [`Daemon::shutdown`] still gets the
    /// safe stop: zero-torque commands before the loop ends.
    fn drop(&mut self) {
        if self.loop_handle.is_some() {
            let _ = self.stop_threads();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can::ringbus::{self, RingEndpoint};

    std::thread_local! {
        /// Makes [`spawn_housekeeping`] fail on this thread.
        pub(super) static FAIL_HOUSEKEEPING_SPAWN: std::cell::Cell<bool> =
            const { std::cell::Cell::new(false) };
    }

    /// A loop body (for its e-stop line) and a latch keeper on `dir`.
    fn rig(dir: &std::path::Path) -> (RtTask<RingEndpoint>, Arc<LatchFile>, LatchKeeper) {
        let (d, _g) = ringbus::link(16);
        let (task, _ends) = test_task(&Config::default(), d);
        let file = Arc::new(LatchFile::new(dir.join("estop.latch")));
        let keeper = LatchKeeper::new(file.clone(), task.estop_line());
        (task, file, keeper)
    }

    /// What the loop does with an e-stop in one tick: take it, publish the
    /// record (into a ring housekeeping has already drained), acknowledge.
    fn loop_takes(task: &mut RtTask<RingEndpoint>) {
        let taken = task.take_estop(1_000_000);
        assert!(taken.is_some());
        task.ack_estop(taken);
    }

    /// Also-check (a) of issue 21: housekeeping drained records without an
    /// e-stop (a `clear`), then an API e-stop was posted, written and taken
    /// by the loop before housekeeping looked at the line: it saw nothing
    /// pending and removed the file the API had just answered "persisted"
    /// for (until the next pass, 5 ms later, wrote it again).
    #[test]
    fn an_estop_taken_during_the_drain_keeps_the_latch_file() {
        let dir = tempfile::tempdir().unwrap();
        let (mut task, file, mut keeper) = rig(dir.path());
        let line = task.estop_line();
        keeper.sync(|| Some(false));
        keeper.sync(|| {
            line.post();
            file.ensure("requested through the API").unwrap();
            loop_takes(&mut task);
            Some(false)
        });
        assert!(
            file.present(),
            "removed a file an acknowledged e-stop needs"
        );

        // The same for SIGUSR1 (no post: only the signal flag), with the
        // file still there from an e-stop whose clear is in the drain.
        keeper.sync(|| {
            line.signal_flag().store(true, Ordering::Release);
            loop_takes(&mut task);
            Some(false)
        });
        assert!(file.present(), "removed the file under a SIGUSR1 e-stop");

        // A clear with nothing taken since: removed.
        keeper.sync(|| Some(false));
        assert!(!file.present());
    }

    /// A SIGUSR1 e-stop taken by the loop (flag cleared) but not yet
    /// acknowledged while housekeeping checks the line: still pending, so
    /// the file an earlier e-stop left stays.
    #[test]
    fn sigusr1_between_take_and_ack_keeps_the_latch_file() {
        let dir = tempfile::tempdir().unwrap();
        let (mut task, file, mut keeper) = rig(dir.path());
        let line = task.estop_line();
        line.post();
        file.ensure("api").unwrap();
        loop_takes(&mut task);
        keeper.sync(|| Some(true));
        let mut taken = None;
        keeper.sync(|| {
            // Drains a clear's record; SIGUSR1 taken meanwhile, not acknowledged.
            line.signal_flag().store(true, Ordering::Release);
            taken = task.take_estop(2_000_000);
            Some(false)
        });
        let present = file.present();
        task.ack_estop(taken);
        assert!(taken.is_some());
        assert!(
            present,
            "latch file removed under a just-taken SIGUSR1 e-stop"
        );
    }

    /// Also-check (c) of issue 21: housekeeping failed to spawn after the
    /// loop had started, and `start` dropped the loop's handle: the loop ran
    /// on, detached, commanding the drives, with nobody to stop it. Now the
    /// loop stops as in an orderly exit (the safe-stop periods) and the
    /// error names the thread.
    #[test]
    fn a_failed_housekeeping_spawn_stops_the_loop_safely() {
        use crate::can::codec::MotorCommand;
        use crate::can::{Codec, Message};
        let mut cfg = Config::default();
        cfg.rt.require_realtime = false;
        cfg.rt.lock_memory = false;
        let (d, mut g) = ringbus::link(4096);
        FAIL_HOUSEKEEPING_SPAWN.with(|f| f.set(true));
        let r = Daemon::start(&cfg, d, StartOptions::default());
        FAIL_HOUSEKEEPING_SPAWN.with(|f| f.set(false));
        let e = r.err().expect("started without housekeeping");
        let codec = Codec::from_config(&cfg.can);
        let mut cmds = Vec::new();
        let mut drain = |cmds: &mut Vec<MotorCommand>| {
            let mut n = 0;
            while let Ok(Some(f)) = g.try_recv() {
                n += 1;
                if let Ok(Message::MotorCommand(_, c)) = codec.decode(&f).map(|d| d.message) {
                    cmds.push(c);
                }
            }
            n
        };
        drain(&mut cmds);
        std::thread::sleep(Duration::from_millis(50));
        assert_eq!(drain(&mut cmds), 0, "the loop still runs");
        // The core was not ready yet (nothing answers on the ring), so every
        // command was zero; what this shows is that the safe-stop periods
        // went out and then nothing: the loop ended.
        let last = &cmds[cmds.len().saturating_sub(2 * SAFE_STOP_TICKS as usize)..];
        assert_eq!(last.len(), 2 * SAFE_STOP_TICKS as usize, "{cmds:?}");
        assert!(last.iter().all(MotorCommand::is_disabled_zero), "{last:?}");
        assert!(
            matches!(
                &e,
                RuntimeError::Spawn {
                    thread: "proxgrip-hk",
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("proxgrip-hk"), "{e}");
    }
}
