//! The simulated gripper's finger drives as CiA 402 nodes
//! (`[drive] protocol = "cia402"`): two [`SimDrive`]s coupled to the plant.
//!
//! Per SYNC, in the order a CST drive works: the plant has been integrated
//! up to the SYNC with the torque in effect; its finger positions and
//! velocities become 0x6064 / 0x606C (through `[drive.transmission]`); the
//! drive then takes the SYNC: applies the RPDO received since the last one
//! (new target torque), answers with its TPDOs, and the new torque acts on
//! the plant until the next SYNC. So a command sent after SYNC k acts from
//! SYNC k + 1: one period later than the proxgrip drives, which apply a
//! command as it arrives.

use crate::can::Frame;
use crate::drive::cia402::power::PowerState;
use crate::drive::cia402::sim::SimDrive;
use crate::drive::{DriveTransmission, TxFrames};

/// Error code the simulated drive reports for an injected drive fault
/// (`sim.faults.drive_fault`): 0x2310, continuous overcurrent.
pub const INJECTED_FAULT_CODE: u16 = 0x2310;

/// Two simulated CiA 402 drives behind the plant.
#[derive(Debug, Clone)]
pub struct SimCia402 {
    /// Finger j's drive (j = 0 right, 1 left).
    pub drives: [SimDrive; 2],
    nodes: [u8; 2],
    trans: [DriveTransmission; 2],
    out: [TxFrames; 2],
    powered: bool,
    fault_injected: [bool; 2],
    /// TPDOs suppressed (`sim.faults.feedback_silent`).
    pub silent: [bool; 2],
    /// Heartbeats (and boot-up messages) suppressed: a lost drive as its
    /// master's heartbeat consumer sees it.
    pub heartbeat_silent: [bool; 2],
    /// `[k][j]`: drive j's TPDO k + 1 suppressed, the other still sent
    /// (`sim.faults.drive_tpdo1_silent` / `drive_tpdo2_silent`).
    pub tpdo_silent: [[bool; 2]; 2],
}

impl SimCia402 {
    /// Drives `nodes` with rated torque `rated_nm` [N·m] on the fingers'
    /// transmissions `trans`.
    pub fn new(nodes: [u8; 2], rated_nm: f64, trans: [DriveTransmission; 2]) -> Self {
        let rated_mnm = (rated_nm * 1000.0).round().clamp(0.0, f64::from(u32::MAX)) as u32;
        Self {
            drives: [0, 1].map(|j| {
                let mut d = SimDrive::new(nodes[j], rated_mnm).with_external_plant();
                d.counts_per_rev = trans[j].counts_per_rev;
                d
            }),
            nodes,
            trans,
            out: [TxFrames::new(); 2],
            powered: false,
            fault_injected: [false; 2],
            silent: [false; 2],
            heartbeat_silent: [false; 2],
            tpdo_silent: [[false; 2]; 2],
        }
    }

    /// `sim.faults.drive_sdo_silent` / `drive_heartbeat_silent`.
    pub fn set_link_faults(&mut self, sdo_silent: [bool; 2], heartbeat_silent: [bool; 2]) {
        for j in 0..2 {
            self.drives[j].pitfalls.sdo_silent = sdo_silent[j];
        }
        self.heartbeat_silent = heartbeat_silent;
    }

    fn power_on(&mut self, now_ns: u64) {
        if !self.powered {
            self.powered = true;
            for j in 0..2 {
                self.drives[j].power_on(now_ns, &mut self.out[j]);
            }
        }
    }

    /// A frame from the bus (not the SYNC: see [`Self::sync`]).
    pub fn handle_frame(&mut self, now_ns: u64, frame: &Frame) {
        self.power_on(now_ns);
        for j in 0..2 {
            self.drives[j].on_frame(now_ns, frame, &mut self.out[j]);
        }
    }

    /// The fingertip force drive j applies now [N], and whether its power
    /// stage is off (the windings short: dynamic braking).
    pub fn force(&self, j: usize) -> (f64, bool) {
        let d = &self.drives[j];
        let on = d.power_state() == PowerState::OperationEnabled;
        (self.trans[j].torque_to_force(d.torque()), !on)
    }

    /// The SYNC at `now_ns`, the plant sampled at that instant (`x`, `v`
    /// [m, m/s]); `fault[j]` and `no_enable[j]` are the injected faults.
    pub fn sync(
        &mut self,
        now_ns: u64,
        x: [f64; 2],
        v: [f64; 2],
        fault: [bool; 2],
        no_enable: [bool; 2],
    ) {
        self.power_on(now_ns);
        let sync = Frame::new_standard(0x080, &[]).map(|f| f.with_timestamp(now_ns));
        for j in 0..2 {
            let d = &mut self.drives[j];
            d.pitfalls.sto_low = no_enable[j];
            if fault[j] && !self.fault_injected[j] {
                d.pitfalls.persistent_fault = true;
                d.inject_fault(INJECTED_FAULT_CODE, &mut self.out[j]);
            } else if !fault[j] && self.fault_injected[j] {
                d.clear_fault_cause();
            }
            self.fault_injected[j] = fault[j];
            // A value the wire cannot carry reads as the nearest it can.
            let counts = self.trans[j]
                .position_to_counts(x[j])
                .unwrap_or(if x[j] > 0.0 { i32::MAX } else { i32::MIN });
            let vel = self.trans[j].velocity_to_drive_velocity(v[j]).unwrap_or(0);
            d.set_actual(counts, vel);
            if let Some(f) = sync {
                d.on_frame(now_ns, &f, &mut self.out[j]);
            }
        }
    }

    /// Time passes without a SYNC: heartbeats, the drives' watchdogs.
    pub fn poll(&mut self, now_ns: u64) {
        self.power_on(now_ns);
        for j in 0..2 {
            self.drives[j].poll(now_ns, &mut self.out[j]);
        }
    }

    /// Hands every queued frame to `send` (TPDOs of a silent drive dropped).
    pub fn drain(&mut self, send: &mut impl FnMut(&Frame)) {
        for j in 0..2 {
            let n = u32::from(self.nodes[j]);
            for f in self.out[j].iter() {
                let tpdo1 = f.raw_id() == 0x180 + n;
                let tpdo2 = f.raw_id() == 0x280 + n;
                let heartbeat = f.raw_id() == 0x700 + n;
                let dropped = ((tpdo1 || tpdo2) && self.silent[j])
                    || (tpdo1 && self.tpdo_silent[0][j])
                    || (tpdo2 && self.tpdo_silent[1][j])
                    || (heartbeat && self.heartbeat_silent[j]);
                if !dropped {
                    send(f);
                }
            }
            self.out[j].clear();
        }
    }

    /// Frames lost because a drive queued more than [`crate::drive::TX_CAP`]
    /// between two drains.
    pub fn overflow(&self) -> u64 {
        self.out.iter().map(TxFrames::overflow).sum()
    }
}
