//! The start-up configuration of one CiA 402 drive as a sans-IO step machine.
//!
//! Sequence (each step names the object it configures, for the log):
//!
//! 1. NMT reset communication, wait for the boot-up message; NMT enter
//!    pre-operational.
//! 2. 0x1000 device type: the low 16 bits must be 402.
//! 3. 0x6040 = 0 (power off, halt clear: the mode is changed only then),
//!    0x6060 = 10 (cyclic synchronous torque), 0x6061 read back = 10.
//! 4. RPDO1 (0x1400/0x1600): 0x6040 controlword + 0x6071 target torque;
//!    TPDO1 (0x1800/0x1A00): 0x6041 statusword + 0x6064 position actual +
//!    0x6077 torque actual; TPDO2 (0x1801/0x1A01): 0x606C velocity actual.
//!    (The four feedback objects are 96 bits: they do not fit one 8-byte
//!    PDO.) Each: COB-ID invalid, mapping count 0, entries, count,
//!    transmission type 1 (synchronous, every SYNC), COB-ID valid.
//!    A drive with a fixed mapping aborts the mapping write: the master then
//!    reads the drive's own mapping and uses it if it holds the objects
//!    needed (0x6040, 0x6071; 0x6041, 0x6064, 0x606C), else it stops with an
//!    error naming what is missing.
//!    A fixed RPDO mapping may carry more than the two objects only if
//!    the master has a defined value for each extra one ([`rpdo_extra`]:
//!    0x6060 = 10, 0x6072 = the max torque of step 10, 0x60B2 torque
//!    offset = 0); any other object is refused by name. Each object the
//!    master writes or reads must be mapped with its data type's length
//!    ([`object_bits`]), else the start-up is refused naming PDO, object
//!    and both lengths.
//! 5. RPDO1 event timer 0x1400:05 = the RPDO timeout, so the drive itself
//!    stops the torque when the master stops sending, **read back**: it
//!    must be 1..=`rpdo_timeout_ms`. If the drive refuses the write, the
//!    fallback is its heartbeat consumer 0x1016:01 on the master's
//!    heartbeat (the backend then produces one), read back the same way; if
//!    both are refused the start-up fails: safety depends on it.
//! 6. 0x6007 abort connection option = 2 (disable voltage), **read back**
//!    (also when the write is refused): 1 (fault) and 2 (disable voltage)
//!    are accepted; 3 (quick stop) only if 0x605A quick stop option code
//!    reads back 0..=4 (the quick stop ends in Switch On Disabled; 5..=8
//!    stay in Quick Stop Active with the power stage on); 0 (no action: the
//!    drive would keep its torque), a manufacturer-specific (negative) or
//!    reserved value, or no answer fail the start-up naming the value(s).
//! 7. 0x1006 communication cycle period — optional (refusal logged).
//! 8. 0x1017 producer heartbeat time — optional: on refusal the master
//!    guards the drive by the TPDO timeout alone (logged).
//! 9. 0x6076 rated torque (mN·m), refused outside the configured
//!    plausible range.
//! 10. 0x6072 max torque = ⌊τ_lim / rated · 1000⌋ ‰, τ_lim the shaft torque
//!     of `control.force_limit` through the transmission (driving, at the
//!     configured efficiency η): rounded down so the drive's own limit
//!     does not exceed the daemon's force limit in the driving direction
//!     (back-driven the same torque balances up to F_lim/η²);
//!     refused if that is 0 or above `max_torque_permille` (the force limit
//!     is not representable). 0x6072 is **read back** and must be ≤ the
//!     value written; a drive that refuses the write (or the read) or keeps
//!     a higher value is refused, unless
//!     `drive.cia402.allow_without_drive_torque_limit = true`: then it is
//!     logged and the master's clamp alone limits the torque. Then NMT
//!     start → operational.

mod objects;
mod report;

pub use objects::{
    object_bits, object_name, rpdo_extra, Missing, Pdo, Step, RPDO_NEEDED, TPDO_NEEDED, TPDO_READ,
};
pub use report::{Progress, StartupError, StartupEvent, StartupResult};

use super::nmt::NmtCommand;
use super::pdo::{MapEntry, Mapping};
use super::sdo::{AbortCode, SdoClient, SdoDone, SdoError};
use super::Cia402Config;
use crate::can::Frame;

/// The start-up step machine of one drive.
#[derive(Debug, Clone)]
pub struct Startup {
    node: u8,
    cfg: Cia402Config,
    /// Shaft torque of `control.force_limit` [N·m] (magnitude).
    torque_limit_nm: f64,
    step: Step,
    /// When the step's request went out (waiting for the answer); `None`
    /// before it is issued.
    issued_at: Option<u64>,
    /// Value of the download in flight (logged with its step).
    written: u32,
    maps: [Mapping; 3],
    fixed: [bool; 3],
    read_count: u8,
    rpdo_timer_ok: bool,
    consumer_ok: bool,
    heartbeat_ok: bool,
    rated_nm: f64,
    max_pm: u16,
    progress: Progress,
}

impl Startup {
    /// A fresh sequence for `node`; `torque_limit_nm` is the shaft torque
    /// of `control.force_limit` through the transmission (0x6072 is derived
    /// from it).
    pub fn new(node: u8, cfg: Cia402Config, torque_limit_nm: f64) -> Self {
        Self {
            node,
            cfg,
            torque_limit_nm: torque_limit_nm.abs(),
            step: Step::ResetCommunication,
            issued_at: None,
            written: 0,
            maps: [Mapping::default(); 3],
            fixed: [false; 3],
            read_count: 0,
            rpdo_timer_ok: false,
            consumer_ok: false,
            heartbeat_ok: false,
            rated_nm: 0.0,
            max_pm: 0,
            progress: Progress::Running(Step::ResetCommunication),
        }
    }

    /// Where it stands.
    pub fn progress(&self) -> Progress {
        self.progress
    }

    /// The step being worked on.
    pub fn step(&self) -> Step {
        self.step
    }

    /// The boot-up heartbeat arrived (only meaningful while resetting).
    pub fn on_boot_up(&mut self, events: &mut impl FnMut(StartupEvent)) {
        if self.step == Step::ResetCommunication && self.issued_at.is_some() {
            events(StartupEvent::Done {
                step: self.step,
                value: 0,
            });
            self.advance(Step::PreOperational);
        }
    }

    fn advance(&mut self, s: Step) {
        self.step = s;
        self.issued_at = None;
        self.progress = Progress::Running(s);
    }

    fn fail(&mut self, e: StartupError) {
        self.progress = Progress::Failed(e);
    }

    /// Issue the current step's request if not yet done; NMT-only steps
    /// complete here. `tx` gets at most two frames.
    pub fn poll(
        &mut self,
        now_ns: u64,
        sdo: &mut SdoClient,
        tx: &mut [Option<Frame>; 2],
        events: &mut impl FnMut(StartupEvent),
    ) {
        if !matches!(self.progress, Progress::Running(_)) {
            return;
        }
        if self.issued_at.is_some() {
            if self.next_deadline().is_some_and(|d| now_ns >= d) {
                self.fail(StartupError::NoBootUp { node: self.node });
            }
            return;
        }
        self.issued_at = Some(now_ns);
        let (index, sub) = self.step.object();
        let dl = |v: u32, n: usize, sdo: &mut SdoClient| -> Option<Frame> {
            sdo.download(now_ns, index, sub, &v.to_le_bytes()[..n])
                .ok()
                .flatten()
        };
        let ul = |sdo: &mut SdoClient| sdo.upload(now_ns, index, sub).ok().flatten();
        let node = self.node;
        let c = &self.cfg;
        tx[0] = match self.step {
            Step::ResetCommunication => {
                sdo.cancel();
                NmtCommand::ResetCommunication.frame(node)
            }
            Step::PreOperational => {
                tx[0] = NmtCommand::EnterPreOperational.frame(node);
                events(StartupEvent::Done {
                    step: self.step,
                    value: 0,
                });
                self.advance(Step::DeviceType);
                // Issue the first SDO in the same cycle.
                let f = ul_at(sdo, now_ns, Step::DeviceType);
                self.issued_at = Some(now_ns);
                tx[1] = f;
                return;
            }
            Step::Start => {
                events(StartupEvent::Done {
                    step: self.step,
                    value: 0,
                });
                self.progress = Progress::Done(StartupResult {
                    rpdo: self.maps[0],
                    tpdo1: self.maps[1],
                    tpdo2: self.maps[2],
                    rated_torque_nm: self.rated_nm,
                    heartbeat: self.heartbeat_ok,
                    needs_master_heartbeat: !self.rpdo_timer_ok && self.consumer_ok,
                    max_torque_permille: self.max_pm,
                });
                NmtCommand::Start.frame(node)
            }
            Step::DeviceType | Step::ModeCheck | Step::RatedTorque => ul(sdo),
            Step::RpdoTimerCheck | Step::ConsumerHeartbeatCheck | Step::AbortOptionCheck => ul(sdo),
            Step::QuickStopOptionCheck | Step::MaxTorqueCheck => ul(sdo),
            Step::PdoReadCount(_) | Step::PdoReadEntry(..) => ul(sdo),
            Step::ControlwordOff => dl(0, 2, sdo),
            Step::ModeWrite => dl(10, 1, sdo),
            Step::PdoDisable(p) => dl(0x8000_0000 | u32::from(p.cob(node)), 4, sdo),
            Step::PdoEnable(p) => dl(u32::from(p.cob(node)), 4, sdo),
            Step::PdoClear(_) => dl(0, 1, sdo),
            Step::PdoEntry(p, i) => dl(p.wanted()[usize::from(i)].raw(), 4, sdo),
            Step::PdoCount(p) => dl(p.wanted().len() as u32, 1, sdo),
            Step::PdoTxType(_) => dl(1, 1, sdo),
            Step::RpdoTimer => dl(u32::from(c.rpdo_timeout_ms), 2, sdo),
            Step::ConsumerHeartbeat => dl(self.consumer_value(), 4, sdo),
            Step::AbortOption => dl(2, 2, sdo),
            Step::CommCycle => dl(c.cycle_us, 4, sdo),
            Step::HeartbeatProducer => dl(u32::from(c.heartbeat_ms), 2, sdo),
            Step::MaxTorque => dl(u32::from(self.max_pm), 2, sdo),
        };
        // The value of an expedited download (bytes 4..8), for the step's log line.
        self.written = tx[0]
            .map(|f| *f.data8())
            .filter(|d| d[0] & 0xE0 == 0x20)
            .map_or(0, |d| u32::from_le_bytes([d[4], d[5], d[6], d[7]]));
    }

    /// An SDO transfer of the current step finished.
    pub fn on_sdo(&mut self, r: Result<SdoDone, SdoError>, events: &mut impl FnMut(StartupEvent)) {
        if !matches!(self.progress, Progress::Running(_)) || self.issued_at.is_none() {
            return;
        }
        let step = self.step;
        let value = match &r {
            Ok(SdoDone::Downloaded { .. }) => self.written,
            Ok(d) => d.value_u32().unwrap_or(0),
            Err(_) => 0,
        };
        let abort = match r {
            Err(SdoError::Abort { code, .. }) => Some(code),
            _ => None,
        };
        let sdo_fail = |err| StartupError::Sdo {
            step: step.name(),
            err,
        };
        // Optional objects: a refusal is logged and the sequence goes on.
        let optional: Option<(&'static str, Step)> = match step {
            Step::RpdoTimer => Some((
                "drive heartbeat consumer 0x1016:01 on the master",
                Step::PdoEnable(Pdo::Rpdo1),
            )),
            // Safety depends on the value: read back whatever the drive has.
            Step::AbortOption => Some((
                "read back: the drive's own value must stop the torque",
                Step::AbortOptionCheck,
            )),
            Step::CommCycle => Some((
                "none needed: the master produces SYNC",
                Step::HeartbeatProducer,
            )),
            Step::HeartbeatProducer => {
                Some(("guarding by the TPDO timeout only", Step::RatedTorque))
            }
            Step::MaxTorque | Step::MaxTorqueCheck if self.cfg.allow_without_drive_torque_limit => {
                Some((
                    "the master's clamp alone limits the torque (drive.cia402.allow_without_drive_torque_limit)",
                    Step::Start,
                ))
            }
            _ => None,
        };
        if let (Some((fallback, next)), Some(code)) = (optional, abort) {
            events(StartupEvent::Refused {
                step,
                code,
                fallback,
            });
            return self.advance(next);
        }
        match step {
            Step::ConsumerHeartbeat if abort.is_some() => {
                events(StartupEvent::Refused {
                    step,
                    code: abort.unwrap_or(AbortCode::GENERAL),
                    fallback: "none",
                });
                return self.fail(StartupError::NoDriveWatchdog);
            }
            Step::MaxTorque | Step::MaxTorqueCheck if abort.is_some() => {
                return self.fail(StartupError::DriveTorqueLimit {
                    wrote: self.max_pm,
                    read: None,
                });
            }
            Step::QuickStopOptionCheck if abort.is_some() => {
                return self.fail(StartupError::QuickStopOption {
                    abort_option: 3,
                    quick_stop: None,
                });
            }
            Step::PdoClear(p) if abort.is_some() => {
                // Fixed mapping: read what the drive has.
                events(StartupEvent::FixedMapping { pdo: p.map_index() });
                self.fixed[p as usize] = true;
                self.maps[p as usize] = Mapping::default();
                return self.advance(Step::PdoReadCount(p));
            }
            _ => {}
        }
        let done = match r {
            Ok(d) => d,
            Err(e) => return self.fail(sdo_fail(e)),
        };
        events(StartupEvent::Done { step, value });
        let next = match step {
            Step::DeviceType => {
                if value & 0xFFFF != 402 {
                    return self.fail(StartupError::WrongProfile(value));
                }
                Step::ControlwordOff
            }
            Step::ControlwordOff => Step::ModeWrite,
            Step::ModeWrite => Step::ModeCheck,
            Step::ModeCheck => {
                let shown = done.bytes().first().copied().unwrap_or(0) as i8;
                if shown != 10 {
                    return self.fail(StartupError::ModeNotAccepted(shown));
                }
                Step::PdoDisable(Pdo::Rpdo1)
            }
            Step::PdoDisable(p) => Step::PdoClear(p),
            Step::PdoClear(p) => Step::PdoEntry(p, 0),
            Step::PdoEntry(p, i) => {
                if usize::from(i) + 1 < p.wanted().len() {
                    Step::PdoEntry(p, i + 1)
                } else {
                    Step::PdoCount(p)
                }
            }
            Step::PdoCount(p) => {
                match Mapping::new(p.wanted()) {
                    Ok(m) => self.maps[p as usize] = m,
                    Err(err) => {
                        return self.fail(StartupError::Mapping {
                            pdo: p.map_index(),
                            err,
                        })
                    }
                }
                Step::PdoTxType(p)
            }
            Step::PdoReadCount(p) => {
                self.read_count = (value as u8).min(super::pdo::MAX_ENTRIES as u8);
                if self.read_count == 0 {
                    return self.finish_fixed(p);
                }
                Step::PdoReadEntry(p, 0)
            }
            Step::PdoReadEntry(p, i) => {
                if let Err(err) = self.maps[p as usize].push(MapEntry::from_raw(value)) {
                    return self.fail(StartupError::Mapping {
                        pdo: p.map_index(),
                        err,
                    });
                }
                if i + 1 < self.read_count {
                    Step::PdoReadEntry(p, i + 1)
                } else {
                    return self.finish_fixed(p);
                }
            }
            Step::PdoTxType(Pdo::Rpdo1) => Step::RpdoTimer,
            Step::PdoTxType(p) => Step::PdoEnable(p),
            Step::RpdoTimer => Step::RpdoTimerCheck,
            Step::RpdoTimerCheck => {
                let ms = value & 0xFFFF;
                let why = if ms == 0 {
                    Some("0 = no RPDO deadline monitoring; the drive would not stop its torque by itself if proxgripd died")
                } else if ms > u32::from(self.cfg.rpdo_timeout_ms) {
                    Some("longer than drive.cia402.rpdo_timeout_ms; the drive would stop its torque later than configured if proxgripd died")
                } else {
                    None
                };
                if let Some(why) = why {
                    return self.fail(self.unsafe_read(step, value, self.cfg.rpdo_timeout_ms, why));
                }
                self.rpdo_timer_ok = true;
                Step::PdoEnable(Pdo::Rpdo1)
            }
            Step::PdoEnable(p) => match Pdo::ALL.get(p as usize + 1) {
                Some(n) => Step::PdoDisable(*n),
                None => {
                    if let Err(e) = self.check_mappings() {
                        return self.fail(e);
                    }
                    if self.rpdo_timer_ok {
                        Step::AbortOption
                    } else {
                        Step::ConsumerHeartbeat
                    }
                }
            },
            Step::ConsumerHeartbeat => Step::ConsumerHeartbeatCheck,
            Step::ConsumerHeartbeatCheck => {
                let wrote = self.consumer_value();
                // Bits 24..32 reserved (0), 16..24 the node watched, 0..16 the time.
                let (node, ms) = ((value >> 16) & 0xFF, value & 0xFFFF);
                let why = if ms == 0 {
                    Some("consumer time 0 = not watching; the drive would not stop its torque by itself if proxgripd died")
                } else if value >> 24 != 0 {
                    Some("reserved bits 24..31 set, not the entry the master wrote; the drive is not known to stop its torque by itself if proxgripd died")
                } else if node != u32::from(self.cfg.master_node_id) {
                    Some("watches another node than the master's heartbeat; the drive would not stop its torque by itself if proxgripd died")
                } else if ms > u32::from(self.cfg.rpdo_timeout_ms) {
                    Some("consumer time longer than drive.cia402.rpdo_timeout_ms; the drive would stop its torque later than configured if proxgripd died")
                } else {
                    None
                };
                if let Some(why) = why {
                    return self.fail(self.unsafe_read(step, value, wrote, why));
                }
                self.consumer_ok = true;
                Step::AbortOption
            }
            Step::AbortOption => Step::AbortOptionCheck,
            Step::AbortOptionCheck => {
                let code = value as u16 as i16;
                let why = match code {
                    1..=3 => None,
                    0 => Some("0 = no action; the drive would not stop its torque by itself if proxgripd died"),
                    c if c < 0 => {
                        Some("a manufacturer-specific reaction; the drive is not known to stop its torque by itself if proxgripd died")
                    }
                    _ => Some("a reserved value; the drive is not known to stop its torque by itself if proxgripd died"),
                };
                if let Some(why) = why {
                    return self.fail(StartupError::UnsafeReadBack {
                        index: 0x6007,
                        sub: 0,
                        value: i64::from(code),
                        wrote: 2,
                        why,
                    });
                }
                if code == 3 {
                    // Quick stop ends where 0x605A says: only 0..=4 reach
                    // Switch On Disabled.
                    Step::QuickStopOptionCheck
                } else {
                    Step::CommCycle
                }
            }
            Step::QuickStopOptionCheck => {
                let q = value as u16 as i16;
                if !(0..=4).contains(&q) {
                    return self.fail(StartupError::QuickStopOption {
                        abort_option: 3,
                        quick_stop: Some(q),
                    });
                }
                Step::CommCycle
            }
            Step::CommCycle => Step::HeartbeatProducer,
            Step::HeartbeatProducer => {
                self.heartbeat_ok = self.cfg.heartbeat_ms > 0;
                Step::RatedTorque
            }
            Step::MaxTorque => Step::MaxTorqueCheck,
            Step::MaxTorqueCheck => {
                let read = value as u16;
                if read > self.max_pm {
                    if !self.cfg.allow_without_drive_torque_limit {
                        return self.fail(StartupError::DriveTorqueLimit {
                            wrote: self.max_pm,
                            read: Some(read),
                        });
                    }
                    events(StartupEvent::NotKept {
                        step,
                        value,
                        fallback: "the master's clamp alone limits the torque (drive.cia402.allow_without_drive_torque_limit)",
                    });
                }
                Step::Start
            }
            Step::RatedTorque => {
                let nm = f64::from(value) / 1000.0;
                if !(nm >= self.cfg.rated_torque_min_nm && nm <= self.cfg.rated_torque_max_nm) {
                    return self.fail(StartupError::RatedTorque {
                        mnm: value,
                        min_nm: self.cfg.rated_torque_min_nm,
                        max_nm: self.cfg.rated_torque_max_nm,
                    });
                }
                self.rated_nm = nm;
                match max_torque_permille(self.torque_limit_nm, nm, self.cfg.max_torque_permille) {
                    Ok(pm) => self.max_pm = pm,
                    Err(e) => return self.fail(e),
                }
                Step::MaxTorque
            }
            Step::ResetCommunication | Step::PreOperational | Step::Start => return,
        };
        self.advance(next);
    }

    /// 0x1016:01 as written: the master's node and the consumer time.
    fn consumer_value(&self) -> u32 {
        u32::from(self.cfg.master_node_id) << 16 | u32::from(self.cfg.rpdo_timeout_ms)
    }

    fn unsafe_read(
        &self,
        step: Step,
        value: u32,
        wrote: impl Into<u32>,
        why: &'static str,
    ) -> StartupError {
        let (index, sub) = step.object();
        StartupError::UnsafeReadBack {
            index,
            sub,
            value: i64::from(value),
            wrote: i64::from(wrote.into()),
            why,
        }
    }

    /// A fixed mapping was read completely: use it (checked once all PDOs are set up).
    fn finish_fixed(&mut self, p: Pdo) {
        self.advance(Step::PdoTxType(p));
    }

    /// The mappings in effect hold what the master needs; else the error naming what is missing.
    fn check_mappings(&self) -> Result<(), StartupError> {
        // Lengths first: an object present at the wrong length is no better
        // than a missing one, and this names the PDO it is in. Objects the
        // master neither reads nor writes only shift the others' offsets.
        for p in Pdo::ALL {
            for e in self.maps[p as usize].entries() {
                // The RPDO's known objects are all written (unknown ones are
                // refused below); the TPDOs' are read only if in TPDO_READ.
                let used = p == Pdo::Rpdo1 || TPDO_READ.contains(&e.index);
                match object_bits(e.index) {
                    Some(expected) if used && e.bits != expected => {
                        return Err(StartupError::MappingLength {
                            pdo: p.map_index(),
                            index: e.index,
                            bits: e.bits,
                            expected,
                        })
                    }
                    _ => {}
                }
            }
        }
        let check = |maps: &[Mapping], needed: &[u16]| {
            let mut missing = [None; 4];
            let mut n = 0;
            for idx in needed {
                if !maps.iter().any(|m| m.contains(*idx)) {
                    missing[n] = Some(*idx);
                    n += 1;
                }
            }
            (n > 0).then_some(Missing(missing))
        };
        if let Some(missing) = check(&self.maps[..1], &RPDO_NEEDED) {
            return Err(StartupError::MappingMissing {
                pdo: 0x1600,
                missing,
            });
        }
        if let Some(e) = self.maps[0]
            .entries()
            .find(|e| !RPDO_NEEDED.contains(&e.index) && rpdo_extra(e.index, 0).is_none())
        {
            return Err(StartupError::MappingExtra {
                pdo: 0x1600,
                index: e.index,
            });
        }
        if let Some(missing) = check(&self.maps[1..], &TPDO_NEEDED) {
            return Err(StartupError::MappingMissing {
                pdo: 0x1A00,
                missing,
            });
        }
        Ok(())
    }

    /// While waiting for the boot-up message, the first instant at which
    /// its timeout (`boot_timeout_ms`) has run out; SDO steps are timed by
    /// the SDO client.
    pub fn next_deadline(&self) -> Option<u64> {
        let booting =
            matches!(self.progress, Progress::Running(_)) && self.step == Step::ResetCommunication;
        self.issued_at.filter(|_| booting).map(|t| {
            t.saturating_add(u64::from(self.cfg.boot_timeout_ms) * 1_000_000)
                .saturating_add(1)
        })
    }

    /// How long the current step has been waiting [ns].
    pub fn waiting_ns(&self, now_ns: u64) -> u64 {
        self.issued_at.map_or(0, |t| now_ns.saturating_sub(t))
    }
}

/// 0x6072 for a torque limit `limit_nm` [N·m] at rated torque `rated_nm`:
/// ⌊limit / rated · 1000⌋ ‰ (rounded down: the drive's own limit never
/// exceeds `limit_nm`; see the module docs for what that means in force);
/// an error if that is 0 or above `max`.
pub fn max_torque_permille(limit_nm: f64, rated_nm: f64, max: u16) -> Result<u16, StartupError> {
    let permille = limit_nm / rated_nm * 1000.0;
    // A quotient that should be an integer may come out a hair below it.
    let pm = (permille * (1.0 + 1e-12)).floor();
    let max = max.min(i16::MAX as u16);
    if pm.is_finite() && pm >= 1.0 && pm <= f64::from(max) {
        Ok(pm as u16)
    } else {
        Err(StartupError::ForceLimit {
            torque_nm: limit_nm,
            permille,
            rated_nm,
            max,
        })
    }
}

fn ul_at(sdo: &mut SdoClient, now_ns: u64, step: Step) -> Option<Frame> {
    let (i, s) = step.object();
    sdo.upload(now_ns, i, s).ok().flatten()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_object_the_master_maps_has_its_data_type_length() {
        for p in Pdo::ALL {
            for e in p.wanted() {
                assert_eq!(object_bits(e.index), Some(e.bits), "{:#06x}", e.index);
            }
        }
        for i in RPDO_NEEDED.iter().chain(&TPDO_READ) {
            assert!(object_bits(*i).is_some(), "{i:#06x}");
        }
        // An object rpdo_extra accepts has a length to check it against.
        for i in 0..=u16::MAX {
            if rpdo_extra(i, 0).is_some() {
                assert!(object_bits(i).is_some(), "{i:#06x}");
            }
        }
    }
}
