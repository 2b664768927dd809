//! What the start-up reports: its errors (each naming the object and
//! values), its events for the log, its result and progress.

use super::objects::{object_name, Missing, Step};
use crate::drive::cia402::pdo::{Mapping, MappingError};
use crate::drive::cia402::sdo::{AbortCode, SdoError};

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
