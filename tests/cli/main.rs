//! The shipped binaries as processes: the command line, the example
//! configurations and the systemd notifications.

#[path = "../support/mod.rs"]
mod support;

mod cli;
mod configs;
mod notify;
