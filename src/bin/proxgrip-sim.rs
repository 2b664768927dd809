//! `proxgrip-sim`: the simulated gripper.
//!
//! - `offline`: the paper's cases or one custom grasp in deterministic virtual time.
//! - `run`: the gripper hardware on a SocketCAN bus (vcan0) in real time, with
//!   fault injection; see `docs/hil.md`.

#[macro_use]
#[path = "common/mod.rs"]
mod common;

use clap::{Args, Parser, Subcommand};
use proxgrip::config::Config;
use proxgrip::sim::node::SimFaults;
use proxgrip::sim::{cases, output, run_grasp, vcan};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Parser)]
#[command(version, about = "Simulated proxgrip gripper")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the paper's validation cases or one custom grasp offline (virtual time).
    Offline(Offline),
    /// Be the gripper on a CAN bus: two drives and two sensor boards in real time.
    ///
    /// Exit status: 0 stopped by SIGTERM/SIGINT or --exit-after (the final
    /// report is printed as one JSON line on stdout); 1 the real-time loop or
    /// the control socket failed; 2 bad arguments, configuration or faults;
    /// 3 the CAN interface cannot be opened.
    Run(Box<Run>),
    /// Send one request to a running `proxgrip-sim run --control-socket` and
    /// print the reply, e.g. `'{"faults":{"sensor_silent":[false,true]},"for_ms":500}'`.
    ///
    /// Exit status: 0 ok, 1 the simulator refused the request, 3 cannot connect.
    Ctl {
        /// The control socket.
        #[arg(long)]
        socket: PathBuf,
        /// The request (one JSON object); default `{"cmd":"report"}`.
        request: Option<String>,
    },
}

fn ctl(socket: &std::path::Path, request: Option<&str>) -> ExitCode {
    use std::io::{BufRead, BufReader, Write};
    let req = request.unwrap_or(r#"{"cmd":"report"}"#);
    let s = match std::os::unix::net::UnixStream::connect(socket) {
        Ok(s) => s,
        Err(e) => {
            eprintln!(
                "proxgrip-sim ctl: cannot connect to {}: {e}",
                socket.display()
            );
            return ExitCode::from(3);
        }
    };
    let _ = s.set_read_timeout(Some(Duration::from_secs(10)));
    let mut line = String::new();
    let r = (&s)
        .write_all(format!("{}\n", req.trim()).as_bytes())
        .and_then(|_| BufReader::new(&s).read_line(&mut line));
    if let Err(e) = r {
        eprintln!("proxgrip-sim ctl: {e}");
        return ExitCode::from(3);
    }
    out!("{line}");
    let ok = serde_json::from_str::<serde_json::Value>(&line)
        .is_ok_and(|v| v["ok"] == serde_json::Value::Bool(true));
    ExitCode::from(if ok { 0 } else { 1 })
}

/// Finger index 0 or 1.
fn finger(s: &str) -> Result<usize, String> {
    match s {
        "0" => Ok(0),
        "1" => Ok(1),
        _ => Err(format!("finger must be 0 or 1, not {s:?}")),
    }
}

fn hex_or_dec(s: &str) -> Result<u16, String> {
    let r = match s.strip_prefix("0x").or_else(|| s.strip_prefix("0X")) {
        Some(h) => u16::from_str_radix(h, 16),
        None => s.parse(),
    };
    r.map_err(|e| format!("{s:?}: {e}"))
}

#[derive(Args)]
struct Run {
    /// SocketCAN interface (overrides `can.interface`).
    #[arg(long)]
    iface: Option<String>,
    /// Configuration file: plant, object, `[can]` (IDs, `command_watchdog_ms`),
    /// `[sim.faults]`. The same file the daemon uses.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Drive feedback every N-th period (1 = 1 kHz at the default 1 ms period).
    #[arg(allow_negative_numbers = true, long, default_value_t = 1)]
    feedback_divider: u32,
    /// SCHED_FIFO priority of the simulator's loop (default: `rt.priority` − 5).
    #[arg(allow_negative_numbers = true, long)]
    priority: Option<i32>,
    /// Unix socket for run-time fault injection and reports (JSON lines).
    /// Put it on a tmpfs (/run, /tmp), not on a 9p share.
    #[arg(long)]
    control_socket: Option<PathBuf>,
    /// Stop after this many seconds (default: run until SIGTERM/SIGINT).
    #[arg(allow_negative_numbers = true, long)]
    exit_after: Option<f64>,
    /// Also write the final report (JSON) to this file.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Log filter (tracing EnvFilter syntax).
    #[arg(long, default_value = "info")]
    log: String,
    #[command(flatten)]
    faults: FaultFlags,
}

/// Fault flags; each one overrides the same field of `[sim.faults]`.
#[derive(Args)]
struct FaultFlags {
    /// Probability per sensor frame that a loss burst starts.
    #[arg(allow_negative_numbers = true, long)]
    drop_rate: Option<f64>,
    /// Further sensor frames lost after the first of a burst.
    #[arg(allow_negative_numbers = true, long)]
    drop_burst: Option<u32>,
    /// Delay of sensor frames [ms].
    #[arg(allow_negative_numbers = true, long)]
    delay_ms: Option<f64>,
    /// Extra uniform random delay of sensor frames, up to [ms].
    #[arg(allow_negative_numbers = true, long)]
    jitter_ms: Option<f64>,
    /// Sensor J repeats its last value (fresh counter and time).
    #[arg(allow_negative_numbers = true, long, value_parser = finger)]
    stuck: Vec<usize>,
    /// Sensor board J sends nothing.
    #[arg(allow_negative_numbers = true, long, value_parser = finger)]
    silent_sensor: Vec<usize>,
    /// Drive J sends no feedback.
    #[arg(allow_negative_numbers = true, long, value_parser = finger)]
    silent_drive: Vec<usize>,
    /// Sensor J sets its SensorFault flag.
    #[arg(allow_negative_numbers = true, long, value_parser = finger)]
    sensor_fault: Vec<usize>,
    /// Drive J reports DriveFault.
    #[arg(allow_negative_numbers = true, long, value_parser = finger)]
    drive_fault: Vec<usize>,
    /// Drive J ignores commands (zero torque) but keeps reporting.
    #[arg(allow_negative_numbers = true, long, value_parser = finger)]
    motor_unresponsive: Vec<usize>,
    /// Probability per sent frame that its CRC is corrupted.
    #[arg(allow_negative_numbers = true, long)]
    corrupt_rate: Option<f64>,
    /// Garbage frames (our IDs, wrong DLC / random payload) per second (≤ 1000).
    #[arg(allow_negative_numbers = true, long)]
    garbage_per_s: Option<f64>,
    /// High-priority flood frames per second (≤ 20000; stops after 30 s).
    #[arg(allow_negative_numbers = true, long)]
    flood_per_s: Option<f64>,
    /// ID of the flood frames (default 0x001).
    #[arg(allow_negative_numbers = true, long, value_parser = hex_or_dec)]
    flood_id: Option<u16>,
}

impl FaultFlags {
    fn apply(&self, f: &mut SimFaults) {
        let set = |v: &mut [bool; 2], js: &[usize]| js.iter().for_each(|&j| v[j] = true);
        if let Some(v) = self.drop_rate {
            f.sensor_drop_rate = v;
        }
        if let Some(v) = self.drop_burst {
            f.sensor_drop_burst = v;
        }
        if let Some(v) = self.delay_ms {
            f.sensor_delay_ms = v;
        }
        if let Some(v) = self.jitter_ms {
            f.sensor_jitter_ms = v;
        }
        set(&mut f.sensor_stuck, &self.stuck);
        set(&mut f.sensor_silent, &self.silent_sensor);
        set(&mut f.feedback_silent, &self.silent_drive);
        set(&mut f.sensor_fault_flag, &self.sensor_fault);
        set(&mut f.drive_fault, &self.drive_fault);
        set(&mut f.motor_unresponsive, &self.motor_unresponsive);
        if let Some(v) = self.corrupt_rate {
            f.corrupt_rate = v;
        }
        if let Some(v) = self.garbage_per_s {
            f.garbage_per_s = v;
        }
        if let Some(v) = self.flood_per_s {
            f.flood_per_s = v;
        }
        if let Some(v) = self.flood_id {
            f.flood_id = v;
        }
    }
}

fn run(a: Run) -> ExitCode {
    common::init_logging(&a.log);
    let usage = |e: &dyn std::fmt::Display| {
        eprintln!("proxgrip-sim run: {e}");
        ExitCode::from(vcan::EXIT_USAGE)
    };
    let mut cfg = match &a.config {
        Some(p) => match Config::from_file(p) {
            Ok(c) => c,
            Err(e) => return usage(&e),
        },
        None => Config::default(),
    };
    if let Some(i) = &a.iface {
        cfg.can.interface = i.clone();
    }
    if let Err(e) = cfg.validate() {
        return usage(&e);
    }
    if let Some(p) = a.priority.filter(|p| !(1..=99).contains(p)) {
        return usage(&format!(
            "--priority {p}: must be a SCHED_FIFO priority in 1..=99"
        ));
    }
    let mut faults = cfg.sim.faults;
    a.faults.apply(&mut faults);
    let exit_after = match a.exit_after {
        None => None,
        Some(s) if s.is_finite() && s > 0.0 => Some(Duration::from_secs_f64(s)),
        Some(s) => return usage(&format!("--exit-after {s}: must be > 0")),
    };
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        if let Err(e) = signal_hook::flag::register(sig, stop.clone()) {
            eprintln!("proxgrip-sim run: cannot install signal handler: {e}");
            return ExitCode::from(vcan::EXIT_RUNTIME);
        }
    }
    let opts = vcan::RunOptions {
        iface: cfg.can.interface.clone(),
        priority: a.priority.unwrap_or((cfg.rt.priority - 5).max(1)),
        feedback_divider: a.feedback_divider,
        faults,
        control_socket: a.control_socket,
        exit_after,
    };
    match vcan::run(&cfg, &opts, &stop) {
        Ok(report) => {
            let line = serde_json::json!({ "report": report }).to_string();
            outln!("{line}");
            if let Some(p) = &a.report {
                if let Err(e) = std::fs::write(p, format!("{line}\n")) {
                    eprintln!("proxgrip-sim run: cannot write {}: {e}", p.display());
                    return ExitCode::from(vcan::EXIT_RUNTIME);
                }
            }
            ExitCode::from(vcan::EXIT_OK)
        }
        Err(e) => {
            eprintln!("proxgrip-sim run: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}

#[derive(Args)]
struct Offline {
    /// Paper case: 1 (K = 100, D_pd swept) or 2 (K swept, D_pd ∈ {0, 300, 600, 900}).
    #[arg(allow_negative_numbers = true, long, value_parser = clap::value_parser!(u8).range(1..=2))]
    case: Option<u8>,
    /// Configuration file (defaults are the paper's Tables I and II).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Object stiffness K [N/m].
    #[arg(allow_negative_numbers = true, long)]
    stiffness: Option<f64>,
    /// Deformation suppression gain D_pd [N·s].
    #[arg(allow_negative_numbers = true, long = "d-pd")]
    d_pd: Option<f64>,
    /// Object width W [m].
    #[arg(allow_negative_numbers = true, long)]
    width: Option<f64>,
    /// Object centre x_m [m].
    #[arg(allow_negative_numbers = true, long)]
    center: Option<f64>,
    /// Desired grasp force F_d [N].
    #[arg(allow_negative_numbers = true, long)]
    force: Option<f64>,
    /// Duration [s].
    #[arg(allow_negative_numbers = true, long)]
    duration: Option<f64>,
    /// Keep every N-th step in Case 1's time series.
    #[arg(allow_negative_numbers = true, long, default_value_t = 10)]
    every: usize,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
}

fn offline(a: Offline) -> Result<(), Box<dyn std::error::Error>> {
    let mut cfg = match &a.config {
        Some(p) => Config::from_file(p)?,
        None => Config::default(),
    };
    if let Some(v) = a.stiffness {
        cfg.object.stiffness = v;
    }
    if let Some(v) = a.d_pd {
        cfg.control.deformation.d_pd = v;
    }
    if let Some(v) = a.width {
        cfg.object.width = v;
    }
    if let Some(v) = a.center {
        cfg.object.center = v;
    }
    if let Some(v) = a.force {
        cfg.control.deformation.f_d = v;
    }
    if let Some(v) = a.duration {
        cfg.sim.duration = v;
    }
    cfg.validate()?;
    std::fs::create_dir_all(&a.out)
        .map_err(|e| format!("cannot create {}: {e}", a.out.display()))?;
    let t0 = Instant::now();
    match a.case {
        Some(1) => {
            let runs = cases::case1(&cfg, a.quiet)?;
            output::write_case1(&a.out, &runs, a.every)?;
            outln!("d_pd  k_i_final  force_n  sinkage_mm  trigger_s");
            for r in &runs {
                let s = &r.summary;
                outln!(
                    "{:4}  {:9.3}  {:7.4}  {:10.3}  {}",
                    s.d_pd,
                    s.k_i_final,
                    s.force_n,
                    s.sinkage_m * 1e3,
                    s.trigger_s.map_or("-".into(), |t| format!("{t:.3}"))
                );
            }
        }
        Some(_) => {
            let runs = cases::case2(&cfg, a.quiet)?;
            output::write_case2(&a.out, &runs)?;
            outln!("{} runs", runs.len());
        }
        None => {
            let mut rows = Vec::new();
            let s = run_grasp(&cfg, Some(&mut rows))?;
            output::write_summary(&a.out.join("summary.csv"), &s)?;
            output::write_timeseries(&a.out.join("timeseries.csv"), &rows, 1)?;
            outln!(
                "K = {} N/m, D_pd = {} N·s: K_i {:.3} -> {:.3} N/m, force {:.4} N, sinkage {:.3} mm, f_pd active at {}",
                s.stiffness,
                s.d_pd,
                s.k_i_init,
                s.k_i_final,
                s.force_n,
                s.sinkage_m * 1e3,
                s.trigger_s.map_or("never".into(), |t| format!("{t:.3} s"))
            );
        }
    }
    eprintln!("wrote {} in {:.2?}", a.out.display(), t0.elapsed());
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let r = match cli.cmd {
        Cmd::Offline(a) => offline(a),
        Cmd::Run(a) => return run(*a),
        Cmd::Ctl { socket, request } => return ctl(&socket, request.as_deref()),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("proxgrip-sim: {e}");
            ExitCode::FAILURE
        }
    }
}
