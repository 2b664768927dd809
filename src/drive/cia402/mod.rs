//! CANopen CiA 402 drives in cyclic synchronous torque mode (CST, mode 10).
//!
//! - [`sdo`]: SDO frames, abort codes, the sans-IO client;
//! - [`nmt`]: NMT commands, heartbeat frames and consumer; [`emcy`]: EMCY;
//! - [`pdo`]: PDO mappings; [`power`]: the CiA 402 power state machine;
//! - [`startup`]: the start-up configuration step machine;
//! - [`Cia402Drive`]: the [`crate::drive::DriveBackend`] tying them together, one
//!   process call per object;
//! - [`sim`]: a simulated CiA 402 drive (object dictionary, SDO server,
//!   NMT, heartbeat, EMCY, RPDO watchdog, state machine, pitfalls).
//!
//! SYNC (COB-ID 0x080) is not produced here: the daemon's cycle produces
//! it (the synchronous-cycle work in `can/`). The backend's RPDO is sent
//! every cycle and the drive applies it at the next SYNC (transmission type
//! 1); the TPDOs come back after each SYNC.

mod drive;
pub mod emcy;
pub mod nmt;
pub mod pdo;
pub mod power;
pub mod sdo;
pub mod sim;
pub mod startup;

pub use drive::Cia402Drive;

use super::DriveFault;
use power::PowerState;
use serde::{Deserialize, Serialize};
use startup::{StartupError, StartupEvent, StartupResult};

/// `[drive.cia402]`: bus parameters shared by both fingers' drives.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cia402Config {
    /// Node IDs of the finger drives, j = 0 (finger 1, right) and j = 1
    /// (finger 2, left); 1..=127, distinct.
    pub node_ids: [u8; 2],
    /// Node ID the master uses for its own heartbeat (fallback watchdog), 1..=127.
    pub master_node_id: u8,
    /// SYNC / control cycle [µs], written to 0x1006.
    pub cycle_us: u32,
    /// SDO answer timeout [ms].
    pub sdo_timeout_ms: u32,
    /// Time to wait for the boot-up message after reset communication [ms].
    pub boot_timeout_ms: u32,
    /// Drive heartbeat producer time 0x1017 [ms]; 0 = do not ask for one.
    pub heartbeat_ms: u16,
    /// Master's heartbeat consumer timeout [ms] (> heartbeat_ms).
    pub heartbeat_timeout_ms: u32,
    /// No TPDO within this time in operational → fault [ms].
    pub feedback_timeout_ms: u32,
    /// The drive's own RPDO timeout 0x1400:05 (and the consumer time of the
    /// fallback 0x1016:01) [ms]: it stops the torque if the master dies.
    /// Longer than one cycle, at most [`RPDO_TIMEOUT_MAX_MS`].
    pub rpdo_timeout_ms: u16,
    /// Timeout of one power-state transition [ms].
    pub transition_timeout_ms: u32,
    /// Plausible rated torque 0x6076, minimum [N·m].
    pub rated_torque_min_nm: f64,
    /// Plausible rated torque 0x6076, maximum [N·m].
    pub rated_torque_max_nm: f64,
    /// Upper bound of the torque limit [‰ of rated]. The limit itself,
    /// 0x6072, is derived at start-up from `control.force_limit` through the
    /// transmission and the rated torque 0x6076 read from the drive (rounded
    /// down); the start-up is refused if that needs more than this.
    pub max_torque_permille: u16,
    /// Retry a failed start-up after this long [ms]; 0 = only on fault reset.
    pub retry_ms: u32,
    /// Start a drive that refuses 0x6072 (max torque) or reads back more
    /// than the master wrote: the master's clamp alone limits the torque
    /// then. Default false: such a drive is refused (it keeps its own
    /// default, often ≥ 3000 ‰).
    #[serde(default)]
    pub allow_without_drive_torque_limit: bool,
}

/// Longest `rpdo_timeout_ms` [ms]: how long a drive keeps its last torque
/// after the master dies (kill -9). The bound of the proxgrip drives' own
/// watchdog, `can.command_watchdog_ms`; a u16 would allow 65 s.
pub const RPDO_TIMEOUT_MAX_MS: u16 = 1000;

/// Why a `[drive.cia402]` section was refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Cia402ConfigError {
    /// A node ID outside 1..=127 or used twice.
    #[error("drive.cia402.{key} = {value}: node IDs must be 1..=127 and distinct")]
    NodeId {
        /// Key.
        key: &'static str,
        /// Value.
        value: u8,
    },
    /// A time that must be positive is 0.
    #[error("drive.cia402.{0} = 0: must be > 0")]
    Zero(&'static str),
    /// Heartbeat timeout not above the producer time.
    #[error("drive.cia402.heartbeat_timeout_ms = {timeout}: must exceed heartbeat_ms = {period}")]
    HeartbeatTimeout {
        /// Timeout.
        timeout: u32,
        /// Producer time.
        period: u16,
    },
    /// Rated-torque range empty or not finite.
    #[error("drive.cia402.rated_torque_min_nm/max_nm = {min}/{max}: need 0 < min <= max, finite")]
    RatedRange {
        /// Min.
        min: f64,
        /// Max.
        max: f64,
    },
    /// Torque limit above i16.
    #[error("drive.cia402.max_torque_permille = {0}: must be 1..=32767")]
    MaxTorque(u16),
    /// The drive's RPDO timeout is longer than [`RPDO_TIMEOUT_MAX_MS`].
    #[error("drive.cia402.rpdo_timeout_ms = {0} ms: must be at most {RPDO_TIMEOUT_MAX_MS} ms")]
    RpdoTimeoutMax(u16),
    /// The drive's RPDO timeout is not longer than a cycle.
    #[error("drive.cia402.rpdo_timeout_ms = {rpdo} ms: must exceed the cycle ({cycle_us} µs)")]
    RpdoTimeout {
        /// Timeout.
        rpdo: u16,
        /// Cycle.
        cycle_us: u32,
    },
}

impl Cia402Config {
    /// Check every key.
    pub fn validate(&self) -> Result<(), Cia402ConfigError> {
        for (key, v) in [
            ("node_ids", self.node_ids[0]),
            ("node_ids", self.node_ids[1]),
            ("master_node_id", self.master_node_id),
        ] {
            if !(1..=127).contains(&v) {
                return Err(Cia402ConfigError::NodeId { key, value: v });
            }
        }
        if self.node_ids[0] == self.node_ids[1] {
            return Err(Cia402ConfigError::NodeId {
                key: "node_ids",
                value: self.node_ids[1],
            });
        }
        if self.node_ids.contains(&self.master_node_id) {
            return Err(Cia402ConfigError::NodeId {
                key: "master_node_id",
                value: self.master_node_id,
            });
        }
        for (key, v) in [
            ("cycle_us", self.cycle_us),
            ("sdo_timeout_ms", self.sdo_timeout_ms),
            ("boot_timeout_ms", self.boot_timeout_ms),
            ("feedback_timeout_ms", self.feedback_timeout_ms),
            ("rpdo_timeout_ms", u32::from(self.rpdo_timeout_ms)),
            ("transition_timeout_ms", self.transition_timeout_ms),
        ] {
            if v == 0 {
                return Err(Cia402ConfigError::Zero(key));
            }
        }
        if self.heartbeat_ms > 0 && self.heartbeat_timeout_ms <= u32::from(self.heartbeat_ms) {
            return Err(Cia402ConfigError::HeartbeatTimeout {
                timeout: self.heartbeat_timeout_ms,
                period: self.heartbeat_ms,
            });
        }
        let (min, max) = (self.rated_torque_min_nm, self.rated_torque_max_nm);
        if !(min.is_finite() && max.is_finite() && min > 0.0 && min <= max) {
            return Err(Cia402ConfigError::RatedRange { min, max });
        }
        if self.max_torque_permille == 0 || self.max_torque_permille > i16::MAX as u16 {
            return Err(Cia402ConfigError::MaxTorque(self.max_torque_permille));
        }
        if self.rpdo_timeout_ms > RPDO_TIMEOUT_MAX_MS {
            return Err(Cia402ConfigError::RpdoTimeoutMax(self.rpdo_timeout_ms));
        }
        if u64::from(self.rpdo_timeout_ms) * 1000 <= u64::from(self.cycle_us) {
            return Err(Cia402ConfigError::RpdoTimeout {
                rpdo: self.rpdo_timeout_ms,
                cycle_us: self.cycle_us,
            });
        }
        Ok(())
    }
}

/// Events of the CiA 402 backend: one log line each, outside the RT path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Cia402Event {
    /// A start-up step.
    Startup(StartupEvent),
    /// Start-up failed.
    StartupFailed(StartupError),
    /// Operational with these mappings and rated torque.
    Operational(StartupResult),
    /// Fault latched.
    Fault(DriveFault),
    /// An EMCY (also the "error reset" code 0).
    Emergency(emcy::Emcy),
    /// The power stage does not enable within the transition timeout.
    PowerStageStuck(PowerState),
    /// 0x603F read after a drive fault.
    ErrorCode(u16),
    /// A frame on one of this drive's COB-IDs that could not be used.
    BadFrame {
        /// COB-ID.
        cob: u16,
    },
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) const TOML: &str = "node_ids = [5, 6]\nmaster_node_id = 126\ncycle_us = 1000\n\
        sdo_timeout_ms = 50\nboot_timeout_ms = 2000\nheartbeat_ms = 10\n\
        heartbeat_timeout_ms = 35\nfeedback_timeout_ms = 10\nrpdo_timeout_ms = 20\n\
        transition_timeout_ms = 50\nrated_torque_min_nm = 0.05\nrated_torque_max_nm = 2.0\n\
        max_torque_permille = 1500\nretry_ms = 1000\n";

    #[test]
    fn config_is_strict_and_validated() {
        let c: Cia402Config = toml::from_str(TOML).unwrap();
        c.validate().unwrap();
        Cia402Config {
            rpdo_timeout_ms: RPDO_TIMEOUT_MAX_MS,
            ..c
        }
        .validate()
        .unwrap();
        assert!(toml::from_str::<Cia402Config>(&format!("{TOML}sync_us = 3\n")).is_err());
        for (c2, key) in [
            (
                Cia402Config {
                    node_ids: [5, 5],
                    ..c
                },
                "node_ids",
            ),
            (
                Cia402Config {
                    node_ids: [0, 6],
                    ..c
                },
                "node_ids",
            ),
            (
                Cia402Config {
                    master_node_id: 6,
                    ..c
                },
                "master_node_id",
            ),
            (
                Cia402Config {
                    sdo_timeout_ms: 0,
                    ..c
                },
                "sdo_timeout_ms",
            ),
            (
                Cia402Config {
                    heartbeat_timeout_ms: 10,
                    ..c
                },
                "heartbeat_timeout_ms",
            ),
            (
                Cia402Config {
                    rated_torque_min_nm: 3.0,
                    ..c
                },
                "rated_torque",
            ),
            (
                Cia402Config {
                    max_torque_permille: 40000,
                    ..c
                },
                "max_torque_permille",
            ),
            (
                Cia402Config {
                    rpdo_timeout_ms: 1,
                    cycle_us: 2000,
                    ..c
                },
                "rpdo_timeout_ms",
            ),
            (
                Cia402Config {
                    rpdo_timeout_ms: RPDO_TIMEOUT_MAX_MS + 1,
                    ..c
                },
                "rpdo_timeout_ms",
            ),
        ] {
            let e = c2.validate().unwrap_err().to_string();
            assert!(e.contains(key), "{e} should name {key}");
        }
    }
}
