//! Daemon core and simulated gripper connected through the in-memory bus,
//! in deterministic virtual time: every frame is really encoded, sent,
//! (optionally) faulted, received and decoded.
//!
//! Per period at time t, free-running: the bus clock moves to t; the
//! simulated gripper takes the commands that arrived and ticks (plant up to
//! t, samples out); the daemon takes the samples, its queued commands, and
//! ticks (commands out).
//!
//! In `[cycle] mode = "sync"` the daemon first reads what is waiting and
//! sends the SYNC, the gripper samples on it, and the daemon waits for the
//! cycle's inputs through the bus's virtual-time wait (the bus clock moves
//! to a delayed frame or to the deadline), then ticks at that time — the
//! same read path ([`crate::daemon::runtime::receive`]) as the RT loop.

use crate::can::{CanTransport, MemBus, MemEndpoint};
use crate::config::Config;
use crate::daemon::cycle::{Cycle, CycleMode};
use crate::daemon::runtime::receive;
use crate::daemon::{Command, CommandError, Core, Record};
use crate::sim::node::SimGripper;

/// Node names on the in-memory bus.
pub const DAEMON_NODE: &str = "proxgripd";
/// Node name of the simulated gripper.
pub const GRIPPER_NODE: &str = "gripper";

/// A daemon and a simulated gripper on one in-memory bus.
pub struct InLoop {
    /// The bus (fault injection, clock).
    pub bus: MemBus,
    daemon_ep: MemEndpoint,
    gripper_ep: MemEndpoint,
    /// The daemon core under test.
    pub core: Core,
    /// The simulated gripper.
    pub gripper: SimGripper,
    /// The daemon's cycle (SYNC mode).
    pub cycle: Cycle,
    now_ns: u64,
    period_ns: u64,
}

impl InLoop {
    /// A fresh pair for a validated configuration; time starts at 1 s.
    pub fn new(cfg: &Config) -> Self {
        let bus = MemBus::with_seed(cfg.sensor.noise_seed);
        let daemon_ep = bus.endpoint(DAEMON_NODE);
        let gripper_ep = bus.endpoint(GRIPPER_NODE);
        Self {
            bus,
            daemon_ep,
            gripper_ep,
            core: Core::new(cfg),
            gripper: SimGripper::new(cfg),
            cycle: Cycle::for_config(&cfg.cycle, &cfg.can, &cfg.drive),
            now_ns: 1_000_000_000,
            period_ns: (cfg.control.period * 1e9).round() as u64,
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

    /// One control period.
    pub fn step(&mut self) -> Record {
        self.now_ns += self.period_ns;
        let now = self.now_ns;
        self.bus.set_now(now);
        let sync = self.cycle.mode() == CycleMode::Sync;
        let mut budget = usize::MAX;
        if sync {
            receive(
                &mut self.daemon_ep,
                &mut self.core,
                &mut self.cycle,
                now,
                &mut budget,
                false,
                &mut |_| {},
            );
            if let Some(f) = self.cycle.open(self.bus.now()) {
                let _ = self.daemon_ep.try_send(&f);
            }
        }
        while let Ok(Some(f)) = self.gripper_ep.try_recv() {
            self.gripper.handle_frame(now, &f);
        }
        let ep = &mut self.gripper_ep;
        self.gripper.drain_drive_frames(|f| {
            let _ = ep.try_send(f);
        });
        let sample_at = if sync {
            self.gripper.take_sync()
        } else {
            Some(now)
        };
        if let Some(at) = sample_at {
            for f in self.gripper.tick(at).iter().flatten() {
                let _ = self.gripper_ep.try_send(f);
            }
            let ep = &mut self.gripper_ep;
            self.gripper.drain_drive_frames(|f| {
                let _ = ep.try_send(f);
            });
        }
        receive(
            &mut self.daemon_ep,
            &mut self.core,
            &mut self.cycle,
            now,
            &mut budget,
            sync,
            &mut |_| {},
        );
        let t = if sync {
            self.cycle.close();
            self.bus.now().max(now)
        } else {
            now
        };
        self.core.handle_bus_state(self.daemon_ep.bus_state());
        let (frames, rec) = self.core.tick(t);
        for f in frames.iter() {
            let _ = self.daemon_ep.try_send(f);
        }
        rec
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
