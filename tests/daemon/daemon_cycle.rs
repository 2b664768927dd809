//! The synchronous cycle (`[cycle] mode = "sync"`): the daemon sends a SYNC
//! each period, the simulated nodes sample on it, and the tick waits for
//! the cycle's four inputs or the deadline. Virtual time (in-memory bus and
//! the virtual ring link) keeps these deterministic; one short real-time
//! run checks the threads and the eventfd/ppoll wait end to end.

use crate::support::rig::{ready, GRASP};
use proxgrip::can::codec::{decode_sync, DaemonState};
use proxgrip::can::{ringbus, CanTransport, FaultConfig};
use proxgrip::config::Config;
use proxgrip::daemon::cycle::CycleMode;
use proxgrip::daemon::runtime::{test_task, Daemon, StartOptions};
use proxgrip::daemon::{FaultCode, Record};
use proxgrip::sim::inloop::DAEMON_NODE;
use proxgrip::sim::node::{SimFaults, SimGripper};
use proxgrip::sim::{realtime, run_grasp};
use std::time::Duration;

fn sync_cfg() -> Config {
    let mut cfg = Config::default();
    cfg.cycle.mode = CycleMode::Sync;
    cfg.cycle.sync_counter_overflow = 240;
    cfg.validate().unwrap();
    cfg
}

fn rel(a: f64, b: f64) -> f64 {
    ((a - b) / b).abs()
}

#[test]
fn sync_in_loop_grasp_equals_offline_simulation() {
    for d_pd in [0.0, 900.0] {
        let mut cfg = sync_cfg();
        cfg.control.deformation.d_pd = d_pd;
        let off = run_grasp(&cfg, None).unwrap();
        let mut l = ready(&cfg);
        l.command(GRASP).unwrap();
        let mut last = Record::default();
        for _ in 0..10_000 {
            last = l.step();
        }
        let p = l.gripper.plant();
        assert!(
            rel(last.c.k_i, off.k_i_final) < 0.02,
            "K_i {} vs {}",
            last.c.k_i,
            off.k_i_final
        );
        assert!(rel(p.contact_force(), off.force_n) < 0.02);
        assert!(rel(p.sinkage(), off.sinkage_m) < 0.02);
        assert_eq!(l.core.state(), DaemonState::Holding);
        let c = l.core.counters();
        assert_eq!(c.bad_frames + c.lost_frames, 0, "{c:?}");
        let k = l.cycle.counters();
        assert_eq!(k.incomplete, 0, "{k:?}");
        assert_eq!(k.complete, k.cycles);
        assert_eq!(l.gripper.syncs(), k.cycles, "the nodes saw every SYNC");
    }
}

#[test]
fn a_delayed_input_is_waited_for_and_the_tick_runs_when_it_is_in() {
    let cfg = sync_cfg();
    let mut l = ready(&cfg);
    // Everything the daemon receives now arrives 300 µs after it was sent.
    l.bus.set_faults(
        DAEMON_NODE,
        FaultConfig {
            delay_ns: 300_000,
            ..FaultConfig::default()
        },
    );
    let before = *l.cycle.counters();
    for _ in 0..20 {
        let t0 = l.now_ns();
        let rec = l.step();
        assert_eq!(
            rec.t_ns,
            l.now_ns() + 300_000,
            "ticked when the inputs were in"
        );
        assert!(rec.t_ns > t0);
    }
    let k = l.cycle.counters();
    assert_eq!(k.complete - before.complete, 20);
    assert_eq!(k.incomplete, before.incomplete);
    assert!(l.core.fault().is_none());
}

#[test]
fn a_missing_input_ticks_at_the_deadline_and_times_out_as_when_free_running() {
    let mut reactions = Vec::new();
    for mode in [CycleMode::Free, CycleMode::Sync] {
        let mut cfg = sync_cfg();
        cfg.cycle.mode = mode;
        let mut l = ready(&cfg);
        let t_silent = l.now_ns();
        l.gripper.set_faults(SimFaults {
            sensor_silent: [false, true],
            ..SimFaults::default()
        });
        let mut first = None;
        for _ in 0..50 {
            let rec = l.step();
            if mode == CycleMode::Sync {
                assert_eq!(rec.t_ns, l.now_ns() + 700_000, "ticked at the deadline");
            }
            if first.is_none() && l.core.fault().is_some() {
                first = Some((l.now_ns() - t_silent) / 1_000_000);
            }
        }
        let f = l.core.fault().expect("sensor timeout");
        assert_eq!((f.code, f.finger), (FaultCode::SensorTimeout, Some(1)));
        if mode == CycleMode::Sync {
            let k = l.cycle.counters();
            assert_eq!(k.missed[1], 50, "{k:?}");
            assert_eq!(k.missed[0] + k.missed[2] + k.missed[3], 0);
        }
        reactions.push(first.unwrap());
    }
    // Held up to can.sensor_timeout_ms (5 ms), then the documented fault.
    assert!(reactions[0] >= 5 && reactions[0] <= 7, "{reactions:?}");
    assert!(reactions[1].abs_diff(reactions[0]) <= 1, "{reactions:?}");
}

#[test]
fn rt_task_sends_a_counting_sync_and_waits_through_the_virtual_ring() {
    let cfg = sync_cfg();
    let (d, mut g, clock) = ringbus::virtual_link(64);
    let (mut task, mut ends) = test_task(&cfg, d);
    let mut sim = SimGripper::new(&cfg);
    let mut counters = Vec::new();
    for k in 0..200u64 {
        let now = 1_000_000_000 + k * 1_000_000;
        clock.set(now);
        assert!(task.begin(now).is_none());
        while let Ok(Some(f)) = g.try_recv() {
            if let Ok(c) = decode_sync(0x080, &f) {
                assert_eq!(f.timestamp_ns(), now);
                counters.push(c.unwrap());
            }
            sim.handle_frame(now, &f);
        }
        if let Some(at) = sim.take_sync() {
            for f in sim.tick(at).iter().flatten() {
                let _ = g.try_send(f);
            }
        }
        task.finish(k);
        assert_eq!(
            task.inputs_ns(),
            now,
            "inputs in at once: no waiting in virtual time"
        );
        ends.drain();
    }
    assert!(task.core().ready());
    assert_eq!(counters.len(), 200);
    assert_eq!(&counters[..3], &[1, 2, 3]);
    let k = task.cycle().counters();
    // The nodes answer every SYNC at once, so every cycle is complete.
    assert_eq!((k.cycles, k.complete, k.incomplete), (200, 200, 0));
    // A node that stops answering: the wait ends at the deadline.
    let now = 2_000_000_000;
    clock.set(now);
    task.begin(now);
    task.finish(200);
    assert_eq!(task.inputs_ns(), now + 700_000);
    assert_eq!(task.cycle().counters().incomplete, 1);
}

#[test]
fn real_time_sync_cycle_with_the_simulated_gripper_on_its_own_thread() {
    let mut cfg = sync_cfg();
    cfg.rt.require_realtime = false;
    cfg.can.sensor_timeout_ms = 50.0;
    cfg.can.feedback_timeout_ms = 50.0;
    cfg.can.command_watchdog_ms = 100.0;
    let (d, g) = ringbus::link(256);
    let sim = realtime::spawn(&cfg, g, 5).expect("sim gripper");
    let daemon = Daemon::start(&cfg, d, StartOptions::default()).expect("daemon");
    assert!(daemon.wait_ready(Duration::from_secs(5)), "never ready");
    std::thread::sleep(Duration::from_millis(500));
    let live = daemon.control().snapshot().expect("snapshot");
    let down = daemon.shutdown().unwrap();
    sim.handle.request_stop();
    let syncs = sim.gripper.lock().unwrap().syncs();
    let probe = sim.bus.lock().unwrap().probe;
    let _ = sim.handle.join();
    let c = live.cycle;
    assert_eq!(c.mode, CycleMode::Sync);
    assert!(c.cycles > 100, "{c:?}");
    assert!(syncs > 100, "the simulated nodes answered SYNC: {syncs}");
    // Lenient (shared, loaded hosts): most cycles complete. Timing figures
    // belong to scripts/bench-latency, not to this test.
    assert!(c.complete * 2 > c.cycles, "{c:?}");
    assert!(probe.sync_to_command.count() > 100);
    assert!(live.core.fault.is_none(), "{:?}", live.core.fault);
    assert!(down.loop_stats.ticks > 100);
}
