//! Controller and simulator speed (targets in docs/performance.md):
//! one MVDC step < 100 ns median; one 10 s grasp < 10 ms; Case 2 sweep < 2 s.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use proxgrip::config::Config;
use proxgrip::control::{GraspGains, Mvdc, Params, Sample};
use proxgrip::sim::{cases, run_grasp};
use std::time::Duration;

fn step(c: &mut Criterion) {
    let cfg = Config::default();
    let mut ctrl = Mvdc::new(Params::from_config(&cfg));
    let mut s = Sample {
        t: 0.0,
        t_xi: [0.0; 2],
        x: [0.062, -0.001],
        v: [-0.03, 0.03],
        xi: [1.2, 1.1],
        l: [0.002, 0.001],
        l_valid: [true; 2],
    };
    ctrl.start(
        &s,
        GraspGains {
            f_d: 5.0,
            d_pd: 900.0,
        },
    )
    .unwrap();
    let mut k = 0u64;
    c.bench_function("mvdc_step", |b| {
        b.iter(|| {
            // Bounded inputs (a growing ξ would overflow to inf over the
            // millions of iterations and benchmark the non-finite early exit).
            k += 1;
            s.t = k as f64 * 1e-3;
            s.t_xi = [s.t; 2];
            s.xi[0] = if k & 1 == 0 { 1.2 } else { 1.21 };
            s.x[0] = 0.062 - (k & 7) as f64 * 1e-6;
            let o = ctrl.step(black_box(&s));
            assert!(o.internals.k_i > 0.0);
            black_box(o)
        })
    });
}

fn grasp(c: &mut Criterion) {
    let cfg = Config::default();
    c.bench_function("grasp_10s", |b| {
        b.iter(|| run_grasp(black_box(&cfg), None).unwrap())
    });
}

fn sweep(c: &mut Criterion) {
    let cfg = Config::default();
    let mut g = c.benchmark_group("sweep");
    g.sample_size(10).measurement_time(Duration::from_secs(30));
    g.bench_function("case2_1904_runs", |b| {
        b.iter(|| cases::case2(black_box(&cfg), true).unwrap())
    });
    g.finish();
}

criterion_group!(benches, step, grasp, sweep);
criterion_main!(benches);
