//! The sans-IO daemon core: grasp state machine, controller and safety
//! supervisor as plain functions of (time, received frames, commands).
//!
//! Call order, every period (the RT runtime, the in-process simulator and the
//! tests are three drivers of it):
//! 1. [`Core::handle_frame`] for each received frame, [`Core::handle_bus_state`]
//!    when the bus state changes;
//! 2. [`Core::handle_command`] for each client command (take effect at this
//!    tick boundary);
//! 3. [`Core::tick`] once: supervises, steps the controller and returns the
//!    frames to send plus one telemetry record.
//!
//! No clock, socket, lock or allocation inside: `now_ns` is passed in.
//!
//! The finger drives, whatever `[drive] protocol`: one
//! [`DriveBackend`](crate::drive::DriveBackend) per finger ([`DriveSet`]).
//! The core asks for "force F, enabled / disabled / quick stop / hold open"
//! and reads position, velocity, state and faults; it hands the backends
//! its [`Supervision`] (since when it has wanted torque, whether it wants it
//! now), and the protocol — including proxgrip's watchdog handshake, its
//! grace and the drive-side hold-open — lives in `crate::drive`. The core
//! keeps the gripper's own frames: the sensor samples, the `Status`
//! heartbeat and the E2E check of every frame on the gripper's ID block
//! (the proxgrip drive frames among them) before anything uses it. A drive
//! that is not ready (configuring, STO low, DC bus off) is no fault: the
//! backend keeps trying, a grasp is refused with the reason, and
//! [`Snapshot::drives`] shows it.

use super::fault::{E2eWindow, Fault, FaultCode, FaultSet};
use crate::can::codec::{DaemonState, DaemonStatus, GraspPhase, SensorSample};
use crate::can::{BusState, Codec, DecodeError, DecodeStats, E2eMonitor, Frame, Message};
use crate::config::{Config, SafeState, SafetyConfig, StartPolicy};
use crate::control::mvdc::k_i_start;
use crate::control::stability::{self, Instability};
use crate::control::{
    GraspGains, Internals, Mvdc, Params, Phase, Sample, StartError, StuckMonitor,
};
use crate::drive::{
    DriveCommand, DriveEvent, DriveFault, DriveRequest, DriveSet, DriveState, FaultCause,
    Impedance, Supervision, TxFrames as DriveTx, TX_CAP,
};

/// A client command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// Start a grasp (from idle), optionally overriding F_d and D_pd.
    Grasp {
        /// F_d [N].
        f_d: Option<f64>,
        /// D_pd [N·s].
        d_pd: Option<f64>,
    },
    /// Open the fingers to the open position, then idle.
    Release,
    /// End the grasp and hold the fingers where they are.
    Stop,
    /// Emergency stop: zero torque at once, latched until cleared.
    EStop,
    /// Clear a latched fault once its cause is gone.
    ClearFault,
    /// Change the default F_d / D_pd (D_pd also applies to a running grasp).
    SetGains {
        /// F_d [N].
        f_d: Option<f64>,
        /// D_pd [N·s].
        d_pd: Option<f64>,
    },
}

/// Why a command was refused. Nothing changed.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum CommandError {
    /// Not all sensor and drive streams have arrived yet.
    #[error("not ready: waiting for sensor and drive frames")]
    NotReady,
    /// The command does not apply in the current state.
    #[error("not allowed in state {state}")]
    WrongState {
        /// Current state name.
        state: &'static str,
    },
    /// A parameter is out of range.
    #[error("{name} = {value} out of range: allowed {min}..={max}")]
    OutOfRange {
        /// Parameter.
        name: &'static str,
        /// Requested.
        value: f64,
        /// Lowest allowed.
        min: f64,
        /// Highest allowed.
        max: f64,
    },
    /// The controller could not start (e.g. no object in O-ToF range).
    #[error("cannot start grasp: {0}")]
    Start(StartError),
    /// The fault's cause is still present.
    #[error("fault {0:?} persists")]
    FaultPersists(FaultCode),
    /// A finger drive cannot take a grasp now (configuring, power stage off,
    /// faulted); the backend keeps trying.
    #[error("drive of finger {finger} not ready: {reason}")]
    DriveNotReady {
        /// Finger index.
        finger: u8,
        /// Why (the drive's state text).
        reason: &'static str,
    },
    /// The F_d would make the impedance law unstable at `control.period`
    /// at the K_i,init it allows (2·F_d / `safety.min_object_width`).
    #[error("{name} = {value} refused: the impedance law at K_i,init up to {k_i} N/m would be unstable: {detail}")]
    Unstable {
        /// Parameter.
        name: &'static str,
        /// Requested.
        value: f64,
        /// The largest K_i,init it allows [N/m].
        k_i: f64,
        /// The eigenvalue, the period and the growth.
        detail: Instability,
    },
    /// The measured object width is below `safety.min_object_width`.
    #[error("cannot start grasp: measured object width W = {width} m is below safety.min_object_width = {min} m")]
    NarrowObject {
        /// W = (x₁ − x₂) − (l₁ + l₂) [m].
        width: f64,
        /// The configured minimum [m].
        min: f64,
    },
}

/// Name of a state, as the API reports it.
pub fn state_name(s: DaemonState) -> &'static str {
    match s {
        DaemonState::Idle => "idle",
        DaemonState::Approaching => "approaching",
        DaemonState::Contact => "contact",
        DaemonState::Holding => "holding",
        DaemonState::Releasing => "releasing",
        DaemonState::Fault => "fault",
    }
}

/// Counters kept by the core (monotonic since start); the API's `counters`.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Counters {
    /// Ticks run.
    pub ticks: u64,
    /// Frames handed to `handle_frame`.
    pub rx_frames: u64,
    /// Decode outcomes.
    pub decode: DecodeStats,
    /// Bad frames on our IDs (any decode error but a foreign ID).
    pub bad_frames: u64,
    /// Frames on a drive backend's IDs it could not use (short or
    /// malformed PDO, heartbeat, EMCY or SDO answer), both fingers; 0 with
    /// proxgrip drives, whose frames count in `bad_frames`.
    pub drive_bad_frames: u64,
    /// Frames of our command/status IDs sent by another node.
    pub foreign_master: u64,
    /// Frames reported lost by counter gaps.
    pub lost_frames: u64,
    /// Faults latched, per [`FaultCode::index`] (each cause counted when it
    /// joins the set of active causes).
    #[serde(serialize_with = "super::fault::serialize_fault_counts")]
    pub faults: [u64; FaultCode::COUNT],
    /// Ticks on which a force command was clamped to the limit.
    pub force_clamped: u64,
    /// Commands accepted.
    pub commands_ok: u64,
    /// Commands refused.
    pub commands_rejected: u64,
    /// Sensor clock re-anchorings (drift or reset of a sensor's time base).
    pub clock_resyncs: u64,
    /// Grasps started.
    pub grasps: u64,
    /// Grasps given up because no contact came within `safety.approach_timeout_ms`.
    pub approach_timeouts: u64,
    /// Commands whose deadline had passed when the loop took them (not executed).
    pub commands_expired: u64,
    /// Sensor samples flagged `RliSaturated` (ξ clipped at the receiver's top).
    pub rli_saturated: u64,
    /// Sensor samples flagged `TofBelowMin` (object nearer than the O-ToF's minimum range).
    pub tof_below_min: u64,
    /// Sensor frames rejected because their SampleTime went backwards or
    /// jumped (docs/can-protocol.md, "Sample time"); not used as samples.
    pub stale_samples: u64,
    /// Controller steps in which the sample gate held a ξ or l value (or
    /// rejected the encoder values): `control::plausibility`.
    pub held_samples: u64,
}

/// One tick's state, for telemetry. `Copy`, fixed size.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Record {
    /// Loop time [ns].
    pub t_ns: u64,
    /// State.
    pub state: u8,
    /// Fault code (0 none): `estop` while an e-stop is latched, else the first fault.
    pub fault: u8,
    /// Every latched cause, [`FaultSet::bits`].
    pub causes: u32,
    /// x_j [m].
    pub x: [f64; 2],
    /// ẋ_j [m/s].
    pub v: [f64; 2],
    /// ξ_j.
    pub xi: [f64; 2],
    /// l_j [m].
    pub l: [f64; 2],
    /// Force commands u_j [N].
    pub u: [f64; 2],
    /// Controller internals (zero when not grasping).
    pub c: Internals,
}

/// Most frames one tick sends: a status and, per finger, what its drive
/// backend queues.
pub const TX_FRAMES_MAX: usize = 1 + 2 * TX_CAP;

/// Frames to send this tick: the drive backends' frames and a status.
#[derive(Debug, Clone, Copy)]
pub struct TxFrames {
    frames: [Option<Frame>; TX_FRAMES_MAX],
}

impl Default for TxFrames {
    fn default() -> Self {
        Self {
            frames: [None; TX_FRAMES_MAX],
        }
    }
}

impl TxFrames {
    fn push(&mut self, f: Frame) {
        if let Some(slot) = self.frames.iter_mut().find(|s| s.is_none()) {
            *slot = Some(f);
        }
    }

    /// The frames, in send order.
    pub fn iter(&self) -> impl Iterator<Item = &Frame> {
        self.frames.iter().flatten()
    }
}

/// Outcome of the current or last grasp.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct GraspReport {
    /// Loop time the grasp started [ns].
    pub start_ns: u64,
    /// Loop time f_pd first became active (l₁ + l₂ ≤ ε) [ns].
    pub contact_ns: Option<u64>,
    /// Loop time the fingers came to rest [ns].
    pub holding_ns: Option<u64>,
    /// W measured at start [m].
    pub width: f64,
    /// K_i,init [N/m].
    pub k_i_init: f64,
    /// Gains of this grasp.
    pub f_d: f64,
    /// Gains of this grasp.
    pub d_pd: f64,
    /// K_i now (or when the grasp ended) [N/m].
    pub k_i: f64,
    /// Estimated sinkage W − (x₁ − x₂) [m] (≥ 0).
    pub sinkage: f64,
    /// Estimated grasp force K_i·(x_v1 − x) magnitude, mean of both fingers [N].
    pub force: f64,
}

/// One finger drive as the API reports it.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct DriveView {
    /// The backend's state now; `None` before the core's first look at it.
    pub state: Option<DriveState>,
    /// The drive fault latched with the daemon's `drive_fault` (cause and
    /// code: 0x603F or the EMCY code, the MIT error byte; 0 for proxgrip's
    /// status bits), kept until `clear`.
    pub latched: Option<DriveFault>,
}

/// A drive as the API's `status` shows it (`DriveView::report`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct DriveReport {
    /// `"enabled"`, `"ready"`, `"quick_stop"`, `"not_ready"` or `"fault"`.
    pub state: &'static str,
    /// "drive not ready: …" or the fault's meaning; `None` when all is well.
    pub text: Option<&'static str>,
    /// The latched (else current) fault's cause.
    pub cause: Option<&'static str>,
    /// Its code: 0x603F / EMCY code (CiA 402), error byte or °C (MIT), 0
    /// (proxgrip).
    pub code: Option<u32>,
}

impl DriveView {
    /// The API's view; `None` before the core's first look at the drive.
    pub fn report(&self) -> Option<DriveReport> {
        let state = self.state?;
        let fault = self.latched.or(match state {
            DriveState::Fault(f) => Some(f),
            _ => None,
        });
        Some(DriveReport {
            state: match state {
                DriveState::Enabled => "enabled",
                DriveState::Ready => "ready",
                DriveState::QuickStopActive => "quick_stop",
                DriveState::NotReady(_) => "not_ready",
                DriveState::Fault(_) => "fault",
            },
            text: self.text(),
            cause: fault.map(|f| f.cause.name()),
            code: fault.map(|f| f.code),
        })
    }

    /// "drive not ready: …", the fault text, or `None` when all is well.
    pub fn text(&self) -> Option<&'static str> {
        match (self.latched, self.state) {
            (Some(f), _) | (None, Some(DriveState::Fault(f))) => Some(f.text()),
            (None, Some(DriveState::NotReady(n))) => Some(n.text()),
            _ => None,
        }
    }
}

/// What the API reports; published by the runtime at a low rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Snapshot {
    /// Loop time [ns].
    pub t_ns: u64,
    /// State.
    pub state: DaemonState,
    /// The first fault latched (with its time and finger), kept until clear.
    pub fault: Option<Fault>,
    /// Every cause latched now.
    pub causes: FaultSet,
    /// All streams seen.
    pub ready: bool,
    /// Bus state.
    pub bus: BusState,
    /// Last telemetry record.
    pub record: Record,
    /// Default gains for the next grasp.
    pub gains: GraspGains,
    /// Current or last grasp.
    pub grasp: Option<GraspReport>,
    /// Counters.
    pub counters: Counters,
    /// The finger drives.
    pub drives: [DriveView; 2],
}

/// Maps a sensor's wrapping 16-bit µs sample time into the loop's ns time base.
///
/// The 16-bit time wraps every 65.536 ms, so "backwards" and "far forward"
/// alias; the receive time tells them apart. A frame whose sample time did
/// not advance, or advanced more than the receive time did plus a slack
/// (`slack_ns`), is stale (an old or replayed frame) and rejected: it
/// is not a sample. Only evidence moves the time base: `RESYNC_FRAMES`
/// rejected frames in a row that advance consistently among themselves (a
/// rebooted sensor's new clock) re-anchor it. Slow drift re-anchors too.
#[derive(Debug, Clone, Copy, Default)]
struct SampleClock {
    /// How much more a sample time may advance than its receive time did:
    /// a latency that shrank from one frame to the next [ns].
    slack_ns: u64,
    anchored: bool,
    last_raw: u16,
    last_rx_ns: u64,
    offset_ns: i128,
    unwrapped_us: u64,
    /// Rejected frames in a row that agree with each other, and the last of them.
    rejected: u32,
    rejected_raw: u16,
    rejected_rx_ns: u64,
}

/// The least slack of [`SampleClock`] [ns]; the slack is a tenth of the
/// sensor stream timeout above that (2 ms at the production 5 ms; 30 ms for
/// a slow VM's 300 ms). A 16-bit time 60 ms in the past reads as 5.5 ms
/// forward, which only a slack below ~5 ms can tell.
const CLOCK_SLACK_MIN_NS: u64 = 2_000_000;
/// Mapped sample time and receive time further apart than this re-anchor
/// the clock (drift between the sensor's and the host's clock) [ns].
const CLOCK_DRIFT_NS: i128 = 5_000_000;
/// Consistent rejected frames in a row that re-anchor the sample clock.
const RESYNC_FRAMES: u32 = 3;

impl SampleClock {
    /// A clock for a sensor stream with timeout `timeout_ns`.
    fn new(timeout_ns: u64) -> Self {
        Self {
            slack_ns: (timeout_ns / 10).max(CLOCK_SLACK_MIN_NS),
            ..Self::default()
        }
    }

    /// Whether `raw` at `rx_ns` plausibly follows `(prev_raw, prev_rx)`.
    fn follows(&self, prev_raw: u16, prev_rx: u64, raw: u16, rx_ns: u64) -> bool {
        let d_us = u64::from(raw.wrapping_sub(prev_raw));
        d_us > 0 && d_us * 1000 <= rx_ns.saturating_sub(prev_rx) + self.slack_ns
    }

    /// The sample time [ns] and whether the clock re-anchored, or `None` for
    /// a stale frame (rejected, see the type's documentation).
    fn map(&mut self, raw: u16, rx_ns: u64) -> Option<(u64, bool)> {
        let mut resync = false;
        if self.anchored && !self.follows(self.last_raw, self.last_rx_ns, raw, rx_ns) {
            let chained = self.rejected > 0
                && self.follows(self.rejected_raw, self.rejected_rx_ns, raw, rx_ns);
            self.rejected = if chained { self.rejected + 1 } else { 1 };
            self.rejected_raw = raw;
            self.rejected_rx_ns = rx_ns;
            if self.rejected < RESYNC_FRAMES {
                return None;
            }
            self.anchored = false;
            resync = true;
        }
        self.rejected = 0;
        if self.anchored {
            self.unwrapped_us += u64::from(raw.wrapping_sub(self.last_raw));
            let mapped = self.offset_ns + i128::from(self.unwrapped_us) * 1000;
            if (mapped - i128::from(rx_ns)).abs() > CLOCK_DRIFT_NS {
                self.anchored = false;
                resync = true;
            }
        }
        if !self.anchored {
            self.anchored = true;
            self.unwrapped_us = u64::from(raw);
            self.offset_ns = i128::from(rx_ns) - i128::from(self.unwrapped_us) * 1000;
        }
        self.last_raw = raw;
        self.last_rx_ns = rx_ns;
        let t = self.offset_ns + i128::from(self.unwrapped_us) * 1000;
        Some((t.max(0) as u64, resync))
    }
}

#[derive(Debug, Clone, Copy)]
struct SensorIn {
    msg: SensorSample,
    rx_ns: u64,
    t_ns: u64,
}

/// A drive backend's newest feedback, as the controller samples it.
#[derive(Debug, Clone, Copy)]
struct FeedbackIn {
    position: f64,
    velocity: f64,
    rx_ns: u64,
}

/// What [`Core::detect`] found: every cause present with its finger, and
/// the first that blocks a clear.
#[derive(Debug, Clone, Copy, Default)]
struct Detected {
    set: FaultSet,
    finger: [Option<u8>; FaultCode::COUNT],
    /// The first cause found that is not only a backend's latched fault
    /// its own reset may remove (those do not block a clear).
    blocking: Option<FaultCode>,
}

impl Detected {
    fn add(&mut self, code: FaultCode, finger: Option<usize>) {
        self.add_resettable(code, finger);
        self.blocking.get_or_insert(code);
    }

    /// A cause a clear's fault reset may remove.
    fn add_resettable(&mut self, code: FaultCode, finger: Option<usize>) {
        if self.set.insert(code) {
            self.finger[code.index()] = finger.map(|j| j as u8);
        }
    }
}

/// For whom [`Core::detect`] judges.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Judge {
    /// The tick's supervision: backend faults wait out the post-clear grace.
    Tick,
    /// A `clear`: every fact, no grace; backend faults their reset may
    /// remove do not block ([`Detected::blocking`]).
    Clear,
}

/// The daemon core for one gripper.
#[derive(Debug, Clone)]
pub struct Core {
    codec: Codec,
    e2e: E2eMonitor,
    ctrl: Mvdc,
    safety: SafetyConfig,
    travel: ([f64; 2], [f64; 2]),
    x_open: [f64; 2],
    sensor_timeout_ns: u64,
    feedback_timeout_ns: u64,
    status_period_ns: u64,
    drive_enable_timeout_ns: u64,
    /// One backend per finger.
    drives: DriveSet,
    /// Backend states as of the last frame or tick.
    drive_state: [Option<DriveState>; 2],
    /// The backends' own feedback timeouts ran out ([`crate::drive::DriveFeedback::stale`]).
    drive_stale: [bool; 2],
    /// Drive fault details latched with `drive_fault`, until clear.
    drive_latched: [Option<DriveFault>; 2],
    /// A fault-reset pulse for the backends at the next tick (`clear`).
    drive_reset: bool,
    /// Since when backend faults are given time to clear after a reset
    /// ([`DriveSet::fault_reset_grace`]).
    drive_reset_since: Option<u64>,
    /// [`Supervision::enable_epoch`]: bumped by a clear that restarts the
    /// drives' enable timers.
    drive_epoch: u32,
    /// Which finger's events [`Core::pop_drive_event`] looks at first.
    event_turn: usize,

    state: DaemonState,
    fault: Option<Fault>,
    causes: FaultSet,
    /// `safety.start_policy = "disabled"`: zero torque until the first motion command.
    limp: bool,
    bus: BusState,
    sensors: [Option<SensorIn>; 2],
    feedback: [Option<FeedbackIn>; 2],
    clocks: [SampleClock; 2],
    monitor: StuckMonitor,
    /// Since when the core has wanted torque ([`Supervision::armed_since`]):
    /// readiness, restarted by a clear and the end of the start policy
    /// "disabled".
    ready_since_ns: Option<u64>,
    gains: GraspGains,
    hold_target: [f64; 2],
    settle_since_ns: Option<u64>,
    grasp: Option<GraspReport>,
    /// Bad frames on our IDs (`e2e_errors`).
    e2e_window: E2eWindow,
    /// Rolling counter of the `Status` stream.
    status_counter: u8,
    next_status_ns: u64,
    counters: Counters,
    last: Record,
}

impl Core {
    /// A core for a validated configuration, idle, waiting for the bus.
    pub fn new(cfg: &Config) -> Self {
        let ms = |v: f64| (v * 1e6) as u64;
        let d = &cfg.control.deformation;
        Self {
            codec: Codec::from_config(&cfg.can),
            e2e: E2eMonitor::new(),
            ctrl: Mvdc::new(Params::from_config(cfg)),
            safety: cfg.safety.clone(),
            travel: (cfg.gripper.travel_min, cfg.gripper.travel_max),
            x_open: cfg.gripper.x_init,
            sensor_timeout_ns: ms(cfg.can.sensor_timeout_ms),
            feedback_timeout_ns: ms(cfg.can.feedback_timeout_ms),
            status_period_ns: ms(cfg.can.status_period_ms),
            drive_enable_timeout_ns: ms(cfg.safety.drive_enable_timeout_ms),
            drives: DriveSet::from_config(cfg),
            drive_state: [None; 2],
            drive_stale: [false; 2],
            drive_latched: [None; 2],
            drive_reset: false,
            drive_reset_since: None,
            drive_epoch: 0,
            event_turn: 0,
            state: DaemonState::Idle,
            fault: None,
            causes: FaultSet::EMPTY,
            limp: cfg.safety.start_policy == StartPolicy::Disabled,
            bus: BusState::ErrorActive,
            sensors: [None; 2],
            feedback: [None; 2],
            clocks: [SampleClock::new(ms(cfg.can.sensor_timeout_ms)); 2],
            monitor: StuckMonitor::new(cfg),
            ready_since_ns: None,
            gains: GraspGains {
                f_d: d.f_d,
                d_pd: d.d_pd,
            },
            hold_target: cfg.gripper.x_init,
            settle_since_ns: None,
            grasp: None,
            e2e_window: E2eWindow::new(
                cfg.safety.e2e_error_threshold,
                ms(cfg.safety.e2e_window_ms),
            ),
            status_counter: 0,
            next_status_ns: 0,
            counters: Counters::default(),
            last: Record::default(),
        }
    }

    /// The codec (IDs of this gripper).
    pub fn codec(&self) -> &Codec {
        &self.codec
    }

    /// Current state.
    pub fn state(&self) -> DaemonState {
        self.state
    }

    /// The first fault latched (kept until clear).
    pub fn fault(&self) -> Option<Fault> {
        self.fault
    }

    /// Every cause latched now.
    pub fn causes(&self) -> FaultSet {
        self.causes
    }

    /// Starts latched in an e-stop, as after a restart that found the
    /// persisted latch: zero torque until `clear`.
    pub fn restore_estop(&mut self, now_ns: u64) {
        self.latch(now_ns, FaultCode::EStop, None);
    }

    /// The code the bus and the telemetry report: `estop` while one is
    /// latched (it decides the drives' state), else the first fault.
    fn reported_code(&self) -> u8 {
        if self.causes.contains(FaultCode::EStop) {
            FaultCode::EStop.code()
        } else {
            self.fault.map_or(0, |f| f.code.code())
        }
    }

    /// Counts a command the loop refused because its deadline had passed.
    pub fn note_expired(&mut self) {
        self.counters.commands_expired += 1;
        self.counters.commands_rejected += 1;
    }

    /// Frames for an orderly exit: both drives disabled at zero torque. The
    /// runtime sends them for a few periods before the loop ends, so the
    /// drives stop at once instead of holding the last force until their
    /// watchdog trips.
    pub fn safe_stop(&mut self, now_ns: u64) -> (TxFrames, Record) {
        self.ctrl.stop();
        let mut out = TxFrames::default();
        let stop = self.drives.stop_request();
        let sup = self.supervision();
        for j in 0..2 {
            let mut tx = DriveTx::new();
            self.drives.supervise(j, now_ns, &sup);
            self.drives.poll(j, now_ns, &stop, &mut tx);
            tx.iter().for_each(|f| out.push(*f));
        }
        self.last.t_ns = now_ns;
        self.last.state = self.state as u8;
        self.last.fault = self.reported_code();
        self.last.causes = self.causes.bits();
        self.last.u = [0.0; 2];
        (out, self.last)
    }

    /// All four input streams have arrived at least once.
    pub fn ready(&self) -> bool {
        self.ready_since_ns.is_some()
    }

    /// Counters.
    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// Current or last grasp.
    pub fn grasp(&self) -> Option<GraspReport> {
        self.grasp
    }

    /// Everything the API reports.
    pub fn snapshot(&self) -> Snapshot {
        Snapshot {
            t_ns: self.last.t_ns,
            state: self.state,
            fault: self.fault,
            causes: self.causes,
            ready: self.ready(),
            bus: self.bus,
            record: self.last,
            gains: self.gains,
            grasp: self.grasp,
            counters: self.counters,
            drives: [0, 1].map(|j| DriveView {
                state: self.drive_state[j],
                latched: self.drive_latched[j],
            }),
        }
    }

    /// Whether the drives need the cycle's SYNC (CiA 402) also while the
    /// loop stops (their commands act at the SYNC).
    pub fn drives_need_sync(&self) -> bool {
        self.drives.needs_sync()
    }

    /// The drive backends.
    pub fn drive_set(&self) -> &DriveSet {
        &self.drives
    }

    /// The oldest queued event of a drive backend, with its finger: the RT
    /// loop moves them to a ring, a non-RT thread logs them
    /// ([`DriveEvent::log`]). Copies only.
    pub fn pop_drive_event(&mut self) -> Option<(usize, DriveEvent)> {
        for k in 0..2 {
            let j = (self.event_turn + k) % 2;
            if let Some(e) = self.drives.pop_event(j) {
                self.event_turn = (j + 1) % 2;
                return Some((j, e));
            }
        }
        None
    }

    /// What the core wants of the drives now, for their own supervision.
    fn supervision(&self) -> Supervision {
        Supervision {
            armed_since: self.ready_since_ns,
            expect_enabled: !(self.limp && self.state == DaemonState::Idle),
            enable_epoch: self.drive_epoch,
        }
    }

    /// Takes the backends' feedback at `now_ns` into the core's view of
    /// finger j: no feedback (yet, or after a re-configuration) is no sample.
    fn refresh_drive(&mut self, j: usize, now_ns: u64) {
        let sup = self.supervision();
        self.drives.supervise(j, now_ns, &sup);
        let fb = self.drives.feedback(j);
        self.drive_state[j] = Some(fb.state);
        self.drive_stale[j] = fb.stale;
        self.feedback[j] = (fb.stamp_ns != 0).then_some(FeedbackIn {
            position: fb.position,
            velocity: fb.velocity,
            rx_ns: fb.stamp_ns,
        });
    }

    /// After a change of the supervision between cycles (a clear, the end
    /// of the start policy "disabled"): the states of backends that depend
    /// on it, at `now_ns`. The others' views stay as they are.
    fn refresh_supervised(&mut self, now_ns: u64) {
        if self.drives.supervised() {
            for j in 0..2 {
                self.refresh_drive(j, now_ns);
            }
        }
    }

    /// All four streams have arrived: ready from now on.
    fn check_ready(&mut self, now_ns: u64) {
        if self.ready_since_ns.is_none()
            && self.sensors.iter().all(Option::is_some)
            && self.feedback.iter().all(Option::is_some)
        {
            self.ready_since_ns = Some(now_ns);
            // Hold where the fingers are: a daemon restarted mid-grasp
            // must not open them and drop the object. `release` opens.
            self.hold_target = self.positions().unwrap_or(self.x_open);
        }
    }

    /// Takes one received frame (its timestamp is the receive time).
    ///
    /// A frame on the gripper's ID block (sensors, proxgrip drives, our
    /// own IDs) is E2E-checked and decoded first; a drive feedback that
    /// passes goes to the backends. Any other frame is offered to the
    /// backends first (CiA 402 and MIT IDs lie outside the block:
    /// validated), then counted as foreign or bad.
    pub fn handle_frame(&mut self, now_ns: u64, frame: &Frame) {
        self.counters.rx_frames += 1;
        let on_block = u16::try_from(frame.raw_id())
            .ok()
            .and_then(|id| self.codec.kind_of(id))
            .is_some();
        if !on_block {
            if let Some(j) = self.drives.on_frame(now_ns, frame) {
                self.refresh_drive(j, now_ns);
                self.check_ready(now_ns);
                return;
            }
        }
        let result = self.codec.decode_checked(frame, &mut self.e2e);
        self.counters.decode.record(&result);
        let rx_ns = match frame.timestamp_ns() {
            0 => now_ns,
            t => t,
        };
        match result {
            Ok(d) => {
                self.counters.lost_frames += u64::from(d.lost);
                match d.message {
                    Message::SensorSample(f, s) => {
                        let j = f.index();
                        self.counters.rli_saturated += u64::from(s.rli_saturated);
                        self.counters.tof_below_min += u64::from(s.tof_below_min);
                        match self.clocks[j].map(s.sample_time_us, rx_ns) {
                            Some((t_ns, resync)) => {
                                self.counters.clock_resyncs += u64::from(resync);
                                self.sensors[j] = Some(SensorIn {
                                    msg: s,
                                    rx_ns,
                                    t_ns,
                                });
                            }
                            None => self.counters.stale_samples += 1,
                        }
                    }
                    Message::MotorFeedback(..) => match self.drives.on_frame(now_ns, frame) {
                        Some(j) => self.refresh_drive(j, now_ns),
                        // proxgrip feedback while the drives speak another
                        // protocol: a misconfigured node; never a sample.
                        None => self.counters.bad_frames += 1,
                    },
                    Message::MotorCommand(..) | Message::Status(_) => {
                        // Another node speaks with our master IDs: a misconfigured bus.
                        self.counters.foreign_master += 1;
                        self.e2e_error(now_ns);
                    }
                }
                self.check_ready(now_ns);
            }
            Err(DecodeError::UnknownId { .. }) => {} // another device on a shared bus
            // The start-up backlog (frames queued between opening the socket
            // and the first tick) may have overflowed the socket: frames
            // dropped here, not on the bus. Before the first tick a counter
            // jump or repeat only resyncs its stream (the checker already
            // took the new counter) and counts as lost, not as an E2E error;
            // checksum, DLC and range errors still count. Nothing is
            // commanded before the first tick. (A restart in the guest
            // latched e2e_errors at start-up: 186 ms from open to the loop.)
            Err(DecodeError::CounterJump { .. } | DecodeError::Repeated { .. })
                if self.counters.ticks == 0 =>
            {
                self.counters.lost_frames += 1;
            }
            Err(_) => {
                self.counters.bad_frames += 1;
                self.e2e_error(now_ns);
            }
        }
    }

    fn e2e_error(&mut self, now_ns: u64) {
        self.e2e_window.record(now_ns);
    }

    /// Takes a bus state change reported by the transport.
    pub fn handle_bus_state(&mut self, state: BusState) {
        self.bus = state;
    }

    /// How far apart the newest sensor and feedback frames were received [s].
    fn frame_skew_s(&self) -> f64 {
        let mut skew = 0u64;
        for j in 0..2 {
            if let (Some(s), Some(f)) = (self.sensors[j], self.feedback[j]) {
                skew = skew.max(s.rx_ns.abs_diff(f.rx_ns));
            }
        }
        skew as f64 * 1e-9
    }

    fn positions(&self) -> Option<[f64; 2]> {
        match (&self.feedback[0], &self.feedback[1]) {
            (Some(a), Some(b)) => Some([a.position, b.position]),
            _ => None,
        }
    }

    /// The controller sample from the latest frames.
    fn sample(&self) -> Option<Sample> {
        let (s0, s1) = (self.sensors[0]?, self.sensors[1]?);
        let (f0, f1) = (self.feedback[0]?, self.feedback[1]?);
        let t_xi = [s0.t_ns as f64 * 1e-9, s1.t_ns as f64 * 1e-9];
        Some(Sample {
            t: t_xi[0].max(t_xi[1]),
            t_xi,
            x: [f0.position, f1.position],
            v: [f0.velocity, f1.velocity],
            xi: [s0.msg.rli, s1.msg.rli],
            l: [s0.msg.tof, s1.msg.tof],
            l_valid: [!s0.msg.tof_out_of_range, !s1.msg.tof_out_of_range],
        })
    }

    /// Takes one client command; effective at the next tick.
    pub fn handle_command(&mut self, now_ns: u64, cmd: Command) -> Result<(), CommandError> {
        let r = self.command(now_ns, cmd);
        if r.is_ok() {
            self.counters.commands_ok += 1;
        } else {
            self.counters.commands_rejected += 1;
        }
        r
    }

    fn check_gain(
        name: &'static str,
        v: f64,
        min: f64,
        max: f64,
        open_min: bool,
    ) -> Result<f64, CommandError> {
        let ok = v.is_finite() && v <= max && if open_min { v > min } else { v >= min };
        if ok {
            Ok(v)
        } else {
            Err(CommandError::OutOfRange {
                name,
                value: v,
                min,
                max,
            })
        }
    }

    fn resolve_gains(
        &self,
        f_d: Option<f64>,
        d_pd: Option<f64>,
    ) -> Result<GraspGains, CommandError> {
        let f_d = match f_d {
            Some(v) => {
                let v = Self::check_gain("f_d", v, 0.0, self.safety.f_d_max, true)?;
                // The load check covers f_d_max; this guards a Core built from
                // an unchecked Config. D_pd is in no eigenvalue: not checked.
                let p = self.ctrl.params();
                let k_i = k_i_start(v, self.safety.min_object_width, p.k_i_floor);
                stability::impedance(p.m, p.zeta, k_i, p.period).map_err(|detail| {
                    CommandError::Unstable {
                        name: "f_d",
                        value: v,
                        k_i,
                        detail,
                    }
                })?;
                v
            }
            None => self.gains.f_d,
        };
        let d_pd = match d_pd {
            Some(v) => Self::check_gain("d_pd", v, 0.0, self.safety.d_pd_max, false)?,
            None => self.gains.d_pd,
        };
        Ok(GraspGains { f_d, d_pd })
    }

    fn command(&mut self, now_ns: u64, cmd: Command) -> Result<(), CommandError> {
        let wrong = |s| CommandError::WrongState {
            state: state_name(s),
        };
        match cmd {
            Command::EStop => {
                // Always wins: recorded and zero torque even with another fault latched.
                self.latch(now_ns, FaultCode::EStop, None);
                Ok(())
            }
            Command::ClearFault => {
                if self.fault.is_none() {
                    // A failed drive start-up is not latched (no torque was
                    // ever possible), but `clear` is how the operator retries
                    // it (the only way with `retry_ms = 0`).
                    let failed_startup = self.drive_state.iter().any(|s| {
                        matches!(s, Some(DriveState::Fault(f)) if f.cause == FaultCause::Configuration)
                    });
                    if failed_startup {
                        self.drive_reset = true;
                        return Ok(());
                    }
                    return Err(wrong(self.state));
                }
                // The clear re-arms the drives: a backend with a re-enable
                // grace (proxgrip's watchdog handshake) restarts it from
                // here, and the fault re-latches if the drive does not come
                // back within it.
                let saved = self.ready_since_ns;
                self.ready_since_ns = saved.map(|_| now_ns);
                // Drives commanded enabled in the hold-open safe state keep
                // their enable timers: a drive still not enabling blocks the
                // clear. With zero force nothing was commanded on; the timers
                // restart with the enable that follows the clear.
                let saved_epoch = self.drive_epoch;
                if self.safety.safe_state != SafeState::HoldOpen
                    || self.causes.contains(FaultCode::EStop)
                {
                    self.drive_epoch = self.drive_epoch.wrapping_add(1);
                }
                self.refresh_supervised(now_ns);
                // Refused while any cause is present (E2E errors count until
                // their window expires), judged on the facts: no post-clear
                // grace, and a backend fault blocks unless the backend's own
                // reset may remove it. The causes that are gone leave the
                // set, so `status` shows what still blocks. An e-stop is a
                // request, not a condition: only a clear that succeeds ends
                // it, so a refused clear never lets the drives out of zero
                // torque. A refused clear changes nothing else: no reset
                // goes to the backends, no present cause leaves the set.
                let present = self.detect(now_ns, Judge::Clear);
                if let Some(code) = present.blocking {
                    self.ready_since_ns = saved;
                    self.drive_epoch = saved_epoch;
                    self.refresh_supervised(now_ns);
                    let estop = self.causes.contains(FaultCode::EStop);
                    self.causes = self.causes.intersection(present.set);
                    if estop {
                        self.causes.insert(FaultCode::EStop);
                    }
                    for c in present.set.iter() {
                        if self.causes.insert(c) {
                            self.counters.faults[c.index()] += 1;
                        }
                    }
                    return Err(CommandError::FaultPersists(code));
                }
                // The backends' fault reset (CiA 402: controlword bit 7
                // edge; a lost drive is configured again; MIT: the latched
                // fault; proxgrip has none), and where it acts later, time
                // for it to act before their faults count again.
                self.drive_reset = true;
                if self.drives.fault_reset_grace() {
                    self.drive_reset_since = Some(now_ns);
                }
                self.e2e_window.reset();
                self.fault = None;
                self.causes = FaultSet::EMPTY;
                self.drive_latched = [None; 2];
                // The start policy "disabled" outlives a clear: the drives
                // stay at zero torque until a motion command.
                self.state = DaemonState::Idle;
                self.refresh_supervised(now_ns);
                self.hold_target = self.positions().unwrap_or(self.x_open);
                Ok(())
            }
            Command::SetGains { f_d, d_pd } => {
                let g = self.resolve_gains(f_d, d_pd)?;
                if d_pd.is_some() {
                    // Validated above, so the controller accepts it.
                    let _ = self.ctrl.set_d_pd(g.d_pd);
                    if let Some(r) = &mut self.grasp {
                        r.d_pd = g.d_pd;
                    }
                }
                self.gains = g;
                Ok(())
            }
            Command::Grasp { f_d, d_pd } => {
                if self.state != DaemonState::Idle {
                    return Err(wrong(self.state));
                }
                if !self.ready() {
                    return Err(CommandError::NotReady);
                }
                for (j, st) in self.drive_state.iter().enumerate() {
                    match st {
                        Some(DriveState::Ready | DriveState::Enabled) => {}
                        Some(s) => {
                            return Err(CommandError::DriveNotReady {
                                finger: j as u8,
                                reason: DriveView {
                                    state: Some(*s),
                                    latched: None,
                                }
                                .text()
                                .unwrap_or("quick stop active"),
                            })
                        }
                        None => return Err(CommandError::NotReady),
                    }
                }
                let g = self.resolve_gains(f_d, d_pd)?;
                let s = self.sample().ok_or(CommandError::NotReady)?;
                // A reading below the O-ToF's minimum range is at most that
                // range: W comes out too wide, K_i,init = 2·F_d/W too low, the
                // grasp softer (the safe direction); so it may start, e.g.
                // to take over an object a restarted daemon holds.
                let width = self.ctrl.start(&s, g).map_err(CommandError::Start)?;
                if width < self.safety.min_object_width {
                    self.ctrl.stop();
                    return Err(CommandError::NarrowObject {
                        width,
                        min: self.safety.min_object_width,
                    });
                }
                self.end_limp(now_ns);
                self.counters.grasps += 1;
                self.grasp = Some(GraspReport {
                    start_ns: now_ns,
                    width,
                    k_i_init: self.ctrl.k_i_init().unwrap_or(0.0),
                    f_d: g.f_d,
                    d_pd: g.d_pd,
                    ..GraspReport::default()
                });
                self.settle_since_ns = None;
                self.state = DaemonState::Approaching;
                Ok(())
            }
            Command::Release => match self.state {
                DaemonState::Approaching | DaemonState::Contact | DaemonState::Holding => {
                    self.ctrl.stop();
                    self.hold_target = self.x_open;
                    self.state = DaemonState::Releasing;
                    Ok(())
                }
                DaemonState::Idle | DaemonState::Releasing => {
                    self.end_limp(now_ns);
                    self.hold_target = self.x_open;
                    self.state = DaemonState::Releasing;
                    Ok(())
                }
                DaemonState::Fault => Err(wrong(self.state)),
            },
            Command::Stop => match self.state {
                DaemonState::Fault => Err(wrong(self.state)),
                _ => {
                    self.ctrl.stop();
                    self.end_limp(now_ns);
                    self.hold_target = self.positions().unwrap_or(self.x_open);
                    self.state = DaemonState::Idle;
                    Ok(())
                }
            },
        }
    }

    /// Ends the start policy "disabled": the drives are enabled from now on.
    /// A drive that tripped its watchdog while it got disabled commands
    /// resets on the Enable 0 → 1 edge that follows, so the drives are
    /// re-armed now (as after a clear).
    fn end_limp(&mut self, now_ns: u64) {
        if std::mem::replace(&mut self.limp, false) {
            self.ready_since_ns = self.ready_since_ns.map(|_| now_ns);
            self.refresh_supervised(now_ns);
        }
    }

    /// Every fault condition present now, and the first of them.
    fn detect(&self, now_ns: u64, judge: Judge) -> Detected {
        let mut d = Detected::default();
        if self.bus == BusState::BusOff {
            d.add(FaultCode::BusOff, None);
        }
        if self.e2e_window.present(now_ns)
            || (judge == Judge::Tick && self.e2e_window.tripped_since(self.last.t_ns))
        {
            d.add(FaultCode::E2eErrors, None);
        }
        if self.ready_since_ns.is_none() {
            return d;
        }
        for j in 0..2 {
            if let Some(s) = self.sensors[j] {
                if now_ns.saturating_sub(s.rx_ns) > self.sensor_timeout_ns {
                    d.add(FaultCode::SensorTimeout, Some(j));
                }
                if s.msg.sensor_fault {
                    d.add(FaultCode::SensorFault, Some(j));
                }
            }
            self.detect_drive(now_ns, j, judge, &mut d);
        }
        if let Some(j) = self.monitor.implausible() {
            d.add(FaultCode::SensorImplausible, Some(j));
        }
        d
    }

    /// Finger j's drive backend: the feedback age, its faults (not its
    /// "not ready") and the travel range. After a `clear` a backend whose
    /// fault reset acts later ([`DriveSet::fault_reset_grace`]) gets
    /// `safety.drive_enable_timeout_ms` to leave its fault; still faulted
    /// then, it latches again. The grace delays only that: the feedback
    /// age is a fact no reset changes (a backend that has not heard from
    /// its drive since keeps the old stamp, or has none: no sample, zero
    /// torque).
    fn detect_drive(&self, now_ns: u64, j: usize, judge: Judge, d: &mut Detected) {
        let grace = judge == Judge::Tick
            && self
                .drive_reset_since
                .is_some_and(|t| now_ns.saturating_sub(t) <= self.drive_enable_timeout_ns);
        let feedback = self.feedback[j];
        // At a clear the backend's own timeout counts too, where shorter.
        let stale = judge == Judge::Clear && self.drive_stale[j];
        let old =
            feedback.is_some_and(|f| now_ns.saturating_sub(f.rx_ns) > self.feedback_timeout_ns);
        if stale || old {
            d.add(FaultCode::FeedbackTimeout, Some(j));
        }
        if let (Some(DriveState::Fault(f)), false) = (self.drive_state[j], grace) {
            let code = match f.cause {
                FaultCause::FeedbackTimeout => FaultCode::FeedbackTimeout,
                _ => FaultCode::DriveFault,
            };
            // What the backend's own reset may clear (not a feedback age
            // the core measured itself, added above) does not block a clear.
            if judge == Judge::Clear && self.drives.fault_reset_grace() {
                d.add_resettable(code, Some(j));
            } else {
                d.add(code, Some(j));
            }
        }
        let Some(f) = feedback else { return };
        let x = f.position;
        if x < self.travel.0[j] || x > self.travel.1[j] {
            d.add(FaultCode::TravelLimit, Some(j));
        }
    }

    /// Keeps each faulted backend's cause and code with the latched fault
    /// (a DriveReported code arrives by SDO a few cycles after the fault).
    fn latch_drive_details(&mut self) {
        for j in 0..2 {
            if let Some(DriveState::Fault(f)) = self.drive_state[j] {
                let keep = self.drive_latched[j]
                    .is_some_and(|l| !(l.cause == f.cause && l.code == 0 && f.code != 0));
                if self.state == DaemonState::Fault && !keep {
                    self.drive_latched[j] = Some(f);
                }
            }
        }
    }

    /// Asks each backend for this tick's command and collects its frames;
    /// returns the forces commanded. `forces`: `Some(u)` for force u_j,
    /// `None` for zero torque. Faulted: the e-stop → quick stop; the
    /// hold-open safe state chosen this tick (`hold_open`) → hold open; any
    /// other fault → the protocol's stop ([`DriveSet::stop_request`]).
    fn poll_drives(
        &mut self,
        now_ns: u64,
        forces: Option<[f64; 2]>,
        hold_open: bool,
        law: [Option<Impedance>; 2],
        out: &mut TxFrames,
    ) -> [f64; 2] {
        let faulted = self.state == DaemonState::Fault;
        let quick_stop = faulted && self.causes.contains(FaultCode::EStop);
        let fault_reset = std::mem::take(&mut self.drive_reset);
        let sup = self.supervision();
        let mut sent = [0.0; 2];
        // Any other fault: the protocol's stop (MIT: out of motor mode; its
        // zero t_ff is only as exact as the 12-bit field).
        let stop = self.drives.stop_request().command;
        for j in 0..2 {
            let (command, impedance) = match (quick_stop, faulted, forces) {
                (true, _, _) => (DriveCommand::QuickStop, None),
                (false, true, _) if hold_open => (DriveCommand::HoldOpen, None),
                (false, true, _) => (stop, None),
                (false, false, Some(u)) => (DriveCommand::Force(u[j]), law[j]),
                (false, false, None) => (DriveCommand::Disabled, None),
            };
            let mut tx = DriveTx::new();
            self.drives.supervise(j, now_ns, &sup);
            self.drives.poll(
                j,
                now_ns,
                &DriveRequest {
                    command,
                    fault_reset,
                    impedance,
                },
                &mut tx,
            );
            if let DriveCommand::Force(u) = command {
                sent[j] = self.drives.commanded_force(j).unwrap_or(u);
            }
            tx.iter().for_each(|f| out.push(*f));
        }
        sent
    }

    fn latch(&mut self, now_ns: u64, code: FaultCode, finger: Option<u8>) {
        if self.causes.insert(code) {
            self.counters.faults[code.index()] += 1;
        }
        if self.fault.is_none() {
            self.fault = Some(Fault {
                code,
                finger,
                at_ns: now_ns,
            });
        }
        self.ctrl.stop();
        self.state = DaemonState::Fault;
    }

    fn hold(&self, x: [f64; 2], v: [f64; 2]) -> [f64; 2] {
        let s = &self.safety;
        let mut u = [0.0; 2];
        for j in 0..2 {
            let raw = -s.hold_kp * (x[j] - self.hold_target[j]) - s.hold_kd * v[j];
            u[j] = raw.clamp(-s.hold_force_limit, s.hold_force_limit);
        }
        u
    }

    /// Encodes and queues the `Status` heartbeat.
    fn send_status(&mut self, now_ns: u64, status: DaemonStatus, out: &mut TxFrames) {
        let counter = self.status_counter;
        self.status_counter = (counter + 1) & 0x0F;
        match self.codec.encode(&Message::Status(status), counter) {
            Ok(f) => out.push(f),
            // K_i is clamped to the DBC range above and the rest are enums:
            // a bug; never silent.
            Err(_) => self.latch(now_ns, FaultCode::NonFinite, None),
        }
    }

    /// One period: supervise, control, and the frames to send.
    pub fn tick(&mut self, now_ns: u64) -> (TxFrames, Record) {
        self.counters.ticks += 1;
        for j in 0..2 {
            self.refresh_drive(j, now_ns);
        }
        self.counters.drive_bad_frames = self.drives.bad_frames();
        // Every cause is latched as it appears, also while another is latched.
        let found = self.detect(now_ns, Judge::Tick);
        for code in found.set.iter() {
            if !self.causes.contains(code) {
                self.latch(now_ns, code, found.finger[code.index()]);
            }
        }
        self.latch_drive_details();
        let sample = self.sample();
        if let Some(s) = &sample {
            // Stuck-sensor cross-checks over the grasp (found at the next detect()).
            let phase = match self.state {
                DaemonState::Approaching => Phase::Approach,
                DaemonState::Contact | DaemonState::Holding => Phase::Contact,
                DaemonState::Releasing if self.grasp.is_some() => Phase::Release,
                _ => Phase::Off,
            };
            let sat = [0, 1].map(|j| self.sensors[j].is_some_and(|x| x.msg.rli_saturated));
            self.monitor.update(s, self.frame_skew_s(), sat, phase);
        }
        let mut rec = Record {
            t_ns: now_ns,
            ..Record::default()
        };
        if let Some(s) = &sample {
            rec.x = s.x;
            rec.v = s.v;
            rec.xi = s.xi;
            rec.l = s.l;
        }
        // Force u_j (None: zero torque); the hold-open safe state is decided
        // after the match, from the state it leaves.
        let mut forces = None;
        // Eq. 5 behind u, for a drive that runs it itself (MIT impedance_on_drive).
        let mut law = [None; 2];
        match (self.state, sample) {
            (DaemonState::Fault, _) => {}
            (_, None) => {}                                 // not ready: zero torque
            (DaemonState::Idle, Some(_)) if self.limp => {} // start policy "disabled"
            (DaemonState::Idle | DaemonState::Releasing, Some(s)) => {
                forces = Some(self.hold(s.x, s.v));
                if self.state == DaemonState::Releasing
                    && (0..2).all(|j| (s.x[j] - self.x_open[j]).abs() < self.safety.open_tolerance)
                {
                    self.state = DaemonState::Idle;
                }
            }
            (DaemonState::Approaching | DaemonState::Contact | DaemonState::Holding, Some(s)) => {
                let out = self.ctrl.step(&s);
                rec.c = out.internals;
                let raw = out.internals.u_raw;
                if !(raw[0].is_finite() && raw[1].is_finite() && out.internals.k_i.is_finite()) {
                    self.latch(now_ns, FaultCode::NonFinite, None);
                } else {
                    if out.u != raw {
                        self.counters.force_clamped += 1;
                    }
                    self.counters.held_samples += u64::from(out.internals.held != 0);
                    forces = Some(out.u);
                    law = impedance_law(&s, &out.internals, out.u);
                    self.advance_grasp(now_ns, &s, &out.internals);
                }
            }
        }
        rec.state = self.state as u8;
        rec.fault = self.reported_code();
        rec.causes = self.causes.bits();

        // Faulted, also by a fault latched above in this tick (a late one
        // must not send one tick of stop before the hold: proxgrip's Enable
        // 0 -> 1 edge would re-arm a tripped drive). An e-stop always wins:
        // zero torque whatever else is latched.
        let hold_open = self.state == DaemonState::Fault
            && self.safety.safe_state == SafeState::HoldOpen
            && !self.causes.contains(FaultCode::EStop);
        let mut out = TxFrames::default();
        rec.u = self.poll_drives(now_ns, forces, hold_open, law, &mut out);
        if now_ns >= self.next_status_ns {
            self.next_status_ns = now_ns + self.status_period_ns;
            let phase = match self.state {
                DaemonState::Approaching => GraspPhase::PreContact,
                DaemonState::Contact | DaemonState::Holding => GraspPhase::PostContact,
                _ => GraspPhase::Inactive,
            };
            let status = DaemonStatus {
                state: self.state,
                phase,
                fault_code: rec.fault,
                k_i: rec.c.k_i.clamp(0.0, 2000.0),
            };
            self.send_status(now_ns, status, &mut out);
        }
        self.last = rec;
        (out, rec)
    }

    fn advance_grasp(&mut self, now_ns: u64, s: &Sample, c: &Internals) {
        let Some(g) = &mut self.grasp else { return };
        g.k_i = c.k_i;
        g.sinkage = (g.width - (s.x[0] - s.x[1])).max(0.0);
        g.force =
            0.5 * ((c.k_i * (c.x_v1[0] - s.x[0])).abs() + (c.k_i * (c.x_v1[1] - s.x[1])).abs());
        match self.state {
            // Contact: the gate of eq. 6, or the encoders closed to the width W
            // the O-ToF measured at start (an O-ToF lost on the approach must
            // not leave a held object to the approach timeout).
            DaemonState::Approaching if c.gate || s.x[0] - s.x[1] <= g.width => {
                g.contact_ns = Some(now_ns);
                self.state = DaemonState::Contact;
            }
            DaemonState::Approaching
                if self.ctrl.trigger_time().is_none()
                    && self.safety.approach_timeout_ms > 0.0
                    && now_ns.saturating_sub(g.start_ns) as f64
                        > self.safety.approach_timeout_ms * 1e6 =>
            {
                // No contact: nothing (or nothing the O-ToF sees) between the
                // fingers. Give the grasp up and open, rather than squeeze on.
                self.counters.approach_timeouts += 1;
                self.ctrl.stop();
                self.hold_target = self.x_open;
                self.state = DaemonState::Releasing;
            }
            DaemonState::Contact => {
                let still = s.v.iter().all(|v| v.abs() < self.safety.settle_velocity)
                    && c.k_i_dot.abs() < self.safety.settle_k_i_rate;
                match (still, self.settle_since_ns) {
                    (false, _) => self.settle_since_ns = None,
                    (true, None) => self.settle_since_ns = Some(now_ns),
                    (true, Some(t0)) => {
                        if now_ns - t0 >= (self.safety.settle_time_ms * 1e6) as u64 {
                            g.holding_ns = Some(now_ns);
                            self.state = DaemonState::Holding;
                        }
                    }
                }
            }
            _ => {}
        }
    }
}

/// The impedance law (eq. 5) behind the MVDC's u_j at sample `s`, per finger;
/// `None` where u_j was clamped to the force limit (the drive then gets the
/// clamped force), and for both fingers when the controller did not evaluate
/// eq. 5 at this sample ([`Internals::evaluated`] false, e.g. the
/// plausibility gate held an implausible encoder sample: u = 0 in torque
/// mode). Its feed-forward D_i ẋ_vj,1 is what remains of u_raw
/// once the finger's own terms are taken out.
fn impedance_law(s: &Sample, c: &Internals, u: [f64; 2]) -> [Option<Impedance>; 2] {
    use crate::control::plausibility::HELD_ENCODER;
    let mut law = [None; 2];
    // Only a law the controller evaluated at this sample: a held encoder
    // sample returns u = u_raw = 0 from idle internals, and a spring and
    // damper from the x, v just judged implausible would be anything but 0.
    if !c.evaluated || c.held & HELD_ENCODER != 0 {
        return law;
    }
    for j in 0..2 {
        if u[j] == c.u_raw[j] {
            let force_ff = c.u_raw[j] + c.k_i * (s.x[j] - c.x_v1[j]) + c.d_i * s.v[j];
            law[j] = Some(Impedance {
                k: c.k_i,
                d: c.d_i,
                x_v1: c.x_v1[j],
                force_ff,
            });
        }
    }
    law
}

#[cfg(test)]
mod tests {
    //! The proxgrip drive protocol's supervision through the core: what
    //! the core hands over as [`Supervision`] (the re-enable grace restarted
    //! at the end of the start policy "disabled", the enable timer kept by a
    //! clear in the hold-open safe state). The rest of the proxgrip
    //! behaviour is specified by `tests/daemon_core.rs`.
    use super::*;
    use crate::config::StartPolicy;
    use crate::sim::inloop::InLoop;
    use crate::sim::node::SimFaults;
    use embedded_can::Frame as _;

    /// Eq. 5 behind u only where the controller evaluated it at this
    /// sample and did not clamp it: a held encoder sample (u = u_raw = 0)
    /// gives no law, else the drive would run a spring and damper from the
    /// x, v just judged implausible.
    #[test]
    fn impedance_law_only_where_eq_5_was_evaluated_unclamped() {
        use crate::control::plausibility::HELD_ENCODER;
        let s = Sample {
            t: 1.0,
            t_xi: [1.0; 2],
            x: [0.010, -0.012],
            v: [0.02, -1.0],
            xi: [1.0; 2],
            l: [0.05; 2],
            l_valid: [true; 2],
        };
        let (k_i, d_i, x_v1, v_v1) = (900.0, 126.0, [0.008, -0.009], [0.01, -0.02]);
        let u_raw: [f64; 2] =
            std::array::from_fn(|j| -d_i * (s.v[j] - v_v1[j]) - k_i * (s.x[j] - x_v1[j]));
        let c = Internals {
            k_i,
            d_i,
            x_v1,
            u_raw,
            evaluated: true,
            ..Internals::default()
        };
        let law = impedance_law(&s, &c, u_raw);
        for j in 0..2 {
            let l = law[j].expect("unclamped: a law");
            assert!((l.force(s.x[j], s.v[j]) - u_raw[j]).abs() < 1e-9);
        }
        // Finger 1 clamped to 20 N: no law there.
        let law = impedance_law(&s, &c, [u_raw[0], 20.0]);
        assert!(law[0].is_some() && law[1].is_none());
        // The plausibility gate held the sample: the step returned u = 0
        // with idle internals (u_raw = 0 too) and evaluated nothing.
        let held = Internals {
            k_i,
            d_i,
            x_v1,
            held: HELD_ENCODER,
            ..Internals::default()
        };
        assert_eq!(impedance_law(&s, &held, [0.0; 2]), [None, None]);
        // The flag alone decides too (a held encoder bit with evaluated set
        // cannot come from the controller, but is refused as well).
        let both = Internals {
            evaluated: true,
            ..held
        };
        assert_eq!(impedance_law(&s, &both, [0.0; 2]), [None, None]);
    }

    fn ready(cfg: &Config) -> InLoop {
        let mut l = InLoop::new(cfg);
        let n = l.run_until(100, |l, _| l.core.ready());
        assert!(n < 100, "never ready");
        l
    }

    /// [`ready`], 20 ticks, then the drives marked in `no_enable` stop
    /// enabling (STO low), so their enable timers run.
    fn ready_with_drive_not_enabling(cfg: &Config, no_enable: [bool; 2]) -> InLoop {
        let mut l = ready(cfg);
        l.run_until(20, |_, _| false);
        l.gripper.set_faults(SimFaults {
            drive_no_enable: no_enable,
            ..SimFaults::default()
        });
        l
    }

    /// The simulated drives power up tripped and stay tripped at zero
    /// torque under the start policy "disabled" (no fault: the daemon wants
    /// no torque). The first motion command re-arms them: their trip, still
    /// reported for a cycle or two, gets the handshake's grace from there,
    /// not from the daemon's readiness 300 ms earlier.
    #[test]
    fn the_end_of_start_policy_disabled_restarts_the_re_enable_grace() {
        let mut cfg = Config::default();
        cfg.safety.start_policy = StartPolicy::Disabled;
        let mut l = ready(&cfg);
        l.run_until(300, |_, _| false);
        assert!(l.gripper.tripped(0) && l.gripper.tripped(1));
        assert_eq!(l.core.fault(), None, "a trip while no torque is wanted");
        l.command(Command::Stop).unwrap();
        l.run_until(200, |_, _| false);
        assert_eq!(l.core.fault(), None);
        assert!(!l.gripper.tripped(0) && !l.gripper.tripped(1));
        assert!(l
            .core
            .snapshot()
            .drives
            .iter()
            .all(|d| d.state == Some(DriveState::Enabled)));
    }

    /// In the hold-open safe state the drives stay commanded enabled, so a
    /// drive that still does not report `Enabled` keeps its enable timer
    /// across a clear, which is refused; once it enables, the clear goes
    /// through.
    #[test]
    fn hold_open_keeps_the_enable_timer_across_a_clear() {
        let mut cfg = Config::default();
        cfg.safety.safe_state = SafeState::HoldOpen;
        let mut l = ready_with_drive_not_enabling(&cfg, [false, true]);
        let n = l.run_until(200, |l, _| l.core.fault().is_some());
        assert!((100..=105).contains(&n), "after {n} ticks");
        assert_eq!(
            l.core.snapshot().drives[1].latched.map(|f| f.cause),
            Some(FaultCause::EnableTimeout)
        );
        l.run_until(20, |_, _| false);
        assert_eq!(
            l.command(Command::ClearFault),
            Err(CommandError::FaultPersists(FaultCode::DriveFault))
        );
        l.gripper.set_faults(SimFaults::default());
        l.run_until(5, |_, _| false);
        l.command(Command::ClearFault).unwrap();
        l.run_until(200, |_, _| false);
        assert_eq!(l.core.fault(), None);
    }

    /// A plausible sensor sample of finger 0.
    fn sample_msg() -> crate::can::Message {
        crate::can::Message::SensorSample(
            crate::can::Finger::ALL[0],
            crate::can::codec::SensorSample {
                rli: 0.01,
                tof: 0.05,
                tof_below_min: false,
                tof_out_of_range: false,
                rli_saturated: false,
                sensor_fault: false,
                sample_time_us: 0,
            },
        )
    }

    /// [`sample_msg`] with a wrong CRC byte: a bad frame on our IDs.
    fn bad_frame(codec: &crate::can::Codec) -> Frame {
        let f = codec.encode(&sample_msg(), 0).unwrap();
        let mut d = [0u8; 8];
        d[..f.data().len()].copy_from_slice(f.data());
        d[0] ^= 0xFF; // CRC byte
        Frame::new_standard(f.raw_id() as u16, &d[..f.data().len()]).unwrap()
    }

    /// Counter gaps in the start-up backlog (before the first tick) are
    /// lost frames, not E2E errors; after the first tick they are.
    #[test]
    fn counter_gaps_before_the_first_tick_are_no_e2e_errors() {
        use crate::can::Codec;
        let cfg = Config::default();
        let codec = Codec::from_config(&cfg.can);
        let sample = sample_msg();
        let mut core = Core::new(&cfg);
        // Six jumps (0, 5, 10, ...): more than the threshold of 5.
        let mut n = 0u8;
        for k in 0..7u8 {
            n = (k * 5) & 0x0F;
            core.handle_frame(1_000 * u64::from(k), &codec.encode(&sample, n).unwrap());
        }
        assert_eq!(core.e2e_window.recent(7_000), 0);
        assert_eq!(core.counters.lost_frames, 6);
        core.tick(10_000);
        for k in 0..6u8 {
            n = (n + 5) & 0x0F;
            core.handle_frame(
                20_000 + 1_000 * u64::from(k),
                &codec.encode(&sample, n).unwrap(),
            );
        }
        assert_eq!(core.counters.bad_frames, 6);
        assert!(core.e2e_window.present(30_000));
    }

    /// Issue 21, item 6: E2E errors count in a sliding window. One bad
    /// frame, then 3 + 4 within 1 ms around the 100 ms mark of the first:
    /// a fixed window restarted there and never reached 5; eight bad
    /// frames within 100 ms latch `e2e_errors`.
    #[test]
    fn a_burst_of_e2e_errors_across_a_window_boundary_latches() {
        let cfg = Config::default();
        let codec = crate::can::Codec::from_config(&cfg.can);
        let mut l = ready(&cfg);
        let bad = || bad_frame(&codec);
        let window_ns = (cfg.safety.e2e_window_ms * 1e6) as u64;
        let t0 = l.now_ns();
        l.core.handle_frame(t0, &bad());
        // Up to the 100 ms mark, three bad frames in its last 0.5 ms, four in the next 0.5 ms.
        while l.now_ns() + 1_000_000 < t0 + window_ns {
            l.step();
        }
        let edge = t0 + window_ns;
        for k in 0..3u64 {
            l.core.handle_frame(edge - 400_000 + k * 100_000, &bad());
        }
        for k in 0..4u64 {
            l.core.handle_frame(edge + 100_000 + k * 100_000, &bad());
        }
        l.step();
        l.step();
        assert_eq!(l.core.counters.bad_frames, 8);
        assert_eq!(
            l.core.fault().map(|f| f.code),
            Some(FaultCode::E2eErrors),
            "8 bad frames within 1 ms"
        );
        // A clear is refused until a window passed since the fifth in a row.
        assert_eq!(
            l.command(Command::ClearFault),
            Err(CommandError::FaultPersists(FaultCode::E2eErrors))
        );
        l.run_until(105, |_, _| false);
        l.command(Command::ClearFault).unwrap();
    }

    /// A window shorter than the gap between a bad frame and the next tick
    /// (0.5 ms here, the frame 0.4 ms into a 1 ms period): the threshold
    /// reached between two ticks still latches at the next one.
    #[test]
    fn an_e2e_window_shorter_than_the_period_still_latches() {
        let mut cfg = Config::default();
        cfg.safety.e2e_error_threshold = 1;
        cfg.safety.e2e_window_ms = 0.5;
        cfg.validate().unwrap();
        let codec = crate::can::Codec::from_config(&cfg.can);
        let mut l = ready(&cfg);
        l.core
            .handle_frame(l.now_ns() + 400_000, &bad_frame(&codec));
        l.step();
        assert_eq!(l.core.fault().map(|f| f.code), Some(FaultCode::E2eErrors));
    }

    /// The enable-timer generation: an e-stop and its clear taken before
    /// any faulted poll (both in one tick) still restart the timer, so a
    /// drive that cannot enable faults one timeout after the clear, not
    /// what was left of the timer started before the e-stop.
    #[test]
    fn an_estop_and_clear_in_one_tick_restart_the_enable_timer() {
        let mut cfg = Config::default();
        cfg.safety.safe_state = SafeState::HoldOpen;
        let mut l = ready_with_drive_not_enabling(&cfg, [true, false]);
        // Half the 100 ms timeout runs down.
        l.run_until(50, |_, _| false);
        assert_eq!(l.core.fault(), None);
        l.command(Command::EStop).unwrap();
        l.command(Command::ClearFault).unwrap();
        let n = l.run_until(200, |l, _| l.core.fault().is_some());
        assert!((100..=105).contains(&n), "after {n} ticks");
        assert_eq!(
            l.core.snapshot().drives[0].latched.map(|f| f.cause),
            Some(FaultCause::EnableTimeout)
        );
    }

    /// With the default safe state a clear restarts the timer: accepted,
    /// and a drive that still cannot enable faults again one timeout after
    /// the clear, not at once.
    #[test]
    fn a_clear_at_zero_torque_restarts_the_enable_timer() {
        let cfg = Config::default();
        let mut l = ready_with_drive_not_enabling(&cfg, [true, false]);
        l.run_until(200, |l, _| l.core.fault().is_some());
        assert_eq!(l.core.fault().map(|f| f.code), Some(FaultCode::DriveFault));
        l.run_until(20, |_, _| false);
        l.command(Command::ClearFault).unwrap();
        let n = l.run_until(200, |l, _| l.core.fault().is_some());
        assert!((100..=105).contains(&n), "after {n} ticks");
        assert_eq!(
            l.core.snapshot().drives[0].latched.map(|f| f.cause),
            Some(FaultCause::EnableTimeout)
        );
    }
}
