//! The binaries as a new operator meets them: negative numbers reach every
//! numeric flag (and are then accepted or rejected with a clear message),
//! logs carry ANSI colour only on a terminal and never with `NO_COLOR`, and
//! a closed stdout pipe (`| head`) ends a binary quietly instead of a panic.

use proxgrip::config::{ApiConfig, Config};
use proxgrip::daemon::api::{ApiServer, Backend, BackendError};
use proxgrip::daemon::{Command as DCommand, Snapshot};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::Arc;

fn exe(name: &str) -> &'static str {
    match name {
        "proxgripd" => env!("CARGO_BIN_EXE_proxgripd"),
        "proxgrip-sim" => env!("CARGO_BIN_EXE_proxgrip-sim"),
        "proxgripctl" => env!("CARGO_BIN_EXE_proxgripctl"),
        _ => unreachable!("{name}"),
    }
}

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn run(bin: &str, args: &[&str]) -> Output {
    Command::new(exe(bin))
        .args(args)
        .current_dir(root())
        .env("NO_COLOR", "1")
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "exit {:?}\nstdout: {}\nstderr: {}",
        o.status.code(),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// Flags taking a value in `bin [sub] --help`.
fn value_flags(bin: &str, sub: &[&str]) -> BTreeSet<String> {
    let mut args = sub.to_vec();
    args.push("--help");
    let o = run(bin, &args);
    assert!(o.status.success(), "{}", text(&o));
    String::from_utf8_lossy(&o.stdout)
        .lines()
        .filter_map(|l| {
            let l = l.trim_start();
            let l = l.split_once("--").map(|x| x.1)?;
            let (name, rest) = l.split_once(' ')?;
            rest.starts_with('<').then(|| name.to_string())
        })
        .collect()
}

/// Every numeric flag of every binary with a negative value: `(binary,
/// args, flag, exit code)`. 0 = accepted and run; 2 = rejected with a
/// usage message; 3 = accepted, then the daemon / CAN interface is absent.
const NEGATIVE: &[(&str, &[&str], &str, i32)] = &[
    (
        "proxgripd",
        &["--sim", "--grasp", "--hold", "-1"],
        "hold",
        2,
    ),
    (
        "proxgrip-sim",
        &[
            "offline",
            "--quiet",
            "--duration",
            "0.2",
            "--center",
            "-0.01",
            "--out",
            "OUT",
        ],
        "center",
        0,
    ),
    (
        "proxgrip-sim",
        &["offline", "--stiffness", "-5", "--out", "OUT"],
        "stiffness",
        1,
    ),
    (
        "proxgrip-sim",
        &["offline", "--d-pd", "-900", "--out", "OUT"],
        "d-pd",
        1,
    ),
    (
        "proxgrip-sim",
        &["offline", "--width", "-0.06", "--out", "OUT"],
        "width",
        1,
    ),
    (
        "proxgrip-sim",
        &["offline", "--force", "-5", "--out", "OUT"],
        "force",
        1,
    ),
    (
        "proxgrip-sim",
        &["offline", "--duration", "-1", "--out", "OUT"],
        "duration",
        1,
    ),
    (
        "proxgrip-sim",
        &["offline", "--case", "-1", "--out", "OUT"],
        "case",
        2,
    ),
    (
        "proxgrip-sim",
        &["offline", "--every", "-3", "--out", "OUT"],
        "every",
        2,
    ),
    (
        "proxgrip-sim",
        &["run", "--iface", "nope0", "--feedback-divider", "-1"],
        "feedback-divider",
        2,
    ),
    (
        "proxgrip-sim",
        &["run", "--iface", "nope0", "--priority", "-3"],
        "priority",
        2,
    ),
    (
        "proxgrip-sim",
        &["run", "--iface", "nope0", "--exit-after", "-1"],
        "exit-after",
        2,
    ),
    (
        "proxgrip-sim",
        &["run", "--iface", "nope0", "--drop-rate", "-0.1"],
        "drop-rate",
        2,
    ),
    (
        "proxgrip-sim",
        &["run", "--iface", "nope0", "--drop-burst", "-1"],
        "drop-burst",
        2,
    ),
    (
        "proxgrip-sim",
        &["run", "--iface", "nope0", "--delay-ms", "-2"],
        "delay-ms",
        2,
    ),
    (
        "proxgrip-sim",
        &["run", "--iface", "nope0", "--jitter-ms", "-2"],
        "jitter-ms",
        2,
    ),
    (
        "proxgrip-sim",
        &["run", "--iface", "nope0", "--stuck", "-1"],
        "stuck",
        2,
    ),
    (
        "proxgrip-sim",
        &["run", "--iface", "nope0", "--silent-sensor", "-1"],
        "silent-sensor",
        2,
    ),
    (
        "proxgrip-sim",
        &["run", "--iface", "nope0", "--silent-drive", "-1"],
        "silent-drive",
        2,
    ),
    (
        "proxgrip-sim",
        &["run", "--iface", "nope0", "--sensor-fault", "-1"],
        "sensor-fault",
        2,
    ),
    (
        "proxgrip-sim",
        &["run", "--iface", "nope0", "--drive-fault", "-1"],
        "drive-fault",
        2,
    ),
    (
        "proxgrip-sim",
        &["run", "--iface", "nope0", "--motor-unresponsive", "-1"],
        "motor-unresponsive",
        2,
    ),
    (
        "proxgrip-sim",
        &["run", "--iface", "nope0", "--corrupt-rate", "-0.5"],
        "corrupt-rate",
        2,
    ),
    (
        "proxgrip-sim",
        &["run", "--iface", "nope0", "--garbage-per-s", "-10"],
        "garbage-per-s",
        2,
    ),
    (
        "proxgrip-sim",
        &["run", "--iface", "nope0", "--flood-per-s", "-10"],
        "flood-per-s",
        2,
    ),
    (
        "proxgrip-sim",
        &["run", "--iface", "nope0", "--flood-id", "-1"],
        "flood-id",
        2,
    ),
    (
        "proxgripctl",
        &["--socket", "SOCK", "--timeout", "-1", "status"],
        "timeout",
        2,
    ),
    (
        "proxgripctl",
        &["--socket", "SOCK", "grasp", "--f-d", "-1"],
        "f-d",
        3,
    ),
    (
        "proxgripctl",
        &["--socket", "SOCK", "grasp", "--d-pd", "-1"],
        "d-pd",
        3,
    ),
    (
        "proxgripctl",
        &[
            "--socket",
            "SOCK",
            "grasp",
            "--wait",
            "--wait-timeout",
            "-1",
        ],
        "wait-timeout",
        2,
    ),
    (
        "proxgripctl",
        &["--socket", "SOCK", "set-gains", "--f-d", "-1"],
        "f-d",
        3,
    ),
    (
        "proxgripctl",
        &["--socket", "SOCK", "set-gains", "--d-pd", "-1"],
        "d-pd",
        3,
    ),
    (
        "proxgripctl",
        &["--socket", "SOCK", "watch", "--hz", "-1"],
        "hz",
        2,
    ),
    (
        "proxgripctl",
        &["--socket", "SOCK", "watch", "--count", "-1"],
        "count",
        2,
    ),
];

/// Value flags that are not numbers.
const NOT_NUMERIC: &[&str] = &[
    "config",
    "iface",
    "out",
    "telemetry",
    "mcap",
    "live",
    "check-config",
    "api-socket",
    "log",
    "control-socket",
    "report",
    "socket",
];

use crate::support::serial::serial;

#[test]
fn every_numeric_flag_takes_a_negative_value() {
    let _serial = serial();
    let out = tempfile::tempdir().unwrap();
    let sock = out.path().join("absent.sock");
    // The table covers every value flag of every (sub)command's --help.
    for (bin, sub) in [
        ("proxgripd", &[][..]),
        ("proxgrip-sim", &["offline"][..]),
        ("proxgrip-sim", &["run"][..]),
        ("proxgripctl", &["grasp"][..]),
        ("proxgripctl", &["set-gains"][..]),
        ("proxgripctl", &["watch"][..]),
        ("proxgripctl", &["status"][..]),
    ] {
        for flag in value_flags(bin, sub) {
            // Global flags show under every subcommand: match on the flag.
            let covered = NEGATIVE.iter().any(|(b, _, f, _)| *b == bin && *f == flag);
            assert!(
                covered || NOT_NUMERIC.contains(&flag.as_str()),
                "{bin} {sub:?} --{flag}: not in the NEGATIVE table"
            );
        }
    }
    for (bin, args, flag, want) in NEGATIVE {
        let args: Vec<String> = args
            .iter()
            .map(|a| match *a {
                "OUT" => out.path().join("run").display().to_string(),
                "SOCK" => sock.display().to_string(),
                a => a.to_string(),
            })
            .collect();
        let argv: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = run(bin, &argv);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !err.contains("unexpected argument") && !err.contains("panicked"),
            "{bin} --{flag}: {}",
            text(&o)
        );
        assert_eq!(o.status.code(), Some(*want), "{bin} --{flag}: {}", text(&o));
        if *want == 1 || *want == 2 {
            // The refusal quotes the value it refused.
            let value = argv[argv.iter().position(|a| *a == format!("--{flag}")).unwrap() + 1];
            assert!(err.contains(value), "{bin} --{flag}: {}", text(&o));
        }
    }
}

fn short_grasp(out: &Path) -> Command {
    let mut c = Command::new(exe("proxgripd"));
    c.args(["--sim", "--grasp", "--hold", "0.3", "--no-api", "--out"])
        .arg(out)
        .current_dir(root())
        .env_remove("NO_COLOR")
        .stdin(Stdio::null());
    c
}

#[test]
fn no_ansi_colour_when_stderr_is_not_a_terminal() {
    let _serial = serial();
    let out = tempfile::tempdir().unwrap();
    let o = short_grasp(out.path()).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("INFO"), "no log lines: {}", text(&o));
    assert!(!err.contains('\x1b'), "ANSI codes in piped stderr: {err:?}");
}

/// Runs `cmd` on a pseudo-terminal (util-linux `script`), returns what it printed.
fn on_tty(cmd: &str, no_color: bool) -> String {
    let mut c = Command::new("script");
    c.args(["-qec", cmd, "/dev/null"]).stdin(Stdio::null());
    if no_color {
        c.env("NO_COLOR", "1");
    } else {
        c.env_remove("NO_COLOR");
    }
    let o = c
        .output()
        .expect("util-linux `script` (bsdutils) is needed for the TTY test");
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn colour_on_a_terminal_unless_no_color() {
    let _serial = serial();
    let out = tempfile::tempdir().unwrap();
    let cmd = format!(
        "{} --sim --grasp --hold 0.3 --no-api --out {}",
        exe("proxgripd"),
        out.path().display()
    );
    let tty = on_tty(&cmd, false);
    assert!(tty.contains("INFO"), "no log lines on the tty: {tty:?}");
    assert!(tty.contains("\x1b["), "no colour on a terminal: {tty:?}");
    let plain = on_tty(&cmd, true);
    assert!(plain.contains("INFO"), "no log lines on the tty: {plain:?}");
    assert!(
        !plain.contains('\x1b'),
        "colour despite NO_COLOR: {plain:?}"
    );
}

/// Runs `bin args` with stdout a pipe whose reader is already gone.
fn closed_pipe(bin: &str, args: &[&str]) -> Output {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let child = Command::new(exe(bin))
        .args(args)
        .current_dir(root())
        .env("NO_COLOR", "1")
        .stdin(Stdio::null())
        .stdout(writer)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child.wait_with_output().unwrap()
}

struct Stub;

impl Backend for Stub {
    fn command(&self, _: DCommand, _: std::time::Duration) -> Result<(), BackendError> {
        Ok(())
    }
    fn snapshot(&self) -> Snapshot {
        proxgrip::daemon::Core::new(&Config::default()).snapshot()
    }
    fn stats(&self) -> serde_json::Value {
        serde_json::json!({"loop": {"ticks": 1}})
    }
}

#[test]
fn a_closed_stdout_pipe_ends_every_binary_quietly() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let sock: PathBuf = dir.path().join("api.sock");
    let cfg = ApiConfig {
        socket: sock.clone(),
        ..ApiConfig::default()
    };
    let mut server = ApiServer::bind(&cfg, Arc::new(Stub)).unwrap();
    server.serve().unwrap();
    let log = dir.path().join("candump.log");
    std::fs::write(&log, "(1700000000.000001) vcan0 123#00\n".repeat(2000)).unwrap();
    let s = sock.display().to_string();
    let out = dir.path().join("sim").display().to_string();
    let l = log.display().to_string();
    let cases: Vec<(&str, Vec<&str>)> = vec![
        ("proxgripctl", vec!["--socket", &s, "status"]),
        ("proxgripctl", vec!["--socket", &s, "stats"]),
        ("proxgripctl", vec!["--socket", &s, "release"]),
        (
            "proxgripctl",
            vec!["--socket", &s, "watch", "--count", "3", "--hz", "50"],
        ),
        ("proxgripctl", vec!["decode", &l]),
        ("proxgripctl", vec!["check-config", "config/sim.toml"]),
        (
            "proxgrip-sim",
            vec!["offline", "--quiet", "--duration", "0.2", "--out", &out],
        ),
        ("proxgripd", vec!["--check-config", "config/sim.toml"]),
    ];
    for (bin, args) in cases {
        let o = closed_pipe(bin, &args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !err.contains("panicked") && !err.contains("Broken pipe"),
            "{bin} {args:?}: {}",
            text(&o)
        );
        assert_eq!(o.status.code(), Some(141), "{bin} {args:?}: {}", text(&o));
    }
    server.shutdown();
}

/// Issues 12/13: `proxgripctl decode` names the drive protocol's frames when
/// the config says cia402 or mit (and the proxgrip frames as before).
#[test]
fn decode_names_canopen_and_mit_frames_from_the_config() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("drives.log");
    std::fs::write(
        &log,
        "(1700000000.000001) vcan0 000#0105\n\
         (1700000000.000002) vcan0 080#\n\
         (1700000000.000003) vcan0 585#8017100000000206\n\
         (1700000000.000004) vcan0 706#05\n\
         (1700000000.000005) vcan0 001#FFFFFFFFFFFFFFFC\n",
    )
    .unwrap();
    let l = log.display().to_string();
    let o = run(
        "proxgripctl",
        &["--config", "config/sim-cia402.toml", "decode", &l],
    );
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", text(&o));
    for want in [
        "000#0105 NMT Start node 5",
        "080# SYNC",
        "585#8017100000000206 SDO response finger 0 node 5 ABORT 0x1017:00",
        "706#05 heartbeat finger 1 node 6 state=Operational",
        "4 drive-protocol frames",
    ] {
        assert!(out.contains(want), "{want}\n{out}");
    }
    let o = run(
        "proxgripctl",
        &["--config", "config/sim-mit.toml", "decode", &l],
    );
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        out.contains("001#FFFFFFFFFFFFFFFC MIT command finger 0 node 1 EnterMotorMode"),
        "{out}"
    );
    // Without a drive protocol the same log has no drive frames.
    let o = run("proxgripctl", &["decode", &l]);
    assert!(String::from_utf8_lossy(&o.stdout).contains(" 0 drive-protocol frames"));
}

// ---- the e-stop latch file as an operator meets it (issue 21, item 5) ----

/// `proxgripd --sim` serving on a socket in `dir`, killed on drop.
struct Served {
    child: Option<std::process::Child>,
    sock: PathBuf,
    log: PathBuf,
}

impl Served {
    /// Starts it with `safety` lines appended to `[safety]`; does not wait.
    fn spawn(dir: &Path, safety: &str) -> Self {
        let sock = dir.join("p.sock");
        let cfg = format!(
            "[rt]\nrequire_realtime = false\nlock_memory = false\n\n\
             [can]\nsensor_timeout_ms = 50.0\nfeedback_timeout_ms = 50.0\ncommand_watchdog_ms = 100.0\n\n\
             [safety]\ndrive_enable_timeout_ms = 500.0\n{safety}\n\n\
             [api]\nsocket = \"{}\"\n",
            sock.display()
        );
        let path = dir.join("served.toml");
        std::fs::write(&path, cfg).unwrap();
        let log = dir.join("proxgripd.log");
        let child = Command::new(exe("proxgripd"))
            .args(["--sim", "--config"])
            .arg(&path)
            .env("NO_COLOR", "1")
            .env_remove("STATE_DIRECTORY")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap();
        Self {
            child: Some(child),
            sock,
            log,
        }
    }

    /// Waits until `status` answers (true) or the daemon exited (false).
    fn up(&mut self) -> bool {
        let t0 = std::time::Instant::now();
        while t0.elapsed() < std::time::Duration::from_secs(20) {
            if self.exited(std::time::Duration::ZERO).is_some() {
                return false;
            }
            if self.status().is_some() {
                return true;
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        panic!("proxgripd neither answered nor exited:\n{}", self.log());
    }

    /// The exit status if it exits within `t`.
    fn exited(&mut self, t: std::time::Duration) -> Option<std::process::ExitStatus> {
        let t0 = std::time::Instant::now();
        loop {
            if let Some(st) = self.child.as_mut()?.try_wait().unwrap() {
                return Some(st);
            }
            if t0.elapsed() >= t {
                return None;
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    }

    fn status(&self) -> Option<serde_json::Value> {
        let mut c = proxgrip::daemon::api::ApiClient::connect(
            &self.sock,
            std::time::Duration::from_secs(2),
        )
        .ok()?;
        c.request(&proxgrip::daemon::api::Request::Status {}).ok()
    }

    fn ctl(&self, args: &[&str]) -> Output {
        let s = self.sock.display().to_string();
        let mut a = vec!["--socket", s.as_str()];
        a.extend_from_slice(args);
        run("proxgripctl", &a)
    }

    fn pid(&self) -> u32 {
        self.child.as_ref().unwrap().id()
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Waits up to 5 s for `f(status)`.
    fn wait_status(&self, what: &str, f: impl Fn(&serde_json::Value) -> bool) -> serde_json::Value {
        let t0 = std::time::Instant::now();
        loop {
            if let Some(v) = self.status().filter(|v| f(v)) {
                return v;
            }
            assert!(
                t0.elapsed() < std::time::Duration::from_secs(5),
                "timed out: {what}; last status {:?}\n{}",
                self.status(),
                self.log()
            );
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn toml_path(p: &Path) -> String {
    format!("latch_file = \"{}\"", p.display())
}

fn estop_cause(v: &serde_json::Value) -> bool {
    v["causes"]
        .as_array()
        .is_some_and(|c| c.iter().any(|c| c == "estop"))
}

/// Issue 21 item 5: the latch file's directory vanished after start (a
/// cleaned runtime directory, a full or read-only state file system fails
/// alike): `proxgripctl estop` said `ok: estop accepted`, exit 0, while the
/// log said the file could not be written. Now the e-stop still takes
/// effect, the answer says it was not persisted (exit 4), the status counts
/// the failed write, and housekeeping's retry persists it once it can.
#[test]
fn an_estop_that_cannot_be_persisted_is_not_acknowledged_as_ok() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");
    std::fs::create_dir(&state).unwrap();
    let latch = state.join("estop.latch");
    let mut d = Served::spawn(dir.path(), &toml_path(&latch));
    assert!(d.up(), "did not start:\n{}", d.log());
    std::fs::remove_dir(&state).unwrap();

    let o = d.ctl(&["estop"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(4), "{}", text(&o));
    assert!(
        err.contains("NOT persisted") && err.contains(latch.to_str().unwrap()),
        "{}",
        text(&o)
    );
    assert!(!latch.exists());
    // In effect at once all the same, and the status says it is not on disk.
    let v = d.wait_status("e-stop latched", estop_cause);
    let l = &v["estop_latch"];
    assert_eq!(l["file"], latch.to_str().unwrap(), "{v}");
    assert_eq!(l["present"], false, "{v}");
    assert!(l["write_failures"].as_u64() >= Some(1), "{v}");
    assert!(
        l["last_error"]
            .as_str()
            .is_some_and(|e| e.contains(latch.to_str().unwrap())),
        "{v}"
    );
    let o = d.ctl(&["status"]);
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("NOT persisted"),
        "{}",
        text(&o)
    );
    // Housekeeping retries every second: the directory back, the file follows.
    std::fs::create_dir(&state).unwrap();
    d.wait_status("latch file written late", |v| {
        v["estop_latch"]["present"] == true
    });
    assert!(latch.exists());
}

/// Issue 21 item 5: start-up accepted a latch file it could never write (its
/// parent a regular file: fails for root too), so every e-stop after it was
/// forgotten by a restart. Now the daemon refuses to start and names the
/// path; `safety.require_latch_file = false` starts it with a loud error,
/// and then an e-stop, by the API or by SIGUSR1, shows the failed persist.
#[test]
fn start_up_refuses_a_latch_file_it_cannot_create() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a-file");
    std::fs::write(&file, "not a directory").unwrap();
    let latch = file.join("estop.latch");
    let mut d = Served::spawn(dir.path(), &toml_path(&latch));
    let st = d.exited(std::time::Duration::from_secs(10));
    assert!(
        st.is_some_and(|s| !s.success()),
        "started with a latch file it cannot create ({st:?}):\n{}",
        d.log()
    );
    let log = d.log();
    assert!(
        log.contains(latch.to_str().unwrap()) && log.contains("require_latch_file"),
        "{log}"
    );
    drop(d);

    let mut d = Served::spawn(
        dir.path(),
        &format!("{}\nrequire_latch_file = false", toml_path(&latch)),
    );
    assert!(d.up(), "did not start:\n{}", d.log());
    assert!(d.log().contains("ERROR"), "no loud warning:\n{}", d.log());
    // SIGUSR1: housekeeping's write fails, counted and shown.
    let k = Command::new("kill")
        .args(["-USR1", &d.pid().to_string()])
        .status()
        .unwrap();
    assert!(k.success());
    let v = d.wait_status("SIGUSR1 e-stop with a failed write", |v| {
        estop_cause(v) && v["estop_latch"]["write_failures"].as_u64() >= Some(1)
    });
    assert_eq!(v["estop_latch"]["present"], false, "{v}");
    let o = d.ctl(&["estop"]);
    assert_eq!(o.status.code(), Some(4), "{}", text(&o));
    let o = d.ctl(&["stats", "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["api"]["estops_not_persisted"], 1, "{v}");
}

/// Issue 21 item 5: a latch file under a missing directory was accepted and
/// then never written (`ok`, exit 0, no file). Start-up now creates the
/// directory, as it does for the API socket's.
#[test]
fn a_latch_file_under_a_missing_directory_is_created_at_start() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let latch = dir.path().join("missing/deeper/estop.latch");
    let mut d = Served::spawn(dir.path(), &toml_path(&latch));
    assert!(d.up(), "did not start:\n{}", d.log());
    let o = d.ctl(&["estop"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("ok: estop accepted"),
        "{}",
        text(&o)
    );
    assert!(latch.exists(), "not persisted:\n{}", d.log());
}
