//! One test at a time within a suite (one test binary), for tests that must not run in
//! parallel: several real-time `proxgripd --sim` (two SCHED_FIFO loops each)
//! starve each other on 2 cores, and tracing's process-wide callsite and
//! max-level caches lose a capture subscriber's events to parallel tests.
//! `support::serial::serial()`.

/// Held for the whole test.
pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|p| p.into_inner())
}
