//! The daemon's real-time loop body allocates nothing: thousands of ticks of
//! [`RtTask`] — receive, decode, command, control, supervise, encode,
//! send, telemetry, raw-CAN-frame and snapshot rings — through a full grasp,
//! under a counting global allocator. The CAN frame ring is drained in the
//! first half and left full in the second, so both its push and its
//! counted-drop path run under the counter. The simulated gripper runs on the
//! same thread between the task's two halves ([`Bench::period`]), outside the
//! counted region.

use crate::support::rig::GRASP;
use proxgrip::can::codec::DaemonState;
use proxgrip::can::ringbus::{self, RingEndpoint, VirtualClock};
use proxgrip::can::{CanTransport, Frame};
use proxgrip::config::Config;
use proxgrip::daemon::cycle::CycleMode;
use proxgrip::daemon::runtime::{test_task, RtTask, TestEnds, SAFE_STOP_TICKS};
use proxgrip::daemon::Command;
use proxgrip::drive::FaultCause;
use proxgrip::rt::alloc_count::{self, AllocStats};
use proxgrip::sim::inloop::gripper_period;
use proxgrip::sim::node::SimGripper;
use std::hint::black_box;

/// The simulated gripper's end of the link (and the link's virtual clock,
/// if it has one), and what the loop body allocated so far.
struct Bench {
    g: RingEndpoint,
    clock: Option<VirtualClock>,
    sim: SimGripper,
    counted: AllocStats,
}

impl Bench {
    fn new(cfg: &Config, g: RingEndpoint, clock: Option<VirtualClock>) -> Self {
        Self {
            g,
            clock,
            sim: SimGripper::new(cfg),
            counted: AllocStats::default(),
        }
    }

    /// Runs `f`, under the counter with `measure`.
    fn count<R>(&mut self, measure: bool, f: impl FnOnce() -> R) -> R {
        if !measure {
            return f();
        }
        alloc_count::start();
        let r = f();
        let n = alloc_count::stop();
        self.counted.allocs += n.allocs;
        self.counted.bytes += n.bytes;
        r
    }

    /// Period `k` as a single-threaded driver runs it: the task's `begin`,
    /// the simulated gripper ([`gripper_period`], its received frames shown
    /// to `seen`), the task's `finish`. The task's halves are counted with
    /// `measure`.
    fn period<T: CanTransport>(
        &mut self,
        task: &mut RtTask<T>,
        k: u64,
        measure: bool,
        seen: &mut dyn FnMut(&Frame),
    ) {
        let now = 1_000_000_000 + k * 1_000_000;
        if let Some(c) = &self.clock {
            c.set(now);
        }
        let done = self.count(measure, || task.begin(now));
        let sync = task.cycle().mode() == CycleMode::Sync;
        gripper_period(&mut self.sim, &mut self.g, now, sync, seen);
        if done.is_none() {
            self.count(measure, || black_box(task.finish(k)));
        }
    }
}

#[test]
fn grasp_ticks_allocate_nothing() {
    assert!(alloc_count::is_installed());
    let cfg = Config::default();
    let (d, g) = ringbus::link(64);
    let (d, g) = (d.keep_timestamps(), g.keep_timestamps());
    let (mut task, mut ends) = test_task(&cfg, d);
    let mut bench = Bench::new(&cfg, g, None);
    let mut states = Vec::with_capacity(8);
    let mut can = (0, 0);
    for k in 0..100 {
        bench.period(&mut task, k, false, &mut |_| {});
        ends.drain();
    }
    assert!(task.core().ready());
    ends.command(GRASP);
    for k in 100..6100 {
        if k == 3000 {
            ends.command(Command::SetGains {
                f_d: None,
                d_pd: Some(600.0),
            });
        }
        bench.period(&mut task, k, true, &mut |_| {});
        if states.last() != Some(&task.core().state()) {
            states.push(task.core().state());
        }
        if k % 100 == 0 {
            ends.drain();
            if k < 3000 {
                let (tx, rx) = ends.drain_can();
                can = (can.0 + tx, can.1 + rx);
            }
        }
    }
    assert_eq!(
        states,
        [
            DaemonState::Approaching,
            DaemonState::Contact,
            DaemonState::Holding
        ],
        "the measured ticks cover the whole grasp"
    );
    assert!(task.core().fault().is_none());
    // Frames went through the CAN ring both ways, then it filled: drops counted.
    assert!(can.0 > 2 * 2800 && can.1 > 4 * 2800, "CAN ring: {can:?}");
    assert!(ends.can_dropped() > 0, "the full CAN ring was never hit");
    // The e-stop line, an expired request, a latched fault, and the safe stop.
    let line = task.estop_line();
    line.post();
    bench.period(&mut task, 6100, true, &mut |_| {});
    assert_eq!(task.core().state(), DaemonState::Fault);
    ends.command_until(Command::ClearFault, 0);
    for k in 6101..6200 {
        bench.period(&mut task, k, true, &mut |_| {});
    }
    assert_eq!(task.core().counters().commands_expired, 1);
    ends.request_stop();
    for k in 6200..6200 + u64::from(SAFE_STOP_TICKS) {
        bench.period(&mut task, k, true, &mut |_| {});
    }
    ends.drain();
    let counted = bench.counted;
    assert_eq!(
        counted.allocs, 0,
        "{} bytes allocated in the loop",
        counted.bytes
    );

    // The counter is live in this binary: an allocation is seen.
    let (_, n) = alloc_count::measure(|| black_box(vec![1u8; 16]));
    assert!(n.allocs >= 1);
}

/// SYNC mode: the SYNC, the wait for the cycle's inputs (here through the
/// virtual ring: the nodes answer between the two halves of the tick) and
/// the rest of the tick allocate nothing, over a whole grasp.
#[test]
fn sync_mode_grasp_ticks_allocate_nothing() {
    let mut cfg = Config::default();
    cfg.cycle.mode = CycleMode::Sync;
    cfg.cycle.sync_counter_overflow = 240;
    let (d, g, clock) = ringbus::virtual_link(64);
    let (mut task, mut ends) = test_task(&cfg, d);
    let mut bench = Bench::new(&cfg, g, Some(clock));
    let mut states = Vec::with_capacity(8);
    for k in 0..100 {
        bench.period(&mut task, k, false, &mut |_| {});
        ends.drain();
    }
    assert!(task.core().ready());
    ends.command(GRASP);
    for k in 100..6100 {
        bench.period(&mut task, k, true, &mut |_| {});
        if states.last() != Some(&task.core().state()) {
            states.push(task.core().state());
        }
        if k % 100 == 0 {
            ends.drain();
        }
    }
    assert_eq!(
        states,
        [
            DaemonState::Approaching,
            DaemonState::Contact,
            DaemonState::Holding
        ]
    );
    assert_eq!(task.cycle().counters().incomplete, 0);
    let counted = bench.counted;
    assert_eq!(counted.allocs, 0, "{} bytes allocated", counted.bytes);
}

/// SYNC mode in real time: the simulated nodes on their own (self-paced)
/// thread, the daemon's tick here, waiting in `ppoll` on the link's eventfd.
/// Only this thread's allocations are counted.
#[test]
fn sync_mode_real_wait_allocates_nothing() {
    let mut cfg = Config::default();
    cfg.cycle.mode = CycleMode::Sync;
    cfg.rt.require_realtime = false;
    cfg.can.sensor_timeout_ms = 50.0;
    cfg.can.feedback_timeout_ms = 50.0;
    cfg.can.command_watchdog_ms = 100.0;
    let (d, g) = ringbus::link(256);
    let sim = proxgrip::sim::realtime::spawn(&cfg, g, 1).expect("sim");
    let (mut task, mut ends) = test_task(&cfg, d);
    let t0 = proxgrip::rt::now_ns() + 1_000_000;
    let mut counted = AllocStats::default();
    for k in 0..600u64 {
        let at = t0 + k * 1_000_000;
        proxgrip::rt::sleep_until_ns(at).unwrap();
        let now = proxgrip::rt::now_ns();
        if k >= 100 {
            alloc_count::start();
        }
        black_box(task.tick(k, now));
        let n = alloc_count::stop();
        if k >= 100 {
            counted.allocs += n.allocs;
        }
        if k % 50 == 0 {
            ends.drain();
        }
    }
    sim.handle.request_stop();
    let _ = sim.handle.join();
    assert!(task.core().ready(), "the nodes answered the SYNCs");
    assert!(task.cycle().counters().complete > 0);
    assert_eq!(counted.allocs, 0);
}

use crate::support::drives as drives_cfg;

/// With CiA 402 drive backends (`[drive] protocol = "cia402"`, SYNC mode):
/// counted from the first tick, so the bring-up (NMT, every SDO step of the
/// start-up, the power state machine) is under the counter, then a whole
/// grasp, an e-stop (quick stop), a drive fault with its EMCY and the 0x603F
/// read, the clear (fault reset), and the safe stop.
#[test]
fn cia402_backend_ticks_allocate_nothing() {
    let cfg = drives_cfg::cia_cfg();
    let (d, g, clock) = ringbus::virtual_link(64);
    let (mut task, mut ends) = test_task(&cfg, d);
    let mut bench = Bench::new(&cfg, g, Some(clock));
    let k = drive_scenario(
        &mut task,
        &mut ends,
        &mut bench,
        &mut |_| {},
        2000,
        Some(|f| f.code != 0),
    );
    assert!(k > 6000);
    assert!(task.cycle().counters().complete > 6000);
    let counted = bench.counted;
    assert_eq!(counted.allocs, 0, "{} bytes allocated", counted.bytes);
}

/// With MIT backends (`[drive] protocol = "mit"`, free-running): from the
/// first tick (status polls, enter motor mode), a whole grasp, an e-stop
/// (exit motor mode), clear, and the safe stop.
#[test]
fn mit_backend_ticks_allocate_nothing() {
    let cfg = drives_cfg::mit_cfg();
    let (d, g) = ringbus::link(64);
    let (d, g) = (d.keep_timestamps(), g.keep_timestamps());
    let (mut task, mut ends) = test_task(&cfg, d);
    let mut bench = Bench::new(&cfg, g, None);
    drive_scenario(&mut task, &mut ends, &mut bench, &mut |_| {}, 500, None);
    let counted = bench.counted;
    assert_eq!(counted.allocs, 0, "{} bytes allocated", counted.bytes);
}

/// With the proxgrip backend (`[drive] protocol = "proxgrip"`, the default,
/// free-running) in the hold-open safe state: from the first tick (the
/// simulated drives start tripped, so the re-enable handshake runs), a whole
/// grasp, an e-stop (zero torque) and its clear, a drive fault (its status
/// bit; the drives hold open) and its clear, and the safe stop.
#[test]
fn proxgrip_backend_ticks_allocate_nothing() {
    let mut cfg = Config::default();
    assert_eq!(cfg.drive.protocol, proxgrip::drive::DriveProtocol::Proxgrip);
    cfg.safety.safe_state = proxgrip::config::SafeState::HoldOpen;
    let (d, g) = ringbus::link(64);
    let (d, g) = (d.keep_timestamps(), g.keep_timestamps());
    let (mut task, mut ends) = test_task(&cfg, d);
    let mut bench = Bench::new(&cfg, g, None);
    let codec = proxgrip::can::Codec::from_config(&cfg.can);
    let mut hold_open = 0u64;
    let mut seen = |f: &Frame| {
        if let Ok(proxgrip::can::Message::MotorCommand(_, c)) = codec.decode(f).map(|d| d.message) {
            hold_open += u64::from(c.mode == proxgrip::can::codec::DriveMode::HoldOpen);
        }
    };
    drive_scenario(
        &mut task,
        &mut ends,
        &mut bench,
        &mut seen,
        500,
        Some(|f| f.cause == FaultCause::DriveReported && f.code == 0),
    );
    let c = bench.sim.counters();
    assert!(c.commands > 6000 && c.rejected == 0, "{c:?}");
    assert!(hold_open > 2 * 40, "the drive fault held open: {hold_open}");
    let counted = bench.counted;
    assert_eq!(counted.allocs, 0, "{} bytes allocated", counted.bytes);
}

/// The drive backends' common run, every period counted ([`Bench::period`],
/// the gripper's received frames shown to `seen`): until both drives are
/// enabled (within `enable_ticks`), a whole grasp, an e-stop and its clear,
/// with `drive_fault` a drive fault (CiA 402: EMCY, 0x603F; proxgrip: the
/// status bit) whose latched details it must satisfy, and its clear, then
/// the safe stop. Returns the ticks run.
fn drive_scenario<T: CanTransport>(
    task: &mut RtTask<T>,
    ends: &mut TestEnds,
    bench: &mut Bench,
    seen: &mut dyn FnMut(&Frame),
    enable_ticks: u64,
    drive_fault: Option<fn(&proxgrip::drive::DriveFault) -> bool>,
) -> u64 {
    let mut states = Vec::with_capacity(8);
    let mut k = 0;
    let mut tick =
        |task: &mut RtTask<T>, bench: &mut Bench, k: u64| bench.period(task, k, true, seen);
    while !(task.core().ready()
        && task
            .core()
            .snapshot()
            .drives
            .iter()
            .all(|d| d.state == Some(proxgrip::drive::DriveState::Enabled)))
    {
        assert!(k < enable_ticks, "drives never enabled");
        tick(task, bench, k);
        ends.drain();
        k += 1;
    }
    ends.command(GRASP);
    for _ in 0..6000 {
        tick(task, bench, k);
        k += 1;
        if states.last() != Some(&task.core().state()) {
            states.push(task.core().state());
        }
        if k % 100 == 0 {
            ends.drain();
        }
    }
    assert_eq!(
        states,
        [
            DaemonState::Approaching,
            DaemonState::Contact,
            DaemonState::Holding
        ]
    );
    // E-stop: quick stop; clear.
    task.estop_line().post();
    for _ in 0..50 {
        tick(task, bench, k);
        k += 1;
    }
    assert_eq!(task.core().state(), DaemonState::Fault);
    ends.command(Command::ClearFault);
    for _ in 0..200 {
        tick(task, bench, k);
        k += 1;
    }
    ends.drain();
    if let Some(latched_ok) = drive_fault {
        // A drive fault (CiA 402: EMCY, 0x603F by SDO); clear.
        bench.sim.set_faults(proxgrip::sim::node::SimFaults {
            drive_fault: [true, false],
            ..Default::default()
        });
        for _ in 0..50 {
            tick(task, bench, k);
            k += 1;
        }
        assert_eq!(
            task.core().fault().map(|f| f.code),
            Some(proxgrip::daemon::FaultCode::DriveFault)
        );
        let latched = task.core().snapshot().drives[0].latched;
        assert!(latched.as_ref().is_some_and(latched_ok), "{latched:?}");
        bench.sim.set_faults(Default::default());
        ends.command(Command::ClearFault);
        for _ in 0..300 {
            tick(task, bench, k);
            k += 1;
        }
        ends.drain();
    }
    assert!(task.core().fault().is_none(), "{:?}", task.core().fault());
    ends.request_stop();
    for _ in 0..SAFE_STOP_TICKS {
        tick(task, bench, k);
        k += 1;
    }
    k
}
