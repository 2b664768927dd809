//! Typed messages with physical values, and the strict, total, allocation-free
//! codec between them and [`Frame`]s.
//!
//! Decoding checks, in this order: frame type (data, standard ID), ID known,
//! DLC exact, CRC, reserved bits zero, every signal inside its DBC range. With
//! [`Codec::decode_checked`] the rolling counter is supervised too. Every
//! failure is a `Copy` [`DecodeError`] with expected/received context; nothing
//! panics. All signals are integers on the wire, so a decoded value can never
//! be NaN or infinite; the encoder rejects non-finite inputs.

use super::e2e::{checksum, CounterStatus, E2eMonitor};
use super::frame::Frame;
use super::spec::*;
use embedded_can::{Frame as _, Id};

/// Drive operating mode (`MotorCommand.Mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DriveMode {
    /// Zero torque.
    Disabled = 0,
    /// Track `force` [N].
    Force = 1,
    /// Drive the finger open against its travel limit.
    HoldOpen = 2,
}

/// proxgripd state (`DaemonStatus.State`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DaemonState {
    /// Not grasping.
    Idle = 0,
    /// Closing, no contact yet.
    Approaching = 1,
    /// First contact detected.
    Contact = 2,
    /// Holding the object (deformation suppression active).
    Holding = 3,
    /// Opening.
    Releasing = 4,
    /// Latched fault; see `fault_code`.
    Fault = 5,
}

impl DaemonState {
    /// The state with wire value `raw` (`DaemonStatus.State`), if any.
    pub fn from_raw(raw: u8) -> Option<Self> {
        use DaemonState::*;
        [Idle, Approaching, Contact, Holding, Releasing, Fault]
            .into_iter()
            .find(|s| *s as u8 == raw)
    }
}

/// MVDC phase (`DaemonStatus.GraspPhase`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum GraspPhase {
    /// Controller not running.
    Inactive = 0,
    /// Simultaneous contact and impact reduction (virtual dynamics 1, 2).
    PreContact = 1,
    /// Deformation suppression (layer A adapts K_i).
    PostContact = 2,
}

/// One fingertip sensor sample (`SensorSampleN`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorSample {
    /// ξ_j, O-RLI output (dimensionless, > 0). Sent as ln ξ.
    pub rli: f64,
    /// l_j, O-ToF distance [m].
    pub tof: f64,
    /// `tof` is the sensor's minimum range; the object is at most that far.
    pub tof_below_min: bool,
    /// No O-ToF target in range.
    pub tof_out_of_range: bool,
    /// O-RLI receiver saturated.
    pub rli_saturated: bool,
    /// Sensor-internal fault; do not use the sample.
    pub sensor_fault: bool,
    /// Sensor's sample time [µs], wrapping at 2^16.
    pub sample_time_us: u16,
}

/// One drive command (`MotorCommandN`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorCommand {
    /// Force setpoint u_j [N].
    pub force: f64,
    /// Enable request.
    pub enable: bool,
    /// Operating mode.
    pub mode: DriveMode,
}

impl MotorCommand {
    /// The daemon's zero-torque command: Disabled, Enable 0, 0 N (e-stop,
    /// safe stop, not ready).
    pub fn is_disabled_zero(&self) -> bool {
        !self.enable && self.force == 0.0 && self.mode == DriveMode::Disabled
    }
}

/// Drive status bits (`MotorFeedbackN`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DriveStatus {
    /// Power stage on.
    pub enabled: bool,
    /// No valid command within the watchdog time; torque is zero.
    pub watchdog_tripped: bool,
    /// Overcurrent detected.
    pub overcurrent: bool,
    /// Any other drive fault.
    pub fault: bool,
}

/// One drive feedback (`MotorFeedbackN`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorFeedback {
    /// Fingertip position x_j [m].
    pub position: f64,
    /// Fingertip velocity ẋ_j [m/s].
    pub velocity: f64,
    /// Status and fault bits.
    pub status: DriveStatus,
}

/// proxgripd heartbeat (`DaemonStatus`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DaemonStatus {
    /// Daemon state.
    pub state: DaemonState,
    /// MVDC phase.
    pub phase: GraspPhase,
    /// 0 = no fault.
    pub fault_code: u8,
    /// Current impedance stiffness K_i [N/m].
    pub k_i: f64,
}

/// Any protocol message, with physical values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Message {
    /// proxgripd → drive.
    MotorCommand(Finger, MotorCommand),
    /// sensor → proxgripd.
    SensorSample(Finger, SensorSample),
    /// drive → proxgripd.
    MotorFeedback(Finger, MotorFeedback),
    /// proxgripd heartbeat.
    Status(DaemonStatus),
}

impl Message {
    /// The stream this message belongs to.
    pub fn kind(&self) -> MessageKind {
        match self {
            Message::MotorCommand(f, _) => MessageKind::MotorCommand(*f),
            Message::SensorSample(f, _) => MessageKind::SensorSample(*f),
            Message::MotorFeedback(f, _) => MessageKind::MotorFeedback(*f),
            Message::Status(_) => MessageKind::Status,
        }
    }
}

/// A successfully decoded frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decoded {
    /// The message.
    pub message: Message,
    /// Its rolling counter (0..=15).
    pub counter: u8,
    /// Frames lost just before this one on its stream (0 unless counter-checked).
    pub lost: u8,
    /// Receive time [ns, monotonic] copied from the frame.
    pub timestamp_ns: u64,
}

/// Why a frame was rejected. Small and `Copy`; count it, don't log per frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// Remote (RTR) frames are not part of the protocol.
    #[error("remote frame on ID {id:#x}")]
    RemoteFrame {
        /// Raw ID.
        id: u32,
    },
    /// The protocol uses 11-bit IDs only.
    #[error("extended ID {id:#x}")]
    ExtendedId {
        /// Raw 29-bit ID.
        id: u32,
    },
    /// Not one of this gripper's IDs.
    #[error("unknown ID {id:#x}")]
    UnknownId {
        /// Raw ID.
        id: u32,
    },
    /// DLC differs from the DBC.
    #[error("{kind:?}: DLC {received}, expected {expected}")]
    WrongDlc {
        /// Stream.
        kind: MessageKind,
        /// DBC length.
        expected: u8,
        /// Received length.
        received: u8,
    },
    /// CRC-8 in byte 0 does not match.
    #[error("{kind:?}: CRC {received:#04x}, expected {expected:#04x}")]
    Checksum {
        /// Stream.
        kind: MessageKind,
        /// CRC computed over the frame.
        expected: u8,
        /// CRC carried in the frame.
        received: u8,
    },
    /// Bits no signal covers are not zero.
    #[error("{kind:?}: reserved bits set ({bits:#x})")]
    ReservedBits {
        /// Stream.
        kind: MessageKind,
        /// The offending bits (payload as a little-endian word).
        bits: u64,
    },
    /// A raw value outside the signal's DBC range.
    #[error("{kind:?}.{signal}: raw {raw} outside the DBC range")]
    OutOfRange {
        /// Stream.
        kind: MessageKind,
        /// DBC signal name.
        signal: &'static str,
        /// Raw value received.
        raw: i64,
    },
    /// Same counter as the previous frame: stale or duplicated.
    #[error("{kind:?}: counter {counter} repeated")]
    Repeated {
        /// Stream.
        kind: MessageKind,
        /// The repeated counter.
        counter: u8,
    },
    /// More frames lost than `e2e_max_lost` allows (the checker resyncs on it).
    #[error("{kind:?}: counter {received}, expected {expected}")]
    CounterJump {
        /// Stream.
        kind: MessageKind,
        /// Counter expected next.
        expected: u8,
        /// Counter received.
        received: u8,
    },
}

/// Why a message could not be encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// NaN or ±∞ (for ξ also: ξ ≤ 0).
    #[error("{signal}: value not finite")]
    NotFinite {
        /// DBC signal name.
        signal: &'static str,
    },
    /// Outside the DBC range; the producer must clamp (and flag) first.
    #[error("{signal}: value outside the DBC range")]
    OutOfRange {
        /// DBC signal name.
        signal: &'static str,
    },
}

/// Per-error-kind counts of rejected frames, plus frames lost per counter.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct DecodeStats {
    /// Frames decoded successfully.
    pub ok: u64,
    /// [`DecodeError::RemoteFrame`] and [`DecodeError::ExtendedId`].
    pub foreign: u64,
    /// [`DecodeError::UnknownId`].
    pub unknown_id: u64,
    /// [`DecodeError::WrongDlc`].
    pub wrong_dlc: u64,
    /// [`DecodeError::Checksum`].
    pub checksum: u64,
    /// [`DecodeError::ReservedBits`] and [`DecodeError::OutOfRange`].
    pub out_of_range: u64,
    /// [`DecodeError::Repeated`].
    pub repeated: u64,
    /// [`DecodeError::CounterJump`] events.
    pub counter_jump: u64,
    /// Frames inferred lost from counter gaps (both accepted gaps and jumps).
    pub lost: u64,
}

impl DecodeStats {
    /// Count one decode outcome.
    pub fn record(&mut self, result: &Result<Decoded, DecodeError>) {
        match result {
            Ok(d) => {
                self.ok += 1;
                self.lost += u64::from(d.lost);
            }
            Err(DecodeError::RemoteFrame { .. } | DecodeError::ExtendedId { .. }) => {
                self.foreign += 1
            }
            Err(DecodeError::UnknownId { .. }) => self.unknown_id += 1,
            Err(DecodeError::WrongDlc { .. }) => self.wrong_dlc += 1,
            Err(DecodeError::Checksum { .. }) => self.checksum += 1,
            Err(DecodeError::ReservedBits { .. } | DecodeError::OutOfRange { .. }) => {
                self.out_of_range += 1
            }
            Err(DecodeError::Repeated { .. }) => self.repeated += 1,
            Err(DecodeError::CounterJump {
                expected, received, ..
            }) => {
                self.counter_jump += 1;
                self.lost += u64::from(received.wrapping_sub(*expected) & 0x0F);
            }
        }
    }
}

/// Encoder/decoder for one gripper (one base ID).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Codec {
    base_id: u16,
    max_lost: u8,
}

impl Codec {
    /// A codec for IDs `base_id ..= base_id + 0xF` accepting counter gaps up
    /// to `max_lost` frames. `base_id` should come from a validated
    /// [`CanConfig`](super::CanConfig).
    pub fn new(base_id: u16, max_lost: u8) -> Self {
        Self { base_id, max_lost }
    }

    /// A codec from a validated configuration.
    pub fn from_config(cfg: &super::CanConfig) -> Self {
        Self::new(cfg.base_id, cfg.e2e_max_lost)
    }

    /// CAN ID of a stream.
    pub fn id(&self, kind: MessageKind) -> u16 {
        self.base_id + kind.spec().id_offset
    }

    /// The stream a standard ID belongs to, if it is one of ours.
    pub fn kind_of(&self, id: u16) -> Option<MessageKind> {
        let off = id.checked_sub(self.base_id)?;
        MessageKind::from_id_offset(off)
    }

    /// Encode `msg` with rolling counter `counter` (only the low 4 bits are sent).
    pub fn encode(&self, msg: &Message, counter: u8) -> Result<Frame, EncodeError> {
        let mut w = 0u64;
        COUNTER.insert(&mut w, i64::from(counter & 0x0F));
        match msg {
            Message::SensorSample(_, s) => {
                // ξ ≤ 0 has no logarithm; report it like any other non-finite input.
                let ln = if s.rli > 0.0 { s.rli.ln() } else { f64::NAN };
                put(&mut w, &SENSOR_RLI_LN, ln)?;
                put(&mut w, &SENSOR_TOF, s.tof)?;
                put_bool(&mut w, &SENSOR_TOF_BELOW_MIN, s.tof_below_min);
                put_bool(&mut w, &SENSOR_TOF_OUT_OF_RANGE, s.tof_out_of_range);
                put_bool(&mut w, &SENSOR_RLI_SATURATED, s.rli_saturated);
                put_bool(&mut w, &SENSOR_FAULT, s.sensor_fault);
                SENSOR_SAMPLE_TIME.insert(&mut w, i64::from(s.sample_time_us));
            }
            Message::MotorCommand(_, c) => {
                put_bool(&mut w, &CMD_ENABLE, c.enable);
                CMD_MODE.insert(&mut w, c.mode as i64);
                put(&mut w, &CMD_FORCE, c.force)?;
            }
            Message::MotorFeedback(_, f) => {
                put_bool(&mut w, &FB_ENABLED, f.status.enabled);
                put_bool(&mut w, &FB_WATCHDOG, f.status.watchdog_tripped);
                put_bool(&mut w, &FB_OVERCURRENT, f.status.overcurrent);
                put_bool(&mut w, &FB_FAULT, f.status.fault);
                put(&mut w, &FB_POSITION, f.position)?;
                put(&mut w, &FB_VELOCITY, f.velocity)?;
            }
            Message::Status(s) => {
                ST_STATE.insert(&mut w, s.state as i64);
                ST_PHASE.insert(&mut w, s.phase as i64);
                ST_FAULT_CODE.insert(&mut w, i64::from(s.fault_code));
                put(&mut w, &ST_KI, s.k_i)?;
            }
        }
        let kind = msg.kind();
        let id = self.id(kind);
        let mut data = w.to_le_bytes();
        let dlc = usize::from(kind.spec().dlc);
        data[0] = checksum(id, &data[..dlc]);
        // The ID is < 0x800 by construction (validated base + offset < 0x10).
        Frame::new_standard(id, &data[..dlc]).ok_or(EncodeError::OutOfRange { signal: "id" })
    }

    /// Decode one frame without counter supervision (`lost` is 0).
    pub fn decode(&self, frame: &Frame) -> Result<Decoded, DecodeError> {
        let raw_id = frame.raw_id();
        if frame.is_remote_frame() {
            return Err(DecodeError::RemoteFrame { id: raw_id });
        }
        let id = match frame.id() {
            Id::Standard(s) => s.as_raw(),
            Id::Extended(_) => return Err(DecodeError::ExtendedId { id: raw_id }),
        };
        let kind = self
            .kind_of(id)
            .ok_or(DecodeError::UnknownId { id: raw_id })?;
        let spec = kind.spec();
        let dlc = frame.dlc() as u8;
        if dlc != spec.dlc {
            return Err(DecodeError::WrongDlc {
                kind,
                expected: spec.dlc,
                received: dlc,
            });
        }
        let data = frame.data8();
        let expected = checksum(id, frame.data());
        if data[0] != expected {
            return Err(DecodeError::Checksum {
                kind,
                expected,
                received: data[0],
            });
        }
        let w = u64::from_le_bytes(*data);
        let bits = w & spec.reserved_mask();
        if bits != 0 {
            return Err(DecodeError::ReservedBits { kind, bits });
        }
        // Range-check every signal first, so the builders below cannot fail.
        for s in spec.signals {
            let raw = s.extract(w);
            if raw < s.raw_min || raw > s.raw_max {
                return Err(DecodeError::OutOfRange {
                    kind,
                    signal: s.name,
                    raw,
                });
            }
        }
        let message = match kind {
            MessageKind::SensorSample(f) => Message::SensorSample(
                f,
                SensorSample {
                    rli: get(w, &SENSOR_RLI_LN).exp(),
                    tof: get(w, &SENSOR_TOF),
                    tof_below_min: get_bool(w, &SENSOR_TOF_BELOW_MIN),
                    tof_out_of_range: get_bool(w, &SENSOR_TOF_OUT_OF_RANGE),
                    rli_saturated: get_bool(w, &SENSOR_RLI_SATURATED),
                    sensor_fault: get_bool(w, &SENSOR_FAULT),
                    sample_time_us: SENSOR_SAMPLE_TIME.extract(w) as u16,
                },
            ),
            MessageKind::MotorCommand(f) => Message::MotorCommand(
                f,
                MotorCommand {
                    force: get(w, &CMD_FORCE),
                    enable: get_bool(w, &CMD_ENABLE),
                    mode: match CMD_MODE.extract(w) {
                        0 => DriveMode::Disabled,
                        1 => DriveMode::Force,
                        _ => DriveMode::HoldOpen,
                    },
                },
            ),
            MessageKind::MotorFeedback(f) => Message::MotorFeedback(
                f,
                MotorFeedback {
                    position: get(w, &FB_POSITION),
                    velocity: get(w, &FB_VELOCITY),
                    status: DriveStatus {
                        enabled: get_bool(w, &FB_ENABLED),
                        watchdog_tripped: get_bool(w, &FB_WATCHDOG),
                        overcurrent: get_bool(w, &FB_OVERCURRENT),
                        fault: get_bool(w, &FB_FAULT),
                    },
                },
            ),
            MessageKind::Status => Message::Status(DaemonStatus {
                // Range-checked above (0..=5), so the fallback is never taken.
                state: DaemonState::from_raw(ST_STATE.extract(w) as u8)
                    .unwrap_or(DaemonState::Fault),
                phase: match ST_PHASE.extract(w) {
                    0 => GraspPhase::Inactive,
                    1 => GraspPhase::PreContact,
                    _ => GraspPhase::PostContact,
                },
                fault_code: ST_FAULT_CODE.extract(w) as u8,
                k_i: get(w, &ST_KI),
            }),
        };
        Ok(Decoded {
            message,
            counter: COUNTER.extract(w) as u8,
            lost: 0,
            timestamp_ns: frame.timestamp_ns(),
        })
    }

    /// Decode and supervise the rolling counter of the frame's stream.
    ///
    /// A gap of up to `max_lost` frames is accepted (the data is fresh and
    /// usable; [`Decoded::lost`] says how many went missing, like AUTOSAR's
    /// OK-SOME-LOST). A repeated counter or a larger gap is an error. Frames
    /// that fail to decode do not touch the counter state.
    pub fn decode_checked(
        &self,
        frame: &Frame,
        e2e: &mut E2eMonitor,
    ) -> Result<Decoded, DecodeError> {
        let mut d = self.decode(frame)?;
        let kind = d.message.kind();
        let checker = e2e.stream(kind);
        let expected = checker.expected().unwrap_or(d.counter);
        match checker.check(d.counter) {
            CounterStatus::First | CounterStatus::Ok => Ok(d),
            CounterStatus::Repeated => Err(DecodeError::Repeated {
                kind,
                counter: d.counter,
            }),
            CounterStatus::Lost(n) if n <= self.max_lost => {
                d.lost = n;
                Ok(d)
            }
            CounterStatus::Lost(_) => Err(DecodeError::CounterJump {
                kind,
                expected,
                received: d.counter,
            }),
        }
    }
}

/// Why a SYNC producer could not be set up, or a frame is not a valid SYNC.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SyncError {
    /// The COB-ID is not an 11-bit ID.
    #[error("SYNC COB-ID {0:#x} is not a standard 11-bit ID")]
    CobId(u16),
    /// CiA 301 object 0x1019 allows 0 (no counter) or 2..=240.
    #[error("SYNC counter overflow value {0} invalid: 0 (no counter) or 2..=240 (CiA 301 0x1019)")]
    Overflow(u8),
    /// Not a standard data frame with the SYNC COB-ID.
    #[error("not a SYNC frame")]
    NotSync,
    /// DLC other than 0 (no counter) or 1 (counter).
    #[error("SYNC with DLC {0}, expected 0 or 1")]
    WrongDlc(u8),
    /// Counter 0 or above 240.
    #[error("SYNC counter {0} outside 1..=240")]
    Counter(u8),
}

/// The CANopen SYNC producer (CiA 301): COB-ID (object 0x1005) and the
/// synchronous counter overflow value (object 0x1019). With overflow 0 the
/// SYNC has no data; with 2..=240 it carries a counter that starts at 1,
/// counts up by one per SYNC and goes back to 1 after the overflow value.
/// Sans-IO and `Copy`: the daemon's cycle and a CiA 402 drive backend use it
/// the same way.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SyncProducer {
    /// The SYNC as sent (DLC 0, or DLC 1 with the counter byte patched in).
    frame: Frame,
    overflow: u8,
    next: u8,
}

impl SyncProducer {
    /// A producer; the first SYNC carries counter 1 (if any).
    pub fn new(cob_id: u16, overflow: u8) -> Result<Self, SyncError> {
        if cob_id > 0x7FF {
            return Err(SyncError::CobId(cob_id));
        }
        if overflow == 1 || overflow > SYNC_COUNTER_OVERFLOW_MAX {
            return Err(SyncError::Overflow(overflow));
        }
        let counter = (overflow > 0).then_some(1);
        let frame = encode_sync(cob_id, counter).ok_or(SyncError::CobId(cob_id))?;
        Ok(Self {
            frame,
            overflow,
            next: 1,
        })
    }

    /// COB-ID.
    pub fn cob_id(&self) -> u16 {
        self.frame.raw_id() as u16
    }

    /// Synchronous counter overflow value (0: no counter).
    pub fn overflow(&self) -> u8 {
        self.overflow
    }

    /// Restarts the counter at 1 (CiA 301: on NMT start or a new overflow value).
    pub fn reset(&mut self) {
        self.next = 1;
    }

    /// The next SYNC frame and the counter it carries.
    pub fn next_frame(&mut self) -> (Frame, Option<u8>) {
        if self.overflow == 0 {
            return (self.frame, None);
        }
        let c = self.next;
        self.next = if c >= self.overflow { 1 } else { c + 1 };
        let mut f = self.frame;
        f.data_mut()[0] = c;
        (f, Some(c))
    }
}

/// A SYNC frame on `cob_id`, with the counter if given; `None` if the
/// COB-ID is not an 11-bit ID.
pub fn encode_sync(cob_id: u16, counter: Option<u8>) -> Option<Frame> {
    match counter {
        Some(c) => Frame::new_standard(cob_id, &[c]),
        None => Frame::new_standard(cob_id, &[]),
    }
}

/// Decodes a SYNC on `cob_id`: `Ok(None)` without a counter, `Ok(Some(c))` with one.
pub fn decode_sync(cob_id: u16, frame: &Frame) -> Result<Option<u8>, SyncError> {
    if frame.is_remote_frame() || !matches!(frame.id(), Id::Standard(s) if s.as_raw() == cob_id) {
        return Err(SyncError::NotSync);
    }
    match frame.data() {
        [] => Ok(None),
        [c] if (1..=SYNC_COUNTER_OVERFLOW_MAX).contains(c) => Ok(Some(*c)),
        [c] => Err(SyncError::Counter(*c)),
        d => Err(SyncError::WrongDlc(d.len() as u8)),
    }
}

fn put(w: &mut u64, s: &SignalSpec, physical: f64) -> Result<(), EncodeError> {
    if !physical.is_finite() {
        return Err(EncodeError::NotFinite { signal: s.name });
    }
    let raw = s
        .to_raw(physical)
        .ok_or(EncodeError::OutOfRange { signal: s.name })?;
    s.insert(w, raw);
    Ok(())
}

fn put_bool(w: &mut u64, s: &SignalSpec, v: bool) {
    s.insert(w, i64::from(v));
}

fn get(w: u64, s: &SignalSpec) -> f64 {
    s.to_physical(s.extract(w))
}

fn get_bool(w: u64, s: &SignalSpec) -> bool {
    s.extract(w) != 0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn codec() -> Codec {
        Codec::new(0x100, 2)
    }

    fn sample() -> Message {
        Message::SensorSample(
            Finger::Left,
            SensorSample {
                rli: 0.0015,
                tof: 0.11,
                tof_below_min: false,
                tof_out_of_range: false,
                rli_saturated: true,
                sensor_fault: false,
                sample_time_us: 54321,
            },
        )
    }

    #[test]
    fn sensor_round_trip_and_id() {
        let f = codec().encode(&sample(), 17).unwrap();
        assert_eq!(f.raw_id(), 0x103);
        assert_eq!(f.dlc(), 8);
        let d = codec().decode(&f).unwrap();
        assert_eq!(d.counter, 1);
        let Message::SensorSample(Finger::Left, s) = d.message else {
            panic!("{d:?}")
        };
        assert!((s.rli / 0.0015 - 1.0).abs() < 1.3e-4);
        assert!((s.tof - 0.11).abs() < 5e-6);
        assert!(s.rli_saturated && !s.tof_below_min && s.sample_time_us == 54321);
    }

    #[test]
    fn every_bad_frame_has_its_error() {
        let c = codec();
        let good = c.encode(&sample(), 0).unwrap();
        let kind = MessageKind::SensorSample(Finger::Left);
        let reseal = |mut d: [u8; 8], dlc: usize, id: u16| {
            d[0] = checksum(id, &d[..dlc]);
            Frame::new_standard(id, &d[..dlc]).unwrap()
        };
        let mut flipped = *good.data8();
        flipped[3] ^= 0x10;
        assert!(matches!(
            c.decode(&Frame::new_standard(0x103, &flipped).unwrap()),
            Err(DecodeError::Checksum { kind: k, .. }) if k == kind
        ));
        assert_eq!(
            c.decode(&reseal(*good.data8(), 7, 0x103)),
            Err(DecodeError::WrongDlc {
                kind,
                expected: 8,
                received: 7
            })
        );
        assert_eq!(
            c.decode(&reseal(*good.data8(), 8, 0x10F)),
            Err(DecodeError::UnknownId { id: 0x10F })
        );
        assert_eq!(
            c.decode(&reseal(*good.data8(), 8, 0x0FF)),
            Err(DecodeError::UnknownId { id: 0x0FF })
        );
        // TofDist raw 65535 > 60000.
        let mut w = u64::from_le_bytes(*good.data8());
        SENSOR_TOF.insert(&mut w, 65535);
        assert_eq!(
            c.decode(&reseal(w.to_le_bytes(), 8, 0x103)),
            Err(DecodeError::OutOfRange {
                kind,
                signal: "TofDist",
                raw: 65535
            })
        );
        // Mode 3 is not in the VAL_ table.
        let cmd = c
            .encode(
                &Message::MotorCommand(
                    Finger::Right,
                    MotorCommand {
                        force: 1.0,
                        enable: true,
                        mode: DriveMode::Force,
                    },
                ),
                0,
            )
            .unwrap();
        let mut w = u64::from_le_bytes(*cmd.data8());
        CMD_MODE.insert(&mut w, 3);
        assert!(matches!(
            c.decode(&reseal(w.to_le_bytes(), 4, 0x100)),
            Err(DecodeError::OutOfRange {
                signal: "Mode",
                raw: 3,
                ..
            })
        ));
        let mut d = *cmd.data8();
        d[1] |= 0x80; // bit 15, reserved
        assert!(matches!(
            c.decode(&reseal(d, 4, 0x100)),
            Err(DecodeError::ReservedBits { bits: 0x8000, .. })
        ));
        let ext = Frame::from_raw_id(0x103, true, good.data()).unwrap();
        assert_eq!(c.decode(&ext), Err(DecodeError::ExtendedId { id: 0x103 }));
        let rtr = <Frame as embedded_can::Frame>::new_remote(
            embedded_can::StandardId::new(0x103).unwrap(),
            8,
        )
        .unwrap();
        assert_eq!(c.decode(&rtr), Err(DecodeError::RemoteFrame { id: 0x103 }));
    }

    #[test]
    fn encoder_rejects_non_finite_and_out_of_range() {
        let c = codec();
        let mut m = sample();
        for (rli, err) in [
            (f64::NAN, EncodeError::NotFinite { signal: "RliLn" }),
            (0.0, EncodeError::NotFinite { signal: "RliLn" }),
            (100.0, EncodeError::OutOfRange { signal: "RliLn" }),
        ] {
            if let Message::SensorSample(_, s) = &mut m {
                s.rli = rli;
            }
            assert_eq!(c.encode(&m, 0), Err(err));
        }
        let cmd = |force| {
            Message::MotorCommand(
                Finger::Right,
                MotorCommand {
                    force,
                    enable: true,
                    mode: DriveMode::Force,
                },
            )
        };
        assert_eq!(
            c.encode(&cmd(f64::INFINITY), 0),
            Err(EncodeError::NotFinite {
                signal: "ForceSetpoint"
            })
        );
        assert_eq!(
            c.encode(&cmd(-70.0), 0),
            Err(EncodeError::OutOfRange {
                signal: "ForceSetpoint"
            })
        );
    }

    #[test]
    fn sync_counts_one_to_overflow_and_wraps_to_one() {
        let mut p = SyncProducer::new(0x080, 3).unwrap();
        let got: Vec<_> = (0..7).map(|_| p.next_frame().1.unwrap()).collect();
        assert_eq!(got, [1, 2, 3, 1, 2, 3, 1]);
        let (f, c) = p.next_frame();
        assert_eq!(
            (f.raw_id(), f.dlc(), f.data(), c),
            (0x080, 1, &[2u8][..], Some(2))
        );
        assert_eq!(decode_sync(0x080, &f), Ok(Some(2)));
        let mut bare = SyncProducer::new(0x081, 0).unwrap();
        let (f, c) = bare.next_frame();
        assert_eq!((f.raw_id(), f.dlc(), c), (0x081, 0, None));
        assert_eq!(decode_sync(0x081, &f), Ok(None));
        assert_eq!(decode_sync(0x080, &f), Err(SyncError::NotSync));
        let mut p = SyncProducer::new(0x080, 240).unwrap();
        for _ in 0..240 {
            p.next_frame();
        }
        assert_eq!(p.next_frame().1, Some(1), "240 then back to 1");
    }

    #[test]
    fn sync_rejects_what_cia301_does_not_allow() {
        assert_eq!(SyncProducer::new(0x080, 1), Err(SyncError::Overflow(1)));
        assert_eq!(SyncProducer::new(0x080, 241), Err(SyncError::Overflow(241)));
        assert_eq!(SyncProducer::new(0x800, 0), Err(SyncError::CobId(0x800)));
        let bad = |d: &[u8]| decode_sync(0x080, &Frame::new_standard(0x080, d).unwrap());
        assert_eq!(bad(&[0]), Err(SyncError::Counter(0)));
        assert_eq!(bad(&[241]), Err(SyncError::Counter(241)));
        assert_eq!(bad(&[1, 2]), Err(SyncError::WrongDlc(2)));
    }

    #[test]
    fn counter_supervision() {
        let c = codec();
        let mut e2e = E2eMonitor::new();
        let mut stats = DecodeStats::default();
        let mut feed = |n: u8| {
            let r = c.decode_checked(&c.encode(&sample(), n).unwrap(), &mut e2e);
            stats.record(&r);
            r.map(|d| d.lost)
        };
        assert_eq!(feed(0), Ok(0));
        assert_eq!(feed(1), Ok(0));
        assert!(matches!(
            feed(1),
            Err(DecodeError::Repeated { counter: 1, .. })
        ));
        assert_eq!(feed(4), Ok(2));
        assert!(matches!(
            feed(8),
            Err(DecodeError::CounterJump {
                expected: 5,
                received: 8,
                ..
            })
        ));
        assert_eq!(feed(9), Ok(0), "resynchronised after a jump");
        assert_eq!(
            (stats.ok, stats.repeated, stats.counter_jump, stats.lost),
            (4, 1, 1, 5)
        );
    }
}
