//! The signal and message tables of `docs/can/proxgrip.dbc`, as Rust data.
//!
//! The codec packs and unpacks through these tables only, and
//! `tests/can/can_dbc.rs` parses the DBC and compares every message and signal
//! against them, so the two cannot drift apart. All signals are Intel
//! (little-endian) byte order; `start` is the DBC start bit (the LSB).

/// One DBC signal: bit position, scaling and valid raw range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SignalSpec {
    /// DBC signal name.
    pub name: &'static str,
    /// Start bit (LSB, Intel byte order).
    pub start: u8,
    /// Length in bits (1..=32).
    pub len: u8,
    /// Two's-complement signed raw value.
    pub signed: bool,
    /// physical = raw · factor + offset.
    pub factor: f64,
    /// See `factor`.
    pub offset: f64,
    /// Smallest valid raw value; the DBC minimum is `raw_min · factor + offset`.
    pub raw_min: i64,
    /// Largest valid raw value.
    pub raw_max: i64,
    /// DBC unit string.
    pub unit: &'static str,
    /// Named raw values (the DBC `VAL_` table); empty for plain numbers.
    pub values: &'static [(i64, &'static str)],
}

impl SignalSpec {
    /// DBC minimum (physical).
    pub fn min(&self) -> f64 {
        self.to_physical(self.raw_min)
    }

    /// DBC maximum (physical).
    pub fn max(&self) -> f64 {
        self.to_physical(self.raw_max)
    }

    /// raw → physical.
    pub fn to_physical(&self, raw: i64) -> f64 {
        raw as f64 * self.factor + self.offset
    }

    /// physical → nearest raw value, `None` if not finite or outside the DBC range.
    pub fn to_raw(&self, physical: f64) -> Option<i64> {
        if !physical.is_finite() {
            return None;
        }
        let raw = ((physical - self.offset) / self.factor).round();
        // The float comparison happens before the cast, so huge values cannot wrap.
        (raw >= self.raw_min as f64 && raw <= self.raw_max as f64).then_some(raw as i64)
    }

    fn mask(&self) -> u64 {
        (1u64 << self.len) - 1
    }

    /// Read the raw value from a little-endian 64-bit payload word.
    pub fn extract(&self, word: u64) -> i64 {
        let bits = (word >> self.start) & self.mask();
        if self.signed && bits >> (self.len - 1) != 0 {
            (bits | !self.mask()) as i64
        } else {
            bits as i64
        }
    }

    /// Write `raw` (truncated to `len` bits) into the payload word.
    pub fn insert(&self, word: &mut u64, raw: i64) {
        *word &= !(self.mask() << self.start);
        *word |= ((raw as u64) & self.mask()) << self.start;
    }

    /// The name of a raw value from the `VAL_` table, if it has one.
    pub fn value_name(&self, raw: i64) -> Option<&'static str> {
        self.values.iter().find(|(v, _)| *v == raw).map(|(_, n)| *n)
    }
}

const fn plain(
    name: &'static str,
    start: u8,
    len: u8,
    signed: bool,
    (factor, offset): (f64, f64),
    raw_range: (i64, i64),
    unit: &'static str,
) -> SignalSpec {
    SignalSpec {
        name,
        start,
        len,
        signed,
        factor,
        offset,
        raw_min: raw_range.0,
        raw_max: raw_range.1,
        unit,
        values: &[],
    }
}

const fn flag(name: &'static str, start: u8) -> SignalSpec {
    plain(name, start, 1, false, (1.0, 0.0), (0, 1), "")
}

const fn enumerated(
    name: &'static str,
    start: u8,
    len: u8,
    values: &'static [(i64, &'static str)],
) -> SignalSpec {
    SignalSpec {
        values,
        ..plain(
            name,
            start,
            len,
            false,
            (1.0, 0.0),
            (0, values.len() as i64 - 1),
            "",
        )
    }
}

/// E2E checksum, byte 0 of every frame (see [`crate::can::e2e`]).
pub const CRC: SignalSpec = plain("Crc", 0, 8, false, (1.0, 0.0), (0, 255), "");
/// E2E rolling counter, low nibble of byte 1 of every frame.
pub const COUNTER: SignalSpec = plain("Counter", 8, 4, false, (1.0, 0.0), (0, 15), "");

/// ln ξ of the O-RLI output. Logarithmic so that the relative resolution is
/// uniform (0.025 % per step) from ξ = 8.3e-7 to 10.8 in 16 bits; a linear
/// 24-bit ξ would not leave room for the timestamp in 8 bytes.
pub const SENSOR_RLI_LN: SignalSpec =
    plain("RliLn", 12, 16, false, (0.00025, -14.0), (0, 65535), "");
/// O-ToF distance l [m], 0.01 mm steps, 0..0.6 m.
pub const SENSOR_TOF: SignalSpec = plain("TofDist", 28, 16, false, (0.00001, 0.0), (0, 60000), "m");
/// The O-ToF reading is the sensor's minimum range (the object is closer).
pub const SENSOR_TOF_BELOW_MIN: SignalSpec = flag("TofBelowMin", 44);
/// No O-ToF target within range; `TofDist` is not meaningful.
pub const SENSOR_TOF_OUT_OF_RANGE: SignalSpec = flag("TofOutOfRange", 45);
/// The O-RLI receiver is saturated; ξ is a lower bound.
pub const SENSOR_RLI_SATURATED: SignalSpec = flag("RliSaturated", 46);
/// The sensor reports an internal fault; the sample must not be used.
pub const SENSOR_FAULT: SignalSpec = flag("SensorFault", 47);
/// Sensor sample time [µs], wrapping every 65.536 ms.
pub const SENSOR_SAMPLE_TIME: SignalSpec =
    plain("SampleTime", 48, 16, false, (1.0, 0.0), (0, 65535), "us");

/// Drive enable request.
pub const CMD_ENABLE: SignalSpec = flag("Enable", 12);
/// Drive mode (`VAL_`: Disabled, Force, HoldOpen).
pub const CMD_MODE: SignalSpec = enumerated(
    "Mode",
    13,
    2,
    &[(0, "Disabled"), (1, "Force"), (2, "HoldOpen")],
);
/// Force setpoint [N], 2 mN steps, ±65 N.
pub const CMD_FORCE: SignalSpec = plain(
    "ForceSetpoint",
    16,
    16,
    true,
    (0.002, 0.0),
    (-32500, 32500),
    "N",
);

/// The drive is enabled (power stage on).
pub const FB_ENABLED: SignalSpec = flag("Enabled", 12);
/// No valid command within the drive watchdog time; torque is zero.
pub const FB_WATCHDOG: SignalSpec = flag("WatchdogTripped", 13);
/// Overcurrent detected.
pub const FB_OVERCURRENT: SignalSpec = flag("Overcurrent", 14);
/// Any other drive fault.
pub const FB_FAULT: SignalSpec = flag("DriveFault", 15);
/// Fingertip position x_j [m], 1 µm steps, ±0.52 m.
pub const FB_POSITION: SignalSpec = plain(
    "Position",
    16,
    20,
    true,
    (0.000001, 0.0),
    (-520000, 520000),
    "m",
);
/// Fingertip velocity [m/s], 0.1 mm/s steps, ±3.2 m/s.
pub const FB_VELOCITY: SignalSpec = plain(
    "Velocity",
    36,
    16,
    true,
    (0.0001, 0.0),
    (-32000, 32000),
    "m/s",
);

/// proxgripd state (`VAL_`).
pub const ST_STATE: SignalSpec = enumerated(
    "State",
    12,
    3,
    &[
        (0, "Idle"),
        (1, "Approaching"),
        (2, "Contact"),
        (3, "Holding"),
        (4, "Releasing"),
        (5, "Fault"),
    ],
);
/// MVDC grasp phase (`VAL_`).
pub const ST_PHASE: SignalSpec = enumerated(
    "GraspPhase",
    15,
    2,
    &[(0, "Inactive"), (1, "PreContact"), (2, "PostContact")],
);
/// Fault code (0 = none; meanings are listed in `docs/can-protocol.md`).
pub const ST_FAULT_CODE: SignalSpec = plain("FaultCode", 24, 8, false, (1.0, 0.0), (0, 255), "");
/// Adapted impedance stiffness K_i [N/m], 0.01 steps, 0..2000.
pub const ST_KI: SignalSpec = plain("Ki", 32, 18, false, (0.01, 0.0), (0, 200000), "N/m");

/// CANopen SYNC counter (CiA 301): 1 ..= the synchronous counter overflow
/// value (object 0x1019, at most 240), then back to 1.
pub const SYNC_COUNTER: SignalSpec = plain("SyncCounter", 0, 8, false, (1.0, 0.0), (1, 240), "");
/// Default SYNC COB-ID (CiA 301 object 0x1005: 0x080).
pub const SYNC_COB_ID_DEFAULT: u16 = 0x080;
/// Largest synchronous counter overflow value CiA 301 allows (object 0x1019).
pub const SYNC_COUNTER_OVERFLOW_MAX: u8 = 240;
/// The CANopen SYNC proxgripd sends every period in `[cycle] mode = "sync"`.
///
/// Not a `base_id` stream: its COB-ID is absolute (`cycle.sync_cob_id`,
/// default [`SYNC_COB_ID_DEFAULT`]), so `id_offset` is unused (0). It carries
/// no CRC and no E2E counter, as CiA 301 defines it: DLC 0 without a counter,
/// DLC 1 with [`SYNC_COUNTER`] (the DBC describes the DLC 1 form).
pub const SYNC_SPEC: MessageSpec = spec("Sync", 0, 1, 1, "proxgripd", &[SYNC_COUNTER]);

/// Which finger: j = 0 is finger 1 (right, +x), j = 1 is finger 2 (left).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Finger {
    /// j = 0: finger 1, right, +x.
    Right = 0,
    /// j = 1: finger 2, left.
    Left = 1,
}

impl Finger {
    /// Both fingers, in index order.
    pub const ALL: [Finger; 2] = [Finger::Right, Finger::Left];

    /// j ∈ {0, 1}.
    pub fn index(self) -> usize {
        self as usize
    }

    /// The finger with index `j`, if `j < 2`.
    pub fn from_index(j: usize) -> Option<Self> {
        Self::ALL.get(j).copied()
    }
}

/// The seven streams on the bus; each has its own ID, layout and E2E counter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MessageKind {
    /// proxgripd → drive j.
    MotorCommand(Finger),
    /// fingertip sensor j → proxgripd.
    SensorSample(Finger),
    /// drive j → proxgripd.
    MotorFeedback(Finger),
    /// proxgripd → everyone.
    Status,
}

/// Where and how a message sits on the bus.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MessageSpec {
    /// DBC message name.
    pub name: &'static str,
    /// CAN ID offset from the configured base ID.
    pub id_offset: u16,
    /// Exact DLC; any other length is rejected.
    pub dlc: u8,
    /// Cycle time [ms] (DBC `GenMsgCycleTime`).
    pub cycle_ms: u32,
    /// Transmitting DBC node.
    pub transmitter: &'static str,
    /// All signals including `Crc` and `Counter`, in bit order.
    pub signals: &'static [SignalSpec],
}

impl MessageSpec {
    /// Bits inside the DLC that no signal covers; they must be zero.
    pub fn reserved_mask(&self) -> u64 {
        let width = u32::from(self.dlc) * 8;
        let all = if width == 64 {
            u64::MAX
        } else {
            (1u64 << width) - 1
        };
        self.signals
            .iter()
            .fold(all, |m, s| m & !(((1u64 << s.len) - 1) << s.start))
    }
}

const SENSOR_SIGNALS: &[SignalSpec] = &[
    CRC,
    COUNTER,
    SENSOR_RLI_LN,
    SENSOR_TOF,
    SENSOR_TOF_BELOW_MIN,
    SENSOR_TOF_OUT_OF_RANGE,
    SENSOR_RLI_SATURATED,
    SENSOR_FAULT,
    SENSOR_SAMPLE_TIME,
];
const CMD_SIGNALS: &[SignalSpec] = &[CRC, COUNTER, CMD_ENABLE, CMD_MODE, CMD_FORCE];
const FB_SIGNALS: &[SignalSpec] = &[
    CRC,
    COUNTER,
    FB_ENABLED,
    FB_WATCHDOG,
    FB_OVERCURRENT,
    FB_FAULT,
    FB_POSITION,
    FB_VELOCITY,
];
const ST_SIGNALS: &[SignalSpec] = &[CRC, COUNTER, ST_STATE, ST_PHASE, ST_FAULT_CODE, ST_KI];

const fn spec(
    name: &'static str,
    id_offset: u16,
    dlc: u8,
    cycle_ms: u32,
    transmitter: &'static str,
    signals: &'static [SignalSpec],
) -> MessageSpec {
    MessageSpec {
        name,
        id_offset,
        dlc,
        cycle_ms,
        transmitter,
        signals,
    }
}

const SPECS: [MessageSpec; 7] = [
    spec("MotorCommand0", 0x0, 4, 1, "proxgripd", CMD_SIGNALS),
    spec("MotorCommand1", 0x1, 4, 1, "proxgripd", CMD_SIGNALS),
    spec("SensorSample0", 0x2, 8, 1, "Sensor0", SENSOR_SIGNALS),
    spec("SensorSample1", 0x3, 8, 1, "Sensor1", SENSOR_SIGNALS),
    spec("MotorFeedback0", 0x4, 7, 1, "Drive0", FB_SIGNALS),
    spec("MotorFeedback1", 0x5, 7, 1, "Drive1", FB_SIGNALS),
    spec("DaemonStatus", 0x8, 7, 10, "proxgripd", ST_SIGNALS),
];

/// Number of streams ([`MessageKind`] values).
pub const STREAMS: usize = SPECS.len();

/// IDs span `base .. base + ID_SPAN`; the base must be a multiple of it.
pub const ID_SPAN: u16 = 0x10;

impl MessageKind {
    /// Every stream, in [`MessageKind::index`] order.
    pub const ALL: [MessageKind; STREAMS] = [
        MessageKind::MotorCommand(Finger::Right),
        MessageKind::MotorCommand(Finger::Left),
        MessageKind::SensorSample(Finger::Right),
        MessageKind::SensorSample(Finger::Left),
        MessageKind::MotorFeedback(Finger::Right),
        MessageKind::MotorFeedback(Finger::Left),
        MessageKind::Status,
    ];

    /// Dense index 0..[`STREAMS`], for per-stream tables.
    pub fn index(self) -> usize {
        match self {
            MessageKind::MotorCommand(f) => f.index(),
            MessageKind::SensorSample(f) => 2 + f.index(),
            MessageKind::MotorFeedback(f) => 4 + f.index(),
            MessageKind::Status => 6,
        }
    }

    /// Layout, ID offset and rate of this stream.
    pub fn spec(self) -> &'static MessageSpec {
        &SPECS[self.index()]
    }

    /// The stream whose ID offset is `offset`.
    pub fn from_id_offset(offset: u16) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.spec().id_offset == offset)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signals_fit_their_frames_without_overlap() {
        for kind in MessageKind::ALL {
            let spec = kind.spec();
            assert_eq!(MessageKind::from_id_offset(spec.id_offset), Some(kind));
            assert!(spec.id_offset < ID_SPAN);
            let mut used = 0u64;
            for s in spec.signals {
                let m = ((1u64 << s.len) - 1) << s.start;
                assert_eq!(used & m, 0, "{}.{} overlaps", spec.name, s.name);
                assert!(u32::from(s.start + s.len) <= u32::from(spec.dlc) * 8);
                used |= m;
                // Raw limits must be representable in the field.
                let (lo, hi) = if s.signed {
                    (-(1i64 << (s.len - 1)), (1i64 << (s.len - 1)) - 1)
                } else {
                    (0, (1i64 << s.len) - 1)
                };
                assert!(lo <= s.raw_min && s.raw_max <= hi, "{}", s.name);
            }
            assert_eq!(used & spec.reserved_mask(), 0);
        }
    }

    #[test]
    fn signed_extract_insert() {
        let mut w = 0u64;
        FB_POSITION.insert(&mut w, -1);
        assert_eq!(FB_POSITION.extract(w), -1);
        assert_eq!(w, 0xF_FFFF << 16);
        FB_VELOCITY.insert(&mut w, -32000);
        assert_eq!(FB_VELOCITY.extract(w), -32000);
        assert_eq!(FB_POSITION.extract(w), -1);
    }

    #[test]
    fn resolution_meets_the_controller_needs() {
        // ξ = 0.0015 resolved to ≤ 0.1 % relative: one ln step is 0.025 %.
        assert!(SENSOR_RLI_LN.factor.exp() - 1.0 < 1e-3);
        assert!(SENSOR_RLI_LN.min().exp() < 0.0005 && SENSOR_RLI_LN.max().exp() > 10.0);
        assert!(SENSOR_TOF.max() >= 0.6 - 1e-12 && SENSOR_TOF.factor <= 1e-5);
        assert!(CMD_FORCE.max() >= 60.0 && CMD_FORCE.factor <= 0.002);
        assert!(FB_POSITION.max() >= 0.5 && FB_POSITION.factor <= 1e-6);
        assert!(FB_VELOCITY.max() >= 3.0 && FB_VELOCITY.factor <= 1e-4);
        assert!(ST_KI.max() >= 2000.0 - 1e-9 && ST_KI.factor <= 0.01);
    }
}
