//! The MIT torque-mode backend against the simulated MIT actuator, in
//! virtual time (1 ms cycle, 10 kHz inner loop).

use proxgrip::drive::mit::sim::{MitSimActuator, MitSimFaults};
use proxgrip::drive::mit::{MitCodec, MitConfig, MitDrive, MitIncoming, MitRanges, Special};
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

use crate::support::drives::mit_backend as cfg;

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
        rig.cycle(DriveRequest::new(DriveCommand::QuickStop));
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
        rig.cycle(DriveRequest::force(5.0).with_reset());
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
            rig.cycle(DriveRequest::new(command));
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

/// The actuator's link with `delay` [ns] from its reply to the master (the
/// bus, the socket queues) and the first `drop_enters` enter frames lost on
/// the way to it; one 1 ms cycle reads the replies due, then polls.
struct DelayedRig {
    drive: MitDrive,
    sim: MitSimActuator,
    now: u64,
    delay: u64,
    drop_enters: usize,
    /// The next this many replies are lost.
    drop_replies: usize,
    /// Every frame the master sent, with its time.
    sent: Vec<(u64, proxgrip::can::Frame)>,
    /// Replies on their way: (due [ns], frame).
    replies: std::collections::VecDeque<(u64, proxgrip::can::Frame)>,
}

impl DelayedRig {
    fn new(delay: u64, drop_enters: usize) -> Self {
        let rig = Rig::new();
        Self {
            drive: rig.drive,
            sim: rig.sim,
            now: 0,
            delay,
            drop_enters,
            drop_replies: 0,
            sent: Vec::new(),
            replies: Default::default(),
        }
    }

    fn cycle(&mut self, req: DriveRequest) {
        self.now += MS;
        while self
            .replies
            .front()
            .is_some_and(|(due, _)| *due <= self.now)
        {
            let (due, r) = self.replies.pop_front().unwrap();
            assert!(self.drive.on_frame(self.now, &r.with_timestamp(due)));
        }
        self.sim.advance(self.now);
        let mut tx = TxFrames::new();
        self.drive.poll(self.now, &req, &mut tx);
        for f in tx.iter() {
            self.sent.push((self.now, *f));
            if decoded(f) == MitIncoming::Special(Special::EnterMotorMode) && self.drop_enters > 0 {
                self.drop_enters -= 1;
                continue;
            }
            let mut out = TxFrames::new();
            self.sim.on_frame(self.now, f, &mut out);
            for r in out.iter() {
                if self.drop_replies > 0 {
                    self.drop_replies -= 1;
                    continue;
                }
                self.replies.push_back((self.now + self.delay, *r));
            }
        }
    }
}

/// With more than one period between a frame and its answer, the answer to
/// the last exit frame arrives after the first enter went out: it is no
/// proof of motor mode (MIT replies carry no mode and no sequence number).
/// Failed before the fix at 1.5 ms: with the first enter lost, that late
/// answer to an exit was taken as proof, the backend reported `Enabled` and
/// sent commands the actuator ignored out of motor mode (zero torque) for
/// as long as it ran. Now `Enabled` only ever follows a reply to an enter.
#[test]
fn a_late_answer_to_an_exit_frame_is_no_proof_of_motor_mode() {
    for delay in [MS / 2, 3 * MS / 2, 5 * MS / 2, 7 * MS] {
        for drop_enters in [0, 1, 3] {
            let mut rig = DelayedRig::new(delay, drop_enters);
            // Out of motor mode: exit every cycle, answered `delay` later.
            for _ in 0..20 {
                rig.cycle(DriveRequest::DISABLED);
            }
            let case = format!("delay {} µs, {drop_enters} enter(s) lost", delay / 1000);
            let mut enabled_at = None;
            for k in 0..60 {
                rig.cycle(DriveRequest::force(10.0));
                if rig.drive.feedback().state == DriveState::Enabled {
                    assert!(
                        rig.sim.motor_mode(),
                        "{case}: Enabled after {} cycles with the actuator out of motor mode",
                        k + 1
                    );
                    enabled_at.get_or_insert(k + 1);
                }
            }
            let at = enabled_at.unwrap_or_else(|| panic!("{case}: never enabled"));
            assert!(rig.sim.commands > 0, "{case}");
            assert!((rig.sim.torque() - 0.1).abs() < 36.0 / 4095.0, "{case}");
            println!("{case}: enabled after {at} cycles");
        }
    }
}

/// An answer lost on its way leaves a frame that is never answered: the
/// replies after it are matched to frames one older than they answer (so
/// never too new), until that frame is a feedback timeout (10 ms) old and
/// taken as lost. The enter goes out at once and every cycle, nothing is
/// held back, and the proof comes at most a few cycles later.
#[test]
fn answers_lost_before_the_enter_only_delay_the_proof() {
    for lost in [0, 1, 2, 5] {
        let mut rig = DelayedRig::new(3 * MS / 2, 0);
        for k in 0..20 {
            if k == 15 {
                rig.drop_replies = lost;
            }
            rig.cycle(DriveRequest::DISABLED);
        }
        let t = rig.now;
        let mut enabled_at = None;
        for k in 0..30 {
            rig.cycle(DriveRequest::force(10.0));
            if rig.drive.feedback().state == DriveState::Enabled {
                assert!(rig.sim.motor_mode(), "{lost} lost");
                enabled_at.get_or_insert(k + 1);
            }
        }
        let sent: Vec<_> = rig.sent.iter().filter(|(at, _)| *at > t).collect();
        assert_eq!(sent.len(), 30, "{lost} lost: one frame every cycle");
        assert_eq!(
            decoded(&sent[0].1),
            MitIncoming::Special(Special::EnterMotorMode)
        );
        let at = enabled_at.unwrap_or_else(|| panic!("{lost} lost: never enabled"));
        assert!(at <= 3 + lost, "{lost} lost: enabled after {at} cycles");
        println!("{lost} answer(s) lost: enabled after {at} cycles");
    }
}

/// `Disabled` in motor mode is exactly zero torque. Failed before the fix:
/// the backend sent a "zero" t_ff command, which packs to raw 2048 =
/// +t_max/4095 (4.4 mN·m with AK80-9's ±18 N·m), not zero; zero is not on
/// the 12-bit grid, so the backend now leaves motor mode instead.
#[test]
fn disabled_in_motor_mode_is_exactly_zero_torque() {
    let mut rig = Rig::new();
    for _ in 0..10 {
        rig.cycle(DriveRequest::force(10.0));
    }
    assert!(rig.sim.motor_mode());
    let t = rig.now;
    for _ in 0..5 {
        rig.cycle(DriveRequest::DISABLED);
    }
    rig.sim.advance(rig.now + MS);
    assert_eq!(rig.sim.torque(), 0.0, "Disabled must be zero torque");
    assert!(!rig.sim.motor_mode());
    assert_eq!(rig.exits_after(t), 5, "exit on every cycle while disabled");
    assert_eq!(rig.drive.feedback().state, DriveState::Ready);
    assert!(
        rig.drive.feedback().stamp_ns > t,
        "the exit frames are answered"
    );
    for _ in 0..3 {
        rig.cycle(DriveRequest::force(10.0));
    }
    assert_eq!(rig.drive.feedback().state, DriveState::Enabled);
    assert!(rig.sim.torque() > 0.09, "{}", rig.sim.torque());
}

const MIT_TRAVEL: &str = "[drive]\nprotocol = \"mit\"\n\
    [drive.transmission]\npinion_radius_m = 0.01\ngear_ratio = 1.0\nefficiency = 0.8\n\
    direction = [-1, 1]\nopen_position_m = [0.11, -0.11]\ncounts_per_rev = 65536\n\
    velocity_unit = \"counts_per_second\"\n\
    [drive.mit]\nnode_ids = [1, 2]\np_max = P_MAX\nv_max = 50.0\nt_max = 1.0\n\
    kp_max = 500.0\nkd_max = 5.0\nfeedback_timeout_ms = 20\nmax_temperature_c = 80\n";

/// The travel range (`gripper.travel_min/max`, defaults [-0.05, 0.13] and
/// [-0.13, 0.05]) must map inside ±p_max through the transmission: with a
/// 10 mm lever the right finger's travel_min lies 0.16 m = 16 rad from its
/// open position. Failed before the check: ±12.5 rad was accepted, so a
/// position the gripper may reach would not be representable in the MIT
/// reply (it saturates at ±p_max, and p_des would be refused).
#[test]
fn the_travel_range_must_fit_p_max_through_the_transmission() {
    let e = proxgrip::config::Config::from_toml_str(&MIT_TRAVEL.replace("P_MAX", "12.5"), "t")
        .expect_err("16 rad of travel > 12.5 rad");
    let text = e.to_string();
    assert!(text.contains("drive.mit.p_max"), "{text}");
    proxgrip::config::Config::from_toml_str(&MIT_TRAVEL.replace("P_MAX", "16.5"), "t")
        .expect("16 rad of travel fits ±16.5 rad");
}

// ---------------------------------------------------------------------------
// On-drive impedance against torque mode: the daemon core, the MIT backends
// and the simulated actuators (inner loop 10 kHz on the plant) through the
// in-memory bus, in virtual time.
// ---------------------------------------------------------------------------

use crate::support::drives as drives_cfg;

use crate::support::rig::{Rig as _, GRASP};
use proxgrip::config::Config;

/// The gains' wire ranges for on-drive impedance on the 10 mm lever: K_i up
/// to 2·f_d_max/min_object_width = 1000 N/m is K_p ≤ 0.125 N·m/rad
/// (resolution 0.24 N/m at the fingertip), D_i up to 44.7 N·s/m is
/// K_d ≤ 5.6e-3 N·m·s/rad. With kp_max = 500 one K_p step would be
/// 977 N/m at the fingertip.
/// `wide`: the plausibility bounds `tests/mit_vcan.rs` uses in the guest
/// (stuck_distance 10 mm, stuck_time_ms 250, max_hold_ms 500).
fn impedance_cfg(on_drive: bool, delay_ms: f64, wide: bool) -> Config {
    let mut toml = drives_cfg::MIT.replace(
        "kp_max = 500.0\nkd_max = 5.0\n",
        "kp_max = 0.13\nkd_max = 0.006\n",
    ) + &format!(
        "impedance_on_drive = {on_drive}\nactuator_can_timeout_ms = 20\n\n[safety]\nf_d_max = 10.0\nmin_object_width = 0.02\n\n\
             [control.deformation]\nk_i_floor = 6.0\n\n\
             [sim]\nmit_bus_delay_ms = {delay_ms}\nmit_can_timeout_ms = 20.0\n"
    );
    if wide {
        toml += "\n[control.plausibility]\nstuck_distance = 0.01\nstuck_time_ms = 250.0\n\
                 max_hold_ms = 500.0\n";
    }
    Config::from_toml_str(&toml, "impedance comparison").expect("valid")
}

/// Outcome of one 10 s grasp: final K_i [N/m], held force [N] (plant),
/// peak contact force [N], final sinkage ΔW [mm], the contact force's
/// ripple (max − min) over the last 2 s [mN], impedance setpoints sent.
#[derive(Debug, Clone, Copy)]
struct Outcome {
    k_i: f64,
    held: f64,
    peak: f64,
    sinkage_mm: f64,
    ripple_mn: f64,
    setpoints: u64,
    /// Replies beyond force_limit + margin (on-drive impedance).
    breaches: u64,
    /// The daemon's fault, if the grasp ended in one (its code).
    fault: Option<proxgrip::daemon::FaultCode>,
}

fn grasp_outcome(cfg: &Config) -> Outcome {
    let (mut l, _) = drives_cfg::until_enabled(cfg, 500);
    l.run(20);
    l.command(GRASP).unwrap();
    let mut peak: f64 = 0.0;
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let mut last = None;
    for k in 0..10_000 {
        last = Some(l.step());
        let f = l.gripper.plant().contact_force();
        peak = peak.max(f);
        if k >= 8_000 {
            (lo, hi) = (lo.min(f), hi.max(f));
        }
    }
    let (setpoints, breaches) = match l.core.drive_set().drive(0) {
        proxgrip::drive::AnyDrive::Mit(d) => (d.impedance_commands, d.force_breaches),
        _ => (0, 0),
    };
    Outcome {
        k_i: last.unwrap().c.k_i,
        held: l.gripper.plant().contact_force(),
        peak,
        sinkage_mm: l.gripper.plant().sinkage() * 1e3,
        ripple_mn: (hi - lo) * 1e3,
        setpoints,
        breaches,
        fault: l.core.fault().map(|f| f.code),
    }
}

fn pct(a: f64, b: f64) -> f64 {
    (a / b - 1.0) * 100.0
}

/// The table of docs/drives.md ("On-drive impedance"): torque mode and
/// on-drive impedance with 0, 2, 5 and 10 ms added each way on the
/// actuators' CAN link. Asserts the 2 % bound on final K_i, held force,
/// peak force and sinkage at 0 ms and at 2 ms.
/// `cargo test --test drive drive_mit::impedance_on_drive -- --nocapture`
#[test]
fn impedance_on_drive_grasp_equals_torque_mode_within_2_percent() {
    let mut rows = Vec::new();
    for (delay, wide) in [
        (0.0, false),
        (2.0, false),
        (5.0, false),
        (10.0, false),
        (10.0, true),
        (20.0, true),
    ] {
        let torque = grasp_outcome(&impedance_cfg(false, delay, wide));
        let imp = grasp_outcome(&impedance_cfg(true, delay, wide));
        let delay = format!(
            "{delay} ms{}",
            if wide { ", wide plausibility" } else { "" }
        );
        assert_eq!(torque.setpoints, 0);
        assert_eq!(imp.breaches, 0, "{imp:?}");
        assert!(imp.fault.is_some() || imp.setpoints > 5_000, "{imp:?}");
        rows.push((delay, torque, imp));
    }
    println!("| bus delay (each way) | mode | final K_i [N/m] | held force [N] | peak force [N] | sinkage [mm] | force ripple, last 2 s [mN] |");
    println!("|---|---|---|---|---|---|---|");
    let row = |delay: &str, mode: &str, o: &Outcome, vs: Option<&Outcome>| {
        let rel = |a: f64, b: Option<f64>| match b {
            Some(b) => format!("{a:.4} ({:+.2} %)", pct(a, b)),
            None => format!("{a:.4}"),
        };
        match o.fault {
            Some(f) => println!("| {delay} | {mode} | fault `{f:?}` | | | | |"),
            None => println!(
                "| {delay} | {mode} | {} | {} | {} | {} | {:.3} |",
                rel(o.k_i, vs.map(|v| v.k_i)),
                rel(o.held, vs.map(|v| v.held)),
                rel(o.peak, vs.map(|v| v.peak)),
                rel(o.sinkage_mm, vs.map(|v| v.sinkage_mm)),
                o.ripple_mn
            ),
        }
    };
    for (delay, t, i) in &rows {
        row(delay, "torque", t, None);
        row(
            delay,
            "on-drive impedance",
            i,
            Some(t).filter(|t| t.fault.is_none()),
        );
    }
    // What on-drive impedance buys: at 20 ms each way (plausibility bounds
    // widened) the grasp still ends without a fault.
    assert_eq!(rows[5].2.fault, None, "{}: {:?}", rows[5].0, rows[5].2);
    for (delay, t, i) in &rows[..2] {
        assert_eq!((t.fault, i.fault), (None, None), "{delay} ms");
        for (name, a, b) in [
            ("final K_i", i.k_i, t.k_i),
            ("held force", i.held, t.held),
            ("peak force", i.peak, t.peak),
            ("sinkage", i.sinkage_mm, t.sinkage_mm),
        ] {
            assert!(
                pct(a, b).abs() < 2.0,
                "{delay}, {name}: impedance {a} vs torque {b}"
            );
        }
    }
}

/// The setpoint of `impedance_command`, encoded and decoded as the
/// actuator sees it (`K_p (p_des − θ) + K_d (v_des − ω) + t_ff`) and
/// brought back to the fingertip, is u at the sample for either direction,
/// any open position and efficiency (within half a t_ff step), and away
/// from the sample eq. 5 with the decoded gains and targets.
#[test]
fn the_impedance_setpoint_is_eq5_through_the_transmission() {
    use proxgrip::drive::mit::impedance_command;
    use proxgrip::drive::Impedance;
    let law = Impedance {
        k: 60.0,
        d: 11.0,
        x_v1: 0.052,
        force_ff: -0.3,
    };
    // Gains whose grid is fine against K_i, D_i on this lever.
    let r = MitRanges {
        p_max: 60.0,
        v_max: 50.0,
        t_max: 1.0,
        kp_max: 0.05,
        kd_max: 0.01,
    };
    let codec = MitCodec::new(1, 0, r);
    for (direction, open) in [(1, 0.0), (-1, 0.11), (1, -0.11)] {
        let t = DriveTransmission {
            efficiency: 0.8,
            direction,
            open_position_m: open,
            gear_ratio: 3.0,
            ..trans()
        };
        let tol = t.torque_to_force(r.t_max / 4095.0).abs() * 1.001;
        for (xs, vs) in [(0.06, 0.0), (0.058, -0.02), (0.03, 0.1)] {
            let (ths, oms) = (t.position_to_angle(xs), t.velocity_to_angular(vs));
            let u = law.force(xs, vs);
            let c = impedance_command(&codec, &t, &law, u, ths, oms).unwrap();
            let c = match codec.decode_command(&codec.encode_command(&c).unwrap()) {
                Ok(MitIncoming::Command(c)) => c,
                other => panic!("{other:?}"),
            };
            assert!(c.kp > 0.0 && c.kd > 0.0);
            let at = |x: f64, v: f64| {
                let (theta, omega) = (t.position_to_angle(x), t.velocity_to_angular(v));
                t.torque_to_force(c.kp * (c.p_des - theta) + c.kd * (c.v_des - omega) + c.t_ff)
            };
            let f = at(xs, vs);
            assert!(
                (f - u).abs() <= tol,
                "direction {direction}: {f} vs u = {u}"
            );
            // Away from the sample: the spring and damper of the decoded
            // gains (within 1 % of K_i, D_i here), plus the t_ff rounding.
            let (dx, dv) = (0.002, 0.05);
            let slope = at(xs + dx, vs + dv) - f;
            let want = -law.k * dx - law.d * dv;
            assert!(
                (slope - want).abs() <= 0.01 * want.abs(),
                "direction {direction}: {slope} vs {want}"
            );
        }
    }
}

fn impedance_rig() -> Rig {
    let mut rig = Rig::new();
    let c = MitConfig {
        impedance_on_drive: true,
        ..cfg()
    };
    rig.drive = MitDrive::new(1, &c, c.ranges().unwrap(), trans());
    rig
}

fn decoded_command(f: &proxgrip::can::Frame) -> proxgrip::drive::mit::MitCommand {
    match decoded(f) {
        MitIncoming::Command(c) => c,
        other => panic!("{other:?}"),
    }
}

/// With `impedance_on_drive` the law goes out as p_des, K_p, K_d, t_ff;
/// a setpoint the codec refuses (x_v1 beyond ±p_max: 12.5 rad = 0.125 m
/// on the 10 mm lever) is never clamped: that cycle goes in torque mode
/// (the force u of the same law at the sample), counted, one event per run.
#[test]
fn a_refused_impedance_setpoint_goes_in_torque_mode_counted() {
    use proxgrip::drive::mit::MitEvent;
    use proxgrip::drive::Impedance;
    let mut rig = impedance_rig();
    let req = |x_v1: f64| DriveRequest {
        command: DriveCommand::Force(2.0),
        fault_reset: false,
        impedance: Some(Impedance {
            k: 1e5,
            d: 100.0,
            x_v1,
            force_ff: 0.0,
        }),
    };
    for _ in 0..5 {
        rig.cycle(req(0.01));
    }
    let last = decoded_command(&rig.sent.last().unwrap().1);
    // K_p = 1e5 N/m · (0.01 m)² = 10 N·m/rad (η = 1), K_d = 0.01, p_des = 1 rad.
    assert!((last.kp - 10.0).abs() <= 500.0 / 8190.0, "{last:?}");
    assert!((last.kd - 0.01).abs() <= 5.0 / 8190.0, "{last:?}");
    assert!((last.p_des - 1.0).abs() < 1e-3, "{last:?}");
    assert_eq!(rig.drive.impedance_refused, 0);
    let sent = rig.drive.impedance_commands;
    assert!(sent >= 3, "{sent}");
    for _ in 0..3 {
        rig.cycle(req(0.2));
    }
    let last = decoded_command(&rig.sent.last().unwrap().1);
    assert_eq!((last.kp, last.kd), (0.0, 0.0), "torque mode: {last:?}");
    assert!(
        (last.t_ff - 0.02).abs() <= 18.0 / 4095.0,
        "2 N · 10 mm: {last:?}"
    );
    assert_eq!(rig.drive.impedance_refused, 3);
    assert_eq!(rig.drive.feedback().state, DriveState::Enabled, "no fault");
    let refusals = std::iter::from_fn(|| rig.drive.events.pop())
        .filter(|e| matches!(e, MitEvent::ImpedanceRefused(_)))
        .count();
    assert_eq!(refusals, 1, "one event per run of refusals");
    // Without a law (hold, clamped force) torque mode, not a refusal.
    rig.cycle(DriveRequest::force(2.0));
    assert_eq!(rig.drive.impedance_refused, 3);
    rig.cycle(req(0.01));
    assert_eq!(rig.drive.impedance_commands, sent + 1);
}

/// `impedance_on_drive` needs the largest K_i and D_i a grasp can use
/// within kp_max / kd_max through the transmission: refused when loading
/// the file, not clamped or refused mid-grasp.
#[test]
fn gains_that_cannot_fit_kp_max_are_refused_at_config_time() {
    let base = MIT_TRAVEL.replace("P_MAX", "16.5");
    let imp = base.replace(
        "kp_max = 500.0\nkd_max = 5.0\n",
        "kp_max = 0.13\nkd_max = 0.006\nimpedance_on_drive = true\nactuator_can_timeout_ms = 20\n",
    );
    // Defaults: K_i up to 2 · 20 N / 5 mm = 8000 N/m → K_p 1.0 N·m/rad.
    let e = proxgrip::config::Config::from_toml_str(&imp, "t").expect_err("8000 N/m");
    assert!(e.to_string().contains("drive.mit.kp_max"), "{e}");
    // Torque mode does not need the gains.
    proxgrip::config::Config::from_toml_str(&imp.replace("= true", "= false"), "t")
        .expect("torque mode");
    // K_i ≤ 2 · 10 N / 20 mm = 1000 N/m → K_p 0.125, D_i 44.7 → K_d 5.6e-3.
    let fits = format!(
        "{imp}[safety]\nf_d_max = 10.0\nmin_object_width = 0.02\n\
         [control.deformation]\nk_i_floor = 6.0\n"
    );
    proxgrip::config::Config::from_toml_str(&fits, "t").expect("fits");
    let e = proxgrip::config::Config::from_toml_str(
        &fits.replace("kd_max = 0.006", "kd_max = 0.005"),
        "t",
    )
    .expect_err("D_i");
    assert!(e.to_string().contains("drive.mit.kd_max"), "{e}");
}

/// What the actuator decodes from an impedance setpoint (K_p, K_d, p_des,
/// v_des on their 12/16-bit grids, t_ff on its own) gives, at the sample
/// the law was evaluated at, the force u within t_ff's resolution: t_ff is
/// computed from the wire-quantized gains and targets. AK80-9 ranges on the
/// 10 mm lever: one K_p step is 0.122 N·m/rad = 1221 N/m at the fingertip,
/// so K_i = 700 N/m rounds up to 1221 and K_i = 40 N/m rounds to 0 (the
/// spring would disappear) — both must still give u at the sample.
#[test]
fn the_decoded_impedance_setpoint_gives_u_at_the_sample() {
    use proxgrip::drive::Impedance;
    let t = trans();
    let r = MitRanges::AK80_9;
    // Half a t_ff step at the fingertip, plus rounding slack.
    let tol = t.torque_to_force(r.t_max / 4095.0).abs() * 1.001;
    for (k, d, offset, v_ff) in [
        (700.0, 20.0, 0.005, 0.0),
        (40.0, 3.0, 0.02, 0.1),
        (2000.0, 60.0, -0.004, -0.2),
    ] {
        let mut rig = impedance_rig();
        for _ in 0..5 {
            rig.cycle(DriveRequest::force(0.0));
        }
        assert_eq!(rig.drive.feedback().state, DriveState::Enabled);
        for _ in 0..20 {
            let fb = rig.drive.feedback();
            let law = Impedance {
                k,
                d,
                x_v1: fb.position + offset,
                force_ff: v_ff,
            };
            let u = law.force(fb.position, fb.velocity);
            rig.cycle(DriveRequest {
                command: DriveCommand::Force(u),
                fault_reset: false,
                impedance: Some(law),
            });
            let c = decoded_command(&rig.sent.last().unwrap().1);
            assert!(c.kp > 0.0 || k < 100.0, "{c:?}");
            let (theta, omega) = (
                t.position_to_angle(fb.position),
                t.velocity_to_angular(fb.velocity),
            );
            let tau = c.kp * (c.p_des - theta) + c.kd * (c.v_des - omega) + c.t_ff;
            let f = t.torque_to_force(tau);
            assert!(
                (f - u).abs() <= tol,
                "K_i {k}: actuator force at the sample {f} N vs u = {u} N (±{tol}): {c:?}"
            );
        }
        assert_eq!(rig.drive.impedance_refused, 0);
    }
}

/// One K_p step (kp_max/4095) through the transmission is a K_i step at the
/// fingertip: `impedance_on_drive` is refused when it exceeds 5 % of
/// `control.deformation.k_i_floor` (the spring near the floor would be
/// mostly rounding). kp_max 0.13 N·m/rad on the 10 mm lever (η 0.8): a step
/// of 0.254 N/m, so k_i_floor must be ≥ 5.08 N/m; the AK80-9's 500 N·m/rad
/// is a 977 N/m step there.
#[test]
fn a_kp_grid_coarse_against_k_i_floor_is_refused_at_config_time() {
    let base = MIT_TRAVEL.replace("P_MAX", "16.5").replace(
        "kp_max = 500.0\nkd_max = 5.0\n",
        "kp_max = 0.13\nkd_max = 0.006\nimpedance_on_drive = true\nactuator_can_timeout_ms = 20\n",
    ) + "[safety]\nf_d_max = 10.0\nmin_object_width = 0.02\n";
    let floor = |f: f64| format!("{base}[control.deformation]\nk_i_floor = {f}\n");
    for f in [1.0, 5.0] {
        let e = proxgrip::config::Config::from_toml_str(&floor(f), "t")
            .expect_err("0.254 N/m step > 5 % of the floor");
        let text = e.to_string();
        assert!(
            text.contains("drive.mit.impedance_on_drive") && text.contains("k_i_floor"),
            "{text}"
        );
    }
    proxgrip::config::Config::from_toml_str(&floor(5.1), "t").expect("5 % of 5.1 N/m");
    // Torque mode does not care.
    proxgrip::config::Config::from_toml_str(&floor(1.0).replace("= true", "= false"), "t")
        .expect("torque mode");
}

/// `impedance_on_drive` leaves a spring on the actuator between commands:
/// after a kill -9 of proxgripd only the actuator's own CAN timeout stops
/// it. The config must declare that firmware setting
/// (`drive.mit.actuator_can_timeout_ms` > 0) or on-drive impedance is
/// refused; torque mode does not need it.
#[test]
fn impedance_on_drive_needs_the_actuators_can_timeout_declared() {
    let base = MIT_TRAVEL.replace("P_MAX", "16.5").replace(
        "kp_max = 500.0\nkd_max = 5.0\n",
        "kp_max = 0.13\nkd_max = 0.006\nimpedance_on_drive = true\nTIMEOUT",
    ) + "[safety]\nf_d_max = 10.0\nmin_object_width = 0.02\n\
         [control.deformation]\nk_i_floor = 6.0\n";
    for t in ["", "actuator_can_timeout_ms = 0\n"] {
        let e = proxgrip::config::Config::from_toml_str(&base.replace("TIMEOUT", t), "t")
            .expect_err("no CAN timeout declared");
        assert!(
            e.to_string().contains("drive.mit.actuator_can_timeout_ms"),
            "{e}"
        );
    }
    proxgrip::config::Config::from_toml_str(
        &base.replace("TIMEOUT", "actuator_can_timeout_ms = 20\n"),
        "t",
    )
    .expect("declared");
    proxgrip::config::Config::from_toml_str(
        &base.replace("TIMEOUT", "").replace("= true", "= false"),
        "t",
    )
    .expect("torque mode");
}

/// With `impedance_on_drive` every reply's torque, at the fingertip, is
/// checked against `control.force_limit` plus the margin (10 % and one
/// reply torque step): a breach puts the backend in torque mode (the core's
/// clamped force, K_p = K_d = 0) until the operator's clear, counted, one
/// event; no fault (the object is not dropped).
#[test]
fn a_reply_force_beyond_the_limit_falls_back_to_torque_mode_until_clear() {
    use proxgrip::drive::mit::{MitEvent, MitReply};
    use proxgrip::drive::Impedance;
    let mut rig = impedance_rig();
    rig.drive = rig.drive.clone().with_force_limit(5.0);
    let req = |reset: bool| DriveRequest {
        command: DriveCommand::Force(2.0),
        fault_reset: reset,
        impedance: Some(Impedance {
            k: 1000.0,
            d: 10.0,
            x_v1: 0.01,
            force_ff: 0.0,
        }),
    };
    for _ in 0..5 {
        rig.cycle(req(false));
    }
    assert!(rig.drive.impedance_commands >= 3);
    let codec = MitCodec::new(1, 0, MitRanges::AK80_9);
    let reply = |torque: f64| {
        codec
            .encode_reply(&MitReply {
                id: 1,
                position: 0.0,
                velocity: 0.0,
                torque,
                temperature_c: Some(30),
                error: Some(0),
            })
            .unwrap()
    };
    // 5.4 N (0.054 N·m on 10 mm): within 5 N + 10 % + a step.
    let now = rig.now;
    assert!(rig.drive.on_frame(now, &reply(0.054)));
    assert_eq!(rig.drive.force_breaches, 0);
    // 8 N: a breach.
    assert!(rig.drive.on_frame(now, &reply(-0.08)));
    assert_eq!(rig.drive.force_breaches, 1);
    let breaches = std::iter::from_fn(|| rig.drive.events.pop())
        .filter(|e| matches!(e, MitEvent::ForceBreach { .. }))
        .count();
    assert_eq!(breaches, 1);
    let sent = rig.drive.impedance_commands;
    for _ in 0..5 {
        rig.cycle(req(false));
        let c = decoded_command(&rig.sent.last().unwrap().1);
        assert_eq!((c.kp, c.kd), (0.0, 0.0), "torque mode: {c:?}");
        assert!((c.t_ff - 0.02).abs() <= 18.0 / 4095.0, "2 N · 10 mm: {c:?}");
    }
    assert_eq!(rig.drive.impedance_commands, sent);
    assert_eq!(rig.drive.feedback().state, DriveState::Enabled, "no fault");
    // The operator's clear re-arms on-drive impedance.
    rig.cycle(req(true));
    rig.cycle(req(false));
    assert!(rig.drive.impedance_commands > sent);
    let c = decoded_command(&rig.sent.last().unwrap().1);
    assert!(c.kp > 0.0, "{c:?}");
}
