//! Properties of the MVDC step for arbitrary inputs, and sample-time handling.

use proptest::prelude::*;
use proxgrip::config::Config;
use proxgrip::control::{GraspGains, Mvdc, Params, Sample};

fn params() -> Params {
    Params::from_config(&Config::default())
}

fn open_sample(t: f64) -> Sample {
    Sample {
        t,
        t_xi: [t, t],
        x: [0.11, -0.11],
        v: [0.0; 2],
        xi: [0.02, 0.001],
        l: [0.05, 0.11],
        l_valid: [true; 2],
    }
}

fn finite() -> impl Strategy<Value = f64> {
    prop_oneof![
        -1.0f64..1.0,
        -1e3f64..1e3,
        prop::num::f64::NORMAL,
        Just(0.0),
        Just(1e-300),
        Just(-1e300),
    ]
}

prop_compose! {
    fn sample()(dt in prop_oneof![Just(0.0), 1e-9f64..0.05, Just(-0.001)],
                x in prop::array::uniform2(finite()), v in prop::array::uniform2(finite()),
                xi in prop::array::uniform2(finite()), l in prop::array::uniform2(finite()),
                l_valid in prop::array::uniform2(any::<bool>())) -> (f64, Sample) {
        (dt, Sample { t: 0.0, t_xi: [0.0; 2], x, v, xi, l, l_valid })
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn output_finite_bounded_and_k_i_within_bounds(
        f_d in 0.01f64..50.0, d_pd in 0.0f64..5000.0,
        seq in prop::collection::vec(sample(), 1..64),
    ) {
        let p = params();
        let mut c = Mvdc::new(p);
        c.start(&open_sample(0.0), GraspGains { f_d, d_pd }).unwrap();
        let k_init = c.k_i_init().unwrap();
        let mut t = 0.0;
        for (dt, mut s) in seq {
            t += dt;
            s.t = t;
            s.t_xi = [t, t];
            let o = c.step(&s);
            for u in o.u {
                prop_assert!(u.is_finite() && u.abs() <= p.force_limit, "u = {u}");
            }
            let k = o.internals.k_i;
            prop_assert!(k >= p.k_i_floor && k <= k_init.max(p.k_i_floor), "K_i = {k}");
            let d_i = 2.0 * p.zeta * (p.m * k).sqrt(); // eq. 11
            prop_assert!((o.internals.d_i - d_i).abs() <= 1e-12 * d_i);
        }
    }

    #[test]
    fn internal_states_stay_bounded(
        d_pd in 0.0f64..5000.0,
        seq in prop::collection::vec(sample(), 1..64),
    ) {
        // One wild sample (x = 1e300) must not leave the virtual objects far
        // away for good: implausible encoder values are not integrated.
        let p = params();
        let mut c = Mvdc::new(p);
        c.start(&open_sample(0.0), GraspGains { f_d: 5.0, d_pd }).unwrap();
        let mut t = 0.0;
        for (dt, mut s) in seq {
            t += dt;
            s.t = t;
            s.t_xi = [t, t];
            let o = c.step(&s).internals;
            // x_v,2 follows x_d (within travel) plus K_s/K_a,2 and transients.
            prop_assert!(o.x_v2.abs() < 1.0, "x_v2 = {}", o.x_v2);
            // e_j ≤ D_p·max_log_rate/K_a,1 (critically damped): 12 m here.
            for x in o.x_v1 {
                prop_assert!(x.abs() < 20.0, "x_v1 = {x}");
            }
            let (k, k_dot) = c.k_i_free().unwrap();
            prop_assert!(k.is_finite() && k_dot.is_finite() && k.abs() < 1e9, "K = {k}, K̇ = {k_dot}");
        }
    }

    #[test]
    fn separate_sensor_clocks(
        delays in prop::collection::vec(prop::array::uniform2(0.0f64..0.004), 500),
        backwards in prop::collection::vec(any::<bool>(), 500),
    ) {
        // Each sensor board stamps its own time (t_xi ≠ t, jittered, now and
        // then out of order): the adaptation still integrates d ln ξ exactly.
        let times: Vec<f64> = (1..=500).map(|i| i as f64 * 1e-3).collect();
        let regular = k_i_after(&times, 0, |_, t| [t, t]);
        let fuzzed = k_i_after(&times, 0, |i, t| {
            let d = delays[i];
            let back = if backwards[i] { 0.002 } else { 0.0 };
            [t - d[0] - back, t - d[1]]
        });
        prop_assert!((regular - fuzzed).abs() < 1e-6, "{regular} vs {fuzzed}");
    }

    #[test]
    fn non_finite_sample_leaves_the_state_untouched(
        bad in prop_oneof![Just(f64::NAN), Just(f64::INFINITY), Just(f64::NEG_INFINITY), Just(1e300)],
        field in 0usize..7,
    ) {
        let mut c = Mvdc::new(params());
        c.start(&open_sample(0.0), GraspGains { f_d: 5.0, d_pd: 900.0 }).unwrap();
        c.step(&open_sample(0.001));
        let before = c.clone();
        let mut s = open_sample(0.002);
        match field {
            0 => s.t = bad,
            1 => s.t_xi[1] = bad,
            2 => s.x[0] = bad,
            3 => s.v[1] = bad,
            4 => s.xi[0] = bad,
            5 => s.l[1] = bad,
            _ => s.x[1] = -bad,
        }
        let o = c.step(&s);
        if !bad.is_finite() || field == 2 || field == 3 || field == 6 {
            // Non-finite anywhere, or an impossible encoder value: nothing moves.
            prop_assert_eq!(o.u, [0.0, 0.0]);
            prop_assert_eq!(&c, &before);
        }
    }

    #[test]
    fn non_finite_sample_commands_zero(bad in prop_oneof![Just(f64::NAN), Just(f64::INFINITY), Just(f64::NEG_INFINITY)], field in 0usize..5) {
        let mut c = Mvdc::new(params());
        c.start(&open_sample(0.0), GraspGains { f_d: 5.0, d_pd: 900.0 }).unwrap();
        let mut s = open_sample(0.001);
        match field { 0 => s.t = bad, 1 => s.x[0] = bad, 2 => s.v[1] = bad, 3 => s.xi[0] = bad, _ => s.l[1] = bad }
        prop_assert_eq!(c.step(&s).u, [0.0, 0.0]);
    }
}

#[test]
fn start_measures_width_and_rejects_bad_input() {
    let mut c = Mvdc::new(params());
    let g = GraspGains {
        f_d: 5.0,
        d_pd: 900.0,
    };
    let w = c.start(&open_sample(0.0), g).unwrap();
    assert!((w - 0.06).abs() < 1e-12); // eq. 12: (0.22) − (0.16)
    assert!((c.k_i_init().unwrap() - 2.0 * 5.0 / 0.06).abs() < 1e-9);
    let mut s = open_sample(0.0);
    s.l_valid[1] = false;
    assert!(c.start(&s, g).is_err());
    s = open_sample(0.0);
    s.l = [0.2, 0.2];
    assert!(c.start(&s, g).is_err()); // W < 0
    assert!(c
        .start(
            &open_sample(0.0),
            GraspGains {
                f_d: -1.0,
                d_pd: 0.0
            }
        )
        .is_err());
}

#[test]
fn bumpless_start() {
    let mut c = Mvdc::new(params());
    let g = GraspGains {
        f_d: 5.0,
        d_pd: 900.0,
    };
    c.start(&open_sample(0.0), g).unwrap();
    // Virtual objects start at the fingertips: no step of K_i·|x_j − x_d| ≈ 18 N.
    let o = c.step(&open_sample(0.001));
    assert!(o.u[0].abs() < 0.2 && o.u[1].abs() < 0.2, "{:?}", o.u);
}

/// Runs a contact phase where ξ follows a fixed path of ln ξ, sampled at the
/// given times, and returns the final K_i.
fn k_i_after(times: &[f64], stale_every: usize, t_xi: impl Fn(usize, f64) -> [f64; 2]) -> f64 {
    let mut c = Mvdc::new(params());
    let g = GraspGains {
        f_d: 5.0,
        d_pd: 900.0,
    };
    let t_end = *times.last().unwrap();
    let contact = |t: f64| {
        let sink = 0.01 * (t / t_end); // sinkage grows linearly to 10 mm
        let xi = 1.4984 * (62.9326 * sink / 2.0).exp();
        Sample {
            t,
            t_xi: [t, t],
            x: [0.06 - sink / 2.0, sink / 2.0],
            v: [0.0; 2],
            xi: [xi, xi],
            l: [0.0, 0.0],
            l_valid: [true; 2],
        }
    };
    c.start(&contact(0.0), g).unwrap();
    let mut prev = contact(0.0);
    for (i, &t) in times.iter().enumerate() {
        let mut s = contact(t);
        s.t_xi = t_xi(i, t);
        if stale_every > 0 && i % stale_every == 1 {
            // Finger 2's sensor frame did not arrive: its last sample is reused.
            s.t_xi[1] = prev.t_xi[1];
            s.xi[1] = prev.xi[1];
        }
        c.step(&s);
        prev = s;
    }
    // Let K̇ settle with a constant ξ.
    let mut o = None;
    for i in 1..3000 {
        let t = t_end + i as f64 * 1e-3;
        let s = Sample {
            t,
            t_xi: [t, t],
            x: [0.055, 0.005],
            v: [0.0; 2],
            xi: [1.4984 * (62.9326 * 0.005f64).exp(); 2],
            l: [0.0, 0.0],
            l_valid: [true; 2],
        };
        o = Some(c.step(&s).internals.k_i);
    }
    o.unwrap()
}

#[test]
fn derivative_uses_sample_times_not_loop_ticks() {
    // The same physical ξ path sampled regularly and with jitter (and one
    // repeated sample) must adapt K_i the same: f_pd integrates d ln ξ.
    let regular: Vec<f64> = (1..=500).map(|i| i as f64 * 1e-3).collect();
    let mut jittered: Vec<f64> = (1..=500)
        .map(|i| i as f64 * 1e-3 + if i % 3 == 0 { 4e-4 } else { 0.0 })
        .collect();
    jittered[499] = 0.5;
    jittered.insert(100, jittered[100]); // a repeated sample
    let same = |_, t| [t, t];
    let (a, b) = (k_i_after(&regular, 0, same), k_i_after(&jittered, 0, same));
    assert!((a - b).abs() < 1e-6, "{a} vs {b}");
    // A finger whose sample is sometimes stale still contributes its full Δln ξ.
    let c = k_i_after(&regular, 5, same);
    assert!((a - c).abs() < 1e-6, "{a} vs {c}");
    // Expected: ΔK_i = −D_pd/D_aA · Δln(ξ₁ξ₂) = −90 · 62.9326 · 0.01.
    let expected = 2.0 * 5.0 / 0.06 - 90.0 * 62.9326 * 0.01;
    assert!((a - expected).abs() < 1e-6, "{a} vs {expected}");
}

/// A contact phase with the gate open from the start (l = 0) and the fingers
/// at rest, in which ln ξ of both fingers follows `ln_xi(t)` (relative to its
/// start), sampled every ms for `secs` seconds. Returns K_i,init and the last K_i.
fn contact_with(p: Params, secs: f64, ln_xi: impl Fn(f64) -> f64) -> (f64, f64) {
    let mut c = Mvdc::new(p);
    let at = |t: f64| {
        let xi = 1.4984 * ln_xi(t).exp();
        Sample {
            t,
            t_xi: [t, t],
            x: [0.03, -0.03],
            v: [0.0; 2],
            xi: [xi, xi],
            l: [0.0, 0.0],
            l_valid: [true; 2],
        }
    };
    c.start(
        &at(0.0),
        GraspGains {
            f_d: 5.0,
            d_pd: 900.0,
        },
    )
    .unwrap();
    let mut k_i = 0.0;
    for i in 1..=(secs * 1000.0) as usize {
        k_i = c.step(&at(i as f64 * 1e-3)).internals.k_i;
    }
    (c.k_i_init().unwrap(), k_i)
}

#[test]
fn a_bound_does_not_return_its_cut_as_an_opposite_impulse() {
    // ξ falls (K_i would rise above K_i,init: cut by the ceiling), then comes
    // back to where it was: the net Δln ξ is zero, so K_i must end at
    // K_i,init. (Zeroing K̇ at the ceiling and then applying the return in
    // full took ~45 N/m off here, and ~90 per finger after the outlier.)
    let ramp = |t: f64| {
        if t < 0.1 {
            -2.5 * t
        } else if t < 0.2 {
            -0.25 + 2.5 * (t - 0.1)
        } else {
            0.0
        }
    };
    let (k_init, k_i) = contact_with(params(), 3.0, ramp);
    assert!((k_i - k_init).abs() < 1e-6 * k_init, "{k_i} vs {k_init}");
}

#[test]
fn the_floor_keeps_what_it_cut_off() {
    // ξ rises far enough to drive K_i to the floor with impulse to spare, then
    // falls back by less than that spare: K_i stays on the floor.
    let mut p = params();
    p.k_i_floor = 20.0;
    // ΔK_i = −(D_pd/D_aA)·Σ Δln ξ = −180·Δln ξ: 2.0 asks for −360 (floor at −146.7).
    let path = |t: f64| {
        if t < 0.4 {
            5.0 * t
        } else if t < 0.6 {
            2.0 - 2.5 * (t - 0.4)
        } else {
            1.5
        }
    };
    let (_, k_i) = contact_with(p, 3.0, path);
    assert!((k_i - 20.0).abs() < 1e-9, "{k_i}");
}

#[test]
fn the_rate_clamp_spreads_a_change_instead_of_dropping_it() {
    // last_ln_xi follows what was applied: with |ξ̇/ξ| clamped to 1/s a
    // 10/s ramp still adapts K_i by the whole −180·Δln ξ, only later.
    let mut p = params();
    p.max_log_rate = 1.0;
    p.plaus.enabled = false;
    let path = |t: f64| (10.0 * t).min(0.3);
    let (k_init, k_i) = contact_with(p, 3.0, path);
    let expected = k_init - 180.0 * 0.3;
    assert!(
        (k_i - expected).abs() < 1e-6 * expected,
        "{k_i} vs {expected}"
    );
}
