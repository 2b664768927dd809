//! Fingertip sensor models: O-RLI output ξ (eq. 14, or eq. 7) and O-ToF
//! distance l with minimum and maximum range, with optional seeded noise.
//!
//! Modelling choices (see `docs/reproduction.md`):
//! - Beyond `rli_saturation_sinkage` of sinkage ξ stays at its value there
//!   (the paper: "ξ_j is assumed to remain at the maximum output").
//! - Eq. 7 is used with a fixed n (a rigid-surface alternative); its l is
//!   limited below by the same saturation sinkage so l + l₀ stays positive.
//! - Below its minimum range the O-ToF reports the minimum with a flag; above
//!   its maximum it reports "out of range" (value = maximum, not valid).

use super::config::{RliModel, SensorConfig};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64Mcg;

/// What both fingertip sensors report at one instant.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SensorReading {
    /// O-RLI output ξ_j.
    pub xi: [f64; 2],
    /// ξ_j is at its saturation value.
    pub rli_saturated: [bool; 2],
    /// O-ToF distance l_j [m].
    pub tof: [f64; 2],
    /// The true distance is below the O-ToF minimum (reading = minimum).
    pub tof_below_min: [bool; 2],
    /// Nothing within the O-ToF maximum range (reading not valid).
    pub tof_out_of_range: [bool; 2],
}

/// The sensor models with their noise generator.
#[derive(Debug, Clone)]
pub struct SensorModel {
    cfg: SensorConfig,
    rng: Pcg64Mcg,
}

impl SensorModel {
    /// Models from a validated configuration.
    pub fn new(cfg: &SensorConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            rng: Pcg64Mcg::seed_from_u64(cfg.noise_seed),
        }
    }

    /// The O-ToF maximum range [m] (what an out-of-range reading reports).
    pub fn tof_max(&self) -> f64 {
        self.cfg.tof_max
    }

    /// Noise-free O-RLI output at signed distance `l` and whether it is saturated.
    pub fn rli(&self, l: f64) -> (f64, bool) {
        let c = &self.cfg;
        let saturated = l < -c.rli_saturation_sinkage;
        let l = l.max(-c.rli_saturation_sinkage);
        let xi = match c.rli_model {
            RliModel::Exponential => c.rli_a * (c.rli_c * l).exp(), // eq. 14
            RliModel::Power => c.power_gain / (l + c.power_l0).powf(c.power_n), // eq. 7
        };
        (xi, saturated)
    }

    /// Reads both sensors at true signed distances `l`.
    pub fn read(&mut self, l: [f64; 2]) -> SensorReading {
        let mut r = SensorReading::default();
        for j in 0..2 {
            let (xi, sat) = self.rli(l[j]);
            let n: f64 = if self.cfg.rli_noise > 0.0 {
                StandardNormal.sample(&mut self.rng)
            } else {
                0.0
            };
            r.xi[j] = (xi * (1.0 + self.cfg.rli_noise * n)).max(0.0);
            r.rli_saturated[j] = sat;
            let n: f64 = if self.cfg.tof_noise > 0.0 {
                StandardNormal.sample(&mut self.rng)
            } else {
                0.0
            };
            let d = l[j] + self.cfg.tof_noise * n;
            if d > self.cfg.tof_max {
                r.tof[j] = self.cfg.tof_max;
                r.tof_out_of_range[j] = true;
            } else if d < self.cfg.tof_min {
                r.tof[j] = self.cfg.tof_min;
                r.tof_below_min[j] = true;
            } else {
                r.tof[j] = d;
            }
        }
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exponential_model_saturates() {
        let m = SensorModel::new(&SensorConfig::default());
        let (xi0, s0) = m.rli(0.0);
        assert!((xi0 - 1.4984).abs() < 1e-12 && !s0);
        let (a, sa) = m.rli(-0.01);
        let (b, sb) = m.rli(-0.03);
        assert_eq!(a, b);
        assert!(!sa && sb);
        assert!(m.rli(0.05).0 < xi0);
    }

    #[test]
    fn tof_range_flags() {
        let mut m = SensorModel::new(&SensorConfig {
            tof_min: 0.0025,
            ..SensorConfig::default()
        });
        let r = m.read([0.001, 0.5]);
        assert!(r.tof_below_min[0] && r.tof[0] == 0.0025);
        assert!(r.tof_out_of_range[1] && !r.tof_below_min[1]);
        let r = m.read([0.05, 0.11]);
        assert_eq!(r.tof, [0.05, 0.11]);
    }

    #[test]
    fn noise_is_seeded() {
        let cfg = SensorConfig {
            rli_noise: 0.01,
            tof_noise: 1e-4,
            ..SensorConfig::default()
        };
        let a = SensorModel::new(&cfg).read([0.05, 0.05]);
        let b = SensorModel::new(&cfg).read([0.05, 0.05]);
        assert_eq!(a, b);
        assert_ne!(a.xi[0], a.xi[1]);
    }
}
