//! The daemon: sans-IO core (state machine, controller, safety supervisor),
//! fault codes, and the parts that run it.

pub mod api;
pub mod core;
pub mod cycle;
pub mod fault;
pub mod host;
/// The former name of [`host`], kept so existing paths still resolve.
pub use host as runtime;

pub use self::core::{
    Command, CommandError, Core, Counters, GraspReport, Record, Snapshot, TxFrames,
};
pub use fault::{Fault, FaultCode};
