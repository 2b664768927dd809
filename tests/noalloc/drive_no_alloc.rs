//! The drive backends allocate nothing per cycle: the CiA 402 master
//! through bring-up, enable, torque, an EMCY fault, its reset, a heartbeat
//! loss and the re-configuration after it; the MIT backend through enter,
//! torque, a timeout fault and its reset. Only the backend calls are
//! counted; the simulated devices run outside the counted region.

use proxgrip::can::Frame;
use proxgrip::drive::cia402::sim::SimDrive;
use proxgrip::drive::cia402::Cia402Drive;
use proxgrip::drive::mit::sim::MitSimActuator;
use proxgrip::drive::mit::{MitCodec, MitConfig, MitDrive, MitRanges};
use proxgrip::drive::{DriveBackend, DriveCommand, DriveRequest, DriveState, TxFrames};
use proxgrip::rt::alloc_count::{self, AllocStats};
use std::hint::black_box;

const MS: u64 = 1_000_000;

use crate::support::drives::{self, rpm_transmission as trans};

fn counted<R>(total: &mut AllocStats, f: impl FnOnce() -> R) -> R {
    alloc_count::start();
    let r = black_box(f());
    let n = alloc_count::stop();
    total.allocs += n.allocs;
    total.bytes += n.bytes;
    r
}

#[test]
fn cia402_master_cycles_allocate_nothing() {
    assert!(alloc_count::is_installed());
    let cfg = drives::cia402_backend();
    let mut m = Cia402Drive::new(5, cfg, trans(), 50.0);
    let mut sim = SimDrive::new(5, 128);
    let mut boot = TxFrames::new();
    sim.power_on(0, &mut boot);
    let mut total = AllocStats::default();
    let mut enabled = 0;
    let mut faults = 0;
    let sync = Frame::new_standard(0x080, &[]).unwrap();
    for k in 1..3000u64 {
        let now = k * MS;
        let reset = k == 1200 || k == 2100;
        let req = DriveRequest {
            command: DriveCommand::Force(2.0),
            fault_reset: reset,
            impedance: None,
        };
        let mut tx = TxFrames::new();
        counted(&mut total, || m.poll(now, &req, &mut tx));
        let mut back = TxFrames::new();
        for f in tx.iter() {
            sim.on_frame(now, f, &mut back);
        }
        sim.on_frame(now, &sync, &mut back);
        if k == 1000 {
            sim.inject_fault(0x2310, &mut back);
        }
        sim.poll(now, &mut back);
        for f in back.iter() {
            // Heartbeats lost between 1800 and 2000.
            if (1800..2000).contains(&k) && f.raw_id() == 0x705 {
                continue;
            }
            let f = f.with_timestamp(now + 300_000);
            counted(&mut total, || m.on_frame(now + 300_000, &f));
        }
        while m.events.pop().is_some() {}
        match m.feedback().state {
            DriveState::Enabled => enabled += 1,
            DriveState::Fault(_) => faults += 1,
            _ => {}
        }
    }
    assert!(
        enabled > 2000 && faults > 100,
        "enabled {enabled}, faulted {faults}"
    );
    assert_eq!(
        total,
        AllocStats::default(),
        "the CiA 402 backend allocated"
    );
}

#[test]
fn mit_backend_cycles_allocate_nothing() {
    let cfg = MitConfig {
        impedance_on_drive: true,
        ..drives::mit_backend()
    };
    let mut m = MitDrive::new(1, &cfg, cfg.ranges().unwrap(), trans());
    let mut sim = MitSimActuator::new(MitCodec::new(1, 0, MitRanges::AK80_9));
    let mut total = AllocStats::default();
    let mut enabled = 0;
    for k in 1..2000u64 {
        let now = k * MS;
        sim.faults.no_reply = (500..600).contains(&k);
        let req = DriveRequest {
            command: DriveCommand::Force(5.0),
            fault_reset: k == 700,
            // On-drive impedance from 800 on; 1200..1300 beyond ±p_max (refused).
            impedance: (k >= 800).then_some(proxgrip::drive::Impedance {
                k: 1000.0,
                d: 10.0,
                x_v1: if (1200..1300).contains(&k) {
                    0.05
                } else {
                    0.002
                },
                force_ff: 0.1,
            }),
        };
        sim.advance(now);
        let mut tx = TxFrames::new();
        counted(&mut total, || m.poll(now, &req, &mut tx));
        let mut back = TxFrames::new();
        for f in tx.iter() {
            sim.on_frame(now, f, &mut back);
        }
        for f in back.iter() {
            counted(&mut total, || m.on_frame(now, f));
        }
        while m.events.pop().is_some() {}
        if m.feedback().state == DriveState::Enabled {
            enabled += 1;
        }
    }
    assert!(enabled > 1500, "enabled {enabled}");
    assert!(m.impedance_commands > 500, "{}", m.impedance_commands);
    assert_eq!(m.impedance_refused, 100);
    assert_eq!(total, AllocStats::default(), "the MIT backend allocated");
}
