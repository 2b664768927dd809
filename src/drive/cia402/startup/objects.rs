//! What the start-up configures: the objects the PDOs must carry, the
//! master's wanted mappings, and the steps in order with the object each
//! names.

use crate::drive::cia402::pdo::MapEntry;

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
    pub(super) const ALL: [Pdo; 3] = [Pdo::Rpdo1, Pdo::Tpdo1, Pdo::Tpdo2];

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
