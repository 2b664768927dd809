//! A blocking client: connect, send a request, read its reply line, with
//! timeouts. For `proxgripctl`, the tests and the HIL suite.

use std::io::{self, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde_json::Value;

use super::protocol::{read_line_bounded, ErrorKind, LineRead, Reply, Request};

/// Longest reply line the client accepts [bytes].
pub const MAX_REPLY_BYTES: usize = 1 << 20;

/// How long [`ApiClient::estop`] gives the e-stop socket before it tries
/// the main socket (the daemon answers there at once or not at all).
pub const ESTOP_SOCKET_TIMEOUT: Duration = Duration::from_secs(2);

/// Pause of [`ApiClient::estop`] before it tries both sockets again.
const ESTOP_RETRY: Duration = Duration::from_millis(20);

/// The least time left for which [`ApiClient::estop`] starts another round.
const ESTOP_MIN_ATTEMPT: Duration = Duration::from_millis(50);

/// Time kept back from a command's `timeout_ms` for the way to the daemon
/// and the verdict's way back (at most half the client's timeout): the
/// daemon refuses the command `expired` before this client gives up, so it
/// hears the verdict, and a command it stopped waiting for never runs.
pub const REPLY_MARGIN: Duration = Duration::from_millis(100);

/// The `timeout_ms` a client waiting `timeout` for the reply sends (whole
/// milliseconds, rounded down): `timeout` less [`REPLY_MARGIN`].
pub fn command_timeout_ms(timeout: Duration) -> u64 {
    let t = timeout.saturating_sub(REPLY_MARGIN.min(timeout / 2));
    u64::try_from(t.as_millis()).unwrap_or(u64::MAX)
}

/// Why a request did not produce a result.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The socket could not be connected.
    #[error("cannot connect to {path}: {source}")]
    Connect {
        /// Socket path.
        path: PathBuf,
        /// OS error.
        source: io::Error,
    },
    /// No reply within the timeout.
    #[error("no reply from {path} within {after:?}")]
    Timeout {
        /// Socket path.
        path: PathBuf,
        /// The timeout that fired.
        after: Duration,
    },
    /// Reading or writing the socket failed.
    #[error("I/O error on {path}: {source}")]
    Io {
        /// Socket path.
        path: PathBuf,
        /// OS error.
        source: io::Error,
    },
    /// The daemon closed the connection without a reply.
    #[error("{path}: the daemon closed the connection")]
    Closed {
        /// Socket path.
        path: PathBuf,
    },
    /// The reply was not a valid reply line.
    #[error("{path}: bad reply: {message}")]
    BadReply {
        /// Socket path.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// Neither socket confirmed the e-stop within the timeout. One that was
    /// sent may still be taken late: check `status` before a `clear`.
    #[error("e-stop not confirmed (a request that was sent may still be taken: check `status` before `clear`); e-stop socket: {estop_socket}; main socket: {main_socket}")]
    EStopNotConfirmed {
        /// The last failure on the e-stop socket.
        estop_socket: Box<ClientError>,
        /// The last failure on the main socket.
        main_socket: Box<ClientError>,
    },
    /// The daemon refused the request.
    #[error("{kind}: {message}")]
    Refused {
        /// Error class.
        kind: ErrorKind,
        /// The daemon's reason.
        message: String,
    },
}

/// An e-stop the daemon confirmed ([`ApiClient::estop`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EStopConfirmed {
    /// The socket that confirmed it.
    pub via: PathBuf,
    /// Whether the daemon's latch file has it (`persisted`); `None` when the
    /// reply does not say (no latch file configured, or an older daemon).
    pub persisted: Option<bool>,
    /// Why it could not be persisted (`persist_error`).
    pub persist_error: Option<String>,
}

impl EStopConfirmed {
    fn from_result(via: &Path, r: &Value) -> Self {
        Self {
            via: via.to_path_buf(),
            persisted: r["persisted"].as_bool(),
            persist_error: r["persist_error"].as_str().map(str::to_string),
        }
    }

    /// The reason when the e-stop is in effect but not persisted (a restart
    /// of the daemon would come up without it).
    pub fn not_persisted(&self) -> Option<&str> {
        (self.persisted == Some(false))
            .then(|| self.persist_error.as_deref().unwrap_or("no reason given"))
    }
}

/// One connection to the control API.
pub struct ApiClient {
    path: PathBuf,
    stream: BufReader<UnixStream>,
    timeout: Duration,
    next_id: u64,
    line: Vec<u8>,
}

impl ApiClient {
    /// Connects; `timeout` bounds every later write and reply read.
    pub fn connect(path: impl AsRef<Path>, timeout: Duration) -> Result<Self, ClientError> {
        let path = path.as_ref().to_path_buf();
        let s = UnixStream::connect(&path).map_err(|source| ClientError::Connect {
            path: path.clone(),
            source,
        })?;
        let set = s
            .set_read_timeout(Some(timeout))
            .and_then(|()| s.set_write_timeout(Some(timeout)));
        if let Err(source) = set {
            return Err(ClientError::Io { path, source });
        }
        Ok(Self {
            path,
            stream: BufReader::new(s),
            timeout,
            next_id: 1,
            line: Vec::new(),
        })
    }

    /// The socket path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Emergency stop: on the e-stop socket `estop_path` first (its own
    /// thread in the daemon; hostile clients on the main socket cannot
    /// block it), then, if that cannot be reached or does not answer within
    /// [`ESTOP_SOCKET_TIMEOUT`] (and half of what is left of `timeout`), on
    /// the main socket `main_path`. While neither confirmed it and `timeout`
    /// has not passed, both are tried again (a stalled host, a full main
    /// socket). Returns the socket that confirmed it and whether the daemon
    /// persisted it (an e-stop that is in effect but not persisted is
    /// confirmed, not retried: the other socket shares the disk). A `forbidden` refusal
    /// is final (the main socket applies the same check), and so is finding
    /// neither socket listening.
    ///
    /// An e-stop has no deadline: a request that was sent but not answered
    /// may still be taken later (the safe direction), also after another
    /// attempt succeeded or after a `clear`.
    pub fn estop(
        estop_path: &Path,
        main_path: &Path,
        timeout: Duration,
    ) -> Result<EStopConfirmed, ClientError> {
        let end = Instant::now() + timeout;
        let left = || end.saturating_duration_since(Instant::now());
        let attempt = |path: &Path, t: Duration| {
            ApiClient::connect(path, t.max(Duration::from_millis(1)))
                .and_then(|mut c| c.request(&Request::Estop {}))
        };
        let forbidden = |e: &ClientError| {
            matches!(
                e,
                ClientError::Refused {
                    kind: ErrorKind::Forbidden,
                    ..
                }
            )
        };
        loop {
            // Half of what is left at most: the main socket gets its turn.
            let on_estop = match attempt(estop_path, (left() / 2).min(ESTOP_SOCKET_TIMEOUT)) {
                Ok(r) => return Ok(EStopConfirmed::from_result(estop_path, &r)),
                Err(e) if forbidden(&e) => return Err(e),
                Err(e) => e,
            };
            tracing::debug!(error = %on_estop, "e-stop socket failed; trying the main socket");
            let on_main = match attempt(main_path, left()) {
                Ok(r) => return Ok(EStopConfirmed::from_result(main_path, &r)),
                Err(e) if forbidden(&e) => return Err(e),
                Err(e) => e,
            };
            let nobody = matches!(on_estop, ClientError::Connect { .. })
                && matches!(on_main, ClientError::Connect { .. });
            if nobody {
                return Err(on_main); // nothing listens: retrying will not help
            }
            // No new round that could not wait for a reply (an attempt with
            // 1 ms left reports "no reply", not what the socket said).
            if left() < ESTOP_RETRY + ESTOP_MIN_ATTEMPT {
                return Err(ClientError::EStopNotConfirmed {
                    estop_socket: Box::new(on_estop),
                    main_socket: Box::new(on_main),
                });
            }
            tracing::debug!(error = %on_main, "main socket failed too; trying both again");
            std::thread::sleep(ESTOP_RETRY);
        }
    }

    /// Sends `req` and returns its `result`; a refusal is [`ClientError::Refused`].
    pub fn request(&mut self, req: &Request) -> Result<Value, ClientError> {
        let reply = self.send(req)?;
        match (reply.ok, reply.result, reply.error) {
            (true, r, _) => Ok(r.unwrap_or(Value::Null)),
            (false, _, Some(e)) => Err(ClientError::Refused {
                kind: e.kind,
                message: e.message,
            }),
            (false, _, None) => Err(self.bad("not ok, but no error".into())),
        }
    }

    /// Sends `req` with a fresh `id` and returns the whole reply. A reply
    /// with a null `id` is accepted (the daemon could not read ours). A
    /// command the loop executes carries this client's timeout
    /// ([`command_timeout_ms`]): the daemon refuses it once this client
    /// would have stopped waiting.
    pub fn send(&mut self, req: &Request) -> Result<Reply, ClientError> {
        let id = self.next_id;
        self.next_id += 1;
        let timeout_ms = req.has_deadline().then(|| command_timeout_ms(self.timeout));
        let mut line = req.to_line_with(Some(id), timeout_ms);
        line.push('\n');
        if let Err(e) = self.send_raw(line.as_bytes()) {
            // A refusal on connect (`busy`, `forbidden`) may have closed the
            // socket before our request: its reply is still there to read.
            return match self.read_reply() {
                Ok(r) if !r.ok => Ok(r),
                _ => Err(e),
            };
        }
        let reply = self.read_reply()?;
        match reply.id {
            Some(got) if got != id => Err(self.bad(format!("id {got}, expected {id}"))),
            _ => Ok(reply),
        }
    }

    /// Writes raw bytes (tests: malformed requests).
    pub fn send_raw(&mut self, bytes: &[u8]) -> Result<(), ClientError> {
        self.stream
            .get_mut()
            .write_all(bytes)
            .map_err(|e| self.io(e))
    }

    /// Reads one reply line.
    pub fn read_reply(&mut self) -> Result<Reply, ClientError> {
        let r = read_line_bounded(&mut self.stream, &mut self.line, MAX_REPLY_BYTES)
            .map_err(|e| self.io(e))?;
        match r {
            LineRead::Line => serde_json::from_slice(&self.line)
                .map_err(|e| self.bad(format!("{e}: {}", String::from_utf8_lossy(&self.line)))),
            LineRead::Eof => Err(ClientError::Closed {
                path: self.path.clone(),
            }),
            LineRead::TooLong => Err(self.bad(format!("longer than {MAX_REPLY_BYTES} bytes"))),
        }
    }

    fn io(&self, source: io::Error) -> ClientError {
        let path = self.path.clone();
        match source.kind() {
            io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut => ClientError::Timeout {
                path,
                after: self.timeout,
            },
            io::ErrorKind::ConnectionReset | io::ErrorKind::BrokenPipe => {
                ClientError::Closed { path }
            }
            _ => ClientError::Io { path, source },
        }
    }

    fn bad(&self, message: String) -> ClientError {
        ClientError::BadReply {
            path: self.path.clone(),
            message,
        }
    }
}
