//! Finger dynamics m_j ẍ_j = u_j + f_cj (eq. 1), integrated with RK4 substeps
//! finer than the control period while u_j is held (zero-order hold, as a
//! motor drive holds its last setpoint).

use super::config::PlantSections;
use super::object::Object;
use super::sensor::{SensorModel, SensorReading};
use crate::control::vdyn::flush;
use crate::control::Sample;
use nalgebra::Vector4;

/// Finger positions and velocities.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantState {
    /// x_j [m].
    pub x: [f64; 2],
    /// ẋ_j [m/s].
    pub v: [f64; 2],
}

/// The simulated gripper holding (or approaching) one object.
#[derive(Debug, Clone)]
pub struct Plant {
    inv_mass: f64,
    /// Longest RK4 substep [s]: control period / `sim.substeps`.
    h_max: f64,
    state: Vector4<f64>, // x1, x2, v1, v2
    object: Object,
    sensors: SensorModel,
}

impl Plant {
    /// Fingers open at x_init, object at rest, from validated sections (a
    /// `&Config` converts into them).
    pub fn new<'a>(cfg: impl Into<PlantSections<'a>>) -> Self {
        let cfg = cfg.into();
        let x = cfg.gripper.x_init;
        Self {
            inv_mass: 1.0 / cfg.gripper.finger_mass,
            h_max: cfg.period / f64::from(cfg.substeps),
            state: Vector4::new(x[0], x[1], 0.0, 0.0),
            object: Object::new(cfg.object),
            sensors: SensorModel::new(cfg.sensor),
        }
    }

    /// Current finger state.
    pub fn state(&self) -> PlantState {
        let s = &self.state;
        PlantState {
            x: [s[0], s[1]],
            v: [s[2], s[3]],
        }
    }

    /// The object.
    pub fn object(&self) -> &Object {
        &self.object
    }

    /// Sinkage ΔW [m].
    pub fn sinkage(&self) -> f64 {
        self.object.sinkage(self.state().x)
    }

    /// Contact force magnitude |f_cj| = KΔW [N].
    pub fn contact_force(&self) -> f64 {
        self.object.contact_forces(self.state().x)[0]
    }

    fn deriv(&self, s: &Vector4<f64>, u: [f64; 2]) -> Vector4<f64> {
        let f = self.object.contact_forces([s[0], s[1]]);
        Vector4::new(
            s[2],
            s[3],
            (u[0] + f[0]) * self.inv_mass, // eq. 1
            (u[1] + f[1]) * self.inv_mass,
        )
    }

    /// Advances by `dt` with motor forces `u` held constant, in RK4 substeps
    /// of at most control period / `sim.substeps` (a late real-time tick
    /// takes more substeps, never longer ones).
    pub fn step(&mut self, u: [f64; 2], dt: f64) {
        let n = ((dt / self.h_max) * (1.0 - 1e-9)).ceil().max(1.0) as u32;
        let h = dt / f64::from(n);
        for _ in 0..n {
            let s = self.state;
            let k1 = self.deriv(&s, u);
            let k2 = self.deriv(&(s + k1 * (0.5 * h)), u);
            let k3 = self.deriv(&(s + k2 * (0.5 * h)), u);
            let k4 = self.deriv(&(s + k3 * h), u);
            // Flushed: a finger at rest for minutes would otherwise decay into
            // subnormal floats and slow the simulated gripper's loop 100×.
            self.state = (s + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0)).map(flush);
            self.object.update_center([self.state[0], self.state[1]]);
        }
    }

    /// True signed fingertip–surface distances [m].
    pub fn distances(&self) -> [f64; 2] {
        self.object.distances(self.state().x)
    }

    /// The sensor models.
    pub fn sensor_model(&self) -> &SensorModel {
        &self.sensors
    }

    /// What the fingertip sensors report now.
    pub fn read_sensors(&mut self) -> SensorReading {
        let l = self.distances();
        self.sensors.read(l)
    }

    /// A controller sample at time `t` (ideal encoders, modelled sensors).
    pub fn sample(&mut self, t: f64) -> (Sample, SensorReading) {
        let r = self.read_sensors();
        let st = self.state();
        (
            Sample {
                t,
                t_xi: [t, t],
                x: st.x,
                v: st.v,
                xi: r.xi,
                l: r.tof,
                l_valid: [!r.tof_out_of_range[0], !r.tof_out_of_range[1]],
            },
            r,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    #[test]
    fn free_finger_accelerates_as_eq1() {
        let mut p = Plant::new(&Config::default());
        p.step([-1.0, 1.0], 0.01);
        let s = p.state();
        // a = u/m = 2 m/s²: x = x0 + a t²/2 exactly (RK4 exact for constant a).
        assert!((s.x[0] - (0.11 - 1e-4)).abs() < 1e-12);
        assert!((s.v[1] - 0.02).abs() < 1e-12);
    }

    #[test]
    fn squeezed_object_pushes_back() {
        let mut cfg = Config::default();
        cfg.gripper.x_init = [0.05, 0.0];
        let p = Plant::new(&cfg);
        assert!((p.contact_force() - 1.0).abs() < 1e-12);
        assert!((p.sinkage() - 0.01).abs() < 1e-12);
    }
}
