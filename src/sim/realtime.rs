//! The simulated gripper in real time on its own loop thread, on any
//! transport: the in-process ring link (`proxgripd --sim`) or vcan0
//! (`proxgrip-sim run`).
//!
//! Free-running (`[cycle] mode = "free"`), per tick at wake time t on the
//! gripper's own 1 kHz timer: take the motor commands that arrived (at most
//! [`MAX_RX`]), integrate the plant up to t (with the node's substeps), pass
//! the sensor and feedback frames through the [`BusInjector`] and send what
//! it releases.
//!
//! SYNC mode: no timer. The thread sleeps in
//! [`CanTransport::wait_readable`] (at most a period at a time); when a SYNC
//! has come in, it samples at once (plant up to now, frames out as above),
//! like sensor boards and drives with synchronous TPDOs. Without SYNC for
//! two periods it only integrates the plant and runs the drive watchdogs.
//!
//! Runtime fault changes ([`GripperThread::set_faults`]) take effect at the
//! next tick; a fault set with a duration switches itself off.
//!
//! [`LatencyProbe`] measures, on the bus side, sample instant → the next
//! command frame of that finger and SYNC → command (`scripts/bench-latency`).

use super::inject::{BusInjector, InjectStats};
use super::node::{SimFaults, SimGripper};
use crate::can::{CanTransport, Codec, Finger, Frame, MessageKind};
use crate::config::Config;
use crate::rt::{self, Histogram, LoopControl, LoopHandle, RtConfig, RtError};
use std::sync::{Arc, Mutex};

/// Frames read per tick at most.
const MAX_RX: usize = 64;

/// Options of [`spawn_with`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimOptions {
    /// SCHED_FIFO priority of the loop (normal priority where not permitted).
    pub priority: i32,
    /// Drive feedback every n-th tick (1 = 1 kHz at the default period).
    pub feedback_divider: u32,
    /// Faults active from the first tick.
    pub faults: SimFaults,
    /// CPU of the gripper's thread. `None`: free-running, any CPU but the
    /// daemon's loop CPU (`rt.cpu`) if one is configured, so the simulated
    /// boards' own timer never competes with the loop; SYNC-driven, the loop's
    /// CPU itself, at a lower priority: the boards run only while the loop
    /// waits for their answers, and the SYNC and the answers wake a thread on
    /// the same CPU instead of sending an inter-processor interrupt each way
    /// (`docs/performance.md`).
    pub cpu: Option<usize>,
}

/// A drive's watchdog trip, as the simulated drive saw it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct TripEvent {
    /// Loop time of the trip [ns, CLOCK_MONOTONIC].
    pub at_ns: u64,
    /// Loop time of the last valid command before it [ns]; `None` if never.
    pub last_command_ns: Option<u64>,
}

/// Latency on the gripper's side of the bus, per finger: from the instant
/// a sensor sample was taken (and sent) to the first command frame for that
/// finger sent after it, and from a SYNC to the first command after it.
/// Command times are the frames' stamps (the daemon's send time on the
/// in-process link; the read time on SocketCAN). Allocation-free.
#[derive(Debug, Clone, Copy, Default)]
pub struct LatencyProbe {
    sample_ns: [Option<u64>; 2],
    sync_ns: [Option<u64>; 2],
    command_ids: [u16; 2],
    /// Sample instant → command [ns].
    pub sample_to_command: Histogram,
    /// SYNC → command [ns] (SYNC mode only).
    pub sync_to_command: Histogram,
}

impl LatencyProbe {
    fn new(codec: &Codec) -> Self {
        Self {
            command_ids: Finger::ALL.map(|f| codec.id(MessageKind::MotorCommand(f))),
            ..Self::default()
        }
    }

    fn sampled(&mut self, j: usize, at_ns: u64) {
        self.sample_ns[j] = Some(at_ns);
    }

    fn synced(&mut self, at_ns: u64) {
        self.sync_ns = [Some(at_ns); 2];
    }

    fn received(&mut self, f: &Frame, now_ns: u64) {
        let Some(j) = self
            .command_ids
            .iter()
            .position(|&id| u32::from(id) == f.raw_id())
        else {
            return;
        };
        let t = match f.timestamp_ns() {
            0 => now_ns,
            t => t,
        };
        if let Some(s) = self.sample_ns[j].take() {
            self.sample_to_command.record(t.saturating_sub(s));
        }
        if let Some(s) = self.sync_ns[j].take() {
            self.sync_to_command.record(t.saturating_sub(s));
        }
    }

    /// Clears both histograms (e.g. after a warm-up).
    pub fn reset(&mut self) {
        self.sample_to_command.clear();
        self.sync_to_command.clear();
    }
}

/// Bus-side state of a running simulated gripper.
#[derive(Debug, Clone)]
pub struct BusSide {
    injector: BusInjector,
    /// Bus-side latency figures.
    pub probe: LatencyProbe,
    faults_until_ns: Option<u64>,
    last_trip: [Option<TripEvent>; 2],
    last_tick_ns: Option<u64>,
    tx_ok: u64,
    tx_failed: u64,
    rx: u64,
}

/// Counters of the bus side.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct BusCounters {
    /// Frames sent.
    pub tx_ok: u64,
    /// Frames the transport refused (backpressure, bus-off).
    pub tx_failed: u64,
    /// Frames received (before the drives' decoding).
    pub rx: u64,
    /// Injector counters.
    pub inject: InjectStats,
    /// Frames in the delay queue now.
    pub queued: usize,
}

impl BusSide {
    /// Counters.
    pub fn counters(&self) -> BusCounters {
        BusCounters {
            tx_ok: self.tx_ok,
            tx_failed: self.tx_failed,
            rx: self.rx,
            inject: self.injector.stats(),
            queued: self.injector.queued(),
        }
    }

    /// Drive j's last watchdog trip.
    pub fn last_trip(&self, j: usize) -> Option<TripEvent> {
        self.last_trip[j]
    }

    /// When the current faults switch themselves off [ns], if they do.
    pub fn faults_until_ns(&self) -> Option<u64> {
        self.faults_until_ns
    }
}

/// A running simulated gripper.
pub struct GripperThread {
    /// The loop (stats, stop, join).
    pub handle: LoopHandle,
    /// The nodes; locked once per tick by the gripper thread only, and by
    /// callers that inspect or fault it (never by the daemon's loop).
    pub gripper: Arc<Mutex<SimGripper>>,
    /// Injector and counters; locked once per tick after `gripper` (take the
    /// two locks one at a time, never `bus` then `gripper`).
    pub bus: Arc<Mutex<BusSide>>,
}

impl GripperThread {
    /// Replaces the injected faults from the next tick on; with `for_ns`
    /// they switch back to none that long after now.
    pub fn set_faults(&self, faults: SimFaults, for_ns: Option<u64>) {
        self.gripper
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .set_faults(faults);
        self.bus
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .faults_until_ns = for_ns.map(|d| rt::clock::now_ns() + d);
    }
}

/// Starts the simulated gripper at the control period on its own thread,
/// SCHED_FIFO at `priority` where permitted (normal priority otherwise).
pub fn spawn<T>(cfg: &Config, transport: T, priority: i32) -> Result<GripperThread, RtError>
where
    T: CanTransport + Send + 'static,
{
    spawn_with(
        cfg,
        transport,
        SimOptions {
            priority,
            feedback_divider: 1,
            faults: SimFaults::default(),
            cpu: None,
        },
    )
}

/// [`spawn`] with a feedback divider and initial faults.
pub fn spawn_with<T>(
    cfg: &Config,
    mut transport: T,
    opts: SimOptions,
) -> Result<GripperThread, RtError>
where
    T: CanTransport + Send + 'static,
{
    let mut node = SimGripper::new(cfg);
    let sync = node.sync_cob_id().is_some();
    let cpu = opts.cpu.or(if sync {
        cfg.rt.cpu
    } else {
        cfg.rt.cpu.and_then(rt::sched::other_cpu)
    });
    // On the loop's CPU always below the loop, so it can never delay a tick.
    let priority = if sync && cpu.is_some() && cpu == cfg.rt.cpu {
        opts.priority.min(cfg.rt.priority - 1).max(1)
    } else {
        opts.priority
    };
    let rtc = RtConfig {
        priority,
        cpu,
        period_ns: (cfg.control.period * 1e9).round() as u64,
        require_realtime: false,
        lock_memory: false,
        ..cfg.rt
    };
    node.set_feedback_divider(opts.feedback_divider);
    node.set_faults(opts.faults);
    let gripper = Arc::new(Mutex::new(node));
    let codec = Codec::from_config(&cfg.can);
    let bus = Arc::new(Mutex::new(BusSide {
        injector: BusInjector::new(&codec, cfg.sensor.noise_seed),
        probe: LatencyProbe::new(&codec),
        faults_until_ns: None,
        last_trip: [None; 2],
        last_tick_ns: None,
        tx_ok: 0,
        tx_failed: 0,
        rx: 0,
    }));
    let (g, b) = (gripper.clone(), bus.clone());
    let handle = if sync {
        let idle_ns = 2 * rtc.period_ns;
        let mut last_tick = 0u64;
        rt::spawn_self_paced("proxgrip-sim", &rtc, move |_| {
            // Sleep until a frame comes (no lock held while waiting).
            let _ = transport.wait_readable(transport.now_ns() + rtc.period_ns);
            let now = transport.now_ns();
            let mut s = g.lock().unwrap_or_else(|p| p.into_inner());
            let mut bus = b.lock().unwrap_or_else(|p| p.into_inner());
            let rx = drain(&mut transport, &mut s, &mut bus, now);
            bus.rx += rx;
            match s.take_sync() {
                Some(at) => {
                    bus.probe.synced(at);
                    last_tick = now;
                    step(&mut transport, &mut s, &mut bus, now, true);
                }
                None if now.saturating_sub(last_tick) > idle_ns => {
                    // No SYNC: the plant moves on and the watchdogs run, silently.
                    last_tick = now;
                    step(&mut transport, &mut s, &mut bus, now, false);
                }
                None => {}
            }
            (LoopControl::Continue, now)
        })?
    } else {
        rt::spawn_named("proxgrip-sim", &rtc, move |t| {
            let now = t.wake_ns;
            let mut s = g.lock().unwrap_or_else(|p| p.into_inner());
            let mut bus = b.lock().unwrap_or_else(|p| p.into_inner());
            let rx = drain(&mut transport, &mut s, &mut bus, now);
            bus.rx += rx;
            step(&mut transport, &mut s, &mut bus, now, true);
            LoopControl::Continue
        })?
    };
    Ok(GripperThread {
        handle,
        gripper,
        bus,
    })
}

/// Takes the frames that arrived (at most [`MAX_RX`]); returns how many.
fn drain<T: CanTransport>(t: &mut T, s: &mut SimGripper, bus: &mut BusSide, now: u64) -> u64 {
    let mut rx = 0;
    for _ in 0..MAX_RX {
        match t.try_recv() {
            Ok(Some(f)) => {
                bus.probe.received(&f, now);
                s.handle_frame(now, &f);
                rx += 1;
            }
            _ => break,
        }
    }
    rx
}

/// One step of the nodes at `now`: the plant, the watchdogs and, with
/// `sample`, the sensor and feedback frames through the injector onto the bus.
fn step<T: CanTransport>(t: &mut T, s: &mut SimGripper, bus: &mut BusSide, now: u64, sample: bool) {
    let was = [s.tripped(0), s.tripped(1)];
    let frames = if sample {
        s.tick(now)
    } else {
        s.advance(now);
        [None; 4]
    };
    for (j, was_tripped) in was.into_iter().enumerate() {
        if s.tripped(j) && !was_tripped {
            bus.last_trip[j] = Some(TripEvent {
                at_ns: now,
                last_command_ns: s.last_command_ns(j),
            });
        }
    }
    if bus.faults_until_ns.is_some_and(|until| now >= until) {
        bus.faults_until_ns = None;
        s.set_faults(SimFaults::default());
    }
    let faults = s.faults();
    let dt = bus.last_tick_ns.map_or(0, |l| now.saturating_sub(l));
    bus.last_tick_ns = Some(now);
    for (j, f) in frames[..2].iter().enumerate() {
        if f.is_some() {
            bus.probe.sampled(j, now);
        }
    }
    let (mut ok, mut failed) = (0, 0);
    bus.injector.process(now, dt, &faults, &frames, |f| {
        if t.try_send(f).is_ok() {
            ok += 1;
        } else {
            failed += 1;
        }
    });
    // CiA 402 drives: SDO answers, heartbeats, EMCYs and the TPDOs.
    s.drain_drive_frames(|f| {
        if t.try_send(f).is_ok() {
            ok += 1;
        } else {
            failed += 1;
        }
    });
    bus.tx_ok += ok;
    bus.tx_failed += failed;
    t.flush();
}
