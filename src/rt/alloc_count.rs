//! A counting global allocator for tests that assert "no allocation in
//! steady state".
//!
//! Counting is per thread and off by default: [`start`] enables it on the
//! calling thread (and zeroes its counters), [`stop`] disables it and returns
//! what that thread allocated in between. Other threads (the test harness,
//! parallel tests) are never counted. All state is const-initialised
//! thread-locals without destructors, so the allocator never allocates itself.
//!
//! ```ignore
//! #[global_allocator]
//! static ALLOC: proxgrip::rt::alloc_count::CountingAllocator =
//!     proxgrip::rt::alloc_count::CountingAllocator;
//!
//! let ((), n) = proxgrip::rt::alloc_count::measure(|| hist.record(42));
//! assert_eq!(n.allocs, 0);
//! ```

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// [`System`] plus per-thread counters. Install with `#[global_allocator]`.
#[derive(Debug, Default, Clone, Copy)]
pub struct CountingAllocator;

/// What one thread allocated while counting was on.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AllocStats {
    /// `alloc`, `alloc_zeroed` and `realloc` calls.
    pub allocs: u64,
    /// `dealloc` calls.
    pub deallocs: u64,
    /// Bytes requested by the counted `allocs`.
    pub bytes: u64,
}

thread_local! {
    static ENABLED: Cell<bool> = const { Cell::new(false) };
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
    static DEALLOCS: Cell<u64> = const { Cell::new(0) };
    static BYTES: Cell<u64> = const { Cell::new(0) };
}

#[inline]
fn enabled() -> bool {
    ENABLED.try_with(Cell::get).unwrap_or(false)
}

#[inline]
fn bump(counter: &'static std::thread::LocalKey<Cell<u64>>, by: u64) {
    let _ = counter.try_with(|c| c.set(c.get().wrapping_add(by)));
}

#[inline]
fn note_alloc(size: usize) {
    if enabled() {
        bump(&ALLOCS, 1);
        bump(&BYTES, size as u64);
    }
}

// SAFETY: every method forwards its arguments unchanged to `System`, which
// upholds the GlobalAlloc contract; the counting touches only thread-locals.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note_alloc(layout.size());
        // SAFETY: same contract as our caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note_alloc(layout.size());
        // SAFETY: same contract as our caller's.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if enabled() {
            bump(&DEALLOCS, 1);
        }
        // SAFETY: same contract as our caller's.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note_alloc(new_size);
        // SAFETY: same contract as our caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Zeroes this thread's counters and starts counting on it.
pub fn start() {
    let _ = ALLOCS.try_with(|c| c.set(0));
    let _ = DEALLOCS.try_with(|c| c.set(0));
    let _ = BYTES.try_with(|c| c.set(0));
    let _ = ENABLED.try_with(|c| c.set(true));
}

/// This thread's counts since [`start`] (counting continues).
pub fn snapshot() -> AllocStats {
    AllocStats {
        allocs: ALLOCS.try_with(Cell::get).unwrap_or(0),
        deallocs: DEALLOCS.try_with(Cell::get).unwrap_or(0),
        bytes: BYTES.try_with(Cell::get).unwrap_or(0),
    }
}

/// Stops counting on this thread and returns its counts since [`start`].
pub fn stop() -> AllocStats {
    let _ = ENABLED.try_with(|c| c.set(false));
    snapshot()
}

/// Runs `f` with counting on and returns its result and what it allocated on
/// this thread. Not reentrant.
pub fn measure<R>(f: impl FnOnce() -> R) -> (R, AllocStats) {
    start();
    let r = f();
    (r, stop())
}

/// Whether a [`CountingAllocator`] is the global allocator (probes with one
/// boxed value). Without it every count stays 0, so tests should check this.
pub fn is_installed() -> bool {
    let ((), n) = measure(|| drop(std::hint::black_box(Box::new(0u64))));
    n.allocs > 0
}
