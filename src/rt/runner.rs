//! The loop runner: a dedicated `proxgrip-rt` thread that applies the RT
//! settings and calls the tick callback at absolute deadlines.
//!
//! Per tick: sleep to the deadline → read the clock (wake) → call the
//! callback → read the clock (finish) → record latency (wake − deadline) and
//! compute time (finish − wake, or finish − the end of the callback's input
//! wait for [`spawn_phased`]) → bump the heartbeat → advance the deadline
//! (skipping missed periods on overrun) → every ~100 ms publish the stats
//! snapshot. None of this allocates, locks, logs or makes a syscall other
//! than `clock_gettime` and `clock_nanosleep`. [`spawn_self_paced`] runs an
//! event-driven node whose callback blocks in `poll` instead.

use super::clock::{now_ns, Deadline};
use super::config::RtConfig;
use super::error::RtError;
use super::sched::{apply_current_thread, RtApplied};
use super::stats::{LoopStats, StatsCell};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc};
use std::thread::JoinHandle;

/// Name of the loop thread (visible in `ps -L`, `top -H`).
pub const THREAD_NAME: &str = "proxgrip-rt";
/// Interval between stats snapshots published to readers [ns].
pub const PUBLISH_INTERVAL_NS: u64 = 100_000_000;
/// Stack of the loop thread beyond `prefault_stack_bytes` [bytes].
const STACK_MARGIN: usize = 1 << 20;

/// What the callback is told about the current tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TickInfo {
    /// Index of this call, from 0; increments by one per call.
    pub tick: u64,
    /// The absolute deadline this tick was scheduled for [ns, CLOCK_MONOTONIC].
    pub deadline_ns: u64,
    /// When the thread actually woke [ns, CLOCK_MONOTONIC].
    pub wake_ns: u64,
    /// Grid points skipped right before this tick (overrun of the previous
    /// tick); 0 normally. Time since the previous deadline is `(1 + skipped) · period`.
    pub skipped: u64,
}

impl TickInfo {
    /// Wake-up latency of this tick [ns].
    #[inline]
    pub fn latency_ns(&self) -> u64 {
        self.wake_ns.saturating_sub(self.deadline_ns)
    }
}

/// The callback's verdict.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoopControl {
    /// Keep running.
    Continue,
    /// Leave the loop after this tick.
    Stop,
}

/// Tick counter of a running loop, for a supervisor (systemd `WATCHDOG=1`
/// only while it advances).
#[derive(Debug, Clone)]
pub struct Heartbeat(Arc<AtomicU64>);

impl Heartbeat {
    /// Ticks completed so far.
    pub fn ticks(&self) -> u64 {
        self.0.load(Ordering::Acquire)
    }
}

/// Requests a loop to stop from any thread (takes effect before the next sleep).
#[derive(Debug, Clone)]
pub struct Stopper(Arc<AtomicBool>);

impl Stopper {
    /// Asks the loop to stop.
    pub fn stop(&self) {
        self.0.store(true, Ordering::Release);
    }
}

/// Final result of a loop run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoopReport {
    /// The real-time settings that were in effect.
    pub applied: RtApplied,
    /// Final statistics.
    pub stats: LoopStats,
}

/// Handle to a running loop.
#[derive(Debug)]
pub struct LoopHandle {
    thread: JoinHandle<Result<LoopStats, RtError>>,
    applied: RtApplied,
    stop: Stopper,
    heartbeat: Heartbeat,
    stats: Arc<StatsCell>,
}

impl LoopHandle {
    /// The real-time settings in effect on the loop thread.
    pub fn applied(&self) -> RtApplied {
        self.applied
    }

    /// A clonable tick counter.
    pub fn heartbeat(&self) -> Heartbeat {
        self.heartbeat.clone()
    }

    /// A clonable stop request.
    pub fn stopper(&self) -> Stopper {
        self.stop.clone()
    }

    /// Asks the loop to stop (see [`Self::join`]).
    pub fn request_stop(&self) {
        self.stop.stop();
    }

    /// The latest published stats (at most [`PUBLISH_INTERVAL_NS`] old while running).
    pub fn stats(&self) -> LoopStats {
        self.stats.read()
    }

    /// The published statistics, shareable with non-RT threads (API, supervisor).
    pub fn stats_cell(&self) -> Arc<StatsCell> {
        self.stats.clone()
    }

    /// Whether the loop thread has exited.
    pub fn is_finished(&self) -> bool {
        self.thread.is_finished()
    }

    /// Waits for the loop to end (callback returned [`LoopControl::Stop`] or a
    /// stop was requested).
    pub fn join(self) -> Result<LoopReport, RtError> {
        let stats = self.thread.join().map_err(|_| RtError::Panicked)??;
        Ok(LoopReport {
            applied: self.applied,
            stats,
        })
    }

    /// [`Self::request_stop`] then [`Self::join`].
    pub fn stop_and_join(self) -> Result<LoopReport, RtError> {
        self.request_stop();
        self.join()
    }
}

/// Spawns the `proxgrip-rt` thread, applies `cfg` to it (see
/// [`apply_current_thread`]) and runs `tick` every `cfg.period_ns` at absolute
/// deadlines, the first one period after start.
///
/// Returns once the RT settings are applied, or their error. `tick` must
/// return within the period and must not block, allocate or log; it runs at
/// SCHED_FIFO and must never busy-wait.
pub fn spawn<F>(cfg: &RtConfig, mut tick: F) -> Result<LoopHandle, RtError>
where
    F: FnMut(TickInfo) -> LoopControl + Send + 'static,
{
    spawn_impl(THREAD_NAME, cfg, Pace::Grid, move |t| (tick(t), t.wake_ns))
}

/// [`spawn`] with another thread name (at most 15 bytes show in `/proc`), for
/// a second loop in the same process such as the simulated gripper.
pub fn spawn_named<F>(name: &str, cfg: &RtConfig, mut tick: F) -> Result<LoopHandle, RtError>
where
    F: FnMut(TickInfo) -> LoopControl + Send + 'static,
{
    spawn_impl(name, cfg, Pace::Grid, move |t| (tick(t), t.wake_ns))
}

/// [`spawn_named`] for a tick that first waits for its inputs (SYNC mode:
/// the daemon sends the SYNC at the deadline and sleeps in `poll` until the
/// nodes' answers are in). `tick` returns its verdict and the time its
/// compute began (the wait ended) [ns, CLOCK_MONOTONIC]; the compute
/// histogram then holds finish − that time, not the wait. The wait must end
/// before the next deadline (a bounded `poll`), never by spinning.
pub fn spawn_phased<F>(name: &str, cfg: &RtConfig, tick: F) -> Result<LoopHandle, RtError>
where
    F: FnMut(TickInfo) -> (LoopControl, u64) + Send + 'static,
{
    spawn_impl(name, cfg, Pace::Grid, tick)
}

/// A loop paced by its callback instead of a timer: an event-driven node
/// (a simulated sensor board answering SYNC) whose `tick` blocks in the
/// kernel with a timeout (`poll`) and returns after each event. To bound the
/// damage of a callback that returns without blocking, calls are at least
/// `cfg.period_ns / 16` apart. `TickInfo::deadline_ns` equals `wake_ns`
/// (no wake-up latency to speak of); `tick` returns its verdict and when its
/// compute began, as in [`spawn_phased`].
pub fn spawn_self_paced<F>(name: &str, cfg: &RtConfig, tick: F) -> Result<LoopHandle, RtError>
where
    F: FnMut(TickInfo) -> (LoopControl, u64) + Send + 'static,
{
    spawn_impl(name, cfg, Pace::SelfPaced, tick)
}

/// Who decides when the next tick starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pace {
    /// `clock_nanosleep` to the next grid point.
    Grid,
    /// The callback blocks; the runner only enforces a minimum gap.
    SelfPaced,
}

fn spawn_impl<F>(name: &str, cfg: &RtConfig, pace: Pace, tick: F) -> Result<LoopHandle, RtError>
where
    F: FnMut(TickInfo) -> (LoopControl, u64) + Send + 'static,
{
    cfg.validate()?;
    let cfg = *cfg;
    let stop = Stopper(Arc::new(AtomicBool::new(false)));
    let heartbeat = Heartbeat(Arc::new(AtomicU64::new(0)));
    let stats = Arc::new(StatsCell::new());
    let (setup_tx, setup_rx) = mpsc::sync_channel(1);
    let thread = {
        let (stop, heartbeat, stats) = (stop.clone(), heartbeat.clone(), stats.clone());
        std::thread::Builder::new()
            .name(name.into())
            .stack_size(cfg.prefault_stack_bytes + STACK_MARGIN)
            .spawn(move || {
                super::sched::block_signals_on_current_thread();
                let mut applied = match apply_current_thread(&cfg) {
                    Ok(a) => a,
                    Err(e) => {
                        let _ = setup_tx.send(Err(e.clone()));
                        return Err(e);
                    }
                };
                // Held exactly as long as this thread runs.
                let dma = super::sched::hold_cpu_dma_latency(&cfg);
                applied.cpu_dma_latency_us = dma.as_ref().map(|d| d.us);
                let _ = setup_tx.send(Ok(applied));
                drop(setup_tx);
                let r = match pace {
                    Pace::Grid => run(&cfg, tick, &stop.0, &heartbeat.0, &stats),
                    Pace::SelfPaced => run_self_paced(&cfg, tick, &stop.0, &heartbeat.0, &stats),
                };
                drop(dma);
                r
            })
            .map_err(|e| RtError::Spawn {
                errno: e.raw_os_error().unwrap_or(0),
            })?
    };
    let applied = match setup_rx.recv() {
        Ok(Ok(a)) => a,
        Ok(Err(e)) => {
            let _ = thread.join();
            return Err(e);
        }
        Err(_) => {
            let _ = thread.join();
            return Err(RtError::Panicked);
        }
    };
    tracing::info!(
        thread = name,
        fifo_priority = ?applied.fifo_priority,
        cpu = ?applied.cpu,
        memory_locked = applied.memory_locked,
        cpu_dma_latency_us = ?applied.cpu_dma_latency_us,
        period_ns = cfg.period_ns,
        self_paced = pace == Pace::SelfPaced,
        "real-time loop started"
    );
    Ok(LoopHandle {
        thread,
        applied,
        stop,
        heartbeat,
        stats,
    })
}

/// The self-paced loop body (see [`spawn_self_paced`]).
fn run_self_paced<F>(
    cfg: &RtConfig,
    mut tick: F,
    stop: &AtomicBool,
    heartbeat: &AtomicU64,
    cell: &StatsCell,
) -> Result<LoopStats, RtError>
where
    F: FnMut(TickInfo) -> (LoopControl, u64),
{
    let publish_every = (PUBLISH_INTERVAL_NS / cfg.period_ns).max(1);
    let min_gap = (cfg.period_ns / 16).max(1);
    let mut stats = LoopStats::default();
    let mut last: Option<u64> = None;
    let result = loop {
        if stop.load(Ordering::Acquire) {
            break Ok(());
        }
        let mut wake_ns = now_ns();
        if let Some(l) = last.filter(|l| wake_ns < l + min_gap) {
            if let Err(e) = super::clock::sleep_until_ns(l + min_gap) {
                break Err(e);
            }
            wake_ns = now_ns();
        }
        last = Some(wake_ns);
        let info = TickInfo {
            tick: stats.ticks,
            deadline_ns: wake_ns,
            wake_ns,
            skipped: 0,
        };
        let (control, from_ns) = tick(info);
        account(&mut stats, &info, from_ns, heartbeat);
        if stats.ticks % publish_every == 0 {
            cell.publish(&stats);
        }
        if control == LoopControl::Stop {
            break Ok(());
        }
    };
    cell.publish(&stats);
    result.map(|()| stats)
}

/// Records one tick (wake-up latency, compute time from when its inputs were
/// in — the wake for a plain tick) and beats the heartbeat; returns the
/// finish time.
fn account(stats: &mut LoopStats, info: &TickInfo, from_ns: u64, heartbeat: &AtomicU64) -> u64 {
    let finish_ns = now_ns();
    stats.latency.record(info.latency_ns());
    stats
        .compute
        .record(finish_ns.saturating_sub(from_ns.clamp(info.wake_ns, finish_ns)));
    stats.ticks += 1;
    heartbeat.store(stats.ticks, Ordering::Release);
    finish_ns
}

/// The loop body, on the RT thread after setup.
fn run<F>(
    cfg: &RtConfig,
    mut tick: F,
    stop: &AtomicBool,
    heartbeat: &AtomicU64,
    cell: &StatsCell,
) -> Result<LoopStats, RtError>
where
    F: FnMut(TickInfo) -> (LoopControl, u64),
{
    let publish_every = (PUBLISH_INTERVAL_NS / cfg.period_ns).max(1);
    let mut stats = LoopStats::default();
    let mut deadline = Deadline::start_now(cfg.period_ns);
    let mut skipped = 0;
    let result = loop {
        if stop.load(Ordering::Acquire) {
            break Ok(());
        }
        if let Err(e) = deadline.sleep() {
            break Err(e);
        }
        let wake_ns = now_ns();
        let info = TickInfo {
            tick: stats.ticks,
            deadline_ns: deadline.deadline_ns(),
            wake_ns,
            skipped,
        };
        let (control, from_ns) = tick(info);
        let finish_ns = account(&mut stats, &info, from_ns, heartbeat);
        skipped = deadline.advance(finish_ns);
        if skipped > 0 {
            stats.overruns += 1;
            stats.skipped_periods += skipped;
        }
        if stats.ticks % publish_every == 0 {
            cell.publish(&stats);
        }
        if control == LoopControl::Stop {
            break Ok(());
        }
    };
    cell.publish(&stats);
    result.map(|()| stats)
}
