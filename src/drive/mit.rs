//! "MIT mode" actuators (CubeMars/T-Motor AK series and the many firmwares
//! with the same packing): codec, ranges per model, the torque-mode backend
//! and a simulated actuator ([`sim`]).
//!
//! Wire format (CubeMars *AK Series Actuator Driver Manual* V1.0.8, §5.3):
//!
//! - special commands, 8 bytes: `FF FF FF FF FF FF FF FC` enter motor mode,
//!   `… FD` exit motor mode, `… FE` set the current position to zero;
//! - command (master → actuator, ID = the actuator's CAN ID, DLC 8),
//!   big-endian bit packing: p_des 16 bit, v_des 12, K_p 12, K_d 12, t_ff 12;
//! - reply (actuator → master, DLC 6 or 8): byte 0 the actuator ID, position
//!   16 bit, velocity 12, current/torque 12, then (where the model sends
//!   them) temperature [°C] and an error byte.
//!
//! Each field maps linearly: `raw = (x − min) · (2^bits − 1) / (max − min)`,
//! rounded; `[min, max]` is `[−p_max, p_max]` etc., `[0, kp_max]` for the
//! gains. Unlike the vendors' example code, which clamps, this codec is
//! strict like [`crate::can::codec`]: a value outside its range is refused
//! at encode time, never clamped or wrapped, and a command whose packing
//! would equal one of the special frames is refused too. Decoding is total:
//! every bit pattern of the right shape maps into the range, and every other
//! frame is a typed [`MitDecodeError`].

pub mod sim;

use super::transmission::DriveTransmission;
use super::{
    DriveBackend, DriveCommand, DriveFault, DriveFeedback, DriveRequest, DriveState, EventQueue,
    FaultCause, Impedance, NotReady, TxFrames,
};
use crate::can::Frame;
use embedded_can::{Frame as _, Id};
use serde::{Deserialize, Serialize};

/// The ranges an actuator model maps its fields onto (symmetric for
/// position, velocity and torque; gains from zero).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MitRanges {
    /// Position range ± [rad].
    pub p_max: f64,
    /// Velocity range ± [rad/s].
    pub v_max: f64,
    /// Torque range ± [N·m].
    pub t_max: f64,
    /// K_p range 0.. [N·m/rad].
    pub kp_max: f64,
    /// K_d range 0.. [N·m·s/rad].
    pub kd_max: f64,
}

impl MitRanges {
    /// CubeMars AK80-9: the MIT range table of the *AK Series Actuator
    /// Driver Manual* V1.0.8, p. 50 (position ±12.5 rad, speed ±50 rad/s,
    /// torque ±18 N·m, K_p 0–500, K_d 0–5).
    pub const AK80_9: Self = Self {
        p_max: 12.5,
        v_max: 50.0,
        t_max: 18.0,
        kp_max: 500.0,
        kd_max: 5.0,
    };

    /// CubeMars AK60-6: same table (position ±12.5 rad, speed ±45 rad/s,
    /// torque ±15 N·m, K_p 0–500, K_d 0–5).
    pub const AK60_6: Self = Self {
        p_max: 12.5,
        v_max: 45.0,
        t_max: 15.0,
        kp_max: 500.0,
        kd_max: 5.0,
    };

    /// Every range finite and positive.
    pub fn validate(&self) -> Result<(), MitConfigError> {
        for (key, v) in [
            ("p_max", self.p_max),
            ("v_max", self.v_max),
            ("t_max", self.t_max),
            ("kp_max", self.kp_max),
            ("kd_max", self.kd_max),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(MitConfigError::Range { key, value: v });
            }
        }
        Ok(())
    }
}

/// A named actuator model with preset ranges.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum MitModel {
    /// CubeMars AK80-9.
    #[serde(rename = "ak80-9")]
    Ak80_9,
    /// CubeMars AK60-6.
    #[serde(rename = "ak60-6")]
    Ak60_6,
}

/// `[drive.mit]`: one actuator family for both fingers.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MitConfig {
    /// CAN IDs of the finger actuators, j = 0 (right) and j = 1 (left) (1..=255, distinct,
    /// neither equal to `reply_id`).
    pub node_ids: [u8; 2],
    /// A preset model, or `None` and all five ranges given.
    #[serde(default)]
    pub model: Option<MitModel>,
    /// Position range ± [rad] (custom model).
    #[serde(default)]
    pub p_max: Option<f64>,
    /// Velocity range ± [rad/s] (custom model).
    #[serde(default)]
    pub v_max: Option<f64>,
    /// Torque range ± [N·m] (custom model).
    #[serde(default)]
    pub t_max: Option<f64>,
    /// K_p range [N·m/rad] (custom model).
    #[serde(default)]
    pub kp_max: Option<f64>,
    /// K_d range [N·m·s/rad] (custom model).
    #[serde(default)]
    pub kd_max: Option<f64>,
    /// CAN ID of the replies (the master ID the firmware answers on; CubeMars
    /// and the mini-cheetah firmware use 0).
    #[serde(default)]
    pub reply_id: u16,
    /// No reply within this time in motor mode → drive fault [ms].
    pub feedback_timeout_ms: u32,
    /// Temperature above this [°C] → drive fault (models sending byte 6).
    pub max_temperature_c: u8,
    /// Run the stiffness and damping of eq. 5 on the actuator (p_des, K_p,
    /// K_d, t_ff updated every cycle, [`impedance_command`]) instead of
    /// torque mode (K_p = K_d = 0, t_ff from the force; the default).
    #[serde(default)]
    pub impedance_on_drive: bool,
    /// The actuator firmware's own CAN timeout [ms] (0 = not declared): the
    /// setting with which the actuator stops (leaves motor mode / zero
    /// torque) when no command arrives for this long, e.g. after proxgripd
    /// is killed. proxgrip cannot set or read it over the MIT protocol; it
    /// is declared here from the firmware's configuration. Required (> 0)
    /// with `impedance_on_drive`: otherwise the last spring (K_p, p_des)
    /// stays on the actuator forever after a kill -9. At most
    /// [`ACTUATOR_CAN_TIMEOUT_MAX_MS`].
    #[serde(default)]
    pub actuator_can_timeout_ms: u32,
}

/// `impedance_on_drive`: the margin above `control.force_limit` a reply's
/// torque (at the fingertip) may show before the backend gives up on-drive
/// impedance (fraction of the limit; one reply torque step is added on top).
pub const MIT_FORCE_MARGIN: f64 = 0.10;

/// Why a `[drive.mit]` section was refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum MitConfigError {
    /// Model and custom ranges mixed, or a custom model incomplete.
    #[error("drive.mit: give either model or all of p_max, v_max, t_max, kp_max, kd_max")]
    Model,
    /// A range not finite and positive.
    #[error("drive.mit.{key} = {value}: must be finite and > 0")]
    Range {
        /// Key.
        key: &'static str,
        /// Value.
        value: f64,
    },
    /// An ID outside 11 bits, a zero or repeated actuator ID, or an
    /// actuator ID equal to the reply ID.
    #[error("drive.mit.{key}: ID {value:#x} not usable (11 bits; actuator IDs 1..=255, distinct, not the reply ID)")]
    Id {
        /// Key.
        key: &'static str,
        /// Value.
        value: u16,
    },
    /// Zero timeout.
    #[error("drive.mit.feedback_timeout_ms = 0: must be > 0")]
    Timeout,
    /// The declared actuator CAN timeout is above [`ACTUATOR_CAN_TIMEOUT_MAX_MS`].
    #[error(
        "drive.mit.actuator_can_timeout_ms = {0}: must be at most {ACTUATOR_CAN_TIMEOUT_MAX_MS} ms"
    )]
    ActuatorTimeout(u32),
}

/// Longest `actuator_can_timeout_ms` [ms]: how long an actuator keeps its
/// last command (torque, or the spring with `impedance_on_drive`) after
/// proxgripd dies. The bound of the proxgrip drives' own watchdog,
/// `can.command_watchdog_ms`.
pub const ACTUATOR_CAN_TIMEOUT_MAX_MS: u32 = 1000;

impl MitConfig {
    /// The ranges in effect, validated.
    pub fn ranges(&self) -> Result<MitRanges, MitConfigError> {
        let custom = [self.p_max, self.v_max, self.t_max, self.kp_max, self.kd_max];
        let r = match (self.model, custom) {
            (Some(m), [None, None, None, None, None]) => match m {
                MitModel::Ak80_9 => MitRanges::AK80_9,
                MitModel::Ak60_6 => MitRanges::AK60_6,
            },
            (None, [Some(p_max), Some(v_max), Some(t_max), Some(kp_max), Some(kd_max)]) => {
                MitRanges {
                    p_max,
                    v_max,
                    t_max,
                    kp_max,
                    kd_max,
                }
            }
            _ => return Err(MitConfigError::Model),
        };
        r.validate()?;
        Ok(r)
    }

    /// Check the whole section.
    pub fn validate(&self) -> Result<(), MitConfigError> {
        self.ranges()?;
        let [a, b] = self.node_ids;
        for v in [a, b] {
            if v == 0 || u16::from(v) == self.reply_id {
                return Err(MitConfigError::Id {
                    key: "node_ids",
                    value: u16::from(v),
                });
            }
        }
        if a == b {
            return Err(MitConfigError::Id {
                key: "node_ids",
                value: u16::from(b),
            });
        }
        if self.reply_id > 0x7FF {
            return Err(MitConfigError::Id {
                key: "reply_id",
                value: self.reply_id,
            });
        }
        if self.feedback_timeout_ms == 0 {
            return Err(MitConfigError::Timeout);
        }
        if self.actuator_can_timeout_ms > ACTUATOR_CAN_TIMEOUT_MAX_MS {
            return Err(MitConfigError::ActuatorTimeout(
                self.actuator_can_timeout_ms,
            ));
        }
        Ok(())
    }
}

/// The three special commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Special {
    /// `FF … FC`: enter motor mode.
    EnterMotorMode = 0xFC,
    /// `FF … FD`: exit motor mode (power stage off).
    ExitMotorMode = 0xFD,
    /// `FF … FE`: set the current position to zero.
    SetZero = 0xFE,
}

impl Special {
    /// The 8 data bytes.
    pub const fn bytes(self) -> [u8; 8] {
        [0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, self as u8]
    }
}

/// One MIT command in physical units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MitCommand {
    /// Desired position [rad].
    pub p_des: f64,
    /// Desired velocity [rad/s].
    pub v_des: f64,
    /// Stiffness [N·m/rad].
    pub kp: f64,
    /// Damping [N·m·s/rad].
    pub kd: f64,
    /// Feed-forward torque [N·m].
    pub t_ff: f64,
}

/// One actuator reply in physical units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MitReply {
    /// Actuator ID (byte 0).
    pub id: u8,
    /// Position [rad].
    pub position: f64,
    /// Velocity [rad/s].
    pub velocity: f64,
    /// Torque [N·m] (current × K_t as the firmware scales it).
    pub torque: f64,
    /// Temperature [°C], if sent.
    pub temperature_c: Option<u8>,
    /// Error byte, if sent (0 = no error).
    pub error: Option<u8>,
}

/// What a command-ID frame held (the simulated actuator's view).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MitIncoming {
    /// One of the special frames.
    Special(Special),
    /// A setpoint.
    Command(MitCommand),
}

/// Why a value could not be encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum MitEncodeError {
    /// NaN or infinite.
    #[error("MIT {0}: not finite")]
    NotFinite(&'static str),
    /// Outside the model's range.
    #[error("MIT {0}: outside the configured range")]
    OutOfRange(&'static str),
    /// The packing equals a special frame (all ones but the last byte).
    #[error("MIT command packs to a special frame (every field at its maximum)")]
    SpecialCollision,
    /// A CAN ID outside 11 bits.
    #[error("MIT CAN ID {0:#x} outside 11 bits")]
    Id(u16),
}

/// Why a frame was not a valid MIT frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum MitDecodeError {
    /// Remote frame.
    #[error("remote frame on ID {0:#x}")]
    RemoteFrame(u32),
    /// Extended ID.
    #[error("extended ID {0:#x}")]
    ExtendedId(u32),
    /// Not the expected ID.
    #[error("ID {received:#x}, expected {expected:#x}")]
    WrongId {
        /// Expected.
        expected: u16,
        /// Received.
        received: u32,
    },
    /// DLC not 8 (command) or not 6/8 (reply).
    #[error("DLC {0} not valid here")]
    WrongDlc(u8),
    /// Reply byte 0 is another actuator's ID.
    #[error("reply from actuator {received}, expected {expected}")]
    WrongActuator {
        /// Expected.
        expected: u8,
        /// Received.
        received: u8,
    },
}

/// One field of the MIT layout as `docs/can/mit.dbc` states it (Motorola
/// byte order: `msb` is the DBC start bit, the most significant bit).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MitSignal {
    /// DBC signal name.
    pub name: &'static str,
    /// DBC start bit (MSB, Motorola numbering).
    pub msb: u8,
    /// Length [bit].
    pub len: u8,
    /// Physical value of raw 0.
    pub min: f64,
    /// Physical value of the largest raw value.
    pub max: f64,
    /// DBC unit.
    pub unit: &'static str,
}

impl MitSignal {
    /// Raw value from 8 data bytes, by the DBC's Motorola rule.
    pub fn extract(&self, d: &[u8; 8]) -> u32 {
        let mut v = 0u32;
        let mut bit = u32::from(self.msb);
        for _ in 0..self.len {
            let b = (d[(bit / 8) as usize] >> (bit % 8)) & 1;
            v = v << 1 | u32::from(b);
            // Motorola: next lower bit; from bit 0 of a byte to bit 7 of the next.
            bit = if bit % 8 == 0 { bit + 15 } else { bit - 1 };
        }
        v
    }
}

/// The command layout for `r` (what `docs/can/mit.dbc` says for AK80-9).
pub fn command_signals(r: &MitRanges) -> [MitSignal; 5] {
    [
        MitSignal {
            name: "PDes",
            msb: 7,
            len: 16,
            min: -r.p_max,
            max: r.p_max,
            unit: "rad",
        },
        MitSignal {
            name: "VDes",
            msb: 23,
            len: 12,
            min: -r.v_max,
            max: r.v_max,
            unit: "rad/s",
        },
        MitSignal {
            name: "Kp",
            msb: 27,
            len: 12,
            min: 0.0,
            max: r.kp_max,
            unit: "Nm/rad",
        },
        MitSignal {
            name: "Kd",
            msb: 47,
            len: 12,
            min: 0.0,
            max: r.kd_max,
            unit: "Nms/rad",
        },
        MitSignal {
            name: "TFf",
            msb: 51,
            len: 12,
            min: -r.t_max,
            max: r.t_max,
            unit: "Nm",
        },
    ]
}

/// The reply layout for `r`.
pub fn reply_signals(r: &MitRanges) -> [MitSignal; 6] {
    [
        MitSignal {
            name: "ActuatorId",
            msb: 7,
            len: 8,
            min: 0.0,
            max: 255.0,
            unit: "",
        },
        MitSignal {
            name: "Position",
            msb: 15,
            len: 16,
            min: -r.p_max,
            max: r.p_max,
            unit: "rad",
        },
        MitSignal {
            name: "Velocity",
            msb: 31,
            len: 12,
            min: -r.v_max,
            max: r.v_max,
            unit: "rad/s",
        },
        MitSignal {
            name: "Torque",
            msb: 35,
            len: 12,
            min: -r.t_max,
            max: r.t_max,
            unit: "Nm",
        },
        MitSignal {
            name: "Temperature",
            msb: 55,
            len: 8,
            min: 0.0,
            max: 255.0,
            unit: "degC",
        },
        MitSignal {
            name: "ErrorCode",
            msb: 63,
            len: 8,
            min: 0.0,
            max: 255.0,
            unit: "",
        },
    ]
}

/// Field widths.
const P_BITS: u32 = 16;
const V_BITS: u32 = 12;
const K_BITS: u32 = 12;
const T_BITS: u32 = 12;

fn to_uint(
    x: f64,
    min: f64,
    max: f64,
    bits: u32,
    name: &'static str,
) -> Result<u16, MitEncodeError> {
    if !x.is_finite() {
        return Err(MitEncodeError::NotFinite(name));
    }
    if x < min || x > max {
        return Err(MitEncodeError::OutOfRange(name));
    }
    let full = f64::from((1u32 << bits) - 1);
    // In range, so the rounded value is within 0..=full.
    Ok(((x - min) * full / (max - min)).round() as u16)
}

fn to_float(u: u16, min: f64, max: f64, bits: u32) -> f64 {
    let full = f64::from((1u32 << bits) - 1);
    f64::from(u) * (max - min) / full + min
}

/// The MIT setpoint that runs `law` (eq. 5) on the actuator through `t`,
/// as the actuator will decode it: `K_p = K_i k²/η`, `K_d = D_i k²/η`,
/// `p_des = θ(x_vj,1)`, `v_des = 0`, each taken through its wire grid
/// ([`MitCodec::quantize`]: 12 bits for the gains, so with a small lever one
/// K_p step is a large K_i step and K_p may round to 0 or well above K_i k²/η),
/// and then `t_ff = τ(force) − K_p,q (p_des,q − θ_s) − K_d,q (v_des,q − ω_s)`
/// from the sample's shaft angle `theta_s` and velocity `omega_s`. The
/// actuator's `K_p (p_des − θ) + K_d (v_des − ω) + t_ff` is then, at the
/// sample, exactly τ(u) up to t_ff's own rounding (t_max/4095), and away
/// from it `−K_i,q (x − x_v1,q) − D_i,q ẋ + …` with the quantized gains.
/// (η the same driving-direction efficiency as
/// [`DriveTransmission::force_to_torque`], so both modes command the same
/// force at the sample.) The returned t_ff is exact (not yet on its grid);
/// a value the codec cannot carry is refused, never clamped.
pub fn impedance_command(
    codec: &MitCodec,
    t: &DriveTransmission,
    law: &Impedance,
    force: f64,
    theta_s: f64,
    omega_s: f64,
) -> Result<MitCommand, MitEncodeError> {
    let k = t.lever();
    let shaft = k * k / t.efficiency;
    let q = codec.quantize(&MitCommand {
        p_des: t.position_to_angle(law.x_v1),
        v_des: 0.0,
        kp: law.k * shaft,
        kd: law.d * shaft,
        t_ff: 0.0,
    })?;
    let t_ff = t.force_to_torque(force) - q.kp * (q.p_des - theta_s) - q.kd * (q.v_des - omega_s);
    Ok(MitCommand { t_ff, ..q })
}

/// The MIT codec of one actuator: its CAN ID, reply ID and ranges.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MitCodec {
    /// Actuator CAN ID (commands are sent there; reply byte 0).
    pub node_id: u8,
    /// ID replies arrive on.
    pub reply_id: u16,
    /// Field ranges.
    pub ranges: MitRanges,
}

impl MitCodec {
    /// A codec; `ranges` should be validated.
    pub fn new(node_id: u8, reply_id: u16, ranges: MitRanges) -> Self {
        Self {
            node_id,
            reply_id,
            ranges,
        }
    }

    /// The frame of a special command.
    pub fn special(&self, s: Special) -> Result<Frame, MitEncodeError> {
        Frame::new_standard(u16::from(self.node_id), &s.bytes())
            .ok_or(MitEncodeError::Id(u16::from(self.node_id)))
    }

    /// Encode a setpoint; refuses values outside the ranges.
    pub fn encode_command(&self, c: &MitCommand) -> Result<Frame, MitEncodeError> {
        let r = &self.ranges;
        let p = to_uint(c.p_des, -r.p_max, r.p_max, P_BITS, "p_des")?;
        let v = to_uint(c.v_des, -r.v_max, r.v_max, V_BITS, "v_des")?;
        let kp = to_uint(c.kp, 0.0, r.kp_max, K_BITS, "kp")?;
        let kd = to_uint(c.kd, 0.0, r.kd_max, K_BITS, "kd")?;
        let t = to_uint(c.t_ff, -r.t_max, r.t_max, T_BITS, "t_ff")?;
        let d = [
            (p >> 8) as u8,
            (p & 0xFF) as u8,
            (v >> 4) as u8,
            (((v & 0xF) << 4) | (kp >> 8)) as u8,
            (kp & 0xFF) as u8,
            (kd >> 4) as u8,
            (((kd & 0xF) << 4) | (t >> 8)) as u8,
            (t & 0xFF) as u8,
        ];
        if d[..7].iter().all(|b| *b == 0xFF) && (0xFC..=0xFE).contains(&d[7]) {
            return Err(MitEncodeError::SpecialCollision);
        }
        Frame::new_standard(u16::from(self.node_id), &d)
            .ok_or(MitEncodeError::Id(u16::from(self.node_id)))
    }

    /// `c` as the actuator decodes it: every field through its wire grid
    /// (encode, then decode); refuses what [`Self::encode_command`] refuses.
    pub fn quantize(&self, c: &MitCommand) -> Result<MitCommand, MitEncodeError> {
        match self.decode_command(&self.encode_command(c)?) {
            Ok(MitIncoming::Command(q)) => Ok(q),
            // encode_command refuses every packing equal to a special frame.
            Ok(MitIncoming::Special(_)) | Err(_) => Err(MitEncodeError::SpecialCollision),
        }
    }

    /// Decode a frame on the command ID (the actuator's side).
    pub fn decode_command(&self, f: &Frame) -> Result<MitIncoming, MitDecodeError> {
        let d = check_frame(f, u16::from(self.node_id))?;
        if f.dlc() != 8 {
            return Err(MitDecodeError::WrongDlc(f.dlc() as u8));
        }
        if d[..7].iter().all(|b| *b == 0xFF) {
            match d[7] {
                0xFC => return Ok(MitIncoming::Special(Special::EnterMotorMode)),
                0xFD => return Ok(MitIncoming::Special(Special::ExitMotorMode)),
                0xFE => return Ok(MitIncoming::Special(Special::SetZero)),
                _ => {}
            }
        }
        let r = &self.ranges;
        let p = u16::from(d[0]) << 8 | u16::from(d[1]);
        let v = u16::from(d[2]) << 4 | u16::from(d[3] >> 4);
        let kp = u16::from(d[3] & 0xF) << 8 | u16::from(d[4]);
        let kd = u16::from(d[5]) << 4 | u16::from(d[6] >> 4);
        let t = u16::from(d[6] & 0xF) << 8 | u16::from(d[7]);
        Ok(MitIncoming::Command(MitCommand {
            p_des: to_float(p, -r.p_max, r.p_max, P_BITS),
            v_des: to_float(v, -r.v_max, r.v_max, V_BITS),
            kp: to_float(kp, 0.0, r.kp_max, K_BITS),
            kd: to_float(kd, 0.0, r.kd_max, K_BITS),
            t_ff: to_float(t, -r.t_max, r.t_max, T_BITS),
        }))
    }

    /// Encode a reply (the actuator's side); `temperature`/`error` both
    /// `Some` → DLC 8, both `None` → DLC 6.
    pub fn encode_reply(&self, r: &MitReply) -> Result<Frame, MitEncodeError> {
        let g = &self.ranges;
        let p = to_uint(r.position, -g.p_max, g.p_max, P_BITS, "position")?;
        let v = to_uint(r.velocity, -g.v_max, g.v_max, V_BITS, "velocity")?;
        let t = to_uint(r.torque, -g.t_max, g.t_max, T_BITS, "torque")?;
        let d = [
            r.id,
            (p >> 8) as u8,
            (p & 0xFF) as u8,
            (v >> 4) as u8,
            (((v & 0xF) << 4) | (t >> 8)) as u8,
            (t & 0xFF) as u8,
            r.temperature_c.unwrap_or(0),
            r.error.unwrap_or(0),
        ];
        let n = if r.temperature_c.is_some() || r.error.is_some() {
            8
        } else {
            6
        };
        Frame::new_standard(self.reply_id, &d[..n]).ok_or(MitEncodeError::Id(self.reply_id))
    }

    /// Decode a reply.
    pub fn decode_reply(&self, f: &Frame) -> Result<MitReply, MitDecodeError> {
        let d = check_frame(f, self.reply_id)?;
        let n = f.dlc();
        if n != 6 && n != 8 {
            return Err(MitDecodeError::WrongDlc(n as u8));
        }
        if d[0] != self.node_id {
            return Err(MitDecodeError::WrongActuator {
                expected: self.node_id,
                received: d[0],
            });
        }
        let g = &self.ranges;
        let p = u16::from(d[1]) << 8 | u16::from(d[2]);
        let v = u16::from(d[3]) << 4 | u16::from(d[4] >> 4);
        let t = u16::from(d[4] & 0xF) << 8 | u16::from(d[5]);
        Ok(MitReply {
            id: d[0],
            position: to_float(p, -g.p_max, g.p_max, P_BITS),
            velocity: to_float(v, -g.v_max, g.v_max, V_BITS),
            torque: to_float(t, -g.t_max, g.t_max, T_BITS),
            temperature_c: (n == 8).then_some(d[6]),
            error: (n == 8).then_some(d[7]),
        })
    }
}

fn check_frame(f: &Frame, expected: u16) -> Result<&[u8; 8], MitDecodeError> {
    if f.is_remote_frame() {
        return Err(MitDecodeError::RemoteFrame(f.raw_id()));
    }
    match f.id() {
        Id::Extended(_) => Err(MitDecodeError::ExtendedId(f.raw_id())),
        Id::Standard(s) if s.as_raw() != expected => Err(MitDecodeError::WrongId {
            expected,
            received: f.raw_id(),
        }),
        Id::Standard(_) => Ok(f.data8()),
    }
}

/// Events of the MIT backend, for a non-RT log line each.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MitEvent {
    /// Enter-motor-mode sent.
    Entering,
    /// First reply in motor mode: enabled.
    Enabled,
    /// Out of motor mode from now on (orderly stop, quick stop or fault);
    /// exit-motor-mode goes out every cycle while out.
    Exited,
    /// Fault latched.
    Fault(DriveFault),
    /// A reply that failed to decode.
    BadReply(MitDecodeError),
    /// `impedance_on_drive`: the impedance setpoint was refused by the codec
    /// (e.g. x_v1 beyond ±p_max); torque mode from now until it fits again
    /// (once per run of refusals; each refused cycle is counted).
    ImpedanceRefused(MitEncodeError),
    /// `impedance_on_drive`: a reply's torque at the fingertip was beyond
    /// `control.force_limit` plus [`MIT_FORCE_MARGIN`] (and one reply
    /// step); torque mode from now until the operator's clear (fault
    /// reset edge). Counted in [`MitDrive::force_breaches`].
    ForceBreach {
        /// The reply's force [N].
        force: f64,
    },
}

/// Frames the backend keeps track of for their answers (beyond: the
/// oldest is taken as lost, so with the feedback timeout this bounds the
/// round trip the proof of motor mode holds for: 64 ms at 1 kHz).
const IN_FLIGHT_CAP: usize = 64;

/// Send times of the frames not answered yet, oldest first. MIT replies
/// carry neither the mode nor a sequence number, but the actuator answers
/// each frame once and in order (and CAN keeps the order): a reply answers
/// the oldest frame still waiting, or a later one if that one was lost. So
/// the send time it is matched to is never later than that of the frame it
/// answers, and a match at or after the first enter proves an enter arrived.
#[derive(Debug, Clone)]
struct InFlight {
    at: [u64; IN_FLIGHT_CAP],
    head: usize,
    len: usize,
}

impl InFlight {
    const fn new() -> Self {
        Self {
            at: [0; IN_FLIGHT_CAP],
            head: 0,
            len: 0,
        }
    }

    fn pop(&mut self) {
        self.head = (self.head + 1) % IN_FLIGHT_CAP;
        self.len -= 1;
    }

    /// A frame went out at `t`.
    fn sent(&mut self, t: u64) {
        if self.len == IN_FLIGHT_CAP {
            self.pop();
        }
        self.at[(self.head + self.len) % IN_FLIGHT_CAP] = t;
        self.len += 1;
    }

    /// The send time a reply stamped `stamp` is matched to, after dropping
    /// the frames sent more than `window` before it (taken as lost: a
    /// later answer would make the match too new). `None` if no frame was
    /// waiting or all went out after `stamp` (it answers none of them).
    fn answer(&mut self, stamp: u64, window: u64) -> Option<u64> {
        while self.len > 0 && self.at[self.head].saturating_add(window) < stamp {
            self.pop();
        }
        let t = self.at[self.head];
        if self.len == 0 || t > stamp {
            return None;
        }
        self.pop();
        Some(t)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// Out of motor mode (power stage off).
    Off,
    /// Enter sent first at the given time (and every cycle since), no
    /// reply received after it yet.
    Entering { since_ns: u64 },
    /// In motor mode.
    On,
}

/// The torque-mode MIT backend of one finger: K_p = K_d = 0, t_ff from the
/// force through the transmission; enter motor mode repeated each cycle
/// until a reply that answers one (matched to the frames in flight, in
/// order); out of motor mode (before the first enter, on
/// quick stop, on every fault) exit motor mode every cycle, whatever the
/// backend believes the actuator's mode to be; a missing reply within the
/// feedback timeout is a fault.
#[derive(Debug, Clone)]
pub struct MitDrive {
    codec: MitCodec,
    trans: DriveTransmission,
    timeout_ns: u64,
    max_temp: u8,
    mode: Mode,
    fault: Option<DriveFault>,
    last_reply_ns: Option<u64>,
    /// When the last fault reset went out: until a reply stamped after it
    /// the actuator is not `Ready` (its stamp stays, so its age shows).
    reset_ns: Option<u64>,
    /// No reply within the feedback timeout as of the last poll (also out
    /// of motor mode, where it is no fault of the backend's: the core's
    /// feedback age is); never `Ready` then.
    silent: bool,
    last: Option<MitReply>,
    in_flight: InFlight,
    reset_prev: bool,
    impedance_on_drive: bool,
    /// In a run of refused impedance setpoints.
    refusing: bool,
    /// |force| a reply may show with `impedance_on_drive` [N]
    /// ([`Self::with_force_limit`]; unbounded until set).
    force_bound: f64,
    /// A reply breached `force_bound`: torque mode until the next clear.
    impedance_inhibited: bool,
    /// Queued events.
    pub events: EventQueue<MitEvent>,
    /// Replies that failed to decode.
    pub bad_replies: u64,
    /// Impedance setpoints sent (`impedance_on_drive`).
    pub impedance_commands: u64,
    /// Cycles an impedance setpoint was refused and the force went in
    /// torque mode instead.
    pub impedance_refused: u64,
    /// Replies beyond the force bound with `impedance_on_drive`
    /// ([`MitEvent::ForceBreach`]).
    pub force_breaches: u64,
}

impl MitDrive {
    /// A backend for actuator `node_id`; config and transmission validated by the caller.
    pub fn new(node_id: u8, cfg: &MitConfig, ranges: MitRanges, trans: DriveTransmission) -> Self {
        Self {
            codec: MitCodec::new(node_id, cfg.reply_id, ranges),
            trans,
            timeout_ns: u64::from(cfg.feedback_timeout_ms) * 1_000_000,
            max_temp: cfg.max_temperature_c,
            mode: Mode::Off,
            fault: None,
            last_reply_ns: None,
            reset_ns: None,
            silent: true,
            last: None,
            in_flight: InFlight::new(),
            reset_prev: false,
            impedance_on_drive: cfg.impedance_on_drive,
            refusing: false,
            force_bound: f64::INFINITY,
            impedance_inhibited: false,
            events: EventQueue::new(),
            bad_replies: 0,
            impedance_commands: 0,
            impedance_refused: 0,
            force_breaches: 0,
        }
    }

    /// With `impedance_on_drive`: every reply's torque, at the fingertip,
    /// must stay within `force_limit` (`control.force_limit` [N]) plus
    /// [`MIT_FORCE_MARGIN`] and one reply torque step (2 t_max/4095 through
    /// the transmission); a breach means the on-drive spring and damper
    /// pushed beyond what the core would ever command, and the backend goes
    /// to torque mode (the core's clamped force, K_p = K_d = 0) until the
    /// operator's clear. The daemon always sets it; unbounded otherwise.
    pub fn with_force_limit(mut self, force_limit: f64) -> Self {
        let step = self
            .trans
            .torque_to_force(2.0 * self.codec.ranges.t_max / 4095.0)
            .abs();
        self.force_bound = force_limit * (1.0 + MIT_FORCE_MARGIN) + step;
        self
    }

    /// The codec in use.
    pub fn codec(&self) -> &MitCodec {
        &self.codec
    }

    fn latch(&mut self, f: DriveFault) {
        if self.fault.is_none() {
            self.fault = Some(f);
            self.events.push(MitEvent::Fault(f));
            self.stop();
        }
    }

    /// The frame for force `force` [N] in motor mode: with
    /// `impedance_on_drive` and a law, the impedance setpoint; if the codec
    /// refuses it (never wrapped or clamped), without a law (hold, clamped
    /// force, a sample the controller did not evaluate), or after a reply
    /// beyond the force bound until the next clear, torque mode.
    fn setpoint(&mut self, force: f64, law: Option<Impedance>) -> Result<Frame, MitEncodeError> {
        // The sample the law was evaluated at is the last reply (the
        // feedback the core read this cycle).
        let at = self
            .last
            .filter(|_| self.impedance_on_drive && !self.impedance_inhibited);
        if let (Some(law), Some(r)) = (law, at) {
            match impedance_command(
                &self.codec,
                &self.trans,
                &law,
                force,
                r.position,
                r.velocity,
            )
            .and_then(|c| self.codec.encode_command(&c))
            {
                Ok(f) => {
                    self.refusing = false;
                    self.impedance_commands += 1;
                    return Ok(f);
                }
                Err(e) => {
                    self.impedance_refused += 1;
                    if !std::mem::replace(&mut self.refusing, true) {
                        self.events.push(MitEvent::ImpedanceRefused(e));
                    }
                }
            }
        }
        self.codec.encode_command(&MitCommand {
            p_des: 0.0,
            v_des: 0.0,
            kp: 0.0,
            kd: 0.0,
            t_ff: self.trans.force_to_torque(force),
        })
    }

    /// Out of motor mode: exit-motor-mode goes out from the next poll on,
    /// every cycle.
    fn stop(&mut self) {
        if self.mode != Mode::Off {
            self.events.push(MitEvent::Exited);
        }
        self.mode = Mode::Off;
    }

    /// Queue `f`, remembered as waiting for its answer.
    fn send(&mut self, now_ns: u64, tx: &mut TxFrames, f: Frame) {
        if tx.push(f) {
            self.in_flight.sent(now_ns);
        }
    }
}

impl MitDrive {
    /// A reply arrived, and after the last fault reset if there was one.
    fn heard_since_reset(&self) -> bool {
        match (self.last_reply_ns, self.reset_ns) {
            (None, _) => false,
            (Some(_), None) => true,
            (Some(t), Some(r)) => t > r,
        }
    }
}

impl DriveBackend for MitDrive {
    fn on_frame(&mut self, now_ns: u64, frame: &Frame) -> bool {
        if frame.raw_id() != u32::from(self.codec.reply_id) || frame.is_extended() {
            return false;
        }
        match self.codec.decode_reply(frame) {
            Ok(r) => {
                self.last = Some(r);
                // Unstamped frames (0) count as received now.
                let stamp = match frame.timestamp_ns() {
                    0 => now_ns,
                    t => t,
                };
                self.last_reply_ns = Some(stamp);
                // A frame unanswered for the feedback timeout is taken as
                // lost (an answer that late is stale feedback anyway).
                let answers = self.in_flight.answer(stamp, self.timeout_ns);
                if self.impedance_on_drive && self.mode == Mode::On && !self.impedance_inhibited {
                    let force = self.trans.torque_to_force(r.torque);
                    if force.is_nan() || force.abs() > self.force_bound {
                        self.impedance_inhibited = true;
                        self.force_breaches += 1;
                        self.events.push(MitEvent::ForceBreach { force });
                    }
                }
                if let Some(e) = r.error.filter(|e| *e != 0) {
                    self.latch(DriveFault {
                        cause: FaultCause::ErrorByte,
                        code: u32::from(e),
                    });
                } else if let Some(t) = r.temperature_c.filter(|t| *t > self.max_temp) {
                    self.latch(DriveFault {
                        cause: FaultCause::OverTemperature,
                        code: u32::from(t),
                    });
                } else if let Mode::Entering { since_ns } = self.mode {
                    // Only an answer to a frame from the first enter on
                    // proves an enter arrived: a reply after it may answer
                    // an exit sent before it (more than a period of delay).
                    if answers.is_some_and(|t| t >= since_ns) {
                        self.mode = Mode::On;
                        self.events.push(MitEvent::Enabled);
                    }
                }
                true
            }
            // Another actuator's reply on the shared reply ID.
            Err(MitDecodeError::WrongActuator { .. }) => false,
            Err(e) => {
                self.bad_replies += 1;
                self.events.push(MitEvent::BadReply(e));
                true
            }
        }
    }

    fn poll(&mut self, now_ns: u64, req: &DriveRequest, tx: &mut TxFrames) {
        let reset_edge = req.fault_reset && !self.reset_prev;
        self.reset_prev = req.fault_reset;
        if reset_edge {
            // The operator's clear re-arms on-drive impedance after a breach.
            self.impedance_inhibited = false;
        }
        if reset_edge && self.fault.is_some() {
            self.fault = None;
            self.reset_ns = Some(now_ns);
        }
        self.silent = self
            .last_reply_ns
            .is_none_or(|t| now_ns.saturating_sub(t) > self.timeout_ns);
        // Supervise the reply stream while the actuator should be answering.
        let waiting_since = match self.mode {
            Mode::On => self.last_reply_ns,
            Mode::Entering { since_ns } => Some(since_ns),
            Mode::Off => None,
        };
        if let Some(t) = waiting_since {
            let newest = self.last_reply_ns.unwrap_or(t).max(t);
            if now_ns.saturating_sub(newest) > self.timeout_ns {
                self.latch(DriveFault::new(FaultCause::FeedbackTimeout));
            }
        }
        if self.fault.is_none() {
            match (req.command, self.mode) {
                // Zero torque is not on the 12-bit t_ff grid (raw 2048 is
                // +t_max/4095): `Disabled` leaves motor mode like a stop; no
                // drive-side hold either (config refuses hold_open).
                (DriveCommand::QuickStop | DriveCommand::Disabled | DriveCommand::HoldOpen, _) => {
                    self.stop()
                }
                (DriveCommand::Force(_), Mode::Off) => {
                    self.mode = Mode::Entering { since_ns: now_ns };
                    self.events.push(MitEvent::Entering);
                }
                (DriveCommand::Force(force), Mode::On) => {
                    match self.setpoint(force, req.impedance) {
                        Ok(f) => {
                            self.send(now_ns, tx, f);
                            return;
                        }
                        // Never clamp a setpoint silently: fault, and exit
                        // motor mode below.
                        Err(_) => self.latch(DriveFault::new(FaultCause::Unencodable)),
                    }
                }
                (DriveCommand::Force(_), Mode::Entering { .. }) => {}
            }
        }
        // Entering: enter again each cycle until a reply after it. Out of
        // motor mode: exit each cycle, whatever the backend believes (after
        // a restart or a kill -9 the actuator may still be in motor mode);
        // the actuator answers it, so positions and faults stay current.
        // Never a command frame as the poll: its "zero" t_ff is raw 2048,
        // +t_max/4095, not zero.
        let special = match self.mode {
            Mode::Entering { .. } => Special::EnterMotorMode,
            // (On reaches here only if the command frame failed, which
            // latched and stopped: exit either way.)
            Mode::Off | Mode::On => Special::ExitMotorMode,
        };
        if let Ok(f) = self.codec.special(special) {
            self.send(now_ns, tx, f);
        }
    }

    fn feedback(&self) -> DriveFeedback {
        let state = match (self.fault, self.mode) {
            (Some(f), _) => DriveState::Fault(f),
            (None, Mode::On) => DriveState::Enabled,
            (None, Mode::Entering { .. }) => DriveState::NotReady(NotReady::NoResponse),
            (None, Mode::Off) if self.silent || !self.heard_since_reset() => {
                DriveState::NotReady(NotReady::NoResponse)
            }
            (None, Mode::Off) => DriveState::Ready,
        };
        let (position, velocity, force) = match self.last {
            Some(r) => (
                self.trans.angle_to_position(r.position),
                self.trans.angular_to_velocity(r.velocity),
                Some(self.trans.torque_to_force(r.torque)),
            ),
            None => (self.trans.open_position_m, 0.0, None),
        };
        DriveFeedback {
            position,
            velocity,
            force,
            stamp_ns: self.last_reply_ns.unwrap_or(0),
            stale: self.silent,
            state,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn codec() -> MitCodec {
        MitCodec::new(1, 0, MitRanges::AK80_9)
    }

    #[test]
    fn a_reply_is_matched_to_the_oldest_frame_waiting_never_a_newer_one() {
        let mut f = InFlight::new();
        for t in [10, 20, 30] {
            f.sent(t);
        }
        // Older than every frame waiting: answers none of them.
        assert_eq!(f.answer(5, 100), None);
        assert_eq!(f.answer(25, 100), Some(10));
        // 20 is taken as lost once more than the window old.
        assert_eq!(f.answer(125, 100), Some(30));
        assert_eq!(f.answer(140, 100), None);
        // Full: the oldest makes room.
        for t in 0..IN_FLIGHT_CAP as u64 + 2 {
            f.sent(1000 + t);
        }
        assert_eq!(f.answer(2000, 1000), Some(1002));
    }

    #[test]
    fn special_frames_are_the_manuals() {
        let c = codec();
        assert_eq!(
            c.special(Special::EnterMotorMode).unwrap().data(),
            &[0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFC]
        );
        assert_eq!(c.special(Special::ExitMotorMode).unwrap().data()[7], 0xFD);
        assert_eq!(c.special(Special::SetZero).unwrap().data()[7], 0xFE);
        for s in [
            Special::EnterMotorMode,
            Special::ExitMotorMode,
            Special::SetZero,
        ] {
            assert_eq!(
                c.decode_command(&c.special(s).unwrap()),
                Ok(MitIncoming::Special(s))
            );
        }
    }

    #[test]
    fn zero_command_packs_to_midscale() {
        let c = codec();
        let f = c
            .encode_command(&MitCommand {
                p_des: 0.0,
                v_des: 0.0,
                kp: 0.0,
                kd: 0.0,
                t_ff: 0.0,
            })
            .unwrap();
        // 0 of ±12.5 → 32768 (0x8000), 0 of ±50 → 2048 (0x800), gains 0, torque 0x800.
        assert_eq!(f.data(), &[0x80, 0x00, 0x80, 0x00, 0x00, 0x00, 0x08, 0x00]);
        assert_eq!(f.raw_id(), 1);
    }

    #[test]
    fn out_of_range_is_refused_not_clamped() {
        let c = codec();
        let ok = MitCommand {
            p_des: 0.0,
            v_des: 0.0,
            kp: 0.0,
            kd: 0.0,
            t_ff: 0.0,
        };
        for (cmd, e) in [
            (
                MitCommand { t_ff: 18.01, ..ok },
                MitEncodeError::OutOfRange("t_ff"),
            ),
            (
                MitCommand { kp: -0.1, ..ok },
                MitEncodeError::OutOfRange("kp"),
            ),
            (
                MitCommand {
                    p_des: f64::NAN,
                    ..ok
                },
                MitEncodeError::NotFinite("p_des"),
            ),
            (
                MitCommand { v_des: 1e9, ..ok },
                MitEncodeError::OutOfRange("v_des"),
            ),
            (
                MitCommand { kd: 5.5, ..ok },
                MitEncodeError::OutOfRange("kd"),
            ),
        ] {
            assert_eq!(c.encode_command(&cmd), Err(e));
        }
        let all_max = MitCommand {
            p_des: 12.5,
            v_des: 50.0,
            kp: 500.0,
            kd: 5.0,
            t_ff: 18.0 * (0xFFC as f64 * 2.0 / 4095.0 - 1.0),
        };
        assert_eq!(
            c.encode_command(&all_max),
            Err(MitEncodeError::SpecialCollision)
        );
    }

    #[test]
    fn reply_round_trip_and_errors() {
        let c = codec();
        let r = MitReply {
            id: 1,
            position: 1.25,
            velocity: -3.0,
            torque: 2.0,
            temperature_c: Some(41),
            error: Some(0),
        };
        let f = c.encode_reply(&r).unwrap();
        assert_eq!(f.dlc(), 8);
        let d = c.decode_reply(&f).unwrap();
        assert!((d.position - 1.25).abs() < 25.0 / 65535.0);
        assert!((d.velocity + 3.0).abs() < 100.0 / 4095.0);
        assert!((d.torque - 2.0).abs() < 36.0 / 4095.0);
        assert_eq!((d.temperature_c, d.error), (Some(41), Some(0)));
        let short = c
            .encode_reply(&MitReply {
                temperature_c: None,
                error: None,
                ..r
            })
            .unwrap();
        assert_eq!(short.dlc(), 6);
        assert_eq!(c.decode_reply(&short).unwrap().temperature_c, None);
        let other = Frame::new_standard(0, &[2, 0, 0, 0, 0, 0]).unwrap();
        assert_eq!(
            c.decode_reply(&other),
            Err(MitDecodeError::WrongActuator {
                expected: 1,
                received: 2
            })
        );
        let seven = Frame::new_standard(0, &[1; 7]).unwrap();
        assert_eq!(c.decode_reply(&seven), Err(MitDecodeError::WrongDlc(7)));
        let wrong = Frame::new_standard(5, &[1; 8]).unwrap();
        assert!(matches!(
            c.decode_reply(&wrong),
            Err(MitDecodeError::WrongId { .. })
        ));
        let ext = Frame::from_raw_id(0, true, &[1; 8]).unwrap();
        assert_eq!(c.decode_reply(&ext), Err(MitDecodeError::ExtendedId(0)));
    }

    #[test]
    fn config_presets_and_custom() {
        let base: MitConfig = toml::from_str(
            "node_ids = [1, 2]\nmodel = \"ak60-6\"\nfeedback_timeout_ms = 20\nmax_temperature_c = 80\n",
        )
        .unwrap();
        assert_eq!(base.ranges(), Ok(MitRanges::AK60_6));
        base.validate().unwrap();
        for ids in [[1, 1], [0, 2], [1, 0]] {
            let bad = MitConfig {
                node_ids: ids,
                ..base
            };
            assert!(
                bad.validate().unwrap_err().to_string().contains("node_ids"),
                "{ids:?}"
            );
        }
        let mixed = MitConfig {
            t_max: Some(3.0),
            ..base
        };
        assert_eq!(mixed.ranges(), Err(MitConfigError::Model));
        for (ms, ok) in [
            (0, true),
            (ACTUATOR_CAN_TIMEOUT_MAX_MS, true),
            (1001, false),
        ] {
            let c = MitConfig {
                actuator_can_timeout_ms: ms,
                ..base
            };
            assert_eq!(
                c.validate(),
                if ok {
                    Ok(())
                } else {
                    Err(MitConfigError::ActuatorTimeout(ms))
                },
                "{ms}"
            );
        }
        let custom = MitConfig {
            model: None,
            p_max: Some(12.5),
            v_max: Some(8.0),
            t_max: Some(144.0),
            kp_max: Some(500.0),
            kd_max: Some(0.0),
            ..base
        };
        assert!(matches!(
            custom.ranges(),
            Err(MitConfigError::Range { key: "kd_max", .. })
        ));
        assert!(toml::from_str::<MitConfig>(
            "node_ids = [1, 2]\nmodel = \"ak80-9\"\nfeedback_timeout_ms = 20\nmax_temperature_c = 80\ntmax = 1\n"
        )
        .is_err());
        assert!(toml::from_str::<MitConfig>(
            "node_ids = [1, 2]\nmodel = \"ak70-10\"\nfeedback_timeout_ms = 20\nmax_temperature_c = 80\n"
        )
        .is_err());
    }

    fn ranged() -> impl Strategy<Value = MitCommand> {
        let r = MitRanges::AK80_9;
        (
            -r.p_max..=r.p_max,
            -r.v_max..=r.v_max,
            0.0..=r.kp_max,
            0.0..=r.kd_max,
            -r.t_max..=r.t_max,
        )
            .prop_map(|(p_des, v_des, kp, kd, t_ff)| MitCommand {
                p_des,
                v_des,
                kp,
                kd,
                t_ff,
            })
    }

    proptest! {
        #[test]
        fn command_round_trip_within_one_lsb(c in ranged()) {
            let codec = codec();
            let r = MitRanges::AK80_9;
            match codec.encode_command(&c) {
                Ok(f) => {
                    let MitIncoming::Command(d) = codec.decode_command(&f).unwrap() else {
                        return Err(TestCaseError::fail("decoded as special"));
                    };
                    prop_assert!((d.p_des - c.p_des).abs() <= r.p_max / 65535.0 + 1e-12);
                    prop_assert!((d.v_des - c.v_des).abs() <= r.v_max / 4095.0 + 1e-12);
                    prop_assert!((d.kp - c.kp).abs() <= r.kp_max / 8190.0 + 1e-12);
                    prop_assert!((d.kd - c.kd).abs() <= r.kd_max / 8190.0 + 1e-12);
                    prop_assert!((d.t_ff - c.t_ff).abs() <= r.t_max / 4095.0 + 1e-12);
                }
                Err(e) => prop_assert_eq!(e, MitEncodeError::SpecialCollision),
            }
        }

        #[test]
        fn garbage_never_panics(id in 0u16..0x800, data in proptest::collection::vec(any::<u8>(), 0..=8)) {
            let c = codec();
            let f = Frame::new_standard(id, &data).unwrap();
            if let Ok(MitIncoming::Command(cmd)) = c.decode_command(&f) {
                // Decoded values are always inside the range, so they re-encode.
                prop_assert!(cmd.t_ff.abs() <= 18.0 + 1e-9 && cmd.kp >= 0.0);
            }
            if let Ok(r) = c.decode_reply(&f) {
                prop_assert!(r.position.abs() <= 12.5 + 1e-9);
            }
        }

        #[test]
        fn any_float_is_refused_or_in_range(x in proptest::num::f64::ANY) {
            let c = codec();
            let cmd = MitCommand { p_des: 0.0, v_des: 0.0, kp: 0.0, kd: 0.0, t_ff: x };
            match c.encode_command(&cmd) {
                Ok(_) => prop_assert!(x.abs() <= 18.0),
                Err(_) => prop_assert!(x.is_nan() || x.abs() > 18.0),
            }
        }
    }
}
