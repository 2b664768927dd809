//! [`RtConfig`]: the `[rt]` section of the daemon's TOML.

use crate::config::check::Violation;
use serde::{Deserialize, Serialize};

/// Highest SCHED_FIFO priority on Linux (`sched_get_priority_max(SCHED_FIFO)`).
pub const MAX_FIFO_PRIORITY: i32 = 99;
/// Shortest accepted loop period [ns] (20 kHz); below that the bookkeeping dominates.
pub const MIN_PERIOD_NS: u64 = 50_000;
/// Longest accepted loop period [ns].
pub const MAX_PERIOD_NS: u64 = 1_000_000_000;
/// Largest accepted stack pre-fault [bytes].
pub const MAX_PREFAULT_STACK_BYTES: usize = 8 << 20;

/// Real-time settings of the control-loop thread.
///
/// Applies to the loop thread only: SCHED_FIFO and the CPU affinity are set on
/// that thread, never on the process. `mlockall` is process-wide by nature.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RtConfig {
    /// SCHED_FIFO priority of the loop thread, 1..=99.
    pub priority: i32,
    /// CPU to pin the loop thread to (ideally an `isolcpus=` core); `None` = no pinning.
    pub cpu: Option<usize>,
    /// Loop period [ns]; 1 ms = 1 kHz.
    pub period_ns: u64,
    /// If SCHED_FIFO or `mlockall` is not permitted: `true` = refuse to start
    /// (typed error naming the missing capability), `false` = warn once and
    /// run at normal priority.
    pub require_realtime: bool,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)` before the loop starts.
    pub lock_memory: bool,
    /// Bytes of the loop thread's stack touched before the loop starts, so
    /// the first ticks take no page faults.
    pub prefault_stack_bytes: usize,
    /// Held in `/dev/cpu_dma_latency` while the loop thread runs [µs]: the
    /// CPUs enter no idle state that takes longer to leave (0: none but
    /// polling; what cyclictest holds for itself). -1: leave the system's
    /// setting alone. Not permitted (not root): warned once, not an error.
    pub cpu_dma_latency_us: i32,
}

impl Default for RtConfig {
    fn default() -> Self {
        Self {
            priority: 80,
            cpu: None,
            period_ns: 1_000_000,
            require_realtime: true,
            lock_memory: true,
            prefault_stack_bytes: 256 << 10,
            cpu_dma_latency_us: 0,
        }
    }
}

/// A value of [`RtConfig`] outside its allowed range (`rt.*`).
pub type RtConfigError = Violation;

impl RtConfig {
    /// Range-checks every field; reports the first violation.
    pub fn validate(&self) -> Result<(), RtConfigError> {
        let fail = |key: &str, value: String, allowed| Err(Violation::new(key, value, allowed));
        if !(1..=MAX_FIFO_PRIORITY).contains(&self.priority) {
            return fail("rt.priority", self.priority.to_string(), "in 1..=99");
        }
        if let Some(cpu) = self.cpu {
            if cpu >= libc::CPU_SETSIZE as usize {
                return fail(
                    "rt.cpu",
                    cpu.to_string(),
                    "a CPU index below CPU_SETSIZE (1024)",
                );
            }
        }
        if !(MIN_PERIOD_NS..=MAX_PERIOD_NS).contains(&self.period_ns) {
            return fail(
                "rt.period_ns",
                self.period_ns.to_string(),
                "in 50000..=1000000000 (50 µs .. 1 s)",
            );
        }
        if self.prefault_stack_bytes > MAX_PREFAULT_STACK_BYTES {
            return fail(
                "rt.prefault_stack_bytes",
                self.prefault_stack_bytes.to_string(),
                "at most 8388608 (8 MiB)",
            );
        }
        if self.cpu_dma_latency_us < -1 {
            return fail(
                "rt.cpu_dma_latency_us",
                self.cpu_dma_latency_us.to_string(),
                "-1 (leave alone) or a latency >= 0 µs",
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_valid_1khz_prio80() {
        let c = RtConfig::default();
        c.validate().unwrap();
        assert_eq!(c.priority, 80);
        assert_eq!(c.period_ns, 1_000_000);
        assert!(c.require_realtime);
    }

    #[test]
    fn empty_toml_is_default_and_unknown_keys_fail() {
        let c: RtConfig = toml::from_str("").unwrap();
        assert_eq!(c, RtConfig::default());
        let c: RtConfig = toml::from_str("priority = 50\ncpu = 1").unwrap();
        assert_eq!((c.priority, c.cpu), (50, Some(1)));
        assert!(toml::from_str::<RtConfig>("prio = 50").is_err());
    }

    #[test]
    fn validate_names_the_key() {
        let mut c = RtConfig {
            priority: 0,
            ..RtConfig::default()
        };
        assert_eq!(c.validate().unwrap_err().key, "rt.priority");
        c.priority = 100;
        assert!(c.validate().is_err());
        c.priority = 80;
        c.period_ns = 1_000;
        assert_eq!(c.validate().unwrap_err().key, "rt.period_ns");
        c.period_ns = 1_000_000;
        c.cpu = Some(5000);
        assert_eq!(c.validate().unwrap_err().key, "rt.cpu");
        c.cpu = None;
        c.prefault_stack_bytes = 1 << 30;
        assert_eq!(c.validate().unwrap_err().key, "rt.prefault_stack_bytes");
    }
}
