//! The control suite: the MVDC controller against its golden runs, its
//! properties, the paper's figures and robustness to bad sensor input.

#[path = "../support/mod.rs"]
mod support;

mod control_golden;
mod control_props;
mod paper;
mod robustness;
