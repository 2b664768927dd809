//! CAN protocol: DBC-defined frames (`docs/can/proxgrip.dbc`), a strict
//! sans-IO codec, and transports behind one non-blocking trait.
//!
//! - [`spec`]: the DBC as Rust tables; [`codec`]: typed messages ⇄ [`Frame`];
//!   [`e2e`]: CRC-8 and rolling-counter supervision.
//! - [`CanConfig`]: the `[can]` configuration section.
//!
//! The codec never sees a socket or a clock: timestamps arrive inside frames.
//! See `docs/can-protocol.md` for the protocol itself.

pub mod codec;
mod config;
pub mod e2e;
mod frame;
pub mod spec;

pub use codec::{Codec, DecodeError, DecodeStats, Decoded, EncodeError, Message};
pub use config::{CanConfig, CanConfigError};
pub use e2e::{E2eChecker, E2eMonitor};
pub use frame::Frame;
pub use spec::{Finger, MessageKind};
