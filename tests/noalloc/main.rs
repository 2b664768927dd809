//! The no-allocation suite: the hot paths (CAN codec, RT machinery, drive
//! backends, the daemon's loop body) run under one counting global
//! allocator and must not touch it.
//!
//! Counting is per thread and only between `alloc_count::start` and `stop`,
//! so the harness's threads and the parallel tests of this binary do not
//! disturb each other.

use proxgrip::rt::alloc_count::CountingAllocator;

#[global_allocator]
static ALLOC: CountingAllocator = CountingAllocator;

#[path = "../support/mod.rs"]
mod support;

mod can_noalloc;
mod daemon_no_alloc;
mod drive_no_alloc;
mod rt_no_alloc;
