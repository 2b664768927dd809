//! proxgrip — real-time driver for a two-finger gripper with hybrid optical
//! proximity sensors (O-RLI reflected-light intensity ξ and O-ToF distance l
//! per fingertip), running the MVDC controller with stiffness adaptation for
//! deformation suppression (Tokiwa et al., `shared/paper`).
//!
//! Architecture (see `docs/architecture.md`):
//! - [`control`]: the MVDC math, sans-IO and allocation-free.
//! - [`plant`]: finger dynamics, elastic object, sensor models (the simulated gripper).
//! - [`sim`]: the offline simulator in deterministic virtual time.
//! - [`config`]: TOML configuration with strict validation.
//! - [`can`]: frame codec (from `docs/can/proxgrip.dbc`) and transports.
//! - [`rt`]: SCHED_FIFO loop, deadlines, latency statistics.
//! - [`drive`]: drive backends (CiA 402, MIT mode) as sans-IO state machines.
//! - [`daemon`]: the sans-IO daemon core, safety supervisor and control API.
//! - [`telemetry`]: MCAP recordings and the Foxglove WebSocket live view.
#![warn(missing_docs)]
// Loops over the finger index j mirror the paper's subscripts.
#![allow(clippy::needless_range_loop)]

pub mod can;
pub mod config;
pub mod control;
pub mod daemon;
pub mod drive;
pub mod plant;
pub mod rt;
pub mod sim;
pub mod telemetry;
