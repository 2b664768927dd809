//! The process calls of [`Cia402Drive`]'s poll, one per object, in
//! CANopenNode's `CO_process` order (the parent module's `poll` calls them).

use super::{push_opt, Cia402Drive, Phase};
use crate::can::Frame;
use crate::drive::cia402::nmt::{self, HeartbeatStatus, NmtState};
use crate::drive::cia402::power::{PowerState, PowerTarget};
use crate::drive::cia402::startup::{self, Progress, StartupResult};
use crate::drive::cia402::Cia402Event;
use crate::drive::transmission::torque_to_permille;
use crate::drive::{DriveCommand, DriveFault, DriveRequest, FaultCause, TxFrames};

/// The process calls of [`crate::drive::DriveBackend::poll`], one per object.
impl Cia402Drive {
    /// SDO client: its answer timeout (an abort goes out) and the result.
    pub(super) fn process_sdo(&mut self, now_ns: u64, tx: &mut TxFrames) {
        let mut sdo_out = None;
        if let Some(r) = self.sdo.poll(now_ns, &mut sdo_out) {
            self.on_sdo_result(r);
        }
        push_opt(tx, sdo_out);
    }

    /// Start-up sequence: its next step; once done, the heartbeat consumer
    /// and the TPDO supervision start.
    pub(super) fn process_startup(&mut self, now_ns: u64, tx: &mut TxFrames) {
        let Phase::Startup(s) = &mut self.phase else {
            return;
        };
        let mut out = [None, None];
        let ev = &mut self.events;
        s.poll(now_ns, &mut self.sdo, &mut out, &mut |e| {
            ev.push(Cia402Event::Startup(e))
        });
        for f in out {
            push_opt(tx, f);
        }
        match s.progress() {
            Progress::Done(r) => {
                self.events.push(Cia402Event::Operational(r));
                let hb_timeout = if r.heartbeat {
                    self.timers.heartbeat_ns
                } else {
                    0
                };
                self.hb.start(hb_timeout, now_ns);
                self.timers.operational_since = Some(now_ns);
                self.phase = Phase::Operational(r);
            }
            Progress::Failed(err) => {
                self.events.push(Cia402Event::StartupFailed(err));
                self.phase = Phase::Failed {
                    err,
                    since_ns: now_ns,
                };
            }
            Progress::Running(_) => {}
        }
    }

    /// A failed start-up: again on a fault reset, or after `retry_ms`.
    pub(super) fn process_retry(&mut self, now_ns: u64, since_ns: u64, reset_edge: bool) {
        let retry_due = self
            .timers
            .retry_ns
            .is_some_and(|r| now_ns.saturating_sub(since_ns) >= r);
        if reset_edge || retry_due {
            self.fault = None;
            self.restart();
        }
    }

    /// Heartbeat consumer: a lost or non-operational heartbeat is a fault.
    /// Returns whether the drive still says it is not yet operational
    /// (within the grace after NMT Start, counted from `since`): it is held
    /// disabled then, since a pre-operational drive acts on no RPDO and a
    /// stop sent later would not reach it either.
    pub(super) fn process_heartbeat(&mut self, now_ns: u64, since: u64) -> bool {
        let hb = self.hb.status(now_ns);
        let awaiting_operational = matches!(
            hb,
            HeartbeatStatus::Alive(NmtState::PreOperational | NmtState::BootUp)
        );
        match hb {
            HeartbeatStatus::Lost => self.latch(DriveFault::new(FaultCause::HeartbeatLost)),
            HeartbeatStatus::Alive(NmtState::Operational) => self.hb_operational = true,
            // A heartbeat the drive queued before it acted on NMT Start may
            // still say pre-operational: not a fault before the first
            // operational one, for at most the consumer timeout
            // (heartbeat_timeout_ms, at least 2 × heartbeat_ms: a drive that
            // stalls at start-up may need longer than two of its periods).
            // Only pre-operational (or the boot-up message before the first
            // heartbeat): Stopped is a fault at once. While it lasts the
            // power machine is held disabled with zero torque, so nothing
            // is enabled on a drive that may not act on RPDOs.
            HeartbeatStatus::Alive(NmtState::PreOperational | NmtState::BootUp)
                if self.hb_operational
                    || now_ns.saturating_sub(since) > self.timers.pre_operational_grace_ns =>
            {
                self.latch(DriveFault::new(FaultCause::HeartbeatLost))
            }
            HeartbeatStatus::Alive(NmtState::PreOperational | NmtState::BootUp) => {}
            // Stopped: no PDOs either way, a fault at once.
            HeartbeatStatus::Alive(NmtState::Stopped) => {
                self.latch(DriveFault::new(FaultCause::HeartbeatLost))
            }
            _ => {}
        }
        awaiting_operational
    }

    /// TPDO feedback age: every mapped TPDO must keep coming, since one that
    /// stops while the other goes on freezes the objects it maps (TPDO1:
    /// statusword and position) behind a fresh-looking stamp. The fault's
    /// code names the COB-ID.
    pub(super) fn process_tpdo(&mut self, now_ns: u64, since: u64) {
        let (oldest, k) = self.oldest_tpdo();
        self.stale = now_ns.saturating_sub(oldest.unwrap_or(since)) > self.timers.feedback_ns;
        if self.stale {
            self.latch(DriveFault {
                cause: FaultCause::FeedbackTimeout,
                code: u32::from([0x180u16, 0x280][k] + u16::from(self.node)),
            });
        }
    }

    /// Statusword supervision: the drive's fault state, and leaving
    /// Operation Enabled unasked. Returns the power state it reports.
    pub(super) fn process_statusword(&mut self, req: &DriveRequest) -> PowerState {
        let pstate = self
            .statusword
            .map(PowerState::from_statusword)
            .unwrap_or(PowerState::NotReadyToSwitchOn);
        if matches!(pstate, PowerState::Fault | PowerState::FaultReactionActive)
            && self.fault.is_none()
        {
            self.latch(DriveFault::new(FaultCause::DriveReported));
            self.error_code_pending = true;
        }
        // Once enabled under a force request, a drive that leaves Operation
        // Enabled unasked (STO low, its own quick stop, an internal disable)
        // is a fault at once: the power machine must not re-enable it by
        // itself with whatever force the controller built up meanwhile.
        // Before the first enable (start-up) it stays "not ready".
        // After the master's own stop, it arms only once the drive was seen
        // out of Operation Enabled (the stop took effect) and back in it.
        match (self.fault, req.command, pstate) {
            (None, DriveCommand::Force(_), PowerState::OperationEnabled) => {
                self.armed |= self.may_arm
            }
            (None, DriveCommand::Force(_), _) if self.armed => {
                self.armed = false;
                self.latch(DriveFault {
                    cause: FaultCause::LeftOperationEnabled,
                    code: u32::from(self.statusword.unwrap_or(0)),
                });
            }
            (None, DriveCommand::Force(_), _) => self.may_arm = true,
            _ => {
                self.armed = false;
                self.may_arm = false;
            }
        }
        pstate
    }

    /// After a drive fault: read its error code 0x603F once the SDO client
    /// is free.
    pub(super) fn process_error_code(&mut self, now_ns: u64, tx: &mut TxFrames) {
        if self.error_code_pending && !self.sdo.busy() {
            if let Ok(f) = self.sdo.upload(now_ns, 0x603F, 0) {
                push_opt(tx, f);
                self.error_code_pending = false;
            }
        }
    }

    /// The operator's fault reset edge; `true` if it restarted the start-up
    /// (the rest of this poll is skipped then).
    pub(super) fn process_fault_reset(&mut self, pstate: PowerState) -> bool {
        match self.fault.map(|f| f.cause) {
            // Communication lost: the drive may have rebooted; configure again.
            Some(
                FaultCause::HeartbeatLost | FaultCause::FeedbackTimeout | FaultCause::Configuration,
            ) => {
                self.fault = None;
                self.restart();
                return true;
            }
            // Nothing to reset in the drive unless it is in Fault: the
            // operator's clear is what re-arms it.
            Some(FaultCause::LeftOperationEnabled)
                if !matches!(pstate, PowerState::Fault | PowerState::FaultReactionActive) =>
            {
                self.fault = None;
            }
            Some(_) => self.power.request_fault_reset(),
            None => {}
        }
        false
    }

    /// Power machine: a drive-side fault clears once the drive left its
    /// fault state after a reset; then one hop towards the target.
    /// Returns the controlword.
    pub(super) fn process_power(
        &mut self,
        now_ns: u64,
        req: &DriveRequest,
        pstate: PowerState,
        awaiting_operational: bool,
    ) -> u16 {
        if let Some(f) = self.fault {
            if matches!(
                f.cause,
                FaultCause::DriveReported | FaultCause::Emergency | FaultCause::Unencodable
            ) && !matches!(pstate, PowerState::Fault | PowerState::FaultReactionActive)
                && !self.power.resetting()
                && self.reset_done
            {
                self.fault = None;
                self.reset_done = false;
            }
        }
        let target = match (self.fault, req.command) {
            (Some(_), _) => PowerTarget::Disabled,
            (None, DriveCommand::Force(_)) if awaiting_operational => PowerTarget::Disabled,
            (None, DriveCommand::Force(_)) => PowerTarget::Enabled,
            // No drive-side hold: its stop (config refuses hold_open).
            (None, DriveCommand::Disabled | DriveCommand::HoldOpen) => PowerTarget::Disabled,
            (None, DriveCommand::QuickStop) => PowerTarget::QuickStop,
        };
        let was_resetting = self.power.resetting();
        let step = self.power.step(now_ns, pstate, target);
        if was_resetting && !self.power.resetting() {
            self.reset_done = true;
        }
        if step.stuck && !self.stuck {
            self.events.push(Cia402Event::PowerStageStuck(pstate));
        }
        self.stuck = step.stuck;
        step.controlword
    }

    /// RPDO1: the controlword and the torque setpoint (zero unless enabled
    /// under a force request with no fault).
    pub(super) fn process_rpdo(
        &mut self,
        r: &StartupResult,
        req: &DriveRequest,
        pstate: PowerState,
        awaiting_operational: bool,
        controlword: u16,
        tx: &mut TxFrames,
    ) {
        let mut torque_pm = 0i16;
        if let (None, DriveCommand::Force(f), PowerState::OperationEnabled, false) =
            (self.fault, req.command, pstate, awaiting_operational)
        {
            // Beyond the force limit is a fault, not a clamp; within it, the
            // rounding to ‰ may exceed the rounded-down 0x6072 by 1: clamped.
            let tau = self.trans.force_to_torque(f);
            let lim = i16::try_from(r.max_torque_permille).unwrap_or(i16::MAX);
            match torque_to_permille(tau, r.rated_torque_nm, u16::MAX) {
                Ok(pm) if tau.abs() <= self.torque_limit_nm * (1.0 + 1e-9) => {
                    torque_pm = pm.clamp(-lim, lim)
                }
                _ => self.latch(DriveFault::new(FaultCause::Unencodable)),
            }
        }
        let mut buf = [0u8; 8];
        r.rpdo.write(&mut buf, 0x6040, i64::from(controlword));
        r.rpdo.write(&mut buf, 0x6071, i64::from(torque_pm));
        // Extra objects of a fixed mapping, each with its defined value
        // (the start-up refused any other).
        for e in r.rpdo.entries() {
            if let Some(v) = startup::rpdo_extra(e.index, r.max_torque_permille) {
                r.rpdo.write(&mut buf, e.index, v);
            }
        }
        push_opt(
            tx,
            Frame::new_standard(startup::Pdo::Rpdo1.cob(self.node), &buf[..r.rpdo.bytes()]),
        );
    }

    /// The master's heartbeat, where the drive guards the master by
    /// consuming it (0x1016) instead of an RPDO timeout.
    pub(super) fn process_master_heartbeat(
        &mut self,
        now_ns: u64,
        r: &StartupResult,
        tx: &mut TxFrames,
    ) {
        if r.needs_master_heartbeat && now_ns >= self.timers.master_heartbeat_due {
            self.timers.master_heartbeat_due =
                now_ns.saturating_add(self.timers.master_heartbeat_ns);
            push_opt(
                tx,
                nmt::heartbeat(self.cfg.master_node_id, NmtState::Operational),
            );
        }
    }
}
