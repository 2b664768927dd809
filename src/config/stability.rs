//! Whether the controller objects are stable at `control.period`: the
//! check that names the parameter to change (`crate::control::stability`
//! does the mathematics; docs/config.md, "Stability").

use super::check::{Rule, Scope};
use super::{Config, ControlConfig, GripperConfig, SafetyConfig};
use crate::control::stability::{self, Instability, Short};
use crate::control::vdyn::VParams;

/// How a parameter moves an object towards instability, for naming the
/// key of an unstable object.
#[derive(Clone, Copy)]
enum Worse {
    /// A larger value (D, K, F_d).
    Larger,
    /// A smaller value (M, W).
    Smaller,
    /// Either way (ζ: the sampled impedance loop needs K_i·h < 2·D_i and D_i·h < 2m).
    Either,
}

/// One parameter of an object: key, value, default, direction.
type Param = (&'static str, f64, f64, Worse);

/// The key to name for an unstable object: the parameter furthest from its
/// default (the paper's value) in the direction that destabilises, or
/// `control.period` if every one is at or on the safe side of its default.
fn culprit(params: &[Param], period: f64) -> (&'static str, f64) {
    let mut best = ("control.period", period, 1.0 + 1e-9);
    for &(key, v, default, worse) in params.iter().filter(|q| !q.0.is_empty()) {
        let ratio = match worse {
            Worse::Larger => v / default,
            Worse::Smaller => default / v,
            Worse::Either => (v / default).max(default / v),
        };
        if ratio > best.2 {
            best = (key, v, ratio);
        }
    }
    (best.0, best.1)
}

/// A virtual object (RK4 step) unstable at `period`: names the key
/// [`culprit`] picks and every parameter. Objects with a parameter
/// already refused by its range are skipped.
fn rk4(c: &mut Scope<'_>, name: &str, params: [Param; 3], period: f64) {
    let [m, d, k] = params;
    if !(Rule::Positive.holds(m.1) && Rule::NonNegative.holds(d.1) && Rule::NonNegative.holds(k.1))
    {
        return;
    }
    let p = VParams {
        m: m.1,
        d: d.1,
        k: k.1,
    };
    if let Err(why) = stability::rk4(&p, period) {
        let listed: Vec<String> = params
            .iter()
            .filter(|q| !q.0.is_empty())
            .map(|q| format!("{} = {}", q.0.rsplit('.').next().unwrap_or(q.0), q.1))
            .collect();
        let object = format!("{name} ({}) under its RK4 step", listed.join(", "));
        unstable(c, culprit(&params, period), object, why);
    }
}

fn unstable(c: &mut Scope<'_>, (key, value): (&str, f64), object: String, why: Instability) {
    c.unstable(key, value, object, why);
}

impl Config {
    /// Refuses every controller object whose step grows at
    /// `control.period` (with [`stability::PERIOD_MARGIN`]): virtual
    /// dynamics 2, 1 and A (RK4) and the impedance law (sampled, force held)
    /// at the largest K_i a grasp can start with ([`k_i_max`]: K_i only
    /// falls from K_i,init, eq. 10 and the bounds). D_pd scales the force on
    /// virtual object A, not its M, D or K, so it is in no eigenvalue.
    pub(super) fn stability(&self, c: &mut Scope<'_>) {
        use Worse::*;
        let h = self.control.period;
        let k = &self.control;
        let dc = ControlConfig::default();
        let (s, i, d) = (&k.simultaneous_contact, &k.impact_reduction, &k.deformation);
        let (s0, i0, d0) = (
            &dc.simultaneous_contact,
            &dc.impact_reduction,
            &dc.deformation,
        );
        rk4(
            c,
            "virtual dynamics 2",
            [
                (
                    "control.simultaneous_contact.m_a2",
                    s.m_a2,
                    s0.m_a2,
                    Smaller,
                ),
                ("control.simultaneous_contact.d_a2", s.d_a2, s0.d_a2, Larger),
                ("control.simultaneous_contact.k_a2", s.k_a2, s0.k_a2, Larger),
            ],
            h,
        );
        rk4(
            c,
            "virtual dynamics 1",
            [
                ("control.impact_reduction.m_a1", i.m_a1, i0.m_a1, Smaller),
                ("control.impact_reduction.d_a1", i.d_a1, i0.d_a1, Larger),
                ("control.impact_reduction.k_a1", i.k_a1, i0.k_a1, Larger),
            ],
            h,
        );
        rk4(
            c,
            "virtual dynamics A",
            [
                ("control.deformation.m_aa", d.m_aa, d0.m_aa, Smaller),
                ("control.deformation.d_aa", d.d_aa, d0.d_aa, Larger),
                // K = 0: no key.
                ("", 0.0, 0.0, Larger),
            ],
            h,
        );
        let (g, f, g0, f0) = (
            &self.gripper,
            &self.safety,
            GripperConfig::default(),
            SafetyConfig::default(),
        );
        let inputs_ok = [
            g.finger_mass,
            d.zeta,
            f.f_d_max,
            f.min_object_width,
            d.k_i_floor,
        ]
        .iter()
        .all(|&v| Rule::Positive.holds(v));
        if !inputs_ok {
            return;
        }
        let k_i = k_i_max(self);
        if let Err(why) = stability::impedance(g.finger_mass, d.zeta, k_i, h) {
            let floor_decides = d.k_i_floor > 2.0 * f.f_d_max / f.min_object_width;
            let mut params = vec![
                ("safety.f_d_max", f.f_d_max, f0.f_d_max, Larger),
                (
                    "safety.min_object_width",
                    f.min_object_width,
                    f0.min_object_width,
                    Smaller,
                ),
                (
                    "gripper.finger_mass",
                    g.finger_mass,
                    g0.finger_mass,
                    Smaller,
                ),
                ("control.deformation.zeta", d.zeta, d0.zeta, Either),
            ];
            let source = if floor_decides {
                params.push((
                    "control.deformation.k_i_floor",
                    d.k_i_floor,
                    d0.k_i_floor,
                    Larger,
                ));
                "control.deformation.k_i_floor".to_string()
            } else {
                format!(
                    "2·safety.f_d_max/safety.min_object_width = 2·{}/{}",
                    f.f_d_max, f.min_object_width
                )
            };
            let object = format!(
                "the impedance law (eq. 5) at the largest K_i = {} N/m ({source}), D_i = 2ζ√(m K_i) = {} N·s/m, \
                 gripper.finger_mass = {} kg, zeta = {}, with the force held between samples \
                 (stable iff D_i·h < 2m and K_i·h < 2·D_i)",
                Short(k_i),
                Short(2.0 * d.zeta * (g.finger_mass * k_i).sqrt()),
                g.finger_mass,
                d.zeta,
            );
            unstable(c, culprit(&params, h), object, why);
        }
        // The hold law (idle, releasing) is the same sampled PD loop on the
        // finger mass: hold_kd = 0 with hold_kp > 0 grows slowly into a
        // limit cycle at hold_force_limit; a large hold_kd overshoots.
        if [f.hold_kp, f.hold_kd]
            .iter()
            .all(|&v| Rule::NonNegative.holds(v))
        {
            if let Err(why) = stability::sampled_pd(g.finger_mass, f.hold_kd, f.hold_kp, h) {
                let params = [
                    ("safety.hold_kd", f.hold_kd, f0.hold_kd, Either),
                    ("safety.hold_kp", f.hold_kp, f0.hold_kp, Larger),
                    (
                        "gripper.finger_mass",
                        g.finger_mass,
                        g0.finger_mass,
                        Smaller,
                    ),
                ];
                let object = format!(
                    "the hold law (hold_kp = {}, hold_kd = {}, gripper.finger_mass = {} kg) with the \
                     force held between samples (stable iff hold_kd·h < 2m and hold_kp·h < 2·hold_kd)",
                    f.hold_kp, f.hold_kd, g.finger_mass
                );
                unstable(c, culprit(&params, h), object, why);
            }
        }
    }
}

/// The largest K_i a grasp can start with (eq. 12 at `safety.f_d_max` and
/// `safety.min_object_width`, never below `k_i_floor`) [N/m].
pub(super) fn k_i_max(c: &Config) -> f64 {
    crate::control::mvdc::k_i_start(
        c.safety.f_d_max,
        c.safety.min_object_width,
        c.control.deformation.k_i_floor,
    )
}
