//! Daemon core and simulated gripper connected through the in-memory bus,
//! in deterministic virtual time: every frame is really encoded, sent,
//! (optionally) faulted, received and decoded.
//!
//! Per period at time t, free-running: the bus clock moves to t; the
//! simulated gripper takes the commands that arrived and ticks (plant up to
//! t, samples out); the daemon takes the samples, its queued commands, and
//! ticks (commands out).
//!
//! The daemon side is the RT loop's own body
//! (`daemon::host::task::LoopBody`): [`InLoop::step`] runs its
//! `begin`, the simulated gripper, then its `finish`, on a core and cycle kept
//! here in view. In `[cycle] mode = "sync"`, `begin` reads what is waiting and
//! sends the SYNC, the gripper samples on it, and `finish` waits for the
//! cycle's inputs through the bus's virtual-time wait (the bus clock moves to
//! a delayed frame or to the deadline), then ticks at that time.
//!
//! Two differences from the daemon's loop, both because this driver is one
//! thread in virtual time: client commands go to the core directly at the tick
//! boundary ([`InLoop::command`], with the core's verdict at once) instead of
//! through the command ring, and reads are not bounded per tick (a read costs
//! no real time here). Drive events stay queued in the core for the caller
//! ([`Core::pop_drive_event`]).

use crate::can::{CanTransport, Frame, MemBus, MemEndpoint};
use crate::config::Config;
use crate::daemon::cycle::{Cycle, CycleMode};
use crate::daemon::host::rings::{HostEnds, Rings};
use crate::daemon::host::task::LoopBody;
use crate::daemon::host::EStopLine;
use crate::daemon::{Command, CommandError, Core, Record};
use crate::sim::node::SimGripper;
use std::sync::Arc;

/// Node names on the in-memory bus.
pub const DAEMON_NODE: &str = "proxgripd";
/// Node name of the simulated gripper.
pub const GRIPPER_NODE: &str = "gripper";

/// The simulated gripper's half of a period, between the loop body's
/// `begin` and `finish` (one thread): it takes the frames that arrived on
/// `ep` (each shown to `seen`) and sends its drives' answers, then samples
/// (in SYNC mode at the SYNC it received, if any; else at `now`) and sends
/// the samples and what its drives answered since.
pub fn gripper_period(
    gripper: &mut SimGripper,
    ep: &mut impl CanTransport,
    now: u64,
    sync: bool,
    seen: &mut dyn FnMut(&Frame),
) {
    while let Ok(Some(f)) = ep.try_recv() {
        seen(&f);
        gripper.handle_frame(now, &f);
    }
    gripper.drain_drive_frames(|f| {
        let _ = ep.try_send(f);
    });
    let sample_at = if sync { gripper.take_sync() } else { Some(now) };
    if let Some(at) = sample_at {
        for f in gripper.tick(at).iter().flatten() {
            let _ = ep.try_send(f);
        }
        gripper.drain_drive_frames(|f| {
            let _ = ep.try_send(f);
        });
    }
}

/// Telemetry records between two periods at most: one per [`InLoop::step`],
/// drained by it.
const RECORD_RING: usize = 4;

/// A daemon and a simulated gripper on one in-memory bus.
pub struct InLoop {
    /// The bus (fault injection, clock).
    pub bus: MemBus,
    /// The RT loop's body on the daemon's endpoint.
    body: LoopBody<MemEndpoint>,
    /// The other ends of its rings (the records come back here).
    host: HostEnds,
    gripper_ep: MemEndpoint,
    /// The daemon core under test.
    pub core: Core,
    /// The simulated gripper.
    pub gripper: SimGripper,
    /// The daemon's cycle (SYNC mode).
    pub cycle: Cycle,
    now_ns: u64,
    period_ns: u64,
    tick: u64,
}

impl InLoop {
    /// A fresh pair for a validated configuration; time starts at 1 s.
    pub fn new(cfg: &Config) -> Self {
        let bus = MemBus::with_seed(cfg.sensor.noise_seed);
        let daemon_ep = bus.endpoint(DAEMON_NODE);
        let gripper_ep = bus.endpoint(GRIPPER_NODE);
        let (rt, host) = Rings {
            telemetry: RECORD_RING,
            can_frames: 0,
            drive_events: false,
            estop: Arc::new(EStopLine::default()),
        }
        .split();
        Self {
            bus,
            body: LoopBody::new(daemon_ep, rt).unbounded(),
            host,
            gripper_ep,
            core: Core::new(cfg),
            gripper: SimGripper::new(cfg),
            cycle: Cycle::for_config(&cfg.cycle, &cfg.can, &cfg.drive),
            now_ns: 1_000_000_000,
            period_ns: cfg.period_ns(),
            tick: 0,
        }
    }

    /// Virtual time [ns].
    pub fn now_ns(&self) -> u64 {
        self.now_ns
    }

    /// Queues a client command at the current tick boundary.
    pub fn command(&mut self, cmd: Command) -> Result<(), CommandError> {
        self.core.handle_command(self.now_ns, cmd)
    }

    /// One control period: the loop body's `begin`, the simulated gripper
    /// (it takes the commands that arrived and ticks: plant up to t, samples
    /// out, on the SYNC in SYNC mode), then the body's `finish`.
    pub fn step(&mut self) -> Record {
        self.now_ns += self.period_ns;
        let now = self.now_ns;
        self.bus.set_now(now);
        let sync = self.cycle.mode() == CycleMode::Sync;
        // No orderly stop is ever asked for here, so `begin` never ends the tick.
        let _ = self.body.begin(&mut self.core, &mut self.cycle, now);
        gripper_period(
            &mut self.gripper,
            &mut self.gripper_ep,
            now,
            sync,
            &mut |_| {},
        );
        let _ = self.body.finish(&mut self.core, &mut self.cycle, self.tick);
        self.tick += 1;
        while self.host.snap_rx.pop().is_ok() {}
        // `finish` publishes exactly one record, into a ring drained here
        // every period: it is always there.
        self.host.telem_rx.pop().unwrap_or_default()
    }
    /// Steps until `done` holds or `max_steps` ran; returns the steps taken.
    pub fn run_until(
        &mut self,
        max_steps: u64,
        mut done: impl FnMut(&Self, &Record) -> bool,
    ) -> u64 {
        for i in 1..=max_steps {
            let r = self.step();
            if done(self, &r) {
                return i;
            }
        }
        max_steps
    }
}
