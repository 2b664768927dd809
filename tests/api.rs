//! The control API end to end: a real server on a temporary socket, backed by
//! the real daemon core and the simulated gripper (`sim::inloop`) stepped by a
//! background thread in virtual time; raw lines, the client and `proxgripctl`.

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::fs::PermissionsExt;
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::Command as Proc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use proxgrip::config::{ApiConfig, Config};
use proxgrip::daemon::api::{
    ApiClient, ApiError, ApiServer, ApiTimeouts, Backend, BackendError, ClientError, ErrorKind,
    Reply, Request,
};
use proxgrip::daemon::{Command, Snapshot};
use proxgrip::sim::inloop::InLoop;
use serde_json::{json, Value};
use tempfile::TempDir;

const TIMEOUT: Duration = Duration::from_secs(10);

/// The in-loop simulator behind a mutex, stepped by a thread.
struct SimBackend {
    inner: Mutex<InLoop>,
    paused: AtomicBool,
}

impl Backend for SimBackend {
    fn command(&self, cmd: Command) -> Result<(), BackendError> {
        Ok(self.inner.lock().unwrap().command(cmd)?)
    }
    fn snapshot(&self) -> Snapshot {
        self.inner.lock().unwrap().core.snapshot()
    }
    fn stats(&self) -> Value {
        let l = self.inner.lock().unwrap();
        json!({"loop": {"ticks": l.core.counters().ticks, "virtual_ns": l.now_ns(),
                        "latency_ns": {"p50": 1000, "p99": 5000, "max": 9000}},
               "can": {"rx_frames": l.core.counters().rx_frames}})
    }
}

/// A server, its backend, the stepping thread and the temp dir.
struct Rig {
    dir: TempDir,
    backend: Arc<SimBackend>,
    server: Option<ApiServer>,
    stop: Arc<AtomicBool>,
    stepper: Option<JoinHandle<()>>,
}

impl Rig {
    fn new() -> Self {
        Self::with(|_| {}, ApiTimeouts::default())
    }

    fn with(tweak: impl FnOnce(&mut ApiConfig), timeouts: ApiTimeouts) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = Config::default();
        cfg.api.socket = dir.path().join("run/proxgripd.sock");
        tweak(&mut cfg.api);
        let backend = Arc::new(SimBackend {
            inner: Mutex::new(InLoop::new(&cfg)),
            paused: AtomicBool::new(false),
        });
        let stop = Arc::new(AtomicBool::new(false));
        let (b, s) = (Arc::clone(&backend), Arc::clone(&stop));
        // About 20 ms of virtual time per ms of real time.
        let stepper = std::thread::spawn(move || {
            while !s.load(Ordering::Relaxed) {
                if !b.paused.load(Ordering::Relaxed) {
                    let mut l = b.inner.lock().unwrap();
                    for _ in 0..20 {
                        l.step();
                    }
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        });
        let mut server =
            ApiServer::bind_with(&cfg.api, Arc::clone(&backend) as _, timeouts).unwrap();
        server.serve().unwrap();
        Self {
            dir,
            backend,
            server: Some(server),
            stop,
            stepper: Some(stepper),
        }
    }

    fn path(&self) -> PathBuf {
        self.dir.path().join("run/proxgripd.sock")
    }

    fn client(&self) -> ApiClient {
        ApiClient::connect(self.path(), TIMEOUT).unwrap()
    }

    fn raw(&self) -> Raw {
        Raw::new(&self.path())
    }

    fn server(&self) -> &ApiServer {
        self.server.as_ref().unwrap()
    }

    /// Polls status until `done` or panics after `secs` of real time.
    fn wait_for(&self, c: &mut ApiClient, secs: u64, done: impl Fn(&Value) -> bool) -> Value {
        let end = Instant::now() + Duration::from_secs(secs);
        loop {
            let v = c.request(&Request::Status {}).unwrap();
            if done(&v) {
                return v;
            }
            assert!(
                Instant::now() < end,
                "condition not reached; last status {v}"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    fn ready(&self, c: &mut ApiClient) {
        self.wait_for(c, 20, |v| v["ready"] == true);
    }
}

impl Drop for Rig {
    fn drop(&mut self) {
        if let Some(s) = self.server.take() {
            s.shutdown();
        }
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.stepper.take() {
            let _ = h.join();
        }
    }
}

/// A raw connection: bytes in, reply lines out.
struct Raw {
    r: BufReader<UnixStream>,
}

impl Raw {
    fn new(path: &Path) -> Self {
        let s = UnixStream::connect(path).unwrap();
        s.set_read_timeout(Some(TIMEOUT)).unwrap();
        Self {
            r: BufReader::new(s),
        }
    }
    fn send(&mut self, bytes: &[u8]) {
        self.r.get_mut().write_all(bytes).unwrap();
    }
    fn reply(&mut self) -> Reply {
        let mut line = String::new();
        assert!(
            self.r.read_line(&mut line).unwrap() > 0,
            "connection closed"
        );
        serde_json::from_str(&line).unwrap()
    }
    fn ask(&mut self, line: &str) -> Reply {
        self.send(format!("{line}\n").as_bytes());
        self.reply()
    }
    /// True if the server closed the connection (EOF or reset).
    fn closed(&mut self) -> bool {
        let mut b = [0u8; 64];
        matches!(self.r.read(&mut b), Ok(0) | Err(_))
    }
}

fn err_of(r: &Reply) -> (ErrorKind, &str) {
    assert!(!r.ok, "expected an error, got {r:?}");
    let e = r.error.as_ref().unwrap();
    (e.kind, &e.message)
}

#[test]
fn ping_echoes_id() {
    let rig = Rig::new();
    let mut raw = rig.raw();
    let r = raw.ask(r#"{"id":42,"cmd":"ping"}"#);
    assert!(r.ok);
    assert_eq!(r.id, Some(42));
    assert_eq!(r.result.unwrap()["pong"], true);
    let r = raw.ask(r#"{"cmd":"ping"}"#);
    assert_eq!((r.ok, r.id), (true, None));
}

#[test]
fn status_has_every_field() {
    let rig = Rig::new();
    let mut c = rig.client();
    rig.ready(&mut c);
    let v = c.request(&Request::Status {}).unwrap();
    assert_eq!(v["state"], "idle");
    assert!(v["fault"].is_null());
    assert_eq!(v["bus"], "error_active");
    assert!(v["t_ns"].as_u64().unwrap() > 1_000_000_000);
    for k in ["x", "v", "xi", "l", "u"] {
        assert_eq!(v[k].as_array().unwrap().len(), 2, "{k}");
    }
    assert!(v["x"][0].as_f64().unwrap() > v["x"][1].as_f64().unwrap());
    for k in ["k_i", "d_i", "f_pd"] {
        assert!(v[k].is_number(), "{k}");
    }
    assert!(v["gate"].is_boolean());
    let d = Config::default().control.deformation;
    assert_eq!(v["gains"]["f_d"], d.f_d);
    assert_eq!(v["gains"]["d_pd"], d.d_pd);
    assert!(v["grasp"].is_null());
    let c = &v["counters"];
    assert!(c["ticks"].as_u64().unwrap() > 0);
    assert!(c["decode"]["ok"].as_u64().unwrap() > 0);
    for k in [
        "rx_frames",
        "bad_frames",
        "foreign_master",
        "lost_frames",
        "force_clamped",
        "commands_ok",
        "commands_rejected",
        "clock_resyncs",
        "grasps",
    ] {
        assert!(c[k].is_u64(), "{k}");
    }
    let faults = c["faults"].as_object().unwrap();
    assert_eq!(faults.len(), proxgrip::daemon::FaultCode::ALL.len());
    assert_eq!(faults["estop"], 0);
}

#[test]
fn grasp_approaches_then_holds_then_releases() {
    let rig = Rig::new();
    let mut c = rig.client();
    rig.ready(&mut c);
    rig.backend.paused.store(true, Ordering::SeqCst);
    let r = c
        .request(&Request::Grasp {
            f_d: None,
            d_pd: None,
        })
        .unwrap();
    assert_eq!(r, json!({}));
    let v = c.request(&Request::Status {}).unwrap();
    assert_eq!(v["state"], "approaching");
    assert_eq!(v["counters"]["grasps"], 1);
    assert!(v["grasp"]["contact_s"].is_null());
    rig.backend.paused.store(false, Ordering::SeqCst);

    let v = rig.wait_for(&mut c, 60, |v| v["state"] != "approaching");
    assert_ne!(v["state"], "fault", "{v}");
    let v = rig.wait_for(&mut c, 60, |v| v["state"] == "holding");
    let g = &v["grasp"];
    let (contact, holding) = (
        g["contact_s"].as_f64().unwrap(),
        g["holding_s"].as_f64().unwrap(),
    );
    assert!(0.0 < contact && contact < holding, "{g}");
    assert!(g["k_i"].as_f64().unwrap() > 0.0);
    assert!(g["force"].as_f64().unwrap() > 0.0);
    assert!(g["width"].as_f64().unwrap() > 0.0);

    // A second grasp is refused in this state.
    let e = c
        .request(&Request::Grasp {
            f_d: None,
            d_pd: None,
        })
        .unwrap_err();
    assert!(
        matches!(e, ClientError::Refused { kind: ErrorKind::WrongState, ref message } if message.contains("holding")),
        "{e}"
    );
    c.request(&Request::Release {}).unwrap();
    rig.wait_for(&mut c, 60, |v| v["state"] == "idle");
}

#[test]
fn estop_latches_and_clear_unlatches() {
    let rig = Rig::new();
    let mut c = rig.client();
    rig.ready(&mut c);
    let e = c.request(&Request::Clear {}).unwrap_err();
    assert!(
        matches!(
            e,
            ClientError::Refused {
                kind: ErrorKind::WrongState,
                ..
            }
        ),
        "{e}"
    );
    c.request(&Request::Estop {}).unwrap();
    let v = c.request(&Request::Status {}).unwrap();
    assert_eq!(v["state"], "fault");
    assert_eq!(v["fault"]["code"], "estop");
    assert_eq!(v["fault"]["code_number"], 9);
    assert_eq!(v["counters"]["faults"]["estop"], 1);
    c.request(&Request::Clear {}).unwrap();
    assert_eq!(c.request(&Request::Status {}).unwrap()["state"], "idle");
}

#[test]
fn out_of_range_gain_is_refused_with_its_name() {
    let rig = Rig::new();
    rig.ready(&mut rig.client());
    let mut raw = rig.raw();
    let r = raw.ask(r#"{"id":1,"cmd":"set_gains","f_d":1e6}"#);
    let (kind, msg) = err_of(&r);
    assert_eq!(kind, ErrorKind::OutOfRange);
    assert!(msg.contains("f_d"), "{msg}");
    assert_eq!(r.id, Some(1));
    let r = raw.ask(r#"{"cmd":"grasp","d_pd":-1}"#);
    assert_eq!(err_of(&r).0, ErrorKind::OutOfRange);
    // A valid change is accepted and shows in status.
    assert!(raw.ask(r#"{"cmd":"set_gains","d_pd":123.5}"#).ok);
    let r = raw.ask(r#"{"cmd":"status"}"#);
    assert_eq!(r.result.unwrap()["gains"]["d_pd"], 123.5);
}

#[test]
fn bad_requests_name_the_problem_and_keep_the_connection() {
    let rig = Rig::new();
    let mut raw = rig.raw();
    let cases = [
        (r#"{"id":1,"cmd":"ping""#, "invalid JSON"),
        (r#"{"id":2,"cmd":"fly"}"#, "unknown variant `fly`"),
        (
            r#"{"id":3,"cmd":"ping","extra":1}"#,
            "unknown field `extra`",
        ),
        (r#"{"id":4,"cmd":"grasp","f_d":"hard"}"#, "invalid type"),
        (r#"{"id":5}"#, "missing field `cmd`"),
        (r#"{"id":"six","cmd":"ping"}"#, "`id`"),
        (r#"[1,2]"#, "object"),
    ];
    for (line, want) in cases {
        let r = raw.ask(line);
        let (kind, msg) = err_of(&r);
        assert_eq!(kind, ErrorKind::BadRequest, "{line}");
        assert!(msg.contains(want), "{line}: {msg}");
    }
    assert_eq!(raw.ask(r#"{"id":3,"cmd":"fly"}"#).id, Some(3));
    // Invalid UTF-8.
    raw.send(b"{\"cmd\":\"p\xff\xfeng\"}\n");
    let r = raw.reply();
    let (kind, msg) = err_of(&r);
    assert_eq!(kind, ErrorKind::BadRequest);
    assert!(msg.contains("UTF-8"), "{msg}");
    // Empty and blank lines are ignored; the connection still works.
    raw.send(b"\n  \r\n\t\n");
    let r = raw.ask(r#"{"id":9,"cmd":"ping"}"#);
    assert_eq!((r.ok, r.id), (true, Some(9)));
}

#[test]
fn oversize_line_is_refused_and_closed() {
    let rig = Rig::with(|a| a.max_request_bytes = 256, ApiTimeouts::default());
    let mut raw = rig.raw();
    // Exactly at the limit is fine.
    let ok = format!(
        r#"{{"cmd":"ping"{}}}"#,
        " ".repeat(256 - r#"{"cmd":"ping"}"#.len())
    );
    assert_eq!(ok.len(), 256);
    assert!(raw.ask(&ok).ok);
    let big = format!(r#"{{"cmd":"ping","pad":"{}"}}"#, "x".repeat(10_000));
    raw.send(format!("{big}\n").as_bytes());
    let r = raw.reply();
    assert_eq!(err_of(&r).0, ErrorKind::TooLarge);
    assert!(raw.closed());
    // The server keeps serving others.
    assert!(rig.raw().ask(r#"{"cmd":"ping"}"#).ok);
}

#[test]
fn many_clients_at_once() {
    let rig = Rig::new();
    let path = rig.path();
    let threads: Vec<_> = (0..8)
        .map(|t| {
            let path = path.clone();
            std::thread::spawn(move || {
                let mut c = ApiClient::connect(&path, TIMEOUT).unwrap();
                for i in 0..50 {
                    let req = if (t + i) % 2 == 0 {
                        Request::Ping {}
                    } else {
                        Request::Status {}
                    };
                    let r = c.send(&req).unwrap();
                    assert!(r.ok, "{r:?}");
                }
            })
        })
        .collect();
    for t in threads {
        t.join().unwrap();
    }
}

#[test]
fn half_request_then_disconnect_is_harmless() {
    let rig = Rig::new();
    {
        let mut s = UnixStream::connect(rig.path()).unwrap();
        s.write_all(br#"{"id":1,"cmd":"gra"#).unwrap();
    }
    {
        // And one that sends a request but leaves before the reply.
        let mut s = UnixStream::connect(rig.path()).unwrap();
        s.write_all(b"{\"cmd\":\"status\"}\n").unwrap();
    }
    assert!(rig.raw().ask(r#"{"cmd":"ping"}"#).ok);
    let end = Instant::now() + TIMEOUT;
    while rig.server().clients() > 0 {
        assert!(Instant::now() < end, "client threads left behind");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn clients_beyond_max_are_refused() {
    let rig = Rig::with(|a| a.max_clients = 2, ApiTimeouts::default());
    let mut a = rig.raw();
    let mut b = rig.raw();
    assert!(a.ask(r#"{"cmd":"ping"}"#).ok);
    assert!(b.ask(r#"{"cmd":"ping"}"#).ok);
    let mut c = rig.raw();
    let r = c.reply();
    let (kind, msg) = err_of(&r);
    assert_eq!(kind, ErrorKind::Busy);
    assert!(msg.contains('2'), "{msg}");
    assert!(c.closed());
    drop(b);
    let end = Instant::now() + TIMEOUT;
    while rig.server().clients() > 1 {
        assert!(Instant::now() < end);
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(rig.raw().ask(r#"{"cmd":"ping"}"#).ok);
    assert!(a.ask(r#"{"cmd":"ping"}"#).ok);
}

#[test]
fn idle_clients_are_disconnected() {
    let t = ApiTimeouts {
        idle: Duration::from_millis(200),
        ..ApiTimeouts::default()
    };
    let rig = Rig::with(|_| {}, t);
    let mut raw = rig.raw();
    assert!(raw.ask(r#"{"cmd":"ping"}"#).ok);
    let t0 = Instant::now();
    assert!(raw.closed());
    assert!(t0.elapsed() < Duration::from_secs(5));
}

#[test]
fn socket_mode_stale_socket_and_shutdown() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a/b/api.sock");
    let cfg = ApiConfig {
        socket: path.clone(),
        ..ApiConfig::default()
    };
    let backend = || Arc::new(Stub(BackendError::Timeout)) as Arc<dyn Backend>;
    // A stale socket (nobody listening) is replaced.
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    drop(std::os::unix::net::UnixListener::bind(&path).unwrap());
    let mut s = ApiServer::bind(&cfg, backend()).unwrap();
    s.serve().unwrap();
    let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o660);
    // A second daemon on the same socket is refused; the first keeps it.
    assert!(matches!(
        ApiServer::bind(&cfg, backend()),
        Err(ApiError::InUse { .. })
    ));
    // A connected, idle client does not hold up shutdown.
    let mut idle = Raw::new(&path);
    let t0 = Instant::now();
    s.shutdown();
    assert!(t0.elapsed() < Duration::from_secs(2));
    assert!(!path.exists());
    assert!(idle.closed());
    // Something that is not a socket is never removed.
    std::fs::write(&path, "keep me").unwrap();
    assert!(matches!(
        ApiServer::bind(&cfg, backend()),
        Err(ApiError::NotASocket { .. })
    ));
    assert_eq!(std::fs::read_to_string(&path).unwrap(), "keep me");
}

/// Refuses every command with one error.
struct Stub(BackendError);

impl Backend for Stub {
    fn command(&self, _: Command) -> Result<(), BackendError> {
        Err(self.0)
    }
    fn snapshot(&self) -> Snapshot {
        proxgrip::daemon::Core::new(&Config::default()).snapshot()
    }
    fn stats(&self) -> Value {
        Value::Null
    }
}

#[test]
fn backend_errors_map_to_kinds() {
    for (e, kind) in [
        (BackendError::Timeout, ErrorKind::Timeout),
        (BackendError::ShuttingDown, ErrorKind::ShuttingDown),
        (
            BackendError::Rejected(proxgrip::daemon::CommandError::NotReady),
            ErrorKind::NotReady,
        ),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let cfg = ApiConfig {
            socket: dir.path().join("s"),
            ..ApiConfig::default()
        };
        let mut s = ApiServer::bind(&cfg, Arc::new(Stub(e))).unwrap();
        s.serve().unwrap();
        let r = Raw::new(&cfg.socket).ask(r#"{"cmd":"stop"}"#);
        assert_eq!(err_of(&r).0, kind);
        assert_eq!(r.error.unwrap().message, e.to_string());
    }
}

// ---- proxgripctl ----

fn ctl(args: &[&str]) -> (i32, String, String) {
    let out = Proc::new(env!("CARGO_BIN_EXE_proxgripctl"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn ctl_check_config() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.toml");
    std::fs::write(&good, "[api]\nmax_clients = 4\n").unwrap();
    let (code, out, _) = ctl(&["check-config", good.to_str().unwrap()]);
    assert_eq!(code, 0);
    assert_eq!(out.trim(), format!("OK: {}", good.display()));

    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "# proxgrip\n\n[api]\nmax_clients = 0\n").unwrap();
    let (code, _, err) = ctl(&["check-config", bad.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(err.contains("api.max_clients"), "{err}");
    assert!(err.contains("bad.toml:4:"), "{err}");

    let typo = dir.path().join("typo.toml");
    std::fs::write(&typo, "[api]\nmax_clientz = 3\n").unwrap();
    let (code, _, err) = ctl(&["check-config", typo.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(
        err.contains("max_clientz") && err.contains("line 2"),
        "{err}"
    );
}

#[test]
fn ctl_talks_to_the_daemon() {
    let rig = Rig::new();
    let mut c = rig.client();
    rig.ready(&mut c);
    let sock = rig.path();
    let sock = sock.to_str().unwrap();

    let (code, out, err) = ctl(&["--socket", sock, "status"]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("state      idle (ready"), "{out}");
    assert!(out.contains("faults     none"), "{out}");

    let (code, out, _) = ctl(&["--socket", sock, "status", "--json"]);
    assert_eq!(code, 0);
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["state"], "idle");

    let (code, out, _) = ctl(&["--socket", sock, "stats"]);
    assert_eq!(code, 0);
    assert!(
        out.contains("loop:") && out.contains("  latency_ns:"),
        "{out}"
    );

    // The socket path can come from the configuration file.
    let cfg = rig.dir.path().join("proxgrip.toml");
    std::fs::write(&cfg, format!("[api]\nsocket = \"{sock}\"\n")).unwrap();
    let (code, out, _) = ctl(&["--config", cfg.to_str().unwrap(), "watch", "--count", "2"]);
    assert_eq!(code, 0);
    assert_eq!(out.lines().count(), 2, "{out}");

    // Refused: exit 1 with kind and message.
    let (code, _, err) = ctl(&["--socket", sock, "clear"]);
    assert_eq!(code, 1);
    assert!(err.contains("wrong_state") && err.contains("idle"), "{err}");
    let (code, _, err) = ctl(&["--socket", sock, "grasp", "--f-d", "1e9"]);
    assert_eq!(code, 1);
    assert!(err.contains("out_of_range"), "{err}");

    let (code, out, err) = ctl(&["--socket", sock, "grasp", "--wait", "--wait-timeout", "60"]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.starts_with("holding: contact "), "{out}");
    assert!(out.contains("K_i") && out.contains("sinkage"), "{out}");

    // No daemon: exit 3, the path and a hint.
    let gone = rig.dir.path().join("nothing.sock");
    let (code, _, err) = ctl(&["--socket", gone.to_str().unwrap(), "status"]);
    assert_eq!(code, 3);
    assert!(
        err.contains(gone.to_str().unwrap()) && err.contains("proxgripd running"),
        "{err}"
    );
}
