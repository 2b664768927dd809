//! The server's deadlines, counters, log limiter and start-up errors.

use std::io;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::config::ApiConfig;
use crate::daemon::api::peer::UnknownName;

/// Per-connection deadlines. `Copy`, with a `Default` equal to the `[api]`
/// defaults; [`ApiServer::bind`] takes them from the configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ApiTimeouts {
    /// A connection that completes no request for this long is dropped
    /// (`api.idle_timeout_ms`); blank lines do not count as requests.
    pub idle: Duration,
    /// A request line must be complete within this long of its first byte
    /// (`api.request_timeout_ms`).
    pub request: Duration,
    /// A reply that cannot be written within this long drops the client.
    pub write: Duration,
    /// An e-stop socket connection must deliver its line within this long.
    pub estop: Duration,
}

impl Default for ApiTimeouts {
    fn default() -> Self {
        Self::from(&ApiConfig::default())
    }
}

impl From<&ApiConfig> for ApiTimeouts {
    fn from(c: &ApiConfig) -> Self {
        Self {
            idle: Duration::from_millis(c.idle_timeout_ms),
            request: Duration::from_millis(c.request_timeout_ms),
            write: Duration::from_secs(5),
            // Generous next to a client that writes right after connecting:
            // a loaded or emulated host stalls a client for 100s of ms.
            estop: Duration::from_millis(500),
        }
    }
}

/// Why the server could not start.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// The socket's directory could not be created.
    #[error("cannot create socket directory {path}: {source}")]
    CreateDir {
        /// Directory.
        path: PathBuf,
        /// OS error.
        source: io::Error,
    },
    /// The socket path could not be inspected or a stale socket removed.
    #[error("cannot replace stale socket {path}: {source}")]
    Stale {
        /// Socket path.
        path: PathBuf,
        /// OS error.
        source: io::Error,
    },
    /// Something other than a socket is at the socket path; it is left alone.
    #[error("{path} exists and is not a socket; refusing to remove it")]
    NotASocket {
        /// Socket path.
        path: PathBuf,
    },
    /// Another process accepts connections on the socket.
    #[error("another process is listening on {path} (is proxgripd already running?)")]
    InUse {
        /// Socket path.
        path: PathBuf,
    },
    /// `bind` failed.
    #[error("cannot bind {path}: {source}")]
    Bind {
        /// Socket path.
        path: PathBuf,
        /// OS error.
        source: io::Error,
    },
    /// The socket file mode could not be set.
    #[error("cannot set mode {mode:04o} on {path}: {source}")]
    SetMode {
        /// Socket path.
        path: PathBuf,
        /// Requested mode.
        mode: u32,
        /// OS error.
        source: io::Error,
    },
    /// The socket's group could not be set (`api.socket_group`).
    #[error("cannot give {path} to group {gid}: {source}")]
    SetGroup {
        /// Socket path.
        path: PathBuf,
        /// Requested gid.
        gid: u32,
        /// OS error.
        source: io::Error,
    },
    /// A user or group in `[api]` does not exist.
    #[error(transparent)]
    UnknownName(#[from] UnknownName),
    /// A server thread could not be started.
    #[error("cannot start an API thread: {0}")]
    Spawn(io::Error),
    /// `serve` was called twice.
    #[error("the API server is already serving")]
    AlreadyServing,
}

/// What the server counted since bind (also in `stats` under `api`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct ApiStats {
    /// Connections admitted on the main socket.
    pub connections: u64,
    /// Connections refused by the peer check (both sockets).
    pub refused_forbidden: u64,
    /// Connections refused because `api.max_clients` were connected.
    pub refused_busy: u64,
    /// Connections refused because `api.max_clients_per_uid` of that uid were connected.
    pub refused_per_uid: u64,
    /// Connections dropped with a request line not complete within `api.request_timeout_ms`.
    pub request_timeouts: u64,
    /// Connections dropped after `api.idle_timeout_ms` without a request.
    pub idle_timeouts: u64,
    /// Request lines that were not a valid request (both sockets).
    pub bad_requests: u64,
    /// Request lines over `api.max_request_bytes`.
    pub too_large: u64,
    /// E-stop requests handed to the backend (both sockets).
    pub estops: u64,
    /// E-stops accepted (in effect) whose latch file could not be written:
    /// answered `persisted: false`.
    pub estops_not_persisted: u64,
    /// E-stop socket connections closed without a line within their deadline
    /// (or pushed out by newer ones when too many were pending).
    pub estop_socket_dropped: u64,
}

#[derive(Default)]
pub(super) struct Counters {
    pub(super) connections: AtomicU64,
    pub(super) refused_forbidden: AtomicU64,
    pub(super) refused_busy: AtomicU64,
    pub(super) refused_per_uid: AtomicU64,
    pub(super) request_timeouts: AtomicU64,
    pub(super) idle_timeouts: AtomicU64,
    pub(super) bad_requests: AtomicU64,
    pub(super) too_large: AtomicU64,
    pub(super) estops: AtomicU64,
    pub(super) estops_not_persisted: AtomicU64,
    pub(super) estop_socket_dropped: AtomicU64,
}

pub(super) fn bump(c: &AtomicU64) {
    c.fetch_add(1, Ordering::Relaxed);
}

impl Counters {
    pub(super) fn read(&self) -> ApiStats {
        let r = |c: &AtomicU64| c.load(Ordering::Relaxed);
        ApiStats {
            connections: r(&self.connections),
            refused_forbidden: r(&self.refused_forbidden),
            refused_busy: r(&self.refused_busy),
            refused_per_uid: r(&self.refused_per_uid),
            request_timeouts: r(&self.request_timeouts),
            idle_timeouts: r(&self.idle_timeouts),
            bad_requests: r(&self.bad_requests),
            too_large: r(&self.too_large),
            estops: r(&self.estops),
            estops_not_persisted: r(&self.estops_not_persisted),
            estop_socket_dropped: r(&self.estop_socket_dropped),
        }
    }
}

/// Rate limit for log lines a client can trigger at will (bad requests,
/// refused connections, commands): a token bucket of `burst` lines refilled
/// with one line per `interval`. Each line that gets through carries how
/// many were held back since the previous one, so counts are never lost.
/// Only the API's own lines go through it: a fault logged elsewhere is
/// never held back, and a client flood cannot make journald's per-service
/// rate limit drop the daemon's fault lines.
#[derive(Debug)]
pub struct LogLimiter {
    burst: f64,
    interval: Duration,
    state: Mutex<Bucket>,
}

#[derive(Debug)]
struct Bucket {
    tokens: f64,
    at: Option<Instant>,
    held: u64,
}

impl LogLimiter {
    /// At most `burst` lines at once, then one per `interval`.
    pub fn new(burst: u32, interval: Duration) -> Self {
        let burst = f64::from(burst.max(1));
        Self {
            burst,
            interval,
            state: Mutex::new(Bucket {
                tokens: burst,
                at: None,
                held: 0,
            }),
        }
    }

    /// `Some(held back since the last line)` if this event is to be logged.
    pub fn admit(&self) -> Option<u64> {
        let now = Instant::now();
        let mut b = self.state.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(at) = b.at {
            let refill = now.duration_since(at).as_secs_f64() / self.interval.as_secs_f64();
            b.tokens = (b.tokens + refill).min(self.burst);
        }
        b.at = Some(now);
        if b.tokens >= 1.0 {
            b.tokens -= 1.0;
            Some(std::mem::take(&mut b.held))
        } else {
            b.held += 1;
            None
        }
    }

    /// Events held back and not yet reported (for a last line at shutdown).
    pub fn take_pending(&self) -> u64 {
        std::mem::take(&mut self.state.lock().unwrap_or_else(|p| p.into_inner()).held)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limiter_passes_the_first_then_one_per_interval_and_counts_the_rest() {
        let l = LogLimiter::new(1, Duration::from_millis(200));
        assert_eq!(l.admit(), Some(0));
        for _ in 0..99 {
            assert_eq!(l.admit(), None);
        }
        std::thread::sleep(Duration::from_millis(250));
        assert_eq!(l.admit(), Some(99));
        assert_eq!(l.admit(), None);
        assert_eq!(l.take_pending(), 1);
        assert_eq!(l.take_pending(), 0);

        let l = LogLimiter::new(3, Duration::from_secs(60));
        let passed = (0..10).filter(|_| l.admit().is_some()).count();
        assert_eq!(passed, 3);
    }
}
