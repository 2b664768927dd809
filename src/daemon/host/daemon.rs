//! The lifecycle: [`Daemon::start`] validates, prepares the latch file and
//! the telemetry sinks, splits the rings, starts the loop and housekeeping;
//! [`Daemon::shutdown`] (or drop) ends them with the safe stop.

use super::client::ControlHandle;
use super::estop::{EStopLine, EStopMark};
use super::housekeeping::{spawn_housekeeping, Housekeeping, HousekeepingReport, TELEMETRY_HEADER};
use super::latch::{LatchError, LatchFile, LatchKeeper};
use super::rings::{LiveSnapshot, Rings};
use super::task::RtTask;
use crate::can::CanTransport;
use crate::config::{Config, ConfigError};
use crate::daemon::core::Core;
use crate::rt::{self, LoopHandle, LoopStats, RtError};
use crate::telemetry::{Telemetry, TelemetryError};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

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
        let mut rings = Rings::for_config(cfg, can_ring);
        if let Some(flag) = &opts.estop_signal {
            rings.estop = Arc::new(EStopLine::with_signal(flag.clone()));
        }
        let (rt_ends, host) = rings.split();
        let stop = host.stop.clone();
        let estop = host.estop.clone();
        let mut task = RtTask::new(cfg, transport, rt_ends);
        if let Some(l) = latch.as_ref().filter(|l| l.present()) {
            tracing::warn!(file = %l.path().display(),
                "an e-stop was latched before this start: starting latched at zero torque until `clear`");
            task.core.restore_estop(0);
        }
        let hk_stop = Arc::new(AtomicBool::new(false));
        let loop_handle = rt::spawn_phased(rt::runner::THREAD_NAME, &rtc, move |t| {
            let c = task.tick(t.tick, t.wake_ns);
            (c, task.inputs_ns())
        })?;
        let control = Arc::new(ControlHandle {
            link: Mutex::new((host.cmd_tx, host.reply_rx, 0)),
            claim: host.claim,
            latest: Mutex::new(None),
            initial: Core::new(cfg).snapshot(),
            applied: loop_handle.applied(),
            stats: loop_handle.stats_cell(),
            telem_dropped: host.telem_dropped,
            can_dropped: host.can_dropped,
            live,
            stopping: stop.clone(),
            started: Instant::now(),
            estop: estop.clone(),
            latch: latch.clone(),
            period: Duration::from_nanos(rtc.period_ns),
        });
        let hk = Housekeeping {
            telem_rx: host.telem_rx,
            snap_rx: host.snap_rx,
            csv,
            can_rx: host.can_rx,
            sink,
            capture: opts.capture,
            notify: opts.notify,
            heartbeat: loop_handle.heartbeat(),
            latest: control.clone(),
            stop: hk_stop.clone(),
            latch: latch.map(|f| LatchKeeper::new(f, estop.clone())),
            drive_events_rx: host.drive_events_rx,
            drive_events_dropped: host.drive_events_dropped,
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
    /// [`SAFE_STOP_TICKS`](super::SAFE_STOP_TICKS) periods and ends. Returns at once.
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

    /// Stops the loop (after [`SAFE_STOP_TICKS`](super::SAFE_STOP_TICKS) periods of zero-torque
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
