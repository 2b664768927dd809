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

use super::core::{state_name, Command, CommandError, Core, Record, Snapshot};
use crate::can::{CanTransport, TransportStats};
use crate::config::Config;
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

/// Frames read per tick at most, so a flooded bus cannot starve the loop.
pub const MAX_RX_PER_TICK: usize = 64;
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
    /// A thread could not be spawned.
    #[error("cannot spawn thread: {0}")]
    Spawn(std::io::Error),
    /// The MCAP recording or the live view could not start.
    #[error("telemetry: {0}")]
    Sink(#[from] TelemetryError),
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
    /// The daemon is shutting down.
    #[error("shutting down")]
    ShuttingDown,
}

#[derive(Debug, Clone, Copy)]
struct Request {
    seq: u64,
    cmd: Command,
}

#[derive(Debug, Clone, Copy)]
struct Reply {
    seq: u64,
    result: Result<(), CommandError>,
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
}

impl<T: CanTransport> RtTask<T> {
    /// One period at loop time `now_ns`.
    pub fn tick(&mut self, tick: u64, now_ns: u64) -> LoopControl {
        let budget = if self.core.ready() {
            MAX_RX_PER_TICK
        } else {
            MAX_RX_STARTUP
        };
        for _ in 0..budget {
            match self.transport.try_recv() {
                Ok(Some(f)) => {
                    self.core.handle_frame(now_ns, &f);
                    self.log_can(f, false, now_ns);
                }
                Ok(None) => break,
                Err(_) => {
                    self.rx_errors += 1;
                    break;
                }
            }
        }
        self.core.handle_bus_state(self.transport.bus_state());
        while let Ok(req) = self.cmd_rx.pop() {
            let result = self.core.handle_command(now_ns, req.cmd);
            let _ = self.reply_tx.push(Reply {
                seq: req.seq,
                result,
            });
        }
        let (frames, rec) = self.core.tick(now_ns);
        for f in frames.iter() {
            // Backpressure and bus-off are counted by the transport; never retry here.
            if self.transport.try_send(f).is_ok() {
                self.log_can(*f, true, now_ns);
            }
        }
        if self.telem_tx.push(rec).is_err() {
            self.telem_dropped.fetch_add(1, Ordering::Relaxed);
        }
        if tick.is_multiple_of(SNAPSHOT_EVERY) {
            let _ = self.snap_tx.push(LiveSnapshot {
                core: self.core.snapshot(),
                transport: self.transport.stats(),
                rx_errors: self.rx_errors,
            });
        }
        if self.stop.load(Ordering::Relaxed) {
            LoopControl::Stop
        } else {
            LoopControl::Continue
        }
    }

    /// Hands a frame to the telemetry ring: push or count the drop, never wait.
    #[inline]
    fn log_can(&mut self, frame: crate::can::Frame, tx: bool, tick_ns: u64) {
        if let Some(ring) = &mut self.can_tx {
            if ring.push(CanLog { frame, tx, tick_ns }).is_err() {
                self.can_dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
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

/// The non-RT ends of the rings.
struct Outer {
    cmd_tx: Producer<Request>,
    reply_rx: Consumer<Reply>,
    telem_rx: Consumer<Record>,
    snap_rx: Consumer<LiveSnapshot>,
    can_rx: Option<Consumer<CanLog>>,
    can_dropped: Arc<AtomicU64>,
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
    let (can_tx, can_rx) = match can_ring {
        0 => (None, None),
        n => {
            let (t, r) = RingBuffer::new(n);
            (Some(t), Some(r))
        }
    };
    let can_dropped = Arc::new(AtomicU64::new(0));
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
        },
        Outer {
            cmd_tx,
            reply_rx,
            telem_rx,
            snap_rx,
            can_rx,
            can_dropped,
        },
        dropped,
    )
}

/// A task with in-test ends of its rings: `(task, commands, telemetry)`.
/// For tests that drive [`RtTask::tick`] themselves.
pub fn test_task<T: CanTransport>(cfg: &Config, transport: T) -> (RtTask<T>, TestEnds) {
    // With the CAN frame ring, so tests cover the loop's busiest configuration.
    let ring = cfg.telemetry.can_ring_capacity;
    let (t, o, _) = task(cfg, transport, Arc::new(AtomicBool::new(false)), ring);
    (
        t,
        TestEnds {
            cmd_tx: o.cmd_tx,
            telem_rx: o.telem_rx,
            snap_rx: o.snap_rx,
            reply_rx: o.reply_rx,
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
    can_rx: Option<Consumer<CanLog>>,
    can_dropped: Arc<AtomicU64>,
}

impl TestEnds {
    /// Queues a command for the next tick.
    pub fn command(&mut self, cmd: Command) {
        let _ = self.cmd_tx.push(Request { seq: 0, cmd });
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
    latest: Mutex<Option<LiveSnapshot>>,
    initial: Snapshot,
    applied: rt::RtApplied,
    stats: Arc<StatsCell>,
    telem_dropped: Arc<AtomicU64>,
    can_dropped: Arc<AtomicU64>,
    live: Option<Arc<LiveCounters>>,
    stopping: Arc<AtomicBool>,
    started: Instant,
}

impl ControlHandle {
    /// Submits a command and waits for the loop's verdict (effective at the
    /// tick that answers). Serialised: one command in flight at a time.
    pub fn submit(&self, cmd: Command, timeout: Duration) -> Result<(), SubmitError> {
        if self.stopping.load(Ordering::Relaxed) {
            return Err(SubmitError::ShuttingDown);
        }
        let mut g = self.link.lock().unwrap_or_else(|p| p.into_inner());
        let (tx, rx, seq) = &mut *g;
        *seq += 1;
        let want = *seq;
        if tx.push(Request { seq: want, cmd }).is_err() {
            return Err(SubmitError::Timeout(timeout));
        }
        let t0 = Instant::now();
        loop {
            while let Ok(r) = rx.pop() {
                if r.seq == want {
                    return r.result.map_err(SubmitError::Rejected);
                }
                // A reply to an earlier request that timed out: drop it.
            }
            if t0.elapsed() > timeout {
                return Err(SubmitError::Timeout(timeout));
            }
            std::thread::sleep(Duration::from_micros(200));
        }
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
            },
            "transport": {
                "tx": t.tx, "rx": t.rx, "tx_dropped_backpressure": t.tx_dropped_backpressure,
                "tx_dropped_bus_off": t.tx_dropped_bus_off, "error_frames": t.error_frames,
                "rx_overflow": t.rx_overflow, "rx_errors": live.map_or(0, |l| l.rx_errors),
            },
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

impl super::api::Backend for ControlHandle {
    fn command(&self, cmd: Command) -> Result<(), super::api::BackendError> {
        use super::api::BackendError;
        self.submit(cmd, Duration::from_millis(500))
            .map_err(|e| match e {
                SubmitError::Rejected(c) => BackendError::Rejected(c),
                SubmitError::Timeout(_) => BackendError::Timeout,
                SubmitError::ShuttingDown => BackendError::ShuttingDown,
            })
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
    /// Record MCAP here; overrides `telemetry.mcap`.
    pub mcap: Option<PathBuf>,
}

/// Header of the telemetry CSV.
pub const TELEMETRY_HEADER: &str =
    "t_s,state,fault,x1,x2,v1,v2,xi1,xi2,l1,l2,u1,u2,k_i,d_i,f_s,f_p1,f_p2,f_pd,gate";

fn write_record(w: &mut impl Write, r: &Record) -> std::io::Result<()> {
    let c = &r.c;
    writeln!(
        w,
        "{:.6},{},{},{:.7},{:.7},{:.6},{:.6},{:.6e},{:.6e},{:.6},{:.6},{:.5},{:.5},{:.4},{:.4},{:.5},{:.5},{:.5},{:.4},{}",
        r.t_ns as f64 * 1e-9, r.state, r.fault, r.x[0], r.x[1], r.v[0], r.v[1], r.xi[0], r.xi[1],
        r.l[0], r.l[1], r.u[0], r.u[1], c.k_i, c.d_i, c.f_s, c.f_p[0], c.f_p[1], c.f_pd, u8::from(c.gate)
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
    stop: Arc<AtomicBool>,
}

impl Housekeeping {
    fn run(mut self) -> HousekeepingReport {
        let mut rep = HousekeepingReport::default();
        let mut last = (u8::MAX, u8::MAX);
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
        loop {
            let stopping = self.stop.load(Ordering::Relaxed);
            while let Ok(r) = self.telem_rx.pop() {
                if (r.state, r.fault) != last {
                    log_change(last, &r);
                    last = (r.state, r.fault);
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

fn log_change(prev: (u8, u8), r: &Record) {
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
    loop_handle: LoopHandle,
    housekeeping: JoinHandle<HousekeepingReport>,
    control: Arc<ControlHandle>,
    stop: Arc<AtomicBool>,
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
    /// Starts the loop on `transport` with a validated configuration.
    pub fn start<T>(cfg: &Config, transport: T, opts: StartOptions) -> Result<Daemon, RuntimeError>
    where
        T: CanTransport + Send + 'static,
    {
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
        let mut rtc = cfg.rt;
        rtc.period_ns = (cfg.control.period * 1e9).round() as u64;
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
        let loop_handle = rt::spawn(&rtc, move |t| task.tick(t.tick, t.wake_ns))?;
        let control = Arc::new(ControlHandle {
            link: Mutex::new((outer.cmd_tx, outer.reply_rx, 0)),
            latest: Mutex::new(None),
            initial: Core::new(cfg).snapshot(),
            applied: loop_handle.applied(),
            stats: loop_handle.stats_cell(),
            telem_dropped: dropped,
            can_dropped: outer.can_dropped.clone(),
            live,
            stopping: stop.clone(),
            started: Instant::now(),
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
            stop: stop.clone(),
        };
        let housekeeping = std::thread::Builder::new()
            .name("proxgrip-hk".into())
            .stack_size(SERVICE_STACK)
            .spawn(move || hk.run())
            .map_err(RuntimeError::Spawn)?;
        let applied = loop_handle.applied();
        tracing::info!(
            ?applied,
            period_ns = rtc.period_ns,
            "real-time loop running"
        );
        Ok(Daemon {
            loop_handle,
            housekeeping,
            control,
            stop,
        })
    }

    /// The handle API threads use.
    pub fn control(&self) -> Arc<ControlHandle> {
        self.control.clone()
    }

    /// Whether the loop thread is still running.
    pub fn is_running(&self) -> bool {
        !self.loop_handle.is_finished()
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

    /// Stops the loop (drives see no more commands: their watchdogs zero the
    /// torque) and the housekeeping thread; returns the final figures.
    pub fn shutdown(self) -> Result<Shutdown, RuntimeError> {
        self.stop.store(true, Ordering::Relaxed);
        let report = self.loop_handle.join()?;
        let housekeeping = self.housekeeping.join().unwrap_or_default();
        Ok(Shutdown {
            loop_stats: report.stats,
            housekeeping,
            last: self.control.snapshot(),
        })
    }
}
