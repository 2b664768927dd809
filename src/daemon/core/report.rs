//! What the core's API hands out and takes in: the client [`Command`] and why
//! one is refused, the counters, the telemetry [`Record`], the API's
//! [`Snapshot`] and the frames of one tick. Plain `Copy` data, no behaviour
//! beyond formatting.

use crate::can::codec::DaemonState;
use crate::can::{BusState, DecodeStats, Frame};
use crate::control::stability::Instability;
use crate::control::{GraspGains, Internals, StartError};
use crate::daemon::fault::{Fault, FaultCode, FaultSet};
use crate::drive::{DriveFault, DriveState, TX_CAP};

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

impl Command {
    /// A grasp with the configured F_d and D_pd (`control.deformation`, or
    /// what `SetGains` last set).
    pub const GRASP: Command = Command::Grasp {
        f_d: None,
        d_pd: None,
    };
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

impl CommandError {
    /// [`CommandError::WrongState`] for state `s`.
    pub(super) fn wrong_state(s: DaemonState) -> Self {
        CommandError::WrongState {
            state: state_name(s),
        }
    }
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
    #[serde(serialize_with = "crate::daemon::fault::serialize_fault_counts")]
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
    pub(super) fn push(&mut self, f: Frame) {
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
