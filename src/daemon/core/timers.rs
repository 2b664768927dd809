//! The core's timer table: every timeout it supervises, as deadlines in loop
//! time, converted from the configuration once.
//!
//! A deadline is the first loop time [ns] at which its timer has run out:
//! the tick at or after it acts. `None` means not pending. A deadline that
//! has passed but whose condition persists (a silent sensor) stays, so
//! [`Timers::next_deadline`] may lie in the past: the work is due now.

use crate::config::Config;

/// Durations from the configuration [ns].
#[derive(Debug, Clone, Copy)]
pub(super) struct Timeouts {
    /// `can.sensor_timeout_ms`.
    pub(super) sensor: u64,
    /// `can.feedback_timeout_ms`.
    feedback: u64,
    /// `can.status_period_ms`.
    status_period: u64,
    /// `safety.drive_enable_timeout_ms`: the post-clear grace of backend faults.
    drive_enable: u64,
    /// `safety.approach_timeout_ms`; `None` when 0 (no timeout).
    approach: Option<u64>,
    /// `safety.settle_time_ms`.
    settle: u64,
}

/// Milliseconds of the configuration in ns, truncated: the one conversion
/// of the core's durations.
pub(super) fn ms(v: f64) -> u64 {
    (v * 1e6) as u64
}

impl Timeouts {
    fn from_config(cfg: &Config) -> Self {
        Self {
            sensor: ms(cfg.can.sensor_timeout_ms),
            feedback: ms(cfg.can.feedback_timeout_ms),
            status_period: ms(cfg.can.status_period_ms),
            drive_enable: ms(cfg.safety.drive_enable_timeout_ms),
            approach: (cfg.safety.approach_timeout_ms > 0.0)
                .then(|| ms(cfg.safety.approach_timeout_ms)),
            settle: ms(cfg.safety.settle_time_ms),
        }
    }
}

/// Every deadline of the core, one table ([`Timers::next_deadline`]).
///
/// The supervision timeouts ("no frame for longer than T") run out one ns
/// after `stamp + T`: a frame exactly T old is still in time.
#[derive(Debug, Clone, Copy)]
pub(super) struct Timers {
    pub(super) timeouts: Timeouts,
    /// Per finger: the sensor stream times out (newest accepted sample + timeout).
    sensor: [Option<u64>; 2],
    /// Per finger: the drive feedback times out (its stamp + timeout).
    feedback: [Option<u64>; 2],
    /// The next `Status` heartbeat is due (0: at the first tick).
    status: u64,
    /// A grasp without contact gives up (`safety.approach_timeout_ms`).
    approach: Option<u64>,
    /// The fingers, still since then, count as holding (`safety.settle_time_ms`).
    settle: Option<u64>,
    /// After a clear, backend faults count again (`DriveSet::fault_reset_grace`).
    reset_grace: Option<u64>,
}

/// A receive stamp of 0 means "none" (a transport without timestamps, a
/// backend that has heard nothing yet).
pub(super) fn stamp(t_ns: u64) -> Option<u64> {
    (t_ns != 0).then_some(t_ns)
}

impl Timers {
    pub(super) fn new(cfg: &Config) -> Self {
        Self {
            timeouts: Timeouts::from_config(cfg),
            sensor: [None; 2],
            feedback: [None; 2],
            status: 0,
            approach: None,
            settle: None,
            reset_grace: None,
        }
    }

    /// The earliest pending deadline [ns], `None` when nothing is pending:
    /// the latest loop time of the next tick that has work beyond the
    /// control step. A past value means due now.
    pub(super) fn next_deadline(&self) -> Option<u64> {
        let all = [
            Some(self.status),
            self.approach,
            self.settle,
            self.reset_grace,
        ];
        all.into_iter()
            .chain(self.sensor)
            .chain(self.feedback)
            .flatten()
            .min()
    }

    /// Finger j's sensor sample received at `rx_ns` was accepted.
    pub(super) fn sensor_heard(&mut self, j: usize, rx_ns: u64) {
        self.sensor[j] = Some(after(rx_ns, self.timeouts.sensor));
    }

    /// Finger j's drive feedback now carries `stamp_ns` (`None`: no feedback).
    pub(super) fn feedback_heard(&mut self, j: usize, stamp_ns: Option<u64>) {
        self.feedback[j] = stamp_ns.map(|t| after(t, self.timeouts.feedback));
    }

    pub(super) fn sensor_expired(&self, j: usize, now_ns: u64) -> bool {
        due(self.sensor[j], now_ns)
    }

    pub(super) fn feedback_expired(&self, j: usize, now_ns: u64) -> bool {
        due(self.feedback[j], now_ns)
    }

    /// Whether a `Status` is due at `now_ns`; if so the next one is scheduled.
    pub(super) fn status_due(&mut self, now_ns: u64) -> bool {
        let due = now_ns >= self.status;
        if due {
            self.status = now_ns.saturating_add(self.timeouts.status_period);
        }
        due
    }

    /// A grasp started at `now_ns`: the approach timeout runs, no settling yet.
    pub(super) fn grasp_started(&mut self, now_ns: u64) {
        self.approach = self.timeouts.approach.map(|t| after(now_ns, t));
        self.settle = None;
    }

    /// The grasp's approach and settling timers stop (contact, release,
    /// stop, fault).
    pub(super) fn grasp_ended(&mut self) {
        self.approach = None;
        self.settle = None;
    }

    /// Contact: the approach timeout no longer applies.
    pub(super) fn contact(&mut self) {
        self.approach = None;
    }

    pub(super) fn approach_expired(&self, now_ns: u64) -> bool {
        due(self.approach, now_ns)
    }

    /// Settling at `now_ns`: `still` whether the fingers are still. True
    /// once they were still for the settle time; moving restarts it.
    pub(super) fn settled(&mut self, now_ns: u64, still: bool) -> bool {
        match (still, self.settle) {
            (false, _) => self.settle = None,
            (true, None) => self.settle = Some(now_ns.saturating_add(self.timeouts.settle)),
            (true, Some(t)) => {
                if now_ns >= t {
                    self.settle = None;
                    return true;
                }
            }
        }
        false
    }

    /// A clear at `now_ns` gives backend faults the post-clear grace.
    pub(super) fn start_reset_grace(&mut self, now_ns: u64) {
        self.reset_grace = Some(after(now_ns, self.timeouts.drive_enable));
    }

    /// Whether the post-clear grace still runs at `now_ns`; drops it once
    /// it has run out.
    pub(super) fn reset_grace(&mut self, now_ns: u64) -> bool {
        if due(self.reset_grace, now_ns) {
            self.reset_grace = None;
        }
        self.reset_grace.is_some()
    }
}

/// Whether `deadline` is pending and has been reached at `now_ns`.
fn due(deadline: Option<u64>, now_ns: u64) -> bool {
    deadline.is_some_and(|t| now_ns >= t)
}

/// The first instant a timeout `t` started at `stamp_ns` has run out: one
/// ns after `stamp + t`, saturating (a timeout too long to fit never runs
/// out instead of wrapping to "now").
fn after(stamp_ns: u64, t: u64) -> u64 {
    stamp_ns.saturating_add(t).saturating_add(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each timeout runs out one ns after stamp + T; the table reports the
    /// earliest pending deadline.
    #[test]
    fn next_deadline_is_the_earliest_pending_one() {
        let mut t = Timers::new(&Config::default());
        assert_eq!(t.next_deadline(), Some(0), "the first status at once");
        assert!(t.status_due(10));
        let status = 10 + t.timeouts.status_period;
        assert_eq!(t.next_deadline(), Some(status));
        t.sensor_heard(1, 20);
        let sensor = 20 + t.timeouts.sensor + 1;
        assert_eq!(t.next_deadline(), Some(status.min(sensor)));
        assert!(!t.sensor_expired(1, sensor - 1) && t.sensor_expired(1, sensor));
        assert!(!t.sensor_expired(0, u64::MAX), "never heard: not pending");
        t.grasp_started(30);
        assert!(t.approach.is_some());
        t.grasp_ended();
        assert_eq!(t.approach, None);
        t.start_reset_grace(40);
        let end = 40 + t.timeouts.drive_enable + 1;
        assert!(t.reset_grace(end - 1) && !t.reset_grace(end));
        assert_eq!(t.reset_grace, None, "dropped once run out");
    }

    /// A timeout too long for the ns clock never runs out (it saturates
    /// instead of wrapping to "now"): approach and settle accept any finite
    /// value.
    #[test]
    fn a_huge_timeout_never_runs_out() {
        let mut cfg = Config::default();
        cfg.safety.approach_timeout_ms = 1e300;
        cfg.safety.settle_time_ms = 1e300;
        let mut t = Timers::new(&cfg);
        let now = 5_000_000_000;
        t.grasp_started(now);
        assert_eq!(t.approach, Some(u64::MAX));
        assert!(!t.approach_expired(now + 1));
        assert!(!t.settled(now, true) && !t.settled(now + 1_000_000_000, true));
        t.sensor_heard(0, u64::MAX);
        assert_eq!(t.sensor[0], Some(u64::MAX));
        t.start_reset_grace(u64::MAX - 1);
        assert!(t.reset_grace(u64::MAX - 1));
    }
}
