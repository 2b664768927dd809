//! The control API: the server, its clients and its limits.

#[path = "../support/mod.rs"]
mod support;

mod api;
