//! Sample plausibility in front of the controller, and stuck-sensor detection.
//!
//! The hybrid fingertip sensor measures the fingertip–object distance twice,
//! independently: the O-ToF gives l_j, the O-RLI gives ξ_j, which by the
//! sensor model (eq. 14: ln ξ = ln a + c·l, or eq. 7) moves with l at a known
//! slope. The drive encoders give the finger motion. Two stages use that
//! physics, both sans-IO, allocation-free and `Copy`:
//!
//! - [`SampleGate`] (per sample, inside [`super::Mvdc`]): a ξ_j or l_j that
//!   moved further since its last accepted value than the fingers' speed
//!   (plus [`PlausibilityParams::surface_speed`] for object motion the
//!   encoders do not see) and the noise band allow is *held*: the controller
//!   sees the last accepted value with its old sample time, so the sample
//!   "did not arrive" and its change waits for the next good one (which is
//!   then counted once, in full). An encoder position outside the travel
//!   range (plus a margin) or an impossible speed rejects the whole sample.
//! - [`StuckMonitor`] (per tick, in the daemon's supervisor): a frozen or
//!   drifting sensor is found from the cross-checks (ξ_j against l_j; l₁ + l₂
//!   against the encoder gap x₁ − x₂, which for a rigid object between the
//!   fingers differ by the constant width W; in contact, where the O-ToF
//!   reads its minimum, ξ₁ against ξ₂ while the gap closes), and a value held for longer than
//!   [`PlausibilityParams::max_hold`] during a grasp is a dropout too long to
//!   ride through. Either is the `sensor_implausible` fault.
//!
//! What cannot be detected, and why: a sensor that freezes at the value it
//! has while nothing moves (holding at rest) is indistinguishable from a
//! still scene, and harmless while it lasts (ξ constant ⇒ f_pd = 0). It is
//! detected once its finger moves again relative to the object while both
//! O-ToF readings are informative (docs/robustness.md).

use super::config::ControlSections;
use super::Sample;
use crate::plant::config::RliModel;

/// Bit of [`Verdict::held`]: ξ_j held (bit j).
pub const HELD_XI: u8 = 0b0000_0001;
/// Bit of [`Verdict::held`]: l_j held (bit 2 + j).
pub const HELD_L: u8 = 0b0000_0100;
/// Bit of [`Verdict::held`]: the encoder values were implausible, the sample was not used.
pub const HELD_ENCODER: u8 = 0b0001_0000;

/// The plausibility bounds, derived from the controller's sections.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlausibilityParams {
    /// Whether the gate is on (off: every finite sample passes, for comparison runs).
    pub enabled: bool,
    /// Largest |d ln ξ / dl| of the sensor model times its margin [1/m].
    pub xi_slope: f64,
    /// Allowed |Δ ln ξ| beyond what motion explains (noise) [1].
    pub xi_band: f64,
    /// Allowed |Δl| beyond what motion explains (noise) [m].
    pub l_band: f64,
    /// Speed of the object surface the encoders do not see [m/s].
    pub surface_speed: f64,
    /// Plausible encoder positions per finger, [min, max] [m].
    pub x_range: [[f64; 2]; 2],
    /// Largest plausible |ẋ_j| [m/s].
    pub v_max: f64,
    /// O-ToF minimum distance [m] (a reading at or below it is "at minimum").
    pub tof_min: f64,
    /// An O-ToF reading above `tof_min` plus this is informative [m].
    pub l_margin: f64,
    /// Cross-check mismatch that is a stuck sensor [m].
    pub stuck_distance: f64,
    /// How long the filtered mismatch must stay above it [s].
    pub stuck_time: f64,
    /// Time constant of the mismatch filter [s].
    pub filter_time: f64,
    /// Longest hold (ξ or l) during a grasp before it is a fault [s].
    pub max_hold: f64,
}

impl PlausibilityParams {
    /// From validated sections (a `&Config` converts into them).
    pub fn from_config<'a>(c: impl Into<ControlSections<'a>>) -> Self {
        let c = c.into();
        let p = &c.control.plausibility;
        let n = c.sensor;
        // The steepest d ln ξ/dl of the model over its range (eq. 14: c;
        // eq. 7: n/(l + l0), largest at the saturation sinkage).
        let slope = match n.rli_model {
            RliModel::Exponential => n.rli_c.abs(),
            RliModel::Power => n.power_n / (n.power_l0 - n.rli_saturation_sinkage),
        };
        let g = c.gripper;
        let m = p.travel_margin;
        Self {
            enabled: p.enabled,
            xi_slope: slope * p.slope_margin,
            xi_band: p.xi_band,
            l_band: p.l_band,
            surface_speed: p.surface_speed,
            x_range: [
                [g.travel_min[0] - m, g.travel_max[0] + m],
                [g.travel_min[1] - m, g.travel_max[1] + m],
            ],
            v_max: p.v_max,
            tof_min: n.tof_min,
            l_margin: p.l_margin,
            stuck_distance: p.stuck_distance,
            stuck_time: p.stuck_time_ms.as_secs_f64(),
            filter_time: p.filter_ms.as_secs_f64(),
            max_hold: p.max_hold_ms * 1e-3,
        }
    }
}

/// What the gate made of one sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verdict {
    /// The sample the controller uses: held values carry their old sample time.
    pub sample: Sample,
    /// [`HELD_XI`] << j, [`HELD_L`] << j, [`HELD_ENCODER`].
    pub held: u8,
    /// ln ξ_j of `sample` (−∞ for ξ_j ≤ 0), so the controller takes no second logarithm.
    pub ln_xi: [f64; 2],
}

/// ln ξ, or −∞ for ξ ≤ 0.
#[inline]
pub(crate) fn ln_or_neg_inf(xi: f64) -> f64 {
    if xi > 0.0 {
        xi.ln()
    } else {
        f64::NEG_INFINITY
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Good {
    xi: f64,
    ln_xi: f64,
    l: f64,
    l_valid: bool,
    /// Sample time of the last accepted ξ [s].
    t_xi: f64,
    /// Sample time of the last accepted l [s].
    t_l: f64,
    /// Sample time since which ξ / l is held, if it is.
    xi_held_since: Option<f64>,
    l_held_since: Option<f64>,
}

/// The per-sample gate (see the module header).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleGate {
    good: [Good; 2],
    init: bool,
}

impl Default for SampleGate {
    fn default() -> Self {
        Self::new()
    }
}

/// Whether the encoder values are physically possible.
#[inline]
pub fn encoder_plausible(p: &PlausibilityParams, s: &Sample) -> bool {
    // `&`, not `&&`: no short circuit, so the six comparisons need no branch each.
    let ok = |j: usize| {
        (s.x[j] >= p.x_range[j][0]) & (s.x[j] <= p.x_range[j][1]) & (s.v[j].abs() <= p.v_max)
    };
    ok(0) & ok(1)
}

impl SampleGate {
    /// A gate that accepts the next sample as its reference.
    pub const fn new() -> Self {
        Self {
            good: [Good {
                xi: 0.0,
                ln_xi: 0.0,
                l: 0.0,
                l_valid: false,
                t_xi: 0.0,
                t_l: 0.0,
                xi_held_since: None,
                l_held_since: None,
            }; 2],
            init: false,
        }
    }

    /// Takes `s` (finite, encoder already checked) as the reference.
    pub fn reset(&mut self, s: &Sample) {
        self.reset_ln(s, [ln_or_neg_inf(s.xi[0]), ln_or_neg_inf(s.xi[1])]);
    }

    fn reset_ln(&mut self, s: &Sample, ln_xi: [f64; 2]) {
        for j in 0..2 {
            self.good[j] = Good {
                xi: s.xi[j],
                ln_xi: ln_xi[j],
                l: s.l[j],
                l_valid: s.l_valid[j],
                t_xi: s.t_xi[j],
                t_l: s.t_xi[j],
                xi_held_since: None,
                l_held_since: None,
            };
        }
        self.init = true;
    }

    /// How long ξ_j / l_j has been held at sample time `t` [s] (0 if not held).
    pub fn held_for(&self, j: usize, t: f64) -> f64 {
        let g = &self.good[j];
        let since = match (g.xi_held_since, g.l_held_since) {
            (Some(a), Some(b)) => a.min(b),
            (Some(a), None) | (None, Some(a)) => a,
            (None, None) => return 0.0,
        };
        (t - since).max(0.0)
    }

    /// Filters one finite sample (see the module header). An implausible
    /// encoder reading returns `None` and leaves the gate untouched.
    pub fn filter(&mut self, p: &PlausibilityParams, s: &Sample) -> Option<Verdict> {
        self.filter_ln(p, s, [ln_or_neg_inf(s.xi[0]), ln_or_neg_inf(s.xi[1])])
    }

    /// [`SampleGate::filter`] with ln ξ_j of `s` (−∞ for ξ_j ≤ 0) already
    /// taken, so the controller takes each logarithm once per step; inlined
    /// into [`super::Mvdc::step`] so the verdict is never built in memory.
    #[inline(always)]
    pub(crate) fn filter_ln(
        &mut self,
        p: &PlausibilityParams,
        s: &Sample,
        ln_xi: [f64; 2],
    ) -> Option<Verdict> {
        if !p.enabled {
            return Some(Verdict {
                sample: *s,
                held: 0,
                ln_xi,
            });
        }
        if !encoder_plausible(p, s) {
            return None;
        }
        if !self.init {
            self.reset_ln(s, ln_xi);
            return Some(Verdict {
                sample: *s,
                held: 0,
                ln_xi,
            });
        }
        let mut out = *s;
        let mut held = 0;
        let mut out_ln = ln_xi;
        // The object surface moves relative to finger j at most as fast as
        // both fingers plus what the encoders cannot see.
        let speed = s.v[0].abs() + s.v[1].abs() + p.surface_speed;
        for j in 0..2 {
            let g = &mut self.good[j];
            let t = s.t_xi[j];
            let ln_xi = ln_xi[j];
            let dt = (t - g.t_xi).max(0.0);
            // No valid reference (ξ ≤ 0 so far): the first valid ξ is taken.
            let no_ref = g.ln_xi == f64::NEG_INFINITY;
            if no_ref || (ln_xi - g.ln_xi).abs() <= p.xi_band + p.xi_slope * speed * dt {
                g.xi = s.xi[j];
                g.ln_xi = ln_xi;
                g.t_xi = t;
                g.xi_held_since = None;
            } else {
                // Held: the old value with its old sample time, so the
                // controller forms no rate from it (the sample "did not arrive").
                out.xi[j] = g.xi;
                out.t_xi[j] = g.t_xi;
                out_ln[j] = g.ln_xi;
                held |= HELD_XI << j;
                g.xi_held_since.get_or_insert(t);
            }
            // l: an invalid reading (nothing in range) passes as invalid; a
            // valid one after an invalid one is an object entering the range.
            let dt = (t - g.t_l).max(0.0);
            let l_ok = !s.l_valid[j] || !g.l_valid || (s.l[j] - g.l).abs() <= p.l_band + speed * dt;
            if l_ok {
                g.l = s.l[j];
                g.l_valid = s.l_valid[j];
                g.t_l = t;
                g.l_held_since = None;
            } else {
                out.l[j] = g.l;
                out.l_valid[j] = g.l_valid;
                held |= HELD_L << j;
                g.l_held_since.get_or_insert(t);
            }
        }
        Some(Verdict {
            sample: out,
            held,
            ln_xi: out_ln,
        })
    }
}

/// Low-pass with time constant `tau` over a step `dt` (no `exp`: dt ≪ tau).
#[inline]
fn ema(y: f64, x: f64, dt: f64, tau: f64) -> f64 {
    y + (x - y) * (dt / (tau + dt))
}

/// Time constant of the object-width estimate W [s]: slow next to a stuck
/// sensor's drift, so the drift shows in the residual instead of in W.
const WIDTH_TIME: f64 = 0.5;
/// Longest ξ-against-l comparison window [s]; a slower motion starts over.
const XI_L_WINDOW: f64 = 0.5;
/// ξ_j and l_j disagree when one moved less than this fraction of the other.
const XI_L_AGREE: f64 = 0.25;
/// In contact, ξ_j is frozen when it moved less than this fraction of the
/// other finger's ξ while the gap closed: a ratio, so neither eq. 14's slope
/// nor the object's reflectance enter (only that both fingertips sink in).
const XI_PAIR_RATIO: f64 = 0.1;

/// Which cross-checks apply: the grasp phase the supervisor is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// No grasp: the monitor rests and forgets.
    Off,
    /// Fingers closing, no contact yet: every check, and W is learned.
    Approach,
    /// Contact or holding: no level check against W (the object deforms);
    /// one-sided checks only, and dropouts count.
    Contact,
    /// Fingers opening after a grasp: one-sided checks (an object still
    /// recovering its width never makes a sensor look stuck).
    Release,
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Anchor {
    t: f64,
    ln_xi: f64,
    l: f64,
}

/// Stuck-sensor detection over the grasp (see the module header). Fed once
/// per tick with the controller's sample; reports the finger of a sensor
/// whose readings contradict the other measurements.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StuckMonitor {
    p: PlausibilityParams,
    /// d ln ξ/dl model: eq. 14's |c| or eq. 7's n and l0.
    model: (RliModel, f64, f64, f64),
    gate: SampleGate,
    last_t: Option<f64>,
    prev: Option<Sample>,
    /// W estimate x₁ − x₂ − (l₁ + l₂) [m] and whether it is set.
    width: Option<f64>,
    /// Filtered level residual (both O-ToF informative) [m].
    resid: f64,
    /// Filtered "reads its minimum but should see the object farther" per finger [m].
    at_min: [f64; 2],
    /// Since when a cross-check has been above its bound (sample time) and for which finger.
    over: Option<(f64, usize)>,
    /// Filtered ln ξ_j and l_j for the ξ-against-l check.
    filt: [Option<(f64, f64)>; 2],
    anchor: [Option<Anchor>; 2],
    xi_l_over: [Option<f64>; 2],
    /// Recent change of each finger's O-ToF reading (0 for a frozen one) [m].
    activity: [f64; 2],
    /// Filtered ln ξ_j for the ξ-pair check (contact).
    pair_filt: Option<[f64; 2]>,
    /// Where the ξ-pair window started: sample time, filtered ln ξ, gap
    /// x₁ − x₂, the O-ToF readings.
    pair_anchor: Option<(f64, [f64; 2], f64, [f64; 2])>,
    /// Since when the ξ-pair check has found a ξ frozen (sample time).
    pair_over: Option<f64>,
    verdict: Option<usize>,
}

impl StuckMonitor {
    /// A monitor for validated sections (a `&Config` converts into them).
    pub fn new<'a>(c: impl Into<ControlSections<'a>>) -> Self {
        let c = c.into();
        let n = c.sensor;
        Self::with(
            PlausibilityParams::from_config(c),
            (n.rli_model, n.rli_c.abs(), n.power_n, n.power_l0),
        )
    }

    fn with(p: PlausibilityParams, model: (RliModel, f64, f64, f64)) -> Self {
        Self {
            p,
            model,
            gate: SampleGate::new(),
            last_t: None,
            prev: None,
            width: None,
            resid: 0.0,
            at_min: [0.0; 2],
            over: None,
            filt: [None; 2],
            anchor: [None; 2],
            xi_l_over: [None; 2],
            activity: [0.0; 2],
            pair_filt: None,
            pair_anchor: None,
            pair_over: None,
            verdict: None,
        }
    }

    /// |d ln ξ/dl| of the sensor model at distance `l` [1/m].
    fn slope(&self, l: f64) -> f64 {
        match self.model {
            (RliModel::Exponential, c, _, _) => c,
            (RliModel::Power, _, n, l0) => n / (l + l0).max(1e-6),
        }
    }

    /// The finger (0, 1) of a sensor found stuck or implausible during this
    /// grasp, if any. Cleared when the grasp ends ([`StuckMonitor::update`]
    /// with `active` false).
    pub fn implausible(&self) -> Option<usize> {
        self.verdict
    }

    /// Takes the sample of this tick. `skew` is how far apart in time the
    /// sensor and encoder values of `s` were received [s] (their mismatch
    /// while moving is not a sensor's fault); `rli_saturated` is each
    /// sensor's own flag that ξ_j is at its top (it then stops following
    /// the sinkage); `phase` selects the checks ([`Phase::Off`]: the monitor
    /// rests and forgets).
    pub fn update(&mut self, s: &Sample, skew: f64, rli_saturated: [bool; 2], phase: Phase) {
        if phase == Phase::Off || !self.p.enabled {
            if self.last_t.is_some() || self.verdict.is_some() {
                *self = Self::with(self.p, self.model);
            }
            return;
        }
        let finite = s.t.is_finite()
            && s.t_xi
                .iter()
                .chain(&s.x)
                .chain(&s.v)
                .chain(&s.xi)
                .chain(&s.l)
                .all(|v| v.is_finite());
        if !finite || self.last_t.is_some_and(|t| s.t <= t) {
            return; // nothing new (or the controller's NonFinite path handles it)
        }
        let dt = self.last_t.map_or(0.0, |t| s.t - t);
        self.last_t = Some(s.t);
        let Some(v) = self.gate.filter(&self.p, s) else {
            return; // impossible encoder values: the travel-limit check owns them
        };
        let p = self.p;
        for j in 0..2 {
            if phase != Phase::Release && self.gate.held_for(j, s.t) > p.max_hold {
                self.verdict.get_or_insert(j); // a dropout too long to ride through
            }
        }
        let s = v.sample;
        let held = |j: usize| v.held & ((HELD_XI | HELD_L) << j) != 0;
        let informative = |j: usize| !held(j) && s.l_valid[j] && s.l[j] > p.tof_min + p.l_margin;
        let at_min = |j: usize| !held(j) && s.l_valid[j] && s.l[j] <= p.tof_min + p.l_margin;
        if let Some(prev) = self.prev {
            for j in 0..2 {
                // The level check is about l: a frozen O-ToF has no activity.
                let d = (s.l[j] - prev.l[j]).abs();
                if d.is_finite() {
                    self.activity[j] = ema(self.activity[j], d, dt, p.filter_time);
                }
            }
        }
        self.prev = Some(s);
        let tol = p.stuck_distance + (s.v[0].abs() + s.v[1].abs()) * skew.max(0.0);
        let gap = s.x[0] - s.x[1];

        // Level cross-check: l₁ + l₂ + W = x₁ − x₂ for a rigid object between
        // the fingers (exact in the sim's object model, eq. 13 before contact).
        let mut over = None;
        if phase == Phase::Approach && informative(0) && informative(1) {
            let w_now = gap - s.l[0] - s.l[1];
            let w = *self.width.get_or_insert(w_now);
            self.resid = ema(self.resid, w_now - w, dt, p.filter_time);
            if self.resid.abs() < 0.5 * p.stuck_distance {
                self.width = Some(ema(w, w_now, dt, WIDTH_TIME));
            }
            self.at_min = [0.0; 2];
            if self.resid.abs() > tol {
                // The frozen one is the one whose readings stopped changing.
                over = Some(usize::from(self.activity[1] < self.activity[0]));
            }
        } else {
            self.resid = 0.0;
            for (j, k) in [(0, 1), (1, 0)] {
                match self.width {
                    Some(w) if at_min(j) && informative(k) => {
                        // Reads "at the object" while the gap and the other
                        // sensor put the object farther away.
                        let m = (gap - w - s.l[k] - (p.tof_min + p.l_margin)).max(0.0);
                        self.at_min[j] = ema(self.at_min[j], m, dt, p.filter_time);
                        if self.at_min[j] > tol {
                            over = Some(j);
                        }
                    }
                    _ => self.at_min[j] = 0.0,
                }
            }
        }

        // ξ_j against l_j (same frame, so no skew): by eq. 14 both move together.
        for j in 0..2 {
            if !informative(j) || s.xi[j] <= 0.0 {
                self.filt[j] = None;
                self.anchor[j] = None;
                self.xi_l_over[j] = None;
                continue;
            }
            let (ln0, l0) = self.filt[j].unwrap_or((s.xi[j].ln(), s.l[j]));
            let f = (
                ema(ln0, s.xi[j].ln(), dt, p.filter_time),
                ema(l0, s.l[j], dt, p.filter_time),
            );
            self.filt[j] = Some(f);
            let a = *self.anchor[j].get_or_insert(Anchor {
                t: s.t,
                ln_xi: f.0,
                l: f.1,
            });
            let dl = f.1 - a.l;
            let dl_xi = -(f.0 - a.ln_xi) / self.slope(f.1); // eq. 14: Δln ξ = c·Δl, c < 0
            let span = dl.abs().max(dl_xi.abs());
            if span >= p.stuck_distance {
                if (dl - dl_xi).abs() > (1.0 - XI_L_AGREE) * span {
                    let since = *self.xi_l_over[j].get_or_insert(s.t);
                    if s.t - since >= p.stuck_time {
                        self.verdict.get_or_insert(j);
                    }
                } else {
                    self.anchor[j] = None;
                    self.xi_l_over[j] = None;
                }
            } else if s.t - a.t > XI_L_WINDOW {
                self.anchor[j] = None;
            }
        }

        self.xi_pair(&s, v.ln_xi, v.held, rli_saturated, phase, dt);

        match (over, self.over) {
            (None, _) => self.over = None,
            (Some(j), None) => self.over = Some((s.t, j)),
            (Some(_), Some((since, j))) => {
                if s.t - since >= p.stuck_time {
                    self.verdict.get_or_insert(j);
                }
            }
        }
    }
}

impl StuckMonitor {
    /// The ξ-pair check (contact and holding, both O-ToF at their minimum):
    /// there the checks above have nothing to compare, but both
    /// fingertips sink into the object as the gap x₁ − x₂ closes, and each
    /// ξ_j rises with its sinkage (eq. 14, the premise of eq. 6). Only while
    /// the gap is below the width W learned on the approach (both tips in
    /// the object; no W learned: no check). Over a window in which the gap
    /// closed by half of `stuck_distance`, a ξ_j that moved
    /// less than [`XI_PAIR_RATIO`] of the other — which itself moved at least
    /// a quarter of the closure by eq. 14 — for `stuck_time` is frozen.
    /// A ratio of the two sensors, so a slope or reflectance unlike the
    /// configured model's changes nothing; not while a ξ is held,
    /// non-positive or saturated (its own flag). `ln_xi` is the gate's
    /// ln ξ_j of `s`.
    fn xi_pair(
        &mut self,
        s: &Sample,
        ln_xi: [f64; 2],
        held: u8,
        sat: [bool; 2],
        phase: Phase,
        dt: f64,
    ) {
        let p = self.p;
        let ok = |j: usize| held & (HELD_XI << j) == 0 && s.xi[j] > 0.0 && !sat[j];
        if phase != Phase::Contact || !(ok(0) && ok(1)) {
            self.pair_filt = None;
            self.pair_anchor = None;
            self.pair_over = None;
            return;
        }
        let f = match self.pair_filt {
            Some(f) => [
                ema(f[0], ln_xi[0], dt, p.filter_time),
                ema(f[1], ln_xi[1], dt, p.filter_time),
            ],
            None => ln_xi,
        };
        self.pair_filt = Some(f);
        let gap = s.x[0] - s.x[1];
        // Both tips are in the object by the encoders: the gap is below the
        // width W learned on the approach (a pushed object keeps the gap at
        // W; an O-ToF with a blind zone, tof_min 2.5 mm, reads its minimum
        // while its finger is still up to 3.5 mm away). No W learned: no check.
        if !self.width.is_some_and(|w| gap < w - 0.1 * p.stuck_distance) {
            self.pair_anchor = None;
            self.pair_over = None;
            return;
        }
        // And both fingertips touch: each O-ToF reads its minimum, or the very
        // value it read when the window began (a frozen one). While one reads
        // a changing distance, that finger still closes alone — the first to
        // touch pushes the massless object along without sinking in, its ξ
        // still — and the window starts over (the ξ-against-l check covers
        // a finger that still sees the object).
        let touching =
            |j: usize, l0: f64| s.l_valid[j] && (s.l[j] <= p.tof_min + p.l_margin || s.l[j] == l0);
        let (t0, f0, gap0, _) = match self.pair_anchor {
            Some(a) if touching(0, a.3[0]) && touching(1, a.3[1]) => a,
            _ => {
                self.pair_over = None;
                *self.pair_anchor.insert((s.t, f, gap, s.l))
            }
        };
        let closed = gap0 - gap;
        // Half of stuck_distance: the gap closure is the encoders' (no O-ToF
        // noise), and a live ξ moves by |c|·(its share) over it, ≫ its noise.
        if closed >= 0.5 * p.stuck_distance {
            let d = [(f[0] - f0[0]).abs(), (f[1] - f0[1]).abs()];
            // The finger whose ξ moved less, against the one that moved.
            let (j, k) = if d[0] < d[1] { (0, 1) } else { (1, 0) };
            let moved = d[k] / self.slope(0.0) >= XI_L_AGREE * closed;
            if moved && d[j] < XI_PAIR_RATIO * d[k] {
                let since = *self.pair_over.get_or_insert(s.t);
                if s.t - since >= p.stuck_time {
                    self.verdict.get_or_insert(j);
                }
            } else {
                self.pair_anchor = None;
                self.pair_over = None;
            }
        } else {
            self.pair_over = None;
            if s.t - t0 > XI_L_WINDOW || closed < -p.stuck_distance {
                // Too slow, or opening: start over.
                self.pair_anchor = None;
            }
        }
    }
}
