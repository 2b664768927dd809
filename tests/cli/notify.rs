//! The sd_notify protocol as systemd sees it (`systemd/proxgripd@.service`,
//! Type=notify, WatchdogSec=): run the real `proxgripd --sim` (serve mode
//! against the in-process simulated gripper) with `NOTIFY_SOCKET` pointing at
//! a datagram socket of ours, and check that READY=1, STATUS= and repeated
//! WATCHDOG=1 arrive, and that SIGTERM ends it cleanly with status 0.
//!
//! Every wait is bounded; the child is killed if the test fails.

use crate::support::serial::serial;
use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// Kills and reaps the daemon unless the test already did.
struct Guard(Option<Child>);

impl Guard {
    fn child(&mut self) -> &mut Child {
        self.0.as_mut().expect("child running")
    }

    /// Waits up to `timeout` for the child to exit.
    fn wait_for(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            if let Some(st) = self.child().try_wait().expect("try_wait") {
                self.0 = None;
                return Some(st);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }
}

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(c) = &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// With `--config`, the built-in `--sim` relaxations are not applied: set them
/// here (no RT privileges needed, timeouts for a loaded non-RT host), and keep
/// the API socket out of /run.
fn write_config(dir: &Path) -> std::path::PathBuf {
    let cfg = format!(
        "[rt]\nrequire_realtime = false\n\n\
         [can]\nsensor_timeout_ms = 50.0\nfeedback_timeout_ms = 50.0\ncommand_watchdog_ms = 100.0\n\n\
         [api]\nsocket = \"{}\"\n",
        dir.join("p.sock").display()
    );
    let path = dir.join("notify.toml");
    std::fs::write(&path, cfg).expect("write config");
    path
}

#[derive(Default, Debug)]
struct Seen {
    ready: usize,
    status: Vec<String>,
    watchdog: usize,
    other: Vec<String>,
}

impl Seen {
    fn add(&mut self, datagram: &str) {
        for line in datagram.lines() {
            match line {
                "READY=1" => self.ready += 1,
                "WATCHDOG=1" => self.watchdog += 1,
                l if l.starts_with("STATUS=") => self.status.push(l.to_string()),
                l => self.other.push(l.to_string()),
            }
        }
    }

    fn complete(&self) -> bool {
        self.ready > 0 && !self.status.is_empty() && self.watchdog >= 5
    }
}

#[test]
fn ready_status_watchdog_then_clean_sigterm() {
    // One real-time proxgripd at a time in this suite (cli.rs runs others).
    let _serial = serial();
    let dir = tempfile::tempdir().expect("tempdir");
    let sock_path = dir.path().join("notify.sock");
    let sock = UnixDatagram::bind(&sock_path).expect("bind notify socket");
    sock.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let cfg = write_config(dir.path());

    // systemd always sets WATCHDOG_PID together with WATCHDOG_USEC, and the
    // sd-notify crate (0.4) enables the watchdog only if WATCHDOG_PID equals
    // its own pid. The pid is known only after the spawn, so a shell sets it
    // to its own pid and `exec`s the daemon, which keeps that pid.
    let child = Command::new("/bin/sh")
        .arg("-c")
        .arg("WATCHDOG_PID=$$ exec \"$0\" \"$@\"")
        .arg(env!("CARGO_BIN_EXE_proxgripd"))
        .args(["--sim", "--log", "warn", "--config"])
        .arg(&cfg)
        .env("NOTIFY_SOCKET", &sock_path)
        .env("WATCHDOG_USEC", "200000")
        .env_remove("WATCHDOG_PID")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn proxgripd");
    let mut guard = Guard(Some(child));

    // ~2 s of messages once ready; at most 15 s in all (slow CI host).
    let t0 = Instant::now();
    let mut seen = Seen::default();
    let mut ready_at = None;
    let mut buf = [0u8; 4096];
    while t0.elapsed() < Duration::from_secs(15) {
        if let Some(st) = guard.child().try_wait().expect("try_wait") {
            panic!("proxgripd exited early with {st}; seen so far: {seen:?}");
        }
        match sock.recv(&mut buf) {
            Ok(n) => seen.add(&String::from_utf8_lossy(&buf[..n])),
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(e) => panic!("recv: {e}"),
        }
        if seen.ready > 0 && ready_at.is_none() {
            ready_at = Some(Instant::now());
        }
        if ready_at.is_some_and(|t| t.elapsed() >= Duration::from_secs(2)) && seen.complete() {
            break;
        }
    }
    assert_eq!(seen.ready, 1, "READY=1 exactly once: {seen:?}");
    assert!(!seen.status.is_empty(), "no STATUS= line: {seen:?}");
    assert!(
        seen.status.iter().any(|s| s.starts_with("STATUS=idle")),
        "first status after start is idle: {seen:?}"
    );
    // WATCHDOG_USEC = 200 ms: pinged every ~50 ms while the loop runs.
    assert!(seen.watchdog >= 5, "too few WATCHDOG=1: {seen:?}");
    assert!(seen.other.is_empty(), "unexpected lines: {seen:?}");

    let pid = guard.child().id() as libc::pid_t;
    // SAFETY: plain kill(2) on our own child, which has not been reaped yet.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGTERM) }, 0);
    let st = guard
        .wait_for(Duration::from_secs(5))
        .expect("proxgripd did not exit within 5 s of SIGTERM");
    assert!(st.success(), "exit after SIGTERM: {st}");
}
