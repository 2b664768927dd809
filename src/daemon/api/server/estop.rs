//! The e-stop socket: one thread multiplexing short-lived connections with
//! `poll`, so a client that holds one cannot delay another.

use std::io::{self, Read};
use std::os::fd::AsRawFd;
use std::os::unix::net::{UnixListener, UnixStream};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tracing::{debug, warn};

use crate::daemon::api::peer::Peer;
use crate::daemon::api::protocol::{self, ErrorKind, Reply, Request};

use super::conn::reply_nonblocking;
use super::limits::bump;
use super::Shared;

/// Most e-stop socket connections waiting for their line at once; a new
/// one pushes out the oldest (a real e-stop writes right after connecting).
pub(super) const ESTOP_MAX_PENDING: usize = 64;
/// Longest line on the e-stop socket [bytes].
pub(super) const ESTOP_MAX_LINE: usize = 256;
/// Connections the e-stop thread accepts before it reads again.
pub(super) const ESTOP_ACCEPTS_PER_ROUND: usize = 16;

/// One connection on the e-stop socket, waiting for its line.
pub(super) struct EstopConn {
    /// Connection number in the logs (its own sequence, from 1).
    id: u64,
    stream: UnixStream,
    peer: Peer,
    buf: Vec<u8>,
    deadline: Instant,
}

impl Shared {
    /// One thread, `poll` over the listener and every pending connection:
    /// each connection gets `timeouts.estop` to deliver one line, and one
    /// that sends nothing delays nobody.
    pub(super) fn estop_loop(self: Arc<Self>, listener: UnixListener, wake: UnixStream) {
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

    pub(super) fn estop_accept(&self, stream: UnixStream, id: u64, pending: &mut Vec<EstopConn>) {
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
    pub(super) fn estop_give_up(&self, c: &mut EstopConn) {
        if self.estop_read(c) {
            bump(&self.counters.estop_socket_dropped);
        }
    }

    /// Reads what `c` has sent; serves its line when complete. Returns
    /// whether to keep waiting for more.
    pub(super) fn estop_read(&self, c: &mut EstopConn) -> bool {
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

    pub(super) fn estop_line(&self, conn: u64, peer: &Peer, line: &[u8]) -> Reply {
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
