//! The received input streams as the core keeps them: the sensor sample
//! clock, which maps a sensor's 16-bit sample time into loop time, and the
//! newest sample and feedback per finger.

use crate::can::codec::SensorSample;

/// Maps a sensor's wrapping 16-bit µs sample time into the loop's ns time base.
///
/// The 16-bit time wraps every 65.536 ms, so "backwards" and "far forward"
/// alias; the receive time tells them apart. A frame whose sample time did
/// not advance, or advanced more than the receive time did plus a slack
/// (`slack_ns`), is stale (an old or replayed frame) and rejected: it
/// is not a sample. Only evidence moves the time base: `RESYNC_FRAMES`
/// rejected frames in a row that advance consistently among themselves (a
/// rebooted sensor's new clock) re-anchor it. Slow drift re-anchors too.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct SampleClock {
    /// How much more a sample time may advance than its receive time did:
    /// a latency that shrank from one frame to the next [ns].
    slack_ns: u64,
    anchored: bool,
    last_raw: u16,
    last_rx_ns: u64,
    offset_ns: i128,
    unwrapped_us: u64,
    /// Rejected frames in a row that agree with each other, and the last of them.
    rejected: u32,
    rejected_raw: u16,
    rejected_rx_ns: u64,
}

/// The least slack of [`SampleClock`] [ns]; the slack is a tenth of the
/// sensor stream timeout above that (2 ms at a 5 ms timeout, 30 ms at
/// 300 ms). A 16-bit time 60 ms in the past reads as 5.5 ms
/// forward, which only a slack below ~5 ms can tell.
const CLOCK_SLACK_MIN_NS: u64 = 2_000_000;
/// Mapped sample time and receive time further apart than this re-anchor
/// the clock (drift between the sensor's and the host's clock) [ns].
const CLOCK_DRIFT_NS: i128 = 5_000_000;
/// Consistent rejected frames in a row that re-anchor the sample clock.
const RESYNC_FRAMES: u32 = 3;

impl SampleClock {
    /// A clock for a sensor stream with timeout `timeout_ns`.
    pub(super) fn new(timeout_ns: u64) -> Self {
        Self {
            slack_ns: (timeout_ns / 10).max(CLOCK_SLACK_MIN_NS),
            ..Self::default()
        }
    }

    /// Whether `raw` at `rx_ns` plausibly follows `(prev_raw, prev_rx)`.
    fn follows(&self, prev_raw: u16, prev_rx: u64, raw: u16, rx_ns: u64) -> bool {
        let d_us = u64::from(raw.wrapping_sub(prev_raw));
        d_us > 0 && d_us * 1000 <= rx_ns.saturating_sub(prev_rx) + self.slack_ns
    }

    /// The sample time [ns] and whether the clock re-anchored, or `None` for
    /// a stale frame (rejected, see the type's documentation).
    pub(super) fn map(&mut self, raw: u16, rx_ns: u64) -> Option<(u64, bool)> {
        let mut resync = false;
        if self.anchored && !self.follows(self.last_raw, self.last_rx_ns, raw, rx_ns) {
            let chained = self.rejected > 0
                && self.follows(self.rejected_raw, self.rejected_rx_ns, raw, rx_ns);
            self.rejected = if chained { self.rejected + 1 } else { 1 };
            self.rejected_raw = raw;
            self.rejected_rx_ns = rx_ns;
            if self.rejected < RESYNC_FRAMES {
                return None;
            }
            self.anchored = false;
            resync = true;
        }
        self.rejected = 0;
        if self.anchored {
            self.unwrapped_us += u64::from(raw.wrapping_sub(self.last_raw));
            let mapped = self.offset_ns + i128::from(self.unwrapped_us) * 1000;
            if (mapped - i128::from(rx_ns)).abs() > CLOCK_DRIFT_NS {
                self.anchored = false;
                resync = true;
            }
        }
        if !self.anchored {
            self.anchored = true;
            self.unwrapped_us = u64::from(raw);
            self.offset_ns = i128::from(rx_ns) - i128::from(self.unwrapped_us) * 1000;
        }
        self.last_raw = raw;
        self.last_rx_ns = rx_ns;
        let t = self.offset_ns + i128::from(self.unwrapped_us) * 1000;
        Some((t.max(0) as u64, resync))
    }
}

/// A sensor's newest sample.
#[derive(Debug, Clone, Copy)]
pub(super) struct SensorIn {
    pub(super) msg: SensorSample,
    /// Receive time [ns].
    pub(super) rx_ns: u64,
    /// Sample time in loop time ([`SampleClock::map`]) [ns].
    pub(super) t_ns: u64,
}

/// A drive backend's newest feedback, as the controller samples it.
#[derive(Debug, Clone, Copy)]
pub(super) struct FeedbackIn {
    pub(super) position: f64,
    pub(super) velocity: f64,
    /// The backend's stamp of it [ns].
    pub(super) rx_ns: u64,
}
