//! The live view: a Foxglove WebSocket server (protocol `foxglove.websocket.v1`,
//! also accepted under the SDK's subprotocol name `foxglove.sdk.v1`) on its
//! own thread, on `tungstenite` (synchronous; no async runtime in the daemon).
//!
//! The housekeeping thread hands it encoded messages through a bounded
//! channel ([`LiveServer::send`] never blocks: a full channel is counted).
//! Each client's socket is non-blocking with a bounded write buffer; a client
//! that does not keep up is dropped and counted. Only messages some client is
//! subscribed to are encoded at all ([`LiveServer::wants`]).
//!
//! Implemented: serverInfo, advertise (all channels at connect), subscribe,
//! unsubscribe, and binary Message Data (opcode 1). Nothing a client sends
//! can change the daemon: no capabilities are advertised.

use super::schema::Topic;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;
use tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tungstenite::http::{HeaderValue, StatusCode};
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

/// Subprotocols served, preferred first.
pub const SUBPROTOCOLS: [&str; 2] = ["foxglove.sdk.v1", "foxglove.websocket.v1"];
/// Messages queued between housekeeping and the server thread.
const QUEUE: usize = 4096;
/// Handshake read/write timeout: a client that stalls its handshake holds the
/// server thread at most this long.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_millis(500);

/// Settings of [`LiveServer::start`].
#[derive(Debug, Clone, PartialEq)]
pub struct LiveOptions {
    /// Address to listen on (`127.0.0.1:8765`; port 0 picks one).
    pub listen: SocketAddr,
    /// Clients at once; more are refused (counted).
    pub max_clients: usize,
    /// Bytes a client may fall behind before it is dropped.
    pub client_buffer: usize,
}

/// Counters of the live server (shared with the API's `stats`).
#[derive(Debug, Default)]
pub struct LiveCounters {
    /// Clients that completed the handshake.
    pub connected: AtomicU64,
    /// Clients connected now.
    pub clients: AtomicU64,
    /// Clients dropped because they fell behind.
    pub slow_dropped: AtomicU64,
    /// Connections refused (too many clients, failed handshake, no Foxglove subprotocol).
    pub refused: AtomicU64,
    /// Messages sent (to all clients).
    pub sent: AtomicU64,
    /// Messages dropped because the server thread fell behind.
    pub queue_full: AtomicU64,
}

struct Outgoing {
    topic: Topic,
    log_time: u64,
    payload: Vec<u8>,
}

/// The running server.
pub struct LiveServer {
    tx: SyncSender<Outgoing>,
    subscribed: Arc<[AtomicU32; Topic::DAEMON.len()]>,
    counters: Arc<LiveCounters>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    addr: SocketAddr,
}

fn index(t: Topic) -> Option<usize> {
    Topic::DAEMON.iter().position(|&d| d == t)
}

impl LiveServer {
    /// Binds and starts the server thread.
    pub fn start(opts: &LiveOptions) -> std::io::Result<LiveServer> {
        let listener = TcpListener::bind(opts.listen)?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let (tx, rx) = sync_channel(QUEUE);
        let subscribed = Arc::new(std::array::from_fn(|_| AtomicU32::new(0)));
        let counters = Arc::new(LiveCounters::default());
        let stop = Arc::new(AtomicBool::new(false));
        let mut server = Server {
            listener,
            rx,
            clients: Vec::new(),
            subscribed: subscribed.clone(),
            counters: counters.clone(),
            opts: opts.clone(),
            next_client: 0,
        };
        let s = stop.clone();
        let thread = std::thread::Builder::new()
            .name("proxgrip-live".into())
            .stack_size(crate::rt::SERVICE_STACK)
            .spawn(move || server.run(&s))?;
        tracing::info!(url = %format!("ws://{addr}"), "live view (Foxglove WebSocket) listening");
        Ok(LiveServer {
            tx,
            subscribed,
            counters,
            stop,
            thread: Some(thread),
            addr,
        })
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Whether any client is subscribed to `topic` (else do not encode it).
    pub fn wants(&self, topic: Topic) -> bool {
        index(topic).is_some_and(|i| self.subscribed[i].load(Ordering::Relaxed) > 0)
    }

    /// Queues a message for the subscribed clients; never blocks.
    pub fn send(&self, topic: Topic, log_time: u64, payload: Vec<u8>) {
        let m = Outgoing {
            topic,
            log_time,
            payload,
        };
        if let Err(TrySendError::Full(_)) = self.tx.try_send(m) {
            self.counters.queue_full.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// The counters.
    pub fn counters(&self) -> Arc<LiveCounters> {
        self.counters.clone()
    }

    /// Stops the server thread and closes every connection.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for LiveServer {
    fn drop(&mut self) {
        self.shutdown();
    }
}

struct Client {
    id: u64,
    ws: WebSocket<TcpStream>,
    /// (subscription id, channel index)
    subs: Vec<(u32, usize)>,
    peer: SocketAddr,
}

struct Server {
    listener: TcpListener,
    rx: Receiver<Outgoing>,
    clients: Vec<Client>,
    subscribed: Arc<[AtomicU32; Topic::DAEMON.len()]>,
    counters: Arc<LiveCounters>,
    opts: LiveOptions,
    next_client: u64,
}

/// Picks the Foxglove subprotocol the client offers, if any.
fn negotiate(req: &Request) -> Option<&'static str> {
    let offered: Vec<String> = req
        .headers()
        .get_all("sec-websocket-protocol")
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(',').map(|s| s.trim().to_string()))
        .collect();
    SUBPROTOCOLS
        .into_iter()
        .find(|p| offered.iter().any(|o| o == p))
}

fn server_info() -> String {
    serde_json::json!({
        "op": "serverInfo", "name": "proxgripd", "capabilities": [], "supportedEncodings": [],
        "metadata": {"version": env!("CARGO_PKG_VERSION")},
        "sessionId": format!("{}", std::process::id()),
    })
    .to_string()
}

fn advertise() -> String {
    let channels: Vec<_> = Topic::DAEMON
        .iter()
        .enumerate()
        .map(|(i, t)| {
            serde_json::json!({"id": i + 1, "topic": t.topic(), "encoding": "json",
                "schemaName": t.schema_name(), "schema": t.schema(), "schemaEncoding": "jsonschema"})
        })
        .collect();
    serde_json::json!({"op": "advertise", "channels": channels}).to_string()
}

impl Server {
    fn run(&mut self, stop: &AtomicBool) {
        while !stop.load(Ordering::Relaxed) {
            self.accept();
            self.read_clients();
            // Wait for data a little (the thread's only sleep), then forward all queued.
            match self.rx.recv_timeout(Duration::from_millis(5)) {
                Ok(m) => {
                    self.forward(&m);
                    while let Ok(m) = self.rx.try_recv() {
                        self.forward(&m);
                    }
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
            self.flush_clients();
        }
        for c in &mut self.clients {
            let _ = c.ws.close(None);
            let _ = c.ws.flush();
        }
        self.clients.clear();
        self.publish_subscriptions();
    }

    fn accept(&mut self) {
        loop {
            let (stream, peer) = match self.listener.accept() {
                Ok(s) => s,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return,
                Err(e) => {
                    tracing::warn!(error = %e, "live view: accept failed");
                    return;
                }
            };
            if self.clients.len() >= self.opts.max_clients {
                self.counters.refused.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(%peer, max = self.opts.max_clients, "live view: too many clients, refused");
                continue;
            }
            match self.handshake(stream) {
                Ok(ws) => {
                    self.next_client += 1;
                    let mut c = Client {
                        id: self.next_client,
                        ws,
                        subs: Vec::new(),
                        peer,
                    };
                    let hello =
                        c.ws.send(Message::text(server_info()))
                            .and_then(|_| c.ws.send(Message::text(advertise())));
                    if let Err(e) = hello.or_else(ok_if_would_block) {
                        self.counters.refused.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(%peer, error = %e, "live view: client lost during hello");
                        continue;
                    }
                    self.counters.connected.fetch_add(1, Ordering::Relaxed);
                    tracing::info!(%peer, client = c.id, "live view: client connected");
                    self.clients.push(c);
                    self.counters
                        .clients
                        .store(self.clients.len() as u64, Ordering::Relaxed);
                }
                Err(why) => {
                    self.counters.refused.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(%peer, error = %why, "live view: handshake refused");
                }
            }
        }
    }

    fn handshake(&self, stream: TcpStream) -> Result<WebSocket<TcpStream>, String> {
        let io = |e: std::io::Error| e.to_string();
        stream.set_nonblocking(false).map_err(io)?;
        stream
            .set_read_timeout(Some(HANDSHAKE_TIMEOUT))
            .map_err(io)?;
        stream
            .set_write_timeout(Some(HANDSHAKE_TIMEOUT))
            .map_err(io)?;
        let _ = stream.set_nodelay(true);
        let cb = |req: &Request, mut resp: Response| -> Result<Response, ErrorResponse> {
            match negotiate(req) {
                Some(p) => {
                    resp.headers_mut()
                        .insert("sec-websocket-protocol", HeaderValue::from_static(p));
                    Ok(resp)
                }
                None => {
                    let mut e = ErrorResponse::new(Some(format!(
                        "subprotocol required: one of {}",
                        SUBPROTOCOLS.join(", ")
                    )));
                    *e.status_mut() = StatusCode::BAD_REQUEST;
                    Err(e)
                }
            }
        };
        let cfg = WebSocketConfig::default()
            .write_buffer_size(64 << 10)
            .max_write_buffer_size(self.opts.client_buffer.max(128 << 10))
            .max_message_size(Some(1 << 20))
            .max_frame_size(Some(1 << 20));
        let ws = tungstenite::accept_hdr_with_config(stream, cb, Some(cfg))
            .map_err(|e| e.to_string())?;
        ws.get_ref().set_nonblocking(true).map_err(io)?;
        Ok(ws)
    }

    fn read_clients(&mut self) {
        let mut changed = false;
        let mut gone = Vec::new();
        for (k, c) in self.clients.iter_mut().enumerate() {
            loop {
                match c.ws.read() {
                    Ok(Message::Text(t)) => changed |= handle_op(c, t.as_str()),
                    Ok(Message::Close(_)) => {
                        gone.push((k, "closed by client"));
                        break;
                    }
                    Ok(_) => {}
                    Err(tungstenite::Error::Io(e))
                        if e.kind() == std::io::ErrorKind::WouldBlock =>
                    {
                        break
                    }
                    Err(_) => {
                        gone.push((k, "connection lost"));
                        break;
                    }
                }
            }
        }
        changed |= !gone.is_empty();
        self.remove(gone, false);
        if changed {
            self.publish_subscriptions();
        }
    }

    fn remove(&mut self, mut gone: Vec<(usize, &'static str)>, slow: bool) {
        gone.sort_by_key(|g| std::cmp::Reverse(g.0));
        gone.dedup_by_key(|g| g.0);
        for (k, why) in gone {
            let c = self.clients.swap_remove(k);
            if slow {
                self.counters.slow_dropped.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(peer = %c.peer, client = c.id, "live view: client too slow, dropped");
            } else {
                tracing::info!(peer = %c.peer, client = c.id, why, "live view: client gone");
            }
        }
        self.counters
            .clients
            .store(self.clients.len() as u64, Ordering::Relaxed);
    }

    fn publish_subscriptions(&self) {
        for (i, n) in self.subscribed.iter().enumerate() {
            let count = self
                .clients
                .iter()
                .flat_map(|c| c.subs.iter())
                .filter(|s| s.1 == i)
                .count();
            n.store(count as u32, Ordering::Relaxed);
        }
    }

    fn forward(&mut self, m: &Outgoing) {
        let Some(ch) = index(m.topic) else { return };
        // (client index, dropped for being slow rather than lost)
        let mut gone: Vec<(usize, bool)> = Vec::new();
        for (k, c) in self.clients.iter_mut().enumerate() {
            for &(sub, _) in c.subs.iter().filter(|s| s.1 == ch) {
                let mut b = Vec::with_capacity(13 + m.payload.len());
                b.push(1u8); // Message Data
                b.extend_from_slice(&sub.to_le_bytes());
                b.extend_from_slice(&m.log_time.to_le_bytes());
                b.extend_from_slice(&m.payload);
                match c.ws.write(Message::binary(b)).or_else(ok_if_would_block) {
                    Ok(()) => {
                        self.counters.sent.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(e) => {
                        gone.push((k, matches!(e, tungstenite::Error::WriteBufferFull(_))));
                        break;
                    }
                }
            }
        }
        if !gone.is_empty() {
            // Highest index first, so swap_remove keeps the others valid.
            gone.sort_by_key(|g| std::cmp::Reverse(g.0));
            for (k, slow) in gone {
                self.remove(vec![(k, "connection lost")], slow);
            }
            self.publish_subscriptions();
        }
    }

    fn flush_clients(&mut self) {
        let mut gone = Vec::new();
        for (k, c) in self.clients.iter_mut().enumerate() {
            if let Err(e) = c.ws.flush().or_else(ok_if_would_block) {
                let _ = e;
                gone.push((k, "connection lost"));
            }
        }
        if !gone.is_empty() {
            self.remove(gone, false);
            self.publish_subscriptions();
        }
    }
}

fn ok_if_would_block(e: tungstenite::Error) -> tungstenite::Result<()> {
    match e {
        tungstenite::Error::Io(io) if io.kind() == std::io::ErrorKind::WouldBlock => Ok(()),
        e => Err(e),
    }
}

/// Applies a client's JSON op; returns whether subscriptions changed.
fn handle_op(c: &mut Client, text: &str) -> bool {
    let Ok(v) = serde_json::from_str::<serde_json::Value>(text) else {
        return false;
    };
    match v["op"].as_str() {
        Some("subscribe") => {
            for s in v["subscriptions"].as_array().into_iter().flatten() {
                let (Some(id), Some(ch)) = (s["id"].as_u64(), s["channelId"].as_u64()) else {
                    continue;
                };
                let Ok(id) = u32::try_from(id) else { continue };
                // Channel ids are 1-based positions in Topic::DAEMON.
                let Some(idx) = (ch as usize)
                    .checked_sub(1)
                    .filter(|&i| i < Topic::DAEMON.len())
                else {
                    continue;
                };
                if !c.subs.iter().any(|s| s.0 == id) {
                    c.subs.push((id, idx));
                }
            }
            true
        }
        Some("unsubscribe") => {
            for id in v["subscriptionIds"].as_array().into_iter().flatten() {
                if let Some(id) = id.as_u64() {
                    c.subs.retain(|s| u64::from(s.0) != id);
                }
            }
            true
        }
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    fn start(buffer: usize) -> LiveServer {
        LiveServer::start(&LiveOptions {
            listen: "127.0.0.1:0".parse().unwrap(),
            max_clients: 2,
            client_buffer: buffer,
        })
        .unwrap()
    }

    fn connect(addr: SocketAddr, proto: &str) -> tungstenite::Result<WebSocket<TcpStream>> {
        use tungstenite::client::IntoClientRequest;
        let mut req = format!("ws://{addr}/").into_client_request()?;
        req.headers_mut().insert(
            "sec-websocket-protocol",
            HeaderValue::from_str(proto).unwrap(),
        );
        let s = TcpStream::connect(addr)?;
        s.set_read_timeout(Some(Duration::from_secs(5)))?;
        tungstenite::client(req, s)
            .map(|(ws, _)| ws)
            .map_err(|e| match e {
                tungstenite::HandshakeError::Failure(e) => e,
                tungstenite::HandshakeError::Interrupted(_) => tungstenite::Error::ConnectionClosed,
            })
    }

    fn text(ws: &mut WebSocket<TcpStream>) -> serde_json::Value {
        match ws.read().unwrap() {
            Message::Text(t) => serde_json::from_str(t.as_str()).unwrap(),
            m => panic!("expected text, got {m:?}"),
        }
    }

    fn wait(what: &str, f: impl Fn() -> bool) {
        let t0 = Instant::now();
        while !f() {
            assert!(t0.elapsed() < Duration::from_secs(5), "timed out: {what}");
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    #[test]
    fn subscribe_and_receive_message_data() {
        let srv = start(1 << 20);
        let mut ws = connect(srv.local_addr(), "foxglove.websocket.v1").unwrap();
        assert_eq!(text(&mut ws)["op"], "serverInfo");
        let adv = text(&mut ws);
        assert_eq!(
            adv["channels"].as_array().unwrap().len(),
            Topic::DAEMON.len()
        );
        assert_eq!(adv["channels"][0]["topic"], "/proxgrip/fingers");
        assert!(!srv.wants(Topic::Fingers));
        ws.send(Message::text(
            r#"{"op":"subscribe","subscriptions":[{"id":7,"channelId":1}]}"#,
        ))
        .unwrap();
        wait("subscription seen", || srv.wants(Topic::Fingers));
        assert!(!srv.wants(Topic::Controller));
        srv.send(Topic::Fingers, 42, br#"{"x":[1,2]}"#.to_vec());
        let Message::Binary(b) = ws.read().unwrap() else {
            panic!("binary expected")
        };
        assert_eq!(b[0], 1);
        assert_eq!(u32::from_le_bytes(b[1..5].try_into().unwrap()), 7);
        assert_eq!(u64::from_le_bytes(b[5..13].try_into().unwrap()), 42);
        assert_eq!(&b[13..], br#"{"x":[1,2]}"#);
        ws.send(Message::text(
            r#"{"op":"unsubscribe","subscriptionIds":[7]}"#,
        ))
        .unwrap();
        wait("unsubscribed", || !srv.wants(Topic::Fingers));
    }

    #[test]
    fn sdk_subprotocol_accepted_and_others_refused() {
        let srv = start(1 << 20);
        let ws = connect(srv.local_addr(), "foxglove.sdk.v1");
        assert!(ws.is_ok());
        assert!(connect(srv.local_addr(), "chat").is_err());
        wait("refusal counted", || {
            srv.counters().refused.load(Ordering::Relaxed) == 1
        });
    }

    #[test]
    fn a_client_that_does_not_read_is_dropped_and_counted() {
        let srv = start(128 << 10);
        let mut ws = connect(srv.local_addr(), "foxglove.websocket.v1").unwrap();
        let _ = (text(&mut ws), text(&mut ws));
        ws.send(Message::text(
            r#"{"op":"subscribe","subscriptions":[{"id":1,"channelId":1}]}"#,
        ))
        .unwrap();
        wait("subscribed", || srv.wants(Topic::Fingers));
        // Never read again: the kernel buffers fill, then the bounded write buffer.
        let t0 = Instant::now();
        while srv.counters().slow_dropped.load(Ordering::Relaxed) == 0 {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "slow client never dropped"
            );
            srv.send(Topic::Fingers, 1, vec![b'x'; 16 << 10]);
            std::thread::sleep(Duration::from_micros(200));
        }
        wait("client gone", || !srv.wants(Topic::Fingers));
        assert_eq!(srv.counters().clients.load(Ordering::Relaxed), 0);
    }
}
