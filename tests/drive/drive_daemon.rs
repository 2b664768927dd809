//! The daemon core with CiA 402 drive backends against the simulated
//! gripper whose finger drives are simulated CiA 402 nodes
//! (`drive::cia402::sim`) coupled to the plant, through the in-memory bus
//! in deterministic virtual time: start-up by SDO, SYNC from the cycle, CST
//! torque by PDO, the grasp outcome against the proxgrip protocol, and the
//! documented reactions (not ready, e-stop, drive fault with its code,
//! clear, lost feedback).

use crate::support::rig::{Rig, GRASP};
use proxgrip::can::codec::DaemonState;
use proxgrip::config::Config;
use proxgrip::daemon::{Command, CommandError, FaultCode, Record};
use proxgrip::drive::cia402::power::PowerState;
use proxgrip::drive::{DriveEvent, DriveState, FaultCause, NotReady};
use proxgrip::sim::cia402::INJECTED_FAULT_CODE;
use proxgrip::sim::inloop::InLoop;
use proxgrip::sim::node::SimFaults;

use crate::support::drives as drives_cfg;
use drives_cfg::cia_cfg;

/// Steps until the core is ready and both drives are enabled (holding).
fn ready(cfg: &Config) -> (InLoop, u64) {
    let (mut l, n) = drives_cfg::until_enabled(cfg, 2000);
    l.run(20);
    (l, n)
}

/// Injects `faults` and steps until the core latches a fault, at most `max`
/// periods.
fn latch(l: &mut InLoop, faults: SimFaults, max: u64) {
    l.gripper.set_faults(faults);
    l.until(max, |l, _| l.core.state() == DaemonState::Fault)
        .unwrap_or_else(|| panic!("no fault within {max} periods: {:?}", l.core.snapshot()));
}

fn grasp_outcome(cfg: &Config, secs: f64) -> (f64, f64, InLoop) {
    let (mut l, _) = if cfg.drive.cia402.is_some() {
        ready(cfg)
    } else {
        let mut l = InLoop::new(cfg);
        assert!(l.until(100, |l, _| l.core.ready()).is_some());
        l.run(20);
        (l, 0)
    };
    l.command(GRASP).unwrap();
    let mut last = Record::default();
    for _ in 0..(secs * 1000.0) as u64 {
        last = l.step();
    }
    let force = l.gripper.plant().contact_force();
    (last.c.k_i, force, l)
}

fn rel(a: f64, b: f64) -> f64 {
    ((a - b) / b).abs()
}

fn events(l: &mut InLoop) -> Vec<(usize, DriveEvent)> {
    std::iter::from_fn(|| l.core.pop_drive_event()).collect()
}

#[test]
fn cia402_drives_start_up_by_sdo_and_enable_on_the_cycles_sync() {
    let cfg = cia_cfg();
    let (mut l, n) = ready(&cfg);
    // NMT + ~25 SDO steps, then three power-state transitions.
    assert!(n < 200, "took {n} cycles");
    let c = l.gripper.cia402().unwrap();
    for d in &c.drives {
        assert_eq!(d.power_state(), PowerState::OperationEnabled);
        assert_eq!(d.get(0x6060, 0), 10, "CST");
        assert_eq!(d.get(0x1400, 5), 20, "the drive's own RPDO timeout");
        assert!(d.syncs > 10, "SYNCs from the cycle");
    }
    let ev = events(&mut l);
    for j in 0..2 {
        assert!(
            ev.iter().any(|(f, e)| *f == j
                && matches!(
                    e,
                    DriveEvent::Cia402(proxgrip::drive::cia402::Cia402Event::Operational(_))
                )),
            "finger {j} reported operational: {ev:?}"
        );
    }
    // Each step once, with the value written: the RPDO timeout 0x1400:05.
    use proxgrip::drive::cia402::startup::{StartupEvent, Step};
    let timer: Vec<_> = ev
        .iter()
        .filter_map(|(j, e)| match e {
            DriveEvent::Cia402(proxgrip::drive::cia402::Cia402Event::Startup(
                StartupEvent::Done {
                    step: Step::RpdoTimer,
                    value,
                },
            )) => Some((*j, *value)),
            _ => None,
        })
        .collect();
    assert_eq!(timer, [(0, 20), (1, 20)], "{ev:?}");
    // The cycle waits for the TPDOs, not for proxgrip feedback.
    let k = l.cycle.counters();
    assert!(k.complete > 10, "{k:?}");
    let c = l.core.counters();
    assert_eq!(c.bad_frames, 0, "{c:?}");
}

#[test]
fn cia402_grasp_ends_within_5_percent_of_the_proxgrip_protocol() {
    let cia = cia_cfg();
    let mut prox = Config::default();
    prox.cycle.mode = proxgrip::daemon::cycle::CycleMode::Sync;
    let (k_p, f_p, lp) = grasp_outcome(&prox, 10.0);
    let (k_c, f_c, lc) = grasp_outcome(&cia, 10.0);
    assert_eq!(lp.core.state(), DaemonState::Holding);
    assert_eq!(
        lc.core.state(),
        DaemonState::Holding,
        "{:?}",
        lc.core.fault()
    );
    let c = lc.core.counters();
    assert_eq!(c.bad_frames + c.lost_frames, 0, "{c:?}");
    let k = lc.cycle.counters();
    assert!(
        k.incomplete * 100 < k.cycles,
        "inputs in before the deadline: {k:?}"
    );
    assert!(rel(k_c, k_p) < 0.05, "K_i cia402 {k_c} vs proxgrip {k_p}");
    assert!(rel(f_c, f_p) < 0.05, "force cia402 {f_c} vs proxgrip {f_p}");
    println!(
        "K_i: proxgrip {k_p:.3}, cia402 {k_c:.3} ({:+.2} %); held force: {f_p:.4} N, {f_c:.4} N ({:+.2} %)",
        (k_c / k_p - 1.0) * 100.0,
        (f_c / f_p - 1.0) * 100.0
    );
}

#[test]
fn sto_low_is_not_ready_not_a_fault_and_enables_once_released() {
    let cfg = cia_cfg();
    let mut l = InLoop::new(&cfg);
    l.gripper.set_faults(SimFaults {
        drive_no_enable: [true, false],
        ..SimFaults::default()
    });
    l.run(1500);
    let s = l.core.snapshot();
    assert_eq!(s.state, DaemonState::Idle, "{:?}", s.fault);
    assert!(s.fault.is_none());
    assert_eq!(
        s.drives[0].state,
        Some(DriveState::NotReady(NotReady::PowerStage))
    );
    assert!(s.drives[0].text().unwrap().contains("not ready"));
    // The API's status shows it.
    let v = serde_json::to_value(proxgrip::daemon::api::StatusView::from(&s)).unwrap();
    assert_eq!(v["drives"][0]["state"], "not_ready", "{v}");
    assert!(v["drives"][0]["text"]
        .as_str()
        .unwrap()
        .contains("drive not ready: power stage"));
    assert_eq!(v["drives"][1]["state"], "enabled");
    assert_eq!(
        l.command(GRASP),
        Err(CommandError::DriveNotReady {
            finger: 0,
            reason: NotReady::PowerStage.text()
        })
    );
    l.gripper.set_faults(SimFaults::default());
    let n = l.until(500, |l, _| {
        l.core.snapshot().drives[0].state == Some(DriveState::Enabled)
    });
    assert!(n.is_some(), "enabled after STO release");
    l.command(GRASP).unwrap();
}

#[test]
fn estop_quick_stops_the_drives_and_clear_resumes() {
    let cfg = cia_cfg();
    let (mut l, _) = ready(&cfg);
    l.command(GRASP).unwrap();
    l.run(300);
    l.command(Command::EStop).unwrap();
    let r = l.step();
    assert_eq!(r.u, [0.0, 0.0], "no force requested after the e-stop");
    l.run(5);
    for d in &l.gripper.cia402().unwrap().drives {
        assert!(
            matches!(
                d.power_state(),
                PowerState::QuickStopActive | PowerState::SwitchOnDisabled
            ),
            "{:?}",
            d.power_state()
        );
        assert_eq!(d.torque(), 0.0);
    }
    assert_eq!(l.gripper.applied(), [0.0, 0.0]);
    l.command(Command::ClearFault).unwrap();
    let n = l.until(300, |l, _| drives_cfg::all_enabled(l));
    assert!(n.is_some());
    assert_eq!(l.core.state(), DaemonState::Idle);
}

#[test]
fn a_drive_fault_latches_drive_fault_with_its_code_and_clear_resets_it() {
    let cfg = cia_cfg();
    let (mut l, _) = ready(&cfg);
    latch(
        &mut l,
        SimFaults {
            drive_fault: [false, true],
            ..SimFaults::default()
        },
        50,
    );
    assert_eq!(l.core.fault().unwrap().code, FaultCode::DriveFault);
    assert_eq!(l.core.fault().unwrap().finger, Some(1));
    // The EMCY carries the code; 0x603F confirms it.
    l.run(10);
    let v = l.core.snapshot().drives[1];
    let f = v.latched.expect("details kept");
    assert_eq!(f.code, u32::from(INJECTED_FAULT_CODE), "{f:?}");
    let r = v.report().unwrap();
    assert_eq!((r.state, r.code), ("fault", Some(0x2310)), "{r:?}");
    assert!(r.text.unwrap().contains("current"), "{r:?}");
    assert!(matches!(
        f.cause,
        FaultCause::Emergency | FaultCause::DriveReported
    ));
    assert_eq!(l.gripper.applied()[1], 0.0);
    // Cause still there: the clear is accepted, the reset fails, the fault
    // latches again after the grace.
    l.command(Command::ClearFault).unwrap();
    let n = l.until(400, |l, _| l.core.state() == DaemonState::Fault);
    assert!(n.is_some(), "re-latched while the drive stays faulted");
    // Cause gone: the clear resets the drive.
    l.gripper.set_faults(SimFaults::default());
    l.step();
    l.command(Command::ClearFault).unwrap();
    let n = l.until(300, |l, _| {
        l.core.snapshot().drives[1].state == Some(DriveState::Enabled)
    });
    assert!(n.is_some(), "{:?}", l.core.snapshot().drives[1]);
    assert_eq!(l.core.state(), DaemonState::Idle);
    assert!(l.core.fault().is_none());
}

#[test]
fn lost_drive_feedback_faults_and_zero_torque_is_commanded() {
    let cfg = cia_cfg();
    let (mut l, _) = ready(&cfg);
    latch(
        &mut l,
        SimFaults {
            feedback_silent: [true, false],
            ..SimFaults::default()
        },
        60,
    );
    assert_eq!(l.core.fault().unwrap().code, FaultCode::FeedbackTimeout);
    assert_eq!(l.core.fault().unwrap().finger, Some(0));
    // The daemon commands zero torque: the drive disables.
    l.run(5);
    assert_eq!(l.gripper.applied(), [0.0, 0.0]);
}

#[test]
fn when_the_daemon_falls_silent_mid_grasp_the_drive_zeroes_its_torque_itself() {
    let cfg = cia_cfg();
    let (mut l, _) = ready(&cfg);
    l.command(GRASP).unwrap();
    l.run(3000);
    assert!(
        l.gripper.applied().iter().all(|f| f.abs() > 0.5),
        "{:?}",
        l.gripper.applied()
    );
    // kill -9: no RPDO, no SYNC any more; only time passes for the drives.
    let t0 = l.now_ns();
    for k in 1..=30u64 {
        l.gripper.advance(t0 + k * 1_000_000);
    }
    let c = l.gripper.cia402().unwrap();
    for d in &c.drives {
        assert_eq!(d.rpdo_timeouts, 1, "RPDO timeout 0x1400:05 = 20 ms");
        // 0x6007 = 2 as the master configured it: disable voltage.
        assert_eq!(d.power_state(), PowerState::SwitchOnDisabled);
        assert_eq!(d.get(0x603F, 0), 0x8250);
        assert_eq!(d.torque(), 0.0);
    }
    assert_eq!(l.gripper.applied(), [0.0, 0.0]);
}

#[test]
fn a_failed_start_up_is_reported_retried_and_never_stops_the_daemon() {
    let cfg = cia_cfg();
    let mut l = InLoop::new(&cfg);
    l.gripper.cia402_mut().unwrap().drives[0]
        .pitfalls
        .sdo_silent = true;
    l.run(300);
    let s = l.core.snapshot();
    assert!(!s.ready && s.fault.is_none(), "{s:?}");
    assert_eq!(s.state, DaemonState::Idle);
    match s.drives[0].state {
        Some(DriveState::Fault(f)) => assert_eq!(f.cause, FaultCause::Configuration),
        other => panic!("{other:?}"),
    }
    assert!(events(&mut l).iter().any(|(j, e)| *j == 0
        && matches!(
            e,
            DriveEvent::Cia402(proxgrip::drive::cia402::Cia402Event::StartupFailed(_))
        )));
    assert_eq!(l.command(GRASP), Err(CommandError::NotReady));
    // The SDO server answers again: the retry (retry_ms = 1000) brings it up.
    l.gripper.cia402_mut().unwrap().drives[0]
        .pitfalls
        .sdo_silent = false;
    let n = l.until(2000, |l, _| {
        l.core.ready() && l.core.snapshot().drives[0].state == Some(DriveState::Enabled)
    });
    assert!(n.is_some(), "{:?}", l.core.snapshot().drives[0]);
    assert!(l.core.fault().is_none());
}

#[test]
fn malformed_frames_on_the_drives_ids_are_counted_and_change_nothing() {
    use proxgrip::can::{CanTransport, Frame};
    let cfg = cia_cfg();
    let (mut l, _) = ready(&cfg);
    l.command(GRASP).unwrap();
    l.run(4000);
    assert_eq!(l.core.state(), DaemonState::Holding);
    let before = l.core.counters().drive_bad_frames;
    let mut rogue = l.bus.endpoint("rogue");
    let bad = [
        (0x185u16, &[0x37u8, 0x00][..]),  // TPDO1 shorter than its mapping
        (0x286, &[0x01][..]),             // TPDO2 shorter than its mapping
        (0x705, &[][..]),                 // heartbeat without its state byte
        (0x086, &[0x10, 0x23, 0x01][..]), // EMCY shorter than 8 bytes
    ];
    // Remote frames: a DLC that promises bytes the frame does not carry
    // (a CiA 301 node-guarding request on 0x700 + node is exactly this).
    let remote = |id: u16, dlc: usize| {
        <Frame as embedded_can::Frame>::new_remote(embedded_can::StandardId::new(id).unwrap(), dlc)
            .unwrap()
    };
    let rtr = [
        remote(0x705, 1), // node guarding request, DLC 1, no data
        remote(0x706, 1),
        remote(0x185, 8), // TPDO1
        remote(0x286, 8), // TPDO2
        remote(0x585, 8), // SDO server → client
        remote(0x085, 8), // EMCY
    ];
    for _ in 0..20 {
        for (id, data) in bad {
            let f = Frame::new_standard(id, data).unwrap();
            let _ = rogue.try_send(&f);
        }
        for f in &rtr {
            let _ = rogue.try_send(f);
        }
        let r = l.step();
        assert!(
            r.u.iter().all(|u| u.abs() <= cfg.control.force_limit),
            "{:?}",
            r.u
        );
    }
    let c = l.core.counters();
    assert!(c.drive_bad_frames >= before + 60, "{c:?}");
    assert_eq!(l.core.state(), DaemonState::Holding, "{:?}", l.core.fault());
    assert!(l.core.fault().is_none());
}

#[test]
fn mit_grasp_ends_within_5_percent_of_the_proxgrip_protocol() {
    let mit = drives_cfg::mit_cfg();
    let prox = Config::default();
    let (k_p, f_p, _) = grasp_outcome(&prox, 10.0);
    let (mut l, _) = drives_cfg::until_enabled(&mit, 500);
    l.run(20);
    l.command(GRASP).unwrap();
    let mut last = Record::default();
    for _ in 0..10_000 {
        last = l.step();
    }
    let (k_m, f_m) = (last.c.k_i, l.gripper.plant().contact_force());
    assert_eq!(l.core.state(), DaemonState::Holding, "{:?}", l.core.fault());
    assert!(rel(k_m, k_p) < 0.05, "K_i mit {k_m} vs proxgrip {k_p}");
    assert!(rel(f_m, f_p) < 0.05, "force mit {f_m} vs proxgrip {f_p}");
    println!(
        "K_i: proxgrip {k_p:.3}, mit {k_m:.3} ({:+.2} %); held force: {f_p:.4} N, {f_m:.4} N ({:+.2} %)",
        (k_m / k_p - 1.0) * 100.0,
        (f_m / f_p - 1.0) * 100.0
    );
    // E-stop: exit motor mode, zero torque.
    l.command(Command::EStop).unwrap();
    l.run(5);
    for a in &l.gripper.mit().unwrap().actuators {
        assert!(!a.motor_mode());
    }
    assert_eq!(l.gripper.applied(), [0.0, 0.0]);
}

#[test]
fn an_orderly_stop_takes_the_mit_actuators_out_of_motor_mode() {
    let cfg = drives_cfg::mit_cfg();
    let mut l = InLoop::new(&cfg);
    l.run(100);
    l.command(GRASP).unwrap();
    l.run(500);
    assert!(l
        .gripper
        .mit()
        .unwrap()
        .actuators
        .iter()
        .all(|a| a.motor_mode()));
    let t = l.now_ns();
    for k in 1..=proxgrip::daemon::runtime::SAFE_STOP_TICKS {
        let now = t + u64::from(k) * 1_000_000;
        let (frames, rec) = l.core.safe_stop(now);
        assert_eq!(rec.u, [0.0, 0.0]);
        for f in frames.iter() {
            l.gripper.handle_frame(now, f);
        }
    }
    for a in &l.gripper.mit().unwrap().actuators {
        assert!(!a.motor_mode(), "exit motor mode on an orderly stop");
    }
}

#[test]
fn a_mit_error_byte_latches_drive_fault_with_the_byte_and_clear_recovers() {
    let cfg = drives_cfg::mit_cfg();
    let mut l = InLoop::new(&cfg);
    let n = l.until(500, |l, _| {
        l.core.ready()
            && l.core
                .snapshot()
                .drives
                .iter()
                .all(|d| d.state == Some(DriveState::Enabled))
    });
    assert!(n.is_some());
    l.gripper.mit_mut().unwrap().actuators[1].faults.error_byte = 3;
    let n = l.until(20, |l, _| l.core.state() == DaemonState::Fault);
    assert!(n.is_some());
    let f = l.core.fault().unwrap();
    assert_eq!((f.code, f.finger), (FaultCode::DriveFault, Some(1)));
    l.step();
    let d = l.core.snapshot().drives[1].latched.expect("kept");
    assert_eq!((d.cause, d.code), (FaultCause::ErrorByte, 3));
    l.run(5);
    assert!(
        !l.gripper.mit().unwrap().actuators[1].motor_mode(),
        "exit on a fault"
    );
    assert_eq!(l.gripper.applied(), [0.0, 0.0]);
    l.gripper.mit_mut().unwrap().actuators[1].faults.error_byte = 0;
    l.command(Command::ClearFault).unwrap();
    let n = l.until(300, |l, _| {
        l.core.snapshot().drives[1].state == Some(DriveState::Enabled)
    });
    assert!(n.is_some(), "{:?}", l.core.snapshot().drives[1]);
    assert!(l.core.fault().is_none());
}

#[test]
fn a_lost_drive_heartbeat_is_a_drive_fault_and_clear_configures_it_again() {
    let cfg = cia_cfg();
    let (mut l, _) = ready(&cfg);
    l.gripper.cia402_mut().unwrap().heartbeat_silent = [true, false];
    // heartbeat_timeout_ms = 35.
    let n = l.until(100, |l, _| l.core.state() == DaemonState::Fault);
    assert!(matches!(n, Some(30..100)), "after {n:?} ms");
    let f = l.core.fault().unwrap();
    assert_eq!((f.code, f.finger), (FaultCode::DriveFault, Some(0)));
    assert_eq!(
        l.core.snapshot().drives[0].latched.map(|f| f.cause),
        Some(FaultCause::HeartbeatLost)
    );
    l.run(5);
    assert_eq!(l.gripper.applied(), [0.0, 0.0]);
    // Back on the bus: the clear runs the whole start-up again.
    l.gripper.cia402_mut().unwrap().heartbeat_silent = [false, false];
    let syncs = l.gripper.cia402().unwrap().drives[0].syncs;
    l.command(Command::ClearFault).unwrap();
    let n = l.until(500, |l, _| {
        l.core.snapshot().drives[0].state == Some(DriveState::Enabled)
    });
    assert!(n.is_some(), "{:?}", l.core.snapshot().drives[0]);
    assert!(l.gripper.cia402().unwrap().drives[0].syncs > syncs);
    assert!(l.core.fault().is_none(), "{:?}", l.core.fault());
    assert!(events(&mut l).iter().any(|(j, e)| *j == 0
        && matches!(
            e,
            DriveEvent::Cia402(proxgrip::drive::cia402::Cia402Event::Operational(_))
        )));
}

#[test]
fn a_silent_mit_actuator_is_a_feedback_timeout_and_is_told_to_exit() {
    let cfg = drives_cfg::mit_cfg();
    let mut l = InLoop::new(&cfg);
    let n = l.until(500, |l, _| {
        l.core.ready()
            && l.core
                .snapshot()
                .drives
                .iter()
                .all(|d| d.state == Some(DriveState::Enabled))
    });
    assert!(n.is_some());
    l.command(GRASP).unwrap();
    l.run(200);
    l.gripper.mit_mut().unwrap().actuators[0].faults.no_reply = true;
    // The core's can.feedback_timeout_ms (5 ms here) is shorter than the
    // backend's drive.mit.feedback_timeout_ms (20 ms): the first one trips.
    let n = l.until(60, |l, _| l.core.state() == DaemonState::Fault);
    assert!(matches!(n, Some(4..=7)), "after {n:?} ms");
    let f = l.core.fault().unwrap();
    assert_eq!((f.code, f.finger), (FaultCode::FeedbackTimeout, Some(0)));
    l.run(5);
    let m = l.gripper.mit().unwrap();
    assert!(
        m.actuators.iter().all(|a| !a.motor_mode()),
        "exit motor mode reaches even the silent actuator"
    );
    assert_eq!(l.gripper.applied(), [0.0, 0.0]);
}

/// A drive that leaves Operation Enabled unrequested after it was enabled
/// (here STO low mid-hold) is a latched `drive_fault`: zero torque on both
/// drives, no re-enable when STO comes back, only `clear` re-arms it.
#[test]
fn sto_low_mid_hold_latches_drive_fault_and_only_clear_re_enables() {
    let cfg = cia_cfg();
    let (mut l, _) = ready(&cfg);
    l.command(GRASP).unwrap();
    l.run(4000);
    assert_eq!(l.core.state(), DaemonState::Holding, "{:?}", l.core.fault());
    l.gripper.set_faults(SimFaults {
        drive_no_enable: [true, false],
        ..SimFaults::default()
    });
    let n = l.until(300, |l, _| l.core.state() == DaemonState::Fault);
    assert!(
        n.is_some(),
        "never latched: {:?}",
        l.core.snapshot().drives[0]
    );
    let f = l.core.fault().unwrap();
    assert_eq!((f.code, f.finger), (FaultCode::DriveFault, Some(0)));
    let latched = l.core.snapshot().drives[0].latched.expect("cause kept");
    assert_eq!(
        latched.cause,
        FaultCause::LeftOperationEnabled,
        "{latched:?}"
    );
    assert_ne!(latched.code, 0, "the statusword is kept as the code");
    l.run(300);
    let rec = l.step();
    assert_eq!(rec.u, [0.0, 0.0]);
    assert_eq!(
        l.gripper.applied(),
        [0.0, 0.0],
        "zero torque on both drives"
    );
    // STO released: still no torque, nothing re-enabled, until `clear`.
    l.gripper.set_faults(SimFaults::default());
    for _ in 0..300 {
        let rec = l.step();
        assert_eq!(rec.u, [0.0, 0.0]);
        assert_eq!(l.gripper.applied(), [0.0, 0.0]);
        for d in &l.gripper.cia402().unwrap().drives {
            assert_ne!(d.power_state(), PowerState::OperationEnabled);
        }
    }
    assert_eq!(l.core.state(), DaemonState::Fault);
    l.command(Command::ClearFault).unwrap();
    let n = l.until(300, |l, _| drives_cfg::all_enabled(l));
    assert!(n.is_some(), "{:?}", l.core.snapshot().drives);
    assert_eq!(l.core.state(), DaemonState::Idle);
    assert!(l.core.fault().is_none());
}

/// proxgripd restarted with a latched e-stop (or after a kill -9) while the
/// MIT actuators are still in motor mode: the fresh backends believe them
/// out of it, and must still send exit motor mode.
#[test]
fn a_restart_with_a_latched_estop_takes_mit_actuators_out_of_motor_mode() {
    let cfg = drives_cfg::mit_cfg();
    let mut l = InLoop::new(&cfg);
    l.run(100);
    l.command(GRASP).unwrap();
    l.run(500);
    let in_mode = |l: &InLoop| {
        l.gripper
            .mit()
            .unwrap()
            .actuators
            .iter()
            .map(|a| a.motor_mode())
            .collect::<Vec<_>>()
    };
    assert_eq!(in_mode(&l), [true, true]);
    // A new daemon: the e-stop restored from its state file.
    l.core = proxgrip::daemon::Core::new(&cfg);
    l.core.restore_estop(l.now_ns());
    l.run(10);
    assert_eq!(in_mode(&l), [false, false], "exit motor mode was sent");
    assert_eq!(l.gripper.applied(), [0.0, 0.0]);
    assert_eq!(l.core.state(), DaemonState::Fault);
}

/// `retry_ms = 0` means "retry a failed start-up only on `clear`": a clear
/// with no fault latched (a failed start-up is not latched) must retry it.
#[test]
fn with_retry_ms_0_clear_retries_a_failed_start_up() {
    let mut cfg = cia_cfg();
    cfg.drive.cia402.as_mut().unwrap().retry_ms = 0;
    let mut l = InLoop::new(&cfg);
    l.gripper.cia402_mut().unwrap().drives[0]
        .pitfalls
        .sdo_silent = true;
    l.run(300);
    l.gripper.cia402_mut().unwrap().drives[0]
        .pitfalls
        .sdo_silent = false;
    // No retry by time.
    l.run(2000);
    let s = l.core.snapshot();
    assert!(s.fault.is_none() && !s.ready, "{s:?}");
    assert!(
        matches!(s.drives[0].state, Some(DriveState::Fault(f)) if f.cause == FaultCause::Configuration),
        "{:?}",
        s.drives[0]
    );
    // The operator's clear retries it.
    l.command(Command::ClearFault).unwrap();
    let n = l.until(2000, |l, _| {
        l.core.ready() && l.core.snapshot().drives[0].state == Some(DriveState::Enabled)
    });
    assert!(n.is_some(), "{:?}", l.core.snapshot().drives[0]);
    assert!(l.core.fault().is_none());
    // With nothing failed and nothing latched, clear is refused as before.
    assert!(matches!(
        l.command(Command::ClearFault),
        Err(CommandError::WrongState { .. })
    ));
}

/// Two mirrored fingers, one transmission each: `direction = [-1, 1]`,
/// `open_position_m = [0.11, -0.11]` (= `gripper.x_init`). The encoders read
/// zero at the open position, the grasp holds, and both shafts turn (and
/// push) the same way to close, as mirrored mechanics do.
#[test]
fn mirrored_fingers_with_per_finger_transmissions_grasp_with_the_same_shaft_torque_sign() {
    for base in [drives_cfg::CIA402, drives_cfg::MIT] {
        let toml = base.replace(
            "direction = 1\nopen_position_m = 0.0\n",
            "direction = [-1, 1]\nopen_position_m = [0.11, -0.11]\n",
        );
        assert_ne!(toml, base);
        let cfg = Config::from_toml_str(&toml, "mirrored").expect("per-finger keys accepted");
        let (mut l, _) = ready(&cfg);
        let shaft = |l: &InLoop| -> [(f64, f64); 2] {
            if let Some(c) = l.gripper.cia402() {
                let d = &c.drives;
                let rad = |j: usize| {
                    f64::from(d[j].get(0x6064, 0) as i32) * std::f64::consts::TAU / 65536.0
                };
                [(rad(0), d[0].torque()), (rad(1), d[1].torque())]
            } else {
                let a = &l.gripper.mit().unwrap().actuators;
                [
                    (a[0].position(), a[0].torque()),
                    (a[1].position(), a[1].torque()),
                ]
            }
        };
        for (j, (theta, _)) in shaft(&l).into_iter().enumerate() {
            assert!(
                theta.abs() < 1e-3,
                "finger {j}: {theta} rad at the open position"
            );
        }
        l.command(GRASP).unwrap();
        l.run(4000);
        assert_eq!(l.core.state(), DaemonState::Holding, "{:?}", l.core.fault());
        let s = shaft(&l);
        assert!(
            s[0].0 > 0.0 && s[1].0 > 0.0,
            "both shafts turned positive to close: {s:?}"
        );
        assert!(
            s[0].1 > 0.0 && s[1].1 > 0.0,
            "both push positive to hold: {s:?}"
        );
        assert!(l.gripper.plant().contact_force() > 0.1);
    }
}

/// `sim.faults.drive_temperature_c` (config, control socket) is the MIT
/// over-temperature fault: above `drive.mit.max_temperature_c` the daemon
/// latches `drive_fault` with the temperature as its code, takes both
/// actuators out of motor mode, and recovers on `clear` once it cools.
#[test]
fn an_overheating_mit_actuator_latches_drive_fault_with_its_temperature() {
    let cfg = drives_cfg::mit_cfg();
    let max = cfg.drive.mit.unwrap().max_temperature_c;
    let hot = max.saturating_add(5);
    assert!(hot > max, "max_temperature_c {max} leaves no room above it");
    let (mut l, n) = ready(&cfg);
    assert!(n < 500);
    // At the limit: no fault.
    l.gripper.set_faults(SimFaults {
        drive_temperature_c: [0, max],
        ..SimFaults::default()
    });
    l.run(50);
    assert!(l.core.fault().is_none(), "{:?}", l.core.fault());
    latch(
        &mut l,
        SimFaults {
            drive_temperature_c: [0, hot],
            ..SimFaults::default()
        },
        20,
    );
    let f = l.core.fault().unwrap();
    assert_eq!((f.code, f.finger), (FaultCode::DriveFault, Some(1)));
    l.step();
    let d = l.core.snapshot().drives[1].latched.expect("kept");
    assert_eq!(
        (d.cause, d.code),
        (FaultCause::OverTemperature, u32::from(hot))
    );
    l.run(5);
    for a in &l.gripper.mit().unwrap().actuators {
        assert!(!a.motor_mode(), "exit motor mode on a fault");
    }
    assert_eq!(l.gripper.applied(), [0.0, 0.0]);
    l.gripper.set_faults(SimFaults::default());
    l.command(Command::ClearFault).unwrap();
    let n = l.until(300, |l, _| {
        l.core.snapshot().drives[1].state == Some(DriveState::Enabled)
    });
    assert!(n.is_some(), "{:?}", l.core.snapshot().drives[1]);
    assert!(l.core.fault().is_none());
}

/// Drive 0 stops sending one TPDO while the other keeps coming; returns the
/// steps until the daemon faulted (at most `max`), and the largest distance
/// of the plant's finger 0 outside its travel meanwhile [m].
fn drop_one_tpdo(l: &mut InLoop, cfg: &Config, tpdo1: bool, max: u64) -> (u64, f64) {
    let mut f = l.gripper.faults();
    if tpdo1 {
        f.drive_tpdo1_silent = [true, false];
    } else {
        f.drive_tpdo2_silent = [true, false];
    }
    l.gripper.set_faults(f);
    let (lo, hi) = (cfg.gripper.travel_min[0], cfg.gripper.travel_max[0]);
    let mut outside = 0.0f64;
    let mut n = max + 1;
    for i in 1..=max {
        l.step();
        let x = l.gripper.plant().state().x[0];
        outside = outside.max(lo - x).max(x - hi);
        if l.core.state() == DaemonState::Fault {
            n = i;
            break;
        }
    }
    (n, outside)
}

/// Issue 21, item 1: a drive whose TPDO1 (statusword, position) stops while
/// TPDO2 keeps coming froze x and the statusword behind a fresh-looking
/// stamp: released, the hold law drove the finger off its travel, no fault.
/// Now each mapped TPDO has its own stamp: the oldest decides the feedback
/// age, so the fault comes within the timeout, naming the drive.
#[test]
fn a_drive_that_stops_one_tpdo_is_a_feedback_timeout_within_the_timeout() {
    // The backend's own timeout longer than the core's: the core's age
    // check on the older TPDO's stamp must see it first.
    let mut cfg = cia_cfg();
    let mut k = cfg.drive.cia402.unwrap();
    k.feedback_timeout_ms = 30;
    cfg.drive.cia402 = Some(k);
    cfg.validate().expect("valid");
    let core_ms = cfg.can.feedback_timeout_ms.ceil() as u64;
    let timeout_ms = 30;
    for tpdo1 in [true, false] {
        for phase in ["releasing", "holding"] {
            let (mut l, _) = ready(&cfg);
            l.command(GRASP).unwrap();
            l.run(1500);
            if phase == "releasing" {
                l.command(Command::Stop).unwrap();
                l.command(Command::Release).unwrap();
            }
            let (n, outside) = drop_one_tpdo(&mut l, &cfg, tpdo1, 500);
            let what = format!("TPDO{} dropped while {phase}", if tpdo1 { 1 } else { 2 });
            // The SYNC cycle's input deadline may put the tick 1 ms later.
            assert!(
                n <= core_ms + 2,
                "{what}: no fault within {n} ms (state {:?}), core timeout {core_ms} ms",
                l.core.state()
            );
            let f = l.core.fault().unwrap();
            assert_eq!(
                (f.code, f.finger),
                (FaultCode::FeedbackTimeout, Some(0)),
                "{what}"
            );
            assert!(outside <= 0.0, "{what}: finger {outside} m off its travel");
            // The backend's own timeout may be the longer one.
            l.run(timeout_ms);
            // The backend names the TPDO that stopped by its COB-ID.
            let cob = if tpdo1 { 0x185 } else { 0x285 };
            assert_eq!(
                l.core.snapshot().drives[0]
                    .latched
                    .map(|f| (f.cause, f.code)),
                Some((FaultCause::FeedbackTimeout, cob)),
                "{what}"
            );
            assert_eq!(l.gripper.applied(), [0.0, 0.0], "{what}: zero torque");
        }
    }
}

fn mit_ready(cfg: &Config) -> InLoop {
    drives_cfg::until_enabled(cfg, 500).0
}

/// Issue 21, item 2: a clear is refused while a feedback timeout persists
/// (it ran under the post-clear grace, which skipped the feedback age), and
/// a backend that has not heard from its actuator since the reset is never
/// `Ready`. Before: clear #1 accepted, `feedback_timeout` again 102 ms
/// later; clear #2 accepted and `idle`, drives `[Ready, Ready]`, next to a
/// dead actuator.
#[test]
fn a_clear_is_refused_while_an_actuator_stays_silent() {
    let cfg = drives_cfg::mit_cfg();
    let mut l = mit_ready(&cfg);
    l.command(GRASP).unwrap();
    l.run(200);
    l.gripper.mit_mut().unwrap().actuators[0].faults.no_reply = true;
    let n = l.until(60, |l, _| l.core.state() == DaemonState::Fault);
    assert!(n.is_some());
    for attempt in 0..3 {
        l.run(150);
        assert_eq!(
            l.command(Command::ClearFault),
            Err(CommandError::FaultPersists(FaultCode::FeedbackTimeout)),
            "clear #{attempt}"
        );
        l.until(500, |l, _| {
            assert_eq!(l.core.state(), DaemonState::Fault);
            assert_ne!(l.core.snapshot().drives[0].state, Some(DriveState::Ready));
            false
        });
    }
    // Back: the clear goes through and both actuators enable again.
    l.gripper.mit_mut().unwrap().actuators[0].faults.no_reply = false;
    l.run(5);
    l.command(Command::ClearFault).unwrap();
    let n = l.until(300, |l, _| drives_cfg::all_enabled(l));
    assert!(n.is_some(), "{:?}", l.core.snapshot().drives);
    // Silent again right after a clear: not Ready, and the timeout again.
    l.gripper.mit_mut().unwrap().actuators[0].faults.no_reply = true;
    let n = l.until(60, |l, _| l.core.state() == DaemonState::Fault);
    assert!(n.is_some(), "after {n:?} ms");
    assert_eq!(l.core.fault().unwrap().code, FaultCode::FeedbackTimeout);
}

/// Issue 21, item 4: a refused clear changes nothing: no reset frames, no
/// cause dropped, no backend state. CiA 402: node 5's heartbeat lost and
/// sensor 1 silent, then the heartbeat back: the clear is refused for the
/// sensor, `drive_fault` stays a cause, and node 5 is sent no NMT or SDO.
#[test]
fn a_refused_clear_changes_nothing_cia402() {
    let cfg = cia_cfg();
    let (mut l, _) = ready(&cfg);
    let mut mon = l.bus.endpoint("monitor");
    l.gripper.cia402_mut().unwrap().heartbeat_silent = [true, false];
    l.until(100, |l, _| l.core.state() == DaemonState::Fault);
    let mut f = l.gripper.faults();
    f.sensor_silent = [false, true];
    l.gripper.set_faults(f);
    l.run(20);
    l.gripper.cia402_mut().unwrap().heartbeat_silent = [false, false];
    l.run(20);
    while let Ok(Some(_)) = embedded_can_recv(&mut mon) {}
    let causes = l.core.causes();
    assert!(causes.contains(FaultCode::DriveFault) && causes.contains(FaultCode::SensorTimeout));
    assert_eq!(
        l.command(Command::ClearFault),
        Err(CommandError::FaultPersists(FaultCode::SensorTimeout))
    );
    assert!(
        l.core.causes().contains(FaultCode::DriveFault),
        "drive_fault dropped out: {:?}",
        l.core.causes()
    );
    l.run(50);
    let mut sent = Vec::new();
    while let Ok(Some(fr)) = embedded_can_recv(&mut mon) {
        sent.push(fr.raw_id());
    }
    assert!(
        !sent.iter().any(|&id| id == 0x000 || id == 0x605),
        "NMT or SDO to node 5 after a refused clear: {sent:x?}"
    );
    assert!(l.core.causes().contains(FaultCode::DriveFault));
    assert!(matches!(
        l.core.snapshot().drives[0].state,
        Some(DriveState::Fault(_))
    ));
}

/// Item 4 on MIT: a refused clear leaves the backend's latched fault.
#[test]
fn a_refused_clear_changes_nothing_mit() {
    let cfg = drives_cfg::mit_cfg();
    let mut l = mit_ready(&cfg);
    l.gripper.mit_mut().unwrap().actuators[1].faults.error_byte = 3;
    l.until(20, |l, _| l.core.state() == DaemonState::Fault);
    let mut f = l.gripper.faults();
    f.sensor_silent = [true, false];
    l.gripper.set_faults(f);
    l.run(20);
    l.gripper.mit_mut().unwrap().actuators[1].faults.error_byte = 0;
    l.run(5);
    assert_eq!(
        l.command(Command::ClearFault),
        Err(CommandError::FaultPersists(FaultCode::SensorTimeout))
    );
    l.run(50);
    assert!(
        matches!(
            l.core.snapshot().drives[1].state,
            Some(DriveState::Fault(f)) if f.cause == FaultCause::ErrorByte
        ),
        "{:?}",
        l.core.snapshot().drives[1]
    );
    assert!(l.core.causes().contains(FaultCode::DriveFault));
}

fn embedded_can_recv(
    ep: &mut proxgrip::can::MemEndpoint,
) -> Result<Option<proxgrip::can::Frame>, proxgrip::can::TransportError> {
    use proxgrip::can::CanTransport;
    ep.try_recv()
}

/// `node_ids` is `[right, left]` for both protocols: finger j = 0 (right)
/// talks to `node_ids[0]`, j = 1 (left) to `node_ids[1]` (docs/config.md);
/// the direction and open position of a per-finger `[drive.transmission]`
/// follow the same order, so a swapped reading would swap the torque signs.
/// Checked on the backends' own frames, not through the simulated gripper
/// (which takes its node IDs from the same array).
#[test]
fn node_ids_are_right_then_left_finger_0_talks_to_the_first() {
    use proxgrip::can::Frame;
    use proxgrip::drive::{DriveRequest, DriveSet, TxFrames};
    let first_frame = |s: &mut DriveSet, j: usize| {
        let mut tx = TxFrames::new();
        s.poll(j, 1_000_000, &DriveRequest::DISABLED, &mut tx);
        let f = *tx.iter().next().expect("a frame");
        f
    };
    let mit = drives_cfg::MIT.replace("node_ids = [1, 2]", "node_ids = [7, 3]");
    assert_ne!(mit, drives_cfg::MIT);
    let mut s = DriveSet::from_config(&Config::from_toml_str(&mit, "mit ids").unwrap());
    for (j, id) in [(0, 7u8), (1, 3)] {
        // Exit motor mode, on the actuator's ID.
        assert_eq!(first_frame(&mut s, j).raw_id(), u32::from(id), "finger {j}");
        // Its reply (byte 0 the actuator ID, on the shared reply ID 0).
        let reply = Frame::new_standard(0, &[id, 0x80, 0, 0x80, 0x08, 0, 30, 0]).unwrap();
        assert_eq!(s.on_frame(2_000_000, &reply), Some(j), "reply of {id}");
    }
    let cia = drives_cfg::CIA402.replace("node_ids = [5, 6]", "node_ids = [9, 4]");
    assert_ne!(cia, drives_cfg::CIA402);
    let mut s = DriveSet::from_config(&Config::from_toml_str(&cia, "cia402 ids").unwrap());
    for (j, id) in [(0, 9u8), (1, 4)] {
        // NMT reset communication addressed to the node.
        let f = first_frame(&mut s, j);
        assert_eq!(
            (f.raw_id(), &f.data8()[..2]),
            (0, &[0x82, id][..]),
            "finger {j}"
        );
    }
}

/// Item 2 where the backend's own feedback timeout is the shorter one: a
/// clear sent after the backend latched but before the core's age check
/// would fire is refused too, as long as the input stays silent (CiA 402:
/// TPDO1; MIT: the actuator).
#[test]
fn a_clear_is_refused_while_silent_also_when_the_backend_timeout_is_shorter() {
    let mut cia = cia_cfg();
    cia.can.feedback_timeout_ms = 15.0;
    let mut k = cia.drive.cia402.unwrap();
    k.feedback_timeout_ms = 3;
    cia.drive.cia402 = Some(k);
    let mut mit = drives_cfg::mit_cfg();
    mit.can.feedback_timeout_ms = 15.0;
    let mut m = mit.drive.mit.unwrap();
    m.feedback_timeout_ms = 3;
    mit.drive.mit = Some(m);
    for (what, cfg) in [("cia402", cia), ("mit", mit)] {
        cfg.validate().expect("valid");
        let mut l = if what == "mit" {
            mit_ready(&cfg)
        } else {
            ready(&cfg).0
        };
        l.command(GRASP).unwrap();
        l.run(1500);
        if what == "mit" {
            l.gripper.mit_mut().unwrap().actuators[0].faults.no_reply = true;
        } else {
            let mut f = l.gripper.faults();
            f.drive_tpdo1_silent = [true, false];
            l.gripper.set_faults(f);
        }
        let n = l.until(50, |l, _| l.core.state() == DaemonState::Fault);
        assert!(
            matches!(n, Some(0..10)),
            "{what}: the backend's 3 ms timeout: after {n:?} ms"
        );
        l.step();
        assert_eq!(
            l.command(Command::ClearFault),
            Err(CommandError::FaultPersists(FaultCode::FeedbackTimeout)),
            "{what}: clear accepted while the input is still silent"
        );
    }
}
