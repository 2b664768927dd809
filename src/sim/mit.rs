//! The simulated gripper's finger drives as MIT-mode actuators
//! (`[drive] protocol = "mit"`): two [`MitSimActuator`]s coupled to the
//! plant.
//!
//! A command frame is taken at its arrival: the plant has been integrated
//! to that instant with the torque in effect, its θ, ω (through
//! `[drive.transmission]`) feed the actuator's inner loop, the actuator
//! replies at once with that state, and its new torque acts on the plant
//! until the next command.

use crate::can::Frame;
use crate::drive::mit::sim::MitSimActuator;
use crate::drive::mit::{MitCodec, MitConfig};
use crate::drive::{DriveTransmission, TxFrames};

/// Two simulated MIT actuators behind the plant.
#[derive(Debug, Clone)]
pub struct SimMit {
    /// Finger j's actuator (j = 0 right, 1 left).
    pub actuators: [MitSimActuator; 2],
    trans: [DriveTransmission; 2],
    out: TxFrames,
    /// Replies suppressed (`sim.faults.feedback_silent`).
    pub silent: [bool; 2],
}

impl SimMit {
    /// The actuators of a validated `[drive.mit]` on `trans`; `None` if
    /// its ranges are invalid.
    pub fn new(cfg: &MitConfig, trans: [DriveTransmission; 2]) -> Option<Self> {
        let ranges = cfg.ranges().ok()?;
        Some(Self {
            actuators: cfg.node_ids.map(|n| {
                MitSimActuator::new(MitCodec::new(n, cfg.reply_id, ranges)).with_external_plant()
            }),
            trans,
            out: TxFrames::new(),
            silent: [false; 2],
        })
    }

    /// A frame from the bus at `now_ns`, the plant at that instant (`x`, `v`).
    pub fn handle_frame(&mut self, now_ns: u64, frame: &Frame, x: [f64; 2], v: [f64; 2]) {
        for j in 0..2 {
            let a = &mut self.actuators[j];
            a.set_actual(
                self.trans[j].position_to_angle(x[j]),
                self.trans[j].velocity_to_angular(v[j]),
            );
            let mut tx = TxFrames::new();
            a.on_frame(now_ns, frame, &mut tx);
            if !self.silent[j] {
                tx.iter().for_each(|f| {
                    self.out.push(*f);
                });
            }
        }
    }

    /// The fingertip force actuator j applies now [N] and whether it is
    /// out of motor mode (dynamic braking).
    pub fn force(&self, j: usize) -> (f64, bool) {
        let a = &self.actuators[j];
        (self.trans[j].torque_to_force(a.torque()), !a.motor_mode())
    }

    /// Time passes: the inner loops (and their CAN timeouts) run to `now_ns`.
    pub fn advance(&mut self, now_ns: u64, x: [f64; 2], v: [f64; 2]) {
        for j in 0..2 {
            let a = &mut self.actuators[j];
            a.set_actual(
                self.trans[j].position_to_angle(x[j]),
                self.trans[j].velocity_to_angular(v[j]),
            );
            a.advance(now_ns);
        }
    }

    /// Hands the queued replies to `send`.
    pub fn drain(&mut self, send: &mut impl FnMut(&Frame)) {
        self.out.iter().for_each(send);
        self.out.clear();
    }
}
