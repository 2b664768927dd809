//! Whether the controller's discrete steps are stable at the control
//! period: the parameter check of `crate::config` and of the daemon's
//! runtime gains. Not used by the loop's step itself.
//!
//! Two maps advance the controller's second-order objects
//! `M·ë + D·ė + K·e = f` by one interval h:
//! - virtual dynamics 2, 1 and A (eqs. 2, 4, 10) by one RK4 step
//!   ([`super::vdyn::Step`]): the mode of an eigenvalue λ of the object is
//!   multiplied by R(λh), R(z) = 1 + z + z²/2 + z³/6 + z⁴/24, each step
//!   ([`rk4`]). On the real axis |R| ≤ 1 means |λ|·h ≤ 2.785, on the
//!   imaginary axis |λ|·h ≤ 2√2; in between the boundary |R(z)| = 1 is
//!   evaluated from R itself.
//! - the impedance law (eq. 5) by the physical finger: u = −D_i·ẋ − K_i·x
//!   from the sample, held for h by the drive (zero-order hold), on the
//!   finger mass m ([`impedance`]). This is not an RK4 step and its region
//!   is smaller: it is stable iff D_i·h < 2m and K_i·h < 2·D_i (critically
//!   damped: ω·h < 1, against RK4's 2.785).
//!
//! The margin, [`PERIOD_MARGIN`]: each map must be stable at twice the
//! period. The step length is the interval between sample times, not the
//! configured period, so this keeps the dynamics stable when every other
//! sample is lost or the sensors run at half the loop rate. The stable set
//! of both maps along each ray s·λ (s ≥ 0) is one interval from 0 (tested
//! below), so stability at 2h implies it at every shorter step.
//!
//! The objects are coupled one way (2 → 1 → the impedance's target,
//! A → K_i), so the step of the cascade is stable iff each object's is. What
//! this does not cover: the loops through the object and the sensors
//! (f_s, f_pj and f_pd depend on ξ, which the fingers' motion changes), and
//! a K_i that varies in time (it varies slowly: eq. 10).

use super::vdyn::VParams;
use std::fmt;

/// Each map must be stable at this multiple of the control period (see the
/// module documentation for why 2).
pub const PERIOD_MARGIN: f64 = 2.0;

/// Growth per step below this (|multiplier|² − 1) is rounding, not
/// instability: a mode growing that fast doubles in ~7·10¹¹ steps (22
/// years at 1 kHz). It lets the marginal modes pass that are not numerical
/// instabilities: K = 0 (virtual dynamics A, eigenvalue 0: RK4 keeps the
/// linear invariant exactly) and an undamped object whose tiny RK4
/// dissipation rounds away.
const ROUNDING: f64 = 1e-12;

/// An eigenvalue λ = re + i·im [1/s] (of a pair, the one with im ≥ 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Eigenvalue {
    /// Real part [1/s].
    pub re: f64,
    /// Imaginary part [1/s].
    pub im: f64,
}

impl Eigenvalue {
    fn scale(self, s: f64) -> Self {
        Self {
            re: self.re * s,
            im: self.im * s,
        }
    }
}

impl fmt::Display for Eigenvalue {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.im == 0.0 {
            write!(f, "{}", Short(self.re))
        } else {
            write!(f, "{} ± {}i", Short(self.re), Short(self.im.abs()))
        }
    }
}

/// A number to 6 significant digits, without trailing zeros.
pub struct Short(pub f64);

impl fmt::Display for Short {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let v = self.0;
        if v == 0.0 || !v.is_finite() {
            return write!(f, "{v}");
        }
        let mag = v.abs().log10().floor();
        if !(-4.0..6.0).contains(&mag) {
            let e = format!("{v:.5e}");
            let (mantissa, exp) = e.split_once('e').unwrap_or((&e, "0"));
            let mantissa = mantissa.trim_end_matches('0').trim_end_matches('.');
            return write!(f, "{mantissa}e{exp}");
        }
        let s = format!("{v:.*}", (5.0 - mag) as usize);
        let s = if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.')
        } else {
            &s
        };
        f.write_str(s)
    }
}

/// Why a step is unstable: an eigenvalue whose mode grows at
/// [`PERIOD_MARGIN`] × `period`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Instability {
    /// The object's eigenvalue (continuous time) [1/s].
    pub eigenvalue: Eigenvalue,
    /// The period checked [s].
    pub period: f64,
    /// |multiplier| of that mode per step of [`PERIOD_MARGIN`] × `period`
    /// (> 1; NaN or ∞ for a non-finite parameter).
    pub growth: f64,
    /// The longest period that would pass [s] (0 if none does).
    pub max_period: f64,
}

impl fmt::Display for Instability {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "eigenvalue {} 1/s at control.period = {} s: the mode grows ×{} per step of {} × the period (margin); stable up to control.period = {} s",
            self.eigenvalue,
            Short(self.period),
            Short(self.growth),
            PERIOD_MARGIN,
            Short(self.max_period),
        )
    }
}

/// The eigenvalues of `M·ë + D·ė + K·e`, λ = (−D ± √(D² − 4MK))/(2M); the
/// larger in modulus first (of a complex pair, the one with im > 0 first).
pub fn eigenvalues(p: &VParams) -> [Eigenvalue; 2] {
    let (a, c) = (p.d / p.m, p.k / p.m); // λ² + aλ + c = 0
    let half = 0.5 * a;
    let disc = half * half - c;
    if disc >= 0.0 {
        // q and c/q: no cancellation between −a/2 and the root.
        let q = -(half + disc.sqrt());
        let slow = if q == 0.0 { 0.0 } else { c / q };
        [
            Eigenvalue { re: q, im: 0.0 },
            Eigenvalue { re: slow, im: 0.0 },
        ]
    } else {
        let im = (-disc).sqrt();
        [
            Eigenvalue { re: -half, im },
            Eigenvalue { re: -half, im: -im },
        ]
    }
}

/// w = R(z) − 1 = z·(1 + z/2 + z²/6 + z³/24) (Horner).
fn rk4_w(z: Eigenvalue) -> Eigenvalue {
    let (x, y) = (z.re, z.im);
    let (mut re, mut im) = (1.0 / 24.0, 0.0);
    for coef in [1.0 / 6.0, 0.5, 1.0] {
        (re, im) = (re * x - im * y + coef, re * y + im * x);
    }
    Eigenvalue {
        re: re * x - im * y,
        im: re * y + im * x,
    }
}

/// R(z) of classic RK4: what one step of length h does to the mode of an
/// eigenvalue λ, z = λh.
pub fn rk4_multiplier(z: Eigenvalue) -> Eigenvalue {
    let w = rk4_w(z);
    Eigenvalue {
        re: 1.0 + w.re,
        im: w.im,
    }
}

/// |R(z)|² − 1 as 2·Re w + |w|² (w = R(z) − 1): no cancellation against 1,
/// so a slow mode's sign comes out right however small z is.
fn rk4_excess(z: Eigenvalue) -> f64 {
    let w = rk4_w(z);
    2.0 * w.re + w.re * w.re + w.im * w.im
}

fn rk4_stable_at(lambda: Eigenvalue, h: f64) -> bool {
    // NaN (a non-finite parameter) is unstable.
    rk4_excess(lambda.scale(h)) <= ROUNDING
}

/// The longest t in [0, h] with `stable(t)`, for a `stable` that holds on
/// an interval from 0 and fails at h.
fn max_period(stable: impl Fn(f64) -> bool, h: f64) -> f64 {
    let (mut lo, mut hi) = (0.0, h);
    for _ in 0..64 {
        let mid = 0.5 * (lo + hi);
        if stable(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

/// The RK4 step of the object `p` at `period` (checked at
/// [`PERIOD_MARGIN`] × `period`): Ok, or its eigenvalue whose mode grows.
pub fn rk4(p: &VParams, period: f64) -> Result<(), Instability> {
    let h = PERIOD_MARGIN * period;
    for lambda in eigenvalues(p) {
        if !rk4_stable_at(lambda, h) {
            let growth = (1.0 + rk4_excess(lambda.scale(h))).sqrt();
            return Err(Instability {
                eigenvalue: lambda,
                period,
                growth,
                max_period: max_period(|t| rk4_stable_at(lambda, PERIOD_MARGIN * t), period),
            });
        }
    }
    Ok(())
}

/// Spectral radius of the sampled impedance loop over one step h: the
/// finger `m·ẍ = u`, u = −d·ẋ − k·x sampled at the step's start and held.
/// Exact: x⁺ = x + h·ẋ + h²/(2m)·u, ẋ⁺ = ẋ + h/m·u, so the map is
/// [[1 − c h²/2, h − a h²/2], [−c h, 1 − a h]] (a = d/m, c = k/m), with
/// trace 2 − a h − c h²/2 and determinant 1 − a h + c h²/2 (Jury: stable
/// iff a h < 2 and c h < 2a).
pub fn impedance_radius(m: f64, d: f64, k: f64, h: f64) -> f64 {
    let (ah, ch2) = (d / m * h, k / m * h * h);
    let tr = 2.0 - ah - 0.5 * ch2;
    let det = 1.0 - ah + 0.5 * ch2;
    let half = 0.5 * tr;
    let disc = half * half - det;
    if disc >= 0.0 {
        half.abs() + disc.sqrt()
    } else {
        det.sqrt() // a complex pair: |μ|² = det
    }
}

fn impedance_stable_at(m: f64, d: f64, k: f64, h: f64) -> bool {
    let r = impedance_radius(m, d, k, h);
    r * r - 1.0 <= ROUNDING
}

/// The impedance law (eq. 5) with stiffness `k_i`, D_i = 2ζ√(m K_i)
/// (eq. 11), on the finger mass `m`, sampled at `period` (checked at
/// [`PERIOD_MARGIN`] × `period`). Ok, or the instability, with the
/// continuous-time eigenvalue of `m s² + D_i s + K_i` (the faster one).
/// The map depends on ω·h and ζ only (ω = √(K_i/m)) and its stable set in
/// ω·h is an interval from 0, so the largest K_i decides for every smaller one.
pub fn impedance(m: f64, zeta: f64, k_i: f64, period: f64) -> Result<(), Instability> {
    sampled_pd(m, 2.0 * zeta * (m * k_i).sqrt(), k_i, period)
}

/// Any PD law u = −d·ẋ − k·x on the finger mass `m`, sampled at `period`
/// with the force held (checked at [`PERIOD_MARGIN`] × `period`): the
/// impedance law, and the daemon's hold law (`safety.hold_kp`/`hold_kd`).
pub fn sampled_pd(m: f64, d: f64, k_i: f64, period: f64) -> Result<(), Instability> {
    let h = PERIOD_MARGIN * period;
    if impedance_stable_at(m, d, k_i, h) {
        return Ok(());
    }
    Err(Instability {
        eigenvalue: eigenvalues(&VParams { m, d, k: k_i })[0],
        period,
        growth: impedance_radius(m, d, k_i, h),
        max_period: max_period(
            |t| impedance_stable_at(m, d, k_i, PERIOD_MARGIN * t),
            period,
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::vdyn::{VParams, VState};

    /// Real root of x³ + 4x² + 12x + 24 (R(x) = 1, x < 0).
    const RK4_REAL: f64 = 2.785_293_563_405_282;

    #[test]
    fn rk4_multiplier_is_the_step_s_polynomial_and_meets_the_known_bounds() {
        // R is what one step does to a mode: K = 0, D > 0, one eigenvalue
        // −D/M; the velocity alone decays by R(−D/M·h) per step.
        let p = VParams {
            m: 2.0,
            d: 3.0,
            k: 0.0,
        };
        let h = 0.4;
        let s = p.step(VState { pos: 0.0, vel: 1.0 }, 0.0, h);
        let r = rk4_multiplier(Eigenvalue {
            re: -p.d / p.m * h,
            im: 0.0,
        });
        assert!((s.vel - r.re).abs() < 1e-15 && r.im == 0.0, "{s:?} {r:?}");
        // Boundary points.
        let ex = |re, im| rk4_excess(Eigenvalue { re, im });
        assert!(ex(-RK4_REAL * (1.0 - 1e-9), 0.0) < 0.0);
        assert!(ex(-RK4_REAL * (1.0 + 1e-9), 0.0) > 0.0);
        let y = 8f64.sqrt();
        assert!(ex(0.0, y * (1.0 - 1e-9)) < 0.0);
        assert!(ex(0.0, y * (1.0 + 1e-9)) > 0.0);
        assert_eq!(ex(0.0, 0.0), 0.0);
        // A slow mode: |R|² − 1 < 0 however small z is (no rounding to 1).
        for x in [1e-3, 1e-6, 1e-9] {
            assert!(ex(-x, 0.0) < 0.0, "{x}");
            assert!(ex(-x, x).is_sign_negative(), "{x}");
        }
    }

    #[test]
    fn eigenvalues_solve_the_characteristic_equation() {
        for (m, d, k) in [
            (1.0, 12.0, 36.0),
            (1.0, 10.0, 25.0),
            (1.0, 10.0, 0.0),
            (5e-4, 10.0, 25.0),
            (1.0, 0.5, 1e6),
            (1.0, 0.0, 4.0),
            (1.0, 0.0, 0.0),
        ] {
            for l in eigenvalues(&VParams { m, d, k }) {
                // m λ² + d λ + k = 0, relative to the terms' size.
                let re = m * (l.re * l.re - l.im * l.im) + d * l.re + k;
                let im = m * 2.0 * l.re * l.im + d * l.im;
                let scale = m * (l.re * l.re + l.im * l.im) + d * l.re.abs().max(l.im.abs()) + k;
                assert!(
                    re.hypot(im) <= 1e-12 * scale.max(1e-300),
                    "{m} {d} {k}: {l:?}"
                );
            }
        }
        let [a, b] = eigenvalues(&VParams {
            m: 1.0,
            d: 0.0,
            k: 4.0,
        });
        assert_eq!(
            (a, b),
            (
                Eigenvalue { re: 0.0, im: 2.0 },
                Eigenvalue { re: 0.0, im: -2.0 }
            )
        );
    }

    /// The predicate against the map itself: iterate the RK4 step of the
    /// object from a unit state for many steps and compare growth with
    /// the verdict, across stable, boundary-near and unstable objects.
    #[test]
    fn rk4_verdict_matches_iterating_the_step() {
        let h = 1e-3;
        let mut checked = 0;
        for &(m, d, k) in &[
            (1.0, 12.0, 36.0),  // paper vd2
            (1.0, 10.0, 25.0),  // paper vd1
            (1.0, 10.0, 0.0),   // paper vdA
            (5e-4, 10.0, 25.0), // issue 21: m_a1
            (1.0, 3000.0, 0.0), // issue 21: d_aa
            (1.0, 5000.0, 0.0),
            (1.0, 0.0, 1.9e6),    // z = ±2.76i at 2h: |R| 0.83
            (1.0, 0.0, 2.1e6),    // z = ±2.90i: |R| 1.19
            (1.0, 1000.0, 1e6),   // z = −1 ± 1.73i at 2h: |R| 0.58
            (1.0, 1200.0, 1.5e6), // z = −1.2 ± 2.14i: |R| 0.82
            (1.0, 1000.0, 2e6),   // z = −1 ± 2.65i: |R| 1.11
            (1.0, 200.0, 3e6),    // z = −0.2 ± 3.46i: |R| 3.27
        ] {
            let p = VParams { m, d, k };
            // The step at 2h is what the check judges.
            let verdict = rk4(&p, h).is_ok();
            let pm = p.per_mass();
            let st = pm.over(PERIOD_MARGIN * h);
            let mut worst = 0.0_f64;
            for s0 in [VState { pos: 1.0, vel: 0.0 }, VState { pos: 0.0, vel: 1.0 }] {
                let mut s = s0;
                for _ in 0..20_000 {
                    s = pm.advance(s, 0.0, st);
                }
                // NaN (overflowed) counts as grown; f64::max would drop it.
                let n = s.pos.abs() + s.vel.abs() * 2.0 * h;
                worst = if n.is_nan() {
                    f64::INFINITY
                } else {
                    worst.max(n)
                };
            }
            // Unstable: grown beyond any scale (or non-finite); stable: bounded.
            let grew = worst >= 1e3;
            assert_eq!(
                verdict, !grew,
                "{p:?}: verdict {verdict}, |state| {worst:e}"
            );
            checked += 1;
        }
        assert_eq!(checked, 12);
    }

    #[test]
    fn the_stable_set_along_each_ray_is_one_interval_from_zero() {
        // So stability at PERIOD_MARGIN·h implies it at every shorter step,
        // and the bisection of max_period finds the one boundary. Rays over
        // the closed left half-plane (the objects' eigenvalues have
        // Re λ ≤ 0 for M > 0, D ≥ 0, K ≥ 0).
        for i in 0..=180 {
            let angle = std::f64::consts::FRAC_PI_2 * (1.0 + f64::from(i) / 180.0);
            let dir = Eigenvalue {
                re: angle.cos().min(0.0),
                im: angle.sin(),
            };
            let mut left = false;
            for j in 1..=4000 {
                let s = f64::from(j) * 1e-3; // |z| up to 4
                let inside = rk4_excess(dir.scale(s)) <= ROUNDING;
                assert!(!(left && inside), "ray {angle}: re-enters at |z| = {s}");
                left |= !inside;
            }
            assert!(left, "ray {angle} never leaves within |z| = 4");
        }
        // The impedance map in ω·h for ζ over three decades.
        for i in 0..=60 {
            let zeta = 0.01 * 10f64.powf(f64::from(i) / 20.0);
            let mut left = false;
            for j in 1..=4000 {
                let s = f64::from(j) * 1e-3 * 4.0 / zeta.max(1.0); // ω·h
                let inside = impedance_stable_at(1.0, 2.0 * zeta * s, s * s, 1.0);
                assert!(!(left && inside), "ζ {zeta}: re-enters at ω·h = {s}");
                left |= !inside;
            }
            assert!(left, "ζ {zeta} never leaves");
        }
    }

    #[test]
    fn impedance_bound_is_jury_s_and_matches_iterating_the_sampled_loop() {
        let (m, h) = (0.5, 1e-3);
        for zeta in [0.05, 0.1, 0.3, 0.5, 1.0, 2.0, 5.0] {
            for i in 0..=60 {
                let k = 10f64.powf(2.0 + f64::from(i) / 10.0); // 100 .. 1e8 N/m
                let d = 2.0 * zeta * (m * k).sqrt();
                let hh = PERIOD_MARGIN * h;
                let jury = d * hh < 2.0 * m && k * hh < 2.0 * d;
                // Left out near |μ| = 1, where 20 000 steps decide nothing.
                if (impedance_radius(m, d, k, hh) - 1.0).abs() < 1e-3 {
                    continue;
                }
                let verdict = impedance(m, zeta, k, h).is_ok();
                assert_eq!(verdict, jury, "ζ {zeta}, K {k}");
                // The loop as the drive runs it: u from the sample, held.
                let (mut x, mut v) = (1.0_f64, 0.0_f64);
                for _ in 0..20_000 {
                    let u = -d * v - k * x;
                    (x, v) = (x + hh * v + hh * hh / (2.0 * m) * u, v + hh / m * u);
                }
                let n = x.abs() + v.abs() * hh;
                let grew = n.is_nan() || n >= 1.0;
                assert_eq!(verdict, !grew, "ζ {zeta}, K {k}: x {x:e}");
            }
        }
    }

    #[test]
    fn the_paper_and_the_reports_max_period() {
        // Table II at 1 ms: every object far inside.
        for (m, d, k) in [(1.0, 12.0, 36.0), (1.0, 10.0, 25.0), (1.0, 10.0, 0.0)] {
            assert_eq!(rk4(&VParams { m, d, k }, 1e-3), Ok(()));
        }
        assert_eq!(impedance(0.5, 1.0, 8000.0, 1e-3), Ok(()));
        // d_aa = 3000: eigenvalue −3000, stable up to 2.785/(2·3000) s.
        let e = rk4(
            &VParams {
                m: 1.0,
                d: 3000.0,
                k: 0.0,
            },
            1e-3,
        )
        .unwrap_err();
        assert_eq!(
            e.eigenvalue,
            Eigenvalue {
                re: -3000.0,
                im: 0.0
            }
        );
        let want = RK4_REAL / (PERIOD_MARGIN * 3000.0);
        assert!((e.max_period / want - 1.0).abs() < 1e-9, "{e:?}");
        assert!(e.growth > 1.0, "{e:?}");
        assert!(rk4(
            &VParams {
                m: 1.0,
                d: 3000.0,
                k: 0.0
            },
            e.max_period
        )
        .is_ok());
        let s = e.to_string();
        assert!(
            s.starts_with("eigenvalue -3000 1/s at control.period = 0.001 s"),
            "{s}"
        );
        // A non-finite parameter is unstable, not a panic.
        let e = rk4(
            &VParams {
                m: 1.0,
                d: 1e200,
                k: 1e300,
            },
            1e-3,
        )
        .unwrap_err();
        assert!(e.growth.is_nan() || e.growth > 1.0, "{e:?}");
        // Critically damped impedance: ω·2h < 1.
        let e = impedance(0.5, 1.0, 2e5, 1e-3).unwrap_err();
        let omega = (2e5_f64 / 0.5).sqrt();
        assert!(
            (e.max_period * PERIOD_MARGIN * omega - 1.0).abs() < 1e-9,
            "{e:?}"
        );
        // A double root: rounding of D² − 4MK moves it by ~√ε relative.
        assert!((e.eigenvalue.re / -omega - 1.0).abs() < 1e-6, "{e:?}");
    }

    #[test]
    fn short_numbers() {
        for (v, s) in [
            (-19997.4996874, "-19997.5"),
            (-3000.0, "-3000"),
            (0.001, "0.001"),
            (6.96e-5, "6.96e-5"),
            (1.375, "1.375"),
            (2.5e23, "2.5e23"),
        ] {
            assert_eq!(Short(v).to_string(), s);
        }
    }
}
