//! The `[gripper]`, `[sensor]` and `[object]` sections: the physical
//! quantities of Table I and the sensor and object models, owned by the
//! plant and assembled into [`crate::config::Config`].

use crate::config::check::{Rule, Scope};
use serde::{Deserialize, Serialize};

/// Physical quantities of the gripper (Table I).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GripperConfig {
    /// m_j: mass of each finger [kg] (eq. 1).
    pub finger_mass: f64,
    /// x_init,j: initial (open) fingertip positions [m]; finger 1 is the right finger (+x).
    pub x_init: [f64; 2],
    /// Lower travel limit of each finger [m].
    pub travel_min: [f64; 2],
    /// Upper travel limit of each finger [m].
    pub travel_max: [f64; 2],
}

impl Default for GripperConfig {
    fn default() -> Self {
        Self {
            finger_mass: 0.5,
            x_init: [0.11, -0.11],
            travel_min: [-0.05, -0.13],
            travel_max: [0.13, 0.05],
        }
    }
}

/// Which O-RLI output model the simulated sensor uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RliModel {
    /// ξ = a·exp(c·l) (eq. 14), the paper's simulation model.
    Exponential,
    /// ξ = G·α·ψ / (l + l_0)^n (eq. 7).
    Power,
}

/// Fingertip sensor models (eqs. 7, 14) and O-ToF range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    /// O-RLI model used by the plant.
    pub rli_model: RliModel,
    /// a of eq. 14 (> 0).
    pub rli_a: f64,
    /// c of eq. 14 (< 0) [1/m].
    pub rli_c: f64,
    /// Sinkage beyond which ξ stops rising (end of the modelling range) [m].
    pub rli_saturation_sinkage: f64,
    /// G_ξ·α·ψ of eq. 7.
    pub power_gain: f64,
    /// l_0 of eq. 7 [m] (must exceed the saturation sinkage).
    pub power_l0: f64,
    /// n of eq. 7.
    pub power_n: f64,
    /// O-ToF minimum detectable distance [m]; closer reads as this value with a flag.
    pub tof_min: f64,
    /// O-ToF maximum range [m]; farther is reported out of range.
    pub tof_max: f64,
    /// Standard deviation of multiplicative O-RLI noise (relative, 0 = none).
    pub rli_noise: f64,
    /// Standard deviation of additive O-ToF noise [m] (0 = none).
    pub tof_noise: f64,
    /// Seed of the noise generator (deterministic runs).
    pub noise_seed: u64,
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self {
            rli_model: RliModel::Exponential,
            rli_a: 1.4984,
            rli_c: -62.9326,
            rli_saturation_sinkage: 0.01,
            power_gain: 1.0e-4,
            power_l0: 0.012,
            power_n: 2.0,
            tof_min: 0.0,
            tof_max: 0.2,
            rli_noise: 0.0,
            tof_noise: 0.0,
            noise_seed: 1,
        }
    }
}

/// The grasped object: a massless elastic body (eq. 13, Table I).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObjectConfig {
    /// K: object stiffness [N/m].
    pub stiffness: f64,
    /// W: rest width [m].
    pub width: f64,
    /// x_m: centre of the object before contact [m].
    pub center: f64,
}

impl Default for ObjectConfig {
    fn default() -> Self {
        Self {
            stiffness: 100.0,
            width: 0.06,
            center: 0.03,
        }
    }
}

impl GripperConfig {
    /// Checks the `[gripper]` keys.
    pub fn check(&self, c: &mut Scope<'_>) {
        let g = self;
        c.num("finger_mass", g.finger_mass, Rule::Positive);
        c.pair("x_init", g.x_init, Rule::Finite);
        c.pair("travel_min", g.travel_min, Rule::Finite);
        c.pair("travel_max", g.travel_max, Rule::Finite);
        if g.x_init[0] <= g.x_init[1] {
            c.fail(
                "x_init",
                format!("{:?}", g.x_init),
                "[x1, x2] with x1 > x2 (finger 1 is the right finger)",
            );
        }
        for j in 0..2 {
            if g.travel_min[j].partial_cmp(&g.travel_max[j]) != Some(std::cmp::Ordering::Less) {
                c.fail(
                    &format!("travel_max[{j}]"),
                    g.travel_max[j],
                    "greater than gripper.travel_min",
                );
            }
            if !(g.travel_min[j] <= g.x_init[j] && g.x_init[j] <= g.travel_max[j]) {
                c.fail(
                    &format!("x_init[{j}]"),
                    g.x_init[j],
                    "within [travel_min, travel_max] of that finger",
                );
            }
        }
    }
}

impl SensorConfig {
    /// Checks the `[sensor]` keys.
    pub fn check(&self, c: &mut Scope<'_>) {
        use Rule::*;
        let n = self;
        c.nums(&[
            ("rli_a", n.rli_a, Positive),
            ("rli_c", n.rli_c, Negative),
            (
                "rli_saturation_sinkage",
                n.rli_saturation_sinkage,
                NonNegative,
            ),
            ("power_gain", n.power_gain, Positive),
            ("power_l0", n.power_l0, Positive),
            ("power_n", n.power_n, Positive),
        ]);
        if n.rli_model == RliModel::Power && n.power_l0 <= n.rli_saturation_sinkage {
            c.fail(
                "power_l0",
                n.power_l0,
                "greater than sensor.rli_saturation_sinkage for the power model",
            );
        }
        c.num("tof_min", n.tof_min, NonNegative);
        c.num("tof_max", n.tof_max, Positive);
        if n.tof_min.is_finite() && n.tof_max.is_finite() && n.tof_max <= n.tof_min {
            c.fail("tof_max", n.tof_max, "greater than sensor.tof_min");
        }
        c.num("rli_noise", n.rli_noise, NonNegative);
        c.num("tof_noise", n.tof_noise, NonNegative);
    }
}

impl ObjectConfig {
    /// Checks the `[object]` keys.
    pub fn check(&self, c: &mut Scope<'_>) {
        c.num("stiffness", self.stiffness, Rule::Positive);
        c.num("width", self.width, Rule::Positive);
        c.num("center", self.center, Rule::Finite);
    }
}

/// The sections the simulated gripper is built from: `[gripper]`,
/// `[object]`, `[sensor]`, the control period [s] its substeps divide and
/// `sim.substeps`. [`crate::config::Config`] converts into it.
#[derive(Debug, Clone, Copy)]
pub struct PlantSections<'a> {
    /// `[gripper]`.
    pub gripper: &'a GripperConfig,
    /// `[object]`.
    pub object: &'a ObjectConfig,
    /// `[sensor]`.
    pub sensor: &'a SensorConfig,
    /// `control.period` [s].
    pub period: f64,
    /// `sim.substeps`: RK4 substeps per control period.
    pub substeps: u32,
}
