//! Drive arbitration and supervision: what the core asks of the two finger
//! backends each tick (force, disabled, quick stop, hold open, the
//! protocol's stop), the [`Supervision`] it hands them (since when it has
//! wanted torque, whether it wants it now, the enable epoch), and their
//! feedback taken into the core's view.

use super::clock::FeedbackIn;
use super::report::TxFrames;
use super::timers::stamp;
use super::Core;
use crate::can::codec::DaemonState;
use crate::config::SafeState;
use crate::daemon::fault::FaultCode;
use crate::drive::{
    DriveCommand, DriveEvent, DriveRequest, Impedance, Supervision, TxFrames as DriveTx,
};

/// The drives' arming before a clear re-armed them, to restore when the
/// clear is refused.
#[derive(Debug, Clone, Copy)]
pub(super) struct Arming {
    armed_since: Option<u64>,
    epoch: u32,
}

impl Core {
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
    pub(super) fn refresh_drive(&mut self, j: usize, now_ns: u64) {
        let sup = self.supervision();
        self.drives.supervise(j, now_ns, &sup);
        let fb = self.drives.feedback(j);
        self.drive_state[j] = Some(fb.state);
        self.drive_stale[j] = fb.stale;
        let stamp_ns = stamp(fb.stamp_ns);
        self.feedback[j] = stamp_ns.map(|rx_ns| FeedbackIn {
            position: fb.position,
            velocity: fb.velocity,
            rx_ns,
        });
        self.timers.feedback_heard(j, stamp_ns);
    }

    /// After a change of the supervision between cycles (a clear, the end
    /// of the start policy "disabled"): the states of backends that depend
    /// on it, at `now_ns`. The others' views stay as they are.
    pub(super) fn refresh_supervised(&mut self, now_ns: u64) {
        if self.drives.supervised() {
            for j in 0..2 {
                self.refresh_drive(j, now_ns);
            }
        }
    }

    /// Ends the start policy "disabled": the drives are enabled from now on.
    /// A drive that tripped its watchdog while it got disabled commands
    /// resets on the Enable 0 → 1 edge that follows, so the drives are
    /// re-armed now (as after a clear).
    pub(super) fn end_limp(&mut self, now_ns: u64) {
        if std::mem::replace(&mut self.limp, false) {
            self.ready_since_ns = self.ready_since_ns.map(|_| now_ns);
            self.refresh_supervised(now_ns);
        }
    }

    /// A clear re-arms the drives at `now_ns`: a backend with a re-enable
    /// grace (proxgrip's watchdog handshake) restarts it from here, and the
    /// fault re-latches if the drive does not come back within it. Drives
    /// commanded enabled in the hold-open safe state keep their enable
    /// timers: a drive still not enabling blocks the clear. With zero force
    /// nothing was commanded on; the timers restart with the enable that
    /// follows the clear. Returns the arming before, for
    /// [`Core::restore_arming`].
    pub(super) fn rearm_drives(&mut self, now_ns: u64) -> Arming {
        let saved = Arming {
            armed_since: self.ready_since_ns,
            epoch: self.drive_epoch,
        };
        self.ready_since_ns = saved.armed_since.map(|_| now_ns);
        if self.safety.safe_state != SafeState::HoldOpen || self.causes.contains(FaultCode::EStop) {
            self.drive_epoch = self.drive_epoch.wrapping_add(1);
        }
        self.refresh_supervised(now_ns);
        saved
    }

    /// Undoes [`Core::rearm_drives`] (a refused clear).
    pub(super) fn restore_arming(&mut self, now_ns: u64, saved: Arming) {
        self.ready_since_ns = saved.armed_since;
        self.drive_epoch = saved.epoch;
        self.refresh_supervised(now_ns);
    }

    /// Asks each backend for this tick's command and collects its frames;
    /// returns the forces commanded. `forces`: `Some(u)` for force u_j,
    /// `None` for zero torque. Faulted: the e-stop → quick stop; the
    /// hold-open safe state chosen this tick (`hold_open`) → hold open; any
    /// other fault → the protocol's stop
    /// ([`crate::drive::DriveSet::stop_request`]).
    pub(super) fn poll_drives(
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
        // Any other fault: the protocol's stop (MIT: out of motor mode; its
        // zero t_ff is only as exact as the 12-bit field).
        let stop = self.drives.stop_request().command;
        let mut sent = [0.0; 2];
        for j in 0..2 {
            let (command, impedance) = match (quick_stop, faulted, forces) {
                (true, _, _) => (DriveCommand::QuickStop, None),
                (false, true, _) if hold_open => (DriveCommand::HoldOpen, None),
                (false, true, _) => (stop, None),
                (false, false, Some(u)) => (DriveCommand::Force(u[j]), law[j]),
                (false, false, None) => (DriveCommand::Disabled, None),
            };
            let request = DriveRequest {
                command,
                fault_reset,
                impedance,
            };
            self.poll_drive(j, now_ns, &request, out);
            if let DriveCommand::Force(u) = command {
                sent[j] = self.drives.commanded_force(j).unwrap_or(u);
            }
        }
        sent
    }

    /// Both drives asked for the protocol's stop ([`Core::safe_stop`]).
    pub(super) fn poll_stop(&mut self, now_ns: u64, out: &mut TxFrames) {
        let stop = self.drives.stop_request();
        for j in 0..2 {
            self.poll_drive(j, now_ns, &stop, out);
        }
    }

    /// Finger j's backend: supervised, polled with `request`, its frames queued.
    fn poll_drive(&mut self, j: usize, now_ns: u64, request: &DriveRequest, out: &mut TxFrames) {
        let sup = self.supervision();
        let mut tx = DriveTx::new();
        self.drives.supervise(j, now_ns, &sup);
        self.drives.poll(j, now_ns, request, &mut tx);
        tx.iter().for_each(|f| out.push(*f));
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
}
