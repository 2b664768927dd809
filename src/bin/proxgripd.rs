//! `proxgripd`: the gripper daemon. A thin front end over
//! [`proxgrip::daemon::host`]; see `docs/operations.md`.

#[macro_use]
#[path = "common/mod.rs"]
mod common;

use clap::Parser;
use proxgrip::can::codec::DaemonState;
use proxgrip::can::{ringbus, SocketCanTransport};
use proxgrip::config::Config;
use proxgrip::daemon::api::{ApiServer, Backend};
use proxgrip::daemon::host::{Daemon, LiveSnapshot, StartOptions, SubmitError};
use proxgrip::daemon::Command;
use proxgrip::sim::{output, realtime, run_grasp};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Parser)]
#[command(version, about = "Real-time driver daemon for the proxgrip gripper")]
struct Cli {
    /// Configuration file (TOML). Without it the built-in defaults are used.
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// CAN interface (overrides `can.interface`).
    #[arg(long)]
    iface: Option<String>,
    /// Run against the built-in simulated gripper (in-process, in real time).
    #[arg(long)]
    sim: bool,
    /// With --sim: perform one grasp, print the outcome, write telemetry and a plot, exit.
    #[arg(long, requires = "sim")]
    grasp: bool,
    /// With --grasp: how long to run the grasp [s].
    #[arg(long, default_value_t = 10.0, allow_negative_numbers = true, value_parser = common::positive)]
    hold: f64,
    /// With --grasp: output directory for telemetry.csv, grasp.mcap and grasp.png/svg.
    #[arg(long, default_value = "out/sim-grasp")]
    out: PathBuf,
    /// Telemetry CSV of every tick (overrides `telemetry.csv`).
    #[arg(long)]
    telemetry: Option<PathBuf>,
    /// MCAP recording (overrides `telemetry.mcap`; with --grasp: instead of OUT/grasp.mcap).
    #[arg(long, value_name = "PATH")]
    mcap: Option<PathBuf>,
    /// Serve the Foxglove WebSocket live view on ADDR (e.g. 127.0.0.1:8765;
    /// enables `[telemetry.live]` and overrides its `listen`).
    #[arg(long, value_name = "ADDR")]
    live: Option<String>,
    /// Validate a configuration file and exit (0 valid, 2 invalid).
    #[arg(long, value_name = "FILE")]
    check_config: Option<PathBuf>,
    /// Control socket path (overrides `api.socket`), e.g. from a unit's `%t/proxgrip/%i/`.
    #[arg(long, value_name = "PATH")]
    api_socket: Option<PathBuf>,
    /// Do not open the control socket.
    #[arg(long)]
    no_api: bool,
    /// Log filter (tracing EnvFilter syntax), e.g. `info` or `proxgrip=debug`.
    #[arg(long, default_value = "info")]
    log: String,
}

fn load(cli: &Cli) -> Result<Config, String> {
    let mut cfg = match &cli.config {
        Some(p) => Config::from_file(p).map_err(|e| e.to_string())?,
        None => {
            let mut c = Config::default();
            if cli.sim {
                // The built-in simulation runs on developer machines and VMs:
                // without RT privileges (warns once) and with timeouts that
                // tolerate a non-PREEMPT_RT host's scheduling hiccups.
                c.rt.require_realtime = false;
                c.can.sensor_timeout_ms = 50.0;
                c.can.feedback_timeout_ms = 50.0;
                c.can.command_watchdog_ms = 100.0;
            }
            c
        }
    };
    if let Some(i) = &cli.iface {
        cfg.can.interface = i.clone();
    }
    if let Some(p) = &cli.api_socket {
        cfg.api.socket = p.clone();
    }
    if let Some(a) = &cli.live {
        cfg.telemetry.live.enabled = true;
        cfg.telemetry.live.listen = a.clone();
    }
    cfg.validate().map_err(|e| e.to_string())?;
    Ok(cfg)
}

fn wait_state(
    d: &Daemon,
    timeout: Duration,
    want: impl Fn(&LiveSnapshot) -> bool,
) -> Option<LiveSnapshot> {
    let t0 = Instant::now();
    while t0.elapsed() < timeout {
        if let Some(s) = d.control().snapshot().filter(|s| want(s)) {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    None
}

fn pct(a: f64, b: f64) -> f64 {
    100.0 * (a - b) / b
}

fn mcap_path(cli: &Cli) -> PathBuf {
    cli.mcap
        .clone()
        .unwrap_or_else(|| cli.out.join("grasp.mcap"))
}

/// `--sim --grasp`: one grasp against the in-process simulated gripper.
fn sim_grasp(cli: &Cli, cfg: &Config) -> Result<bool, Box<dyn std::error::Error>> {
    std::fs::create_dir_all(&cli.out)?;
    let (daemon_end, gripper_end) = ringbus::link(256);
    let gripper = realtime::spawn(cfg, gripper_end, (cfg.rt.priority - 5).max(1))?;
    // Half a period later, so samples arrive mid-period for the daemon.
    std::thread::sleep(Duration::from_secs_f64(cfg.control.period / 2.0));
    let opts = StartOptions {
        telemetry_csv: Some(cli.out.join("telemetry.csv")),
        capture: true,
        notify: false,
        latch_file: None,
        estop_signal: None,
        mcap: Some(mcap_path(cli)),
    };
    let daemon = Daemon::start(cfg, daemon_end, opts)?;
    if !daemon.wait_ready(Duration::from_secs(2)) {
        return Err("simulated gripper did not come up within 2 s".into());
    }
    let ctl = daemon.control();
    let grasp = Command::Grasp {
        f_d: None,
        d_pd: None,
    };
    ctl.submit(grasp, Duration::from_millis(200))
        .map_err(|e: SubmitError| format!("grasp refused: {e}"))?;
    let t0 = Instant::now();
    let holding = wait_state(&daemon, Duration::from_secs_f64(cli.hold), |s| {
        matches!(s.core.state, DaemonState::Holding | DaemonState::Fault)
    });
    std::thread::sleep(Duration::from_secs_f64(cli.hold).saturating_sub(t0.elapsed()));
    let down = daemon.shutdown()?;
    gripper.handle.request_stop();
    let truth = {
        let g = gripper.gripper.lock().unwrap_or_else(|p| p.into_inner());
        (g.plant().contact_force(), g.plant().sinkage())
    };
    let _ = gripper.handle.join();

    let last = down.last.ok_or("no snapshot from the loop")?;
    let core = last.core;
    let g = core.grasp.ok_or("no grasp report")?;
    let secs = |t: Option<u64>| t.map(|t| (t - g.start_ns) as f64 * 1e-9);
    let mut off_cfg = cfg.clone();
    off_cfg.sim.duration = cli.hold;
    let off = run_grasp(&off_cfg, None)?;
    let lat = down.loop_stats.latency.summary();
    let comp = down.loop_stats.compute.summary();

    outln!(
        "proxgripd --sim --grasp: K = {} N/m, F_d = {} N, D_pd = {} N·s",
        cfg.object.stiffness,
        g.f_d,
        g.d_pd
    );
    outln!(
        "  state {:?}{}",
        core.state,
        core.fault
            .map_or(String::new(), |f| format!(", fault {}", f.code.name()))
    );
    outln!(
        "  W measured {:.2} mm, K_i,init {:.2} N/m",
        g.width * 1e3,
        g.k_i_init
    );
    outln!(
        "  contact (f_pd active) at {} s, holding at {} s",
        secs(g.contact_ns).map_or("-".into(), |t| format!("{t:.3}")),
        secs(g.holding_ns).map_or("-".into(), |t| format!("{t:.3}"))
    );
    outln!("                 in-loop    offline   diff");
    outln!(
        "  K_i [N/m]   {:10.3} {:10.3} {:+6.2} %",
        g.k_i,
        off.k_i_final,
        pct(g.k_i, off.k_i_final)
    );
    outln!(
        "  force [N]   {:10.4} {:10.4} {:+6.2} %",
        truth.0,
        off.force_n,
        pct(truth.0, off.force_n)
    );
    outln!(
        "  sinkage [mm]{:10.3} {:10.3} {:+6.2} %",
        truth.1 * 1e3,
        off.sinkage_m * 1e3,
        pct(truth.1, off.sinkage_m)
    );
    outln!(
        "  (force and sinkage from the simulated plant; the daemon estimates force {:.4} N)",
        g.force
    );
    outln!(
        "  loop: {} ticks, {} overruns; wake-up latency p50 {:.1} µs p99 {:.1} µs max {:.1} µs; tick compute p50 {:.2} µs p99 {:.2} µs",
        down.loop_stats.ticks,
        down.loop_stats.overruns,
        lat.p50 as f64 / 1e3,
        lat.p99 as f64 / 1e3,
        lat.max as f64 / 1e3,
        comp.p50 as f64 / 1e3,
        comp.p99 as f64 / 1e3
    );
    let c = core.counters;
    outln!(
        "  frames: {} received, {} bad, {} lost; telemetry {} written, {} dropped",
        c.rx_frames,
        c.bad_frames,
        c.lost_frames,
        down.housekeeping.written,
        ctl.telemetry_dropped()
    );
    plot(cli, &down.housekeeping.captured, g.start_ns)?;
    if let Some(m) = down.housekeeping.telemetry.and_then(|t| t.mcap) {
        outln!(
            "  MCAP: {} messages, {} dropped, {} write errors",
            m.messages,
            m.dropped,
            m.write_errors
        );
    }
    outln!(
        "  wrote {}/telemetry.csv, grasp.png, grasp.svg, {}",
        cli.out.display(),
        mcap_path(cli).display()
    );
    Ok(holding.is_some_and(|s| s.core.state == DaemonState::Holding) && core.fault.is_none())
}

fn plot(
    cli: &Cli,
    recs: &[proxgrip::daemon::Record],
    start_ns: u64,
) -> Result<(), output::OutputError> {
    use output::{Panel, Series};
    use plotters::prelude::*;
    type Rec = proxgrip::daemon::Record;
    let t = |r: &Rec| (r.t_ns as f64 - start_ns as f64) * 1e-9;
    let pts = |f: &dyn Fn(&Rec) -> f64| {
        recs.iter()
            .filter(|r| r.t_ns >= start_ns)
            .step_by(5)
            .map(|r| (t(r), f(r)))
            .collect::<Vec<_>>()
    };
    let line = |label: &str, f: &dyn Fn(&Rec) -> f64, color: RGBColor, dashed: bool| Series {
        label: label.into(),
        points: pts(f),
        color: color.to_rgba(),
        dashed,
    };
    let (one, two) = (RGBColor(200, 40, 40), RGBColor(40, 80, 200));
    let panels = [
        Panel {
            y_label: "force command [N]".into(),
            series: vec![
                line("u1 (command, finger 1)", &|r| r.u[0], one, false),
                line("u2 (command, finger 2)", &|r| r.u[1], two, false),
            ],
            log_y: false,
        },
        Panel {
            y_label: "K_i [N/m]".into(),
            series: vec![line(
                "K_i (eq. 10)",
                &|r| r.c.k_i,
                RGBColor(0, 130, 60),
                false,
            )],
            log_y: false,
        },
        Panel {
            y_label: "position [mm]".into(),
            series: vec![
                line("x1", &|r| r.x[0] * 1e3, one, false),
                line("x2", &|r| r.x[1] * 1e3, two, false),
                line(
                    "x1 - l1 (sensed surface)",
                    &|r| (r.x[0] - r.l[0]) * 1e3,
                    one,
                    true,
                ),
                line(
                    "x2 + l2 (sensed surface)",
                    &|r| (r.x[1] + r.l[1]) * 1e3,
                    two,
                    true,
                ),
            ],
            log_y: false,
        },
        Panel {
            y_label: "O-RLI ξ (log)".into(),
            series: vec![
                line("ξ1", &|r| r.xi[0], one, false),
                line("ξ2", &|r| r.xi[1], two, false),
            ],
            log_y: true,
        },
    ];
    output::plot_panels(
        &cli.out.join("grasp"),
        "proxgripd --sim: one grasp (real time, in-memory CAN)",
        "time since grasp command [s]",
        &panels,
    )
}

/// Where a latched e-stop is persisted: `safety.latch_file`; else the unit's
/// state directory (`StateDirectory=`, survives restarts and reboots); else
/// beside the API socket; without the API and neither, nowhere.
fn latch_file(cli: &Cli, cfg: &Config) -> Option<PathBuf> {
    if let Some(p) = &cfg.safety.latch_file {
        return Some(p.clone());
    }
    let state = std::env::var_os("STATE_DIRECTORY")
        .and_then(|v| {
            v.to_str()
                .and_then(|s| s.split(':').next())
                .map(PathBuf::from)
        })
        .filter(|p| !p.as_os_str().is_empty());
    if let Some(dir) = state {
        return Some(dir.join("estop.latch"));
    }
    (!cli.no_api).then(|| cfg.latch_path())
}

fn serve(cli: &Cli, cfg: &Config) -> Result<(), Box<dyn std::error::Error>> {
    // Handlers first, before anything can move a finger: a signal during
    // start-up must not take the default action (exit without a safe stop).
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [
        signal_hook::consts::SIGTERM,
        signal_hook::consts::SIGINT,
        signal_hook::consts::SIGHUP,
    ] {
        signal_hook::flag::register(sig, stop.clone())?;
    }
    // SIGUSR1 is a local e-stop trigger (`systemctl kill -s USR1 proxgripd@can0`):
    // the handler only sets the flag the loop reads every tick.
    let estop_signal = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGUSR1, estop_signal.clone())?;
    // SIGUSR2 means nothing here: never the default action (exit).
    signal_hook::flag::register(
        signal_hook::consts::SIGUSR2,
        Arc::new(AtomicBool::new(false)),
    )?;
    let opts = StartOptions {
        telemetry_csv: cli.telemetry.clone(),
        capture: false,
        notify: true,
        latch_file: latch_file(cli, cfg),
        estop_signal: Some(estop_signal),
        mcap: cli.mcap.clone(),
    };
    let mut sim = None;
    let daemon = if cli.sim {
        let (d, g) = ringbus::link(256);
        sim = Some(realtime::spawn(cfg, g, (cfg.rt.priority - 5).max(1))?);
        std::thread::sleep(Duration::from_secs_f64(cfg.control.period / 2.0));
        Daemon::start(cfg, d, opts)?
    } else {
        let codec = proxgrip::can::Codec::from_config(&cfg.can);
        let mut ids: Vec<u16> = proxgrip::can::MessageKind::ALL
            .iter()
            .map(|k| codec.id(*k))
            .collect();
        ids.extend(cfg.drive.master_rx_ids());
        let t = SocketCanTransport::open(&cfg.can.interface, &ids)?;
        tracing::info!(iface = %cfg.can.interface, base_id = cfg.can.base_id, "CAN open");
        Daemon::start(cfg, t, opts)?
    };
    let server = if cli.no_api {
        None
    } else {
        let backend: Arc<dyn Backend> = daemon.control();
        let mut s = ApiServer::bind(&cfg.api, backend)?;
        s.serve()?;
        tracing::info!(socket = %s.path().display(), "control API listening");
        Some(s)
    };
    while !stop.load(Ordering::Relaxed) && daemon.is_running() {
        std::thread::sleep(Duration::from_millis(50));
    }
    let running = daemon.is_running();
    // The drives first (safe stop), then the API (it joins client threads).
    let down = daemon.shutdown()?;
    if let Some(s) = server {
        s.shutdown();
    }
    if let Some(s) = sim {
        s.handle.request_stop();
        let _ = s.handle.join();
    }
    let lat = down.loop_stats.latency.summary();
    tracing::info!(
        ticks = down.loop_stats.ticks,
        overruns = down.loop_stats.overruns,
        p99_latency_ns = lat.p99,
        "stopped"
    );
    if !running {
        return Err("the real-time loop stopped unexpectedly".into());
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    common::init_logging(&cli.log);
    if let Some(p) = &cli.check_config {
        return match Config::from_file(p) {
            Ok(_) => {
                outln!("OK: {}", p.display());
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("proxgripd: {e}");
                ExitCode::from(2)
            }
        };
    }
    let cfg = match load(&cli) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("proxgripd: {e}");
            return ExitCode::from(2);
        }
    };
    let r = if cli.grasp {
        sim_grasp(&cli, &cfg).map(|ok| {
            if ok {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            }
        })
    } else {
        serve(&cli, &cfg).map(|_| ExitCode::SUCCESS)
    };
    r.unwrap_or_else(|e| {
        eprintln!("proxgripd: {e}");
        ExitCode::FAILURE
    })
}
