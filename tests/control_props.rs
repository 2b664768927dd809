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
fn k_i_after(times: &[f64], stale_every: usize) -> f64 {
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
    let (a, b) = (k_i_after(&regular, 0), k_i_after(&jittered, 0));
    assert!((a - b).abs() < 1e-6, "{a} vs {b}");
    // A finger whose sample is sometimes stale still contributes its full Δln ξ.
    let c = k_i_after(&regular, 5);
    assert!((a - c).abs() < 1e-6, "{a} vs {c}");
    // Expected: ΔK_i = −D_pd/D_aA · Δln(ξ₁ξ₂) = −90 · 62.9326 · 0.01.
    let expected = 2.0 * 5.0 / 0.06 - 90.0 * 62.9326 * 0.01;
    assert!((a - expected).abs() < 1e-6, "{a} vs {expected}");
}
