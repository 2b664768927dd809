//! `proxgrip-sim`: the simulated gripper.
//!
//! - `offline`: the paper's cases or one custom grasp in deterministic virtual time.

use clap::{Args, Parser, Subcommand};
use proxgrip::config::Config;
use proxgrip::sim::{cases, output, run_grasp};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

#[derive(Parser)]
#[command(version, about = "Simulated proxgrip gripper")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the paper's validation cases or one custom grasp offline (virtual time).
    Offline(Offline),
}

#[derive(Args)]
struct Offline {
    /// Paper case: 1 (K = 100, D_pd swept) or 2 (K swept, D_pd ∈ {0, 300, 600, 900}).
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=2))]
    case: Option<u8>,
    /// Configuration file (defaults are the paper's Tables I and II).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Object stiffness K [N/m].
    #[arg(long)]
    stiffness: Option<f64>,
    /// Deformation suppression gain D_pd [N·s].
    #[arg(long = "d-pd")]
    d_pd: Option<f64>,
    /// Object width W [m].
    #[arg(long)]
    width: Option<f64>,
    /// Object centre x_m [m].
    #[arg(long)]
    center: Option<f64>,
    /// Desired grasp force F_d [N].
    #[arg(long)]
    force: Option<f64>,
    /// Duration [s].
    #[arg(long)]
    duration: Option<f64>,
    /// Keep every N-th step in Case 1's time series.
    #[arg(long, default_value_t = 10)]
    every: usize,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
}

fn offline(a: Offline) -> Result<(), Box<dyn std::error::Error>> {
    let mut cfg = match &a.config {
        Some(p) => Config::from_file(p)?,
        None => Config::default(),
    };
    if let Some(v) = a.stiffness {
        cfg.object.stiffness = v;
    }
    if let Some(v) = a.d_pd {
        cfg.control.deformation.d_pd = v;
    }
    if let Some(v) = a.width {
        cfg.object.width = v;
    }
    if let Some(v) = a.center {
        cfg.object.center = v;
    }
    if let Some(v) = a.force {
        cfg.control.deformation.f_d = v;
    }
    if let Some(v) = a.duration {
        cfg.sim.duration = v;
    }
    cfg.validate()?;
    std::fs::create_dir_all(&a.out)
        .map_err(|e| format!("cannot create {}: {e}", a.out.display()))?;
    let t0 = Instant::now();
    match a.case {
        Some(1) => {
            let runs = cases::case1(&cfg, a.quiet)?;
            output::write_case1(&a.out, &runs, a.every)?;
            println!("d_pd  k_i_final  force_n  sinkage_mm  trigger_s");
            for r in &runs {
                let s = &r.summary;
                println!(
                    "{:4}  {:9.3}  {:7.4}  {:10.3}  {}",
                    s.d_pd,
                    s.k_i_final,
                    s.force_n,
                    s.sinkage_m * 1e3,
                    s.trigger_s.map_or("-".into(), |t| format!("{t:.3}"))
                );
            }
        }
        Some(_) => {
            let runs = cases::case2(&cfg, a.quiet)?;
            output::write_case2(&a.out, &runs)?;
            println!("{} runs", runs.len());
        }
        None => {
            let mut rows = Vec::new();
            let s = run_grasp(&cfg, Some(&mut rows))?;
            output::write_summary(&a.out.join("summary.csv"), &s)?;
            output::write_timeseries(&a.out.join("timeseries.csv"), &rows, 1)?;
            println!(
                "K = {} N/m, D_pd = {} N·s: K_i {:.3} -> {:.3} N/m, force {:.4} N, sinkage {:.3} mm, f_pd active at {}",
                s.stiffness,
                s.d_pd,
                s.k_i_init,
                s.k_i_final,
                s.force_n,
                s.sinkage_m * 1e3,
                s.trigger_s.map_or("never".into(), |t| format!("{t:.3} s"))
            );
        }
    }
    eprintln!("wrote {} in {:.2?}", a.out.display(), t0.elapsed());
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let r = match cli.cmd {
        Cmd::Offline(a) => offline(a),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("proxgrip-sim: {e}");
            ExitCode::FAILURE
        }
    }
}
