//! The robustness table (docs/robustness.md) as assertions: every glitch
//! scenario ends within 2 % of the clean run's K_i and never holds less
//! than 80 % of its force; also under 1 % ξ noise.

use proxgrip::config::Config;
use proxgrip::sim::robustness::{self, Outcome};

fn check(name: &str, cfg: &Config) -> Vec<Outcome> {
    let (clean, out) = robustness::table(cfg).unwrap();
    let mut bad = Vec::new();
    for o in &out {
        if (o.k_i_ratio - 1.0).abs() > 0.02 || o.min_force_ratio < 0.8 {
            bad.push(format!(
                "{} at +{} ms fingers {:?}: K_i {:.2} ({:.3}), force ratio min {:.3}",
                o.scenario.glitch.name(),
                o.scenario.after_ms,
                o.scenario.fingers,
                o.k_i_final,
                o.k_i_ratio,
                o.min_force_ratio
            ));
        }
    }
    assert!(
        bad.is_empty(),
        "{name} (clean K_i {:.2}):\n{}",
        clean.summary.k_i_final,
        bad.join("\n")
    );
    out
}

#[test]
fn glitches_keep_the_grip() {
    check("clean sensors", &Config::default());
}

#[test]
fn glitches_keep_the_grip_under_1_percent_xi_noise() {
    let mut cfg = Config::default();
    cfg.sensor.rli_noise = 0.01;
    cfg.sensor.noise_seed = 7;
    check("1 % ξ noise", &cfg);
}

#[test]
#[ignore = "prints the markdown table of docs/robustness.md"]
fn print_table() {
    for (name, noise, enabled) in [
        ("clean sensors", 0.0, true),
        ("1 % ξ noise (seed 7)", 0.01, true),
        ("clean sensors, sample gate off", 0.0, false),
    ] {
        let mut cfg = Config::default();
        cfg.sensor.rli_noise = noise;
        cfg.sensor.noise_seed = 7;
        cfg.control.plausibility.enabled = enabled;
        let (clean, out) = robustness::table(&cfg).unwrap();
        println!(
            "\n### {name}: clean K_i {:.2} N/m, force {:.3} N\n",
            clean.summary.k_i_final, clean.summary.force_n
        );
        println!(
            "| glitch | after gate | fingers | K_i / clean | min force / clean | peak force [N] |"
        );
        println!("|---|---|---|---|---|---|");
        for o in out {
            println!(
                "| {} | {} ms | {} | {:.4} | {:.3} | {:.3} |",
                o.scenario.glitch.name(),
                o.scenario.after_ms,
                if o.scenario.fingers[1] { "both" } else { "1" },
                o.k_i_ratio,
                o.min_force_ratio,
                o.peak_force
            );
        }
    }
}
