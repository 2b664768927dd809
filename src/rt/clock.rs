//! CLOCK_MONOTONIC in nanoseconds, absolute-deadline sleep, and the
//! [`Deadline`] grid with the overrun policy.
//!
//! Overrun policy: a tick that finishes after the *next* deadline is an
//! overrun. The missed grid points are skipped and the loop re-aligns to the
//! first grid point after the finish time; it never "catches up" with a burst
//! of back-to-back ticks (that would hammer the bus with stale commands).

use super::error::RtError;

const NS_PER_S: u64 = 1_000_000_000;

/// CLOCK_MONOTONIC now [ns].
#[inline]
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    debug_assert_eq!(rc, 0);
    ts.tv_sec as u64 * NS_PER_S + ts.tv_nsec as u64
}

/// Sleeps until CLOCK_MONOTONIC reaches `deadline_ns` (absolute; restarts on EINTR).
/// Returns at once if the deadline has passed.
#[inline]
pub fn sleep_until_ns(deadline_ns: u64) -> Result<(), RtError> {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / NS_PER_S) as libc::time_t,
        tv_nsec: (deadline_ns % NS_PER_S) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec with tv_nsec < 1e9; the remainder
        // pointer may be null with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        match rc {
            0 => return Ok(()),
            // Absolute deadline: re-issuing the same request is exact.
            libc::EINTR => continue,
            errno => return Err(RtError::Sleep { errno }),
        }
    }
}

/// Waits until `fd` is readable or CLOCK_MONOTONIC reaches `until_ns`
/// (absolute): `ppoll` with the remaining time, re-armed with the new
/// remainder after EINTR. `Ok(true)` readable (or in error/hang-up state, so
/// the next read reports it), `Ok(false)` deadline passed; `Err(errno)`.
/// A deadline in the past polls once without blocking.
pub fn poll_readable_until(fd: std::os::fd::RawFd, until_ns: u64) -> Result<bool, i32> {
    loop {
        let left = until_ns.saturating_sub(now_ns());
        let ts = libc::timespec {
            tv_sec: (left / NS_PER_S) as libc::time_t,
            tv_nsec: (left % NS_PER_S) as libc::c_long,
        };
        let mut pfd = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid pollfd, a valid timespec, no signal mask change (null).
        let rc = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
        match rc {
            0 => return Ok(false),
            n if n > 0 => return Ok(true),
            _ => {
                let errno = std::io::Error::last_os_error().raw_os_error().unwrap_or(0);
                if errno != libc::EINTR {
                    return Err(errno);
                }
            }
        }
    }
}

/// A fixed grid of absolute deadlines `first + k·period`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Deadline {
    next_ns: u64,
    period_ns: u64,
}

impl Deadline {
    /// A grid whose first deadline is `first_ns`. A zero period is treated as 1 ns.
    pub fn new(first_ns: u64, period_ns: u64) -> Self {
        Self {
            next_ns: first_ns,
            period_ns: period_ns.max(1),
        }
    }

    /// A grid whose first deadline is one period after now.
    pub fn start_now(period_ns: u64) -> Self {
        Self::new(now_ns() + period_ns, period_ns)
    }

    /// The deadline the loop sleeps until next [ns, CLOCK_MONOTONIC].
    #[inline]
    pub fn deadline_ns(&self) -> u64 {
        self.next_ns
    }

    /// The grid period [ns].
    #[inline]
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// Sleeps until [`Self::deadline_ns`].
    #[inline]
    pub fn sleep(&self) -> Result<(), RtError> {
        sleep_until_ns(self.next_ns)
    }

    /// Moves to the next deadline after a tick that finished at `finished_ns`.
    ///
    /// Returns the number of grid points skipped: 0 if the tick finished by
    /// the next deadline; otherwise (an overrun) the new deadline is the first
    /// grid point strictly after `finished_ns`, and the skipped count is ≥ 1.
    #[inline]
    pub fn advance(&mut self, finished_ns: u64) -> u64 {
        let next = self.next_ns + self.period_ns;
        if finished_ns <= next {
            self.next_ns = next;
            return 0;
        }
        let skipped = (finished_ns - next) / self.period_ns + 1;
        self.next_ns = next + skipped * self.period_ns;
        skipped
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn on_time_advances_one_period() {
        let mut d = Deadline::new(1_000, 100);
        assert_eq!(d.advance(1_050), 0);
        assert_eq!(d.deadline_ns(), 1_100);
        // Finishing exactly on the next deadline is not an overrun.
        assert_eq!(d.advance(1_200), 0);
        assert_eq!(d.deadline_ns(), 1_200);
    }

    #[test]
    fn overrun_skips_to_the_grid_after_finish() {
        let mut d = Deadline::new(1_000, 100);
        assert_eq!(d.advance(1_101), 1);
        assert_eq!(d.deadline_ns(), 1_200);
        assert_eq!(d.advance(1_550), 3);
        assert_eq!(d.deadline_ns(), 1_600);
    }

    proptest! {
        #[test]
        fn advance_stays_on_grid_and_in_future(
            first in 0u64..1 << 40, period in 1u64..10_000_000, late in 0u64..100_000_000
        ) {
            let mut d = Deadline::new(first, period);
            let finished = first + late;
            let skipped = d.advance(finished);
            let n = d.deadline_ns();
            prop_assert_eq!((n - first) % period, 0);
            prop_assert!(n >= finished);
            prop_assert!(n - finished <= period);
            prop_assert_eq!(n, first + (1 + skipped) * period);
            prop_assert_eq!(skipped > 0, finished > first + period);
        }
    }

    #[test]
    fn poll_times_out_at_the_deadline_and_sees_a_readable_fd() {
        let mut fds = [0; 2];
        // SAFETY: a valid array of two ints for pipe(2).
        assert_eq!(unsafe { libc::pipe(fds.as_mut_ptr()) }, 0);
        let t0 = now_ns();
        assert_eq!(poll_readable_until(fds[0], t0 + 2_000_000), Ok(false));
        assert!(now_ns() >= t0 + 2_000_000, "slept to the deadline");
        // SAFETY: writes one byte from a valid buffer to our pipe.
        assert_eq!(unsafe { libc::write(fds[1], [1u8].as_ptr().cast(), 1) }, 1);
        assert_eq!(
            poll_readable_until(fds[0], now_ns() + 1_000_000_000),
            Ok(true)
        );
        assert_eq!(
            poll_readable_until(fds[0], 0),
            Ok(true),
            "past deadline: one check"
        );
        // SAFETY: closing the two fds this test opened.
        unsafe {
            libc::close(fds[0]);
            libc::close(fds[1]);
        }
    }

    #[test]
    fn clock_is_monotonic_and_sleep_reaches_deadline() {
        let a = now_ns();
        let target = a + 200_000;
        sleep_until_ns(target).unwrap();
        let b = now_ns();
        assert!(b >= target);
        // A deadline in the past returns at once (no error).
        sleep_until_ns(a).unwrap();
    }
}
