//! The hardware-in-the-loop suite: one test binary (`cargo test --test
//! hil`), one module per area, every test on a real (virtual) CAN bus. Plain
//! `cargo test` lists the bus tests as ignored (they need vcan0);
//! `tests/hil/run-suite` runs them where vcan0 exists, natively or in a
//! throw-away QEMU guest (docs/hil.md). Run without vcan0 anyway, a test
//! fails, never passes.
//!
//! - [`daemon`]: `proxgripd` and `proxgrip-sim run` as processes, driven
//!   through the bus, the simulator's control socket and `proxgripctl`.
//! - [`inproc`]: the same scenarios with the daemon runtime in this process.
//! - [`cia402`], [`mit`]: the drive protocols end to end.
//! - [`can`]: the SocketCAN transport.
//! - [`peer`]: the CiA 402 master and drive against the Python `canopen`
//!   package.
//!
//! [`support`] holds the environment (bounds, processes, the bus recorder),
//! [`scenarios`] the fault table and the checks the daemon modules share.

mod scenarios;
mod support;

#[path = "../support/hostile.rs"]
mod hostile;

mod can;
mod cia402;
mod daemon;
mod inproc;
mod mit;
mod peer;
