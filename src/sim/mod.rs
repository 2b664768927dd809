//! The offline simulator: the plant and the controller in deterministic
//! virtual time, the controller at its configured period (1 kHz).
//!
//! [`run_grasp`] is one grasp; [`cases`] holds the paper's Case 1 and Case 2
//! sweeps; [`output`] writes CSV files and plots.

pub mod cases;
pub mod cia402;
pub mod config;
pub mod control;
pub mod inject;
pub mod inloop;
pub mod mit;
pub mod node;
pub mod output;
pub mod realtime;
pub mod robustness;
pub mod vcan;

use crate::config::Config;
use crate::control::{
    GraspGains, Internals, Mvdc, Params, Phase, Sample, StartError, StuckMonitor,
};
use crate::plant::Plant;

/// One row of a grasp's time series.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Row {
    /// Virtual time [s].
    pub t: f64,
    /// Finger positions x_j [m].
    pub x: [f64; 2],
    /// Finger velocities [m/s].
    pub v: [f64; 2],
    /// O-RLI ξ_j as the controller saw it.
    pub xi: [f64; 2],
    /// O-ToF l_j as the controller saw it [m].
    pub l: [f64; 2],
    /// Force commands u_j [N].
    pub u: [f64; 2],
    /// Contact force |f_cj| [N].
    pub force: f64,
    /// Sinkage ΔW [m].
    pub sinkage: f64,
    /// Controller internals.
    pub c: Internals,
}

/// Outcome of one grasp.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    /// Object stiffness K [N/m].
    pub stiffness: f64,
    /// D_pd [N·s].
    pub d_pd: f64,
    /// Object centre x_m before contact [m].
    pub center: f64,
    /// W measured by the O-ToF [m].
    pub width: f64,
    /// K_i,init [N/m].
    pub k_i_init: f64,
    /// K_i at the end [N/m].
    pub k_i_final: f64,
    /// Contact force at the end [N].
    pub force_n: f64,
    /// Sinkage ΔW at the end [m].
    pub sinkage_m: f64,
    /// Time f_pd first became active (eq. 6 gate opened) [s].
    pub trigger_s: Option<f64>,
    /// ∫f_pd dt over the grasp [N·s].
    pub impulse_pd: f64,
    /// Largest contact force during the grasp [N].
    pub peak_force_n: f64,
    /// The finger the daemon's stuck-sensor monitor would have faulted
    /// (`sensor_implausible`), run alongside: `None` on a healthy grasp.
    pub sensor_implausible: Option<usize>,
    /// Steps in which the sample gate held a value.
    pub held_steps: u64,
}

/// Runs one grasp of `cfg.sim.duration` seconds; records every control
/// step into `record` when given.
pub fn run_grasp(cfg: &Config, record: Option<&mut Vec<Row>>) -> Result<Summary, StartError> {
    run_grasp_with(cfg, record, |_| {})
}

/// [`run_grasp`] with every sample passed through `tamper` before the
/// controller sees it (sensor glitches for [`robustness`]); the rows record
/// the tampered values.
pub fn run_grasp_with(
    cfg: &Config,
    mut record: Option<&mut Vec<Row>>,
    mut tamper: impl FnMut(&mut Sample),
) -> Result<Summary, StartError> {
    let dt = cfg.control.period;
    let steps = (cfg.sim.duration / dt).round() as u64;
    let mut plant = Plant::new(cfg);
    let mut ctrl = Mvdc::new(Params::from_config(cfg));
    let d = &cfg.control.deformation;
    let gains = GraspGains {
        f_d: d.f_d,
        d_pd: d.d_pd,
    };
    let (s0, _) = plant.sample(0.0);
    let width = ctrl.start(&s0, gains)?;
    let mut monitor = StuckMonitor::new(cfg);
    let mut held_steps = 0;
    let mut peak = 0.0f64;
    let mut last = None;
    for k in 0..=steps {
        let t = k as f64 * dt;
        let (mut s, reading) = plant.sample(t);
        tamper(&mut s);
        let out = ctrl.step(&s);
        held_steps += u64::from(out.internals.held != 0);
        // The daemon's phases: approaching until the gate opens, then contact.
        let phase = if ctrl.trigger_time().is_some() {
            Phase::Contact
        } else {
            Phase::Approach
        };
        monitor.update(&s, 0.0, reading.rli_saturated, phase);
        let force = plant.contact_force();
        peak = peak.max(force);
        if let Some(rec) = record.as_deref_mut() {
            rec.push(Row {
                t,
                x: s.x,
                v: s.v,
                xi: s.xi,
                l: s.l,
                u: out.u,
                force,
                sinkage: plant.sinkage(),
                c: out.internals,
            });
        }
        last = Some(out.internals);
        if k < steps {
            plant.step(out.u, dt);
        }
    }
    Ok(Summary {
        stiffness: cfg.object.stiffness,
        d_pd: d.d_pd,
        center: cfg.object.center,
        width,
        k_i_init: ctrl.k_i_init().unwrap_or(f64::NAN),
        k_i_final: last.map_or(f64::NAN, |c| c.k_i),
        force_n: plant.contact_force(),
        sinkage_m: plant.sinkage(),
        trigger_s: ctrl.trigger_time(),
        impulse_pd: ctrl.impulse_pd(),
        peak_force_n: peak,
        sensor_implausible: monitor.implausible(),
        held_steps,
    })
}
