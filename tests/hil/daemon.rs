//! Hardware-in-the-loop on vcan0: `proxgrip-sim run` (the gripper: two
//! drives, two sensor boards) and `proxgripd` as separate processes on the
//! bus, driven only through the bus, the simulator's control socket and the
//! `proxgripctl` CLI. The real-process, real-bus counterparts of
//! `tests/daemon_core.rs`.
//!
//! Run: `tests/hil/run-suite` (docs/hil.md). Plain `cargo test` lists every
//! test as ignored (needs vcan0); run without vcan0 anyway, a test fails.
//!
//! The control API: while `proxgripctl` is the stub of this branch (prints
//! nothing for `--version`), the steps that need it print
//! `PENDING (no control API)` and only the bus-level checks run; set
//! `PROXGRIP_HIL_REQUIRE_API=1` to make that a failure. Once the real CLI is
//! merged the steps always run. [`crate::inproc`] runs the API-driven
//! scenarios today with the daemon runtime in the test process.

use crate::hostile;
use crate::scenarios::*;
use crate::support::*;
use proxgrip::can::candump::decode_log;
use proxgrip::can::socket::monotonic_now_ns;
use proxgrip::config::Config;
use std::process::Command;
use std::time::{Duration, Instant};

/// The API client, or `None` after a loud PENDING line.
fn api_or_pending(env: &Env, cfg: &Config, step: &str) -> Option<CtlCli> {
    let ctl = CtlCli::new(&cfg.api.socket);
    if ctl.available() {
        return Some(ctl);
    }
    if std::env::var("PROXGRIP_HIL_REQUIRE_API").as_deref() == Ok("1") {
        panic!(
            "{}: PROXGRIP_HIL_REQUIRE_API=1 but proxgripctl is a stub",
            env.test
        );
    }
    note(
        env.test,
        &format!("PENDING (no control API: proxgripctl is a stub in this build): {step}"),
    );
    None
}

#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-suite runs it, see docs/hil.md"]
fn hil_grasp_matches_offline() {
    let Some(env) = env("hil_grasp_matches_offline") else {
        return;
    };
    let (cfg_path, cfg) = env.config("");
    let (mut d, mut sim, bus) = pair(&env, &cfg_path, &cfg, &[]);
    let Some(mut api) = api_or_pending(&env, &cfg, "grasp vs offline") else {
        // Bus-level part: an idle daemon on a live gripper, no fault, and the
        // drives hold the fingers open.
        std::thread::sleep(env.patient(Duration::from_millis(500)));
        let r = sim.report();
        assert!(
            (r.x[0] - 0.11).abs() < 1e-3 && (r.x[1] + 0.11).abs() < 1e-3,
            "{r:?}"
        );
        assert_eq!(
            r.tripped,
            [false, false],
            "drives not enabled by the idle daemon"
        );
        assert!(d.alive());
        return;
    };
    let hold = 5.0;
    let t0 = Instant::now();
    grasp_to_holding(&env, &bus, &mut api, "grasp");
    std::thread::sleep(Duration::from_secs_f64(hold).saturating_sub(t0.elapsed()));
    let st = api.status().expect("status");
    let truth = sim.report();
    let (_, _, _, ki_bus) = bus.status().unwrap();
    let what = format!("grasp (bus K_i {ki_bus:.2})");
    let off = assert_matches_offline(&env, &cfg, hold, &what, &st, &truth, true);
    assert_eq!(st.state, "holding");
    assert!(rel(ki_bus, off.k_i_final) < 0.05, "bus K_i");
    assert!(d.alive());
}

#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-suite runs it, see docs/hil.md"]
fn hil_faults_react_and_recover() {
    let Some(env) = env("hil_faults_react_and_recover") else {
        return;
    };
    let (cfg_path, cfg) = env.config("");
    let t0 = Instant::now();
    match api_or_pending(&env, &cfg, "faults during a grasp, clear, grasp again") {
        Some(mut api) => {
            let (mut d, mut sim, bus) = pair(&env, &cfg_path, &cfg, &[0x001]);
            for case in cases(&env, &cfg) {
                let mut alive = || d.alive();
                run_case(&env, &cfg, &mut sim, &bus, &mut api, &mut alive, &case);
                bus.clear();
            }
            grasp_to_holding(&env, &bus, &mut api, "final grasp");
            assert!(d.alive());
        }
        None => {
            // Without `clear`, every case gets a fresh pair.
            let mut none = NoApi;
            for case in cases(&env, &cfg) {
                let (mut d, mut sim, bus) = pair(&env, &cfg_path, &cfg, &[0x001]);
                let mut alive = || d.alive();
                run_case(&env, &cfg, &mut sim, &bus, &mut none, &mut alive, &case);
                drop(bus);
                let _ = sim.stop();
                let st = d.signal_and_wait(libc::SIGTERM, Duration::from_secs(10));
                assert!(
                    st.is_some_and(|s| s.success()),
                    "proxgripd exit {st:?}\n{}",
                    d.tail()
                );
            }
        }
    }
    note(
        env.test,
        &format!("all cases in {:.1} s", t0.elapsed().as_secs_f64()),
    );
}

/// The API is not there: only the bus-level checks run.
struct NoApi;

impl Api for NoApi {
    fn available(&self) -> bool {
        false
    }
    fn status(&mut self) -> Result<Status, String> {
        Err("no API".into())
    }
    fn command(&mut self, _: Cmd) -> Result<(), String> {
        Err("no API".into())
    }
}

#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-suite runs it, see docs/hil.md"]
fn hil_kill9_daemon_drives_zero_torque_then_restart() {
    let Some(env) = env("hil_kill9_daemon_drives_zero_torque_then_restart") else {
        return;
    };
    let (cfg_path, cfg) = env.config("");
    let (mut d, mut sim, bus) = pair(&env, &cfg_path, &cfg, &[]);
    let mut api = api_or_pending(&env, &cfg, "kill -9 during a grasp; grasp after restart");
    if let Some(api) = api.as_mut() {
        grasp_to_holding(&env, &bus, api, "grasp before kill");
        assert!(sim.report().applied.iter().any(|u| u.abs() > 0.1));
    } else {
        std::thread::sleep(env.patient(Duration::from_millis(200)));
        assert_eq!(
            sim.report().tripped,
            [false, false],
            "drives enabled while idle"
        );
    }
    let t_kill = monotonic_now_ns();
    let st = d.signal_and_wait(libc::SIGKILL, Duration::from_secs(5));
    assert!(st.is_some(), "proxgripd did not die");
    check_watchdog(&env, &mut sim, &bus, t_kill);
    // A restarted proxgripd on the live bus comes up cleanly.
    let t1 = monotonic_now_ns();
    let mut d2 = start_daemon(&env, &cfg_path, "proxgripd-restarted");
    let t_idle = bus
        .wait_status(t1, env.patient(Duration::from_secs(5)), |s, f| {
            s == proxgrip::can::codec::DaemonState::Idle || f != 0
        })
        .unwrap_or_else(|| panic!("restarted proxgripd silent\n{}", d2.tail()));
    // The socket backlog queued before the first tick is drained at once
    // (runtime::MAX_RX_STARTUP), so stale frames cannot fault a restart.
    assert_eq!(
        t_idle.2,
        0,
        "restarted proxgripd latched fault code {} at startup\n{}",
        t_idle.2,
        d2.tail()
    );
    // The drives re-enable (Enable 0 → 1 handshake).
    wait_for(env.patient(Duration::from_secs(2)), || {
        (sim.report().tripped == [false, false]).then_some(())
    })
    .expect("drives did not re-enable after the restart");
    if let Some(api) = api.as_mut() {
        wait_for(env.patient(Duration::from_secs(5)), || {
            cfg.api.socket.exists().then_some(())
        });
        grasp_to_holding(&env, &bus, api, "grasp after restart");
    }
    assert!(d2.alive());
}

#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-suite runs it, see docs/hil.md"]
fn hil_candump_log_decodes_to_reported_signals() {
    let Some(env) = env("hil_candump_log_decodes_to_reported_signals") else {
        return;
    };
    let (cfg_path, cfg) = env.config("");
    let (mut d, mut sim, bus) = pair(&env, &cfg_path, &cfg, &[]);
    let mut candump = spawn_candump(&env);
    let log = candump.stdout.clone();
    wait_for(env.patient(Duration::from_secs(3)), || {
        (std::fs::metadata(&log).map_or(0, |m| m.len()) > 0).then_some(())
    })
    .unwrap_or_else(|| panic!("candump wrote nothing\n{}", candump.tail()));
    let mut api = api_or_pending(&env, &cfg, "candump during a grasp vs status");
    if let Some(api) = api.as_mut() {
        grasp_to_holding(&env, &bus, api, "grasp");
        std::thread::sleep(Duration::from_millis(500));
    } else {
        std::thread::sleep(env.patient(Duration::from_secs(1)));
    }
    let status = api.as_mut().map(|a| a.status().expect("status"));
    let truth = sim.report();
    let ki_bus = bus.status().unwrap().3;
    assert!(candump
        .signal_and_wait(libc::SIGINT, Duration::from_secs(10))
        .is_some());
    let text = std::fs::read_to_string(&log).unwrap();
    let mut out = Vec::new();
    let sum = decode_log(text.as_bytes(), &mut out, &cfg.can).unwrap();
    let out = String::from_utf8(out).unwrap();
    let dd = sum.decode;
    note(env.test, &format!("{} lines: {dd:?}", sum.lines));
    assert!(sum.lines > 100 && sum.parse_errors == 0);
    assert_eq!(
        (
            dd.wrong_dlc,
            dd.checksum,
            dd.out_of_range,
            dd.repeated,
            dd.counter_jump,
            dd.lost
        ),
        (0, 0, 0, 0, 0, 0)
    );
    let field = |l: &str, k: &str| {
        l.split_whitespace()
            .find_map(|w| w.strip_prefix(k))
            .map(str::to_owned)
    };
    let last = |name: &str| {
        out.lines()
            .rev()
            .find(|l| l.contains(&format!(" {name} ")))
            .unwrap_or_else(|| panic!("no {name} in the decoded log"))
            .to_owned()
    };
    let ds = last("DaemonStatus");
    let ki_log: f64 = field(&ds, "Ki=").unwrap().parse().unwrap();
    assert!(
        (ki_log - ki_bus).abs() <= 0.011,
        "Ki {ki_log} vs bus {ki_bus}"
    );
    for (j, name) in ["MotorFeedback0", "MotorFeedback1"].iter().enumerate() {
        let x: f64 = field(&last(name), "Position=").unwrap().parse().unwrap();
        assert!(
            (x - truth.x[j]).abs() < 2e-5,
            "{name} position {x} vs sim {}",
            truth.x[j]
        );
    }
    if let Some(st) = status {
        let want = match st.state.as_str() {
            "holding" => "Holding",
            "idle" => "Idle",
            s => s,
        };
        assert_eq!(field(&ds, "State=").as_deref(), Some(want), "{ds}");
        assert!(
            (ki_log - st.k_i).abs() <= 0.02 + 1e-3 * st.k_i,
            "Ki {ki_log} vs status {}",
            st.k_i
        );
        // And the CLI's decoder says the same.
        let o = Command::new(env!("CARGO_BIN_EXE_proxgripctl"))
            .arg("decode")
            .arg(&log)
            .output()
            .expect("proxgripctl decode");
        assert!(o.status.success(), "proxgripctl decode exit {:?}", o.status);
        let cli = String::from_utf8_lossy(&o.stdout);
        let summary = |t: &str| {
            t.lines()
                .rev()
                .find(|l| l.starts_with("# summary"))
                .map(str::to_owned)
        };
        assert_eq!(summary(&cli), summary(&out));
    } else {
        assert_eq!(field(&ds, "State=").as_deref(), Some("Idle"), "{ds}");
    }
    assert!(d.alive());
}

#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-suite runs it, see docs/hil.md"]
fn hil_sim_exit_codes() {
    let Some(env) = env("hil_sim_exit_codes") else {
        return;
    };
    let sim = env!("CARGO_BIN_EXE_proxgrip-sim");
    let code = |args: &[&str]| {
        Command::new(sim)
            .args(args)
            .output()
            .expect("proxgrip-sim")
            .status
            .code()
    };
    assert_eq!(code(&["run", "--iface", "nosuchcan0"]), Some(3));
    assert_eq!(
        code(&["run", "--iface", &env.iface, "--flood-per-s", "1e9"]),
        Some(2)
    );
    assert_eq!(
        code(&["run", "--iface", &env.iface, "--stuck", "2"]),
        Some(2)
    );
    // --exit-after stops by itself with the report on stdout.
    let o = Command::new(sim)
        .args([
            "run",
            "--iface",
            &env.iface,
            "--exit-after",
            "0.5",
            "--feedback-divider",
            "2",
        ])
        .output()
        .expect("proxgrip-sim");
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&o.stdout).trim()).expect("report JSON");
    assert!(v["report"]["bus"]["tx_ok"].as_u64().unwrap() > 100, "{v}");
}

/// The last command of each finger in `cmds`.
fn last_per_finger(
    cmds: &[(
        u64,
        proxgrip::can::Finger,
        proxgrip::can::codec::MotorCommand,
    )],
) -> [Option<proxgrip::can::codec::MotorCommand>; 2] {
    let mut last = [None; 2];
    for (_, f, c) in cmds {
        last[f.index()] = Some(*c);
    }
    last
}

/// Issue 9: an e-stop while a `hold_open` fault is latched switches the
/// drives from HoldOpen to zero torque (before: answered ok, kept HoldOpen).
#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-suite runs it, see docs/hil.md"]
fn hil_estop_during_a_hold_open_fault_is_zero_torque() {
    let Some(env) = env("hil_estop_during_a_hold_open_fault_is_zero_torque") else {
        return;
    };
    let (cfg_path, cfg) = env.config("[safety]\nsafe_state = \"hold_open\"\n");
    let (mut d, mut sim, bus) = pair(&env, &cfg_path, &cfg, &[]);
    let Some(mut api) = api_or_pending(&env, &cfg, "e-stop during a hold_open fault") else {
        return;
    };
    grasp_to_holding(&env, &bus, &mut api, "grasp");
    let t_fault = monotonic_now_ns();
    sim.inject(
        &proxgrip::sim::node::SimFaults {
            sensor_silent: [true, false],
            ..Default::default()
        },
        None,
    );
    bus.wait_status(t_fault, env.patient(Duration::from_secs(3)), |_, f| f == 1)
        .unwrap_or_else(|| panic!("no sensor_timeout\n{}", d.tail()));
    wait_for(env.patient(Duration::from_secs(2)), || {
        bus.commands(t_fault)
            .iter()
            .any(|(_, _, c)| c.mode == proxgrip::can::codec::DriveMode::HoldOpen)
            .then_some(())
    })
    .expect("hold_open safe state on the bus");
    let t_estop = monotonic_now_ns();
    api.command(Cmd::EStop).expect("estop");
    let (t_seen, _, code, _) = bus
        .wait_status(t_estop, env.patient(Duration::from_secs(2)), |_, f| f == 9)
        .unwrap_or_else(|| panic!("the bus never reported estop\n{}", d.tail()));
    std::thread::sleep(env.patient(Duration::from_millis(100)));
    let after = bus.commands(t_seen);
    assert!(!after.is_empty());
    assert!(
        after.iter().all(|(_, _, c)| c.is_disabled_zero()),
        "commands after the e-stop: {:?}",
        &after[..after.len().min(6)]
    );
    let first_zero = bus
        .commands(t_estop)
        .iter()
        .find(|(_, _, c)| c.is_disabled_zero())
        .map(|(t, _, _)| *t)
        .unwrap();
    note(
        env.test,
        &format!(
            "estop (code {code}) → first zero-torque frame {:.2} ms after proxgripctl started",
            (first_zero - t_estop) as f64 * 1e-6
        ),
    );
    sim.clear();
    std::thread::sleep(env.patient(Duration::from_millis(200)));
    api.command(Cmd::Clear)
        .expect("clear after the sensor returned");
    assert!(d.alive());
}

/// Issue 9: SIGTERM (systemctl stop) ends with zero-torque commands on the
/// bus (before: the loop stopped and the drives kept the last force until
/// their watchdog tripped).
#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-suite runs it, see docs/hil.md"]
fn hil_sigterm_sends_zero_torque_before_exit() {
    let Some(env) = env("hil_sigterm_sends_zero_torque_before_exit") else {
        return;
    };
    let (cfg_path, cfg) = env.config("");
    let (mut d, _sim, bus) = pair(&env, &cfg_path, &cfg, &[]);
    if let Some(mut api) = api_or_pending(&env, &cfg, "grasp before SIGTERM") {
        grasp_to_holding(&env, &bus, &mut api, "grasp");
    }
    let t_term = monotonic_now_ns();
    let st = d.signal_and_wait(libc::SIGTERM, Duration::from_secs(10));
    assert!(st.is_some_and(|s| s.success()), "exit {st:?}\n{}", d.tail());
    std::thread::sleep(Duration::from_millis(50));
    let cmds = bus.commands(t_term);
    let last = last_per_finger(&cmds);
    for (j, c) in last.iter().enumerate() {
        let c = c.unwrap_or_else(|| panic!("no command of finger {j} after SIGTERM"));
        assert!(c.is_disabled_zero(), "finger {j}'s last command {c:?}");
    }
    let tail_zero = cmds
        .iter()
        .rev()
        .take_while(|(_, _, c)| c.is_disabled_zero())
        .count();
    assert!(
        tail_zero >= 6,
        "{tail_zero} zero-torque frames at the end (3 periods × 2 drives)"
    );
}

/// Issue 9: a daemon restarted (even by kill -9) after an e-stop starts
/// latched at zero torque until `clear` (before: it came up idle, holding).
#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-suite runs it, see docs/hil.md"]
fn hil_restart_after_estop_starts_latched() {
    let Some(env) = env("hil_restart_after_estop_starts_latched") else {
        return;
    };
    let (cfg_path, cfg) = env.config("");
    let (mut d, _sim, bus) = pair(&env, &cfg_path, &cfg, &[]);
    let Some(mut api) = api_or_pending(&env, &cfg, "restart after e-stop") else {
        return;
    };
    api.command(Cmd::EStop).expect("estop");
    let latch = cfg.latch_path();
    wait_for(env.patient(Duration::from_secs(2)), || {
        latch.exists().then_some(())
    })
    .unwrap_or_else(|| panic!("no latch file {}\n{}", latch.display(), d.tail()));
    assert!(d
        .signal_and_wait(libc::SIGKILL, Duration::from_secs(5))
        .is_some());
    let t1 = monotonic_now_ns();
    let mut d2 = start_daemon(&env, &cfg_path, "proxgripd-restarted");
    bus.wait_status(t1, env.patient(Duration::from_secs(5)), |_, f| f == 9)
        .unwrap_or_else(|| panic!("restarted daemon not latched in estop\n{}", d2.tail()));
    std::thread::sleep(env.patient(Duration::from_millis(200)));
    let cmds = bus.commands(t1);
    assert!(!cmds.is_empty() && cmds.iter().all(|(_, _, c)| c.is_disabled_zero()));
    wait_for(env.patient(Duration::from_secs(5)), || {
        cfg.api.socket.exists().then_some(())
    });
    assert!(
        api.command(Cmd::Grasp).is_err(),
        "grasp refused while latched"
    );
    api.command(Cmd::Clear).expect("clear");
    wait_idle(&env, &bus, monotonic_now_ns(), "after clear");
    assert!(!latch.exists(), "clear removes the latch file");
    assert!(d2.alive());
}

/// Issue 9: `proxgripctl estop` reaches the drives with 16 hostile clients
/// holding the main socket's slots (slow senders, half-open, flooders) and
/// squatters on the e-stop socket (before: refused `busy`).
#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-suite runs it, see docs/hil.md"]
fn hil_estop_gets_through_hostile_clients() {
    let Some(env) = env("hil_estop_gets_through_hostile_clients") else {
        return;
    };
    let (cfg_path, cfg) = env.config("");
    let (mut d, _sim, bus) = pair(&env, &cfg_path, &cfg, &[]);
    let Some(mut api) = api_or_pending(&env, &cfg, "e-stop with hostile clients") else {
        return;
    };
    let mut lat_ms = Vec::new();
    let mut dropped = 0;
    // Two rounds, each under a fresh hostile mix: before the e-stop
    // socket read a connection's line before expiring it, the second round
    // in the TCG guest fell back to the full main socket and failed `busy`.
    for round in 0..2 {
        // Holding, so the e-stop's zero-torque frame is a change on the bus.
        grasp_to_holding(&env, &bus, &mut api, "grasp");
        let h = hostile::Hostile::start(
            &cfg.api.socket,
            &cfg.api.estop_socket_path(),
            hostile::Mix::sixteen(),
        );
        std::thread::sleep(env.patient(Duration::from_millis(500)));
        let t0 = monotonic_now_ns();
        let o = Command::new(env!("CARGO_BIN_EXE_proxgripctl"))
            .arg("--socket")
            .arg(&cfg.api.socket)
            .arg("estop")
            .output()
            .expect("proxgripctl estop");
        let out = String::from_utf8_lossy(&o.stdout);
        assert!(
            o.status.success(),
            "round {round}: proxgripctl estop exit {:?}: {}{}",
            o.status.code(),
            out,
            String::from_utf8_lossy(&o.stderr).trim()
        );
        // The e-stop socket took it, not the (full) main socket.
        assert!(out.contains("estop.sock"), "round {round}: {out}");
        let first = wait_for(env.patient(Duration::from_secs(2)), || {
            bus.commands(t0)
                .iter()
                .find(|(_, _, c)| c.is_disabled_zero())
                .map(|(t, _, _)| *t)
        })
        .unwrap_or_else(|| panic!("round {round}: no zero-torque frame\n{}", d.tail()));
        lat_ms.push((first - t0) as f64 * 1e-6);
        bus.wait_status(t0, env.patient(Duration::from_secs(2)), |_, f| f == 9)
            .expect("estop on the bus");
        dropped += h
            .counts()
            .dropped
            .load(std::sync::atomic::Ordering::Relaxed);
        // The hostile clients (all of our uid) hold every main-socket slot
        // and the per-uid bound by design; the operator's clear comes after.
        h.stop();
        wait_for(env.patient(Duration::from_secs(10)), || {
            api.command(Cmd::Clear).ok()
        })
        .unwrap_or_else(|| panic!("round {round}: clear refused after the hostile clients left"));
        wait_idle(&env, &bus, monotonic_now_ns(), "after clear");
    }
    note(
        env.test,
        &format!(
            "proxgripctl estop (process start included) → first zero-torque frame: {lat_ms:.1?} ms; hostile connections dropped by the daemon: {dropped}"
        ),
    );
    assert!(d.alive());
}
