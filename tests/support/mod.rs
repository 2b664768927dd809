//! What the test suites share. Each suite (`tests/<area>/main.rs`, one test
//! binary of modules, as cargo's own testsuite) includes it once with
//! `#[path = "../support/mod.rs"] mod support;`.
//!
//! [`hostile`] is also included on its own by the HIL binaries, so it keeps
//! its own path and lint header.

// A suite uses the part of the support its area needs; the rest is unused
// in that binary.
#![allow(dead_code)]

pub mod drives;
pub mod hostile;
pub mod rig;
pub mod serial;
