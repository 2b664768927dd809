//! The torque-mode MIT backend of one finger ([`MitDrive`]), with the
//! frames-in-flight matching that proves motor mode.

use super::codec::{
    impedance_command, MitCodec, MitCommand, MitDecodeError, MitEncodeError, MitReply, Special,
};
use super::config::{MitConfig, MitRanges, MIT_FORCE_MARGIN};
use crate::can::Frame;
use crate::drive::transmission::DriveTransmission;
use crate::drive::{
    DriveBackend, DriveCommand, DriveFault, DriveFeedback, DriveRequest, DriveState, EventQueue,
    FaultCause, Impedance, NotReady, TxFrames,
};
use embedded_can::Frame as _;

/// Events of the MIT backend, for a non-RT log line each.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MitEvent {
    /// Enter-motor-mode sent.
    Entering,
    /// First reply in motor mode: enabled.
    Enabled,
    /// Out of motor mode from now on (orderly stop, quick stop or fault);
    /// exit-motor-mode goes out every cycle while out.
    Exited,
    /// Fault latched.
    Fault(DriveFault),
    /// A reply that failed to decode.
    BadReply(MitDecodeError),
    /// `impedance_on_drive`: the impedance setpoint was refused by the codec
    /// (e.g. x_v1 beyond ±p_max); torque mode from now until it fits again
    /// (once per run of refusals; each refused cycle is counted).
    ImpedanceRefused(MitEncodeError),
    /// `impedance_on_drive`: a reply's torque at the fingertip was beyond
    /// `control.force_limit` plus [`MIT_FORCE_MARGIN`] (and one reply
    /// step); torque mode from now until the operator's clear (fault
    /// reset edge). Counted in [`MitDrive::force_breaches`].
    ForceBreach {
        /// The reply's force [N].
        force: f64,
    },
}

/// Frames the backend keeps track of for their answers (beyond: the
/// oldest is taken as lost, so with the feedback timeout this bounds the
/// round trip the proof of motor mode holds for: 64 ms at 1 kHz).
const IN_FLIGHT_CAP: usize = 64;

/// Send times of the frames not answered yet, oldest first. MIT replies
/// carry neither the mode nor a sequence number, but the actuator answers
/// each frame once and in order (and CAN keeps the order): a reply answers
/// the oldest frame still waiting, or a later one if that one was lost. So
/// the send time it is matched to is never later than that of the frame it
/// answers, and a match at or after the first enter proves an enter arrived.
#[derive(Debug, Clone)]
struct InFlight {
    at: [u64; IN_FLIGHT_CAP],
    head: usize,
    len: usize,
}

impl InFlight {
    const fn new() -> Self {
        Self {
            at: [0; IN_FLIGHT_CAP],
            head: 0,
            len: 0,
        }
    }

    fn pop(&mut self) {
        self.head = (self.head + 1) % IN_FLIGHT_CAP;
        self.len -= 1;
    }

    /// A frame went out at `t`.
    fn sent(&mut self, t: u64) {
        if self.len == IN_FLIGHT_CAP {
            self.pop();
        }
        self.at[(self.head + self.len) % IN_FLIGHT_CAP] = t;
        self.len += 1;
    }

    /// The send time a reply stamped `stamp` is matched to, after dropping
    /// the frames sent more than `window` before it (taken as lost: a
    /// later answer would make the match too new). `None` if no frame was
    /// waiting or all went out after `stamp` (it answers none of them).
    fn answer(&mut self, stamp: u64, window: u64) -> Option<u64> {
        while self.len > 0 && self.at[self.head].saturating_add(window) < stamp {
            self.pop();
        }
        let t = self.at[self.head];
        if self.len == 0 || t > stamp {
            return None;
        }
        self.pop();
        Some(t)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// Out of motor mode (power stage off).
    Off,
    /// Enter sent first at the given time (and every cycle since), no
    /// reply received after it yet.
    Entering { since_ns: u64 },
    /// In motor mode.
    On,
}

/// The MIT backend's timer table: the stamps its timeouts run from and
/// the one timeout they share, so "what runs out next" is one function
/// ([`Timers::deadline`]).
#[derive(Debug, Clone, Copy)]
struct Timers {
    /// `feedback_timeout_ms` [ns]: reply supervision, [`MitDrive`]'s
    /// `silent`, and how long a frame in flight waits for its answer.
    reply_timeout_ns: u64,
    /// Receive time of the newest reply.
    last_reply: Option<u64>,
    /// When the last fault reset went out: until a reply stamped after it
    /// the actuator is not `Ready` (its stamp stays, so its age shows).
    reset: Option<u64>,
}

impl Timers {
    /// A reply stream last heard of (or expected from) at `t` has run out
    /// at `now_ns`.
    fn expired(&self, t: u64, now_ns: u64) -> bool {
        now_ns.saturating_sub(t) > self.reply_timeout_ns
    }

    /// The first instant at which [`Self::expired`] holds for `t`.
    fn deadline(&self, t: u64) -> u64 {
        t.saturating_add(self.reply_timeout_ns).saturating_add(1)
    }

    /// No reply within the timeout at `now_ns` (or none ever).
    fn silent(&self, now_ns: u64) -> bool {
        self.last_reply.is_none_or(|t| self.expired(t, now_ns))
    }

    /// The newest sign of life of a stream expected since `since`: the
    /// later of `since` and the last reply.
    fn newest(&self, since: u64) -> u64 {
        self.last_reply.unwrap_or(since).max(since)
    }
}

/// The torque-mode MIT backend of one finger: K_p = K_d = 0, t_ff from the
/// force through the transmission; enter motor mode repeated each cycle
/// until a reply that answers one (matched to the frames in flight, in
/// order); out of motor mode (before the first enter, on
/// quick stop, on every fault) exit motor mode every cycle, whatever the
/// backend believes the actuator's mode to be; a missing reply within the
/// feedback timeout is a fault.
#[derive(Debug, Clone)]
pub struct MitDrive {
    codec: MitCodec,
    trans: DriveTransmission,
    timers: Timers,
    max_temp: u8,
    mode: Mode,
    fault: Option<DriveFault>,
    /// No reply within the feedback timeout as of the last poll (also out
    /// of motor mode, where it is no fault of the backend's: the core's
    /// feedback age is); never `Ready` then.
    silent: bool,
    last: Option<MitReply>,
    in_flight: InFlight,
    reset_prev: bool,
    impedance_on_drive: bool,
    /// In a run of refused impedance setpoints.
    refusing: bool,
    /// |force| a reply may show with `impedance_on_drive` [N]
    /// ([`Self::with_force_limit`]; unbounded until set).
    force_bound: f64,
    /// A reply breached `force_bound`: torque mode until the next clear.
    impedance_inhibited: bool,
    /// Queued events.
    pub events: EventQueue<MitEvent>,
    /// Replies that failed to decode.
    pub bad_replies: u64,
    /// Impedance setpoints sent (`impedance_on_drive`).
    pub impedance_commands: u64,
    /// Cycles an impedance setpoint was refused and the force went in
    /// torque mode instead.
    pub impedance_refused: u64,
    /// Replies beyond the force bound with `impedance_on_drive`
    /// ([`MitEvent::ForceBreach`]).
    pub force_breaches: u64,
}

impl MitDrive {
    /// A backend for actuator `node_id`; config and transmission validated by the caller.
    pub fn new(node_id: u8, cfg: &MitConfig, ranges: MitRanges, trans: DriveTransmission) -> Self {
        Self {
            codec: MitCodec::new(node_id, cfg.reply_id, ranges),
            trans,
            timers: Timers {
                reply_timeout_ns: u64::from(cfg.feedback_timeout_ms) * 1_000_000,
                last_reply: None,
                reset: None,
            },
            max_temp: cfg.max_temperature_c,
            mode: Mode::Off,
            fault: None,
            silent: true,
            last: None,
            in_flight: InFlight::new(),
            reset_prev: false,
            impedance_on_drive: cfg.impedance_on_drive,
            refusing: false,
            force_bound: f64::INFINITY,
            impedance_inhibited: false,
            events: EventQueue::new(),
            bad_replies: 0,
            impedance_commands: 0,
            impedance_refused: 0,
            force_breaches: 0,
        }
    }

    /// With `impedance_on_drive`: every reply's torque, at the fingertip,
    /// must stay within `force_limit` (`control.force_limit` [N]) plus
    /// [`MIT_FORCE_MARGIN`] and one reply torque step (2 t_max/4095 through
    /// the transmission); a breach means the on-drive spring and damper
    /// pushed beyond what the core would ever command, and the backend goes
    /// to torque mode (the core's clamped force, K_p = K_d = 0) until the
    /// operator's clear. The daemon always sets it; unbounded otherwise.
    pub fn with_force_limit(mut self, force_limit: f64) -> Self {
        let step = self
            .trans
            .torque_to_force(2.0 * self.codec.ranges.t_max / 4095.0)
            .abs();
        self.force_bound = force_limit * (1.0 + MIT_FORCE_MARGIN) + step;
        self
    }

    /// The codec in use.
    pub fn codec(&self) -> &MitCodec {
        &self.codec
    }

    fn latch(&mut self, f: DriveFault) {
        if self.fault.is_none() {
            self.fault = Some(f);
            self.events.push(MitEvent::Fault(f));
            self.stop();
        }
    }

    /// The frame for force `force` [N] in motor mode: with
    /// `impedance_on_drive` and a law, the impedance setpoint; if the codec
    /// refuses it (never wrapped or clamped), without a law (hold, clamped
    /// force, a sample the controller did not evaluate), or after a reply
    /// beyond the force bound until the next clear, torque mode.
    fn setpoint(&mut self, force: f64, law: Option<Impedance>) -> Result<Frame, MitEncodeError> {
        // The sample the law was evaluated at is the last reply (the
        // feedback the core read this cycle).
        let at = self
            .last
            .filter(|_| self.impedance_on_drive && !self.impedance_inhibited);
        if let (Some(law), Some(r)) = (law, at) {
            match impedance_command(
                &self.codec,
                &self.trans,
                &law,
                force,
                r.position,
                r.velocity,
            )
            .and_then(|c| self.codec.encode_command(&c))
            {
                Ok(f) => {
                    self.refusing = false;
                    self.impedance_commands += 1;
                    return Ok(f);
                }
                Err(e) => {
                    self.impedance_refused += 1;
                    if !std::mem::replace(&mut self.refusing, true) {
                        self.events.push(MitEvent::ImpedanceRefused(e));
                    }
                }
            }
        }
        self.codec.encode_command(&MitCommand {
            p_des: 0.0,
            v_des: 0.0,
            kp: 0.0,
            kd: 0.0,
            t_ff: self.trans.force_to_torque(force),
        })
    }

    /// Out of motor mode: exit-motor-mode goes out from the next poll on,
    /// every cycle.
    fn stop(&mut self) {
        if self.mode != Mode::Off {
            self.events.push(MitEvent::Exited);
        }
        self.mode = Mode::Off;
    }

    /// Queue `f`, remembered as waiting for its answer.
    fn send(&mut self, now_ns: u64, tx: &mut TxFrames, f: Frame) {
        if tx.push(f) {
            self.in_flight.sent(now_ns);
        }
    }
}

impl MitDrive {
    /// Since when replies are expected: in motor mode since the last one,
    /// entering it since the first enter; `None` out of motor mode.
    fn waiting_since(&self) -> Option<u64> {
        match self.mode {
            Mode::On => self.timers.last_reply,
            Mode::Entering { since_ns } => Some(since_ns),
            Mode::Off => None,
        }
    }

    /// A reply arrived, and after the last fault reset if there was one.
    fn heard_since_reset(&self) -> bool {
        match (self.timers.last_reply, self.timers.reset) {
            (None, _) => false,
            (Some(_), None) => true,
            (Some(t), Some(r)) => t > r,
        }
    }
}

impl DriveBackend for MitDrive {
    fn on_frame(&mut self, now_ns: u64, frame: &Frame) -> bool {
        if frame.raw_id() != u32::from(self.codec.reply_id) || frame.is_extended() {
            return false;
        }
        match self.codec.decode_reply(frame) {
            Ok(r) => {
                self.last = Some(r);
                // Unstamped frames (0) count as received now.
                let stamp = match frame.timestamp_ns() {
                    0 => now_ns,
                    t => t,
                };
                self.timers.last_reply = Some(stamp);
                // A frame unanswered for the feedback timeout is taken as
                // lost (an answer that late is stale feedback anyway).
                let answers = self.in_flight.answer(stamp, self.timers.reply_timeout_ns);
                if self.impedance_on_drive && self.mode == Mode::On && !self.impedance_inhibited {
                    let force = self.trans.torque_to_force(r.torque);
                    if force.is_nan() || force.abs() > self.force_bound {
                        self.impedance_inhibited = true;
                        self.force_breaches += 1;
                        self.events.push(MitEvent::ForceBreach { force });
                    }
                }
                if let Some(e) = r.error.filter(|e| *e != 0) {
                    self.latch(DriveFault {
                        cause: FaultCause::ErrorByte,
                        code: u32::from(e),
                    });
                } else if let Some(t) = r.temperature_c.filter(|t| *t > self.max_temp) {
                    self.latch(DriveFault {
                        cause: FaultCause::OverTemperature,
                        code: u32::from(t),
                    });
                } else if let Mode::Entering { since_ns } = self.mode {
                    // Only an answer to a frame from the first enter on
                    // proves an enter arrived: a reply after it may answer
                    // an exit sent before it (more than a period of delay).
                    if answers.is_some_and(|t| t >= since_ns) {
                        self.mode = Mode::On;
                        self.events.push(MitEvent::Enabled);
                    }
                }
                true
            }
            // Another actuator's reply on the shared reply ID.
            Err(MitDecodeError::WrongActuator { .. }) => false,
            Err(e) => {
                self.bad_replies += 1;
                self.events.push(MitEvent::BadReply(e));
                true
            }
        }
    }

    fn poll(&mut self, now_ns: u64, req: &DriveRequest, tx: &mut TxFrames) {
        let reset_edge = req.fault_reset && !self.reset_prev;
        self.reset_prev = req.fault_reset;
        if reset_edge {
            // The operator's clear re-arms on-drive impedance after a breach.
            self.impedance_inhibited = false;
        }
        if reset_edge && self.fault.is_some() {
            self.fault = None;
            self.timers.reset = Some(now_ns);
        }
        self.silent = self.timers.silent(now_ns);
        // Supervise the reply stream while the actuator should be answering.
        if let Some(t) = self.waiting_since() {
            if self.timers.expired(self.timers.newest(t), now_ns) {
                self.latch(DriveFault::new(FaultCause::FeedbackTimeout));
            }
        }
        if self.fault.is_none() {
            match (req.command, self.mode) {
                // Zero torque is not on the 12-bit t_ff grid (raw 2048 is
                // +t_max/4095): `Disabled` leaves motor mode like a stop; no
                // drive-side hold either (config refuses hold_open).
                (DriveCommand::QuickStop | DriveCommand::Disabled | DriveCommand::HoldOpen, _) => {
                    self.stop()
                }
                (DriveCommand::Force(_), Mode::Off) => {
                    self.mode = Mode::Entering { since_ns: now_ns };
                    self.events.push(MitEvent::Entering);
                }
                (DriveCommand::Force(force), Mode::On) => {
                    match self.setpoint(force, req.impedance) {
                        Ok(f) => {
                            self.send(now_ns, tx, f);
                            return;
                        }
                        // Never clamp a setpoint silently: fault, and exit
                        // motor mode below.
                        Err(_) => self.latch(DriveFault::new(FaultCause::Unencodable)),
                    }
                }
                (DriveCommand::Force(_), Mode::Entering { .. }) => {}
            }
        }
        // Entering: enter again each cycle until a reply after it. Out of
        // motor mode: exit each cycle, whatever the backend believes (after
        // a restart or a kill -9 the actuator may still be in motor mode);
        // the actuator answers it, so positions and faults stay current.
        // Never a command frame as the poll: its "zero" t_ff is raw 2048,
        // +t_max/4095, not zero.
        let special = match self.mode {
            Mode::Entering { .. } => Special::EnterMotorMode,
            // (On reaches here only if the command frame failed, which
            // latched and stopped: exit either way.)
            Mode::Off | Mode::On => Special::ExitMotorMode,
        };
        if let Ok(f) = self.codec.special(special) {
            self.send(now_ns, tx, f);
        }
    }

    /// While replies are expected, the reply timeout (a fault when it runs
    /// out); out of motor mode, when the last reply goes stale (`silent`).
    fn next_deadline(&self) -> Option<u64> {
        match self.waiting_since() {
            Some(t) => Some(self.timers.deadline(self.timers.newest(t))),
            None if !self.silent => self.timers.last_reply.map(|t| self.timers.deadline(t)),
            None => None,
        }
    }

    fn feedback(&self) -> DriveFeedback {
        let state = match (self.fault, self.mode) {
            (Some(f), _) => DriveState::Fault(f),
            (None, Mode::On) => DriveState::Enabled,
            (None, Mode::Entering { .. }) => DriveState::NotReady(NotReady::NoResponse),
            (None, Mode::Off) if self.silent || !self.heard_since_reset() => {
                DriveState::NotReady(NotReady::NoResponse)
            }
            (None, Mode::Off) => DriveState::Ready,
        };
        let (position, velocity, force) = match self.last {
            Some(r) => (
                self.trans.angle_to_position(r.position),
                self.trans.angular_to_velocity(r.velocity),
                Some(self.trans.torque_to_force(r.torque)),
            ),
            None => (self.trans.open_position_m, 0.0, None),
        };
        DriveFeedback {
            position,
            velocity,
            force,
            stamp_ns: self.timers.last_reply.unwrap_or(0),
            stale: self.silent,
            state,
        }
    }
}

#[cfg(test)]
#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reply_is_matched_to_the_oldest_frame_waiting_never_a_newer_one() {
        let mut f = InFlight::new();
        for t in [10, 20, 30] {
            f.sent(t);
        }
        // Older than every frame waiting: answers none of them.
        assert_eq!(f.answer(5, 100), None);
        assert_eq!(f.answer(25, 100), Some(10));
        // 20 is taken as lost once more than the window old.
        assert_eq!(f.answer(125, 100), Some(30));
        assert_eq!(f.answer(140, 100), None);
        // Full: the oldest makes room.
        for t in 0..IN_FLIGHT_CAP as u64 + 2 {
            f.sent(1000 + t);
        }
        assert_eq!(f.answer(2000, 1000), Some(1002));
    }
    #[test]
    fn the_next_deadline_is_the_reply_timeout() {
        let cfg: MitConfig = toml::from_str(
            "node_ids = [1, 2]\nmodel = \"ak80-9\"\nfeedback_timeout_ms = 20\nmax_temperature_c = 80\n",
        )
        .unwrap();
        let trans = crate::drive::transmission::tests::rack();
        let mut d = MitDrive::new(1, &cfg, MitRanges::AK80_9, trans);
        let mut tx = TxFrames::new();
        assert_eq!(
            d.next_deadline(),
            None,
            "nothing expected before the first enter"
        );
        // Entering at 5 ms: a reply is due within 20 ms of the first enter.
        d.poll(5_000_000, &DriveRequest::force(1.0), &mut tx);
        assert_eq!(d.next_deadline(), Some(25_000_001));
        // A reply at 7 ms answers the enter: in motor mode, the next reply
        // is due 20 ms after it.
        let reply = MitReply {
            id: 1,
            position: 0.0,
            velocity: 0.0,
            torque: 0.0,
            temperature_c: Some(30),
            error: Some(0),
        };
        let f = d.codec().encode_reply(&reply).unwrap();
        assert!(d.on_frame(7_000_000, &f));
        assert_eq!(d.next_deadline(), Some(27_000_001));
        // Not yet run out at the deadline's last instant, a fault from it on.
        tx.clear();
        d.poll(27_000_000, &DriveRequest::force(1.0), &mut tx);
        assert_eq!(d.feedback().state, DriveState::Enabled);
        d.poll(27_000_001, &DriveRequest::force(1.0), &mut tx);
        assert!(matches!(
            d.feedback().state,
            DriveState::Fault(DriveFault {
                cause: FaultCause::FeedbackTimeout,
                ..
            })
        ));
        // Out of motor mode and silent: no timer left.
        assert_eq!(d.next_deadline(), None);
    }
}
