//! `[drive]`: which protocol the finger drives speak, and its settings.
//!
//! ```toml
//! [drive]
//! protocol = "cia402"        # "proxgrip" (default) | "cia402" | "mit"
//! [drive.transmission]       # cia402 and mit: force ↔ torque, position ↔ counts
//! pinion_radius_m = 0.01
//! # ...
//! [drive.cia402]             # cia402 only
//! node_ids = [5, 6]          # finger j = 0 (right), j = 1 (left)
//! # ...
//! ```
//!
//! `proxgrip` is today's `MotorCommand`/`MotorFeedback` frames and needs no
//! further section. The other protocols need `[drive.transmission]` and
//! their own section; a section for a protocol not selected is refused (a
//! file that says `cia402` settings but runs `proxgrip` frames is a mistake
//! to point out, not to ignore). [`DriveConfig::validate`] checks the
//! sections and their fit with the rest of the configuration
//! ([`DriveContext`]); `crate::config` attaches the file position.

use super::cia402::{Cia402Config, Cia402ConfigError};
use super::mit::{MitConfig, MitConfigError};
use super::transmission::{
    torque_to_permille, DriveTransmission, TransmissionConfig, TransmissionError,
};
use crate::config::check::Violation;
use serde::{Deserialize, Serialize};

/// The wire protocol of the finger drives.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DriveProtocol {
    /// proxgrip's own `MotorCommand`/`MotorFeedback` frames (`docs/can-protocol.md`).
    #[default]
    Proxgrip,
    /// CANopen CiA 402 in cyclic synchronous torque mode (`docs/drives.md`).
    Cia402,
    /// MIT-mode actuators in torque mode (`docs/drives.md`).
    Mit,
}

impl DriveProtocol {
    /// The name as written in the file.
    pub fn name(self) -> &'static str {
        match self {
            DriveProtocol::Proxgrip => "proxgrip",
            DriveProtocol::Cia402 => "cia402",
            DriveProtocol::Mit => "mit",
        }
    }
}

/// The `[drive]` section.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DriveConfig {
    /// `"proxgrip"` (default), `"cia402"` or `"mit"`.
    pub protocol: DriveProtocol,
    /// `[drive.transmission]` (cia402, mit).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub transmission: Option<TransmissionConfig>,
    /// `[drive.cia402]` (cia402).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cia402: Option<Cia402Config>,
    /// `[drive.mit]` (mit).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mit: Option<MitConfig>,
}

/// The sections the drive backends are built from: `[drive]`, `[can]`
/// (IDs, watchdog) and the limits `control.force_limit` [N] and
/// `safety.drive_enable_timeout_ms`. [`crate::config::Config`] converts
/// into it.
#[derive(Debug, Clone, Copy)]
pub struct DriveSections<'a> {
    /// `[drive]`.
    pub drive: &'a DriveConfig,
    /// `[can]`.
    pub can: &'a crate::can::CanConfig,
    /// `control.force_limit` [N].
    pub force_limit: f64,
    /// `safety.drive_enable_timeout_ms` [ms].
    pub enable_timeout_ms: f64,
}

/// What `[drive]` is checked against from the rest of the configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveContext {
    /// `control.period` [s].
    pub period_s: f64,
    /// `control.force_limit` [N]: the largest force the core commands.
    pub force_limit: f64,
    /// `[cycle] mode = "sync"`.
    pub cycle_sync: bool,
    /// `cycle.sync_cob_id`.
    pub sync_cob_id: u16,
    /// `can.base_id` and the span of proxgrip's IDs above it.
    pub base_id: u16,
    /// Number of proxgrip IDs from `base_id` (`can::spec::ID_SPAN`).
    pub id_span: u16,
    /// `safety.safe_state = "hold_open"` (a drive-side hold: proxgrip only).
    pub hold_open: bool,
    /// `gripper.travel_min` [m] per finger (MIT: must fit ±p_max).
    pub travel_min: [f64; 2],
    /// `gripper.travel_max` [m] per finger.
    pub travel_max: [f64; 2],
    /// The largest K_i a grasp can use [N/m]: max(2 `safety.f_d_max` /
    /// `safety.min_object_width`, `k_i_floor`) (eq. 12; MIT
    /// `impedance_on_drive`: must fit kp_max through the transmission).
    pub k_i_max: f64,
    /// D_i at that K_i [N·s/m] (eq. 11; must fit kd_max).
    pub d_i_max: f64,
    /// `control.deformation.k_i_floor` [N/m] (MIT `impedance_on_drive`:
    /// one K_p step through the transmission must be a small part of it,
    /// [`MIT_KP_STEP_OF_FLOOR`]).
    pub k_i_floor: f64,
}

/// MIT `impedance_on_drive`: the largest K_i step at the fingertip one K_p
/// step (kp_max/4095) may be, as a fraction of `k_i_floor`. Above it the
/// spring of a grasp near the floor is mostly the 12-bit rounding of K_p
/// (t_ff makes the force at the sample u whatever K_p is; between samples
/// the slope is K_p's).
pub const MIT_KP_STEP_OF_FLOOR: f64 = 0.05;

/// A `[drive]` value that is not allowed (`drive.*`).
pub type DriveConfigError = Violation;

/// `key` below `drive.` = `value` is not `allowed`.
fn err(key: impl AsRef<str>, value: impl ToString, allowed: &'static str) -> DriveConfigError {
    Violation::new(
        format!("drive.{}", key.as_ref()),
        value.to_string(),
        allowed,
    )
}

fn from_transmission(e: TransmissionError, t: &DriveTransmission) -> DriveConfigError {
    let key = |k: &str| format!("transmission.{k}");
    match e {
        TransmissionError::Mechanism => err(
            key("pinion_radius_m"),
            format!(
                "{:?} / screw_lead_m {:?}",
                t.pinion_radius_m, t.screw_lead_m
            ),
            "exactly one of pinion_radius_m and screw_lead_m",
        ),
        TransmissionError::NotPositive { key: k, value } => {
            err(key(k), value, "a finite number > 0")
        }
        TransmissionError::Efficiency(v) => err(key("efficiency"), v, "in (0, 1]"),
        TransmissionError::Direction(v) => err(key("direction"), v, "1 or -1"),
        TransmissionError::OpenPosition(v) => err(key("open_position_m"), v, "a finite number"),
        TransmissionError::Counts => err(key("counts_per_rev"), 0, "> 0"),
    }
}

fn from_cia402(e: Cia402ConfigError, c: &Cia402Config) -> DriveConfigError {
    let key = |k: &str| format!("cia402.{k}");
    match e {
        Cia402ConfigError::NodeId { key: k, value } => {
            // Point at the element when it is one of the pair.
            let k = match (k, c.node_ids.iter().rposition(|&n| n == value)) {
                ("node_ids", Some(i)) => format!("node_ids[{i}]"),
                (k, _) => k.to_string(),
            };
            err(
                key(&k),
                value,
                "1..=127, the two drives distinct and neither the master_node_id",
            )
        }
        Cia402ConfigError::Zero(k) => err(key(k), 0, "> 0"),
        Cia402ConfigError::HeartbeatTimeout { timeout, .. } => err(
            key("heartbeat_timeout_ms"),
            timeout,
            "greater than heartbeat_ms",
        ),
        Cia402ConfigError::RatedRange { min, .. } => err(
            key("rated_torque_min_nm"),
            min,
            "0 < rated_torque_min_nm <= rated_torque_max_nm, both finite",
        ),
        Cia402ConfigError::MaxTorque(v) => err(key("max_torque_permille"), v, "1..=32767"),
        Cia402ConfigError::RpdoTimeout { rpdo, .. } => err(
            key("rpdo_timeout_ms"),
            rpdo,
            "longer than one cycle (cycle_us)",
        ),
        Cia402ConfigError::RpdoTimeoutMax(rpdo) => err(
            key("rpdo_timeout_ms"),
            rpdo,
            "at most 1000 ms: the drive keeps its last torque that long after \
             proxgripd dies (the bound of can.command_watchdog_ms)",
        ),
    }
}

/// What a MIT actuator must be able to carry beyond the torque: every
/// position of the travel range within ±p_max (a reply saturates there and
/// p_des would be refused), and with `impedance_on_drive` the largest K_i
/// and D_i a grasp can use within kp_max and kd_max through the
/// transmission (refused here rather than clamped or refused mid-grasp).
fn validate_mit_reach(
    m: &MitConfig,
    r: &super::mit::MitRanges,
    tc: &TransmissionConfig,
    ctx: &DriveContext,
) -> Result<(), DriveConfigError> {
    for (j, t) in tc.fingers().iter().enumerate() {
        for x in [ctx.travel_min[j], ctx.travel_max[j]] {
            let theta = t.position_to_angle(x);
            if !(theta.is_finite() && theta.abs() <= r.p_max) {
                return Err(err(
                    "mit.p_max",
                    r.p_max,
                    "at least every position of gripper.travel_min ..= travel_max through \
                     the transmission (|θ| from the open position, both fingers)",
                ));
            }
        }
    }
    if m.impedance_on_drive && m.actuator_can_timeout_ms == 0 {
        return Err(err(
            "mit.actuator_can_timeout_ms",
            m.actuator_can_timeout_ms,
            "> 0 with impedance_on_drive: the actuator firmware's own CAN timeout, \
             which stops it when commands stop (after a kill -9 the last spring would \
             otherwise stay on forever); set it in the firmware, then declare it here",
        ));
    }
    if m.impedance_on_drive {
        let t = tc.finger(0);
        let shaft = t.lever() * t.lever() / t.efficiency;
        let (kp, kd) = (ctx.k_i_max * shaft, ctx.d_i_max * shaft);
        if !(kp.is_finite() && kp <= r.kp_max) {
            return Err(err(
                "mit.kp_max",
                r.kp_max,
                "at least the largest K_i through the transmission (K_i k²/η, K_i = \
                 2 safety.f_d_max / safety.min_object_width) with impedance_on_drive",
            ));
        }
        if !(kd.is_finite() && kd <= r.kd_max) {
            return Err(err(
                "mit.kd_max",
                r.kd_max,
                "at least D_i = 2ζ√(m K_i) of the largest K_i through the transmission \
                 (D_i k²/η) with impedance_on_drive",
            ));
        }
        // The K_p grid against the floor (after the ranges, so a kp_max
        // too small to carry K_i is named as such).
        for t in tc.fingers() {
            let shaft = t.lever() * t.lever() / t.efficiency;
            let step = r.kp_max / 4095.0 / shaft;
            if !(step.is_finite() && step <= MIT_KP_STEP_OF_FLOOR * ctx.k_i_floor) {
                return Err(err(
                    "mit.impedance_on_drive",
                    format!(
                        "true (one K_p step kp_max/4095 = {step:.4} N/m at the fingertip, \
                         control.deformation.k_i_floor = {})",
                        ctx.k_i_floor
                    ),
                    "false, or one K_p step (mit.kp_max/4095 through the transmission, \
                     η/k² [N/m]) at most 5 % of control.deformation.k_i_floor: a smaller \
                     kp_max (if the actuator firmware's is), a longer lever, or a higher floor",
                ));
            }
        }
    }
    Ok(())
}

fn from_mit(e: MitConfigError, m: &MitConfig) -> DriveConfigError {
    let key = |k: &str| format!("mit.{k}");
    match e {
        MitConfigError::Model => err(
            key("model"),
            format!("{:?}", m.model),
            "either a preset (\"ak80-9\", \"ak60-6\") or all of p_max, v_max, t_max, kp_max, kd_max",
        ),
        MitConfigError::Range { key: k, value } => err(key(k), value, "a finite number > 0"),
        MitConfigError::Id { key: k, value } => err(
            key(k),
            format!("{value:#x}"),
            "an 11-bit ID; actuator IDs 1..=255, distinct, not the reply_id",
        ),
        MitConfigError::Timeout => err(key("feedback_timeout_ms"), 0, "> 0"),
        MitConfigError::ActuatorTimeout(v) => err(
            key("actuator_can_timeout_ms"),
            v,
            "0 (not declared) to 1000 ms: the actuator keeps its last command \
             that long after proxgripd dies (the bound of can.command_watchdog_ms)",
        ),
    }
}

impl DriveConfig {
    /// Checks the section and its fit with the rest of the configuration;
    /// the first violation, with its key.
    pub fn validate(&self, ctx: &DriveContext) -> Result<(), DriveConfigError> {
        let needs = |section: &'static str| {
            err(
                section,
                "missing",
                "given: the protocol needs this section (docs/drives.md)",
            )
        };
        let unused = |section: &'static str| {
            err(
                section,
                "given",
                "absent: it belongs to another drive.protocol",
            )
        };
        if self.protocol != DriveProtocol::Cia402 && self.cia402.is_some() {
            return Err(unused("cia402"));
        }
        if self.protocol != DriveProtocol::Mit && self.mit.is_some() {
            return Err(unused("mit"));
        }
        if self.protocol == DriveProtocol::Proxgrip {
            if self.transmission.is_some() {
                return Err(unused("transmission"));
            }
            return Ok(());
        }
        if ctx.hold_open {
            return Err(err(
                "protocol",
                format!("\"{}\"", self.protocol.name()),
                "\"proxgrip\" with safety.safe_state = \"hold_open\" (a hold in the \
                 drive's firmware); use safe_state = \"disabled\" with cia402 or mit",
            ));
        }
        let tc = self.transmission.ok_or_else(|| needs("transmission"))?;
        for t in tc.fingers() {
            t.validate().map_err(|e| from_transmission(e, &t))?;
        }
        // Lever, gear and efficiency are the same for both fingers; only the
        // signs differ, which the torque checks below take as |τ|.
        let t = tc.finger(0);
        match self.protocol {
            DriveProtocol::Proxgrip => Ok(()),
            DriveProtocol::Cia402 => {
                let c = self.cia402.ok_or_else(|| needs("cia402"))?;
                c.validate().map_err(|e| from_cia402(e, &c))?;
                self.validate_cia402(&c, &t, ctx)
            }
            DriveProtocol::Mit => {
                let m = self.mit.ok_or_else(|| needs("mit"))?;
                m.validate().map_err(|e| from_mit(e, &m))?;
                let ranges = m.ranges().map_err(|e| from_mit(e, &m))?;
                if ctx.cycle_sync {
                    return Err(err(
                        "protocol",
                        "\"mit\"",
                        "used with [cycle] mode = \"free\": MIT actuators answer each \
                         command, not a SYNC",
                    ));
                }
                let own = (ctx.base_id..ctx.base_id + ctx.id_span).find(|id| {
                    m.node_ids.iter().any(|&n| u16::from(n) == *id) || *id == m.reply_id
                });
                if let Some(id) = own {
                    return Err(err(
                        "mit.node_ids",
                        format!("{id:#x}"),
                        "outside can.base_id ..= can.base_id + 0xF (the sensor boards' IDs)",
                    ));
                }
                let tau = t.force_to_torque(ctx.force_limit).abs();
                if !tau.is_finite() || tau > ranges.t_max {
                    return Err(err(
                        "mit.t_max",
                        ranges.t_max,
                        "at least the torque for control.force_limit through the transmission",
                    ));
                }
                validate_mit_reach(&m, &ranges, &tc, ctx)
            }
        }
    }

    /// COB-IDs the daemon must receive for its drives (a SocketCAN filter
    /// adds them to proxgrip's own IDs): CiA 402 EMCY, TPDO1, TPDO2, SDO
    /// answers and heartbeats of both nodes; the MIT reply ID.
    pub fn master_rx_ids(&self) -> Vec<u16> {
        match (self.protocol, self.cia402, self.mit) {
            (DriveProtocol::Cia402, Some(c), _) => c
                .node_ids
                .iter()
                .flat_map(|&n| [0x080, 0x180, 0x280, 0x580, 0x700].map(|b| b + u16::from(n)))
                .collect(),
            (DriveProtocol::Mit, _, Some(m)) => vec![m.reply_id],
            _ => Vec::new(),
        }
    }

    /// COB-IDs the simulated drives must receive: NMT, SYNC, RPDO1 and SDO
    /// requests of both nodes and the master's heartbeat (CiA 402); the
    /// actuators' command IDs (MIT).
    pub fn drive_rx_ids(&self, sync_cob_id: u16) -> Vec<u16> {
        match (self.protocol, self.cia402, self.mit) {
            (DriveProtocol::Cia402, Some(c), _) => {
                let mut ids = vec![0x000, sync_cob_id, 0x700 + u16::from(c.master_node_id)];
                for n in c.node_ids {
                    ids.extend([0x200, 0x600].map(|b| b + u16::from(n)));
                }
                ids
            }
            (DriveProtocol::Mit, _, Some(m)) => m.node_ids.iter().map(|&n| u16::from(n)).collect(),
            _ => Vec::new(),
        }
    }

    fn validate_cia402(
        &self,
        c: &Cia402Config,
        t: &DriveTransmission,
        ctx: &DriveContext,
    ) -> Result<(), DriveConfigError> {
        if !ctx.cycle_sync {
            return Err(err(
                "protocol",
                "\"cia402\"",
                "used with [cycle] mode = \"sync\": a CST drive applies its torque and \
                 answers at the SYNC the daemon produces",
            ));
        }
        if ctx.sync_cob_id != 0x080 {
            return Err(err(
                "protocol",
                "\"cia402\"",
                "used with cycle.sync_cob_id = 0x80 (the CiA 301 default the drives listen to)",
            ));
        }
        let period_us = (ctx.period_s * 1e6).round();
        if f64::from(c.cycle_us) != period_us {
            return Err(err(
                "cia402.cycle_us",
                c.cycle_us,
                "equal to control.period in µs (the SYNC period)",
            ));
        }
        // Every COB-ID of both drives (NMT 0x000 and SYNC are the master's).
        for (i, &n) in c.node_ids.iter().enumerate() {
            let n = u16::from(n);
            for cob in [0x080, 0x180, 0x200, 0x280, 0x580, 0x600, 0x700].map(|b| b + n) {
                if (ctx.base_id..ctx.base_id + ctx.id_span).contains(&cob) {
                    return Err(err(
                        format!("cia402.node_ids[{i}]"),
                        n,
                        "a node whose COB-IDs (0x80/0x180/0x200/0x280/0x580/0x600/0x700 + \
                         node) lie outside can.base_id ..= can.base_id + 0xF",
                    ));
                }
            }
        }
        // The force limit must be expressible at the lowest plausible rated
        // torque, or a legal command would fault as unencodable.
        let tau = t.force_to_torque(ctx.force_limit);
        if torque_to_permille(tau, c.rated_torque_min_nm, c.max_torque_permille).is_err() {
            return Err(err(
                "cia402.max_torque_permille",
                c.max_torque_permille,
                "at least the torque for control.force_limit in ‰ of rated_torque_min_nm",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ctx() -> DriveContext {
        DriveContext {
            period_s: 0.001,
            force_limit: 50.0,
            cycle_sync: true,
            sync_cob_id: 0x080,
            base_id: 0x100,
            id_span: 16,
            hold_open: false,
            travel_min: [-0.05, -0.13],
            travel_max: [0.13, 0.05],
            k_i_max: 8000.0,
            d_i_max: 126.5,
            k_i_floor: 1.0,
        }
    }

    const CIA: &str = "protocol = \"cia402\"\n\
        [transmission]\npinion_radius_m = 0.01\ngear_ratio = 1.0\nefficiency = 0.8\n\
        direction = 1\nopen_position_m = 0.0\ncounts_per_rev = 4096\nvelocity_unit = \"rpm\"\n\
        [cia402]\nnode_ids = [5, 6]\nmaster_node_id = 126\ncycle_us = 1000\n\
        sdo_timeout_ms = 50\nboot_timeout_ms = 2000\nheartbeat_ms = 10\n\
        heartbeat_timeout_ms = 35\nfeedback_timeout_ms = 10\nrpdo_timeout_ms = 20\n\
        transition_timeout_ms = 50\nrated_torque_min_nm = 0.05\nrated_torque_max_nm = 2.0\n\
        max_torque_permille = 32000\nretry_ms = 1000\n";

    #[test]
    fn default_is_proxgrip_and_needs_nothing() {
        let d = DriveConfig::default();
        assert_eq!(d.protocol, DriveProtocol::Proxgrip);
        d.validate(&ctx()).unwrap();
        let d: DriveConfig = toml::from_str("protocol = \"proxgrip\"").unwrap();
        d.validate(&ctx()).unwrap();
        assert!(toml::from_str::<DriveConfig>("protocol = \"canopen\"").is_err());
        assert!(toml::from_str::<DriveConfig>("protocl = \"cia402\"").is_err());
    }

    #[test]
    fn cia402_is_checked_against_the_cycle_ids_and_force_limit() {
        let d: DriveConfig = toml::from_str(CIA).unwrap();
        d.validate(&ctx()).unwrap();
        let mut rx = d.master_rx_ids();
        rx.sort_unstable();
        assert_eq!(
            rx,
            [0x085, 0x086, 0x185, 0x186, 0x285, 0x286, 0x585, 0x586, 0x705, 0x706]
        );
        let mut rx = d.drive_rx_ids(0x080);
        rx.sort_unstable();
        assert_eq!(rx, [0x000, 0x080, 0x205, 0x206, 0x605, 0x606, 0x77E]);
        assert!(DriveConfig::default().master_rx_ids().is_empty());
        // The key below `drive.`.
        let key =
            |d: DriveConfig, c: DriveContext| d.validate(&c).unwrap_err().key[6..].to_string();
        assert_eq!(
            key(
                d,
                DriveContext {
                    cycle_sync: false,
                    ..ctx()
                }
            ),
            "protocol"
        );
        assert_eq!(
            key(
                d,
                DriveContext {
                    hold_open: true,
                    ..ctx()
                }
            ),
            "protocol"
        );
        assert_eq!(
            key(
                d,
                DriveContext {
                    period_s: 0.002,
                    ..ctx()
                }
            ),
            "cia402.cycle_us"
        );
        // Node 0x05: TPDO1 0x185 collides with base 0x180.
        assert_eq!(
            key(
                d,
                DriveContext {
                    base_id: 0x180,
                    ..ctx()
                }
            ),
            "cia402.node_ids[0]"
        );
        assert_eq!(
            key(
                d,
                DriveContext {
                    force_limit: 1e4,
                    ..ctx()
                }
            ),
            "cia402.max_torque_permille"
        );
        let mut bad = d;
        bad.cia402.as_mut().unwrap().node_ids = [5, 5];
        assert_eq!(key(bad, ctx()), "cia402.node_ids[1]");
        let mut bad = d;
        bad.transmission.as_mut().unwrap().efficiency = 1.5;
        assert_eq!(key(bad, ctx()), "transmission.efficiency");
        let mut bad = d;
        bad.cia402 = None;
        assert_eq!(key(bad, ctx()), "cia402");
        let mut bad = d;
        bad.protocol = DriveProtocol::Proxgrip;
        assert_eq!(key(bad, ctx()), "cia402", "a section of another protocol");
    }

    #[test]
    fn mit_needs_a_free_cycle_and_enough_torque() {
        let text = "protocol = \"mit\"\n\
            [transmission]\npinion_radius_m = 0.01\ngear_ratio = 1.0\nefficiency = 0.8\n\
            direction = 1\nopen_position_m = 0.0\ncounts_per_rev = 4096\nvelocity_unit = \"rpm\"\n\
            [mit]\nnode_ids = [1, 2]\nmodel = \"ak80-9\"\nfeedback_timeout_ms = 20\n\
            max_temperature_c = 80\n";
        let d: DriveConfig = toml::from_str(text).unwrap();
        // AK80-9's ±12.5 rad on a 10 mm lever: ±0.125 m of travel from 0.
        let free = DriveContext {
            cycle_sync: false,
            travel_min: [-0.05, -0.12],
            travel_max: [0.12, 0.05],
            ..ctx()
        };
        d.validate(&free).unwrap();
        let wide = DriveContext {
            travel_max: [0.13, 0.05],
            ..free
        };
        assert_eq!(d.validate(&wide).unwrap_err().key, "drive.mit.p_max");
        assert_eq!(d.validate(&ctx()).unwrap_err().key, "drive.protocol");
        let e = d
            .validate(&DriveContext {
                force_limit: 1e4,
                ..free
            })
            .unwrap_err();
        assert_eq!(e.key, "drive.mit.t_max");
    }
}
