//! The shipped configurations under `config/`: each parses and validates,
//! `proxgripd --check-config` accepts it, and a broken copy is rejected with
//! exit code 2 and a message naming the key and its line.

use proxgrip::config::Config;
use std::path::{Path, PathBuf};
use std::process::Command;

fn config_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("config")
}

fn shipped() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(config_dir())
        .expect("config/ exists")
        .map(|e| e.expect("dir entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    v.sort();
    v
}

fn check_config(path: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_proxgripd"))
        .arg("--check-config")
        .arg(path)
        .output()
        .expect("run proxgripd --check-config")
}

fn load(name: &str) -> Config {
    Config::from_file(&config_dir().join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

#[test]
fn the_documented_files_are_all_there() {
    let names: Vec<String> = shipped()
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    for want in [
        "firm-objects.toml",
        "gripper-can0.toml",
        "paper.toml",
        "sim.toml",
        "soft-fruit.toml",
    ] {
        assert!(names.iter().any(|n| n == want), "{want} missing: {names:?}");
    }
}

#[test]
fn every_shipped_config_parses_and_validates() {
    for p in shipped() {
        let cfg = Config::from_file(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        cfg.validate()
            .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    }
}

#[test]
fn proxgripd_check_config_accepts_every_shipped_config() {
    for p in shipped() {
        let out = check_config(&p);
        assert_eq!(
            out.status.code(),
            Some(0),
            "{}: {}",
            p.display(),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(String::from_utf8_lossy(&out.stdout).starts_with("OK: "));
    }
}

#[test]
fn paper_toml_is_exactly_the_defaults() {
    assert_eq!(load("paper.toml"), Config::default());
}

#[test]
fn production_and_sim_configs_keep_their_promises() {
    let g = load("gripper-can0.toml");
    assert_eq!(g.can.interface, "can0");
    assert_eq!(
        g.api.socket,
        Path::new("/run/proxgrip/can0/proxgripd.sock"),
        "proxgripd@can0 owns /run/proxgrip/can0 only"
    );
    assert_eq!(g.api.socket_mode, 0o660);
    assert!(
        g.rt.require_realtime,
        "hardware must refuse to run without RT"
    );
    assert!(g.rt.priority <= 90, "proxgripd@.service has LimitRTPRIO=90");
    assert_eq!(
        (g.can.sensor_timeout_ms, g.can.feedback_timeout_ms),
        (5.0, 5.0)
    );
    // ε is the sum of both fingers' O-ToF minimum distance (paper, eq. 6).
    let eps = g.control.deformation.epsilon;
    assert!((eps - 2.0 * g.sensor.tof_min).abs() < 1e-12);
    assert_eq!(g.sensor.tof_min, 0.0025);

    let s = load("sim.toml");
    assert_eq!(s.can.interface, "vcan0");
    assert_eq!(
        s.api.socket,
        Path::new("/run/proxgrip/vcan0/proxgripd.sock")
    );
    assert!(!s.rt.require_realtime);
    assert_eq!(s.can.sensor_timeout_ms, 50.0);
    assert_eq!(s.can.feedback_timeout_ms, 50.0);
    assert_eq!(s.can.command_watchdog_ms, 100.0);
}

#[test]
fn profiles_differ_from_the_paper_where_they_say() {
    let soft = load("soft-fruit.toml");
    let firm = load("firm-objects.toml");
    let paper = Config::default();
    let (sd, fd, pd) = (
        &soft.control.deformation,
        &firm.control.deformation,
        &paper.control.deformation,
    );
    assert!(
        sd.f_d < pd.f_d && sd.d_pd > pd.d_pd,
        "soft: lower F_d, higher D_pd"
    );
    assert!(
        fd.f_d > pd.f_d && fd.d_pd < pd.d_pd,
        "firm: higher F_d, lower D_pd"
    );
    assert!(sd.k_i_floor > pd.k_i_floor && fd.k_i_floor > sd.k_i_floor);
    assert!(soft.control.force_limit < firm.control.force_limit);
}

/// Replaces the first line starting with `prefix` by `with`; returns its 1-based number.
fn break_line(text: &str, prefix: &str, with: &str) -> (String, usize) {
    let mut line_no = 0;
    let lines: Vec<String> = text
        .lines()
        .enumerate()
        .map(|(i, l)| {
            if line_no == 0 && l.starts_with(prefix) {
                line_no = i + 1;
                with.to_string()
            } else {
                l.to_string()
            }
        })
        .collect();
    assert!(line_no > 0, "no line starting with {prefix:?}");
    (lines.join("\n") + "\n", line_no)
}

#[test]
fn a_broken_copy_exits_2_naming_key_and_line() {
    let text = std::fs::read_to_string(config_dir().join("gripper-can0.toml")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        // Out of range: caught by validation, with file:line:column.
        ("zeta = ", "zeta = -1.0", "control.deformation.zeta"),
        // A typo: unknown key, caught by the parser.
        ("d_pd = ", "d_pdd = 900.0", "d_pdd"),
        // Cross-field rule: F_d above what clients may request.
        ("f_d = ", "f_d = 50.0", "control.deformation.f_d"),
    ];
    for (prefix, with, key) in cases {
        let (broken, line) = break_line(&text, prefix, with);
        let path = dir.path().join("broken.toml");
        std::fs::write(&path, broken).unwrap();
        let out = check_config(&path);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{with}: {err}");
        assert!(err.contains(key), "{with}: key not named: {err}");
        let at_line = format!("broken.toml:{line}:");
        let at_line_toml = format!("line {line}");
        assert!(
            err.contains(&at_line) || err.contains(&at_line_toml),
            "{with}: line {line} not named: {err}"
        );
        assert!(Config::from_file(&path).is_err());
    }
}

/// Issue 21, item 3: parameter sets whose explicit step is unstable at
/// `control.period` were accepted. `m_a1 = 0.0005` put both fingers at
/// ±force_limit from tick 1 (u_raw 1.4e23 at tick 6, then travel_limit);
/// `d_aa = 3000` (the paper: 10) made K_i non-finite 3.6 s into the grasp
/// and dropped the object (5000: after 1.7 s). Both binaries refuse them,
/// naming the key and its line, the eigenvalue and the period.
#[test]
fn check_config_refuses_unstable_virtual_dynamics_with_key_eigenvalue_and_period() {
    let text = std::fs::read_to_string(config_dir().join("gripper-can0.toml")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    // (line prefix, replacement, key, the eigenvalue as printed)
    let cases = [
        (
            "m_a1 = ",
            "m_a1 = 0.0005",
            "control.impact_reduction.m_a1",
            "-19997.5",
        ),
        (
            "d_aa = ",
            "d_aa = 3000.0",
            "control.deformation.d_aa",
            "-3000",
        ),
        (
            "d_aa = ",
            "d_aa = 5000.0",
            "control.deformation.d_aa",
            "-5000",
        ),
    ];
    for (prefix, with, key, eigenvalue) in cases {
        let (broken, line) = break_line(&text, prefix, with);
        let path = dir.path().join("unstable.toml");
        std::fs::write(&path, broken).unwrap();
        let ctl = Command::new(env!("CARGO_BIN_EXE_proxgripctl"))
            .arg("check-config")
            .arg(&path)
            .output()
            .expect("run proxgripctl check-config");
        for out in [check_config(&path), ctl] {
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{with}: {err}");
            for want in [
                key.to_string(),
                format!("unstable.toml:{line}:"),
                format!("eigenvalue {eigenvalue} 1/s"),
                "control.period = 0.001 s".to_string(),
            ] {
                assert!(err.contains(&want), "{with}: {want:?} not in: {err}");
            }
        }
    }
}

/// The stability check refuses no legitimate parameter set: the paper's
/// Case 1 (D_pd 0..900) and Case 2 (K 50..1000 N/m × D_pd 0/300/600/900)
/// on every shipped configuration as the base, as `proxgrip-sim offline
/// --case` runs them.
#[test]
fn the_paper_cases_pass_validation_on_every_shipped_base() {
    use proxgrip::sim::cases::{case1_d_pd, case2_stiffness, CASE2_D_PD};
    for p in shipped() {
        let base = Config::from_file(&p).unwrap();
        for d_pd in case1_d_pd() {
            let mut c = base.clone();
            c.control.deformation.d_pd = d_pd;
            c.safety.d_pd_max = c.safety.d_pd_max.max(d_pd);
            c.validate()
                .unwrap_or_else(|e| panic!("{}: case 1, D_pd {d_pd}: {e}", p.display()));
        }
        for d_pd in CASE2_D_PD {
            for k in case2_stiffness() {
                let mut c = base.clone();
                c.control.deformation.d_pd = d_pd;
                c.safety.d_pd_max = c.safety.d_pd_max.max(d_pd);
                c.object.stiffness = k;
                c.validate()
                    .unwrap_or_else(|e| panic!("{}: case 2, K {k}, D_pd {d_pd}: {e}", p.display()));
            }
        }
    }
}

/// Issue 21, also-check items: three timeouts had no upper bound.
/// `drive.cia402.rpdo_timeout_ms` (up to 65 535) is how long a CiA 402
/// drive keeps its torque after the master dies (kill -9);
/// `drive.mit.actuator_can_timeout_ms` the same for a MIT actuator;
/// `safety.drive_enable_timeout_ms` also how long the drives' own latched
/// faults are not looked at again after a `clear`. The first two are
/// refused above 1000 ms, the last above 5000 ms (it must reach
/// `can.command_watchdog_ms`, up to 1000, with room: the HIL guest runs
/// 2000), naming the key, its line and the range; the bound is accepted.
#[test]
fn drive_and_enable_timeouts_have_an_upper_bound() {
    let cases = [
        (
            "sim-cia402.toml",
            "rpdo_timeout_ms = ",
            "rpdo_timeout_ms = ",
            "drive.cia402.rpdo_timeout_ms",
            1000,
        ),
        (
            "sim-mit.toml",
            "# actuator_can_timeout_ms = ",
            "actuator_can_timeout_ms = ",
            "drive.mit.actuator_can_timeout_ms",
            1000,
        ),
        (
            "gripper-can0.toml",
            "drive_enable_timeout_ms = ",
            "drive_enable_timeout_ms = ",
            "safety.drive_enable_timeout_ms",
            5000,
        ),
    ];
    for (file, prefix, with, key, max) in cases {
        let text = std::fs::read_to_string(config_dir().join(file)).unwrap();
        let (ok, _) = break_line(&text, prefix, &format!("{with}{max}"));
        Config::from_toml_str(&ok, file).unwrap_or_else(|e| panic!("{file}: {max}: {e}"));
        for v in [format!("{}", max + 1), "65000".to_string()] {
            let (broken, line) = break_line(&text, prefix, &format!("{with}{v}"));
            let e = match Config::from_toml_str(&broken, file) {
                Ok(_) => panic!("{file}: {key} = {v} accepted"),
                Err(e) => e.to_string(),
            };
            for want in [
                format!("{file}:{line}:"),
                format!("`{key}` = {v}"),
                format!("{max} ms"),
            ] {
                assert!(e.contains(&want), "{key} = {v}: {want:?} not in: {e}");
            }
        }
    }
}
