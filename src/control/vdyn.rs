//! Second-order virtual dynamics `M·ë + D·ė + K·e = f`, advanced by one
//! classic RK4 step per sample interval with `f` held constant (zero-order
//! hold).
//!
//! For this linear equation the four RK4 stages collapse into one map
//! (Cayley–Hamilton, see [`Step`]): the same polynomial in `dt` as the stage
//! chain, evaluated with its `dt`-only part computed once per interval and
//! shared by every object with the same parameters, so the state update is a
//! few dependent operations deep instead of four chained stages. It equals
//! the stage chain to rounding (tested against it below).
//!
//! RK4 preserves linear invariants exactly, so for virtual dynamics A
//! (`K = 0`) the quantity `M·ė + D·e − ∫f dt` is conserved to rounding: the
//! identity `D_aA·ΔK_i = ∫f_pd dt` of a settled grasp holds in discrete time.

/// Magnitudes below this are set to zero. A settled virtual object decays
/// exponentially; after minutes of holding its state would reach subnormal
/// floats, whose arithmetic is ~100× slower — a latency hazard in the loop.
/// No physical quantity here is anywhere near 1e-150 in SI units.
pub const TINY: f64 = 1e-150;

/// `v`, or zero where |v| < 1e-150 (see [`TINY`]'s reason). Shared with the plant.
#[inline]
pub fn flush(v: f64) -> f64 {
    if v.abs() < TINY {
        0.0
    } else {
        v
    }
}

/// Position and velocity of one virtual object (relative coordinates).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct VState {
    /// Position e.
    pub pos: f64,
    /// Velocity ė.
    pub vel: f64,
}

/// Mass, viscosity and elasticity of a virtual object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VParams {
    /// M (> 0).
    pub m: f64,
    /// D (≥ 0).
    pub d: f64,
    /// K (≥ 0).
    pub k: f64,
}

impl VParams {
    /// Advances `s` by `dt` under constant force `f` (one RK4 step).
    #[inline]
    pub fn step(&self, s: VState, f: f64, dt: f64) -> VState {
        let pm = self.per_mass();
        pm.advance(s, f, pm.over(dt))
    }

    /// The parameters divided by M, for [`PerMass::advance`] (the
    /// controller divides once per grasp, not once per object and step).
    #[inline]
    pub fn per_mass(&self) -> PerMass {
        let im = 1.0 / self.m;
        PerMass {
            im,
            a: self.d * im,
            c: self.k * im,
        }
    }
}

/// 1/M, D/M and K/M of a virtual object: `ë = f/M − (D/M)·ė − (K/M)·e`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PerMass {
    /// 1/M.
    pub im: f64,
    /// a = D/M.
    pub a: f64,
    /// c = K/M.
    pub c: f64,
}

/// 1/6 and 1/24 as products, not divisions.
const SIXTH: f64 = 1.0 / 6.0;
const TWENTY_FOURTH: f64 = 1.0 / 24.0;

/// One RK4 step of length h of the object `y' = A·y + b·f`,
/// `A = [[0, 1], [−c, −a]]`, `b = [0, 1/M]`, as the map
/// `y⁺ = y + h·Q(hA)·w` with `w = A·y + b·f` (the first stage) and
/// `Q(Z) = I + Z/2 + Z²/6 + Z³/24` (the stages' sum). With
/// `Z² = τZ − δI` (τ = tr Z = −a·h, δ = det Z = c·h²), `Q(Z) = q₀I + q₁Z`:
/// `q₀ = 1 − δ/6 − τδ/24`, `q₁ = 1/2 + τ/6 + (τ² − δ)/24`. Depends on h and
/// the parameters only.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// h·q₀.
    hq0: f64,
    /// h²·q₁.
    h2q1: f64,
}

impl PerMass {
    /// The RK4 map over an interval of length `dt` (once per interval and
    /// parameter set).
    #[inline]
    pub fn over(&self, dt: f64) -> Step {
        let tau = -self.a * dt;
        let delta = self.c * dt * dt;
        let q0 = 1.0 - delta * SIXTH - tau * delta * TWENTY_FOURTH;
        let q1 = 0.5 + tau * SIXTH + (tau * tau - delta) * TWENTY_FOURTH;
        Step {
            hq0: dt * q0,
            h2q1: dt * dt * q1,
        }
    }

    /// Advances `s` over `st`'s interval under constant force `f`.
    #[inline]
    pub fn advance(&self, s: VState, f: f64, st: Step) -> VState {
        let (x, v) = (s.pos, s.vel);
        // w = A·y + b·f, then A·w.
        let wv = f * self.im - self.a * v - self.c * x;
        let awv = -self.c * v - self.a * wv;
        VState {
            pos: flush(x + st.hq0 * v + st.h2q1 * wv),
            vel: flush(v + st.hq0 * wv + st.h2q1 * awv),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The classic RK4 stage chain the closed form must equal.
    fn rk4_stages(p: &VParams, s: VState, f: f64, dt: f64) -> VState {
        let accel = |x: f64, v: f64| (f - p.d * v - p.k * x) / p.m;
        let (x, v, h) = (s.pos, s.vel, 0.5 * dt);
        let (k1x, k1v) = (v, accel(x, v));
        let (k2x, k2v) = (v + h * k1v, accel(x + h * k1x, v + h * k1v));
        let (k3x, k3v) = (v + h * k2v, accel(x + h * k2x, v + h * k2v));
        let (k4x, k4v) = (v + dt * k3v, accel(x + dt * k3x, v + dt * k3v));
        VState {
            pos: x + dt / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x),
            vel: v + dt / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v),
        }
    }

    #[test]
    fn closed_form_equals_the_rk4_stage_chain() {
        // The controller's objects (Table II: virtual dynamics 2, 1 and A in
        // the units of eq. 10) and two off-default ones (light and stiff,
        // heavy and soft), over the intervals the controller integrates
        // (0.1 µs, its smallest, up to 50 ms, beyond `max_sample_gap`), from
        // random states and forces: equal to a few ulp of the state's scale
        // (|e| + dt·|ė| + dt²·|ë| for the position, |ė| + dt·|ë| for the rate).
        let objects = [
            VParams {
                m: 1.0,
                d: 12.0,
                k: 36.0,
            },
            VParams {
                m: 1.0,
                d: 10.0,
                k: 25.0,
            },
            VParams {
                m: 1.0,
                d: 10.0,
                k: 0.0,
            },
            VParams {
                m: 1e-3,
                d: 0.5,
                k: 50.0,
            },
            VParams {
                m: 20.0,
                d: 1.0,
                k: 0.1,
            },
        ];
        let mut seed = 0x9e37_79b9_7f4a_7c15_u64;
        let mut unit = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        let mut worst = 0.0_f64;
        for p in objects {
            for _ in 0..20_000 {
                // 0.1 µs .. 50 ms, log-uniform.
                let dt = 1e-7 * 10f64.powf(5.7 * (unit() + 1.0) / 2.0);
                // Within RK4's stability region only (|h·λ| ≤ 1): beyond it
                // both forms amplify their rounding differently, and the
                // controller's objects stay far inside it (vd2 at 50 ms: 0.9).
                if dt * (p.d + (p.k * p.m).sqrt()) / p.m > 1.0 {
                    continue;
                }
                let s = VState {
                    pos: unit() * 0.1,
                    vel: unit(),
                };
                let f = unit() * 10.0;
                let (a, b) = (p.step(s, f, dt), rk4_stages(&p, s, f, dt));
                assert!(
                    a.pos.is_finite() && a.vel.is_finite(),
                    "{p:?} {s:?} {f} {dt}"
                );
                let acc = (f.abs() + p.d * s.vel.abs() + p.k * s.pos.abs()) / p.m;
                let scale_x = s.pos.abs() + dt * s.vel.abs() + dt * dt * acc;
                let scale_v = s.vel.abs() + dt * acc;
                let e = ((a.pos - b.pos).abs() / scale_x).max((a.vel - b.vel).abs() / scale_v);
                // NaN-safe: a NaN difference fails here, it is not dropped by max.
                assert!(e < 16.0 * f64::EPSILON, "{p:?} {s:?} {f} {dt}: {e:e}");
                worst = worst.max(e);
            }
        }
        println!("worst relative difference {worst:e}");
    }

    #[test]
    fn matches_analytic_spring_damper_step_response() {
        // ζ = 1 critically damped: e(t) = F/K (1 − (1 + ωt) e^{−ωt}).
        let p = VParams {
            m: 1.0,
            d: 12.0,
            k: 36.0,
        };
        let mut s = VState::default();
        for _ in 0..1000 {
            s = p.step(s, 3.0, 1e-3);
        }
        let w: f64 = 6.0;
        let exact = 3.0 / 36.0 * (1.0 - (1.0 + w) * (-w).exp());
        assert!((s.pos - exact).abs() < 1e-10, "{} vs {exact}", s.pos);
    }

    #[test]
    fn settled_state_never_goes_subnormal() {
        let p = VParams {
            m: 1.0,
            d: 10.0,
            k: 25.0,
        };
        let mut s = VState { pos: 0.1, vel: 0.0 };
        for _ in 0..3_000_000 {
            s = p.step(s, 0.0, 1e-3); // 50 min of holding
        }
        assert!(s.pos == 0.0 || s.pos.is_normal());
        assert!(s.vel == 0.0 || s.vel.is_normal());
    }

    #[test]
    fn linear_invariant_is_conserved_when_k_is_zero() {
        let p = VParams {
            m: 1.0,
            d: 10.0,
            k: 0.0,
        };
        let mut s = VState::default();
        let mut impulse = 0.0;
        for i in 0..5000 {
            let f = ((i as f64) * 0.01).sin() * 50.0;
            s = p.step(s, f, 1e-3);
            impulse += f * 1e-3;
        }
        let invariant = p.m * s.vel + p.d * s.pos - impulse;
        assert!(invariant.abs() < 1e-9, "{invariant}");
    }
}
