//! `proxgripctl`: command-line client of the proxgripd control API
//! (`docs/api.md`). Thin: every daemon command is one request on the socket.
//!
//! Exit codes: 0 ok; 1 the daemon refused (or a waited-for grasp did not
//! reach holding); 2 usage or configuration error; 3 cannot talk to the daemon;
//! 4 `estop` is in effect but the daemon could not persist it (its latch
//! file); 141 stdout was closed by its reader (`proxgripctl status | head -1`), quietly.

#[macro_use]
#[path = "common/mod.rs"]
mod common;

use proxgrip::can::candump;
use std::io::{self, BufRead, BufReader, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::{Parser, Subcommand};
use proxgrip::config::{ApiConfig, Config};
use proxgrip::daemon::api::{ApiClient, ClientError, Request};
use serde_json::Value;

/// Control client for proxgripd.
#[derive(Debug, Parser)]
#[command(
    name = "proxgripctl",
    version,
    after_help = "Exit codes: 0 ok; 1 the daemon refused, or a waited-for grasp did not reach holding; \
2 usage or configuration error; 3 cannot talk to the daemon; \
4 estop: in effect, but the daemon could not persist it (latch file), so a restart would forget it; \
141 stdout closed by its reader."
)]
struct Cli {
    /// Control socket [default: [api].socket of --config, else /run/proxgrip/proxgripd.sock].
    #[arg(long, global = true, value_name = "PATH")]
    socket: Option<PathBuf>,
    /// Daemon configuration: socket path, and CAN IDs for `decode`.
    #[arg(long, global = true, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Reply timeout [s]. A command carries it (less 0.1 s, at most half):
    /// the daemon refuses it once that passed, so a command that timed out
    /// was not executed.
    #[arg(allow_negative_numbers = true, long, global = true, default_value_t = 5.0, value_parser = common::positive)]
    timeout: f64,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// State, fault, finger signals, grasp outcome and counters.
    Status {
        /// Print the raw JSON result.
        #[arg(long)]
        json: bool,
    },
    /// Start a grasp (from idle).
    Grasp {
        /// Desired grasp force F_d [N].
        #[arg(allow_negative_numbers = true, long)]
        f_d: Option<f64>,
        /// Deformation suppression gain D_pd [N·s].
        #[arg(allow_negative_numbers = true, long)]
        d_pd: Option<f64>,
        /// Wait until holding or fault and print the outcome.
        #[arg(long)]
        wait: bool,
        /// Give up waiting after this long [s].
        #[arg(allow_negative_numbers = true, long, default_value_t = 15.0, value_parser = common::positive)]
        wait_timeout: f64,
    },
    /// Open the fingers, then idle.
    Release,
    /// End the grasp and hold the fingers where they are.
    Stop,
    /// Emergency stop (zero torque, latched until `clear`), on the e-stop
    /// socket first, then the main socket. Exit 4: the e-stop is in effect
    /// but the daemon could not write its latch file (a restart would forget it).
    Estop,
    /// Clear a latched fault.
    Clear,
    /// Change the default F_d / D_pd.
    SetGains {
        /// F_d [N].
        #[arg(allow_negative_numbers = true, long)]
        f_d: Option<f64>,
        /// D_pd [N·s].
        #[arg(allow_negative_numbers = true, long)]
        d_pd: Option<f64>,
    },
    /// Loop timing and frame/error counters.
    Stats {
        /// Print the raw JSON result.
        #[arg(long)]
        json: bool,
    },
    /// One live status line at a fixed rate.
    Watch {
        /// Rate [Hz].
        #[arg(allow_negative_numbers = true, long, default_value_t = 10.0, value_parser = common::positive)]
        hz: f64,
        /// Stop after this many lines.
        #[arg(allow_negative_numbers = true, long)]
        count: Option<u64>,
    },
    /// Validate a configuration file (no daemon needed).
    CheckConfig {
        /// TOML file.
        file: PathBuf,
    },
    /// Decode a `candump -l` log (stdin if no FILE).
    Decode {
        /// Log file.
        file: Option<PathBuf>,
        /// Write the frames and their decoded signals as MCAP (for Foxglove)
        /// instead of printing them.
        #[arg(long, value_name = "OUT")]
        mcap: Option<PathBuf>,
    },
}

/// How a run failed; each maps to an exit code.
enum Failure {
    /// 1: the daemon refused, or the grasp did not succeed.
    Refused(String),
    /// 2: usage or configuration.
    Usage(String),
    /// 3: cannot talk to the daemon.
    Comm(String),
    /// 4: the e-stop is in effect but not persisted.
    NotPersisted(String),
}

impl From<ClientError> for Failure {
    fn from(e: ClientError) -> Self {
        match &e {
            ClientError::Refused { kind, message } => {
                Failure::Refused(format!("refused ({kind}): {message}"))
            }
            ClientError::Connect { path, source } => {
                let hint = match source.kind() {
                    io::ErrorKind::NotFound => "no socket there: is proxgripd running?",
                    io::ErrorKind::PermissionDenied => {
                        "permission denied: is your user in the socket's group? (ls -l the socket)"
                    }
                    io::ErrorKind::ConnectionRefused => {
                        "nobody is listening (stale socket): is proxgripd running?"
                    }
                    _ => "is proxgripd running? check the socket path, permissions and group",
                };
                Failure::Comm(format!("{e}\nhint: {hint} (socket {})", path.display()))
            }
            _ => Failure::Comm(e.to_string()),
        }
    }
}

fn main() -> ExitCode {
    // A closed stdout ends quietly with exit 141 through `outln!` (EPIPE);
    // SIGPIPE stays ignored so a daemon closing the socket is an error, not a kill.
    let cli = Cli::parse();
    match run(&cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(f) => {
            let (code, msg) = match f {
                Failure::Refused(m) => (1, m),
                Failure::Usage(m) => (2, m),
                Failure::Comm(m) => (3, m),
                Failure::NotPersisted(m) => (4, m),
            };
            eprintln!("proxgripctl: {msg}");
            ExitCode::from(code)
        }
    }
}

fn load_config(path: &Path) -> Result<Config, Failure> {
    Config::from_file(path).map_err(|e| Failure::Usage(e.to_string()))
}

fn socket_path(cli: &Cli) -> Result<PathBuf, Failure> {
    Ok(match (&cli.socket, &cli.config) {
        (Some(s), _) => s.clone(),
        (None, Some(c)) => load_config(c)?.api.socket,
        (None, None) => ApiConfig::default().socket,
    })
}

/// The e-stop socket: beside `--socket`, else `[api]` of `--config`, else the default.
fn estop_socket_path(cli: &Cli) -> Result<PathBuf, Failure> {
    Ok(match (&cli.socket, &cli.config) {
        (Some(s), _) => ApiConfig::estop_socket_beside(s),
        (None, Some(c)) => load_config(c)?.api.estop_socket_path(),
        (None, None) => ApiConfig::default().estop_socket_path(),
    })
}

fn connect(cli: &Cli) -> Result<ApiClient, Failure> {
    let path = socket_path(cli)?;
    Ok(ApiClient::connect(
        path,
        Duration::from_secs_f64(cli.timeout),
    )?)
}

fn run(cli: &Cli) -> Result<(), Failure> {
    let simple = |req: Request| -> Result<(), Failure> {
        connect(cli)?.request(&req)?;
        outln!("ok: {} accepted", req.name());
        Ok(())
    };
    match &cli.cmd {
        Cmd::CheckConfig { file } => {
            load_config(file)?;
            outln!("OK: {}", file.display());
            Ok(())
        }
        Cmd::Decode { file, mcap } => decode(cli, file.as_deref(), mcap.as_deref()),
        Cmd::Status { json } => {
            let v = connect(cli)?.request(&Request::Status {})?;
            if *json {
                outln!("{v}");
            } else {
                print_status(&v);
            }
            Ok(())
        }
        Cmd::Stats { json } => {
            let v = connect(cli)?.request(&Request::Stats {})?;
            if *json {
                outln!("{v}");
            } else {
                print_tree(&v, 0);
            }
            Ok(())
        }
        Cmd::Grasp {
            f_d,
            d_pd,
            wait,
            wait_timeout,
        } => {
            let req = Request::Grasp {
                f_d: *f_d,
                d_pd: *d_pd,
            };
            if !*wait {
                return simple(req);
            }
            grasp_wait(&mut connect(cli)?, req, *wait_timeout)
        }
        Cmd::Release => simple(Request::Release {}),
        Cmd::Stop => simple(Request::Stop {}),
        Cmd::Estop => {
            // The e-stop socket first: nothing on the main socket can block it.
            let done = ApiClient::estop(
                &estop_socket_path(cli)?,
                &socket_path(cli)?,
                Duration::from_secs_f64(cli.timeout),
            )?;
            if let Some(why) = done.not_persisted() {
                return Err(Failure::NotPersisted(format!(
                    "estop accepted (via {}) and in effect, but NOT persisted: {why}; \
                     a restart of the daemon would come up without it (see `proxgripctl status`)",
                    done.via.display()
                )));
            }
            println!("ok: estop accepted (via {})", done.via.display());
            Ok(())
        }
        Cmd::Clear => simple(Request::Clear {}),
        Cmd::SetGains { f_d, d_pd } => simple(Request::SetGains {
            f_d: *f_d,
            d_pd: *d_pd,
        }),
        Cmd::Watch { hz, count } => watch(&mut connect(cli)?, *hz, *count),
    }
}

fn decode(cli: &Cli, file: Option<&Path>, mcap: Option<&Path>) -> Result<(), Failure> {
    let cfg = match &cli.config {
        Some(c) => load_config(c)?,
        None => proxgrip::config::Config::default(),
    };
    let can = cfg.can.clone();
    // With `[drive] protocol = "cia402" | "mit"`: its frames are named too.
    let drive = proxgrip::drive::describe::DriveDescriber::from_config(&cfg);
    let reader: Box<dyn BufRead> = match file {
        Some(f) => {
            Box::new(BufReader::new(std::fs::File::open(f).map_err(|e| {
                Failure::Usage(format!("cannot open {}: {e}", f.display()))
            })?))
        }
        None => Box::new(io::stdin().lock()),
    };
    if let Some(path) = mcap {
        let (bad, frames) = proxgrip::telemetry::candump_to_mcap(reader, path, &can)
            .map_err(|e| Failure::Usage(format!("decode: {e}")))?;
        outln!(
            "wrote {}: {frames} frames, {bad} lines not parsed",
            path.display()
        );
        return Ok(());
    }
    let out = io::stdout().lock();
    match candump::decode_log_with(reader, out, &can, &drive) {
        Ok(_) => Ok(()),
        Err(e) if e.kind() == io::ErrorKind::BrokenPipe => common::stdout_failed(&e),
        Err(e) => Err(Failure::Usage(format!("decode: {e}"))),
    }
}

fn num(v: &Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or(f64::NAN)
}

fn pair(v: &Value, key: &str, scale: f64, prec: usize) -> String {
    let a = |i: usize| v[key][i].as_f64().unwrap_or(f64::NAN) * scale;
    format!("{:+10.prec$} {:+10.prec$}", a(0), a(1))
}

fn fault_text(f: &Value) -> String {
    if f.is_null() {
        return "none".into();
    }
    let finger = match f["finger"].as_u64() {
        Some(j) => format!(", finger {j}"),
        None => String::new(),
    };
    format!(
        "{} (code {}{finger}, at {:.3} s)",
        f["code"].as_str().unwrap_or("?"),
        f["code_number"],
        num(f, "at_ns") * 1e-9
    )
}

fn grasp_text(g: &Value) -> String {
    let secs = |k: &str| match g[k].as_f64() {
        Some(t) => format!("{t:.3} s"),
        None => "-".into(),
    };
    format!(
        "contact {}, holding {}, K_i {:.1} N/m (init {:.1}), force {:.3} N, sinkage {:.3} mm, width {:.2} mm",
        secs("contact_s"),
        secs("holding_s"),
        num(g, "k_i"),
        num(g, "k_i_init"),
        num(g, "force"),
        num(g, "sinkage") * 1e3,
        num(g, "width") * 1e3,
    )
}

fn print_status(v: &Value) {
    let c = &v["counters"];
    outln!(
        "state      {} ({}, bus {}, t {:.3} s)",
        v["state"].as_str().unwrap_or("?"),
        if v["ready"] == true {
            "ready"
        } else {
            "not ready"
        },
        v["bus"].as_str().unwrap_or("?"),
        num(v, "t_ns") * 1e-9
    );
    outln!("fault      {}", fault_text(&v["fault"]));
    outln!(
        "gains      F_d {:.3} N, D_pd {:.1} N·s",
        num(&v["gains"], "f_d"),
        num(&v["gains"], "d_pd")
    );
    outln!("x [mm]     {}", pair(v, "x", 1e3, 3));
    outln!("v [mm/s]   {}", pair(v, "v", 1e3, 3));
    outln!("l [mm]     {}", pair(v, "l", 1e3, 3));
    outln!("xi         {}", pair(v, "xi", 1.0, 6));
    outln!("u [N]      {}", pair(v, "u", 1.0, 3));
    outln!(
        "control    K_i {:.1} N/m, D_i {:.2} N·s/m, f_pd {:.3} N, gate {}",
        num(v, "k_i"),
        num(v, "d_i"),
        num(v, "f_pd"),
        if v["gate"] == true { "on" } else { "off" }
    );
    match &v["grasp"] {
        Value::Null => outln!("grasp      none"),
        g => outln!("grasp      {}", grasp_text(g)),
    }
    if let Some(l) = v.get("estop_latch").filter(|l| l.is_object()) {
        outln!("latch      {}", latch_text(l, &v["causes"]));
    }
    let d = &c["decode"];
    outln!(
        "counters   ticks {}, rx {}, decoded {}, bad {}, lost {}, foreign master {}, clamped {}, resyncs {}",
        c["ticks"], c["rx_frames"], d["ok"], c["bad_frames"], c["lost_frames"],
        c["foreign_master"], c["force_clamped"], c["clock_resyncs"]
    );
    outln!(
        "commands   ok {}, rejected {}, grasps {}",
        c["commands_ok"],
        c["commands_rejected"],
        c["grasps"]
    );
    let faults: Vec<String> = c["faults"]
        .as_object()
        .into_iter()
        .flatten()
        .filter(|(_, n)| n.as_u64().unwrap_or(0) > 0)
        .map(|(k, n)| format!("{k} {n}"))
        .collect();
    outln!(
        "faults     {}",
        if faults.is_empty() {
            "none".into()
        } else {
            faults.join(", ")
        }
    );
}

/// The `estop_latch` line: where the e-stop is persisted, and whether a
/// latched one is not.
fn latch_text(l: &Value, causes: &Value) -> String {
    let file = l["file"].as_str().unwrap_or("?");
    let present = l["present"] == true;
    let estop = causes
        .as_array()
        .is_some_and(|c| c.iter().any(|c| c == "estop"));
    let failures = l["write_failures"].as_u64().unwrap_or(0);
    let mut t = match (estop, present) {
        (true, false) => format!("e-stop latched but NOT persisted: {file} absent"),
        (_, true) => format!("{file} present"),
        (false, false) => format!("{file} absent"),
    };
    if failures > 0 {
        t += &format!(
            ", {failures} failed writes (last: {})",
            l["last_error"].as_str().unwrap_or("?")
        );
    }
    t
}

/// Prints any JSON value as an indented `key: value` tree; scalar arrays inline.
fn print_tree(v: &Value, depth: usize) {
    let pad = "  ".repeat(depth);
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                match x {
                    Value::Object(_) => {
                        outln!("{pad}{k}:");
                        print_tree(x, depth + 1);
                    }
                    Value::Array(a) if a.iter().any(|e| e.is_object() || e.is_array()) => {
                        outln!("{pad}{k}:");
                        print_tree(x, depth + 1);
                    }
                    _ => outln!("{pad}{k}: {}", scalar(x)),
                }
            }
        }
        Value::Array(a) if a.iter().any(|e| e.is_object() || e.is_array()) => {
            for (i, x) in a.iter().enumerate() {
                outln!("{pad}[{i}]");
                print_tree(x, depth + 1);
            }
        }
        x => outln!("{pad}{}", scalar(x)),
    }
}

fn scalar(v: &Value) -> String {
    match v {
        Value::String(s) => s.clone(),
        Value::Array(a) => a.iter().map(scalar).collect::<Vec<_>>().join(" "),
        x => x.to_string(),
    }
}

fn grasp_wait(c: &mut ApiClient, req: Request, timeout_s: f64) -> Result<(), Failure> {
    let before = c.request(&Request::Status {})?["counters"]["grasps"]
        .as_u64()
        .unwrap_or(0);
    c.request(&req)?;
    let deadline = Instant::now() + Duration::from_secs_f64(timeout_s);
    loop {
        let v = c.request(&Request::Status {})?;
        let state = v["state"].as_str().unwrap_or("?");
        // The published snapshot may lag the command: wait until it shows this grasp.
        let started = v["counters"]["grasps"].as_u64().unwrap_or(0) > before;
        match state {
            "holding" if started => {
                outln!("holding: {}", grasp_text(&v["grasp"]));
                return Ok(());
            }
            "fault" => {
                return Err(Failure::Refused(format!(
                    "grasp ended in fault: {}",
                    fault_text(&v["fault"])
                )))
            }
            "idle" | "releasing" if started => {
                return Err(Failure::Refused(format!("grasp ended in state {state}")))
            }
            _ => {}
        }
        if Instant::now() >= deadline {
            return Err(Failure::Refused(format!(
                "timeout: still {state} after {timeout_s} s"
            )));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn watch(c: &mut ApiClient, hz: f64, count: Option<u64>) -> Result<(), Failure> {
    let period = Duration::from_secs_f64(1.0 / hz);
    let tty = io::stdout().is_terminal();
    let mut out = io::stdout().lock();
    let mut next = Instant::now();
    let mut n = 0;
    while count.is_none_or(|max| n < max) {
        let v = c.request(&Request::Status {})?;
        let line = format!(
            "t {:10.3} s  {:<11} x [mm] {}  u [N] {}  K_i {:8.1}  fault {}",
            num(&v, "t_ns") * 1e-9,
            v["state"].as_str().unwrap_or("?"),
            pair(&v, "x", 1e3, 3),
            pair(&v, "u", 1.0, 3),
            num(&v, "k_i"),
            v["fault"]["code"].as_str().unwrap_or("none"),
        );
        let w = if tty {
            write!(out, "\r\x1b[2K{line}")
        } else {
            writeln!(out, "{line}")
        };
        if let Err(e) = w.and_then(|_| out.flush()) {
            common::stdout_failed(&e);
        }
        n += 1;
        next += period;
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
    }
    if tty {
        let _ = writeln!(out);
    }
    Ok(())
}
