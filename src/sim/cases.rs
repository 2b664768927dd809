//! The paper's validation cases (§IV-B), run in parallel where independent.

use super::{run_grasp, Row, Summary};
use crate::config::Config;
use crate::control::StartError;
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;

/// Case 1 D_pd values: 0, 100, …, 900 N·s.
pub fn case1_d_pd() -> Vec<f64> {
    (0..10).map(|i| f64::from(i) * 100.0).collect()
}

/// Case 2 stiffnesses: 50, 52, …, 1000 N/m.
pub fn case2_stiffness() -> Vec<f64> {
    (0..=475).map(|i| 50.0 + 2.0 * f64::from(i)).collect()
}

/// Case 2 D_pd values.
pub const CASE2_D_PD: [f64; 4] = [0.0, 300.0, 600.0, 900.0];

/// One Case 1 run: its summary and time series.
pub struct Case1Run {
    /// The outcome.
    pub summary: Summary,
    /// Every control step.
    pub rows: Vec<Row>,
}

fn progress(n: usize, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(n as u64); // draws on stderr
    pb.set_style(
        ProgressStyle::with_template("{prefix} [{bar:40}] {pos}/{len} runs ({elapsed})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    pb
}

/// Case 1: K = `base.object.stiffness` (100 N/m in the paper), D_pd swept.
pub fn case1(base: &Config, quiet: bool) -> Result<Vec<Case1Run>, StartError> {
    let pb = progress(10, quiet);
    pb.set_prefix("case 1");
    let runs = case1_d_pd()
        .into_par_iter()
        .map(|d_pd| {
            let mut cfg = base.clone();
            cfg.control.deformation.d_pd = d_pd;
            let mut rows = Vec::with_capacity((cfg.sim.duration / cfg.control.period) as usize + 1);
            let summary = run_grasp(&cfg, Some(&mut rows))?;
            pb.inc(1);
            Ok(Case1Run { summary, rows })
        })
        .collect();
    pb.finish_and_clear();
    runs
}

/// Case 2: K swept 50…1000 N/m for each D_pd of [`CASE2_D_PD`]; summaries
/// ordered by D_pd, then K.
pub fn case2(base: &Config, quiet: bool) -> Result<Vec<Summary>, StartError> {
    let jobs: Vec<(f64, f64)> = CASE2_D_PD
        .iter()
        .flat_map(|&d| case2_stiffness().into_iter().map(move |k| (d, k)))
        .collect();
    let pb = progress(jobs.len(), quiet);
    pb.set_prefix("case 2");
    let out = jobs
        .into_par_iter()
        .map(|(d_pd, k)| {
            let mut cfg = base.clone();
            cfg.control.deformation.d_pd = d_pd;
            cfg.object.stiffness = k;
            let s = run_grasp(&cfg, None);
            pb.inc(1);
            s
        })
        .collect();
    pb.finish_and_clear();
    out
}
