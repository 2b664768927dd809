//! The main socket: admission (peer check, client bounds), one thread per
//! client, request deadlines and the request handling.

use std::io::{self, BufReader, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use tracing::{debug, info, warn};

use crate::daemon::api::peer::Peer;
use crate::daemon::api::protocol::{
    self, read_line_bounded_with, ErrorKind, LineRead, Reply, Request,
};
use crate::daemon::api::{BackendError, Persistence, StatusView, COMMAND_TIMEOUT};
use crate::daemon::Command;

use super::limits::bump;
use super::{spawn, Open, Shared};

/// Writes a short reply without ever blocking (refusals on the accept
/// paths; a fresh socket's buffer always has room for it).
pub(super) fn reply_nonblocking(stream: &UnixStream, r: &Reply) {
    let _ = stream.set_nonblocking(true);
    let _ = (&*stream).write_all(r.to_line().as_bytes());
}

impl Shared {
    pub(super) fn accept_loop(self: Arc<Self>, listener: UnixListener) {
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
    pub(super) fn check_peer(&self, stream: &UnixStream, socket: &'static str) -> Option<Peer> {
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

    pub(super) fn refuse_busy(&self, stream: &UnixStream, peer: &Peer, per_uid: bool) {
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

    pub(super) fn admit(self: &Arc<Self>, stream: UnixStream) {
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

    pub(super) fn client(&self, id: u64, peer: Peer, stream: UnixStream) {
        if let Err(e) = self.converse(id, &peer, &stream) {
            debug!(conn = id, uid = peer.uid, pid = peer.pid, error = %e, "API client connection ended");
        }
        self.conns().open.remove(&id);
    }

    /// Serves one connection until EOF, error, a deadline or an oversize line.
    pub(super) fn converse(&self, id: u64, peer: &Peer, stream: &UnixStream) -> io::Result<()> {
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

    pub(super) fn deadline_passed(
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

    pub(super) fn bad_request(&self, conn: u64, peer: &Peer, b: &protocol::BadRequest) -> Reply {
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
    pub(super) fn estop(
        &self,
        conn: u64,
        peer: &Peer,
        id: Option<u64>,
        via: &'static str,
    ) -> Reply {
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

    pub(super) fn verdict(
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
    pub(super) fn handle(&self, conn: u64, peer: &Peer, line: &[u8], received: Instant) -> Reply {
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
}
