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
//! Its [`Persistence`] says whether the latch file has it: an e-stop that is
//! in effect but would not survive a restart is answered `persisted: false`.
//!
//! [`Snapshot`]: crate::daemon::Snapshot

pub mod client;
pub mod peer;
pub mod protocol;
pub mod server;
pub mod view;

pub use client::{ApiClient, ClientError, EStopConfirmed};
pub use protocol::{ErrorBody, ErrorKind, Reply, Request};
pub use server::{ApiError, ApiServer, ApiStats, ApiTimeouts, LogLimiter};
pub use view::StatusView;

use crate::daemon::{Command, CommandError, Snapshot};
use std::time::Duration;

/// The longest a command waits for the loop, whatever the client's
/// `timeout_ms` (also the wait of a request without one).
pub const COMMAND_TIMEOUT: Duration = Duration::from_millis(500);

/// What the API server talks to. Implementations must answer promptly: a
/// command that the loop does not take within its own deadline returns
/// [`BackendError::Timeout`].
pub trait Backend: Send + Sync + 'static {
    /// Hands one command to the loop and waits for the core's verdict. The
    /// loop must not execute it once `timeout` has passed (the client has
    /// given up by then): [`BackendError::Expired`] or
    /// [`BackendError::Timeout`], never a late execution.
    fn command(&self, cmd: Command, timeout: Duration) -> Result<(), BackendError>;
    /// Emergency stop on a path nothing can block: no queue, no lock shared
    /// with other clients. Returns once the request is posted; the loop
    /// acts on it at the top of its next tick. The default goes through
    /// [`Backend::command`] (for backends without such a path, e.g. tests).
    fn estop(&self) -> Result<Persistence, BackendError> {
        self.command(Command::EStop, COMMAND_TIMEOUT)
            .map(|()| Persistence::NotConfigured)
    }
    /// The latest snapshot the loop published.
    fn snapshot(&self) -> Snapshot;
    /// Runtime statistics (loop timing, frame and error counters) as JSON.
    fn stats(&self) -> serde_json::Value;
    /// The e-stop latch file (`status` → `estop_latch`); `None` when the
    /// backend persists no e-stop.
    fn latch_status(&self) -> Option<LatchStatus> {
        None
    }
}

/// Whether an accepted e-stop reached the latch file (`safety.latch_file`),
/// so that a restarted daemon starts latched. The e-stop is in effect
/// either way: persisting never delays it.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum Persistence {
    /// The backend has no latch file: nothing is persisted (reply `{}`).
    #[default]
    NotConfigured,
    /// The latch file exists (reply `{"persisted": true}`).
    Persisted,
    /// The latch file could not be written; the message says why (reply
    /// `{"persisted": false, "persist_error": …}`).
    Failed(String),
}

impl Persistence {
    /// The e-stop reply's `result` object.
    pub fn to_result(&self) -> serde_json::Value {
        match self {
            Persistence::NotConfigured => serde_json::json!({}),
            Persistence::Persisted => serde_json::json!({"persisted": true}),
            Persistence::Failed(e) => {
                serde_json::json!({"persisted": false, "persist_error": e})
            }
        }
    }
}

/// The e-stop latch file as `status` reports it (`estop_latch`).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct LatchStatus {
    /// Its path.
    pub file: std::path::PathBuf,
    /// Whether it exists now (a restart would start latched).
    pub present: bool,
    /// Writes that failed since start (the API's and housekeeping's, whose
    /// retry runs once a second while an e-stop is latched and unwritten).
    pub write_failures: u64,
    /// The last failed write or removal, or null.
    pub last_error: Option<String>,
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
