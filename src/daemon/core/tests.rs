//! The proxgrip drive protocol's supervision through the core: what
//! the core hands over as [`Supervision`] (the re-enable grace restarted
//! at the end of the start policy "disabled", the enable timer kept by a
//! clear in the hold-open safe state), the E2E window, and the timer table.
//! The rest of the proxgrip behaviour is specified by `tests/daemon/daemon_core.rs`.
use super::*;
use crate::config::{SafeState, StartPolicy};
use crate::drive::FaultCause;
use crate::sim::inloop::InLoop;
use crate::sim::node::SimFaults;
use embedded_can::Frame as _;

fn ready(cfg: &Config) -> InLoop {
    let mut l = InLoop::new(cfg);
    let n = l.run_until(100, |l, _| l.core.ready());
    assert!(n < 100, "never ready");
    l
}

/// [`ready`], 20 ticks, then the drives marked in `no_enable` stop
/// enabling (STO low), so their enable timers run.
fn ready_with_drive_not_enabling(cfg: &Config, no_enable: [bool; 2]) -> InLoop {
    let mut l = ready(cfg);
    l.run_until(20, |_, _| false);
    l.gripper.set_faults(SimFaults {
        drive_no_enable: no_enable,
        ..SimFaults::default()
    });
    l
}

/// Runs until a fault latches: within 100..=105 ticks (the 100 ms enable
/// timeout), finger `j`'s drive latched with `EnableTimeout`.
fn expect_enable_timeout(l: &mut InLoop, j: usize) {
    let n = l.run_until(200, |l, _| l.core.fault().is_some());
    assert!((100..=105).contains(&n), "after {n} ticks");
    assert_eq!(
        l.core.snapshot().drives[j].latched.map(|f| f.cause),
        Some(FaultCause::EnableTimeout)
    );
}

/// The simulated drives power up tripped and stay tripped at zero
/// torque under the start policy "disabled" (no fault: the daemon wants
/// no torque). The first motion command re-arms them: their trip, still
/// reported for a cycle or two, gets the handshake's grace from there,
/// not from the daemon's readiness 300 ms earlier.
#[test]
fn the_end_of_start_policy_disabled_restarts_the_re_enable_grace() {
    let mut cfg = Config::default();
    cfg.safety.start_policy = StartPolicy::Disabled;
    let mut l = ready(&cfg);
    l.run_until(300, |_, _| false);
    assert!(l.gripper.tripped(0) && l.gripper.tripped(1));
    assert_eq!(l.core.fault(), None, "a trip while no torque is wanted");
    l.command(Command::Stop).unwrap();
    l.run_until(200, |_, _| false);
    assert_eq!(l.core.fault(), None);
    assert!(!l.gripper.tripped(0) && !l.gripper.tripped(1));
    assert!(l
        .core
        .snapshot()
        .drives
        .iter()
        .all(|d| d.state == Some(DriveState::Enabled)));
}

/// In the hold-open safe state the drives stay commanded enabled, so a
/// drive that still does not report `Enabled` keeps its enable timer
/// across a clear, which is refused; once it enables, the clear goes
/// through.
#[test]
fn hold_open_keeps_the_enable_timer_across_a_clear() {
    let mut cfg = Config::default();
    cfg.safety.safe_state = SafeState::HoldOpen;
    let mut l = ready_with_drive_not_enabling(&cfg, [false, true]);
    expect_enable_timeout(&mut l, 1);
    l.run_until(20, |_, _| false);
    assert_eq!(
        l.command(Command::ClearFault),
        Err(CommandError::FaultPersists(FaultCode::DriveFault))
    );
    l.gripper.set_faults(SimFaults::default());
    l.run_until(5, |_, _| false);
    l.command(Command::ClearFault).unwrap();
    l.run_until(200, |_, _| false);
    assert_eq!(l.core.fault(), None);
}

/// A plausible sensor sample of finger 0.
fn sample_msg() -> crate::can::Message {
    crate::can::Message::SensorSample(
        crate::can::Finger::ALL[0],
        crate::can::codec::SensorSample {
            rli: 0.01,
            tof: 0.05,
            tof_below_min: false,
            tof_out_of_range: false,
            rli_saturated: false,
            sensor_fault: false,
            sample_time_us: 0,
        },
    )
}

/// [`sample_msg`] with a wrong CRC byte: a bad frame on our IDs.
fn bad_frame(codec: &crate::can::Codec) -> Frame {
    let f = codec.encode(&sample_msg(), 0).unwrap();
    let mut d = [0u8; 8];
    d[..f.data().len()].copy_from_slice(f.data());
    d[0] ^= 0xFF; // CRC byte
    Frame::new_standard(f.raw_id() as u16, &d[..f.data().len()]).unwrap()
}

/// Counter gaps in the start-up backlog (before the first tick) are
/// lost frames, not E2E errors; after the first tick they are.
#[test]
fn counter_gaps_before_the_first_tick_are_no_e2e_errors() {
    use crate::can::Codec;
    let cfg = Config::default();
    let codec = Codec::from_config(&cfg.can);
    let sample = sample_msg();
    let mut core = Core::new(&cfg);
    // Six jumps (0, 5, 10, ...): more than the threshold of 5.
    let mut n = 0u8;
    for k in 0..7u8 {
        n = (k * 5) & 0x0F;
        core.handle_frame(1_000 * u64::from(k), &codec.encode(&sample, n).unwrap());
    }
    assert_eq!(core.e2e_window.recent(7_000), 0);
    assert_eq!(core.counters.lost_frames, 6);
    core.tick(10_000);
    for k in 0..6u8 {
        n = (n + 5) & 0x0F;
        core.handle_frame(
            20_000 + 1_000 * u64::from(k),
            &codec.encode(&sample, n).unwrap(),
        );
    }
    assert_eq!(core.counters.bad_frames, 6);
    assert!(core.e2e_window.present(30_000));
}

/// E2E errors count in a sliding window: one bad frame, then 3 + 4
/// within 1 ms around the 100 ms mark of the first (a fixed window
/// restarting there would never reach 5); eight bad frames within
/// 100 ms latch `e2e_errors`.
#[test]
fn a_burst_of_e2e_errors_across_a_window_boundary_latches() {
    let cfg = Config::default();
    let codec = crate::can::Codec::from_config(&cfg.can);
    let mut l = ready(&cfg);
    let bad = || bad_frame(&codec);
    let window_ns = (cfg.safety.e2e_window_ms * 1e6) as u64;
    let t0 = l.now_ns();
    l.core.handle_frame(t0, &bad());
    // Up to the 100 ms mark, three bad frames in its last 0.5 ms, four in the next 0.5 ms.
    while l.now_ns() + 1_000_000 < t0 + window_ns {
        l.step();
    }
    let edge = t0 + window_ns;
    for k in 0..3u64 {
        l.core.handle_frame(edge - 400_000 + k * 100_000, &bad());
    }
    for k in 0..4u64 {
        l.core.handle_frame(edge + 100_000 + k * 100_000, &bad());
    }
    l.step();
    l.step();
    assert_eq!(l.core.counters.bad_frames, 8);
    assert_eq!(
        l.core.fault().map(|f| f.code),
        Some(FaultCode::E2eErrors),
        "8 bad frames within 1 ms"
    );
    // A clear is refused until a window passed since the fifth in a row.
    assert_eq!(
        l.command(Command::ClearFault),
        Err(CommandError::FaultPersists(FaultCode::E2eErrors))
    );
    l.run_until(105, |_, _| false);
    l.command(Command::ClearFault).unwrap();
}

/// A window shorter than the gap between a bad frame and the next tick
/// (0.5 ms here, the frame 0.4 ms into a 1 ms period): the threshold
/// reached between two ticks still latches at the next one.
#[test]
fn an_e2e_window_shorter_than_the_period_still_latches() {
    let mut cfg = Config::default();
    cfg.safety.e2e_error_threshold = 1;
    cfg.safety.e2e_window_ms = 0.5;
    cfg.validate().unwrap();
    let codec = crate::can::Codec::from_config(&cfg.can);
    let mut l = ready(&cfg);
    l.core
        .handle_frame(l.now_ns() + 400_000, &bad_frame(&codec));
    l.step();
    assert_eq!(l.core.fault().map(|f| f.code), Some(FaultCode::E2eErrors));
}

/// The enable-timer generation: an e-stop and its clear taken before
/// any faulted poll (both in one tick) still restart the timer, so a
/// drive that cannot enable faults one timeout after the clear, not
/// what was left of the timer started before the e-stop.
#[test]
fn an_estop_and_clear_in_one_tick_restart_the_enable_timer() {
    let mut cfg = Config::default();
    cfg.safety.safe_state = SafeState::HoldOpen;
    let mut l = ready_with_drive_not_enabling(&cfg, [true, false]);
    // Half the 100 ms timeout runs down.
    l.run_until(50, |_, _| false);
    assert_eq!(l.core.fault(), None);
    l.command(Command::EStop).unwrap();
    l.command(Command::ClearFault).unwrap();
    expect_enable_timeout(&mut l, 0);
}

/// With the default safe state a clear restarts the timer: accepted,
/// and a drive that still cannot enable faults again one timeout after
/// the clear, not at once.
#[test]
fn a_clear_at_zero_torque_restarts_the_enable_timer() {
    let cfg = Config::default();
    let mut l = ready_with_drive_not_enabling(&cfg, [true, false]);
    l.run_until(200, |l, _| l.core.fault().is_some());
    assert_eq!(l.core.fault().map(|f| f.code), Some(FaultCode::DriveFault));
    l.run_until(20, |_, _| false);
    l.command(Command::ClearFault).unwrap();
    expect_enable_timeout(&mut l, 0);
}

/// The timer table through the core: once a grasp has started, the
/// earliest deadline is the sooner sensor stream's timeout, one ns past
/// its newest sample's receive time + `can.sensor_timeout_ms`. With both
/// sensors silent from there, `sensor_timeout` latches at the first tick
/// at or after that deadline, not one tick before.
#[test]
fn a_silent_sensor_latches_at_the_deadline_the_core_reports() {
    let mut cfg = Config::default();
    // Feedback and status due later than the sensors, so the sensors' is the earliest.
    cfg.can.feedback_timeout_ms = 4.0 * cfg.can.sensor_timeout_ms;
    cfg.can.status_period_ms = 4.0 * cfg.can.sensor_timeout_ms;
    let mut l = ready(&cfg);
    l.run_until(20, |_, _| false);
    l.command(Command::GRASP).unwrap();
    l.step();
    assert_eq!(l.core.state(), DaemonState::Approaching);
    let timeout_ns = (cfg.can.sensor_timeout_ms * 1e6) as u64;
    let due = (0..2)
        .map(|j| l.core.sensors[j].expect("a sample").rx_ns + timeout_ns + 1)
        .min()
        .unwrap();
    assert_eq!(l.core.next_deadline(), Some(due));
    l.gripper.set_faults(SimFaults {
        sensor_silent: [true; 2],
        ..SimFaults::default()
    });
    loop {
        let t = l.step().t_ns;
        if t < due {
            assert_eq!(
                l.core.fault(),
                None,
                "at {t} ns, before the deadline {due} ns"
            );
            continue;
        }
        let fault = l.core.fault().expect("latched at the deadline");
        assert_eq!((fault.code, fault.at_ns), (FaultCode::SensorTimeout, t));
        break;
    }
}
