//! The MIT torque-mode backend against the simulated MIT actuator, in
//! virtual time (1 ms cycle, 10 kHz inner loop).

use proxgrip::drive::mit::sim::{MitSimActuator, MitSimFaults};
use proxgrip::drive::mit::{
    MitCodec, MitConfig, MitDrive, MitIncoming, MitModel, MitRanges, Special,
};
use proxgrip::drive::{
    DriveBackend, DriveCommand, DriveRequest, DriveState, DriveTransmission, FaultCause, TxFrames,
    VelocityUnit,
};

const MS: u64 = 1_000_000;

fn trans() -> DriveTransmission {
    DriveTransmission {
        pinion_radius_m: Some(0.01),
        screw_lead_m: None,
        gear_ratio: 1.0,
        efficiency: 1.0,
        direction: 1,
        open_position_m: 0.0,
        counts_per_rev: 16384,
        velocity_unit: VelocityUnit::CountsPerSecond,
    }
}

fn cfg() -> MitConfig {
    MitConfig {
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
    }
}

struct Rig {
    drive: MitDrive,
    sim: MitSimActuator,
    now: u64,
    /// Every frame the master sent, with its time.
    sent: Vec<(u64, proxgrip::can::Frame)>,
}

impl Rig {
    fn new() -> Self {
        let c = cfg();
        c.validate().unwrap();
        let mut sim = MitSimActuator::new(MitCodec::new(1, 0, MitRanges::AK80_9));
        sim.load_stiffness = 5.0;
        sim.friction = 0.05; // ζ ≈ 1.1 with J = 1e-4, so it settles within the test
        Self {
            drive: MitDrive::new(1, &c, c.ranges().unwrap(), trans()),
            sim,
            now: 0,
            sent: Vec::new(),
        }
    }

    /// One 1 ms cycle: master polls, frames reach the actuator at once,
    /// replies reach the master at the next cycle's start.
    fn cycle(&mut self, req: DriveRequest) {
        self.now += MS;
        self.sim.advance(self.now);
        let mut tx = TxFrames::new();
        self.drive.poll(self.now, &req, &mut tx);
        let mut replies = TxFrames::new();
        for f in tx.iter() {
            self.sent.push((self.now, *f));
            self.sim.on_frame(self.now, f, &mut replies);
        }
        for r in replies.iter() {
            let r = r.with_timestamp(self.now + 200_000);
            assert!(self.drive.on_frame(self.now + 200_000, &r));
        }
    }

    fn exits_after(&self, t: u64) -> usize {
        let codec = MitCodec::new(1, 0, MitRanges::AK80_9);
        self.sent
            .iter()
            .filter(|(at, f)| {
                *at > t
                    && codec.decode_command(f) == Ok(MitIncoming::Special(Special::ExitMotorMode))
            })
            .count()
    }
}

#[test]
fn force_reaches_the_actuator_as_feed_forward_torque() {
    let mut rig = Rig::new();
    rig.cycle(DriveRequest::force(20.0));
    assert!(matches!(rig.drive.feedback().state, DriveState::Enabled));
    for _ in 0..200 {
        rig.cycle(DriveRequest::force(20.0));
    }
    // 20 N on a 10 mm pinion = 0.2 N·m; gains zero, so the torque is t_ff alone.
    assert!(
        (rig.sim.torque() - 0.2).abs() < 36.0 / 4095.0,
        "{}",
        rig.sim.torque()
    );
    // Against the 5 N·m/rad load the shaft settles at 0.04 rad → 0.4 mm.
    let fb = rig.drive.feedback();
    assert!((fb.position - 0.0004).abs() < 0.00005, "{fb:?}");
    assert!((fb.force.unwrap() - 20.0).abs() < 1.0);
}

#[test]
fn quick_stop_sends_exit_motor_mode_and_the_actuator_leaves_it() {
    let mut rig = Rig::new();
    for _ in 0..10 {
        rig.cycle(DriveRequest::force(10.0));
    }
    let t = rig.now;
    for _ in 0..5 {
        rig.cycle(DriveRequest {
            command: DriveCommand::QuickStop,
            fault_reset: false,
        });
    }
    assert_eq!(rig.exits_after(t), 5, "exit on every cycle while stopped");
    assert!(!rig.sim.motor_mode());
    assert_eq!(rig.drive.feedback().state, DriveState::Ready);
}

#[test]
fn a_missing_reply_is_a_fault_and_exit_is_sent() {
    let mut rig = Rig::new();
    for _ in 0..10 {
        rig.cycle(DriveRequest::force(10.0));
    }
    rig.sim.faults = MitSimFaults {
        no_reply: true,
        ..Default::default()
    };
    let t = rig.now;
    for _ in 0..9 {
        rig.cycle(DriveRequest::force(10.0));
    }
    assert_eq!(
        rig.drive.feedback().state,
        DriveState::Enabled,
        "within 10 ms"
    );
    for _ in 0..3 {
        rig.cycle(DriveRequest::force(10.0));
    }
    let DriveState::Fault(f) = rig.drive.feedback().state else {
        panic!("{:?}", rig.drive.feedback())
    };
    assert_eq!(f.cause, FaultCause::FeedbackTimeout);
    assert!(rig.exits_after(t) >= 1);
    assert!(!rig.sim.motor_mode());
}

#[test]
fn error_byte_and_over_temperature_fault_with_their_codes() {
    for (faults, cause, code) in [
        (
            MitSimFaults {
                error_byte: 3,
                ..Default::default()
            },
            FaultCause::ErrorByte,
            3,
        ),
        (
            MitSimFaults {
                temperature_c: Some(95),
                ..Default::default()
            },
            FaultCause::OverTemperature,
            95,
        ),
    ] {
        let mut rig = Rig::new();
        for _ in 0..5 {
            rig.cycle(DriveRequest::force(5.0));
        }
        rig.sim.faults = faults;
        rig.cycle(DriveRequest::force(5.0));
        rig.cycle(DriveRequest::force(5.0));
        let DriveState::Fault(f) = rig.drive.feedback().state else {
            panic!("{:?}", rig.drive.feedback())
        };
        assert_eq!((f.cause, f.code), (cause, code));
        assert!(!rig.sim.motor_mode(), "exit motor mode on a fault");
        // Reset while the cause persists: the next reply faults again.
        rig.sim.faults = MitSimFaults::default();
        rig.cycle(DriveRequest {
            command: DriveCommand::Force(5.0),
            fault_reset: true,
        });
        for _ in 0..3 {
            rig.cycle(DriveRequest::force(5.0));
        }
        assert_eq!(
            rig.drive.feedback().state,
            DriveState::Enabled,
            "re-enabled after reset"
        );
    }
}

#[test]
fn an_unencodable_force_faults_instead_of_clamping() {
    let mut rig = Rig::new();
    for _ in 0..3 {
        rig.cycle(DriveRequest::force(10.0));
    }
    // 2000 N · 10 mm = 20 N·m > 18 N·m.
    rig.cycle(DriveRequest::force(2000.0));
    let DriveState::Fault(f) = rig.drive.feedback().state else {
        panic!()
    };
    assert_eq!(f.cause, FaultCause::Unencodable);
    assert!(!rig.sim.motor_mode());
}

#[test]
fn the_actuators_can_timeout_drops_motor_mode() {
    let mut rig = Rig::new();
    rig.sim.can_timeout_ns = 5 * MS;
    for _ in 0..5 {
        rig.cycle(DriveRequest::force(10.0));
    }
    // The master dies: no more frames; time passes.
    rig.sim.advance(rig.now + 20 * MS);
    assert!(!rig.sim.motor_mode());
    assert_eq!(rig.sim.torque(), 0.0);
    assert_eq!(rig.sim.timeouts, 1);
}

#[test]
fn unstamped_replies_count_as_received_now() {
    // Failed before the fix: a reply with timestamp 0 was taken as received
    // at t = 1 ns, and the backend timed out 10 ms after enabling.
    let mut rig = Rig::new();
    for _ in 0..50 {
        rig.now += MS;
        rig.sim.advance(rig.now);
        let mut tx = TxFrames::new();
        rig.drive.poll(rig.now, &DriveRequest::force(5.0), &mut tx);
        let mut replies = TxFrames::new();
        for f in tx.iter() {
            rig.sim.on_frame(rig.now, f, &mut replies);
        }
        for r in replies.iter() {
            assert_eq!(r.timestamp_ns(), 0);
            rig.drive.on_frame(rig.now, r);
        }
    }
    assert_eq!(rig.drive.feedback().state, DriveState::Enabled);
}

fn decoded(f: &proxgrip::can::Frame) -> MitIncoming {
    MitCodec::new(1, 0, MitRanges::AK80_9)
        .decode_command(f)
        .unwrap()
}

/// A daemon restarted with a latched e-stop, or after kill -9, finds the
/// actuator still in motor mode while a fresh backend believes it out of
/// it: the stop must still say "exit", and the poll must never be a
/// command frame (its "zero" t_ff is raw 2048 = +t_max/4095, not zero).
#[test]
fn a_stop_sends_exit_even_when_the_backend_believes_the_actuator_is_out_of_motor_mode() {
    for command in [DriveCommand::QuickStop, DriveCommand::Disabled] {
        let mut rig = Rig::new();
        let enter = MitCodec::new(1, 0, MitRanges::AK80_9)
            .special(Special::EnterMotorMode)
            .unwrap();
        rig.sim.on_frame(0, &enter, &mut TxFrames::new());
        assert!(rig.sim.motor_mode());
        for _ in 0..20 {
            rig.cycle(DriveRequest {
                command,
                fault_reset: false,
            });
        }
        assert!(!rig.sim.motor_mode(), "{command:?}: still in motor mode");
        assert_eq!(rig.sim.torque(), 0.0);
        assert_eq!(rig.sent.len(), 20, "one frame a cycle");
        for (_, f) in &rig.sent {
            assert_eq!(
                decoded(f),
                MitIncoming::Special(Special::ExitMotorMode),
                "{command:?}: the poll is the exit frame"
            );
        }
        // The actuator answers the exit frame: positions stay current.
        assert_ne!(rig.drive.feedback().stamp_ns, 0);
        assert_eq!(rig.drive.feedback().state, DriveState::Ready);
    }
}

/// Enter motor mode is repeated each cycle until a reply that arrived
/// after it went out (a lost enter frame must not leave the backend
/// waiting into a feedback timeout).
#[test]
fn enter_motor_mode_is_repeated_until_a_reply_after_it() {
    let mut rig = Rig::new();
    // A reply from before the enter (to an earlier poll) arrives late.
    let mut early = TxFrames::new();
    let exit = MitCodec::new(1, 0, MitRanges::AK80_9)
        .special(Special::ExitMotorMode)
        .unwrap();
    rig.sim.on_frame(rig.now, &exit, &mut early);
    // The first three enter frames are lost on the bus.
    for k in 0..3 {
        rig.now += MS;
        let mut tx = TxFrames::new();
        rig.drive.poll(rig.now, &DriveRequest::force(5.0), &mut tx);
        let frames: Vec<_> = tx.iter().copied().collect();
        assert_eq!(frames.len(), 1, "cycle {k}: one frame");
        assert_eq!(
            decoded(&frames[0]),
            MitIncoming::Special(Special::EnterMotorMode),
            "cycle {k}: enter again"
        );
        if k == 1 {
            // The stale reply (stamped before the first enter) is no proof.
            let stale = early.iter().next().unwrap().with_timestamp(MS / 2);
            assert!(rig.drive.on_frame(rig.now, &stale));
            assert_ne!(rig.drive.feedback().state, DriveState::Enabled);
        }
    }
    assert!(!rig.sim.motor_mode());
    for _ in 0..3 {
        rig.cycle(DriveRequest::force(5.0));
    }
    assert!(rig.sim.motor_mode());
    assert_eq!(rig.drive.feedback().state, DriveState::Enabled);
}
