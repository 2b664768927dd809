//! Cost of the per-tick statistics: histogram record and summary, seqlock publish.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use proxgrip::rt::{Deadline, Histogram, LoopStats, StatsCell};

fn bench(c: &mut Criterion) {
    let mut h = Histogram::new();
    let mut x = 12_345u64;
    c.bench_function("histogram_record", |b| {
        b.iter(|| {
            // xorshift: spread values over all buckets without a table.
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            h.record(black_box(x & 0xff_ffff));
        })
    });
    c.bench_function("histogram_summary", |b| b.iter(|| black_box(h.summary())));
    let mut d = Deadline::new(0, 1_000_000);
    c.bench_function("deadline_advance", |b| {
        b.iter(|| black_box(d.advance(black_box(d.deadline_ns() + 1_000))))
    });
    let cell = StatsCell::new();
    let stats = LoopStats {
        latency: h,
        compute: h,
        ..LoopStats::default()
    };
    c.bench_function("stats_publish", |b| {
        b.iter(|| cell.publish(black_box(&stats)))
    });
    c.bench_function("stats_read", |b| b.iter(|| black_box(cell.read())));
}

criterion_group!(benches, bench);
criterion_main!(benches);
