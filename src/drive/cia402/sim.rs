//! A simulated CiA 402 drive as a sans-IO node: frames and time in, frames
//! out. It has an object dictionary of the objects the master uses (the
//! same table writes `docs/canopen/proxgrip-sim-402.eds`), an SDO server
//! (expedited, segmented upload of 0x1008), PDO mappings as the master
//! configures them, NMT, a heartbeat producer and consumer, EMCY on
//! injected faults, its own RPDO-timeout watchdog (0x1400:05), the CiA 402
//! power state machine in CST and a rotor behind it. [`SimPitfalls`]
//! reproduces what real drives do to masters: a fixed PDO mapping, refused
//! optional objects, STO low / DC bus off, a silent SDO server.

mod od;
mod sdo_server;

pub use od::{eds, Access, DataType, OdEntry, DEVICE_NAME, OD};

use super::emcy::Emcy;
use super::nmt::{self, NmtCommand, NmtState};
use super::pdo::{MapEntry, Mapping};
use super::power::{cw, PowerState};
use super::sdo;
use crate::can::Frame;
use crate::drive::TxFrames;
use embedded_can::Frame as _;
use od::find;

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
}
