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
//!    frames to send plus one telemetry record;
//! 4. [`Core::next_deadline`] if the driver wants to know how long it may
//!    wait at most before the next tick has timed work to do.
//!
//! No clock, socket, lock or allocation inside: `now_ns` is passed in.
//!
//! The finger drives, whatever `[drive] protocol`: one
//! [`DriveBackend`](crate::drive::DriveBackend) per finger ([`DriveSet`]).
//! The core asks for "force F, enabled / disabled / quick stop / hold open"
//! and reads position, velocity, state and faults; it hands the backends
//! its [`Supervision`](crate::drive::Supervision) (since when it has
//! wanted torque, whether it wants it now), and the protocol — including proxgrip's watchdog handshake, its
//! grace and the drive-side hold-open — lives in `crate::drive`. The core
//! keeps the gripper's own frames: the sensor samples, the `Status`
//! heartbeat and the E2E check of every frame on the gripper's ID block
//! (the proxgrip drive frames among them) before anything uses it. A drive
//! that is not ready (configuring, STO low, DC bus off) is no fault: the
//! backend keeps trying, a grasp is refused with the reason, and
//! [`Snapshot::drives`] shows it.

//!
//! The submodules, one job each: `report` (what the API hands out and
//! takes in), `clock` and `inputs` (the received streams, their demux and
//! E2E check), `timers` (the one table of the core's deadlines,
//! [`Core::next_deadline`]), `supervisor` (detect, latch, clear), `grasp`
//! (the grasp state machine and its control step) and `drives` (drive
//! arbitration and supervision). The command and the tick below only call
//! into them.

mod clock;
mod drives;
mod grasp;
mod inputs;
mod report;
mod supervisor;
mod timers;

pub use self::report::{
    state_name, Command, CommandError, Counters, DriveReport, DriveView, GraspReport, Record,
    Snapshot, TxFrames, TX_FRAMES_MAX,
};

use self::clock::{FeedbackIn, SampleClock, SensorIn};
use self::timers::{ms, Timers};
use super::fault::{E2eWindow, Fault, FaultCode, FaultSet};
use crate::can::codec::{DaemonState, DaemonStatus, GraspPhase};
use crate::can::{BusState, Codec, E2eMonitor, Frame, Message};
use crate::config::{Config, SafetyConfig, StartPolicy};
use crate::control::{GraspGains, Mvdc, Params, StuckMonitor};
use crate::drive::{DriveFault, DriveSet, DriveState};

/// The daemon core for one gripper.
#[derive(Debug, Clone)]
pub struct Core {
    codec: Codec,
    e2e: E2eMonitor,
    ctrl: Mvdc,
    safety: SafetyConfig,
    travel: ([f64; 2], [f64; 2]),
    x_open: [f64; 2],
    /// Every deadline the core keeps.
    timers: Timers,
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
    /// [`crate::drive::Supervision::enable_epoch`]: bumped by a clear that
    /// restarts the drives' enable timers.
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
    /// Since when the core has wanted torque
    /// ([`crate::drive::Supervision::armed_since`]): readiness, restarted
    /// by a clear and the end of the start policy "disabled". A stamp the
    /// backends time from, not a deadline of the core's own.
    ready_since_ns: Option<u64>,
    gains: GraspGains,
    hold_target: [f64; 2],
    grasp: Option<GraspReport>,
    /// Bad frames on our IDs (`e2e_errors`).
    e2e_window: E2eWindow,
    /// Rolling counter of the `Status` stream.
    status_counter: u8,
    counters: Counters,
    last: Record,
}

impl Core {
    /// A core for a validated configuration, idle, waiting for the bus.
    pub fn new(cfg: &Config) -> Self {
        let timers = Timers::new(cfg);
        let d = &cfg.control.deformation;
        Self {
            codec: Codec::from_config(&cfg.can),
            e2e: E2eMonitor::new(),
            ctrl: Mvdc::new(Params::from_config(cfg)),
            safety: cfg.safety.clone(),
            travel: (cfg.gripper.travel_min, cfg.gripper.travel_max),
            x_open: cfg.gripper.x_init,
            timers,
            drives: DriveSet::from_config(cfg),
            drive_state: [None; 2],
            drive_stale: [false; 2],
            drive_latched: [None; 2],
            drive_reset: false,
            drive_epoch: 0,
            event_turn: 0,
            state: DaemonState::Idle,
            fault: None,
            causes: FaultSet::EMPTY,
            limp: cfg.safety.start_policy == StartPolicy::Disabled,
            bus: BusState::ErrorActive,
            sensors: [None; 2],
            feedback: [None; 2],
            clocks: [SampleClock::new(timers.timeouts.sensor); 2],
            monitor: StuckMonitor::new(cfg),
            ready_since_ns: None,
            gains: GraspGains {
                f_d: d.f_d,
                d_pd: d.d_pd,
            },
            hold_target: cfg.gripper.x_init,
            grasp: None,
            e2e_window: E2eWindow::new(
                cfg.safety.e2e_error_threshold,
                ms(cfg.safety.e2e_window_ms),
            ),
            status_counter: 0,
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

    /// The earliest deadline the core keeps [ns]: a sensor or feedback
    /// stream's timeout, the next `Status`, the approach timeout, the end
    /// of settling or of the post-clear grace. The tick at or after it has
    /// work beyond the control step; a past value means due now (a silent
    /// stream's timeout stays until it is heard again). A driver that
    /// ticks every period need not ask; one that sleeps longer must not
    /// sleep past it.
    pub fn next_deadline(&self) -> Option<u64> {
        self.timers.next_deadline()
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

    /// Starts latched in an e-stop, as after a restart that found the
    /// persisted latch: zero torque until `clear`.
    pub fn restore_estop(&mut self, now_ns: u64) {
        self.latch(now_ns, FaultCode::EStop, None);
    }

    /// Counts a command the loop refused because its deadline had passed.
    pub fn note_expired(&mut self) {
        self.counters.commands_expired += 1;
        self.counters.commands_rejected += 1;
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
        if !self.on_block(frame) {
            if let Some(j) = self.drives.on_frame(now_ns, frame) {
                self.refresh_drive(j, now_ns);
                self.check_ready(now_ns);
                return;
            }
        }
        self.demux(now_ns, frame);
    }

    /// Takes a bus state change reported by the transport.
    pub fn handle_bus_state(&mut self, state: BusState) {
        self.bus = state;
    }

    /// Takes one client command; effective at the next tick.
    pub fn handle_command(&mut self, now_ns: u64, cmd: Command) -> Result<(), CommandError> {
        let r = match cmd {
            // Always wins: recorded and zero torque even with another fault latched.
            Command::EStop => {
                self.latch(now_ns, FaultCode::EStop, None);
                Ok(())
            }
            Command::ClearFault => self.clear(now_ns),
            Command::SetGains { f_d, d_pd } => self.set_gains(f_d, d_pd),
            Command::Grasp { f_d, d_pd } => self.start_grasp(now_ns, f_d, d_pd),
            Command::Release => self.release(now_ns),
            Command::Stop => self.stop(now_ns),
        };
        if r.is_ok() {
            self.counters.commands_ok += 1;
        } else {
            self.counters.commands_rejected += 1;
        }
        r
    }

    /// One period: supervise, control, and the frames to send.
    pub fn tick(&mut self, now_ns: u64) -> (TxFrames, Record) {
        self.counters.ticks += 1;
        for j in 0..2 {
            self.refresh_drive(j, now_ns);
        }
        self.counters.drive_bad_frames = self.drives.bad_frames();
        self.supervise(now_ns);
        let sample = self.sample();
        if let Some(s) = &sample {
            self.watch(s);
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
        let (forces, law) = self.control(now_ns, sample, &mut rec);
        rec.state = self.state as u8;
        rec.fault = self.reported_code();
        rec.causes = self.causes.bits();
        // The hold-open safe state is decided after the control step, from
        // the state it leaves.
        let hold_open = self.holds_open();
        let mut out = TxFrames::default();
        rec.u = self.poll_drives(now_ns, forces, hold_open, law, &mut out);
        if self.timers.status_due(now_ns) {
            self.send_status(now_ns, rec.fault, rec.c.k_i, &mut out);
        }
        self.last = rec;
        (out, rec)
    }

    /// Frames for an orderly exit: both drives disabled at zero torque. The
    /// runtime sends them for a few periods before the loop ends, so the
    /// drives stop at once instead of holding the last force until their
    /// watchdog trips.
    pub fn safe_stop(&mut self, now_ns: u64) -> (TxFrames, Record) {
        self.ctrl.stop();
        let mut out = TxFrames::default();
        self.poll_stop(now_ns, &mut out);
        self.last.t_ns = now_ns;
        self.last.state = self.state as u8;
        self.last.fault = self.reported_code();
        self.last.causes = self.causes.bits();
        self.last.u = [0.0; 2];
        (out, self.last)
    }

    /// Encodes and queues the `Status` heartbeat: the state, its grasp
    /// phase, `fault_code` and `k_i`.
    fn send_status(&mut self, now_ns: u64, fault_code: u8, k_i: f64, out: &mut TxFrames) {
        let phase = match self.state {
            DaemonState::Approaching => GraspPhase::PreContact,
            DaemonState::Contact | DaemonState::Holding => GraspPhase::PostContact,
            _ => GraspPhase::Inactive,
        };
        let status = DaemonStatus {
            state: self.state,
            phase,
            fault_code,
            k_i: k_i.clamp(0.0, 2000.0),
        };
        let counter = self.status_counter;
        self.status_counter = (counter + 1) & 0x0F;
        match self.codec.encode(&Message::Status(status), counter) {
            Ok(f) => out.push(f),
            // K_i is clamped to the DBC range above and the rest are enums:
            // a bug; never silent.
            Err(_) => self.latch(now_ns, FaultCode::NonFinite, None),
        }
    }
}

#[cfg(test)]
mod tests;
