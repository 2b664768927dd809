//! Telemetry: recordings, the live view and the CSV log.

#[path = "../support/mod.rs"]
mod support;

mod telemetry;
