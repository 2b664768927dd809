//! Codec over the in-memory bus under injected faults: each fault shows up as
//! the error the protocol promises, deterministically for a given seed.

use proxgrip::can::codec::SensorSample;
use proxgrip::can::{
    CanTransport, Codec, DecodeStats, E2eMonitor, FaultConfig, Finger, MemBus, Message,
};

fn run(seed: u64, faults: FaultConfig) -> (DecodeStats, Vec<u64>) {
    let bus = MemBus::with_seed(seed);
    let mut sensor = bus.endpoint("sensor0");
    let mut daemon = bus.endpoint("daemon");
    bus.set_faults("daemon", faults);
    let codec = Codec::new(0x100, 2);
    let (mut e2e, mut stats, mut stamps) = (E2eMonitor::new(), DecodeStats::default(), vec![]);
    for k in 0..2000u32 {
        bus.set_now(u64::from(k) * 1_000_000); // 1 kHz virtual time
        let msg = Message::SensorSample(
            Finger::Right,
            SensorSample {
                rli: 0.0015 * (1.0 + f64::from(k) * 1e-3),
                tof: 0.05,
                tof_below_min: false,
                tof_out_of_range: false,
                rli_saturated: false,
                sensor_fault: false,
                sample_time_us: (k * 1000) as u16,
            },
        );
        sensor
            .try_send(&codec.encode(&msg, k as u8).unwrap())
            .unwrap();
        while let Some(f) = daemon.try_recv().unwrap() {
            let r = codec.decode_checked(&f, &mut e2e);
            if r.is_ok() {
                stamps.push(f.timestamp_ns());
            }
            stats.record(&r);
        }
    }
    (stats, stamps)
}

#[test]
fn clean_bus_delivers_everything_on_time() {
    let (s, stamps) = run(1, FaultConfig::default());
    assert_eq!((s.ok, s.lost, s.checksum, s.repeated), (2000, 0, 0, 0));
    assert!(stamps
        .iter()
        .enumerate()
        .all(|(k, &t)| t == k as u64 * 1_000_000));
}

#[test]
fn faults_surface_as_typed_errors() {
    let faults = FaultConfig {
        drop_rate: 0.02,
        drop_burst: 3,
        duplicate_rate: 0.02,
        corrupt_rate: 0.02,
        ..Default::default()
    };
    let (s, _) = run(42, faults);
    assert!(s.checksum > 10, "corruption → CRC errors: {s:?}");
    assert!(s.repeated > 10, "duplicates → repeated counters: {s:?}");
    assert!(
        s.counter_jump > 10,
        "4-frame bursts exceed e2e_max_lost: {s:?}"
    );
    assert!(s.lost > 100, "{s:?}");
    assert_eq!(run(42, faults).0, s, "same seed, same outcome");
}

#[test]
fn delay_shifts_timestamps_and_silence_stops_frames() {
    let (s, stamps) = run(
        3,
        FaultConfig {
            delay_ns: 300_000,
            ..Default::default()
        },
    );
    // The last frame is still in flight when the run ends.
    assert_eq!(s.ok, 1999);
    assert_eq!(stamps[10], 10 * 1_000_000 + 300_000);

    let bus = MemBus::new();
    let (mut a, mut b) = (bus.endpoint("sensor0"), bus.endpoint("daemon"));
    bus.silence("sensor0", true);
    a.try_send(&proxgrip::can::Frame::new_standard(0x102, &[0; 8]).unwrap())
        .unwrap();
    assert!(b.try_recv().unwrap().is_none());
}
