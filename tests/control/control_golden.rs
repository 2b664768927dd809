//! Golden outputs of the MVDC step: a hash over every bit the controller
//! produces in fixed scenarios, compared with the value today's controller
//! produces. Any behavioural change — one ulp in one output of one step —
//! fails it, so speed work on `Mvdc::step` (docs/performance.md) can prove
//! it changed nothing. A deliberate behavioural change updates the constants,
//! with the reason in the commit message.
//!
//! Scenarios: simulated grasps (every row's outputs, the summary) at five
//! D_pd, clean and with ξ/l noise, with the sample gate on and off; the
//! robustness table (docs/robustness.md); and fuzzed steps with glitches of
//! every kind (outliers, ξ ≤ 0, non-finite values, repeated, backwards and
//! late sample times, separate sensor clocks, O-ToF dropouts, implausible
//! encoders, D_pd changes, restarts).
//!
//! The values depend on the platform's libm (`ln`, `exp`): they are the
//! x86_64 Linux glibc values, and the tests are ignored elsewhere.

use proxgrip::config::Config;
use proxgrip::control::{GraspGains, Internals, Mvdc, Output, Params, Sample};
use proxgrip::sim::{robustness, run_grasp};

/// FNV-1a over 64-bit words: stable across Rust versions (std's hasher is not promised to be).
struct Fnv(u64);

impl Fnv {
    fn new() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }
    fn u(&mut self, v: u64) {
        for b in v.to_le_bytes() {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    fn f(&mut self, v: f64) {
        self.u(v.to_bits());
    }
    fn fs(&mut self, v: &[f64]) {
        v.iter().for_each(|&v| self.f(v));
    }
    fn opt(&mut self, v: Option<f64>) {
        match v {
            Some(v) => {
                self.u(1);
                self.f(v);
            }
            None => self.u(0),
        }
    }
    fn internals(&mut self, c: &Internals) {
        self.f(c.f_s);
        self.fs(&c.f_p);
        self.f(c.f_pd);
        self.u(u64::from(c.gate));
        self.f(c.k_i);
        self.f(c.k_i_dot);
        self.f(c.d_i);
        self.f(c.x_d);
        self.f(c.x_v2);
        self.fs(&c.x_v1);
        self.fs(&c.xi_rate);
        self.f(c.l_sum);
        self.fs(&c.u_raw);
        self.u(u64::from(c.clamped));
        self.u(u64::from(c.held));
    }
    fn output(&mut self, o: &Output) {
        self.fs(&o.u);
        self.internals(&o.internals);
    }
    /// The controller state the outputs do not show.
    fn state(&mut self, c: &Mvdc) {
        self.u(u64::from(c.is_running()));
        match c.k_i_free() {
            Some((k, v)) => self.fs(&[k, v]),
            None => self.u(0),
        }
        self.f(c.impulse_pd());
        self.opt(c.trigger_time());
        self.opt(c.k_i_init());
        self.opt(c.width());
    }
}

fn grasps_hash(base: &Config) -> u64 {
    let mut h = Fnv::new();
    for d_pd in [0.0, 300.0, 900.0, 2000.0, 5000.0] {
        let mut cfg = base.clone();
        cfg.control.deformation.d_pd = d_pd;
        let mut rows = Vec::new();
        let s = run_grasp(&cfg, Some(&mut rows)).unwrap();
        for r in &rows {
            h.fs(&r.u);
            h.f(r.force);
            h.internals(&r.c);
        }
        h.fs(&[s.width, s.k_i_init, s.k_i_final, s.force_n, s.sinkage_m]);
        h.fs(&[s.impulse_pd, s.peak_force_n]);
        h.opt(s.trigger_s);
        h.u(s.sensor_implausible.map_or(u64::MAX, |j| j as u64));
        h.u(s.held_steps);
    }
    h.0
}

fn noisy() -> Config {
    let mut cfg = Config::default();
    cfg.sensor.rli_noise = 0.01;
    cfg.sensor.tof_noise = 0.0005;
    cfg.sensor.noise_seed = 11;
    cfg
}

/// The gate off (on the grasps without glitches it holds nothing, so the
/// robustness table is where it differs).
fn gate_off() -> Config {
    let mut cfg = Config::default();
    cfg.control.plausibility.enabled = false;
    cfg
}

/// xorshift64*: a fixed, dependency-free sequence.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.unit()
    }
}

/// How often the fuzz reached each path (so a hash over a fuzz that
/// misses a path cannot pass for a check of it).
#[derive(Debug, Default)]
struct Reached {
    gate_open: u32,
    held_xi: u32,
    held_l: u32,
    held_encoder: u32,
    clamped: u32,
    stopped: u32,
    k_i_moved: u32,
}

/// A closing, contacting, holding trajectory with glitches of every kind.
fn fuzz_hash(p: Params, seeds: u64, steps: u32) -> u64 {
    let mut h = Fnv::new();
    let mut n = Reached::default();
    for seed in 0..seeds {
        let mut rng = Rng(0x9e37_79b9_7f4a_7c15 ^ (seed + 1).wrapping_mul(0xd1b5_4a32_d192_ed03));
        let mut c = Mvdc::new(p);
        let mut t = 0.0;
        let mut t_xi = [0.0; 2];
        let mut gap = rng.range(0.05, 0.2); // x₁ − x₂
        let width = rng.range(0.02, gap - 0.005);
        let center = rng.range(-0.01, 0.01);
        let speed = rng.range(0.005, 0.1);
        let sample = |t: f64, t_xi: [f64; 2], gap: f64, rng: &mut Rng| {
            let l = (0.5 * (gap - width)).max(0.0);
            let sink = (0.5 * (width - gap)).max(0.0);
            let xi = |rng: &mut Rng| {
                (0.002 * (-62.9326 * l).exp() * (1.0 + 80.0 * sink))
                    * (1.0 + rng.range(-0.02, 0.02))
            };
            Sample {
                t,
                t_xi,
                x: [center + 0.5 * gap, center - 0.5 * gap],
                v: [-0.5 * speed, 0.5 * speed],
                xi: [xi(rng), xi(rng)],
                l: [l + rng.range(0.0, 5e-4), l + rng.range(0.0, 5e-4)],
                l_valid: [l < 0.2; 2],
            }
        };
        let gains = |rng: &mut Rng| GraspGains {
            f_d: rng.range(0.5, 10.0),
            d_pd: [0.0, 300.0, 900.0, 2000.0, 5000.0][(rng.next() % 5) as usize],
        };
        let s0 = sample(t, t_xi, gap, &mut rng);
        let g = gains(&mut rng);
        h.u(u64::from(c.start(&s0, g).is_ok()));
        for _ in 0..steps {
            // Time: mostly 1 ms, sometimes repeated, backwards, late or a long gap.
            t += match rng.next() % 100 {
                0 => 0.0,
                1 => -0.002,
                2 => 0.05,
                3..=6 => rng.range(1e-9, 0.004),
                _ => 0.001,
            };
            for tj in &mut t_xi {
                // Separate sensor clocks: lagging, stale or ahead.
                *tj = match rng.next() % 50 {
                    0 => *tj,
                    1 => *tj - 0.001,
                    2 => t + 0.0005,
                    _ => t - rng.range(0.0, 0.0008),
                };
            }
            gap = (gap - speed * 1e-3).max(0.3 * width);
            let mut s = sample(t, t_xi, gap, &mut rng);
            for j in 0..2 {
                match rng.next() % 400 {
                    0 => s.xi[j] = 1e-6,
                    1 => s.xi[j] = 0.0,
                    2 => s.xi[j] = -0.5,
                    3 => s.xi[j] *= 50.0,
                    4 => s.xi[j] = 1e300,
                    5 => s.l_valid[j] = false,
                    6 => s.l[j] += 0.05,
                    7 => s.l[j] = 0.0,
                    8 => s.x[j] = 5.0,
                    9 => s.v[j] = 10.0,
                    10 => s.xi[j] = f64::NAN,
                    11 => s.l[j] = f64::INFINITY,
                    12 => s.v[j] = -1e300,
                    _ => {}
                }
            }
            match rng.next() % 2000 {
                0 | 1 => {
                    h.u(u64::from(c.set_d_pd(rng.range(0.0, 5000.0)).is_ok()));
                }
                2 => c.stop(),
                3..=50 if !c.is_running() => {
                    let g = gains(&mut rng);
                    h.u(u64::from(c.start(&s, g).is_ok()));
                }
                _ => {}
            }
            let o = c.step(&s);
            h.output(&o);
            h.state(&c);
            let i = &o.internals;
            n.gate_open += u32::from(i.gate);
            n.held_xi += u32::from(i.held & 0b11 != 0);
            n.held_l += u32::from(i.held & 0b1100 != 0);
            n.held_encoder += u32::from(i.held & 0b1_0000 != 0);
            n.clamped += u32::from(i.clamped);
            n.stopped += u32::from(!c.is_running());
            n.k_i_moved += u32::from(i.k_i_dot != 0.0);
        }
    }
    let r = &n;
    let mut all = vec![r.gate_open, r.clamped, r.stopped, r.k_i_moved];
    if p.plaus.enabled {
        all.extend([r.held_xi, r.held_l, r.held_encoder]);
    }
    assert!(all.iter().all(|&c| c > 50), "fuzz missed a path: {n:?}");
    println!("{n:?}");
    h.0
}

/// Golden values: the controller with the virtual objects' RK4 step in
/// closed form (`control::vdyn`; before it, main at 35a87da: the stage
/// chain, equal to rounding — the Case 2 sweep's 1904 summaries agree to
/// their printed six digits).
const GRASPS: u64 = 0x1e6b_1c81_0eb0_5fd9;
const GRASPS_NOISY: u64 = 0x776d_38ac_aafe_2888;
const TABLE: u64 = 0x637a_2b35_dd67_734d;
const FUZZ: u64 = 0xb1c8_8ad2_a483_e296;
const FUZZ_GATE_OFF_TIGHT: u64 = 0x4820_3579_ff71_c753;

macro_rules! golden {
    ($name:ident, $value:expr, $want:expr) => {
        #[test]
        #[cfg_attr(
            not(all(target_arch = "x86_64", target_os = "linux", target_env = "gnu")),
            ignore = "golden values are x86_64 Linux glibc libm's"
        )]
        fn $name() {
            let got: u64 = $value;
            assert_eq!(
                got,
                $want,
                "{}: outputs changed: got {got:#018x}",
                stringify!($name)
            );
        }
    };
}

golden!(grasps_at_five_d_pd, grasps_hash(&Config::default()), GRASPS);
golden!(
    grasps_with_xi_and_l_noise,
    grasps_hash(&noisy()),
    GRASPS_NOISY
);
golden!(
    robustness_table,
    {
        let mut h = Fnv::new();
        for cfg in [Config::default(), noisy(), gate_off()] {
            let (clean, out) = robustness::table(&cfg).unwrap();
            h.f(clean.summary.k_i_final);
            for o in out {
                h.fs(&[o.k_i_final, o.min_force_ratio, o.peak_force]);
            }
        }
        h.0
    },
    TABLE
);
golden!(
    fuzzed_steps,
    fuzz_hash(Params::from_config(&Config::default()), 40, 5000),
    FUZZ
);
golden!(
    fuzzed_steps_gate_off_tight_bounds,
    {
        // The gate off, and bounds that act often: the rate clamp, the force limit, the floor.
        let mut cfg = gate_off();
        cfg.control.max_log_rate = 20.0;
        cfg.control.force_limit = 2.0;
        cfg.control.deformation.k_i_floor = 50.0;
        fuzz_hash(Params::from_config(&cfg), 20, 5000)
    },
    FUZZ_GATE_OFF_TIGHT
);
