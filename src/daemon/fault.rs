//! Fault codes: what the supervisor detected. Sent in `DaemonStatus.FaultCode`,
//! reported by the API, listed with cause and remedy in `docs/faults.md`.

use serde::Serialize;

/// A latched fault. The discriminant is the code on the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum FaultCode {
    /// No fingertip sensor frame within `can.sensor_timeout_ms`.
    SensorTimeout = 1,
    /// No drive feedback frame within `can.feedback_timeout_ms`.
    FeedbackTimeout = 2,
    /// The CAN controller went bus-off.
    BusOff = 3,
    /// More than `safety.e2e_error_threshold` bad frames in one window.
    E2eErrors = 4,
    /// A finger left its travel limits.
    TravelLimit = 5,
    /// A non-finite value appeared in the control path, or a command the bus cannot carry.
    NonFinite = 6,
    /// A drive reported a fault, overcurrent or its command watchdog.
    DriveFault = 7,
    /// A sensor reported an internal fault.
    SensorFault = 8,
    /// Emergency stop requested by a client.
    EStop = 9,
    /// A sensor's readings contradict the other measurements (stuck or
    /// drifting: `control::plausibility`), or a reading was implausible for
    /// longer than `control.plausibility.max_hold_ms` during a grasp.
    SensorImplausible = 10,
}

impl FaultCode {
    /// All codes, in order.
    pub const ALL: [FaultCode; 10] = [
        FaultCode::SensorTimeout,
        FaultCode::FeedbackTimeout,
        FaultCode::BusOff,
        FaultCode::E2eErrors,
        FaultCode::TravelLimit,
        FaultCode::NonFinite,
        FaultCode::DriveFault,
        FaultCode::SensorFault,
        FaultCode::EStop,
        FaultCode::SensorImplausible,
    ];

    /// How many codes there are (size of per-code tables).
    pub const COUNT: usize = Self::ALL.len();

    /// The code on the bus.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// The fault with bus code `code`, if any (0 is "no fault").
    pub fn from_code(code: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.code() == code)
    }

    /// Index into per-code counters.
    pub fn index(self) -> usize {
        self as usize - 1
    }

    /// Short machine name.
    pub fn name(self) -> &'static str {
        match self {
            FaultCode::SensorTimeout => "sensor_timeout",
            FaultCode::FeedbackTimeout => "feedback_timeout",
            FaultCode::BusOff => "bus_off",
            FaultCode::E2eErrors => "e2e_errors",
            FaultCode::TravelLimit => "travel_limit",
            FaultCode::NonFinite => "non_finite",
            FaultCode::DriveFault => "drive_fault",
            FaultCode::SensorFault => "sensor_fault",
            FaultCode::EStop => "estop",
            FaultCode::SensorImplausible => "sensor_implausible",
        }
    }
}

/// Serialises per-code counts as `{name: count}` in [`FaultCode::ALL`] order
/// (the API's `counters.faults`).
pub fn serialize_fault_counts<S: serde::Serializer>(
    counts: &[u64; FaultCode::COUNT],
    s: S,
) -> Result<S::Ok, S::Error> {
    use serde::ser::SerializeMap;
    let mut m = s.serialize_map(Some(FaultCode::COUNT))?;
    for c in FaultCode::ALL {
        m.serialize_entry(c.name(), &counts[c.index()])?;
    }
    m.end()
}

/// A fault with where and when it happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Fault {
    /// What.
    pub code: FaultCode,
    /// Finger index (0, 1) where it applies.
    pub finger: Option<u8>,
    /// Loop time of detection [ns].
    pub at_ns: u64,
}

/// The set of fault causes latched now, one bit per [`FaultCode::index`].
/// `Copy`, fixed size: the RT core keeps it without allocating.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
pub struct FaultSet(u32);

impl FaultSet {
    /// No cause.
    pub const EMPTY: FaultSet = FaultSet(0);

    fn bit(code: FaultCode) -> u32 {
        1 << code.index()
    }

    /// Whether `code` is in the set.
    pub fn contains(self, code: FaultCode) -> bool {
        self.0 & Self::bit(code) != 0
    }

    /// Adds `code`; true if it was not there yet.
    pub fn insert(&mut self, code: FaultCode) -> bool {
        let new = !self.contains(code);
        self.0 |= Self::bit(code);
        new
    }

    /// Removes `code`.
    pub fn remove(&mut self, code: FaultCode) {
        self.0 &= !Self::bit(code);
    }

    /// Whether no cause is set.
    pub fn is_empty(self) -> bool {
        self.0 == 0
    }

    /// Causes in both sets.
    pub fn intersection(self, other: FaultSet) -> FaultSet {
        FaultSet(self.0 & other.0)
    }

    /// The causes, in code order.
    pub fn iter(self) -> impl Iterator<Item = FaultCode> {
        FaultCode::ALL
            .into_iter()
            .filter(move |c| self.contains(*c))
    }

    /// The raw bits (bit `code.index()` per cause).
    pub fn bits(self) -> u32 {
        self.0
    }

    /// The set with these raw bits (unknown bits are kept, and ignored by [`FaultSet::iter`]).
    pub fn from_bits(bits: u32) -> Self {
        Self(bits)
    }
}

/// Most bad frames `safety.e2e_error_threshold` may ask for (the size of
/// [`E2eWindow`]'s ring).
pub const E2E_THRESHOLD_MAX: u32 = 64;

/// The E2E error rule, "at least `threshold` bad frames within `window`",
/// as a sliding window: a ring of the newest bad frames' times, so a burst
/// that straddles any instant counts whole. Fixed size, no allocation.
#[derive(Debug, Clone, Copy)]
pub struct E2eWindow {
    times: [u64; E2E_THRESHOLD_MAX as usize],
    threshold: usize,
    window_ns: u64,
    /// Ring: the next slot to write, and how many are filled.
    next: usize,
    len: usize,
    /// When the threshold was last reached within the window.
    tripped_ns: Option<u64>,
}

impl E2eWindow {
    /// `threshold` bad frames (1..=[`E2E_THRESHOLD_MAX`], clamped) within `window_ns`.
    pub fn new(threshold: u32, window_ns: u64) -> Self {
        Self {
            times: [0; E2E_THRESHOLD_MAX as usize],
            threshold: threshold.clamp(1, E2E_THRESHOLD_MAX) as usize,
            window_ns,
            next: 0,
            len: 0,
            tripped_ns: None,
        }
    }

    /// A bad frame at `now_ns`.
    pub fn record(&mut self, now_ns: u64) {
        self.times[self.next] = now_ns;
        self.next = (self.next + 1) % self.threshold;
        self.len = (self.len + 1).min(self.threshold);
        // The oldest of the newest `threshold` is the slot written next.
        let oldest = self.times[if self.len < self.threshold {
            0
        } else {
            self.next
        }];
        if self.len == self.threshold && now_ns.saturating_sub(oldest) <= self.window_ns {
            self.tripped_ns = Some(now_ns);
        }
    }

    /// The threshold was reached within the last window before `now_ns`:
    /// the condition is present (a clear is refused) until a whole window
    /// passed since.
    pub fn present(&self, now_ns: u64) -> bool {
        self.tripped_ns
            .is_some_and(|t| now_ns.saturating_sub(t) <= self.window_ns)
    }

    /// The threshold was reached at or after `t_ns` (the previous tick):
    /// a trip between two ticks latches also when the window is shorter
    /// than the gap.
    pub fn tripped_since(&self, t_ns: u64) -> bool {
        self.tripped_ns.is_some_and(|t| t >= t_ns)
    }

    /// Bad frames within the window before `now_ns` (of the newest
    /// `threshold`: the ring holds no more).
    #[cfg(test)]
    pub fn recent(&self, now_ns: u64) -> usize {
        self.times[..self.len]
            .iter()
            .filter(|&&t| now_ns.saturating_sub(t) <= self.window_ns)
            .count()
    }

    /// Forgets every bad frame (a clear that succeeded).
    pub fn reset(&mut self) {
        self.len = 0;
        self.next = 0;
        self.tripped_ns = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fault_set_keeps_every_cause() {
        let mut s = FaultSet::EMPTY;
        assert!(s.insert(FaultCode::SensorTimeout));
        assert!(s.insert(FaultCode::EStop));
        assert!(!s.insert(FaultCode::EStop));
        assert_eq!(
            s.iter().collect::<Vec<_>>(),
            [FaultCode::SensorTimeout, FaultCode::EStop]
        );
        s.remove(FaultCode::SensorTimeout);
        assert!(!s.contains(FaultCode::SensorTimeout) && s.contains(FaultCode::EStop));
        let mut only = FaultSet::EMPTY;
        only.insert(FaultCode::BusOff);
        assert!(s.intersection(only).is_empty());
        for c in FaultCode::ALL {
            assert!(c.index() < 32, "FaultSet holds 32 codes");
        }
    }

    #[test]
    fn the_e2e_window_slides() {
        const MS: u64 = 1_000_000;
        // 5 within 100 ms, at any offset: 0, then 4 at 99.x ms.
        let mut w = E2eWindow::new(5, 100 * MS);
        w.record(0);
        for k in 0..4 {
            w.record(99 * MS + k * 100_000);
        }
        assert!(w.present(100 * MS));
        // The fifth 100.1 ms after the first: four within the window only.
        let mut w = E2eWindow::new(5, 100 * MS);
        w.record(0);
        for k in 0..4 {
            w.record(100 * MS + 100_000 + k);
        }
        assert!(!w.present(101 * MS));
        assert_eq!(w.recent(101 * MS), 4);
        w.record(101 * MS);
        assert!(w.present(101 * MS));
        assert!(w.present(201 * MS));
        assert!(!w.present(201 * MS + 1), "a whole window after the trip");
        w.reset();
        assert_eq!(w.recent(201 * MS), 0);
        // A threshold of 1 and the largest one.
        let mut w = E2eWindow::new(1, MS);
        w.record(5);
        assert!(w.present(5));
        let mut w = E2eWindow::new(E2E_THRESHOLD_MAX, MS);
        for k in 0..u64::from(E2E_THRESHOLD_MAX) - 1 {
            w.record(k);
        }
        assert!(!w.present(100));
        w.record(100);
        assert!(w.present(100));
    }
}
