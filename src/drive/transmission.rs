//! The mechanics between a drive's shaft and the fingertip.
//!
//! One lever `k` [m per shaft radian] carries every conversion:
//! rack and pinion `k = r / N`, lead screw `k = lead / (2π N)`, with `N`
//! the gear ratio (shaft revolutions per pinion/screw revolution).
//! `direction` = +1 when positive shaft rotation moves the fingertip
//! towards +x (the paper's axis: the right finger, j = 0, sits at +x and
//! closes towards −x; the left one closes towards +x), −1 otherwise. The
//! force F is the controller's u_j, along +x like the position. Two
//! mirrored fingers therefore have opposite directions and open positions
//! (`[drive.transmission] direction = [-1, 1]`,
//! `open_position_m = [0.11, -0.11]`: per finger, [`TransmissionConfig`]).
//!
//! - position: `x = open_position_m + direction · k · θ` (θ = 0 at the
//!   encoder zero, taken with the finger open);
//! - force → torque: `τ = direction · F · k / η` (the motor drives the
//!   load: losses cost torque); torque → force: `F = direction · τ · η / k`.
//!   The efficiency is applied in the driving direction only; when the
//!   object back-drives the finger the real force is higher by `1/η²` —
//!   documented, and the reason η must come from the gearbox datasheet,
//!   not be tuned;
//! - stiffness and damping seen at the shaft: `K_θ = K · k²`, `D_θ = D · k²`.
//!
//! CiA 402 target torque (0x6071) and actual torque (0x6077) are in
//! per-mille of the rated torque 0x6076 (read from the drive, in mN·m).

use serde::{Deserialize, Serialize};
use std::f64::consts::TAU;

/// Unit of the drive's velocity actual value (0x606C).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VelocityUnit {
    /// Encoder counts per second.
    CountsPerSecond,
    /// Shaft revolutions per minute (EPOS4, many others by default).
    Rpm,
}

/// One value for both fingers, or `[right, left]` (j = 0, 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PerFinger<T> {
    /// The same for both fingers.
    Both(T),
    /// `[finger 0 (right), finger 1 (left)]`.
    Each([T; 2]),
}

impl<T: Copy> PerFinger<T> {
    /// Finger j's value (j = 0 right, 1 left).
    pub fn get(&self, j: usize) -> T {
        match self {
            PerFinger::Both(v) => *v,
            PerFinger::Each(v) => v[j.min(1)],
        }
    }
}

/// `[drive.transmission]`: the mechanics of both fingers; gear, lever and
/// encoder alike, `direction` and `open_position_m` per finger (a scalar
/// means both), since mirrored fingers move opposite ways along x.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransmissionConfig {
    /// Pinion pitch radius [m] (rack and pinion). Exactly one of this and
    /// `screw_lead_m`.
    #[serde(default)]
    pub pinion_radius_m: Option<f64>,
    /// Lead-screw lead [m per screw revolution].
    #[serde(default)]
    pub screw_lead_m: Option<f64>,
    /// Shaft revolutions per pinion/screw revolution (≥ 1 for a reducer).
    pub gear_ratio: f64,
    /// Mechanical efficiency in the driving direction, (0, 1].
    pub efficiency: f64,
    /// +1 if positive shaft rotation moves the fingertip towards +x, −1
    /// otherwise; one value or `[right, left]`.
    pub direction: PerFinger<i8>,
    /// Fingertip position [m] at shaft angle zero (where the encoder is
    /// zeroed, normally open: `gripper.x_init`); one value or `[right, left]`.
    pub open_position_m: PerFinger<f64>,
    /// Encoder counts per shaft revolution (0x6064 units).
    pub counts_per_rev: u32,
    /// Unit of the velocity actual value.
    pub velocity_unit: VelocityUnit,
}

impl TransmissionConfig {
    /// Finger j's transmission (j = 0 right, 1 left).
    pub fn finger(&self, j: usize) -> DriveTransmission {
        DriveTransmission {
            pinion_radius_m: self.pinion_radius_m,
            screw_lead_m: self.screw_lead_m,
            gear_ratio: self.gear_ratio,
            efficiency: self.efficiency,
            direction: self.direction.get(j),
            open_position_m: self.open_position_m.get(j),
            counts_per_rev: self.counts_per_rev,
            velocity_unit: self.velocity_unit,
        }
    }

    /// Both fingers' transmissions.
    pub fn fingers(&self) -> [DriveTransmission; 2] {
        [self.finger(0), self.finger(1)]
    }

    /// Check every key of both fingers; the error names the first bad one.
    pub fn validate(&self) -> Result<(), TransmissionError> {
        self.finger(0).validate()?;
        self.finger(1).validate()
    }
}

/// The mechanics of one finger's drive (see the module text for the signs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriveTransmission {
    /// Pinion pitch radius [m] (rack and pinion). Exactly one of this and
    /// `screw_lead_m`.
    #[serde(default)]
    pub pinion_radius_m: Option<f64>,
    /// Lead-screw lead [m per screw revolution].
    #[serde(default)]
    pub screw_lead_m: Option<f64>,
    /// Shaft revolutions per pinion/screw revolution (≥ 1 for a reducer).
    pub gear_ratio: f64,
    /// Mechanical efficiency of gear and rack/screw in the driving direction, (0, 1].
    pub efficiency: f64,
    /// +1 if positive shaft rotation moves the fingertip towards +x, −1 otherwise.
    pub direction: i8,
    /// Fingertip position [m] at shaft angle zero (the open position where
    /// the encoder is zeroed).
    pub open_position_m: f64,
    /// Encoder counts per shaft revolution (0x6064 units).
    pub counts_per_rev: u32,
    /// Unit of the velocity actual value.
    pub velocity_unit: VelocityUnit,
}

/// Why a transmission configuration was refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum TransmissionError {
    /// Neither or both of the mechanisms given.
    #[error("drive.transmission: give exactly one of pinion_radius_m and screw_lead_m")]
    Mechanism,
    /// A length/ratio that must be finite and positive is not.
    #[error("drive.transmission.{key} = {value}: must be finite and > 0")]
    NotPositive {
        /// Key.
        key: &'static str,
        /// Value given.
        value: f64,
    },
    /// Efficiency outside (0, 1].
    #[error("drive.transmission.efficiency = {0}: must be in (0, 1]")]
    Efficiency(f64),
    /// Direction not ±1.
    #[error("drive.transmission.direction = {0}: must be 1 or -1")]
    Direction(i8),
    /// Open position not finite.
    #[error("drive.transmission.open_position_m = {0}: must be finite")]
    OpenPosition(f64),
    /// Zero encoder resolution.
    #[error("drive.transmission.counts_per_rev = 0: must be > 0")]
    Counts,
}

/// A value could not be expressed in the drive's units.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum UnitError {
    /// NaN or infinite input.
    #[error("{0}: not finite")]
    NotFinite(&'static str),
    /// Outside what the wire field can carry.
    #[error("{0}: outside the wire range")]
    OutOfRange(&'static str),
}

impl DriveTransmission {
    /// Check every key; the error names the first bad one.
    pub fn validate(&self) -> Result<(), TransmissionError> {
        let pos = |key, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(TransmissionError::NotPositive { key, value: v })
            }
        };
        match (self.pinion_radius_m, self.screw_lead_m) {
            (Some(r), None) => pos("pinion_radius_m", r)?,
            (None, Some(l)) => pos("screw_lead_m", l)?,
            _ => return Err(TransmissionError::Mechanism),
        }
        pos("gear_ratio", self.gear_ratio)?;
        if !(self.efficiency > 0.0 && self.efficiency <= 1.0) {
            return Err(TransmissionError::Efficiency(self.efficiency));
        }
        if self.direction != 1 && self.direction != -1 {
            return Err(TransmissionError::Direction(self.direction));
        }
        if !self.open_position_m.is_finite() {
            return Err(TransmissionError::OpenPosition(self.open_position_m));
        }
        if self.counts_per_rev == 0 {
            return Err(TransmissionError::Counts);
        }
        Ok(())
    }

    /// Lever k [m per shaft radian]. Call on a validated config.
    pub fn lever(&self) -> f64 {
        let per_rev = match (self.pinion_radius_m, self.screw_lead_m) {
            (Some(r), _) => r * TAU,
            (None, Some(l)) => l,
            (None, None) => 0.0,
        };
        per_rev / (TAU * self.gear_ratio)
    }

    fn dir(&self) -> f64 {
        f64::from(self.direction)
    }

    /// Shaft torque [N·m] for fingertip force `force` [N].
    pub fn force_to_torque(&self, force: f64) -> f64 {
        self.dir() * force * self.lever() / self.efficiency
    }

    /// Fingertip force [N] from shaft torque [N·m].
    pub fn torque_to_force(&self, torque: f64) -> f64 {
        self.dir() * torque * self.efficiency / self.lever()
    }

    /// Shaft angle [rad] for fingertip position [m].
    pub fn position_to_angle(&self, x: f64) -> f64 {
        self.dir() * (x - self.open_position_m) / self.lever()
    }

    /// Fingertip position [m] for shaft angle [rad].
    pub fn angle_to_position(&self, theta: f64) -> f64 {
        self.open_position_m + self.dir() * self.lever() * theta
    }

    /// Fingertip velocity [m/s] for shaft speed [rad/s].
    pub fn angular_to_velocity(&self, omega: f64) -> f64 {
        self.dir() * self.lever() * omega
    }

    /// Shaft speed [rad/s] for fingertip velocity [m/s].
    pub fn velocity_to_angular(&self, v: f64) -> f64 {
        self.dir() * v / self.lever()
    }

    /// Shaft stiffness [N·m/rad] for fingertip stiffness K [N/m].
    pub fn stiffness_to_shaft(&self, k: f64) -> f64 {
        k * self.lever() * self.lever()
    }

    /// Shaft damping [N·m·s/rad] for fingertip damping D [N·s/m].
    pub fn damping_to_shaft(&self, d: f64) -> f64 {
        d * self.lever() * self.lever()
    }

    /// Fingertip position [m] from encoder counts (0x6064).
    pub fn counts_to_position(&self, counts: i32) -> f64 {
        self.angle_to_position(f64::from(counts) * TAU / f64::from(self.counts_per_rev))
    }

    /// Encoder counts for fingertip position [m], refused outside i32.
    pub fn position_to_counts(&self, x: f64) -> Result<i32, UnitError> {
        if !x.is_finite() {
            return Err(UnitError::NotFinite("position"));
        }
        let c = (self.position_to_angle(x) / TAU * f64::from(self.counts_per_rev)).round();
        to_i32(c, "position")
    }

    /// Fingertip velocity [m/s] from the drive's velocity actual value (0x606C).
    pub fn drive_velocity_to_velocity(&self, raw: i32) -> f64 {
        let rev_per_s = match self.velocity_unit {
            VelocityUnit::CountsPerSecond => f64::from(raw) / f64::from(self.counts_per_rev),
            VelocityUnit::Rpm => f64::from(raw) / 60.0,
        };
        self.angular_to_velocity(rev_per_s * TAU)
    }

    /// The drive's velocity value for fingertip velocity [m/s].
    pub fn velocity_to_drive_velocity(&self, v: f64) -> Result<i32, UnitError> {
        if !v.is_finite() {
            return Err(UnitError::NotFinite("velocity"));
        }
        let rev_per_s = self.velocity_to_angular(v) / TAU;
        let raw = match self.velocity_unit {
            VelocityUnit::CountsPerSecond => rev_per_s * f64::from(self.counts_per_rev),
            VelocityUnit::Rpm => rev_per_s * 60.0,
        };
        to_i32(raw.round(), "velocity")
    }
}

fn to_i32(v: f64, what: &'static str) -> Result<i32, UnitError> {
    // Compared as floats before the cast, so nothing wraps.
    if v >= f64::from(i32::MIN) && v <= f64::from(i32::MAX) {
        Ok(v as i32)
    } else {
        Err(UnitError::OutOfRange(what))
    }
}

/// Shaft torque [N·m] → CiA 402 per-mille of rated torque (0x6071), refused
/// beyond `limit_permille` (the configured torque limit, ≤ i16::MAX).
pub fn torque_to_permille(
    torque: f64,
    rated_nm: f64,
    limit_permille: u16,
) -> Result<i16, UnitError> {
    if !torque.is_finite() {
        return Err(UnitError::NotFinite("target torque"));
    }
    if !(rated_nm.is_finite() && rated_nm > 0.0) {
        return Err(UnitError::OutOfRange("rated torque"));
    }
    let pm = (torque / rated_nm * 1000.0).round();
    let lim = f64::from(limit_permille.min(i16::MAX as u16));
    if pm.abs() > lim {
        return Err(UnitError::OutOfRange("target torque"));
    }
    Ok(pm as i16)
}

/// CiA 402 per-mille of rated torque (0x6077) → shaft torque [N·m].
pub fn permille_to_torque(permille: i16, rated_nm: f64) -> f64 {
    f64::from(permille) * rated_nm / 1000.0
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use proptest::prelude::*;

    pub(crate) fn rack() -> DriveTransmission {
        DriveTransmission {
            pinion_radius_m: Some(0.01),
            screw_lead_m: None,
            gear_ratio: 20.0,
            efficiency: 0.8,
            direction: -1,
            open_position_m: 0.05,
            counts_per_rev: 4096,
            velocity_unit: VelocityUnit::Rpm,
        }
    }

    #[test]
    fn rack_numbers() {
        let t = rack();
        t.validate().unwrap();
        assert!((t.lever() - 0.0005).abs() < 1e-15);
        // 10 N through k = 0.5 mm/rad at η = 0.8: 6.25 mN·m, sign flipped.
        assert!((t.force_to_torque(10.0) + 0.00625).abs() < 1e-12);
        // One shaft revolution = 2π · 0.5 mm ≈ 3.14 mm, closing is negative rotation.
        assert!((t.counts_to_position(-4096) - (0.05 + TAU * 0.0005)).abs() < 1e-12);
        assert_eq!(t.position_to_counts(0.05).unwrap(), 0);
        // 60 rpm = 1 rev/s = 2π rad/s → 3.14 mm/s.
        assert!((t.drive_velocity_to_velocity(-60) - TAU * 0.0005).abs() < 1e-12);
    }

    #[test]
    fn lead_screw_lever() {
        let t = DriveTransmission {
            pinion_radius_m: None,
            screw_lead_m: Some(0.002),
            gear_ratio: 1.0,
            ..rack()
        };
        t.validate().unwrap();
        assert!((t.lever() - 0.002 / TAU).abs() < 1e-15);
    }

    #[test]
    fn bad_configs_name_their_key() {
        let both = DriveTransmission {
            screw_lead_m: Some(0.001),
            ..rack()
        };
        assert_eq!(both.validate(), Err(TransmissionError::Mechanism));
        let neither = DriveTransmission {
            pinion_radius_m: None,
            ..rack()
        };
        assert_eq!(neither.validate(), Err(TransmissionError::Mechanism));
        let g = DriveTransmission {
            gear_ratio: f64::NAN,
            ..rack()
        };
        assert!(matches!(
            g.validate(),
            Err(TransmissionError::NotPositive {
                key: "gear_ratio",
                ..
            })
        ));
        let e = DriveTransmission {
            efficiency: 1.2,
            ..rack()
        };
        assert_eq!(e.validate(), Err(TransmissionError::Efficiency(1.2)));
        let d = DriveTransmission {
            direction: 0,
            ..rack()
        };
        assert_eq!(d.validate(), Err(TransmissionError::Direction(0)));
        let c = DriveTransmission {
            counts_per_rev: 0,
            ..rack()
        };
        assert_eq!(c.validate(), Err(TransmissionError::Counts));
        assert!(e.validate().unwrap_err().to_string().contains("efficiency"));
    }

    #[test]
    fn toml_is_strict() {
        let ok: DriveTransmission = toml::from_str(
            "pinion_radius_m = 0.01\ngear_ratio = 20.0\nefficiency = 0.8\ndirection = -1\n\
             open_position_m = 0.05\ncounts_per_rev = 4096\nvelocity_unit = \"rpm\"\n",
        )
        .unwrap();
        assert_eq!(ok, rack());
        let unknown = toml::from_str::<DriveTransmission>(
            "pinion_radius_m = 0.01\ngear_ratio = 20.0\nefficiency = 0.8\ndirection = -1\n\
             open_position_m = 0.05\ncounts_per_rev = 4096\nvelocity_unit = \"rpm\"\nratio = 3\n",
        );
        assert!(unknown.unwrap_err().to_string().contains("ratio"));
    }

    #[test]
    fn direction_and_open_position_are_per_finger_or_shared() {
        let base = "pinion_radius_m = 0.01\ngear_ratio = 20.0\nefficiency = 0.8\n\
             counts_per_rev = 4096\nvelocity_unit = \"rpm\"\n";
        let both: TransmissionConfig =
            toml::from_str(&format!("{base}direction = -1\nopen_position_m = 0.05\n")).unwrap();
        assert_eq!(both.fingers(), [rack(), rack()]);
        let each: TransmissionConfig = toml::from_str(&format!(
            "{base}direction = [-1, 1]\nopen_position_m = [0.11, -0.11]\n"
        ))
        .unwrap();
        each.validate().unwrap();
        let [r, l] = each.fingers();
        assert_eq!((r.direction, r.open_position_m), (-1, 0.11));
        assert_eq!((l.direction, l.open_position_m), (1, -0.11));
        // Mirrored: the same shaft rotation closes both fingers (the right
        // one towards -x, the left towards +x), and the same torque pushes
        // both towards the middle.
        let theta = 1.0;
        assert!(r.angle_to_position(theta) < 0.11 && l.angle_to_position(theta) > -0.11);
        assert!(r.torque_to_force(0.1) < 0.0 && l.torque_to_force(0.1) > 0.0);
        // Each finger's keys are checked.
        let bad: TransmissionConfig = toml::from_str(&format!(
            "{base}direction = [1, 0]\nopen_position_m = 0.0\n"
        ))
        .unwrap();
        assert_eq!(bad.validate(), Err(TransmissionError::Direction(0)));
        assert!(toml::from_str::<TransmissionConfig>(&format!(
            "{base}direction = [1, 1, 1]\nopen_position_m = 0.0\n"
        ))
        .is_err());
    }

    #[test]
    fn permille_limits() {
        assert_eq!(torque_to_permille(0.05, 0.1, 1000), Ok(500));
        assert_eq!(
            torque_to_permille(0.2, 0.1, 1500),
            Err(UnitError::OutOfRange("target torque"))
        );
        assert!(torque_to_permille(f64::NAN, 0.1, 1000).is_err());
        assert!(torque_to_permille(0.0, 0.0, 1000).is_err());
        assert!(torque_to_permille(1e300, 0.1, u16::MAX).is_err());
        assert!((permille_to_torque(-250, 0.2) + 0.05).abs() < 1e-15);
    }

    proptest! {
        #[test]
        fn force_torque_round_trip(f in -100.0f64..100.0) {
            let t = rack();
            prop_assert!((t.torque_to_force(t.force_to_torque(f)) - f).abs() < 1e-9 * f.abs().max(1.0));
        }

        #[test]
        fn position_counts_round_trip(x in -0.2f64..0.2) {
            let t = rack();
            let c = t.position_to_counts(x).unwrap();
            // one count is 2π·k/4096 ≈ 0.77 µm.
            prop_assert!((t.counts_to_position(c) - x).abs() <= TAU * t.lever() / 4096.0);
        }

        #[test]
        fn counts_never_wrap(x in proptest::num::f64::ANY) {
            let t = rack();
            if let Ok(c) = t.position_to_counts(x) {
                prop_assert!((t.counts_to_position(c) - x).abs() < 1e-3);
            }
        }
    }
}
