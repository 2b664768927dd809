//! Configuration: every physical and control parameter of the paper's Tables I
//! and II, the sensor and object models, and the daemon's runtime settings.
//!
//! Files are TOML. Unknown keys are an error; every value is range-checked
//! after parsing and a bad one is reported with its key, value, allowed range
//! and `file:line:column`. Defaults equal the paper's values, so an empty file
//! is the paper's simulation setup.

use crate::control::stability::Instability;
use serde::{Deserialize, Serialize};

pub mod check;
pub mod duration;
mod sections;
mod stability;
mod validate;

pub use crate::can::CanConfig;
pub use crate::control::config::{
    ControlConfig, DeformationConfig, ImpactReductionConfig, PlausibilityConfig,
    SimultaneousContactConfig,
};
pub use crate::daemon::cycle::CycleConfig;
pub use crate::drive::DriveConfig;
pub use crate::plant::config::{GripperConfig, ObjectConfig, RliModel, SensorConfig};
pub use crate::rt::RtConfig;
pub use crate::sim::config::{SimConfig, SimFaults};
pub use check::{Checker, Rule, Scope, Violation};
pub use duration::Millis;

use std::path::{Path, PathBuf};

/// Why a configuration was rejected.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Io {
        /// File that failed.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// TOML syntax error, unknown key or wrong type (position included by `toml`).
    #[error("{origin}: {message}")]
    Parse {
        /// File name or `<string>`.
        origin: String,
        /// The parser's message, with line and column.
        message: String,
    },
    /// A value parsed but lies outside its allowed range.
    #[error("{origin}{}: `{key}` = {value}{} is invalid: must be {allowed}",
        position(*.line, *.column),
        if *.line == 0 && .origin != OVERRIDE { " (not in the file: the default)" } else { "" })]
    Invalid {
        /// File name or `<string>`.
        origin: String,
        /// Line of the offending value (1-based; 0 if it came from a default or an override).
        line: usize,
        /// Column (1-based; 0 if unknown).
        column: usize,
        /// Dotted key, e.g. `control.deformation.zeta`.
        key: String,
        /// The rejected value as written.
        value: String,
        /// Human-readable allowed range.
        allowed: &'static str,
    },
    /// A controller object whose discrete step grows at `control.period`
    /// (`crate::control::stability`; docs/config.md, "Stability").
    #[error("{origin}{}: `{key}` = {value}{}: {why}",
        position(*.line, *.column),
        if *.line == 0 && .origin != OVERRIDE { " (not in the file: the default)" } else { "" })]
    Unstable {
        /// File name or `<string>`.
        origin: String,
        /// Line of the named value (1-based; 0 if it came from a default or an override).
        line: usize,
        /// Column (1-based; 0 if unknown).
        column: usize,
        /// The object's parameter furthest from its default in the
        /// destabilising direction, or `control.period` if none is.
        key: String,
        /// Its value as written.
        value: String,
        /// The object and why it is unstable (boxed: the error stays small).
        why: Box<UnstableObject>,
    },
}

/// A controller object that is unstable at `control.period`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{object} is unstable: {detail}")]
pub struct UnstableObject {
    /// The object and all its parameters.
    pub object: String,
    /// The eigenvalue, the period, the growth and the longest period that passes.
    pub detail: Instability,
}

/// [`ConfigError::Invalid::origin`] of [`Config::validate`].
const OVERRIDE: &str = "<override>";

/// `:line:column`, or nothing for a value not in the file (line 0).
fn position(line: usize, column: usize) -> String {
    if line == 0 {
        String::new()
    } else {
        format!(":{line}:{column}")
    }
}

/// What the drives are told to do in the safe state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SafeState {
    /// Drives disabled, zero torque (the fingers are free).
    ZeroForce,
    /// Drives open the fingers to their park position on their own (drive mode HoldOpen).
    HoldOpen,
}

/// What the daemon commands once the bus is up, before any client command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StartPolicy {
    /// Hold the fingers where they are (a daemon restarted mid-grasp keeps
    /// the object); `release` opens them.
    Hold,
    /// Drives disabled, zero torque, until the first `grasp`, `release` or
    /// `stop` (the fingers are free: a held object may fall).
    Disabled,
}

/// Safety supervisor and grasp state machine settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// Safe state entered on a fault (an e-stop is always zero force).
    pub safe_state: SafeState,
    /// E2E/decoding errors on our IDs within one window that latch a fault.
    pub e2e_error_threshold: u32,
    /// Length of that window [ms].
    pub e2e_window_ms: f64,
    /// |ẋ_j| below this counts as at rest [m/s] (contact → holding).
    pub settle_velocity: f64,
    /// |K̇_i| below this counts as adapted [N/(m·s)] (contact → holding).
    pub settle_k_i_rate: f64,
    /// Time at rest before the grasp counts as holding [ms].
    pub settle_time_ms: f64,
    /// A grasp still approaching (no l₁ + l₂ ≤ ε) after this long is given up
    /// and the fingers open [ms] (0 = never).
    pub approach_timeout_ms: f64,
    /// Largest F_d a client may request [N].
    pub f_d_max: f64,
    /// Largest D_pd a client may request [N·s]. The default is where the
    /// paper's setup (K_i floor 1 N/m) stops responding monotonically: above
    /// ~1600 N·s a soft object drives K_i to the floor mid-grasp, the grip
    /// lets go and re-closes, and the outcome is no longer ordered by D_pd
    /// (docs/tuning.md, `tests/control/paper.rs`).
    pub d_pd_max: f64,
    /// Stiffness of the open/hold position loop used in idle and releasing [N/m].
    pub hold_kp: f64,
    /// Damping of that loop [N·s/m].
    pub hold_kd: f64,
    /// Force limit of that loop [N].
    pub hold_force_limit: f64,
    /// Releasing ends when both fingers are within this of the open position [m].
    pub open_tolerance: f64,
    /// What the drives do from start-up until the first client command.
    pub start_policy: StartPolicy,
    /// Where a latched e-stop is persisted, so a restarted daemon starts
    /// latched until `clear` (none: beside the API socket, `estop.latch`).
    pub latch_file: Option<PathBuf>,
    /// Refuse to start when the latch file cannot be created (its directory
    /// is created if missing; a probe file proves it takes a synced write).
    /// `false`: start anyway with a loud error; every e-stop is then answered
    /// `persisted: false` and a restart forgets it. Checked at start, not by
    /// `check-config` (the file system is the target machine's).
    pub require_latch_file: bool,
    /// A drive commanded enabled that does not report `Enabled` for this long
    /// is a drive fault [ms] (covers the re-enable handshake); CiA 402 and
    /// MIT: also the grace after a `clear` before drive faults count again.
    /// At least `can.command_watchdog_ms`, at most 1000.
    pub drive_enable_timeout_ms: f64,
    /// Narrowest object width W (eq. 12) a grasp may start on [m]: K_i,init =
    /// 2·F_d/W, so a tiny or misread W would command a slam to the force limit.
    pub min_object_width: f64,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            safe_state: SafeState::ZeroForce,
            e2e_error_threshold: 5,
            e2e_window_ms: 100.0,
            settle_velocity: 0.001,
            settle_k_i_rate: 0.5,
            settle_time_ms: 100.0,
            approach_timeout_ms: 10_000.0,
            f_d_max: 20.0,
            d_pd_max: 1500.0,
            hold_kp: 200.0,
            hold_kd: 20.0,
            hold_force_limit: 10.0,
            open_tolerance: 0.001,
            start_policy: StartPolicy::Hold,
            latch_file: None,
            require_latch_file: true,
            drive_enable_timeout_ms: 100.0,
            min_object_width: 0.005,
        }
    }
}

impl Config {
    /// The control period [ns]: `[control] period` is its one source; the
    /// loop's `[rt]`, the cycle and the drives take it from here, and
    /// `rt.period_ns` or `drive.cia402.cycle_us`, if written, must equal it.
    pub fn period_ns(&self) -> u64 {
        (self.control.period * 1e9).round() as u64
    }

    /// The loop thread's settings at the control period.
    pub fn rt_config(&self) -> crate::rt::RtConfig {
        crate::rt::RtConfig {
            period_ns: self.period_ns(),
            ..self.rt
        }
    }

    /// Where a latched e-stop is persisted: `safety.latch_file`, or
    /// `estop.latch` beside the API socket.
    pub fn latch_path(&self) -> PathBuf {
        match &self.safety.latch_file {
            Some(p) => p.clone(),
            None => self
                .api
                .socket
                .parent()
                .unwrap_or(Path::new("."))
                .join("estop.latch"),
        }
    }
}

/// Control API (Unix socket, JSON lines; `docs/api.md`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ApiConfig {
    /// Socket path.
    pub socket: PathBuf,
    /// Socket file mode (octal in TOML: 0o660). Both sockets are created
    /// with it atomically (never wider, whatever the umask).
    pub socket_mode: u32,
    /// Group that owns both sockets (name or numeric gid); unset: the group
    /// the socket is created with (the daemon's effective group, or the
    /// directory's group if it is set-gid).
    pub socket_group: Option<String>,
    /// The e-stop socket (accepts only `{"cmd":"estop"}`); unset:
    /// `<socket's stem>.estop.sock` beside `socket`.
    pub estop_socket: Option<PathBuf>,
    /// Users allowed to connect (names or numeric uids), checked with
    /// SO_PEERCRED on every connection.
    pub allowed_users: Vec<String>,
    /// Groups whose members may connect (names or numeric gids; primary or
    /// supplementary group of the peer process); unset: the socket's group.
    pub allowed_groups: Option<Vec<String>>,
    /// Longest request line [bytes].
    pub max_request_bytes: usize,
    /// Most clients connected at once.
    pub max_clients: usize,
    /// Most clients connected at once with the same uid (a value above
    /// `max_clients` has no effect).
    pub max_clients_per_uid: usize,
    /// A request line must be complete within this long of its first byte [ms].
    pub request_timeout_ms: u64,
    /// A connection that completes no request for this long is dropped [ms].
    pub idle_timeout_ms: u64,
}

impl Default for ApiConfig {
    fn default() -> Self {
        Self {
            socket: PathBuf::from("/run/proxgrip/proxgripd.sock"),
            socket_mode: 0o660,
            socket_group: None,
            estop_socket: None,
            allowed_users: vec!["root".into()],
            allowed_groups: None,
            max_request_bytes: 4096,
            max_clients: 16,
            max_clients_per_uid: 8,
            request_timeout_ms: 2000,
            idle_timeout_ms: 60_000,
        }
    }
}

impl ApiConfig {
    /// The e-stop socket: `estop_socket`, else [`ApiConfig::estop_socket_beside`] `socket`.
    pub fn estop_socket_path(&self) -> PathBuf {
        self.estop_socket
            .clone()
            .unwrap_or_else(|| Self::estop_socket_beside(&self.socket))
    }

    /// The default e-stop socket for a main socket path:
    /// `/run/proxgrip/proxgripd.sock` → `/run/proxgrip/proxgripd.estop.sock`.
    pub fn estop_socket_beside(socket: &Path) -> PathBuf {
        let stem = socket
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "proxgripd".into());
        socket.with_file_name(format!("{stem}.estop.sock"))
    }
}

/// Telemetry leaving the loop: CSV, MCAP recording and the live view
/// (`docs/telemetry.md`). All of it is written by the housekeeping thread.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TelemetryConfig {
    /// CSV file of every tick's state (none: not recorded).
    pub csv: Option<PathBuf>,
    /// Records the lock-free ring holds between loop and writer (4096 = 4 s
    /// at 1 kHz; the memory is locked, ~1.3 MB).
    pub ring_capacity: usize,
    /// MCAP recording of every tick, the fault log and the raw CAN frames
    /// (none: not recorded). With rotation, segments `STEM-NNNNNN.mcap`.
    pub mcap: Option<PathBuf>,
    /// Start a new MCAP segment at this size [MiB] (0: never).
    pub mcap_rotate_mb: u64,
    /// Start a new MCAP segment after this long [s] (0: never).
    pub mcap_rotate_s: u64,
    /// All MCAP segments together stay within this [MiB]: the oldest are
    /// deleted; without rotation, recording stops at it.
    pub mcap_budget_mb: u64,
    /// LZ4-compress MCAP chunks (about 4× smaller).
    pub mcap_compress: bool,
    /// Record the raw CAN frames the loop receives and sends (`/can/frames`).
    pub can_frames: bool,
    /// CAN frames the lock-free ring holds between loop and writer.
    pub can_ring_capacity: usize,
    /// The 3D scene (`/proxgrip/scene`) rate in the recording [Hz].
    pub scene_hz: f64,
    /// Foxglove WebSocket live view.
    pub live: LiveConfig,
}

impl Default for TelemetryConfig {
    fn default() -> Self {
        Self {
            csv: None,
            ring_capacity: 4096,
            mcap: None,
            mcap_rotate_mb: 0,
            mcap_rotate_s: 0,
            mcap_budget_mb: 2048,
            mcap_compress: true,
            can_frames: true,
            can_ring_capacity: 16384,
            scene_hz: 50.0,
            live: LiveConfig::default(),
        }
    }
}

/// The Foxglove WebSocket live view (`[telemetry.live]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LiveConfig {
    /// Serve the live view.
    pub enabled: bool,
    /// Address to listen on; loopback unless you mean to expose it.
    pub listen: String,
    /// Rate of the per-tick channels and the 3D scene sent to clients [Hz].
    pub rate_hz: f64,
    /// Clients at once.
    pub max_clients: usize,
    /// How far a client may fall behind before it is dropped [KiB].
    pub client_buffer_kb: usize,
}

impl Default for LiveConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            listen: "127.0.0.1:8765".into(),
            rate_hz: 50.0,
            max_clients: 4,
            client_buffer_kb: 1024,
        }
    }
}

/// The whole configuration.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Table I quantities.
    pub gripper: GripperConfig,
    /// Table II gains and controller limits.
    pub control: ControlConfig,
    /// Sensor models.
    pub sensor: SensorConfig,
    /// Object model (simulator only).
    pub object: ObjectConfig,
    /// Simulator settings.
    pub sim: SimConfig,
    /// CAN bus, IDs and timeouts.
    pub can: crate::can::CanConfig,
    /// Safety supervisor and state machine.
    pub safety: SafetyConfig,
    /// Control API.
    pub api: ApiConfig,
    /// Telemetry.
    pub telemetry: TelemetryConfig,
    /// Real-time loop thread.
    pub rt: crate::rt::RtConfig,
    /// Control cycle: free-running or SYNC-driven.
    pub cycle: crate::daemon::cycle::CycleConfig,
    /// Finger drives: protocol, transmission, CiA 402 / MIT settings (`docs/drives.md`).
    pub drive: crate::drive::DriveConfig,
}

/// The error of `v` found in `origin` at `line:column`.
fn into_error(v: Violation, origin: String, line: usize, column: usize) -> ConfigError {
    match v.unstable {
        None => ConfigError::Invalid {
            origin,
            line,
            column,
            key: v.key,
            value: v.value,
            allowed: v.allowed,
        },
        Some(u) => ConfigError::Unstable {
            origin,
            line,
            column,
            key: v.key,
            value: v.value,
            why: Box::new(UnstableObject {
                object: u.0,
                detail: u.1,
            }),
        },
    }
}

impl Config {
    /// Reads and validates a TOML file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parses and validates TOML text; `origin` names it in error messages.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let mut cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            origin: origin.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        // The loop runs at the control period: `rt.period_ns` not written
        // is that period, written it must equal it (checked below).
        if cfg.control.period.is_finite() && locate(text, "rt.period_ns").is_none() {
            cfg.rt.period_ns = cfg.period_ns();
        }
        match cfg.violations().into_iter().next() {
            None => Ok(cfg),
            Some(v) => {
                let (line, column) = locate(text, &v.key).unwrap_or((0, 0));
                Err(into_error(v, origin.to_string(), line, column))
            }
        }
    }

    /// Validates a configuration built in code or changed by overrides.
    pub fn validate(&self) -> Result<(), ConfigError> {
        match self.violations().into_iter().next() {
            None => Ok(()),
            Some(v) => Err(into_error(v, OVERRIDE.into(), 0, 0)),
        }
    }
}

/// Finds `line:column` (1-based) of the value of a dotted key such as
/// `control.deformation.zeta` or `gripper.x_init[1]` in TOML text.
fn locate(text: &str, key: &str) -> Option<(usize, usize)> {
    let doc = toml_edit::ImDocument::parse(text).ok()?;
    let mut item: &toml_edit::Item = doc.as_item();
    let (path, index) = match key.find('[') {
        Some(p) => (&key[..p], key[p + 1..key.len() - 1].parse::<usize>().ok()),
        None => (key, None),
    };
    for part in path.split('.') {
        item = item.get(part)?;
    }
    let span = match (index, item.as_array()) {
        (Some(i), Some(arr)) => arr.get(i).and_then(|v| v.span()).or_else(|| item.span()),
        _ => item.span(),
    }?;
    let before = &text[..span.start];
    let line = before.matches('\n').count() + 1;
    let column = before.len() - before.rfind('\n').map_or(0, |p| p + 1) + 1;
    Some((line, column))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_file_is_the_paper() {
        let c = Config::from_toml_str("", "t").unwrap();
        assert_eq!(c, Config::default());
        assert_eq!(c.gripper.finger_mass, 0.5);
        assert_eq!(c.control.deformation.epsilon, 0.005);
        assert_eq!(c.sensor.rli_c, -62.9326);
    }

    #[test]
    fn unknown_key_is_rejected_with_position() {
        let e = Config::from_toml_str("[object]\nstifness = 3\n", "f.toml").unwrap_err();
        let s = e.to_string();
        assert!(s.contains("stifness") && s.contains("line 2"), "{s}");
    }

    #[test]
    fn bad_values_name_key_value_range_and_position() {
        let cases = [
            (
                "[gripper]\nfinger_mass = -1.0\n",
                "gripper.finger_mass",
                2,
                15,
            ),
            (
                "[control.deformation]\nzeta = 0.0\n",
                "control.deformation.zeta",
                2,
                8,
            ),
            ("[object]\nwidth = -0.06\n", "object.width", 2, 9),
            (
                "[control.deformation]\nepsilon = -1e-3\n",
                "control.deformation.epsilon",
                2,
                11,
            ),
            ("[object]\nstiffness = nan\n", "object.stiffness", 2, 13),
            (
                "[control.impact_reduction]\nd_p = [0.3, inf]\n",
                "control.impact_reduction.d_p[1]",
                2,
                13,
            ),
        ];
        for (text, key, line, col) in cases {
            match Config::from_toml_str(text, "bad.toml") {
                Err(ConfigError::Invalid {
                    key: k,
                    line: l,
                    column: c,
                    allowed,
                    ref origin,
                    ..
                }) => {
                    assert_eq!(k, key);
                    assert_eq!((l, c), (line, col), "{key}");
                    assert!(!allowed.is_empty());
                    assert_eq!(origin, "bad.toml");
                }
                other => panic!("{key}: expected Invalid, got {other:?}"),
            }
        }
        let msg = Config::from_toml_str("[control.deformation]\nzeta = 0.0\n", "bad.toml")
            .unwrap_err()
            .to_string();
        assert_eq!(
            msg,
            "bad.toml:2:8: `control.deformation.zeta` = 0 is invalid: must be a finite number > 0"
        );
        // A default made invalid by another key has no position: say so.
        let msg = Config::from_toml_str("[can]\ncommand_watchdog_ms = 1000.0\n", "bad.toml")
            .unwrap_err()
            .to_string();
        assert!(
            msg.starts_with(
                "bad.toml: `safety.drive_enable_timeout_ms` = 100 (not in the file: the default) is invalid"
            ),
            "{msg}"
        );
    }

    #[test]
    fn limits_the_bus_cannot_carry_and_wrong_signs_are_rejected() {
        let e = Config::from_toml_str("[control]\nforce_limit = 100.0\n", "t").unwrap_err();
        assert!(e.to_string().contains("control.force_limit"), "{e}");
        let e = Config::from_toml_str("[control.impact_reduction]\nd_p = [0.3, 0.3]\n", "t")
            .unwrap_err();
        assert!(
            e.to_string().contains("control.impact_reduction.d_p"),
            "{e}"
        );
    }

    #[test]
    fn drive_section_errors_name_the_key_and_its_position() {
        let cia = "[cycle]\nmode = \"sync\"\n[drive]\nprotocol = \"cia402\"\n\
            [drive.transmission]\npinion_radius_m = 0.01\ngear_ratio = 1.0\nefficiency = 0.8\n\
            direction = 1\nopen_position_m = 0.0\ncounts_per_rev = 4096\nvelocity_unit = \"rpm\"\n\
            [drive.cia402]\nnode_ids = [5, 6]\nmaster_node_id = 126\ncycle_us = 1000\n\
            sdo_timeout_ms = 50\nboot_timeout_ms = 2000\nheartbeat_ms = 10\n\
            heartbeat_timeout_ms = 35\nfeedback_timeout_ms = 10\nrpdo_timeout_ms = 20\n\
            transition_timeout_ms = 50\nrated_torque_min_nm = 0.05\nrated_torque_max_nm = 2.0\n\
            max_torque_permille = 32000\nretry_ms = 1000\n";
        let cfg = Config::from_toml_str(cia, "f.toml").unwrap();
        assert_eq!(cfg.drive.protocol, crate::drive::DriveProtocol::Cia402);
        assert_eq!(
            Config::default().drive.protocol,
            crate::drive::DriveProtocol::Proxgrip
        );
        let cases = [
            (
                cia.replace("node_ids = [5, 6]", "node_ids = [5, 5]"),
                "drive.cia402.node_ids[1]",
                14,
            ),
            (
                cia.replace("mode = \"sync\"", "mode = \"free\""),
                "drive.protocol",
                4,
            ),
            (
                cia.replace("efficiency = 0.8", "efficiency = 0.0"),
                "drive.transmission.efficiency",
                8,
            ),
            (
                cia.replace("cycle_us = 1000", "cycle_us = 500"),
                "drive.cia402.cycle_us",
                16,
            ),
        ];
        for (text, key, line) in cases {
            match Config::from_toml_str(&text, "f.toml") {
                Err(ConfigError::Invalid {
                    key: k, line: l, ..
                }) => assert_eq!((k.as_str(), l), (key, line), "{text}"),
                other => panic!("{text}: expected {key} rejected, got {other:?}"),
            }
        }
        let e = Config::from_toml_str("[drive]\nprotocol = \"cia402\"\n", "f.toml").unwrap_err();
        assert!(e.to_string().contains("drive.transmission"), "{e}");
        // [sim] drive_protocol: absent = [drive] protocol; equal accepted;
        // another one refused at its line.
        assert_eq!(cfg.sim.drive_protocol, None);
        let same = format!("{cia}[sim]\ndrive_protocol = \"cia402\"\n");
        let cfg = Config::from_toml_str(&same, "f.toml").unwrap();
        assert_eq!(
            cfg.sim.drive_protocol,
            Some(crate::drive::DriveProtocol::Cia402)
        );
        for other in ["proxgrip", "mit"] {
            let text = format!("{cia}[sim]\ndrive_protocol = \"{other}\"\n");
            match Config::from_toml_str(&text, "f.toml") {
                Err(e @ ConfigError::Invalid { .. }) => {
                    let ConfigError::Invalid { key, line, .. } = &e else {
                        unreachable!()
                    };
                    let at = cia.lines().count() + 2;
                    assert_eq!((key.as_str(), *line), ("sim.drive_protocol", at), "{e}");
                    assert!(e.to_string().contains("equal to drive.protocol"), "{e}");
                }
                other => panic!("{other:?}"),
            }
        }
        let e =
            Config::from_toml_str("[sim]\ndrive_protocol = \"cia402\"\n", "f.toml").unwrap_err();
        assert!(e.to_string().contains("sim.drive_protocol"), "{e}");
    }

    /// Failed before the cross-checks: each of these configs was accepted.
    #[test]
    fn safety_cross_checks_name_the_key_and_its_position() {
        let cases = [
            (
                "[control]\nforce_limit = 12.0\n[safety]\nf_d_max = 15.0\n",
                "safety.f_d_max",
                4,
            ),
            (
                "[can]\nsensor_timeout_ms = 25.0\ncommand_watchdog_ms = 20.0\n",
                "can.sensor_timeout_ms",
                2,
            ),
            (
                "[can]\nfeedback_timeout_ms = 20.0\ncommand_watchdog_ms = 20.0\n",
                "can.feedback_timeout_ms",
                2,
            ),
            (
                "[safety]\nmin_object_width = 0.0\n",
                "safety.min_object_width",
                2,
            ),
            (
                "[safety]\ndrive_enable_timeout_ms = -1.0\n",
                "safety.drive_enable_timeout_ms",
                2,
            ),
            (
                "[safety]\ndrive_enable_timeout_ms = 0.5\n",
                "safety.drive_enable_timeout_ms",
                2,
            ),
        ];
        for (text, key, line) in cases {
            match Config::from_toml_str(text, "f.toml") {
                Err(ConfigError::Invalid {
                    key: k, line: l, ..
                }) => {
                    assert_eq!((k.as_str(), l), (key, line), "{text}")
                }
                other => panic!("{text}: expected {key} rejected, got {other:?}"),
            }
        }
        let c = Config::from_toml_str(
            "[safety]\nstart_policy = \"disabled\"\nlatch_file = \"/var/lib/proxgrip/estop\"\n",
            "t",
        )
        .unwrap();
        assert_eq!(c.safety.start_policy, StartPolicy::Disabled);
        assert_eq!(c.latch_path(), PathBuf::from("/var/lib/proxgrip/estop"));
        assert_eq!(
            Config::default().latch_path(),
            PathBuf::from("/run/proxgrip/estop.latch")
        );
    }

    #[test]
    fn telemetry_sinks_are_checked() {
        for (text, key) in [
            (
                "[telemetry.live]\nlisten = \"localhost\"\n",
                "telemetry.live.listen",
            ),
            (
                "[telemetry.live]\nrate_hz = 0.0\n",
                "telemetry.live.rate_hz",
            ),
            (
                "[telemetry]\nmcap_rotate_mb = 512\nmcap_budget_mb = 600\n",
                "telemetry.mcap_budget_mb",
            ),
            ("[telemetry]\nmcap = \"\"\n", "telemetry.mcap"),
            (
                "[telemetry]\ncan_ring_capacity = 8\n",
                "telemetry.can_ring_capacity",
            ),
        ] {
            let e = Config::from_toml_str(text, "t").unwrap_err();
            assert!(e.to_string().contains(key), "{text}: {e}");
        }
        let ok = "[telemetry]\nmcap = \"/tmp/t.mcap\"\nmcap_rotate_mb = 64\n\
                  [telemetry.live]\nenabled = true\nlisten = \"[::1]:8765\"\n";
        let c = Config::from_toml_str(ok, "t").unwrap();
        assert!(c.telemetry.live.enabled && !Config::default().telemetry.live.enabled);
        assert_eq!(Config::default().telemetry.live.listen, "127.0.0.1:8765");
    }

    #[test]
    fn wrong_type_is_a_parse_error() {
        let e = Config::from_toml_str("[sim]\nsubsteps = \"ten\"\n", "t").unwrap_err();
        assert!(matches!(e, ConfigError::Parse { .. }), "{e}");
    }

    /// Issue 21, item 3: only positivity was checked, so parameter sets
    /// whose step grows at `control.period` were accepted. Swept across
    /// each bound: refused, naming the key, exactly where the step is
    /// unstable at twice the period (1 ms here), accepted below. The bounds
    /// are the closed forms of the two maps, independent of the code under
    /// test: RK4 on the real axis |λ|·h ≤ 2.7853 (the real root of
    /// x³ + 4x² + 12x + 24) and on the imaginary axis |λ|·h ≤ 2√2; the
    /// sampled impedance loop D_i·h < 2m and K_i·h < 2·D_i.
    #[test]
    fn unstable_steps_are_refused_across_the_bound() {
        const RK4_REAL: f64 = 2.785_293_563_405_282;
        let h2 = 2.0 * 0.001; // the period with its margin
        let check = |text: String, stable: bool, key: &str| {
            let r = Config::from_toml_str(&text, "t");
            match (stable, r) {
                (true, Ok(_)) => {}
                (false, Err(e)) => assert!(
                    key.split(" or ")
                        .any(|k| e.to_string().contains(&format!("`{k}`"))),
                    "{text}: {e}"
                ),
                (true, Err(e)) => panic!("{text}: stable but refused: {e}"),
                (false, Ok(_)) => panic!("{text}: unstable but accepted"),
            }
        };
        // Values within 0.1 % of a bound are left out (rounding decides there).
        let clear = |x: f64, bound: f64| (x / bound - 1.0).abs() > 1e-3;
        // Virtual dynamics A: eigenvalues 0 and −D_aA/M_aA.
        for i in 1..=60 {
            let d_aa = 50.0 * f64::from(i);
            if clear(d_aa * h2, RK4_REAL) {
                let text = format!("[control.deformation]\nd_aa = {d_aa}\n");
                check(text, d_aa * h2 <= RK4_REAL, "control.deformation.d_aa");
            }
        }
        // Virtual dynamics 1, overdamped (M ≤ 1): λ = (−D − √(D² − 4MK))/(2M).
        for i in 0..=80 {
            let m = 1e-4 * 10f64.powf(f64::from(i) / 20.0);
            let lambda = (10.0 + (100.0 - 100.0 * m).sqrt()) / (2.0 * m);
            if clear(lambda * h2, RK4_REAL) {
                let text = format!("[control.impact_reduction]\nm_a1 = {m}\n");
                check(
                    text,
                    lambda * h2 <= RK4_REAL,
                    "control.impact_reduction.m_a1",
                );
            }
        }
        // Virtual dynamics 2 undamped: λ = ±i√(K/M).
        for i in 0..=40 {
            let k = 1e5 * 10f64.powf(f64::from(i) / 20.0);
            let y = k.sqrt() * h2;
            if clear(y, 8f64.sqrt()) {
                let text = format!("[control.simultaneous_contact]\nd_a2 = 0.0\nk_a2 = {k}\n");
                check(text, y <= 8f64.sqrt(), "control.simultaneous_contact.k_a2");
            }
        }
        // The impedance law at the largest K_i = 2·f_d_max/min_object_width
        // (20 N), m = 0.5 kg, D_i = 2ζ√(m K_i): ζ = 1 meets D_i·h < 2m first,
        // ζ = 0.1 meets K_i·h < 2·D_i first.
        for zeta in [1.0, 0.1] {
            for i in 0..=40 {
                let w = 1e-4 * 10f64.powf(f64::from(i) / 20.0);
                let k = 40.0 / w;
                let d = 2.0 * zeta * (0.5 * k).sqrt();
                let (a, b) = (d * h2 / (2.0 * 0.5), k * h2 / (2.0 * d));
                if clear(a, 1.0) && clear(b, 1.0) {
                    let text = format!(
                        "[control.deformation]\nzeta = {zeta}\n[safety]\nmin_object_width = {w}\n"
                    );
                    // The key furthest from its default is named: with
                    // ζ = 0.1 that is ζ while W is near its default.
                    let key = if zeta == 1.0 {
                        "safety.min_object_width"
                    } else {
                        "safety.min_object_width or control.deformation.zeta"
                    };
                    check(text, a < 1.0 && b < 1.0, key);
                }
            }
        }
        // The hold law, m = 0.5 kg: hold_kd·h < 2m and hold_kp·h < 2·hold_kd
        // (hold_kd = 0 with hold_kp > 0 grows slowly; was accepted).
        for (kp, kd) in [(200.0, 0.0), (200.0, 20.0), (200.0, 490.0), (200.0, 510.0)]
            .into_iter()
            .chain((0..=30).map(|i| (200.0, 20.0 * f64::from(i))))
            .chain((0..=30).map(|i| (1000.0 * f64::from(i), 20.0)))
        {
            let (a, b) = (kd * h2 / (2.0 * 0.5), kp * h2 / (2.0 * kd.max(1e-300)));
            if (clear(a, 1.0) && clear(b, 1.0)) || kp == 0.0 {
                let text = format!("[safety]\nhold_kp = {kp}\nhold_kd = {kd}\n");
                let stable = a < 1.0 && (b < 1.0 || kp == 0.0);
                check(text, stable, "safety.hold_kd or safety.hold_kp");
            }
        }
    }

    /// The two unstable examples of issue 21 as typed errors: key and
    /// position, the eigenvalue and the period; a default made unstable
    /// by another key (the period) names the period.
    #[test]
    fn unstable_objects_are_typed_errors_with_eigenvalue_and_period() {
        for (text, key, line, lambda) in [
            (
                "[control.impact_reduction]\nm_a1 = 0.0005\n",
                "control.impact_reduction.m_a1",
                2,
                -19_997.499_687_3,
            ),
            (
                "[control.deformation]\nd_aa = 3000.0\n",
                "control.deformation.d_aa",
                2,
                -3000.0,
            ),
            (
                "[control]\nperiod = 0.01\n[rt]\nperiod_ns = 10000000\n",
                "control.period",
                2,
                -126.491_106_4,
            ),
        ] {
            match Config::from_toml_str(text, "u.toml") {
                Err(ConfigError::Unstable {
                    key: k,
                    line: l,
                    why,
                    ..
                }) => {
                    let detail = why.detail;
                    assert_eq!((k.as_str(), l), (key, line), "{text}");
                    let period = if key == "control.period" { 0.01 } else { 0.001 };
                    assert_eq!(detail.period, period);
                    assert!(
                        (detail.eigenvalue.re / lambda - 1.0).abs() < 1e-6,
                        "{text}: {detail:?}"
                    );
                    assert!(detail.growth > 1.0 && detail.max_period < period);
                }
                other => panic!("{text}: expected Unstable, got {other:?}"),
            }
        }
        // Overrides (Config::validate) are checked too.
        let mut c = Config::default();
        c.control.deformation.d_aa = 5000.0;
        assert!(matches!(c.validate(), Err(ConfigError::Unstable { .. })));
    }

    /// The force_limit error said "at most 65.534 N" (i16's range × 2 mN)
    /// while the check, like the codec, stops at ForceSetpoint's DBC range,
    /// raw ±32 500 = 65 N: text, check and codec agree now.
    #[test]
    fn force_limit_text_and_check_agree_with_the_codec() {
        use crate::can::spec::CMD_FORCE;
        let max = CMD_FORCE.max();
        let at = Config::from_toml_str(&format!("[control]\nforce_limit = {max}\n"), "t");
        assert!(at.is_ok(), "{at:?}");
        assert!(CMD_FORCE.to_raw(max).is_some() && CMD_FORCE.to_raw(-max).is_some());
        let above = max + 0.2;
        assert!(CMD_FORCE.to_raw(above).is_none());
        match Config::from_toml_str(&format!("[control]\nforce_limit = {above}\n"), "t") {
            Err(ConfigError::Invalid { key, allowed, .. }) => {
                assert_eq!(key, "control.force_limit");
                assert!(
                    allowed.starts_with(&format!("at most {max} N ")),
                    "{allowed}"
                );
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn the_control_period_is_the_one_source_of_the_loop_period() {
        let c = Config::from_toml_str("[control]\nperiod = 0.002\n", "p.toml").unwrap();
        assert_eq!(
            (c.rt.period_ns, c.rt_config().period_ns),
            (2_000_000, 2_000_000)
        );
        match Config::from_toml_str(
            "[control]\nperiod = 0.002\n[rt]\nperiod_ns = 1000000\n",
            "p.toml",
        ) {
            Err(ConfigError::Invalid { key, line, .. }) => {
                assert_eq!((key.as_str(), line), ("rt.period_ns", 4))
            }
            other => panic!("{other:?}"),
        }
        // Below the loop's least period: refused against the key written,
        // not the derived `rt.period_ns`.
        match Config::from_toml_str("[control]\nperiod = 2e-5\n", "p.toml") {
            Err(ConfigError::Invalid { key, line, .. }) => {
                assert_eq!((key.as_str(), line), ("control.period", 2))
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn validate_catches_overrides() {
        let mut c = Config::default();
        c.object.stiffness = 0.0;
        assert!(c.validate().is_err());
    }
}
