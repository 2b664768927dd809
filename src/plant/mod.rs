//! The simulated gripper: finger dynamics (eq. 1), the massless elastic
//! object (eq. 13) and the fingertip sensor models (eqs. 7, 14).
//!
//! Used by the offline simulator in virtual time and by the simulated
//! gripper on the bus; neither reads a clock here.

pub mod config;
pub mod object;
pub mod sensor;

mod gripper;

pub use config::{GripperConfig, ObjectConfig, PlantSections, RliModel, SensorConfig};
pub use gripper::{Plant, PlantState};
pub use object::Object;
pub use sensor::{SensorModel, SensorReading};
