//! MIT mode on vcan0: `proxgrip-sim run` with `[drive] protocol = "mit"`
//! (its finger drives are simulated MIT actuators on the plant, inner loop
//! at 10 kHz) and `proxgripd` as separate processes: a grasp within 5 % of
//! the offline result, a silent actuator, an error byte and an
//! over-temperature as faults, and
//! kill -9 of the daemon stopping the torque by the actuators' own CAN
//! timeout (`sim.mit_can_timeout_ms`).
//!
//! In the guest (builds on the host first):
//! `tests/hil/run-cargo-tests --release --test hil -- --test-threads=1 mit::`.

use crate::scenarios::*;
use crate::support::*;
use proxgrip::can::codec::DaemonState;
use proxgrip::can::socket::monotonic_now_ns;
use proxgrip::config::Config;
use proxgrip::daemon::FaultCode;
use proxgrip::sim::node::SimFaults;
use std::path::Path;
use std::time::{Duration, Instant};

/// The `[drive]` part of `config/sim-mit.toml` with the environment's
/// bounds: the backend's feedback timeout = the stream timeout, and the
/// simulated actuators' CAN timeout = the command watchdog.
fn mit_extra(env: &Env) -> String {
    let file = include_str!("../../config/sim-mit.toml");
    let drive = &file[file.find("[drive]\n").expect("[drive] in sim-mit.toml")..];
    let t = env.bounds.stream_timeout_ms.round() as u32;
    let drive = drive.replace(
        "feedback_timeout_ms = 50 ",
        &format!("feedback_timeout_ms = {t} "),
    );
    assert!(
        drive.contains(&format!("feedback_timeout_ms = {t} ")),
        "{drive}"
    );
    // The MIT positions come with each command's reply (the plant when the
    // command arrived), not with the sensor sample as with the other
    // protocols, so under the guest's stalls the cross-check of l1 + l2
    // against the encoder gap sees them drift apart for as long as a loop
    // stalls (in virtual time: `sensor_implausible` at 10 ms bus delay each
    // way, tests/drive_mit.rs): the plausibility bounds get the
    // environment's slack like every other timing bound here.
    let b = &env.bounds;
    format!(
        "{drive}\n[sim]\nmit_can_timeout_ms = {:.1}\n\n[control.plausibility]\n\
         stuck_distance = 0.01\nstuck_time_ms = {:.1}\nmax_hold_ms = {:.1}\n",
        b.watchdog_ms,
        b.slack_ms.max(5.0),
        (2.0 * b.slack_ms).max(150.0)
    )
}

/// A grasp until the fingers are in contact (or holding) without a fault:
/// the actuators then carry the grip's torque, which is what the fault and
/// kill -9 scenarios need. Not "holding": under TCG the MIT grasp sometimes
/// stays in `contact` past any patience (the settle test; docs/drives.md,
/// "Still owed"), which these scenarios do not depend on.
fn grasp_to_contact(env: &Env, bus: &Bus, api: &mut CtlCli, d: &Proc, what: &str) {
    let t0 = monotonic_now_ns();
    api.command(Cmd::Grasp)
        .unwrap_or_else(|e| panic!("{what}: grasp refused: {e}"));
    bus.wait_status(t0, env.patient(Duration::from_secs(8)), |s, f| {
        matches!(s, DaemonState::Contact | DaemonState::Holding) || f != 0
    })
    .unwrap_or_else(|| panic!("{what}: never in contact: {:?}\n{}", bus.status(), d.tail()));
    std::thread::sleep(env.patient(Duration::from_millis(500)));
    let (_, s, f, _) = bus.status().expect("heartbeat");
    assert!(
        matches!(s, DaemonState::Contact | DaemonState::Holding) && f == 0,
        "{what}: {s:?}, fault {f}"
    );
}

/// proxgripd first, then the simulator; waits for the idle heartbeat (the
/// daemon is ready once both actuators answered).
fn pair(env: &Env, cfg_path: &Path, cfg: &Config) -> (Proc, Sim, Bus) {
    let bus = Bus::start(env, cfg, &[]);
    let t0 = monotonic_now_ns();
    let mut d = start_daemon(env, cfg_path, "proxgripd");
    let sim = Sim::start(env, cfg_path, &[]);
    wait_idle(env, &bus, t0, "startup");
    wait_for(env.patient(Duration::from_secs(5)), || {
        cfg.api.socket.exists().then_some(())
    })
    .unwrap_or_else(|| panic!("no API socket\n{}", d.tail()));
    assert!(d.alive(), "proxgripd exited\n{}", d.tail());
    (d, sim, bus)
}

/// The first heartbeat after `t0` with fault code `code`.
fn wait_fault(env: &Env, bus: &Bus, t0: u64, code: FaultCode, what: &str) {
    bus.wait_status(t0, env.patient(Duration::from_secs(3)), |s, f| {
        s == DaemonState::Fault && f == code as u8
    })
    .unwrap_or_else(|| panic!("{what}: no {code:?}; last {:?}", bus.status()));
}

/// The MIT scenario: its configuration, `proxgripd` and the simulator
/// ([`pair`]), the bus recorder and the CLI (required: the grasps go
/// through it).
fn mit_start(env: &Env) -> (Config, Proc, Sim, Bus, CtlCli) {
    let (cfg_path, cfg) = env.config(&mit_extra(env));
    let (d, sim, bus) = pair(env, &cfg_path, &cfg);
    let api = CtlCli::new(&cfg.api.socket);
    assert!(api.available(), "proxgripctl");
    (cfg, d, sim, bus, api)
}

#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-cargo-tests, see the module docs"]
fn hil_mit_grasp_matches_offline() {
    let Some(env) = env("hil_mit_grasp_matches_offline") else {
        return;
    };
    let (cfg, mut d, mut sim, bus, mut api) = mit_start(&env);
    let hold = 5.0;
    let t0 = Instant::now();
    grasp_to_contact(&env, &bus, &mut api, &d, "grasp");
    std::thread::sleep(Duration::from_secs_f64(hold).saturating_sub(t0.elapsed()));
    let st = api.status().expect("status");
    let truth = sim.report();
    assert_matches_offline(&env, &cfg, hold, "grasp", &st, &truth, false);
    // Holding, or still in contact: the MIT grasp under TCG sometimes does
    // not pass the settle test (docs/drives.md, "Still owed"); the outcome
    // compared above is the same.
    assert!(
        st.state == "holding" || st.state == "contact",
        "{}",
        st.state
    );
    assert!(d.alive(), "{}", d.tail());
}

/// A silent actuator (no replies) → feedback timeout on that finger; an
/// error byte → drive fault; both with zero torque at the actuators, and
/// `clear` recovers once the cause is gone.
#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-cargo-tests, see the module docs"]
fn hil_mit_silent_actuator_and_error_byte_fault() {
    let Some(env) = env("hil_mit_silent_actuator_and_error_byte_fault") else {
        return;
    };
    let (cfg, mut d, mut sim, bus, mut api) = mit_start(&env);
    let max = cfg.drive.mit.expect("[drive.mit]").max_temperature_c;
    let hot = max.saturating_add(10);
    assert!(hot > max, "max_temperature_c {max} leaves no room above it");
    for (what, faults, code) in [
        (
            "silent actuator",
            SimFaults {
                feedback_silent: [true, false],
                ..SimFaults::default()
            },
            FaultCode::FeedbackTimeout,
        ),
        (
            "error byte",
            SimFaults {
                drive_fault: [false, true],
                ..SimFaults::default()
            },
            FaultCode::DriveFault,
        ),
        (
            "over-temperature",
            SimFaults {
                drive_temperature_c: [hot, 0],
                ..SimFaults::default()
            },
            FaultCode::DriveFault,
        ),
    ] {
        grasp_to_contact(&env, &bus, &mut api, &d, what);
        let t0 = sim.inject(&faults, None);
        wait_fault(&env, &bus, t0, code, what);
        // Exit motor mode is sent every cycle while faulted: zero torque.
        let zero = wait_zero_torque(&mut sim, env.patient(Duration::from_secs(1)));
        assert!(
            zero.is_some(),
            "{what}: torque still applied: {:?}",
            sim.report()
        );
        let st = api.status().expect("status");
        assert_eq!(st.state, "fault", "{what}");
        note(env.test, &format!("{what}: {:?}", st.fault));
        if code == FaultCode::FeedbackTimeout {
            // Issue 21, item 2: while the actuator stays silent every clear
            // is refused (twice, further apart than the post-clear grace,
            // which used to hide the cause), and it never reads `ready`.
            let grace = Duration::from_secs_f64(cfg.safety.drive_enable_timeout_ms * 1e-3);
            for attempt in 0..2 {
                let r = api.command(Cmd::Clear);
                assert!(
                    r.as_ref().is_err_and(
                        |e| e.contains("fault_persists") && e.contains("FeedbackTimeout")
                    ),
                    "{what}: clear #{attempt} while silent: {r:?}"
                );
                std::thread::sleep(grace + Duration::from_millis(100));
                let v = api.status_json().expect("status --json");
                assert_eq!(v["state"], "fault", "{what}: after clear #{attempt}: {v}");
                assert_ne!(v["drives"][0]["state"], "ready", "{what}: {v}");
            }
        }
        sim.clear();
        let t1 = monotonic_now_ns();
        let cleared = wait_for(env.patient(Duration::from_secs(3)), || {
            api.command(Cmd::Clear).ok()
        });
        assert!(
            cleared.is_some(),
            "{what}: clear refused: {:?}",
            api.status()
        );
        wait_idle(&env, &bus, t1, what);
    }
    assert!(d.alive(), "{}", d.tail());
}

#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-cargo-tests, see the module docs"]
fn hil_mit_kill9_the_actuators_zero_their_torque() {
    let Some(env) = env("hil_mit_kill9_the_actuators_zero_their_torque") else {
        return;
    };
    let (_, mut d, mut sim, bus, mut api) = mit_start(&env);
    grasp_to_contact(&env, &bus, &mut api, &d, "kill -9");
    let before = sim.report();
    assert!(before.applied.iter().all(|f| f.abs() > 0.1), "{before:?}");
    let t_kill = Instant::now();
    assert!(d
        .signal_and_wait(libc::SIGKILL, Duration::from_secs(5))
        .is_some());
    // Nobody sends exit motor mode now: only the actuators' CAN timeout
    // (sim.mit_can_timeout_ms = the watchdog bound) zeroes the torque.
    let limit = Duration::from_secs_f64(
        (env.bounds.watchdog_ms + env.bounds.slack_ms) * 1e-3 * env.bounds.patience,
    ) + Duration::from_millis(500);
    let zero = wait_zero_torque(&mut sim, limit);
    note(
        env.test,
        &format!("zero torque {:?} after kill -9", t_kill.elapsed()),
    );
    assert!(zero.is_some(), "torque still applied: {:?}", sim.report());
}
