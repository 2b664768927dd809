//! [`Cia402Drive`]: the [`DriveBackend`] tying the CiA 402 objects together.
//!
//! One [`poll`](DriveBackend::poll) per cycle runs the objects in
//! CANopenNode's `CO_process` shape, one process call each: the SDO
//! client, then the start-up sequence (until operational), or, once
//! operational, the heartbeat consumer, the TPDO feedback age, the
//! statusword supervision, the 0x603F read after an EMCY or drive fault,
//! the fault reset, the power machine and the RPDO (with the master's
//! heartbeat where the drive consumes it). Their timeouts sit in one
//! [`Timers`] table; [`DriveBackend::next_deadline`] is its earliest entry,
//! like CANopenNode's `timerNext`.

use super::nmt::{self, HeartbeatConsumer, NmtState};
use super::pdo::Mapping;
use super::power::{PowerMachine, PowerState};
use super::sdo::{self, SdoClient, SdoDone, SdoError};
use super::startup::{self, Startup, StartupError, StartupResult};
use super::{emcy, Cia402Config, Cia402Event};
use crate::can::Frame;
use crate::drive::transmission::{permille_to_torque, DriveTransmission};
use crate::drive::{
    DriveBackend, DriveFault, DriveFeedback, DriveRequest, DriveState, EventQueue, FaultCause,
    NotReady, TxFrames,
};
use embedded_can::Frame as _;

mod process;

// Not boxed: a restart (fault reset, retry) runs on the RT thread and must not allocate.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
enum Phase {
    Startup(Startup),
    Failed { err: StartupError, since_ns: u64 },
    Operational(StartupResult),
}

/// The backend's timer table: its timeouts, converted to ns once from
/// the configuration, and the stamps they run from. The SDO client, the
/// heartbeat consumer, the start-up sequence and the power machine keep
/// their own (each reports its `next_deadline`).
#[derive(Debug, Clone, Copy)]
struct Timers {
    /// `feedback_timeout_ms` [ns]: the longest a mapped TPDO may be missing.
    feedback_ns: u64,
    /// `heartbeat_timeout_ms` [ns]: the heartbeat consumer's timeout, when
    /// the drive produces a heartbeat.
    heartbeat_ns: u64,
    /// How long after NMT Start a pre-operational heartbeat is taken as one
    /// queued before the drive acted on it [ns]: the heartbeat consumer
    /// timeout, at least 2 × `heartbeat_ms`.
    pre_operational_grace_ns: u64,
    /// `retry_ms` [ns]; `None`: a failed start-up is retried only on a
    /// fault reset.
    retry_ns: Option<u64>,
    /// The master heartbeat's period where the drive consumes it [ns]: a
    /// third of `rpdo_timeout_ms`, the drive's consumer time.
    master_heartbeat_ns: u64,
    /// Start-up done (NMT Start sent): the TPDO timeout and the
    /// pre-operational grace run from here.
    operational_since: Option<u64>,
    /// Receive time of TPDO1 and TPDO2 (each maps other objects): the
    /// feedback is as old as the older of the mapped ones.
    tpdo_ns: [Option<u64>; 2],
    /// When the next master heartbeat is due.
    master_heartbeat_due: u64,
}

impl Timers {
    fn new(cfg: &Cia402Config) -> Self {
        const MS: u64 = 1_000_000;
        let master_heartbeat_ns = u64::from(cfg.rpdo_timeout_ms) * MS / 3;
        Self {
            feedback_ns: u64::from(cfg.feedback_timeout_ms) * MS,
            heartbeat_ns: u64::from(cfg.heartbeat_timeout_ms) * MS,
            pre_operational_grace_ns: u64::from(cfg.heartbeat_timeout_ms)
                .max(2 * u64::from(cfg.heartbeat_ms))
                * MS,
            retry_ns: (cfg.retry_ms > 0).then(|| u64::from(cfg.retry_ms) * MS),
            master_heartbeat_ns,
            operational_since: None,
            tpdo_ns: [None; 2],
            // As if one had gone out at time 0.
            master_heartbeat_due: master_heartbeat_ns,
        }
    }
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
    timers: Timers,
    /// A mapped TPDO older than `feedback_timeout_ms` as of the last poll.
    stale: bool,
    fault: Option<DriveFault>,
    stuck: bool,
    reset_prev: bool,
    error_code_pending: bool,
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
            timers: Timers::new(&cfg),
            stale: false,
            fault: None,
            stuck: false,
            reset_prev: false,
            error_code_pending: false,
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
        self.timers.tpdo_ns = [None; 2];
        self.timers.operational_since = None;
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
            match (self.timers.tpdo_ns[k], oldest.0) {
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
        self.timers.tpdo_ns[k] = Some(now_ns);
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

    /// One process call per object, in CANopenNode's `CO_process` order;
    /// each reads and narrows only its own timers.
    fn poll(&mut self, now_ns: u64, req: &DriveRequest, tx: &mut TxFrames) {
        if let Some(f) = self.pending_tx.take() {
            tx.push(f);
        }
        let reset_edge = req.fault_reset && !self.reset_prev;
        self.reset_prev = req.fault_reset;
        self.process_sdo(now_ns, tx);
        let r = match &self.phase {
            Phase::Startup(_) => return self.process_startup(now_ns, tx),
            Phase::Failed { since_ns, .. } => {
                return self.process_retry(now_ns, *since_ns, reset_edge)
            }
            Phase::Operational(r) => *r,
        };
        let since = self.timers.operational_since.unwrap_or(now_ns);
        let awaiting_operational = self.process_heartbeat(now_ns, since);
        self.process_tpdo(now_ns, since);
        let pstate = self.process_statusword(req);
        self.process_error_code(now_ns, tx);
        if reset_edge && self.process_fault_reset(pstate) {
            return;
        }
        let controlword = self.process_power(now_ns, req, pstate, awaiting_operational);
        self.process_rpdo(&r, req, pstate, awaiting_operational, controlword, tx);
        self.process_master_heartbeat(now_ns, &r, tx);
    }

    /// The earliest of: the SDO client's answer timeout; during start-up
    /// its boot-up timeout; after a failed one its retry; once operational
    /// (while no fault is latched) the heartbeat consumer's timeout, the
    /// TPDO feedback timeout and the pre-operational grace, and always the
    /// power machine's transition timeout and the master heartbeat.
    fn next_deadline(&self) -> Option<u64> {
        let t = &self.timers;
        let phase = match &self.phase {
            Phase::Startup(s) => [s.next_deadline(), None, None, None, None, None],
            Phase::Failed { since_ns, .. } => [
                t.retry_ns.map(|r| since_ns.saturating_add(r)),
                None,
                None,
                None,
                None,
                None,
            ],
            Phase::Operational(r) => {
                let since = t.operational_since.unwrap_or(0);
                let supervised = self.fault.is_none();
                let (oldest, _) = self.oldest_tpdo();
                let grace = matches!(
                    self.hb.last_state(),
                    Some(NmtState::PreOperational | NmtState::BootUp)
                ) && !self.hb_operational;
                [
                    self.hb.next_deadline().filter(|_| supervised),
                    (supervised && !self.stale)
                        .then(|| after(oldest.unwrap_or(since), t.feedback_ns)),
                    (supervised && grace).then(|| after(since, t.pre_operational_grace_ns)),
                    self.power.next_deadline(),
                    r.needs_master_heartbeat.then_some(t.master_heartbeat_due),
                    None,
                ]
            }
        };
        phase
            .into_iter()
            .chain([self.sdo.next_deadline()])
            .flatten()
            .min()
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

/// The first instant at which a timeout of `timeout_ns` started at `since`
/// has run out (`now − since > timeout`).
fn after(since: u64, timeout_ns: u64) -> u64 {
    since.saturating_add(timeout_ns).saturating_add(1)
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
    use crate::drive::cia402::sim::SimDrive;

    const MS: u64 = 1_000_000;
    const NODE: u8 = 5;

    fn cfg() -> Cia402Config {
        Cia402Config {
            // Longer than the heartbeat timeout (35 ms), so that is the next deadline.
            feedback_timeout_ms: 200,
            ..toml::from_str(crate::drive::cia402::tests::TOML).unwrap()
        }
    }

    #[test]
    fn after_start_up_the_next_deadline_is_the_heartbeat_consumers() {
        let trans = crate::drive::transmission::tests::rack();
        let mut master = Cia402Drive::new(NODE, cfg(), trans, 50.0);
        let mut sim = SimDrive::new(NODE, 128);
        let mut boot = TxFrames::new();
        sim.power_on(0, &mut boot);
        let mut now = 0;
        let mut last_heartbeat = None;
        let mut ready_for = 0;
        // Master and simulated drive in virtual time, 1 ms cycles, replies
        // 0.3 ms after the cycle, until the drive has been ready for more
        // than a heartbeat period.
        for _ in 0..1000 {
            now += MS;
            let (mut tx, mut back) = (TxFrames::new(), TxFrames::new());
            let starting = master.operational().is_none();
            master.poll(now, &DriveRequest::DISABLED, &mut tx);
            if starting && master.operational().is_some() {
                // The consumer starts here: earlier heartbeats do not count.
                last_heartbeat = Some(now);
            }
            for f in tx.iter() {
                sim.on_frame(now, f, &mut back);
            }
            sim.on_frame(now, &Frame::new_standard(0x080, &[]).unwrap(), &mut back);
            sim.poll(now, &mut back);
            let at = now + 300_000;
            for f in back.iter() {
                if f.raw_id() == u32::from(nmt::heartbeat_cob(NODE)) {
                    last_heartbeat = Some(at);
                }
                master.on_frame(at, &f.with_timestamp(at));
            }
            if master.feedback().state == DriveState::Ready {
                ready_for += 1;
                if ready_for > 15 {
                    break;
                }
            }
        }
        assert_eq!(master.feedback().state, DriveState::Ready);
        let last = last_heartbeat.unwrap();
        assert!(last % MS != 0, "a heartbeat arrived after the start");
        // By hand: the last heartbeat's stamp + heartbeat_timeout_ms, the
        // first nanosecond past it.
        let due = last + 35 * MS + 1;
        assert_eq!(master.next_deadline(), Some(due));
        // The drive falls silent: nothing before the deadline, lost at it.
        let mut tx = TxFrames::new();
        master.poll(due - 1, &DriveRequest::DISABLED, &mut tx);
        assert_eq!(master.feedback().state, DriveState::Ready);
        master.poll(due, &DriveRequest::DISABLED, &mut tx);
        assert_eq!(
            master.feedback().state,
            DriveState::Fault(DriveFault::new(FaultCause::HeartbeatLost))
        );
    }
}
