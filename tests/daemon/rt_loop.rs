//! Structure of the loop runner: ticks, deadlines, stats, heartbeat, stop.
//! No timing assertions (the suite may run in a slow VM); every loop is bounded.

use proxgrip::rt::sched::{current_thread_scheduler, SchedPolicy};
use proxgrip::rt::{self, LoopControl, RtConfig, RtError};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

fn test_cfg(period_ns: u64) -> RtConfig {
    RtConfig {
        priority: 10,
        period_ns,
        require_realtime: false,
        lock_memory: false,
        ..RtConfig::default()
    }
}

#[test]
fn runs_n_ticks_on_the_grid() {
    const N: u64 = 1_000;
    let period = 500_000;
    let bad = Arc::new(AtomicU64::new(0));
    let skipped_seen = Arc::new(AtomicU64::new(0));
    let (b, s) = (bad.clone(), skipped_seen.clone());
    let mut prev: Option<rt::TickInfo> = None;
    let handle = rt::spawn(&test_cfg(period), move |t| {
        if let Some(p) = prev {
            let ok = t.tick == p.tick + 1
                && t.deadline_ns == p.deadline_ns + (1 + t.skipped) * period
                && t.wake_ns >= t.deadline_ns;
            if !ok {
                b.fetch_add(1, Ordering::Relaxed);
            }
        } else if t.tick != 0 {
            b.fetch_add(1, Ordering::Relaxed);
        }
        s.fetch_add(t.skipped, Ordering::Relaxed);
        prev = Some(t);
        if t.tick + 1 == N {
            LoopControl::Stop
        } else {
            LoopControl::Continue
        }
    })
    .unwrap();
    let beat = handle.heartbeat();
    let report = handle.join().unwrap();
    let s = report.stats;
    assert_eq!(bad.load(Ordering::Relaxed), 0);
    assert_eq!(s.ticks, N);
    assert_eq!(beat.ticks(), N);
    assert_eq!(s.latency.count(), N);
    assert_eq!(s.compute.count(), N);
    let bucketed: u64 = s.latency.buckets().map(|(_, _, n)| n).sum();
    assert_eq!(bucketed + s.latency.overflow(), N);
    assert_eq!(s.skipped_periods, skipped_seen.load(Ordering::Relaxed));
    assert!(s.skipped_periods >= s.overruns);
    let sum = s.latency.summary();
    assert!(sum.min <= sum.p50 && sum.p50 <= sum.p99 && sum.p99 <= sum.max);
}

#[test]
fn stop_flag_heartbeat_and_live_stats() {
    let handle = rt::spawn(&test_cfg(200_000), |_| LoopControl::Continue).unwrap();
    let beat = handle.heartbeat();
    let t0 = Instant::now();
    // 100 ms publish interval: wait for a published snapshot (bounded).
    while handle.stats().ticks == 0 && t0.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(10));
    }
    let live = handle.stats();
    assert!(live.ticks > 0, "no snapshot published");
    assert!(beat.ticks() >= live.ticks);
    assert!(!handle.is_finished());
    let report = handle.stop_and_join().unwrap();
    assert!(report.stats.ticks >= live.ticks);
    assert_eq!(report.stats.ticks, beat.ticks());
}

/// First CPU this process may run on (CI cpusets need not include CPU 0).
fn first_allowed_cpu() -> usize {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    status
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .and_then(|v| v.trim().split([',', '-']).next()?.parse().ok())
        .unwrap_or(0)
}

#[test]
fn fifo_and_affinity_apply_to_the_loop_thread_only() {
    let before = current_thread_scheduler();
    let cpu = first_allowed_cpu();
    let seen = Arc::new(AtomicU64::new(0));
    let s = seen.clone();
    let cfg = RtConfig {
        cpu: Some(cpu),
        prefault_stack_bytes: 64 << 10,
        ..test_cfg(1_000_000)
    };
    let handle = rt::spawn(&cfg, move |_| {
        let (policy, prio) = current_thread_scheduler();
        let name_ok = std::thread::current().name() == Some("proxgrip-rt");
        let v = (policy == SchedPolicy::Fifo) as u64 | ((prio as u64) << 1) | (name_ok as u64) << 8;
        s.store(v, Ordering::Relaxed);
        LoopControl::Stop
    })
    .unwrap();
    let applied = handle.applied();
    handle.join().unwrap();
    assert_eq!(applied.cpu, Some(cpu));
    assert_eq!(applied.stack_prefaulted, 64 << 10);
    let v = seen.load(Ordering::Relaxed);
    assert!(v & (1 << 8) != 0, "thread name");
    if applied.fifo_priority.is_some() {
        assert_eq!(
            v & 0xff,
            1 | (10 << 1),
            "FIFO priority 10 on the loop thread"
        );
    } else {
        assert_eq!(v & 1, 0);
    }
    assert_eq!(
        current_thread_scheduler(),
        before,
        "caller thread unchanged"
    );
}

#[test]
fn invalid_config_and_cpu_are_typed_errors() {
    let cfg = RtConfig {
        priority: 0,
        ..test_cfg(1_000_000)
    };
    assert!(matches!(
        rt::spawn(&cfg, |_| LoopControl::Stop),
        Err(RtError::Config(_))
    ));
    let cfg = RtConfig {
        cpu: Some(1000),
        ..test_cfg(1_000_000)
    };
    let err = rt::spawn(&cfg, |_| LoopControl::Stop).unwrap_err();
    assert!(matches!(err, RtError::Affinity { cpu: 1000, .. }), "{err}");
}

#[test]
fn panicking_tick_is_reported() {
    let handle = rt::spawn(&test_cfg(1_000_000), |t| {
        if t.tick == 3 {
            panic!("boom");
        }
        LoopControl::Continue
    })
    .unwrap();
    assert_eq!(handle.join().unwrap_err(), RtError::Panicked);
}

/// Failed before the loop thread blocked them: a SIGTERM/SIGUSR1 could be
/// delivered to (and its handler run on) the RT thread.
#[test]
fn termination_and_trigger_signals_are_blocked_on_the_loop_thread() {
    use proxgrip::rt::sched::{signal_blocked_on_current_thread, BLOCKED_SIGNALS};
    let seen = Arc::new(AtomicU64::new(0));
    let s = seen.clone();
    let handle = rt::spawn(&test_cfg(1_000_000), move |_| {
        let all = BLOCKED_SIGNALS
            .iter()
            .all(|&sig| signal_blocked_on_current_thread(sig));
        s.store(if all { 1 } else { 2 }, Ordering::Relaxed);
        LoopControl::Stop
    })
    .unwrap();
    handle.join().unwrap();
    assert_eq!(
        seen.load(Ordering::Relaxed),
        1,
        "signals not blocked on the loop thread"
    );
    // Not on the caller: the service threads still take them.
    assert!(!signal_blocked_on_current_thread(libc::SIGTERM));
}
