//! HIL on vcan0 with the daemon runtime *in the test process* (the same
//! `Daemon::start` over `SocketCanTransport` that `proxgripd` runs) against
//! the simulated gripper as a separate `proxgrip-sim run` process. Commands
//! go through the runtime's `ControlHandle` — the path the API server will
//! use — so the grasp, fault/clear and candump scenarios run today, before
//! the control API is merged into `proxgripd`. [`crate::daemon`] runs the same
//! scenarios with proxgripd as a process and `proxgripctl`.
//!
//! Run: `tests/hil/run-suite` (docs/hil.md). Plain `cargo test` lists every
//! test as ignored (needs vcan0); run without vcan0 anyway, a test fails.

use crate::scenarios::*;
use crate::support::*;
use proxgrip::can::candump::{decode_log, parse_line, LogEntry};
use proxgrip::can::socket::monotonic_now_ns;
use proxgrip::can::{Codec, MessageKind, SocketCanTransport};
use proxgrip::config::Config;
use proxgrip::daemon::core::state_name;
use proxgrip::daemon::runtime::{ControlHandle, Daemon, StartOptions, SubmitError};
use proxgrip::daemon::Command as DCommand;
use proxgrip::sim::run_grasp;
use std::time::{Duration, Instant};

/// The daemon runtime in this process, as an [`Api`].
struct InProc {
    daemon: Option<Daemon>,
}

impl InProc {
    /// The daemon on `env`'s bus with `cfg`, its memory locked as
    /// proxgripd's is in production, in the guest too (where the scenario
    /// configuration leaves it unlocked for the proxgripd processes, whose
    /// every start would pay for it). Unlocked, the loop page-faults each
    /// code path in the first time it runs, the first grasp's over 9p in
    /// the guest, and stalls past the stream timeout. The test process pays
    /// for the lock once: later starts find its pages resident.
    fn start(env: &Env, cfg: &Config) -> InProc {
        let mut cfg = cfg.clone();
        cfg.rt.lock_memory = true;
        let codec = Codec::from_config(&cfg.can);
        let ids: Vec<u16> = MessageKind::ALL.iter().map(|k| codec.id(*k)).collect();
        let t = SocketCanTransport::open(&env.iface, &ids).expect("daemon socket");
        let d = Daemon::start(&cfg, t, StartOptions::default()).expect("daemon start");
        InProc { daemon: Some(d) }
    }

    fn d(&self) -> &Daemon {
        self.daemon.as_ref().expect("daemon running")
    }

    fn stop(&mut self) {
        if let Some(d) = self.daemon.take() {
            let _ = d.shutdown();
        }
    }
}

impl Drop for InProc {
    fn drop(&mut self) {
        self.stop();
    }
}

impl Api for InProc {
    fn available(&self) -> bool {
        true
    }

    fn status(&mut self) -> Result<Status, String> {
        let s = self.d().control().snapshot().ok_or("no snapshot yet")?.core;
        Ok(Status {
            state: state_name(s.state).into(),
            fault: s.fault.map(|f| f.code.name().into()),
            k_i: s.grasp.map_or(s.record.c.k_i, |g| g.k_i),
            force: s.grasp.map(|g| g.force),
            sinkage: s.grasp.map(|g| g.sinkage),
            rx_frames: Some(s.counters.rx_frames),
            bad_frames: Some(s.counters.bad_frames),
            lost_frames: Some(s.counters.lost_frames),
            counters: format!("{:?}", s.counters),
        })
    }

    fn command(&mut self, c: Cmd) -> Result<(), String> {
        let cmd = match c {
            Cmd::Grasp => DCommand::Grasp {
                f_d: None,
                d_pd: None,
            },
            Cmd::Release => DCommand::Release,
            Cmd::Clear => DCommand::ClearFault,
            Cmd::EStop => DCommand::EStop,
        };
        self.d()
            .control()
            .submit(cmd, Duration::from_secs(2))
            .map_err(|e: SubmitError| e.to_string())
    }
}

/// Whether the daemon's loop still runs: its tick count moves on. The
/// count is published every ~100 ms; this waits up to a second, times the
/// environment's patience, for the next one. A loop whose thread ended or
/// hangs never publishes again.
fn loop_alive(env: &Env, control: &ControlHandle) -> bool {
    let ticks = control.loop_stats().ticks;
    wait_for(env.patient(Duration::from_secs(1)), || {
        (control.loop_stats().ticks > ticks).then_some(())
    })
    .is_some()
}

/// Daemon first (its socket has no backlog), then the simulator; idle.
fn pair(env: &Env, cfg_path: &std::path::Path, cfg: &Config) -> (InProc, Sim, Bus) {
    let bus = Bus::start(env, cfg, &[0x001]);
    let t0 = monotonic_now_ns();
    let api = InProc::start(env, cfg);
    let sim = Sim::start(env, cfg_path, &[]);
    wait_idle(env, &bus, t0, "startup");
    (api, sim, bus)
}

/// A grasp over the real bus equals the offline simulation within 5 %; a
/// candump log of it decodes to the signals the daemon reported; end-to-end
/// latency and frame loss of a clean run.
#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-suite runs it, see docs/hil.md"]
fn hil_inproc_grasp_candump_latency_clean_run() {
    let Some(env) = env("hil_inproc_grasp_candump_latency_clean_run") else {
        return;
    };
    let (cfg_path, cfg) = env.config("");
    let (mut api, mut sim, bus) = pair(&env, &cfg_path, &cfg);
    let mut candump = spawn_candump(&env);
    let log = candump.stdout.clone();
    assert!(
        wait_for(env.patient(Duration::from_secs(3)), || {
            (std::fs::metadata(&log).map_or(0, |m| m.len()) > 0).then_some(())
        })
        .is_some(),
        "candump wrote nothing\n{}",
        candump.tail()
    );
    let before = api.status().unwrap();
    let hold = 5.0;
    let t0 = Instant::now();
    grasp_to_holding(&env, &bus, &mut api, "grasp");
    std::thread::sleep(Duration::from_secs_f64(hold).saturating_sub(t0.elapsed()));
    let st = api.status().unwrap();
    let truth = sim.report();
    let what = format!(
        "grasp after {hold} s (daemon estimates force {:?} N, sinkage {:?} m)",
        st.force, st.sinkage
    );
    assert_matches_offline(&env, &cfg, hold, &what, &st, &truth, true);
    assert_eq!(st.state, "holding");

    // Keep holding: the clean run.
    let clean_s: f64 = std::env::var("PROXGRIP_HIL_CLEAN_S")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20.0);
    let t_clean = Instant::now();
    std::thread::sleep(Duration::from_secs_f64(clean_s));
    let end = api.status().unwrap();
    let truth = sim.report();
    let kind_ki = bus.status().unwrap().3;
    let st_candump = candump.signal_and_wait(libc::SIGINT, Duration::from_secs(10));
    assert!(st_candump.is_some(), "candump did not stop");
    let minutes = (t_clean.elapsed().as_secs_f64() + hold) / 60.0;
    let lost = end.lost_frames.unwrap() - before.lost_frames.unwrap();
    let bad = end.bad_frames.unwrap() - before.bad_frames.unwrap();
    let rx = end.rx_frames.unwrap() - before.rx_frames.unwrap();
    note(
        env.test,
        &format!(
            "clean run {:.1} s: daemon received {rx} frames, lost {lost}, rejected {bad} \
             ({:.1} lost/min, {:.1} rejected/min)",
            minutes * 60.0,
            lost as f64 / minutes,
            bad as f64 / minutes
        ),
    );
    assert_eq!(
        end.state, "holding",
        "fault {:?} during the clean run; lost {lost}, rejected {bad}",
        end.fault
    );
    // The log decodes back into what the daemon reported (decoded first, so
    // a daemon-side rejection is reported with what the bus carried).
    let text = std::fs::read_to_string(&log).unwrap();
    let mut out = Vec::new();
    let sum = decode_log(text.as_bytes(), &mut out, &cfg.can).unwrap();
    let out = String::from_utf8(out).unwrap();
    let d = sum.decode;
    note(
        env.test,
        &format!("candump log: {} lines; {:?}", sum.lines, d),
    );
    assert_eq!(
        (lost, bad),
        (0, 0),
        "frames lost/rejected in a clean run; the daemon's counters: {:?}; the bus (candump) decoded: {d:?}",
        api.d().control().snapshot().map(|s| (s.core.counters.decode, s.core.counters.stale_samples, s.core.counters.clock_resyncs))
    );
    assert!(sum.lines > 1000 && sum.parse_errors == 0);
    assert_eq!(
        (d.wrong_dlc, d.checksum, d.out_of_range),
        (0, 0, 0),
        "clean log has decode errors"
    );
    // Counter gaps in candump's log are frames candump missed unless the
    // daemon missed them too (asserted 0 above). Under TCG candump, at normal
    // priority beside the FIFO loop and simulator on 2 vCPUs, misses frames;
    // natively it keeps up.
    if matches!(env.at, Where::Native) {
        assert_eq!(
            (d.repeated, d.counter_jump, d.lost),
            (0, 0, 0),
            "candump saw counter gaps"
        );
    } else if d.repeated + d.counter_jump + d.lost > 0 {
        note(
            env.test,
            &format!(
                "guest: candump missed frames (repeated {}, jumps {}, lost {}); the daemon lost none",
                d.repeated, d.counter_jump, d.lost
            ),
        );
    }
    let last_status = out
        .lines()
        .rev()
        .find(|l| l.contains(" DaemonStatus "))
        .expect("DaemonStatus in the log");
    let field = |l: &str, k: &str| {
        l.split_whitespace()
            .find_map(|w| w.strip_prefix(k))
            .map(str::to_owned)
    };
    let ki_log: f64 = field(last_status, "Ki=").unwrap().parse().unwrap();
    assert_eq!(field(last_status, "State=").as_deref(), Some("Holding"));
    assert!(
        (ki_log - end.k_i).abs() <= 0.02 + 1e-3 * end.k_i,
        "Ki {ki_log} vs {}",
        end.k_i
    );
    assert!((ki_log - kind_ki).abs() <= 0.011);
    let last_fb = out
        .lines()
        .rev()
        .find(|l| l.contains(" MotorFeedback0 "))
        .unwrap();
    let x0: f64 = field(last_fb, "Position=").unwrap().parse().unwrap();
    assert!(
        (x0 - truth.x[0]).abs() < 2e-5,
        "position {x0} vs {}",
        truth.x[0]
    );

    // End-to-end latency sensor frame → command, from candump's timestamps.
    let frames: Vec<Seen> = text
        .lines()
        .filter_map(|l| parse_line(l).ok())
        .filter_map(|r| match r.entry {
            LogEntry::Data(f) => Some(Seen {
                t_ns: r.timestamp_us * 1000,
                frame: f,
                msg: None,
            }),
            _ => None,
        })
        .collect();
    let mut lat = latencies(&frames, &cfg);
    let (p50, p99, max) = (
        quantile(&mut lat, 0.5),
        quantile(&mut lat, 0.99),
        quantile(&mut lat, 1.0),
    );
    note(
        env.test,
        &format!(
            "latency sensor frame -> motor command ({:?}, {} pairs): p50 {p50:.3} ms, p99 {p99:.3} ms, max {max:.3} ms",
            env.at,
            lat.len()
        ),
    );
    let period_ms = cfg.control.period * 1e3;
    assert!(p50 <= period_ms + env.bounds.slack_ms, "p50 {p50}");
    // Kept for scripts/hil-latency (target/tmp is on the host's filesystem).
    let keep = concat!(env!("CARGO_TARGET_TMPDIR"), "/hil-grasp-candump.log");
    if std::fs::copy(&log, keep).is_ok() {
        note(env.test, &format!("log kept: {keep}"));
    }
    api.stop();
    drop(sim);
}

/// Every injected fault: documented reaction within its bound, safe state at
/// the drives, the daemon stays up, `clear` works and the next grasp
/// succeeds.
#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-suite runs it, see docs/hil.md"]
fn hil_inproc_faults() {
    let Some(env) = env("hil_inproc_faults") else {
        return;
    };
    let (cfg_path, cfg) = env.config("");
    let (mut api, mut sim, bus) = pair(&env, &cfg_path, &cfg);
    let t0 = Instant::now();
    let control = api.d().control();
    for case in cases(&env, &cfg) {
        let mut alive = || loop_alive(&env, &control);
        run_case(&env, &cfg, &mut sim, &bus, &mut api, &mut alive, &case);
        bus.clear();
    }
    grasp_to_holding(&env, &bus, &mut api, "final grasp after all faults");
    note(
        env.test,
        &format!("all cases in {:.1} s", t0.elapsed().as_secs_f64()),
    );
    let r = sim.stop();
    note(
        env.test,
        &format!("sim: {} commands, {} rejected", r.commands, r.rejected),
    );
}

/// `[cycle] mode = "sync"` over vcan0: the in-process daemon sends SYNC,
/// `proxgrip-sim run` (a separate process, SYNC COB-ID in its filter)
/// samples on it and answers; a grasp still equals the offline simulation
/// within 5 %, and the cycle counters show the answers arriving in cycle.
#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-suite runs it, see docs/hil.md"]
fn hil_inproc_sync_cycle_grasp() {
    let Some(env) = env("hil_inproc_sync_cycle_grasp") else {
        return;
    };
    let (cfg_path, cfg) = env.config("[cycle]\nmode = \"sync\"\nsync_counter_overflow = 240\n");
    let (mut api, mut sim, bus) = pair(&env, &cfg_path, &cfg);
    let hold = 5.0;
    let t0 = Instant::now();
    grasp_to_holding(&env, &bus, &mut api, "sync grasp");
    std::thread::sleep(Duration::from_secs_f64(hold).saturating_sub(t0.elapsed()));
    let st = api.status().unwrap();
    let truth = sim.report();
    let c = api.d().control().snapshot().expect("snapshot").cycle;
    let mut off_cfg = cfg.clone();
    off_cfg.sim.duration = hold;
    let off = run_grasp(&off_cfg, None).unwrap();
    note(
        env.test,
        &format!(
            "sync grasp after {hold} s: K_i {:.3} (offline {:.3}); cycles {} complete {} at the deadline {} \
             missed {:?}; SYNC -> inputs in p50 {:.1} µs p99 {:.1} µs",
            st.k_i,
            off.k_i_final,
            c.cycles,
            c.complete,
            c.incomplete,
            c.missed,
            c.inputs_after_sync_ns[0] as f64 / 1e3,
            c.inputs_after_sync_ns[1] as f64 / 1e3
        ),
    );
    assert_eq!(c.mode, proxgrip::daemon::cycle::CycleMode::Sync);
    assert!(c.cycles > 1000 && c.complete > 0, "{c:?}");
    assert!(st.fault.is_none(), "{:?}", st.fault);
    if !matches!(env.at, Where::Native) {
        // Under TCG the simulator's answer (debug build, emulated) often takes
        // longer than the 0.7 ms window, so the loop runs a period or more
        // behind; the comparison with the offline run is for native vcan.
        note(
            env.test,
            "guest: equivalence with the offline run not asserted",
        );
        return;
    }
    assert_eq!(st.state, "holding");
    assert!(
        rel(st.k_i, off.k_i_final) < 0.05,
        "K_i {} vs {}",
        st.k_i,
        off.k_i_final
    );
    assert!(rel(truth.contact_force, off.force_n) < 0.05, "force");
    assert!(rel(truth.sinkage, off.sinkage_m) < 0.05, "sinkage");
}
