//! The daemon: state machine, safety supervisor, control API (filled in by the daemon issue).
