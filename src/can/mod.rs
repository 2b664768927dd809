//! CAN protocol: DBC-defined frames (`docs/can/proxgrip.dbc`), a strict
//! sans-IO codec, and transports behind one non-blocking trait.
//!
//! - [`spec`]: the DBC as Rust tables; [`codec`]: typed messages ⇄ [`Frame`];
//!   [`e2e`]: CRC-8 and rolling-counter supervision.
//! - [`transport`]: the non-blocking [`CanTransport`] trait; [`membus`]: the
//!   in-memory bus with fault injection (tests, simulator); [`socket`]: SocketCAN
//!   (the real-time path).
//! - [`candump`]: can-utils log files and `proxgripctl decode`.
//! - [`CanConfig`]: the `[can]` configuration section.
//!
//! The codec never sees a socket or a clock: timestamps arrive inside frames.
//! See `docs/can-protocol.md` for the protocol itself.

pub mod candump;
pub mod codec;
mod config;
pub mod e2e;
mod frame;
pub mod membus;
pub mod ringbus;
pub mod socket;
pub mod spec;
pub mod transport;

pub use codec::{Codec, DecodeError, DecodeStats, Decoded, EncodeError, Message};
pub use config::{CanConfig, CanConfigError};
pub use e2e::{E2eChecker, E2eMonitor};
pub use frame::Frame;
pub use membus::{FaultConfig, MemBus, MemEndpoint};
pub use socket::SocketCanTransport;
pub use spec::{Finger, MessageKind};
pub use transport::{
    BusState, CanTransport, ErrorFrame, Rx, TransportError, TransportStats,
    MAX_ERROR_FRAMES_PER_CALL,
};
