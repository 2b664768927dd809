//! The whole runtime (RT loop, housekeeping, control handle) against the
//! in-process simulated gripper: the e-stop line, the persisted e-stop latch
//! across a restart, and the e-stop beside a busy command queue. Bounded
//! waits only; no timing assertions.

use proxgrip::can::ringbus;
use proxgrip::config::Config;
use proxgrip::daemon::runtime::{Daemon, StartOptions};
use proxgrip::daemon::{Command, FaultCode};
use proxgrip::sim::realtime;
use std::path::Path;
use std::time::{Duration, Instant};

use crate::support::rig::GRASP;

fn cfg() -> Config {
    let mut c = Config::default();
    c.rt.require_realtime = false;
    c.rt.lock_memory = false;
    // A loaded 2-core test machine: lenient stream timeouts.
    c.can.sensor_timeout_ms = 50.0;
    c.can.feedback_timeout_ms = 50.0;
    c.can.command_watchdog_ms = 100.0;
    c.safety.drive_enable_timeout_ms = 500.0;
    c
}

fn start(cfg: &Config, latch: &Path) -> (Daemon, realtime::GripperThread) {
    let (d, g) = ringbus::link(256);
    let sim = realtime::spawn(cfg, g, 5).expect("sim gripper");
    let opts = StartOptions {
        latch_file: Some(latch.to_path_buf()),
        ..StartOptions::default()
    };
    let daemon = Daemon::start(cfg, d, opts).expect("daemon");
    assert!(daemon.wait_ready(Duration::from_secs(5)), "not ready");
    (daemon, sim)
}

fn stop(daemon: Daemon, sim: realtime::GripperThread) {
    daemon.shutdown().expect("shutdown");
    sim.handle.request_stop();
    let _ = sim.handle.join();
}

fn wait(what: &str, secs: u64, mut f: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !f() {
        assert!(
            t0.elapsed() < Duration::from_secs(secs),
            "timed out: {what}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn estop_latched(d: &Daemon) -> bool {
    d.control()
        .snapshot()
        .is_some_and(|s| s.core.causes.contains(FaultCode::EStop))
}

/// Failed before the latch was persisted: a daemon restarted after an
/// e-stop came up unlatched, holding the fingers.
#[test]
fn an_estop_survives_a_restart_until_clear() {
    let dir = tempfile::tempdir().unwrap();
    let latch = dir.path().join("estop.latch");
    let cfg = cfg();
    let (daemon, sim) = start(&cfg, &latch);
    assert!(!latch.exists());
    daemon
        .control()
        .estop(Duration::from_secs(2))
        .expect("e-stop confirmed by the loop");
    wait("e-stop in the snapshot", 2, || estop_latched(&daemon));
    wait("latch file written", 2, || latch.exists());
    stop(daemon, sim);

    let (daemon, sim) = start(&cfg, &latch);
    // Latched before the first tick: the first snapshot already says so.
    wait("first snapshot", 2, || {
        daemon.control().snapshot().is_some()
    });
    assert!(estop_latched(&daemon), "restarted daemon starts latched");
    let grasp = GRASP;
    assert!(daemon
        .control()
        .submit(grasp, Duration::from_secs(1))
        .is_err());
    daemon
        .control()
        .submit(Command::ClearFault, Duration::from_secs(1))
        .expect("clear");
    wait("latch file removed", 2, || !latch.exists());
    stop(daemon, sim);

    let (daemon, sim) = start(&cfg, &latch);
    wait("first snapshot", 2, || {
        daemon.control().snapshot().is_some()
    });
    assert!(!estop_latched(&daemon), "a cleared e-stop stays cleared");
    stop(daemon, sim);
}

/// The e-stop does not wait for the command path: four threads keep it busy
/// (one request in flight at a time, behind its mutex) while it is posted.
#[test]
fn estop_gets_through_a_busy_command_path() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = cfg();
    let (daemon, sim) = start(&cfg, &dir.path().join("estop.latch"));
    let ctl = daemon.control();
    let stop_flag = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let busy: Vec<_> = (0..4)
        .map(|_| {
            let (ctl, stop_flag) = (ctl.clone(), stop_flag.clone());
            std::thread::spawn(move || {
                while !stop_flag.load(std::sync::atomic::Ordering::Relaxed) {
                    let _ = ctl.submit(
                        Command::SetGains {
                            f_d: None,
                            d_pd: Some(900.0),
                        },
                        Duration::from_millis(200),
                    );
                }
            })
        })
        .collect();
    std::thread::sleep(Duration::from_millis(50));
    ctl.estop(Duration::from_secs(2)).expect("e-stop confirmed");
    wait("e-stop in the snapshot", 2, || estop_latched(&daemon));
    stop_flag.store(true, std::sync::atomic::Ordering::Relaxed);
    for t in busy {
        t.join().unwrap();
    }
    stop(daemon, sim);
}

/// Review finding: the client was told `ok` before anything was persisted
/// (housekeeping wrote the file up to a few ms later, or never if the loop
/// hung). Now the file exists when `estop()` returns.
#[test]
fn the_latch_file_exists_when_the_estop_is_acknowledged() {
    let dir = tempfile::tempdir().unwrap();
    let latch = dir.path().join("estop.latch");
    let (daemon, sim) = start(&cfg(), &latch);
    daemon
        .control()
        .estop(Duration::from_secs(2))
        .expect("e-stop");
    assert!(latch.exists(), "persisted before the answer");
    stop(daemon, sim);
    assert!(latch.exists(), "still latched after the stop");
}

/// Review finding: an e-stop (here SIGUSR1's flag) taken during the orderly
/// stop published no record, and housekeeping stopped with the loop, so the
/// restart forgot it.
#[test]
fn an_estop_during_the_orderly_stop_is_persisted() {
    let dir = tempfile::tempdir().unwrap();
    let latch = dir.path().join("estop.latch");
    let (daemon, sim) = start(&cfg(), &latch);
    daemon.request_stop();
    daemon
        .control()
        .estop_line()
        .signal_flag()
        .store(true, std::sync::atomic::Ordering::Release);
    stop(daemon, sim);
    assert!(
        latch.exists(),
        "the e-stop taken while stopping was persisted"
    );
}

/// A configuration built in code that skipped validation is refused before
/// anything starts (a CiA 402 protocol without its `[drive.cia402]`
/// section would otherwise reach `DriveSet::from_config`'s invariant).
#[test]
fn an_unvalidated_config_is_refused_at_start() {
    // The shipped CiA 402 file (a transmission, so the violation hit is the
    // missing section itself), its `[drive.cia402]` taken out in code.
    let mut c = Config::from_file(Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/sim-cia402.toml"
    )))
    .expect("config/sim-cia402.toml");
    assert!(c.drive.transmission.is_some());
    c.drive.cia402 = None;
    let (d, _g) = ringbus::link(16);
    match Daemon::start(&c, d, StartOptions::default()) {
        Err(proxgrip::daemon::runtime::RuntimeError::Config(e)) => {
            assert!(
                e.to_string().contains("drive.cia402"),
                "names the section: {e}"
            )
        }
        Err(e) => panic!("refused for another reason: {e}"),
        Ok(_) => panic!("an invalid configuration started the daemon"),
    }
}

/// Issue 21 item 5, library side: the e-stop takes effect whatever the
/// disk does, and its answer, the counter and the latch status say that it
/// was not persisted; SIGUSR1's e-stop (housekeeping writes the file) too.
#[test]
fn an_estop_that_cannot_be_persisted_says_so() {
    use proxgrip::daemon::api::Persistence;
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");
    let latch = state.join("estop.latch");
    let cfg = cfg();
    // A missing directory is created at start.
    let (daemon, sim) = start(&cfg, &latch);
    assert!(state.is_dir());
    std::fs::remove_dir(&state).unwrap();
    let ctl = daemon.control();
    match ctl
        .estop(Duration::from_secs(2))
        .expect("taken by the loop")
    {
        Persistence::Failed(e) => assert!(e.contains(latch.to_str().unwrap()), "{e}"),
        p => panic!("{p:?}"),
    }
    wait("e-stop in the snapshot", 2, || estop_latched(&daemon));
    let l = ctl.latch_status().expect("a latch file");
    assert!(!l.present && l.write_failures >= 1, "{l:?}");
    daemon
        .control()
        .submit(Command::ClearFault, Duration::from_secs(1))
        .expect("clear");
    wait("cleared", 2, || !estop_latched(&daemon));
    let before = ctl.latch_status().unwrap().write_failures;
    ctl.estop_line()
        .signal_flag()
        .store(true, std::sync::atomic::Ordering::Release);
    wait("SIGUSR1's failed write counted", 3, || {
        estop_latched(&daemon) && ctl.latch_status().unwrap().write_failures > before
    });
    stop(daemon, sim);
}

/// Issue 21 item 5: a latch file whose parent is a regular file (fails for
/// root as well) is refused at start, naming the file and the option.
#[test]
fn a_latch_file_that_cannot_be_created_refuses_the_start() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a-file");
    std::fs::write(&file, "").unwrap();
    let latch = file.join("estop.latch");
    let (d, _g) = ringbus::link(16);
    let opts = StartOptions {
        latch_file: Some(latch.clone()),
        ..StartOptions::default()
    };
    match Daemon::start(&cfg(), d, opts) {
        Err(e @ proxgrip::daemon::runtime::RuntimeError::Latch(_)) => {
            let msg = e.to_string();
            assert!(
                msg.contains(latch.to_str().unwrap()) && msg.contains("require_latch_file"),
                "{msg}"
            );
        }
        Err(e) => panic!("refused for another reason: {e}"),
        Ok(_) => panic!("started with a latch file it cannot create"),
    }
    // With the option: started, and the e-stop answers that it is not persisted.
    let mut c = cfg();
    c.safety.require_latch_file = false;
    let (daemon, sim) = start(&c, &latch);
    let p = daemon.control().estop(Duration::from_secs(2)).unwrap();
    assert!(
        matches!(p, proxgrip::daemon::api::Persistence::Failed(_)),
        "{p:?}"
    );
    stop(daemon, sim);
}
