//! The MVDC grasp controller with stiffness adaptation (paper §III).
//!
//! Sans-IO and allocation-free: [`Mvdc::step`] maps one sampled reading to
//! the two finger force commands and returns every internal quantity for
//! telemetry. It reads no clock: time enters as the sample's own timestamp.
//!
//! # Signs
//! The x axis is fixed to the wrist. Finger 1 (index 0) is the right finger
//! at +x, finger 2 (index 1) the left finger at −x; closing means ẋ₁ < 0,
//! ẋ₂ > 0. A positive u_j pushes finger j towards +x.
//! - f_s > 0 when ξ₁ > ξ₂ (object nearer finger 1): virtual object 2 moves +x.
//! - D_p1 > 0, D_p2 < 0 (Table II: ±0.3): a rising ξ_j pushes virtual object 1
//!   of finger j outwards, away from the object, which brakes the approach.
//! - f_pd ≤ 0 while the fingertips sink in (ξ rising), so K_i decreases.
//!
//! # Stages of one step (sample k, interval [t_{k−1}, t_k])
//! (The paper's layers are named in the helpers: layer 1 impedance, layer 2
//! impact reduction, layer 3 simultaneous contact, layer A deformation.)
//! 0. [`SampleGate`]: an implausible ξ_j or l_j is held (docs/robustness.md).
//! 1. ξ̇_j/ξ_j = (ln ξ_j,k − ln ξ_j,k−1)/(t_j,k − t_j,k−1) from each sensor's
//!    own sample times (two sensor boards, two clocks).
//! 2. Virtual dynamics 2 (eqs. 2, 3, f_s), virtual dynamics 1 (eq. 4, f_pj)
//!    and virtual dynamics A (eqs. 6, 10) advance over [t_{k−1}, t_k] with
//!    their forces from sample k held.
//! 3. The impedance law (eqs. 5, 11) with the updated x_v,j,1, K_i, D_i;
//!    clamped to the force limit.
//!
//! Eq. 6 integrates exactly: ∫f_pd dt = −D_pd·Σ_j Δln ξ_j, so the applied
//! f_pd is that impulse spread over the integration interval. With regular
//! sampling this is −D_pd·Σ ξ̇_j/ξ_j; when a sample is late, lost or held,
//! the change of ln ξ is still counted once, in full: the ±`max_log_rate`
//! clamp spreads a change over later samples instead of dropping it, and the
//! K_i bounds clamp the output of virtual dynamics A, not its state, so an
//! impulse cut off by a bound is paid back by the opposite one before K_i
//! moves again. No filter is applied.

pub use super::params::{GraspGains, Params};
use super::plausibility::{ln_or_neg_inf, SampleGate, HELD_ENCODER};
use super::vdyn::{PerMass, VState};

/// One sampled reading of both fingers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Sample time [s] (monotonic): virtual dynamics advance over its differences.
    pub t: f64,
    /// Sample time of each finger's ξ [s] (same time base); ξ̇/ξ uses these.
    pub t_xi: [f64; 2],
    /// Fingertip positions x_j [m].
    pub x: [f64; 2],
    /// Fingertip velocities ẋ_j [m/s].
    pub v: [f64; 2],
    /// O-RLI outputs ξ_j.
    pub xi: [f64; 2],
    /// O-ToF distances l_j [m] (a reading below the minimum range is the minimum).
    pub l: [f64; 2],
    /// False where the O-ToF reading is out of range (no object seen).
    pub l_valid: [bool; 2],
}

/// Why a grasp cannot start.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum StartError {
    /// An O-ToF sensor sees no object, so W (eq. 12) is unknown.
    #[error("O-ToF of finger {finger} sees no object: object width W cannot be measured")]
    NoObject {
        /// Finger number, 1 or 2.
        finger: u8,
    },
    /// The measured width is not positive or not finite.
    #[error("measured object width W = {width} m is not positive")]
    BadWidth {
        /// W = (x₁ − x₂) − (l₁ + l₂).
        width: f64,
    },
    /// The gains are out of range.
    #[error("grasp gains out of range: F_d = {f_d} N (> 0), D_pd = {d_pd} N·s (>= 0)")]
    BadGains {
        /// Requested F_d.
        f_d: f64,
        /// Requested D_pd.
        d_pd: f64,
    },
    /// A value in the sample is NaN or infinite.
    #[error("non-finite value in the sample")]
    NonFinite,
    /// An encoder value is outside the travel range or its speed is impossible.
    #[error("implausible encoder value in the sample")]
    Implausible,
}

/// Everything one step computed, for telemetry and tests.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Internals {
    /// f_s: simultaneous-contact virtual force [N].
    pub f_s: f64,
    /// f_pj: impact-reduction virtual viscous forces [N].
    pub f_p: [f64; 2],
    /// f_pd: deformation virtual force [N] (eq. 6).
    pub f_pd: f64,
    /// Whether the contact gate of eq. 6 is open (latched, see [`Params::gate_hysteresis`]).
    pub gate: bool,
    /// K_i [N/m].
    pub k_i: f64,
    /// K̇_i [N/(m·s)] (0 while a bound holds K_i).
    pub k_i_dot: f64,
    /// D_i [N·s/m] (eq. 11).
    pub d_i: f64,
    /// x_d (eq. 3) [m].
    pub x_d: f64,
    /// x_v,2 [m].
    pub x_v2: f64,
    /// x_v,j,1 [m].
    pub x_v1: [f64; 2],
    /// ξ̇_j/ξ_j [1/s].
    pub xi_rate: [f64; 2],
    /// l₁ + l₂ [m].
    pub l_sum: f64,
    /// u_j before clamping [N].
    pub u_raw: [f64; 2],
    /// Whether a clamp (force limit, K_i bounds or ξ̇/ξ bound) acted this step.
    pub clamped: bool,
    /// What the sample gate held this step: bit j ξ_j, bit 2 + j l_j, bit 4
    /// the whole sample (implausible encoder values) — see
    /// [`super::plausibility`].
    pub held: u8,
    /// Whether eq. 5 was evaluated at this step's sample (`u_raw` is the
    /// law's value there). False for a step that commanded zero force
    /// without evaluating it: a held encoder sample, a non-finite sample, a
    /// stopped controller. A drive that runs eq. 5 itself must not be given
    /// a law from a step with this false.
    pub evaluated: bool,
}

/// Result of one step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Output {
    /// Finger force commands u_j [N], |u_j| ≤ force limit.
    pub u: [f64; 2],
    /// Internal state for telemetry.
    pub internals: Internals,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Running {
    gains: GraspGains,
    /// Absolute x_v,2 and ẋ_v,2.
    x_v2: VState,
    /// x_v,j,1 − x_v,2 and its rate.
    e1: [VState; 2],
    /// Virtual object A without the K_i bounds: K_i is this position clamped
    /// to [floor, ceiling], so an impulse a bound cut off is paid back first.
    k: VState,
    k_i_init: f64,
    /// The ceiling of K_i: K_i,init, never below the floor (fixed per grasp).
    k_i_ceiling: f64,
    width: f64,
    last_t: f64,
    last_t_xi: [f64; 2],
    /// ln ξ_j as far as it has been applied (the rate clamp may leave a rest).
    last_ln_xi: [f64; 2],
    gate_open: bool,
    trigger_t: Option<f64>,
    impulse_pd: f64,
    plaus: SampleGate,
    /// ln of `xi_floor` (computed once per grasp).
    ln_xi_floor: f64,
    /// The virtual objects' parameters per unit mass (divided once per grasp).
    per_mass: PerMasses,
}

/// 1/M, D/M, K/M of virtual dynamics 2, 1 and A: the divisions
/// [`VParams::step`] would make every step, made once per grasp.
#[derive(Debug, Clone, Copy, PartialEq)]
struct PerMasses {
    vd2: PerMass,
    vd1: PerMass,
    vda: PerMass,
}

/// The controller. Create once; [`Mvdc::start`] begins a grasp, [`Mvdc::step`]
/// runs it, [`Mvdc::stop`] ends it.
#[derive(Debug, Clone, PartialEq)]
pub struct Mvdc {
    p: Params,
    run: Option<Running>,
}

/// Whether every value of `s` is finite. v − v is +0 for a finite v and NaN
/// for ±∞ or NaN, so one sum of those differences decides it, without a
/// branch per value (this runs every step; the differences cannot overflow).
#[inline]
#[allow(clippy::eq_op)] // v − v is the test itself
fn finite_sample(s: &Sample) -> bool {
    let z = |a: [f64; 2]| (a[0] - a[0]) + (a[1] - a[1]);
    (s.t - s.t) + z(s.t_xi) + z(s.x) + z(s.v) + z(s.xi) + z(s.l) == 0.0
}

/// `a` bounded above by `b`: f64::min without its NaN handling (one
/// `minsd`). The step's values are finite here; a NaN bound leaves `a`, as
/// with f64::min.
#[inline]
fn min(a: f64, b: f64) -> f64 {
    if b < a {
        b
    } else {
        a
    }
}

/// `a` bounded below by `b`: f64::max without its NaN handling (one
/// `maxsd`). The step's values are finite or −∞ here; a NaN bound leaves
/// `a`, as with f64::max.
#[inline]
fn max(a: f64, b: f64) -> f64 {
    if b > a {
        b
    } else {
        a
    }
}

/// `v` bounded to [−`b`, `b`] (`b` ≥ 0): f64::clamp without its bound
/// check, for the step's finite values.
#[inline]
fn clamp(v: f64, b: f64) -> f64 {
    min(max(v, -b), b)
}

/// tanh with one `exp`: tanh x = sign(x)·(1 − e^{−2|x|})/(1 + e^{−2|x|}).
/// Exact to a few ulp; f_s only needs it on [−1, 1].
#[inline]
fn tanh(x: f64) -> f64 {
    let e = (-2.0 * x.abs()).exp();
    ((1.0 - e) / (1.0 + e)).copysign(x)
}

/// f_s = K_s tanh((ξ₁ − ξ₂)/(ξ₁ + ξ₂)), the force on virtual object 2 (eq. 2).
#[inline]
fn simultaneous_contact_force(p: &Params, xi: [f64; 2]) -> f64 {
    p.k_s * tanh((xi[0] - xi[1]) / (xi[0] + xi[1]))
}

/// f_pj = D_pj ξ̇_j/ξ_j, the forces on virtual objects 1 (eq. 4).
#[inline]
fn impact_forces(p: &Params, rate: [f64; 2]) -> [f64; 2] {
    [p.d_p[0] * rate[0], p.d_p[1] * rate[1]]
}

/// ln ξ̇/ξ over one step: the rate per finger, and the change of ln ξ it applies.
#[derive(Debug, Clone, Copy, Default)]
struct LogRates {
    rate: [f64; 2],
    d_ln: [f64; 2],
    clamped: bool,
}

impl Running {
    /// ξ̇_j/ξ_j from each finger's own sample times (eq. 4 and 6 inputs). A
    /// repeated, out-of-order or held sample has no rate and consumes
    /// nothing: its change waits for the next. A rate beyond ±`max_log_rate`
    /// applies only its clamped part; `last_ln_xi` keeps the rest for later.
    #[inline]
    fn log_rates(&mut self, p: &Params, ln_xi: [f64; 2], t_xi: [f64; 2]) -> LogRates {
        let mut out = LogRates::default();
        for j in 0..2 {
            let dt_j = t_xi[j] - self.last_t_xi[j];
            if dt_j > 1e-7 {
                let q = (ln_xi[j] - self.last_ln_xi[j]) / dt_j;
                out.rate[j] = clamp(q, p.max_log_rate);
                out.clamped |= out.rate[j] != q;
                out.d_ln[j] = out.rate[j] * dt_j;
                self.last_t_xi[j] = t_xi[j];
                self.last_ln_xi[j] += out.d_ln[j];
            }
        }
        out
    }

    /// Layer 3, simultaneous contact: virtual dynamics 2 (eq. 2) around
    /// x_d (eq. 3, ẋ_d = ẍ_d = 0) under f_s ([`simultaneous_contact_force`]).
    #[inline]
    fn virtual_dynamics_2(&mut self, f_s: f64, x_d: f64, dt: f64) {
        let rel = VState {
            pos: self.x_v2.pos - x_d,
            vel: self.x_v2.vel,
        };
        let vd2 = &self.per_mass.vd2;
        let rel = vd2.advance(rel, f_s, vd2.over(dt)); // eq. 2
        self.x_v2 = VState {
            pos: x_d + rel.pos,
            vel: rel.vel,
        };
    }

    /// Layer 2, impact reduction: virtual dynamics 1 (eq. 4) of each finger
    /// relative to x_v,2 under f_pj = D_pj ξ̇_j/ξ_j.
    #[inline]
    fn virtual_dynamics_1(&mut self, f_p: [f64; 2], dt: f64) {
        let vd1 = self.per_mass.vd1;
        let st = vd1.over(dt); // one map for both fingers' objects
        for j in 0..2 {
            self.e1[j] = vd1.advance(self.e1[j], f_p[j], st); // eq. 4
        }
    }

    /// The contact condition of eq. 6, latched: opens at l₁ + l₂ ≤ ε (plus
    /// the O-ToF tolerance), closes only when both O-ToF validly read beyond
    /// ε + hysteresis. An invalid reading (dropout) changes nothing once open.
    /// While an O-ToF reads invalid the encoders stand in for opening:
    /// l₁ + l₂ = (x₁ − x₂) − W for the rigid object of width W measured at
    /// start (eq. 12), so an O-ToF lost on the approach still lets the
    /// adaptation start at contact. The returned l₁ + l₂ is the measured one
    /// (∞ while invalid).
    #[inline]
    fn contact_gate(&mut self, p: &Params, s: &Sample) -> (bool, f64) {
        let valid = s.l_valid[0] && s.l_valid[1];
        let (l_sum, l_gate) = if valid {
            let l = s.l[0] + s.l[1];
            (l, l)
        } else {
            (f64::INFINITY, (s.x[0] - s.x[1]) - self.width) // eq. 12
        };
        let eps = p.epsilon + p.epsilon_tolerance;
        if l_gate <= eps {
            self.gate_open = true;
        } else if valid && l_sum > eps + p.gate_hysteresis {
            self.gate_open = false;
        }
        if self.gate_open && self.trigger_t.is_none() {
            self.trigger_t = Some(s.t);
        }
        (self.gate_open, l_sum)
    }

    /// Layer A, deformation suppression: f_pd (eq. 6, as the impulse
    /// −D_pd·Σ Δln ξ_j over the interval) drives virtual object A (eq. 10);
    /// K_i is its position bounded to [floor, K_i,init] ([`Running::k_i`]).
    /// Returns f_pd.
    #[inline]
    fn virtual_dynamics_a(&mut self, gate: bool, d_ln: [f64; 2], dt: f64) -> f64 {
        let f_pd = if gate {
            -self.gains.d_pd * (d_ln[0] + d_ln[1]) / dt // eq. 6
        } else {
            0.0
        };
        let vda = &self.per_mass.vda;
        self.k = vda.advance(self.k, f_pd, vda.over(dt)); // eq. 10
        self.impulse_pd += f_pd * dt;
        f_pd
    }

    /// K_i, K̇_i and whether a bound holds K_i.
    #[inline]
    fn k_i(&self, p: &Params) -> (f64, f64, bool) {
        // f64::clamp without its bound check: floor ≤ ceiling by construction.
        let k = min(max(self.k.pos, p.k_i_floor), self.k_i_ceiling);
        if k == self.k.pos {
            (k, self.k.vel, false)
        } else {
            (k, 0.0, true)
        }
    }

    /// Layer 1, impedance control (eq. 5) towards virtual object 1 with
    /// D_i = 2ζ_i√(m K_i) (eq. 11). Returns u_raw, u (clamped), x_v,j,1, D_i.
    #[inline]
    fn impedance(&self, p: &Params, k_i: f64, s: &Sample) -> ([f64; 2], [f64; 2], [f64; 2], f64) {
        let d_i = 2.0 * p.zeta * (p.m * k_i).sqrt(); // eq. 11
        let mut u = [0.0; 2];
        let mut u_raw = [0.0; 2];
        let mut x_v1 = [0.0; 2];
        for j in 0..2 {
            x_v1[j] = self.x_v2.pos + self.e1[j].pos;
            let v_v1 = self.x_v2.vel + self.e1[j].vel;
            u_raw[j] = -d_i * (s.v[j] - v_v1) - k_i * (s.x[j] - x_v1[j]); // eq. 5
            u[j] = if u_raw[j].is_finite() {
                clamp(u_raw[j], p.force_limit)
            } else {
                0.0
            };
        }
        (u_raw, u, x_v1, d_i)
    }

    /// The internals of a step that commands zero force and changes nothing.
    fn idle_internals(&self, p: &Params, held: u8) -> Internals {
        let (k_i, _, _) = self.k_i(p);
        Internals {
            gate: self.gate_open,
            k_i,
            d_i: 2.0 * p.zeta * (p.m * k_i).sqrt(),
            x_v2: self.x_v2.pos,
            x_v1: [
                self.x_v2.pos + self.e1[0].pos,
                self.x_v2.pos + self.e1[1].pos,
            ],
            held,
            ..Internals::default()
        }
    }
}

/// The K_i a grasp with desired force `f_d` starts at on an object of
/// width `width`: K_i,init = 2·F_d/W (eq. 12), at least `k_i_floor`. K_i
/// only falls from there, so it is also the most the grasp reaches (the
/// stability checks bound it with this).
pub fn k_i_start(f_d: f64, width: f64, k_i_floor: f64) -> f64 {
    (2.0 * f_d / width).max(k_i_floor)
}

impl Mvdc {
    /// A stopped controller.
    pub fn new(p: Params) -> Self {
        Self { p, run: None }
    }

    /// The parameters in use.
    pub fn params(&self) -> &Params {
        &self.p
    }

    /// Begins a grasp from the pre-grasp sample: measures W with the O-ToF
    /// (eq. 12: W = (x₁ − x₂) − (l₁ + l₂)), sets K_i = K_i,init = 2F_d/W and
    /// places the virtual objects at x_d. Returns W.
    pub fn start(&mut self, s: &Sample, gains: GraspGains) -> Result<f64, StartError> {
        if !(gains.f_d.is_finite()
            && gains.f_d > 0.0
            && gains.d_pd.is_finite()
            && gains.d_pd >= 0.0)
        {
            return Err(StartError::BadGains {
                f_d: gains.f_d,
                d_pd: gains.d_pd,
            });
        }
        if !finite_sample(s) {
            return Err(StartError::NonFinite);
        }
        if self.p.plaus.enabled && !super::plausibility::encoder_plausible(&self.p.plaus, s) {
            return Err(StartError::Implausible);
        }
        for (j, valid) in s.l_valid.iter().enumerate() {
            if !valid {
                return Err(StartError::NoObject {
                    finger: j as u8 + 1,
                });
            }
        }
        let width = (s.x[0] - s.x[1]) - (s.l[0] + s.l[1]); // eq. 12
        if !(width.is_finite() && width > 0.0) {
            return Err(StartError::BadWidth { width });
        }
        let k_i_init = 2.0 * gains.f_d / width; // eq. 12
        let k_i_start = k_i_start(gains.f_d, width, self.p.k_i_floor);
        let x_d = 0.5 * (s.x[0] + s.x[1]); // eq. 3
        let mut plaus = SampleGate::new();
        plaus.reset(s);
        self.run = Some(Running {
            gains,
            x_v2: VState { pos: x_d, vel: 0.0 },
            // Virtual objects 1 start at the fingertips: u_j(0) = 0, a bumpless start.
            e1: [
                VState {
                    pos: s.x[0] - x_d,
                    vel: 0.0,
                },
                VState {
                    pos: s.x[1] - x_d,
                    vel: 0.0,
                },
            ],
            k: VState {
                pos: k_i_start,
                vel: 0.0,
            },
            k_i_init,
            k_i_ceiling: k_i_start,
            width,
            last_t: s.t,
            last_t_xi: s.t_xi,
            last_ln_xi: self.ln_xi(&s.xi),
            gate_open: false,
            trigger_t: None,
            impulse_pd: 0.0,
            plaus,
            ln_xi_floor: self.p.xi_floor.ln(),
            per_mass: PerMasses {
                vd2: self.p.vd2.per_mass(),
                vd1: self.p.vd1.per_mass(),
                vda: self.p.vda.per_mass(),
            },
        });
        Ok(width)
    }

    /// Ends the grasp; [`Mvdc::step`] then commands zero force.
    pub fn stop(&mut self) {
        self.run = None;
    }

    /// Whether a grasp is running.
    pub fn is_running(&self) -> bool {
        self.run.is_some()
    }

    /// Changes D_pd of the running grasp (takes effect at the next step).
    pub fn set_d_pd(&mut self, d_pd: f64) -> Result<(), StartError> {
        if !(d_pd.is_finite() && d_pd >= 0.0) {
            return Err(StartError::BadGains { f_d: 0.0, d_pd });
        }
        if let Some(r) = &mut self.run {
            r.gains.d_pd = d_pd;
        }
        Ok(())
    }

    /// K_i,init of the running grasp.
    pub fn k_i_init(&self) -> Option<f64> {
        self.run.map(|r| r.k_i_init)
    }

    /// W measured at start.
    pub fn width(&self) -> Option<f64> {
        self.run.map(|r| r.width)
    }

    /// Sample time at which the f_pd gate (eq. 6) first opened.
    pub fn trigger_time(&self) -> Option<f64> {
        self.run.and_then(|r| r.trigger_t)
    }

    /// ∫f_pd dt so far [N·s].
    pub fn impulse_pd(&self) -> f64 {
        self.run.map_or(0.0, |r| r.impulse_pd)
    }

    /// The unbounded state of virtual object A (K, K̇): K_i is K clamped to
    /// its bounds. For tests of the bounds.
    pub fn k_i_free(&self) -> Option<(f64, f64)> {
        self.run.map(|r| (r.k.pos, r.k.vel))
    }

    fn ln_xi(&self, xi: &[f64; 2]) -> [f64; 2] {
        [
            xi[0].max(self.p.xi_floor).ln(),
            xi[1].max(self.p.xi_floor).ln(),
        ]
    }

    /// One control step. Never panics; for any finite sample the output is
    /// finite with |u_j| ≤ force limit. A non-finite sample, one with
    /// implausible encoder values, or a stopped controller yields zero force
    /// and leaves the state untouched.
    pub fn step(&mut self, s: &Sample) -> Output {
        if !finite_sample(s) {
            return Output::default();
        }
        let p = &self.p;
        let Some(r) = self.run.as_mut() else {
            return Output::default();
        };
        // ln ξ_j once per step, for the gate and the rates (the gate inlines here).
        let ln_raw = [ln_or_neg_inf(s.xi[0]), ln_or_neg_inf(s.xi[1])];
        // 0. Plausibility: held values arrive with their old sample time.
        let Some(verdict) = r.plaus.filter_ln(&p.plaus, s, ln_raw) else {
            return Output {
                u: [0.0; 2],
                internals: r.idle_internals(p, HELD_ENCODER),
            };
        };
        let s = &verdict.sample;
        let xi = [max(s.xi[0], p.xi_floor), max(s.xi[1], p.xi_floor)];
        // ln(max(ξ, floor)) = max(ln ξ, ln floor): the gate's logarithm, reused.
        let ln_xi = [
            max(verdict.ln_xi[0], r.ln_xi_floor),
            max(verdict.ln_xi[1], r.ln_xi_floor),
        ];

        // The interval the virtual dynamics advance over; a longer gap than
        // `max_sample_gap` advances them by that much only (time dilation).
        let dt = s.t - r.last_t;
        let dt = if dt > 1e-7 {
            min(dt, p.max_sample_gap)
        } else {
            0.0
        };
        let x_d = 0.5 * (s.x[0] + s.x[1]); // eq. 3
        let f_s = simultaneous_contact_force(p, xi);
        let (gate, l_sum) = r.contact_gate(p, s);
        // 1. ξ̇/ξ and 2. the virtual dynamics of the three layers, only when
        // the interval advances (else a change of ln ξ waits, consumed later).
        let (rates, f_pd) = if dt > 0.0 {
            let rates = r.log_rates(p, ln_xi, s.t_xi);
            r.virtual_dynamics_2(f_s, x_d, dt);
            r.virtual_dynamics_1(impact_forces(p, rates.rate), dt);
            let f_pd = r.virtual_dynamics_a(gate, rates.d_ln, dt);
            r.last_t = s.t;
            (rates, f_pd)
        } else {
            (LogRates::default(), 0.0)
        };
        let f_p = impact_forces(p, rates.rate);
        // 3. Impedance law with the bounded K_i.
        let (k_i, k_i_dot, bounded) = r.k_i(p);
        let (u_raw, u, x_v1, d_i) = r.impedance(p, k_i, s);
        let clamped = rates.clamped || bounded || u != u_raw;
        Output {
            u,
            internals: Internals {
                f_s,
                f_p,
                f_pd,
                gate,
                k_i,
                k_i_dot,
                d_i,
                x_d,
                x_v2: r.x_v2.pos,
                x_v1,
                xi_rate: rates.rate,
                l_sum,
                u_raw,
                clamped,
                held: verdict.held,
                evaluated: true,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Sample;

    #[test]
    fn finite_sample_rejects_every_non_finite_field_and_nothing_else() {
        let s = Sample {
            t: 1.0,
            t_xi: [1.0; 2],
            x: [0.01, -0.01],
            v: [0.0; 2],
            xi: [0.5, 0.4],
            l: [0.01; 2],
            l_valid: [true; 2],
        };
        assert!(super::finite_sample(&s));
        // Extreme finite values must pass (a sum of the values would overflow).
        for v in [f64::MAX, f64::MIN, f64::MIN_POSITIVE, 5e-324, -0.0] {
            let mut e = s;
            e.t = v;
            e.t_xi = [v; 2];
            e.x = [v; 2];
            e.v = [v; 2];
            e.xi = [v; 2];
            e.l = [v; 2];
            assert!(super::finite_sample(&e), "{v}");
        }
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            for field in 0..11 {
                let mut e = s;
                match field {
                    0 => e.t = bad,
                    1 | 2 => e.t_xi[field - 1] = bad,
                    3 | 4 => e.x[field - 3] = bad,
                    5 | 6 => e.v[field - 5] = bad,
                    7 | 8 => e.xi[field - 7] = bad,
                    _ => e.l[field - 9] = bad,
                }
                assert!(!super::finite_sample(&e), "field {field} = {bad}");
            }
        }
    }

    #[test]
    fn min_max_clamp_match_std_where_the_step_uses_them() {
        let vals = [-1e300, -2.5, -1e-300, 0.0, 1e-300, 1.0, 3.5, 1e300];
        for a in vals.into_iter().chain([f64::NEG_INFINITY]) {
            for b in vals.into_iter().chain([f64::NAN]) {
                assert_eq!(super::max(a, b).to_bits(), a.max(b).to_bits(), "{a} {b}");
                assert_eq!(super::min(a, b).to_bits(), a.min(b).to_bits(), "{a} {b}");
            }
        }
        for v in vals {
            for b in [0.0, 1e-300, 2.5, 1e300] {
                assert_eq!(
                    super::clamp(v, b).to_bits(),
                    v.clamp(-b, b).to_bits(),
                    "{v} {b}"
                );
            }
        }
    }
    #[test]
    fn one_exp_tanh_matches_std() {
        for i in -2000..=2000 {
            let x = f64::from(i) * 1e-3;
            let (a, b) = (super::tanh(x), x.tanh());
            assert!((a - b).abs() <= 4.0 * f64::EPSILON, "{x}: {a} vs {b}");
        }
        assert_eq!(super::tanh(0.0), 0.0);
    }
}
