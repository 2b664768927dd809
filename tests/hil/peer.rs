//! The CiA 402 master and the simulated drive, each against an independent
//! CANopen implementation: the Python `canopen` package
//! (`tests/peer/canopen_peer.py`) on vcan0. Two halves written by one hand
//! agree on the same mistakes; a stack written elsewhere does not.
//!
//! Needs vcan0 and `pip install canopen python-can` (scripts/test installs
//! them): `tests/hil/run-suite -- peer::`.

use proxgrip::can::{CanTransport, SocketCanTransport};
use proxgrip::drive::cia402::sim::SimDrive;
use proxgrip::drive::cia402::{Cia402Config, Cia402Drive, Cia402Event};
use proxgrip::drive::{
    DriveBackend, DriveRequest, DriveState, DriveTransmission, TxFrames, VelocityUnit,
};
use proxgrip::rt::clock::now_ns;
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

const NODE: u8 = 5;

fn iface() -> String {
    std::env::var("PROXGRIP_IFACE").unwrap_or_else(|_| "vcan0".into())
}

fn peer(args: &[&str]) -> std::process::Child {
    let root = env!("CARGO_MANIFEST_DIR");
    Command::new("python3")
        .arg(format!("{root}/tests/peer/canopen_peer.py"))
        .args(args)
        .spawn()
        .expect("python3 tests/peer/canopen_peer.py")
}

fn eds() -> String {
    format!(
        "{}/docs/canopen/proxgrip-sim-402.eds",
        env!("CARGO_MANIFEST_DIR")
    )
}

#[test]
#[ignore = "needs vcan0 and the Python canopen package: tests/hil/run-suite -- peer::"]
fn python_canopen_master_drives_the_simulated_drive() {
    let iface = iface();
    let mut bus = SocketCanTransport::open(
        &iface,
        &[
            0x000,
            0x080,
            0x600 + u16::from(NODE),
            0x200 + u16::from(NODE),
        ],
    )
    .expect("open vcan");
    let stop = Arc::new(AtomicBool::new(false));
    let s2 = stop.clone();
    let sim = std::thread::spawn(move || {
        let mut sim = SimDrive::new(NODE, 128);
        let mut tx = TxFrames::new();
        sim.power_on(now_ns(), &mut tx);
        while !s2.load(Ordering::Relaxed) {
            let now = now_ns();
            while let Ok(Some(f)) = bus.try_recv() {
                sim.on_frame(now, &f, &mut tx);
            }
            sim.poll(now, &mut tx);
            for f in tx.iter() {
                let _ = bus.try_send(f);
            }
            tx.clear();
            std::thread::sleep(Duration::from_millis(1));
        }
        sim
    });
    let status = peer(&["master", &iface, &eds()]).wait().unwrap();
    stop.store(true, Ordering::Relaxed);
    let sim = sim.join().unwrap();
    assert!(
        status.success(),
        "Python master's checks failed (see its output)"
    );
    assert!(sim.syncs > 10, "SYNCs seen: {}", sim.syncs);
}

#[test]
#[ignore = "needs vcan0 and the Python canopen package: tests/hil/run-suite -- peer::"]
fn the_master_brings_up_a_python_canopen_402_slave() {
    let iface = iface();
    let dir = tempfile::tempdir().unwrap();
    let ready = dir.path().join("ready");
    let mut child = peer(&["drive", &iface, &eds(), "15", ready.to_str().unwrap()]);
    // Python starts slowly in the guest: wait until the slave has subscribed
    // (90 s were exceeded once under TCG at host load ~5: the import of
    // canopen and its EDS parse; a bound, not a figure).
    let t = std::time::Instant::now();
    while !ready.exists() {
        assert!(
            t.elapsed() < Duration::from_secs(240),
            "Python slave never became ready"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "Python slave exited early"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let n = u16::from(NODE);
    let mut bus = SocketCanTransport::open(
        &iface,
        &[0x580 + n, 0x700 + n, 0x080 + n, 0x180 + n, 0x280 + n],
    )
    .expect("open vcan");
    // Lenient timing for Python in the guest: 10 ms cycle, long timeouts.
    let cfg = Cia402Config {
        node_ids: [NODE, 6],
        master_node_id: 0x7E,
        cycle_us: 10_000,
        sdo_timeout_ms: 1500,
        boot_timeout_ms: 3000,
        heartbeat_ms: 100,
        heartbeat_timeout_ms: 2000,
        feedback_timeout_ms: 1500,
        rpdo_timeout_ms: 1000,
        transition_timeout_ms: 2000,
        rated_torque_min_nm: 0.01,
        rated_torque_max_nm: 10.0,
        max_torque_permille: 1000,
        retry_ms: 1000,
        allow_without_drive_torque_limit: false,
    };
    cfg.validate().unwrap();
    let trans = DriveTransmission {
        pinion_radius_m: Some(0.01),
        screw_lead_m: None,
        gear_ratio: 20.0,
        efficiency: 0.8,
        direction: 1,
        open_position_m: 0.0,
        counts_per_rev: 4096,
        velocity_unit: VelocityUnit::Rpm,
    };
    // 50 N through the transmission: 244 ‰ of the peer's 128 mN·m (0x6072).
    let mut m = Cia402Drive::new(NODE, cfg, trans, 50.0);
    let t0 = now_ns();
    let mut enabled_at = None;
    let mut log = Vec::new();
    while now_ns() - t0 < 13_000_000_000 {
        let now = now_ns();
        while let Ok(Some(f)) = bus.try_recv() {
            m.on_frame(now, &f);
        }
        let mut tx = TxFrames::new();
        m.poll(now, &DriveRequest::force(1.0), &mut tx);
        for f in tx.iter() {
            let _ = bus.try_send(f);
        }
        let _ = bus.try_send(&proxgrip::can::Frame::new_standard(0x080, &[]).unwrap());
        while let Some(e) = m.events.pop() {
            log.push(format!("{e:?}"));
        }
        if m.feedback().state == DriveState::Enabled && enabled_at.is_none() {
            enabled_at = Some(now);
        }
        if enabled_at.is_some_and(|t| now - t > 2_000_000_000) {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let fb = m.feedback();
    for l in &log {
        println!("{l}");
    }
    println!("final: {fb:?} startup error: {:?}", m.startup_error());
    let status = child.wait().unwrap();
    assert!(
        enabled_at.is_some(),
        "never reached Operation Enabled: {fb:?}"
    );
    // The rated torque came from the EDS default... the Python slave has 0x6076 = 0
    // unless the EDS gives one; see the events for what was read.
    assert!(
        log.iter().any(|l| l.contains("Operational")),
        "no Operational event"
    );
    assert!(
        status.success(),
        "Python slave's checks failed (see its output)"
    );
    let _ = Cia402Event::ErrorCode(0);
}
