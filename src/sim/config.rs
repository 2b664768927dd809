//! The `[sim]` section and the faults the simulated gripper injects
//! (`[sim.faults]`), owned by the simulator and assembled into
//! [`crate::config::Config`].

use crate::config::check::{Checker, Rule, Scope, Violation};
use crate::config::duration::Millis;
use crate::drive::DriveProtocol;
use serde::{Deserialize, Serialize};

/// Simulation settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Simulated grasp duration [s].
    pub duration: f64,
    /// RK4 substeps of the plant per control period.
    pub substeps: u32,
    /// Faults `proxgrip-sim run` injects from the start (`[sim.faults]`).
    pub faults: SimFaults,
    /// Dynamic braking of a disabled or tripped simulated drive [N·s/m]:
    /// the passive viscous force of shorted motor windings (0 = free fingers).
    pub brake_damping: f64,
    /// Rated torque 0x6076 of the simulated CiA 402 drives [N·m]
    /// (`[drive] protocol = "cia402"`); the daemon reads it at start-up.
    pub drive_rated_torque_nm: f64,
    /// Inner-loop rate of the simulated MIT actuators [Hz] (`sim::mit`):
    /// their `K_p (p_des − θ) + K_d (v_des − ω) + t_ff` runs at this rate
    /// against the plant.
    pub mit_inner_rate_hz: f64,
    /// CAN timeout of the simulated MIT actuators [ms]: no command for that
    /// long → out of motor mode, zero torque; 0 = none (as in many firmwares).
    pub mit_can_timeout_ms: f64,
    /// One-way delay added to the simulated MIT actuators' CAN link [ms]
    /// (commands and replies; the sensor frames are not delayed).
    pub mit_bus_delay_ms: Millis,
    /// Protocol of the simulated drives (`proxgrip-sim`). Optional: absent,
    /// it is `[drive] protocol`; given, it must equal it (the simulated
    /// drives are set up from this file's `[drive.*]` sections, which only
    /// the selected protocol may have, and a simulator speaking another
    /// protocol than the daemon could never be driven).
    pub drive_protocol: Option<DriveProtocol>,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            duration: 10.0,
            substeps: 2,
            faults: SimFaults::default(),
            brake_damping: 20.0,
            drive_rated_torque_nm: 0.1,
            mit_inner_rate_hz: 10_000.0,
            mit_can_timeout_ms: 0.0,
            mit_bus_delay_ms: Millis::new(0.0),
            drive_protocol: None,
        }
    }
}

/// Faults the simulated gripper can inject, per finger where it applies.
/// All off by default; `*_rate` are probabilities per frame, `*_per_s` are
/// frame rates. The node applies the frame-content faults; the bus-level ones
/// (`sensor_delay_ms`, `sensor_jitter_ms`, `garbage_per_s`, `flood_per_s`)
/// are applied by [`super::inject::BusInjector`] in the real-time runner.
/// Every value is bounded, see [`SimFaults::validate`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimFaults {
    /// Probability that a sensor frame starts a loss burst.
    pub sensor_drop_rate: f64,
    /// Further sensor frames lost after the first of a burst.
    pub sensor_drop_burst: u32,
    /// Sensor board j sends nothing.
    pub sensor_silent: [bool; 2],
    /// Drive j sends no feedback.
    pub feedback_silent: [bool; 2],
    /// Sensor j repeats its last reading (fresh counter and time, stale value).
    pub sensor_stuck: [bool; 2],
    /// Sensor j repeats its last O-RLI value ξ only (the O-ToF stays live).
    pub rli_stuck: [bool; 2],
    /// Sensor j repeats its last O-ToF value l only (the O-RLI stays live).
    pub tof_stuck: [bool; 2],
    /// Sensor j's O-ToF reads out of range (no target) whatever is there.
    pub tof_dead: [bool; 2],
    /// Sensor j raises its SensorFault flag.
    pub sensor_fault_flag: [bool; 2],
    /// Drive j reports a drive fault.
    pub drive_fault: [bool; 2],
    /// Drive j ignores commands (applies zero torque) but still reports.
    pub motor_unresponsive: [bool; 2],
    /// Drive j cannot enable its power stage (STO low, DC bus off): zero
    /// torque and `Enabled` stays 0 whatever it is commanded.
    pub drive_no_enable: [bool; 2],
    /// MIT actuator j reports this temperature [°C] in its replies (0: its
    /// own reading, 35 °C); above `drive.mit.max_temperature_c` it is the
    /// over-temperature fault. Other protocols ignore it.
    pub drive_temperature_c: [u8; 2],
    /// CiA 402 drive j's SDO server does not answer (a start-up then fails).
    pub drive_sdo_silent: [bool; 2],
    /// CiA 402 drive j sends no heartbeat (nor boot-up message).
    pub drive_heartbeat_silent: [bool; 2],
    /// CiA 402 drive j sends no TPDO1 (statusword, position) while its
    /// TPDO2 keeps coming.
    pub drive_tpdo1_silent: [bool; 2],
    /// CiA 402 drive j sends no TPDO2 (velocity, torque) while its TPDO1
    /// keeps coming.
    pub drive_tpdo2_silent: [bool; 2],
    /// Probability that a sent frame's CRC byte is corrupted.
    pub corrupt_rate: f64,
    /// Sensor frames are held this long before they go on the bus [ms]
    /// (fixed-size queue; order per stream is kept).
    pub sensor_delay_ms: f64,
    /// Plus a uniform random extra delay of up to this much [ms].
    pub sensor_jitter_ms: f64,
    /// Garbage frames with our sensor/feedback IDs (wrong DLC or random
    /// payload) per second.
    pub garbage_per_s: f64,
    /// High-priority flood frames (ID `flood_id`, 8 bytes) per second.
    pub flood_per_s: f64,
    /// ID of the flood frames (default 0x001: wins arbitration on a real bus).
    pub flood_id: u16,
}

impl Default for SimFaults {
    fn default() -> Self {
        Self {
            sensor_drop_rate: 0.0,
            sensor_drop_burst: 0,
            sensor_silent: [false; 2],
            feedback_silent: [false; 2],
            sensor_stuck: [false; 2],
            rli_stuck: [false; 2],
            tof_stuck: [false; 2],
            tof_dead: [false; 2],
            sensor_fault_flag: [false; 2],
            drive_fault: [false; 2],
            motor_unresponsive: [false; 2],
            drive_no_enable: [false; 2],
            drive_temperature_c: [0; 2],
            drive_sdo_silent: [false; 2],
            drive_heartbeat_silent: [false; 2],
            drive_tpdo1_silent: [false; 2],
            drive_tpdo2_silent: [false; 2],
            corrupt_rate: 0.0,
            sensor_delay_ms: 0.0,
            sensor_jitter_ms: 0.0,
            garbage_per_s: 0.0,
            flood_per_s: 0.0,
            flood_id: 0x001,
        }
    }
}

/// Upper bounds of the injectable faults (vcan only: never an unbounded flood).
pub mod limits {
    /// Longest sensor loss burst [frames].
    pub const MAX_DROP_BURST: u32 = 10_000;
    /// Largest `sensor_delay_ms + sensor_jitter_ms` [ms].
    pub const MAX_DELAY_MS: f64 = 500.0;
    /// Largest `garbage_per_s`.
    pub const MAX_GARBAGE_PER_S: f64 = 1_000.0;
    /// Largest `flood_per_s`.
    pub const MAX_FLOOD_PER_S: f64 = 20_000.0;
}

/// A [`SimFaults`] value outside its bound (`sim.faults.*`).
pub type SimFaultsError = Violation;

impl SimFaults {
    /// Whether any fault is switched on.
    pub fn any(&self) -> bool {
        *self != Self::default()
    }

    /// Checks every bound; the error names the first bad field.
    pub fn validate(&self) -> Result<(), SimFaultsError> {
        let mut c = Checker::new();
        self.check(&mut c.scope("sim.faults"));
        c.first()
    }

    /// Checks every bound; stops at the first bad field.
    pub fn check(&self, c: &mut Scope<'_>) {
        let prob = |v: f64| v.is_finite() && (0.0..=1.0).contains(&v);
        let nonneg = |v: f64, max: f64| v.is_finite() && (0.0..=max).contains(&v);
        let checks: [(bool, &str, f64, &'static str); 8] = [
            (
                prob(self.sensor_drop_rate),
                "sensor_drop_rate",
                self.sensor_drop_rate,
                "in 0..=1",
            ),
            (
                prob(self.corrupt_rate),
                "corrupt_rate",
                self.corrupt_rate,
                "in 0..=1",
            ),
            (
                self.sensor_drop_burst <= limits::MAX_DROP_BURST,
                "sensor_drop_burst",
                f64::from(self.sensor_drop_burst),
                "at most 10000",
            ),
            (
                nonneg(self.sensor_delay_ms, limits::MAX_DELAY_MS),
                "sensor_delay_ms",
                self.sensor_delay_ms,
                "in 0..=500",
            ),
            (
                nonneg(self.sensor_jitter_ms, limits::MAX_DELAY_MS)
                    && self.sensor_delay_ms + self.sensor_jitter_ms <= limits::MAX_DELAY_MS,
                "sensor_jitter_ms",
                self.sensor_jitter_ms,
                "in 0..=500 with sensor_delay_ms + sensor_jitter_ms <= 500",
            ),
            (
                nonneg(self.garbage_per_s, limits::MAX_GARBAGE_PER_S),
                "garbage_per_s",
                self.garbage_per_s,
                "in 0..=1000",
            ),
            (
                nonneg(self.flood_per_s, limits::MAX_FLOOD_PER_S),
                "flood_per_s",
                self.flood_per_s,
                "in 0..=20000",
            ),
            (
                self.flood_id <= 0x7FF,
                "flood_id",
                f64::from(self.flood_id),
                "a standard ID <= 0x7FF",
            ),
        ];
        if let Some((_, key, v, allowed)) = checks.into_iter().find(|q| !q.0) {
            c.fail(key, v, allowed);
        }
    }
}

impl SimConfig {
    /// Checks the `[sim]` keys; `protocol` is `[drive] protocol`.
    pub fn check(&self, c: &mut Scope<'_>, protocol: DriveProtocol) {
        let m = self;
        c.num("duration", m.duration, Rule::Positive);
        c.num("brake_damping", m.brake_damping, Rule::NonNegative);
        c.num(
            "drive_rated_torque_nm",
            m.drive_rated_torque_nm,
            Rule::Positive,
        );
        c.range(
            "mit_inner_rate_hz",
            m.mit_inner_rate_hz,
            1e3..=1e6,
            "from 1000 to 1000000",
        );
        c.range(
            "mit_can_timeout_ms",
            m.mit_can_timeout_ms,
            0.0..=10_000.0,
            "from 0 to 10000",
        );
        c.range(
            "mit_bus_delay_ms",
            m.mit_bus_delay_ms.ms(),
            0.0..=100.0,
            "from 0 to 100",
        );
        c.range(
            "substeps",
            m.substeps,
            1..=1000,
            "an integer from 1 to 1000",
        );
        if let Some(p) = m.drive_protocol.filter(|p| *p != protocol) {
            c.fail(
                "drive_protocol",
                p.name(),
                "absent or equal to drive.protocol (the simulated drives use this file's [drive] sections)",
            );
        }
    }
}
