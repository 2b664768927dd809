//! CANopen CiA 402 drives in cyclic synchronous torque mode (CST, mode 10).
pub mod emcy;
