//! The control API: a Unix socket speaking one JSON object per line each way
//! (`docs/api.md`), served by non-RT threads.
//!
//! The server never touches the control loop: it talks to a [`Backend`]. The
//! runtime's backend hands commands to the RT thread through lock-free rings
//! and reads the snapshot it publishes; tests use the in-loop simulator.
//!
//! - [`protocol`]: [`Request`], [`Reply`], [`ErrorKind`] and line framing.
//! - [`view`]: [`StatusView`], the `status` result built from a [`Snapshot`].
//! - [`server`]: [`ApiServer`] (bind, serve, shutdown): the main socket and
//!   the e-stop socket, deadlines, per-uid bound, rate-limited logging.
//! - [`peer`]: the SO_PEERCRED check ([`peer::PeerPolicy`]).
//! - [`client`]: [`ApiClient`] (one request, one reply, with timeouts), used by
//!   `proxgripctl`, the tests and the HIL suite.
//!
//! An `estop` request is handed to [`Backend::estop`] before anything else
//! is done for it; on the e-stop socket that call runs on the socket's only
//! thread, so an implementation must return at once (post, do not wait).
//!
//! [`Snapshot`]: crate::daemon::Snapshot

pub mod client;
pub mod peer;
pub mod protocol;
pub mod server;
pub mod view;

pub use client::{ApiClient, ClientError};
pub use protocol::{ErrorBody, ErrorKind, Reply, Request};
pub use server::{ApiError, ApiServer, ApiStats, ApiTimeouts, LogLimiter};
pub use view::StatusView;

use crate::daemon::{Command, CommandError, Snapshot};

/// What the API server talks to. Implementations must answer promptly: a
/// command that the loop does not take within its own deadline returns
/// [`BackendError::Timeout`].
pub trait Backend: Send + Sync + 'static {
    /// Hands one command to the loop and waits for the core's verdict.
    fn command(&self, cmd: Command) -> Result<(), BackendError>;
    /// Emergency stop on a path nothing can block: no queue, no lock shared
    /// with other clients. Returns once the request is posted; the loop
    /// acts on it at the top of its next tick. The default goes through
    /// [`Backend::command`] (for backends without such a path, e.g. tests).
    fn estop(&self) -> Result<(), BackendError> {
        self.command(Command::EStop)
    }
    /// The latest snapshot the loop published.
    fn snapshot(&self) -> Snapshot;
    /// Runtime statistics (loop timing, frame and error counters) as JSON.
    fn stats(&self) -> serde_json::Value;
}

/// Why a backend could not carry out a command.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum BackendError {
    /// The core refused the command; nothing changed.
    #[error(transparent)]
    Rejected(#[from] CommandError),
    /// The control loop did not answer in time.
    #[error("the control loop did not answer in time")]
    Timeout,
    /// The request's deadline passed before the loop took it; it was not executed.
    #[error("the request expired before the control loop took it; not executed")]
    Expired,
    /// The daemon is shutting down.
    #[error("the daemon is shutting down")]
    ShuttingDown,
}
