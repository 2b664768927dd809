//! The daemon core against the simulated gripper through the in-memory bus,
//! in virtual time: the grasp outcome, the state machine and every safety
//! reaction (fault code, counter, safe state within one tick, latching).

use crate::support::rig::{ready, Rig, GRASP};
use proxgrip::can::codec::DaemonState;
use proxgrip::can::{ErrorFrame, FaultConfig};
use proxgrip::config::{Config, SafeState};
use proxgrip::daemon::{Command, CommandError, FaultCode, Record};
use proxgrip::sim::inloop::{InLoop, DAEMON_NODE};
use proxgrip::sim::node::SimFaults;
use proxgrip::sim::run_grasp;

/// Runs a grasp for `secs` and returns (K_i, true force, true sinkage).
fn grasp_outcome(cfg: &Config, secs: f64) -> (f64, f64, f64, InLoop) {
    let mut l = ready(cfg);
    l.command(GRASP).unwrap();
    let mut last = Record::default();
    for _ in 0..(secs * 1000.0) as u64 {
        last = l.step();
    }
    let p = l.gripper.plant();
    (last.c.k_i, p.contact_force(), p.sinkage(), l)
}

fn rel(a: f64, b: f64) -> f64 {
    ((a - b) / b).abs()
}

#[test]
fn in_loop_grasp_equals_offline_simulation() {
    for d_pd in [0.0, 900.0] {
        let mut cfg = Config::default();
        cfg.control.deformation.d_pd = d_pd;
        let off = run_grasp(&cfg, None).unwrap();
        let (k_i, force, sinkage, l) = grasp_outcome(&cfg, 10.0);
        assert!(
            rel(k_i, off.k_i_final) < 0.02,
            "K_i {k_i} vs {}",
            off.k_i_final
        );
        assert!(
            rel(force, off.force_n) < 0.02,
            "force {force} vs {}",
            off.force_n
        );
        assert!(
            rel(sinkage, off.sinkage_m) < 0.02,
            "sinkage {sinkage} vs {}",
            off.sinkage_m
        );
        assert_eq!(l.core.state(), DaemonState::Holding);
        let c = l.core.counters();
        assert_eq!(c.bad_frames + c.lost_frames, 0, "{c:?}");
        let g = l.core.grasp().unwrap();
        assert!(g.contact_ns.is_some() && g.holding_ns.is_some());
    }
}

#[test]
fn release_opens_then_idles_and_grasps_again() {
    let (_, _, _, mut l) = grasp_outcome(&Config::default(), 4.0);
    l.command(Command::Release).unwrap();
    assert_eq!(l.core.state(), DaemonState::Releasing);
    let n = l.until(5000, |l, _| l.core.state() == DaemonState::Idle);
    assert!(n.is_some(), "never reopened");
    assert!((l.gripper.plant().state().x[0] - 0.11).abs() < 0.001);
    l.command(GRASP).unwrap();
    assert_eq!(l.core.state(), DaemonState::Approaching);
}

#[test]
fn commands_are_validated() {
    let mut l = InLoop::new(&Config::default());
    assert_eq!(l.command(GRASP), Err(CommandError::NotReady));
    let mut l = ready(&Config::default());
    for (f_d, d_pd) in [
        (Some(-1.0), None),
        (Some(f64::NAN), None),
        (Some(1e6), None),
        (None, Some(-3.0)),
    ] {
        let e = l.command(Command::Grasp { f_d, d_pd }).unwrap_err();
        assert!(matches!(e, CommandError::OutOfRange { .. }), "{e}");
    }
    assert_eq!(l.core.state(), DaemonState::Idle);
    assert!(matches!(
        l.command(Command::ClearFault),
        Err(CommandError::WrongState { .. })
    ));
    l.command(GRASP).unwrap();
    assert!(matches!(
        l.command(GRASP),
        Err(CommandError::WrongState { .. })
    ));
    assert_eq!(l.core.counters().commands_rejected, 6);
}

/// Issue 21, item 3 at run time: an F_d whose K_i,init (2·F_d/W, W ≥
/// `safety.min_object_width`) makes the sampled impedance law unstable at
/// `control.period` is refused by `set_gains` and `grasp`, with the
/// eigenvalue. A validated configuration never gets there (its load check
/// covers `safety.f_d_max`); this Core is built from one that would be
/// refused (min_object_width 0.2 mm: K_i up to 200 000 N/m at 20 N).
#[test]
fn an_f_d_that_makes_the_impedance_unstable_is_refused() {
    let mut cfg = Config::default();
    cfg.safety.min_object_width = 0.0002;
    assert!(cfg.validate().is_err());
    let mut l = ready(&cfg);
    for cmd in [
        Command::SetGains {
            f_d: Some(20.0),
            d_pd: None,
        },
        Command::Grasp {
            f_d: Some(20.0),
            d_pd: None,
        },
    ] {
        let e = l.command(cmd).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("f_d = 20") && msg.contains("eigenvalue") && msg.contains("0.001 s"),
            "{msg}"
        );
        assert_eq!(l.core.state(), DaemonState::Idle);
    }
    // 2·1/0.0002 = 10 000 N/m is stable (ω·2h = 0.28).
    l.command(Command::SetGains {
        f_d: Some(1.0),
        d_pd: None,
    })
    .unwrap();
}

#[test]
fn live_d_pd_change_takes_effect_in_running_grasp() {
    let mut cfg = Config::default();
    cfg.control.deformation.d_pd = 0.0;
    let mut l = ready(&cfg);
    l.command(GRASP).unwrap();
    l.run(1300);
    l.command(Command::SetGains {
        f_d: None,
        d_pd: Some(900.0),
    })
    .unwrap();
    let mut r = Record::default();
    for _ in 0..5000 {
        r = l.step();
    }
    assert!(r.c.k_i < 100.0, "K_i {}", r.c.k_i);
}

/// Asserts the fault is latched with its code and counter, and that the tick
/// that detected it already commanded the safe state.
fn expect_fault(l: &mut InLoop, code: FaultCode, within_ticks: u64) -> Record {
    let mut rec = Record::default();
    l.until(within_ticks, |l, r| {
        rec = *r;
        l.core.fault().is_some()
    })
    .unwrap_or_else(|| panic!("no fault within {within_ticks} ticks, expected {code:?}"));
    let f = l.core.fault().expect("latched");
    assert_eq!(f.code, code);
    assert_eq!(l.core.state(), DaemonState::Fault);
    assert_eq!(rec.fault, code.code());
    assert_eq!(rec.u, [0.0, 0.0], "safe state in the detecting tick");
    assert_eq!(l.core.counters().faults[code.index()], 1);
    rec
}

fn assert_latched_then_cleared(l: &mut InLoop) {
    l.run(50);
    assert_eq!(l.core.state(), DaemonState::Fault, "fault latches");
    l.command(Command::ClearFault).unwrap();
    assert_eq!(l.core.state(), DaemonState::Idle);
    l.run(50);
    assert!(l.core.fault().is_none());
    // Open, then grasp again from the open position.
    l.command(Command::Release).unwrap();
    let n = l.until(5000, |l, _| l.core.state() == DaemonState::Idle);
    assert!(n.is_some(), "never reopened after clear");
    l.command(GRASP).unwrap();
    l.run(500);
    assert!(l.core.fault().is_none());
}

#[test]
fn sensor_timeout_faults_within_timeout_and_recovers_after_clear() {
    let (_, _, _, mut l) = grasp_outcome(&Config::default(), 1.0);
    l.gripper.set_faults(SimFaults {
        sensor_silent: [false, true],
        ..SimFaults::default()
    });
    // 5 ms timeout at 1 kHz: detected on the 6th tick without a frame.
    expect_fault(&mut l, FaultCode::SensorTimeout, 7);
    assert_eq!(l.core.fault().unwrap().finger, Some(1));
    assert!(matches!(
        l.command(Command::ClearFault),
        Err(CommandError::FaultPersists(FaultCode::SensorTimeout))
    ));
    l.gripper.set_faults(SimFaults::default());
    assert_latched_then_cleared(&mut l);
}

#[test]
fn feedback_timeout_faults() {
    let mut l = ready(&Config::default());
    l.gripper.set_faults(SimFaults {
        feedback_silent: [true, false],
        ..SimFaults::default()
    });
    expect_fault(&mut l, FaultCode::FeedbackTimeout, 7);
    l.gripper.set_faults(SimFaults::default());
    assert_latched_then_cleared(&mut l);
}

#[test]
fn bus_off_faults_then_recovers_when_bus_returns() {
    let (_, _, _, mut l) = grasp_outcome(&Config::default(), 0.5);
    l.bus.inject_error(DAEMON_NODE, ErrorFrame::bus_off());
    expect_fault(&mut l, FaultCode::BusOff, 2);
    assert!(matches!(
        l.command(Command::ClearFault),
        Err(CommandError::FaultPersists(FaultCode::BusOff))
    ));
    l.bus.inject_error(DAEMON_NODE, ErrorFrame::restarted());
    l.run(20);
    assert_latched_then_cleared(&mut l);
}

#[test]
fn corrupted_frames_above_threshold_fault() {
    let mut l = ready(&Config::default());
    l.gripper.set_faults(SimFaults {
        corrupt_rate: 1.0,
        ..SimFaults::default()
    });
    // Four bad frames a tick, threshold 5: the second tick latches.
    expect_fault(&mut l, FaultCode::E2eErrors, 3);
    assert!(l.core.counters().decode.checksum >= 5);
    l.gripper.set_faults(SimFaults::default());
    l.run(200);
    assert_latched_then_cleared(&mut l);
}

#[test]
fn occasional_bad_frames_below_threshold_are_counted_not_fatal() {
    let mut l = ready(&Config::default());
    l.bus.set_faults(
        DAEMON_NODE,
        FaultConfig {
            corrupt_rate: 0.002,
            ..FaultConfig::default()
        },
    );
    l.command(GRASP).unwrap();
    l.run(3000);
    assert!(l.core.fault().is_none(), "{:?}", l.core.fault());
    assert!(l.core.counters().bad_frames > 0);
}

#[test]
fn sensor_and_drive_fault_flags_fault() {
    for (faults, code) in [
        (
            SimFaults {
                sensor_fault_flag: [true, false],
                ..SimFaults::default()
            },
            FaultCode::SensorFault,
        ),
        (
            SimFaults {
                drive_fault: [false, true],
                ..SimFaults::default()
            },
            FaultCode::DriveFault,
        ),
    ] {
        let mut l = ready(&Config::default());
        l.gripper.set_faults(faults);
        expect_fault(&mut l, code, 3);
        l.gripper.set_faults(SimFaults::default());
        assert_latched_then_cleared(&mut l);
    }
}

#[test]
fn travel_limit_stops_the_grasp() {
    let mut cfg = Config::default();
    cfg.gripper.travel_min[0] = 0.07; // finger 1 may not reach the object surface (0.06)
    let mut l = ready(&cfg);
    l.command(GRASP).unwrap();
    expect_fault(&mut l, FaultCode::TravelLimit, 3000);
    assert_eq!(l.core.fault().unwrap().finger, Some(0));
}

#[test]
fn force_commands_are_clamped_to_the_limit() {
    let mut cfg = Config::default();
    cfg.control.force_limit = 1.0;
    cfg.safety.hold_force_limit = 1.0;
    let mut l = ready(&cfg);
    l.command(GRASP).unwrap();
    let mut max_u = 0.0f64;
    l.until(3000, |_, r| {
        max_u = max_u.max(r.u[0].abs()).max(r.u[1].abs());
        false
    });
    assert!(max_u <= 1.0 && max_u > 0.99, "max |u| = {max_u}");
    assert!(l.core.counters().force_clamped > 0);
    assert!(l.gripper.applied().iter().all(|u| u.abs() <= 1.0 + 0.002));
}

#[test]
fn estop_is_zero_torque_at_once_even_with_hold_open_safe_state() {
    let mut cfg = Config::default();
    cfg.safety.safe_state = SafeState::HoldOpen;
    let (_, _, _, mut l) = grasp_outcome(&cfg, 2.0);
    l.command(Command::EStop).unwrap();
    let r = l.step();
    assert_eq!(r.u, [0.0, 0.0]);
    assert_eq!(l.core.fault().unwrap().code, FaultCode::EStop);
    l.step(); // the drives apply it on their next tick
    assert_eq!(l.gripper.applied(), [0.0, 0.0]);
    assert_latched_then_cleared(&mut l);
}

#[test]
fn hold_open_safe_state_opens_the_fingers() {
    let mut cfg = Config::default();
    cfg.safety.safe_state = SafeState::HoldOpen;
    let (_, _, _, mut l) = grasp_outcome(&cfg, 3.0);
    l.gripper.set_faults(SimFaults {
        sensor_silent: [true, true],
        ..SimFaults::default()
    });
    expect_fault(&mut l, FaultCode::SensorTimeout, 7);
    l.run(3000);
    let x = l.gripper.plant().state().x;
    assert!(
        (x[0] - 0.11).abs() < 0.002 && (x[1] + 0.11).abs() < 0.002,
        "{x:?}"
    );
}

#[test]
fn drive_watchdog_zeroes_torque_when_daemon_stops_sending() {
    let (_, _, _, mut l) = grasp_outcome(&Config::default(), 2.0);
    assert!(l.gripper.applied().iter().any(|u| u.abs() > 0.1));
    // The daemon falls silent (as after kill -9): only the gripper ticks.
    l.bus.silence(DAEMON_NODE, true);
    let mut ticks = 0;
    while !(l.gripper.tripped(0) && l.gripper.tripped(1)) {
        l.step();
        ticks += 1;
        assert!(ticks <= 22, "watchdog did not trip within 20 ms");
    }
    assert_eq!(l.gripper.applied(), [0.0, 0.0]);
}

#[test]
fn drive_watchdog_trip_fault_clears_after_the_daemon_returns() {
    let (_, _, _, mut l) = grasp_outcome(&Config::default(), 2.0);
    l.bus.silence(DAEMON_NODE, true);
    l.run(30); // drives trip (20 ms), daemon sees it
    l.bus.silence(DAEMON_NODE, false);
    let n = l.until(100, |l, _| l.core.fault().is_some());
    assert!(n.is_some());
    assert_eq!(l.core.fault().unwrap().code, FaultCode::DriveFault);
    // The clear restarts the re-enable grace; the Enable 0 → 1 edge resets the drives.
    assert_latched_then_cleared(&mut l);
    assert!(!l.gripper.tripped(0) && !l.gripper.tripped(1));
}

#[test]
fn restarted_daemon_holds_the_fingers_where_they_are() {
    let (_, _, _, mut l) = grasp_outcome(&Config::default(), 4.0);
    let x_before = l.gripper.plant().state().x;
    l.core = proxgrip::daemon::Core::new(&Config::default()); // a restart mid-grasp
    l.run(500);
    assert!(l.core.ready() && l.core.fault().is_none());
    let x = l.gripper.plant().state().x;
    for j in 0..2 {
        assert!(
            (x[j] - x_before[j]).abs() < 0.005,
            "finger {j}: {x_before:?} -> {x:?}"
        );
    }
    l.command(Command::Release).unwrap();
    l.until(5000, |l, _| l.core.state() == DaemonState::Idle);
    assert!((l.gripper.plant().state().x[0] - 0.11).abs() < 0.001);
}

#[test]
fn clean_grasps_over_stiffness_and_gains_end_holding_without_fault() {
    for (k, d_pd) in [(50.0, 0.0), (100.0, 900.0), (1000.0, 300.0)] {
        let mut cfg = Config::default();
        cfg.object.stiffness = k;
        cfg.control.deformation.d_pd = d_pd;
        let (_, _, _, l) = grasp_outcome(&cfg, 6.0);
        assert!(
            l.core.fault().is_none(),
            "K={k} D_pd={d_pd}: {:?}",
            l.core.fault()
        );
        assert_eq!(l.core.state(), DaemonState::Holding);
    }
}

#[test]
fn fault_while_holding_releases_the_object_and_clears() {
    // Zero force while holding: the squeezed object pushes the fingers apart;
    // the disabled drives' dynamic braking stops them well inside the travel
    // limits, so the fault clears and a new grasp starts.
    let (_, _, _, mut l) = grasp_outcome(&Config::default(), 4.0);
    l.gripper.set_faults(SimFaults {
        sensor_silent: [true, false],
        ..SimFaults::default()
    });
    expect_fault(&mut l, FaultCode::SensorTimeout, 7);
    l.run(2000);
    let st = l.gripper.plant().state();
    assert!(st.v.iter().all(|v| v.abs() < 1e-3), "{st:?}");
    assert!(l.gripper.plant().sinkage() < 1e-6, "object released");
    l.gripper.set_faults(SimFaults::default());
    assert_latched_then_cleared(&mut l);
}

#[test]
fn clear_is_refused_while_any_cause_persists_even_after_an_estop() {
    let mut l = ready(&Config::default());
    l.command(Command::EStop).unwrap();
    l.bus.inject_error(DAEMON_NODE, ErrorFrame::bus_off());
    l.step();
    assert!(matches!(
        l.command(Command::ClearFault),
        Err(CommandError::FaultPersists(FaultCode::BusOff))
    ));
    assert_eq!(l.core.state(), DaemonState::Fault);
    l.bus.inject_error(DAEMON_NODE, ErrorFrame::restarted());
    l.run(5);
    l.command(Command::ClearFault).unwrap();
}

#[test]
fn e2e_fault_cannot_be_cleared_while_corruption_continues() {
    let mut l = ready(&Config::default());
    l.gripper.set_faults(SimFaults {
        corrupt_rate: 1.0,
        ..SimFaults::default()
    });
    expect_fault(&mut l, FaultCode::E2eErrors, 3);
    l.run(300);
    assert!(matches!(
        l.command(Command::ClearFault),
        Err(CommandError::FaultPersists(FaultCode::E2eErrors))
    ));
}

#[test]
fn hold_open_safe_state_does_not_rearm_a_tripped_drive_before_clear() {
    let mut cfg = Config::default();
    cfg.safety.safe_state = SafeState::HoldOpen;
    let (_, _, _, mut l) = grasp_outcome(&cfg, 2.0);
    l.bus.silence(DAEMON_NODE, true);
    l.run(30);
    l.bus.silence(DAEMON_NODE, false);
    expect_fault(&mut l, FaultCode::DriveFault, 100);
    l.run(200);
    assert!(
        l.gripper.tripped(0) && l.gripper.tripped(1),
        "re-armed while faulted"
    );
    assert_eq!(l.gripper.applied(), [0.0, 0.0]);
    assert_latched_then_cleared(&mut l);
}

#[test]
fn a_grasp_without_contact_in_time_is_given_up_and_opens() {
    let mut cfg = Config::default();
    cfg.safety.approach_timeout_ms = 500.0; // the paper's approach takes 1.4 s
    let mut l = ready(&cfg);
    l.command(GRASP).unwrap();
    let n = l.until(700, |l, _| l.core.state() != DaemonState::Approaching);
    assert!(matches!(n, Some(500..=502)), "gave up after {n:?} ticks");
    assert_eq!(l.core.state(), DaemonState::Releasing);
    assert_eq!(l.core.counters().approach_timeouts, 1);
    assert!(l.core.fault().is_none());
    let n = l.until(5000, |l, _| l.core.state() == DaemonState::Idle);
    assert!(n.is_some());
    assert!((l.gripper.plant().state().x[0] - 0.11).abs() < 0.001);
}

/// A bus monitor: decodes the motor commands the daemon sent since the last call.
struct Monitor {
    ep: proxgrip::can::MemEndpoint,
    codec: proxgrip::can::Codec,
}

impl Monitor {
    fn new(l: &InLoop, cfg: &Config) -> Self {
        Self {
            ep: l.bus.endpoint("monitor"),
            codec: proxgrip::can::Codec::from_config(&cfg.can),
        }
    }

    /// (finger, command) of every MotorCommand frame waiting.
    fn commands(&mut self) -> Vec<(usize, proxgrip::can::codec::MotorCommand)> {
        use proxgrip::can::{CanTransport, Message};
        let mut v = Vec::new();
        while let Ok(Some(f)) = self.ep.try_recv() {
            if let Ok(Message::MotorCommand(finger, c)) = self.codec.decode(&f).map(|d| d.message) {
                v.push((finger.index(), c));
            }
        }
        v
    }
}

/// Failed before the fault set: with `hold_open`, an e-stop while another
/// fault was latched answered ok but kept the drives in HoldOpen and did not
/// count `faults.estop`.
#[test]
fn estop_wins_over_a_latched_fault_with_hold_open() {
    let mut cfg = Config::default();
    cfg.safety.safe_state = SafeState::HoldOpen;
    let (_, _, _, mut l) = grasp_outcome(&cfg, 2.0);
    let mut mon = Monitor::new(&l, &cfg);
    l.gripper.set_faults(SimFaults {
        sensor_silent: [true, false],
        ..SimFaults::default()
    });
    expect_fault(&mut l, FaultCode::SensorTimeout, 7);
    mon.commands();
    l.run(5);
    assert!(
        mon.commands()
            .iter()
            .all(|(_, c)| c.enable && c.mode == proxgrip::can::codec::DriveMode::HoldOpen),
        "hold-open safe state before the e-stop"
    );
    l.command(Command::EStop).unwrap();
    let r = l.step();
    let cmds = mon.commands();
    assert_eq!(cmds.len(), 2, "one command per drive in the e-stop tick");
    assert!(cmds.iter().all(|(_, c)| c.is_disabled_zero()), "{cmds:?}");
    assert_eq!(
        r.fault,
        FaultCode::EStop.code(),
        "the bus reports the e-stop"
    );
    assert_eq!(l.core.counters().faults[FaultCode::EStop.index()], 1);
    let causes: Vec<_> = l.core.causes().iter().collect();
    assert_eq!(causes, [FaultCode::SensorTimeout, FaultCode::EStop]);
    // The first fault and its time stay in the report.
    assert_eq!(l.core.fault().unwrap().code, FaultCode::SensorTimeout);
    l.run(20);
    assert!(mon.commands().iter().all(|(_, c)| c.is_disabled_zero()));

    // Clear while the sensor is still silent: refused, the e-stop stays, zero torque on.
    assert_eq!(
        l.command(Command::ClearFault),
        Err(CommandError::FaultPersists(FaultCode::SensorTimeout))
    );
    assert!(l.core.causes().contains(FaultCode::EStop));
    l.run(10);
    assert!(mon.commands().iter().all(|(_, c)| c.is_disabled_zero()));
    // Cause gone: the clear ends both.
    l.gripper.set_faults(SimFaults::default());
    l.run(5);
    l.command(Command::ClearFault).unwrap();
    assert!(l.core.causes().is_empty() && l.core.fault().is_none());
    assert_eq!(l.core.state(), DaemonState::Idle);
}

#[test]
fn every_cause_is_kept_and_clear_drops_only_those_gone() {
    let (_, _, _, mut l) = grasp_outcome(&Config::default(), 1.0);
    l.gripper.set_faults(SimFaults {
        sensor_silent: [false, true],
        drive_fault: [true, false],
        ..SimFaults::default()
    });
    l.run(10);
    let c = l.core.causes();
    assert!(c.contains(FaultCode::SensorTimeout) && c.contains(FaultCode::DriveFault));
    // The drive recovers, the sensor does not: clear refused, drive_fault leaves the set.
    l.gripper.set_faults(SimFaults {
        sensor_silent: [false, true],
        ..SimFaults::default()
    });
    l.run(3);
    assert_eq!(
        l.command(Command::ClearFault),
        Err(CommandError::FaultPersists(FaultCode::SensorTimeout))
    );
    let c: Vec<_> = l.core.causes().iter().collect();
    assert_eq!(c, [FaultCode::SensorTimeout]);
    assert_eq!(l.core.counters().faults[FaultCode::DriveFault.index()], 1);
}

#[test]
fn restart_after_estop_starts_latched_at_zero_torque() {
    let cfg = Config::default();
    let (_, _, _, mut l) = grasp_outcome(&cfg, 2.0);
    let mut mon = Monitor::new(&l, &cfg);
    // What the runtime does when it finds the persisted latch at start.
    l.core = proxgrip::daemon::Core::new(&cfg);
    l.core.restore_estop(l.now_ns());
    l.run(200);
    assert!(l.core.ready());
    assert_eq!(l.core.state(), DaemonState::Fault);
    assert!(l.core.causes().contains(FaultCode::EStop));
    let cmds = mon.commands();
    assert!(!cmds.is_empty() && cmds.iter().all(|(_, c)| c.is_disabled_zero()));
    assert!(matches!(
        l.command(GRASP),
        Err(CommandError::WrongState { .. })
    ));
    l.command(Command::ClearFault).unwrap();
    l.run(5);
    assert!(mon.commands().iter().any(|(_, c)| c.enable));
}

#[test]
fn start_policy_disabled_keeps_zero_torque_until_a_command() {
    use proxgrip::config::StartPolicy;
    let mut cfg = Config::default();
    cfg.safety.start_policy = StartPolicy::Disabled;
    let mut l = InLoop::new(&cfg);
    let mut mon = Monitor::new(&l, &cfg);
    l.run(300);
    assert!(l.core.ready(), "not ready");
    assert_eq!(l.core.fault(), None);
    let cmds = mon.commands();
    assert!(cmds.len() > 100 && cmds.iter().all(|(_, c)| c.is_disabled_zero()));
    l.command(Command::Stop).unwrap(); // "hold where you are"
    l.run(5);
    let cmds = mon.commands();
    assert!(cmds.iter().all(|(_, c)| c.enable), "{cmds:?}");

    // The default policy holds from the first ready tick.
    let cfg = Config::default();
    assert_eq!(cfg.safety.start_policy, StartPolicy::Hold);
    let mut l = InLoop::new(&cfg);
    let mut mon = Monitor::new(&l, &cfg);
    l.run(300);
    let cmds = mon.commands();
    assert!(cmds.iter().rev().take(10).all(|(_, c)| c.enable));
}

#[test]
fn drive_that_never_reports_enabled_is_a_drive_fault() {
    let cfg = Config::default();
    let mut l = ready(&cfg);
    l.gripper.set_faults(SimFaults {
        drive_no_enable: [false, true],
        ..SimFaults::default()
    });
    // safety.drive_enable_timeout_ms = 100: detected after 100 ms, not before.
    let n = l.until(200, |l, _| l.core.fault().is_some());
    assert!(matches!(n, Some(100..=105)), "after {n:?} ticks");
    let f = l.core.fault().unwrap();
    assert_eq!((f.code, f.finger), (FaultCode::DriveFault, Some(1)));
    l.gripper.set_faults(SimFaults::default());
    l.run(5);
    l.command(Command::ClearFault).unwrap();
    l.run(200);
    assert!(
        l.core.fault().is_none(),
        "a drive that enables again clears"
    );
}

#[test]
fn a_tiny_measured_width_cannot_start_a_grasp() {
    let mut cfg = Config::default();
    cfg.object.width = 0.004;
    cfg.safety.min_object_width = 0.005;
    let mut l = ready(&cfg);
    let e = l.command(GRASP).unwrap_err();
    assert!(matches!(e, CommandError::NarrowObject { .. }), "{e}");
    assert_eq!(l.core.state(), DaemonState::Idle);
    cfg.safety.min_object_width = 0.003;
    let mut l = ready(&cfg);
    l.command(GRASP).unwrap();
}

/// Review finding: `clear` ended the start policy "disabled", so a restart
/// after an e-stop with that policy applied hold force at the clear.
#[test]
fn start_policy_disabled_outlives_a_clear() {
    use proxgrip::config::StartPolicy;
    let mut cfg = Config::default();
    cfg.safety.start_policy = StartPolicy::Disabled;
    let mut l = InLoop::new(&cfg);
    let mut mon = Monitor::new(&l, &cfg);
    l.core.restore_estop(l.now_ns());
    l.run(300);
    l.command(Command::ClearFault).unwrap();
    mon.commands();
    l.run(50);
    let cmds = mon.commands();
    assert!(cmds.iter().all(|(_, c)| c.is_disabled_zero()), "{cmds:?}");
    l.command(Command::Stop).unwrap();
    l.run(5);
    assert!(mon.commands().iter().all(|(_, c)| c.enable));
}
