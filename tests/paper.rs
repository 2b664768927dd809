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
    within("trigger", s.trigger_s.expect("f_pd activates"), 1.0, 1.5);
}

#[test]
fn case1_d_pd_0_keeps_k_i_init() {
    let s = grasp(100.0, 0.0);
    assert_eq!(s.k_i_final, s.k_i_init);
    within("force", s.force_n, 2.72, 2.74);
    within("sinkage", s.sinkage_m, 0.0272, 0.0274);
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
    let red: Vec<f64> = [50.0, 200.0, 500.0, 1000.0]
        .iter()
        .map(|&k| grasp(k, 0.0).force_n - grasp(k, 900.0).force_n)
        .collect();
    let (lo, hi) = red
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &r| (a.min(r), b.max(r)));
    // Force drops by 1.0–1.5 N everywhere while K spans a factor of 20 and
    // the sinkage reduction a factor of 16.
    assert!(lo > 0.95 && hi < 1.55 && hi / lo < 1.6, "{red:?}");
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
    // The default (4 RK4 substeps per 1 ms period) agrees with a 50-substep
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
