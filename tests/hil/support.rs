//! Shared helpers of the HIL suite (every module of `tests/hil/main.rs`):
//! the vcan gate, per-test configs, child processes with a kill-on-drop
//! guard, the simulated gripper process, a bus monitor, and the daemon's
//! control API behind one trait.
//!
//! **Field names of the control API live in [`CtlCli::status`] only**, so
//! they can be adapted to the merged `proxgripctl` in one place.

use proxgrip::can::codec::{DaemonState, DriveMode, MotorCommand, MotorFeedback};
use proxgrip::can::socket::monotonic_now_ns;
use proxgrip::can::{CanTransport, Codec, Finger, Frame, Message, MessageKind, SocketCanTransport};
use proxgrip::config::Config;
use proxgrip::sim::control::{ControlClient, SimReport};
use proxgrip::sim::node::SimFaults;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

// ---------------------------------------------------------------------------
// environment
// ---------------------------------------------------------------------------

/// Where the test runs (`PROXGRIP_HIL_WHERE`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Where {
    /// Real kernel vcan: timing is representative.
    Native,
    /// QEMU/TCG guest: several times slower, stalls of 100+ ms happen.
    Guest,
}

/// Timeouts a test configures, and the slack it allows on top of them.
#[derive(Debug, Clone, Copy)]
pub struct Bounds {
    /// `can.sensor_timeout_ms` = `can.feedback_timeout_ms`.
    pub stream_timeout_ms: f64,
    /// `can.command_watchdog_ms`.
    pub watchdog_ms: f64,
    /// Allowed lateness on top of a configured bound (scheduling) [ms].
    pub slack_ms: f64,
    /// Factor for "how long may this take" waits (startup, grasp).
    pub patience: f64,
}

/// One HIL test's environment.
pub struct Env {
    /// Test name.
    pub test: &'static str,
    /// Interface.
    pub iface: String,
    /// Native or guest.
    pub at: Where,
    /// Bounds for this environment.
    pub bounds: Bounds,
    /// Per-test directory on a tmpfs (sockets, configs, logs).
    pub dir: tempfile::TempDir,
    /// One HIL test at a time per binary (one bus, one set of IDs), even
    /// under a plain parallel `cargo test` on a host with vcan0.
    _serial: std::sync::MutexGuard<'static, ()>,
}

static SERIAL: Mutex<()> = Mutex::new(());

fn say(line: &str) {
    // Straight to fd 2 in one write: libtest captures print!/eprint!, not this.
    let _ = std::io::stderr()
        .lock()
        .write_all(format!("{line}\n").as_bytes());
}

/// Prints a line that shows even when libtest captures output.
pub fn note(test: &str, msg: &str) {
    say(&format!("HIL {test}: {msg}"));
}

/// The vcan gate. The tests are `#[ignore]`d for plain `cargo test`; whoever
/// runs one asked for a bus, so a missing interface fails it (never a pass).
pub fn env(test: &'static str) -> Option<Env> {
    let iface = std::env::var("PROXGRIP_IFACE").unwrap_or_else(|_| "vcan0".into());
    if let Err(e) = SocketCanTransport::open(&iface, &[]) {
        panic!("{test}: needs {iface}: {e}; run it through tests/hil/run (docs/hil.md)");
    }
    let serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let at = match std::env::var("PROXGRIP_HIL_WHERE").as_deref() {
        Ok("guest") => Where::Guest,
        _ => Where::Native,
    };
    let bounds = match at {
        Where::Native => Bounds {
            stream_timeout_ms: 5.0,
            watchdog_ms: 20.0,
            slack_ms: 5.0,
            patience: 1.0,
        },
        // TCG on a loaded 2-core host stalls the guest's loops for a hundred
        // milliseconds and more, so the guest bounds are wide; they are
        // still asserted.
        Where::Guest => Bounds {
            // Above the guest's stalls; 300 ms keeps 1.5 T within the 500 ms
            // delay queue of the fault injector.
            stream_timeout_ms: 300.0,
            // The largest drive watchdog the simulator accepts: a loaded
            // host's stalls come near half of it.
            watchdog_ms: 1000.0,
            slack_ms: 250.0,
            patience: 4.0,
        },
    };
    // Unix sockets do not work on 9p: /run is a tmpfs in the guest and natively.
    let base = ["/run", "/dev/shm", "/tmp"]
        .into_iter()
        .find(|d| {
            tempfile::Builder::new()
                .prefix(".proxgrip-probe")
                .tempfile_in(d)
                .is_ok()
        })
        .unwrap_or("/tmp");
    let dir = tempfile::Builder::new()
        .prefix(&format!("proxgrip-hil-{test}-"))
        .tempdir_in(base)
        .expect("temp dir");
    note(
        test,
        &format!(
            "on {iface} ({at:?}); stream timeout {} ms, watchdog {} ms, slack {} ms; dir {}",
            bounds.stream_timeout_ms,
            bounds.watchdog_ms,
            bounds.slack_ms,
            dir.path().display()
        ),
    );
    Some(Env {
        test,
        iface,
        at,
        bounds,
        dir,
        _serial: serial,
    })
}

/// The HIL scenarios' configuration text: defaults with the bounds `b`,
/// memory locked where `lock`, interface `iface`, the API socket `api`,
/// `extra` TOML appended ([`Env::config`]; also checked without a bus).
pub fn config_text(b: &Bounds, lock: bool, iface: &str, api: &Path, extra: &str) -> String {
    // The drives' Enabled bit lags by the guest's stalls too.
    let enable = format!("drive_enable_timeout_ms = {:.1}\n", 2.0 * b.watchdog_ms);
    let extra_with_safety = if extra.contains("[safety]\n") {
        extra.replacen("[safety]\n", &format!("[safety]\n{enable}"), 1)
    } else {
        format!("[safety]\n{enable}\n{extra}")
    };
    format!(
        "[can]\ninterface = \"{iface}\"\nsensor_timeout_ms = {t:.1}\nfeedback_timeout_ms = {t:.1}\n\
         command_watchdog_ms = {w:.1}\n\n[rt]\nrequire_realtime = false\nlock_memory = {lock}\n\n\
         [api]\nsocket = \"{api}\"\n\n{extra}\n",
        t = b.stream_timeout_ms,
        w = b.watchdog_ms,
        extra = extra_with_safety,
        api = api.display(),
    )
}

impl Env {
    /// A path in the test directory.
    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    /// `d` scaled by the environment's patience.
    pub fn patient(&self, d: Duration) -> Duration {
        d.mul_f64(self.bounds.patience)
    }

    /// The test's configuration: defaults with this environment's bounds,
    /// the API socket in the test directory, `extra` TOML appended. Written
    /// to `config.toml`; returns (path, parsed config).
    pub fn config(&self, extra: &str) -> (PathBuf, Config) {
        let text = config_text(
            &self.bounds,
            matches!(self.at, Where::Native),
            &self.iface,
            &self.path("api.sock"),
            extra,
        );
        let p = self.path("config.toml");
        std::fs::write(&p, &text).expect("write config");
        let cfg = Config::from_toml_str(&text, "hil").expect("test config is valid");
        (p, cfg)
    }
}

// ---------------------------------------------------------------------------
// processes
// ---------------------------------------------------------------------------

/// A child process killed (SIGKILL) and reaped on drop.
pub struct Proc {
    /// Name for messages.
    pub name: String,
    child: Option<Child>,
    /// stdout file.
    pub stdout: PathBuf,
    /// stderr file.
    pub stderr: PathBuf,
}

impl Proc {
    /// Spawns `cmd` with stdout/stderr into `dir/name.{out,err}`.
    pub fn spawn(name: &str, dir: &Path, cmd: &mut Command) -> Proc {
        let stdout = dir.join(format!("{name}.out"));
        let stderr = dir.join(format!("{name}.err"));
        let child = cmd
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(&stdout).expect("stdout file"))
            .stderr(std::fs::File::create(&stderr).expect("stderr file"))
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        Proc {
            name: name.into(),
            child: Some(child),
            stdout,
            stderr,
        }
    }

    /// Still running.
    pub fn alive(&mut self) -> bool {
        self.child
            .as_mut()
            .is_some_and(|c| matches!(c.try_wait(), Ok(None)))
    }

    /// Sends `sig` and waits up to `timeout` for the exit.
    pub fn signal_and_wait(&mut self, sig: i32, timeout: Duration) -> Option<ExitStatus> {
        let mut c = self.child.take()?;
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(c.id() as i32, sig) };
        let t0 = Instant::now();
        loop {
            if let Ok(Some(st)) = c.try_wait() {
                return Some(st);
            }
            if t0.elapsed() > timeout {
                let _ = c.kill();
                let _ = c.wait();
                return None;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// The last lines of stderr (for failure messages).
    pub fn tail(&self) -> String {
        let s = std::fs::read_to_string(&self.stderr).unwrap_or_default();
        let lines: Vec<&str> = s.lines().collect();
        let from = lines.len().saturating_sub(15);
        format!(
            "---- {} stderr ----\n{}",
            self.name,
            lines[from..].join("\n")
        )
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Polls `f` every 5 ms until it returns `Some` or `timeout` passes.
pub fn wait_for<T>(timeout: Duration, mut f: impl FnMut() -> Option<T>) -> Option<T> {
    let t0 = Instant::now();
    loop {
        if let Some(v) = f() {
            return Some(v);
        }
        if t0.elapsed() > timeout {
            return None;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// `proxgrip-sim run` on the bus, with its control socket.
pub struct Sim {
    /// The process.
    pub proc: Proc,
    ctl: ControlClient,
}

impl Sim {
    /// Starts the simulator with `config` and waits for its control socket.
    pub fn start(env: &Env, config: &Path, args: &[&str]) -> Sim {
        let sock = env.path("sim.sock");
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_proxgrip-sim"));
        cmd.arg("run")
            .arg("--config")
            .arg(config)
            .arg("--control-socket")
            .arg(&sock)
            .args(args);
        let mut proc = Proc::spawn("proxgrip-sim", env.dir.path(), &mut cmd);
        let ctl = wait_for(env.patient(Duration::from_secs(5)), || {
            assert!(
                proc.alive(),
                "proxgrip-sim exited at start\n{}",
                proc.tail()
            );
            ControlClient::connect(&sock).ok()
        })
        .unwrap_or_else(|| panic!("proxgrip-sim control socket never came up\n{}", proc.tail()));
        Sim { proc, ctl }
    }

    /// Ground truth now.
    pub fn report(&mut self) -> SimReport {
        self.ctl.report().expect("sim report")
    }

    /// Injects `f` (for `for_ms` only, if given); returns the monotonic time
    /// just before the request.
    pub fn inject(&mut self, f: &SimFaults, for_ms: Option<f64>) -> u64 {
        let t = monotonic_now_ns();
        self.ctl.set_faults(f, for_ms).expect("sim set_faults");
        t
    }

    /// Fingers back to the start, at rest (operator intervention).
    pub fn reset_plant(&mut self) {
        self.ctl.reset_plant().expect("sim reset_plant");
    }

    /// All faults off.
    /// Clears every fault and waits (≤ 2 s) until the delay queue has
    /// drained: a removed sensor delay leaves a backlog that still arrives
    /// in order and then in one burst (up to ~900 frames after a 450 ms
    /// delay). A case that starts before it is gone grasps on samples from
    /// before the delay and sees the burst overflow the sockets (seen under
    /// TCG: the case after the delay step ended in e2e_errors or
    /// sensor_implausible).
    pub fn clear(&mut self) {
        self.ctl.clear().expect("sim clear");
        let drained = wait_for(Duration::from_secs(2), || {
            (self.report().bus.queued == 0).then_some(())
        });
        assert!(drained.is_some(), "sim delay queue did not drain in 2 s");
    }

    /// SIGTERM; returns the final report it prints (exit status 0 asserted).
    pub fn stop(mut self) -> SimReport {
        let st = self
            .proc
            .signal_and_wait(libc::SIGTERM, Duration::from_secs(20));
        assert!(
            st.is_some_and(|s| s.success()),
            "proxgrip-sim did not exit 0 on SIGTERM: {st:?}\n{}",
            self.proc.tail()
        );
        let out = std::fs::read_to_string(&self.proc.stdout).unwrap_or_default();
        let v: serde_json::Value =
            serde_json::from_str(out.lines().last().unwrap_or("{}")).expect("final report line");
        serde_json::from_value(v["report"].clone()).expect("report")
    }
}

/// `proxgripd --config FILE` serving on the bus.
pub fn start_daemon(env: &Env, config: &Path, name: &str) -> Proc {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_proxgripd"));
    cmd.arg("--config")
        .arg(config)
        .arg("--iface")
        .arg(&env.iface);
    Proc::spawn(name, env.dir.path(), &mut cmd)
}

// ---------------------------------------------------------------------------
// bus monitor
// ---------------------------------------------------------------------------

/// A frame seen on the bus, decoded.
#[derive(Debug, Clone, Copy)]
pub struct Seen {
    /// Kernel receive time [ns, CLOCK_MONOTONIC].
    pub t_ns: u64,
    /// Raw frame.
    pub frame: Frame,
    /// Decoded message (None: rejected or foreign ID).
    pub msg: Option<Message>,
}

/// Reads every frame on the interface on a background thread.
pub struct Bus {
    frames: Arc<Mutex<Vec<Seen>>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Bus {
    /// Starts monitoring our IDs (and `extra` IDs, e.g. a flood ID).
    pub fn start(env: &Env, cfg: &Config, extra: &[u16]) -> Bus {
        let codec = Codec::from_config(&cfg.can);
        let mut ids: Vec<u16> = MessageKind::ALL.iter().map(|k| codec.id(*k)).collect();
        ids.extend_from_slice(extra);
        let mut t = SocketCanTransport::open(&env.iface, &ids).expect("monitor socket");
        let frames = Arc::new(Mutex::new(Vec::with_capacity(1 << 16)));
        let stop = Arc::new(AtomicBool::new(false));
        let (f, s) = (frames.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            let mut last = 0u64;
            while !s.load(Ordering::Relaxed) {
                let mut got = false;
                while let Ok(Some(fr)) = t.try_recv() {
                    got = true;
                    let msg = codec.decode(&fr).ok().map(|d| d.message);
                    // Receive order is bus order; the REALTIME→MONOTONIC
                    // conversion of kernel stamps can jitter backwards (a
                    // preemption between two clock reads), and `since` binary
                    // searches, so keep the times non-decreasing.
                    last = last.max(fr.timestamp_ns());
                    let seen = Seen {
                        t_ns: last,
                        frame: fr,
                        msg,
                    };
                    f.lock().unwrap().push(seen);
                }
                if !got {
                    std::thread::sleep(Duration::from_micros(500));
                }
            }
        });
        Bus {
            frames,
            stop,
            thread: Some(thread),
        }
    }

    /// A copy of the frames seen since `t_ns`.
    pub fn since(&self, t_ns: u64) -> Vec<Seen> {
        let f = self.frames.lock().unwrap();
        let from = f.partition_point(|s| s.t_ns < t_ns);
        f[from..].to_vec()
    }

    /// Forgets what was seen (long tests).
    pub fn clear(&self) {
        self.frames.lock().unwrap().clear();
    }

    /// The newest `DaemonStatus` (time, state, fault code, K_i).
    pub fn status(&self) -> Option<(u64, DaemonState, u8, f64)> {
        let f = self.frames.lock().unwrap();
        f.iter().rev().find_map(|s| match s.msg {
            Some(Message::Status(st)) => Some((s.t_ns, st.state, st.fault_code, st.k_i)),
            _ => None,
        })
    }

    /// Waits for a `DaemonStatus` after `after_ns` satisfying `want`;
    /// returns its time, state, fault code and K_i.
    pub fn wait_status(
        &self,
        after_ns: u64,
        timeout: Duration,
        want: impl Fn(DaemonState, u8) -> bool,
    ) -> Option<(u64, DaemonState, u8, f64)> {
        wait_for(timeout, || {
            self.since(after_ns).iter().find_map(|s| match s.msg {
                Some(Message::Status(st)) if want(st.state, st.fault_code) => {
                    Some((s.t_ns, st.state, st.fault_code, st.k_i))
                }
                _ => None,
            })
        })
    }

    /// Motor commands since `t_ns`: (time, finger, command).
    pub fn commands(&self, t_ns: u64) -> Vec<(u64, Finger, MotorCommand)> {
        self.since(t_ns)
            .iter()
            .filter_map(|s| match s.msg {
                Some(Message::MotorCommand(f, c)) => Some((s.t_ns, f, c)),
                _ => None,
            })
            .collect()
    }

    /// Motor feedback since `t_ns`: (time, finger, feedback).
    pub fn feedback(&self, t_ns: u64) -> Vec<(u64, Finger, MotorFeedback)> {
        self.since(t_ns)
            .iter()
            .filter_map(|s| match s.msg {
                Some(Message::MotorFeedback(f, m)) => Some((s.t_ns, f, m)),
                _ => None,
            })
            .collect()
    }
}

impl Drop for Bus {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Whether a command is the zero-force safe state (Mode Disabled or Enable 0, 0 N).
pub fn is_safe(c: &MotorCommand) -> bool {
    (c.mode == DriveMode::Disabled || !c.enable) && c.force == 0.0
}

// ---------------------------------------------------------------------------
// the daemon's control API
// ---------------------------------------------------------------------------

/// What a test reads from the daemon's status.
#[derive(Debug, Clone, PartialEq)]
pub struct Status {
    /// State name (`idle`, `approaching`, `contact`, `holding`, `releasing`, `fault`).
    pub state: String,
    /// Fault code name (`sensor_timeout`, …), if latched.
    pub fault: Option<String>,
    /// K_i now [N/m].
    pub k_i: f64,
    /// The daemon's force estimate of the current grasp [N].
    pub force: Option<f64>,
    /// The daemon's sinkage estimate [m].
    pub sinkage: Option<f64>,
    /// Frames received / bad / lost (counters since start).
    pub rx_frames: Option<u64>,
    /// Bad frames on our IDs.
    pub bad_frames: Option<u64>,
    /// Frames lost by counter gaps.
    pub lost_frames: Option<u64>,
    /// Every counter the daemon reports (decode outcomes by kind, faults,
    /// stale samples…), for a failing test's message.
    pub counters: String,
}

/// A command to the daemon.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Cmd {
    /// `grasp`.
    Grasp,
    /// `release`.
    Release,
    /// `clear`.
    Clear,
    /// `estop`.
    EStop,
}

/// The daemon's control API as the tests use it.
pub trait Api {
    /// Whether the API exists in this build (false: `proxgripctl` is a stub).
    fn available(&self) -> bool;
    /// The status.
    fn status(&mut self) -> Result<Status, String>;
    /// A command; `Err` = refused (with the reason) or cannot connect.
    fn command(&mut self, c: Cmd) -> Result<(), String>;
}

/// `proxgripctl --socket PATH …` (the CLI contract: exit 0 ok, 1 refused,
/// 2 usage/config, 3 cannot connect; `status --json`).
pub struct CtlCli {
    /// The API socket.
    pub socket: PathBuf,
    available: bool,
}

impl CtlCli {
    /// The client for `socket`. The stub `proxgripctl` of this branch prints
    /// nothing for `--version`: then the API counts as not available.
    pub fn new(socket: &Path) -> CtlCli {
        let v = Command::new(env!("CARGO_BIN_EXE_proxgripctl"))
            .arg("--version")
            .output();
        let available = v.is_ok_and(|o| o.status.success() && !o.stdout.is_empty());
        CtlCli {
            socket: socket.to_owned(),
            available,
        }
    }

    fn run(&self, args: &[&str]) -> Result<String, String> {
        let out = Command::new(env!("CARGO_BIN_EXE_proxgripctl"))
            .arg("--socket")
            .arg(&self.socket)
            .args(args)
            .output()
            .map_err(|e| format!("cannot run proxgripctl: {e}"))?;
        let text = String::from_utf8_lossy(&out.stdout).into_owned();
        match out.status.code() {
            Some(0) => Ok(text),
            code => Err(format!(
                "proxgripctl {args:?} exit {code:?}: {}{}",
                text,
                String::from_utf8_lossy(&out.stderr)
            )),
        }
    }
}

/// `v[a][b]…` as f64.
fn num(v: &serde_json::Value, path: &[&str]) -> Option<f64> {
    path.iter().try_fold(v, |v, k| v.get(*k))?.as_f64()
}

impl CtlCli {
    /// `status --json` as it is (the `result` of the envelope), for fields
    /// [`Status`] does not carry (e.g. `ready`, `drives`).
    pub fn status_json(&self) -> Result<serde_json::Value, String> {
        let text = self.run(&["status", "--json"])?;
        let v: serde_json::Value =
            serde_json::from_str(text.trim()).map_err(|e| format!("status --json: {e}: {text}"))?;
        Ok(match v.get("result") {
            Some(r) => r.clone(),
            None => v,
        })
    }
}

impl Api for CtlCli {
    fn available(&self) -> bool {
        self.available
    }

    // The lead: adapt the field names here when the API is merged.
    fn status(&mut self) -> Result<Status, String> {
        let text = self.run(&["status", "--json"])?;
        let v: serde_json::Value =
            serde_json::from_str(text.trim()).map_err(|e| format!("status --json: {e}: {text}"))?;
        // Accept both the bare result and the {"ok":true,"result":…} envelope.
        let r = if v.get("result").is_some() {
            &v["result"]
        } else {
            &v
        };
        let fault = match &r["fault"] {
            serde_json::Value::Null => None,
            f => Some(
                f["code"]
                    .as_str()
                    .map(str::to_owned)
                    .unwrap_or_else(|| f.to_string()),
            ),
        };
        let count = |k: &str| {
            num(r, &["counters", k])
                .or_else(|| num(r, &[k]))
                .map(|x| x as u64)
        };
        Ok(Status {
            state: r["state"].as_str().unwrap_or("?").to_owned(),
            fault,
            k_i: num(r, &["k_i"])
                .or_else(|| num(r, &["grasp", "k_i"]))
                .unwrap_or(f64::NAN),
            force: num(r, &["grasp", "force"]),
            sinkage: num(r, &["grasp", "sinkage"]),
            rx_frames: count("rx_frames"),
            bad_frames: count("bad_frames"),
            lost_frames: count("lost_frames"),
            counters: r["counters"].to_string(),
        })
    }

    fn command(&mut self, c: Cmd) -> Result<(), String> {
        let args: &[&str] = match c {
            Cmd::Grasp => &["grasp"],
            Cmd::Release => &["release"],
            Cmd::Clear => &["clear"],
            Cmd::EStop => &["estop"],
        };
        self.run(args).map(|_| ())
    }
}

/// Relative difference |a − b| / |b|.
pub fn rel(a: f64, b: f64) -> f64 {
    ((a - b) / b).abs()
}

/// p-quantile (0..=1) of `v` (sorted in place).
pub fn quantile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// `candump -L` of the test's interface, logging to the child's stdout file.
/// `-r`: a large receive buffer, so candump (normal priority next to two
/// SCHED_FIFO loops) does not overflow.
pub fn spawn_candump(env: &Env) -> Proc {
    Proc::spawn(
        "candump",
        env.dir.path(),
        Command::new("candump")
            .args(["-L", "-r", "8388608"])
            .arg(&env.iface),
    )
}
