//! The drive suite: the CiA 402 master and the MIT backend on their own and
//! under the daemon core, their input-drop properties and their device
//! descriptions (EDS, DBC).

#[path = "../support/mod.rs"]
mod support;

mod drive_cia402;
mod drive_daemon;
mod drive_drop_props;
mod drive_eds;
mod drive_mit;
mod mit_dbc;
