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

#[path = "support/serial.rs"]
mod serial;
use serial::serial;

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
    fn command(&self, _: DCommand) -> Result<(), BackendError> {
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
