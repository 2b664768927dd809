//! The socket servers: the main socket (an accept thread and one thread per
//! client) and the e-stop socket (one thread multiplexing short-lived
//! connections with `poll`, so a client that holds one cannot delay another).
//!
//! Lifecycle: [`ApiServer::bind`] → [`ApiServer::serve`] → [`ApiServer::shutdown`]
//! (also run on drop).
//!
//! Every connection is checked with SO_PEERCRED against `[api]`
//! ([`PeerPolicy`]) before anything is read from it. On the main socket a
//! request line must be complete within `request` of its first byte and a
//! connection that completes no request within `idle` is dropped (both
//! deadlines are wall-clock, not per read, so trickling bytes does not hold
//! a slot); at most `api.max_clients` clients, `api.max_clients_per_uid` of
//! one uid. Bad requests and refused connections are counted, logged once,
//! then at most one line a second carrying the count of those not logged;
//! command lines at most 20 a second after a burst of 50 ([`LogLimiter`]).
//! Nothing outside the API is rate-limited.
//!
//! Files: `limits` (deadlines, counters, the log limiter, the errors),
//! `sockets` (the socket files: directory, atomic bind, stale removal),
//! `conn` (the main socket: admission, one thread per client, requests),
//! `estop` (the e-stop socket's one `poll` thread).

mod conn;
mod estop;
mod limits;
mod sockets;

use limits::Counters;
pub use limits::{ApiError, ApiStats, ApiTimeouts, LogLimiter};
use sockets::{bind_atomic, Bound};

use std::collections::HashMap;
use std::fs;
use std::io::Write;
use std::os::unix::fs::MetadataExt;
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;

use tracing::{info, warn};

use super::peer::{self, PeerPolicy, UnknownName};
use super::Backend;
use crate::config::ApiConfig;
/// The control API server: the main socket and the e-stop socket.
pub struct ApiServer {
    main: Bound,
    estop: Bound,
    listener: Option<UnixListener>,
    estop_listener: Option<UnixListener>,
    accept: Option<JoinHandle<()>>,
    estop_thread: Option<JoinHandle<()>>,
    /// Written at shutdown to wake the e-stop thread's `poll`.
    estop_wake: Option<UnixStream>,
    shared: Arc<Shared>,
    closed: bool,
}

struct Shared {
    backend: Arc<dyn Backend>,
    max_request_bytes: usize,
    max_clients: usize,
    max_per_uid: usize,
    timeouts: ApiTimeouts,
    policy: PeerPolicy,
    estop_path: PathBuf,
    stop: AtomicBool,
    conns: Mutex<Conns>,
    counters: Counters,
    /// Bad requests: the first, then one line a second.
    bad_log: LogLimiter,
    /// Refused or timed-out connections: the first, then one line a second.
    conn_log: LogLimiter,
    /// Commands (accepted or rejected): 50 at once, then 20 a second.
    cmd_log: LogLimiter,
    /// The subscriber current at bind: the server's threads log through it
    /// (the global one in the daemon, a test's scoped one in tests).
    dispatch: tracing::Dispatch,
}

#[derive(Default)]
struct Conns {
    next_id: u64,
    open: HashMap<u64, Open>,
    threads: Vec<JoinHandle<()>>,
}

struct Open {
    /// A clone of the stream, to unblock it at shutdown.
    stream: UnixStream,
    uid: u32,
}

impl ApiServer {
    /// Binds with the timeouts of `cfg`; see [`ApiServer::bind_with`].
    pub fn bind(cfg: &ApiConfig, backend: Arc<dyn Backend>) -> Result<ApiServer, ApiError> {
        Self::bind_with(cfg, backend, ApiTimeouts::from(cfg))
    }

    /// Binds `cfg.socket` and the e-stop socket (`cfg.estop_socket_path()`):
    /// creates their directory (mode 0750) if missing, removes a stale
    /// socket (only a socket nobody listens on), and creates each socket
    /// with mode `cfg.socket_mode` and group `cfg.socket_group` in place
    /// atomically. Resolves the allowed users and groups. Connections queue
    /// until [`ApiServer::serve`].
    pub fn bind_with(
        cfg: &ApiConfig,
        backend: Arc<dyn Backend>,
        timeouts: ApiTimeouts,
    ) -> Result<ApiServer, ApiError> {
        let gid = match &cfg.socket_group {
            None => None,
            Some(g) => Some(peer::gid_of(g).ok_or_else(|| UnknownName {
                key: "socket_group",
                what: "group",
                name: g.clone(),
            })?),
        };
        let estop_path = cfg.estop_socket_path();
        let (listener, main) = bind_atomic(&cfg.socket, cfg.socket_mode, gid)?;
        let socket_gid = fs::symlink_metadata(&cfg.socket).map(|m| m.gid());
        let policy = socket_gid
            .map_err(|source| ApiError::Bind {
                path: cfg.socket.clone(),
                source,
            })
            .and_then(|g| {
                PeerPolicy::resolve(&cfg.allowed_users, cfg.allowed_groups.as_deref(), g)
                    .map_err(ApiError::from)
            });
        let rest = policy
            .and_then(|p| bind_atomic(&estop_path, cfg.socket_mode, gid).map(|(l, b)| (p, l, b)));
        let (policy, estop_listener, estop) = match rest {
            Ok(r) => r,
            Err(e) => {
                main.remove();
                return Err(e);
            }
        };
        info!(socket = %main.path.display(), estop_socket = %estop.path.display(),
            mode = format_args!("{:04o}", cfg.socket_mode), ?policy, "API sockets bound");
        Ok(ApiServer {
            main,
            estop,
            listener: Some(listener),
            estop_listener: Some(estop_listener),
            accept: None,
            estop_thread: None,
            estop_wake: None,
            shared: Arc::new(Shared {
                backend,
                max_request_bytes: cfg.max_request_bytes,
                max_clients: cfg.max_clients,
                max_per_uid: cfg.max_clients_per_uid,
                timeouts,
                policy,
                estop_path,
                stop: AtomicBool::new(false),
                conns: Mutex::new(Conns::default()),
                counters: Counters::default(),
                bad_log: LogLimiter::new(1, Duration::from_secs(1)),
                conn_log: LogLimiter::new(1, Duration::from_secs(1)),
                cmd_log: LogLimiter::new(50, Duration::from_millis(50)),
                dispatch: tracing::dispatcher::get_default(Clone::clone),
            }),
            closed: false,
        })
    }

    /// The main socket path.
    pub fn path(&self) -> &Path {
        &self.main.path
    }

    /// The e-stop socket path.
    pub fn estop_path(&self) -> &Path {
        &self.estop.path
    }

    /// Clients connected to the main socket now.
    pub fn clients(&self) -> usize {
        self.shared.conns().open.len()
    }

    /// What the server counted since bind.
    pub fn stats(&self) -> ApiStats {
        self.shared.counters.read()
    }

    /// Starts the accept thread and the e-stop thread; returns at once.
    pub fn serve(&mut self) -> Result<(), ApiError> {
        let (Some(listener), Some(estop_listener)) =
            (self.listener.take(), self.estop_listener.take())
        else {
            return Err(ApiError::AlreadyServing);
        };
        let (wake_tx, wake_rx) = UnixStream::pair().map_err(ApiError::Spawn)?;
        let shared = Arc::clone(&self.shared);
        let h = spawn("proxgrip-api-estop", &self.shared.dispatch, move || {
            shared.estop_loop(estop_listener, wake_rx)
        })?;
        self.estop_thread = Some(h);
        self.estop_wake = Some(wake_tx);
        let shared = Arc::clone(&self.shared);
        let h = spawn("proxgrip-api", &self.shared.dispatch, move || {
            shared.accept_loop(listener)
        })?;
        self.accept = Some(h);
        Ok(())
    }

    /// Stops accepting, disconnects every client, joins all threads and
    /// removes the socket files.
    pub fn shutdown(mut self) {
        self.close();
    }

    fn close(&mut self) {
        if std::mem::replace(&mut self.closed, true) {
            return;
        }
        let _guard = tracing::dispatcher::set_default(&self.shared.dispatch);
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(mut w) = self.estop_wake.take() {
            let _ = w.write_all(b"x");
        }
        if let Some(h) = self.estop_thread.take() {
            let _ = h.join();
        }
        if let Some(h) = self.accept.take() {
            // Wake the blocking accept with a connection of our own.
            match UnixStream::connect(&self.main.path) {
                Ok(_) => {
                    let _ = h.join();
                }
                Err(e) => warn!(socket = %self.main.path.display(), error = %e,
                    "cannot wake the API accept thread; leaving it blocked"),
            }
        }
        self.listener = None;
        self.estop_listener = None;
        let threads = {
            let mut c = self.shared.conns();
            for o in c.open.values() {
                let _ = o.stream.shutdown(std::net::Shutdown::Both);
            }
            std::mem::take(&mut c.threads)
        };
        for t in threads {
            let _ = t.join();
        }
        self.main.remove();
        self.estop.remove();
        let held = (
            self.shared.bad_log.take_pending(),
            self.shared.conn_log.take_pending(),
            self.shared.cmd_log.take_pending(),
        );
        if held != (0, 0, 0) {
            info!(
                bad_requests = held.0,
                connections = held.1,
                commands = held.2,
                "API: events not logged individually since the last line"
            );
        }
        info!(socket = %self.main.path.display(), stats = ?self.stats(), "API server stopped");
    }
}

impl Drop for ApiServer {
    fn drop(&mut self) {
        self.close();
    }
}

pub(super) fn spawn(
    name: &str,
    dispatch: &tracing::Dispatch,
    f: impl FnOnce() + Send + 'static,
) -> Result<JoinHandle<()>, ApiError> {
    let d = dispatch.clone();
    std::thread::Builder::new()
        .name(name.into())
        .stack_size(crate::rt::SERVICE_STACK)
        .spawn(move || tracing::dispatcher::with_default(&d, f))
        .map_err(ApiError::Spawn)
}

impl Shared {
    pub(super) fn conns(&self) -> MutexGuard<'_, Conns> {
        // A panicking client thread must not take the server down with it.
        self.conns.lock().unwrap_or_else(|p| p.into_inner())
    }
}
