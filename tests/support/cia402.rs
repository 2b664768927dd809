//! The paper's setup with the finger drives on CiA 402, SYNC-driven: the
//! configuration the CiA 402 tests share (`#[path]`-included).

use proxgrip::config::Config;

/// Added to the paper's defaults (the `[drive]` block of
/// `config/sim-cia402.toml` with the paper's timeouts).
pub const CIA402: &str = r#"
[cycle]
mode = "sync"

[drive]
protocol = "cia402"

[drive.transmission]
pinion_radius_m = 0.01
gear_ratio = 1.0
efficiency = 0.8
direction = 1
open_position_m = 0.0
counts_per_rev = 65536
velocity_unit = "counts_per_second"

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
"#;

/// [`CIA402`], parsed and validated.
pub fn cia_cfg() -> Config {
    Config::from_toml_str(CIA402, "cia402 test config").expect("valid")
}
