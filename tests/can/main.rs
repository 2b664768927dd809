//! The CAN suite: the proxgrip codec (properties, the DBC) and the in-memory
//! bus.

#[path = "../support/mod.rs"]
mod support;

mod can_codec_props;
mod can_dbc;
mod can_membus;
