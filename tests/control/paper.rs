//! The paper's figures (§IV-C), checked against the offline simulator.
//! Accepted ranges are those of the controller issue; see docs/reproduction.md.

use proxgrip::config::Config;
use proxgrip::sim::{cases, run_grasp, Summary};

fn grasp(k: f64, d_pd: f64) -> Summary {
    let mut c = Config::default();
    c.object.stiffness = k;
    c.control.deformation.d_pd = d_pd;
    run_grasp(&c, None).expect("grasp starts")
}

fn within(name: &str, v: f64, lo: f64, hi: f64) {
    assert!((lo..=hi).contains(&v), "{name} = {v}, expected {lo}..={hi}");
}

#[test]
fn case1_d_pd_900_reduces_stiffness_force_and_sinkage() {
    let s = grasp(100.0, 900.0);
    within("K_i,init", s.k_i_init, 166.66, 166.67);
    within("K_i final", s.k_i_final, 57.3, 60.5);
    within("force", s.force_n, 1.33, 1.40);
    within("sinkage", s.sinkage_m, 0.0133, 0.0140);
    // Paper 1.37 s, ours 1.401 s (bumpless start); a start with x_v,j,1 at
    // x_v,2 (an 18 N step) activates at 1.075 s and must not pass.
    within("trigger", s.trigger_s.expect("f_pd activates"), 1.36, 1.42);
}

/// The final state the telescoping of eq. 6 predicts (docs/reproduction.md):
/// K_i = K_i,init − (D_pd/D_aA)·|c|·(ε + 2·min(ΔW/2, saturation)) with the
/// steady-state sinkage ΔW = K_i·W/(2K + K_i) (eqs. 5, 13), solved for K_i.
/// Returns (K_i, force, ΔW).
fn predicted(k: f64, d_pd: f64) -> (f64, f64, f64) {
    let c = Config::default();
    let (w, d) = (c.object.width, &c.control.deformation);
    let k_init = 2.0 * d.f_d / w;
    let slope = c.sensor.rli_c.abs();
    let sat = c.sensor.rli_saturation_sinkage;
    let sink = |k_i: f64| k_i * w / (2.0 * k + k_i);
    let excess = |k_i: f64| {
        k_init - d_pd / d.d_aa * slope * (d.epsilon + 2.0 * (sink(k_i) / 2.0).min(sat)) - k_i
    };
    let (mut lo, mut hi) = (d.k_i_floor, k_init);
    for _ in 0..100 {
        let m = 0.5 * (lo + hi);
        if excess(m) > 0.0 {
            lo = m;
        } else {
            hi = m;
        }
    }
    (lo, k * sink(lo), sink(lo))
}

#[test]
fn case1_d_pd_0_opens_the_gate_but_adapts_nothing() {
    let s = grasp(100.0, 0.0);
    // The gate opened as in every other run (K_i stays because D_pd = 0,
    // not because f_pd never became active) and no impulse was applied.
    within("trigger", s.trigger_s.expect("gate opens"), 1.36, 1.42);
    assert_eq!(s.impulse_pd, 0.0);
    assert_eq!(s.k_i_final, s.k_i_init);
    // The impedance law alone: ΔW = K_i,init·W/(2K + K_i,init) = 27.27 mm.
    let (_, f, dw) = predicted(100.0, 0.0);
    assert!((s.force_n - f).abs() < 1e-4 * f, "{} vs {f}", s.force_n);
    assert!(
        (s.sinkage_m - dw).abs() < 1e-4 * dw,
        "{} vs {dw}",
        s.sinkage_m
    );
    within("force", s.force_n, 2.72, 2.74);
}

#[test]
fn final_state_is_the_telescoped_fixed_point() {
    // An implementation that filters ξ̇, clamps away part of Δln ξ, or lets a
    // bound return an opposite impulse ends elsewhere.
    for (k, d) in [
        (100.0, 900.0),
        (50.0, 900.0),
        (1000.0, 900.0),
        (200.0, 300.0),
        (100.0, 1500.0),
    ] {
        let s = grasp(k, d);
        let (k_i, f, _) = predicted(k, d);
        assert!(
            (s.k_i_final - k_i).abs() < 0.005 * k_i,
            "K={k} D={d}: K_i {} vs {k_i}",
            s.k_i_final
        );
        assert!(
            (s.force_n - f).abs() < 0.005 * f,
            "K={k} D={d}: force {} vs {f}",
            s.force_n
        );
    }
}

#[test]
fn case1_is_monotonic_in_d_pd() {
    let runs = cases::case1(&Config::default(), true).unwrap();
    assert_eq!(runs.len(), 10);
    for w in runs.windows(2) {
        let (a, b) = (&w[0].summary, &w[1].summary);
        assert!(b.k_i_final < a.k_i_final, "{} vs {}", a.d_pd, b.d_pd);
        assert!(b.force_n < a.force_n && b.sinkage_m < a.sinkage_m);
    }
}

#[test]
fn case2_sinkage_reduction_is_larger_for_soft_objects() {
    let red = |k| grasp(k, 0.0).sinkage_m - grasp(k, 900.0).sinkage_m;
    let (soft, firm) = (red(50.0), red(1000.0));
    within("reduction at K = 50", soft, 0.0195, 0.0215);
    within("reduction at K = 1000", firm, 0.00115, 0.00140);
    within("ratio", soft / firm, 15.0, 17.0);
}

#[test]
fn case2_force_reduction_is_nearly_constant_over_stiffness() {
    // Each reduction is the model's (within 1 %, so a wrong one fails), and
    // it varies by a factor below 1.6 while K spans 20 and the sinkage
    // reduction 16 (the paper's "nearly constant", Fig. 8).
    let mut red = Vec::new();
    for k in [50.0, 200.0, 500.0, 1000.0] {
        let r = grasp(k, 0.0).force_n - grasp(k, 900.0).force_n;
        let expected = predicted(k, 0.0).1 - predicted(k, 900.0).1;
        assert!(
            (r - expected).abs() < 0.01 * expected,
            "K={k}: {r} vs {expected}"
        );
        red.push(r);
    }
    let (lo, hi) = red
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &r| (a.min(r), b.max(r)));
    assert!(lo > 0.95 && hi < 1.55 && hi / lo < 1.6, "{red:?}");
}

#[test]
fn d_pd_response_is_monotonic_up_to_d_pd_max() {
    // docs/tuning.md: more D_pd, less K_i and force, no larger peak —
    // over the whole range a client may request (safety.d_pd_max).
    let soft = Config::from_file(std::path::Path::new("config/soft-fruit.toml")).unwrap();
    for (base, k, step) in [
        (Config::default(), 50.0, 100.0),
        (Config::default(), 100.0, 100.0),
        (Config::default(), 300.0, 100.0),
        (Config::default(), 1000.0, 100.0),
        (soft.clone(), 20.0, 250.0),
        (soft.clone(), 40.0, 250.0),
        (soft.clone(), 100.0, 250.0),
        (soft.clone(), 300.0, 250.0),
        (soft, 1000.0, 250.0),
    ] {
        let mut prev: Option<Summary> = None;
        let mut lowest_peak = f64::INFINITY;
        let mut d = 0.0;
        while d <= base.safety.d_pd_max {
            let mut c = base.clone();
            c.object.stiffness = k;
            c.control.deformation.d_pd = d;
            let s = run_grasp(&c, None).unwrap();
            if let Some(p) = prev {
                assert!(
                    s.k_i_final <= p.k_i_final + 1e-9 && s.force_n <= p.force_n + 1e-9,
                    "K={k}: D_pd {} → {d}: K_i {} → {}, force {} → {}",
                    p.d_pd,
                    p.k_i_final,
                    s.k_i_final,
                    p.force_n,
                    s.force_n
                );
            }
            // Past the floor the peak may jiggle by a few %, never jump.
            lowest_peak = lowest_peak.min(s.peak_force_n);
            assert!(
                s.peak_force_n <= 1.05 * lowest_peak,
                "K={k} D={d}: peak {}",
                s.peak_force_n
            );
            prev = Some(s);
            d += step;
        }
    }
}

#[test]
fn steady_state_balances_object_and_impedance_forces() {
    // K·ΔW = K_i·(W − ΔW)/2 once the fingers rest (eq. 5 with eq. 13).
    for (k, d) in [(100.0, 0.0), (100.0, 900.0), (50.0, 600.0), (1000.0, 300.0)] {
        let s = grasp(k, d);
        let lhs = k * s.sinkage_m;
        let rhs = s.k_i_final * (s.width - s.sinkage_m) / 2.0;
        assert!(
            (lhs - rhs).abs() < 1e-6 * lhs,
            "K={k} D={d}: {lhs} vs {rhs}"
        );
    }
}

#[test]
fn k_i_change_equals_impulse_of_f_pd() {
    // Eq. 10 integrated once: D_aA·ΔK_i = ∫f_pd dt when K̇_i has settled.
    let d_aa = Config::default().control.deformation.d_aa;
    for (k, d) in [
        (100.0, 900.0),
        (100.0, 300.0),
        (50.0, 900.0),
        (1000.0, 900.0),
    ] {
        let s = grasp(k, d);
        let lhs = d_aa * (s.k_i_final - s.k_i_init);
        assert!(
            (lhs - s.impulse_pd).abs() < 1e-6 * s.impulse_pd.abs(),
            "K={k} D={d}: {lhs} vs {}",
            s.impulse_pd
        );
        assert!(s.impulse_pd < 0.0);
    }
}

#[test]
fn plant_integration_has_converged_at_the_default_substeps() {
    // The default (2 RK4 substeps per 1 ms period) agrees with a 50-substep
    // reference, so the figures above do not depend on the integrator.
    for k in [50.0, 1000.0] {
        let mut c = Config::default();
        c.object.stiffness = k;
        let a = run_grasp(&c, None).unwrap();
        c.sim.substeps = 50;
        let b = run_grasp(&c, None).unwrap();
        for (name, x, y) in [
            ("K_i", a.k_i_final, b.k_i_final),
            ("force", a.force_n, b.force_n),
            ("sinkage", a.sinkage_m, b.sinkage_m),
        ] {
            assert!(((x - y) / y).abs() < 1e-5, "K={k} {name}: {x} vs {y}");
        }
    }
}
