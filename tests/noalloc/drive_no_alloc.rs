//! The drive backends allocate nothing per cycle: the CiA 402 master
//! through bring-up, enable, torque, an EMCY fault, its reset, a heartbeat
//! loss and the re-configuration after it; the MIT backend through enter,
//! torque, a timeout fault and its reset. Only the backend calls are
//! counted; the simulated devices run outside the counted region.

use proxgrip::can::Frame;
use proxgrip::drive::cia402::sim::SimDrive;
use proxgrip::drive::cia402::{Cia402Config, Cia402Drive};
use proxgrip::drive::mit::sim::MitSimActuator;
use proxgrip::drive::mit::{MitCodec, MitConfig, MitDrive, MitModel, MitRanges};
use proxgrip::drive::{
    DriveBackend, DriveCommand, DriveRequest, DriveState, DriveTransmission, TxFrames, VelocityUnit,
};
use proxgrip::rt::alloc_count::{self, AllocStats};
use std::hint::black_box;

const MS: u64 = 1_000_000;

fn trans() -> DriveTransmission {
    DriveTransmission {
        pinion_radius_m: Some(0.01),
        screw_lead_m: None,
        gear_ratio: 20.0,
        efficiency: 0.8,
        direction: 1,
        open_position_m: 0.0,
        counts_per_rev: 4096,
        velocity_unit: VelocityUnit::Rpm,
    }
}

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
    let cfg = Cia402Config {
        node_ids: [5, 6],
        master_node_id: 0x7E,
        cycle_us: 1000,
        sdo_timeout_ms: 20,
        boot_timeout_ms: 200,
        heartbeat_ms: 10,
        heartbeat_timeout_ms: 35,
        feedback_timeout_ms: 10,
        rpdo_timeout_ms: 20,
        transition_timeout_ms: 20,
        rated_torque_min_nm: 0.01,
        rated_torque_max_nm: 10.0,
        max_torque_permille: 2000,
        retry_ms: 500,
        allow_without_drive_torque_limit: false,
    };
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
        node_ids: [1, 2],
        model: Some(MitModel::Ak80_9),
        p_max: None,
        v_max: None,
        t_max: None,
        kp_max: None,
        kd_max: None,
        reply_id: 0,
        feedback_timeout_ms: 10,
        max_temperature_c: 80,
        impedance_on_drive: true,
        actuator_can_timeout_ms: 0,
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
