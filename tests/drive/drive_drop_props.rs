//! Issue 21: for every drive protocol, random per-input drop patterns
//! (each sensor, each proxgrip feedback, each CiA 402 TPDO, each MIT
//! reply), started at random points of a grasp: no state in which a frozen
//! input drives a finger for longer than its timeout plus one period. The
//! daemon core commands zero force (and is faulted) at every tick from
//! then on.

use crate::support::rig::GRASP;
use proptest::prelude::*;
use proxgrip::can::codec::DaemonState;
use proxgrip::config::Config;
use proxgrip::daemon::Command;
use proxgrip::sim::inloop::InLoop;

use crate::support::drives as drives_cfg;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Protocol {
    Proxgrip,
    Cia402,
    Mit,
}

/// One input of finger `j`: 0 = its sensor, 1 = its drive's first feedback
/// stream (proxgrip feedback, TPDO1, MIT reply), 2 = TPDO2 (CiA 402 only).
#[derive(Debug, Clone, Copy)]
struct Drop {
    j: usize,
    input: u8,
    /// After the grasp command [ms].
    at_ms: u64,
}

fn cfg(p: Protocol) -> Config {
    match p {
        Protocol::Proxgrip => Config::default(),
        Protocol::Cia402 => drives_cfg::cia_cfg(),
        Protocol::Mit => drives_cfg::mit_cfg(),
    }
}

fn ready(cfg: &Config) -> InLoop {
    drives_cfg::until_enabled(cfg, 3000).0
}

fn apply(l: &mut InLoop, p: Protocol, d: Drop) {
    let mut f = l.gripper.faults();
    match (d.input, p) {
        (0, _) => f.sensor_silent[d.j] = true,
        (1, Protocol::Proxgrip) => f.feedback_silent[d.j] = true,
        (1, Protocol::Cia402) => f.drive_tpdo1_silent[d.j] = true,
        (2, Protocol::Cia402) => f.drive_tpdo2_silent[d.j] = true,
        (_, Protocol::Mit) => {
            l.gripper.mit_mut().unwrap().actuators[d.j].faults.no_reply = true;
        }
        _ => unreachable!("no such input"),
    }
    l.gripper.set_faults(f);
}

fn drops(p: Protocol) -> impl Strategy<Value = Vec<Drop>> {
    let inputs = if p == Protocol::Cia402 { 3u8 } else { 2 };
    prop::collection::vec(
        (0usize..2, 0..inputs, 0u64..1200).prop_map(|(j, input, at_ms)| Drop { j, input, at_ms }),
        1..=3,
    )
}

fn check(p: Protocol, drops: &[Drop], release_at_ms: Option<u64>) -> Result<(), TestCaseError> {
    let cfg = cfg(p);
    let period_ns = (cfg.control.period * 1e9).round() as u64;
    let ms = |v: f64| (v * 1e6).round() as u64;
    let mut l = ready(&cfg);
    l.command(GRASP).unwrap();
    let t0 = l.now_ns();
    // The first moment by which some dropped input is older than its timeout.
    let mut deadline: Option<u64> = None;
    let end = drops.iter().map(|d| d.at_ms).max().unwrap_or(0) + 100;
    for k in 0..=end {
        if release_at_ms == Some(k) && l.core.state() != DaemonState::Fault {
            let _ = l.command(Command::Stop);
            let _ = l.command(Command::Release);
        }
        for d in drops.iter().filter(|d| d.at_ms == k) {
            apply(&mut l, p, *d);
            let timeout = if d.input == 0 {
                ms(cfg.can.sensor_timeout_ms)
            } else {
                ms(cfg.can.feedback_timeout_ms)
            };
            // Its last frame arrived at or before now.
            let by = l.now_ns() + timeout + period_ns;
            deadline = Some(deadline.map_or(by, |t: u64| t.min(by)));
        }
        let rec = l.step();
        if let Some(t) = deadline {
            if rec.t_ns >= t {
                prop_assert_eq!(
                    rec.u,
                    [0.0, 0.0],
                    "{:?} {:?}: force {:?} at {} ms after the grasp, state {:?}",
                    p,
                    drops,
                    rec.u,
                    (rec.t_ns - t0) / 1_000_000,
                    l.core.state()
                );
                prop_assert_eq!(l.core.state(), DaemonState::Fault);
            }
        }
    }
    prop_assert!(deadline.is_some());
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn a_frozen_input_never_drives_a_finger_past_its_timeout_proxgrip(
        d in drops(Protocol::Proxgrip), rel in prop::option::of(0u64..1200)
    ) {
        check(Protocol::Proxgrip, &d, rel)?;
    }

    #[test]
    fn a_frozen_input_never_drives_a_finger_past_its_timeout_cia402(
        d in drops(Protocol::Cia402), rel in prop::option::of(0u64..1200)
    ) {
        check(Protocol::Cia402, &d, rel)?;
    }

    #[test]
    fn a_frozen_input_never_drives_a_finger_past_its_timeout_mit(
        d in drops(Protocol::Mit), rel in prop::option::of(0u64..1200)
    ) {
        check(Protocol::Mit, &d, rel)?;
    }
}
