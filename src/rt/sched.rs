//! Scheduling helpers for the *current thread*: SCHED_FIFO, CPU affinity,
//! memory locking, stack pre-faulting, and [`apply_current_thread`] which
//! applies an [`RtConfig`] with the `require_realtime` policy.

use super::config::RtConfig;
use super::error::{RtError, CAP_SYS_NICE};
use std::sync::atomic::{AtomicBool, Ordering};

/// Why SCHED_FIFO at a priority is (or is not) expected to be permitted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RtPermission {
    /// CAP_SYS_NICE is in the effective capability set (e.g. root).
    CapSysNice,
    /// `RLIMIT_RTPRIO` (soft) is at least the priority.
    Rlimit {
        /// The soft limit.
        rlimit_rtprio: u64,
    },
    /// Neither: `pthread_setschedparam` would fail with EPERM.
    Denied {
        /// The soft limit (below the priority).
        rlimit_rtprio: u64,
    },
}

impl RtPermission {
    /// Whether the kernel should accept the request (a cgroup without RT budget
    /// can still refuse; [`set_current_thread_fifo`] reports that case).
    pub fn is_permitted(self) -> bool {
        !matches!(self, RtPermission::Denied { .. })
    }
}

/// The scheduling policy of a thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SchedPolicy {
    /// SCHED_OTHER (normal, CFS/EEVDF).
    Other,
    /// SCHED_FIFO.
    Fifo,
    /// SCHED_RR.
    RoundRobin,
    /// Anything else (batch, idle, deadline), by its raw number.
    Raw(i32),
}

/// What [`apply_current_thread`] actually achieved.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RtApplied {
    /// SCHED_FIFO priority now in effect, `None` if running at normal priority.
    pub fifo_priority: Option<i32>,
    /// CPU the thread is pinned to.
    pub cpu: Option<usize>,
    /// Whether `mlockall` succeeded.
    pub memory_locked: bool,
    /// Stack bytes pre-faulted.
    pub stack_prefaulted: usize,
    /// The `/dev/cpu_dma_latency` request held while the thread runs [µs].
    pub cpu_dma_latency_us: Option<u32>,
}

/// An open `/dev/cpu_dma_latency` request: the kernel keeps the CPUs out of
/// idle states slower to leave than the value while the file is open, and
/// drops the request when it closes (Documentation/power/pm_qos_interface).
#[derive(Debug)]
pub struct DmaLatencyRequest {
    _file: std::fs::File,
    /// The latency requested [µs].
    pub us: u32,
}

/// Opens `/dev/cpu_dma_latency` and writes `us` (a native 32-bit integer).
pub fn request_cpu_dma_latency(us: u32) -> std::io::Result<DmaLatencyRequest> {
    use std::io::Write;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency")?;
    f.write_all(&(us.min(i32::MAX as u32) as i32).to_ne_bytes())?;
    Ok(DmaLatencyRequest { _file: f, us })
}

static WARNED_DMA: AtomicBool = AtomicBool::new(false);

/// [`request_cpu_dma_latency`] for `cfg.cpu_dma_latency_us` (none for -1);
/// a refusal is warned once and not an error: it is a latency aid, not a
/// safety requirement.
pub fn hold_cpu_dma_latency(cfg: &RtConfig) -> Option<DmaLatencyRequest> {
    let us = u32::try_from(cfg.cpu_dma_latency_us).ok()?;
    match request_cpu_dma_latency(us) {
        Ok(r) => Some(r),
        Err(e) => {
            if !WARNED_DMA.swap(true, Ordering::Relaxed) {
                tracing::warn!(error = %e, us,
                    "cannot hold /dev/cpu_dma_latency (needs root): deep idle states stay allowed, wake-ups are slower");
            }
            None
        }
    }
}

/// Whether SCHED_FIFO at `priority` is permitted for this process, from its
/// effective capabilities and `RLIMIT_RTPRIO`.
pub fn realtime_permission(priority: i32) -> RtPermission {
    let rlimit_rtprio = rlimit_rtprio();
    if has_capability(CAP_SYS_NICE) {
        RtPermission::CapSysNice
    } else if priority >= 0 && rlimit_rtprio >= priority as u64 {
        RtPermission::Rlimit { rlimit_rtprio }
    } else {
        RtPermission::Denied { rlimit_rtprio }
    }
}

/// Soft `RLIMIT_RTPRIO` (`RLIM_INFINITY` as `u64::MAX`); 0 if unreadable.
pub fn rlimit_rtprio() -> u64 {
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: `lim` is a valid, writable rlimit struct.
    let rc = unsafe { libc::getrlimit(libc::RLIMIT_RTPRIO, &mut lim) };
    if rc == 0 {
        lim.rlim_cur
    } else {
        0
    }
}

/// Whether capability `cap` is in this thread's effective set (`/proc/thread-self/status`).
pub fn has_capability(cap: u32) -> bool {
    let Ok(status) = std::fs::read_to_string("/proc/thread-self/status") else {
        return false;
    };
    status
        .lines()
        .find_map(|l| l.strip_prefix("CapEff:"))
        .and_then(|hex| u64::from_str_radix(hex.trim(), 16).ok())
        .is_some_and(|mask| cap < 64 && mask & (1 << cap) != 0)
}

/// Sets SCHED_FIFO at `priority` on the calling thread only (other threads of
/// the process keep their policy).
pub fn set_current_thread_fifo(priority: i32) -> Result<(), RtError> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: pthread_self() is the live calling thread; `param` is a valid sched_param.
    let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    match rc {
        0 => Ok(()),
        libc::EPERM => Err(RtError::FifoNotPermitted {
            priority,
            rlimit_rtprio: rlimit_rtprio(),
            cap_sys_nice: has_capability(CAP_SYS_NICE),
        }),
        errno => Err(RtError::SetScheduler { priority, errno }),
    }
}

/// Policy and priority of the calling thread.
pub fn current_thread_scheduler() -> (SchedPolicy, i32) {
    let mut policy = 0;
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: pthread_self() is the live calling thread; both out-pointers are valid.
    let rc = unsafe { libc::pthread_getschedparam(libc::pthread_self(), &mut policy, &mut param) };
    if rc != 0 {
        return (SchedPolicy::Raw(-1), 0);
    }
    let p = match policy {
        libc::SCHED_OTHER => SchedPolicy::Other,
        libc::SCHED_FIFO => SchedPolicy::Fifo,
        libc::SCHED_RR => SchedPolicy::RoundRobin,
        other => SchedPolicy::Raw(other),
    };
    (p, param.sched_priority)
}

/// The lowest CPU other than `busy` that the calling thread may run on, if
/// there is one: where to put a helper (the in-process simulated gripper)
/// that must not share the real-time loop's CPU.
pub fn other_cpu(busy: usize) -> Option<usize> {
    // SAFETY: cpu_set_t is plain bits; all-zero is the empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: pid 0 = the calling thread; `set` is valid for its full size.
    let rc =
        unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
    if rc != 0 {
        return None;
    }
    // SAFETY: every index is below CPU_SETSIZE; CPU_ISSET only reads the set.
    (0..libc::CPU_SETSIZE as usize).find(|&c| c != busy && unsafe { libc::CPU_ISSET(c, &set) })
}

/// Pins the calling thread to `cpu`.
pub fn pin_current_thread(cpu: usize) -> Result<(), RtError> {
    let online = std::thread::available_parallelism().map_or(0, |n| n.get());
    if cpu >= libc::CPU_SETSIZE as usize {
        return Err(RtError::Affinity {
            cpu,
            errno: libc::EINVAL,
            online,
        });
    }
    // SAFETY: cpu_set_t is plain bits; all-zero is the empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: `cpu` < CPU_SETSIZE was checked above, so the bit index is in range.
    unsafe { libc::CPU_SET(cpu, &mut set) };
    // SAFETY: pid 0 = the calling thread; `set` is valid for its full size.
    let rc = unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
    if rc == 0 {
        Ok(())
    } else {
        Err(RtError::Affinity {
            cpu,
            errno: errno(),
            online,
        })
    }
}

/// `mlockall(MCL_CURRENT | MCL_FUTURE)`: process-wide, pins every present and
/// future page in RAM so the loop takes no major page faults.
pub fn lock_memory() -> Result<(), RtError> {
    // SAFETY: mlockall takes only flags and has no memory-safety preconditions.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if rc == 0 {
        Ok(())
    } else {
        Err(RtError::LockMemory { errno: errno() })
    }
}

const PAGE: usize = 4096;

/// Touches `bytes` of the calling thread's stack below the current frame so
/// those pages are mapped before the loop runs. The thread's stack must be
/// larger than `bytes` plus what the caller already uses.
pub fn prefault_stack(bytes: usize) {
    if bytes > 0 {
        touch_stack(bytes.div_ceil(PAGE));
    }
}

#[inline(never)]
fn touch_stack(pages: usize) {
    let mut page = [0u8; PAGE];
    std::hint::black_box(&mut page);
    if pages > 1 {
        touch_stack(pages - 1);
    }
    // Using the frame after the call keeps it from becoming a tail call.
    std::hint::black_box(&page);
}

fn errno() -> i32 {
    std::io::Error::last_os_error().raw_os_error().unwrap_or(0)
}

static WARNED_FIFO: AtomicBool = AtomicBool::new(false);
static WARNED_MLOCK: AtomicBool = AtomicBool::new(false);

fn warn_once(flag: &AtomicBool, err: &RtError) {
    if !flag.swap(true, Ordering::Relaxed) {
        tracing::warn!(
            "real-time not available, continuing without it (rt.require_realtime = false): {err}"
        );
    }
}

/// Signals the RT thread never takes: the termination signals and the
/// daemon's SIGUSR1 e-stop trigger. Process-directed signals go to a thread
/// that does not block them, so their handlers (and a default action's
/// exit path) never run on, or interrupt, the loop thread.
pub const BLOCKED_SIGNALS: [libc::c_int; 6] = [
    libc::SIGTERM,
    libc::SIGINT,
    libc::SIGHUP,
    libc::SIGQUIT,
    libc::SIGUSR1,
    libc::SIGUSR2,
];

/// Blocks [`BLOCKED_SIGNALS`] on the calling thread (`pthread_sigmask`).
pub fn block_signals_on_current_thread() {
    // SAFETY: `set` is a plain sigset_t initialised by sigemptyset before use;
    // pthread_sigmask changes only the calling thread's mask and accepts a
    // null old-set pointer.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        for sig in BLOCKED_SIGNALS {
            libc::sigaddset(&mut set, sig);
        }
        let rc = libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut());
        debug_assert_eq!(rc, 0);
    }
}

/// Whether `sig` is blocked on the calling thread.
pub fn signal_blocked_on_current_thread(sig: libc::c_int) -> bool {
    // SAFETY: querying the mask (null new set) writes only into `old`, a
    // plain sigset_t; sigismember reads it.
    unsafe {
        let mut old: libc::sigset_t = std::mem::zeroed();
        libc::pthread_sigmask(libc::SIG_BLOCK, std::ptr::null(), &mut old);
        libc::sigismember(&old, sig) == 1
    }
}

/// Applies `cfg` to the calling thread, in this order: CPU affinity,
/// `mlockall`, stack pre-fault, SCHED_FIFO.
///
/// Policy: if SCHED_FIFO or `mlockall` is refused and `cfg.require_realtime`
/// is true, returns the typed error; if false, warns once per process
/// (tracing) and continues at normal priority / unlocked. A failing explicit
/// `cpu` is always an error.
pub fn apply_current_thread(cfg: &RtConfig) -> Result<RtApplied, RtError> {
    cfg.validate()?;
    let mut applied = RtApplied::default();
    if let Some(cpu) = cfg.cpu {
        pin_current_thread(cpu)?;
        applied.cpu = Some(cpu);
    }
    if cfg.lock_memory {
        match lock_memory() {
            Ok(()) => applied.memory_locked = true,
            Err(e) if !cfg.require_realtime => warn_once(&WARNED_MLOCK, &e),
            Err(e) => return Err(e),
        }
    }
    prefault_stack(cfg.prefault_stack_bytes);
    applied.stack_prefaulted = cfg.prefault_stack_bytes;
    match set_current_thread_fifo(cfg.priority) {
        Ok(()) => applied.fifo_priority = Some(cfg.priority),
        Err(e @ RtError::FifoNotPermitted { .. }) if !cfg.require_realtime => {
            warn_once(&WARNED_FIFO, &e)
        }
        Err(e) => return Err(e),
    }
    Ok(applied)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn permission_report_matches_capability() {
        let p = realtime_permission(10);
        if has_capability(CAP_SYS_NICE) {
            assert_eq!(p, RtPermission::CapSysNice);
        }
        assert_eq!(p.is_permitted(), !matches!(p, RtPermission::Denied { .. }));
    }

    #[test]
    fn a_held_dma_latency_request_is_in_effect_until_dropped() {
        use std::io::Read;
        let Ok(r) = request_cpu_dma_latency(0) else {
            eprintln!("SKIPPED: /dev/cpu_dma_latency not writable (not root)");
            return;
        };
        let mut cur = [0u8; 4];
        let mut f = std::fs::File::open("/dev/cpu_dma_latency").unwrap();
        f.read_exact(&mut cur).unwrap();
        assert_eq!(
            i32::from_ne_bytes(cur),
            0,
            "the system-wide target is ours (0 is the floor)"
        );
        assert_eq!(r.us, 0);
        let off = RtConfig {
            cpu_dma_latency_us: -1,
            ..RtConfig::default()
        };
        assert!(hold_cpu_dma_latency(&off).is_none(), "-1 leaves it alone");
    }

    #[test]
    fn fifo_is_per_thread() {
        let main_before = current_thread_scheduler();
        let (res, inside) = std::thread::spawn(|| {
            let r = set_current_thread_fifo(5);
            (r, current_thread_scheduler())
        })
        .join()
        .unwrap();
        match res {
            Ok(()) => assert_eq!(inside, (SchedPolicy::Fifo, 5)),
            Err(e) => assert!(matches!(e, RtError::FifoNotPermitted { .. }), "{e}"),
        }
        // The test thread is untouched.
        assert_eq!(current_thread_scheduler(), main_before);
    }

    #[test]
    fn invalid_cpu_and_priority_are_errors() {
        std::thread::spawn(|| {
            assert!(matches!(
                pin_current_thread(100_000),
                Err(RtError::Affinity { .. })
            ));
            assert!(matches!(
                set_current_thread_fifo(1000),
                Err(RtError::SetScheduler { .. } | RtError::FifoNotPermitted { .. })
            ));
        })
        .join()
        .unwrap();
    }

    #[test]
    fn prefault_runs() {
        std::thread::spawn(|| prefault_stack(256 << 10))
            .join()
            .unwrap();
    }
}
