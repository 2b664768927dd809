//! Drive backends: the protocol layer between the daemon core and a finger motor.
//!
//! The core asks one thing per finger and cycle — "force F, enabled /
//! disabled / quick-stop" ([`DriveRequest`]) — and reads back position,
//! velocity, state and faults ([`DriveFeedback`]). Each wire protocol is a
//! sans-IO state machine of its own behind [`DriveBackend`]:
//! (time, received frames) → (frames to send, new state). No clock, no
//! socket, no allocation per cycle: received frames are offered through
//! [`DriveBackend::on_frame`], one [`DriveBackend::poll`] per cycle fills a
//! fixed-capacity [`TxFrames`], and events worth a log line are queued in a
//! fixed ring ([`EventQueue`]) for a non-RT thread to drain.
//! Each backend keeps its timeouts in one timer table and reports the
//! earliest through [`DriveBackend::next_deadline`].
//!
//! - [`transmission`]: force ↔ torque ↔ drive units, position ↔ counts.
//! - [`cia402`]: CANopen CiA 402 drives in cyclic synchronous torque mode
//!   (SDO client, NMT, heartbeat, EMCY, start-up sequence, power state
//!   machine) and a simulated CiA 402 drive ([`cia402::sim`]).
//! - [`mit`]: "MIT mode" quasi-direct-drive actuators (CubeMars AK and
//!   compatibles) and a simulated actuator ([`mit::sim`]).
//! - [`proxgrip`]: drives whose firmware speaks proxgrip's own
//!   `MotorCommandN` / `MotorFeedbackN` frames (the codec stays in
//!   [`crate::can::codec`]).
//! - [`set`]: the two fingers' backends as the daemon core holds them.
//!
//! # How the proxgrip frames map
//!
//! The proxgrip drive protocol is the simplest case of this interface; the
//! [`proxgrip`] backend maps:
//!
//! | here                                   | proxgrip frame                                   |
//! |----------------------------------------|--------------------------------------------------|
//! | `DriveCommand::Force(F)`               | `MotorCommand { force: F, enable: true, mode: Force }` (while the drive reports its watchdog trip: Enable and force 0 every other cycle, the re-enable handshake's 0 → 1 edges) |
//! | `DriveCommand::Disabled`               | `MotorCommand { force: 0, enable: false, mode: Disabled }` |
//! | `DriveCommand::QuickStop`              | `MotorCommand { force: 0, enable: false, mode: Disabled }` (the firmware has no ramp; zero torque *is* its quick stop) |
//! | `DriveCommand::HoldOpen`               | `MotorCommand { force: 0, enable: true, mode: HoldOpen }` (the firmware's own hold at the open position) |
//! | `DriveFeedback::position/velocity`     | `MotorFeedback::position/velocity` (already in m, m/s: identity transmission) |
//! | `DriveState::Enabled / Ready`          | `DriveStatus::enabled` set / clear               |
//! | `DriveState::Fault(DriveReported)`     | `DriveStatus::fault`                             |
//! | `DriveState::Fault(Overcurrent)`       | `DriveStatus::overcurrent`                       |
//! | `DriveState::Fault(WatchdogTripped)`   | `DriveStatus::watchdog_tripped` past the re-enable grace, while torque is wanted |
//! | `DriveState::Fault(EnableTimeout)`     | commanded enabled, `enabled` not reported within `safety.drive_enable_timeout_ms` |
//! | `DriveState::Fault(Unencodable)`       | a setpoint outside the frame's range: the zero-torque safe frame went out instead |
//! | `DriveState::NotReady(NoResponse)`     | no `MotorFeedbackN` yet                          |
//! | `FaultCause::FeedbackTimeout`          | no `MotorFeedbackN` within the stream timeout (the core's feedback-age check, as for every backend) |
//!
//! The proxgrip checks depend on what the daemon wants (since when it has
//! wanted torque, whether it wants it now): the core hands that over as a
//! [`Supervision`] through [`DriveBackend::supervise`]; the other backends
//! ignore it. See `docs/drives.md`.

pub mod cia402;
pub mod config;
pub mod describe;
pub mod mit;
pub mod proxgrip;
pub mod set;
pub mod transmission;

pub use config::{DriveConfig, DriveConfigError, DriveContext, DriveProtocol, DriveSections};
pub use set::{AnyDrive, DriveEvent, DriveSet};
pub use transmission::{
    DriveTransmission, PerFinger, TransmissionConfig, TransmissionError, VelocityUnit,
};

use crate::can::Frame;

/// What the core wants from one finger's drive this cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DriveCommand {
    /// Power stage off (or held at "ready"); zero torque.
    Disabled,
    /// Power stage on, fingertip force setpoint u_j [N] along +x (the
    /// paper's axis: negative closes the right finger, positive the left).
    Force(f64),
    /// Stop now (e-stop): the drive's quick stop, then power stage off.
    QuickStop,
    /// The safe state `safety.safe_state = "hold_open"`: the drive moves the
    /// finger to its open position and holds it there with its own
    /// controller. Only the proxgrip firmware has such a hold; the
    /// configuration refuses `hold_open` with any other protocol, and a
    /// backend without one that is asked anyway does its stop (CiA 402:
    /// `Disabled`, zero torque; MIT: exit motor mode), never a force.
    HoldOpen,
}

/// The impedance law of eq. 5 behind a `Force` command, for a drive that
/// runs its stiffness and damping itself at its own rate (MIT
/// `impedance_on_drive`): `F = −k (x − x_v1) − d ẋ + force_ff`, which at
/// the sample equals `u_j = −D_i (ẋ_j − ẋ_vj,1) − K_i (x_j − x_vj,1)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Impedance {
    /// K_i [N/m] (eq. 5, bounded as the controller bounds it).
    pub k: f64,
    /// D_i [N·s/m] (eq. 11).
    pub d: f64,
    /// x_vj,1 [m]: where the spring pulls (virtual object 1, eq. 4).
    pub x_v1: f64,
    /// Feed-forward force [N]: D_i ẋ_vj,1, the part of eq. 5 that does not
    /// depend on the finger's own state.
    pub force_ff: f64,
}

impl Impedance {
    /// The force of the law at fingertip position `x` [m], velocity `v` [m/s].
    pub fn force(&self, x: f64, v: f64) -> f64 {
        -self.k * (x - self.x_v1) - self.d * v + self.force_ff
    }
}

/// One cycle's request: the command plus a fault-reset edge request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveRequest {
    /// The command.
    pub command: DriveCommand,
    /// Acknowledge a drive fault (the daemon's `clear`); acted on once per
    /// rising edge of this flag.
    pub fault_reset: bool,
    /// With `Force(u)` during a grasp: the law u came from at this sample
    /// ([`Impedance`]). A backend that runs it on the drive may send it
    /// instead of u; every other backend ignores it (`Force(u)` is the same
    /// law evaluated at the sample). `None` outside the MVDC grasp, when u
    /// was clamped to `control.force_limit`, and when the controller did not
    /// evaluate eq. 5 this step (`Internals::evaluated` false, e.g. an
    /// implausible encoder sample held by the sample gate).
    pub impedance: Option<Impedance>,
}

impl DriveRequest {
    /// Disabled, no reset.
    pub const DISABLED: Self = Self::new(DriveCommand::Disabled);

    /// Force `f` [N], no reset.
    pub const fn force(f: f64) -> Self {
        Self::new(DriveCommand::Force(f))
    }

    /// `command`, no reset, no impedance.
    pub const fn new(command: DriveCommand) -> Self {
        Self {
            command,
            fault_reset: false,
            impedance: None,
        }
    }

    /// The same request with the fault-reset flag set.
    pub const fn with_reset(mut self) -> Self {
        self.fault_reset = true;
        self
    }
}

/// Why a drive is not (yet) ready; none of these is a fault: the backend
/// keeps trying, and the core reports "drive not ready".
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NotReady {
    /// Start-up configuration running (step index into the sequence).
    Configuring {
        /// Object index being configured (0 for NMT steps).
        index: u16,
    },
    /// Waiting for the drive to answer at all (boot-up, first reply).
    NoResponse,
    /// Configured, but the power stage does not reach Operation Enabled
    /// (STO low, DC bus off, a transition timed out); retrying.
    PowerStage,
}

impl NotReady {
    /// Text for `StatusText` and logs.
    pub fn text(&self) -> &'static str {
        match self {
            NotReady::Configuring { .. } => "drive not ready: configuring",
            NotReady::NoResponse => "drive not ready: no response",
            NotReady::PowerStage => {
                "drive not ready: power stage does not enable (STO low or DC bus off?)"
            }
        }
    }
}

/// What went wrong, as the core's drive fault reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FaultCause {
    /// The drive reports a fault (CiA 402 statusword fault bit; `code` is 0x603F).
    DriveReported,
    /// An emergency message (CiA 301 EMCY; `code` is its error code).
    Emergency,
    /// The drive's heartbeat stopped or left Operational.
    HeartbeatLost,
    /// No feedback frame within the feedback timeout.
    FeedbackTimeout,
    /// The drive's own command watchdog tripped (proxgrip `WatchdogTripped`).
    WatchdogTripped,
    /// Overcurrent reported by the drive.
    Overcurrent,
    /// Start-up configuration failed (see the backend's start-up error).
    Configuration,
    /// MIT reply error byte non-zero (`code` is the byte).
    ErrorByte,
    /// Temperature above the configured limit (`code` is °C).
    OverTemperature,
    /// A setpoint could not be encoded (outside the wire range); zero was sent.
    Unencodable,
    /// Commanded enabled, the drive did not report its power stage on
    /// within `safety.drive_enable_timeout_ms` (proxgrip `Enabled` bit).
    EnableTimeout,
    /// Enabled under a force request, the drive left Operation Enabled
    /// without being asked to (STO low, its own quick stop, an internal
    /// disable); `code` is the statusword it reported. Not re-enabled
    /// before the operator's `clear`.
    LeftOperationEnabled,
}

impl FaultCause {
    /// snake_case name for the API and logs.
    pub fn name(self) -> &'static str {
        match self {
            FaultCause::DriveReported => "drive_reported",
            FaultCause::Emergency => "emergency",
            FaultCause::HeartbeatLost => "heartbeat_lost",
            FaultCause::FeedbackTimeout => "feedback_timeout",
            FaultCause::WatchdogTripped => "watchdog_tripped",
            FaultCause::Overcurrent => "overcurrent",
            FaultCause::Configuration => "configuration",
            FaultCause::ErrorByte => "error_byte",
            FaultCause::OverTemperature => "over_temperature",
            FaultCause::Unencodable => "unencodable",
            FaultCause::LeftOperationEnabled => "left_operation_enabled",
            FaultCause::EnableTimeout => "enable_timeout",
        }
    }
}

/// A drive fault: cause and a protocol-specific code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct DriveFault {
    /// What happened.
    pub cause: FaultCause,
    /// Error code: 0x603F / EMCY code for CiA 402, error byte for MIT, 0 if none.
    pub code: u32,
}

impl DriveFault {
    /// A fault with no code.
    pub const fn new(cause: FaultCause) -> Self {
        Self { cause, code: 0 }
    }

    /// Short text for `StatusText` and logs (the code's meaning where known).
    pub fn text(&self) -> &'static str {
        match self.cause {
            FaultCause::DriveReported if self.code == 0 => {
                "drive reports a fault (no error code: 0x603F not read yet, or proxgrip's Fault bit)"
            }
            FaultCause::DriveReported | FaultCause::Emergency => {
                cia402::emcy::error_code_text(self.code as u16)
            }
            FaultCause::HeartbeatLost => "drive heartbeat lost",
            FaultCause::FeedbackTimeout => "no drive feedback within the timeout",
            FaultCause::WatchdogTripped => "drive command watchdog tripped",
            FaultCause::Overcurrent => "drive overcurrent",
            FaultCause::Configuration => "drive start-up configuration failed",
            FaultCause::ErrorByte => "actuator reports an error",
            FaultCause::OverTemperature => "actuator over temperature",
            FaultCause::Unencodable => "setpoint outside the wire range",
            FaultCause::LeftOperationEnabled => {
                "drive left Operation Enabled unrequested (STO low, its own quick stop or an internal disable)"
            }
            FaultCause::EnableTimeout => "drive commanded enabled does not report enabled",
        }
    }
}

/// The drive's state as the core sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DriveState {
    /// Not usable yet; the backend keeps trying. Not a fault.
    NotReady(NotReady),
    /// Configured and answering, power stage off (zero torque).
    Ready,
    /// Power stage on; torque follows the setpoint.
    Enabled,
    /// Quick stop active (torque ramped to zero by the drive).
    QuickStopActive,
    /// Faulted; a `fault_reset` request tries to clear it.
    Fault(DriveFault),
}

/// One cycle's feedback from a drive, in fingertip units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveFeedback {
    /// Fingertip position x_j [m].
    pub position: f64,
    /// Fingertip velocity ẋ_j [m/s].
    pub velocity: f64,
    /// Fingertip force from the drive's actual torque [N], if it reports one.
    pub force: Option<f64>,
    /// Receive time [ns] of the newest feedback frame; 0 if none yet.
    pub stamp_ns: u64,
    /// The backend's own feedback timeout ran out as of its last poll (no
    /// answer from the drive, or one input of it missing): a `clear` is
    /// refused while it holds, whichever timeout is shorter.
    pub stale: bool,
    /// State.
    pub state: DriveState,
}

/// Capacity of [`TxFrames`]: the most any backend sends in one cycle.
pub const TX_CAP: usize = 8;

/// Frames a backend wants sent this cycle: fixed capacity, no allocation.
#[derive(Debug, Clone, Copy)]
pub struct TxFrames {
    frames: [Option<Frame>; TX_CAP],
    len: usize,
    overflow: u64,
}

impl Default for TxFrames {
    fn default() -> Self {
        Self::new()
    }
}

impl TxFrames {
    /// Empty.
    pub const fn new() -> Self {
        Self {
            frames: [None; TX_CAP],
            len: 0,
            overflow: 0,
        }
    }

    /// Queue a frame; `false` (and counted) if full.
    pub fn push(&mut self, f: Frame) -> bool {
        if self.len == TX_CAP {
            self.overflow += 1;
            return false;
        }
        self.frames[self.len] = Some(f);
        self.len += 1;
        true
    }

    /// Frames queued, in order.
    pub fn iter(&self) -> impl Iterator<Item = &Frame> {
        self.frames[..self.len].iter().flatten()
    }

    /// Number queued.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Nothing queued.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Drop the queued frames (keeps the overflow count).
    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// Frames refused because the buffer was full, since creation.
    pub fn overflow(&self) -> u64 {
        self.overflow
    }
}

/// Capacity of [`EventQueue`].
pub const EVENT_CAP: usize = 32;

/// Events worth one log line each, queued on the RT path and drained by a
/// non-RT thread (fixed ring; the oldest are dropped and counted when full).
#[derive(Debug, Clone, Copy)]
pub struct EventQueue<E: Copy> {
    ring: [Option<E>; EVENT_CAP],
    head: usize,
    len: usize,
    dropped: u64,
}

impl<E: Copy> Default for EventQueue<E> {
    fn default() -> Self {
        Self::new()
    }
}

impl<E: Copy> EventQueue<E> {
    /// Empty.
    pub const fn new() -> Self {
        Self {
            ring: [None; EVENT_CAP],
            head: 0,
            len: 0,
            dropped: 0,
        }
    }

    /// Queue an event (drops the oldest when full).
    pub fn push(&mut self, e: E) {
        if self.len == EVENT_CAP {
            self.head = (self.head + 1) % EVENT_CAP;
            self.len -= 1;
            self.dropped += 1;
        }
        self.ring[(self.head + self.len) % EVENT_CAP] = Some(e);
        self.len += 1;
    }

    /// The oldest event, if any.
    pub fn pop(&mut self) -> Option<E> {
        if self.len == 0 {
            return None;
        }
        let e = self.ring[self.head].take();
        self.head = (self.head + 1) % EVENT_CAP;
        self.len -= 1;
        e
    }

    /// Events dropped because nobody drained the queue in time.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

/// What the daemon wants of the drives, for backends whose supervision
/// depends on it (proxgrip: the watchdog handshake's grace, the enable
/// timer); the core hands it over before it reads a backend's state and
/// before each poll ([`DriveBackend::supervise`]). Daemon terms only: no
/// protocol in here.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Supervision {
    /// Since when the daemon has wanted torque from the drives: its
    /// readiness (all four streams seen), the last `clear`, the end of the
    /// start policy "disabled" [ns]; `None` before it is ready. A drive
    /// coming back from a trip gets its grace from here.
    pub armed_since: Option<u64>,
    /// The daemon wants torque now (false at idle under the start policy
    /// "disabled", where a tripped drive may stay tripped).
    pub expect_enabled: bool,
    /// Incremented when a `clear` restarts the drives' enable timers (a
    /// clear that leaves them at zero torque; not one held enabled by the
    /// hold-open safe state): a timer started before belongs to the old
    /// generation and no longer counts.
    pub enable_epoch: u32,
}

/// One finger's drive, whatever its protocol: a sans-IO state machine.
///
/// Per cycle the caller offers every received frame to
/// [`on_frame`](Self::on_frame) (stamped with its receive time), then calls
/// [`poll`](Self::poll) once with the cycle time and the request, sends the
/// frames it queued and reads [`feedback`](Self::feedback). Nothing here
/// blocks, allocates or reads a clock.
pub trait DriveBackend {
    /// Offer a received frame; `true` if it belonged to this drive.
    fn on_frame(&mut self, now_ns: u64, frame: &Frame) -> bool;
    /// Advance one cycle at `now_ns` and queue the frames to send.
    fn poll(&mut self, now_ns: u64, request: &DriveRequest, tx: &mut TxFrames);
    /// The latest feedback.
    fn feedback(&self) -> DriveFeedback;
    /// The daemon's [`Supervision`] at `now_ns`, handed over before
    /// [`feedback`](Self::feedback) is read and before each
    /// [`poll`](Self::poll); a backend whose checks run on the daemon's
    /// timers (proxgrip) evaluates them against it. Default: ignored.
    fn supervise(&mut self, _now_ns: u64, _sup: &Supervision) {}
    /// The first instant [ns] at which one of the backend's timeouts runs
    /// out (a [`poll`](Self::poll) at or after it acts on it), as of the
    /// last call; `None` if no timer is running. The earliest entry of the
    /// backend's timer table, like CANopenNode's `timerNext` or
    /// quinn-proto's `poll_timeout`: a driver may sleep until then, and a
    /// test may jump there. Default: no timers.
    fn next_deadline(&self) -> Option<u64> {
        None
    }
    /// The force setpoint [N] the last poll put on the wire under a
    /// `Force` request, where it may differ from the request (proxgrip's
    /// re-enable handshake sends 0 every other cycle while the drive reports its trip); `None`: as requested.
    fn commanded_force(&self) -> Option<f64> {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tx_frames_are_bounded_and_counted() {
        let mut tx = TxFrames::new();
        let f = Frame::new_standard(1, &[]).unwrap();
        for _ in 0..TX_CAP {
            assert!(tx.push(f));
        }
        assert!(!tx.push(f));
        assert_eq!((tx.len(), tx.overflow()), (TX_CAP, 1));
        tx.clear();
        assert!(tx.is_empty() && tx.iter().next().is_none());
    }

    #[test]
    fn event_queue_drops_the_oldest() {
        let mut q = EventQueue::<u32>::new();
        for i in 0..(EVENT_CAP as u32 + 3) {
            q.push(i);
        }
        assert_eq!(q.dropped(), 3);
        assert_eq!(q.pop(), Some(3));
        let mut n = 1;
        while q.pop().is_some() {
            n += 1;
        }
        assert_eq!(n, EVENT_CAP);
    }
}
