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

use std::collections::HashMap;
use std::fs;
use std::io::{self, BufReader, Read, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::{DirBuilderExt, FileTypeExt, MetadataExt, PermissionsExt};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Serialize;
use serde_json::{json, Value};
use tracing::{debug, info, warn};

use super::peer::{self, Peer, PeerPolicy, UnknownName};
use super::protocol::{self, read_line_bounded_with, ErrorKind, LineRead, Reply, Request};
use super::{Backend, BackendError, Persistence, StatusView, COMMAND_TIMEOUT};
use crate::config::ApiConfig;
use crate::daemon::Command;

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
struct Counters {
    connections: AtomicU64,
    refused_forbidden: AtomicU64,
    refused_busy: AtomicU64,
    refused_per_uid: AtomicU64,
    request_timeouts: AtomicU64,
    idle_timeouts: AtomicU64,
    bad_requests: AtomicU64,
    too_large: AtomicU64,
    estops: AtomicU64,
    estops_not_persisted: AtomicU64,
    estop_socket_dropped: AtomicU64,
}

fn bump(c: &AtomicU64) {
    c.fetch_add(1, Ordering::Relaxed);
}

impl Counters {
    fn read(&self) -> ApiStats {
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

/// Most e-stop socket connections waiting for their line at once; a new
/// one pushes out the oldest (a real e-stop writes right after connecting).
const ESTOP_MAX_PENDING: usize = 64;
/// Longest line on the e-stop socket [bytes].
const ESTOP_MAX_LINE: usize = 256;
/// Connections the e-stop thread accepts before it reads again.
const ESTOP_ACCEPTS_PER_ROUND: usize = 16;

/// A socket file this server created: removed at shutdown only if the
/// path still holds that file.
struct Bound {
    path: PathBuf,
    /// (device, inode).
    ident: (u64, u64),
}

impl Bound {
    fn remove(&self) {
        let ours = fs::symlink_metadata(&self.path)
            .map(|m| (m.dev(), m.ino()) == self.ident)
            .unwrap_or(false);
        if ours {
            if let Err(e) = fs::remove_file(&self.path) {
                warn!(socket = %self.path.display(), error = %e, "cannot remove API socket");
            }
        }
    }
}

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

fn spawn(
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

/// Creates the directory of `path` if missing, mode 0750 (owner rwx, group
/// may traverse to reach the socket, others nothing).
fn create_parent(path: &Path) -> Result<PathBuf, ApiError> {
    let dir = match path.parent().filter(|d| !d.as_os_str().is_empty()) {
        Some(d) => d.to_path_buf(),
        None => PathBuf::from("."),
    };
    if !dir.exists() {
        fs::DirBuilder::new()
            .recursive(true)
            .mode(0o750)
            .create(&dir)
            .map_err(|source| ApiError::CreateDir {
                path: dir.clone(),
                source,
            })?;
    }
    Ok(dir)
}

/// Binds a listening socket at `path` that has mode `mode` (and group
/// `gid`) from the instant it appears there.
///
/// `bind(2)` creates the socket file with the process umask, so a chmod
/// after it leaves a window with a wider mode; umask is process-wide and
/// other threads (the loop, telemetry) already run, so it is not changed.
/// Instead the socket is bound inside a fresh private directory (0700,
/// reachable by nobody else) next to `path`, given its mode and group
/// there, then hard-linked to `path` (link fails if anything appeared at
/// `path` meanwhile, so nothing is ever replaced) and the private name
/// removed. The listener stays bound to the inode, whichever name it has.
fn bind_atomic(
    path: &Path,
    mode: u32,
    gid: Option<u32>,
) -> Result<(UnixListener, Bound), ApiError> {
    let dir = create_parent(path)?;
    remove_stale(path)?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let bind_err = |source| ApiError::Bind {
        path: path.to_path_buf(),
        source,
    };
    let mut private = None;
    for n in 0..100u32 {
        let d = dir.join(format!(".{name}.{}.{n}.tmp", std::process::id()));
        match fs::DirBuilder::new().mode(0o700).create(&d) {
            Ok(()) => {
                private = Some(d);
                break;
            }
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(bind_err(e)),
        }
    }
    let private = private.ok_or_else(|| bind_err(io::ErrorKind::AlreadyExists.into()))?;
    let tmp = private.join("s");
    let made = (|| {
        let l = UnixListener::bind(&tmp).map_err(bind_err)?;
        if let Some(g) = gid {
            std::os::unix::fs::chown(&tmp, None, Some(g)).map_err(|source| ApiError::SetGroup {
                path: path.to_path_buf(),
                gid: g,
                source,
            })?;
        }
        fs::set_permissions(&tmp, fs::Permissions::from_mode(mode)).map_err(|source| {
            ApiError::SetMode {
                path: path.to_path_buf(),
                mode,
                source,
            }
        })?;
        fs::hard_link(&tmp, path).map_err(bind_err)?;
        let m = fs::symlink_metadata(path).map_err(bind_err)?;
        Ok((
            l,
            Bound {
                path: path.to_path_buf(),
                ident: (m.dev(), m.ino()),
            },
        ))
    })();
    let _ = fs::remove_file(&tmp);
    let _ = fs::remove_dir(&private);
    made
}

/// Removes a socket at `path` that nobody listens on; refuses anything else.
fn remove_stale(path: &Path) -> Result<(), ApiError> {
    let meta = match fs::symlink_metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
        Err(source) => {
            return Err(ApiError::Stale {
                path: path.to_path_buf(),
                source,
            })
        }
    };
    if !meta.file_type().is_socket() {
        return Err(ApiError::NotASocket {
            path: path.to_path_buf(),
        });
    }
    if UnixStream::connect(path).is_ok() {
        return Err(ApiError::InUse {
            path: path.to_path_buf(),
        });
    }
    fs::remove_file(path).map_err(|source| ApiError::Stale {
        path: path.to_path_buf(),
        source,
    })?;
    info!(socket = %path.display(), "removed stale API socket");
    Ok(())
}

/// Writes a short reply without ever blocking (refusals on the accept
/// paths; a fresh socket's buffer always has room for it).
fn reply_nonblocking(stream: &UnixStream, r: &Reply) {
    let _ = stream.set_nonblocking(true);
    let _ = (&*stream).write_all(r.to_line().as_bytes());
}

/// One connection on the e-stop socket, waiting for its line.
struct EstopConn {
    /// Connection number in the logs (its own sequence, from 1).
    id: u64,
    stream: UnixStream,
    peer: Peer,
    buf: Vec<u8>,
    deadline: Instant,
}

impl Shared {
    fn conns(&self) -> MutexGuard<'_, Conns> {
        // A panicking client thread must not take the server down with it.
        self.conns.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn accept_loop(self: Arc<Self>, listener: UnixListener) {
        for stream in listener.incoming() {
            if self.stop.load(Ordering::SeqCst) {
                break;
            }
            match stream {
                Ok(s) => self.admit(s),
                Err(e) => {
                    if let Some(suppressed) = self.conn_log.admit() {
                        warn!(error = %e, suppressed, "API accept failed");
                    }
                    // E.g. EMFILE: do not spin while the condition lasts.
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
        }
        debug!("API accept thread ends");
    }

    /// The peer check; `None` (refused, reply sent, counted) or the peer.
    fn check_peer(&self, stream: &UnixStream, socket: &'static str) -> Option<Peer> {
        let peer = match Peer::of(stream) {
            Ok(p) => p,
            Err(e) => {
                warn!(socket, error = %e, "API client dropped: cannot read its credentials");
                return None;
            }
        };
        if self.policy.allows(&peer) {
            return Some(peer);
        }
        bump(&self.counters.refused_forbidden);
        let msg = self.policy.refusal(&peer);
        if let Some(suppressed) = self.conn_log.admit() {
            warn!(socket, uid = peer.uid, gid = peer.gid, pid = peer.pid, suppressed,
                reason = %msg, "API client refused: not allowed");
        }
        reply_nonblocking(stream, &Reply::err(None, ErrorKind::Forbidden, msg));
        None
    }

    fn refuse_busy(&self, stream: &UnixStream, peer: &Peer, per_uid: bool) {
        let msg = if per_uid {
            bump(&self.counters.refused_per_uid);
            format!(
                "too many connections from uid {} (max {} per user)",
                peer.uid, self.max_per_uid
            )
        } else {
            bump(&self.counters.refused_busy);
            format!("too many clients (max {})", self.max_clients)
        };
        let msg = format!(
            "{msg}; an e-stop still gets through on {}",
            self.estop_path.display()
        );
        if let Some(suppressed) = self.conn_log.admit() {
            info!(
                uid = peer.uid,
                pid = peer.pid,
                suppressed,
                reason = %msg,
                "API client refused: busy"
            );
        }
        reply_nonblocking(stream, &Reply::err(None, ErrorKind::Busy, msg));
    }

    fn admit(self: &Arc<Self>, stream: UnixStream) {
        let Some(peer) = self.check_peer(&stream, "main") else {
            return;
        };
        let mut c = self.conns();
        let (done, running): (Vec<_>, Vec<_>) = c.threads.drain(..).partition(|t| t.is_finished());
        c.threads = running;
        for t in done {
            let _ = t.join();
        }
        if c.open.len() >= self.max_clients {
            drop(c);
            return self.refuse_busy(&stream, &peer, false);
        }
        if c.open.values().filter(|o| o.uid == peer.uid).count() >= self.max_per_uid {
            drop(c);
            return self.refuse_busy(&stream, &peer, true);
        }
        let id = c.next_id;
        c.next_id += 1;
        let clone = match stream.try_clone() {
            Ok(s) => s,
            Err(e) => {
                warn!(error = %e, "API client dropped: cannot clone its socket");
                return;
            }
        };
        c.open.insert(
            id,
            Open {
                stream: clone,
                uid: peer.uid,
            },
        );
        let me = Arc::clone(self);
        let (uid, pid) = (peer.uid, peer.pid);
        let spawned = spawn(&format!("proxgrip-api-{id}"), &self.dispatch, move || {
            me.client(id, peer, stream)
        });
        match spawned {
            Ok(h) => {
                c.threads.push(h);
                bump(&self.counters.connections);
                debug!(
                    conn = id,
                    uid,
                    pid,
                    clients = c.open.len(),
                    "API client connected"
                );
            }
            Err(e) => {
                c.open.remove(&id);
                warn!(conn = id, error = %e, "API client dropped: cannot start its thread");
            }
        }
    }

    fn client(&self, id: u64, peer: Peer, stream: UnixStream) {
        if let Err(e) = self.converse(id, &peer, &stream) {
            debug!(conn = id, uid = peer.uid, pid = peer.pid, error = %e, "API client connection ended");
        }
        self.conns().open.remove(&id);
    }

    /// Serves one connection until EOF, error, a deadline or an oversize line.
    fn converse(&self, id: u64, peer: &Peer, stream: &UnixStream) -> io::Result<()> {
        stream.set_write_timeout(Some(self.timeouts.write))?;
        let cap = (self.max_request_bytes + 1).min(64 * 1024);
        let mut reader = BufReader::with_capacity(cap, stream);
        let mut writer = stream;
        let mut line = Vec::with_capacity(cap);
        let mut idle_until = Instant::now() + self.timeouts.idle;
        loop {
            // Before every blocking read: the socket's timeout is what is
            // left of the idle deadline and, once the line has begun, of
            // the request deadline from its first byte.
            let mut first_byte = None;
            let deadline = |started: bool| {
                let now = Instant::now();
                let mut until = idle_until;
                if started {
                    until = until.min(*first_byte.get_or_insert(now) + self.timeouts.request);
                }
                if now >= until {
                    return Err(io::Error::from(io::ErrorKind::TimedOut));
                }
                stream.set_read_timeout(Some(until - now))
            };
            let r = match read_line_bounded_with(
                &mut reader,
                &mut line,
                self.max_request_bytes,
                deadline,
            ) {
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                    ) =>
                {
                    return self.deadline_passed(id, peer, writer, !line.is_empty());
                }
                r => r?,
            };
            match r {
                LineRead::Eof => {
                    debug!(conn = id, partial = !line.is_empty(), "API client closed");
                    return Ok(());
                }
                LineRead::TooLong => {
                    bump(&self.counters.too_large);
                    info!(
                        conn = id,
                        uid = peer.uid,
                        pid = peer.pid,
                        max = self.max_request_bytes,
                        "API request too large, closing"
                    );
                    let r = Reply::err(
                        None,
                        ErrorKind::TooLarge,
                        format!(
                            "request line longer than {} bytes; closing the connection",
                            self.max_request_bytes
                        ),
                    );
                    writer.write_all(r.to_line().as_bytes())?;
                    return Ok(());
                }
                LineRead::Line => {
                    if line.iter().all(u8::is_ascii_whitespace) {
                        continue;
                    }
                    let received = Instant::now();
                    idle_until = received + self.timeouts.idle;
                    let reply = self.handle(id, peer, &line, received);
                    writer.write_all(reply.to_line().as_bytes())?;
                }
            }
        }
    }

    fn deadline_passed(
        &self,
        id: u64,
        peer: &Peer,
        mut writer: &UnixStream,
        partial: bool,
    ) -> io::Result<()> {
        if !partial {
            bump(&self.counters.idle_timeouts);
            debug!(conn = id, uid = peer.uid, pid = peer.pid, idle = ?self.timeouts.idle,
                "API client idle, disconnected");
            return Ok(());
        }
        bump(&self.counters.request_timeouts);
        let ms = self.timeouts.request.as_millis();
        if let Some(suppressed) = self.conn_log.admit() {
            info!(
                conn = id,
                uid = peer.uid,
                pid = peer.pid,
                timeout_ms = ms,
                suppressed,
                "API request not complete in time, closing"
            );
        }
        let r = Reply::err(
            None,
            ErrorKind::BadRequest,
            format!(
                "request line not complete within {ms} ms of its first byte; closing the connection"
            ),
        );
        writer.write_all(r.to_line().as_bytes())
    }

    fn bad_request(&self, conn: u64, peer: &Peer, b: &protocol::BadRequest) -> Reply {
        bump(&self.counters.bad_requests);
        if let Some(suppressed) = self.bad_log.admit() {
            info!(
                conn,
                uid = peer.uid,
                pid = peer.pid,
                id = ?b.id,
                reason = %b.message,
                suppressed,
                "API bad request"
            );
        }
        Reply::err(b.id, ErrorKind::BadRequest, b.message.clone())
    }

    /// The e-stop: handed to [`Backend::estop`] before anything else.
    fn estop(&self, conn: u64, peer: &Peer, id: Option<u64>, via: &'static str) -> Reply {
        let r = self.backend.estop();
        bump(&self.counters.estops);
        if let Ok(Persistence::Failed(e)) = &r {
            bump(&self.counters.estops_not_persisted);
            if let Some(suppressed) = self.cmd_log.admit() {
                warn!(conn, uid = peer.uid, pid = peer.pid, id, via, error = %e, suppressed,
                    "API e-stop in effect but NOT persisted: a restart would forget it");
            }
        }
        self.verdict(conn, peer, id, "estop", via, r.map(|p| p.to_result()))
    }

    fn verdict(
        &self,
        conn: u64,
        peer: &Peer,
        id: Option<u64>,
        cmd: &'static str,
        via: &'static str,
        r: Result<Value, BackendError>,
    ) -> Reply {
        let (uid, pid) = (peer.uid, peer.pid);
        let log = self.cmd_log.admit();
        match r {
            Ok(result) => {
                if let Some(suppressed) = log {
                    info!(
                        conn,
                        uid, pid, id, cmd, via, suppressed, "API command accepted"
                    );
                }
                Reply::ok(id, result)
            }
            Err(e) => {
                let kind = ErrorKind::from(&e);
                if let Some(suppressed) = log {
                    info!(conn, uid, pid, id, cmd, via, %kind, reason = %e, suppressed,
                        "API command rejected");
                }
                Reply::err(id, kind, e.to_string())
            }
        }
    }

    /// Serves one request line, read completely at `received`.
    fn handle(&self, conn: u64, peer: &Peer, line: &[u8], received: Instant) -> Reply {
        let (id, timeout_ms, req) = match protocol::parse_request_line(line) {
            Ok(p) => (p.id, p.timeout_ms, p.request),
            Err(b) => return self.bad_request(conn, peer, &b),
        };
        let (uid, pid) = (peer.uid, peer.pid);
        let cmd = match req {
            Request::Estop {} => return self.estop(conn, peer, id, "main"),
            Request::Ping {} => {
                debug!(conn, uid, pid, id, "API ping");
                return Reply::ok(
                    id,
                    json!({"pong": true, "version": env!("CARGO_PKG_VERSION")}),
                );
            }
            Request::Status {} => {
                debug!(conn, uid, pid, id, "API status");
                let view = StatusView::from(&self.backend.snapshot());
                // Infallible: string keys only; non-finite numbers become null.
                let mut v = serde_json::to_value(view).expect("StatusView serializes");
                if let (Value::Object(m), Some(l)) = (&mut v, self.backend.latch_status()) {
                    m.insert("estop_latch".into(), json!(l));
                }
                return Reply::ok(id, v);
            }
            Request::Stats {} => {
                debug!(conn, uid, pid, id, "API stats");
                let mut v = self.backend.stats();
                if let Value::Object(m) = &mut v {
                    m.insert("api".into(), json!(self.counters.read()));
                }
                return Reply::ok(id, v);
            }
            Request::Grasp { f_d, d_pd } => Command::Grasp { f_d, d_pd },
            Request::Release {} => Command::Release,
            Request::Stop {} => Command::Stop,
            Request::Clear {} => Command::ClearFault,
            Request::SetGains { f_d, d_pd } => Command::SetGains { f_d, d_pd },
        };
        // The client's wait from when its line was read: once it has passed,
        // the client has given up and the loop must refuse the command.
        let wait = timeout_ms.map_or(COMMAND_TIMEOUT, |t| {
            Duration::from_millis(t).min(COMMAND_TIMEOUT)
        });
        let r = self
            .backend
            .command(cmd, wait.saturating_sub(received.elapsed()));
        self.verdict(
            conn,
            peer,
            id,
            req.name(),
            "main",
            r.map(|()| protocol::accepted()),
        )
    }

    // ---- the e-stop socket ----

    /// One thread, `poll` over the listener and every pending connection:
    /// each connection gets `timeouts.estop` to deliver one line, and one
    /// that sends nothing delays nobody.
    fn estop_loop(self: Arc<Self>, listener: UnixListener, wake: UnixStream) {
        if let Err(e) = listener.set_nonblocking(true) {
            warn!(error = %e, "API e-stop socket: cannot make it non-blocking; not serving it");
            return;
        }
        let mut pending: Vec<EstopConn> = Vec::with_capacity(ESTOP_MAX_PENDING);
        let mut fds: Vec<libc::pollfd> = Vec::with_capacity(ESTOP_MAX_PENDING + 2);
        let mut next_conn = 0u64;
        while !self.stop.load(Ordering::SeqCst) {
            let now = Instant::now();
            let pollfd = |fd| libc::pollfd {
                fd,
                events: libc::POLLIN,
                revents: 0,
            };
            fds.clear();
            fds.push(pollfd(listener.as_raw_fd()));
            fds.push(pollfd(wake.as_raw_fd()));
            fds.extend(pending.iter().map(|c| pollfd(c.stream.as_raw_fd())));
            let timeout_ms = pending
                .iter()
                .map(|c| c.deadline.saturating_duration_since(now))
                .min()
                .map_or(-1, |d| d.as_micros().div_ceil(1000).min(60_000) as i32);
            // SAFETY: `fds` is a live, initialised array of `fds.len()`
            // pollfd entries for the duration of the call.
            let r = unsafe { libc::poll(fds.as_mut_ptr(), fds.len() as libc::nfds_t, timeout_ms) };
            if r < 0 {
                let e = io::Error::last_os_error();
                if e.kind() != io::ErrorKind::Interrupted {
                    if let Some(suppressed) = self.conn_log.admit() {
                        warn!(error = %e, suppressed, "API e-stop socket: poll failed");
                    }
                    std::thread::sleep(Duration::from_millis(10));
                }
                continue;
            }
            if fds[1].revents != 0 {
                break;
            }
            let ready: Vec<bool> = fds[2..].iter().map(|f| f.revents != 0).collect();
            let mut k = 0;
            pending.retain_mut(|c| {
                let r = ready[k];
                k += 1;
                !r || self.estop_read(c)
            });
            if fds[0].revents != 0 {
                // Bounded per round, so a connect flood cannot keep this
                // thread from reading the lines that already arrived.
                for _ in 0..ESTOP_ACCEPTS_PER_ROUND {
                    match listener.accept() {
                        Ok((s, _)) => {
                            next_conn += 1;
                            self.estop_accept(s, next_conn, &mut pending);
                        }
                        Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                        Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                        Err(e) => {
                            if let Some(suppressed) = self.conn_log.admit() {
                                warn!(error = %e, suppressed, "API e-stop socket: accept failed");
                            }
                            // E.g. EMFILE: the listener stays readable; do not spin.
                            std::thread::sleep(Duration::from_millis(10));
                            break;
                        }
                    }
                }
            }
            // Expired only after a last read: a line that arrived while this
            // thread was busy (another e-stop, a stall) is served, not dropped.
            let now = Instant::now();
            pending.retain_mut(|c| {
                c.deadline > now || {
                    self.estop_give_up(c);
                    false
                }
            });
        }
        debug!("API e-stop thread ends");
    }

    fn estop_accept(&self, stream: UnixStream, id: u64, pending: &mut Vec<EstopConn>) {
        let Some(peer) = self.check_peer(&stream, "estop") else {
            return;
        };
        if stream.set_nonblocking(true).is_err() {
            return;
        }
        if pending.len() >= ESTOP_MAX_PENDING {
            // The oldest has had the longest to send its line; what it sent
            // meanwhile is served first (a last read, as at its deadline).
            self.estop_give_up(&mut pending.remove(0));
        }
        let mut c = EstopConn {
            id,
            stream,
            peer,
            buf: Vec::with_capacity(ESTOP_MAX_LINE),
            deadline: Instant::now() + self.timeouts.estop,
        };
        // A client that wrote right after connecting is served now.
        if self.estop_read(&mut c) {
            pending.push(c);
        }
    }

    /// Before `c` is closed (its deadline passed, or it is pushed out): a
    /// last read serves a line that arrived meanwhile; one still incomplete
    /// is counted as dropped — before the close, so a peer that sees EOF
    /// sees the count.
    fn estop_give_up(&self, c: &mut EstopConn) {
        if self.estop_read(c) {
            bump(&self.counters.estop_socket_dropped);
        }
    }

    /// Reads what `c` has sent; serves its line when complete. Returns
    /// whether to keep waiting for more.
    fn estop_read(&self, c: &mut EstopConn) -> bool {
        let mut chunk = [0u8; ESTOP_MAX_LINE];
        loop {
            let n = match (&c.stream).read(&mut chunk) {
                Ok(0) => return false,
                Ok(n) => n,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => return true,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(_) => return false,
            };
            let (take, done) = match chunk[..n].iter().position(|&b| b == b'\n') {
                Some(i) => (i, true),
                None => (n, false),
            };
            if c.buf.len() + take > ESTOP_MAX_LINE {
                bump(&self.counters.too_large);
                let r = Reply::err(
                    None,
                    ErrorKind::TooLarge,
                    format!("e-stop request longer than {ESTOP_MAX_LINE} bytes"),
                );
                reply_nonblocking(&c.stream, &r);
                return false;
            }
            c.buf.extend_from_slice(&chunk[..take]);
            if done {
                let reply = self.estop_line(c.id, &c.peer, &c.buf);
                reply_nonblocking(&c.stream, &reply);
                return false;
            }
        }
    }

    fn estop_line(&self, conn: u64, peer: &Peer, line: &[u8]) -> Reply {
        match protocol::parse_request(line.strip_suffix(b"\r").unwrap_or(line)) {
            Ok((id, Request::Estop {})) => self.estop(conn, peer, id, "estop_socket"),
            Ok((id, other)) => self.bad_request(
                conn,
                peer,
                &protocol::BadRequest {
                    id,
                    message: format!(
                        "this socket accepts only {{\"cmd\":\"estop\"}}, not `{}`; use the main socket",
                        other.name()
                    ),
                },
            ),
            Err(b) => self.bad_request(conn, peer, &b),
        }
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
