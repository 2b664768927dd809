//! Property tests of the codec: round trips over the DBC ranges, and a
//! stable-toolchain randomized "fuzz" of the decoder and the candump parser
//! (the libFuzzer target under `fuzz/` needs nightly, which is not available here).

use proptest::prelude::*;
use proxgrip::can::candump::parse_line;
use proxgrip::can::codec::*;
use proxgrip::can::spec::{self, SignalSpec};
use proxgrip::can::{E2eMonitor, Finger, Frame};

const BASE: u16 = 0x100;

fn codec() -> Codec {
    Codec::new(BASE, 2)
}

/// A physical value that is exactly representable: raw in the DBC range.
fn phys(s: &'static SignalSpec) -> impl Strategy<Value = f64> {
    (s.raw_min..=s.raw_max).prop_map(move |r| s.to_physical(r))
}

fn finger() -> impl Strategy<Value = Finger> {
    prop_oneof![Just(Finger::Right), Just(Finger::Left)]
}

fn message() -> impl Strategy<Value = Message> {
    let sensor = (
        finger(),
        phys(&spec::SENSOR_RLI_LN),
        phys(&spec::SENSOR_TOF),
        any::<[bool; 4]>(),
        any::<u16>(),
    )
        .prop_map(|(f, ln, tof, b, t)| {
            Message::SensorSample(
                f,
                SensorSample {
                    rli: ln.exp(),
                    tof,
                    tof_below_min: b[0],
                    tof_out_of_range: b[1],
                    rli_saturated: b[2],
                    sensor_fault: b[3],
                    sample_time_us: t,
                },
            )
        });
    let mode = prop_oneof![
        Just(DriveMode::Disabled),
        Just(DriveMode::Force),
        Just(DriveMode::HoldOpen)
    ];
    let cmd = (finger(), phys(&spec::CMD_FORCE), any::<bool>(), mode).prop_map(
        |(f, force, enable, mode)| {
            Message::MotorCommand(
                f,
                MotorCommand {
                    force,
                    enable,
                    mode,
                },
            )
        },
    );
    let fb = (
        finger(),
        phys(&spec::FB_POSITION),
        phys(&spec::FB_VELOCITY),
        any::<[bool; 4]>(),
    )
        .prop_map(|(f, position, velocity, b)| {
            Message::MotorFeedback(
                f,
                MotorFeedback {
                    position,
                    velocity,
                    status: DriveStatus {
                        enabled: b[0],
                        watchdog_tripped: b[1],
                        overcurrent: b[2],
                        fault: b[3],
                    },
                },
            )
        });
    let state = (0usize..6).prop_map(|i| {
        [
            DaemonState::Idle,
            DaemonState::Approaching,
            DaemonState::Contact,
            DaemonState::Holding,
            DaemonState::Releasing,
            DaemonState::Fault,
        ][i]
    });
    let phase = (0usize..3).prop_map(|i| {
        [
            GraspPhase::Inactive,
            GraspPhase::PreContact,
            GraspPhase::PostContact,
        ][i]
    });
    let status = (state, phase, any::<u8>(), phys(&spec::ST_KI)).prop_map(
        |(state, phase, fault_code, k_i)| {
            Message::Status(DaemonStatus {
                state,
                phase,
                fault_code,
                k_i,
            })
        },
    );
    prop_oneof![sensor, cmd, fb, status]
}

/// Relative tolerance of a ξ round trip: half an ln step.
fn xi_close(a: f64, b: f64) -> bool {
    (a / b).ln().abs() <= spec::SENSOR_RLI_LN.factor / 2.0 + 1e-12
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    /// Values on the DBC grid survive encode → decode exactly.
    #[test]
    fn round_trip_exact_on_grid(msg in message(), counter in 0u8..16) {
        let frame = codec().encode(&msg, counter).unwrap();
        let d = codec().decode(&frame).unwrap();
        prop_assert_eq!(d.counter, counter);
        prop_assert_eq!(d.message.kind(), msg.kind());
        match (d.message, msg) {
            // exp(ln ξ) may differ from ξ in the last bit; compare the wire value.
            (Message::SensorSample(_, a), Message::SensorSample(_, b)) => {
                prop_assert!(xi_close(a.rli, b.rli));
                prop_assert_eq!(SensorSample { rli: 1.0, ..a }, SensorSample { rli: 1.0, ..b });
                // Re-encoding the decoded sample gives the identical frame.
                prop_assert_eq!(codec().encode(&d.message, counter).unwrap(), frame);
            }
            (a, b) => prop_assert_eq!(a, b),
        }
    }

    /// Any in-range value comes back within half a resolution step.
    #[test]
    fn round_trip_within_half_step(
        force in -65.0f64..=65.0, pos in -0.52f64..=0.52, vel in -3.2f64..=3.2,
        ln_xi in -14.0f64..=2.38, tof in 0.0f64..=0.6, k_i in 0.0f64..=2000.0,
    ) {
        let c = codec();
        let rt = |m: Message| c.decode(&c.encode(&m, 0).unwrap()).unwrap().message;
        let cmd = MotorCommand { force, enable: true, mode: DriveMode::Force };
        let Message::MotorCommand(_, got) = rt(Message::MotorCommand(Finger::Right, cmd)) else {
            unreachable!()
        };
        prop_assert!((got.force - force).abs() <= spec::CMD_FORCE.factor / 2.0 + 1e-12);
        let fb = MotorFeedback { position: pos, velocity: vel, status: DriveStatus::default() };
        let Message::MotorFeedback(_, got) = rt(Message::MotorFeedback(Finger::Left, fb)) else {
            unreachable!()
        };
        prop_assert!((got.position - pos).abs() <= spec::FB_POSITION.factor / 2.0 + 1e-12);
        prop_assert!((got.velocity - vel).abs() <= spec::FB_VELOCITY.factor / 2.0 + 1e-12);
        let s = SensorSample {
            rli: ln_xi.exp(), tof, tof_below_min: false, tof_out_of_range: false,
            rli_saturated: false, sensor_fault: false, sample_time_us: 0,
        };
        let Message::SensorSample(_, got) = rt(Message::SensorSample(Finger::Left, s)) else {
            unreachable!()
        };
        prop_assert!(xi_close(got.rli, s.rli));
        prop_assert!((got.tof - tof).abs() <= spec::SENSOR_TOF.factor / 2.0 + 1e-12);
        let st = DaemonStatus {
            state: DaemonState::Holding, phase: GraspPhase::PostContact, fault_code: 0, k_i,
        };
        let Message::Status(got) = rt(Message::Status(st)) else { unreachable!() };
        prop_assert!((got.k_i - k_i).abs() <= spec::ST_KI.factor / 2.0 + 1e-9);
    }

    /// CRC-8 catches every single-bit error in a valid frame.
    #[test]
    fn single_bit_errors_are_detected(msg in message(), bit in 0usize..64) {
        let frame = codec().encode(&msg, 0).unwrap();
        let mut bad = frame;
        let data = bad.data_mut();
        let bit = bit % (data.len() * 8);
        data[bit / 8] ^= 1 << (bit % 8);
        let is_checksum = matches!(codec().decode(&bad), Err(DecodeError::Checksum { .. }));
        prop_assert!(is_checksum);
    }

    /// Randomized "fuzz" on stable: arbitrary ID, DLC and bytes never panic,
    /// and whatever decodes re-encodes to the very same frame.
    #[test]
    fn decoder_is_total(
        id in prop_oneof![0u32..0x800, BASE as u32..BASE as u32 + 0x10, 0u32..0x2000_0000],
        extended in any::<bool>(), remote in any::<bool>(),
        dlc in 0usize..=8, data in any::<[u8; 8]>(), fix_crc in any::<bool>(),
    ) {
        let mut data = data;
        if fix_crc && dlc > 0 && id < 0x800 {
            data[0] = proxgrip::can::e2e::checksum(id as u16, &data[..dlc]);
        }
        let frame = if remote {
            let eid = if extended || id >= 0x800 {
                embedded_can::Id::Extended(embedded_can::ExtendedId::new(id).unwrap())
            } else {
                embedded_can::Id::Standard(embedded_can::StandardId::new(id as u16).unwrap())
            };
            <Frame as embedded_can::Frame>::new_remote(eid, dlc).unwrap()
        } else {
            Frame::from_raw_id(id, extended || id >= 0x800, &data[..dlc]).unwrap()
        };
        let c = codec();
        let mut e2e = E2eMonitor::new();
        let mut stats = DecodeStats::default();
        for _ in 0..3 {
            let r = c.decode_checked(&frame, &mut e2e);
            stats.record(&r);
        }
        if let Ok(d) = c.decode(&frame) {
            prop_assert_eq!(c.encode(&d.message, d.counter).unwrap(), frame);
        }
    }

    /// The candump parser is total over arbitrary text.
    #[test]
    fn candump_parser_is_total(line in "\\PC{0,60}", frame in "[0-9A-Fa-f#Rr.]{0,24}") {
        let _ = parse_line(&line);
        let _ = parse_line(&format!("(1700000000.000001) vcan0 {frame}"));
    }
}
