//! MCAP recordings and the Foxglove live view, checked by outside readers:
//! `proxgripd --sim --grasp` (in-process simulated gripper, no CAN needed)
//! records `grasp.mcap`, which the PyPI `mcap` package reads and compares
//! with the CSV (`tests/foxglove/check_mcap.py`); the PyPI `websockets`
//! client subscribes to the live view while the grasp runs
//! (`tests/foxglove/check_live.py`). `scripts/test` installs both packages.

use std::path::Path;
use std::process::{Command, Output};
use std::sync::Mutex;

/// One real-time daemon at a time on this 2-core machine.
static SERIAL: Mutex<()> = Mutex::new(());

const PROXGRIPD: &str = env!("CARGO_BIN_EXE_proxgripd");

fn python(script: &str, args: &[&str]) -> Output {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/foxglove")
        .join(script);
    let out = Command::new("python3")
        .arg(&path)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run python3 {}: {e}", path.display()));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !err.contains("ModuleNotFoundError"),
        "{script}: Python package missing; `scripts/test` installs them \
         (pip install mcap websockets):\n{err}"
    );
    out
}

fn show(o: &Output) -> String {
    format!(
        "status {:?}\nstdout:\n{}\nstderr:\n{}",
        o.status.code(),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn grasp(out: &Path, extra: &[&str]) -> Output {
    Command::new(PROXGRIPD)
        .args(["--sim", "--grasp", "--hold", "3", "--out"])
        .arg(out)
        .args(extra)
        .env("NO_COLOR", "1")
        .output()
        .expect("run proxgripd")
}

use crate::support::serial::serial;

#[test]
fn sim_grasp_mcap_matches_csv_in_python_mcap() {
    let _serial = serial();
    let _g = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let d = grasp(dir.path(), &[]);
    let text = String::from_utf8_lossy(&d.stdout);
    assert!(text.contains("grasp.mcap"), "{}", show(&d));
    assert!(text.contains("0 write errors"), "{}", show(&d));
    let mcap = dir.path().join("grasp.mcap");
    let csv = dir.path().join("telemetry.csv");
    let o = python(
        "check_mcap.py",
        &[mcap.to_str().unwrap(), csv.to_str().unwrap()],
    );
    assert!(o.status.success(), "{}", show(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("check_mcap: OK"));
}

#[test]
fn live_view_serves_python_websockets_during_a_grasp() {
    let _serial = serial();
    let _g = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    for proto in ["foxglove.websocket.v1", "foxglove.sdk.v1"] {
        let dir = tempfile::tempdir().unwrap();
        let o = python(
            "check_live.py",
            &[PROXGRIPD, dir.path().to_str().unwrap(), proto],
        );
        assert!(o.status.success(), "{proto}: {}", show(&o));
        assert!(String::from_utf8_lossy(&o.stdout).contains("check_live: OK"));
    }
}

#[test]
fn a_full_disk_is_counted_and_the_grasp_goes_on() {
    let _serial = serial();
    let _g = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    if !Path::new("/dev/full").exists() {
        panic!("/dev/full missing: cannot simulate a full disk");
    }
    let dir = tempfile::tempdir().unwrap();
    let d = grasp(dir.path(), &["--mcap", "/dev/full"]);
    let out = String::from_utf8_lossy(&d.stdout);
    let err = String::from_utf8_lossy(&d.stderr);
    let line = out
        .lines()
        .find(|l| l.contains("MCAP:"))
        .unwrap_or_else(|| panic!("no MCAP line\n{}", show(&d)));
    assert!(!line.contains(" 0 write errors"), "{line}");
    assert!(err.contains("MCAP write failed"), "{}", show(&d));
    // The loop never waited on the disk: no telemetry record dropped, CSV complete.
    assert!(out.contains(", 0 dropped"), "{}", show(&d));
    let csv = std::fs::read_to_string(dir.path().join("telemetry.csv")).unwrap();
    assert!(
        csv.lines().count() > 2500,
        "{} CSV lines",
        csv.lines().count()
    );
    assert!(!err.contains("panicked"), "{}", show(&d));
}

#[test]
fn candump_log_to_mcap_with_proxgripctl_decode() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("candump.log");
    let out = dir.path().join("bus.mcap");
    // One valid frame of each direction, as recorded by `candump -l`, plus junk.
    let lines = proxgrip_sample_log();
    std::fs::write(&log, lines).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_proxgripctl"))
        .arg("decode")
        .arg(&log)
        .arg("--mcap")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", show(&o));
    let py = "import json,sys\nfrom mcap.reader import make_reader\n\
         r=make_reader(open(sys.argv[1],'rb'))\n\
         m=[(c.topic,json.loads(x.data),x.log_time) for _,c,x in r.iter_messages()]\n\
         print(json.dumps(m))";
    let p = Command::new("python3")
        .args(["-c", py])
        .arg(&out)
        .output()
        .unwrap();
    assert!(p.status.success(), "{}", show(&p));
    let v: serde_json::Value = serde_json::from_slice(&p.stdout).unwrap();
    let m = v.as_array().unwrap();
    let frames: Vec<_> = m.iter().filter(|e| e[0] == "/can/frames").collect();
    let decoded: Vec<_> = m.iter().filter(|e| e[0] == "/can/decoded").collect();
    assert_eq!((frames.len(), decoded.len()), (2, 2), "{v}");
    assert_eq!(frames[0][2], 1_700_000_000_123_456_000u64);
    assert!(decoded[0][1]["message"]
        .as_str()
        .unwrap()
        .starts_with("SensorSample"));
    assert!(decoded[0][1]["signals"].as_object().unwrap().len() >= 2);
    assert!(
        decoded[1][1]["error"].as_str().unwrap().len() > 3,
        "{}",
        decoded[1][1]
    );
}

/// A sensor frame as the simulated right sensor board sends it, and a frame
/// with a bad CRC on the same ID.
fn proxgrip_sample_log() -> String {
    use proxgrip::can::codec::SensorSample;
    use proxgrip::can::{CanConfig, Codec, Finger, Message};
    let codec = Codec::from_config(&CanConfig::default());
    let s = SensorSample {
        rli: 0.4,
        tof: 0.02,
        tof_below_min: false,
        tof_out_of_range: false,
        rli_saturated: false,
        sensor_fault: false,
        sample_time_us: 5000,
    };
    let f = codec
        .encode(&Message::SensorSample(Finger::Right, s), 1)
        .unwrap();
    let hex: String = f.data8().iter().map(|b| format!("{b:02X}")).collect();
    let mut bad = f.data8().to_owned();
    bad[0] ^= 0xFF;
    let bad: String = bad.iter().map(|b| format!("{b:02X}")).collect();
    format!(
        "(1700000000.123456) vcan0 {id:03X}#{hex}\nnot a line\n(1700000000.124456) vcan0 {id:03X}#{bad}\n",
        id = f.raw_id()
    )
}

#[test]
fn dashboard_layout_names_only_published_fields() {
    let _serial = serial();
    use proxgrip::telemetry::Topic;
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/foxglove/proxgrip-layout.json"),
    )
    .unwrap();
    let layout: serde_json::Value = serde_json::from_str(&text).unwrap();
    let panels = layout["configById"].as_object().unwrap();
    let mut paths = 0;
    for (id, cfg) in panels {
        for p in cfg["paths"].as_array().into_iter().flatten() {
            let v = p["value"].as_str().unwrap();
            let (topic, field) = v.split_once('.').unwrap();
            let t = Topic::DAEMON
                .into_iter()
                .find(|t| t.topic() == topic)
                .unwrap_or_else(|| panic!("{id}: topic {topic} is not published"));
            let schema: serde_json::Value = serde_json::from_str(&t.schema()).unwrap();
            let name = field.split('[').next().unwrap();
            assert!(
                schema["properties"][name].is_object(),
                "{id}: {v}: no field {name} in {}",
                t.schema_name()
            );
            paths += 1;
        }
    }
    // The panels: force, K_i, finger positions, and the 3D scene.
    for want in ["fingers.u[0]", "controller.k_i", "fingers.x[0]"] {
        assert!(text.contains(want), "layout lacks {want}");
    }
    assert!(panels.keys().any(|k| k.starts_with("3D!")));
    assert!(layout["configById"]["3D!scene"]["topics"]["/proxgrip/scene"]["visible"] == true);
    assert!(paths >= 6, "{paths} plotted paths");
}
