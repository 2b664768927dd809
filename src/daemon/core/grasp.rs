//! The grasp state machine: `grasp`, `release`, `stop` and `set_gains`, and
//! each tick's control step: the hold law while idle or releasing, the MVDC
//! from approach to holding, and the transitions between them.

use super::report::{CommandError, DriveView, GraspReport, Record};
use super::Core;
use crate::can::codec::DaemonState;
use crate::control::mvdc::k_i_start;
use crate::control::stability;
use crate::control::{GraspGains, Internals, Sample};
use crate::daemon::fault::FaultCode;
use crate::drive::{DriveState, Impedance};

/// `v` if finite and within `min..=max` (`open_min`: `min` itself excluded).
fn check_gain(
    name: &'static str,
    v: f64,
    min: f64,
    max: f64,
    open_min: bool,
) -> Result<f64, CommandError> {
    let ok = v.is_finite() && v <= max && if open_min { v > min } else { v >= min };
    if ok {
        Ok(v)
    } else {
        Err(CommandError::OutOfRange {
            name,
            value: v,
            min,
            max,
        })
    }
}

/// Force u_j for the drives (`None`: zero torque) and eq. 5 behind it.
pub(super) type Forces = (Option<[f64; 2]>, [Option<Impedance>; 2]);

impl Core {
    /// The gains of a command: each given one checked, else the default.
    fn resolve_gains(
        &self,
        f_d: Option<f64>,
        d_pd: Option<f64>,
    ) -> Result<GraspGains, CommandError> {
        let f_d = match f_d {
            Some(v) => {
                let v = check_gain("f_d", v, 0.0, self.safety.f_d_max, true)?;
                // The load check covers f_d_max; this guards a Core built from
                // an unchecked Config. D_pd is in no eigenvalue: not checked.
                let p = self.ctrl.params();
                let k_i = k_i_start(v, self.safety.min_object_width, p.k_i_floor);
                stability::impedance(p.m, p.zeta, k_i, p.period).map_err(|detail| {
                    CommandError::Unstable {
                        name: "f_d",
                        value: v,
                        k_i,
                        detail,
                    }
                })?;
                v
            }
            None => self.gains.f_d,
        };
        let d_pd = match d_pd {
            Some(v) => check_gain("d_pd", v, 0.0, self.safety.d_pd_max, false)?,
            None => self.gains.d_pd,
        };
        Ok(GraspGains { f_d, d_pd })
    }

    /// `set_gains`: D_pd also applies to a running grasp.
    pub(super) fn set_gains(
        &mut self,
        f_d: Option<f64>,
        d_pd: Option<f64>,
    ) -> Result<(), CommandError> {
        let g = self.resolve_gains(f_d, d_pd)?;
        if d_pd.is_some() {
            // Validated above, so the controller accepts it.
            let _ = self.ctrl.set_d_pd(g.d_pd);
            if let Some(r) = &mut self.grasp {
                r.d_pd = g.d_pd;
            }
        }
        self.gains = g;
        Ok(())
    }

    /// Whether both drives can take a grasp.
    fn drives_ready(&self) -> Result<(), CommandError> {
        for (j, st) in self.drive_state.iter().enumerate() {
            match st {
                Some(DriveState::Ready | DriveState::Enabled) => {}
                Some(s) => {
                    return Err(CommandError::DriveNotReady {
                        finger: j as u8,
                        reason: DriveView {
                            state: Some(*s),
                            latched: None,
                        }
                        .text()
                        .unwrap_or("quick stop active"),
                    })
                }
                None => return Err(CommandError::NotReady),
            }
        }
        Ok(())
    }

    /// `grasp`, from idle.
    pub(super) fn start_grasp(
        &mut self,
        now_ns: u64,
        f_d: Option<f64>,
        d_pd: Option<f64>,
    ) -> Result<(), CommandError> {
        if self.state != DaemonState::Idle {
            return Err(CommandError::wrong_state(self.state));
        }
        if !self.ready() {
            return Err(CommandError::NotReady);
        }
        self.drives_ready()?;
        let g = self.resolve_gains(f_d, d_pd)?;
        let s = self.sample().ok_or(CommandError::NotReady)?;
        // A reading below the O-ToF's minimum range is at most that
        // range: W comes out too wide, K_i,init = 2·F_d/W too low, the
        // grasp softer (the safe direction); so it may start, e.g.
        // to take over an object a restarted daemon holds.
        let width = self.ctrl.start(&s, g).map_err(CommandError::Start)?;
        if width < self.safety.min_object_width {
            self.ctrl.stop();
            return Err(CommandError::NarrowObject {
                width,
                min: self.safety.min_object_width,
            });
        }
        self.end_limp(now_ns);
        self.counters.grasps += 1;
        self.grasp = Some(GraspReport {
            start_ns: now_ns,
            width,
            k_i_init: self.ctrl.k_i_init().unwrap_or(0.0),
            f_d: g.f_d,
            d_pd: g.d_pd,
            ..GraspReport::default()
        });
        self.timers.grasp_started(now_ns);
        self.state = DaemonState::Approaching;
        Ok(())
    }

    /// `release`: open the fingers, then idle.
    pub(super) fn release(&mut self, now_ns: u64) -> Result<(), CommandError> {
        match self.state {
            DaemonState::Approaching | DaemonState::Contact | DaemonState::Holding => {
                self.ctrl.stop();
                self.timers.grasp_ended();
            }
            DaemonState::Idle | DaemonState::Releasing => self.end_limp(now_ns),
            DaemonState::Fault => return Err(CommandError::wrong_state(self.state)),
        }
        self.hold_target = self.x_open;
        self.state = DaemonState::Releasing;
        Ok(())
    }

    /// `stop`: end the grasp, hold the fingers where they are.
    pub(super) fn stop(&mut self, now_ns: u64) -> Result<(), CommandError> {
        if self.state == DaemonState::Fault {
            return Err(CommandError::wrong_state(self.state));
        }
        self.ctrl.stop();
        self.timers.grasp_ended();
        self.end_limp(now_ns);
        self.hold_target = self.positions().unwrap_or(self.x_open);
        self.state = DaemonState::Idle;
        Ok(())
    }

    /// The hold law: a clamped PD towards the hold target.
    fn hold(&self, x: [f64; 2], v: [f64; 2]) -> [f64; 2] {
        let s = &self.safety;
        let mut u = [0.0; 2];
        for j in 0..2 {
            let raw = -s.hold_kp * (x[j] - self.hold_target[j]) - s.hold_kd * v[j];
            u[j] = raw.clamp(-s.hold_force_limit, s.hold_force_limit);
        }
        u
    }

    /// The tick's control step at `sample`: the forces for the drives, the
    /// controller internals into `rec`, and the state's transitions.
    pub(super) fn control(
        &mut self,
        now_ns: u64,
        sample: Option<Sample>,
        rec: &mut Record,
    ) -> Forces {
        let mut forces = None;
        // Eq. 5 behind u, for a drive that runs it itself (MIT impedance_on_drive).
        let mut law = [None; 2];
        match (self.state, sample) {
            (DaemonState::Fault, _) => {}
            (_, None) => {}                                 // not ready: zero torque
            (DaemonState::Idle, Some(_)) if self.limp => {} // start policy "disabled"
            (DaemonState::Idle | DaemonState::Releasing, Some(s)) => {
                forces = Some(self.hold(s.x, s.v));
                if self.state == DaemonState::Releasing
                    && (0..2).all(|j| (s.x[j] - self.x_open[j]).abs() < self.safety.open_tolerance)
                {
                    self.state = DaemonState::Idle;
                }
            }
            (DaemonState::Approaching | DaemonState::Contact | DaemonState::Holding, Some(s)) => {
                let out = self.ctrl.step(&s);
                rec.c = out.internals;
                let raw = out.internals.u_raw;
                if !(raw[0].is_finite() && raw[1].is_finite() && out.internals.k_i.is_finite()) {
                    self.latch(now_ns, FaultCode::NonFinite, None);
                } else {
                    if out.u != raw {
                        self.counters.force_clamped += 1;
                    }
                    self.counters.held_samples += u64::from(out.internals.held != 0);
                    forces = Some(out.u);
                    law = impedance_law(&s, &out.internals, out.u);
                    self.advance_grasp(now_ns, &s, &out.internals);
                }
            }
        }
        (forces, law)
    }

    /// The grasp's report and its transitions: contact, the approach
    /// timeout, holding once settled.
    fn advance_grasp(&mut self, now_ns: u64, s: &Sample, c: &Internals) {
        let Some(g) = &mut self.grasp else { return };
        g.k_i = c.k_i;
        g.sinkage = (g.width - (s.x[0] - s.x[1])).max(0.0);
        g.force =
            0.5 * ((c.k_i * (c.x_v1[0] - s.x[0])).abs() + (c.k_i * (c.x_v1[1] - s.x[1])).abs());
        match self.state {
            // Contact: the gate of eq. 6, or the encoders closed to the width W
            // the O-ToF measured at start (an O-ToF lost on the approach must
            // not leave a held object to the approach timeout).
            DaemonState::Approaching if c.gate || s.x[0] - s.x[1] <= g.width => {
                g.contact_ns = Some(now_ns);
                self.timers.contact();
                self.state = DaemonState::Contact;
            }
            DaemonState::Approaching
                if self.ctrl.trigger_time().is_none() && self.timers.approach_expired(now_ns) =>
            {
                // No contact: nothing (or nothing the O-ToF sees) between the
                // fingers. Give the grasp up and open, rather than squeeze on.
                self.counters.approach_timeouts += 1;
                self.ctrl.stop();
                self.timers.grasp_ended();
                self.hold_target = self.x_open;
                self.state = DaemonState::Releasing;
            }
            DaemonState::Contact => {
                let still = s.v.iter().all(|v| v.abs() < self.safety.settle_velocity)
                    && c.k_i_dot.abs() < self.safety.settle_k_i_rate;
                if self.timers.settled(now_ns, still) {
                    g.holding_ns = Some(now_ns);
                    self.state = DaemonState::Holding;
                }
            }
            _ => {}
        }
    }
}

/// The impedance law (eq. 5) behind the MVDC's u_j at sample `s`, per finger;
/// `None` where u_j was clamped to the force limit (the drive then gets the
/// clamped force), and for both fingers when the controller did not evaluate
/// eq. 5 at this sample ([`Internals::evaluated`] false, e.g. the
/// plausibility gate held an implausible encoder sample: u = 0 in torque
/// mode). Its feed-forward D_i ẋ_vj,1 is what remains of u_raw
/// once the finger's own terms are taken out.
fn impedance_law(s: &Sample, c: &Internals, u: [f64; 2]) -> [Option<Impedance>; 2] {
    use crate::control::plausibility::HELD_ENCODER;
    let mut law = [None; 2];
    // Only a law the controller evaluated at this sample: a held encoder
    // sample returns u = u_raw = 0 from idle internals, and a spring and
    // damper from the x, v just judged implausible would be anything but 0.
    if !c.evaluated || c.held & HELD_ENCODER != 0 {
        return law;
    }
    for j in 0..2 {
        if u[j] == c.u_raw[j] {
            let force_ff = c.u_raw[j] + c.k_i * (s.x[j] - c.x_v1[j]) + c.d_i * s.v[j];
            law[j] = Some(Impedance {
                k: c.k_i,
                d: c.d_i,
                x_v1: c.x_v1[j],
                force_ff,
            });
        }
    }
    law
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Eq. 5 behind u only where the controller evaluated it at this
    /// sample and did not clamp it: a held encoder sample (u = u_raw = 0)
    /// gives no law, else the drive would run a spring and damper from the
    /// x, v just judged implausible.
    #[test]
    fn impedance_law_only_where_eq_5_was_evaluated_unclamped() {
        use crate::control::plausibility::HELD_ENCODER;
        let s = Sample {
            t: 1.0,
            t_xi: [1.0; 2],
            x: [0.010, -0.012],
            v: [0.02, -1.0],
            xi: [1.0; 2],
            l: [0.05; 2],
            l_valid: [true; 2],
        };
        let (k_i, d_i, x_v1, v_v1) = (900.0, 126.0, [0.008, -0.009], [0.01, -0.02]);
        let u_raw: [f64; 2] =
            std::array::from_fn(|j| -d_i * (s.v[j] - v_v1[j]) - k_i * (s.x[j] - x_v1[j]));
        let c = Internals {
            k_i,
            d_i,
            x_v1,
            u_raw,
            evaluated: true,
            ..Internals::default()
        };
        let law = impedance_law(&s, &c, u_raw);
        for j in 0..2 {
            let l = law[j].expect("unclamped: a law");
            assert!((l.force(s.x[j], s.v[j]) - u_raw[j]).abs() < 1e-9);
        }
        // Finger 1 clamped to 20 N: no law there.
        let law = impedance_law(&s, &c, [u_raw[0], 20.0]);
        assert!(law[0].is_some() && law[1].is_none());
        // The plausibility gate held the sample: the step returned u = 0
        // with idle internals (u_raw = 0 too) and evaluated nothing.
        let held = Internals {
            k_i,
            d_i,
            x_v1,
            held: HELD_ENCODER,
            ..Internals::default()
        };
        assert_eq!(impedance_law(&s, &held, [0.0; 2]), [None, None]);
        // The flag alone decides too (a held encoder bit with evaluated set
        // cannot come from the controller, but is refused as well).
        let both = Internals {
            evaluated: true,
            ..held
        };
        assert_eq!(impedance_law(&s, &both, [0.0; 2]), [None, None]);
    }
}
