//! The MIT wire codec of one actuator: special frames, command and reply
//! packing, the DBC layout, and the on-drive impedance setpoint.

use super::config::MitRanges;
use crate::can::Frame;
use crate::drive::transmission::DriveTransmission;
use crate::drive::Impedance;
use embedded_can::{Frame as _, Id};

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

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn codec() -> MitCodec {
        MitCodec::new(1, 0, MitRanges::AK80_9)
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
