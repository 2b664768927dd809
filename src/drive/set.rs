//! The two finger drives of one gripper behind [`DriveBackend`], as the
//! daemon core holds them.
//!
//! [`DriveSet::from_config`] builds one backend per finger for
//! `[drive] protocol = "proxgrip" | "cia402" | "mit"`. The backends are held
//! by value in an enum (static dispatch, no `Box`, no allocation after
//! construction), so the core, the virtual-time harness and the RT loop run
//! them alike. What differs between the protocols and the core must know
//! is asked here, in protocol-neutral terms: the orderly stop
//! ([`DriveSet::stop_request`]), whether the cycle's SYNC is needed
//! ([`DriveSet::needs_sync`]), whether a fault reset needs time to act
//! ([`DriveSet::fault_reset_grace`]) and whether the state depends on the
//! daemon's [`Supervision`] ([`DriveSet::supervised`]).
//!
//! Events the backends queue (start-up steps with their object index,
//! refusals and fallbacks, faults, EMCYs) are moved out with
//! [`DriveSet::pop_event`] on the RT path (a copy, nothing else) and logged
//! by a non-RT thread with [`DriveEvent::log`].

use super::cia402::{Cia402Drive, Cia402Event};
use super::config::{DriveProtocol, DriveSections};
use super::mit::{MitDrive, MitEvent};
use super::proxgrip::ProxgripDrive;
use super::{DriveBackend, DriveFeedback, DriveRequest, Supervision, TxFrames};
use crate::can::codec::MotorFeedback;
use crate::can::{Finger, Frame};

/// One finger's backend, whichever protocol.
// Held by value on purpose: a restart of the CiA 402 start-up runs on the
// RT thread and must not allocate.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum AnyDrive {
    /// CiA 402 CST.
    Cia402(Cia402Drive),
    /// MIT mode, torque.
    Mit(MitDrive),
    /// proxgrip `MotorCommand` / `MotorFeedback`.
    Proxgrip(ProxgripDrive),
}

impl DriveBackend for AnyDrive {
    fn on_frame(&mut self, now_ns: u64, frame: &Frame) -> bool {
        match self {
            AnyDrive::Cia402(d) => d.on_frame(now_ns, frame),
            AnyDrive::Mit(d) => d.on_frame(now_ns, frame),
            AnyDrive::Proxgrip(d) => d.on_frame(now_ns, frame),
        }
    }

    fn poll(&mut self, now_ns: u64, request: &DriveRequest, tx: &mut TxFrames) {
        match self {
            AnyDrive::Cia402(d) => d.poll(now_ns, request, tx),
            AnyDrive::Mit(d) => d.poll(now_ns, request, tx),
            AnyDrive::Proxgrip(d) => d.poll(now_ns, request, tx),
        }
    }

    fn feedback(&self) -> DriveFeedback {
        match self {
            AnyDrive::Cia402(d) => d.feedback(),
            AnyDrive::Mit(d) => d.feedback(),
            AnyDrive::Proxgrip(d) => d.feedback(),
        }
    }

    fn supervise(&mut self, now_ns: u64, sup: &Supervision) {
        match self {
            AnyDrive::Cia402(d) => d.supervise(now_ns, sup),
            AnyDrive::Mit(d) => d.supervise(now_ns, sup),
            AnyDrive::Proxgrip(d) => d.supervise(now_ns, sup),
        }
    }

    fn commanded_force(&self) -> Option<f64> {
        match self {
            AnyDrive::Cia402(d) => d.commanded_force(),
            AnyDrive::Mit(d) => d.commanded_force(),
            AnyDrive::Proxgrip(d) => d.commanded_force(),
        }
    }
}

/// An event of one finger's backend.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DriveEvent {
    /// From a CiA 402 backend.
    Cia402(Cia402Event),
    /// From a MIT backend.
    Mit(MitEvent),
    /// Events dropped because the ring was full (the count since the last report).
    Dropped(u64),
}

impl DriveEvent {
    /// One log line through `tracing` (non-RT threads only: it formats).
    pub fn log(&self, finger: usize) {
        use super::cia402::startup::{object_name, StartupEvent as S};
        match self {
            DriveEvent::Cia402(e) => match e {
                Cia402Event::Startup(S::Done { step, value }) => {
                    let (index, sub) = step.object();
                    tracing::info!(
                        finger,
                        step = step.name(),
                        object = format_args!("{index:#06x}:{sub} {}", object_name(index)),
                        value = format_args!("{value:#x}"),
                        "drive start-up step done"
                    );
                }
                Cia402Event::Startup(S::Refused {
                    step,
                    code,
                    fallback,
                }) => {
                    let (index, sub) = step.object();
                    tracing::warn!(
                        finger,
                        step = step.name(),
                        object = format_args!("{index:#06x}:{sub} {}", object_name(index)),
                        abort = %code,
                        fallback,
                        "drive refused an optional object"
                    );
                }
                Cia402Event::Startup(S::NotKept {
                    step,
                    value,
                    fallback,
                }) => {
                    let (index, sub) = step.object();
                    tracing::warn!(
                        finger,
                        object = format_args!("{index:#06x}:{sub} {}", object_name(index)),
                        value,
                        fallback,
                        "drive kept another value than written"
                    );
                }
                Cia402Event::Startup(S::FixedMapping { pdo }) => tracing::warn!(
                    finger,
                    pdo = format_args!("{pdo:#06x}"),
                    "drive has a fixed PDO mapping: using the drive's own"
                ),
                Cia402Event::StartupFailed(err) => {
                    tracing::error!(finger, error = %err, "drive start-up failed; retrying")
                }
                Cia402Event::Operational(r) => tracing::info!(
                    finger,
                    rated_torque_nm = r.rated_torque_nm,
                    heartbeat = r.heartbeat,
                    master_heartbeat = r.needs_master_heartbeat,
                    "drive operational"
                ),
                Cia402Event::Fault(f) => tracing::error!(
                    finger,
                    cause = ?f.cause,
                    code = format_args!("{:#06x}", f.code),
                    text = f.text(),
                    "drive fault"
                ),
                Cia402Event::Emergency(m) => tracing::warn!(
                    finger,
                    code = format_args!("{:#06x}", m.code),
                    register = format_args!("{:#04x}", m.register),
                    text = super::cia402::emcy::error_code_text(m.code),
                    "drive EMCY"
                ),
                Cia402Event::PowerStageStuck(s) => tracing::warn!(
                    finger,
                    state = ?s,
                    "drive not ready: power stage does not enable (STO low or DC bus off?); retrying"
                ),
                Cia402Event::ErrorCode(c) => tracing::error!(
                    finger,
                    code = format_args!("{c:#06x}"),
                    text = super::cia402::emcy::error_code_text(*c),
                    "drive error code 0x603F"
                ),
                Cia402Event::BadFrame { cob } => tracing::warn!(
                    finger,
                    cob = format_args!("{cob:#05x}"),
                    "unusable frame on a drive COB-ID (counted)"
                ),
            },
            DriveEvent::Mit(e) => match e {
                MitEvent::Fault(f) => tracing::error!(
                    finger,
                    cause = ?f.cause,
                    code = f.code,
                    text = f.text(),
                    "drive fault"
                ),
                MitEvent::BadReply(err) => {
                    tracing::warn!(finger, error = %err, "bad actuator reply (counted)")
                }
                other => tracing::info!(finger, event = ?other, "actuator"),
            },
            DriveEvent::Dropped(n) => {
                tracing::warn!(finger, dropped = n, "drive events dropped (log ring full)")
            }
        }
    }
}

/// The two drives, finger j = 0 (right) and j = 1 (left).
#[derive(Debug, Clone)]
pub struct DriveSet {
    drives: [AnyDrive; 2],
    /// Dropped-event counts already reported, per finger.
    dropped_seen: [u64; 2],
}

impl DriveSet {
    /// The backends of a validated `[drive]` section (the proxgrip backend
    /// also takes `[can]` and the enable timeout; a `&Config` converts into
    /// the sections).
    ///
    /// # Panics
    ///
    /// With `cia402` or `mit` and its section or `[drive.transmission]`
    /// missing, or MIT ranges that do not resolve: configurations that
    /// [`DriveConfig::validate`](super::config::DriveConfig::validate)
    /// refuses (`Config` loading runs it). Never a quiet other protocol.
    pub fn from_config<'a>(cfg: impl Into<DriveSections<'a>>) -> Self {
        let cfg = cfg.into();
        let d = cfg.drive;
        let transmission = || {
            d.transmission
                .expect("[drive.transmission] given: checked by DriveConfig::validate")
                .fingers()
        };
        let drives = match d.protocol {
            DriveProtocol::Proxgrip => {
                Finger::ALL.map(|f| AnyDrive::Proxgrip(ProxgripDrive::from_config(f, cfg)))
            }
            DriveProtocol::Cia402 => {
                let c = d
                    .cia402
                    .expect("[drive.cia402] given: checked by DriveConfig::validate");
                let t = transmission();
                [0, 1].map(|j| {
                    AnyDrive::Cia402(Cia402Drive::new(c.node_ids[j], c, t[j], cfg.force_limit))
                })
            }
            DriveProtocol::Mit => {
                let m = d
                    .mit
                    .expect("[drive.mit] given: checked by DriveConfig::validate");
                let ranges = m
                    .ranges()
                    .expect("[drive.mit] ranges resolve: checked by DriveConfig::validate");
                let t = transmission();
                [0, 1].map(|j| {
                    AnyDrive::Mit(
                        MitDrive::new(m.node_ids[j], &m, ranges, t[j])
                            .with_force_limit(cfg.force_limit),
                    )
                })
            }
        };
        Self {
            drives,
            dropped_seen: [0; 2],
        }
    }

    /// What an orderly stop (and a fault other than the e-stop) asks of the
    /// drives: CiA 402 and proxgrip `Disabled` (shutdown, zero torque); MIT
    /// `QuickStop`, i.e. exit motor mode (sent every cycle while stopped),
    /// since not every MIT firmware has a CAN timeout.
    pub fn stop_request(&self) -> DriveRequest {
        match self.drives[0] {
            AnyDrive::Cia402(_) | AnyDrive::Proxgrip(_) => DriveRequest::DISABLED,
            AnyDrive::Mit(_) => DriveRequest::new(super::DriveCommand::QuickStop),
        }
    }

    /// Whether the drives need the cycle's SYNC also while the loop stops
    /// (CiA 402: their commands act at the SYNC).
    pub fn needs_sync(&self) -> bool {
        matches!(self.drives[0], AnyDrive::Cia402(_))
    }

    /// Whether a fault reset acts some cycles after the request (CiA 402
    /// controlword edge, MIT re-entering motor mode), so that after a
    /// `clear` the core gives the drives `safety.drive_enable_timeout_ms`
    /// before their faults and feedback age count again. Not for proxgrip:
    /// its status bits are live and its firmware has no fault reset (a
    /// `clear` re-arms its watchdog handshake through [`Supervision`]).
    pub fn fault_reset_grace(&self) -> bool {
        !matches!(self.drives[0], AnyDrive::Proxgrip(_))
    }

    /// Whether the backends' state depends on the daemon's [`Supervision`]
    /// (proxgrip's handshake grace and enable timer), so that the core must
    /// hand it over again when the supervision changes between cycles.
    pub fn supervised(&self) -> bool {
        matches!(self.drives[0], AnyDrive::Proxgrip(_))
    }

    /// Finger j's backend.
    pub fn drive(&self, j: usize) -> &AnyDrive {
        &self.drives[j]
    }

    /// Offers a received frame to both backends; `Some(j)` if finger j's took it.
    pub fn on_frame(&mut self, now_ns: u64, frame: &Frame) -> Option<usize> {
        (0..2).find(|&j| self.drives[j].on_frame(now_ns, frame))
    }

    /// Finger `finger`'s proxgrip feedback `m`, received at `rx_ns`, as the
    /// core decoded it; `Some(j)` if finger j's backend speaks proxgrip and
    /// took it, `None` when the drives speak another protocol.
    pub fn on_proxgrip_feedback(
        &mut self,
        finger: Finger,
        m: MotorFeedback,
        rx_ns: u64,
    ) -> Option<usize> {
        (0..2).find(|&j| match &mut self.drives[j] {
            AnyDrive::Proxgrip(d) => d.accept_feedback(finger, m, rx_ns),
            _ => false,
        })
    }

    /// Hands the daemon's supervision at `now_ns` to finger j's backend.
    pub fn supervise(&mut self, j: usize, now_ns: u64, sup: &Supervision) {
        self.drives[j].supervise(now_ns, sup);
    }

    /// One cycle of finger j's backend.
    pub fn poll(&mut self, j: usize, now_ns: u64, request: &DriveRequest, tx: &mut TxFrames) {
        self.drives[j].poll(now_ns, request, tx);
    }

    /// The force finger j's last poll put on the wire under a `Force`
    /// request, if it differs from the request's.
    pub fn commanded_force(&self, j: usize) -> Option<f64> {
        self.drives[j].commanded_force()
    }

    /// Finger j's feedback.
    pub fn feedback(&self, j: usize) -> DriveFeedback {
        self.drives[j].feedback()
    }

    /// Frames on the backends' IDs that could not be used, both fingers.
    pub fn bad_frames(&self) -> u64 {
        self.drives
            .iter()
            .map(|d| match d {
                AnyDrive::Cia402(d) => d.bad_frames,
                AnyDrive::Mit(d) => d.bad_replies,
                // Checked (and counted) by the core's E2E path.
                AnyDrive::Proxgrip(_) => 0,
            })
            .sum()
    }

    /// The oldest queued event of finger j (a drop report first, if events
    /// were lost). Copies only: fine on the RT path.
    pub fn pop_event(&mut self, j: usize) -> Option<DriveEvent> {
        let dropped = match &self.drives[j] {
            AnyDrive::Cia402(d) => d.events.dropped(),
            AnyDrive::Mit(d) => d.events.dropped(),
            AnyDrive::Proxgrip(_) => 0,
        };
        if dropped != self.dropped_seen[j] {
            let n = dropped - self.dropped_seen[j];
            self.dropped_seen[j] = dropped;
            return Some(DriveEvent::Dropped(n));
        }
        match &mut self.drives[j] {
            AnyDrive::Cia402(d) => d.events.pop().map(DriveEvent::Cia402),
            AnyDrive::Mit(d) => d.events.pop().map(DriveEvent::Mit),
            AnyDrive::Proxgrip(_) => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    #[test]
    fn the_default_configuration_gets_proxgrip_backends() {
        let s = DriveSet::from_config(&Config::default());
        assert!((0..2).all(|j| matches!(s.drive(j), AnyDrive::Proxgrip(_))));
        assert!(s.supervised() && !s.fault_reset_grace() && !s.needs_sync());
        assert_eq!(s.stop_request(), DriveRequest::DISABLED);
    }

    /// A protocol without its section never becomes proxgrip quietly
    /// (configuration loading refuses it; a `Config` built past the
    /// validation is a bug).
    #[test]
    #[should_panic(expected = "checked by DriveConfig::validate")]
    fn a_protocol_without_its_section_is_refused_not_replaced() {
        let mut cfg = Config::default();
        cfg.drive.protocol = DriveProtocol::Cia402;
        let _ = DriveSet::from_config(&cfg);
    }
}
