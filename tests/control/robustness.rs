//! The robustness table (docs/robustness.md) as assertions: every glitch
//! scenario ends within 2 % of the clean run's K_i and never holds less
//! than 80 % of its force; also under 1 % ξ noise.

use proxgrip::config::Config;
use proxgrip::sim::robustness::{self, Outcome};

fn check(name: &str, cfg: &Config) -> Vec<Outcome> {
    let (clean, out) = robustness::table(cfg).unwrap();
    let mut bad = Vec::new();
    for o in &out {
        if (o.k_i_ratio - 1.0).abs() > 0.02 || o.min_force_ratio < 0.8 {
            bad.push(format!(
                "{} at +{} ms fingers {:?}: K_i {:.2} ({:.3}), force ratio min {:.3}",
                o.scenario.glitch.name(),
                o.scenario.after_ms,
                o.scenario.fingers,
                o.k_i_final,
                o.k_i_ratio,
                o.min_force_ratio
            ));
        }
    }
    assert!(
        bad.is_empty(),
        "{name} (clean K_i {:.2}):\n{}",
        clean.summary.k_i_final,
        bad.join("\n")
    );
    out
}

#[test]
fn glitches_keep_the_grip() {
    check("clean sensors", &Config::default());
}

#[test]
fn glitches_of_finger_2_alone_keep_the_grip() {
    // The table's one-finger rows glitch finger 1; finger 2 has the other
    // sign of D_p (eq. 4) and of the f_s it moves: the same bounds, clean
    // and under 1 % ξ noise.
    let mut noisy = Config::default();
    noisy.sensor.rli_noise = 0.01;
    noisy.sensor.noise_seed = 7;
    for (name, cfg) in [("clean", Config::default()), ("1 % ξ noise", noisy)] {
        let clean = robustness::reference(&cfg).unwrap();
        let mut n = 0;
        for mut sc in robustness::scenarios() {
            if sc.fingers != [true, false] {
                continue;
            }
            sc.fingers = [false, true];
            let o = robustness::run(&cfg, &clean, sc).unwrap();
            n += 1;
            assert!(
                (o.k_i_ratio - 1.0).abs() <= 0.02 && o.min_force_ratio >= 0.8,
                "{name}: {} at +{} ms finger 2: K_i {:.2} ({:.3}), force ratio min {:.3}",
                sc.glitch.name(),
                sc.after_ms,
                o.k_i_final,
                o.k_i_ratio,
                o.min_force_ratio
            );
        }
        assert_eq!(n, robustness::scenarios().len() / 2);
    }
}

#[test]
fn glitches_keep_the_grip_under_1_percent_xi_noise() {
    let mut cfg = Config::default();
    cfg.sensor.rli_noise = 0.01;
    cfg.sensor.noise_seed = 7;
    check("1 % ξ noise", &cfg);
}

#[test]
#[ignore = "prints the markdown table of docs/robustness.md"]
fn print_table() {
    for (name, noise, enabled) in [
        ("clean sensors", 0.0, true),
        ("1 % multiplicative ξ noise (seed 7)", 0.01, true),
        (
            "clean sensors, sample gate off (`control.plausibility.enabled = false`)",
            0.0,
            false,
        ),
    ] {
        let mut cfg = Config::default();
        cfg.sensor.rli_noise = noise;
        cfg.sensor.noise_seed = 7;
        cfg.control.plausibility.enabled = enabled;
        let (clean, out) = robustness::table(&cfg).unwrap();
        println!(
            "\n**{name}**: clean run K_i {:.2} N/m, force {:.3} N, peak {:.3} N. \
             Cells: final K_i / clean, lowest force / clean, peak force [N].\n",
            clean.summary.k_i_final, clean.summary.force_n, clean.summary.peak_force_n
        );
        print!("| glitch | fingers |");
        for ms in robustness::AFTER_MS {
            print!(" +{ms} ms |");
        }
        println!("\n|---|---|---|---|---|---|");
        for row in out.chunks(2 * robustness::AFTER_MS.len()) {
            for f in 0..2 {
                let g = row[f].scenario.glitch.name();
                print!("| {g} | {} |", if f == 0 { "1" } else { "both" });
                for o in row.iter().skip(f).step_by(2) {
                    print!(
                        " {:.3} / {:.3} / {:.2} |",
                        o.k_i_ratio, o.min_force_ratio, o.peak_force
                    );
                }
                println!();
            }
        }
    }
}

// ---- zero false faults: the stuck-sensor monitor over the paper's sweeps ----

use proxgrip::sim::{cases, run_grasp};

fn no_false_fault(cfg: &Config, what: &str) {
    let s = run_grasp(cfg, None).unwrap();
    assert_eq!(
        s.sensor_implausible, None,
        "{what}, K={} D_pd={}: false sensor fault",
        cfg.object.stiffness, cfg.control.deformation.d_pd
    );
}

/// The noise variants of the targets: clean, 1 % ξ, 0.5 mm l (seeded).
fn noise_variants(base: &Config) -> Vec<(Config, &'static str)> {
    let mut xi = base.clone();
    xi.sensor.rli_noise = 0.01;
    xi.sensor.noise_seed = 7;
    let mut l = base.clone();
    l.sensor.tof_noise = 0.0005;
    l.sensor.noise_seed = 11;
    vec![
        (base.clone(), "clean"),
        (xi, "1 % ξ noise"),
        (l, "0.5 mm l noise"),
    ]
}

#[test]
fn no_false_sensor_fault_over_case_1_and_a_case_2_subset() {
    let sim = Config::from_file(std::path::Path::new("config/sim.toml")).unwrap();
    for base in [Config::default(), sim] {
        for (cfg, what) in noise_variants(&base) {
            for run in cases::case1(&cfg, true).unwrap() {
                assert_eq!(
                    run.summary.sensor_implausible, None,
                    "{what} Case 1 D_pd={}",
                    run.summary.d_pd
                );
                if what == "clean" {
                    assert_eq!(run.summary.held_steps, 0, "the gate touched a clean run");
                }
            }
            for k in cases::case2_stiffness().into_iter().step_by(50) {
                for d in cases::CASE2_D_PD {
                    let mut c = cfg.clone();
                    c.object.stiffness = k;
                    c.control.deformation.d_pd = d;
                    no_false_fault(&c, what);
                }
            }
        }
    }
}

#[test]
#[ignore = "the whole Case 2 sweep three times (5712 grasps): run with --release"]
fn no_false_sensor_fault_over_the_whole_case_2_sweep() {
    for (cfg, what) in noise_variants(&Config::default()) {
        for s in cases::case2(&cfg, true).unwrap() {
            assert_eq!(
                s.sensor_implausible, None,
                "{what} K={} D_pd={}",
                s.stiffness, s.d_pd
            );
        }
    }
}

// ---- the daemon: stuck sensors end in sensor_implausible, before any travel limit ----

use crate::support::rig::{ready, Rig, GRASP};
use proxgrip::can::codec::DaemonState;
use proxgrip::daemon::{Command, FaultCode};
use proxgrip::sim::inloop::InLoop;
use proxgrip::sim::node::SimFaults;

/// Which reading a stuck-sensor fault freezes.
#[derive(Debug, Clone, Copy)]
enum Stuck {
    Both,
    Xi,
    Tof,
}

fn stuck(kind: Stuck, j: usize) -> SimFaults {
    let mut on = [false; 2];
    on[j] = true;
    match kind {
        Stuck::Both => SimFaults {
            sensor_stuck: on,
            ..SimFaults::default()
        },
        Stuck::Xi => SimFaults {
            rli_stuck: on,
            ..SimFaults::default()
        },
        Stuck::Tof => SimFaults {
            tof_stuck: on,
            ..SimFaults::default()
        },
    }
}

/// Ticks until a fault latches (at most `max`): the ticks taken (`max`
/// when none latched) and the fault.
fn until_fault(l: &mut InLoop, max: u64) -> (u64, Option<proxgrip::daemon::Fault>) {
    let n = l.until(max, |l, _| l.core.fault().is_some()).unwrap_or(max);
    (n, l.core.fault())
}

#[test]
fn stuck_sensor_during_the_approach_is_detected_within_100_ms() {
    let sim = Config::from_file(std::path::Path::new("config/sim.toml")).unwrap();
    for (cfg, name) in [(Config::default(), "paper"), (sim, "sim.toml")] {
        for kind in [Stuck::Both, Stuck::Xi, Stuck::Tof] {
            for j in 0..2 {
                for at_ms in [300, 700] {
                    let mut l = ready(&cfg);
                    l.command(GRASP).unwrap();
                    l.run(at_ms);
                    assert_eq!(l.core.state(), DaemonState::Approaching);
                    l.gripper.set_faults(stuck(kind, j));
                    let (n, f) = until_fault(&mut l, 1000);
                    let f = f.unwrap_or_else(|| {
                        panic!("{name} {kind:?} sensor {j} at {at_ms} ms: not detected")
                    });
                    assert_eq!(
                        (f.code, f.finger),
                        (FaultCode::SensorImplausible, Some(j as u8)),
                        "{name} {kind:?} sensor {j} at {at_ms} ms after {n} ms"
                    );
                    eprintln!(
                        "{name} {kind:?} sensor {j} stuck at {at_ms} ms: detected after {n} ms"
                    );
                    assert!(n <= 100, "{name} {kind:?} sensor {j} at {at_ms} ms: {n} ms");
                    assert_eq!(l.core.counters().faults[FaultCode::TravelLimit.index()], 0);
                }
            }
        }
    }
}

#[test]
fn stuck_sensor_while_holding_at_rest_is_no_fault_and_is_found_on_release() {
    let mut l = ready(&Config::default());
    l.command(GRASP).unwrap();
    let n = l.until(6000, |l, _| l.core.state() == DaemonState::Holding);
    assert!(n.is_some(), "never holding");
    l.gripper.set_faults(stuck(Stuck::Both, 0));
    // A frozen value at rest is a still scene: no fault, and none needed.
    let (_, f) = until_fault(&mut l, 1000);
    assert_eq!(f, None);
    l.command(Command::Release).unwrap();
    let (n, f) = until_fault(&mut l, 1000);
    let f = f.expect("found once the fingers open");
    assert_eq!((f.code, f.finger), (FaultCode::SensorImplausible, Some(0)));
    eprintln!("stuck while holding: detected {n} ms after the release");
    assert!(n <= 100, "{n} ms after the release");
}

#[test]
fn a_long_xi_dropout_during_a_grasp_is_a_sensor_fault_a_short_one_is_not() {
    // ξ of finger 2 reads nothing ("no light", the floor value) from 20 ms
    // after the gate opened: 100 ms is held and ridden through, longer than
    // control.plausibility.max_hold_ms (150) is a sensor fault.
    let cfg = Config::default();
    let t_gate = run_grasp(&cfg, None).unwrap().trigger_s.unwrap();
    for (ms, expect) in [(100.0, None), (400.0, Some(1))] {
        let t0 = t_gate + 0.02;
        let s = proxgrip::sim::run_grasp_with(&cfg, None, |s| {
            if s.t >= t0 && s.t < t0 + ms * 1e-3 {
                s.xi[1] = cfg.control.xi_floor;
            }
        })
        .unwrap();
        assert_eq!(s.sensor_implausible, expect, "{ms} ms dropout");
        assert!(
            s.held_steps >= (ms as u64).min(150),
            "{} held",
            s.held_steps
        );
    }
}

// ---- the sample clock: backwards or jumping SampleTime ----

use proxgrip::can::codec::SensorSample;
use proxgrip::can::{Finger, Message};
use proxgrip::daemon::Core;
use proxgrip::sim::node::SimGripper;

/// A core and a simulated gripper in lockstep, frames passed by hand.
struct Pair {
    core: Core,
    sim: SimGripper,
    now: u64,
    ticks: u64,
}

impl Pair {
    fn new() -> Self {
        let cfg = Config::default();
        let mut p = Self {
            core: Core::new(&cfg),
            sim: SimGripper::new(&cfg),
            now: 1_000_000_000,
            ticks: 0,
        };
        for _ in 0..50 {
            p.tick(None);
        }
        assert!(p.core.ready());
        p
    }

    /// One period; `extra` goes to the core after the gripper's frames.
    fn tick(&mut self, extra: Option<proxgrip::can::Frame>) -> proxgrip::daemon::Record {
        self.now += 1_000_000;
        for f in self.sim.tick(self.now).iter().flatten() {
            self.core.handle_frame(self.now, f);
        }
        self.ticks += 1;
        if let Some(f) = extra {
            self.core.handle_frame(self.now, &f);
        }
        let (tx, rec) = self.core.tick(self.now);
        for f in tx.iter() {
            self.sim.handle_frame(self.now, f);
        }
        rec
    }

    /// A valid SensorSample of finger 1 with the next counter and `time_us`.
    fn frame(&self, time_us: u16, rli: f64) -> proxgrip::can::Frame {
        // The frame goes in after the sim's frame of the same tick (counter
        // `ticks`), so it carries the next one: valid for the E2E check.
        let counter = ((self.ticks + 1) & 0x0F) as u8;
        let msg = Message::SensorSample(
            Finger::ALL[0],
            SensorSample {
                rli,
                tof: 0.05,
                tof_below_min: false,
                tof_out_of_range: false,
                rli_saturated: false,
                sensor_fault: false,
                sample_time_us: time_us,
            },
        );
        self.core.codec().encode(&msg, counter).unwrap()
    }
}

#[test]
fn a_sample_time_that_goes_backwards_is_rejected_and_counted() {
    // A frame with a valid CRC and the expected counter but a SampleTime
    // 60 ms in the past (5.5 ms "forward" through the 16-bit wrap): stale.
    let mut p = Pair::new();
    let c0 = *p.core.counters();
    let now_us = (p.now / 1000) as u16;
    let stale = p.frame(now_us.wrapping_sub(60_000), 0.5);
    let rec = p.tick(Some(stale));
    let c = p.core.counters();
    assert_eq!(c.stale_samples, c0.stale_samples + 1);
    assert_eq!(
        c.clock_resyncs, c0.clock_resyncs,
        "no resync on one stale frame"
    );
    assert_ne!(rec.xi[0], 0.5, "the stale value was used");
    // Also a time that did not advance at all.
    let now_us = (p.now / 1000) as u16;
    p.tick(Some(p.frame(now_us, 0.5)));
    assert_eq!(p.core.counters().stale_samples, c0.stale_samples + 2);
    // The genuine stream goes on without a fault.
    for _ in 0..100 {
        p.tick(None);
    }
    assert_eq!(p.core.fault(), None);
}

#[test]
fn a_rebooted_sensor_clock_resyncs_on_evidence_only() {
    // The sensor's time base jumps by 30 ms and stays there (a reboot): the
    // first frames on the new base are rejected, three consistent ones in a
    // row re-anchor the clock, and the samples are used again.
    let cfg = Config::default();
    let mut core = Core::new(&cfg);
    let mut sim = SimGripper::new(&cfg);
    let codec = *core.codec();
    let mut e2e = proxgrip::can::E2eMonitor::new();
    let mut now = 1_000_000_000u64;
    let mut rejected_at = Vec::new();
    for k in 0..200u64 {
        now += 1_000_000;
        for f in sim.tick(now).iter().flatten() {
            let f = match codec
                .decode_checked(f, &mut e2e)
                .map(|d| (d.message, d.counter))
            {
                Ok((Message::SensorSample(finger, mut s), counter))
                    if k >= 100 && finger.index() == 0 =>
                {
                    s.sample_time_us = s.sample_time_us.wrapping_add(30_000);
                    codec
                        .encode(&Message::SensorSample(finger, s), counter)
                        .unwrap()
                }
                _ => *f,
            };
            let before = core.counters().stale_samples;
            core.handle_frame(now, &f);
            if core.counters().stale_samples > before {
                rejected_at.push(k);
            }
        }
        let (tx, _) = core.tick(now);
        for f in tx.iter() {
            sim.handle_frame(now, f);
        }
    }
    assert_eq!(
        rejected_at,
        vec![100, 101],
        "two rejected, the third re-anchors"
    );
    assert_eq!(core.counters().clock_resyncs, 1);
    assert_eq!(core.fault(), None);
}

#[test]
fn an_o_tof_lost_on_the_approach_does_not_give_up_a_held_object() {
    // The O-ToF of finger 1 reads "out of range" from 0.5 s on, before
    // contact. The encoders still give l_1 + l_2 = (x_1 - x_2) - W for the
    // rigid object measured at start (eq. 12), so the gate of eq. 6 opens at
    // contact and the grasp adapts as in the clean run; the daemon sees
    // contact, and the approach timeout (3 s here) must not open the fingers.
    let mut cfg = Config::default();
    cfg.safety.approach_timeout_ms = 3000.0;
    let run = |tof_dead: [bool; 2]| {
        let mut l = ready(&cfg);
        l.command(GRASP).unwrap();
        l.run(500);
        l.gripper.set_faults(SimFaults {
            tof_dead,
            ..SimFaults::default()
        });
        l.run(6000);
        assert_eq!(l.core.fault(), None, "{tof_dead:?}");
        assert_eq!(l.core.state(), DaemonState::Holding, "{tof_dead:?}");
        assert_eq!(l.core.counters().approach_timeouts, 0, "{tof_dead:?}");
        (
            l.gripper.plant().contact_force(),
            l.core.snapshot().record.c.k_i,
        )
    };
    let (f_clean, k_clean) = run([false, false]);
    for dead in [[true, false], [false, true], [true, true]] {
        let (f, k) = run(dead);
        println!("O-ToF dead {dead:?}: K_i {k:.3} (clean {k_clean:.3}), force {f:.4} N (clean {f_clean:.4})");
        assert!(
            (k - k_clean).abs() < 0.02 * k_clean,
            "{dead:?}: K_i {k} vs {k_clean}"
        );
        assert!(
            (f - f_clean).abs() < 0.02 * f_clean,
            "{dead:?}: force {f} vs {f_clean}"
        );
    }
}

#[test]
fn stuck_sensor_during_contact_is_detected_within_100_ms() {
    // In contact the fingertips still sink into the object (ξ and l move
    // with the encoders): a reading frozen there contradicts the others.
    let sim = Config::from_file(std::path::Path::new("config/sim.toml")).unwrap();
    for (cfg, name) in [(Config::default(), "paper"), (sim, "sim.toml")] {
        for kind in [Stuck::Both, Stuck::Xi, Stuck::Tof] {
            for j in 0..2 {
                for after_ms in [5, 20, 50] {
                    let mut l = ready(&cfg);
                    l.command(GRASP).unwrap();
                    let n = l.until(6000, |l, _| l.core.state() == DaemonState::Contact);
                    assert!(n.is_some(), "never in contact");
                    l.run(after_ms);
                    assert_eq!(l.core.state(), DaemonState::Contact);
                    l.gripper.set_faults(stuck(kind, j));
                    let (n, f) = until_fault(&mut l, 1000);
                    eprintln!(
                        "{kind:?} sensor {j} stuck {after_ms} ms into contact: {f:?} after {n} ms"
                    );
                    let what =
                        format!("{name} {kind:?} sensor {j} stuck {after_ms} ms into contact");
                    match kind {
                        // A frozen ξ biases f_s (eq. 2) and f_pd (eq. 6): the grip
                        // drifts sideways until a finger leaves its travel range
                        // (travel_limit after ~0.7 s before this check existed).
                        Stuck::Both | Stuck::Xi => {
                            let f = f.unwrap_or_else(|| panic!("{what}: not detected"));
                            assert_eq!(
                                (f.code, f.finger),
                                (FaultCode::SensorImplausible, Some(j as u8)),
                                "{what}"
                            );
                            assert!(n <= 100, "{what}: after {n} ms");
                        }
                        // In contact the O-ToF reads its minimum and nothing uses
                        // it (the gate is latched): a frozen one is harmless and
                        // may or may not be found; it must not lead anywhere else.
                        Stuck::Tof => assert!(
                            f.is_none_or(|f| (f.code, f.finger)
                                == (FaultCode::SensorImplausible, Some(j as u8))),
                            "{what}: {f:?}"
                        ),
                    }
                    assert_eq!(
                        l.core.counters().faults[FaultCode::TravelLimit.index()],
                        0,
                        "{what}"
                    );
                }
            }
        }
    }
}

#[test]
fn a_miscalibrated_sensor_model_is_no_stuck_sensor() {
    // Eq. 14's a and c are a fit to one object: a real sensor or object may
    // reflect less or more (a, per side) and its in-contact slope may differ
    // (c, per sensor). The monitor keeps the configured model; the samples
    // carry another one: ln ξ'_j = ln(g_j·a) + ρ_j·(ln ξ_j − ln a). A
    // reflectance that differs per side makes f_s (eq. 2) bring one finger
    // to the object first, which then pushes it along. No sensor fault may
    // follow, with the paper's sensors and with config/sim.toml's (O-ToF
    // blind below 2.5 mm).
    let sim = Config::from_file(std::path::Path::new("config/sim.toml")).unwrap();
    for base in [Config::default(), sim] {
        let ln_a = base.sensor.rli_a.ln();
        for k in [50.0, 100.0, 1000.0] {
            for d_pd in [0.0, 300.0, 900.0] {
                for (rho, g) in [
                    ([0.75_f64, 0.75], [1.0_f64, 1.0]),
                    ([1.25, 1.25], [1.0, 1.0]),
                    ([1.0, 1.0], [0.8, 0.8]),
                    ([1.0, 1.0], [1.2, 1.2]),
                    ([1.0, 1.0], [1.0, 1.3]),
                    ([1.0, 1.0], [1.3, 1.0]),
                    ([0.75, 0.75], [0.8, 1.2]),
                    ([0.5, 1.5], [1.0, 1.0]),
                    ([1.5, 0.5], [1.2, 1.0]),
                ] {
                    let mut cfg = base.clone();
                    cfg.object.stiffness = k;
                    cfg.control.deformation.d_pd = d_pd;
                    let s = proxgrip::sim::run_grasp_with(&cfg, None, |s| {
                        for j in 0..2 {
                            if s.xi[j] > 0.0 {
                                s.xi[j] = (g[j].ln() + ln_a + rho[j] * (s.xi[j].ln() - ln_a)).exp();
                            }
                        }
                    })
                    .unwrap();
                    assert_eq!(
                        s.sensor_implausible, None,
                        "tof_min {} K {k} D_pd {d_pd}: slope x{rho:?}, gain x{g:?}",
                        base.sensor.tof_min
                    );
                }
            }
        }
    }
}
