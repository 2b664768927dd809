//! HIL scenarios shared by [`crate::daemon`] (proxgripd as a process, driven
//! by `proxgripctl`) and [`crate::inproc`] (the daemon runtime in the test
//! process over the same SocketCAN transport): the real-bus counterparts of
//! `tests/daemon_core.rs`. The simulated gripper is always the separate
//! `proxgrip-sim run` process.

use super::support::*;
use proxgrip::can::codec::DaemonState;
use proxgrip::can::socket::monotonic_now_ns;
use proxgrip::config::Config;
use proxgrip::daemon::FaultCode;
use proxgrip::sim::control::SimReport;
use proxgrip::sim::node::SimFaults;
use std::path::Path;
use std::time::Duration;

/// What a fault injection must cause.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Expect {
    /// This fault code (and finger, if given), not before `min_ms` and at
    /// most `max_ms` after the injection.
    Fault {
        /// Code.
        code: FaultCode,
        /// Finger.
        finger: Option<u8>,
        /// Earliest detection [ms].
        min_ms: f64,
        /// Latest detection [ms].
        max_ms: f64,
    },
    /// No fault during the observation window: the daemon does not (or
    /// cannot) detect it, see docs/hil.md.
    NoFault,
}

/// One injected fault.
#[derive(Debug, Clone, Copy)]
pub struct Case {
    /// Name.
    pub name: &'static str,
    /// What the simulator injects.
    pub faults: SimFaults,
    /// The documented reaction (idle daemon).
    pub expect: Expect,
    /// The documented reaction during a holding grasp, where it differs.
    pub expect_grasp: Option<Expect>,
    /// How long to watch [ms].
    pub observe_ms: f64,
}

/// The fault table (docs/hil.md, "Fault injection").
pub fn cases(env: &Env, cfg: &Config) -> Vec<Case> {
    let b = env.bounds;
    let t = b.stream_timeout_ms;
    let status = cfg.can.status_period_ms;
    let period = cfg.control.period * 1e3;
    // A stream timeout: detected T after the last frame, reported with the
    // next heartbeat.
    let timeout = |code, finger| Expect::Fault {
        code,
        finger,
        min_ms: t - 2.0 * period,
        max_ms: t + status + 2.0 * period + b.slack_ms,
    };
    let flag = |code, finger| Expect::Fault {
        code,
        finger,
        min_ms: 0.0,
        max_ms: status + 2.0 * period + b.slack_ms,
    };
    let d = SimFaults::default;
    let observe = (3.0 * t).max(300.0);
    vec![
        Case {
            name: "sensor 1 silent",
            faults: SimFaults {
                sensor_silent: [false, true],
                ..d()
            },
            expect: timeout(FaultCode::SensorTimeout, Some(1)),
            observe_ms: observe,
            expect_grasp: None,
        },
        Case {
            name: "drive 0 silent",
            faults: SimFaults {
                feedback_silent: [true, false],
                ..d()
            },
            expect: timeout(FaultCode::FeedbackTimeout, Some(0)),
            observe_ms: observe,
            expect_grasp: None,
        },
        Case {
            name: "sensor 0 fault flag",
            faults: SimFaults {
                sensor_fault_flag: [true, false],
                ..d()
            },
            expect: flag(FaultCode::SensorFault, Some(0)),
            observe_ms: observe,
            expect_grasp: None,
        },
        Case {
            name: "drive 1 fault flag",
            faults: SimFaults {
                drive_fault: [false, true],
                ..d()
            },
            expect: flag(FaultCode::DriveFault, Some(1)),
            observe_ms: observe,
            expect_grasp: None,
        },
        Case {
            name: "every frame's CRC corrupted",
            faults: SimFaults {
                corrupt_rate: 1.0,
                ..d()
            },
            expect: flag(FaultCode::E2eErrors, None),
            observe_ms: observe,
            expect_grasp: None,
        },
        Case {
            name: "garbage frames 200/s",
            faults: SimFaults {
                garbage_per_s: 200.0,
                ..d()
            },
            // 5 bad frames within the 100 ms window: ~25 ms at 200/s.
            expect: Expect::Fault {
                code: FaultCode::E2eErrors,
                finger: None,
                min_ms: 0.0,
                max_ms: cfg.safety.e2e_window_ms + status + b.slack_ms,
            },
            observe_ms: observe,
            expect_grasp: None,
        },
        Case {
            name: "sensor loss bursts longer than the timeout",
            faults: SimFaults {
                sensor_drop_rate: 0.05,
                // The burst counts frames of both sensors: 2 per period.
                sensor_drop_burst: (3.0 * t / period) as u32,
                ..d()
            },
            // P(no burst within 200 frames) = 0.95^200 < 1e-4.
            expect: Expect::Fault {
                code: FaultCode::SensorTimeout,
                finger: None,
                min_ms: t - 2.0 * period,
                max_ms: 100.0 + t + status + b.slack_ms,
            },
            observe_ms: observe,
            expect_grasp: None,
        },
        Case {
            name: "sensor delay step above the timeout",
            faults: SimFaults {
                sensor_delay_ms: 1.5 * t,
                ..d()
            },
            expect: timeout(FaultCode::SensorTimeout, None),
            observe_ms: observe,
            expect_grasp: None,
        },
        Case {
            name: "random sensor loss 1 %",
            faults: SimFaults {
                sensor_drop_rate: 0.01,
                ..d()
            },
            expect: Expect::NoFault,
            observe_ms: observe.max(1000.0),
            expect_grasp: None,
        },
        Case {
            name: "sensor delay and jitter below the timeout",
            faults: SimFaults {
                sensor_delay_ms: 0.25 * t,
                sensor_jitter_ms: 0.1 * t,
                ..d()
            },
            expect: Expect::NoFault,
            observe_ms: observe.max(1000.0),
            expect_grasp: None,
        },
        Case {
            name: "sensor 0 stuck",
            faults: SimFaults {
                sensor_stuck: [true, false],
                ..d()
            },
            expect: Expect::NoFault,
            observe_ms: observe.max(1000.0),
            expect_grasp: None,
        },
        Case {
            name: "motor 1 not responding",
            faults: SimFaults {
                motor_unresponsive: [false, true],
                ..d()
            },
            expect: Expect::NoFault,
            observe_ms: observe.max(1000.0),
            // Not detected as such: the working finger pushes the object and
            // the limp one until the limp finger leaves its travel range.
            expect_grasp: Some(Expect::Fault {
                code: FaultCode::TravelLimit,
                finger: Some(1),
                min_ms: 0.0,
                max_ms: 3000.0 * env.bounds.patience,
            }),
        },
        Case {
            name: "bus flood ID 0x001",
            faults: SimFaults {
                flood_per_s: match env.at {
                    Where::Native => 10_000.0,
                    Where::Guest => 2_000.0,
                },
                ..d()
            },
            expect: Expect::NoFault,
            observe_ms: observe.max(1000.0),
            expect_grasp: None,
        },
    ]
}

/// Waits for a heartbeat after `after_ns` saying idle without fault.
pub fn wait_idle(env: &Env, bus: &Bus, after_ns: u64, what: &str) -> u64 {
    let (t, ..) = bus
        .wait_status(after_ns, env.patient(Duration::from_secs(5)), |s, f| {
            s == DaemonState::Idle && f == 0
        })
        .unwrap_or_else(|| {
            panic!(
                "{what}: no idle heartbeat without fault; last: {:?}",
                bus.status()
            )
        });
    t
}

/// proxgripd first (no socket backlog at its first tick), then the
/// simulator; waits for the idle heartbeat and (with the API) its socket.
/// `extra_ids` are monitored on the bus besides proxgrip's.
pub fn pair(env: &Env, cfg_path: &Path, cfg: &Config, extra_ids: &[u16]) -> (Proc, Sim, Bus) {
    let bus = Bus::start(env, cfg, extra_ids);
    let t0 = monotonic_now_ns();
    let mut d = start_daemon(env, cfg_path, "proxgripd");
    // Its heartbeat shows the loop runs (not ready yet: no gripper).
    bus.wait_status(t0, env.patient(Duration::from_secs(5)), |_, _| true)
        .unwrap_or_else(|| panic!("no heartbeat from proxgripd\n{}", d.tail()));
    let sim = Sim::start(env, cfg_path, &[]);
    wait_idle(env, &bus, t0, "startup");
    // The API socket appears with the API server.
    if CtlCli::new(&cfg.api.socket).available() {
        wait_for(env.patient(Duration::from_secs(5)), || {
            cfg.api.socket.exists().then_some(())
        })
        .unwrap_or_else(|| panic!("no API socket {}\n{}", cfg.api.socket.display(), d.tail()));
    }
    assert!(d.alive(), "proxgripd exited\n{}", d.tail());
    (d, sim, bus)
}

/// Starts a grasp and waits until the heartbeat says holding.
pub fn grasp_to_holding(env: &Env, bus: &Bus, api: &mut dyn Api, what: &str) -> u64 {
    let t0 = monotonic_now_ns();
    // The idle heartbeat goes out before the daemon is ready (all four
    // streams seen): a grasp refused "not ready" right after it is retried.
    let mut refused = String::new();
    wait_for(env.patient(Duration::from_secs(3)), || {
        match api.command(Cmd::Grasp) {
            Ok(()) => Some(()),
            Err(e) if e.contains("not ready") => {
                refused = e;
                std::thread::sleep(Duration::from_millis(20));
                None
            }
            Err(e) => panic!("{what}: grasp refused: {e}"),
        }
    })
    .unwrap_or_else(|| panic!("{what}: grasp refused: {refused}"));
    let (t, ..) = bus
        .wait_status(t0, env.patient(Duration::from_secs(8)), |s, f| {
            (s == DaemonState::Holding && f == 0) || s == DaemonState::Fault
        })
        .unwrap_or_else(|| panic!("{what}: never holding; last: {:?}", bus.status()));
    let (_, s, f, _) = bus.status().unwrap();
    if (s, f) != (DaemonState::Holding, 0) {
        // What the daemon counted (bad / lost frames) says which input broke.
        panic!(
            "{what}: grasp faulted (code {f}); status {:?}",
            api.status()
        );
    }
    t
}

/// Waits up to `timeout` until the simulated drives apply no torque;
/// the simulator's report then, or `None`.
pub fn wait_zero_torque(sim: &mut Sim, timeout: Duration) -> Option<SimReport> {
    wait_for(timeout, || {
        let r = sim.report();
        (r.applied == [0.0, 0.0]).then_some(r)
    })
}

/// Releases and waits for idle.
pub fn release_to_idle(env: &Env, bus: &Bus, api: &mut dyn Api, what: &str) {
    let t0 = monotonic_now_ns();
    api.command(Cmd::Release)
        .unwrap_or_else(|e| panic!("{what}: release refused: {e}"));
    wait_idle(env, bus, t0, what);
}

/// Injects one case into a running pair and checks the reaction on the
/// bus, at the drives (the simulator's ground truth) and, if the API is
/// there, in the daemon's status. With the API the case runs during a
/// holding grasp and ends with `clear` (retried until the cause is gone)
/// and idle again; without it the pair is left as it is (the caller
/// restarts it).
pub fn run_case(
    env: &Env,
    cfg: &Config,
    sim: &mut Sim,
    bus: &Bus,
    api: &mut dyn Api,
    daemon_alive: &mut dyn FnMut() -> bool,
    case: &Case,
) {
    let name = case.name;
    let with_api = api.available();
    if with_api {
        grasp_to_holding(env, bus, api, name);
    }
    let before = sim.report();
    let t_inj = sim.inject(&case.faults, None);
    let expect = match (with_api, case.expect_grasp) {
        (true, Some(e)) => e,
        _ => case.expect,
    };
    match expect {
        Expect::Fault {
            code,
            finger,
            min_ms,
            max_ms,
        } => {
            let got = bus.wait_status(
                t_inj,
                Duration::from_secs_f64((max_ms + 2000.0) * 1e-3),
                |s, _| s == DaemonState::Fault,
            );
            let (t_f, _, fc, _) = got
                .unwrap_or_else(|| panic!("{name}: no fault heartbeat; last {:?}", bus.status()));
            let after_ms = (t_f.saturating_sub(t_inj)) as f64 * 1e-6;
            note(
                env.test,
                &format!(
                    "{name}: fault code {fc} on the bus {after_ms:.1} ms after injection (bound {min_ms:.1}..{max_ms:.1} ms)"
                ),
            );
            assert_eq!(fc, code.code(), "{name}: fault code");
            assert!(
                after_ms >= min_ms && after_ms <= max_ms,
                "{name}: detected after {after_ms:.1} ms, bound {min_ms:.1}..{max_ms:.1} ms"
            );
            // Safe state: every command after the fault heartbeat is zero force.
            std::thread::sleep(
                Duration::from_millis(50).max(env.patient(Duration::from_millis(50))),
            );
            let cmds = bus.commands(t_f + 1);
            assert!(!cmds.is_empty(), "{name}: daemon stopped commanding");
            let unsafe_cmds: Vec<_> = cmds.iter().filter(|(_, _, c)| !is_safe(c)).collect();
            assert!(
                unsafe_cmds.is_empty(),
                "{name}: non-safe commands after the fault: {:?}",
                &unsafe_cmds[..unsafe_cmds.len().min(3)]
            );
            let r = sim.report();
            assert_eq!(r.applied, [0.0, 0.0], "{name}: drives still apply force");
            if with_api {
                let st = api.status().expect("status");
                assert_eq!(st.state, "fault", "{name}: status {st:?}");
                assert_eq!(
                    st.fault.as_deref(),
                    Some(code.name()),
                    "{name}: status {st:?}"
                );
            }
            let _ = finger; // the bus carries no finger; the API status has it (docs/hil.md)
        }
        Expect::NoFault => {
            std::thread::sleep(Duration::from_secs_f64(case.observe_ms * 1e-3));
            let (t, s, fc, _) = bus.status().expect("heartbeat");
            assert!(t > t_inj, "{name}: no heartbeat since injection");
            if fc != 0 {
                // Which input broke: the daemon's counters and the simulator's truth.
                let st = if with_api {
                    format!("{:?}", api.status())
                } else {
                    "no API".into()
                };
                panic!(
                    "{name}: unexpected fault code {fc} (state {s:?}); status {st}; sim {:?}",
                    sim.report()
                );
            }
            let r = sim.report();
            note(
                env.test,
                &format!(
                    "{name}: no fault in {:.0} ms (documented: not detected / tolerated); state {s:?}, \
                     sim applied {:?} N, flood {} garbage {} delayed {}",
                    case.observe_ms, r.applied, r.bus.flood, r.bus.garbage, r.bus.delayed
                ),
            );
            if case.faults.motor_unresponsive[1] {
                assert_eq!(
                    r.applied[1], 0.0,
                    "{name}: unresponsive drive applied force"
                );
            }
            if case.faults.flood_per_s > 0.0 {
                assert!(r.bus.flood > before.bus.flood, "{name}: no flood sent");
                let n = bus
                    .since(t_inj)
                    .iter()
                    .filter(|s| s.frame.raw_id() == u32::from(case.faults.flood_id))
                    .count();
                assert!(n > 0, "{name}: flood frames not seen on the bus");
                // The daemon kept its 1 kHz command stream through the flood.
                let cmds = bus.commands(t_inj).len() as f64;
                let expect = 2.0 * case.observe_ms / (cfg.control.period * 1e3);
                assert!(
                    cmds > 0.5 * expect / env.bounds.patience,
                    "{name}: {cmds} commands"
                );
            }
            if with_api {
                let st = api.status().expect("status");
                assert!(st.fault.is_none(), "{name}: status {st:?}");
            }
        }
    }
    assert!(daemon_alive(), "{name}: proxgripd died");
    sim.clear();
    if !with_api {
        return;
    }
    if let Expect::Fault { code, .. } = expect {
        if code == FaultCode::TravelLimit {
            // The limp finger drifts on at zero torque and the fault rightly
            // persists: an operator puts the fingers back first.
            sim.reset_plant();
        }
        // The cause is gone once fresh frames flow again (≥ one window).
        let t0 = monotonic_now_ns();
        let cleared = wait_for(env.patient(Duration::from_secs(3)), || {
            std::thread::sleep(Duration::from_millis(20));
            api.command(Cmd::Clear).ok()
        });
        assert!(
            cleared.is_some(),
            "{name}: clear refused for 3 s: {:?}",
            api.command(Cmd::Clear)
        );
        wait_idle(env, bus, t0, name);
    } else {
        release_to_idle(env, bus, api, name);
    }
}

/// The drive watchdog after the daemon vanished at `t_kill_ns`: both drives
/// trip between `watchdog` and `watchdog + slack` after their last command,
/// on the bus (first `WatchdogTripped` feedback) and in the drives' own
/// record; torque is zero.
pub fn check_watchdog(env: &Env, sim: &mut Sim, bus: &Bus, t_kill_ns: u64) {
    let w = env.bounds.watchdog_ms;
    let max = w + env.bounds.slack_ms;
    let r = wait_for(env.patient(Duration::from_secs(3)), || {
        let r = sim.report();
        r.last_trip
            .iter()
            .all(|t| t.is_some_and(|t| t.at_ns > t_kill_ns.saturating_sub(1_000_000_000)))
            .then_some(r)
    })
    .unwrap_or_else(|| panic!("drives never tripped: {:?}", sim.report()));
    assert_eq!(r.applied, [0.0, 0.0], "torque not zero after the trip");
    assert_eq!(r.tripped, [true, true]);
    let cmds = bus.commands(t_kill_ns.saturating_sub(500_000_000));
    let fb = bus.feedback(t_kill_ns.saturating_sub(500_000_000));
    for j in 0..2 {
        let trip = r.last_trip[j].unwrap();
        let sim_ms = (trip.at_ns - trip.last_command_ns.unwrap()) as f64 * 1e-6;
        let last_cmd = cmds
            .iter()
            .filter(|(_, f, _)| f.index() == j)
            .map(|(t, ..)| *t)
            .max()
            .expect("commands before the kill");
        let first_trip = fb
            .iter()
            .filter(|(t, f, m)| f.index() == j && *t > last_cmd && m.status.watchdog_tripped)
            .map(|(t, ..)| *t)
            .min()
            .expect("WatchdogTripped feedback on the bus");
        let bus_ms = (first_trip - last_cmd) as f64 * 1e-6;
        note(
            env.test,
            &format!(
                "drive {j}: tripped {sim_ms:.1} ms after its last command (drive clock), \
                 first WatchdogTripped feedback {bus_ms:.1} ms after the last command on the bus \
                 (bound {w:.0}..{max:.0} ms)"
            ),
        );
        assert!(
            sim_ms >= w && sim_ms <= max,
            "drive {j}: trip after {sim_ms} ms"
        );
        // From the bus, the lower bound gives the simulated drive its own
        // wake-up lateness: it stamps a command with its tick's time, which
        // under TCG can be before the frame's bus stamp (998.3 ms seen
        // against a drive clock of 1000.1 ms). The drive clock's bound above
        // is the one on the watchdog itself.
        let early = 1.0 + env.bounds.slack_ms.min(10.0);
        assert!(
            bus_ms >= w - early && bus_ms <= max + 2.0,
            "drive {j}: bus trip after {bus_ms} ms (lower bound {} ms)",
            w - early
        );
    }
}

/// End-to-end latencies [ms] from a `SensorSampleN` frame to the next
/// `MotorCommandN` frame of the same finger (each command paired with the
/// latest preceding sample), from bus timestamps.
pub fn latencies(frames: &[Seen], cfg: &Config) -> Vec<f64> {
    use proxgrip::can::{Codec, Finger, MessageKind};
    let codec = Codec::from_config(&cfg.can);
    let id = |k| u32::from(codec.id(k));
    let sensor = [
        id(MessageKind::SensorSample(Finger::Right)),
        id(MessageKind::SensorSample(Finger::Left)),
    ];
    let cmd = [
        id(MessageKind::MotorCommand(Finger::Right)),
        id(MessageKind::MotorCommand(Finger::Left)),
    ];
    // Order by timestamp: a reader may see frames sent on two CPUs slightly
    // out of timestamp order.
    let mut frames = frames.to_vec();
    frames.sort_by_key(|s| s.t_ns);
    let mut last = [None; 2];
    let mut out = Vec::new();
    for s in &frames {
        for j in 0..2 {
            if s.frame.raw_id() == sensor[j] {
                last[j] = Some(s.t_ns);
            } else if s.frame.raw_id() == cmd[j] {
                if let Some(t) = last[j] {
                    out.push((s.t_ns - t) as f64 * 1e-6);
                }
            }
        }
    }
    out
}

/// A grasp held for `hold` s against the offline run of the same
/// configuration (virtual time, `sim.duration = hold`): notes K_i, the true
/// contact force and sinkage with their differences after `what`, and
/// asserts K_i and the force within 5 % (the sinkage too with `sinkage`).
/// `st` is the daemon's status and `truth` the simulator's report at the end
/// of the hold. Returns the offline summary for further checks.
pub fn assert_matches_offline(
    env: &Env,
    cfg: &Config,
    hold: f64,
    what: &str,
    st: &Status,
    truth: &proxgrip::sim::control::SimReport,
    sinkage: bool,
) -> proxgrip::sim::Summary {
    let mut off_cfg = cfg.clone();
    off_cfg.sim.duration = hold;
    let off = proxgrip::sim::run_grasp(&off_cfg, None).expect("offline grasp");
    let pct = |a: f64, b: f64| 100.0 * (a / b - 1.0);
    note(
        env.test,
        &format!(
            "{what}: state {} fault {:?}; K_i {:.3} (offline {:.3}, {:+.2} %), force {:.4} N (offline {:.4}, {:+.2} %), \
             sinkage {:.3} mm (offline {:.3}, {:+.2} %)",
            st.state,
            st.fault,
            st.k_i,
            off.k_i_final,
            pct(st.k_i, off.k_i_final),
            truth.contact_force,
            off.force_n,
            pct(truth.contact_force, off.force_n),
            truth.sinkage * 1e3,
            off.sinkage_m * 1e3,
            pct(truth.sinkage, off.sinkage_m)
        ),
    );
    // The state and fault in every message: a grasp that faulted during the
    // hold shows why, not only that K_i is off.
    let why = format!("state {} fault {:?}", st.state, st.fault);
    assert!(
        rel(st.k_i, off.k_i_final) < 0.05,
        "{what}: K_i {} vs {} ({why})",
        st.k_i,
        off.k_i_final
    );
    assert!(
        rel(truth.contact_force, off.force_n) < 0.05,
        "{what}: force {} vs {} ({why})",
        truth.contact_force,
        off.force_n
    );
    if sinkage {
        assert!(
            rel(truth.sinkage, off.sinkage_m) < 0.05,
            "{what}: sinkage {} vs {} ({why})",
            truth.sinkage,
            off.sinkage_m
        );
    }
    off
}
