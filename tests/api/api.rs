//! The control API end to end: a real server on a temporary socket, backed by
//! the real daemon core and the simulated gripper (`sim::inloop`) in virtual
//! time, which moves only while a test waits for a status ([`Rig::wait_for`]);
//! raw lines, the client and `proxgripctl`.

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::Command as Proc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use proxgrip::can::codec::DaemonState;
use proxgrip::config::{ApiConfig, Config};
use proxgrip::daemon::api::{
    ApiClient, ApiError, ApiServer, ApiTimeouts, Backend, BackendError, ClientError, ErrorKind,
    Persistence, Reply, Request,
};
use proxgrip::daemon::{Command, Snapshot};
use proxgrip::sim::inloop::InLoop;

use crate::support::rig::Rig as _;
use serde_json::{json, Value};
use tempfile::TempDir;

const TIMEOUT: Duration = Duration::from_secs(10);

/// The in-loop simulator behind a mutex (the server's client threads call
/// it); stepped by the test itself.
struct SimBackend {
    inner: Mutex<InLoop>,
}

impl Backend for SimBackend {
    fn command(&self, cmd: Command, _: Duration) -> Result<(), BackendError> {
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

/// A server, its backend and the temp dir.
struct Rig {
    dir: TempDir,
    backend: Arc<SimBackend>,
    server: Option<ApiServer>,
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
        });
        let mut server =
            ApiServer::bind_with(&cfg.api, Arc::clone(&backend) as _, timeouts).unwrap();
        server.serve().unwrap();
        Self {
            dir,
            backend,
            server: Some(server),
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

    /// Polls status until `done`, stepping the simulator 20 periods between
    /// polls; panics after `secs` of virtual time.
    fn wait_for(&self, c: &mut ApiClient, secs: u64, done: impl Fn(&Value) -> bool) -> Value {
        let mut left = secs * 1000;
        loop {
            let v = c.request(&Request::Status {}).unwrap();
            if done(&v) {
                return v;
            }
            assert!(left > 0, "condition not reached; last status {v}");
            let steps = left.min(20);
            self.backend.inner.lock().unwrap().run(steps);
            left -= steps;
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

use crate::support::serial::serial;

#[test]
fn ping_echoes_id() {
    let _serial = serial();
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
    let _serial = serial();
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
        "approach_timeouts",
        "commands_expired",
        "rli_saturated",
        "tof_below_min",
        "stale_samples",
        "held_samples",
    ] {
        assert!(c[k].is_u64(), "{k}");
    }
    assert!(v["causes"].as_array().unwrap().is_empty());
    let faults = c["faults"].as_object().unwrap();
    assert_eq!(faults.len(), proxgrip::daemon::FaultCode::COUNT);
    assert_eq!(faults["estop"], 0);
}

#[test]
fn grasp_approaches_then_holds_then_releases() {
    let _serial = serial();
    let rig = Rig::new();
    let mut c = rig.client();
    rig.ready(&mut c);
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
    let _serial = serial();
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
    let _serial = serial();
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
    let _serial = serial();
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
        // The wrong type names the argument (typed parse, no generic value first).
        (r#"{"id":4,"cmd":"grasp","f_d":"hard"}"#, "`f_d`"),
        (r#"{"id":4,"cmd":"set_gains","d_pd":[]}"#, "`d_pd`"),
        (r#"{"id":1,"id":2,"cmd":"ping"}"#, "duplicate field `id`"),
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
    let _serial = serial();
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
    let _serial = serial();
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
    let _serial = serial();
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
    let _serial = serial();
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
    let _serial = serial();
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
    let _serial = serial();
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
    assert!(!ApiConfig::estop_socket_beside(&path).exists());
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
    fn command(&self, _: Command, _: Duration) -> Result<(), BackendError> {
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
    let _serial = serial();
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
    ctl_result(out)
}

fn ctl_result(out: std::process::Output) -> (i32, String, String) {
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

impl Rig {
    /// `proxgripctl` while the simulator steps, for commands that wait for
    /// the gripper: at most `secs` of virtual time out of idle (the idle
    /// periods before the command arrives do not count, however slowly the
    /// process starts).
    fn ctl_stepping(&self, args: &[&str], secs: u64) -> (i32, String, String) {
        let mut child = Proc::new(env!("CARGO_BIN_EXE_proxgripctl"))
            .args(args)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let mut left = secs * 1000;
        while left > 0 && child.try_wait().unwrap().is_none() {
            let steps = left.min(20);
            let mut l = self.backend.inner.lock().unwrap();
            l.run(steps);
            if l.core.state() != DaemonState::Idle {
                left -= steps;
            }
            drop(l);
            // Let the server's client thread take the lock for the status.
            std::thread::yield_now();
        }
        ctl_result(child.wait_with_output().unwrap())
    }
}

#[test]
fn ctl_check_config() {
    let _serial = serial();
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
    let _serial = serial();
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

    let (code, out, err) = rig.ctl_stepping(
        &["--socket", sock, "grasp", "--wait", "--wait-timeout", "60"],
        60,
    );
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

// ---- hardened socket (issue 9) ----

use crate::support::hostile;

/// Records every call; `estop()` is the path the API must use for e-stops.
struct Recorder {
    estops: Mutex<Vec<Instant>>,
    commands: Mutex<Vec<Command>>,
    /// The wait each command was given.
    timeouts: Mutex<Vec<Duration>>,
    snapshot: Snapshot,
    /// While set, `estop()` does not return (a slow disk under the latch file).
    estop_hold: AtomicBool,
}

impl Recorder {
    fn new() -> Arc<Self> {
        Arc::new(Self {
            estops: Mutex::new(Vec::new()),
            commands: Mutex::new(Vec::new()),
            timeouts: Mutex::new(Vec::new()),
            snapshot: proxgrip::daemon::Core::new(&Config::default()).snapshot(),
            estop_hold: AtomicBool::new(false),
        })
    }
    fn estops(&self) -> Vec<Instant> {
        self.estops.lock().unwrap().clone()
    }
}

impl Backend for Recorder {
    fn command(&self, cmd: Command, timeout: Duration) -> Result<(), BackendError> {
        self.commands.lock().unwrap().push(cmd);
        self.timeouts.lock().unwrap().push(timeout);
        Ok(())
    }
    fn estop(&self) -> Result<Persistence, BackendError> {
        self.estops.lock().unwrap().push(Instant::now());
        let end = Instant::now() + TIMEOUT;
        while self.estop_hold.load(Ordering::Acquire) && Instant::now() < end {
            std::thread::sleep(Duration::from_millis(1));
        }
        Ok(Persistence::NotConfigured)
    }
    fn snapshot(&self) -> Snapshot {
        self.snapshot
    }
    fn stats(&self) -> Value {
        json!({"loop": {}})
    }
}

/// A server on a fresh temp dir with a [`Recorder`] behind it.
fn recorder_server(
    tweak: impl FnOnce(&mut ApiConfig),
    t: ApiTimeouts,
) -> (TempDir, Arc<Recorder>, ApiServer) {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = ApiConfig {
        socket: dir.path().join("run/proxgripd.sock"),
        ..ApiConfig::default()
    };
    tweak(&mut cfg);
    let rec = Recorder::new();
    let mut s = ApiServer::bind_with(&cfg, Arc::clone(&rec) as _, t).unwrap();
    s.serve().unwrap();
    (dir, rec, s)
}

/// Log lines written through a subscriber installed for this thread (the
/// server's threads inherit the subscriber current at bind).
#[derive(Clone, Default)]
struct Captured(Arc<Mutex<Vec<u8>>>);

impl Captured {
    fn install(&self) -> tracing::subscriber::DefaultGuard {
        let me = self.clone();
        let sub = tracing_subscriber::fmt()
            .with_writer(move || me.clone())
            .with_ansi(false)
            .with_max_level(tracing::Level::DEBUG)
            .finish();
        tracing::subscriber::set_default(sub)
    }
    fn lines(&self) -> Vec<String> {
        String::from_utf8_lossy(&self.0.lock().unwrap())
            .lines()
            .map(str::to_owned)
            .collect()
    }
}

impl Write for Captured {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// `key=value` of a log line, as a number.
fn field(line: &str, key: &str) -> Option<u64> {
    let at = line.find(&format!(" {key}="))? + key.len() + 2;
    line[at..]
        .split(|c: char| !c.is_ascii_digit())
        .next()?
        .parse()
        .ok()
}

// Fails on the code before the peer check (no `allowed_users`; everyone
// who can open the socket is served).
#[test]
fn peer_check_refuses_users_not_allowed() {
    let _serial = serial();
    let not_us = (std::fs::metadata("/proc/self").unwrap().uid() + 4242).to_string();
    let (_d, rec, s) = recorder_server(
        |a| {
            a.allowed_users = vec![not_us.clone()];
            a.allowed_groups = Some(vec![]);
        },
        ApiTimeouts::default(),
    );
    for path in [s.path().to_path_buf(), s.estop_path().to_path_buf()] {
        let mut raw = Raw::new(&path);
        // The refusal may come (and the socket close) before this is sent.
        let _ = raw.r.get_mut().write_all(b"{\"cmd\":\"estop\"}\n");
        let r = raw.reply();
        let (kind, msg) = err_of(&r);
        assert_eq!(kind, ErrorKind::Forbidden, "{msg}");
        assert!(
            msg.contains("not allowed") && msg.contains("api.allowed_users"),
            "{msg}"
        );
        assert!(raw.closed());
    }
    assert!(rec.estops().is_empty() && rec.commands.lock().unwrap().is_empty());
    assert_eq!(s.stats().refused_forbidden, 2);
    // The client reports the refusal whether it arrives before or after its
    // request is written (the daemon closes without reading).
    for _ in 0..20 {
        let e = ApiClient::connect(s.path(), TIMEOUT)
            .unwrap()
            .request(&Request::Status {})
            .unwrap_err();
        assert!(
            matches!(
                e,
                ClientError::Refused {
                    kind: ErrorKind::Forbidden,
                    ..
                }
            ),
            "{e}"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    let e = ApiClient::estop(s.estop_path(), s.path(), TIMEOUT).unwrap_err();
    assert!(
        matches!(
            e,
            ClientError::Refused {
                kind: ErrorKind::Forbidden,
                ..
            }
        ),
        "{e}"
    );
    let before = s.stats().refused_forbidden;
    assert_eq!(before, 23);
    assert_eq!(s.clients(), 0);

    // A group that is allowed names itself in the hint.
    let (_d, _rec, s) = recorder_server(
        |a| {
            a.allowed_users = vec![];
            a.allowed_groups = Some(vec!["4243".into()]);
        },
        ApiTimeouts::default(),
    );
    let r = Raw::new(s.path()).reply();
    let (kind, msg) = err_of(&r);
    assert_eq!(kind, ErrorKind::Forbidden);
    assert!(msg.contains("join group `4243`"), "{msg}");

    // The default allows root (the tests run as root) and the socket's group.
    let (_d, _rec, s) = recorder_server(|_| {}, ApiTimeouts::default());
    assert!(Raw::new(s.path()).ask(r#"{"cmd":"ping"}"#).ok);
    assert_eq!(s.stats().refused_forbidden, 0);

    // A user that does not exist is a bind error naming the key.
    let dir = tempfile::tempdir().unwrap();
    let cfg = ApiConfig {
        socket: dir.path().join("s.sock"),
        allowed_users: vec!["no-such-user-proxgrip".into()],
        ..ApiConfig::default()
    };
    let e = ApiServer::bind(&cfg, Recorder::new()).err().unwrap();
    assert!(e.to_string().contains("api.allowed_users"), "{e}");
    assert!(!cfg.socket.exists(), "a failed bind leaves no socket");
}

// Fails on the code before the peer check (no uid/pid in the lines).
#[test]
fn command_log_lines_carry_peer_uid_and_pid() {
    let _serial = serial();
    let cap = Captured::default();
    let _g = cap.install();
    let (_d, _rec, s) = recorder_server(|_| {}, ApiTimeouts::default());
    let mut raw = Raw::new(s.path());
    assert!(raw.ask(r#"{"id":7,"cmd":"stop"}"#).ok);
    assert!(raw.ask(r#"{"id":8,"cmd":"estop"}"#).ok);
    s.shutdown();
    let pid = std::process::id().to_string();
    for cmd in ["stop", "estop"] {
        let line = cap
            .lines()
            .into_iter()
            .find(|l| l.contains("API command accepted") && l.contains(&format!("cmd=\"{cmd}\"")))
            .unwrap_or_else(|| panic!("no log line for {cmd}: {:#?}", cap.lines()));
        assert_eq!(field(&line, "uid"), Some(0), "{line}");
        assert_eq!(
            field(&line, "pid").map(|p| p.to_string()),
            Some(pid.clone()),
            "{line}"
        );
    }
}

/// inotify events (mask, name) under `dir` since `fd` was set up.
fn inotify_events(fd: i32) -> Vec<(u32, String)> {
    let mut buf = vec![0u8; 64 * 1024];
    let mut out = Vec::new();
    loop {
        // SAFETY: `buf` is valid for writes of its length; `fd` is a
        // non-blocking inotify descriptor owned by the caller.
        let n = unsafe { libc::read(fd, buf.as_mut_ptr().cast(), buf.len()) };
        if n <= 0 {
            return out;
        }
        let mut at = 0;
        while at < n as usize {
            let head = 16; // wd, mask, cookie, len: 4 × u32
            let mask = u32::from_ne_bytes(buf[at + 4..at + 8].try_into().unwrap());
            let len = u32::from_ne_bytes(buf[at + 12..at + 16].try_into().unwrap()) as usize;
            let name = String::from_utf8_lossy(&buf[at + head..at + head + len])
                .trim_end_matches('\0')
                .to_owned();
            out.push((mask, name));
            at += head + len;
        }
    }
}

// Fails on the code before (chmod after bind: an IN_ATTRIB on the socket's
// name after it appeared, mode 0777 under umask 0 until then; directory 0777).
#[test]
fn sockets_appear_with_their_final_mode() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    std::fs::create_dir(&run).unwrap();
    let cfg = ApiConfig {
        socket: run.join("sub/api.sock"),
        socket_mode: 0o640,
        ..ApiConfig::default()
    };
    // The daemon creates the missing directory 0750; watch it from birth
    // by watching its parent too.
    std::fs::create_dir(run.join("sub")).unwrap();
    // SAFETY: plain syscalls on descriptors and a NUL-terminated path we own.
    let fd = unsafe { libc::inotify_init1(libc::IN_NONBLOCK | libc::IN_CLOEXEC) };
    assert!(fd >= 0);
    let sub = std::ffi::CString::new(run.join("sub").as_os_str().as_encoded_bytes()).unwrap();
    // SAFETY: as above.
    let wd = unsafe {
        libc::inotify_add_watch(
            fd,
            sub.as_ptr(),
            libc::IN_CREATE | libc::IN_ATTRIB | libc::IN_MOVED_TO,
        )
    };
    assert!(wd >= 0);
    // umask is process-wide: 0 makes any window with bind's default mode
    // (0777 & !umask) world-writable, the worst case. Other tests here
    // create files with explicit modes (tempfile: 0600/0700), so they are
    // not affected; the old umask is restored below.
    // SAFETY: umask only swaps the process's file-creation mask.
    let old = unsafe { libc::umask(0) };
    let s = ApiServer::bind(&cfg, Recorder::new());
    // SAFETY: as above.
    unsafe { libc::umask(old) };
    let s = s.unwrap();
    let events = inotify_events(fd);
    // SAFETY: `fd` is ours and not used after this.
    unsafe { libc::close(fd) };
    for p in [s.path(), s.estop_path()] {
        let m = std::fs::symlink_metadata(p).unwrap();
        assert_eq!(m.permissions().mode() & 0o7777, 0o640, "{}", p.display());
        let name = p.file_name().unwrap().to_str().unwrap();
        assert!(
            events
                .iter()
                .any(|(m, n)| n == name && m & libc::IN_CREATE != 0),
            "{name} not created in place: {events:?}"
        );
        // Nothing changed the file's metadata after it appeared at its name.
        assert!(
            !events
                .iter()
                .any(|(m, n)| n == name && m & libc::IN_ATTRIB != 0),
            "{name} changed after it appeared (chmod after bind?): {events:?}"
        );
    }
    // No private staging directory is left behind.
    let mut names: Vec<_> = std::fs::read_dir(run.join("sub"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(names, ["api.estop.sock", "api.sock"]);
    s.shutdown();

    // A directory the daemon creates is 0750, whatever the umask.
    let cfg = ApiConfig {
        socket: run.join("new/deeper/api.sock"),
        ..ApiConfig::default()
    };
    // SAFETY: as above.
    let old = unsafe { libc::umask(0) };
    let s = ApiServer::bind(&cfg, Recorder::new());
    // SAFETY: as above.
    unsafe { libc::umask(old) };
    let mut s = s.unwrap();
    s.serve().unwrap();
    for d in ["new", "new/deeper"] {
        let m = std::fs::metadata(run.join(d)).unwrap();
        assert_eq!(m.permissions().mode() & 0o7777, 0o750, "{d}");
    }
    assert!(Raw::new(s.path()).ask(r#"{"cmd":"ping"}"#).ok);
}

// Fails on the code before (the deadline was per read: a byte every 100 ms
// kept the connection for ever; blank lines reset the idle timer).
#[test]
fn trickling_client_is_dropped_at_the_request_deadline() {
    let _serial = serial();
    let t = ApiTimeouts {
        request: Duration::from_millis(300),
        idle: Duration::from_millis(800),
        ..ApiTimeouts::default()
    };
    let (_d, _rec, s) = recorder_server(|_| {}, t);
    let mut raw = Raw::new(s.path());
    raw.r
        .get_ref()
        .set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let t0 = Instant::now();
    let line = br#"{"cmd":"status"}"#;
    let mut got = None;
    for (i, b) in line.iter().cycle().enumerate().take(100) {
        if raw.r.get_mut().write_all(&[*b]).is_err() {
            break;
        }
        let mut l = String::new();
        match raw.r.read_line(&mut l) {
            Ok(n) if n > 0 => {
                got = Some((i, serde_json::from_str::<Reply>(&l).unwrap()));
                break;
            }
            Ok(_) => break,
            Err(_) => {}
        }
    }
    let elapsed = t0.elapsed();
    let (_, r) = got.expect("no reply: the trickling client was never dropped");
    let (kind, msg) = err_of(&r);
    assert_eq!(kind, ErrorKind::BadRequest);
    assert!(msg.contains("300 ms"), "{msg}");
    assert!(raw.closed());
    assert!(elapsed >= Duration::from_millis(300), "{elapsed:?}");
    assert!(elapsed < Duration::from_secs(5), "{elapsed:?}");
    assert_eq!(s.stats().request_timeouts, 1);

    // Blank lines are not requests: the idle deadline still passes.
    let mut raw = Raw::new(s.path());
    let t0 = Instant::now();
    let mut open = true;
    while open && t0.elapsed() < Duration::from_secs(5) {
        open = raw.r.get_mut().write_all(b"\n").is_ok();
        std::thread::sleep(Duration::from_millis(50));
        open &= s.stats().idle_timeouts == 0;
    }
    assert_eq!(
        s.stats().idle_timeouts,
        1,
        "blank lines held the connection"
    );
    assert!(raw.closed());
    // A real request resets the idle deadline.
    let mut raw = Raw::new(s.path());
    for _ in 0..4 {
        std::thread::sleep(Duration::from_millis(400));
        assert!(raw.ask(r#"{"cmd":"ping"}"#).ok);
    }
}

// Fails on the code before (no per-uid bound).
#[test]
fn per_uid_bound_refuses_the_next_connection() {
    let _serial = serial();
    let (_d, _rec, s) = recorder_server(|a| a.max_clients_per_uid = 2, ApiTimeouts::default());
    let mut a = Raw::new(s.path());
    let mut b = Raw::new(s.path());
    assert!(a.ask(r#"{"cmd":"ping"}"#).ok);
    assert!(b.ask(r#"{"cmd":"ping"}"#).ok);
    let mut c = Raw::new(s.path());
    let r = c.reply();
    let (kind, msg) = err_of(&r);
    assert_eq!(kind, ErrorKind::Busy);
    assert!(
        msg.contains("uid 0") && msg.contains("max 2 per user"),
        "{msg}"
    );
    assert!(msg.contains("estop.sock"), "{msg}");
    assert!(c.closed());
    assert_eq!(s.stats().refused_per_uid, 1);
    drop(b);
    let end = Instant::now() + TIMEOUT;
    while s.clients() > 1 {
        assert!(Instant::now() < end);
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(Raw::new(s.path()).ask(r#"{"cmd":"ping"}"#).ok);
}

// Fails on the code before (one log line per bad request).
#[test]
fn bad_request_flood_logs_a_bounded_number_of_lines() {
    let _serial = serial();
    let cap = Captured::default();
    let _g = cap.install();
    let (_d, _rec, s) = recorder_server(|_| {}, ApiTimeouts::default());
    let t0 = Instant::now();
    let mut raw = Raw::new(s.path());
    for i in 0..1000 {
        raw.send(b"not json\n");
        assert_eq!(err_of(&raw.reply()).0, ErrorKind::BadRequest);
        if i % 50 == 0 {
            // Commands in between are all logged.
            assert!(raw.ask(r#"{"cmd":"stop"}"#).ok);
        }
    }
    let secs = t0.elapsed().as_secs();
    assert_eq!(s.stats().bad_requests, 1000);
    s.shutdown();
    let lines = cap.lines();
    let bad: Vec<&String> = lines
        .iter()
        .filter(|l| l.contains("API bad request"))
        .collect();
    assert!(!bad.is_empty(), "the first bad request is logged");
    assert!(bad[0].contains("invalid JSON"), "{}", bad[0]);
    assert_eq!(field(bad[0], "suppressed"), Some(0));
    assert!(
        bad.len() as u64 <= secs + 2,
        "{} lines in {secs} s: {bad:#?}",
        bad.len()
    );
    // Nothing is lost: lines + held-back counts + the last summary = 1000.
    let held: u64 = bad.iter().map(|l| field(l, "suppressed").unwrap()).sum();
    let last = lines
        .iter()
        .find(|l| l.contains("not logged individually"))
        .map_or(0, |l| field(l, "bad_requests").unwrap());
    assert_eq!(bad.len() as u64 + held + last, 1000, "{bad:#?}");
    let stops = lines
        .iter()
        .filter(|l| l.contains("API command accepted") && l.contains("cmd=\"stop\""))
        .count();
    assert_eq!(stops, 20);
}

// Fails on the code before (estop went through `command`; no e-stop socket).
#[test]
fn estop_uses_backend_estop_on_both_sockets() {
    let _serial = serial();
    let (_d, rec, s) = recorder_server(|_| {}, ApiTimeouts::default());
    let r = Raw::new(s.path()).ask(r#"{"id":3,"cmd":"estop"}"#);
    assert_eq!((r.ok, r.id), (true, Some(3)));
    assert_eq!(rec.estops().len(), 1);
    let r = Raw::new(s.estop_path()).ask(r#"{"id":4,"cmd":"estop"}"#);
    assert_eq!((r.ok, r.id), (true, Some(4)));
    assert_eq!(rec.estops().len(), 2);
    assert!(
        rec.commands.lock().unwrap().is_empty(),
        "estop went through command()"
    );
    // The e-stop socket serves nothing else, one line per connection.
    let mut raw = Raw::new(s.estop_path());
    let r = raw.ask(r#"{"id":5,"cmd":"status"}"#);
    let (kind, msg) = err_of(&r);
    assert_eq!((kind, r.id), (ErrorKind::BadRequest, Some(5)));
    assert!(msg.contains("only") && msg.contains("estop"), "{msg}");
    assert!(raw.closed());
    // A connection that sends nothing is closed after the e-stop deadline.
    let mut idle = Raw::new(s.estop_path());
    assert!(idle.closed());
    assert_eq!(s.stats().estop_socket_dropped, 1);
    assert_eq!(s.stats().estops, 2);
}

// Fails on the code before (no e-stop socket: with every slot held the
// e-stop was refused `busy`).
#[test]
fn estop_gets_through_sixteen_hostile_clients() {
    let _serial = serial();
    let t = ApiTimeouts {
        // The worst case for the main socket: hostile clients keep their
        // slots as long as the deadlines let them.
        request: Duration::from_secs(30),
        idle: Duration::from_secs(60),
        ..ApiTimeouts::default()
    };
    let (_d, rec, s) = recorder_server(
        |a| {
            a.max_clients = 16;
            a.max_clients_per_uid = 16;
        },
        t,
    );
    let mix = hostile::Mix::sixteen();
    assert_eq!(mix.main_clients(), 16);
    let h = hostile::Hostile::start(s.path(), s.estop_path(), mix);
    let end = Instant::now() + TIMEOUT;
    while s.clients() < 16 || h.counts().flood_lines.load(Ordering::Relaxed) < 1000 {
        assert!(
            Instant::now() < end,
            "hostile clients did not take the slots"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    // The main socket is full: a normal client is refused (retried: a
    // hostile client may just be reconnecting).
    let refused = (0..20).any(|_| {
        let mut c = Raw::new(s.path());
        c.r.get_ref()
            .set_read_timeout(Some(Duration::from_millis(500)))
            .unwrap();
        let mut line = String::new();
        c.r.read_line(&mut line).is_ok_and(|n| n > 0)
            && serde_json::from_str::<Reply>(&line)
                .is_ok_and(|r| r.error.is_some_and(|e| e.kind == ErrorKind::Busy))
    });
    assert!(refused, "the main socket was not full");

    let t0 = Instant::now();
    let via = ApiClient::estop(s.estop_path(), s.path(), TIMEOUT)
        .unwrap()
        .via;
    let arrived = rec.estops();
    assert_eq!(via, s.estop_path());
    assert_eq!(arrived.len(), 1, "Backend::estop() was not reached");
    assert!(arrived[0] >= t0);
    // Generous: timing claims belong in a benchmark.
    assert!(
        arrived[0] - t0 < Duration::from_secs(1),
        "{:?}",
        arrived[0] - t0
    );

    // proxgripctl takes the same path.
    let (code, out, err) = ctl(&["--socket", s.path().to_str().unwrap(), "estop"]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("estop.sock"), "{out}");
    assert_eq!(rec.estops().len(), 2);
    assert!(h.counts().reply_bytes.load(Ordering::Relaxed) > 0);
    h.stop();
    assert!(rec.commands.lock().unwrap().is_empty());
}

// Fails on the code before: the e-stop thread expired connections before
// reading what they had sent, so a line that arrived while the thread was
// busy (here: a slow `Backend::estop`; in the TCG guest: a stall) was
// dropped unread, and proxgripctl fell back to the (full) main socket.
#[test]
fn an_estop_line_that_arrived_while_the_thread_was_busy_is_served() {
    let _serial = serial();
    let t = ApiTimeouts {
        estop: Duration::from_millis(100),
        ..ApiTimeouts::default()
    };
    let (_d, rec, s) = recorder_server(|_| {}, t);
    rec.estop_hold.store(true, Ordering::Release);
    // B is accepted first and pending (nothing sent yet)...
    let mut b = Raw::new(s.estop_path());
    // ...A's e-stop holds the thread inside `Backend::estop`...
    let a = std::thread::spawn({
        let p = s.estop_path().to_path_buf();
        move || Raw::new(&p).ask(r#"{"id":1,"cmd":"estop"}"#)
    });
    let end = Instant::now() + TIMEOUT;
    while rec.estops().is_empty() {
        assert!(Instant::now() < end, "A's e-stop never reached the backend");
        std::thread::sleep(Duration::from_millis(1));
    }
    // ...B sends its line meanwhile, and the thread is released only after
    // B's deadline has passed.
    b.send(b"{\"id\":2,\"cmd\":\"estop\"}\n");
    std::thread::sleep(Duration::from_millis(300));
    rec.estop_hold.store(false, Ordering::Release);
    assert!(a.join().unwrap().ok);
    let r = b.reply();
    assert_eq!((r.ok, r.id), (true, Some(2)), "{r:?}");
    assert_eq!(rec.estops().len(), 2);
    assert_eq!(s.stats().estop_socket_dropped, 0);
}

// Fails on the code before: one try on each socket, so a full main socket
// behind an unreachable e-stop socket ended in `busy` at once.
#[test]
fn estop_client_tries_both_sockets_again_until_its_timeout() {
    let _serial = serial();
    let (_d, rec, s) = recorder_server(
        |a| {
            a.max_clients = 1;
            a.max_clients_per_uid = 1;
        },
        ApiTimeouts::default(),
    );
    std::fs::remove_file(s.estop_path()).unwrap();
    let mut holder = Raw::new(s.path());
    assert!(holder.ask(r#"{"cmd":"ping"}"#).ok);
    let t0 = Instant::now();
    let release = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(300));
        drop(holder);
    });
    let via = ApiClient::estop(s.estop_path(), s.path(), TIMEOUT)
        .unwrap()
        .via;
    assert_eq!(via, s.path());
    assert!(t0.elapsed() >= Duration::from_millis(300));
    assert_eq!(rec.estops().len(), 1);
    release.join().unwrap();

    // Still full at the timeout: both sockets' failures are reported.
    let end = Instant::now() + TIMEOUT;
    while s.clients() > 0 {
        assert!(Instant::now() < end, "the slot was never freed");
        std::thread::sleep(Duration::from_millis(5));
    }
    let mut holder = Raw::new(s.path());
    assert!(holder.ask(r#"{"cmd":"ping"}"#).ok);
    let e = ApiClient::estop(s.estop_path(), s.path(), Duration::from_millis(200)).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, ClientError::EStopNotConfirmed { .. }), "{msg}");
    let gone = format!("cannot connect to {}", s.estop_path().display());
    assert!(msg.contains(&gone) && msg.contains("busy"), "{msg}");
    assert_eq!(rec.estops().len(), 1);
}

#[test]
fn ctl_estop_falls_back_to_the_main_socket() {
    let _serial = serial();
    let (_d, rec, s) = recorder_server(|_| {}, ApiTimeouts::default());
    // The e-stop socket is gone (e.g. removed by hand): the main socket takes it.
    std::fs::remove_file(s.estop_path()).unwrap();
    let (code, out, err) = ctl(&["--socket", s.path().to_str().unwrap(), "estop"]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains(&format!("via {}", s.path().display())),
        "{out}"
    );
    assert_eq!(rec.estops().len(), 1);
}

#[test]
fn api_config_keys_are_checked_with_their_position() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.toml");
    std::fs::write(
        &good,
        "[api]\nallowed_users = [\"root\", \"1000\"]\nallowed_groups = [\"proxgrip\"]\n\
         socket_group = \"proxgrip\"\nmax_clients_per_uid = 4\nrequest_timeout_ms = 500\n\
         idle_timeout_ms = 30000\nestop_socket = \"/run/proxgrip/e.sock\"\n",
    )
    .unwrap();
    let (code, _, err) = ctl(&["check-config", good.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    let c = Config::from_file(&good).unwrap();
    assert_eq!(c.api.estop_socket_path(), Path::new("/run/proxgrip/e.sock"));
    assert_eq!(
        Config::default().api.estop_socket_path(),
        Path::new("/run/proxgrip/proxgripd.estop.sock")
    );
    for (body, key) in [
        ("max_clients_per_uid = 0", "api.max_clients_per_uid"),
        ("request_timeout_ms = 1", "api.request_timeout_ms"),
        (
            "idle_timeout_ms = 1000\nrequest_timeout_ms = 2000",
            "api.idle_timeout_ms",
        ),
        (
            "estop_socket = \"/run/proxgrip/proxgripd.sock\"",
            "api.estop_socket",
        ),
        ("allowed_users = [\"\"]", "api.allowed_users"),
    ] {
        let f = dir.path().join("bad.toml");
        std::fs::write(&f, format!("[api]\n{body}\n")).unwrap();
        let (code, _, err) = ctl(&["check-config", f.to_str().unwrap()]);
        assert_eq!(code, 2, "{body}");
        assert!(
            err.contains(key) && err.contains("bad.toml:"),
            "{body}: {err}"
        );
    }
}

// ---- a command the client gave up on (issue 21, also-check b) ----

/// A bus with nothing on it whose reads block while `stalled` is set: the
/// real-time loop stops inside its tick, as on a stalled host.
struct Stalling {
    stalled: Arc<AtomicBool>,
}

impl proxgrip::can::CanTransport for Stalling {
    fn recv(&mut self) -> Result<proxgrip::can::Rx, proxgrip::can::TransportError> {
        while self.stalled.load(Ordering::Acquire) {
            std::thread::sleep(Duration::from_millis(1));
        }
        Ok(proxgrip::can::Rx::Empty)
    }
    fn try_send(&mut self, _: &proxgrip::can::Frame) -> Result<(), proxgrip::can::TransportError> {
        Ok(())
    }
    fn bus_state(&self) -> proxgrip::can::BusState {
        proxgrip::can::BusState::ErrorActive
    }
    fn stats(&self) -> proxgrip::can::TransportStats {
        proxgrip::can::TransportStats::default()
    }
}

/// Also-check (b) of issue 21: the runtime's backend gave every command
/// 500 ms, whatever the client's own timeout. A client with 200 ms gave up
/// ("no reply") while the loop was stalled; the loop resumed at 350 ms and
/// executed the command anyway. Now the request carries the client's
/// timeout: the loop refuses it once that passed, and the client hears so.
#[test]
fn a_command_the_client_gave_up_on_never_runs() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = Config::default();
    cfg.rt.require_realtime = false;
    cfg.rt.lock_memory = false;
    cfg.api.socket = dir.path().join("run/proxgripd.sock");
    let stalled = Arc::new(AtomicBool::new(false));
    let daemon = proxgrip::daemon::runtime::Daemon::start(
        &cfg,
        Stalling {
            stalled: stalled.clone(),
        },
        proxgrip::daemon::runtime::StartOptions::default(),
    )
    .unwrap();
    let ctl = daemon.control();
    let ticks = |ctl: &proxgrip::daemon::runtime::ControlHandle| {
        ctl.snapshot().map_or(0, |s| s.core.counters.ticks)
    };
    let end = Instant::now() + TIMEOUT;
    while ticks(&ctl) < 20 {
        assert!(Instant::now() < end, "the loop does not run");
        std::thread::sleep(Duration::from_millis(5));
    }
    let before = ctl.snapshot().unwrap().core.gains.d_pd;
    let mut server = ApiServer::bind(&cfg.api, ctl.clone()).unwrap();
    server.serve().unwrap();

    stalled.store(true, Ordering::Release);
    std::thread::sleep(Duration::from_millis(20));
    let t0 = Instant::now();
    let mut c = ApiClient::connect(server.path(), Duration::from_millis(200)).unwrap();
    let r = c.request(&Request::SetGains {
        f_d: None,
        d_pd: Some(777.0),
    });
    // The daemon gave up first and says so (not the client's silent timeout).
    assert!(
        matches!(
            &r,
            Err(ClientError::Refused {
                kind: ErrorKind::Timeout | ErrorKind::Expired,
                ..
            })
        ),
        "{r:?}"
    );
    assert!(
        t0.elapsed() < Duration::from_millis(340),
        "{:?}",
        t0.elapsed()
    );
    std::thread::sleep(Duration::from_millis(350).saturating_sub(t0.elapsed()));
    stalled.store(false, Ordering::Release);

    let resumed = ticks(&ctl);
    let end = Instant::now() + TIMEOUT;
    while ticks(&ctl) < resumed + 30 {
        assert!(Instant::now() < end, "the loop did not resume");
        std::thread::sleep(Duration::from_millis(5));
    }
    let s = ctl.snapshot().unwrap().core;
    assert_eq!(
        s.gains.d_pd, before,
        "executed after its client gave up ({r:?})"
    );
    assert_eq!(s.counters.commands_expired, 1, "{r:?}");
    server.shutdown();
    daemon.shutdown().unwrap();
}

/// The wait the backend gets: the client's `timeout_ms` (less the time since
/// the line was read), capped at `COMMAND_TIMEOUT`, which is also the wait
/// without one; `ApiClient` sends its own timeout less `REPLY_MARGIN`.
#[test]
fn a_command_carries_the_clients_timeout_to_the_backend() {
    use proxgrip::daemon::api::{client::command_timeout_ms, COMMAND_TIMEOUT};
    let (_dir, rec, s) = recorder_server(|_| {}, ApiTimeouts::default());
    let mut raw = Raw::new(s.path());
    assert!(raw.ask(r#"{"cmd":"stop","timeout_ms":50}"#).ok);
    assert!(raw.ask(r#"{"cmd":"stop"}"#).ok);
    assert!(raw.ask(r#"{"cmd":"stop","timeout_ms":60000}"#).ok);
    assert!(raw.ask(r#"{"cmd":"stop","timeout_ms":null}"#).ok);
    let r = raw.ask(r#"{"id":4,"cmd":"stop","timeout_ms":-1}"#);
    assert_eq!(r.id, Some(4));
    assert!(r
        .error
        .is_some_and(|e| e.kind == ErrorKind::BadRequest && e.message.contains("timeout_ms")),);
    let t = rec.timeouts.lock().unwrap().clone();
    assert_eq!(t.len(), 4, "{t:?}");
    assert!(t[0] <= Duration::from_millis(50), "{t:?}");
    assert!(
        t[1] <= COMMAND_TIMEOUT && t[1] > COMMAND_TIMEOUT / 2,
        "{t:?}"
    );
    assert!(
        t[2] <= COMMAND_TIMEOUT && t[2] > COMMAND_TIMEOUT / 2,
        "{t:?}"
    );
    assert!(
        t[3] <= COMMAND_TIMEOUT && t[3] > COMMAND_TIMEOUT / 2,
        "{t:?}"
    );

    assert_eq!(command_timeout_ms(Duration::from_millis(200)), 100);
    assert_eq!(command_timeout_ms(Duration::from_secs(5)), 4900);
    assert_eq!(command_timeout_ms(Duration::from_millis(50)), 25);
    let mut c = ApiClient::connect(s.path(), Duration::from_millis(300)).unwrap();
    c.request(&Request::Release {}).unwrap();
    let t = *rec.timeouts.lock().unwrap().last().unwrap();
    assert!(t <= Duration::from_millis(200), "{t:?}");
}
