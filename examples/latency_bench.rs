//! In-process latency of the control cycle, from the bus side: the real
//! daemon (`Daemon::start`, the loop `proxgripd --sim` runs) and the
//! simulated gripper on the in-process ring link, grasping and releasing in a
//! loop. The gripper's [`LatencyProbe`](proxgrip::sim::realtime::LatencyProbe)
//! measures sample instant → the first command frame for that finger after
//! it, and SYNC → command; command times are the daemon's send stamps. Run
//! by `scripts/bench-latency` for both cycle modes back to back.
//!
//! `cargo run --release --example latency_bench -- --mode sync --duration-s 60 --cpu 1`
//!
//! Prints a table and a `RESULT key=value …` line (µs).

use clap::Parser;
use proxgrip::can::ringbus;
use proxgrip::config::Config;
use proxgrip::daemon::cycle::CycleMode;
use proxgrip::daemon::runtime::{Daemon, StartOptions};
use proxgrip::daemon::Command;
use proxgrip::rt::Histogram;
use proxgrip::sim::realtime;
use std::time::{Duration, Instant};

#[derive(Parser)]
struct Args {
    /// `sync` or `free`.
    #[arg(long, default_value = "sync")]
    mode: String,
    /// Measured time [s] (after 2 s of warm-up).
    #[arg(long, default_value_t = 60)]
    duration_s: u64,
    /// SCHED_FIFO priority of the daemon's loop (the simulator runs 5 below).
    #[arg(long, default_value_t = 80)]
    priority: i32,
    /// CPU of the daemon's loop.
    #[arg(long)]
    cpu: Option<usize>,
    /// Configuration file (defaults: the built-in `--sim` settings).
    #[arg(long)]
    config: Option<std::path::PathBuf>,
}

fn us(h: &Histogram) -> (f64, f64, f64, u64) {
    let s = h.summary();
    let f = |v: u64| v as f64 / 1e3;
    (f(s.p50), f(s.p99), f(s.max), s.count)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a = Args::parse();
    let mut cfg = match &a.config {
        Some(p) => Config::from_file(p)?,
        None => {
            let mut c = Config::default();
            c.rt.require_realtime = false;
            c.can.sensor_timeout_ms = 50.0;
            c.can.feedback_timeout_ms = 50.0;
            c.can.command_watchdog_ms = 100.0;
            c
        }
    };
    cfg.cycle.mode = match a.mode.as_str() {
        "sync" => CycleMode::Sync,
        "free" => CycleMode::Free,
        m => return Err(format!("--mode {m}: sync or free").into()),
    };
    cfg.rt.priority = a.priority;
    cfg.rt.cpu = a.cpu.or(cfg.rt.cpu);
    cfg.validate()?;
    let (d, g) = ringbus::link(256);
    let sim = realtime::spawn(&cfg, g, (cfg.rt.priority - 5).max(1))?;
    std::thread::sleep(Duration::from_secs_f64(cfg.control.period / 2.0));
    let daemon = Daemon::start(&cfg, d, StartOptions::default())?;
    if !daemon.wait_ready(Duration::from_secs(5)) {
        return Err("the simulated gripper did not come up".into());
    }
    let ctl = daemon.control();
    let t0 = Instant::now();
    let warmup = Duration::from_secs(2);
    let total = warmup + Duration::from_secs(a.duration_s);
    let mut reset = false;
    while t0.elapsed() < total {
        let _ = ctl.submit(
            Command::Grasp {
                f_d: None,
                d_pd: None,
            },
            Duration::from_millis(200),
        );
        std::thread::sleep(Duration::from_secs(3));
        let _ = ctl.submit(Command::Release, Duration::from_millis(200));
        std::thread::sleep(Duration::from_millis(1500));
        if !reset && t0.elapsed() >= warmup {
            sim.bus
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .probe
                .reset();
            reset = true;
        }
    }
    let probe = sim.bus.lock().unwrap_or_else(|p| p.into_inner()).probe;
    let live = ctl.snapshot();
    let down = daemon.shutdown()?;
    sim.handle.request_stop();
    let _ = sim.handle.join();
    let (s50, s99, smax, sn) = us(&probe.sample_to_command);
    let (y50, y99, ymax, yn) = us(&probe.sync_to_command);
    let (w50, w99, wmax, _) = us(&down.loop_stats.latency);
    let (c50, c99, _, _) = us(&down.loop_stats.compute);
    let cyc = live.map(|l| l.cycle).unwrap_or_default();
    println!(
        "mode {}: {} s measured, loop FIFO {} cpu {:?}",
        a.mode, a.duration_s, a.priority, cfg.rt.cpu
    );
    println!(
        "  {:28} {:>9} {:>9} {:>9} {:>8}",
        "[µs]", "p50", "p99", "max", "n"
    );
    println!(
        "  {:28} {s50:9.1} {s99:9.1} {smax:9.1} {sn:8}",
        "sample instant -> command"
    );
    if yn > 0 {
        println!(
            "  {:28} {y50:9.1} {y99:9.1} {ymax:9.1} {yn:8}",
            "SYNC -> command"
        );
    }
    println!(
        "  {:28} {w50:9.1} {w99:9.1} {wmax:9.1}",
        "loop wake-up latency"
    );
    println!("  {:28} {c50:9.1} {c99:9.1}", "tick compute");
    if cyc.cycles > 0 {
        println!(
            "  cycles {} complete {} incomplete {} missed {:?}",
            cyc.cycles, cyc.complete, cyc.incomplete, cyc.missed
        );
    }
    println!(
        "RESULT mode={} sample_p50={s50:.1} sample_p99={s99:.1} sample_max={smax:.1} sample_n={sn} \
         sync_p50={y50:.1} sync_p99={y99:.1} sync_max={ymax:.1} sync_n={yn} wake_p99={w99:.1} \
         compute_p99={c99:.1} incomplete={}",
        a.mode, cyc.incomplete
    );
    Ok(())
}
