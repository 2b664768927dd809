//! [`CanConfig`]: the `[can]` section of the daemon configuration.

use super::spec::ID_SPAN;
use crate::config::check::Violation;
use serde::{Deserialize, Serialize};

/// Why a [`CanConfig`] was rejected; names the key (`can.*`).
pub type CanConfigError = Violation;

/// CAN bus settings. Defaults: `can0`, base ID 0x100, the protocol's timeouts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CanConfig {
    /// SocketCAN interface name (`can0`, `vcan0`).
    pub interface: String,
    /// First CAN ID of this gripper; frames use `base_id + offset` (0x0..0xF).
    /// A multiple of 0x10 so that two grippers can share a bus.
    pub base_id: u16,
    /// Daemon: a fingertip sensor stream silent this long is a fault [ms].
    pub sensor_timeout_ms: f64,
    /// Daemon: a drive feedback stream silent this long is a fault [ms].
    pub feedback_timeout_ms: f64,
    /// Drives (and the simulated gripper): no valid command this long → zero
    /// torque and `WatchdogTripped` [ms].
    pub command_watchdog_ms: f64,
    /// Period of the `DaemonStatus` heartbeat [ms].
    pub status_period_ms: f64,
    /// Largest counter jump still accepted as "some frames lost" (AUTOSAR
    /// MaxDeltaCounter − 1); larger jumps are a `CounterJump` error.
    pub e2e_max_lost: u8,
}

impl Default for CanConfig {
    fn default() -> Self {
        Self {
            interface: "can0".into(),
            base_id: 0x100,
            sensor_timeout_ms: 5.0,
            feedback_timeout_ms: 5.0,
            command_watchdog_ms: 20.0,
            status_period_ms: 10.0,
            e2e_max_lost: 2,
        }
    }
}

impl CanConfig {
    /// Check every value; the error names the first bad key.
    pub fn validate(&self) -> Result<(), CanConfigError> {
        let fail = |key: &str, value: String, allowed| {
            Err(Violation::new(format!("can.{key}"), value, allowed))
        };
        let name_ok = !self.interface.is_empty()
            && self.interface.len() < libc::IFNAMSIZ
            && !self.interface.contains(['/', ' ', '\0']);
        if !name_ok {
            return fail(
                "interface",
                format!("{:?}", self.interface),
                "a Linux interface name (1..15 bytes, no '/' or spaces)",
            );
        }
        if !self.base_id.is_multiple_of(ID_SPAN) || self.base_id > 0x7FF - (ID_SPAN - 1) {
            return fail(
                "base_id",
                format!("{:#x}", self.base_id),
                "a multiple of 0x10 in 0x000..=0x7F0",
            );
        }
        let ms = [
            ("sensor_timeout_ms", self.sensor_timeout_ms),
            ("feedback_timeout_ms", self.feedback_timeout_ms),
            ("command_watchdog_ms", self.command_watchdog_ms),
            ("status_period_ms", self.status_period_ms),
        ];
        for (key, v) in ms {
            if !(v.is_finite() && (1.0..=1000.0).contains(&v)) {
                return fail(key, v.to_string(), "a finite time in 1..=1000 ms");
            }
        }
        if !(1..=14).contains(&self.e2e_max_lost) {
            return fail("e2e_max_lost", self.e2e_max_lost.to_string(), "1..=14");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid() {
        CanConfig::default().validate().unwrap();
    }

    #[test]
    fn toml_section_parses_strictly() {
        let c: CanConfig = toml::from_str("interface = \"vcan0\"\nbase_id = 0x110\n").unwrap();
        assert_eq!((c.interface.as_str(), c.base_id), ("vcan0", 0x110));
        assert_eq!(c.sensor_timeout_ms, 5.0, "unset keys keep their defaults");
        assert!(toml::from_str::<CanConfig>("base_idd = 1").is_err());
    }

    #[test]
    fn bad_values_name_their_key() {
        type Edit = fn(&mut CanConfig);
        let cases: [(&str, Edit); 5] = [
            ("base_id", |c| c.base_id = 0x105),
            ("base_id", |c| c.base_id = 0x800),
            ("interface", |c| c.interface = "a/b".into()),
            ("sensor_timeout_ms", |c| c.sensor_timeout_ms = f64::NAN),
            ("e2e_max_lost", |c| c.e2e_max_lost = 0),
        ];
        for (key, edit) in cases {
            let mut c = CanConfig::default();
            edit(&mut c);
            assert_eq!(c.validate().unwrap_err().key, format!("can.{key}"));
        }
    }
}
