//! SocketCAN transport on a real (virtual) interface.
//!
//! Needs a kernel with CAN and an up interface: `PROXGRIP_IFACE` (default
//! `vcan0`). Plain `cargo test` lists every test as ignored;
//! `tests/hil/run-suite` runs them where vcan0 exists (`--include-ignored`),
//! and run without an interface anyway, a test fails. Each test uses its own base
//! ID so that the tests can share the bus while running in parallel.

use proxgrip::can::codec::{MotorCommand, SensorSample};
use proxgrip::can::socket::{monotonic_now_ns, SocketCanTransport};
use proxgrip::can::{CanTransport, Codec, Finger, Frame, Message, MessageKind, TransportError};
use std::time::{Duration, Instant};

fn iface() -> String {
    std::env::var("PROXGRIP_IFACE").unwrap_or_else(|_| "vcan0".into())
}

/// Open one transport per ID list on `iface()`, or fail with the reason.
fn open<const N: usize>(test: &str, ids: [&[u16]; N]) -> Option<[SocketCanTransport; N]> {
    let mut out = Vec::with_capacity(N);
    for list in ids {
        match SocketCanTransport::open(&iface(), list) {
            Ok(t) => out.push(t),
            Err(e) => {
                // Ignored by default: whoever runs it asked for a bus.
                panic!(
                    "{test}: needs {} (kernel without CAN?): {e}; run it through tests/hil/run",
                    iface()
                );
            }
        }
    }
    out.try_into().ok()
}

/// Poll until a frame arrives or 1 s passes.
fn recv(t: &mut SocketCanTransport) -> Option<Frame> {
    let end = Instant::now() + Duration::from_secs(1);
    while Instant::now() < end {
        if let Some(f) = t.try_recv().expect("try_recv") {
            return Some(f);
        }
        std::thread::sleep(Duration::from_micros(100));
    }
    None
}

fn sensor() -> Message {
    Message::SensorSample(
        Finger::Right,
        SensorSample {
            rli: 0.0015,
            tof: 0.05,
            tof_below_min: false,
            tof_out_of_range: false,
            rli_saturated: false,
            sensor_fault: false,
            sample_time_us: 1234,
        },
    )
}

#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-suite runs it, see docs/hil.md"]
fn vcan_round_trip_with_monotonic_timestamp() {
    let codec = Codec::new(0x200, 2);
    let daemon_ids = [codec.id(MessageKind::SensorSample(Finger::Right))];
    let Some([mut daemon, mut sensor_node]) = open("vcan_round_trip", [&daemon_ids, &[]]) else {
        return;
    };
    let frame = codec.encode(&sensor(), 3).unwrap();
    let before = monotonic_now_ns();
    sensor_node.try_send(&frame).unwrap();
    let got = recv(&mut daemon).expect("frame on vcan");
    let after = monotonic_now_ns();
    assert!(
        got.timestamp_ns() >= before.saturating_sub(1_000_000) && got.timestamp_ns() <= after,
        "rx timestamp {} not within [{before}, {after}]",
        got.timestamp_ns()
    );
    let d = codec.decode(&got).unwrap();
    assert_eq!(d.counter, 3);
    assert_eq!(d.message.kind(), MessageKind::SensorSample(Finger::Right));
    assert_eq!((daemon.stats().rx, sensor_node.stats().tx), (1, 1));
}

#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-suite runs it, see docs/hil.md"]
fn vcan_kernel_filter_drops_foreign_ids() {
    let codec = Codec::new(0x210, 2);
    let wanted = codec.id(MessageKind::MotorCommand(Finger::Left));
    let Some([mut rx, mut tx]) = open("vcan_filter", [&[wanted], &[]]) else {
        return;
    };
    let cmd = Message::MotorCommand(
        Finger::Left,
        MotorCommand {
            force: -2.5,
            enable: true,
            mode: proxgrip::can::codec::DriveMode::Force,
        },
    );
    // Unwanted ID first, then an extended frame with the wanted number, then ours.
    tx.try_send(&Frame::new_standard(wanted + 1, &[0; 4]).unwrap())
        .unwrap();
    tx.try_send(&Frame::from_raw_id(u32::from(wanted), true, &[0; 4]).unwrap())
        .unwrap();
    tx.try_send(&codec.encode(&cmd, 0).unwrap()).unwrap();
    let got = recv(&mut rx).expect("frame");
    assert_eq!(got.raw_id(), u32::from(wanted));
    assert!(codec.decode(&got).is_ok());
    std::thread::sleep(Duration::from_millis(10));
    assert!(rx.try_recv().unwrap().is_none(), "filtered frames leaked");
}

#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run-suite runs it, see docs/hil.md"]
fn vcan_non_blocking_and_backpressure() {
    let Some([mut quiet, mut tx]) = open("vcan_nonblock", [&[0x7FF], &[]]) else {
        return;
    };
    let t0 = Instant::now();
    assert!(quiet.try_recv().unwrap().is_none());
    assert!(t0.elapsed() < Duration::from_millis(50), "try_recv blocked");
    // Flood without any reader draining our queue: the only acceptable
    // failure is counted backpressure, and no call may block.
    let f = Frame::new_standard(0x7FE, &[0; 8]).unwrap();
    let t0 = Instant::now();
    for _ in 0..20_000 {
        match tx.try_send(&f) {
            Ok(()) | Err(TransportError::Backpressure) => {}
            Err(e) => panic!("unexpected send error {e}"),
        }
    }
    assert!(t0.elapsed() < Duration::from_secs(5), "try_send blocked");
    let s = tx.stats();
    assert_eq!(s.tx + s.tx_dropped_backpressure, 20_000);
}

fn step_realtime_clock(by_s: i64) -> bool {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid, writable timespec; then the same clock is set (root only).
    unsafe {
        libc::clock_gettime(libc::CLOCK_REALTIME, &mut ts);
        ts.tv_sec += by_s as libc::time_t;
        libc::clock_settime(libc::CLOCK_REALTIME, &ts) == 0
    }
}

/// Failed while receive stamps came from the kernel's CLOCK_REALTIME socket
/// stamps: a wall-clock step between arrival and read made the frame look an
/// hour old (a false sensor timeout). Steps the guest's wall clock, so it
/// runs only in the throw-away HIL guest (`tests/hil/run-cargo-tests` leaves
/// it out natively) and refuses to run anywhere else.
#[test]
#[ignore = "needs vcan0 in the throw-away HIL guest: steps CLOCK_REALTIME"]
fn vcan_wall_clock_step_does_not_move_rx_stamps() {
    assert_eq!(
        std::env::var("PROXGRIP_HIL_WHERE").as_deref(),
        Ok("guest"),
        "steps the wall clock: run it only in the HIL guest (tests/hil/run)"
    );
    let codec = Codec::new(0x220, 2);
    let ids = [codec.id(MessageKind::SensorSample(Finger::Right))];
    let Some([mut daemon, mut sensor_node]) = open("vcan_wall_clock_step", [&ids, &[]]) else {
        return;
    };
    let before = monotonic_now_ns();
    sensor_node
        .try_send(&codec.encode(&sensor(), 1).unwrap())
        .unwrap();
    std::thread::sleep(Duration::from_millis(5)); // the frame waits in the socket
    assert!(
        step_realtime_clock(3600),
        "clock_settime (needs root in the guest)"
    );
    let got = recv(&mut daemon);
    assert!(step_realtime_clock(-3600), "clock_settime back");
    let got = got.expect("frame on vcan");
    let after = monotonic_now_ns();
    assert!(
        got.timestamp_ns() >= before && got.timestamp_ns() <= after,
        "rx stamp {} not within [{before}, {after}] after a wall-clock step",
        got.timestamp_ns()
    );
}
