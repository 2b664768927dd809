//! The control socket of `proxgrip-sim run`: JSON lines over a Unix stream
//! socket, so a test can inject faults into the running simulator and read
//! its ground truth.
//!
//! One request per line, one reply line each:
//!
//! | request | effect |
//! | --- | --- |
//! | `{"cmd":"report"}` | nothing; reply carries the [`SimReport`] |
//! | `{"faults":{…}}` | replace the faults (missing fields = off), from the next tick |
//! | `{"faults":{…},"for_ms":N}` | same, back to none N ms later |
//! | `{"cmd":"clear"}` | all faults off |
//! | `{"cmd":"reset_plant"}` | fingers and object back to the start, at rest (an operator repositioning the gripper) |
//!
//! Reply: `{"ok":true,"result":<SimReport>}` (the report after the change)
//! or `{"ok":false,"error":"…"}`. Requests are bounded ([`MAX_REQUEST`]
//! bytes); one client is served at a time.

use super::inject::InjectStats;
use super::node::SimFaults;
use super::realtime::{BusCounters, GripperThread, TripEvent};
use serde::{Deserialize, Serialize};
use std::io::{self, BufRead, BufReader, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// Longest request line [bytes].
pub const MAX_REQUEST: u64 = 64 << 10;

/// Ground truth of the running simulated gripper.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SimReport {
    /// Now [ns, CLOCK_MONOTONIC].
    pub now_ns: u64,
    /// Finger positions [m].
    pub x: [f64; 2],
    /// Finger velocities [m/s].
    pub v: [f64; 2],
    /// Forces the drives apply [N].
    pub applied: [f64; 2],
    /// Drive watchdogs tripped (zero torque).
    pub tripped: [bool; 2],
    /// True contact force |f_c| [N].
    pub contact_force: f64,
    /// True sinkage ΔW [m].
    pub sinkage: f64,
    /// Valid motor commands received.
    pub commands: u64,
    /// Motor command frames the drives rejected.
    pub rejected: u64,
    /// Watchdog trips (rising edges), both drives.
    pub watchdog_trips: u64,
    /// Loop time of each drive's last valid command [ns].
    pub last_command_ns: [Option<u64>; 2],
    /// Each drive's last watchdog trip.
    pub last_trip: [Option<TripEvent>; 2],
    /// Faults active now.
    pub faults: SimFaults,
    /// When they switch off by themselves [ns].
    pub faults_until_ns: Option<u64>,
    /// Bus-side counters.
    pub bus: BusCountersReport,
    /// Ticks of the simulator's loop.
    pub loop_ticks: u64,
    /// Overruns of the simulator's loop.
    pub loop_overruns: u64,
    /// Wake-up latency p99 of the simulator's loop [ns].
    pub loop_latency_p99_ns: u64,
    /// Tick compute time p99 of the simulator's loop [ns].
    pub loop_compute_p99_ns: u64,
}

/// [`BusCounters`] in the report.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct BusCountersReport {
    /// Frames sent.
    pub tx_ok: u64,
    /// Frames the transport refused.
    pub tx_failed: u64,
    /// Frames received.
    pub rx: u64,
    /// Sensor frames that went through the delay queue.
    pub delayed: u64,
    /// Sensor frames dropped by a full delay queue.
    pub queue_overflow: u64,
    /// Garbage frames sent.
    pub garbage: u64,
    /// Flood frames sent.
    pub flood: u64,
    /// Floods stopped by their time bound.
    pub flood_timeouts: u64,
    /// Sensor frames waiting in the delay queue now (after a delay is
    /// removed, the backlog still drains in order, then in one burst).
    #[serde(default)]
    pub queued: u64,
}

impl From<BusCounters> for BusCountersReport {
    fn from(c: BusCounters) -> Self {
        let InjectStats {
            delayed,
            queue_overflow,
            garbage,
            flood,
            flood_timeouts,
        } = c.inject;
        Self {
            tx_ok: c.tx_ok,
            tx_failed: c.tx_failed,
            rx: c.rx,
            delayed,
            queue_overflow,
            garbage,
            flood,
            flood_timeouts,
            queued: c.queued as u64,
        }
    }
}

/// The report of a running simulated gripper.
pub fn report(g: &GripperThread) -> SimReport {
    let now_ns = crate::rt::now_ns();
    let (x, v, applied, tripped, contact_force, sinkage, c, last_cmd, faults) = {
        let s = g.gripper.lock().unwrap_or_else(|p| p.into_inner());
        let st = s.plant().state();
        (
            st.x,
            st.v,
            s.applied(),
            [s.tripped(0), s.tripped(1)],
            s.plant().contact_force(),
            s.plant().sinkage(),
            s.counters(),
            [s.last_command_ns(0), s.last_command_ns(1)],
            s.faults(),
        )
    };
    let (bus, last_trip, faults_until_ns) = {
        let b = g.bus.lock().unwrap_or_else(|p| p.into_inner());
        (
            b.counters(),
            [b.last_trip(0), b.last_trip(1)],
            b.faults_until_ns(),
        )
    };
    let stats = g.handle.stats();
    SimReport {
        now_ns,
        x,
        v,
        applied,
        tripped,
        contact_force,
        sinkage,
        commands: c.commands,
        rejected: c.rejected,
        watchdog_trips: c.watchdog_trips,
        last_command_ns: last_cmd,
        last_trip,
        faults,
        faults_until_ns,
        bus: bus.into(),
        loop_ticks: stats.ticks,
        loop_overruns: stats.overruns,
        loop_latency_p99_ns: stats.latency.summary().p99,
        loop_compute_p99_ns: stats.compute.summary().p99,
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Request {
    #[serde(default)]
    cmd: Option<String>,
    #[serde(default)]
    faults: Option<SimFaults>,
    #[serde(default)]
    for_ms: Option<f64>,
}

/// Handles one request line; returns the reply line (without newline).
pub fn handle_line(g: &GripperThread, line: &str) -> String {
    let reply = |r: Result<SimReport, String>| match r {
        Ok(rep) => serde_json::json!({ "ok": true, "result": rep }),
        Err(e) => serde_json::json!({ "ok": false, "error": e }),
    };
    let r = (|| {
        let req: Request = serde_json::from_str(line).map_err(|e| format!("bad request: {e}"))?;
        match (req.cmd.as_deref(), req.faults) {
            (Some("report"), None) => {}
            (Some("clear"), None) => {
                g.set_faults(SimFaults::default(), None);
                tracing::info!("faults cleared");
            }
            (Some("reset_plant"), None) => {
                g.gripper
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .reset_plant();
                tracing::info!("plant reset: fingers back at the start");
            }
            (None, Some(f)) => {
                f.validate().map_err(|e| e.to_string())?;
                let for_ns = match req.for_ms {
                    None => None,
                    Some(ms) if ms.is_finite() && ms > 0.0 && ms <= 3_600_000.0 => {
                        Some((ms * 1e6) as u64)
                    }
                    Some(ms) => return Err(format!("for_ms = {ms}: must be in (0, 3600000]")),
                };
                g.set_faults(f, for_ns);
                tracing::info!(faults = ?f, for_ms = ?req.for_ms, "faults set");
            }
            _ => {
                return Err(
                    "expected {\"cmd\":\"report\"|\"clear\"|\"reset_plant\"} or {\"faults\":{...}}"
                        .into(),
                )
            }
        }
        Ok(report(g))
    })();
    reply(r).to_string()
}

/// The control socket server thread.
pub struct ControlServer {
    path: PathBuf,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl ControlServer {
    /// Binds `path` (a stale socket file there is replaced) and serves
    /// `gripper` on a normal-priority thread.
    pub fn start(path: &Path, gripper: Arc<GripperThread>) -> io::Result<Self> {
        if let Ok(m) = std::fs::symlink_metadata(path) {
            use std::os::unix::fs::FileTypeExt;
            if m.file_type().is_socket() {
                std::fs::remove_file(path)?;
            }
        }
        let listener = UnixListener::bind(path)?;
        listener.set_nonblocking(true)?;
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let thread = std::thread::Builder::new()
            .name("proxgrip-sim-ctl".into())
            .spawn(move || serve(&listener, &gripper, &s))?;
        tracing::info!(socket = %path.display(), "control socket listening");
        Ok(Self {
            path: path.to_owned(),
            stop,
            thread: Some(thread),
        })
    }
}

impl Drop for ControlServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let _ = std::fs::remove_file(&self.path);
    }
}

fn serve(listener: &UnixListener, g: &GripperThread, stop: &AtomicBool) {
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, _)) => {
                if let Err(e) = client(stream, g, stop) {
                    tracing::debug!(error = %e, "control client");
                }
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(10));
            }
            Err(e) => {
                tracing::warn!(error = %e, "control socket accept");
                std::thread::sleep(Duration::from_millis(100));
            }
        }
    }
}

fn client(stream: UnixStream, g: &GripperThread, stop: &AtomicBool) -> io::Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_read_timeout(Some(Duration::from_millis(200)))?;
    let mut w = stream.try_clone()?;
    let mut r = BufReader::new(stream);
    let mut line = String::new();
    let mut idle = 0;
    while !stop.load(Ordering::Relaxed) {
        line.clear();
        match (&mut r).take(MAX_REQUEST).read_line(&mut line) {
            Ok(0) => return Ok(()),
            Ok(_) if !line.ends_with('\n') && line.len() as u64 >= MAX_REQUEST => {
                writeln!(
                    w,
                    "{}",
                    serde_json::json!({"ok": false, "error": "request too long"})
                )?;
                return Ok(());
            }
            Ok(_) => {
                idle = 0;
                let t = line.trim();
                if !t.is_empty() {
                    writeln!(w, "{}", handle_line(g, t))?;
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                // A silent client may hold the socket for 30 s at most.
                idle += 1;
                if idle > 150 {
                    return Ok(());
                }
            }
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

/// A client of the control socket (for tests and scripts).
pub struct ControlClient {
    r: BufReader<UnixStream>,
    w: UnixStream,
}

impl ControlClient {
    /// Connects to the socket at `path`.
    pub fn connect(path: &Path) -> io::Result<Self> {
        let s = UnixStream::connect(path)?;
        s.set_read_timeout(Some(Duration::from_secs(10)))?;
        Ok(Self {
            w: s.try_clone()?,
            r: BufReader::new(s),
        })
    }

    /// Sends one request line; returns the report or the error text.
    pub fn request(&mut self, req: &serde_json::Value) -> io::Result<Result<SimReport, String>> {
        writeln!(self.w, "{req}")?;
        let mut line = String::new();
        self.r.read_line(&mut line)?;
        let v: serde_json::Value = serde_json::from_str(&line)
            .map_err(|e| io::Error::new(io::ErrorKind::InvalidData, e))?;
        if v["ok"] == serde_json::Value::Bool(true) {
            serde_json::from_value(v["result"].clone())
                .map(Ok)
                .map_err(|e| io::Error::new(io::ErrorKind::InvalidData, e))
        } else {
            Ok(Err(v["error"].as_str().unwrap_or("?").to_owned()))
        }
    }

    /// The report.
    pub fn report(&mut self) -> io::Result<SimReport> {
        self.request(&serde_json::json!({"cmd": "report"}))?
            .map_err(io::Error::other)
    }

    /// Sets faults (for `for_ms` only, if given).
    pub fn set_faults(&mut self, f: &SimFaults, for_ms: Option<f64>) -> io::Result<SimReport> {
        let mut req = serde_json::json!({ "faults": f });
        if let Some(ms) = for_ms {
            req["for_ms"] = ms.into();
        }
        self.request(&req)?.map_err(io::Error::other)
    }

    /// Fingers back to the start (see `reset_plant`).
    pub fn reset_plant(&mut self) -> io::Result<SimReport> {
        self.request(&serde_json::json!({"cmd": "reset_plant"}))?
            .map_err(io::Error::other)
    }

    /// All faults off.
    pub fn clear(&mut self) -> io::Result<SimReport> {
        self.request(&serde_json::json!({"cmd": "clear"}))?
            .map_err(io::Error::other)
    }
}
