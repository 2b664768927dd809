//! The bare proxgrip loop (empty tick) for comparison with `cyclictest`; run by
//! `scripts/bench-rt`. Prints wake-up latency (exact, from every sample),
//! the histogram's view, compute time, overruns, CPU use and peak RSS, and a
//! final machine-readable `RESULT key=value …` line.
//!
//! `cargo run --release --example rt_loop_bench -- --duration-s 30 --priority 80 --period-us 1000 --cpu 1`

use clap::Parser;
use proxgrip::rt::{self, LoopControl, RtConfig};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Parser)]
struct Args {
    /// Run time [s].
    #[arg(long, default_value_t = 30)]
    duration_s: u64,
    /// SCHED_FIFO priority.
    #[arg(long, default_value_t = 80)]
    priority: i32,
    /// Period [µs].
    #[arg(long, default_value_t = 1000)]
    period_us: u64,
    /// CPU to pin to.
    #[arg(long)]
    cpu: Option<usize>,
    /// Skip mlockall.
    #[arg(long)]
    no_mlock: bool,
    /// Also write the latencies as a cyclictest-style histogram (whole-µs
    /// bins `bucket count`, then `# Histogram Overflows:` / `# Max Latencies:`).
    #[arg(long)]
    hist_out: Option<std::path::PathBuf>,
    /// Range of that histogram [µs].
    #[arg(long, default_value_t = 20_000)]
    hist_us: usize,
}

/// utime + stime of the whole process [clock ticks], from /proc/self/stat.
fn cpu_ticks() -> u64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the parenthesised comm; utime and stime are fields 14 and 15.
    let rest = s.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let get = |i: usize| f.get(i).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
    get(11) + get(12)
}

fn status_kb(key: &str) -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

fn exact_quantile(sorted: &[u32], q: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1] as u64
}

/// Whole-µs bins, truncated like cyclictest's.
fn write_us_histogram(
    path: &std::path::Path,
    sorted: &[u32],
    range_us: usize,
) -> std::io::Result<()> {
    use std::fmt::Write as _;
    let mut bins = vec![0u64; range_us];
    let mut overflow = 0;
    for &ns in sorted {
        match bins.get_mut(ns as usize / 1000) {
            Some(b) => *b += 1,
            None => overflow += 1,
        }
    }
    let mut out = String::new();
    for (us, n) in bins.iter().enumerate() {
        let _ = writeln!(out, "{us:06} {n:06}");
    }
    let max_us = sorted.last().map_or(0, |&ns| ns / 1000);
    let _ = writeln!(out, "# Histogram Overflows: {overflow:05}");
    let _ = writeln!(out, "# Max Latencies: {max_us:05}");
    std::fs::write(path, out)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .init();
    let a = Args::parse();
    let cfg = RtConfig {
        priority: a.priority,
        cpu: a.cpu,
        period_ns: a.period_us * 1000,
        require_realtime: true,
        lock_memory: !a.no_mlock,
        ..RtConfig::default()
    };
    let n_ticks = (a.duration_s * 1_000_000 / a.period_us).max(1);
    // Exact per-tick latencies, preallocated; the tick only writes into it.
    let samples = Arc::new(
        (0..n_ticks)
            .map(|_| std::sync::atomic::AtomicU32::new(0))
            .collect::<Vec<_>>(),
    );
    let filled = Arc::new(AtomicUsize::new(0));
    let (buf, fill) = (samples.clone(), filled.clone());
    let handle = rt::spawn(&cfg, move |t| {
        let i = t.tick as usize;
        if let Some(slot) = buf.get(i) {
            slot.store(
                t.latency_ns().min(u32::MAX as u64) as u32,
                Ordering::Relaxed,
            );
            fill.store(i + 1, Ordering::Relaxed);
        }
        if t.tick + 1 >= n_ticks {
            LoopControl::Stop
        } else {
            LoopControl::Continue
        }
    })?;
    let beat = handle.heartbeat();
    while beat.ticks() == 0 {
        std::thread::sleep(Duration::from_millis(1));
    }
    let (cpu0, t0) = (cpu_ticks(), Instant::now());
    while !handle.is_finished() {
        std::thread::sleep(Duration::from_millis(100));
    }
    let (cpu1, wall) = (cpu_ticks(), t0.elapsed());
    let report = handle.join()?;

    // /proc/self/stat counts in USER_HZ, which the kernel fixes at 100 for user space.
    let clk_tck = 100.0;
    let cpu_pct = (cpu1 - cpu0) as f64 / clk_tck / wall.as_secs_f64() * 100.0;
    let mut lat: Vec<u32> = samples[..filled.load(Ordering::Relaxed)]
        .iter()
        .map(|s| s.load(Ordering::Relaxed))
        .collect();
    lat.sort_unstable();
    let (p50, p99, p999, max) = (
        exact_quantile(&lat, 0.5),
        exact_quantile(&lat, 0.99),
        exact_quantile(&lat, 0.999),
        exact_quantile(&lat, 1.0),
    );
    if let Some(path) = &a.hist_out {
        write_us_histogram(path, &lat, a.hist_us)?;
    }
    let s = report.stats;
    let h = s.latency.summary();
    let c = s.compute.summary();
    let us = |ns: u64| ns as f64 / 1000.0;
    println!("proxgrip rt loop: {:?}", report.applied);
    println!(
        "  ticks {}  overruns {}  skipped periods {}",
        s.ticks, s.overruns, s.skipped_periods
    );
    println!(
        "  wake-up latency [µs] exact:     p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}",
        us(p50),
        us(p99),
        us(p999),
        us(max)
    );
    println!(
        "  wake-up latency [µs] histogram: p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}",
        us(h.p50),
        us(h.p99),
        us(h.p999),
        us(h.max)
    );
    println!(
        "  tick compute [µs]: p50 {:.2}  p99 {:.2}  max {:.1}",
        us(c.p50),
        us(c.p99),
        us(c.max)
    );
    let hwm = status_kb("VmHWM:");
    println!(
        "  CPU {cpu_pct:.2} % of one core over {:.1} s; peak RSS (VmHWM) {hwm} KiB",
        wall.as_secs_f64()
    );
    println!(
        "RESULT ticks={} overruns={} p50_ns={p50} p99_ns={p99} p999_ns={p999} max_ns={max} \
         hist_p99_ns={} compute_p99_ns={} cpu_pct={cpu_pct:.3} vmhwm_kb={hwm}",
        s.ticks, s.overruns, h.p99, c.p99
    );
    Ok(())
}
