//! A simulated MIT-mode actuator as a sans-IO node: frames in, frames out,
//! time passed in. Its inner impedance loop computes the torque
//! `K_p (p_des − θ) + K_d (v_des − ω) + t_ff` at its own rate (default
//! 10 kHz) on a rotor with inertia and viscous friction. An optional CAN
//! timeout (no command for that long: out of motor mode, zero torque) and
//! fault injection (no reply, an error byte, a temperature) are built in.

use super::{MitCodec, MitCommand, MitIncoming, MitReply, Special};
use crate::can::Frame;
use crate::drive::TxFrames;

/// Injected faults.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MitSimFaults {
    /// Never reply.
    pub no_reply: bool,
    /// Error byte sent in every reply (0 = none).
    pub error_byte: u8,
    /// Temperature override [°C].
    pub temperature_c: Option<u8>,
}

/// The simulated actuator.
#[derive(Debug, Clone)]
pub struct MitSimActuator {
    codec: MitCodec,
    /// Rotor inertia at the output [kg·m²].
    pub inertia: f64,
    /// Viscous friction [N·m·s/rad].
    pub friction: f64,
    /// External stiffness pulling θ to 0 [N·m/rad] (a stand-in load).
    pub load_stiffness: f64,
    /// Inner loop period [ns].
    pub inner_period_ns: u64,
    /// CAN timeout [ns]; 0 = none (as in many firmwares).
    pub can_timeout_ns: u64,
    /// Injected faults.
    pub faults: MitSimFaults,
    motor_mode: bool,
    theta: f64,
    omega: f64,
    zero: f64,
    cmd: MitCommand,
    last_cmd_ns: u64,
    now_ns: u64,
    torque: f64,
    /// Commands received in motor mode.
    pub commands: u64,
    /// Times the CAN timeout dropped motor mode.
    pub timeouts: u64,
    /// The mechanics are outside (a gripper plant): θ, ω come from
    /// [`Self::set_actual`] and are not integrated here.
    external: bool,
}

const ZERO_CMD: MitCommand = MitCommand {
    p_des: 0.0,
    v_des: 0.0,
    kp: 0.0,
    kd: 0.0,
    t_ff: 0.0,
};

impl MitSimActuator {
    /// An actuator answering like `codec` describes, at rest at θ = 0.
    pub fn new(codec: MitCodec) -> Self {
        Self {
            codec,
            inertia: 1e-4,
            friction: 1e-3,
            load_stiffness: 0.0,
            inner_period_ns: 100_000,
            can_timeout_ns: 0,
            faults: MitSimFaults::default(),
            motor_mode: false,
            theta: 0.0,
            omega: 0.0,
            zero: 0.0,
            cmd: ZERO_CMD,
            last_cmd_ns: 0,
            now_ns: 0,
            torque: 0.0,
            commands: 0,
            timeouts: 0,
            external: false,
        }
    }

    /// The actuator of a mechanism simulated elsewhere: its inner loop
    /// computes the torque from the θ, ω given by [`Self::set_actual`].
    pub fn with_external_plant(mut self) -> Self {
        self.external = true;
        self
    }

    /// Output angle [rad] and speed [rad/s] of the external plant now.
    pub fn set_actual(&mut self, theta: f64, omega: f64) {
        self.theta = theta;
        self.omega = omega;
    }

    /// In motor mode (power stage on).
    pub fn motor_mode(&self) -> bool {
        self.motor_mode
    }

    /// Output angle relative to the zero [rad].
    pub fn position(&self) -> f64 {
        self.theta - self.zero
    }

    /// Torque applied in the last inner step [N·m].
    pub fn torque(&self) -> f64 {
        self.torque
    }

    /// Integrate up to `now_ns` with the inner loop.
    pub fn advance(&mut self, now_ns: u64) {
        // A zero period would never advance: treat it as 10 kHz.
        let period = if self.inner_period_ns == 0 {
            100_000
        } else {
            self.inner_period_ns
        };
        while self.now_ns + period <= now_ns {
            self.now_ns += period;
            if self.motor_mode
                && self.can_timeout_ns > 0
                && self.now_ns.saturating_sub(self.last_cmd_ns) > self.can_timeout_ns
            {
                self.motor_mode = false;
                self.timeouts += 1;
            }
            let c = &self.cmd;
            let t_max = self.codec.ranges.t_max;
            self.torque = if self.motor_mode {
                (c.kp * (c.p_des - self.position()) + c.kd * (c.v_des - self.omega) + c.t_ff)
                    .clamp(-t_max, t_max)
            } else {
                0.0
            };
            if self.external {
                continue;
            }
            let dt = period as f64 * 1e-9;
            let acc = (self.torque - self.friction * self.omega - self.load_stiffness * self.theta)
                / self.inertia;
            // Semi-implicit Euler: stable for the stiff gains MIT allows.
            self.omega += acc * dt;
            self.theta += self.omega * dt;
        }
    }

    /// Handle one frame received at `now_ns`; a reply goes into `tx`.
    pub fn on_frame(&mut self, now_ns: u64, f: &Frame, tx: &mut TxFrames) {
        self.advance(now_ns);
        let Ok(incoming) = self.codec.decode_command(f) else {
            return;
        };
        match incoming {
            MitIncoming::Special(Special::EnterMotorMode) => {
                self.motor_mode = true;
                self.cmd = ZERO_CMD;
                self.last_cmd_ns = now_ns;
            }
            MitIncoming::Special(Special::ExitMotorMode) => self.motor_mode = false,
            MitIncoming::Special(Special::SetZero) => self.zero = self.theta,
            MitIncoming::Command(c) => {
                if self.motor_mode {
                    self.cmd = c;
                    self.last_cmd_ns = now_ns;
                    self.commands += 1;
                }
            }
        }
        if self.faults.no_reply {
            return;
        }
        let g = self.codec.ranges;
        let r = MitReply {
            id: self.codec.node_id,
            position: self.position().clamp(-g.p_max, g.p_max),
            velocity: self.omega.clamp(-g.v_max, g.v_max),
            torque: self.torque,
            temperature_c: Some(self.faults.temperature_c.unwrap_or(35)),
            error: Some(self.faults.error_byte),
        };
        if let Ok(f) = self.codec.encode_reply(&r) {
            tx.push(f);
        }
    }
}
