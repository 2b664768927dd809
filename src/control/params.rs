//! The controller's fixed parameters ([`Params`]), derived once from its
//! configuration sections; the symbols are the paper's (Table II).

use super::config::ControlSections;
use super::plausibility::PlausibilityParams;
use super::vdyn::VParams;

/// Per-grasp gains an operator may choose (validated by the caller).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspGains {
    /// F_d: desired static grasp force [N] (eq. 12).
    pub f_d: f64,
    /// D_pd: deformation suppression gain [N·s] (eq. 6).
    pub d_pd: f64,
}

/// Fixed parameters of the controller, derived from its configuration sections.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Params {
    /// `control.period` [s]: the step length the parameters were checked
    /// stable at ([`super::stability`]); the steps use the sample times.
    pub period: f64,
    /// m_j [kg] (eq. 11).
    pub m: f64,
    /// Virtual dynamics 2 (eq. 2).
    pub vd2: VParams,
    /// Virtual dynamics 1 (eq. 4).
    pub vd1: VParams,
    /// Virtual dynamics A (eq. 10; K = 0).
    pub vda: VParams,
    /// K_s [N].
    pub k_s: f64,
    /// D_p1, D_p2 [N·s].
    pub d_p: [f64; 2],
    /// ζ_i (eq. 11).
    pub zeta: f64,
    /// ε [m] (eq. 6).
    pub epsilon: f64,
    /// Tolerance added to ε [m].
    pub epsilon_tolerance: f64,
    /// Hysteresis of the latched contact gate [m].
    pub gate_hysteresis: f64,
    /// K_i floor [N/m].
    pub k_i_floor: f64,
    /// |u_j| limit [N].
    pub force_limit: f64,
    /// ξ floor before ln.
    pub xi_floor: f64,
    /// |ξ̇/ξ| bound [1/s].
    pub max_log_rate: f64,
    /// Longest integrated interval [s].
    pub max_sample_gap: f64,
    /// Default gains.
    pub gains: GraspGains,
    /// Sample plausibility bounds.
    pub plaus: PlausibilityParams,
}

impl Params {
    /// From validated sections (a `&Config` converts into them).
    pub fn from_config<'a>(c: impl Into<ControlSections<'a>>) -> Self {
        let c = c.into();
        let k = c.control;
        let (s, i, d) = (&k.simultaneous_contact, &k.impact_reduction, &k.deformation);
        Self {
            period: k.period,
            m: c.gripper.finger_mass,
            vd2: VParams {
                m: s.m_a2,
                d: s.d_a2,
                k: s.k_a2,
            },
            vd1: VParams {
                m: i.m_a1,
                d: i.d_a1,
                k: i.k_a1,
            },
            vda: VParams {
                m: d.m_aa,
                d: d.d_aa,
                k: 0.0,
            },
            k_s: s.k_s,
            d_p: i.d_p,
            zeta: d.zeta,
            epsilon: d.epsilon,
            epsilon_tolerance: k.epsilon_tolerance,
            gate_hysteresis: d.gate_hysteresis,
            k_i_floor: d.k_i_floor,
            force_limit: k.force_limit,
            xi_floor: k.xi_floor,
            max_log_rate: k.max_log_rate,
            max_sample_gap: k.max_sample_gap,
            gains: GraspGains {
                f_d: d.f_d,
                d_pd: d.d_pd,
            },
            plaus: PlausibilityParams::from_config(c),
        }
    }
}
