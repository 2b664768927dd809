//! Configuration: every physical and control parameter of the paper's Tables I
//! and II, the sensor and object models, and the daemon's runtime settings.
//!
//! Files are TOML. Unknown keys are an error; every value is range-checked
//! after parsing and a bad one is reported with its key, value, allowed range
//! and `file:line:column`. Defaults equal the paper's values, so an empty file
//! is the paper's simulation setup.

use crate::control::stability::{self, Instability, Short};
use crate::control::vdyn::VParams;
use serde::{Deserialize, Serialize};
use std::fmt;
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

/// Physical quantities of the gripper (Table I).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GripperConfig {
    /// m_j: mass of each finger [kg] (eq. 1).
    pub finger_mass: f64,
    /// x_init,j: initial (open) fingertip positions [m]; finger 1 is the right finger (+x).
    pub x_init: [f64; 2],
    /// Lower travel limit of each finger [m].
    pub travel_min: [f64; 2],
    /// Upper travel limit of each finger [m].
    pub travel_max: [f64; 2],
}

impl Default for GripperConfig {
    fn default() -> Self {
        Self {
            finger_mass: 0.5,
            x_init: [0.11, -0.11],
            travel_min: [-0.05, -0.13],
            travel_max: [0.13, 0.05],
        }
    }
}

/// Virtual dynamics 2: simultaneous contact (eqs. 2–3, Table II).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimultaneousContactConfig {
    /// M_a,2 [kg].
    pub m_a2: f64,
    /// D_a,2 [N·s/m].
    pub d_a2: f64,
    /// K_a,2 [N/m].
    pub k_a2: f64,
    /// K_s: gain of f_s = K_s tanh((ξ1−ξ2)/(ξ1+ξ2)) [N].
    pub k_s: f64,
}

impl Default for SimultaneousContactConfig {
    fn default() -> Self {
        Self {
            m_a2: 1.0,
            d_a2: 12.0,
            k_a2: 36.0,
            k_s: 3.0,
        }
    }
}

/// Virtual dynamics 1: impact reduction (eq. 4, Table II).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImpactReductionConfig {
    /// M_a,1 [kg].
    pub m_a1: f64,
    /// D_a,1 [N·s/m].
    pub d_a1: f64,
    /// K_a,1 [N/m].
    pub k_a1: f64,
    /// D_p1, D_p2: gains of f_pj = D_pj ξ̇_j/ξ_j [N·s]; + for the right finger, − for the left.
    pub d_p: [f64; 2],
}

impl Default for ImpactReductionConfig {
    fn default() -> Self {
        Self {
            m_a1: 1.0,
            d_a1: 10.0,
            k_a1: 25.0,
            d_p: [0.3, -0.3],
        }
    }
}

/// Layer A: stiffness adaptation for deformation suppression (eqs. 6, 10–12, Table II).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeformationConfig {
    /// M_a,A (eq. 10). The paper prints "kg"; with K_i in N/m and f_pd in N
    /// (eq. 6: N·s × 1/s), eq. 10 is dimensionally right with M_a,A in
    /// N·s²/(N/m) = m·s² (numerically the paper's 1).
    pub m_aa: f64,
    /// D_a,A (eq. 10). The paper prints "N·s/m"; eq. 10 needs
    /// N/(N/(m·s)) = m·s (numerically the paper's 10).
    pub d_aa: f64,
    /// F_d: desired grasping force at static equilibrium [N] (eq. 12).
    pub f_d: f64,
    /// ζ_i: damping ratio of the impedance law (eq. 11).
    pub zeta: f64,
    /// ε: contact threshold on l_1 + l_2 [m] (eq. 6).
    pub epsilon: f64,
    /// D_pd: gain of the virtual force f_pd [N·s] (eq. 6). 0 disables adaptation.
    pub d_pd: f64,
    /// Lowest K_i the adaptation may reach [N/m]; K_i never exceeds K_i,init.
    /// A bound holds K_i without losing what it cut off: the impulse beyond it
    /// is kept, so an opposite impulse later first pays it back.
    pub k_i_floor: f64,
    /// Once open, the contact gate of eq. 6 closes only when both O-ToF read
    /// l₁ + l₂ > ε + this [m]; an invalid (out-of-range) reading never closes it.
    pub gate_hysteresis: f64,
}

impl Default for DeformationConfig {
    fn default() -> Self {
        Self {
            m_aa: 1.0,
            d_aa: 10.0,
            f_d: 5.0,
            zeta: 1.0,
            epsilon: 0.005,
            d_pd: 900.0,
            k_i_floor: 1.0,
            gate_hysteresis: 0.005,
        }
    }
}

/// Controller settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Nominal control period [s] (1 kHz). Derivatives use sample times, not this.
    pub period: f64,
    /// |u_j| is clamped to this [N].
    pub force_limit: f64,
    /// ξ below this is treated as this value before taking ln ξ (keeps ξ̇/ξ finite).
    pub xi_floor: f64,
    /// Tolerance on the ε comparison of eq. 6 [m], absorbing O-ToF quantisation.
    pub epsilon_tolerance: f64,
    /// Sanity bound on |ξ̇/ξ| [1/s]; a physical grasp stays far below it
    /// (|c|·|l̇| ≈ 63·0.1 in the paper's runs). A change beyond it is spread
    /// over the following samples, never dropped (the sample gate rejects
    /// glitches before this).
    pub max_log_rate: f64,
    /// Longest sample interval integrated in one step [s]; a longer gap is
    /// integrated as this (the daemon faults on such gaps anyway).
    pub max_sample_gap: f64,
    /// Virtual dynamics 2.
    pub simultaneous_contact: SimultaneousContactConfig,
    /// Virtual dynamics 1.
    pub impact_reduction: ImpactReductionConfig,
    /// Layer A.
    pub deformation: DeformationConfig,
    /// Sample plausibility and stuck-sensor detection.
    pub plausibility: PlausibilityConfig,
}

/// Sample plausibility in front of the controller and stuck-sensor detection
/// (`src/control/plausibility.rs`, docs/robustness.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlausibilityConfig {
    /// Off: every finite sample reaches the controller as it is (comparison runs).
    pub enabled: bool,
    /// Allowed |Δ ln ξ| between accepted samples beyond what motion explains
    /// [1] (0.1 ≈ 10 %; 1 % sensor noise is 0.014 between two samples).
    pub xi_band: f64,
    /// Allowed |Δl| beyond what motion explains [m].
    pub l_band: f64,
    /// Margin on the sensor model's steepest d ln ξ/dl [1].
    pub slope_margin: f64,
    /// Speed of the object surface the encoders do not see [m/s].
    pub surface_speed: f64,
    /// Largest plausible finger speed |ẋ_j| [m/s].
    pub v_max: f64,
    /// Encoder positions beyond the travel limits by more than this are implausible [m].
    pub travel_margin: f64,
    /// An O-ToF reading above `sensor.tof_min` + this is informative [m].
    pub l_margin: f64,
    /// Cross-check mismatch that makes a sensor stuck [m].
    pub stuck_distance: f64,
    /// Time the filtered mismatch must stay above it [ms].
    pub stuck_time_ms: f64,
    /// Time constant of the mismatch filter [ms].
    pub filter_ms: f64,
    /// A ξ or l held (implausible) for longer than this during a grasp is a
    /// sensor fault [ms].
    pub max_hold_ms: f64,
}

impl Default for PlausibilityConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            xi_band: 0.1,
            l_band: 0.005,
            slope_margin: 2.0,
            surface_speed: 0.1,
            v_max: 2.0,
            travel_margin: 0.05,
            l_margin: 0.001,
            stuck_distance: 0.002,
            stuck_time_ms: 5.0,
            filter_ms: 5.0,
            max_hold_ms: 150.0,
        }
    }
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self {
            period: 0.001,
            force_limit: 50.0,
            xi_floor: 1e-6,
            epsilon_tolerance: 1e-6,
            max_log_rate: 1000.0,
            max_sample_gap: 0.02,
            simultaneous_contact: SimultaneousContactConfig::default(),
            impact_reduction: ImpactReductionConfig::default(),
            deformation: DeformationConfig::default(),
            plausibility: PlausibilityConfig::default(),
        }
    }
}

/// Which O-RLI output model the simulated sensor uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RliModel {
    /// ξ = a·exp(c·l) (eq. 14), the paper's simulation model.
    Exponential,
    /// ξ = G·α·ψ / (l + l_0)^n (eq. 7).
    Power,
}

/// Fingertip sensor models (eqs. 7, 14) and O-ToF range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    /// O-RLI model used by the plant.
    pub rli_model: RliModel,
    /// a of eq. 14 (> 0).
    pub rli_a: f64,
    /// c of eq. 14 (< 0) [1/m].
    pub rli_c: f64,
    /// Sinkage beyond which ξ stops rising (end of the modelling range) [m].
    pub rli_saturation_sinkage: f64,
    /// G_ξ·α·ψ of eq. 7.
    pub power_gain: f64,
    /// l_0 of eq. 7 [m] (must exceed the saturation sinkage).
    pub power_l0: f64,
    /// n of eq. 7.
    pub power_n: f64,
    /// O-ToF minimum detectable distance [m]; closer reads as this value with a flag.
    pub tof_min: f64,
    /// O-ToF maximum range [m]; farther is reported out of range.
    pub tof_max: f64,
    /// Standard deviation of multiplicative O-RLI noise (relative, 0 = none).
    pub rli_noise: f64,
    /// Standard deviation of additive O-ToF noise [m] (0 = none).
    pub tof_noise: f64,
    /// Seed of the noise generator (deterministic runs).
    pub noise_seed: u64,
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self {
            rli_model: RliModel::Exponential,
            rli_a: 1.4984,
            rli_c: -62.9326,
            rli_saturation_sinkage: 0.01,
            power_gain: 1.0e-4,
            power_l0: 0.012,
            power_n: 2.0,
            tof_min: 0.0,
            tof_max: 0.2,
            rli_noise: 0.0,
            tof_noise: 0.0,
            noise_seed: 1,
        }
    }
}

/// The grasped object: a massless elastic body (eq. 13, Table I).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObjectConfig {
    /// K: object stiffness [N/m].
    pub stiffness: f64,
    /// W: rest width [m].
    pub width: f64,
    /// x_m: centre of the object before contact [m].
    pub center: f64,
}

impl Default for ObjectConfig {
    fn default() -> Self {
        Self {
            stiffness: 100.0,
            width: 0.06,
            center: 0.03,
        }
    }
}

/// Simulation settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Simulated grasp duration [s].
    pub duration: f64,
    /// RK4 substeps of the plant per control period.
    pub substeps: u32,
    /// Faults `proxgrip-sim run` injects from the start (`[sim.faults]`).
    pub faults: crate::sim::node::SimFaults,
    /// Dynamic braking of a disabled or tripped simulated drive [N·s/m]:
    /// the passive viscous force of shorted motor windings (0 = free fingers).
    pub brake_damping: f64,
    /// Rated torque 0x6076 of the simulated CiA 402 drives [N·m]
    /// (`[drive] protocol = "cia402"`); the daemon reads it at start-up.
    pub drive_rated_torque_nm: f64,
    /// Inner-loop rate of the simulated MIT actuators [Hz] (`sim::mit`):
    /// their `K_p (p_des − θ) + K_d (v_des − ω) + t_ff` runs at this rate
    /// against the plant.
    pub mit_inner_rate_hz: f64,
    /// CAN timeout of the simulated MIT actuators [ms]: no command for that
    /// long → out of motor mode, zero torque; 0 = none (as in many firmwares).
    pub mit_can_timeout_ms: f64,
    /// One-way delay added to the simulated MIT actuators' CAN link [ms]
    /// (commands and replies; the sensor frames are not delayed).
    pub mit_bus_delay_ms: f64,
    /// Protocol of the simulated drives (`proxgrip-sim`). Optional: absent,
    /// it is `[drive] protocol`; given, it must equal it (the simulated
    /// drives are set up from this file's `[drive.*]` sections, which only
    /// the selected protocol may have, and a simulator speaking another
    /// protocol than the daemon could never be driven).
    pub drive_protocol: Option<crate::drive::DriveProtocol>,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            duration: 10.0,
            substeps: 2,
            faults: crate::sim::node::SimFaults::default(),
            brake_damping: 20.0,
            drive_rated_torque_nm: 0.1,
            mit_inner_rate_hz: 10_000.0,
            mit_can_timeout_ms: 0.0,
            mit_bus_delay_ms: 0.0,
            drive_protocol: None,
        }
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
    /// (docs/tuning.md, `tests/paper.rs`).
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

/// A rule a value must satisfy.
#[derive(Clone, Copy)]
enum Rule {
    Positive,
    NonNegative,
    Negative,
    /// Finite, any sign.
    Finite,
}

impl Rule {
    fn check(self, v: f64) -> bool {
        match self {
            Rule::Positive => v.is_finite() && v > 0.0,
            Rule::NonNegative => v.is_finite() && v >= 0.0,
            Rule::Negative => v.is_finite() && v < 0.0,
            Rule::Finite => v.is_finite(),
        }
    }
    fn text(self) -> &'static str {
        match self {
            Rule::Positive => "a finite number > 0",
            Rule::NonNegative => "a finite number >= 0",
            Rule::Negative => "a finite number < 0",
            Rule::Finite => "a finite number",
        }
    }
}

/// A validation failure before a source position is attached.
struct Violation {
    key: String,
    value: String,
    allowed: &'static str,
    /// An unstable object instead of a range: its description and why.
    unstable: Option<(String, Instability)>,
}

impl Violation {
    fn into_error(self, origin: String, line: usize, column: usize) -> ConfigError {
        match self.unstable {
            None => ConfigError::Invalid {
                origin,
                line,
                column,
                key: self.key,
                value: self.value,
                allowed: self.allowed,
            },
            Some((object, detail)) => ConfigError::Unstable {
                origin,
                line,
                column,
                key: self.key,
                value: self.value,
                why: Box::new(UnstableObject { object, detail }),
            },
        }
    }
}

/// How a parameter moves an object towards instability, for naming the
/// key of an unstable object.
#[derive(Clone, Copy)]
enum Worse {
    /// A larger value (D, K, F_d).
    Larger,
    /// A smaller value (M, W).
    Smaller,
    /// Either way (ζ: the sampled impedance loop needs K_i·h < 2·D_i and D_i·h < 2m).
    Either,
}

/// One parameter of an object: key, value, default, direction.
type Param = (&'static str, f64, f64, Worse);

/// The key to name for an unstable object: the parameter furthest from its
/// default (the paper's value) in the direction that destabilises, or
/// `control.period` if every one is at or on the safe side of its default.
fn culprit(params: &[Param], period: f64) -> (&'static str, f64) {
    let mut best = ("control.period", period, 1.0 + 1e-9);
    for &(key, v, default, worse) in params.iter().filter(|q| !q.0.is_empty()) {
        let ratio = match worse {
            Worse::Larger => v / default,
            Worse::Smaller => default / v,
            Worse::Either => (v / default).max(default / v),
        };
        if ratio > best.2 {
            best = (key, v, ratio);
        }
    }
    (best.0, best.1)
}

struct Checker {
    errors: Vec<Violation>,
}

impl Checker {
    fn num(&mut self, key: &str, v: f64, rule: Rule) {
        if !rule.check(v) {
            self.fail(key, v, rule.text());
        }
    }
    fn pair(&mut self, key: &str, v: [f64; 2], rule: Rule) {
        for (i, x) in v.iter().enumerate() {
            if !rule.check(*x) {
                self.fail(&format!("{key}[{i}]"), *x, rule.text());
            }
        }
    }
    fn fail(&mut self, key: &str, v: impl fmt::Display, allowed: &'static str) {
        self.errors.push(Violation {
            key: key.to_string(),
            value: v.to_string(),
            allowed,
            unstable: None,
        });
    }
    /// A virtual object (RK4 step) unstable at `period`: names the key
    /// [`culprit`] picks and every parameter. Objects with a parameter
    /// already refused by its range are skipped.
    fn rk4(&mut self, name: &str, params: [Param; 3], period: f64) {
        let [m, d, k] = params;
        if !(Rule::Positive.check(m.1)
            && Rule::NonNegative.check(d.1)
            && Rule::NonNegative.check(k.1))
        {
            return;
        }
        let p = VParams {
            m: m.1,
            d: d.1,
            k: k.1,
        };
        if let Err(why) = stability::rk4(&p, period) {
            let listed: Vec<String> = params
                .iter()
                .filter(|q| !q.0.is_empty())
                .map(|q| format!("{} = {}", q.0.rsplit('.').next().unwrap_or(q.0), q.1))
                .collect();
            let object = format!("{name} ({}) under its RK4 step", listed.join(", "));
            self.unstable(culprit(&params, period), object, why);
        }
    }
    fn unstable(&mut self, (key, value): (&str, f64), object: String, why: Instability) {
        self.errors.push(Violation {
            key: key.to_string(),
            value: value.to_string(),
            allowed: "",
            unstable: Some((object, why)),
        });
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
        let cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            origin: origin.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        match cfg.violations().into_iter().next() {
            None => Ok(cfg),
            Some(v) => {
                let (line, column) = locate(text, &v.key).unwrap_or((0, 0));
                Err(v.into_error(origin.to_string(), line, column))
            }
        }
    }

    /// Validates a configuration built in code or changed by overrides.
    pub fn validate(&self) -> Result<(), ConfigError> {
        match self.violations().into_iter().next() {
            None => Ok(()),
            Some(v) => Err(v.into_error(OVERRIDE.into(), 0, 0)),
        }
    }

    fn violations(&self) -> Vec<Violation> {
        use Rule::*;
        let mut c = Checker { errors: Vec::new() };
        let g = &self.gripper;
        c.num("gripper.finger_mass", g.finger_mass, Positive);
        c.pair("gripper.x_init", g.x_init, Finite);
        c.pair("gripper.travel_min", g.travel_min, Finite);
        c.pair("gripper.travel_max", g.travel_max, Finite);
        if g.x_init[0] <= g.x_init[1] {
            c.fail(
                "gripper.x_init",
                format!("{:?}", g.x_init),
                "[x1, x2] with x1 > x2 (finger 1 is the right finger)",
            );
        }
        for j in 0..2 {
            if g.travel_min[j].partial_cmp(&g.travel_max[j]) != Some(std::cmp::Ordering::Less) {
                c.fail(
                    &format!("gripper.travel_max[{j}]"),
                    g.travel_max[j],
                    "greater than gripper.travel_min",
                );
            }
            if !(g.travel_min[j] <= g.x_init[j] && g.x_init[j] <= g.travel_max[j]) {
                c.fail(
                    &format!("gripper.x_init[{j}]"),
                    g.x_init[j],
                    "within [travel_min, travel_max] of that finger",
                );
            }
        }
        let k = &self.control;
        c.num("control.period", k.period, Positive);
        if k.period.is_finite() && !(1e-5..=0.1).contains(&k.period) {
            c.fail("control.period", k.period, "between 1e-5 and 0.1 s");
        }
        c.num("control.force_limit", k.force_limit, Positive);
        if k.force_limit.is_finite() && k.force_limit > crate::can::spec::CMD_FORCE.max() {
            c.fail(
                "control.force_limit",
                k.force_limit,
                // CMD_FORCE.max(): raw ±32 500 × 2 mN (the test checks they agree).
                "at most 65 N (the range of MotorCommand.ForceSetpoint: raw ±32500 × 2 mN)",
            );
        }
        c.num("control.xi_floor", k.xi_floor, Positive);
        c.num(
            "control.epsilon_tolerance",
            k.epsilon_tolerance,
            NonNegative,
        );
        c.num("control.max_log_rate", k.max_log_rate, Positive);
        c.num("control.max_sample_gap", k.max_sample_gap, Positive);
        if k.max_sample_gap.is_finite() && k.period.is_finite() && k.max_sample_gap < k.period {
            c.fail(
                "control.max_sample_gap",
                k.max_sample_gap,
                "at least control.period",
            );
        }
        let s = &k.simultaneous_contact;
        c.num("control.simultaneous_contact.m_a2", s.m_a2, Positive);
        c.num("control.simultaneous_contact.d_a2", s.d_a2, NonNegative);
        c.num("control.simultaneous_contact.k_a2", s.k_a2, NonNegative);
        c.num("control.simultaneous_contact.k_s", s.k_s, NonNegative);
        let i = &k.impact_reduction;
        c.num("control.impact_reduction.m_a1", i.m_a1, Positive);
        c.num("control.impact_reduction.d_a1", i.d_a1, NonNegative);
        c.num("control.impact_reduction.k_a1", i.k_a1, NonNegative);
        c.pair("control.impact_reduction.d_p", i.d_p, Finite);
        if i.d_p[0] < 0.0 || i.d_p[1] > 0.0 {
            c.fail(
                "control.impact_reduction.d_p",
                format!("{:?}", i.d_p),
                "[D_p1 >= 0, D_p2 <= 0] (each brakes its own finger's approach)",
            );
        }
        let d = &k.deformation;
        c.num("control.deformation.m_aa", d.m_aa, Positive);
        c.num("control.deformation.d_aa", d.d_aa, Positive);
        c.num("control.deformation.f_d", d.f_d, Positive);
        c.num("control.deformation.zeta", d.zeta, Positive);
        c.num("control.deformation.epsilon", d.epsilon, NonNegative);
        c.num("control.deformation.d_pd", d.d_pd, NonNegative);
        c.num("control.deformation.k_i_floor", d.k_i_floor, Positive);
        c.num(
            "control.deformation.gate_hysteresis",
            d.gate_hysteresis,
            NonNegative,
        );
        let q = &k.plausibility;
        for (key, v) in [
            ("xi_band", q.xi_band),
            ("l_band", q.l_band),
            ("surface_speed", q.surface_speed),
            ("travel_margin", q.travel_margin),
            ("l_margin", q.l_margin),
            ("stuck_time_ms", q.stuck_time_ms),
        ] {
            c.num(&format!("control.plausibility.{key}"), v, NonNegative);
        }
        for (key, v) in [
            ("slope_margin", q.slope_margin),
            ("v_max", q.v_max),
            ("stuck_distance", q.stuck_distance),
            ("filter_ms", q.filter_ms),
            ("max_hold_ms", q.max_hold_ms),
        ] {
            c.num(&format!("control.plausibility.{key}"), v, Positive);
        }
        let n = &self.sensor;
        c.num("sensor.rli_a", n.rli_a, Positive);
        c.num("sensor.rli_c", n.rli_c, Negative);
        c.num(
            "sensor.rli_saturation_sinkage",
            n.rli_saturation_sinkage,
            NonNegative,
        );
        c.num("sensor.power_gain", n.power_gain, Positive);
        c.num("sensor.power_l0", n.power_l0, Positive);
        c.num("sensor.power_n", n.power_n, Positive);
        if n.rli_model == RliModel::Power && n.power_l0 <= n.rli_saturation_sinkage {
            c.fail(
                "sensor.power_l0",
                n.power_l0,
                "greater than sensor.rli_saturation_sinkage for the power model",
            );
        }
        c.num("sensor.tof_min", n.tof_min, NonNegative);
        c.num("sensor.tof_max", n.tof_max, Positive);
        if n.tof_min.is_finite() && n.tof_max.is_finite() && n.tof_max <= n.tof_min {
            c.fail("sensor.tof_max", n.tof_max, "greater than sensor.tof_min");
        }
        c.num("sensor.rli_noise", n.rli_noise, NonNegative);
        c.num("sensor.tof_noise", n.tof_noise, NonNegative);
        let o = &self.object;
        c.num("object.stiffness", o.stiffness, Positive);
        c.num("object.width", o.width, Positive);
        c.num("object.center", o.center, Finite);
        let m = &self.sim;
        c.num("sim.duration", m.duration, Positive);
        c.num("sim.brake_damping", m.brake_damping, NonNegative);
        c.num(
            "sim.drive_rated_torque_nm",
            m.drive_rated_torque_nm,
            Positive,
        );
        if !(1e3..=1e6).contains(&m.mit_inner_rate_hz) {
            c.fail(
                "sim.mit_inner_rate_hz",
                m.mit_inner_rate_hz,
                "from 1000 to 1000000",
            );
        }
        if !(0.0..=10_000.0).contains(&m.mit_can_timeout_ms) {
            c.fail(
                "sim.mit_can_timeout_ms",
                m.mit_can_timeout_ms,
                "from 0 to 10000",
            );
        }
        if !(0.0..=100.0).contains(&m.mit_bus_delay_ms) {
            c.fail("sim.mit_bus_delay_ms", m.mit_bus_delay_ms, "from 0 to 100");
        }
        if !(1..=1000).contains(&m.substeps) {
            c.fail("sim.substeps", m.substeps, "an integer from 1 to 1000");
        }
        if let Some(p) = m.drive_protocol.filter(|p| *p != self.drive.protocol) {
            c.fail(
                "sim.drive_protocol",
                p.name(),
                "absent or equal to drive.protocol (the simulated drives use this file's [drive] sections)",
            );
        }
        let f = &self.safety;
        c.num("safety.e2e_window_ms", f.e2e_window_ms, Positive);
        if !(1..=crate::daemon::fault::E2E_THRESHOLD_MAX).contains(&f.e2e_error_threshold) {
            c.fail(
                "safety.e2e_error_threshold",
                f.e2e_error_threshold,
                "an integer in 1..=64",
            );
        }
        c.num("safety.settle_velocity", f.settle_velocity, Positive);
        c.num("safety.settle_time_ms", f.settle_time_ms, NonNegative);
        c.num("safety.settle_k_i_rate", f.settle_k_i_rate, Positive);
        c.num("safety.f_d_max", f.f_d_max, Positive);
        c.num(
            "safety.approach_timeout_ms",
            f.approach_timeout_ms,
            NonNegative,
        );
        c.num("safety.d_pd_max", f.d_pd_max, NonNegative);
        c.num("safety.hold_kp", f.hold_kp, NonNegative);
        c.num("safety.hold_kd", f.hold_kd, NonNegative);
        c.num("safety.hold_force_limit", f.hold_force_limit, Positive);
        c.num("safety.open_tolerance", f.open_tolerance, Positive);
        if f.hold_force_limit.is_finite() && f.hold_force_limit > k.force_limit {
            c.fail(
                "safety.hold_force_limit",
                f.hold_force_limit,
                "at most control.force_limit",
            );
        }
        if d.f_d.is_finite() && f.f_d_max.is_finite() && d.f_d > f.f_d_max {
            c.fail("control.deformation.f_d", d.f_d, "at most safety.f_d_max");
        }
        if f.f_d_max.is_finite() && k.force_limit.is_finite() && f.f_d_max > k.force_limit {
            c.fail(
                "safety.f_d_max",
                f.f_d_max,
                "at most control.force_limit (a grasp force the drives may not give)",
            );
        }
        c.num(
            "safety.drive_enable_timeout_ms",
            f.drive_enable_timeout_ms,
            Positive,
        );
        // Also the post-clear grace in which the drives' own latched faults
        // are not looked at again (the feedback age always is). It must
        // reach can.command_watchdog_ms (<= 1000) with room for a slow
        // drive's enable: 5 s.
        if f.drive_enable_timeout_ms.is_finite() && f.drive_enable_timeout_ms > 5000.0 {
            c.fail(
                "safety.drive_enable_timeout_ms",
                f.drive_enable_timeout_ms,
                "at most 5000 ms (also the grace after a clear in which the drives' own \
                 latched faults are not looked at again)",
            );
        }
        if f.drive_enable_timeout_ms.is_finite()
            && self.can.command_watchdog_ms.is_finite()
            && f.drive_enable_timeout_ms < self.can.command_watchdog_ms
        {
            c.fail(
                "safety.drive_enable_timeout_ms",
                f.drive_enable_timeout_ms,
                "at least can.command_watchdog_ms (a drive needs some periods to report Enabled)",
            );
        }
        c.num("safety.min_object_width", f.min_object_width, Positive);
        let cw = self.can.command_watchdog_ms;
        for (key, v) in [
            ("can.sensor_timeout_ms", self.can.sensor_timeout_ms),
            ("can.feedback_timeout_ms", self.can.feedback_timeout_ms),
        ] {
            if v.is_finite() && cw.is_finite() && v >= cw {
                c.fail(
                    key,
                    v,
                    "below can.command_watchdog_ms (the daemon must see a lost stream before the drives' watchdog acts)",
                );
            }
        }
        if matches!(&f.latch_file, Some(p) if p.as_os_str().is_empty()) {
            c.fail("safety.latch_file", "\"\"", "a file path");
        }
        if d.d_pd.is_finite() && f.d_pd_max.is_finite() && d.d_pd > f.d_pd_max {
            c.fail(
                "control.deformation.d_pd",
                d.d_pd,
                "at most safety.d_pd_max",
            );
        }
        if Rule::Positive.check(k.period) {
            self.stability(&mut c);
        }
        let a = &self.api;
        if a.socket.as_os_str().is_empty() {
            c.fail("api.socket", "\"\"", "a socket path");
        }
        if a.socket_mode > 0o777 {
            c.fail(
                "api.socket_mode",
                format!("{:o}", a.socket_mode),
                "a file mode <= 0o777",
            );
        }
        if !(64..=1 << 20).contains(&a.max_request_bytes) {
            c.fail(
                "api.max_request_bytes",
                a.max_request_bytes,
                "64 to 1048576",
            );
        }
        if !(1..=1024).contains(&a.max_clients) {
            c.fail("api.max_clients", a.max_clients, "1 to 1024");
        }
        if !(1..=1024).contains(&a.max_clients_per_uid) {
            c.fail(
                "api.max_clients_per_uid",
                a.max_clients_per_uid,
                "1 to 1024",
            );
        }
        if !(10..=60_000).contains(&a.request_timeout_ms) {
            c.fail(
                "api.request_timeout_ms",
                a.request_timeout_ms,
                "10 to 60000 ms",
            );
        }
        if !(100..=86_400_000).contains(&a.idle_timeout_ms)
            || a.idle_timeout_ms < a.request_timeout_ms
        {
            c.fail(
                "api.idle_timeout_ms",
                a.idle_timeout_ms,
                "100 to 86400000 ms and at least api.request_timeout_ms",
            );
        }
        if let Some(e) = &a.estop_socket {
            if e.as_os_str().is_empty() || *e == a.socket {
                c.fail(
                    "api.estop_socket",
                    format!("{:?}", e.display().to_string()),
                    "a socket path other than api.socket",
                );
            }
        }
        if a.socket_group.as_deref() == Some("") {
            c.fail("api.socket_group", "\"\"", "a group name or numeric gid");
        }
        if a.allowed_users.iter().any(String::is_empty) {
            c.fail(
                "api.allowed_users",
                format!("{:?}", a.allowed_users),
                "user names or numeric uids (no empty names)",
            );
        }
        if let Some(g) = &a.allowed_groups {
            if g.iter().any(String::is_empty) {
                c.fail(
                    "api.allowed_groups",
                    format!("{g:?}"),
                    "group names or numeric gids (no empty names)",
                );
            }
        }
        if !(16..=1 << 22).contains(&self.telemetry.ring_capacity) {
            c.fail(
                "telemetry.ring_capacity",
                self.telemetry.ring_capacity,
                "16 to 4194304",
            );
        }
        let t = &self.telemetry;
        if !(64..=1 << 22).contains(&t.can_ring_capacity) {
            c.fail(
                "telemetry.can_ring_capacity",
                t.can_ring_capacity,
                "64 to 4194304",
            );
        }
        if t.mcap.as_ref().is_some_and(|p| p.as_os_str().is_empty()) {
            c.fail("telemetry.mcap", "\"\"", "a file path");
        }
        if t.mcap_rotate_mb > 1 << 20 {
            c.fail(
                "telemetry.mcap_rotate_mb",
                t.mcap_rotate_mb,
                "0 (never) to 1048576",
            );
        }
        if t.mcap_budget_mb == 0 || t.mcap_budget_mb < t.mcap_rotate_mb * 2 {
            c.fail(
                "telemetry.mcap_budget_mb",
                t.mcap_budget_mb,
                "at least 1 and at least twice mcap_rotate_mb",
            );
        }
        if !(t.scene_hz.is_finite() && t.scene_hz > 0.0 && t.scene_hz <= 1000.0) {
            c.fail("telemetry.scene_hz", t.scene_hz, "> 0 and <= 1000");
        }
        let l = &t.live;
        if l.listen.parse::<std::net::SocketAddr>().is_err() {
            c.fail(
                "telemetry.live.listen",
                format!("{:?}", l.listen),
                "IP:PORT, e.g. 127.0.0.1:8765",
            );
        }
        if !(l.rate_hz.is_finite() && l.rate_hz > 0.0 && l.rate_hz <= 1000.0) {
            c.fail("telemetry.live.rate_hz", l.rate_hz, "> 0 and <= 1000");
        }
        if !(1..=64).contains(&l.max_clients) {
            c.fail("telemetry.live.max_clients", l.max_clients, "1 to 64");
        }
        if !(128..=1 << 20).contains(&l.client_buffer_kb) {
            c.fail(
                "telemetry.live.client_buffer_kb",
                l.client_buffer_kb,
                "128 to 1048576",
            );
        }
        if let Err(e) = self.rt.validate() {
            c.errors.push(Violation {
                key: e.key.to_string(),
                value: e.value,
                allowed: e.allowed,
                unstable: None,
            });
        }
        if k.period.is_finite() && self.rt.period_ns != (k.period * 1e9).round() as u64 {
            c.fail(
                "rt.period_ns",
                self.rt.period_ns,
                "equal to control.period (the loop runs at the controller's period)",
            );
        }
        if let Err(e) = self.cycle.validate(k.period, self.can.base_id) {
            c.errors.push(Violation {
                key: format!("cycle.{}", e.key),
                value: e.value,
                allowed: e.allowed,
                unstable: None,
            });
        }
        let drive_ctx = crate::drive::DriveContext {
            period_s: k.period,
            force_limit: k.force_limit,
            cycle_sync: self.cycle.mode == crate::daemon::cycle::CycleMode::Sync,
            sync_cob_id: self.cycle.sync_cob_id,
            base_id: self.can.base_id,
            id_span: crate::can::spec::ID_SPAN,
            hold_open: self.safety.safe_state == SafeState::HoldOpen,
            travel_min: self.gripper.travel_min,
            travel_max: self.gripper.travel_max,
            k_i_max: k_i_max(self),
            d_i_max: 2.0 * k.deformation.zeta * (self.gripper.finger_mass * k_i_max(self)).sqrt(),
            k_i_floor: k.deformation.k_i_floor,
        };
        if let Err(e) = self.drive.validate(&drive_ctx) {
            c.errors.push(Violation {
                key: format!("drive.{}", e.key),
                value: e.value,
                allowed: e.allowed,
                unstable: None,
            });
        }
        if let Err(e) = self.can.validate() {
            c.errors.push(Violation {
                key: format!("can.{}", e.key),
                value: e.value,
                allowed: e.allowed,
                unstable: None,
            });
        }
        c.errors
    }
}

impl Config {
    /// Refuses every controller object whose step grows at
    /// `control.period` (with [`stability::PERIOD_MARGIN`]): virtual
    /// dynamics 2, 1 and A (RK4) and the impedance law (sampled, force held)
    /// at the largest K_i a grasp can start with ([`k_i_max`]: K_i only
    /// falls from K_i,init, eq. 10 and the bounds). D_pd scales the force on
    /// virtual object A, not its M, D or K, so it is in no eigenvalue.
    fn stability(&self, c: &mut Checker) {
        use Worse::*;
        let h = self.control.period;
        let k = &self.control;
        let dc = ControlConfig::default();
        let (s, i, d) = (&k.simultaneous_contact, &k.impact_reduction, &k.deformation);
        let (s0, i0, d0) = (
            &dc.simultaneous_contact,
            &dc.impact_reduction,
            &dc.deformation,
        );
        c.rk4(
            "virtual dynamics 2",
            [
                (
                    "control.simultaneous_contact.m_a2",
                    s.m_a2,
                    s0.m_a2,
                    Smaller,
                ),
                ("control.simultaneous_contact.d_a2", s.d_a2, s0.d_a2, Larger),
                ("control.simultaneous_contact.k_a2", s.k_a2, s0.k_a2, Larger),
            ],
            h,
        );
        c.rk4(
            "virtual dynamics 1",
            [
                ("control.impact_reduction.m_a1", i.m_a1, i0.m_a1, Smaller),
                ("control.impact_reduction.d_a1", i.d_a1, i0.d_a1, Larger),
                ("control.impact_reduction.k_a1", i.k_a1, i0.k_a1, Larger),
            ],
            h,
        );
        c.rk4(
            "virtual dynamics A",
            [
                ("control.deformation.m_aa", d.m_aa, d0.m_aa, Smaller),
                ("control.deformation.d_aa", d.d_aa, d0.d_aa, Larger),
                // K = 0: no key.
                ("", 0.0, 0.0, Larger),
            ],
            h,
        );
        let (g, f, g0, f0) = (
            &self.gripper,
            &self.safety,
            GripperConfig::default(),
            SafetyConfig::default(),
        );
        let inputs_ok = [
            g.finger_mass,
            d.zeta,
            f.f_d_max,
            f.min_object_width,
            d.k_i_floor,
        ]
        .iter()
        .all(|&v| Rule::Positive.check(v));
        if !inputs_ok {
            return;
        }
        let k_i = k_i_max(self);
        if let Err(why) = stability::impedance(g.finger_mass, d.zeta, k_i, h) {
            let floor_decides = d.k_i_floor > 2.0 * f.f_d_max / f.min_object_width;
            let mut params = vec![
                ("safety.f_d_max", f.f_d_max, f0.f_d_max, Larger),
                (
                    "safety.min_object_width",
                    f.min_object_width,
                    f0.min_object_width,
                    Smaller,
                ),
                (
                    "gripper.finger_mass",
                    g.finger_mass,
                    g0.finger_mass,
                    Smaller,
                ),
                ("control.deformation.zeta", d.zeta, d0.zeta, Either),
            ];
            let source = if floor_decides {
                params.push((
                    "control.deformation.k_i_floor",
                    d.k_i_floor,
                    d0.k_i_floor,
                    Larger,
                ));
                "control.deformation.k_i_floor".to_string()
            } else {
                format!(
                    "2·safety.f_d_max/safety.min_object_width = 2·{}/{}",
                    f.f_d_max, f.min_object_width
                )
            };
            let object = format!(
                "the impedance law (eq. 5) at the largest K_i = {} N/m ({source}), D_i = 2ζ√(m K_i) = {} N·s/m, \
                 gripper.finger_mass = {} kg, zeta = {}, with the force held between samples \
                 (stable iff D_i·h < 2m and K_i·h < 2·D_i)",
                Short(k_i),
                Short(2.0 * d.zeta * (g.finger_mass * k_i).sqrt()),
                g.finger_mass,
                d.zeta,
            );
            c.unstable(culprit(&params, h), object, why);
        }
        // The hold law (idle, releasing) is the same sampled PD loop on the
        // finger mass: hold_kd = 0 with hold_kp > 0 grows slowly into a
        // limit cycle at hold_force_limit; a large hold_kd overshoots.
        if [f.hold_kp, f.hold_kd]
            .iter()
            .all(|&v| Rule::NonNegative.check(v))
        {
            if let Err(why) = stability::sampled_pd(g.finger_mass, f.hold_kd, f.hold_kp, h) {
                let params = [
                    ("safety.hold_kd", f.hold_kd, f0.hold_kd, Either),
                    ("safety.hold_kp", f.hold_kp, f0.hold_kp, Larger),
                    (
                        "gripper.finger_mass",
                        g.finger_mass,
                        g0.finger_mass,
                        Smaller,
                    ),
                ];
                let object = format!(
                    "the hold law (hold_kp = {}, hold_kd = {}, gripper.finger_mass = {} kg) with the \
                     force held between samples (stable iff hold_kd·h < 2m and hold_kp·h < 2·hold_kd)",
                    f.hold_kp, f.hold_kd, g.finger_mass
                );
                c.unstable(culprit(&params, h), object, why);
            }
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

/// The largest K_i a grasp can start with (eq. 12 at `safety.f_d_max` and
/// `safety.min_object_width`, never below `k_i_floor`) [N/m].
fn k_i_max(c: &Config) -> f64 {
    crate::control::mvdc::k_i_start(
        c.safety.f_d_max,
        c.safety.min_object_width,
        c.control.deformation.k_i_floor,
    )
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
    fn validate_catches_overrides() {
        let mut c = Config::default();
        c.object.stiffness = 0.0;
        assert!(c.validate().is_err());
    }
}
