//! The daemon suite: the core in virtual time, the SYNC cycle, the latch
//! file, the runtime around the core and the real-time loop.

#[path = "../support/mod.rs"]
mod support;

mod daemon_core;
mod daemon_cycle;
mod daemon_latch;
mod daemon_runtime;
mod rt_loop;
