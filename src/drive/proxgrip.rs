//! The proxgrip drive protocol as a [`DriveBackend`]: drives whose firmware
//! speaks proxgrip's own `MotorCommandN` / `MotorFeedbackN` frames
//! (`[drive] protocol = "proxgrip"`, the default). The codec stays in
//! [`crate::can::codec`]; the mapping table is in the [`crate::drive`] header.
//!
//! What belongs to this firmware and therefore lives here, not in the core:
//!
//! - **The re-enable handshake.** A drive that tripped its command watchdog
//!   (no valid command within `can.command_watchdog_ms`) resumes only on an
//!   Enable 0 → 1 edge, so under a `Force` request the backend alternates
//!   Enable (and sends 0 N) while the drive reports the trip. Never under
//!   `HoldOpen`: the hold-open safe state must not re-arm a tripped drive
//!   before the operator's `clear`.
//! - **Its grace.** A trip counts as a fault (`WatchdogTripped`) only while
//!   the daemon wants torque ([`Supervision::expect_enabled`]) and more than
//!   2 × `can.command_watchdog_ms` after [`Supervision::armed_since`]
//!   (readiness, a `clear`, the end of the start policy "disabled"): the time
//!   the handshake needs.
//! - **The enable timer.** Commanded enabled (and not in the handshake,
//!   which has its own grace), a drive that does not report `Enabled` within
//!   `safety.drive_enable_timeout_ms` is faulted (`EnableTimeout`).
//! - **The status bits.** `Fault` → `DriveReported`, `Overcurrent` →
//!   `Overcurrent`; live bits of the firmware, which has no fault reset:
//!   a `fault_reset` request does nothing here, the fault lasts while the
//!   bit is set.
//! - **The safe-frame rewrite.** A setpoint the frame cannot carry (a bug:
//!   the configuration keeps `control.force_limit` inside the DBC range) is
//!   never dropped: a zero-torque disabled frame goes out instead, and the
//!   backend reports `Unencodable` for the cycle after.
//!
//! Frames: the core checks the E2E protection (CRC, rolling counter,
//! counted and windowed with the sensor frames') of every frame on the
//! gripper's ID block before it offers one to the drives, so
//! [`on_frame`](DriveBackend::on_frame) decodes without counter supervision.
//! Each finger's backend keeps its command stream's rolling counter.
//! Position and velocity are already fingertip units (identity
//! transmission). No events are queued: the core latches and reports the
//! faults like any backend's.

use super::config::DriveSections;
use super::{
    DriveBackend, DriveCommand, DriveFault, DriveFeedback, DriveRequest, DriveState, FaultCause,
    NotReady, Supervision, TxFrames,
};
use crate::can::codec::{DriveMode, DriveStatus, MotorCommand, MotorFeedback};
use crate::can::{Codec, Finger, Frame, Message, MessageKind};

/// One finger's proxgrip drive.
#[derive(Debug, Clone, Copy)]
pub struct ProxgripDrive {
    finger: Finger,
    codec: Codec,
    /// Time a tripped drive gets to come back after the daemon arms it [ns].
    watchdog_grace_ns: u64,
    /// Time a drive commanded enabled gets to report `Enabled` [ns].
    enable_timeout_ns: u64,
    /// The newest feedback and its receive time [ns].
    feedback: Option<(MotorFeedback, u64)>,
    /// The daemon's supervision as of `now_ns` (from [`DriveBackend::supervise`]).
    sup: Supervision,
    now_ns: u64,
    /// Enable sent last cycle (the handshake alternates it).
    last_enable: bool,
    /// Since when the drive, commanded enabled, has not reported `Enabled`,
    /// and the [`Supervision::enable_epoch`] that timer belongs to.
    enable_pending_since: Option<u64>,
    pending_epoch: u32,
    /// Rolling counter of this finger's `MotorCommand` stream.
    counter: u8,
    /// The last poll's setpoint could not be encoded (the safe frame went out).
    unencodable: bool,
    /// Force the last poll sent [N].
    commanded: f64,
}

impl ProxgripDrive {
    /// Takes finger `finger`'s feedback `m`, received at `rx_ns`, already
    /// E2E-checked and decoded by the daemon core (the frame is on the
    /// gripper's ID block, so it is decoded once, there); `false` if it is
    /// another finger's.
    pub fn accept_feedback(&mut self, finger: Finger, m: MotorFeedback, rx_ns: u64) -> bool {
        if finger != self.finger {
            return false;
        }
        self.feedback = Some((m, rx_ns));
        true
    }

    /// Finger `finger`'s drive: IDs from `codec`, the handshake grace
    /// `watchdog_grace_ns`, the enable timeout `enable_timeout_ns`.
    pub fn new(
        finger: Finger,
        codec: Codec,
        watchdog_grace_ns: u64,
        enable_timeout_ns: u64,
    ) -> Self {
        Self {
            finger,
            codec,
            watchdog_grace_ns,
            enable_timeout_ns,
            feedback: None,
            sup: Supervision::default(),
            now_ns: 0,
            last_enable: false,
            enable_pending_since: None,
            pending_epoch: 0,
            counter: 0,
            unencodable: false,
            commanded: 0.0,
        }
    }

    /// Finger `finger`'s drive of validated sections: grace
    /// 2 × `can.command_watchdog_ms`, timeout `safety.drive_enable_timeout_ms`.
    pub fn from_config<'a>(finger: Finger, cfg: impl Into<DriveSections<'a>>) -> Self {
        let cfg = cfg.into();
        let ms = |v: f64| (v * 1e6) as u64;
        Self::new(
            finger,
            Codec::from_config(cfg.can),
            ms(2.0 * cfg.can.command_watchdog_ms),
            ms(cfg.enable_timeout_ms),
        )
    }

    /// The status bits of the newest feedback, if any.
    pub fn status(&self) -> Option<DriveStatus> {
        self.feedback.map(|(f, _)| f.status)
    }

    /// The enable timer, if it belongs to the current epoch.
    fn pending(&self) -> Option<u64> {
        self.enable_pending_since
            .filter(|_| self.pending_epoch == self.sup.enable_epoch)
    }

    /// The state at `now_ns` under `sup` (see the module documentation).
    fn state(&self) -> DriveState {
        let Some((fb, _)) = self.feedback else {
            return DriveState::NotReady(NotReady::NoResponse);
        };
        let st = fb.status;
        let now = self.now_ns;
        let watchdog = self.sup.expect_enabled
            && st.watchdog_tripped
            && self
                .sup
                .armed_since
                .is_some_and(|t| now.saturating_sub(t) > self.watchdog_grace_ns);
        let not_enabled = self
            .pending()
            .is_some_and(|t| now.saturating_sub(t) > self.enable_timeout_ns);
        let cause = if st.fault {
            Some(FaultCause::DriveReported)
        } else if st.overcurrent {
            Some(FaultCause::Overcurrent)
        } else if watchdog {
            Some(FaultCause::WatchdogTripped)
        } else if not_enabled {
            Some(FaultCause::EnableTimeout)
        } else if self.unencodable {
            Some(FaultCause::Unencodable)
        } else {
            None
        };
        match (cause, st.enabled) {
            (Some(c), _) => DriveState::Fault(DriveFault::new(c)),
            (None, true) => DriveState::Enabled,
            (None, false) => DriveState::Ready,
        }
    }

    fn next_counter(&mut self) -> u8 {
        let c = self.counter;
        self.counter = (c + 1) & 0x0F;
        c
    }
}

impl DriveBackend for ProxgripDrive {
    fn on_frame(&mut self, now_ns: u64, frame: &Frame) -> bool {
        // Only this finger's feedback ID is decoded (the core has decoded
        // and checked every frame on the block already).
        let own = self.codec.id(MessageKind::MotorFeedback(self.finger));
        if frame.raw_id() != u32::from(own) {
            return false;
        }
        match self.codec.decode(frame).map(|d| d.message) {
            Ok(Message::MotorFeedback(f, m)) if f == self.finger => {
                let rx_ns = match frame.timestamp_ns() {
                    0 => now_ns,
                    t => t,
                };
                self.accept_feedback(f, m, rx_ns)
            }
            _ => false,
        }
    }

    fn poll(&mut self, now_ns: u64, request: &DriveRequest, tx: &mut TxFrames) {
        self.now_ns = now_ns;
        if self.pending_epoch != self.sup.enable_epoch {
            self.enable_pending_since = None;
            self.pending_epoch = self.sup.enable_epoch;
        }
        let (mode, want, force) = match request.command {
            DriveCommand::Force(f) => (DriveMode::Force, true, f),
            DriveCommand::HoldOpen => (DriveMode::HoldOpen, true, 0.0),
            DriveCommand::Disabled | DriveCommand::QuickStop => (DriveMode::Disabled, false, 0.0),
        };
        let tripped = self.status().is_some_and(|s| s.watchdog_tripped);
        let reports_enabled = self.status().is_some_and(|s| s.enabled);
        // Re-enable handshake (Force only, see the module documentation).
        let handshake = matches!(request.command, DriveCommand::Force(_)) && tripped;
        let enable = want && !(handshake && self.last_enable);
        self.last_enable = enable;
        // Enabled-bit supervision only while enable is held: a drive
        // reporting its trip is covered by the trip's grace and handshake.
        self.enable_pending_since = match (
            enable && !tripped && !reports_enabled,
            self.enable_pending_since,
        ) {
            (false, _) => None,
            (true, None) => Some(now_ns),
            (true, since) => since,
        };
        let force = if enable { force } else { 0.0 };
        let counter = self.next_counter();
        let msg = |force, enable, mode| {
            Message::MotorCommand(
                self.finger,
                MotorCommand {
                    force,
                    enable,
                    mode,
                },
            )
        };
        match self.codec.encode(&msg(force, enable, mode), counter) {
            Ok(f) => {
                tx.push(f);
                self.unencodable = false;
                self.commanded = force;
            }
            Err(_) => {
                // Never drop a command silently: zero torque, and a fault.
                if let Ok(f) = self
                    .codec
                    .encode(&msg(0.0, false, DriveMode::Disabled), counter)
                {
                    tx.push(f);
                }
                self.unencodable = true;
                self.commanded = 0.0;
            }
        }
    }

    fn feedback(&self) -> DriveFeedback {
        let (position, velocity, stamp_ns) = match self.feedback {
            // 0 means "none yet" in DriveFeedback: a frame received at
            // t = 0 counts as 1 ns.
            Some((m, rx)) => (m.position, m.velocity, rx.max(1)),
            None => (0.0, 0.0, 0),
        };
        DriveFeedback {
            position,
            velocity,
            force: None,
            stamp_ns,
            // No timeout of its own: the core's feedback age is the check.
            stale: false,
            state: self.state(),
        }
    }

    fn supervise(&mut self, now_ns: u64, sup: &Supervision) {
        self.now_ns = now_ns;
        self.sup = *sup;
    }

    fn commanded_force(&self) -> Option<f64> {
        Some(self.commanded)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can::codec::DriveStatus;

    const GRACE: u64 = 40_000_000;
    const ENABLE: u64 = 100_000_000;

    fn drive() -> (ProxgripDrive, Codec) {
        let codec = Codec::new(0x100, 3);
        (
            ProxgripDrive::new(Finger::Right, codec, GRACE, ENABLE),
            codec,
        )
    }

    fn feedback(codec: &Codec, counter: u8, status: DriveStatus) -> Frame {
        let m = Message::MotorFeedback(
            Finger::Right,
            MotorFeedback {
                position: 0.05,
                velocity: 0.0,
                status,
            },
        );
        codec.encode(&m, counter).unwrap()
    }

    fn sent(codec: &Codec, tx: &TxFrames) -> MotorCommand {
        match codec.decode(tx.iter().next().unwrap()).unwrap().message {
            Message::MotorCommand(Finger::Right, c) => c,
            m => panic!("{m:?}"),
        }
    }

    fn armed(at: u64) -> Supervision {
        Supervision {
            armed_since: Some(at),
            expect_enabled: true,
            enable_epoch: 0,
        }
    }

    #[test]
    fn takes_only_its_own_feedback() {
        let (mut d, codec) = drive();
        assert_eq!(
            d.feedback().state,
            DriveState::NotReady(NotReady::NoResponse)
        );
        let other = Message::MotorFeedback(
            Finger::Left,
            MotorFeedback {
                position: 0.0,
                velocity: 0.0,
                status: DriveStatus::default(),
            },
        );
        assert!(!d.on_frame(5, &codec.encode(&other, 0).unwrap()));
        assert!(d.on_frame(7, &feedback(&codec, 0, DriveStatus::default())));
        let fb = d.feedback();
        assert!((fb.position - 0.05).abs() < 1e-9, "{fb:?}");
        assert_eq!((fb.stamp_ns, fb.state), (7, DriveState::Ready));
    }

    #[test]
    fn tripped_drive_gets_the_enable_edge_and_faults_after_the_grace() {
        let (mut d, codec) = drive();
        let trip = DriveStatus {
            watchdog_tripped: true,
            ..Default::default()
        };
        d.on_frame(0, &feedback(&codec, 0, trip));
        let mut enables = Vec::new();
        for k in 0..4u64 {
            let now = k * 1_000_000;
            d.supervise(now, &armed(0));
            let mut tx = TxFrames::new();
            d.poll(now, &DriveRequest::force(3.0), &mut tx);
            let c = sent(&codec, &tx);
            enables.push(c.enable);
            assert_eq!(c.force, if c.enable { 3.0 } else { 0.0 });
            assert_eq!(d.commanded_force(), Some(c.force));
        }
        assert_eq!(enables, [true, false, true, false]);
        d.supervise(GRACE, &armed(0));
        assert_eq!(d.feedback().state, DriveState::Ready, "inside the grace");
        d.supervise(GRACE + 1, &armed(0));
        assert_eq!(
            d.feedback().state,
            DriveState::Fault(DriveFault::new(FaultCause::WatchdogTripped))
        );
        // Not while the daemon wants no torque, nor before it is armed.
        let idle = Supervision {
            expect_enabled: false,
            ..armed(0)
        };
        d.supervise(GRACE + 1, &idle);
        assert_eq!(d.feedback().state, DriveState::Ready);
        // HoldOpen never alternates Enable.
        for _ in 0..2 {
            let mut tx = TxFrames::new();
            d.poll(0, &DriveRequest::new(DriveCommand::HoldOpen), &mut tx);
            let c = sent(&codec, &tx);
            assert!(c.enable && c.mode == DriveMode::HoldOpen && c.force == 0.0);
        }
    }

    #[test]
    fn enable_timer_runs_while_enabled_and_restarts_with_a_new_epoch() {
        let (mut d, codec) = drive();
        d.on_frame(0, &feedback(&codec, 0, DriveStatus::default()));
        let mut sup = armed(0);
        let mut tx = TxFrames::new();
        d.supervise(10, &sup);
        d.poll(10, &DriveRequest::force(1.0), &mut tx);
        d.supervise(10 + ENABLE + 1, &sup);
        assert_eq!(
            d.feedback().state,
            DriveState::Fault(DriveFault::new(FaultCause::EnableTimeout))
        );
        sup.enable_epoch = 1;
        d.supervise(10 + ENABLE + 1, &sup);
        assert_eq!(
            d.feedback().state,
            DriveState::Ready,
            "timer of the old epoch"
        );
        d.on_frame(
            0,
            &feedback(
                &codec,
                1,
                DriveStatus {
                    overcurrent: true,
                    enabled: true,
                    ..Default::default()
                },
            ),
        );
        assert_eq!(
            d.feedback().state,
            DriveState::Fault(DriveFault::new(FaultCause::Overcurrent))
        );
    }

    #[test]
    fn disabled_and_quick_stop_send_zero_torque() {
        let (mut d, codec) = drive();
        for command in [DriveCommand::Disabled, DriveCommand::QuickStop] {
            let mut tx = TxFrames::new();
            d.poll(0, &DriveRequest::new(command).with_reset(), &mut tx);
            assert!(sent(&codec, &tx).is_disabled_zero());
        }
    }

    #[test]
    fn an_unencodable_setpoint_sends_the_safe_frame_and_faults() {
        let (mut d, codec) = drive();
        d.on_frame(0, &feedback(&codec, 0, DriveStatus::default()));
        d.supervise(1, &armed(0));
        let mut tx = TxFrames::new();
        d.poll(1, &DriveRequest::force(1e9), &mut tx);
        assert!(sent(&codec, &tx).is_disabled_zero());
        assert_eq!(d.commanded_force(), Some(0.0));
        assert_eq!(
            d.feedback().state,
            DriveState::Fault(DriveFault::new(FaultCause::Unencodable))
        );
        let mut tx = TxFrames::new();
        d.poll(2, &DriveRequest::force(1.0), &mut tx);
        assert_eq!(sent(&codec, &tx).force, 1.0);
        assert_ne!(
            d.feedback().state,
            DriveState::Fault(DriveFault::new(FaultCause::Unencodable))
        );
    }
}
