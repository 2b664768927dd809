//! The paper's setup with the finger drives on CiA 402 (SYNC-driven) or MIT
//! actuators (free-running): the configurations the drive tests share
//! (`support::drives`).

use proxgrip::config::Config;
use proxgrip::drive::cia402::Cia402Config;
use proxgrip::drive::mit::{MitConfig, MitModel};
use proxgrip::drive::{DriveTransmission, VelocityUnit};

/// The `[drive.transmission]` both drive configurations share (a macro:
/// `concat!` takes only literals).
macro_rules! transmission {
    () => {
        r#"
[drive.transmission]
pinion_radius_m = 0.01
gear_ratio = 1.0
efficiency = 0.8
direction = 1
open_position_m = 0.0
counts_per_rev = 65536
velocity_unit = "counts_per_second"
"#
    };
}

/// Added to the paper's defaults (the `[drive]` block of
/// `config/sim-cia402.toml` with the paper's timeouts).
pub const CIA402: &str = concat!(
    r#"
[cycle]
mode = "sync"

[drive]
protocol = "cia402"
"#,
    transmission!(),
    r#"
[drive.cia402]
node_ids = [5, 6]
master_node_id = 126
cycle_us = 1000
sdo_timeout_ms = 50
boot_timeout_ms = 2000
heartbeat_ms = 10
heartbeat_timeout_ms = 35
feedback_timeout_ms = 10
rpdo_timeout_ms = 20
transition_timeout_ms = 50
rated_torque_min_nm = 0.05
rated_torque_max_nm = 2.0
max_torque_permille = 15000
retry_ms = 1000
"#
);

/// [`CIA402`], parsed and validated.
pub fn cia_cfg() -> Config {
    Config::from_toml_str(CIA402, "cia402 test config").expect("valid")
}

/// MIT-mode actuators in torque mode, free-running cycle; custom ranges with
/// t_max 1 N·m so t_ff (12 bits) resolves 0.5 mN·m (0.04 N at the fingertip).
pub const MIT: &str = concat!(
    r#"
[drive]
protocol = "mit"
"#,
    transmission!(),
    r#"
[drive.mit]
node_ids = [1, 2]
p_max = 16.5
v_max = 50.0
t_max = 1.0
kp_max = 500.0
kd_max = 5.0
reply_id = 0
feedback_timeout_ms = 20
max_temperature_c = 80
"#
);

/// [`MIT`], parsed and validated.
pub fn mit_cfg() -> Config {
    Config::from_toml_str(MIT, "mit test config").expect("valid")
}

/// A daemon and simulated gripper stepped until the core is ready and both
/// drives report `Enabled`; panics after `max` steps. Returns the pair and
/// the steps it took.
pub fn until_enabled(cfg: &Config, max: u64) -> (proxgrip::sim::inloop::InLoop, u64) {
    let mut l = proxgrip::sim::inloop::InLoop::new(cfg);
    for n in 1..=max {
        l.step();
        if l.core.ready() && all_enabled(&l) {
            return (l, n);
        }
    }
    panic!(
        "drives never enabled within {max} steps: {:?}",
        l.core.snapshot().drives
    );
}

/// Both drives report `Enabled`.
pub fn all_enabled(l: &proxgrip::sim::inloop::InLoop) -> bool {
    l.core
        .snapshot()
        .drives
        .iter()
        .all(|d| d.state == Some(proxgrip::drive::DriveState::Enabled))
}

/// A CiA 402 backend configuration for one master and nodes 5 and 6 (the
/// backend tests, without the daemon).
pub fn cia402_backend() -> Cia402Config {
    Cia402Config {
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
    }
}

/// A pinion transmission with an RPM velocity unit and 4096 counts per
/// revolution (the backend tests).
pub fn rpm_transmission() -> DriveTransmission {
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

/// An MIT backend configuration for AK80-9 actuators 1 and 2 (the backend
/// tests, without the daemon).
pub fn mit_backend() -> MitConfig {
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
        impedance_on_drive: false,
        actuator_can_timeout_ms: 0,
    }
}
