//! The simulated gripper in real time on its own loop thread, on any
//! transport: the in-process ring link (`proxgripd --sim`) or vcan0
//! (`proxgrip-sim run`).
//!
//! Per tick at wake time t: take the motor commands that arrived (at most
//! [`MAX_RX`]), integrate the plant up to t (with the node's substeps), pass
//! the sensor and feedback frames through the [`BusInjector`] and send what
//! it releases. Runtime fault changes ([`GripperThread::set_faults`]) take
//! effect at the next tick; a fault set with a duration switches itself off.

use super::inject::{BusInjector, InjectStats};
use super::node::{SimFaults, SimGripper};
use crate::can::{CanTransport, Codec};
use crate::config::Config;
use crate::rt::{self, LoopControl, LoopHandle, RtConfig, RtError};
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
}

/// A drive's watchdog trip, as the simulated drive saw it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct TripEvent {
    /// Loop time of the trip [ns, CLOCK_MONOTONIC].
    pub at_ns: u64,
    /// Loop time of the last valid command before it [ns]; `None` if never.
    pub last_command_ns: Option<u64>,
}

/// Bus-side state of a running simulated gripper.
#[derive(Debug, Clone)]
pub struct BusSide {
    injector: BusInjector,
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
    let rtc = RtConfig {
        priority: opts.priority,
        cpu: None,
        period_ns: (cfg.control.period * 1e9).round() as u64,
        require_realtime: false,
        lock_memory: false,
        ..cfg.rt
    };
    let mut node = SimGripper::new(cfg);
    node.set_feedback_divider(opts.feedback_divider);
    node.set_faults(opts.faults);
    let gripper = Arc::new(Mutex::new(node));
    let bus = Arc::new(Mutex::new(BusSide {
        injector: BusInjector::new(&Codec::from_config(&cfg.can), cfg.sensor.noise_seed),
        faults_until_ns: None,
        last_trip: [None; 2],
        last_tick_ns: None,
        tx_ok: 0,
        tx_failed: 0,
        rx: 0,
    }));
    let (g, b) = (gripper.clone(), bus.clone());
    let handle = rt::spawn_named("proxgrip-sim", &rtc, move |t| {
        let now = t.wake_ns;
        let mut s = g.lock().unwrap_or_else(|p| p.into_inner());
        let mut rx = 0;
        for _ in 0..MAX_RX {
            match transport.try_recv() {
                Ok(Some(f)) => {
                    s.handle_frame(now, &f);
                    rx += 1;
                }
                _ => break,
            }
        }
        let was = [s.tripped(0), s.tripped(1)];
        let frames = s.tick(now);
        let mut bus = b.lock().unwrap_or_else(|p| p.into_inner());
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
        drop(s);
        let dt = bus.last_tick_ns.map_or(0, |l| now.saturating_sub(l));
        bus.last_tick_ns = Some(now);
        bus.rx += rx;
        let (mut ok, mut failed) = (0, 0);
        bus.injector.process(now, dt, &faults, &frames, |f| {
            if transport.try_send(f).is_ok() {
                ok += 1;
            } else {
                failed += 1;
            }
        });
        bus.tx_ok += ok;
        bus.tx_failed += failed;
        LoopControl::Continue
    })?;
    Ok(GripperThread {
        handle,
        gripper,
        bus,
    })
}
