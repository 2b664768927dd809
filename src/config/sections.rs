//! The assembly of each layer's sections from the whole [`Config`]: the
//! controller, the plant and the drives take only their own sections, and a
//! `&Config` converts into them here (config calls down, nothing below
//! imports `Config`).

use super::Config;

impl<'a> From<&'a Config> for crate::control::ControlSections<'a> {
    fn from(c: &'a Config) -> Self {
        Self {
            control: &c.control,
            gripper: &c.gripper,
            sensor: &c.sensor,
        }
    }
}

impl<'a> From<&'a Config> for crate::plant::PlantSections<'a> {
    fn from(c: &'a Config) -> Self {
        Self {
            gripper: &c.gripper,
            object: &c.object,
            sensor: &c.sensor,
            period: c.control.period,
            substeps: c.sim.substeps,
        }
    }
}

impl<'a> From<&'a Config> for crate::drive::DriveSections<'a> {
    fn from(c: &'a Config) -> Self {
        Self {
            drive: &c.drive,
            can: &c.can,
            force_limit: c.control.force_limit,
            enable_timeout_ms: c.safety.drive_enable_timeout_ms,
        }
    }
}
