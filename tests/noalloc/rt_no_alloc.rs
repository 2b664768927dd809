//! Steady-state ticks of the RT machinery allocate nothing.
//!
//! Under the suite's [`CountingAllocator`](proxgrip::rt::alloc_count::CountingAllocator).
//! Counting is per thread, so parallel tests do not disturb each other.

use proxgrip::rt::alloc_count;
use proxgrip::rt::{self, Deadline, Histogram, LoopControl, LoopStats, RtConfig, StatsCell};
use std::hint::black_box;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

#[test]
fn counter_really_counts() {
    assert!(alloc_count::is_installed());
    let (v, n) = alloc_count::measure(|| {
        let mut v: Vec<u32> = black_box(Vec::new());
        v.push(black_box(1u32));
        v
    });
    assert_eq!(v, [1]);
    assert!(n.allocs >= 1, "a Vec push must be counted: {n:?}");
    assert!(n.bytes >= 4);
    // Off again: nothing is counted after stop().
    drop(black_box(vec![0u8; 64]));
    assert_eq!(alloc_count::snapshot(), n);
}

#[test]
fn machinery_is_allocation_free() {
    // Set-up (allocating) outside the measured region.
    let cell = StatsCell::new();
    let heartbeat = AtomicU64::new(0);
    let mut stats = LoopStats::default();
    let mut deadline = Deadline::new(1_000_000, 1_000_000);
    let mut h = Histogram::new();

    let ((), n) = alloc_count::measure(|| {
        for i in 0..20_000u64 {
            let wake = deadline.deadline_ns() + (i * 7919) % 30_000;
            // Every 97th tick overruns by a few periods.
            let finish = wake + if i % 97 == 0 { 3_500_000 } else { 20_000 };
            stats.latency.record(wake - deadline.deadline_ns());
            stats.compute.record(finish - wake);
            h.record(black_box(i * 1_000));
            stats.ticks += 1;
            heartbeat.store(stats.ticks, Ordering::Release);
            let skipped = deadline.advance(finish);
            if skipped > 0 {
                stats.overruns += 1;
                stats.skipped_periods += skipped;
            }
            if i % 100 == 0 {
                cell.publish(&stats);
                black_box(h.summary());
            }
        }
    });
    assert_eq!(n.allocs, 0, "{n:?}");
    assert_eq!(n.deallocs, 0, "{n:?}");
    assert_eq!(stats.latency.count(), 20_000);
    assert!(stats.overruns > 0);
    // The reader side may allocate-free too, but it runs off the RT thread.
    assert_eq!(cell.read().ticks, 19_901);
}

#[test]
fn loop_steady_state_is_allocation_free() {
    const START: u64 = 200;
    const END: u64 = 2_200;
    let allocs = Arc::new(AtomicU64::new(u64::MAX));
    let deallocs = Arc::new(AtomicU64::new(u64::MAX));
    let cfg = RtConfig {
        priority: 10,
        period_ns: 250_000,
        require_realtime: false,
        lock_memory: false,
        ..RtConfig::default()
    };
    let (a, d) = (allocs.clone(), deallocs.clone());
    let handle = rt::spawn(&cfg, move |t| {
        if t.tick == START {
            alloc_count::start();
        }
        // Force the overrun/skip path inside the measured window (sleeps, never spins).
        if t.tick == START + 500 {
            std::thread::sleep(std::time::Duration::from_micros(900));
        }
        if t.tick == END {
            let n = alloc_count::stop();
            a.store(n.allocs, Ordering::Relaxed);
            d.store(n.deallocs, Ordering::Relaxed);
            return LoopControl::Stop;
        }
        LoopControl::Continue
    })
    .expect("spawn");
    let report = handle.join().expect("loop");
    assert_eq!(report.stats.ticks, END + 1);
    assert!(report.stats.overruns >= 1);
    assert_eq!(
        allocs.load(Ordering::Relaxed),
        0,
        "allocations in steady state"
    );
    assert_eq!(
        deallocs.load(Ordering::Relaxed),
        0,
        "deallocations in steady state"
    );
}
