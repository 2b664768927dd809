//! [`LoopStats`] and [`StatsCell`], the lock-free hand-over of a stats
//! snapshot from the real-time thread to any reader.
//!
//! Choice: a seqlock over `AtomicU64` words rather than an `rtrb` ring of
//! snapshots. A reader wants the *latest* figures, not a queue of old ones;
//! the writer (RT thread) is wait-free — it never waits for, and is never
//! blocked by, a reader, so there is no priority inversion — and nothing has
//! to drain it. A reader that races a write retries. Everything is safe Rust
//! (no `unsafe`): the payload is atomics, written and read `Relaxed`, framed by
//! the sequence counter with release/acquire fences (Boehm, "Can seqlocks get
//! along with programming language memory models?", 2012).

use super::hist::{self, Histogram};
use std::sync::atomic::{fence, AtomicU64, Ordering};

/// Counters and histograms of a loop run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LoopStats {
    /// Ticks executed (calls of the tick callback).
    pub ticks: u64,
    /// Ticks that finished after the next deadline.
    pub overruns: u64,
    /// Grid points skipped because of overruns (≥ `overruns`).
    pub skipped_periods: u64,
    /// Wake-up latency, actual wake − deadline [ns].
    pub latency: Histogram,
    /// Tick compute time, finish − wake [ns].
    pub compute: Histogram,
}

const WORDS: usize = 3 + 2 * hist::WORDS;

impl LoopStats {
    fn words(&self) -> impl Iterator<Item = u64> + '_ {
        [self.ticks, self.overruns, self.skipped_periods]
            .into_iter()
            .chain(self.latency.words())
            .chain(self.compute.words())
    }

    fn from_words(mut w: impl Iterator<Item = u64>) -> Self {
        let mut next = || w.next().unwrap_or(0);
        let (ticks, overruns, skipped_periods) = (next(), next(), next());
        let latency = Histogram::from_words(&mut w);
        let compute = Histogram::from_words(&mut w);
        Self {
            ticks,
            overruns,
            skipped_periods,
            latency,
            compute,
        }
    }
}

/// Single-writer, multi-reader seqlock holding one [`LoopStats`].
///
/// [`Self::publish`] must only be called from one thread at a time (the loop
/// thread); [`Self::read`] from anywhere.
pub struct StatsCell {
    seq: AtomicU64,
    words: Box<[AtomicU64]>,
}

impl Default for StatsCell {
    fn default() -> Self {
        Self::new()
    }
}

impl std::fmt::Debug for StatsCell {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StatsCell")
            .field("seq", &self.seq.load(Ordering::Relaxed))
            .finish_non_exhaustive()
    }
}

impl StatsCell {
    /// A cell holding empty stats (allocates once, here).
    pub fn new() -> Self {
        let cell = Self {
            seq: AtomicU64::new(0),
            words: (0..WORDS).map(|_| AtomicU64::new(0)).collect(),
        };
        cell.publish(&LoopStats::default());
        cell
    }

    /// Overwrites the snapshot. Wait-free and allocation-free; single writer.
    pub fn publish(&self, stats: &LoopStats) {
        let s = self.seq.load(Ordering::Relaxed);
        self.seq.store(s.wrapping_add(1), Ordering::Relaxed);
        fence(Ordering::Release);
        for (cell, w) in self.words.iter().zip(stats.words()) {
            cell.store(w, Ordering::Relaxed);
        }
        self.seq.store(s.wrapping_add(2), Ordering::Release);
    }

    /// The latest complete snapshot (retries while a write is in progress).
    pub fn read(&self) -> LoopStats {
        let mut attempt = 0u32;
        loop {
            let s1 = self.seq.load(Ordering::Acquire);
            if s1 & 1 == 0 {
                let stats =
                    LoopStats::from_words(self.words.iter().map(|w| w.load(Ordering::Relaxed)));
                fence(Ordering::Acquire);
                if self.seq.load(Ordering::Relaxed) == s1 {
                    return stats;
                }
            }
            attempt += 1;
            if attempt.is_multiple_of(64) {
                std::thread::yield_now();
            } else {
                std::hint::spin_loop();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicBool;
    use std::sync::Arc;

    fn uniform(k: u64) -> LoopStats {
        let mut s = LoopStats {
            ticks: k,
            overruns: k,
            skipped_periods: k,
            ..LoopStats::default()
        };
        for _ in 0..(k % 7) {
            s.latency.record(k);
            s.compute.record(k);
        }
        s
    }

    #[test]
    fn roundtrip() {
        let cell = StatsCell::new();
        assert_eq!(cell.read(), LoopStats::default());
        let s = uniform(13);
        cell.publish(&s);
        assert_eq!(cell.read(), s);
    }

    #[test]
    fn readers_never_see_torn_snapshots() {
        let cell = Arc::new(StatsCell::new());
        let done = Arc::new(AtomicBool::new(false));
        let started = Arc::new(std::sync::Barrier::new(2));
        let reader = {
            let (cell, done, started) = (cell.clone(), done.clone(), started.clone());
            std::thread::spawn(move || {
                started.wait();
                let mut reads = 0u64;
                while !done.load(Ordering::Relaxed) && reads < 200_000 {
                    let s = cell.read();
                    assert_eq!(s, uniform(s.ticks), "torn read");
                    reads += 1;
                }
                reads
            })
        };
        // Both threads run before publishing starts, so reads overlap writes
        // (on 2 CPUs the reader could otherwise start after the last publish).
        started.wait();
        for k in 1..=2_000 {
            cell.publish(&uniform(k));
        }
        done.store(true, Ordering::Relaxed);
        assert!(reader.join().unwrap() > 0);
        assert_eq!(cell.read().ticks, 2_000);
    }
}
