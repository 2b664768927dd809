//! A simulated CiA 402 drive as a sans-IO node: frames and time in, frames
//! out. It has an object dictionary of the objects the master uses (the
//! same table writes `docs/canopen/proxgrip-sim-402.eds`), an SDO server
//! (expedited, segmented upload of 0x1008), PDO mappings as the master
//! configures them, NMT, a heartbeat producer and consumer, EMCY on
//! injected faults, its own RPDO-timeout watchdog (0x1400:05), the CiA 402
//! power state machine in CST and a rotor behind it. [`SimPitfalls`]
//! reproduces what real drives do to masters: a fixed PDO mapping, refused
//! optional objects, STO low / DC bus off, a silent SDO server.

use super::emcy::Emcy;
use super::nmt::{self, NmtCommand, NmtState};
use super::pdo::{MapEntry, Mapping};
use super::power::{cw, PowerState};
use super::sdo::{self, AbortCode, SdoFrame, Side};
use crate::can::Frame;
use crate::drive::TxFrames;
use embedded_can::Frame as _;

/// CiA 301 data types used here (CiA 306 codes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DataType {
    /// INTEGER8.
    I8 = 0x0002,
    /// INTEGER16.
    I16 = 0x0003,
    /// INTEGER32.
    I32 = 0x0004,
    /// UNSIGNED8.
    U8 = 0x0005,
    /// UNSIGNED16.
    U16 = 0x0006,
    /// UNSIGNED32.
    U32 = 0x0007,
    /// VISIBLE_STRING.
    Str = 0x0009,
}

impl DataType {
    /// Size [byte] (strings: 0, variable).
    pub fn size(self) -> usize {
        match self {
            DataType::I8 | DataType::U8 => 1,
            DataType::I16 | DataType::U16 => 2,
            DataType::I32 | DataType::U32 => 4,
            DataType::Str => 0,
        }
    }
}

/// Access type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Read only.
    Ro,
    /// Read/write.
    Rw,
    /// Constant.
    Const,
}

/// One object dictionary entry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdEntry {
    /// Index.
    pub index: u16,
    /// Sub-index.
    pub sub: u8,
    /// Parameter name (for the EDS).
    pub name: &'static str,
    /// Data type.
    pub ty: DataType,
    /// Access.
    pub access: Access,
    /// Default value; `node_relative` adds the node ID (`$NODEID+` in the EDS).
    pub default: u32,
    /// The default is `$NODEID + default`.
    pub node_relative: bool,
    /// PDO-mappable.
    pub mappable: bool,
}

const fn e(
    index: u16,
    sub: u8,
    name: &'static str,
    ty: DataType,
    access: Access,
    default: u32,
    mappable: bool,
) -> OdEntry {
    OdEntry {
        index,
        sub,
        name,
        ty,
        access,
        default,
        node_relative: false,
        mappable,
    }
}

const fn nr(index: u16, sub: u8, name: &'static str, default: u32) -> OdEntry {
    OdEntry {
        index,
        sub,
        name,
        ty: DataType::U32,
        access: Access::Rw,
        default,
        node_relative: true,
        mappable: false,
    }
}

use Access::{Const, Ro, Rw};
use DataType::{Str, I16, I32, I8, U16, U32, U8};

/// The device name (0x1008), uploaded segmented.
pub const DEVICE_NAME: &str = "proxgrip-sim-402";

/// The object dictionary (defaults). Object names follow CiA 301/402.
pub const OD: &[OdEntry] = &[
    e(0x1000, 0, "Device type", U32, Ro, 0x0002_0192, false),
    e(0x1001, 0, "Error register", U8, Ro, 0, false),
    e(0x1006, 0, "Communication cycle period", U32, Rw, 0, false),
    e(0x1008, 0, "Manufacturer device name", Str, Const, 0, false),
    e(0x1016, 0, "Highest sub-index supported", U8, Ro, 1, false),
    e(0x1016, 1, "Consumer heartbeat time 1", U32, Rw, 0, false),
    e(0x1017, 0, "Producer heartbeat time", U16, Rw, 0, false),
    e(0x1018, 0, "Highest sub-index supported", U8, Ro, 1, false),
    e(0x1018, 1, "Vendor-ID", U32, Ro, 0, false),
    e(0x1400, 0, "Highest sub-index supported", U8, Ro, 5, false),
    nr(0x1400, 1, "COB-ID used by RPDO", 0x200),
    e(0x1400, 2, "Transmission type", U8, Rw, 255, false),
    e(0x1400, 5, "Event timer", U16, Rw, 0, false),
    e(0x1600, 0, "Number of mapped objects", U8, Rw, 2, false),
    e(0x1600, 1, "Mapping entry 1", U32, Rw, 0x6040_0010, false),
    e(0x1600, 2, "Mapping entry 2", U32, Rw, 0x6071_0010, false),
    e(0x1600, 3, "Mapping entry 3", U32, Rw, 0, false),
    e(0x1600, 4, "Mapping entry 4", U32, Rw, 0, false),
    e(0x1800, 0, "Highest sub-index supported", U8, Ro, 5, false),
    nr(0x1800, 1, "COB-ID used by TPDO", 0x180),
    e(0x1800, 2, "Transmission type", U8, Rw, 255, false),
    e(0x1800, 3, "Inhibit time", U16, Rw, 0, false),
    e(0x1800, 5, "Event timer", U16, Rw, 0, false),
    e(0x1801, 0, "Highest sub-index supported", U8, Ro, 5, false),
    nr(0x1801, 1, "COB-ID used by TPDO", 0x8000_0280),
    e(0x1801, 2, "Transmission type", U8, Rw, 255, false),
    e(0x1801, 3, "Inhibit time", U16, Rw, 0, false),
    e(0x1801, 5, "Event timer", U16, Rw, 0, false),
    e(0x1A00, 0, "Number of mapped objects", U8, Rw, 2, false),
    e(0x1A00, 1, "Mapping entry 1", U32, Rw, 0x6041_0010, false),
    e(0x1A00, 2, "Mapping entry 2", U32, Rw, 0x6064_0020, false),
    e(0x1A00, 3, "Mapping entry 3", U32, Rw, 0, false),
    e(0x1A00, 4, "Mapping entry 4", U32, Rw, 0, false),
    e(0x1A01, 0, "Number of mapped objects", U8, Rw, 0, false),
    e(0x1A01, 1, "Mapping entry 1", U32, Rw, 0, false),
    e(0x1A01, 2, "Mapping entry 2", U32, Rw, 0, false),
    e(0x1A01, 3, "Mapping entry 3", U32, Rw, 0, false),
    e(0x1A01, 4, "Mapping entry 4", U32, Rw, 0, false),
    e(0x603F, 0, "Error code", U16, Ro, 0, true),
    e(0x6007, 0, "Abort connection option code", I16, Rw, 1, false),
    e(0x605A, 0, "Quick stop option code", I16, Rw, 2, false),
    e(0x6040, 0, "Controlword", U16, Rw, 0, true),
    e(0x6041, 0, "Statusword", U16, Ro, 0, true),
    e(0x6060, 0, "Modes of operation", I8, Rw, 0, true),
    e(0x6061, 0, "Modes of operation display", I8, Ro, 0, true),
    e(0x6064, 0, "Position actual value", I32, Ro, 0, true),
    e(0x606C, 0, "Velocity actual value", I32, Ro, 0, true),
    e(0x6071, 0, "Target torque", I16, Rw, 0, true),
    e(0x6072, 0, "Max torque", U16, Rw, 1000, false),
    e(0x6076, 0, "Motor rated torque", U32, Ro, 0, false),
    e(0x6077, 0, "Torque actual value", I16, Ro, 0, true),
    e(0x6502, 0, "Supported drive modes", U32, Ro, 1 << 9, false),
];

/// A fixed PDO mapping the drive refuses to change.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FixedMapping {
    /// Holds everything the master needs, in its own order and layout.
    Usable,
    /// Lacks the velocity actual value 0x606C.
    LacksVelocity,
    /// The RPDO also carries modes of operation 0x6060 (8 bit): the master
    /// must send 10 there, or the drive leaves CST.
    RpdoWithMode,
    /// The RPDO also carries target velocity 0x60FF (32 bit), which a
    /// torque master has no value for.
    RpdoWithTargetVelocity,
    /// RPDO 0x6040 + 0x6071, TPDO1 0x6041 + 0x6064, TPDO2 0x606C + 0x6077,
    /// with `index` mapped as `bits` bits (appended to the RPDO if not among
    /// them, e.g. 0x6060): a drive whose fixed mapping does not match the
    /// object's data type.
    MappedAs {
        /// The object.
        index: u16,
        /// Its mapped length [bit].
        bits: u8,
    },
}

/// What the simulated drive does to its master.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SimPitfalls {
    /// Mapping objects read-only with this mapping.
    pub fixed_mapping: Option<FixedMapping>,
    /// 0x1017 does not exist.
    pub refuse_heartbeat_producer: bool,
    /// 0x1400:05 does not exist.
    pub refuse_rpdo_timer: bool,
    /// 0x1016 does not exist.
    pub refuse_consumer_heartbeat: bool,
    /// Safe torque off active: the power stage cannot switch on.
    pub sto_low: bool,
    /// DC bus off: the power stage cannot switch on (voltage-enabled bit 0).
    pub dc_bus_off: bool,
    /// The SDO server never answers.
    pub sdo_silent: bool,
    /// 0x6060 = 10 refused (no CST).
    pub no_cst: bool,
    /// An injected fault stays until this is cleared (fault reset fails).
    pub persistent_fault: bool,
    /// Writes to this object (index, sub-index) are acknowledged, but the
    /// drive keeps the given value (from power-on): a setting a master must
    /// read back.
    pub keep_value: Option<(u16, u8, u32)>,
    /// 0x6007 is read-only (its write aborts with 0x0601 0002).
    pub abort_option_read_only: bool,
    /// 0x605A quick stop option code from power-on (default 2: quick stop
    /// ramp, then Switch On Disabled); it decides where an abort-connection
    /// quick stop (0x6007 = 3) ends.
    pub quick_stop_option: Option<i16>,
    /// 0x6072 is read-only (its write aborts with 0x0601 0002; the drive
    /// keeps its default 1000 ‰).
    pub max_torque_read_only: bool,
}

/// The simulated drive.
#[derive(Debug, Clone)]
pub struct SimDrive {
    node: u8,
    rated_mnm: u32,
    values: Vec<u32>,
    /// Pitfalls to reproduce.
    pub pitfalls: SimPitfalls,
    nmt: NmtState,
    booted: bool,
    power: PowerState,
    last_cw: u16,
    rpdo_buf: Option<[u8; 8]>,
    rpdo_len: usize,
    last_rpdo_ns: Option<u64>,
    last_hb_ns: u64,
    consumer_last_ns: Option<u64>,
    sync_count: u32,
    fault_active: bool,
    seg: Option<(usize, bool)>,
    /// Rotor inertia [kg·m²].
    pub inertia: f64,
    /// Viscous friction [N·m·s/rad].
    pub friction: f64,
    /// Encoder counts per revolution.
    pub counts_per_rev: u32,
    theta: f64,
    omega: f64,
    torque: f64,
    last_step_ns: Option<u64>,
    /// RPDO watchdog trips.
    pub rpdo_timeouts: u64,
    /// SYNCs seen in operational.
    pub syncs: u64,
    /// The mechanics are outside (a gripper plant): the rotor is not
    /// integrated here, position and velocity come from [`Self::set_actual`].
    external: bool,
}

fn find(index: u16, sub: u8) -> Option<usize> {
    OD.iter().position(|e| e.index == index && e.sub == sub)
}

impl SimDrive {
    /// A drive with node ID `node` and rated torque `rated_mnm` [mN·m],
    /// powered off (call [`power_on`](Self::power_on)).
    pub fn new(node: u8, rated_mnm: u32) -> Self {
        let mut d = Self {
            node,
            rated_mnm,
            values: Vec::with_capacity(OD.len()),
            pitfalls: SimPitfalls::default(),
            nmt: NmtState::Stopped,
            booted: false,
            power: PowerState::NotReadyToSwitchOn,
            last_cw: 0,
            rpdo_buf: None,
            rpdo_len: 0,
            last_rpdo_ns: None,
            last_hb_ns: 0,
            consumer_last_ns: None,
            sync_count: 0,
            fault_active: false,
            seg: None,
            inertia: 2e-5,
            friction: 1e-4,
            counts_per_rev: 4096,
            theta: 0.0,
            omega: 0.0,
            torque: 0.0,
            last_step_ns: None,
            rpdo_timeouts: 0,
            syncs: 0,
            external: false,
        };
        d.reset_values(0x0000, 0xFFFF);
        d
    }

    fn reset_values(&mut self, lo: u16, hi: u16) {
        self.values.resize(OD.len(), 0);
        for (i, e) in OD.iter().enumerate() {
            if e.index >= lo && e.index <= hi {
                self.values[i] = if e.node_relative {
                    e.default.wrapping_add(u32::from(self.node))
                } else {
                    e.default
                };
            }
        }
        if (lo..=hi).contains(&0x6076) {
            self.set(0x6076, 0, self.rated_mnm);
        }
    }

    fn apply_fixed_mapping(&mut self) {
        let Some(fm) = self.pitfalls.fixed_mapping else {
            return;
        };
        let maps: [(u16, &[u32]); 3] = match fm {
            FixedMapping::Usable => [
                (0x1600, &[0x6071_0010, 0x6040_0010]),
                (0x1A00, &[0x6064_0020, 0x6041_0010, 0x6077_0010]),
                (0x1A01, &[0x606C_0020, 0x6061_0008]),
            ],
            FixedMapping::LacksVelocity => [
                (0x1600, &[0x6040_0010, 0x6071_0010]),
                (0x1A00, &[0x6041_0010, 0x6064_0020]),
                (0x1A01, &[0x6061_0008]),
            ],
            FixedMapping::RpdoWithMode => [
                (0x1600, &[0x6040_0010, 0x6071_0010, 0x6060_0008]),
                (0x1A00, &[0x6041_0010, 0x6064_0020, 0x6077_0010]),
                (0x1A01, &[0x606C_0020]),
            ],
            FixedMapping::RpdoWithTargetVelocity => [
                (0x1600, &[0x6040_0010, 0x6071_0010, 0x60FF_0020]),
                (0x1A00, &[0x6041_0010, 0x6064_0020, 0x6077_0010]),
                (0x1A01, &[0x606C_0020]),
            ],
            FixedMapping::MappedAs { index, bits } => return self.apply_mapped_as(index, bits),
        };
        for (idx, entries) in maps {
            self.set_mapping(idx, entries);
        }
    }

    fn set_mapping(&mut self, idx: u16, entries: &[u32]) {
        self.set(idx, 0, entries.len() as u32);
        for (i, v) in entries.iter().enumerate() {
            self.set(idx, i as u8 + 1, *v);
        }
    }

    /// [`FixedMapping::MappedAs`]. 0x6077 is in TPDO2, so that any one
    /// entry up to 32 bits keeps every PDO within 8 bytes.
    fn apply_mapped_as(&mut self, index: u16, bits: u8) {
        let mut maps: [(u16, [u32; 4], usize); 3] = [
            (0x1600, [0x6040_0010, 0x6071_0010, 0, 0], 2),
            (0x1A00, [0x6041_0010, 0x6064_0020, 0, 0], 2),
            (0x1A01, [0x606C_0020, 0x6077_0010, 0, 0], 2),
        ];
        let entry = u32::from(index) << 16 | u32::from(bits);
        let mut found = false;
        for (_, entries, n) in &mut maps {
            for e in &mut entries[..*n] {
                if (*e >> 16) as u16 == index {
                    *e = entry;
                    found = true;
                }
            }
        }
        if !found {
            maps[0].1[2] = entry;
            maps[0].2 = 3;
        }
        for (idx, entries, n) in maps {
            self.set_mapping(idx, &entries[..n]);
        }
    }

    fn apply_kept_value(&mut self) {
        if let Some(q) = self.pitfalls.quick_stop_option {
            self.set(0x605A, 0, u32::from(q as u16));
        }
        if let Some((index, sub, v)) = self.pitfalls.keep_value {
            self.set(index, sub, v);
        }
    }

    /// Value of an object (0 if it does not exist).
    pub fn get(&self, index: u16, sub: u8) -> u32 {
        find(index, sub).map(|i| self.values[i]).unwrap_or(0)
    }

    fn set(&mut self, index: u16, sub: u8, v: u32) {
        if let Some(i) = find(index, sub) {
            self.values[i] = v;
        }
    }

    /// NMT state.
    pub fn nmt_state(&self) -> NmtState {
        self.nmt
    }

    /// CiA 402 power state.
    pub fn power_state(&self) -> PowerState {
        self.power
    }

    /// Torque applied to the rotor [N·m].
    pub fn torque(&self) -> f64 {
        self.torque
    }

    /// The drive of a mechanism simulated elsewhere: [`Self::torque`] drives
    /// that plant, which reports back through [`Self::set_actual`] before
    /// each SYNC; the built-in rotor is not used.
    pub fn with_external_plant(mut self) -> Self {
        self.external = true;
        self
    }

    /// Position actual value 0x6064 [counts] and velocity actual value
    /// 0x606C [the drive's unit] of the external plant, sampled at the SYNC.
    pub fn set_actual(&mut self, counts: i32, velocity: i32) {
        self.set(0x6064, 0, counts as u32);
        self.set(0x606C, 0, velocity as u32);
    }

    /// Power on: boot-up message, pre-operational.
    pub fn power_on(&mut self, now_ns: u64, tx: &mut TxFrames) {
        self.reset_values(0x0000, 0xFFFF);
        self.apply_fixed_mapping();
        self.apply_kept_value();
        self.boot(now_ns, tx);
    }

    fn boot(&mut self, now_ns: u64, tx: &mut TxFrames) {
        self.booted = true;
        self.nmt = NmtState::PreOperational;
        self.last_hb_ns = now_ns;
        self.rpdo_buf = None;
        self.last_rpdo_ns = None;
        self.consumer_last_ns = None;
        self.seg = None;
        if self.power == PowerState::NotReadyToSwitchOn {
            self.power = PowerState::SwitchOnDisabled;
        }
        if let Some(f) = nmt::heartbeat(self.node, NmtState::BootUp) {
            tx.push(f);
        }
    }

    /// Inject a drive fault with error code `code`: EMCY, then Fault.
    pub fn inject_fault(&mut self, code: u16, tx: &mut TxFrames) {
        self.fault_active = true;
        self.enter_fault(code, tx);
    }

    /// Clear an injected persistent fault's cause (a fault reset then works).
    pub fn clear_fault_cause(&mut self) {
        self.fault_active = false;
    }

    fn enter_fault(&mut self, code: u16, tx: &mut TxFrames) {
        self.power = PowerState::Fault;
        self.torque = 0.0;
        self.set(0x603F, 0, u32::from(code));
        self.set(0x1001, 0, 0x01);
        let e = Emcy {
            code,
            register: 0x01,
            vendor: [0; 5],
        };
        if let Some(f) = e.encode(self.node) {
            tx.push(f);
        }
    }

    fn voltage(&self) -> bool {
        !self.pitfalls.dc_bus_off
    }

    fn can_switch_on(&self) -> bool {
        !self.pitfalls.sto_low && !self.pitfalls.dc_bus_off
    }

    fn statusword(&self) -> u16 {
        self.power.statusword(self.voltage())
    }

    /// Handle one received frame.
    pub fn on_frame(&mut self, now_ns: u64, f: &Frame, tx: &mut TxFrames) {
        if f.is_extended() || f.is_remote_frame() || !self.booted {
            return;
        }
        let id = f.raw_id() as u16;
        if let Some((cmd, target)) = NmtCommand::parse(f) {
            if target == 0 || target == self.node {
                self.on_nmt(now_ns, cmd, tx);
            }
            return;
        }
        if id == 0x080 && f.dlc() <= 1 {
            self.on_sync(now_ns, tx);
            return;
        }
        if id == sdo::rx_cob(self.node) {
            if self.nmt != NmtState::Stopped && !self.pitfalls.sdo_silent {
                self.on_sdo(f, tx);
            }
            return;
        }
        let consumer = self.get(0x1016, 1);
        if consumer != 0 && u32::from(id) == 0x700 + ((consumer >> 16) & 0x7F) {
            self.consumer_last_ns = Some(now_ns);
            return;
        }
        let rcob = self.get(0x1400, 1);
        if rcob & 0x8000_0000 == 0
            && u32::from(id) == rcob & 0x7FF
            && self.nmt == NmtState::Operational
        {
            let map = self.mapping(0x1600);
            if f.dlc() < map.bytes() {
                if let Some(fr) = (Emcy {
                    code: 0x8210,
                    register: 0x11,
                    vendor: [0; 5],
                })
                .encode(self.node)
                {
                    tx.push(fr);
                }
                return;
            }
            let mut b = [0u8; 8];
            // The bytes the frame carries, not its DLC (they differ for a remote frame).
            let d = f.data();
            b[..d.len()].copy_from_slice(d);
            self.rpdo_buf = Some(b);
            self.rpdo_len = d.len();
            self.last_rpdo_ns = Some(now_ns);
            // Transmission type 254/255: asynchronous, applied at once.
            if self.get(0x1400, 2) > 240 {
                self.apply_rpdo(tx);
            }
        }
    }

    fn on_nmt(&mut self, now_ns: u64, cmd: NmtCommand, tx: &mut TxFrames) {
        match cmd {
            NmtCommand::Start => self.nmt = NmtState::Operational,
            NmtCommand::Stop => self.nmt = NmtState::Stopped,
            NmtCommand::EnterPreOperational => self.nmt = NmtState::PreOperational,
            NmtCommand::ResetCommunication => {
                self.reset_values(0x1000, 0x1FFF);
                self.apply_fixed_mapping();
                self.apply_kept_value();
                self.boot(now_ns, tx);
            }
            NmtCommand::ResetNode => {
                self.power = PowerState::NotReadyToSwitchOn;
                self.power_on(now_ns, tx);
            }
        }
    }

    fn mapping(&self, index: u16) -> Mapping {
        let n = self.get(index, 0).min(4) as u8;
        let mut m = Mapping::default();
        for i in 1..=n {
            let _ = m.push(MapEntry::from_raw(self.get(index, i)));
        }
        m
    }

    fn apply_rpdo(&mut self, tx: &mut TxFrames) {
        let Some(buf) = self.rpdo_buf else {
            return;
        };
        let map = self.mapping(0x1600);
        for e in map.entries() {
            if let Some(v) = map.read_u64(&buf[..self.rpdo_len], e.index) {
                if e.index == 0x6040 {
                    self.controlword(v as u16, tx);
                } else if e.index == 0x6060 {
                    // A mode change by PDO, as by SDO: the display follows.
                    self.set(0x6060, 0, v as u32 & 0xFF);
                    self.set(0x6061, 0, v as u32 & 0xFF);
                } else {
                    self.set(e.index, e.sub, v as u32);
                }
            }
        }
    }

    fn controlword(&mut self, c: u16, tx: &mut TxFrames) {
        let prev = self.last_cw;
        self.last_cw = c;
        self.set(0x6040, 0, u32::from(c));
        use PowerState as S;
        let reset_edge = c & cw::FAULT_RESET != 0 && prev & cw::FAULT_RESET == 0;
        let shutdown = c & 0x87 == 0x06;
        let switch_on = c & 0x8F == 0x07;
        let enable = c & 0x8F == 0x0F;
        let disable_voltage = c & 0x82 == 0x00;
        let quick_stop = c & 0x86 == 0x02;
        self.power = match self.power {
            S::Fault if reset_edge && !(self.fault_active && self.pitfalls.persistent_fault) => {
                self.fault_active = false;
                self.set(0x603F, 0, 0);
                self.set(0x1001, 0, 0);
                if let Some(f) = (Emcy {
                    code: 0,
                    register: 0,
                    vendor: [0; 5],
                })
                .encode(self.node)
                {
                    tx.push(f);
                }
                S::SwitchOnDisabled
            }
            S::Fault | S::FaultReactionActive => S::Fault,
            S::NotReadyToSwitchOn => S::SwitchOnDisabled,
            S::SwitchOnDisabled if shutdown => S::ReadyToSwitchOn,
            S::ReadyToSwitchOn if (switch_on || enable) && self.can_switch_on() => {
                if enable {
                    S::OperationEnabled
                } else {
                    S::SwitchedOn
                }
            }
            S::ReadyToSwitchOn | S::SwitchedOn if disable_voltage || quick_stop => {
                S::SwitchOnDisabled
            }
            S::SwitchedOn if shutdown => S::ReadyToSwitchOn,
            S::SwitchedOn if enable => S::OperationEnabled,
            S::OperationEnabled if switch_on => S::SwitchedOn,
            S::OperationEnabled if shutdown => S::ReadyToSwitchOn,
            S::OperationEnabled if disable_voltage => S::SwitchOnDisabled,
            S::OperationEnabled if quick_stop => S::QuickStopActive,
            S::QuickStopActive if disable_voltage => S::SwitchOnDisabled,
            S::QuickStopActive if enable => S::OperationEnabled,
            s => s,
        };
        if !self.can_switch_on() && matches!(self.power, S::SwitchedOn | S::OperationEnabled) {
            self.power = S::ReadyToSwitchOn;
        }
    }

    fn on_sync(&mut self, now_ns: u64, tx: &mut TxFrames) {
        if self.nmt != NmtState::Operational {
            return;
        }
        self.syncs += 1;
        self.sync_count = self.sync_count.wrapping_add(1);
        if self.get(0x1400, 2) <= 240 {
            self.apply_rpdo(tx);
        }
        self.step_plant(now_ns);
        for (comm, map) in [(0x1800u16, 0x1A00u16), (0x1801, 0x1A01)] {
            let cob = self.get(comm, 1);
            let ttype = self.get(comm, 2);
            if cob & 0x8000_0000 != 0 || ttype == 0 || ttype > 240 {
                continue;
            }
            if !self.sync_count.is_multiple_of(ttype) {
                continue;
            }
            let m = self.mapping(map);
            let mut buf = [0u8; 8];
            for e in m.entries() {
                let v = match e.index {
                    0x6041 => u32::from(self.statusword()),
                    _ => self.get(e.index, e.sub),
                };
                let sv = match find(e.index, e.sub).map(|i| OD[i].ty) {
                    Some(DataType::I8) => i64::from(v as u8 as i8),
                    Some(DataType::I16) => i64::from(v as u16 as i16),
                    Some(DataType::I32) => i64::from(v as i32),
                    _ => i64::from(v),
                };
                m.write(&mut buf, e.index, sv);
            }
            if let Some(f) = Frame::new_standard((cob & 0x7FF) as u16, &buf[..m.bytes()]) {
                tx.push(f);
            }
        }
    }

    fn step_plant(&mut self, now_ns: u64) {
        let dt = match self.last_step_ns {
            Some(t) => now_ns.saturating_sub(t) as f64 * 1e-9,
            None => 0.0,
        };
        self.last_step_ns = Some(now_ns);
        let rated = f64::from(self.get(0x6076, 0)) / 1000.0;
        let target = f64::from(self.get(0x6071, 0) as u16 as i16);
        let limit = f64::from(self.get(0x6072, 0) as u16);
        // Torque only in CST (0x6061 = 10): in any other mode this
        // simulated drive has no torque set-point.
        let cst = self.get(0x6061, 0) as u8 as i8 == 10;
        self.torque = if self.power == PowerState::OperationEnabled && cst {
            target.clamp(-limit, limit) * rated / 1000.0
        } else {
            0.0
        };
        if self.external {
            self.set_torque_actual(rated);
            return;
        }
        // Substeps of at most 100 µs keep the explicit integration stable.
        let n = (dt / 1e-4).ceil().max(1.0) as u32;
        let h = dt / f64::from(n);
        for _ in 0..n {
            let acc = (self.torque - self.friction * self.omega) / self.inertia;
            self.omega += acc * h;
            self.theta += self.omega * h;
        }
        let cpr = f64::from(self.counts_per_rev);
        let counts = (self.theta / std::f64::consts::TAU * cpr).round();
        self.set(
            0x6064,
            0,
            counts.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32 as u32,
        );
        // Velocity in rpm, as EPOS4 and many others report it.
        let rpm = (self.omega / std::f64::consts::TAU * 60.0).round();
        self.set(
            0x606C,
            0,
            rpm.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32 as u32,
        );
        self.set_torque_actual(rated);
    }

    fn set_torque_actual(&mut self, rated: f64) {
        let pm = if rated > 0.0 {
            (self.torque / rated * 1000.0).round()
        } else {
            0.0
        };
        self.set(0x6077, 0, pm.clamp(-32768.0, 32767.0) as i16 as u16 as u32);
    }

    /// Time passes: heartbeat producer, RPDO watchdog, heartbeat consumer.
    pub fn poll(&mut self, now_ns: u64, tx: &mut TxFrames) {
        if !self.booted {
            return;
        }
        let hb = u64::from(self.get(0x1017, 0)) * 1_000_000;
        if hb > 0 && now_ns.saturating_sub(self.last_hb_ns) >= hb {
            self.last_hb_ns = now_ns;
            if let Some(f) = nmt::heartbeat(self.node, self.nmt) {
                tx.push(f);
            }
        }
        if self.nmt != NmtState::Operational {
            return;
        }
        let timer = u64::from(self.get(0x1400, 5)) * 1_000_000;
        if let (true, Some(last)) = (timer > 0, self.last_rpdo_ns) {
            if now_ns.saturating_sub(last) > timer && self.power != PowerState::Fault {
                self.rpdo_timeouts += 1;
                self.last_rpdo_ns = None;
                self.connection_lost(0x8250, tx);
            }
        }
        let consumer = self.get(0x1016, 1);
        let ct = u64::from(consumer & 0xFFFF) * 1_000_000;
        if let (true, Some(last)) = (ct > 0, self.consumer_last_ns) {
            if now_ns.saturating_sub(last) > ct {
                self.consumer_last_ns = None;
                self.connection_lost(0x8130, tx);
            }
        }
        if self.power != PowerState::OperationEnabled {
            self.torque = 0.0;
        }
    }

    /// The master is lost (RPDO timeout 0x8250, heartbeat 0x8130): the
    /// reaction 0x6007 says (CiA 402). 0 = no action: the drive keeps its
    /// last target torque; 1 (and manufacturer-specific values) fault;
    /// 2 disable voltage; 3 quick stop, which ends as 0x605A says: 0..=4 in
    /// Switch On Disabled (the ramp is instantaneous here), 5..=8 (and any
    /// other value) in Quick Stop Active with the power stage on. 0x603F
    /// records the code and an EMCY goes out in every case.
    fn connection_lost(&mut self, code: u16, tx: &mut TxFrames) {
        let option = self.get(0x6007, 0) as u16 as i16;
        if option != 0 {
            self.rpdo_buf = None;
            self.set(0x6071, 0, 0);
        }
        match option {
            0 => {}
            2 => self.power = PowerState::SwitchOnDisabled,
            3 => {
                let q = self.get(0x605A, 0) as u16 as i16;
                self.power = if (0..=4).contains(&q) {
                    PowerState::SwitchOnDisabled
                } else {
                    PowerState::QuickStopActive
                };
            }
            _ => return self.enter_fault(code, tx),
        }
        if option != 0 {
            self.torque = 0.0;
        }
        self.set(0x603F, 0, u32::from(code));
        if let Some(f) = (Emcy {
            code,
            register: 0x11,
            vendor: [0; 5],
        })
        .encode(self.node)
        {
            tx.push(f);
        }
    }

    fn respond(&self, f: SdoFrame, tx: &mut TxFrames) {
        if let Some(fr) = f.to_frame(sdo::tx_cob(self.node)) {
            tx.push(fr);
        }
    }

    fn on_sdo(&mut self, f: &Frame, tx: &mut TxFrames) {
        let Ok(req) = SdoFrame::parse(f, Side::Client) else {
            let d = f.data8();
            self.respond(
                SdoFrame::Abort {
                    index: u16::from_le_bytes([d[1], d[2]]),
                    sub: d[3],
                    code: AbortCode::COMMAND,
                },
                tx,
            );
            return;
        };
        let abort = |index, sub, code| SdoFrame::Abort { index, sub, code };
        let resp = match req {
            SdoFrame::UploadRequest { index, sub } => self.upload(index, sub),
            SdoFrame::UploadSegmentRequest { toggle } => match self.seg {
                Some((off, t)) if t == toggle => {
                    let name = DEVICE_NAME.as_bytes();
                    let n = (name.len() - off).min(7);
                    let mut data = [0u8; 7];
                    data[..n].copy_from_slice(&name[off..off + n]);
                    let last = off + n == name.len();
                    self.seg = (!last).then_some((off + n, !t));
                    SdoFrame::UploadSegment {
                        toggle,
                        data,
                        len: n as u8,
                        last,
                    }
                }
                Some(_) => {
                    self.seg = None;
                    abort(0x1008, 0, AbortCode::TOGGLE)
                }
                None => abort(0, 0, AbortCode::COMMAND),
            },
            SdoFrame::DownloadExpedited {
                index,
                sub,
                data,
                len,
            } => match self.download(index, sub, u32::from_le_bytes(data), usize::from(len), tx) {
                Ok(()) => SdoFrame::DownloadResponse { index, sub },
                Err(code) => abort(index, sub, code),
            },
            SdoFrame::Abort { .. } => {
                self.seg = None;
                return;
            }
            _ => abort(0, 0, AbortCode::COMMAND),
        };
        self.respond(resp, tx);
    }

    fn upload(&mut self, index: u16, sub: u8) -> SdoFrame {
        let refused = (index == 0x1017 && self.pitfalls.refuse_heartbeat_producer)
            || (index == 0x1016 && self.pitfalls.refuse_consumer_heartbeat);
        if refused {
            return SdoFrame::Abort {
                index,
                sub,
                code: AbortCode::NO_OBJECT,
            };
        }
        if index == 0x1400 && sub == 5 && self.pitfalls.refuse_rpdo_timer {
            return SdoFrame::Abort {
                index,
                sub,
                code: AbortCode::NO_SUBINDEX,
            };
        }
        let Some(i) = find(index, sub) else {
            let code = if OD.iter().any(|e| e.index == index) {
                AbortCode::NO_SUBINDEX
            } else {
                AbortCode::NO_OBJECT
            };
            return SdoFrame::Abort { index, sub, code };
        };
        let e = OD[i];
        if e.ty == DataType::Str {
            self.seg = Some((0, false));
            return SdoFrame::UploadSegmentedInit {
                index,
                sub,
                size: DEVICE_NAME.len() as u32,
            };
        }
        let v = if index == 0x6041 {
            u32::from(self.statusword())
        } else {
            self.values[i]
        };
        SdoFrame::UploadExpedited {
            index,
            sub,
            data: v.to_le_bytes(),
            len: e.ty.size() as u8,
        }
    }

    fn download(
        &mut self,
        index: u16,
        sub: u8,
        v: u32,
        len: usize,
        tx: &mut TxFrames,
    ) -> Result<(), AbortCode> {
        let p = self.pitfalls;
        if (index == 0x1017 && p.refuse_heartbeat_producer)
            || (index == 0x1016 && p.refuse_consumer_heartbeat)
        {
            return Err(AbortCode::NO_OBJECT);
        }
        if index == 0x1400 && sub == 5 && p.refuse_rpdo_timer {
            return Err(AbortCode::NO_SUBINDEX);
        }
        if (index == 0x6007 && p.abort_option_read_only)
            || (index == 0x6072 && p.max_torque_read_only)
        {
            return Err(AbortCode::READ_ONLY);
        }
        let Some(i) = find(index, sub) else {
            return Err(if OD.iter().any(|e| e.index == index) {
                AbortCode::NO_SUBINDEX
            } else {
                AbortCode::NO_OBJECT
            });
        };
        let e = OD[i];
        if e.access != Access::Rw {
            return Err(AbortCode::READ_ONLY);
        }
        if len != e.ty.size() {
            return Err(AbortCode::LENGTH);
        }
        // Acknowledged, not applied.
        if p.keep_value.is_some_and(|k| (k.0, k.1) == (index, sub)) {
            return Ok(());
        }
        let is_map = matches!(index, 0x1600 | 0x1A00 | 0x1A01);
        if is_map {
            if p.fixed_mapping.is_some() {
                return Err(AbortCode::READ_ONLY);
            }
            let comm = match index {
                0x1600 => 0x1400,
                0x1A00 => 0x1800,
                _ => 0x1801,
            };
            // CiA 301: a mapping changes only while its PDO is invalid.
            if self.get(comm, 1) & 0x8000_0000 == 0 {
                return Err(AbortCode::DEVICE_STATE);
            }
            if sub == 0 {
                if v > 4 {
                    return Err(AbortCode::TOO_HIGH);
                }
                let mut bits = 0u32;
                for s in 1..=v as u8 {
                    bits += self.get(index, s) & 0xFF;
                }
                if bits > 64 {
                    return Err(AbortCode::PDO_LENGTH);
                }
            } else {
                if self.get(index, 0) != 0 {
                    return Err(AbortCode::DEVICE_STATE);
                }
                let m = MapEntry::from_raw(v);
                let Some(j) = find(m.index, m.sub) else {
                    return Err(AbortCode::NO_OBJECT);
                };
                if !OD[j].mappable || usize::from(m.bits) != OD[j].ty.size() * 8 {
                    return Err(AbortCode::NOT_MAPPABLE);
                }
                // The RPDO maps writable objects, TPDOs readable ones.
                if index == 0x1600 && OD[j].access != Access::Rw {
                    return Err(AbortCode::NOT_MAPPABLE);
                }
            }
        }
        match index {
            0x6060 => {
                let mode = v as u8 as i8;
                if (mode != 10 && mode != 0) || (mode == 10 && p.no_cst) {
                    return Err(AbortCode::INVALID_VALUE);
                }
                self.set(0x6061, 0, u32::from(mode as u8));
            }
            0x6040 => {
                self.values[i] = v;
                self.controlword(v as u16, tx);
                return Ok(());
            }
            _ => {}
        }
        self.values[i] = v;
        Ok(())
    }
}

/// The EDS (CiA 306) of the simulated drive, generated from [`OD`].
pub fn eds() -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = write!(
        s,
        "[FileInfo]\nFileName=proxgrip-sim-402.eds\nFileVersion=1\nFileRevision=0\n\
         EDSVersion=4.0\nDescription=Simulated CiA 402 drive of proxgrip (src/drive/cia402/sim.rs); generated, do not edit\n\
         CreatedBy=proxgrip\n\n\
         [DeviceInfo]\nVendorName=proxgrip\nVendorNumber=0\nProductName={DEVICE_NAME}\nProductNumber=0\n\
         RevisionNumber=0\nOrderCode=\nBaudRate_10=0\nBaudRate_20=0\nBaudRate_50=0\nBaudRate_125=1\n\
         BaudRate_250=1\nBaudRate_500=1\nBaudRate_800=0\nBaudRate_1000=1\nSimpleBootUpMaster=0\n\
         SimpleBootUpSlave=1\nGranularity=8\nDynamicChannelsSupported=0\nGroupMessaging=0\n\
         NrOfRXPDO=1\nNrOfTXPDO=2\nLSS_Supported=0\n\n\
         [DummyUsage]\nDummy0001=0\nDummy0002=0\nDummy0003=0\nDummy0004=0\nDummy0005=0\nDummy0006=0\nDummy0007=0\n\n"
    );
    let mut indices: Vec<u16> = OD.iter().map(|e| e.index).collect();
    indices.dedup();
    let (mandatory, rest): (Vec<u16>, Vec<u16>) = indices
        .iter()
        .partition(|i| matches!(**i, 0x1000 | 0x1001 | 0x1018));
    let (optional, manufacturer): (Vec<u16>, Vec<u16>) =
        rest.iter().partition(|i| **i < 0x2000 || **i >= 0x6000);
    for (name, list) in [
        ("MandatoryObjects", &mandatory),
        ("OptionalObjects", &optional),
        ("ManufacturerObjects", &manufacturer),
    ] {
        let _ = writeln!(s, "[{name}]\nSupportedObjects={}", list.len());
        for (k, i) in list.iter().enumerate() {
            let _ = writeln!(s, "{}=0x{i:04X}", k + 1);
        }
        s.push('\n');
    }
    for idx in &indices {
        let subs: Vec<&OdEntry> = OD.iter().filter(|e| e.index == *idx).collect();
        let is_var = subs.len() == 1 && subs[0].sub == 0;
        let name = object_title(*idx, subs[0].name);
        if is_var {
            let _ = writeln!(s, "[{idx:04X}]\nParameterName={name}\nObjectType=0x7");
            var_body(&mut s, subs[0]);
            s.push('\n');
        } else {
            let ot = if matches!(*idx, 0x1016) { 0x8 } else { 0x9 };
            let _ = writeln!(
                s,
                "[{idx:04X}]\nParameterName={name}\nObjectType=0x{ot:X}\nSubNumber={}\n",
                subs.len()
            );
            for e in subs {
                let _ = writeln!(
                    s,
                    "[{idx:04X}sub{:X}]\nParameterName={}\nObjectType=0x7",
                    e.sub, e.name
                );
                var_body(&mut s, e);
                s.push('\n');
            }
        }
    }
    s
}

fn object_title(idx: u16, first: &'static str) -> &'static str {
    match idx {
        0x1016 => "Consumer heartbeat time",
        0x1018 => "Identity object",
        0x1400 => "RPDO1 communication parameter",
        0x1600 => "RPDO1 mapping parameter",
        0x1800 => "TPDO1 communication parameter",
        0x1801 => "TPDO2 communication parameter",
        0x1A00 => "TPDO1 mapping parameter",
        0x1A01 => "TPDO2 mapping parameter",
        _ => first,
    }
}

fn var_body(s: &mut String, e: &OdEntry) {
    use std::fmt::Write as _;
    let access = match e.access {
        Access::Ro => "ro",
        Access::Rw => "rw",
        Access::Const => "const",
    };
    let default = if e.ty == DataType::Str {
        DEVICE_NAME.to_string()
    } else if e.node_relative {
        format!("$NODEID+0x{:X}", e.default)
    } else {
        format!("0x{:X}", e.default)
    };
    let _ = writeln!(
        s,
        "DataType=0x{:04X}\nAccessType={access}\nDefaultValue={default}\nPDOMapping={}",
        e.ty as u16,
        u8::from(e.mappable)
    );
}
