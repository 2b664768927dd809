//! The socket server: an accept thread and one thread per client.
//!
//! Lifecycle: [`ApiServer::bind`] → [`ApiServer::serve`] → [`ApiServer::shutdown`]
//! (also run on drop). Every client has an idle (read) and a write timeout,
//! so a stuck client holds one slot of `api.max_clients` for at most that long.

use std::collections::HashMap;
use std::fs;
use std::io::{self, BufReader, Write};
use std::os::unix::fs::{FileTypeExt, MetadataExt, PermissionsExt};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;

use serde_json::json;
use tracing::{debug, info, warn};

use super::protocol::{self, read_line_bounded, ErrorKind, LineRead, Reply, Request};
use super::{Backend, StatusView};
use crate::config::ApiConfig;
use crate::daemon::Command;

/// Per-connection timeouts. `Copy`, with a `Default`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ApiTimeouts {
    /// A client that sends nothing for this long is disconnected.
    pub idle: Duration,
    /// A reply that cannot be written within this long drops the client.
    pub write: Duration,
}

impl Default for ApiTimeouts {
    fn default() -> Self {
        Self {
            idle: Duration::from_secs(60),
            write: Duration::from_secs(5),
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
    /// The accept thread could not be started.
    #[error("cannot start the API accept thread: {0}")]
    Spawn(io::Error),
    /// `serve` was called twice.
    #[error("the API server is already serving")]
    AlreadyServing,
}

/// The control API server on one Unix socket.
pub struct ApiServer {
    path: PathBuf,
    /// (device, inode) of the socket we bound: shutdown removes only that file.
    ident: (u64, u64),
    listener: Option<UnixListener>,
    accept: Option<JoinHandle<()>>,
    shared: Arc<Shared>,
    closed: bool,
}

struct Shared {
    backend: Arc<dyn Backend>,
    max_request_bytes: usize,
    max_clients: usize,
    timeouts: ApiTimeouts,
    stop: AtomicBool,
    conns: Mutex<Conns>,
}

#[derive(Default)]
struct Conns {
    next_id: u64,
    /// Open connections (a clone of each stream, to unblock it at shutdown).
    open: HashMap<u64, UnixStream>,
    threads: Vec<JoinHandle<()>>,
}

impl ApiServer {
    /// Binds the socket with default timeouts; see [`ApiServer::bind_with`].
    pub fn bind(cfg: &ApiConfig, backend: Arc<dyn Backend>) -> Result<ApiServer, ApiError> {
        Self::bind_with(cfg, backend, ApiTimeouts::default())
    }

    /// Binds `cfg.socket`: creates its directory if missing, removes a stale
    /// socket (only a socket nobody listens on), binds, and sets `cfg.socket_mode`.
    /// Connections queue until [`ApiServer::serve`].
    pub fn bind_with(
        cfg: &ApiConfig,
        backend: Arc<dyn Backend>,
        timeouts: ApiTimeouts,
    ) -> Result<ApiServer, ApiError> {
        let path = cfg.socket.clone();
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            if !dir.exists() {
                fs::create_dir_all(dir).map_err(|source| ApiError::CreateDir {
                    path: dir.to_path_buf(),
                    source,
                })?;
            }
        }
        remove_stale(&path)?;
        let listener = UnixListener::bind(&path).map_err(|source| ApiError::Bind {
            path: path.clone(),
            source,
        })?;
        let meta = fs::set_permissions(&path, fs::Permissions::from_mode(cfg.socket_mode))
            .and_then(|()| fs::symlink_metadata(&path));
        let meta = match meta {
            Ok(m) => m,
            Err(source) => {
                let _ = fs::remove_file(&path);
                return Err(ApiError::SetMode {
                    path,
                    mode: cfg.socket_mode,
                    source,
                });
            }
        };
        info!(socket = %path.display(), mode = format_args!("{:04o}", cfg.socket_mode), "API socket bound");
        Ok(ApiServer {
            path,
            ident: (meta.dev(), meta.ino()),
            listener: Some(listener),
            accept: None,
            shared: Arc::new(Shared {
                backend,
                max_request_bytes: cfg.max_request_bytes,
                max_clients: cfg.max_clients,
                timeouts,
                stop: AtomicBool::new(false),
                conns: Mutex::new(Conns::default()),
            }),
            closed: false,
        })
    }

    /// The socket path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Clients connected now.
    pub fn clients(&self) -> usize {
        self.shared.conns().open.len()
    }

    /// Starts the accept thread; returns at once.
    pub fn serve(&mut self) -> Result<(), ApiError> {
        let listener = self.listener.take().ok_or(ApiError::AlreadyServing)?;
        let shared = Arc::clone(&self.shared);
        let h = std::thread::Builder::new()
            .name("proxgrip-api".into())
            .stack_size(crate::daemon::runtime::SERVICE_STACK)
            .spawn(move || shared.accept_loop(listener))
            .map_err(ApiError::Spawn)?;
        self.accept = Some(h);
        Ok(())
    }

    /// Stops accepting, disconnects every client, joins all threads and
    /// removes the socket file.
    pub fn shutdown(mut self) {
        self.close();
    }

    fn close(&mut self) {
        if std::mem::replace(&mut self.closed, true) {
            return;
        }
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(h) = self.accept.take() {
            // Wake the blocking accept with a connection of our own.
            match UnixStream::connect(&self.path) {
                Ok(_) => {
                    let _ = h.join();
                }
                Err(e) => warn!(socket = %self.path.display(), error = %e,
                    "cannot wake the API accept thread; leaving it blocked"),
            }
        }
        self.listener = None;
        let threads = {
            let mut c = self.shared.conns();
            for s in c.open.values() {
                let _ = s.shutdown(std::net::Shutdown::Both);
            }
            std::mem::take(&mut c.threads)
        };
        for t in threads {
            let _ = t.join();
        }
        let ours = fs::symlink_metadata(&self.path)
            .map(|m| (m.dev(), m.ino()) == self.ident)
            .unwrap_or(false);
        if ours {
            if let Err(e) = fs::remove_file(&self.path) {
                warn!(socket = %self.path.display(), error = %e, "cannot remove API socket");
            }
        }
        info!(socket = %self.path.display(), "API server stopped");
    }
}

impl Drop for ApiServer {
    fn drop(&mut self) {
        self.close();
    }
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
                    warn!(error = %e, "API accept failed");
                    // E.g. EMFILE: do not spin while the condition lasts.
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
        }
        debug!("API accept thread ends");
    }

    fn admit(self: &Arc<Self>, stream: UnixStream) {
        let mut c = self.conns();
        let (done, running): (Vec<_>, Vec<_>) = c.threads.drain(..).partition(|t| t.is_finished());
        c.threads = running;
        for t in done {
            let _ = t.join();
        }
        if c.open.len() >= self.max_clients {
            drop(c);
            info!(
                max_clients = self.max_clients,
                "API client refused: too many clients"
            );
            let r = Reply::err(
                None,
                ErrorKind::Busy,
                format!("too many clients (max {})", self.max_clients),
            );
            let _ = stream.set_write_timeout(Some(self.timeouts.write));
            let _ = (&stream).write_all(r.to_line().as_bytes());
            return;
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
        c.open.insert(id, clone);
        let me = Arc::clone(self);
        let spawned = std::thread::Builder::new()
            .name(format!("proxgrip-api-{id}"))
            .stack_size(crate::daemon::runtime::SERVICE_STACK)
            .spawn(move || me.client(id, stream));
        match spawned {
            Ok(h) => {
                c.threads.push(h);
                debug!(conn = id, clients = c.open.len(), "API client connected");
            }
            Err(e) => {
                c.open.remove(&id);
                warn!(conn = id, error = %e, "API client dropped: cannot start its thread");
            }
        }
    }

    fn client(&self, id: u64, stream: UnixStream) {
        if let Err(e) = self.converse(id, &stream) {
            debug!(conn = id, error = %e, "API client connection ended");
        }
        self.conns().open.remove(&id);
    }

    /// Serves one connection until EOF, error, idle timeout or an oversize line.
    fn converse(&self, id: u64, stream: &UnixStream) -> io::Result<()> {
        stream.set_read_timeout(Some(self.timeouts.idle))?;
        stream.set_write_timeout(Some(self.timeouts.write))?;
        let cap = (self.max_request_bytes + 1).min(64 * 1024);
        let mut reader = BufReader::with_capacity(cap, stream);
        let mut writer = stream;
        let mut line = Vec::with_capacity(cap);
        loop {
            let r = match read_line_bounded(&mut reader, &mut line, self.max_request_bytes) {
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                    ) =>
                {
                    debug!(conn = id, idle = ?self.timeouts.idle, "API client idle, disconnected");
                    return Ok(());
                }
                r => r?,
            };
            match r {
                LineRead::Eof => {
                    debug!(conn = id, partial = !line.is_empty(), "API client closed");
                    return Ok(());
                }
                LineRead::TooLong => {
                    info!(
                        conn = id,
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
                    let reply = self.handle(id, &line);
                    writer.write_all(reply.to_line().as_bytes())?;
                }
            }
        }
    }

    fn handle(&self, conn: u64, line: &[u8]) -> Reply {
        let (id, req) = match protocol::parse_request(line) {
            Ok(r) => r,
            Err(b) => {
                info!(conn, id = ?b.id, reason = %b.message, "API bad request");
                return Reply::err(b.id, ErrorKind::BadRequest, b.message);
            }
        };
        let cmd = match req {
            Request::Ping {} => {
                debug!(conn, id, "API ping");
                return Reply::ok(
                    id,
                    json!({"pong": true, "version": env!("CARGO_PKG_VERSION")}),
                );
            }
            Request::Status {} => {
                debug!(conn, id, "API status");
                let view = StatusView::from(&self.backend.snapshot());
                // Infallible: string keys only; non-finite numbers become null.
                let v = serde_json::to_value(view).expect("StatusView serializes");
                return Reply::ok(id, v);
            }
            Request::Stats {} => {
                debug!(conn, id, "API stats");
                return Reply::ok(id, self.backend.stats());
            }
            Request::Grasp { f_d, d_pd } => Command::Grasp { f_d, d_pd },
            Request::Release {} => Command::Release,
            Request::Stop {} => Command::Stop,
            Request::Estop {} => Command::EStop,
            Request::Clear {} => Command::ClearFault,
            Request::SetGains { f_d, d_pd } => Command::SetGains { f_d, d_pd },
        };
        match self.backend.command(cmd) {
            Ok(()) => {
                info!(conn, id, cmd = req.name(), ?cmd, "API command accepted");
                Reply::ok(id, protocol::accepted())
            }
            Err(e) => {
                let kind = ErrorKind::from(&e);
                info!(conn, id, cmd = req.name(), %kind, reason = %e, "API command rejected");
                Reply::err(id, kind, e.to_string())
            }
        }
    }
}
