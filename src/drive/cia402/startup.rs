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

use super::nmt::NmtCommand;
use super::pdo::{MapEntry, Mapping, MappingError};
use super::sdo::{AbortCode, SdoClient, SdoDone, SdoError};
use super::Cia402Config;
use crate::can::Frame;

/// Objects the RPDO must carry.
pub const RPDO_NEEDED: [u16; 2] = [0x6040, 0x6071];
/// Objects the TPDOs must carry together (0x6077 is optional).
pub const TPDO_NEEDED: [u16; 3] = [0x6041, 0x6064, 0x606C];

/// The objects a fixed RPDO mapping may carry besides [`RPDO_NEEDED`], each
/// with the value the master sends every cycle: modes of operation 0x6060 =
/// 10 (CST), torque offset 0x60B2 = 0 and max torque 0x6072 = the limit the
/// start-up derived (`max_torque` [‰]); `None` for any other object (the
/// master has no safe value for it: a target velocity or position sent as 0
/// is a command, not "nothing").
pub fn rpdo_extra(index: u16, max_torque: u16) -> Option<i64> {
    match index {
        0x6060 => Some(10),
        0x60B2 => Some(0),
        0x6072 => Some(i64::from(max_torque)),
        _ => None,
    }
}

/// Objects the master reads from the TPDOs (0x6077 when mapped).
pub const TPDO_READ: [u16; 4] = [0x6041, 0x6064, 0x606C, 0x6077];

/// Length [bit] of the data type of an object the master packs into or
/// unpacks from a PDO (CiA 402: UNSIGNED16 controlword/statusword, INTEGER16
/// target torque/torque actual/torque offset, UNSIGNED16 max torque,
/// INTEGER32 position/velocity actual, INTEGER8 modes of operation); `None`
/// for any other object.
pub fn object_bits(index: u16) -> Option<u8> {
    match index {
        0x6060 => Some(8),
        0x6040 | 0x6041 | 0x6071 | 0x6072 | 0x6077 | 0x60B2 => Some(16),
        0x6064 | 0x606C => Some(32),
        _ => None,
    }
}

/// The PDOs configured, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Pdo {
    /// RPDO1.
    Rpdo1 = 0,
    /// TPDO1.
    Tpdo1 = 1,
    /// TPDO2.
    Tpdo2 = 2,
}

impl Pdo {
    const ALL: [Pdo; 3] = [Pdo::Rpdo1, Pdo::Tpdo1, Pdo::Tpdo2];

    /// Communication parameter index.
    pub fn comm_index(self) -> u16 {
        [0x1400, 0x1800, 0x1801][self as usize]
    }

    /// Mapping parameter index.
    pub fn map_index(self) -> u16 {
        [0x1600, 0x1A00, 0x1A01][self as usize]
    }

    /// COB-ID for `node` (CiA 301 pre-defined connection set).
    pub fn cob(self, node: u8) -> u16 {
        [0x200, 0x180, 0x280][self as usize] + u16::from(node)
    }

    /// The mapping the master asks for.
    pub fn wanted(self) -> &'static [MapEntry] {
        const R: [MapEntry; 2] = [MapEntry::new(0x6040, 0, 16), MapEntry::new(0x6071, 0, 16)];
        const T1: [MapEntry; 3] = [
            MapEntry::new(0x6041, 0, 16),
            MapEntry::new(0x6064, 0, 32),
            MapEntry::new(0x6077, 0, 16),
        ];
        const T2: [MapEntry; 1] = [MapEntry::new(0x606C, 0, 32)];
        match self {
            Pdo::Rpdo1 => &R,
            Pdo::Tpdo1 => &T1,
            Pdo::Tpdo2 => &T2,
        }
    }
}

/// One step of the sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Step {
    /// NMT reset communication; wait for boot-up.
    ResetCommunication,
    /// NMT enter pre-operational.
    PreOperational,
    /// Read 0x1000.
    DeviceType,
    /// 0x6040 = 0.
    ControlwordOff,
    /// 0x6060 = 10.
    ModeWrite,
    /// Read 0x6061.
    ModeCheck,
    /// PDO COB-ID invalid.
    PdoDisable(Pdo),
    /// Mapping count 0.
    PdoClear(Pdo),
    /// Mapping entry i.
    PdoEntry(Pdo, u8),
    /// Mapping count n.
    PdoCount(Pdo),
    /// Read the drive's mapping count (fixed mapping).
    PdoReadCount(Pdo),
    /// Read the drive's mapping entry i (fixed mapping).
    PdoReadEntry(Pdo, u8),
    /// Transmission type 1.
    PdoTxType(Pdo),
    /// RPDO event timer (deadline monitoring).
    RpdoTimer,
    /// Read 0x1400:05 back.
    RpdoTimerCheck,
    /// PDO COB-ID valid.
    PdoEnable(Pdo),
    /// 0x1016:01 consumer heartbeat on the master (fallback).
    ConsumerHeartbeat,
    /// Read 0x1016:01 back.
    ConsumerHeartbeatCheck,
    /// 0x6007 = 2.
    AbortOption,
    /// Read 0x6007 back.
    AbortOptionCheck,
    /// Read 0x605A (only if 0x6007 reads 3, quick stop).
    QuickStopOptionCheck,
    /// 0x1006.
    CommCycle,
    /// 0x1017.
    HeartbeatProducer,
    /// 0x6072.
    MaxTorque,
    /// Read 0x6072 back.
    MaxTorqueCheck,
    /// Read 0x6076.
    RatedTorque,
    /// NMT start.
    Start,
}

impl Step {
    /// Short name, for the log.
    pub fn name(self) -> &'static str {
        match self {
            Step::ResetCommunication => "NMT reset communication",
            Step::PreOperational => "NMT enter pre-operational",
            Step::DeviceType => "device type",
            Step::ControlwordOff => "controlword off (halt clear)",
            Step::ModeWrite => "modes of operation = CST",
            Step::ModeCheck => "modes of operation display",
            Step::PdoDisable(_) => "PDO COB-ID invalid",
            Step::PdoClear(_) => "PDO mapping count 0",
            Step::PdoEntry(..) => "PDO mapping entry",
            Step::PdoCount(_) => "PDO mapping count",
            Step::PdoReadCount(_) => "read fixed PDO mapping count",
            Step::PdoReadEntry(..) => "read fixed PDO mapping entry",
            Step::PdoTxType(_) => "PDO transmission type synchronous",
            Step::RpdoTimer => "RPDO timeout (event timer)",
            Step::RpdoTimerCheck => "RPDO timeout (event timer) read-back",
            Step::PdoEnable(_) => "PDO COB-ID valid",
            Step::ConsumerHeartbeat => "consumer heartbeat on the master",
            Step::ConsumerHeartbeatCheck => "consumer heartbeat read-back",
            Step::AbortOption => "abort connection option = disable voltage",
            Step::AbortOptionCheck => "abort connection option read-back",
            Step::QuickStopOptionCheck => "quick stop option code read-back",
            Step::CommCycle => "communication cycle period",
            Step::HeartbeatProducer => "producer heartbeat time",
            Step::MaxTorque => "max torque",
            Step::MaxTorqueCheck => "max torque read-back",
            Step::RatedTorque => "rated torque",
            Step::Start => "NMT start (operational)",
        }
    }

    /// Object index and sub-index this step configures (0, 0 for NMT).
    pub fn object(self) -> (u16, u8) {
        match self {
            Step::ResetCommunication | Step::PreOperational | Step::Start => (0, 0),
            Step::DeviceType => (0x1000, 0),
            Step::ControlwordOff => (0x6040, 0),
            Step::ModeWrite => (0x6060, 0),
            Step::ModeCheck => (0x6061, 0),
            Step::PdoDisable(p) | Step::PdoEnable(p) => (p.comm_index(), 1),
            Step::PdoTxType(p) => (p.comm_index(), 2),
            Step::RpdoTimer | Step::RpdoTimerCheck => (0x1400, 5),
            Step::PdoClear(p) | Step::PdoCount(p) | Step::PdoReadCount(p) => (p.map_index(), 0),
            Step::PdoEntry(p, i) | Step::PdoReadEntry(p, i) => (p.map_index(), i + 1),
            Step::ConsumerHeartbeat | Step::ConsumerHeartbeatCheck => (0x1016, 1),
            Step::AbortOption | Step::AbortOptionCheck => (0x6007, 0),
            Step::QuickStopOptionCheck => (0x605A, 0),
            Step::CommCycle => (0x1006, 0),
            Step::HeartbeatProducer => (0x1017, 0),
            Step::MaxTorque | Step::MaxTorqueCheck => (0x6072, 0),
            Step::RatedTorque => (0x6076, 0),
        }
    }
}

/// Objects missing from a fixed mapping (up to four, `None`-padded).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Missing(pub [Option<u16>; 4]);

impl core::fmt::Display for Missing {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let mut first = true;
        for i in self.0.iter().flatten() {
            if !first {
                f.write_str(", ")?;
            }
            first = false;
            write!(f, "{i:#06x} ({})", object_name(*i))?;
        }
        Ok(())
    }
}

/// Name of an object this crate uses.
pub fn object_name(index: u16) -> &'static str {
    match index {
        0x6040 => "controlword",
        0x6041 => "statusword",
        0x6064 => "position actual value",
        0x606C => "velocity actual value",
        0x6071 => "target torque",
        0x6077 => "torque actual value",
        0x6060 => "modes of operation",
        0x6072 => "max torque",
        0x60B2 => "torque offset",
        0x607A => "target position",
        0x60FF => "target velocity",
        0x6007 => "abort connection option code",
        0x605A => "quick stop option code",
        0x1016 => "consumer heartbeat time",
        0x1400 => "RPDO1 communication parameter",
        _ => "object",
    }
}

/// Why the start-up failed.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum StartupError {
    /// An SDO transfer failed in a step that has no fallback.
    #[error("{step}: {err}")]
    Sdo {
        /// The step.
        step: &'static str,
        /// The transfer error.
        err: SdoError,
    },
    /// No boot-up message after reset communication.
    #[error("no boot-up message from node {node} within the timeout (wrong node ID, no power, bit rate?)")]
    NoBootUp {
        /// Node.
        node: u8,
    },
    /// Not a CiA 402 device.
    #[error("device type {0:#010x}: not a CiA 402 drive (low 16 bits must be 402)")]
    WrongProfile(u32),
    /// 0x6061 does not show CST after 0x6060 = 10.
    #[error("modes of operation display 0x6061 = {0} after writing 10 (CST not supported?)")]
    ModeNotAccepted(i8),
    /// A fixed mapping lacks needed objects.
    #[error("{pdo:#06x}: the drive's fixed PDO mapping lacks {missing}")]
    MappingMissing {
        /// Mapping object (0x1600 or 0x1A00/0x1A01).
        pdo: u16,
        /// What is missing.
        missing: Missing,
    },
    /// A fixed mapping carries an object the master uses with another
    /// length than its data type's: it would be packed/unpacked at that
    /// length (0x6071 as 8 bits: the torque's low byte, sign flipped).
    #[error("{pdo:#06x}: the drive's fixed PDO mapping maps {index:#06x} ({}) with {bits} bits, its data type has {expected}; refused", object_name(*index))]
    MappingLength {
        /// Mapping object (0x1600, 0x1A00 or 0x1A01).
        pdo: u16,
        /// The object.
        index: u16,
        /// Its length in the mapping [bit].
        bits: u8,
        /// Its data type's length [bit].
        expected: u8,
    },
    /// The drive's mapping cannot be used.
    #[error("{pdo:#06x}: {err}")]
    Mapping {
        /// Mapping object.
        pdo: u16,
        /// Why.
        err: MappingError,
    },
    /// 0x6076 outside the plausible range.
    #[error("rated torque 0x6076 = {mnm} mN·m outside the plausible {min_nm}..={max_nm} N·m")]
    RatedTorque {
        /// Value read [mN·m].
        mnm: u32,
        /// Configured minimum [N·m].
        min_nm: f64,
        /// Configured maximum [N·m].
        max_nm: f64,
    },
    /// A fixed RPDO mapping carries an object the master has no defined value for.
    #[error("{pdo:#06x}: the drive's fixed RPDO mapping also carries {index:#06x} ({}), which the master has no safe value for (it would be sent as 0); refused", object_name(*index))]
    MappingExtra {
        /// Mapping object (0x1600).
        pdo: u16,
        /// The object.
        index: u16,
    },
    /// A safety setting read back from the drive is one under which the
    /// drive would keep its torque if proxgripd died (it acknowledged the
    /// write but kept another value, or refused it and has this one).
    #[error("{index:#06x}:{sub:02x} ({}) reads {} from the drive after the master wrote {}: {why}", object_name(*index), value_text(*index, *sub, *value), value_text(*index, *sub, *wrote))]
    UnsafeReadBack {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Value read.
        value: i64,
        /// Value the master wrote.
        wrote: i64,
        /// What is wrong with it, and what the drive would do then.
        why: &'static str,
    },
    /// `control.force_limit` cannot be carried by 0x6072 at this drive's rated torque.
    #[error("control.force_limit needs {torque_nm:.6} N·m = {permille:.2} ‰ of the rated torque 0x6076 = {rated_nm} N·m; 0x6072 (max torque) can carry 1..={max} ‰ (drive.cia402.max_torque_permille): the force limit is not representable")]
    ForceLimit {
        /// Shaft torque of the force limit [N·m].
        torque_nm: f64,
        /// In ‰ of rated.
        permille: f64,
        /// Rated torque [N·m].
        rated_nm: f64,
        /// Largest allowed 0x6072 [‰].
        max: u16,
    },
    /// 0x6007 reads 3 (quick stop) and 0x605A does not end the quick stop in
    /// Switch On Disabled (5..=8 stay in Quick Stop Active with the power
    /// stage on), or 0x605A cannot be read.
    #[error("0x6007 (abort connection option code) reads {abort_option} (quick stop) and 0x605a (quick stop option code) {}: after a quick stop the drive would not reach Switch On Disabled if proxgripd died (accepted: 0x6007 = 1 or 2, or 3 with 0x605a in 0..=4)", quick_stop_text(*quick_stop))]
    QuickStopOption {
        /// 0x6007 as read back (3).
        abort_option: i16,
        /// 0x605A as read back; `None` if the drive refused the upload.
        quick_stop: Option<i16>,
    },
    /// 0x6072 was refused or reads back more than the master wrote, and
    /// `drive.cia402.allow_without_drive_torque_limit` is not set.
    #[error("0x6072 (max torque): the master wrote {wrote} ‰ and the drive {}: its own torque limit would not carry control.force_limit; set drive.cia402.allow_without_drive_torque_limit = true to run with the master's clamp alone", read_text(*read))]
    DriveTorqueLimit {
        /// Value written [‰].
        wrote: u16,
        /// Value read back [‰]; `None` if the drive refused the write or the read.
        read: Option<u16>,
    },
    /// Neither the RPDO timeout nor the consumer heartbeat was accepted: the
    /// drive would keep its torque if the master died.
    #[error("the drive accepts neither an RPDO timeout (0x1400:05) nor a consumer heartbeat (0x1016:01): it would not stop by itself if proxgripd died")]
    NoDriveWatchdog,
}

/// A read-back value for a message: 0x1016:01 decoded as the node it
/// watches and the consumer time (bits 24..32 shown if set).
fn value_text(index: u16, sub: u8, v: i64) -> String {
    if (index, sub) == (0x1016, 1) {
        let v = v as u32;
        let (reserved, node, ms) = (v >> 24, (v >> 16) & 0xFF, v & 0xFFFF);
        if reserved != 0 {
            return format!("{v:#010x} (reserved {reserved:#04x}, node {node}, {ms} ms)");
        }
        return format!("{v:#010x} (node {node}, {ms} ms)");
    }
    v.to_string()
}

fn read_text(r: Option<u16>) -> String {
    match r {
        Some(v) => format!("reads back {v} ‰"),
        None => "refused it".to_string(),
    }
}

fn quick_stop_text(q: Option<i16>) -> String {
    match q {
        Some(v @ 5..=8) => format!("reads {v} (stays in Quick Stop Active, power stage on)"),
        Some(v) if v < 0 => format!("reads {v} (manufacturer-specific)"),
        Some(v) => format!("reads {v} (reserved)"),
        None => "cannot be read".to_string(),
    }
}

/// An event of the start-up, for one log line outside the RT path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StartupEvent {
    /// A step succeeded (value written or read).
    Done {
        /// Step.
        step: Step,
        /// Value written/read (0 for NMT).
        value: u32,
    },
    /// An optional object was refused; the fallback taken.
    Refused {
        /// Step.
        step: Step,
        /// The drive's abort code.
        code: AbortCode,
        /// What the master does instead.
        fallback: &'static str,
    },
    /// The drive acknowledged a write but reads back another value; the
    /// fallback taken (only where the configuration allows one).
    NotKept {
        /// Step (the read-back).
        step: Step,
        /// Value read.
        value: u32,
        /// What the master does instead.
        fallback: &'static str,
    },
    /// The drive's mapping is fixed; its own is used.
    FixedMapping {
        /// Mapping index.
        pdo: u16,
    },
}

/// What the start-up found out, for the operational phase.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StartupResult {
    /// RPDO1 mapping in effect.
    pub rpdo: Mapping,
    /// TPDO1 mapping in effect.
    pub tpdo1: Mapping,
    /// TPDO2 mapping in effect (may be empty with a fixed mapping).
    pub tpdo2: Mapping,
    /// Rated torque [N·m].
    pub rated_torque_nm: f64,
    /// The drive produces heartbeats (0x1017 accepted).
    pub heartbeat: bool,
    /// The drive watches the master's heartbeat (fallback): the master must produce one.
    pub needs_master_heartbeat: bool,
    /// The torque limit in effect [‰ of rated]: 0x6072 as written, which
    /// the master clamps its own target torque to as well.
    pub max_torque_permille: u16,
}

/// Progress of the sequence.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Progress {
    /// Working on a step.
    Running(Step),
    /// Finished.
    Done(StartupResult),
    /// Failed.
    Failed(StartupError),
}

/// The start-up step machine of one drive.
#[derive(Debug, Clone)]
pub struct Startup {
    node: u8,
    cfg: Cia402Config,
    /// Shaft torque of `control.force_limit` [N·m] (magnitude).
    torque_limit_nm: f64,
    step: Step,
    /// The step's request went out (waiting for the answer).
    issued: bool,
    issued_at: u64,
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
            issued: false,
            issued_at: 0,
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
        if self.step == Step::ResetCommunication && self.issued {
            events(StartupEvent::Done {
                step: self.step,
                value: 0,
            });
            self.advance(Step::PreOperational);
        }
    }

    fn advance(&mut self, s: Step) {
        self.step = s;
        self.issued = false;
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
        if self.issued {
            if self.next_deadline().is_some_and(|d| now_ns >= d) {
                self.fail(StartupError::NoBootUp { node: self.node });
            }
            return;
        }
        self.issued = true;
        self.issued_at = now_ns;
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
                self.issued = true;
                self.issued_at = now_ns;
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
        if !matches!(self.progress, Progress::Running(_)) || !self.issued {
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
        let waiting = matches!(self.progress, Progress::Running(_))
            && self.issued
            && self.step == Step::ResetCommunication;
        waiting.then(|| {
            self.issued_at
                .saturating_add(u64::from(self.cfg.boot_timeout_ms) * 1_000_000)
                .saturating_add(1)
        })
    }

    /// How long the current step has been waiting [ns].
    pub fn waiting_ns(&self, now_ns: u64) -> u64 {
        if self.issued {
            now_ns.saturating_sub(self.issued_at)
        } else {
            0
        }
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
