//! MVDC control math (paper §III): virtual dynamics 2 (simultaneous contact),
//! virtual dynamics 1 (impact reduction), impedance force control (eq. 5) and
//! layer A, stiffness adaptation for deformation suppression (eqs. 6, 10–12),
//! behind a sample-plausibility stage ([`plausibility`]); whether their steps
//! are stable at a period ([`stability`], for the parameter checks).
//!
//! Pure and allocation-free: no clocks, sockets or threads.

pub mod config;
pub mod mvdc;
pub mod params;
pub mod plausibility;
pub mod stability;
pub mod vdyn;

pub use config::{
    ControlConfig, ControlSections, DeformationConfig, ImpactReductionConfig, PlausibilityConfig,
    SimultaneousContactConfig,
};
pub use mvdc::{GraspGains, Internals, Mvdc, Output, Params, Sample, StartError};
pub use plausibility::{Phase, PlausibilityParams, SampleGate, StuckMonitor};
