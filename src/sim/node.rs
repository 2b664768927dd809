//! The simulated gripper as bus nodes: two motor drives and two fingertip
//! sensor boards around the [`Plant`], speaking the DBC frames.
//!
//! Sans-IO like the daemon core: [`SimGripper::handle_frame`] takes motor
//! commands, [`SimGripper::tick`] integrates the plant up to `now` with the
//! commands held and returns the sensor and feedback frames. The same node
//! runs in virtual time (tests, `proxgripd --sim`) and on vcan0
//! (`proxgrip-sim run`).
//!
//! Each drive has a command watchdog like a real drive: without a valid
//! command for `can.command_watchdog_ms` it applies zero torque and sets
//! `WatchdogTripped`; it resumes only after valid commands with an Enable
//! 0 → 1 edge. Drives power up tripped.

pub use super::config::{limits, SimFaults, SimFaultsError};
use crate::can::codec::{DriveMode, DriveStatus, MotorCommand, MotorFeedback, SensorSample};
use crate::can::spec::{FB_POSITION, FB_VELOCITY, SENSOR_RLI_LN};
use crate::can::{Codec, E2eMonitor, Finger, Frame, Message};
use crate::config::Config;
use crate::drive::DriveProtocol;
use crate::plant::{Plant, SensorReading};
use crate::sim::cia402::SimCia402;
use crate::sim::mit::SimMit;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// Counters of the simulated nodes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NodeCounters {
    /// Valid commands received.
    pub commands: u64,
    /// Frames rejected by the drives' decoder (CRC, counter, DLC…).
    pub rejected: u64,
    /// Watchdog trips (rising edges).
    pub watchdog_trips: u64,
}

/// The error byte a simulated MIT actuator reports while
/// `sim.faults.drive_fault` is set for it (any non-zero byte is a fault).
pub const MIT_INJECTED_ERROR: u8 = 2;

/// Two drives and two sensor boards.
#[derive(Debug, Clone)]
pub struct SimGripper {
    plant: Plant,
    plant_init: Plant,
    codec: Codec,
    e2e: E2eMonitor,
    command: [Option<(MotorCommand, u64)>; 2],
    tripped: [bool; 2],
    armed: [bool; 2],
    watchdog_ns: u64,
    hold_open: [f64; 2],
    hold_gains: (f64, f64, f64),
    brake_damping: f64,
    braking: [bool; 2],
    last_ns: Option<u64>,
    tx_counter: [u8; 4],
    /// Last applied motor forces [N].
    applied: [f64; 2],
    counters: NodeCounters,
    last_reading: SensorReading,
    faults: SimFaults,
    rng: Pcg64,
    burst_left: u32,
    ticks: u64,
    feedback_divider: u32,
    /// SYNC COB-ID in `[cycle] mode = "sync"`: the nodes sample on SYNC.
    sync_cob_id: Option<u16>,
    /// Receive time of a SYNC not yet answered [ns].
    pending_sync: Option<u64>,
    syncs: u64,
    /// `[drive] protocol = "cia402"`: the drives are CiA 402 nodes.
    cia: Option<SimCia402>,
    /// `[drive] protocol = "mit"`: the drives are MIT actuators.
    mit: Option<SimMit>,
}

impl SimGripper {
    /// The gripper of a validated configuration, fingers open, drives tripped
    /// until the first command (as after power-up).
    pub fn new(cfg: &Config) -> Self {
        let s = &cfg.safety;
        let mut g = Self {
            plant: Plant::new(cfg),
            plant_init: Plant::new(cfg),
            codec: Codec::from_config(&cfg.can),
            e2e: E2eMonitor::new(),
            command: [None; 2],
            tripped: [true; 2],
            armed: [false; 2],
            watchdog_ns: (cfg.can.command_watchdog_ms * 1e6) as u64,
            hold_open: cfg.gripper.x_init,
            hold_gains: (s.hold_kp, s.hold_kd, s.hold_force_limit),
            brake_damping: cfg.sim.brake_damping,
            braking: [true; 2],
            last_ns: None,
            tx_counter: [0; 4],
            applied: [0.0; 2],
            counters: NodeCounters::default(),
            last_reading: SensorReading::default(),
            faults: SimFaults::default(),
            rng: Pcg64::seed_from_u64(cfg.sensor.noise_seed ^ 0x5eed),
            burst_left: 0,
            ticks: 0,
            feedback_divider: 1,
            sync_cob_id: (cfg.cycle.mode == crate::daemon::cycle::CycleMode::Sync)
                .then_some(cfg.cycle.sync_cob_id),
            pending_sync: None,
            syncs: 0,
            cia: match (cfg.drive.protocol, cfg.drive.cia402, cfg.drive.transmission) {
                (DriveProtocol::Cia402, Some(c), Some(t)) => Some(SimCia402::new(
                    c.node_ids,
                    cfg.sim.drive_rated_torque_nm,
                    t.fingers(),
                )),
                _ => None,
            },
            mit: match (cfg.drive.protocol, cfg.drive.mit, cfg.drive.transmission) {
                (DriveProtocol::Mit, Some(m), Some(t)) => SimMit::new(&m, t.fingers()).map(|s| {
                    s.with_timing(
                        cfg.sim.mit_inner_rate_hz,
                        (cfg.sim.mit_can_timeout_ms * 1e6).round() as u64,
                        cfg.sim.mit_bus_delay_ms.ns(),
                    )
                }),
                _ => None,
            },
        };
        // CiA 402 and MIT drives have no proxgrip watchdog handshake.
        if g.cia.is_some() || g.mit.is_some() {
            g.tripped = [false; 2];
        }
        g
    }

    /// The simulated CiA 402 drives (`[drive] protocol = "cia402"`).
    pub fn cia402(&self) -> Option<&SimCia402> {
        self.cia.as_ref()
    }

    /// The simulated CiA 402 drives, to inject pitfalls.
    pub fn cia402_mut(&mut self) -> Option<&mut SimCia402> {
        self.cia.as_mut()
    }

    /// Hands the drive nodes' own frames (CiA 402: SDO answers, boot-up,
    /// heartbeats, EMCY, TPDOs) to `send`; the driver calls it after
    /// [`Self::handle_frame`] and [`Self::tick`]. Nothing with proxgrip drives.
    pub fn drain_drive_frames(&mut self, mut send: impl FnMut(&Frame)) {
        if let Some(c) = &mut self.cia {
            c.drain(&mut send);
        }
        if let Some(m) = &mut self.mit {
            m.drain(&mut send);
        }
    }

    /// The simulated MIT actuators (`[drive] protocol = "mit"`).
    pub fn mit(&self) -> Option<&SimMit> {
        self.mit.as_ref()
    }

    /// The simulated MIT actuators, to inject faults.
    pub fn mit_mut(&mut self) -> Option<&mut SimMit> {
        self.mit.as_mut()
    }

    /// The SYNC COB-ID the nodes follow (`[cycle] mode = "sync"`), if any.
    pub fn sync_cob_id(&self) -> Option<u16> {
        self.sync_cob_id
    }

    /// The receive time [ns] of a SYNC that arrived since the last call, if
    /// one did: the driver then samples with [`Self::tick`]. Several SYNCs
    /// before one call are answered once (a node that falls behind skips).
    pub fn take_sync(&mut self) -> Option<u64> {
        self.pending_sync.take()
    }

    /// SYNCs received.
    pub fn syncs(&self) -> u64 {
        self.syncs
    }

    /// Drive feedback on every `n`-th tick only (1 = every tick, the DBC's
    /// 1 ms at 1 kHz). Sensor frames stay at every tick. `0` counts as 1.
    pub fn set_feedback_divider(&mut self, n: u32) {
        self.feedback_divider = n.max(1);
    }

    /// Puts the fingers (and the object) back where they started, at rest —
    /// an operator repositioning a gripper that left its travel range.
    pub fn reset_plant(&mut self) {
        self.plant = self.plant_init.clone();
    }

    /// Loop time of drive j's last valid command [ns].
    pub fn last_command_ns(&self, j: usize) -> Option<u64> {
        self.command[j].map(|(_, at)| at)
    }

    /// Replaces the injected faults.
    /// MIT actuators: `drive_fault[j]` turning on sets actuator j's error
    /// byte to [`MIT_INJECTED_ERROR`], turning off clears it;
    /// `drive_temperature_c[j]` overrides its reported temperature (0: none).
    pub fn set_faults(&mut self, f: SimFaults) {
        if let Some(m) = &mut self.mit {
            for j in 0..2 {
                if f.drive_fault[j] != self.faults.drive_fault[j] {
                    m.actuators[j].faults.error_byte = if f.drive_fault[j] {
                        MIT_INJECTED_ERROR
                    } else {
                        0
                    };
                }
                if f.drive_temperature_c[j] != self.faults.drive_temperature_c[j] {
                    let t = f.drive_temperature_c[j];
                    m.actuators[j].faults.temperature_c = (t != 0).then_some(t);
                }
            }
        }
        self.faults = f;
        if let Some(c) = &mut self.cia {
            c.set_link_faults(f.drive_sdo_silent, f.drive_heartbeat_silent);
        }
    }

    /// The injected faults.
    pub fn faults(&self) -> SimFaults {
        self.faults
    }

    fn sensor_dropped(&mut self) -> bool {
        if self.burst_left > 0 {
            self.burst_left -= 1;
            return true;
        }
        let p = self.faults.sensor_drop_rate;
        if p > 0.0 && self.rng.gen_bool(p.min(1.0)) {
            self.burst_left = self.faults.sensor_drop_burst;
            return true;
        }
        false
    }

    fn corrupt(&mut self, f: Option<Frame>) -> Option<Frame> {
        let p = self.faults.corrupt_rate;
        match f {
            Some(mut f) if p > 0.0 && self.rng.gen_bool(p.min(1.0)) => {
                f.data_mut()[0] ^= 0x5A;
                Some(f)
            }
            other => other,
        }
    }

    /// The plant (ground truth for tests).
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// Counters.
    pub fn counters(&self) -> NodeCounters {
        self.counters
    }

    /// Forces the drives apply now [N].
    pub fn applied(&self) -> [f64; 2] {
        self.applied
    }

    /// Whether drive j's watchdog has tripped (zero torque).
    pub fn tripped(&self, j: usize) -> bool {
        self.tripped[j]
    }

    /// Takes one frame from the bus: motor commands for the drives, and in
    /// SYNC mode the SYNC (see [`Self::take_sync`]).
    pub fn handle_frame(&mut self, now_ns: u64, frame: &Frame) {
        if let Some(id) = self
            .sync_cob_id
            .filter(|&id| u32::from(id) == frame.raw_id())
        {
            if crate::can::codec::decode_sync(id, frame).is_ok() {
                self.syncs += 1;
                self.pending_sync = Some(match frame.timestamp_ns() {
                    0 => now_ns,
                    t => t,
                });
            }
            return;
        }
        if let Some(c) = &mut self.cia {
            c.handle_frame(now_ns, frame);
            return;
        }
        if self.mit.is_some() {
            // The plant to this instant with the torque in effect, then the command.
            self.integrate(now_ns);
            let st = self.plant.state();
            if let Some(m) = &mut self.mit {
                m.silent = self.faults.feedback_silent;
                m.handle_frame(now_ns, frame, st.x, st.v);
            }
            return;
        }
        let Some(kind) = self.codec.kind_of(frame.raw_id() as u16) else {
            return;
        };
        if !matches!(kind, crate::can::MessageKind::MotorCommand(_)) {
            return;
        }
        match self.codec.decode_checked(frame, &mut self.e2e) {
            Ok(d) => {
                if let Message::MotorCommand(f, c) = d.message {
                    let j = f.index();
                    // The watchdog runs from the frame's arrival, as a real
                    // drive's does: a tick that reads its clock and then
                    // receives the frame must not date it before the bus did.
                    let at = match frame.timestamp_ns() {
                        0 => now_ns,
                        t => t,
                    };
                    self.command[j] = Some((c, at));
                    // A tripped drive resumes only on an Enable 0 → 1 edge
                    // (docs/can-protocol.md), never on a stale enabled stream.
                    if self.tripped[j] {
                        if !c.enable {
                            self.armed[j] = true;
                        } else if self.armed[j] {
                            self.tripped[j] = false;
                            self.armed[j] = false;
                        }
                    }
                    self.counters.commands += 1;
                }
            }
            Err(_) => self.counters.rejected += 1,
        }
    }

    fn force(&mut self, j: usize, now_ns: u64) -> f64 {
        let backend = self
            .cia
            .as_ref()
            .map(|c| c.force(j))
            .or_else(|| self.mit.as_ref().map(|m| m.force(j)));
        if let Some((f, off)) = backend {
            // The CiA 402 drive's or MIT actuator's torque through the
            // transmission; their own timeouts are their watchdogs.
            self.braking[j] = off && !self.faults.motor_unresponsive[j];
            return if self.faults.motor_unresponsive[j] {
                0.0
            } else {
                f
            };
        }
        let st = self.plant.state();
        let fresh = match self.command[j] {
            Some((c, at)) if now_ns.saturating_sub(at) <= self.watchdog_ns => Some(c),
            _ => None,
        };
        self.braking[j] = true;
        let Some(c) = fresh.filter(|_| !self.tripped[j]) else {
            if !self.tripped[j] {
                self.tripped[j] = true;
                self.counters.watchdog_trips += 1;
            }
            return 0.0;
        };
        if self.faults.drive_no_enable[j] {
            return 0.0; // power stage off: braking as when disabled
        }
        if self.faults.motor_unresponsive[j] {
            self.braking[j] = false; // a broken drive: the finger is limp
            return 0.0;
        }
        self.braking[j] = !(c.enable && matches!(c.mode, DriveMode::Force | DriveMode::HoldOpen));
        match (c.enable, c.mode) {
            (true, DriveMode::Force) => c.force,
            (true, DriveMode::HoldOpen) => {
                let (kp, kd, lim) = self.hold_gains;
                (-kp * (st.x[j] - self.hold_open[j]) - kd * st.v[j]).clamp(-lim, lim)
            }
            _ => 0.0,
        }
    }

    fn next_counter(&mut self, stream: usize) -> u8 {
        let c = self.tx_counter[stream];
        self.tx_counter[stream] = (c + 1) & 0x0F;
        c
    }

    /// Integrates the plant up to `now_ns` with the newest commands (and
    /// runs the drives' watchdogs) without sampling: time passing for nodes
    /// that wait for a SYNC that does not come.
    pub fn advance(&mut self, now_ns: u64) {
        self.integrate(now_ns);
        if let Some(c) = &mut self.cia {
            c.poll(now_ns);
        }
    }

    fn integrate(&mut self, now_ns: u64) {
        if self.mit.is_some() {
            self.integrate_mit(now_ns);
            return;
        }
        // A drive applies a command as soon as it arrives, so the newest one
        // acts over the whole interval since the last tick (in lockstep
        // virtual time this is exactly the offline simulator's timing).
        self.applied = [self.force(0, now_ns), self.force(1, now_ns)];
        if let Some(last) = self.last_ns {
            self.step_plant(now_ns.saturating_sub(last));
        }
        self.last_ns = Some(now_ns);
    }

    /// The plant over `dt_ns` with the forces in effect. A disabled or
    /// tripped drive shorts its windings (dynamic braking): no active
    /// torque, a passive viscous brake.
    fn step_plant(&mut self, dt_ns: u64) {
        let dt = dt_ns as f64 * 1e-9;
        if dt > 0.0 {
            let v = self.plant.state().v;
            let mut u = self.applied;
            for j in 0..2 {
                if self.braking[j] {
                    u[j] -= self.brake_damping * v[j];
                }
            }
            self.plant.step(u, dt.min(0.1));
        }
    }

    /// MIT actuators: the plant from one inner-loop step (or delayed
    /// command arrival) to the next, the actuators computing their torque
    /// at each on the plant as it is then (`sim::mit`). Of a gap longer
    /// than 0.1 s only the last 0.1 s is integrated, as with the other drives.
    fn integrate_mit(&mut self, now_ns: u64) {
        let mut t = match self.last_ns {
            Some(last) => last.max(now_ns.saturating_sub(100_000_000)),
            None => now_ns,
        };
        loop {
            let st = self.plant.state();
            if let Some(m) = &mut self.mit {
                m.advance(t, st.x, st.v);
            }
            self.applied = [self.force(0, t), self.force(1, t)];
            if t >= now_ns {
                break;
            }
            let next = self
                .mit
                .as_ref()
                .map_or(now_ns, |m| m.next_event_ns(t))
                .min(now_ns);
            self.step_plant(next - t);
            t = next;
        }
        self.last_ns = Some(now_ns);
    }

    /// Integrates the plant up to `now_ns` with the newest commands, then
    /// samples: two sensor frames and two feedback frames. Sensor
    /// `SampleTime` is `now_ns` in µs: in SYNC mode the driver passes the
    /// instant it saw the SYNC, so the sample carries the cycle's time.
    pub fn tick(&mut self, now_ns: u64) -> [Option<Frame>; 4] {
        self.integrate(now_ns);
        if let Some(c) = &mut self.cia {
            let st = self.plant.state();
            let f = self.faults;
            c.silent = f.feedback_silent;
            c.tpdo_silent = [f.drive_tpdo1_silent, f.drive_tpdo2_silent];
            c.sync(now_ns, st.x, st.v, f.drive_fault, f.drive_no_enable);
            c.poll(now_ns);
        }
        let mut r = self.plant.read_sensors();
        for j in 0..2 {
            if self.faults.sensor_stuck[j] || self.faults.rli_stuck[j] {
                r.xi[j] = self.last_reading.xi[j];
            }
            if self.faults.sensor_stuck[j] || self.faults.tof_stuck[j] {
                r.tof[j] = self.last_reading.tof[j];
            }
            if self.faults.tof_dead[j] {
                r.tof[j] = self.plant.sensor_model().tof_max();
                r.tof_below_min[j] = false;
                r.tof_out_of_range[j] = true;
            }
        }
        self.last_reading = r;
        // Like the real sensor boards and drives, clamp into what the DBC can
        // carry (RliSaturated marks the top): a finger that slides far away
        // at zero torque must not make a node fall silent.
        let (lo, hi) = (SENSOR_RLI_LN.min().exp(), SENSOR_RLI_LN.max().exp());
        for j in 0..2 {
            if r.xi[j] >= hi {
                r.rli_saturated[j] = true;
            }
            r.xi[j] = r.xi[j].clamp(lo, hi);
        }
        let mut st = self.plant.state();
        for j in 0..2 {
            st.x[j] = st.x[j].clamp(FB_POSITION.min(), FB_POSITION.max());
            st.v[j] = st.v[j].clamp(FB_VELOCITY.min(), FB_VELOCITY.max());
        }
        let feedback_due = self.ticks.is_multiple_of(u64::from(self.feedback_divider));
        self.ticks += 1;
        let mut out = [None; 4];
        for f in Finger::ALL {
            let j = f.index();
            let s = Message::SensorSample(
                f,
                SensorSample {
                    rli: r.xi[j],
                    tof: r.tof[j],
                    tof_below_min: r.tof_below_min[j],
                    tof_out_of_range: r.tof_out_of_range[j],
                    rli_saturated: r.rli_saturated[j],
                    sensor_fault: self.faults.sensor_fault_flag[j],
                    sample_time_us: (now_ns / 1000) as u16,
                },
            );
            let c = self.next_counter(j);
            let frame = self.codec.encode(&s, c).ok();
            let dropped = self.sensor_dropped();
            if !self.faults.sensor_silent[j] && !dropped {
                out[j] = self.corrupt(frame);
            }
            if !feedback_due || self.cia.is_some() || self.mit.is_some() {
                continue;
            }
            let fb = Message::MotorFeedback(
                f,
                MotorFeedback {
                    position: st.x[j],
                    velocity: st.v[j],
                    status: DriveStatus {
                        enabled: self.command[j].is_some_and(|(c, _)| c.enable)
                            && !self.tripped[j]
                            && !self.faults.drive_no_enable[j],
                        watchdog_tripped: self.tripped[j],
                        overcurrent: false,
                        fault: self.faults.drive_fault[j],
                    },
                },
            );
            let c = self.next_counter(2 + j);
            let frame = self.codec.encode(&fb, c).ok();
            if !self.faults.feedback_silent[j] {
                out[2 + j] = self.corrupt(frame);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn in_sync_mode_the_nodes_note_each_valid_sync() {
        let mut cfg = Config::default();
        cfg.cycle.mode = crate::daemon::cycle::CycleMode::Sync;
        let mut g = SimGripper::new(&cfg);
        assert_eq!(g.sync_cob_id(), Some(0x080));
        assert_eq!(g.take_sync(), None);
        let sync = Frame::new_standard(0x080, &[7])
            .unwrap()
            .with_timestamp(5_000);
        g.handle_frame(6_000, &sync);
        assert_eq!(g.take_sync(), Some(5_000), "the SYNC's own receive stamp");
        assert_eq!(g.take_sync(), None, "answered once");
        let bad = Frame::new_standard(0x080, &[1, 2]).unwrap();
        g.handle_frame(7_000, &bad);
        assert_eq!((g.take_sync(), g.syncs()), (None, 1), "DLC 2 is no SYNC");
        // Free-running nodes ignore a SYNC.
        let mut free = SimGripper::new(&Config::default());
        free.handle_frame(6_000, &sync);
        assert_eq!((free.take_sync(), free.syncs()), (None, 0));
    }

    #[test]
    fn feedback_divider_keeps_counters_contiguous() {
        let cfg = Config::default();
        let mut g = SimGripper::new(&cfg);
        g.set_feedback_divider(4);
        let codec = Codec::from_config(&cfg.can);
        let mut e2e = E2eMonitor::new();
        let (mut sensors, mut feedback) = (0, 0);
        for k in 0..40u64 {
            for f in g.tick(k * 1_000_000).iter().flatten() {
                let d = codec.decode_checked(f, &mut e2e).expect("valid frame");
                assert_eq!(d.lost, 0);
                match d.message {
                    Message::SensorSample(..) => sensors += 1,
                    Message::MotorFeedback(..) => feedback += 1,
                    _ => unreachable!(),
                }
            }
        }
        assert_eq!((sensors, feedback), (80, 20));
    }

    #[test]
    fn nodes_keep_sending_when_values_leave_the_dbc_range() {
        let mut cfg = Config::default();
        // A finger parked far outside every range: ξ ≈ 0, x beyond ±0.52 m.
        cfg.gripper.x_init = [0.9, -0.9];
        cfg.gripper.travel_min = [-1.0, -1.0];
        cfg.gripper.travel_max = [1.0, 1.0];
        let mut g = SimGripper::new(&cfg);
        let codec = Codec::from_config(&cfg.can);
        let frames = g.tick(1_000_000);
        assert!(frames.iter().all(Option::is_some), "{frames:?}");
        for f in frames.iter().flatten() {
            codec.decode(f).expect("in range");
        }
    }

    #[test]
    fn faults_parse_from_toml_and_are_bounded() {
        let f: SimFaults =
            toml::from_str("sensor_silent = [false, true]\nflood_per_s = 500.0\n").unwrap();
        assert!(f.sensor_silent[1] && f.flood_per_s == 500.0 && f.flood_id == 0x001);
        assert!(f.validate().is_ok() && f.any());
        assert!(!SimFaults::default().any());
        for bad in [
            SimFaults {
                flood_per_s: 1e6,
                ..SimFaults::default()
            },
            SimFaults {
                sensor_delay_ms: 450.0,
                sensor_jitter_ms: 60.0,
                ..SimFaults::default()
            },
            SimFaults {
                corrupt_rate: f64::NAN,
                ..SimFaults::default()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        let cfg = Config::from_toml_str("[sim.faults]\ngarbage_per_s = 10.0\n", "t").unwrap();
        assert_eq!(cfg.sim.faults.garbage_per_s, 10.0);
    }
}
