//! The fault supervisor: detect every cause present ([`Judge`], [`Detected`]),
//! latch it, and clear the latch once no cause blocks.
//!
//! Every cause is latched as it appears, also while another is latched; the
//! first one stays the reported fault until a clear. An e-stop is a request,
//! not a condition: only a clear that succeeds ends it.

use super::report::CommandError;
use super::Core;
use crate::can::codec::DaemonState;
use crate::can::BusState;
use crate::config::SafeState;
use crate::control::{Phase, Sample};
use crate::daemon::fault::{Fault, FaultCode, FaultSet};
use crate::drive::{DriveState, FaultCause};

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
    /// The tick's supervision: backend faults wait out the post-clear
    /// grace while `grace` runs.
    Tick { grace: bool },
    /// A `clear`: every fact, no grace; backend faults their reset may
    /// remove do not block ([`Detected::blocking`]).
    Clear,
}

impl Core {
    /// The tick's supervision: latches every cause found at `now_ns` that
    /// is not latched yet, and the drive fault details.
    pub(super) fn supervise(&mut self, now_ns: u64) {
        let grace = self.timers.reset_grace(now_ns);
        let found = self.detect(now_ns, Judge::Tick { grace });
        for code in found.set.iter() {
            if !self.causes.contains(code) {
                self.latch(now_ns, code, found.finger[code.index()]);
            }
        }
        self.latch_drive_details();
    }

    /// Stuck-sensor cross-checks over the grasp, at sample `s` (found at
    /// the next [`Core::detect`]).
    pub(super) fn watch(&mut self, s: &Sample) {
        let phase = match self.state {
            DaemonState::Approaching => Phase::Approach,
            DaemonState::Contact | DaemonState::Holding => Phase::Contact,
            DaemonState::Releasing if self.grasp.is_some() => Phase::Release,
            _ => Phase::Off,
        };
        let sat = [0, 1].map(|j| self.sensors[j].is_some_and(|x| x.msg.rli_saturated));
        self.monitor.update(s, self.frame_skew_s(), sat, phase);
    }

    /// Every fault condition present now, and the first of them.
    fn detect(&self, now_ns: u64, judge: Judge) -> Detected {
        let mut d = Detected::default();
        if self.bus == BusState::BusOff {
            d.add(FaultCode::BusOff, None);
        }
        if self.e2e_window.present(now_ns)
            || (judge != Judge::Clear && self.e2e_window.tripped_since(self.last.t_ns))
        {
            d.add(FaultCode::E2eErrors, None);
        }
        if self.ready_since_ns.is_none() {
            return d;
        }
        for j in 0..2 {
            if let Some(s) = self.sensors[j] {
                if self.timers.sensor_expired(j, now_ns) {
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
    /// fault reset acts later ([`crate::drive::DriveSet::fault_reset_grace`])
    /// gets `safety.drive_enable_timeout_ms` to leave its fault; still
    /// faulted then, it latches again. The grace delays only that: the
    /// feedback age is a fact no reset changes (a backend that has not
    /// heard from its drive since keeps the old stamp, or has none: no
    /// sample, zero torque).
    fn detect_drive(&self, now_ns: u64, j: usize, judge: Judge, d: &mut Detected) {
        let grace = judge == Judge::Tick { grace: true };
        // At a clear the backend's own timeout counts too, where shorter.
        let stale = judge == Judge::Clear && self.drive_stale[j];
        if stale || self.timers.feedback_expired(j, now_ns) {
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
        let Some(f) = self.feedback[j] else { return };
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

    /// Latches `code` (of `finger`) at `now_ns`: counted when it joins the
    /// causes, the first fault if none is latched; the grasp ends.
    pub(super) fn latch(&mut self, now_ns: u64, code: FaultCode, finger: Option<u8>) {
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
        self.timers.grasp_ended();
        self.state = DaemonState::Fault;
    }

    /// The code the bus and the telemetry report: `estop` while one is
    /// latched (it decides the drives' state), else the first fault.
    pub(super) fn reported_code(&self) -> u8 {
        if self.causes.contains(FaultCode::EStop) {
            FaultCode::EStop.code()
        } else {
            self.fault.map_or(0, |f| f.code.code())
        }
    }

    /// Whether the drives hold the fingers open now: faulted (also by a
    /// fault latched in this tick: a late one must not send one tick of
    /// stop before the hold, proxgrip's Enable 0 → 1 edge would re-arm a
    /// tripped drive) in the hold-open safe state. An e-stop always wins:
    /// zero torque whatever else is latched.
    pub(super) fn holds_open(&self) -> bool {
        self.state == DaemonState::Fault
            && self.safety.safe_state == SafeState::HoldOpen
            && !self.causes.contains(FaultCode::EStop)
    }

    /// `clear`: refused while any cause is present (E2E errors count until
    /// their window expires), judged on the facts: no post-clear grace, and
    /// a backend fault blocks unless the backend's own reset may remove it.
    /// The clear re-arms the drives first ([`Core::rearm_drives`]), so a
    /// drive that must come back within a grace is judged from here.
    pub(super) fn clear(&mut self, now_ns: u64) -> Result<(), CommandError> {
        if self.fault.is_none() {
            return self.retry_startup();
        }
        let saved = self.rearm_drives(now_ns);
        let present = self.detect(now_ns, Judge::Clear);
        if let Some(code) = present.blocking {
            self.restore_arming(now_ns, saved);
            self.refuse_clear(present.set);
            return Err(CommandError::FaultPersists(code));
        }
        self.accept_clear(now_ns);
        Ok(())
    }

    /// A failed drive start-up is not latched (no torque was ever
    /// possible), but `clear` is how the operator retries it (the only way
    /// with `retry_ms = 0`).
    fn retry_startup(&mut self) -> Result<(), CommandError> {
        let failed_startup = self.drive_state.iter().any(
            |s| matches!(s, Some(DriveState::Fault(f)) if f.cause == FaultCause::Configuration),
        );
        if !failed_startup {
            return Err(CommandError::wrong_state(self.state));
        }
        self.drive_reset = true;
        Ok(())
    }

    /// A refused clear: the causes that are gone leave the set, so `status`
    /// shows what still blocks (`present`). It changes nothing else: no
    /// reset goes to the backends, no present cause leaves the set, and an
    /// e-stop stays, so the drives stay at zero torque.
    fn refuse_clear(&mut self, present: FaultSet) {
        let estop = self.causes.contains(FaultCode::EStop);
        self.causes = self.causes.intersection(present);
        if estop {
            self.causes.insert(FaultCode::EStop);
        }
        for c in present.iter() {
            if self.causes.insert(c) {
                self.counters.faults[c.index()] += 1;
            }
        }
    }

    /// A clear that goes through: the backends' fault reset (CiA 402:
    /// controlword bit 7 edge; a lost drive is configured again; MIT: the
    /// latched fault; proxgrip has none), and where it acts later, time for
    /// it to act before their faults count again. The start policy
    /// "disabled" outlives a clear: the drives stay at zero torque until a
    /// motion command.
    fn accept_clear(&mut self, now_ns: u64) {
        self.drive_reset = true;
        if self.drives.fault_reset_grace() {
            self.timers.start_reset_grace(now_ns);
        }
        self.e2e_window.reset();
        self.fault = None;
        self.causes = FaultSet::EMPTY;
        self.drive_latched = [None; 2];
        self.state = DaemonState::Idle;
        self.refresh_supervised(now_ns);
        self.hold_target = self.positions().unwrap_or(self.x_open);
    }
}
