//! The loop body: one period of the daemon on the `proxgrip-rt` thread.
//!
//! [`RtTask`] owns the sans-IO [`Core`], its [`Cycle`] and a `LoopBody`
//! (the transport and the loop's ends of the rings). The body's
//! `LoopBody::begin` / `LoopBody::finish` borrow the core and cycle, so
//! the virtual-time driver ([`crate::sim::inloop`]) runs this same code on a
//! core it keeps in view, with its simulated gripper between the two halves.

use super::rings::{CycleView, LiveSnapshot};
use super::rings::{Refusal, Reply, RtEnds, TAKEN};
use crate::can::{CanTransport, Rx};
use crate::config::Config;
use crate::daemon::core::{Command, Core};
use crate::daemon::cycle::{Cycle, CycleMode};
use crate::rt::LoopControl;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use super::estop::EStopLine;

/// Reads per tick at most (data and error frames alike), so a flooded bus
/// or an error storm cannot starve the loop.
pub const MAX_RX_PER_TICK: usize = 64;
/// Periods of zero-torque commands sent on an orderly stop before the loop ends.
pub const SAFE_STOP_TICKS: u32 = 3;
/// Frames read per tick until the core is ready: the backlog queued between
/// opening the socket and the first tick is drained at once, so the streams'
/// newest frames (not stale ones) decide readiness and timeouts.
pub const MAX_RX_STARTUP: usize = 4096;
/// Snapshots are published every this many ticks (100 Hz at 1 kHz).
pub const SNAPSHOT_EVERY: u64 = 10;
/// Drive events moved from the core to the ring per tick at most.
const DRIVE_EVENTS_PER_TICK: usize = 16;

/// The daemon's loop task: the core, its cycle and the loop body. Public so
/// the zero-allocation test runs exactly this code.
pub struct RtTask<T: CanTransport> {
    pub(crate) core: Core,
    cycle: Cycle,
    body: LoopBody<T>,
}

/// Everything a period needs besides the core and its cycle: the transport,
/// the loop's ends of the rings, and the tick's bookkeeping.
pub(crate) struct LoopBody<T: CanTransport> {
    transport: T,
    ends: RtEnds,
    rx_errors: u64,
    estop_seen: u64,
    /// Safe-stop periods sent so far once `stop` was seen.
    stopping: u32,
    /// Loop time the current tick began [ns].
    now_ns: u64,
    /// Reads left in this tick's budget (shared by both phases).
    rx_left: usize,
    /// Reads per tick: once ready, and before.
    rx_budget: [usize; 2],
    /// When this tick's compute began (its inputs were in) [ns].
    inputs_ns: u64,
}

impl<T: CanTransport> RtTask<T> {
    /// A task for a validated `cfg` on `transport`, with the loop's ends of
    /// the rings.
    pub(crate) fn new(cfg: &Config, transport: T, ends: RtEnds) -> Self {
        Self {
            core: Core::new(cfg),
            cycle: Cycle::for_config(&cfg.cycle, &cfg.can, &cfg.drive),
            body: LoopBody::new(transport, ends),
        }
    }

    /// One period at loop time `now_ns`: [`Self::begin`] then [`Self::finish`].
    pub fn tick(&mut self, tick: u64, now_ns: u64) -> LoopControl {
        match self.begin(now_ns) {
            Some(done) => done,
            None => self.finish(tick),
        }
    }

    /// The top of a tick (`LoopBody::begin`). Single-threaded drivers let
    /// their simulated nodes answer the SYNC between this and [`Self::finish`].
    pub fn begin(&mut self, now_ns: u64) -> Option<LoopControl> {
        self.body.begin(&mut self.core, &mut self.cycle, now_ns)
    }

    /// The rest of a tick after [`Self::begin`] returned `None`
    /// (`LoopBody::finish`).
    pub fn finish(&mut self, tick: u64) -> LoopControl {
        self.body.finish(&mut self.core, &mut self.cycle, tick)
    }

    /// When the last tick's compute began [ns]: the wake time when
    /// free-running, the end of the input wait in SYNC mode.
    pub fn inputs_ns(&self) -> u64 {
        self.body.inputs_ns
    }

    /// The cycle (SYNC mode state and counters).
    pub fn cycle(&self) -> &Cycle {
        &self.cycle
    }

    /// The e-stop line of this task.
    pub fn estop_line(&self) -> Arc<EStopLine> {
        self.body.ends.estop.clone()
    }

    /// The core (for tests).
    pub fn core(&self) -> &Core {
        &self.core
    }

    /// The transport (for tests).
    pub fn transport_mut(&mut self) -> &mut T {
        &mut self.body.transport
    }

    #[cfg(test)]
    pub(crate) fn take_estop(&mut self, now_ns: u64) -> Option<u64> {
        self.body.take_estop(&mut self.core, now_ns)
    }

    #[cfg(test)]
    pub(crate) fn ack_estop(&self, taken: Option<u64>) {
        self.body.ack_estop(taken)
    }
}

impl<T: CanTransport> LoopBody<T> {
    pub(crate) fn new(transport: T, ends: RtEnds) -> Self {
        Self {
            transport,
            ends,
            rx_errors: 0,
            estop_seen: 0,
            stopping: 0,
            now_ns: 0,
            rx_left: 0,
            rx_budget: [MAX_RX_PER_TICK, MAX_RX_STARTUP],
            inputs_ns: 0,
        }
    }

    /// Reads per tick without a bound: for a single-threaded driver whose
    /// reads cost no real time (the virtual-time bus).
    pub(crate) fn unbounded(mut self) -> Self {
        self.rx_budget = [usize::MAX; 2];
        self
    }

    /// The top of a tick: an orderly stop first (`Some`: the tick is done;
    /// an e-stop posted now is still taken). In SYNC mode then: read what
    /// is waiting (it belongs to earlier cycles) and send this cycle's SYNC.
    /// The e-stop line is read in [`Self::finish`], after the command queue
    /// and right before the core's tick, the first point where frames leave.
    pub(crate) fn begin(
        &mut self,
        core: &mut Core,
        cycle: &mut Cycle,
        now_ns: u64,
    ) -> Option<LoopControl> {
        if self.stopping > 0 || self.ends.stop.load(Ordering::Relaxed) {
            self.inputs_ns = now_ns;
            let taken = self.take_estop(core, now_ns);
            let c = self.safe_stop_tick(core, cycle, now_ns);
            self.ack_estop(taken);
            return Some(c);
        }
        self.now_ns = now_ns;
        self.rx_left = self.rx_budget[usize::from(!core.ready())];
        if cycle.mode() == CycleMode::Sync {
            self.read(core, cycle, false);
            let sync_ns = self.transport.now_ns().max(now_ns);
            if let Some(f) = cycle.open(sync_ns) {
                // Backpressure and bus-off are counted by the transport.
                if self.transport.try_send(&f).is_ok() {
                    self.ends.log_can(f, true, now_ns);
                }
                self.transport.flush();
            }
        }
        None
    }

    fn read(&mut self, core: &mut Core, cycle: &mut Cycle, wait: bool) {
        let now = self.now_ns;
        let ends = &mut self.ends;
        let errors = receive(
            &mut self.transport,
            core,
            cycle,
            now,
            &mut self.rx_left,
            wait,
            &mut |f| ends.log_can(*f, false, now),
        );
        self.rx_errors += errors;
    }

    /// The rest of a tick after [`Self::begin`] returned `None`: receive
    /// (SYNC mode: wait for this cycle's inputs), queued commands, the core's
    /// tick at the time the inputs were in, and the frames it sends.
    pub(crate) fn finish(&mut self, core: &mut Core, cycle: &mut Cycle, tick: u64) -> LoopControl {
        let sync = cycle.mode() == CycleMode::Sync;
        self.read(core, cycle, sync);
        let now_ns = if sync {
            cycle.close();
            // The tick runs when the inputs are in: its timeouts, records
            // and command deadlines are judged at that time.
            self.transport.now_ns().max(self.now_ns)
        } else {
            self.now_ns
        };
        self.inputs_ns = now_ns;
        core.handle_bus_state(self.transport.bus_state());
        while let Ok(req) = self.ends.cmd_rx.pop() {
            // Executed only if the client still waits for it: the claim
            // (a compare-exchange against the client's abandon) decides, so
            // a request the client was told "timeout" never runs late, also
            // when this thread was preempted past the deadline.
            let claimed = self
                .ends
                .claim
                .compare_exchange(
                    req.seq,
                    req.seq | TAKEN,
                    Ordering::AcqRel,
                    Ordering::Acquire,
                )
                .is_ok();
            // The deadline against loop time (sans-IO: virtual in tests); a
            // preemption past it is covered by the claim.
            let result = if !claimed || now_ns > req.deadline_ns {
                core.note_expired();
                Err(Refusal::Expired)
            } else {
                core.handle_command(now_ns, req.cmd)
                    .map_err(Refusal::Rejected)
            };
            let _ = self.ends.reply_tx.push(Reply {
                seq: req.seq,
                result,
            });
        }
        // The e-stop line after the queue and right before the tick that
        // produces the frames: a `clear` queued in the same tick can never
        // undo it, and the latency is the same (frames only leave below).
        let taken = self.take_estop(core, now_ns);
        let (frames, rec) = core.tick(now_ns);
        for f in frames.iter() {
            // Backpressure and bus-off are counted by the transport; never retry here.
            if self.transport.try_send(f).is_ok() {
                self.ends.log_can(*f, true, now_ns);
            }
        }
        if !sync {
            // In SYNC mode the commands ride with the next SYNC's wake-up:
            // the nodes act on them at that SYNC, and the in-process link
            // saves one wake-up of its peer per period.
            self.transport.flush();
        }
        self.ends.publish(rec);
        self.move_drive_events(core);
        self.ack_estop(taken);
        if tick.is_multiple_of(SNAPSHOT_EVERY) {
            let _ = self.ends.snap_tx.push(LiveSnapshot {
                core: core.snapshot(),
                transport: self.transport.stats(),
                rx_errors: self.rx_errors,
                cycle: CycleView::of(cycle.mode(), cycle.counters()),
            });
        }
        LoopControl::Continue
    }

    /// Moves the drive backends' queued events to the housekeeping ring
    /// (copies; a full ring counts the loss). Bounded per tick.
    fn move_drive_events(&mut self, core: &mut Core) {
        let Some(tx) = &mut self.ends.drive_events_tx else {
            return;
        };
        for _ in 0..DRIVE_EVENTS_PER_TICK {
            let Some(e) = core.pop_drive_event() else {
                break;
            };
            if tx.push(e).is_err() {
                self.ends
                    .drive_events_dropped
                    .fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Latches an e-stop posted on the line (API) or signalled (SIGUSR1);
    /// returns the post to acknowledge once this tick's record is published
    /// (so housekeeping never sees "taken" without the record that shows it).
    fn take_estop(&mut self, core: &mut Core, now_ns: u64) -> Option<u64> {
        let (posted, signalled) = self.ends.estop.take();
        if posted != self.estop_seen || signalled {
            let _ = core.handle_command(now_ns, Command::EStop);
            self.estop_seen = posted;
            return Some(posted);
        }
        None
    }

    fn ack_estop(&self, taken: Option<u64>) {
        if let Some(seq) = taken {
            self.ends.estop.ack(seq);
        }
    }

    /// An orderly stop: zero-torque, disabled commands for
    /// [`SAFE_STOP_TICKS`] periods, then the loop ends. Each period still
    /// publishes a record, so an e-stop taken now reaches the latch file.
    fn safe_stop_tick(&mut self, core: &mut Core, cycle: &mut Cycle, now_ns: u64) -> LoopControl {
        let (frames, rec) = core.safe_stop(now_ns);
        for f in frames.iter() {
            if self.transport.try_send(f).is_ok() {
                self.ends.log_can(*f, true, now_ns);
            }
        }
        if core.drives_need_sync() && cycle.mode() == CycleMode::Sync {
            // A CiA 402 drive acts on its RPDO at the next SYNC: without it
            // the disable would wait for the drive's own RPDO timeout.
            cycle.close();
            if let Some(f) = cycle.open(now_ns) {
                if self.transport.try_send(&f).is_ok() {
                    self.ends.log_can(f, true, now_ns);
                }
            }
        }
        self.ends.publish(rec);
        self.transport.flush();
        self.stopping += 1;
        if self.stopping >= SAFE_STOP_TICKS {
            LoopControl::Stop
        } else {
            LoopControl::Continue
        }
    }
}

/// Reads from `transport` into `core` within the budget `rx_left` (every
/// `recv` call counts: data, error, empty), until nothing is waiting — or,
/// with `wait` (SYNC mode), until `cycle`'s inputs are in or its deadline
/// passed, sleeping in [`CanTransport::wait_readable`] in between (bounded
/// by the deadline: never a spin). Frames go to [`Core::handle_frame`] with
/// loop time `now_ns` (and, while waiting, to [`Cycle::note`]). Returns the
/// receive errors seen. `LoopBody` reads through this.
#[allow(clippy::too_many_arguments)]
pub fn receive<T: CanTransport>(
    transport: &mut T,
    core: &mut Core,
    cycle: &mut Cycle,
    now_ns: u64,
    rx_left: &mut usize,
    wait: bool,
    on_frame: &mut impl FnMut(&crate::can::Frame),
) -> u64 {
    let deadline = cycle.deadline_ns();
    let mut waited_out = !wait;
    while *rx_left > 0 {
        *rx_left -= 1;
        match transport.recv() {
            Ok(Rx::Data(f)) => {
                core.handle_frame(now_ns, &f);
                on_frame(&f);
                if wait {
                    cycle.note(&f);
                }
            }
            Ok(Rx::Error) => {} // bus state and counters updated; read on
            Ok(Rx::Empty) => {
                if waited_out || cycle.complete() {
                    break;
                }
                match transport.wait_readable(deadline) {
                    Ok(true) => waited_out = transport.now_ns() >= deadline,
                    Ok(false) => break,
                    Err(_) => return 1,
                }
            }
            Err(_) => return 1,
        }
    }
    0
}
