//! `[drive.mit]`: actuator models, their field ranges and the section's
//! validation.

use serde::{Deserialize, Serialize};

/// The ranges an actuator model maps its fields onto (symmetric for
/// position, velocity and torque; gains from zero).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MitRanges {
    /// Position range ± [rad].
    pub p_max: f64,
    /// Velocity range ± [rad/s].
    pub v_max: f64,
    /// Torque range ± [N·m].
    pub t_max: f64,
    /// K_p range 0.. [N·m/rad].
    pub kp_max: f64,
    /// K_d range 0.. [N·m·s/rad].
    pub kd_max: f64,
}

impl MitRanges {
    /// CubeMars AK80-9: the MIT range table of the *AK Series Actuator
    /// Driver Manual* V1.0.8, p. 50 (position ±12.5 rad, speed ±50 rad/s,
    /// torque ±18 N·m, K_p 0–500, K_d 0–5).
    pub const AK80_9: Self = Self {
        p_max: 12.5,
        v_max: 50.0,
        t_max: 18.0,
        kp_max: 500.0,
        kd_max: 5.0,
    };

    /// CubeMars AK60-6: same table (position ±12.5 rad, speed ±45 rad/s,
    /// torque ±15 N·m, K_p 0–500, K_d 0–5).
    pub const AK60_6: Self = Self {
        p_max: 12.5,
        v_max: 45.0,
        t_max: 15.0,
        kp_max: 500.0,
        kd_max: 5.0,
    };

    /// Every range finite and positive.
    pub fn validate(&self) -> Result<(), MitConfigError> {
        for (key, v) in [
            ("p_max", self.p_max),
            ("v_max", self.v_max),
            ("t_max", self.t_max),
            ("kp_max", self.kp_max),
            ("kd_max", self.kd_max),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(MitConfigError::Range { key, value: v });
            }
        }
        Ok(())
    }
}

/// A named actuator model with preset ranges.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum MitModel {
    /// CubeMars AK80-9.
    #[serde(rename = "ak80-9")]
    Ak80_9,
    /// CubeMars AK60-6.
    #[serde(rename = "ak60-6")]
    Ak60_6,
}

/// `[drive.mit]`: one actuator family for both fingers.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MitConfig {
    /// CAN IDs of the finger actuators, j = 0 (right) and j = 1 (left) (1..=255, distinct,
    /// neither equal to `reply_id`).
    pub node_ids: [u8; 2],
    /// A preset model, or `None` and all five ranges given.
    #[serde(default)]
    pub model: Option<MitModel>,
    /// Position range ± [rad] (custom model).
    #[serde(default)]
    pub p_max: Option<f64>,
    /// Velocity range ± [rad/s] (custom model).
    #[serde(default)]
    pub v_max: Option<f64>,
    /// Torque range ± [N·m] (custom model).
    #[serde(default)]
    pub t_max: Option<f64>,
    /// K_p range [N·m/rad] (custom model).
    #[serde(default)]
    pub kp_max: Option<f64>,
    /// K_d range [N·m·s/rad] (custom model).
    #[serde(default)]
    pub kd_max: Option<f64>,
    /// CAN ID of the replies (the master ID the firmware answers on; CubeMars
    /// and the mini-cheetah firmware use 0).
    #[serde(default)]
    pub reply_id: u16,
    /// No reply within this time in motor mode → drive fault [ms].
    pub feedback_timeout_ms: u32,
    /// Temperature above this [°C] → drive fault (models sending byte 6).
    pub max_temperature_c: u8,
    /// Run the stiffness and damping of eq. 5 on the actuator (p_des, K_p,
    /// K_d, t_ff updated every cycle, [`impedance_command`](super::impedance_command)) instead of
    /// torque mode (K_p = K_d = 0, t_ff from the force; the default).
    #[serde(default)]
    pub impedance_on_drive: bool,
    /// The actuator firmware's own CAN timeout [ms] (0 = not declared): the
    /// setting with which the actuator stops (leaves motor mode / zero
    /// torque) when no command arrives for this long, e.g. after proxgripd
    /// is killed. proxgrip cannot set or read it over the MIT protocol; it
    /// is declared here from the firmware's configuration. Required (> 0)
    /// with `impedance_on_drive`: otherwise the last spring (K_p, p_des)
    /// stays on the actuator forever after a kill -9. At most
    /// [`ACTUATOR_CAN_TIMEOUT_MAX_MS`].
    #[serde(default)]
    pub actuator_can_timeout_ms: u32,
}

/// `impedance_on_drive`: the margin above `control.force_limit` a reply's
/// torque (at the fingertip) may show before the backend gives up on-drive
/// impedance (fraction of the limit; one reply torque step is added on top).
pub const MIT_FORCE_MARGIN: f64 = 0.10;

/// Why a `[drive.mit]` section was refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum MitConfigError {
    /// Model and custom ranges mixed, or a custom model incomplete.
    #[error("drive.mit: give either model or all of p_max, v_max, t_max, kp_max, kd_max")]
    Model,
    /// A range not finite and positive.
    #[error("drive.mit.{key} = {value}: must be finite and > 0")]
    Range {
        /// Key.
        key: &'static str,
        /// Value.
        value: f64,
    },
    /// An ID outside 11 bits, a zero or repeated actuator ID, or an
    /// actuator ID equal to the reply ID.
    #[error("drive.mit.{key}: ID {value:#x} not usable (11 bits; actuator IDs 1..=255, distinct, not the reply ID)")]
    Id {
        /// Key.
        key: &'static str,
        /// Value.
        value: u16,
    },
    /// Zero timeout.
    #[error("drive.mit.feedback_timeout_ms = 0: must be > 0")]
    Timeout,
    /// The declared actuator CAN timeout is above [`ACTUATOR_CAN_TIMEOUT_MAX_MS`].
    #[error(
        "drive.mit.actuator_can_timeout_ms = {0}: must be at most {ACTUATOR_CAN_TIMEOUT_MAX_MS} ms"
    )]
    ActuatorTimeout(u32),
}

/// Longest `actuator_can_timeout_ms` [ms]: how long an actuator keeps its
/// last command (torque, or the spring with `impedance_on_drive`) after
/// proxgripd dies. The bound of the proxgrip drives' own watchdog,
/// `can.command_watchdog_ms`.
pub const ACTUATOR_CAN_TIMEOUT_MAX_MS: u32 = 1000;

impl MitConfig {
    /// The ranges in effect, validated.
    pub fn ranges(&self) -> Result<MitRanges, MitConfigError> {
        let custom = [self.p_max, self.v_max, self.t_max, self.kp_max, self.kd_max];
        let r = match (self.model, custom) {
            (Some(m), [None, None, None, None, None]) => match m {
                MitModel::Ak80_9 => MitRanges::AK80_9,
                MitModel::Ak60_6 => MitRanges::AK60_6,
            },
            (None, [Some(p_max), Some(v_max), Some(t_max), Some(kp_max), Some(kd_max)]) => {
                MitRanges {
                    p_max,
                    v_max,
                    t_max,
                    kp_max,
                    kd_max,
                }
            }
            _ => return Err(MitConfigError::Model),
        };
        r.validate()?;
        Ok(r)
    }

    /// Check the whole section.
    pub fn validate(&self) -> Result<(), MitConfigError> {
        self.ranges()?;
        let [a, b] = self.node_ids;
        for v in [a, b] {
            if v == 0 || u16::from(v) == self.reply_id {
                return Err(MitConfigError::Id {
                    key: "node_ids",
                    value: u16::from(v),
                });
            }
        }
        if a == b {
            return Err(MitConfigError::Id {
                key: "node_ids",
                value: u16::from(b),
            });
        }
        if self.reply_id > 0x7FF {
            return Err(MitConfigError::Id {
                key: "reply_id",
                value: self.reply_id,
            });
        }
        if self.feedback_timeout_ms == 0 {
            return Err(MitConfigError::Timeout);
        }
        if self.actuator_can_timeout_ms > ACTUATOR_CAN_TIMEOUT_MAX_MS {
            return Err(MitConfigError::ActuatorTimeout(
                self.actuator_can_timeout_ms,
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_presets_and_custom() {
        let base: MitConfig = toml::from_str(
            "node_ids = [1, 2]\nmodel = \"ak60-6\"\nfeedback_timeout_ms = 20\nmax_temperature_c = 80\n",
        )
        .unwrap();
        assert_eq!(base.ranges(), Ok(MitRanges::AK60_6));
        base.validate().unwrap();
        for ids in [[1, 1], [0, 2], [1, 0]] {
            let bad = MitConfig {
                node_ids: ids,
                ..base
            };
            assert!(
                bad.validate().unwrap_err().to_string().contains("node_ids"),
                "{ids:?}"
            );
        }
        let mixed = MitConfig {
            t_max: Some(3.0),
            ..base
        };
        assert_eq!(mixed.ranges(), Err(MitConfigError::Model));
        for (ms, ok) in [
            (0, true),
            (ACTUATOR_CAN_TIMEOUT_MAX_MS, true),
            (1001, false),
        ] {
            let c = MitConfig {
                actuator_can_timeout_ms: ms,
                ..base
            };
            assert_eq!(
                c.validate(),
                if ok {
                    Ok(())
                } else {
                    Err(MitConfigError::ActuatorTimeout(ms))
                },
                "{ms}"
            );
        }
        let custom = MitConfig {
            model: None,
            p_max: Some(12.5),
            v_max: Some(8.0),
            t_max: Some(144.0),
            kp_max: Some(500.0),
            kd_max: Some(0.0),
            ..base
        };
        assert!(matches!(
            custom.ranges(),
            Err(MitConfigError::Range { key: "kd_max", .. })
        ));
        assert!(toml::from_str::<MitConfig>(
            "node_ids = [1, 2]\nmodel = \"ak80-9\"\nfeedback_timeout_ms = 20\nmax_temperature_c = 80\ntmax = 1\n"
        )
        .is_err());
        assert!(toml::from_str::<MitConfig>(
            "node_ids = [1, 2]\nmodel = \"ak70-10\"\nfeedback_timeout_ms = 20\nmax_temperature_c = 80\n"
        )
        .is_err());
    }
}
