//! CiA 402 on vcan0: `proxgrip-sim run` with `[drive] protocol = "cia402"`
//! (its finger drives are simulated CiA 402 nodes on the plant) and
//! `proxgripd` as separate processes: start-up by SDO over the kernel bus,
//! SYNC from the daemon, a grasp within 5 % of the offline result, kill -9
//! of the daemon stopping the torque by the drives' own RPDO timeout, and
//! the fault reactions of `docs/faults.md` / `docs/drives.md`: a drive
//! fault with its EMCY code, a lost drive heartbeat, an SDO server that
//! does not answer at start-up.
//!
//! In the guest (build on the host first):
//! `tests/hil/run-cargo-tests --release --test hil -- --test-threads=1 cia402::[NAME]`.

use crate::scenarios::*;
use crate::support::*;
use embedded_can::Frame as _;
use proxgrip::can::socket::monotonic_now_ns;
use proxgrip::config::Config;
use proxgrip::sim::node::SimFaults;
use std::path::Path;
use std::time::{Duration, Instant};

/// Drive heartbeat producer time 0x1017 of [`cia402_extra`] [ms].
const HEARTBEAT_MS: u32 = 10;

/// The master's heartbeat consumer timeout for the bounds `b` [ms]: two
/// stream timeouts, but more than the producer time (`Cia402Config::validate`
/// refuses a timeout ≤ `heartbeat_ms`; natively 2 × 5 ms would equal it).
fn heartbeat_timeout_ms(b: &Bounds) -> u32 {
    (2 * b.stream_timeout_ms.round() as u32).max(3 * HEARTBEAT_MS)
}

/// The `[cycle]`/`[drive]` part of `config/sim-cia402.toml` with the
/// environment's bounds for the drives' timeouts.
fn cia402_extra(env: &Env) -> String {
    cia402_extra_at(&env.bounds)
}

fn cia402_extra_at(b: &Bounds) -> String {
    let t = b.stream_timeout_ms.round() as u32;
    let w = b.watchdog_ms.round() as u32;
    format!(
        "[cycle]\nmode = \"sync\"\n\n[drive]\nprotocol = \"cia402\"\n\n\
         [drive.transmission]\npinion_radius_m = 0.01\ngear_ratio = 1.0\nefficiency = 0.8\n\
         direction = 1\nopen_position_m = 0.0\ncounts_per_rev = 65536\n\
         velocity_unit = \"counts_per_second\"\n\n\
         [drive.cia402]\nnode_ids = [5, 6]\nmaster_node_id = 126\ncycle_us = 1000\n\
         sdo_timeout_ms = {t}\nboot_timeout_ms = {boot}\nheartbeat_ms = {HEARTBEAT_MS}\n\
         heartbeat_timeout_ms = {t2}\nfeedback_timeout_ms = {t}\nrpdo_timeout_ms = {w}\n\
         transition_timeout_ms = {t}\nrated_torque_min_nm = 0.05\nrated_torque_max_nm = 2.0\n\
         max_torque_permille = 15000\nretry_ms = 1000\n",
        boot = 10 * t,
        t2 = heartbeat_timeout_ms(b),
    )
}

/// The `[drive.cia402]` of [`cia402_extra`] is valid at both environments'
/// bounds (the values of `support::env`). Needs no bus: it runs in every
/// `cargo test`, so a native HIL run cannot fail at the configuration.
#[test]
fn cia402_extra_is_valid_at_native_and_guest_bounds() {
    for b in [
        Bounds {
            stream_timeout_ms: 5.0,
            watchdog_ms: 20.0,
            slack_ms: 5.0,
            patience: 1.0,
        },
        Bounds {
            stream_timeout_ms: 300.0,
            watchdog_ms: 1000.0,
            slack_ms: 250.0,
            patience: 4.0,
        },
    ] {
        let v: toml::Value = toml::from_str(&cia402_extra_at(&b)).expect("TOML");
        let c: proxgrip::drive::cia402::Cia402Config = v["drive"]["cia402"]
            .clone()
            .try_into()
            .expect("[drive.cia402]");
        c.validate().unwrap_or_else(|e| panic!("{b:?}: {e}"));
        // The whole scenario configuration too, with and without the drives
        // (a bound on a safety key once refused every guest scenario).
        for extra in [String::new(), cia402_extra_at(&b)] {
            let text = config_text(&b, true, "vcan0", Path::new("/run/api.sock"), &extra);
            Config::from_toml_str(&text, "hil").unwrap_or_else(|e| panic!("{b:?}: {e}"));
        }
    }
}

/// One CiA 402 scenario: its configuration, `proxgripd`, the simulator,
/// the bus recorder and the CLI.
type CiaScene = (Config, Proc, Sim, Bus, CtlCli);

/// [`pair`] of the HIL scenarios with the drives' configuration and `extra`
/// TOML, and the control API required (the drives' state is only in
/// `status --json`).
fn cia_start(env: &Env, extra: &str) -> CiaScene {
    let (cfg_path, cfg) = env.config(&format!("{}{extra}", cia402_extra(env)));
    let api = CtlCli::new(&cfg.api.socket);
    assert!(api.available(), "proxgripctl");
    let (d, sim, bus) = pair(env, &cfg_path, &cfg, &[0x000]);
    (cfg, d, sim, bus, api)
}

/// [`cia_start`], drive `j` ready, and a grasp holding.
fn cia_holding(env: &Env, j: usize) -> CiaScene {
    let (cfg, d, mut sim, bus, mut api) = cia_start(env, "");
    wait_ready(env, &api, j, Duration::from_secs(10), "start-up");
    cia_grasp(env, &bus, &mut api, &mut sim, &d, "grasp");
    (cfg, d, sim, bus, api)
}

/// `status --json` → `drives[j]`, and the whole status.
fn drive_json(api: &CtlCli, j: usize) -> (serde_json::Value, serde_json::Value) {
    let v = api.status_json().expect("status --json");
    (v["drives"][j].clone(), v)
}

/// Waits until the daemon is ready and idle without a fault, finger j's
/// drive not faulted (after a `clear` or a lifted start-up fault).
fn wait_ready(env: &Env, api: &CtlCli, j: usize, within: Duration, what: &str) -> Duration {
    let t0 = Instant::now();
    let mut last = serde_json::Value::Null;
    let ok = wait_for(env.patient(within), || {
        let (d, v) = drive_json(api, j);
        let good = v["ready"] == true
            && v["state"] == "idle"
            && v["fault"].is_null()
            && (d["state"] == "ready" || d["state"] == "enabled");
        last = v;
        if !good {
            std::thread::sleep(Duration::from_millis(200));
        }
        good.then_some(())
    });
    assert!(ok.is_some(), "{what}: not ready again: {last}");
    t0.elapsed()
}

/// Waits for the latched drive fault of finger j; returns its `drives[j]`
/// and how long after `after_ns` the first `Status` frame showed the fault
/// (the bus timestamp: the `status --json` round trip is not counted).
fn wait_drive_fault(
    env: &Env,
    bus: &Bus,
    api: &CtlCli,
    j: usize,
    after_ns: u64,
    what: &str,
) -> (serde_json::Value, Duration) {
    wait_fault_of(env, bus, api, j, after_ns, what, &["drive_fault"], None)
}

/// [`wait_drive_fault`] where the daemon's first fault may be any of
/// `codes`, and, with `cause`, until the drive's latched cause is that.
#[allow(clippy::too_many_arguments)]
fn wait_fault_of(
    env: &Env,
    bus: &Bus,
    api: &CtlCli,
    j: usize,
    after_ns: u64,
    what: &str,
    codes: &[&str],
    cause: Option<&str>,
) -> (serde_json::Value, Duration) {
    let (t_fault, ..) = bus
        .wait_status(after_ns, env.patient(Duration::from_secs(5)), |s, _| {
            s == proxgrip::can::codec::DaemonState::Fault
        })
        .unwrap_or_else(|| panic!("{what}: no fault: {:?}", bus.status()));
    let (d, v) = match cause {
        None => drive_json(api, j),
        Some(c) => wait_for(env.patient(Duration::from_secs(2)), || {
            let (d, v) = drive_json(api, j);
            (d["cause"] == c).then_some((d, v))
        })
        .unwrap_or_else(|| panic!("{what}: drive cause not {c}: {:?}", drive_json(api, j))),
    };
    assert!(
        codes.iter().any(|c| v["fault"]["code"] == *c),
        "{what}: fault not one of {codes:?}: {v}"
    );
    assert_eq!(v["fault"]["finger"], j, "{what}: {v}");
    (d, Duration::from_nanos(t_fault.saturating_sub(after_ns)))
}

/// Upper bound of a detection `timeout_ms` after an injection: the timeout,
/// one drive cycle and one `Status` period (the frame that shows it), one
/// stream timeout (the bound this environment sizes a loop's stall by: the
/// injection passes the simulator's loop, the bus and the daemon's loop)
/// and the environment's slack (the control-socket round trip, scheduling).
/// Without the stream timeout the guest's EMCY was seen 263 ms after the
/// injection against a 261 ms bound (one guest run, load of three helpers).
/// Scaled by the environment's patience (1 natively, 4 in the TCG guest):
/// in the guest a heartbeat loss with a 600 ms timeout was seen 1.95 s (host
/// load 3) and 3.85 s (load 5) after the injection, so the guest bound is a
/// sanity bound, the native one the tight one.
fn detection_bound(env: &Env, cfg: &Config, timeout_ms: f64) -> Duration {
    let cycle_ms = 1.0;
    let b = &env.bounds;
    env.patient(Duration::from_secs_f64(
        (timeout_ms + cycle_ms + cfg.can.status_period_ms + b.stream_timeout_ms + b.slack_ms)
            * 1e-3,
    ))
}

/// [`grasp_to_holding`] with what a failure needs to be diagnosed: the
/// daemon's `status --json` (positions, the fault's finger), the
/// simulator's ground truth and the daemon's log.
fn cia_grasp(env: &Env, bus: &Bus, api: &mut CtlCli, sim: &mut Sim, d: &Proc, what: &str) -> u64 {
    let t0 = monotonic_now_ns();
    api.command(Cmd::Grasp)
        .unwrap_or_else(|e| panic!("{what}: grasp refused: {e}"));
    let r = bus.wait_status(t0, env.patient(Duration::from_secs(8)), |s, f| {
        (s == proxgrip::can::codec::DaemonState::Holding && f == 0)
            || s == proxgrip::can::codec::DaemonState::Fault
    });
    let holding = matches!(
        bus.status(),
        Some((_, proxgrip::can::codec::DaemonState::Holding, 0, _))
    );
    if r.is_none() || !holding {
        panic!(
            "{what}: not holding: {:?}\nstatus {}\nsim {:?}\n{}",
            bus.status(),
            api.status_json().unwrap_or_default(),
            sim.report(),
            d.tail()
        );
    }
    r.map_or(t0, |(t, ..)| t)
}

#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run, see the module docs"]
fn hil_cia402_grasp_matches_offline() {
    let Some(env) = env("hil_cia402_grasp_matches_offline") else {
        return;
    };
    let (cfg, mut d, mut sim, bus, mut api) = cia_start(&env, "");
    // Ready means both drives answered the SYNCs with TPDOs; a grasp is
    // refused until they are enabled, so retry for a while.
    let hold = 5.0;
    let t_ready = Instant::now();
    let mut last = None;
    let granted = wait_for(env.patient(Duration::from_secs(10)), || {
        match api.command(Cmd::Grasp) {
            Ok(()) => Some(()),
            Err(e) => {
                last = Some((e, api.status()));
                std::thread::sleep(Duration::from_millis(200));
                None
            }
        }
    });
    assert!(
        granted.is_some(),
        "grasp never accepted: {last:?}\nsim {:?}\n{}",
        sim.report(),
        d.tail()
    );
    let accepted_after = t_ready.elapsed();
    let t0 = Instant::now();
    bus.wait_status(
        monotonic_now_ns(),
        env.patient(Duration::from_secs(8)),
        |s, f| s == proxgrip::can::codec::DaemonState::Holding || f != 0,
    )
    .unwrap_or_else(|| panic!("never holding: {:?}\n{}", bus.status(), d.tail()));
    if bus.status().is_some_and(|(_, _, f, _)| f != 0) {
        panic!(
            "grasp faulted: {:?}\nstatus {}\nsim {:?}\n{}",
            bus.status(),
            api.status_json().unwrap_or_default(),
            sim.report(),
            d.tail()
        );
    }
    std::thread::sleep(Duration::from_secs_f64(hold).saturating_sub(t0.elapsed()));
    let st = api.status().expect("status");
    let truth = sim.report();
    let what = format!("grasp accepted {accepted_after:?} after the idle heartbeat");
    assert_matches_offline(&env, &cfg, hold, &what, &st, &truth, false);
    assert_eq!(st.state, "holding");
    assert!(d.alive(), "{}", d.tail());
}

#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run, see the module docs"]
fn hil_cia402_kill9_the_drives_zero_their_torque() {
    let Some(env) = env("hil_cia402_kill9_the_drives_zero_their_torque") else {
        return;
    };
    let (_, mut d, mut sim, bus, mut api) = cia_start(&env, "");
    cia_grasp(&env, &bus, &mut api, &mut sim, &d, "grasp");
    std::thread::sleep(env.patient(Duration::from_millis(500)));
    let before = sim.report();
    assert!(before.applied.iter().all(|f| f.abs() > 0.1), "{before:?}");
    let t_kill = Instant::now();
    assert!(d
        .signal_and_wait(libc::SIGKILL, Duration::from_secs(5))
        .is_some());
    // The drives' RPDO timeout (0x1400:05 = the watchdog bound) zeroes the torque.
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

#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run, see the module docs"]
fn hil_cia402_emcy_is_a_coded_fault_clear_recovers() {
    let Some(env) = env("hil_cia402_emcy_is_a_coded_fault_clear_recovers") else {
        return;
    };
    let (cfg, mut d, mut sim, bus, mut api) = cia_holding(&env, 0);
    // Drive 0 faults (EMCY 0x2310, continuous overcurrent; stays until lifted).
    let t = sim.inject(
        &SimFaults {
            drive_fault: [true, false],
            ..Default::default()
        },
        None,
    );
    let (drive, detected) = wait_drive_fault(&env, &bus, &api, 0, t, "EMCY");
    // An EMCY has no timeout: seen within a cycle, a status period, a loop stall and the slack.
    let bound = detection_bound(&env, &cfg, 0.0);
    assert!(detected <= bound, "EMCY seen {detected:?} > {bound:?}");
    assert_eq!(drive["state"], "fault", "{drive}");
    assert_eq!(drive["cause"], "emergency", "{drive}");
    assert_eq!(drive["code"], 0x2310, "{drive}");
    assert_eq!(drive["text"], "continuous overcurrent", "{drive}");
    // Zero torque on both drives (the faulted one by itself, the other by the daemon).
    let zero = wait_zero_torque(&mut sim, env.patient(Duration::from_secs(2)));
    assert!(zero.is_some(), "torque after the fault: {:?}", sim.report());
    // Cause lifted, `clear`: fault reset, ready again, and a grasp holds.
    // (The simulator lifts the cause at its next SYNC: give it a moment.)
    sim.clear();
    std::thread::sleep(env.patient(Duration::from_millis(100)));
    api.command(Cmd::Clear).expect("clear");
    let back = wait_ready(&env, &api, 0, Duration::from_secs(10), "after clear");
    cia_grasp(&env, &bus, &mut api, &mut sim, &d, "grasp after clear");
    note(
        env.test,
        &format!("fault seen within {detected:?} of the injection; ready {back:?} after clear"),
    );
    assert!(d.alive(), "{}", d.tail());
}

#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run, see the module docs"]
fn hil_cia402_heartbeat_loss_faults_clear_reconfigures() {
    let Some(env) = env("hil_cia402_heartbeat_loss_faults_clear_reconfigures") else {
        return;
    };
    let (cfg, mut d, mut sim, bus, mut api) = cia_holding(&env, 1);
    let t = sim.inject(
        &SimFaults {
            drive_heartbeat_silent: [false, true],
            ..Default::default()
        },
        None,
    );
    let (drive, detected) = wait_drive_fault(&env, &bus, &api, 1, t, "heartbeat loss");
    assert_eq!(drive["cause"], "heartbeat_lost", "{drive}");
    // The consumer timeout runs from the last heartbeat, up to one producer
    // period before the injection: not before timeout − period, and not
    // after timeout + a cycle + a status period + a loop stall + the slack.
    let hb_ms = f64::from(heartbeat_timeout_ms(&env.bounds));
    let hb_timeout = Duration::from_secs_f64(hb_ms * 1e-3);
    let earliest = Duration::from_secs_f64((hb_ms - f64::from(HEARTBEAT_MS)) * 1e-3);
    let bound = detection_bound(&env, &cfg, hb_ms);
    assert!(
        detected >= earliest && detected <= bound,
        "heartbeat loss seen {detected:?}, outside {earliest:?}..={bound:?}"
    );
    let zero = wait_zero_torque(&mut sim, env.patient(Duration::from_secs(2)));
    assert!(zero.is_some(), "torque after the fault: {:?}", sim.report());
    // Heartbeat back, `clear`: the lost drive is configured again.
    sim.clear();
    let t_clear = monotonic_now_ns();
    api.command(Cmd::Clear).expect("clear");
    let back = wait_ready(&env, &api, 1, Duration::from_secs(15), "after clear");
    let resets = bus
        .since(t_clear)
        .iter()
        .filter(|s| s.frame.raw_id() == 0 && s.frame.data() == [0x82, 6])
        .count();
    assert!(
        resets >= 1,
        "no NMT reset communication of node 6 after clear"
    );
    note(
        env.test,
        &format!("heartbeat loss seen {detected:?} after the injection (timeout {hb_timeout:?}); reconfigured and ready {back:?} after clear"),
    );
    assert!(d.alive(), "{}", d.tail());
}

/// Issue 21, item 1 on vcan0: a drive that stops TPDO1 (statusword,
/// position) while TPDO2 keeps coming, dropped while holding (the cycle
/// counted thousands of missed inputs without acting): `feedback_timeout`
/// of that drive, naming the TPDO's COB-ID, within the detection bound,
/// zero torque, the finger inside its travel; `clear` once the TPDO is
/// back. (Dropped on release, the frozen x turns the hold law into a fast
/// opening: with the guest's 300 ms timeouts the finger leaves its travel
/// before any timeout can fire, so that case runs in virtual time with the
/// production timeouts: `tests/drive_daemon.rs`.)
#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run, see the module docs"]
fn hil_cia402_one_tpdo_lost_is_a_feedback_timeout() {
    let Some(env) = env("hil_cia402_one_tpdo_lost_is_a_feedback_timeout") else {
        return;
    };
    let (cfg, mut d, mut sim, bus, mut api) = cia_holding(&env, 0);
    let t = sim.inject(
        &SimFaults {
            drive_tpdo1_silent: [true, false],
            ..Default::default()
        },
        None,
    );
    // The core's own feedback_timeout or the drive's fault may come first.
    let (drive, detected) = wait_fault_of(
        &env,
        &bus,
        &api,
        0,
        t,
        "TPDO1 lost",
        &["feedback_timeout", "drive_fault"],
        Some("feedback_timeout"),
    );
    let node = cfg.drive.cia402.expect("[drive.cia402]").node_ids[0];
    assert_eq!(
        drive["code"],
        0x180 + u32::from(node),
        "the latched code names TPDO1's COB-ID: {drive}"
    );
    let timeout_ms = cfg.can.feedback_timeout_ms.max(f64::from(
        cfg.drive
            .cia402
            .expect("[drive.cia402]")
            .feedback_timeout_ms,
    ));
    let bound = detection_bound(&env, &cfg, timeout_ms);
    assert!(
        detected <= bound,
        "TPDO1 loss seen {detected:?}, bound {bound:?}"
    );
    let zero = wait_zero_torque(&mut sim, env.patient(Duration::from_secs(2)));
    assert!(zero.is_some(), "torque after the fault: {:?}", sim.report());
    let x = sim.report().x[0];
    let (lo, hi) = (cfg.gripper.travel_min[0], cfg.gripper.travel_max[0]);
    assert!(
        (lo..=hi).contains(&x),
        "finger 0 at {x} m, outside its travel {lo}..={hi}"
    );
    sim.clear();
    let cleared = wait_for(env.patient(Duration::from_secs(3)), || {
        api.command(Cmd::Clear).ok()
    });
    assert!(cleared.is_some(), "clear refused: {:?}", api.status_json());
    let back = wait_ready(&env, &api, 0, Duration::from_secs(15), "after clear");
    note(
        env.test,
        &format!("TPDO1 loss seen {detected:?} after the injection (bound {bound:?}); finger at {x:.4} m; ready {back:?} after clear"),
    );
    assert!(d.alive(), "{}", d.tail());
}

#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run, see the module docs"]
fn hil_cia402_sdo_failure_at_start_up_is_retried() {
    let Some(env) = env("hil_cia402_sdo_failure_at_start_up_is_retried") else {
        return;
    };
    // Drive 0's SDO server is silent from the simulator's start.
    let (_, mut d, mut sim, bus, mut api) =
        cia_start(&env, "\n[sim.faults]\ndrive_sdo_silent = [true, false]\n");
    let nmt_resets = |bus: &Bus| {
        bus.since(0)
            .iter()
            .filter(|s| s.frame.raw_id() == 0 && s.frame.data() == [0x82, 5])
            .count()
    };
    // The start-up fails (SDO timeout), is reported, and retried: the daemon runs on.
    let failed = wait_for(env.patient(Duration::from_secs(10)), || {
        let (dj, v) = drive_json(&api, 0);
        let seen = dj["cause"] == "configuration" && nmt_resets(&bus) >= 2;
        if !seen {
            std::thread::sleep(Duration::from_millis(200));
        }
        seen.then_some((dj, v))
    });
    let (drive, v) = failed.unwrap_or_else(|| {
        panic!(
            "no failed, retried start-up: {:?}; {} resets\n{}",
            drive_json(&api, 0),
            nmt_resets(&bus),
            d.tail()
        )
    });
    assert_eq!(drive["state"], "fault", "{drive}");
    assert_eq!(
        drive["text"], "drive start-up configuration failed",
        "{drive}"
    );
    assert_eq!(v["ready"], false, "{v}");
    assert!(
        v["fault"].is_null(),
        "a failed start-up is no daemon fault: {v}"
    );
    let refused = api.command(Cmd::Grasp).expect_err("grasp must be refused");
    assert!(
        refused.contains("not ready") || refused.contains("not_ready"),
        "{refused}"
    );
    assert!(d.alive(), "proxgripd exited\n{}", d.tail());
    // The SDO server answers again: the next retry brings the drive up.
    let t = Instant::now();
    sim.clear();
    let back = wait_ready(
        &env,
        &api,
        0,
        Duration::from_secs(15),
        "after the SDO server returned",
    );
    cia_grasp(&env, &bus, &mut api, &mut sim, &d, "grasp after the retry");
    note(
        env.test,
        &format!(
            "{} NMT resets of node 5 before the lift; ready {back:?} after it (measured from the lift: {:?})",
            nmt_resets(&bus),
            t.elapsed()
        ),
    );
    assert!(d.alive(), "{}", d.tail());
}
