//! [`RtError`]: why the real-time runtime could not start or stopped.

use super::config::RtConfigError;

/// Linux capability that permits SCHED_FIFO regardless of `RLIMIT_RTPRIO`.
pub const CAP_SYS_NICE: u32 = 23;
/// Linux capability that permits `mlockall` regardless of `RLIMIT_MEMLOCK`.
pub const CAP_IPC_LOCK: u32 = 14;

/// A failure of the real-time runtime. OS errors are kept as `errno`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RtError {
    /// The configuration is out of range.
    #[error("invalid real-time configuration: {0}")]
    Config(#[from] RtConfigError),
    /// The kernel refused SCHED_FIFO (EPERM).
    #[error("{}", fifo_denied(*priority, *rlimit_rtprio, *cap_sys_nice))]
    FifoNotPermitted {
        /// Requested priority.
        priority: i32,
        /// Soft `RLIMIT_RTPRIO` of the process (`u64::MAX` = unlimited).
        rlimit_rtprio: u64,
        /// Whether CAP_SYS_NICE was in the effective set.
        cap_sys_nice: bool,
    },
    /// `pthread_setschedparam` failed for another reason.
    #[error("cannot set SCHED_FIFO priority {priority}: {}", os(*errno))]
    SetScheduler {
        /// Requested priority.
        priority: i32,
        /// OS error number.
        errno: i32,
    },
    /// `sched_setaffinity` failed (EINVAL: the CPU is not online / not in the cpuset).
    #[error("cannot pin the real-time thread to CPU {cpu}: {} (online CPUs: {online})", os(*errno))]
    Affinity {
        /// Requested CPU.
        cpu: usize,
        /// OS error number.
        errno: i32,
        /// CPUs the host reports as available.
        online: usize,
    },
    /// `mlockall` failed.
    #[error(
        "mlockall(MCL_CURRENT|MCL_FUTURE) failed: {}; needs CAP_IPC_LOCK or a large enough \
         RLIMIT_MEMLOCK (systemd LimitMEMLOCK=infinity)",
        os(*errno)
    )]
    LockMemory {
        /// OS error number.
        errno: i32,
    },
    /// `clock_nanosleep` failed with something other than EINTR.
    #[error("clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME) failed: {}", os(*errno))]
    Sleep {
        /// OS error number.
        errno: i32,
    },
    /// The loop thread could not be spawned.
    #[error("cannot spawn the real-time thread: {}", os(*errno))]
    Spawn {
        /// OS error number (0 if unknown).
        errno: i32,
    },
    /// The loop thread panicked (in the tick callback or during setup).
    #[error("the real-time thread panicked")]
    Panicked,
}

fn os(errno: i32) -> std::io::Error {
    std::io::Error::from_raw_os_error(errno)
}

fn fifo_denied(priority: i32, rlimit: u64, cap: bool) -> String {
    let limit = if rlimit == libc::RLIM_INFINITY {
        "unlimited".to_string()
    } else {
        rlimit.to_string()
    };
    if cap || rlimit >= priority as u64 {
        format!(
            "SCHED_FIFO priority {priority} refused (EPERM) although CAP_SYS_NICE or \
             RLIMIT_RTPRIO ({limit}) allow it: the cgroup has no real-time budget \
             (cgroup v1 cpu.rt_runtime_us = 0, e.g. inside a container)"
        )
    } else {
        format!(
            "SCHED_FIFO priority {priority} not permitted: needs CAP_SYS_NICE or an \
             RLIMIT_RTPRIO >= {priority} (systemd LimitRTPRIO=); RLIMIT_RTPRIO is {limit}"
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fifo_denied_names_capability_and_limit() {
        let e = RtError::FifoNotPermitted {
            priority: 80,
            rlimit_rtprio: 0,
            cap_sys_nice: false,
        };
        let s = e.to_string();
        assert!(s.contains("CAP_SYS_NICE"), "{s}");
        assert!(
            s.contains("RLIMIT_RTPRIO >= 80 (systemd LimitRTPRIO=)"),
            "{s}"
        );
        assert!(s.contains("RLIMIT_RTPRIO is 0"), "{s}");
        let e = RtError::FifoNotPermitted {
            priority: 80,
            rlimit_rtprio: 99,
            cap_sys_nice: false,
        };
        assert!(e.to_string().contains("cgroup"), "{e}");
    }

    #[test]
    fn os_errors_render_errno_text() {
        let e = RtError::LockMemory {
            errno: libc::ENOMEM,
        };
        assert!(e.to_string().contains("LimitMEMLOCK"), "{e}");
        let e = RtError::Affinity {
            cpu: 7,
            errno: libc::EINVAL,
            online: 2,
        };
        assert!(e.to_string().contains("CPU 7"), "{e}");
    }
}
