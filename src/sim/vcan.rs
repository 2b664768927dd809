//! `proxgrip-sim run`: the simulated gripper as its own process on a
//! SocketCAN interface (vcan0 for HIL tests): two motor drives and two
//! fingertip sensor boards, exactly per `docs/can/proxgrip.dbc`.
//!
//! The socket's kernel filter passes only the two `MotorCommandN` IDs (and
//! the SYNC in `[cycle] mode = "sync"`); the real-time loop
//! ([`super::realtime::spawn_with`]) integrates the plant at the control
//! period (or on each SYNC), sends `SensorSampleN` every tick and
//! `MotorFeedbackN` every `feedback_divider`-th tick. The optional control socket
//! ([`super::control`]) injects faults at run time and reports the ground
//! truth. See `docs/hil.md`.

use super::control::{self, ControlServer, SimReport};
use super::node::{SimFaults, SimFaultsError};
use super::realtime::{self, GripperThread, SimOptions};
use crate::can::socket::OpenError;
use crate::can::{Codec, Finger, MessageKind, SocketCanTransport};
use crate::config::Config;
use crate::rt::RtError;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Exit status: stopped by SIGTERM/SIGINT (or `exit_after`), report printed.
pub const EXIT_OK: u8 = 0;
/// Exit status: the loop died or the control socket failed.
pub const EXIT_RUNTIME: u8 = 1;
/// Exit status: bad arguments, configuration or faults.
pub const EXIT_USAGE: u8 = 2;
/// Exit status: the CAN interface cannot be opened.
pub const EXIT_NO_CAN: u8 = 3;

/// What `run` needs besides the configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct RunOptions {
    /// SocketCAN interface.
    pub iface: String,
    /// SCHED_FIFO priority of the simulator's loop.
    pub priority: i32,
    /// Drive feedback every n-th tick.
    pub feedback_divider: u32,
    /// Faults from the start.
    pub faults: SimFaults,
    /// Control socket path (JSON lines), if any.
    pub control_socket: Option<PathBuf>,
    /// Stop by itself after this long.
    pub exit_after: Option<Duration>,
}

/// Why `run` failed; [`RunError::exit_code`] is the process exit status.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A fault value out of bounds.
    #[error(transparent)]
    Faults(#[from] SimFaultsError),
    /// Bad option.
    #[error("{0}")]
    Usage(String),
    /// The interface could not be opened.
    #[error(transparent)]
    Open(#[from] OpenError),
    /// The loop could not start.
    #[error("real-time loop: {0}")]
    Rt(#[from] RtError),
    /// The control socket could not be set up.
    #[error("control socket {path}: {source}")]
    Control {
        /// Path.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// The loop stopped without being asked to.
    #[error("the simulator's real-time loop stopped unexpectedly")]
    LoopDied,
}

impl RunError {
    /// The process exit status for this error.
    pub fn exit_code(&self) -> u8 {
        match self {
            RunError::Faults(_) | RunError::Usage(_) => EXIT_USAGE,
            RunError::Open(_) => EXIT_NO_CAN,
            RunError::Rt(_) | RunError::Control { .. } | RunError::LoopDied => EXIT_RUNTIME,
        }
    }
}

/// The IDs the simulated drives receive: `MotorCommand0/1` of `codec`.
pub fn command_ids(codec: &Codec) -> [u16; 2] {
    [
        codec.id(MessageKind::MotorCommand(Finger::Right)),
        codec.id(MessageKind::MotorCommand(Finger::Left)),
    ]
}

/// Runs the simulated gripper on `opts.iface` until `stop` is set (by the
/// caller's signal handler) or `exit_after` passes; returns the final report.
pub fn run(cfg: &Config, opts: &RunOptions, stop: &AtomicBool) -> Result<SimReport, RunError> {
    opts.faults.validate()?;
    if !(1..=1000).contains(&opts.feedback_divider) {
        return Err(RunError::Usage(format!(
            "feedback divider {} out of range 1..=1000",
            opts.feedback_divider
        )));
    }
    let codec = Codec::from_config(&cfg.can);
    let mut ids = command_ids(&codec).to_vec();
    if cfg.cycle.mode == crate::daemon::cycle::CycleMode::Sync {
        // The nodes sample on the daemon's SYNC.
        ids.push(cfg.cycle.sync_cob_id);
    }
    if cfg.drive.protocol != crate::drive::DriveProtocol::Proxgrip {
        // CiA 402 drives: NMT, SYNC, RPDO1, SDO requests, the master's
        // heartbeat; MIT actuators: their command IDs.
        ids = cfg.drive.drive_rx_ids(cfg.cycle.sync_cob_id);
    }
    let transport = SocketCanTransport::open(&opts.iface, &ids)?;
    let period_ms = cfg.control.period * 1e3;
    tracing::info!(
        iface = %opts.iface,
        base_id = format_args!("{:#x}", cfg.can.base_id),
        period_ms,
        feedback_every_ms = period_ms * f64::from(opts.feedback_divider),
        cycle = ?cfg.cycle.mode,
        sync_cob_id = format_args!("{:#x}", cfg.cycle.sync_cob_id),
        command_watchdog_ms = cfg.can.command_watchdog_ms,
        stiffness = cfg.object.stiffness,
        width = cfg.object.width,
        center = cfg.object.center,
        drive_protocol = cfg.drive.protocol.name(),
        "simulated gripper: drives 0/1 and sensors 0/1 on the bus"
    );
    if opts.faults.any() {
        tracing::warn!(faults = ?opts.faults, "faults injected from the start");
    }
    let g = Arc::new(realtime::spawn_with(
        cfg,
        transport,
        SimOptions {
            priority: opts.priority,
            feedback_divider: opts.feedback_divider,
            faults: opts.faults,
            // A separate process standing in for hardware: never on the
            // daemon's loop CPU, in either cycle mode.
            cpu: cfg.rt.cpu.and_then(crate::rt::sched::other_cpu),
        },
    )?);
    let server = match &opts.control_socket {
        Some(p) => Some(ControlServer::start(p, g.clone()).map_err(|source| {
            g.handle.request_stop();
            RunError::Control {
                path: p.clone(),
                source,
            }
        })?),
        None => None,
    };
    let t0 = Instant::now();
    let mut seen = [None; 2];
    let mut died = false;
    while !stop.load(Ordering::Relaxed) && opts.exit_after.is_none_or(|d| t0.elapsed() < d) {
        if g.handle.is_finished() {
            died = true;
            break;
        }
        log_events(&g, &mut seen);
        std::thread::sleep(Duration::from_millis(20));
    }
    drop(server);
    let last = control::report(&g);
    g.handle.request_stop();
    let g = Arc::try_unwrap(g).map_err(|_| RunError::LoopDied)?;
    let joined = g.handle.join();
    if died || joined.is_err() {
        return Err(RunError::LoopDied);
    }
    tracing::info!(
        ticks = last.loop_ticks,
        overruns = last.loop_overruns,
        commands = last.commands,
        rejected = last.rejected,
        watchdog_trips = last.watchdog_trips,
        tx = last.bus.tx_ok,
        "simulated gripper stopped"
    );
    Ok(last)
}

fn log_events(g: &GripperThread, seen: &mut [Option<realtime::TripEvent>; 2]) {
    let b = g.bus.lock().unwrap_or_else(|p| p.into_inner());
    for (j, s) in seen.iter_mut().enumerate() {
        let t = b.last_trip(j);
        if t != *s {
            if let Some(t) = t {
                let after = t
                    .last_command_ns
                    .map(|c| (t.at_ns.saturating_sub(c)) as f64 * 1e-6);
                tracing::info!(drive = j, after_last_command_ms = ?after, "drive watchdog tripped: zero torque");
            }
            *s = t;
        }
    }
}
