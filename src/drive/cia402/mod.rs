//! CANopen CiA 402 drives in cyclic synchronous torque mode (CST, mode 10).
//!
//! - [`sdo`]: SDO frames, abort codes, the sans-IO client;
//! - [`nmt`]: NMT commands, heartbeat frames and consumer; [`emcy`]: EMCY;
//! - [`pdo`]: PDO mappings; [`power`]: the CiA 402 power state machine;
//! - [`startup`]: the start-up configuration step machine;
//! - [`Cia402Drive`]: the [`DriveBackend`] tying them together;
//! - [`sim`]: a simulated CiA 402 drive (object dictionary, SDO server,
//!   NMT, heartbeat, EMCY, RPDO watchdog, state machine, pitfalls).
//!
//! SYNC (COB-ID 0x080) is not produced here: the daemon's cycle produces
//! it (the synchronous-cycle work in `can/`). The backend's RPDO is sent
//! every cycle and the drive applies it at the next SYNC (transmission type
//! 1); the TPDOs come back after each SYNC.

pub mod emcy;
pub mod nmt;
pub mod pdo;
pub mod power;
pub mod sdo;
pub mod sim;
pub mod startup;

use super::transmission::{permille_to_torque, torque_to_permille, DriveTransmission};
use super::{
    DriveBackend, DriveCommand, DriveFault, DriveFeedback, DriveRequest, DriveState, EventQueue,
    FaultCause, NotReady, TxFrames,
};
use crate::can::Frame;
use embedded_can::Frame as _;
use nmt::{HeartbeatConsumer, HeartbeatStatus, NmtState};
use pdo::Mapping;
use power::{PowerMachine, PowerState, PowerTarget};
use sdo::{SdoClient, SdoDone, SdoError};
use serde::{Deserialize, Serialize};
use startup::{Progress, Startup, StartupError, StartupEvent, StartupResult};

/// `[drive.cia402]`: bus parameters shared by both fingers' drives.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cia402Config {
    /// Node IDs of the finger drives, j = 0 (finger 1, right) and j = 1
    /// (finger 2, left); 1..=127, distinct.
    pub node_ids: [u8; 2],
    /// Node ID the master uses for its own heartbeat (fallback watchdog), 1..=127.
    pub master_node_id: u8,
    /// SYNC / control cycle [µs], written to 0x1006.
    pub cycle_us: u32,
    /// SDO answer timeout [ms].
    pub sdo_timeout_ms: u32,
    /// Time to wait for the boot-up message after reset communication [ms].
    pub boot_timeout_ms: u32,
    /// Drive heartbeat producer time 0x1017 [ms]; 0 = do not ask for one.
    pub heartbeat_ms: u16,
    /// Master's heartbeat consumer timeout [ms] (> heartbeat_ms).
    pub heartbeat_timeout_ms: u32,
    /// No TPDO within this time in operational → fault [ms].
    pub feedback_timeout_ms: u32,
    /// The drive's own RPDO timeout 0x1400:05 (and the consumer time of the
    /// fallback 0x1016:01) [ms]: it stops the torque if the master dies.
    /// Longer than one cycle, at most [`RPDO_TIMEOUT_MAX_MS`].
    pub rpdo_timeout_ms: u16,
    /// Timeout of one power-state transition [ms].
    pub transition_timeout_ms: u32,
    /// Plausible rated torque 0x6076, minimum [N·m].
    pub rated_torque_min_nm: f64,
    /// Plausible rated torque 0x6076, maximum [N·m].
    pub rated_torque_max_nm: f64,
    /// Upper bound of the torque limit [‰ of rated]. The limit itself,
    /// 0x6072, is derived at start-up from `control.force_limit` through the
    /// transmission and the rated torque 0x6076 read from the drive (rounded
    /// down); the start-up is refused if that needs more than this.
    pub max_torque_permille: u16,
    /// Retry a failed start-up after this long [ms]; 0 = only on fault reset.
    pub retry_ms: u32,
    /// Start a drive that refuses 0x6072 (max torque) or reads back more
    /// than the master wrote: the master's clamp alone limits the torque
    /// then. Default false: such a drive is refused (it keeps its own
    /// default, often ≥ 3000 ‰).
    #[serde(default)]
    pub allow_without_drive_torque_limit: bool,
}

/// Longest `rpdo_timeout_ms` [ms]: how long a drive keeps its last torque
/// after the master dies (kill -9). The bound of the proxgrip drives' own
/// watchdog, `can.command_watchdog_ms`; a u16 would allow 65 s.
pub const RPDO_TIMEOUT_MAX_MS: u16 = 1000;

/// Why a `[drive.cia402]` section was refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Cia402ConfigError {
    /// A node ID outside 1..=127 or used twice.
    #[error("drive.cia402.{key} = {value}: node IDs must be 1..=127 and distinct")]
    NodeId {
        /// Key.
        key: &'static str,
        /// Value.
        value: u8,
    },
    /// A time that must be positive is 0.
    #[error("drive.cia402.{0} = 0: must be > 0")]
    Zero(&'static str),
    /// Heartbeat timeout not above the producer time.
    #[error("drive.cia402.heartbeat_timeout_ms = {timeout}: must exceed heartbeat_ms = {period}")]
    HeartbeatTimeout {
        /// Timeout.
        timeout: u32,
        /// Producer time.
        period: u16,
    },
    /// Rated-torque range empty or not finite.
    #[error("drive.cia402.rated_torque_min_nm/max_nm = {min}/{max}: need 0 < min <= max, finite")]
    RatedRange {
        /// Min.
        min: f64,
        /// Max.
        max: f64,
    },
    /// Torque limit above i16.
    #[error("drive.cia402.max_torque_permille = {0}: must be 1..=32767")]
    MaxTorque(u16),
    /// The drive's RPDO timeout is longer than [`RPDO_TIMEOUT_MAX_MS`].
    #[error("drive.cia402.rpdo_timeout_ms = {0} ms: must be at most {RPDO_TIMEOUT_MAX_MS} ms")]
    RpdoTimeoutMax(u16),
    /// The drive's RPDO timeout is not longer than a cycle.
    #[error("drive.cia402.rpdo_timeout_ms = {rpdo} ms: must exceed the cycle ({cycle_us} µs)")]
    RpdoTimeout {
        /// Timeout.
        rpdo: u16,
        /// Cycle.
        cycle_us: u32,
    },
}

impl Cia402Config {
    /// Check every key.
    pub fn validate(&self) -> Result<(), Cia402ConfigError> {
        for (key, v) in [
            ("node_ids", self.node_ids[0]),
            ("node_ids", self.node_ids[1]),
            ("master_node_id", self.master_node_id),
        ] {
            if !(1..=127).contains(&v) {
                return Err(Cia402ConfigError::NodeId { key, value: v });
            }
        }
        if self.node_ids[0] == self.node_ids[1] {
            return Err(Cia402ConfigError::NodeId {
                key: "node_ids",
                value: self.node_ids[1],
            });
        }
        if self.node_ids.contains(&self.master_node_id) {
            return Err(Cia402ConfigError::NodeId {
                key: "master_node_id",
                value: self.master_node_id,
            });
        }
        for (key, v) in [
            ("cycle_us", self.cycle_us),
            ("sdo_timeout_ms", self.sdo_timeout_ms),
            ("boot_timeout_ms", self.boot_timeout_ms),
            ("feedback_timeout_ms", self.feedback_timeout_ms),
            ("rpdo_timeout_ms", u32::from(self.rpdo_timeout_ms)),
            ("transition_timeout_ms", self.transition_timeout_ms),
        ] {
            if v == 0 {
                return Err(Cia402ConfigError::Zero(key));
            }
        }
        if self.heartbeat_ms > 0 && self.heartbeat_timeout_ms <= u32::from(self.heartbeat_ms) {
            return Err(Cia402ConfigError::HeartbeatTimeout {
                timeout: self.heartbeat_timeout_ms,
                period: self.heartbeat_ms,
            });
        }
        let (min, max) = (self.rated_torque_min_nm, self.rated_torque_max_nm);
        if !(min.is_finite() && max.is_finite() && min > 0.0 && min <= max) {
            return Err(Cia402ConfigError::RatedRange { min, max });
        }
        if self.max_torque_permille == 0 || self.max_torque_permille > i16::MAX as u16 {
            return Err(Cia402ConfigError::MaxTorque(self.max_torque_permille));
        }
        if self.rpdo_timeout_ms > RPDO_TIMEOUT_MAX_MS {
            return Err(Cia402ConfigError::RpdoTimeoutMax(self.rpdo_timeout_ms));
        }
        if u64::from(self.rpdo_timeout_ms) * 1000 <= u64::from(self.cycle_us) {
            return Err(Cia402ConfigError::RpdoTimeout {
                rpdo: self.rpdo_timeout_ms,
                cycle_us: self.cycle_us,
            });
        }
        Ok(())
    }
}

/// Events of the CiA 402 backend: one log line each, outside the RT path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Cia402Event {
    /// A start-up step.
    Startup(StartupEvent),
    /// Start-up failed.
    StartupFailed(StartupError),
    /// Operational with these mappings and rated torque.
    Operational(StartupResult),
    /// Fault latched.
    Fault(DriveFault),
    /// An EMCY (also the "error reset" code 0).
    Emergency(emcy::Emcy),
    /// The power stage does not enable within the transition timeout.
    PowerStageStuck(PowerState),
    /// 0x603F read after a drive fault.
    ErrorCode(u16),
    /// A frame on one of this drive's COB-IDs that could not be used.
    BadFrame {
        /// COB-ID.
        cob: u16,
    },
}

// Not boxed: a restart (fault reset, retry) runs on the RT thread and must not allocate.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
enum Phase {
    Startup(Startup),
    Failed { err: StartupError, since_ns: u64 },
    Operational(StartupResult),
}

/// One CiA 402 drive in CST as a [`DriveBackend`].
#[derive(Debug, Clone)]
pub struct Cia402Drive {
    node: u8,
    cfg: Cia402Config,
    trans: DriveTransmission,
    /// Shaft torque of `control.force_limit` [N·m], magnitude.
    torque_limit_nm: f64,
    sdo: SdoClient,
    phase: Phase,
    hb: HeartbeatConsumer,
    power: PowerMachine,
    statusword: Option<u16>,
    position: i32,
    velocity: i32,
    torque_pm: Option<i16>,
    /// Receive time of TPDO1 and TPDO2 (each maps other objects): the
    /// feedback is as old as the older of the mapped ones.
    tpdo_ns: [Option<u64>; 2],
    /// A mapped TPDO older than `feedback_timeout_ms` as of the last poll.
    stale: bool,
    operational_since: u64,
    fault: Option<DriveFault>,
    stuck: bool,
    reset_prev: bool,
    error_code_pending: bool,
    last_master_hb: u64,
    /// A fault reset edge went out; the drive's fault clears when it leaves Fault.
    reset_done: bool,
    /// Seen in Operation Enabled under a force request that still holds:
    /// leaving Operation Enabled now is a fault, not "not ready".
    armed: bool,
    /// May arm: no stop was asked for since the drive was last seen out of
    /// Operation Enabled (after the master's own stop a drive still ramping
    /// down reports "enabled" until its shutdown completes).
    may_arm: bool,
    /// An operational heartbeat arrived since NMT Start.
    hb_operational: bool,
    /// A frame the SDO client wants sent (segment request, abort), sent next poll.
    pending_tx: Option<Frame>,
    /// Queued events.
    pub events: EventQueue<Cia402Event>,
    /// Frames on our COB-IDs that failed to parse.
    pub bad_frames: u64,
}

impl Cia402Drive {
    /// A backend for drive `node` whose daemon commands at most
    /// `force_limit` [N] (`control.force_limit`: the drive's 0x6072 is
    /// derived from it); config and transmission validated by the caller.
    pub fn new(node: u8, cfg: Cia402Config, trans: DriveTransmission, force_limit: f64) -> Self {
        let torque_limit_nm = trans.force_to_torque(force_limit).abs();
        Self {
            node,
            cfg,
            trans,
            torque_limit_nm,
            sdo: SdoClient::new(node, u64::from(cfg.sdo_timeout_ms) * 1_000_000),
            phase: Phase::Startup(Startup::new(node, cfg, torque_limit_nm)),
            hb: HeartbeatConsumer::new(node, 0),
            power: PowerMachine::new(u64::from(cfg.transition_timeout_ms) * 1_000_000),
            statusword: None,
            position: 0,
            velocity: 0,
            torque_pm: None,
            tpdo_ns: [None; 2],
            stale: false,
            operational_since: 0,
            fault: None,
            stuck: false,
            reset_prev: false,
            error_code_pending: false,
            last_master_hb: 0,
            reset_done: false,
            armed: false,
            may_arm: true,
            hb_operational: false,
            pending_tx: None,
            events: EventQueue::new(),
            bad_frames: 0,
        }
    }

    /// The drive's node ID.
    pub fn node(&self) -> u8 {
        self.node
    }

    /// The start-up error, if the start-up failed.
    pub fn startup_error(&self) -> Option<StartupError> {
        match &self.phase {
            Phase::Failed { err, .. } => Some(*err),
            _ => None,
        }
    }

    /// The mappings and rated torque in effect, once operational.
    pub fn operational(&self) -> Option<&StartupResult> {
        match &self.phase {
            Phase::Operational(r) => Some(r),
            _ => None,
        }
    }

    /// The last statusword, if one arrived.
    pub fn statusword(&self) -> Option<u16> {
        self.statusword
    }

    /// How long after NMT Start a pre-operational heartbeat is taken as one
    /// queued before the drive acted on it: the heartbeat consumer timeout,
    /// at least 2 × heartbeat_ms.
    fn pre_operational_grace_ns(&self) -> u64 {
        let c = &self.cfg;
        u64::from(c.heartbeat_timeout_ms).max(2 * u64::from(c.heartbeat_ms)) * 1_000_000
    }

    fn latch(&mut self, f: DriveFault) {
        if self.fault.is_none() {
            self.fault = Some(f);
            self.events.push(Cia402Event::Fault(f));
        }
    }

    fn restart(&mut self) {
        self.phase = Phase::Startup(Startup::new(self.node, self.cfg, self.torque_limit_nm));
        self.sdo.cancel();
        self.hb.reset(0);
        self.statusword = None;
        self.tpdo_ns = [None; 2];
        self.stale = false;
        self.torque_pm = None;
        self.stuck = false;
        self.armed = false;
        self.may_arm = true;
        self.hb_operational = false;
    }

    /// Receive time of the oldest mapped TPDO, `None` while one of them
    /// has not arrived since the start-up; and which TPDO that is (0, 1).
    fn oldest_tpdo(&self) -> (Option<u64>, usize) {
        let Phase::Operational(r) = &self.phase else {
            return (None, 0);
        };
        let mut oldest = (Some(u64::MAX), 0);
        for (k, map) in [r.tpdo1, r.tpdo2].iter().enumerate() {
            if map.is_empty() {
                continue;
            }
            match (self.tpdo_ns[k], oldest.0) {
                (None, _) => return (None, k),
                (Some(t), Some(o)) if t < o => oldest = (Some(t), k),
                _ => {}
            }
        }
        oldest
    }

    fn on_tpdo(&mut self, now_ns: u64, k: usize, map: &Mapping, data: &[u8]) {
        if data.len() < map.bytes() {
            self.bad_frames += 1;
            return;
        }
        if let Some(v) = map.read_u64(data, 0x6041) {
            self.statusword = Some(v as u16);
        }
        if let Some(v) = map.read_i64(data, 0x6064) {
            self.position = v as i32;
        }
        if let Some(v) = map.read_i64(data, 0x606C) {
            self.velocity = v as i32;
        }
        if let Some(v) = map.read_i64(data, 0x6077) {
            self.torque_pm = Some(v as i16);
        }
        self.tpdo_ns[k] = Some(now_ns);
    }
}

fn push_opt(tx: &mut TxFrames, f: Option<Frame>) {
    if let Some(f) = f {
        tx.push(f);
    }
}

impl DriveBackend for Cia402Drive {
    fn on_frame(&mut self, now_ns: u64, frame: &Frame) -> bool {
        if frame.is_extended() {
            return false;
        }
        let id = frame.raw_id() as u16;
        let node = u16::from(self.node);
        let stamp = if frame.timestamp_ns() == 0 {
            now_ns
        } else {
            frame.timestamp_ns()
        };
        if id == sdo::tx_cob(self.node) {
            let mut out = None;
            if let Some(r) = self.sdo.on_frame(now_ns, frame, &mut out) {
                self.on_sdo_result(r);
            }
            // A segment request or abort the client wants sent goes out with
            // the next poll; keep it simple: store nothing, the client's
            // timeout covers a lost frame. Segmented uploads are driven here.
            if let Some(f) = out {
                self.pending_tx = Some(f);
            }
            return true;
        }
        if id == nmt::heartbeat_cob(self.node) {
            let f = frame.with_timestamp(stamp);
            match self.hb.on_frame(&f) {
                Some(NmtState::BootUp) => {
                    if let Phase::Startup(s) = &mut self.phase {
                        let ev = &mut self.events;
                        s.on_boot_up(&mut |e| ev.push(Cia402Event::Startup(e)));
                    } else if matches!(self.phase, Phase::Operational(_)) {
                        // The drive rebooted under us.
                        self.latch(DriveFault::new(FaultCause::HeartbeatLost));
                    }
                }
                Some(_) => {}
                None => self.bad_frames += 1,
            }
            return true;
        }
        if id == emcy::cob_id(self.node) {
            match emcy::Emcy::decode(frame) {
                Ok(e) => {
                    self.events.push(Cia402Event::Emergency(e));
                    if e.code != 0 {
                        self.latch(DriveFault {
                            cause: FaultCause::Emergency,
                            code: u32::from(e.code),
                        });
                    }
                }
                Err(_) => self.bad_frames += 1,
            }
            return true;
        }
        if id == 0x180 + node || id == 0x280 + node {
            if let Phase::Operational(r) = &self.phase {
                let (k, map) = if id == 0x180 + node {
                    (0, r.tpdo1)
                } else {
                    (1, r.tpdo2)
                };
                self.on_tpdo(stamp, k, &map, frame.data());
            }
            return true;
        }
        false
    }

    fn poll(&mut self, now_ns: u64, req: &DriveRequest, tx: &mut TxFrames) {
        if let Some(f) = self.pending_tx.take() {
            tx.push(f);
        }
        let reset_edge = req.fault_reset && !self.reset_prev;
        self.reset_prev = req.fault_reset;
        let mut sdo_out = None;
        if let Some(r) = self.sdo.poll(now_ns, &mut sdo_out) {
            self.on_sdo_result(r);
        }
        push_opt(tx, sdo_out);
        match &mut self.phase {
            Phase::Startup(s) => {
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
                            u64::from(self.cfg.heartbeat_timeout_ms) * 1_000_000
                        } else {
                            0
                        };
                        self.hb.start(hb_timeout, now_ns);
                        self.operational_since = now_ns;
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
                return;
            }
            Phase::Failed { since_ns, .. } => {
                let retry = u64::from(self.cfg.retry_ms) * 1_000_000;
                if reset_edge || (retry > 0 && now_ns.saturating_sub(*since_ns) >= retry) {
                    self.fault = None;
                    self.restart();
                }
                return;
            }
            Phase::Operational(_) => {}
        }
        let Phase::Operational(r) = &self.phase else {
            return;
        };
        let r = *r;
        // Supervision.
        let hb = self.hb.status(now_ns);
        // Not enabled while the drive's heartbeat says it is not yet
        // operational (the grace below): a pre-operational drive acts on no
        // RPDO, so a stop sent later would not reach it either.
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
            // (heartbeat_timeout_ms, at least 2 × heartbeat_ms; 2 ×
            // heartbeat_ms alone was too short for a drive that stalls:
            // seen under TCG at start-up). Only pre-operational (or the boot-up
            // message before the first heartbeat): Stopped is a fault at once. While it lasts the power
            // machine is held disabled with zero torque (`target` below),
            // so nothing is enabled on a drive that may not act on RPDOs.
            HeartbeatStatus::Alive(NmtState::PreOperational | NmtState::BootUp)
                if self.hb_operational
                    || now_ns.saturating_sub(self.operational_since)
                        > self.pre_operational_grace_ns() =>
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
        // Every mapped TPDO must keep coming: one that stops while the
        // other goes on freezes the objects it maps (TPDO1: statusword and
        // position) behind a fresh-looking stamp. The code names the COB-ID.
        let fb_timeout = u64::from(self.cfg.feedback_timeout_ms) * 1_000_000;
        let (oldest, k) = self.oldest_tpdo();
        self.stale = now_ns.saturating_sub(oldest.unwrap_or(self.operational_since)) > fb_timeout;
        if self.stale {
            self.latch(DriveFault {
                cause: FaultCause::FeedbackTimeout,
                code: u32::from([0x180u16, 0x280][k] + u16::from(self.node)),
            });
        }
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
        if self.error_code_pending && !self.sdo.busy() {
            if let Ok(f) = self.sdo.upload(now_ns, 0x603F, 0) {
                push_opt(tx, f);
                self.error_code_pending = false;
            }
        }
        if reset_edge {
            match self.fault.map(|f| f.cause) {
                // Communication lost: the drive may have rebooted; configure again.
                Some(
                    FaultCause::HeartbeatLost
                    | FaultCause::FeedbackTimeout
                    | FaultCause::Configuration,
                ) => {
                    self.fault = None;
                    self.restart();
                    return;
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
        }
        // A drive-side fault clears once the drive left its fault state.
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
        r.rpdo.write(&mut buf, 0x6040, i64::from(step.controlword));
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
        if r.needs_master_heartbeat {
            let period = u64::from(self.cfg.rpdo_timeout_ms) * 1_000_000 / 3;
            if now_ns.saturating_sub(self.last_master_hb) >= period {
                self.last_master_hb = now_ns;
                push_opt(
                    tx,
                    nmt::heartbeat(self.cfg.master_node_id, NmtState::Operational),
                );
            }
        }
    }

    fn feedback(&self) -> DriveFeedback {
        let (oldest, _) = self.oldest_tpdo();
        let state = match (&self.phase, self.fault) {
            (_, Some(f)) => DriveState::Fault(f),
            (Phase::Failed { .. }, None) => {
                DriveState::Fault(DriveFault::new(FaultCause::Configuration))
            }
            (Phase::Startup(s), None) => {
                let (index, _) = s.step().object();
                if s.step() == startup::Step::ResetCommunication {
                    DriveState::NotReady(NotReady::NoResponse)
                } else {
                    DriveState::NotReady(NotReady::Configuring { index })
                }
            }
            (Phase::Operational(_), None) => {
                match self.statusword.map(PowerState::from_statusword) {
                    None => DriveState::NotReady(NotReady::NoResponse),
                    // Until every mapped TPDO arrived the feedback is incomplete.
                    Some(_) if oldest.is_none() => DriveState::NotReady(NotReady::NoResponse),
                    Some(PowerState::OperationEnabled) => DriveState::Enabled,
                    Some(PowerState::QuickStopActive) => DriveState::QuickStopActive,
                    Some(_) if self.stuck => DriveState::NotReady(NotReady::PowerStage),
                    Some(
                        PowerState::ReadyToSwitchOn
                        | PowerState::SwitchedOn
                        | PowerState::SwitchOnDisabled,
                    ) => DriveState::Ready,
                    Some(_) => DriveState::NotReady(NotReady::PowerStage),
                }
            }
        };
        let rated = self.operational().map(|r| r.rated_torque_nm).unwrap_or(0.0);
        DriveFeedback {
            position: self.trans.counts_to_position(self.position),
            velocity: self.trans.drive_velocity_to_velocity(self.velocity),
            force: self
                .torque_pm
                .filter(|_| rated > 0.0)
                .map(|pm| self.trans.torque_to_force(permille_to_torque(pm, rated))),
            stamp_ns: oldest.unwrap_or(0),
            stale: self.stale,
            state,
        }
    }
}

impl Cia402Drive {
    fn on_sdo_result(&mut self, r: Result<SdoDone, SdoError>) {
        match &mut self.phase {
            Phase::Startup(s) => {
                let ev = &mut self.events;
                s.on_sdo(r, &mut |e| ev.push(Cia402Event::Startup(e)));
            }
            Phase::Operational(_) => {
                // The only operational transfer: 0x603F after a drive fault.
                if let Ok(SdoDone::Uploaded { index: 0x603F, .. }) = r {
                    let code = r.ok().and_then(|d| d.value_u32()).unwrap_or(0) as u16;
                    self.events.push(Cia402Event::ErrorCode(code));
                    if let Some(f) = &mut self.fault {
                        if f.cause == FaultCause::DriveReported {
                            f.code = u32::from(code);
                        }
                    }
                }
            }
            Phase::Failed { .. } => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TOML: &str = "node_ids = [5, 6]\nmaster_node_id = 126\ncycle_us = 1000\n\
        sdo_timeout_ms = 50\nboot_timeout_ms = 2000\nheartbeat_ms = 10\n\
        heartbeat_timeout_ms = 35\nfeedback_timeout_ms = 10\nrpdo_timeout_ms = 20\n\
        transition_timeout_ms = 50\nrated_torque_min_nm = 0.05\nrated_torque_max_nm = 2.0\n\
        max_torque_permille = 1500\nretry_ms = 1000\n";

    #[test]
    fn config_is_strict_and_validated() {
        let c: Cia402Config = toml::from_str(TOML).unwrap();
        c.validate().unwrap();
        Cia402Config {
            rpdo_timeout_ms: RPDO_TIMEOUT_MAX_MS,
            ..c
        }
        .validate()
        .unwrap();
        assert!(toml::from_str::<Cia402Config>(&format!("{TOML}sync_us = 3\n")).is_err());
        for (c2, key) in [
            (
                Cia402Config {
                    node_ids: [5, 5],
                    ..c
                },
                "node_ids",
            ),
            (
                Cia402Config {
                    node_ids: [0, 6],
                    ..c
                },
                "node_ids",
            ),
            (
                Cia402Config {
                    master_node_id: 6,
                    ..c
                },
                "master_node_id",
            ),
            (
                Cia402Config {
                    sdo_timeout_ms: 0,
                    ..c
                },
                "sdo_timeout_ms",
            ),
            (
                Cia402Config {
                    heartbeat_timeout_ms: 10,
                    ..c
                },
                "heartbeat_timeout_ms",
            ),
            (
                Cia402Config {
                    rated_torque_min_nm: 3.0,
                    ..c
                },
                "rated_torque",
            ),
            (
                Cia402Config {
                    max_torque_permille: 40000,
                    ..c
                },
                "max_torque_permille",
            ),
            (
                Cia402Config {
                    rpdo_timeout_ms: 1,
                    cycle_us: 2000,
                    ..c
                },
                "rpdo_timeout_ms",
            ),
            (
                Cia402Config {
                    rpdo_timeout_ms: RPDO_TIMEOUT_MAX_MS + 1,
                    ..c
                },
                "rpdo_timeout_ms",
            ),
        ] {
            let e = c2.validate().unwrap_err().to_string();
            assert!(e.contains(key), "{e} should name {key}");
        }
    }
}
