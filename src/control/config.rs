//! The `[control]` section: the controller's period, limits and the gains
//! of the paper's Table II, owned by the controller and assembled into
//! [`crate::config::Config`].

use crate::config::check::{Rule, Scope};
use crate::config::duration::Millis;
use crate::plant::config::{GripperConfig, SensorConfig};
use serde::{Deserialize, Serialize};

/// Virtual dynamics 2: simultaneous contact (eqs. 2–3, Table II).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimultaneousContactConfig {
    /// M_a,2 [kg].
    pub m_a2: f64,
    /// D_a,2 [N·s/m].
    pub d_a2: f64,
    /// K_a,2 [N/m].
    pub k_a2: f64,
    /// K_s: gain of f_s = K_s tanh((ξ1−ξ2)/(ξ1+ξ2)) [N].
    pub k_s: f64,
}

impl Default for SimultaneousContactConfig {
    fn default() -> Self {
        Self {
            m_a2: 1.0,
            d_a2: 12.0,
            k_a2: 36.0,
            k_s: 3.0,
        }
    }
}

/// Virtual dynamics 1: impact reduction (eq. 4, Table II).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImpactReductionConfig {
    /// M_a,1 [kg].
    pub m_a1: f64,
    /// D_a,1 [N·s/m].
    pub d_a1: f64,
    /// K_a,1 [N/m].
    pub k_a1: f64,
    /// D_p1, D_p2: gains of f_pj = D_pj ξ̇_j/ξ_j [N·s]; + for the right finger, − for the left.
    pub d_p: [f64; 2],
}

impl Default for ImpactReductionConfig {
    fn default() -> Self {
        Self {
            m_a1: 1.0,
            d_a1: 10.0,
            k_a1: 25.0,
            d_p: [0.3, -0.3],
        }
    }
}

/// Layer A: stiffness adaptation for deformation suppression (eqs. 6, 10–12, Table II).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeformationConfig {
    /// M_a,A (eq. 10). The paper prints "kg"; with K_i in N/m and f_pd in N
    /// (eq. 6: N·s × 1/s), eq. 10 is dimensionally right with M_a,A in
    /// N·s²/(N/m) = m·s² (numerically the paper's 1).
    pub m_aa: f64,
    /// D_a,A (eq. 10). The paper prints "N·s/m"; eq. 10 needs
    /// N/(N/(m·s)) = m·s (numerically the paper's 10).
    pub d_aa: f64,
    /// F_d: desired grasping force at static equilibrium [N] (eq. 12).
    pub f_d: f64,
    /// ζ_i: damping ratio of the impedance law (eq. 11).
    pub zeta: f64,
    /// ε: contact threshold on l_1 + l_2 [m] (eq. 6).
    pub epsilon: f64,
    /// D_pd: gain of the virtual force f_pd [N·s] (eq. 6). 0 disables adaptation.
    pub d_pd: f64,
    /// Lowest K_i the adaptation may reach [N/m]; K_i never exceeds K_i,init.
    /// A bound holds K_i without losing what it cut off: the impulse beyond it
    /// is kept, so an opposite impulse later first pays it back.
    pub k_i_floor: f64,
    /// Once open, the contact gate of eq. 6 closes only when both O-ToF read
    /// l₁ + l₂ > ε + this [m]; an invalid (out-of-range) reading never closes it.
    pub gate_hysteresis: f64,
}

impl Default for DeformationConfig {
    fn default() -> Self {
        Self {
            m_aa: 1.0,
            d_aa: 10.0,
            f_d: 5.0,
            zeta: 1.0,
            epsilon: 0.005,
            d_pd: 900.0,
            k_i_floor: 1.0,
            gate_hysteresis: 0.005,
        }
    }
}

/// Controller settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Nominal control period [s] (1 kHz). Derivatives use sample times, not this.
    pub period: f64,
    /// |u_j| is clamped to this [N].
    pub force_limit: f64,
    /// ξ below this is treated as this value before taking ln ξ (keeps ξ̇/ξ finite).
    pub xi_floor: f64,
    /// Tolerance on the ε comparison of eq. 6 [m], absorbing O-ToF quantisation.
    pub epsilon_tolerance: f64,
    /// Sanity bound on |ξ̇/ξ| [1/s]; a physical grasp stays far below it
    /// (|c|·|l̇| ≈ 63·0.1 in the paper's runs). A change beyond it is spread
    /// over the following samples, never dropped (the sample gate rejects
    /// glitches before this).
    pub max_log_rate: f64,
    /// Longest sample interval integrated in one step [s]; a longer gap is
    /// integrated as this (the daemon faults on such gaps anyway).
    pub max_sample_gap: f64,
    /// Virtual dynamics 2.
    pub simultaneous_contact: SimultaneousContactConfig,
    /// Virtual dynamics 1.
    pub impact_reduction: ImpactReductionConfig,
    /// Layer A.
    pub deformation: DeformationConfig,
    /// Sample plausibility and stuck-sensor detection.
    pub plausibility: PlausibilityConfig,
}

/// Sample plausibility in front of the controller and stuck-sensor detection
/// (`src/control/plausibility.rs`, docs/robustness.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlausibilityConfig {
    /// Off: every finite sample reaches the controller as it is (comparison runs).
    pub enabled: bool,
    /// Allowed |Δ ln ξ| between accepted samples beyond what motion explains
    /// [1] (0.1 ≈ 10 %; 1 % sensor noise is 0.014 between two samples).
    pub xi_band: f64,
    /// Allowed |Δl| beyond what motion explains [m].
    pub l_band: f64,
    /// Margin on the sensor model's steepest d ln ξ/dl [1].
    pub slope_margin: f64,
    /// Speed of the object surface the encoders do not see [m/s].
    pub surface_speed: f64,
    /// Largest plausible finger speed |ẋ_j| [m/s].
    pub v_max: f64,
    /// Encoder positions beyond the travel limits by more than this are implausible [m].
    pub travel_margin: f64,
    /// An O-ToF reading above `sensor.tof_min` + this is informative [m].
    pub l_margin: f64,
    /// Cross-check mismatch that makes a sensor stuck [m].
    pub stuck_distance: f64,
    /// Time the filtered mismatch must stay above it [ms].
    pub stuck_time_ms: Millis,
    /// Time constant of the mismatch filter [ms].
    pub filter_ms: Millis,
    /// A ξ or l held (implausible) for longer than this during a grasp is a
    /// sensor fault [ms].
    pub max_hold_ms: f64,
}

impl Default for PlausibilityConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            xi_band: 0.1,
            l_band: 0.005,
            slope_margin: 2.0,
            surface_speed: 0.1,
            v_max: 2.0,
            travel_margin: 0.05,
            l_margin: 0.001,
            stuck_distance: 0.002,
            stuck_time_ms: Millis::new(5.0),
            filter_ms: Millis::new(5.0),
            max_hold_ms: 150.0,
        }
    }
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self {
            period: 0.001,
            force_limit: 50.0,
            xi_floor: 1e-6,
            epsilon_tolerance: 1e-6,
            max_log_rate: 1000.0,
            max_sample_gap: 0.02,
            simultaneous_contact: SimultaneousContactConfig::default(),
            impact_reduction: ImpactReductionConfig::default(),
            deformation: DeformationConfig::default(),
            plausibility: PlausibilityConfig::default(),
        }
    }
}

impl ControlConfig {
    /// Checks the `[control]` keys on their own; the bounds against other
    /// sections and the stability of the controller objects at `period` are
    /// [`crate::config::Config`]'s.
    pub fn check(&self, c: &mut Scope<'_>) {
        use Rule::*;
        let k = self;
        c.num("period", k.period, Positive);
        // The loop runs at this period: the loop's own bounds start at
        // 50 µs (`rt::config::MIN_PERIOD_NS`), so a shorter one is refused
        // here, against the key the user wrote.
        if k.period.is_finite() && !(5e-5..=0.1).contains(&k.period) {
            c.fail("period", k.period, "between 5e-5 and 0.1 s");
        }
        c.num("force_limit", k.force_limit, Positive);
        if k.force_limit.is_finite() && k.force_limit > crate::can::spec::CMD_FORCE.max() {
            c.fail(
                "force_limit",
                k.force_limit,
                // CMD_FORCE.max(): raw ±32 500 × 2 mN (the test checks they agree).
                "at most 65 N (the range of MotorCommand.ForceSetpoint: raw ±32500 × 2 mN)",
            );
        }
        c.nums(&[
            ("xi_floor", k.xi_floor, Positive),
            ("epsilon_tolerance", k.epsilon_tolerance, NonNegative),
            ("max_log_rate", k.max_log_rate, Positive),
            ("max_sample_gap", k.max_sample_gap, Positive),
        ]);
        if k.max_sample_gap.is_finite() && k.period.is_finite() && k.max_sample_gap < k.period {
            c.fail(
                "max_sample_gap",
                k.max_sample_gap,
                "at least control.period",
            );
        }
        let s = &k.simultaneous_contact;
        let mut sc = c.scope("simultaneous_contact");
        sc.nums(&[
            ("m_a2", s.m_a2, Positive),
            ("d_a2", s.d_a2, NonNegative),
            ("k_a2", s.k_a2, NonNegative),
            ("k_s", s.k_s, NonNegative),
        ]);
        let i = &k.impact_reduction;
        let mut ir = c.scope("impact_reduction");
        ir.nums(&[
            ("m_a1", i.m_a1, Positive),
            ("d_a1", i.d_a1, NonNegative),
            ("k_a1", i.k_a1, NonNegative),
        ]);
        ir.pair("d_p", i.d_p, Finite);
        if i.d_p[0] < 0.0 || i.d_p[1] > 0.0 {
            ir.fail(
                "d_p",
                format!("{:?}", i.d_p),
                "[D_p1 >= 0, D_p2 <= 0] (each brakes its own finger's approach)",
            );
        }
        let d = &k.deformation;
        let mut de = c.scope("deformation");
        de.nums(&[
            ("m_aa", d.m_aa, Positive),
            ("d_aa", d.d_aa, Positive),
            ("f_d", d.f_d, Positive),
            ("zeta", d.zeta, Positive),
            ("epsilon", d.epsilon, NonNegative),
            ("d_pd", d.d_pd, NonNegative),
            ("k_i_floor", d.k_i_floor, Positive),
            ("gate_hysteresis", d.gate_hysteresis, NonNegative),
        ]);
        let q = &k.plausibility;
        let mut pl = c.scope("plausibility");
        for (key, v) in [
            ("xi_band", q.xi_band),
            ("l_band", q.l_band),
            ("surface_speed", q.surface_speed),
            ("travel_margin", q.travel_margin),
            ("l_margin", q.l_margin),
            ("stuck_time_ms", q.stuck_time_ms.ms()),
        ] {
            pl.num(key, v, NonNegative);
        }
        for (key, v) in [
            ("slope_margin", q.slope_margin),
            ("v_max", q.v_max),
            ("stuck_distance", q.stuck_distance),
            ("filter_ms", q.filter_ms.ms()),
            ("max_hold_ms", q.max_hold_ms),
        ] {
            pl.num(key, v, Positive);
        }
    }
}

/// The sections the controller is built from: its own `[control]`, the
/// finger mass and travel of `[gripper]` and the sensor model (for the
/// plausibility slope). [`crate::config::Config`] converts into it.
#[derive(Debug, Clone, Copy)]
pub struct ControlSections<'a> {
    /// `[control]`.
    pub control: &'a ControlConfig,
    /// `[gripper]`.
    pub gripper: &'a GripperConfig,
    /// `[sensor]`.
    pub sensor: &'a SensorConfig,
}
