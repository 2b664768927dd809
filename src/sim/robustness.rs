//! The robustness table (docs/robustness.md): the paper's Case 1 grasp with
//! one sensor glitch injected shortly after the contact gate opens, against
//! the same grasp without it.
//!
//! Glitches, per finger or both: one outlier ξ sample at the floor value
//! (`control.xi_floor`, "no light"); ξ at that floor for 5, 20 or 100 ms; the
//! O-ToF out of range (invalid) for 100 ms. Each starts 1, 5, 20 or 100 ms
//! after the clean run's gate opened. Regenerate the table with
//! `cargo test --release --test control robustness::print_table -- --ignored --nocapture`.

use super::{run_grasp_with, Row, Summary};
use crate::config::Config;
use crate::control::{Sample, StartError};

/// A sensor glitch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Glitch {
    /// One ξ sample at the floor value.
    Outlier,
    /// ξ at the floor value for this long [ms].
    XiDropout(f64),
    /// The O-ToF reads out of range for this long [ms].
    TofDropout(f64),
}

impl Glitch {
    /// The table's glitches.
    pub const ALL: [Glitch; 5] = [
        Glitch::Outlier,
        Glitch::XiDropout(5.0),
        Glitch::XiDropout(20.0),
        Glitch::XiDropout(100.0),
        Glitch::TofDropout(100.0),
    ];

    /// Short name for the table.
    pub fn name(self) -> String {
        match self {
            Glitch::Outlier => "one outlier ξ sample".into(),
            Glitch::XiDropout(ms) => format!("ξ dropout {ms} ms"),
            Glitch::TofDropout(ms) => format!("O-ToF dropout {ms} ms"),
        }
    }
}

/// Start times of the glitch after the gate opened [ms].
pub const AFTER_MS: [f64; 4] = [1.0, 5.0, 20.0, 100.0];

/// One scenario: what, when, which fingers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scenario {
    /// The glitch.
    pub glitch: Glitch,
    /// Its start after the clean run's gate opened [ms].
    pub after_ms: f64,
    /// Fingers it hits.
    pub fingers: [bool; 2],
}

/// Outcome of one scenario against the clean run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outcome {
    /// The scenario.
    pub scenario: Scenario,
    /// Final K_i of the glitched run [N/m].
    pub k_i_final: f64,
    /// Its ratio to the clean run's final K_i.
    pub k_i_ratio: f64,
    /// Lowest ratio of the glitched run's contact force to the clean run's
    /// at the same time, once the clean force first reached 80 % of its end value.
    pub min_force_ratio: f64,
    /// Largest contact force of the glitched run [N].
    pub peak_force: f64,
}

/// A clean run: its summary and time series.
pub struct Reference {
    /// Summary.
    pub summary: Summary,
    /// Every step.
    pub rows: Vec<Row>,
}

/// Runs the clean grasp for `cfg`.
pub fn reference(cfg: &Config) -> Result<Reference, StartError> {
    let mut rows = Vec::new();
    let summary = run_grasp_with(cfg, Some(&mut rows), |_| {})?;
    Ok(Reference { summary, rows })
}

/// Runs `sc` against the clean run `clean` of the same `cfg`.
pub fn run(cfg: &Config, clean: &Reference, sc: Scenario) -> Result<Outcome, StartError> {
    let t_gate = clean.summary.trigger_s.unwrap_or(0.0);
    let t0 = t_gate + sc.after_ms * 1e-3;
    // Half a period of slack so "one sample" is exactly one.
    let half = 0.5 * cfg.control.period;
    let t1 = match sc.glitch {
        Glitch::Outlier => t0 + half,
        Glitch::XiDropout(ms) | Glitch::TofDropout(ms) => t0 + ms * 1e-3 - half,
    };
    let (floor, tof_max) = (cfg.control.xi_floor, cfg.sensor.tof_max);
    let mut rows = Vec::with_capacity(clean.rows.len());
    let summary = run_grasp_with(cfg, Some(&mut rows), |s: &mut Sample| {
        if s.t < t0 - half || s.t > t1 {
            return;
        }
        for j in 0..2 {
            if !sc.fingers[j] {
                continue;
            }
            match sc.glitch {
                Glitch::Outlier | Glitch::XiDropout(_) => s.xi[j] = floor,
                Glitch::TofDropout(_) => {
                    s.l[j] = tof_max;
                    s.l_valid[j] = false;
                }
            }
        }
    })?;
    let f_end = clean.summary.force_n;
    let from = clean
        .rows
        .iter()
        .position(|r| r.force >= 0.8 * f_end)
        .unwrap_or(0);
    let min_force_ratio = clean.rows[from..]
        .iter()
        .zip(&rows[from..])
        .map(|(c, g)| g.force / c.force)
        .fold(f64::INFINITY, f64::min);
    Ok(Outcome {
        scenario: sc,
        k_i_final: summary.k_i_final,
        k_i_ratio: summary.k_i_final / clean.summary.k_i_final,
        min_force_ratio,
        peak_force: summary.peak_force_n,
    })
}

/// Every scenario of the table: each glitch at each start time, finger 1 and both.
pub fn scenarios() -> Vec<Scenario> {
    let mut v = Vec::new();
    for glitch in Glitch::ALL {
        for after_ms in AFTER_MS {
            for fingers in [[true, false], [true, true]] {
                v.push(Scenario {
                    glitch,
                    after_ms,
                    fingers,
                });
            }
        }
    }
    v
}

/// Runs the whole table for `cfg`.
pub fn table(cfg: &Config) -> Result<(Reference, Vec<Outcome>), StartError> {
    let clean = reference(cfg)?;
    let out = scenarios()
        .into_iter()
        .map(|sc| run(cfg, &clean, sc))
        .collect::<Result<Vec<_>, _>>()?;
    Ok((clean, out))
}
