//! CiA 402 on vcan0: `proxgrip-sim run` with `[drive] protocol = "cia402"`
//! (its finger drives are simulated CiA 402 nodes on the plant) and
//! `proxgripd` as separate processes: start-up by SDO over the kernel bus,
//! SYNC from the daemon, a grasp within 5 % of the offline result, and
//! kill -9 of the daemon stopping the torque by the drives' own RPDO timeout.
//!
//! Run one at a time in the guest (build on the host first):
//! `cargo test --test drive_vcan --no-run &&
//!  tests/hil/run cargo test --test drive_vcan -- --ignored NAME`.

#[path = "hil/support.rs"]
mod support;

#[path = "hil/scenarios.rs"]
mod scenarios;

use proxgrip::can::socket::monotonic_now_ns;
use proxgrip::config::Config;
use proxgrip::sim::run_grasp;
use scenarios::*;
use std::path::Path;
use std::time::{Duration, Instant};
use support::*;

/// The `[cycle]`/`[drive]` part of `config/sim-cia402.toml` with the
/// environment's bounds for the drives' timeouts.
fn cia402_extra(env: &Env) -> String {
    let b = &env.bounds;
    let t = b.stream_timeout_ms.round() as u32;
    let w = b.watchdog_ms.round() as u32;
    format!(
        "[cycle]\nmode = \"sync\"\n\n[drive]\nprotocol = \"cia402\"\n\n\
         [drive.transmission]\npinion_radius_m = 0.01\ngear_ratio = 1.0\nefficiency = 0.8\n\
         direction = 1\nopen_position_m = 0.0\ncounts_per_rev = 65536\n\
         velocity_unit = \"counts_per_second\"\n\n\
         [drive.cia402]\nnode_ids = [5, 6]\nmaster_node_id = 126\ncycle_us = 1000\n\
         sdo_timeout_ms = {t}\nboot_timeout_ms = {boot}\nheartbeat_ms = 10\n\
         heartbeat_timeout_ms = {t2}\nfeedback_timeout_ms = {t}\nrpdo_timeout_ms = {w}\n\
         transition_timeout_ms = {t}\nrated_torque_min_nm = 0.05\nrated_torque_max_nm = 2.0\n\
         max_torque_permille = 15000\nretry_ms = 1000\n",
        boot = 10 * t,
        t2 = 2 * t,
    )
}

/// proxgripd first, then the simulator; waits for the idle heartbeat (the
/// drives configured and enabled: the daemon is ready only with their TPDOs).
fn pair(env: &Env, cfg_path: &Path, cfg: &Config) -> (Proc, Sim, Bus) {
    let bus = Bus::start(env, cfg, &[]);
    let t0 = monotonic_now_ns();
    let mut d = start_daemon(env, cfg_path, "proxgripd");
    bus.wait_status(t0, env.patient(Duration::from_secs(5)), |_, _| true)
        .unwrap_or_else(|| panic!("no heartbeat from proxgripd\n{}", d.tail()));
    let sim = Sim::start(env, cfg_path, &[]);
    wait_idle(env, &bus, t0, "startup");
    wait_for(env.patient(Duration::from_secs(5)), || {
        cfg.api.socket.exists().then_some(())
    })
    .unwrap_or_else(|| panic!("no API socket\n{}", d.tail()));
    assert!(d.alive(), "proxgripd exited\n{}", d.tail());
    (d, sim, bus)
}

#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run, see the module docs"]
fn hil_cia402_grasp_matches_offline() {
    let Some(env) = env("hil_cia402_grasp_matches_offline") else {
        return;
    };
    let (cfg_path, cfg) = env.config(&cia402_extra(&env));
    let (mut d, mut sim, bus) = pair(&env, &cfg_path, &cfg);
    let mut api = CtlCli::new(&cfg.api.socket);
    assert!(api.available(), "proxgripctl");
    // Ready means both drives answered the SYNCs with TPDOs; a grasp is
    // refused until they are enabled, so retry for a while.
    let hold = 5.0;
    let t_ready = Instant::now();
    let mut last = None;
    let granted = wait_for(env.patient(Duration::from_secs(10)), || {
        match api.command(Cmd::Grasp) {
            Ok(()) => Some(()),
            Err(e) => {
                last = Some((e, api.status()));
                std::thread::sleep(Duration::from_millis(200));
                None
            }
        }
    });
    assert!(
        granted.is_some(),
        "grasp never accepted: {last:?}\nsim {:?}\n{}",
        sim.report(),
        d.tail()
    );
    let accepted_after = t_ready.elapsed();
    let t0 = Instant::now();
    bus.wait_status(
        monotonic_now_ns(),
        env.patient(Duration::from_secs(8)),
        |s, f| s == proxgrip::can::codec::DaemonState::Holding || f != 0,
    )
    .unwrap_or_else(|| panic!("never holding: {:?}\n{}", bus.status(), d.tail()));
    std::thread::sleep(Duration::from_secs_f64(hold).saturating_sub(t0.elapsed()));
    let st = api.status().expect("status");
    let truth = sim.report();
    let mut off_cfg = cfg.clone();
    off_cfg.sim.duration = hold;
    let off = run_grasp(&off_cfg, None).unwrap();
    note(
        env.test,
        &format!(
            "grasp accepted {:?} after the idle heartbeat; K_i {:.3} (offline {:.3}); force {:.4} N (offline {:.4}); sinkage {:.3} mm (offline {:.3})",
            accepted_after,
            st.k_i,
            off.k_i_final,
            truth.contact_force,
            off.force_n,
            truth.sinkage * 1e3,
            off.sinkage_m * 1e3
        ),
    );
    assert_eq!(st.state, "holding");
    assert!(
        rel(st.k_i, off.k_i_final) < 0.05,
        "K_i {} vs {}",
        st.k_i,
        off.k_i_final
    );
    assert!(rel(truth.contact_force, off.force_n) < 0.05, "force");
    assert!(d.alive(), "{}", d.tail());
}

#[test]
#[ignore = "needs vcan0 (kernel CAN): tests/hil/run, see the module docs"]
fn hil_cia402_kill9_the_drives_zero_their_torque() {
    let Some(env) = env("hil_cia402_kill9_the_drives_zero_their_torque") else {
        return;
    };
    let (cfg_path, cfg) = env.config(&cia402_extra(&env));
    let (mut d, mut sim, bus) = pair(&env, &cfg_path, &cfg);
    let mut api = CtlCli::new(&cfg.api.socket);
    grasp_to_holding(&env, &bus, &mut api, "grasp");
    std::thread::sleep(env.patient(Duration::from_millis(500)));
    let before = sim.report();
    assert!(before.applied.iter().all(|f| f.abs() > 0.1), "{before:?}");
    let t_kill = Instant::now();
    assert!(d
        .signal_and_wait(libc::SIGKILL, Duration::from_secs(5))
        .is_some());
    // The drives' RPDO timeout (0x1400:05 = the watchdog bound) zeroes the torque.
    let limit = Duration::from_secs_f64(
        (env.bounds.watchdog_ms + env.bounds.slack_ms) * 1e-3 * env.bounds.patience,
    ) + Duration::from_millis(500);
    let zero = wait_for(limit, || {
        let r = sim.report();
        (r.applied == [0.0, 0.0]).then_some(r)
    });
    note(
        env.test,
        &format!("zero torque {:?} after kill -9", t_kill.elapsed()),
    );
    assert!(zero.is_some(), "torque still applied: {:?}", sim.report());
}
