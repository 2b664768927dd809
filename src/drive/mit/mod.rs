//! "MIT mode" actuators (CubeMars/T-Motor AK series and the many firmwares
//! with the same packing): codec, ranges per model, the torque-mode backend
//! and a simulated actuator ([`sim`]).
//!
//! Wire format (CubeMars *AK Series Actuator Driver Manual* V1.0.8, §5.3):
//!
//! - special commands, 8 bytes: `FF FF FF FF FF FF FF FC` enter motor mode,
//!   `… FD` exit motor mode, `… FE` set the current position to zero;
//! - command (master → actuator, ID = the actuator's CAN ID, DLC 8),
//!   big-endian bit packing: p_des 16 bit, v_des 12, K_p 12, K_d 12, t_ff 12;
//! - reply (actuator → master, DLC 6 or 8): byte 0 the actuator ID, position
//!   16 bit, velocity 12, current/torque 12, then (where the model sends
//!   them) temperature [°C] and an error byte.
//!
//! Each field maps linearly: `raw = (x − min) · (2^bits − 1) / (max − min)`,
//! rounded; `[min, max]` is `[−p_max, p_max]` etc., `[0, kp_max]` for the
//! gains. Unlike the vendors' example code, which clamps, this codec is
//! strict like [`crate::can::codec`]: a value outside its range is refused
//! at encode time, never clamped or wrapped, and a command whose packing
//! would equal one of the special frames is refused too. Decoding is total:
//! every bit pattern of the right shape maps into the range, and every other
//! frame is a typed [`MitDecodeError`].
//!
//! - [`config`]: `[drive.mit]`, models and ranges;
//! - [`codec`]: the wire codec and the DBC layout;
//! - [`backend`]: [`MitDrive`], the [`crate::drive::DriveBackend`];
//! - [`sim`]: the simulated actuator.

pub mod backend;
pub mod codec;
pub mod config;
pub mod sim;

pub use backend::{MitDrive, MitEvent};
pub use codec::{
    command_signals, impedance_command, reply_signals, MitCodec, MitCommand, MitDecodeError,
    MitEncodeError, MitIncoming, MitReply, MitSignal, Special,
};
pub use config::{
    MitConfig, MitConfigError, MitModel, MitRanges, ACTUATOR_CAN_TIMEOUT_MAX_MS, MIT_FORCE_MARGIN,
};
