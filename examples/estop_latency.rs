//! E-stop latency: the API's e-stop request (what `proxgripctl estop` sends)
//! → the first zero-torque command frame the daemon hands to the bus, over
//! many e-stop / clear cycles, with and without hostile API clients and a
//! busy command queue. Run by `scripts/bench-estop`; prints p50/p99/max in µs
//! and in loop periods, and a machine-readable `RESULT key=value …` line.
//!
//! `cargo run --release --example estop_latency -- --cycles 200 --hostile 16`
//! `... -- --iface vcan0` runs daemon and simulated gripper on SocketCAN.
//!
//! The hostile clients are `tests/support/hostile.rs` (the API tests' mix).
//! The stamp is taken where the daemon's RT thread hands the frame to the
//! transport (a wrapper around it), on CLOCK_MONOTONIC like the request's.

use clap::Parser;
use proxgrip::can::{
    ringbus, CanTransport, Codec, Frame, Message, MessageKind, Rx, SocketCanTransport,
    TransportError, TransportStats,
};
use proxgrip::config::Config;
use proxgrip::daemon::api::{ApiServer, Backend};
use proxgrip::daemon::runtime::{Daemon, StartOptions};
use proxgrip::daemon::{Command, FaultCode};
use proxgrip::rt::clock::now_ns;
use proxgrip::sim::realtime;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Parser)]
struct Args {
    /// E-stop / clear cycles.
    #[arg(long, default_value_t = 200)]
    cycles: usize,
    /// Hostile API clients connected during the run (slow senders,
    /// half-open connections, a request flooder).
    #[arg(long, default_value_t = 16)]
    hostile: usize,
    /// Threads keeping the command queue busy with valid requests.
    #[arg(long, default_value_t = 4)]
    busy: usize,
    /// Run on this SocketCAN interface (e.g. vcan0) instead of in memory.
    #[arg(long)]
    iface: Option<String>,
    /// Loop SCHED_FIFO priority (the simulated gripper runs 5 below).
    #[arg(long, default_value_t = 80)]
    priority: i32,
}

/// Wraps the daemon's transport: stamps the first zero-torque motor command
/// sent after `armed_at` was set.
struct Tap<T> {
    inner: T,
    codec: Codec,
    armed_at: Arc<AtomicU64>,
    seen_at: Arc<AtomicU64>,
}

impl<T: CanTransport> CanTransport for Tap<T> {
    fn recv(&mut self) -> Result<Rx, TransportError> {
        self.inner.recv()
    }

    fn try_send(&mut self, frame: &Frame) -> Result<(), TransportError> {
        let r = self.inner.try_send(frame);
        if self.armed_at.load(Ordering::Acquire) != 0 && self.seen_at.load(Ordering::Acquire) == 0 {
            if let Ok(d) = self.codec.decode(frame) {
                // The e-stop's frame: Disabled, not an enable-low tick of the
                // watchdog handshake.
                if let Message::MotorCommand(_, c) = d.message {
                    if c.is_disabled_zero() {
                        self.seen_at.store(now_ns(), Ordering::Release);
                    }
                }
            }
        }
        r
    }

    fn bus_state(&self) -> proxgrip::can::BusState {
        self.inner.bus_state()
    }

    fn stats(&self) -> TransportStats {
        self.inner.stats()
    }
}

fn quantile(v: &[f64], p: f64) -> f64 {
    let i = ((v.len() as f64 - 1.0) * p).round() as usize;
    v[i.min(v.len() - 1)]
}

fn config(sock: &std::path::Path, priority: i32) -> Config {
    let mut c = Config::default();
    c.rt.require_realtime = false;
    c.rt.priority = priority;
    // Stream timeouts for a shared or virtual machine; they do not enter the figure.
    c.can.sensor_timeout_ms = 50.0;
    c.can.feedback_timeout_ms = 50.0;
    c.can.command_watchdog_ms = 100.0;
    c.api.socket = sock.to_path_buf();
    c.api.max_clients = 16;
    c
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args = Args::parse();
    let dir = tempfile_dir()?;
    let sock = dir.join("proxgripd.sock");
    let cfg = config(&sock, args.priority);
    let codec = Codec::from_config(&cfg.can);
    let (armed_at, seen_at) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    fn tap<T>(inner: T, codec: &Codec, armed: &Arc<AtomicU64>, seen: &Arc<AtomicU64>) -> Tap<T> {
        Tap {
            inner,
            codec: *codec,
            armed_at: armed.clone(),
            seen_at: seen.clone(),
        }
    }
    let prio = (cfg.rt.priority - 5).max(1);
    let (daemon, gripper) = match &args.iface {
        None => {
            let (d, g) = ringbus::link(256);
            let gripper = realtime::spawn(&cfg, g, prio)?;
            std::thread::sleep(Duration::from_secs_f64(cfg.control.period / 2.0));
            (
                Daemon::start(
                    &cfg,
                    tap(d, &codec, &armed_at, &seen_at),
                    StartOptions::default(),
                )?,
                gripper,
            )
        }
        Some(iface) => {
            let ids: Vec<u16> = MessageKind::ALL.iter().map(|k| codec.id(*k)).collect();
            let d = SocketCanTransport::open(iface, &ids)?;
            let g = SocketCanTransport::open(iface, &proxgrip::sim::vcan::command_ids(&codec))?;
            let gripper = realtime::spawn(&cfg, g, prio)?;
            (
                Daemon::start(
                    &cfg,
                    tap(d, &codec, &armed_at, &seen_at),
                    StartOptions::default(),
                )?,
                gripper,
            )
        }
    };
    if !daemon.wait_ready(Duration::from_secs(10)) {
        return Err("the simulated gripper did not come up".into());
    }
    let ctl = daemon.control();
    let backend: Arc<dyn Backend> = ctl.clone();
    let mut server = ApiServer::bind(&cfg.api, backend)?;
    server.serve()?;

    let estop_sock = server.estop_path().to_path_buf();
    let stop = Arc::new(AtomicBool::new(false));
    // The mix (6 slow senders, 6 half-open, 4 flooders on the main
    // socket, 4 squatters on the e-stop socket), scaled to --hostile.
    let mix = if args.hostile == 0 {
        None
    } else {
        let n = args.hostile;
        Some(hostile::Mix {
            slow: n * 6 / 16,
            half_open: n * 6 / 16,
            flooders: n - 2 * (n * 6 / 16),
            estop_squatters: n / 4,
            slow_interval: Duration::from_secs(1),
        })
    };
    let hostile = mix.map(|m| hostile::Hostile::start(&sock, &estop_sock, m));
    let busy: Vec<_> = (0..args.busy)
        .map(|_| {
            let (ctl, stop) = (ctl.clone(), stop.clone());
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    let _ = ctl.submit(
                        Command::SetGains {
                            f_d: None,
                            d_pd: Some(900.0),
                        },
                        Duration::from_millis(100),
                    );
                }
            })
        })
        .collect();
    std::thread::sleep(Duration::from_millis(300));

    let period_us = cfg.control.period * 1e6;
    let mut lat_us = Vec::with_capacity(args.cycles);
    let mut failures = 0usize;
    let mut other_faults = 0usize;
    for _ in 0..args.cycles {
        // Idle, enabled, no fault.
        let t_wait = Instant::now();
        let mut other = false;
        while !ctl
            .snapshot()
            .is_some_and(|s| s.core.causes.is_empty() && s.core.record.fault == 0 && s.core.ready)
        {
            // A fault other than ours (a starved simulator's sensor timeout
            // on a loaded host): counted, cleared, and the cycle goes on.
            let latched = ctl.snapshot().is_some_and(|s| {
                !s.core.causes.is_empty() && !s.core.causes.contains(FaultCode::EStop)
            });
            if latched {
                if !other {
                    other_faults += 1;
                    other = true;
                }
                let _ = ctl.submit(Command::ClearFault, Duration::from_millis(200));
            }
            if t_wait.elapsed() > Duration::from_secs(5) {
                let s = ctl.snapshot().map(|s| s.core);
                return Err(format!(
                    "daemon did not return to idle after clear (cycle {}): {:?}",
                    lat_us.len() + failures,
                    s.map(|c| (c.state, c.causes, c.record.fault, c.ready))
                )
                .into());
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        std::thread::sleep(Duration::from_millis(20)); // enabled hold frames flow
        seen_at.store(0, Ordering::Release);
        let t0 = now_ns();
        armed_at.store(t0, Ordering::Release);
        let t_req = Instant::now();
        match send_estop(&estop_sock, &sock) {
            Err(e) => {
                failures += 1;
                eprintln!("estop request failed: {e}");
            }
            Ok(via) if via != estop_sock || t_req.elapsed() > Duration::from_millis(100) => {
                eprintln!(
                    "estop answered after {:?} via {}",
                    t_req.elapsed(),
                    via.display()
                );
            }
            Ok(_) => {}
        }
        let t_wait = Instant::now();
        while seen_at.load(Ordering::Acquire) == 0 && t_wait.elapsed() < Duration::from_secs(2) {
            std::thread::sleep(Duration::from_micros(100));
        }
        let t1 = seen_at.load(Ordering::Acquire);
        armed_at.store(0, Ordering::Release);
        if t1 == 0 {
            failures += 1;
        } else {
            lat_us.push(t1.saturating_sub(t0) as f64 * 1e-3);
        }
        // The snapshot is published every 10 ticks: it may lag the frame.
        let t_wait = Instant::now();
        let mut estopped = false;
        while !estopped && t_wait.elapsed() < Duration::from_secs(1) {
            estopped = ctl
                .snapshot()
                .is_some_and(|s| s.core.causes.contains(FaultCode::EStop));
            std::thread::sleep(Duration::from_millis(1));
        }
        if !estopped {
            continue; // the request never got through: counted as a failure above
        }
        let t_wait = Instant::now();
        while let Err(e) = ctl.submit(Command::ClearFault, Duration::from_millis(200)) {
            if t_wait.elapsed() > Duration::from_secs(5) {
                let s = ctl.snapshot().map(|s| (s.core.state, s.core.causes));
                return Err(format!("clear refused after e-stop for 5 s: {e} ({s:?})").into());
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    stop.store(true, Ordering::Relaxed);
    for t in busy {
        let _ = t.join();
    }
    if let Some(h) = hostile {
        h.stop();
    }
    server.shutdown();
    let down = daemon.shutdown()?;
    gripper.handle.request_stop();
    let _ = gripper.handle.join();

    lat_us.sort_by(f64::total_cmp);
    if lat_us.is_empty() {
        return Err("no e-stop reached the bus".into());
    }
    let (p50, p99, max) = (
        quantile(&lat_us, 0.5),
        quantile(&lat_us, 0.99),
        *lat_us.last().unwrap(),
    );
    let transport = args.iface.as_deref().unwrap_or("in-process");
    println!(
        "e-stop request → first zero-torque frame ({transport}, {} hostile clients, {} busy submitters, {} cycles):",
        args.hostile,
        args.busy,
        lat_us.len()
    );
    println!(
        "  p50 {p50:.0} µs ({:.2} periods), p99 {p99:.0} µs ({:.2} periods), max {max:.0} µs ({:.2} periods); failures {failures}; other faults cleared {other_faults}",
        p50 / period_us,
        p99 / period_us,
        max / period_us
    );
    println!(
        "  loop: {} ticks, {} overruns",
        down.loop_stats.ticks, down.loop_stats.overruns
    );
    println!(
        "RESULT transport={transport} hostile={} busy={} cycles={} p50_us={p50:.1} p99_us={p99:.1} max_us={max:.1} p99_periods={:.3} failures={failures} other_faults={other_faults}",
        args.hostile,
        args.busy,
        lat_us.len(),
        p99 / period_us
    );
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

fn tempfile_dir() -> std::io::Result<std::path::PathBuf> {
    let d = std::env::temp_dir().join(format!("proxgrip-estop-bench-{}", std::process::id()));
    std::fs::create_dir_all(&d)?;
    Ok(d)
}

#[path = "../tests/support/hostile.rs"]
mod hostile;

/// What `proxgripctl estop` does: the e-stop socket first, then the main socket.
fn send_estop(
    estop: &std::path::Path,
    main: &std::path::Path,
) -> Result<std::path::PathBuf, String> {
    proxgrip::daemon::api::ApiClient::estop(estop, main, Duration::from_secs(1))
        .map(|c| c.via)
        .map_err(|e| e.to_string())
}
