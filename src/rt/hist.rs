//! Allocation-free log-linear latency histogram.
//!
//! Values are nanoseconds. Below 32 ns every value has its own bucket; above,
//! every power of two is split into 32 linear sub-buckets, so a bucket is at
//! most 1/32 (3.1 %) of its lower bound wide. The tracked range is
//! 0 ..= 2^24 − 1 ns (≈ 16.8 ms); larger values land in an overflow bucket
//! (still counted in `count`, `sum` and `max`). 640 buckets, 5 KiB, `Copy`.
//! Recording is a handful of integer ops: no allocation, no lock, no float.

/// log2 of the sub-buckets per power of two.
pub const SUB_BITS: u32 = 5;
const SUB: usize = 1 << SUB_BITS;
/// Values up to `2^MAX_EXP − 1` ns are tracked in buckets.
pub const MAX_EXP: u32 = 24;
/// Number of regular buckets.
pub const BUCKETS: usize = SUB + (MAX_EXP - SUB_BITS) as usize * SUB;
/// Largest value that lands in a regular bucket [ns].
pub const TRACKABLE_MAX_NS: u64 = (1 << MAX_EXP) - 1;
/// Number of `u64` words in the flat form (count, sum, min, max, overflow, buckets).
pub(crate) const WORDS: usize = 5 + BUCKETS;

/// A fixed-size histogram with min/max/count/sum.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct Histogram {
    count: u64,
    sum: u64,
    min: u64,
    max: u64,
    overflow: u64,
    buckets: [u64; BUCKETS],
}

/// The figures usually reported from a [`Histogram`] [ns].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Summary {
    /// Number of recorded values.
    pub count: u64,
    /// Smallest value (0 if empty).
    pub min: u64,
    /// Mean (0 if empty).
    pub mean: u64,
    /// Median.
    pub p50: u64,
    /// 99th percentile.
    pub p99: u64,
    /// 99.9th percentile.
    pub p999: u64,
    /// Largest value.
    pub max: u64,
    /// Values above [`TRACKABLE_MAX_NS`].
    pub overflow: u64,
}

impl Default for Histogram {
    fn default() -> Self {
        Self::new()
    }
}

impl std::fmt::Debug for Histogram {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Histogram")
            .field("summary", &self.summary())
            .finish_non_exhaustive()
    }
}

/// Bucket index of `v`, or `None` for the overflow bucket.
#[inline]
pub fn bucket_index(v: u64) -> Option<usize> {
    if v < SUB as u64 {
        return Some(v as usize);
    }
    if v > TRACKABLE_MAX_NS {
        return None;
    }
    let exp = 63 - v.leading_zeros();
    let shift = exp - SUB_BITS;
    let mantissa = (v >> shift) as usize & (SUB - 1);
    Some(SUB + shift as usize * SUB + mantissa)
}

/// Inclusive value range `(low, high)` of bucket `idx` [ns].
pub fn bucket_bounds(idx: usize) -> (u64, u64) {
    assert!(idx < BUCKETS, "bucket {idx} out of range");
    if idx < SUB {
        return (idx as u64, idx as u64);
    }
    let shift = (idx - SUB) / SUB;
    let mantissa = ((idx - SUB) % SUB) as u64;
    let low = (SUB as u64 + mantissa) << shift;
    (low, low + (1u64 << shift) - 1)
}

impl Histogram {
    /// An empty histogram.
    pub const fn new() -> Self {
        Self {
            count: 0,
            sum: 0,
            min: u64::MAX,
            max: 0,
            overflow: 0,
            buckets: [0; BUCKETS],
        }
    }

    /// Records one value [ns]. Allocation-free, O(1).
    #[inline]
    pub fn record(&mut self, v: u64) {
        match bucket_index(v) {
            Some(i) => self.buckets[i] += 1,
            None => self.overflow += 1,
        }
        self.count += 1;
        self.sum = self.sum.saturating_add(v);
        self.min = self.min.min(v);
        self.max = self.max.max(v);
    }

    /// Forgets everything.
    pub fn clear(&mut self) {
        *self = Self::new();
    }

    /// Number of recorded values.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Sum of recorded values (saturating).
    pub fn sum(&self) -> u64 {
        self.sum
    }

    /// Smallest recorded value.
    pub fn min(&self) -> Option<u64> {
        (self.count > 0).then_some(self.min)
    }

    /// Largest recorded value.
    pub fn max(&self) -> Option<u64> {
        (self.count > 0).then_some(self.max)
    }

    /// Values above [`TRACKABLE_MAX_NS`].
    pub fn overflow(&self) -> u64 {
        self.overflow
    }

    /// Non-empty buckets as `(low, high, count)`, ascending.
    pub fn buckets(&self) -> impl Iterator<Item = (u64, u64, u64)> + '_ {
        self.buckets
            .iter()
            .enumerate()
            .filter(|(_, &n)| n > 0)
            .map(|(i, &n)| {
                let (lo, hi) = bucket_bounds(i);
                (lo, hi, n)
            })
    }

    /// The value at quantile `q` (0..=1), or `None` if empty.
    ///
    /// Reports the upper bound of the bucket holding the rank-⌈q·n⌉ value,
    /// clamped to the observed min/max: never below the true quantile, at most
    /// 3.1 % above it. Values in the overflow bucket report `max`.
    pub fn quantile(&self, q: f64) -> Option<u64> {
        if self.count == 0 {
            return None;
        }
        let q = q.clamp(0.0, 1.0);
        let rank = ((q * self.count as f64).ceil() as u64).clamp(1, self.count);
        let mut seen = 0;
        for (i, &n) in self.buckets.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return Some(bucket_bounds(i).1.clamp(self.min, self.max));
            }
        }
        Some(self.max)
    }

    /// Count, min, mean, p50, p99, p99.9, max, overflow.
    pub fn summary(&self) -> Summary {
        if self.count == 0 {
            return Summary::default();
        }
        let q = |q| self.quantile(q).unwrap_or(0);
        Summary {
            count: self.count,
            min: self.min,
            mean: self.sum / self.count,
            p50: q(0.5),
            p99: q(0.99),
            p999: q(0.999),
            max: self.max,
            overflow: self.overflow,
        }
    }

    /// The flat word form, `WORDS` long (for the seqlock).
    pub(crate) fn words(&self) -> impl Iterator<Item = u64> + '_ {
        [self.count, self.sum, self.min, self.max, self.overflow]
            .into_iter()
            .chain(self.buckets.iter().copied())
    }

    /// Rebuilds from `WORDS` words produced by [`Self::words`].
    pub(crate) fn from_words(w: &mut impl Iterator<Item = u64>) -> Self {
        let mut next = || w.next().unwrap_or(0);
        let mut h = Self {
            count: next(),
            sum: next(),
            min: next(),
            max: next(),
            overflow: next(),
            buckets: [0; BUCKETS],
        };
        for b in h.buckets.iter_mut() {
            *b = next();
        }
        h
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn buckets_tile_the_range() {
        let mut expect_low = 0;
        for i in 0..BUCKETS {
            let (lo, hi) = bucket_bounds(i);
            assert_eq!(lo, expect_low, "bucket {i}");
            assert!(hi >= lo);
            expect_low = hi + 1;
        }
        assert_eq!(expect_low, TRACKABLE_MAX_NS + 1);
        assert_eq!(bucket_index(TRACKABLE_MAX_NS), Some(BUCKETS - 1));
        assert_eq!(bucket_index(TRACKABLE_MAX_NS + 1), None);
    }

    proptest! {
        #[test]
        fn value_lies_in_its_bucket(v in 0u64..=TRACKABLE_MAX_NS) {
            let i = bucket_index(v).unwrap();
            let (lo, hi) = bucket_bounds(i);
            prop_assert!(lo <= v && v <= hi);
            // Relative width bound: (hi - lo + 1) <= lo / 32 above the linear range.
            if lo >= SUB as u64 { prop_assert!((hi - lo + 1) * SUB as u64 <= lo); }
        }

        #[test]
        fn quantile_is_close_upper_bound(mut vals in proptest::collection::vec(0u64..20_000_000, 1..400), q in 0.0f64..=1.0) {
            let mut h = Histogram::new();
            for &v in &vals { h.record(v); }
            vals.sort_unstable();
            let rank = ((q * vals.len() as f64).ceil() as usize).clamp(1, vals.len());
            let exact = vals[rank - 1];
            let got = h.quantile(q).unwrap();
            prop_assert!(got >= exact, "got {} exact {}", got, exact);
            if exact <= TRACKABLE_MAX_NS {
                prop_assert!(got <= exact + exact / 32 + 1, "got {} exact {}", got, exact);
            }
            prop_assert_eq!(h.count(), vals.len() as u64);
        }
    }

    #[test]
    fn summary_and_overflow() {
        let mut h = Histogram::new();
        assert_eq!(h.quantile(0.5), None);
        assert_eq!(h.summary(), Summary::default());
        for v in 1..=1000u64 {
            h.record(v * 1000);
        }
        h.record(50_000_000);
        let s = h.summary();
        assert_eq!(s.count, 1001);
        assert_eq!(s.overflow, 1);
        assert_eq!(s.min, 1000);
        assert_eq!(s.max, 50_000_000);
        assert!((500_000..=500_000 + 500_000 / 32).contains(&s.p50), "{s:?}");
        assert_eq!(h.quantile(1.0), Some(50_000_000));
        let total: u64 = h.buckets().map(|(_, _, n)| n).sum::<u64>() + h.overflow();
        assert_eq!(total, h.count());
    }

    #[test]
    fn word_roundtrip() {
        let mut h = Histogram::new();
        for v in [0, 5, 77, 1 << 20, u64::MAX] {
            h.record(v);
        }
        let w: Vec<u64> = h.words().collect();
        assert_eq!(w.len(), WORDS);
        assert_eq!(Histogram::from_words(&mut w.into_iter()), h);
    }
}
