//! The CiA 402 master (`proxgrip::drive::cia402::Cia402Drive`) against the
//! simulated drive (`cia402::sim::SimDrive`) in virtual time: bring-up,
//! power state machine, faults and every pitfall the drive can simulate.

use embedded_can::Frame as _;
use proxgrip::can::Frame;
use proxgrip::drive::cia402::power::PowerState;
use proxgrip::drive::cia402::sdo::{AbortCode, SdoError};
use proxgrip::drive::cia402::sim::{FixedMapping, SimDrive, SimPitfalls};
use proxgrip::drive::cia402::startup::{StartupError, StartupEvent, Step};
use proxgrip::drive::cia402::{Cia402Config, Cia402Drive, Cia402Event};
use proxgrip::drive::{
    DriveBackend, DriveCommand, DriveRequest, DriveState, FaultCause, NotReady, TxFrames,
};

const MS: u64 = 1_000_000;
/// The drive under test: the first of [`cfg`]'s node IDs.
pub(crate) const NODE: u8 = 5;
const RATED_MNM: u32 = 128; // 0.128 N·m, a 40 W EC motor
/// `control.force_limit` [N]: 50 N · (10 mm / 20) / 0.8 = 31.25 mN·m at the
/// shaft = 244.14 ‰ of 128 mN·m, so 0x6072 = 244.
const FORCE_LIMIT: f64 = 50.0;

use crate::support::drives::{cia402_backend as cfg, rpm_transmission as trans};

/// The master and one simulated drive (node [`NODE`]) in virtual time; also
/// used by the EDS test (`drive_eds`) for the objects the start-up accesses.
pub(crate) struct Rig {
    master: Cia402Drive,
    pub(crate) sim: SimDrive,
    now: u64,
    /// Drop frames from the drive for which this returns true.
    drop_from_drive: fn(&Frame) -> bool,
    /// Drop the first frame to the drive for which this returns true (a
    /// drive that fell behind and kept only the newer RPDO).
    drop_to_drive_once: Option<fn(&Frame) -> bool>,
    /// The master is dead (sends nothing, SYNC stops too).
    master_dead: bool,
    /// Every frame the master sent, with its time.
    pub(crate) sent: Vec<(u64, Frame)>,
    /// Every frame the master received from the drive.
    pub(crate) received: Vec<Frame>,
    events: Vec<Cia402Event>,
}

impl Rig {
    pub(crate) fn new(p: SimPitfalls) -> Self {
        Self::with(p, cfg(), FORCE_LIMIT)
    }

    fn with(p: SimPitfalls, c: Cia402Config, force_limit: f64) -> Self {
        c.validate().unwrap();
        trans().validate().unwrap();
        let mut sim = SimDrive::new(NODE, RATED_MNM);
        sim.pitfalls = p;
        let mut boot = TxFrames::new();
        sim.power_on(0, &mut boot);
        Self {
            master: Cia402Drive::new(NODE, c, trans(), force_limit),
            sim,
            now: 0,
            drop_from_drive: |_| false,
            drop_to_drive_once: None,
            master_dead: false,
            sent: Vec::new(),
            received: Vec::new(),
            events: Vec::new(),
        }
    }

    fn cycle(&mut self, req: DriveRequest) {
        self.now += MS;
        let mut to_master = TxFrames::new();
        if !self.master_dead {
            let mut tx = TxFrames::new();
            self.master.poll(self.now, &req, &mut tx);
            assert_eq!(tx.overflow(), 0);
            for f in tx.iter() {
                self.sent.push((self.now, *f));
                if self.drop_to_drive_once.is_some_and(|d| d(f)) {
                    self.drop_to_drive_once = None;
                    continue;
                }
                self.sim.on_frame(self.now, f, &mut to_master);
            }
            // The daemon's SYNC producer (CiA 301 COB-ID 0x080), after the RPDO.
            let sync = Frame::new_standard(0x080, &[]).unwrap();
            self.sim.on_frame(self.now, &sync, &mut to_master);
        }
        self.sim.poll(self.now, &mut to_master);
        let at = self.now + 300_000;
        for f in to_master.iter() {
            if (self.drop_from_drive)(f) || self.master_dead {
                continue;
            }
            self.received.push(*f);
            self.master.on_frame(at, &f.with_timestamp(at));
        }
        while let Some(e) = self.master.events.pop() {
            self.events.push(e);
        }
    }

    /// A rig whose drive the master brought up to Operation Enabled.
    pub(crate) fn enabled(p: SimPitfalls) -> Self {
        let mut rig = Rig::new(p);
        rig.run_until(300, DriveRequest::force(1.0), enabled);
        rig
    }

    /// A rig whose start-up failed within `periods`, and its error.
    fn start_fails(p: SimPitfalls, periods: usize) -> (Self, StartupError) {
        let mut rig = Rig::new(p);
        rig.run(periods, DriveRequest::force(1.0));
        let err = rig.master.startup_error().expect("start-up must fail");
        (rig, err)
    }

    pub(crate) fn run(&mut self, n: usize, req: DriveRequest) {
        for _ in 0..n {
            self.cycle(req);
        }
    }

    pub(crate) fn run_until(
        &mut self,
        max: usize,
        req: DriveRequest,
        f: impl Fn(&DriveState) -> bool,
    ) -> usize {
        for i in 0..max {
            self.cycle(req);
            if f(&self.master.feedback().state) {
                return i + 1;
            }
        }
        panic!(
            "state not reached in {max} cycles: {:?}, startup error {:?}, events {:#?}",
            self.master.feedback(),
            self.master.startup_error(),
            self.events
        );
    }

    fn state(&self) -> DriveState {
        self.master.feedback().state
    }

    fn refused(&self) -> Vec<(u16, u8, AbortCode)> {
        self.events
            .iter()
            .filter_map(|e| match e {
                Cia402Event::Startup(StartupEvent::Refused { step, code, .. }) => {
                    let (i, s) = step.object();
                    Some((i, s, *code))
                }
                _ => None,
            })
            .collect()
    }

    /// Controlwords the master sent in RPDOs (default mapping: bytes 0..2).
    fn controlwords(&self) -> Vec<u16> {
        self.sent
            .iter()
            .filter(|(_, f)| f.raw_id() == 0x200 + u32::from(NODE))
            .map(|(_, f)| u16::from_le_bytes([f.data8()[0], f.data8()[1]]))
            .collect()
    }
}

pub(crate) fn enabled(s: &DriveState) -> bool {
    *s == DriveState::Enabled
}

#[test]
fn bring_up_configures_every_object_and_reaches_operation_enabled() {
    let mut rig = Rig::new(SimPitfalls::default());
    assert!(matches!(rig.state(), DriveState::NotReady(_)));
    let n = rig.run_until(300, DriveRequest::force(1.0), enabled);
    assert!(n < 150, "{n} cycles");
    // What the master configured, read back from the drive's dictionary.
    assert_eq!(rig.sim.get(0x6060, 0), 10);
    assert_eq!(rig.sim.get(0x1600, 0), 2);
    assert_eq!(rig.sim.get(0x1A00, 0), 3);
    assert_eq!(rig.sim.get(0x1A00, 3), 0x6077_0010);
    assert_eq!(rig.sim.get(0x1A01, 1), 0x606C_0020);
    assert_eq!(rig.sim.get(0x1400, 2), 1);
    assert_eq!(rig.sim.get(0x1800, 2), 1);
    assert_eq!(rig.sim.get(0x1400, 5), 20);
    assert_eq!(rig.sim.get(0x1006, 0), 1000);
    assert_eq!(rig.sim.get(0x1017, 0), 10);
    // ⌊244.14⌋ ‰, not the configured cap of 2000 ‰.
    assert_eq!(rig.sim.get(0x6072, 0), 244);
    assert_eq!(rig.master.operational().unwrap().max_torque_permille, 244);
    assert_eq!(rig.sim.get(0x6007, 0), 2);
    let op = rig.master.operational().unwrap();
    assert!((op.rated_torque_nm - 0.128).abs() < 1e-12);
    assert!(op.heartbeat && !op.needs_master_heartbeat);
    // Every step was reported with its object; these are all in the log.
    let objects: Vec<(u16, u8)> = rig
        .events
        .iter()
        .filter_map(|e| match e {
            Cia402Event::Startup(StartupEvent::Done { step, .. }) => Some(step.object()),
            _ => None,
        })
        .collect();
    for o in [
        (0x1000, 0),
        (0x6040, 0),
        (0x6060, 0),
        (0x6061, 0),
        (0x1600, 1),
        (0x1600, 2),
        (0x1A00, 3),
        (0x1A01, 1),
        (0x1400, 5),
        (0x6007, 0),
        (0x1006, 0),
        (0x1017, 0),
        (0x6076, 0),
    ] {
        assert!(objects.contains(&o), "{o:x?} not reported: {objects:x?}");
    }
    assert!(rig.refused().is_empty(), "{:?}", rig.refused());
}

#[test]
fn power_states_advance_one_transition_per_cycle() {
    let rig = Rig::enabled(SimPitfalls::default());
    let cws = rig.controlwords();
    let mut distinct: Vec<u16> = cws.clone();
    distinct.dedup();
    // shutdown → switch on → enable operation, each once before the next.
    assert_eq!(&distinct[..3], &[0x0006, 0x0007, 0x000F], "{cws:x?}");
    assert_eq!(rig.sim.power_state(), PowerState::OperationEnabled);
}

#[test]
fn force_becomes_target_torque_in_permille_and_feedback_is_in_metres() {
    let mut rig = Rig::enabled(SimPitfalls::default());
    rig.run(3, DriveRequest::force(2.0));
    // 2 N · (10 mm / 20) / 0.8 = 1.25 mN·m = 9.77 ‰ of 128 mN·m → 10 ‰.
    assert_eq!(rig.sim.get(0x6071, 0) as u16 as i16, 10);
    assert!((rig.sim.torque() - 0.00128).abs() < 1e-9);
    let x0 = rig.master.feedback().position;
    rig.run(50, DriveRequest::force(2.0));
    let fb = rig.master.feedback();
    assert!(fb.position > x0 && fb.velocity > 0.0, "{fb:?}");
    // Torque actual 10 ‰ → 1.28 mN·m · 0.8 / 0.5 mm = 2.05 N.
    assert!((fb.force.unwrap() - 2.048).abs() < 1e-9, "{fb:?}");
    // Disabled: shutdown to Ready to switch on, zero torque.
    rig.run(3, DriveRequest::DISABLED);
    assert_eq!(rig.state(), DriveState::Ready);
    assert_eq!(rig.sim.torque(), 0.0);
}

#[test]
fn a_force_beyond_the_torque_limit_faults_instead_of_clamping() {
    let mut rig = Rig::enabled(SimPitfalls::default());
    // 2000 ‰ of 128 mN·m = 256 mN·m ≈ 410 N at the fingertip.
    rig.run(2, DriveRequest::force(500.0));
    let DriveState::Fault(f) = rig.state() else {
        panic!("{:?}", rig.state())
    };
    assert_eq!(f.cause, FaultCause::Unencodable);
    rig.run(3, DriveRequest::force(500.0));
    assert_eq!(rig.sim.torque(), 0.0);
}

#[test]
fn quick_stop_reaches_quick_stop_active_with_zero_torque() {
    let mut rig = Rig::enabled(SimPitfalls::default());
    rig.run(3, DriveRequest::new(DriveCommand::QuickStop));
    assert_eq!(rig.sim.power_state(), PowerState::QuickStopActive);
    assert_eq!(rig.state(), DriveState::QuickStopActive);
    assert_eq!(rig.sim.torque(), 0.0);
    // And back: disable voltage, then the enable sequence again.
    rig.run_until(20, DriveRequest::force(1.0), enabled);
}

#[test]
fn fixed_usable_mapping_is_read_back_and_used() {
    let mut rig = Rig::enabled(SimPitfalls {
        fixed_mapping: Some(FixedMapping::Usable),
        ..Default::default()
    });
    let fixed: Vec<u16> = rig
        .events
        .iter()
        .filter_map(|e| match e {
            Cia402Event::Startup(StartupEvent::FixedMapping { pdo }) => Some(*pdo),
            _ => None,
        })
        .collect();
    assert_eq!(fixed, [0x1600, 0x1A00, 0x1A01]);
    // The drive's RPDO has torque first, controlword second: the master must follow it.
    rig.run(3, DriveRequest::force(2.0));
    assert_eq!(rig.sim.get(0x6071, 0) as u16 as i16, 10);
    assert_eq!(rig.sim.power_state(), PowerState::OperationEnabled);
    rig.run(30, DriveRequest::force(2.0));
    let fb = rig.master.feedback();
    assert!(
        fb.position > 0.0 && fb.velocity > 0.0 && fb.force.is_some(),
        "{fb:?}"
    );
}

#[test]
fn fixed_mapping_without_velocity_is_refused_naming_the_object() {
    let (rig, err) = Rig::start_fails(
        SimPitfalls {
            fixed_mapping: Some(FixedMapping::LacksVelocity),
            ..Default::default()
        },
        200,
    );
    assert!(
        matches!(err, StartupError::MappingMissing { .. }),
        "{err:?}"
    );
    let text = err.to_string();
    assert!(text.contains("0x606c (velocity actual value)"), "{text}");
    let DriveState::Fault(f) = rig.state() else {
        panic!()
    };
    assert_eq!(f.cause, FaultCause::Configuration);
}

/// A fixed mapping entry whose length is not its object's data type length
/// would be packed/unpacked at that length: 0x6071 as 8 bits sends the low
/// byte of the torque (-300 ‰ = 0xFED4 arrives as 0xD4 = -44, +200 ‰ as
/// 0xC8 = -56: sign flipped), 0x6064 as 16 bits wraps the position.
#[test]
fn a_fixed_mapping_entry_of_the_wrong_length_is_refused_naming_pdo_object_and_lengths() {
    // (object, the PDO the simulated drive maps it in, its data type length [bit])
    let objects: [(u16, u16, u8); 9] = [
        (0x6040, 0x1600, 16),
        (0x6071, 0x1600, 16),
        (0x6060, 0x1600, 8),
        (0x6072, 0x1600, 16),
        (0x60B2, 0x1600, 16),
        (0x6041, 0x1A00, 16),
        (0x6064, 0x1A00, 32),
        (0x606C, 0x1A01, 32),
        (0x6077, 0x1A01, 16),
    ];
    for (index, pdo, expected) in objects {
        for bits in [8u8, 16, 24, 32] {
            let mut rig = Rig::new(SimPitfalls {
                fixed_mapping: Some(FixedMapping::MappedAs { index, bits }),
                ..Default::default()
            });
            if bits == expected {
                // The same layout at the right length is used.
                rig.run_until(300, DriveRequest::force(1.0), enabled);
                continue;
            }
            rig.run(300, DriveRequest::force(1.0));
            let err = rig.master.startup_error().unwrap_or_else(|| {
                panic!(
                    "{index:#06x} mapped as {bits} bits (data type {expected}) accepted: {:?}",
                    rig.state()
                )
            });
            let text = err.to_string();
            let (p, i) = (format!("{pdo:#06x}"), format!("{index:#06x} ("));
            let (b, e) = (format!(" {bits} bits"), format!(" {expected}"));
            for part in [&p, &i, &b, &e] {
                assert!(text.contains(part.as_str()), "{part:?} not in {text}");
            }
            let DriveState::Fault(f) = rig.state() else {
                panic!("{index:#06x} as {bits} bits: {:?}", rig.state())
            };
            assert_eq!(f.cause, FaultCause::Configuration);
            assert_ne!(rig.sim.power_state(), PowerState::OperationEnabled);
            assert_eq!(rig.sim.torque(), 0.0);
        }
    }
    // A 16-bit target torque mapped as 8 bits: the sign would flip.
    let (_, err) = Rig::start_fails(
        SimPitfalls {
            fixed_mapping: Some(FixedMapping::MappedAs {
                index: 0x6071,
                bits: 8,
            }),
            ..Default::default()
        },
        300,
    );
    assert_eq!(
        err,
        StartupError::MappingLength {
            pdo: 0x1600,
            index: 0x6071,
            bits: 8,
            expected: 16
        }
    );
    assert_eq!(
        err.to_string(),
        "0x1600: the drive's fixed PDO mapping maps 0x6071 (target torque) with 8 bits, its data type has 16; refused"
    );
}

#[test]
fn refused_heartbeat_producer_is_logged_and_guarded_by_tpdo_timeout() {
    let mut rig = Rig::enabled(SimPitfalls {
        refuse_heartbeat_producer: true,
        ..Default::default()
    });
    assert_eq!(rig.refused(), [(0x1017, 0, AbortCode::NO_OBJECT)]);
    assert!(!rig.master.operational().unwrap().heartbeat);
    // Guarding falls to the TPDO timeout: drop all TPDOs.
    rig.drop_from_drive = |f| f.raw_id() == 0x185 || f.raw_id() == 0x285;
    rig.run(12, DriveRequest::force(1.0));
    let DriveState::Fault(f) = rig.state() else {
        panic!("{:?}", rig.state())
    };
    assert_eq!(f.cause, FaultCause::FeedbackTimeout);
}

#[test]
fn refused_rpdo_timer_falls_back_to_the_drives_heartbeat_consumer() {
    let mut rig = Rig::enabled(SimPitfalls {
        refuse_rpdo_timer: true,
        ..Default::default()
    });
    assert_eq!(rig.refused(), [(0x1400, 5, AbortCode::NO_SUBINDEX)]);
    assert_eq!(rig.sim.get(0x1016, 1), 0x7E << 16 | 20);
    assert!(rig.master.operational().unwrap().needs_master_heartbeat);
    rig.run(30, DriveRequest::force(2.0));
    let hbs = rig.sent.iter().filter(|(_, f)| f.raw_id() == 0x77E).count();
    assert!(hbs >= 4, "master heartbeats: {hbs}");
    assert!(rig.sim.torque() > 0.0);
    // proxgripd dies: the drive's consumer times out and disables voltage (0x6007 = 2).
    rig.master_dead = true;
    rig.run(40, DriveRequest::force(2.0));
    assert_eq!(rig.sim.torque(), 0.0);
    assert_eq!(rig.sim.power_state(), PowerState::SwitchOnDisabled);
}

#[test]
fn no_drive_watchdog_at_all_refuses_to_start() {
    let mut rig = Rig::new(SimPitfalls {
        refuse_rpdo_timer: true,
        refuse_consumer_heartbeat: true,
        ..Default::default()
    });
    rig.run(200, DriveRequest::force(1.0));
    assert_eq!(
        rig.master.startup_error(),
        Some(StartupError::NoDriveWatchdog)
    );
}

#[test]
fn master_death_lets_the_drives_rpdo_timeout_zero_the_torque() {
    let mut rig = Rig::enabled(SimPitfalls::default());
    rig.run(5, DriveRequest::force(2.0));
    assert!(rig.sim.torque() > 0.0);
    rig.master_dead = true;
    rig.run(19, DriveRequest::force(2.0));
    assert!(rig.sim.torque() > 0.0, "within the 20 ms RPDO timeout");
    rig.run(3, DriveRequest::force(2.0));
    assert_eq!(rig.sim.torque(), 0.0);
    // 0x6007 = 2, as the master configured it: disable voltage.
    assert_eq!(rig.sim.power_state(), PowerState::SwitchOnDisabled);
    assert_eq!(rig.sim.get(0x603F, 0), 0x8250);
    assert_eq!(rig.sim.rpdo_timeouts, 1);
}

fn not_ready_power(s: &DriveState) -> bool {
    *s == DriveState::NotReady(NotReady::PowerStage)
}

#[test]
fn sto_low_and_dc_bus_off_report_not_ready_and_keep_trying() {
    for p in [
        SimPitfalls {
            sto_low: true,
            ..Default::default()
        },
        SimPitfalls {
            dc_bus_off: true,
            ..Default::default()
        },
    ] {
        let mut rig = Rig::new(p);
        rig.run_until(400, DriveRequest::force(1.0), not_ready_power);
        rig.run(200, DriveRequest::force(1.0));
        assert!(not_ready_power(&rig.state()), "{:?}", rig.state());
        assert!(rig.master.startup_error().is_none());
        assert_eq!(rig.sim.torque(), 0.0);
        // STO released / DC bus on: the master was still trying.
        rig.sim.pitfalls = SimPitfalls::default();
        rig.run_until(10, DriveRequest::force(1.0), enabled);
    }
}

#[test]
fn a_silent_sdo_server_fails_the_start_up_and_it_is_retried() {
    let mut rig = Rig::new(SimPitfalls {
        sdo_silent: true,
        ..Default::default()
    });
    rig.run(100, DriveRequest::force(1.0));
    assert_eq!(
        rig.master.startup_error(),
        Some(StartupError::Sdo {
            step: Step::DeviceType.name(),
            err: SdoError::Timeout {
                index: 0x1000,
                sub: 0
            }
        })
    );
    let resets = |rig: &Rig| {
        rig.sent
            .iter()
            .filter(|(_, f)| f.raw_id() == 0 && f.data() == [0x82, NODE])
            .count()
    };
    assert_eq!(resets(&rig), 1);
    rig.sim.pitfalls.sdo_silent = false;
    rig.run_until(800, DriveRequest::force(1.0), enabled);
    assert_eq!(resets(&rig), 2, "retried after retry_ms");
}

#[test]
fn implausible_rated_torque_and_missing_cst_refuse_to_start() {
    for (mnm, p, check) in [
        (0u32, SimPitfalls::default(), "rated"),
        (50_000, SimPitfalls::default(), "rated"),
        (
            RATED_MNM,
            SimPitfalls {
                no_cst: true,
                ..Default::default()
            },
            "cst",
        ),
    ] {
        let mut sim = SimDrive::new(NODE, mnm);
        sim.pitfalls = p;
        let mut rig = Rig::new(p);
        let mut boot = TxFrames::new();
        sim.power_on(0, &mut boot);
        rig.sim = sim;
        rig.run(200, DriveRequest::force(1.0));
        let err = rig.master.startup_error().expect("must refuse");
        match check {
            "rated" => assert!(
                matches!(err, StartupError::RatedTorque { mnm: m, .. } if m == mnm),
                "{err:?}"
            ),
            _ => assert_eq!(
                err,
                StartupError::Sdo {
                    step: Step::ModeWrite.name(),
                    err: SdoError::Abort {
                        index: 0x6060,
                        sub: 0,
                        code: AbortCode::INVALID_VALUE
                    }
                }
            ),
        }
        assert!(err.to_string().len() > 20);
    }
}

#[test]
fn emcy_faults_with_its_code_and_fault_reset_recovers() {
    let mut rig = Rig::enabled(SimPitfalls {
        persistent_fault: true,
        ..Default::default()
    });
    let mut tx = TxFrames::new();
    rig.sim.inject_fault(0x2310, &mut tx);
    let at = rig.now + 100_000;
    for f in tx.iter() {
        rig.master.on_frame(at, &f.with_timestamp(at));
    }
    rig.run(2, DriveRequest::force(1.0));
    let DriveState::Fault(f) = rig.state() else {
        panic!("{:?}", rig.state())
    };
    assert_eq!((f.cause, f.code), (FaultCause::Emergency, 0x2310));
    assert_eq!(f.text(), "continuous overcurrent");
    assert_eq!(rig.sim.torque(), 0.0);
    // Reset while the cause persists: still faulted.
    rig.run(1, DriveRequest::force(1.0).with_reset());
    rig.run(10, DriveRequest::force(1.0));
    assert!(
        matches!(rig.state(), DriveState::Fault(_)),
        "{:?}",
        rig.state()
    );
    // Cause gone: the next reset recovers, and the master enables again.
    rig.sim.clear_fault_cause();
    rig.run(1, DriveRequest::force(1.0).with_reset());
    rig.run_until(20, DriveRequest::force(1.0), enabled);
}

#[test]
fn a_fault_reset_the_drive_misses_once_still_resets_it() {
    let mut rig = Rig::enabled(SimPitfalls::default());
    let mut tx = TxFrames::new();
    rig.sim.inject_fault(0x2310, &mut tx);
    let at = rig.now + 100_000;
    for f in tx.iter() {
        rig.master.on_frame(at, &f.with_timestamp(at));
    }
    rig.run(2, DriveRequest::force(1.0));
    assert!(matches!(rig.state(), DriveState::Fault(_)));
    // The first RPDO with bit 7 high never reaches the drive.
    rig.drop_to_drive_once =
        Some(|f| f.raw_id() == 0x200 + u32::from(NODE) && f.data8()[0] & 0x80 != 0);
    rig.run(1, DriveRequest::force(1.0).with_reset());
    rig.run_until(20, DriveRequest::force(1.0), enabled);
    assert!(rig.drop_to_drive_once.is_none(), "an RPDO was dropped");
    assert_eq!(rig.sim.power_state(), PowerState::OperationEnabled);
}

#[test]
fn a_statusword_fault_without_emcy_reads_0x603f() {
    let mut rig = Rig::enabled(SimPitfalls::default());
    rig.drop_from_drive = |f| f.raw_id() == 0x85;
    let mut tx = TxFrames::new();
    rig.sim.inject_fault(0x4310, &mut tx);
    rig.run(5, DriveRequest::force(1.0));
    let DriveState::Fault(f) = rig.state() else {
        panic!("{:?}", rig.state())
    };
    assert_eq!((f.cause, f.code), (FaultCause::DriveReported, 0x4310));
    assert_eq!(f.text(), "excess temperature drive");
}

#[test]
fn heartbeat_loss_is_a_fault_and_clear_reconfigures() {
    let mut rig = Rig::enabled(SimPitfalls::default());
    rig.run(50, DriveRequest::force(1.0));
    assert_eq!(rig.state(), DriveState::Enabled);
    rig.drop_from_drive = |f| f.raw_id() == 0x705;
    // The last heartbeat came < 10 ms before the drop: 35 ms timeout.
    rig.run(25, DriveRequest::force(1.0));
    assert_eq!(
        rig.state(),
        DriveState::Enabled,
        "within 35 ms of the last heartbeat"
    );
    rig.run(12, DriveRequest::force(1.0));
    let DriveState::Fault(f) = rig.state() else {
        panic!("{:?}", rig.state())
    };
    assert_eq!(f.cause, FaultCause::HeartbeatLost);
    assert_eq!(
        rig.sim.torque(),
        0.0,
        "master shuts the drive down on its own fault"
    );
    rig.drop_from_drive = |_| false;
    rig.run(1, DriveRequest::force(1.0).with_reset());
    rig.run_until(300, DriveRequest::force(1.0), enabled);
}

#[test]
fn a_drive_reboot_in_operation_is_noticed() {
    let mut rig = Rig::enabled(SimPitfalls::default());
    let mut tx = TxFrames::new();
    rig.sim.power_on(rig.now, &mut tx);
    let at = rig.now + 100_000;
    for f in tx.iter() {
        rig.master.on_frame(at, &f.with_timestamp(at));
    }
    rig.run(1, DriveRequest::force(1.0));
    let DriveState::Fault(f) = rig.state() else {
        panic!("{:?}", rig.state())
    };
    assert_eq!(f.cause, FaultCause::HeartbeatLost);
}

#[test]
fn segmented_upload_of_the_device_name_against_the_simulated_drive() {
    use proxgrip::drive::cia402::sdo::SdoClient;
    let mut sim = SimDrive::new(NODE, RATED_MNM);
    let mut tx = TxFrames::new();
    sim.power_on(0, &mut tx);
    let mut c = SdoClient::new(NODE, 10 * MS);
    let mut req = c.upload(0, 0x1008, 0).unwrap();
    for _ in 0..10 {
        let mut resp = TxFrames::new();
        sim.on_frame(0, &req.take().unwrap(), &mut resp);
        let f = *resp.iter().next().unwrap();
        let mut out = None;
        if let Some(r) = c.on_frame(0, &f, &mut out) {
            assert_eq!(r.unwrap().bytes(), b"proxgrip-sim-402");
            return;
        }
        req = out;
    }
    panic!("upload did not finish");
}

#[test]
fn the_sdo_server_refuses_what_cia301_says() {
    use proxgrip::drive::cia402::sdo::SdoClient;
    let mut sim = SimDrive::new(NODE, RATED_MNM);
    let mut tx = TxFrames::new();
    sim.power_on(0, &mut tx);
    let mut c = SdoClient::new(NODE, 10 * MS);
    let mut ask = |c: &mut SdoClient, f: Option<Frame>| {
        let mut resp = TxFrames::new();
        sim.on_frame(0, &f.unwrap(), &mut resp);
        let mut out = None;
        let f = *resp.iter().next().unwrap();
        c.on_frame(0, &f, &mut out).unwrap()
    };
    let abort = |index, sub, code| Err(SdoError::Abort { index, sub, code });
    let f = c.download(0, 0x6041, 0, &[1, 0]).unwrap();
    assert_eq!(ask(&mut c, f), abort(0x6041, 0, AbortCode::READ_ONLY));
    let f = c.download(0, 0x2000, 0, &[1]).unwrap();
    assert_eq!(ask(&mut c, f), abort(0x2000, 0, AbortCode::NO_OBJECT));
    let f = c.upload(0, 0x1400, 9).unwrap();
    assert_eq!(ask(&mut c, f), abort(0x1400, 9, AbortCode::NO_SUBINDEX));
    let f = c.download(0, 0x6060, 0, &[10, 0]).unwrap();
    assert_eq!(ask(&mut c, f), abort(0x6060, 0, AbortCode::LENGTH));
    // Mapping changes only with the PDO invalid.
    let f = c.download(0, 0x1600, 0, &[0]).unwrap();
    assert_eq!(ask(&mut c, f), abort(0x1600, 0, AbortCode::DEVICE_STATE));
    let f = c
        .download(0, 0x1400, 1, &0x8000_0205u32.to_le_bytes())
        .unwrap();
    assert!(ask(&mut c, f).is_ok());
    let f = c
        .download(0, 0x1600, 1, &0x6041_0010u32.to_le_bytes())
        .unwrap();
    assert_eq!(
        ask(&mut c, f),
        abort(0x1600, 1, AbortCode::DEVICE_STATE),
        "count not 0"
    );
    let f = c.download(0, 0x1600, 0, &[0]).unwrap();
    assert!(ask(&mut c, f).is_ok());
    let f = c
        .download(0, 0x1600, 1, &0x6041_0010u32.to_le_bytes())
        .unwrap();
    assert_eq!(
        ask(&mut c, f),
        abort(0x1600, 1, AbortCode::NOT_MAPPABLE),
        "statusword in an RPDO"
    );
    let f = c
        .download(0, 0x1600, 1, &0x6072_0010u32.to_le_bytes())
        .unwrap();
    assert_eq!(ask(&mut c, f), abort(0x1600, 1, AbortCode::NOT_MAPPABLE));
}

mod garbage {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]
        /// Random frames on every COB-ID of the node, at every phase of the
        /// bring-up: nothing panics, and the master still reaches an
        /// answerable state (fault or not, never a stuck panic).
        #[test]
        fn garbage_on_our_cob_ids_never_panics(
            frames in proptest::collection::vec(
                (prop_oneof![Just(0x000u16), Just(0x080), Just(0x085), Just(0x185), Just(0x285),
                             Just(0x205), Just(0x585), Just(0x605), Just(0x705), 0u16..0x800],
                 proptest::collection::vec(any::<u8>(), 0..=8),
                 0usize..200),
                1..40),
        ) {
            let mut rig = Rig::new(SimPitfalls::default());
            let mut k = 0;
            for (id, data, at) in frames {
                while k < at {
                    rig.cycle(DriveRequest::force(1.0));
                    k += 1;
                }
                let f = Frame::new_standard(id, &data).unwrap().with_timestamp(rig.now);
                rig.master.on_frame(rig.now, &f);
                let mut tx = TxFrames::new();
                rig.sim.on_frame(rig.now, &f, &mut tx);
            }
            rig.run(5, DriveRequest::force(1.0));
            let _ = rig.master.feedback();
        }
    }
}

/// A Stopped heartbeat right after NMT Start is no queued leftover: a fault
/// at once, not after the pre-operational grace.
#[test]
fn a_stopped_heartbeat_after_nmt_start_is_a_fault_at_once() {
    use proxgrip::drive::cia402::nmt::{heartbeat, NmtState};
    let mut rig = Rig::new(SimPitfalls::default());
    rig.drop_from_drive = |f| f.raw_id() == 0x705 && f.data() != [0u8];
    for _ in 0..500 {
        rig.cycle(DriveRequest::force(1.0));
        if rig.master.operational().is_some() {
            break;
        }
    }
    assert!(rig.master.operational().is_some(), "never operational");
    let at = rig.now + 500_000;
    let f = heartbeat(NODE, NmtState::Stopped)
        .unwrap()
        .with_timestamp(at);
    assert!(rig.master.on_frame(at, &f));
    rig.cycle(DriveRequest::force(1.0));
    let DriveState::Fault(f) = rig.state() else {
        panic!("{:?}", rig.state())
    };
    assert_eq!(f.cause, FaultCause::HeartbeatLost);
}

/// A real drive may still send a pre-operational heartbeat after the poll
/// that sent NMT Start (queued before it acted on it): no fault until the
/// first operational heartbeat, or for heartbeat_timeout_ms (at least
/// 2 × heartbeat_ms), with the drive held disabled at zero torque meanwhile;
/// after that a heartbeat that is not operational is one, and Stopped is one
/// at once.
#[test]
fn a_pre_operational_heartbeat_right_after_nmt_start_is_no_fault() {
    use proxgrip::drive::cia402::nmt::{heartbeat, NmtState};
    let start = |rig: &mut Rig| {
        // The drive's heartbeats (not its boot-up message) are held back.
        rig.drop_from_drive = |f| f.raw_id() == 0x705 && f.data() != [0u8];
        for _ in 0..500 {
            rig.cycle(DriveRequest::force(1.0));
            if rig.master.operational().is_some() {
                return;
            }
        }
        panic!("never operational: {:?}", rig.events);
    };
    let pre_op = |rig: &mut Rig| {
        let at = rig.now + 500_000;
        let f = heartbeat(NODE, NmtState::PreOperational)
            .unwrap()
            .with_timestamp(at);
        assert!(rig.master.on_frame(at, &f));
        rig.cycle(DriveRequest::force(1.0));
    };
    let mut rig = Rig::new(SimPitfalls::default());
    start(&mut rig);
    // 24 ms: past 2 × heartbeat_ms (20), within heartbeat_timeout_ms (35)
    // with room for the drive's next real heartbeat (every 10 ms).
    for _ in 0..24 {
        pre_op(&mut rig);
        assert!(
            !matches!(rig.state(), DriveState::Fault(_)),
            "pre-operational within heartbeat_timeout_ms of NMT Start: {:?}",
            rig.state()
        );
        // Held disabled meanwhile: nothing is enabled on a drive that says
        // it does not act on PDOs.
        assert_ne!(
            rig.sim.power_state(),
            PowerState::OperationEnabled,
            "enabled in the grace"
        );
        assert_eq!(rig.sim.torque(), 0.0);
    }
    rig.drop_from_drive = |_| false;
    rig.run_until(100, DriveRequest::force(1.0), enabled);
    rig.run(20, DriveRequest::force(1.0));
    // Once operational was seen, pre-operational is a fault.
    pre_op(&mut rig);
    let DriveState::Fault(f) = rig.state() else {
        panic!("{:?}", rig.state())
    };
    assert_eq!(f.cause, FaultCause::HeartbeatLost);
    // A drive that never reports operational: a fault after
    // heartbeat_timeout_ms.
    let mut rig = Rig::new(SimPitfalls::default());
    start(&mut rig);
    for _ in 0..45 {
        pre_op(&mut rig);
    }
    let DriveState::Fault(f) = rig.state() else {
        panic!("{:?}", rig.state())
    };
    assert_eq!(f.cause, FaultCause::HeartbeatLost);
}

/// A drive that is still ramping down (statusword still "operation
/// enabled") when the master asks for force again right after its own stop
/// (a fault cleared at once) has not left Operation Enabled unasked: when
/// it then reports "ready to switch on" that is the master's own shutdown,
/// not a fault; the power machine enables it again.
#[test]
fn leaving_operation_enabled_after_the_masters_own_stop_is_no_fault() {
    let mut rig = Rig::enabled(SimPitfalls::default());
    rig.run(5, DriveRequest::force(1.0));
    let r = *rig.master.operational().unwrap();
    let tpdo = |rig: &mut Rig, state: PowerState| {
        let mut b = [0u8; 8];
        r.tpdo1
            .write(&mut b, 0x6041, i64::from(state.statusword(true)));
        let at = rig.now + 500_000;
        let f = Frame::new_standard(0x185, &b[..r.tpdo1.bytes()])
            .unwrap()
            .with_timestamp(at);
        assert!(rig.master.on_frame(at, &f));
    };
    // The master's stop (shutdown) goes out; the drive still shows
    // Operation Enabled while it ramps down (hand-made TPDOs stand in for
    // the drive here).
    let mut tx = TxFrames::new();
    rig.now += MS;
    rig.master.poll(rig.now, &DriveRequest::DISABLED, &mut tx);
    tpdo(&mut rig, PowerState::OperationEnabled);
    // Force again at once: the TPDO still says enabled.
    rig.now += MS;
    rig.master
        .poll(rig.now, &DriveRequest::force(1.0), &mut TxFrames::new());
    tpdo(&mut rig, PowerState::ReadyToSwitchOn);
    rig.now += MS;
    rig.master
        .poll(rig.now, &DriveRequest::force(1.0), &mut TxFrames::new());
    assert!(
        !matches!(rig.state(), DriveState::Fault(_)),
        "the master's own shutdown is no fault: {:?}",
        rig.state()
    );
    rig.run_until(50, DriveRequest::force(1.0), enabled);
    // Enabled again under force: leaving it now unasked is a fault.
    rig.sim.pitfalls.sto_low = true;
    rig.run(3, DriveRequest::force(1.0));
    let DriveState::Fault(f) = rig.state() else {
        panic!("{:?}", rig.state())
    };
    assert_eq!(f.cause, FaultCause::LeftOperationEnabled);
    // Not re-enabled when STO comes back, until a fault reset.
    rig.sim.pitfalls.sto_low = false;
    rig.run(50, DriveRequest::force(1.0));
    assert_ne!(rig.sim.power_state(), PowerState::OperationEnabled);
    assert!(matches!(rig.state(), DriveState::Fault(_)));
    rig.run(1, DriveRequest::force(1.0).with_reset());
    rig.run_until(50, DriveRequest::force(1.0), enabled);
}

/// The first `Done` position of each of `objects` in the start-up log.
fn done_order(rig: &Rig, objects: &[(u16, u8)]) -> Vec<usize> {
    let done: Vec<(u16, u8)> = rig
        .events
        .iter()
        .filter_map(|e| match e {
            Cia402Event::Startup(StartupEvent::Done { step, .. }) => Some(step.object()),
            _ => None,
        })
        .collect();
    objects
        .iter()
        .map(|o| {
            done.iter()
                .position(|d| d == o)
                .unwrap_or_else(|| panic!("{o:x?} not done: {done:x?}"))
        })
        .collect()
}

#[test]
fn safety_settings_are_read_back_and_the_master_writes_before_it_reads() {
    let rig = Rig::enabled(SimPitfalls::default());
    // Each safety object is written, then read back (two Done events each).
    for o in [(0x1400u16, 5u8), (0x6007, 0)] {
        let n = rig
            .events
            .iter()
            .filter(|e| {
                matches!(e, Cia402Event::Startup(StartupEvent::Done { step, .. }) if step.object() == o)
            })
            .count();
        assert_eq!(n, 2, "{o:x?} written and read back");
    }
    // 0x6076 is read before 0x6072 is written.
    let order = done_order(&rig, &[(0x6076, 0), (0x6072, 0)]);
    assert!(order[0] < order[1], "{order:?}");
}

#[test]
fn a_safety_setting_the_drive_acknowledges_but_keeps_refuses_the_start() {
    let rpdo_timer_refused = SimPitfalls {
        refuse_rpdo_timer: true,
        ..Default::default()
    };
    for (base, keep, index, sub, value) in [
        // "No action": the drive would keep its torque.
        (SimPitfalls::default(), 0, 0x6007u16, 0u8, 0i64),
        // Manufacturer-specific: not known to stop.
        (SimPitfalls::default(), 0xFFFF, 0x6007, 0, -1),
        // The RPDO event timer stays off, or longer than configured.
        (SimPitfalls::default(), 0, 0x1400, 5, 0),
        (SimPitfalls::default(), 1000, 0x1400, 5, 1000),
        // The fallback consumer heartbeat stays off.
        (rpdo_timer_refused, 0, 0x1016, 1, 0),
    ] {
        let p = SimPitfalls {
            keep_value: Some((index, sub, keep)),
            ..base
        };
        let mut rig = Rig::new(p);
        rig.run(300, DriveRequest::force(1.0));
        let err = rig
            .master
            .startup_error()
            .unwrap_or_else(|| panic!("{index:#x}:{sub} kept {keep}: {:?}", rig.state()));
        assert!(
            matches!(err, StartupError::UnsafeReadBack { index: i, sub: s, value: v, .. }
                if (i, s, v) == (index, sub, value)),
            "{err:?}"
        );
        let text = err.to_string();
        assert!(
            text.contains(&format!("{index:#06x}:{sub:02x}"))
                && text.contains(&format!("reads {value}")),
            "{text}"
        );
        let DriveState::Fault(f) = rig.state() else {
            panic!("{:?}", rig.state())
        };
        assert_eq!(f.cause, FaultCause::Configuration);
        assert_eq!(rig.sim.torque(), 0.0);
        assert_ne!(
            rig.sim.power_state(),
            PowerState::OperationEnabled,
            "enabled in the grace"
        );
    }
    // A drive that keeps a value that does stop it (fault, 1) starts.
    Rig::enabled(SimPitfalls {
        keep_value: Some((0x6007, 0, 1)),
        ..Default::default()
    });
}

#[test]
fn a_refused_0x6007_write_is_read_back_too() {
    // Read-only 0x6007 holding "fault" (1): logged, and the start goes on.
    let rig = Rig::enabled(SimPitfalls {
        abort_option_read_only: true,
        ..Default::default()
    });
    assert_eq!(rig.refused(), [(0x6007, 0, AbortCode::READ_ONLY)]);
    // Read-only and holding "no action": refused, naming the value.
    let mut rig = Rig::new(SimPitfalls {
        abort_option_read_only: true,
        keep_value: Some((0x6007, 0, 0)),
        ..Default::default()
    });
    rig.run(300, DriveRequest::force(1.0));
    assert!(
        matches!(
            rig.master.startup_error(),
            Some(StartupError::UnsafeReadBack {
                index: 0x6007,
                value: 0,
                ..
            })
        ),
        "{:?}",
        rig.master.startup_error()
    );
}

/// An SDO expedited download straight into the simulated drive (the master is dead).
fn sdo_write(rig: &mut Rig, index: u16, sub: u8, v: u16) {
    let [lo, hi] = index.to_le_bytes();
    let [a, b] = v.to_le_bytes();
    let f = Frame::new_standard(0x600 + u16::from(NODE), &[0x2B, lo, hi, sub, a, b, 0, 0]).unwrap();
    let mut out = TxFrames::new();
    rig.sim.on_frame(rig.now, &f, &mut out);
    assert_eq!(
        out.iter().next().map(|f| f.data8()[0]),
        Some(0x60),
        "download acknowledged"
    );
}

#[test]
fn the_simulated_drive_reacts_to_a_lost_master_as_0x6007_says() {
    for (option, state, keeps) in [
        (0u16, PowerState::OperationEnabled, true),
        (1, PowerState::Fault, false),
        (2, PowerState::SwitchOnDisabled, false),
        // Quick stop, then 0x605A = 2 (the default): Switch On Disabled.
        (3, PowerState::SwitchOnDisabled, false),
    ] {
        let mut rig = Rig::new(SimPitfalls::default());
        rig.run_until(300, DriveRequest::force(1.0), enabled);
        rig.run(5, DriveRequest::force(2.0));
        let before = rig.sim.torque();
        assert!(before > 0.0);
        rig.master_dead = true;
        sdo_write(&mut rig, 0x6007, 0, option);
        rig.run(40, DriveRequest::force(2.0));
        assert_eq!(rig.sim.rpdo_timeouts, 1, "0x6007 = {option}");
        assert_eq!(rig.sim.power_state(), state, "0x6007 = {option}");
        assert_eq!(rig.sim.get(0x603F, 0), 0x8250, "0x6007 = {option}");
        if keeps {
            assert_eq!(rig.sim.torque(), before, "no action keeps the torque");
        } else {
            assert_eq!(rig.sim.torque(), 0.0, "0x6007 = {option}");
        }
    }
}

#[test]
fn max_torque_is_derived_from_the_force_limit_and_refused_when_not_representable() {
    // At the force limit the master sends at most 0x6072 and does not fault.
    // 50.1 N is 244.63 ‰: rounding would send 245, the clamp to 0x6072 = 244
    // (floor) must win (at 50 N, 244.14 ‰, round and floor agree).
    let f_lim = 50.1;
    let mut rig = Rig::with(SimPitfalls::default(), cfg(), f_lim);
    rig.run_until(300, DriveRequest::force(1.0), enabled);
    assert_eq!(rig.sim.get(0x6072, 0), 244);
    rig.run(3, DriveRequest::force(f_lim));
    assert_eq!(rig.state(), DriveState::Enabled);
    let sent = rig.sim.get(0x6071, 0) as u16 as i16;
    assert_eq!(sent, 244, "clamped to 0x6072, not rounded up");
    rig.run(3, DriveRequest::force(-f_lim));
    assert_eq!(rig.state(), DriveState::Enabled);
    let sent = rig.sim.get(0x6071, 0) as u16 as i16;
    assert_eq!(sent, -244, "clamped to -0x6072, not rounded down");
    // The drive's own limit does not exceed the force limit (driving, at η).
    let t = trans();
    let drive_limit = t.torque_to_force(244.0 / 1000.0 * 0.128);
    assert!(
        drive_limit <= f_lim && drive_limit > 0.99 * f_lim,
        "{drive_limit}"
    );
    // Beyond the force limit: a fault, not a clamp.
    rig.run(2, DriveRequest::force(f_lim * 1.01));
    assert!(matches!(rig.state(), DriveState::Fault(f) if f.cause == FaultCause::Unencodable));

    // A limit above the cap, or below 1 ‰ of rated, is not representable.
    for (cap, force) in [(200u16, FORCE_LIMIT), (2000, 0.1)] {
        let mut rig = Rig::with(
            SimPitfalls::default(),
            Cia402Config {
                max_torque_permille: cap,
                ..cfg()
            },
            force,
        );
        rig.run(300, DriveRequest::force(0.0));
        let err = rig.master.startup_error().expect("refused");
        assert!(
            matches!(err, StartupError::ForceLimit { max, .. } if max == cap),
            "{err:?}"
        );
        assert!(err.to_string().contains("not representable"), "{err}");
        assert_eq!(rig.sim.get(0x6072, 0), 1000, "0x6072 left at its default");
    }
}

#[test]
fn a_fixed_rpdo_mapping_with_modes_of_operation_gets_cst_sent_there() {
    let mut rig = Rig::enabled(SimPitfalls {
        fixed_mapping: Some(FixedMapping::RpdoWithMode),
        ..Default::default()
    });
    rig.run(5, DriveRequest::force(2.0));
    assert_eq!(rig.sim.get(0x6061, 0), 10, "the drive stays in CST");
    assert_eq!(rig.sim.get(0x6071, 0) as u16 as i16, 10);
    assert!(rig.sim.torque() > 0.0);
    // The RPDO's third byte is 10.
    let (_, last) = rig
        .sent
        .iter()
        .rev()
        .find(|(_, f)| f.raw_id() == 0x200 + u32::from(NODE))
        .unwrap();
    assert_eq!(last.data().len(), 5);
    assert_eq!(last.data()[4], 10);
}

#[test]
fn a_fixed_rpdo_mapping_with_an_object_without_a_safe_value_is_refused_by_name() {
    let (rig, err) = Rig::start_fails(
        SimPitfalls {
            fixed_mapping: Some(FixedMapping::RpdoWithTargetVelocity),
            ..Default::default()
        },
        300,
    );
    assert_eq!(
        err,
        StartupError::MappingExtra {
            pdo: 0x1600,
            index: 0x60FF
        }
    );
    assert!(
        err.to_string().contains("0x60ff (target velocity)"),
        "{err}"
    );
    assert_eq!(rig.sim.torque(), 0.0);
}

#[test]
fn abort_option_quick_stop_is_accepted_only_with_a_quick_stop_option_ending_disabled() {
    // 0x6007 = 3 (quick stop) read back: 0x605A decides where the drive ends.
    for q in [0i16, 1, 2, 3, 4] {
        let mut rig = Rig::new(SimPitfalls {
            keep_value: Some((0x6007, 0, 3)),
            quick_stop_option: Some(q),
            ..Default::default()
        });
        rig.run_until(300, DriveRequest::force(1.0), enabled);
        let read = done_order(&rig, &[(0x6007, 0), (0x605A, 0)]);
        assert!(read[0] < read[1], "0x605A read after 0x6007: {read:?}");
    }
    // 5..=8 stay in Quick Stop Active with the power stage on; a
    // manufacturer-specific (negative) or reserved value is not known to end disabled.
    for q in [5i16, 6, 7, 8, -1, 9] {
        let mut rig = Rig::new(SimPitfalls {
            keep_value: Some((0x6007, 0, 3)),
            quick_stop_option: Some(q),
            ..Default::default()
        });
        rig.run(300, DriveRequest::force(1.0));
        let err = rig
            .master
            .startup_error()
            .unwrap_or_else(|| panic!("0x605A = {q} accepted: {:?}", rig.state()));
        assert!(
            matches!(err, StartupError::QuickStopOption { abort_option: 3, quick_stop: Some(v) } if v == q),
            "{err:?}"
        );
        let text = err.to_string();
        assert!(
            text.contains("0x6007")
                && text.contains("reads 3")
                && text.contains("0x605a")
                && text.contains(&format!("reads {q}")),
            "{text}"
        );
        assert_ne!(
            rig.sim.power_state(),
            PowerState::OperationEnabled,
            "enabled in the grace"
        );
    }
    // 0x6007 = 2 (the value written) does not need 0x605A.
    let rig = Rig::enabled(SimPitfalls {
        quick_stop_option: Some(6),
        ..Default::default()
    });
    assert!(!rig.events.iter().any(|e| matches!(e,
        Cia402Event::Startup(StartupEvent::Done { step, .. }) if step.object() == (0x605A, 0))));
}

#[test]
fn the_simulated_drive_ends_a_lost_master_quick_stop_as_0x605a_says() {
    for (q, state) in [
        (2i16, PowerState::SwitchOnDisabled),
        (6, PowerState::QuickStopActive),
    ] {
        let mut rig = Rig::new(SimPitfalls {
            quick_stop_option: Some(q),
            ..Default::default()
        });
        rig.run_until(300, DriveRequest::force(1.0), enabled);
        rig.run(5, DriveRequest::force(2.0));
        rig.master_dead = true;
        sdo_write(&mut rig, 0x6007, 0, 3);
        rig.run(40, DriveRequest::force(2.0));
        assert_eq!(rig.sim.power_state(), state, "0x605A = {q}");
        assert_eq!(rig.sim.torque(), 0.0, "0x605A = {q}");
    }
}

#[test]
fn max_torque_is_read_back_and_a_drive_without_it_needs_the_opt_in() {
    // Acknowledged but kept at a higher value, or refused (the drive keeps
    // its default 1000 ‰): refused by default, naming the values.
    for (p, read) in [
        (
            SimPitfalls {
                keep_value: Some((0x6072, 0, 3000)),
                ..Default::default()
            },
            Some(3000u16),
        ),
        (
            SimPitfalls {
                max_torque_read_only: true,
                ..Default::default()
            },
            None,
        ),
    ] {
        let mut rig = Rig::new(p);
        rig.run(300, DriveRequest::force(1.0));
        let err = rig
            .master
            .startup_error()
            .unwrap_or_else(|| panic!("{p:?} accepted: {:?}", rig.state()));
        assert!(
            matches!(err, StartupError::DriveTorqueLimit { wrote: 244, read: r } if r == read),
            "{err:?}"
        );
        let text = err.to_string();
        assert!(
            text.contains("0x6072") && text.contains("allow_without_drive_torque_limit"),
            "{text}"
        );
        assert_ne!(
            rig.sim.power_state(),
            PowerState::OperationEnabled,
            "enabled in the grace"
        );

        // With the opt-in the master's clamp alone limits the torque.
        let mut rig = Rig::with(
            p,
            Cia402Config {
                allow_without_drive_torque_limit: true,
                ..cfg()
            },
            FORCE_LIMIT,
        );
        rig.run_until(300, DriveRequest::force(1.0), enabled);
        rig.run(3, DriveRequest::force(FORCE_LIMIT));
        assert_eq!(rig.state(), DriveState::Enabled);
        assert_eq!(rig.sim.get(0x6071, 0) as u16 as i16, 244);
    }
    // A drive keeping a lower limit than written starts (its limit is tighter).
    Rig::enabled(SimPitfalls {
        keep_value: Some((0x6072, 0, 200)),
        ..Default::default()
    });
    // The default drive: 0x6072 written and read back.
    let rig = Rig::enabled(SimPitfalls::default());
    let n = rig
        .events
        .iter()
        .filter(|e| matches!(e, Cia402Event::Startup(StartupEvent::Done { step, .. }) if step.object() == (0x6072, 0)))
        .count();
    assert_eq!(n, 2, "0x6072 written and read back");
}

#[test]
fn the_consumer_heartbeat_read_back_checks_the_whole_node_byte_and_the_reserved_byte() {
    // 0x1016:01 = reserved (bits 24..32) | node (16..24) | time [ms] (0..16).
    let ok = (0x7Eu32 << 16) | 20;
    for keep in [
        // Node 0xFE: bit 7 set, not the master's 0x7E.
        (0xFEu32 << 16) | 20,
        // Reserved byte not 0.
        0x0100_0000 | ok,
    ] {
        let mut rig = Rig::new(SimPitfalls {
            refuse_rpdo_timer: true,
            keep_value: Some((0x1016, 1, keep)),
            ..Default::default()
        });
        rig.run(300, DriveRequest::force(1.0));
        let err = rig
            .master
            .startup_error()
            .unwrap_or_else(|| panic!("0x1016:01 = {keep:#x} accepted: {:?}", rig.state()));
        assert!(
            matches!(err, StartupError::UnsafeReadBack { index: 0x1016, sub: 1, value, .. } if value == i64::from(keep)),
            "{err:?}"
        );
    }
    Rig::enabled(SimPitfalls {
        refuse_rpdo_timer: true,
        keep_value: Some((0x1016, 1, ok)),
        ..Default::default()
    });
}

#[test]
fn unsafe_read_back_messages_decode_the_consumer_entry_and_say_what_the_drive_would_do() {
    let start = |p: SimPitfalls| {
        let mut rig = Rig::new(p);
        rig.run(300, DriveRequest::force(1.0));
        rig.master.startup_error().expect("refused").to_string()
    };
    // An event timer longer than configured: the drive does stop, later.
    let text = start(SimPitfalls {
        keep_value: Some((0x1400, 5, 1000)),
        ..Default::default()
    });
    assert!(
        text.contains("would stop its torque later") && !text.contains("would not stop"),
        "{text}"
    );
    // 0x1016:01 decoded as node + time, both as read and as written.
    let text = start(SimPitfalls {
        refuse_rpdo_timer: true,
        keep_value: Some((0x1016, 1, (0x33 << 16) | 20)),
        ..Default::default()
    });
    assert!(
        text.contains("node 51, 20 ms") && text.contains("node 126, 20 ms"),
        "{text}"
    );
    assert!(text.contains("would not stop"), "{text}");
}
