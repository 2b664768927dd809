//! The RT loop body's start-up: frames queued between opening the bus and
//! the first tick (a restart on a live bus) must not fault the daemon.

use proxgrip::can::{ringbus, CanTransport};
use proxgrip::config::Config;
use proxgrip::daemon::runtime::{test_task, MAX_RX_PER_TICK};
use proxgrip::sim::node::SimGripper;

#[test]
fn startup_backlog_is_drained_before_timeouts_apply() {
    let cfg = Config::default(); // 5 ms sensor timeout
    let (d, g) = ringbus::link(2048);
    let (d, mut g) = (d.keep_timestamps(), g.keep_timestamps());
    let (mut task, mut ends) = test_task(&cfg, d);
    let mut sim = SimGripper::new(&cfg);
    // 250 ms of gripper traffic (4 frames a tick) before the daemon's first tick.
    let t0 = 1_000_000_000u64;
    for k in 0..=250u64 {
        let now = t0 + k * 1_000_000;
        for f in sim.tick(now).iter().flatten() {
            g.try_send(&f.with_timestamp(now)).unwrap();
        }
    }
    // The backlog (1004 frames) exceeds one steady-state tick's budget.
    const _: () = assert!(1004 > MAX_RX_PER_TICK);
    let now = t0 + 250_500_000;
    task.tick(0, now);
    ends.drain();
    assert!(task.core().ready());
    assert!(task.core().fault().is_none(), "{:?}", task.core().fault());
    assert_eq!(task.core().counters().rx_frames, 1004);
}

use proxgrip::can::codec::MotorCommand;
use proxgrip::can::{Codec, ErrorFrame, MemBus, MemEndpoint, Message};
use proxgrip::daemon::runtime::{RtTask, TestEnds, SAFE_STOP_TICKS};
use proxgrip::daemon::{Command, FaultCode};
use proxgrip::rt::LoopControl;

use crate::support::rig::GRASP;

/// The loop body on an in-memory bus with the simulated gripper, in virtual
/// time, plus a monitor endpoint that sees what the daemon sends.
struct Rig {
    bus: MemBus,
    task: RtTask<MemEndpoint>,
    ends: TestEnds,
    sim: SimGripper,
    sim_ep: MemEndpoint,
    mon: MemEndpoint,
    codec: Codec,
    now: u64,
    k: u64,
}

impl Rig {
    fn new(cfg: &Config) -> Self {
        let bus = MemBus::new();
        let (task, ends) = test_task(cfg, bus.endpoint("daemon"));
        Self {
            sim_ep: bus.endpoint("gripper"),
            mon: bus.endpoint("monitor"),
            bus,
            task,
            ends,
            sim: SimGripper::new(cfg),
            codec: Codec::from_config(&cfg.can),
            now: 1_000_000_000,
            k: 0,
        }
    }

    fn step(&mut self) -> LoopControl {
        self.now += 1_000_000;
        self.k += 1;
        self.bus.set_now(self.now);
        while let Ok(Some(f)) = self.sim_ep.try_recv() {
            self.sim.handle_frame(self.now, &f);
        }
        for f in self.sim.tick(self.now).iter().flatten() {
            let _ = self.sim_ep.try_send(f);
        }
        self.bus.set_now(self.now + 500_000);
        let c = self.task.tick(self.k, self.now + 500_000);
        self.ends.drain_telemetry();
        c
    }

    fn run(&mut self, n: usize) {
        for _ in 0..n {
            self.step();
        }
    }

    /// Motor commands the daemon sent since the last call.
    fn commands(&mut self) -> Vec<MotorCommand> {
        let mut v = Vec::new();
        while let Ok(Some(f)) = self.mon.try_recv() {
            if let Ok(Message::MotorCommand(_, c)) = self.codec.decode(&f).map(|d| d.message) {
                v.push(c);
            }
        }
        v
    }
}

/// Failed before request deadlines: a request the API had given up on (its
/// client was told "timeout") was still executed when the loop got to it.
#[test]
fn an_expired_request_is_refused_and_counted() {
    let cfg = Config::default();
    let mut r = Rig::new(&cfg);
    r.run(100);
    assert!(r.task.core().ready());
    let grasp = GRASP;
    r.ends.command_until(grasp, r.now); // already past at the next tick
    r.step();
    assert_eq!(r.ends.replies(), [Err(None)], "reported as expired");
    let c = r.task.core().counters();
    assert_eq!((c.commands_expired, c.grasps), (1, 0));
    assert_eq!(
        r.task.core().state(),
        proxgrip::can::codec::DaemonState::Idle
    );
    r.ends.command_until(grasp, r.now + 10_000_000);
    r.step();
    assert_eq!(r.ends.replies(), [Ok(())]);
    assert_eq!(r.task.core().counters().grasps, 1);
}

/// Failed before the safe stop: on an orderly stop the loop ended at once and
/// the drives kept the last force until their watchdog tripped.
#[test]
fn an_orderly_stop_sends_zero_torque_for_three_periods() {
    let cfg = Config::default();
    let mut r = Rig::new(&cfg);
    r.run(100);
    r.ends.command(GRASP);
    r.run(1500);
    assert!(r.commands().iter().any(|c| c.enable && c.force.abs() > 0.1));
    r.ends.request_stop();
    let mut ticks = 0;
    while r.step() == LoopControl::Continue {
        ticks += 1;
        assert!(ticks < 10, "the loop never ended");
    }
    assert_eq!(ticks + 1, SAFE_STOP_TICKS as usize);
    let cmds = r.commands();
    assert_eq!(cmds.len(), 2 * SAFE_STOP_TICKS as usize, "{cmds:?}");
    assert!(cmds.iter().all(MotorCommand::is_disabled_zero), "{cmds:?}");
}

/// Failed before every read counted against the budget: after 16 error
/// frames `try_recv` reported "nothing waiting" and the tick stopped reading,
/// so data frames behind an error burst waited (and timed out).
#[test]
fn data_frames_behind_an_error_storm_are_read_in_the_same_tick() {
    let cfg = Config::default();
    let mut r = Rig::new(&cfg);
    r.run(100);
    let before = r.task.core().counters().rx_frames;
    // The gripper's 4 frames of the next tick land behind 40 error frames.
    let now = r.now + 1_000_000;
    r.bus.set_now(now);
    for _ in 0..40 {
        r.bus.inject_error("daemon", ErrorFrame::error_passive());
    }
    r.step();
    let c = r.task.core().counters();
    assert_eq!(c.rx_frames - before, 4, "data read through the error burst");
    assert!(r.task.transport_mut().stats().error_frames >= 40);
    // An endless storm costs one budget per tick, never more.
    for _ in 0..(3 * MAX_RX_PER_TICK) {
        r.bus.inject_error("daemon", ErrorFrame::error_passive());
    }
    r.step();
    assert_eq!(
        r.task.transport_mut().stats().error_frames,
        40 + MAX_RX_PER_TICK as u64
    );
}

#[test]
fn the_estop_line_is_taken_at_the_top_of_the_next_tick() {
    let cfg = Config::default();
    let mut r = Rig::new(&cfg);
    r.run(100);
    r.commands();
    let line = r.task.estop_line();
    let seq = line.post();
    assert!(!line.taken(seq));
    r.step();
    assert!(line.taken(seq));
    assert!(r.task.core().causes().contains(FaultCode::EStop));
    let cmds = r.commands();
    assert_eq!(cmds.len(), 2);
    assert!(cmds.iter().all(MotorCommand::is_disabled_zero));
    // The signal flag (SIGUSR1) takes the same path.
    r.ends.command(Command::ClearFault);
    r.run(2);
    assert!(r.task.core().causes().is_empty());
    line.signal_flag()
        .store(true, std::sync::atomic::Ordering::Release);
    r.step();
    assert!(r.task.core().causes().contains(FaultCode::EStop));
}

/// Review finding: a `clear` queued in the tick that took an e-stop undid it
/// (the line was read before the queue): no zero-torque frame was ever sent.
#[test]
fn a_clear_in_the_same_tick_cannot_undo_an_estop() {
    let cfg = Config::default();
    let mut r = Rig::new(&cfg);
    r.run(100);
    r.commands();
    r.ends.command(Command::ClearFault);
    let seq = r.task.estop_line().post();
    r.step();
    assert_estop_taken(&mut r, seq);
}

/// Issue 9: the e-stop gets through a full command queue (the API keeps
/// one request in flight, so only a test fills it): it is taken in the
/// tick that drains the queue, after it, so the `clear` the queue ends with
/// (the one request a client still waits for, executed) cannot undo it.
#[test]
fn an_estop_gets_through_a_full_command_queue() {
    let cfg = Config::default();
    let mut r = Rig::new(&cfg);
    r.run(100);
    r.ends.command(GRASP);
    r.run(300);
    r.commands();
    assert_eq!(r.ends.replies(), [Ok(())]);
    let mut queued = 0;
    while r.ends.try_command_until(Command::ClearFault, u64::MAX) {
        queued += 1;
        assert!(queued < 1000, "the command ring never filled");
    }
    assert!(queued >= 2, "{queued}");
    let seq = r.task.estop_line().post();
    r.step();
    // The last clear reached the core (refused there: no fault yet), the
    // others were given up by their clients (`expired`)...
    let replies = r.ends.replies();
    assert_eq!(replies.len(), queued, "{replies:?}");
    assert!(matches!(replies.last(), Some(Err(Some(_)))), "{replies:?}");
    assert!(
        replies[..queued - 1].iter().all(|r| *r == Err(None)),
        "{replies:?}"
    );
    // ...and the e-stop is taken in the same tick, after it.
    assert_estop_taken(&mut r, seq);
    assert_eq!(r.task.core().counters().faults[FaultCode::EStop.index()], 1);
}

/// E-stop `seq` was taken in the last step: latched, and every command
/// frame of that step is the Disabled zero-torque command.
fn assert_estop_taken(r: &mut Rig, seq: u64) {
    assert!(r.task.estop_line().taken(seq));
    assert!(r.task.core().causes().contains(FaultCode::EStop));
    let cmds = r.commands();
    assert!(
        !cmds.is_empty() && cmds.iter().all(MotorCommand::is_disabled_zero),
        "{cmds:?}"
    );
}

/// Review finding: the loop compared the deadline with its wake time, so a
/// request the client had given up on could still run after a preemption.
/// A request its client abandoned is never executed.
#[test]
fn an_abandoned_request_is_never_executed() {
    let cfg = Config::default();
    let mut r = Rig::new(&cfg);
    r.run(100);
    r.ends.command(GRASP);
    assert!(r.ends.abandon(), "not yet claimed");
    r.step();
    assert_eq!(r.ends.replies(), [Err(None)]);
    assert_eq!(r.task.core().counters().grasps, 0);
    // Claimed first: the client can no longer abandon it.
    r.ends.command(Command::Stop);
    r.step();
    assert!(!r.ends.abandon());
    assert_eq!(r.ends.replies(), [Ok(())]);
}
