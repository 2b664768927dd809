//! The channels proxgrip publishes (MCAP and live view): topic, schema name,
//! JSON Schema, and the encoders from [`Record`] and CAN frames to JSON.
//!
//! All channels use `json` message encoding with `jsonschema` schemas, which
//! Foxglove, PlotJuggler and the `mcap` tools decode without generated code.
//! Two are Foxglove well-known schemas (`foxglove.Log`, `foxglove.SceneUpdate`,
//! the fields this crate fills); the others are documented in
//! `docs/telemetry.md`. Units: SI (m, m/s, N, N/m, N·s/m, s).

use crate::can::codec::DaemonState;
use crate::can::Frame;
use crate::daemon::core::state_name;
use crate::daemon::{FaultCode, Record};
use serde_json::{json, Value};
use std::io::Write;

/// One channel: topic and schema.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Topic {
    /// Per tick: x, v, u, ξ, l of both fingers (`proxgrip.Fingers`).
    Fingers,
    /// Per tick: the MVDC internals (`proxgrip.Controller`).
    Controller,
    /// Per tick: daemon state and fault (`proxgrip.State`).
    State,
    /// On change: state changes and faults as log lines (`foxglove.Log`).
    Log,
    /// Every CAN frame received or sent by the loop (`proxgrip.CanFrame`).
    CanFrames,
    /// Decoded CAN messages of a candump log (`proxgrip.CanMessage`; `decode --mcap`).
    CanDecoded,
    /// The fingers and the object as boxes (`foxglove.SceneUpdate`).
    Scene,
}

impl Topic {
    /// The channels of a daemon recording / live view, in advertise order.
    pub const DAEMON: [Topic; 6] = [
        Topic::Fingers,
        Topic::Controller,
        Topic::State,
        Topic::Log,
        Topic::CanFrames,
        Topic::Scene,
    ];

    /// Topic name.
    pub fn topic(self) -> &'static str {
        match self {
            Topic::Fingers => "/proxgrip/fingers",
            Topic::Controller => "/proxgrip/controller",
            Topic::State => "/proxgrip/state",
            Topic::Log => "/proxgrip/log",
            Topic::CanFrames => "/can/frames",
            Topic::CanDecoded => "/can/decoded",
            Topic::Scene => "/proxgrip/scene",
        }
    }

    /// Schema name.
    pub fn schema_name(self) -> &'static str {
        match self {
            Topic::Fingers => "proxgrip.Fingers",
            Topic::Controller => "proxgrip.Controller",
            Topic::State => "proxgrip.State",
            Topic::Log => "foxglove.Log",
            Topic::CanFrames => "proxgrip.CanFrame",
            Topic::CanDecoded => "proxgrip.CanMessage",
            Topic::Scene => "foxglove.SceneUpdate",
        }
    }

    /// The JSON Schema text.
    pub fn schema(self) -> String {
        schema_value(self).to_string()
    }
}

fn num(desc: &str) -> Value {
    json!({"type": "number", "description": desc})
}

fn pair(desc: &str) -> Value {
    json!({"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2,
           "description": format!("{desc}; [finger 1 (right, +x), finger 2 (left, -x)]")})
}

fn time() -> Value {
    json!({"type": "object", "title": "time",
           "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
           "description": "wall-clock time of the tick (log time)"})
}

fn object(title: &str, props: Value) -> Value {
    json!({"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object", "properties": props})
}

fn schema_value(t: Topic) -> Value {
    let t_ns = json!({"type": "integer", "description": "loop time [ns, CLOCK_MONOTONIC]; the CSV's t_s × 1e9"});
    match t {
        Topic::Fingers => object(
            "proxgrip.Fingers",
            json!({"timestamp": time(), "t_ns": t_ns,
                "x": pair("fingertip position x_j [m]"), "v": pair("fingertip velocity [m/s]"),
                "u": pair("force command u_j [N]"), "xi": pair("O-RLI reading ξ_j (dimensionless)"),
                "l": pair("O-ToF distance l_j [m]")}),
        ),
        Topic::Controller => object(
            "proxgrip.Controller",
            json!({"timestamp": time(), "t_ns": t_ns,
                "k_i": num("K_i, impedance stiffness [N/m] (eq. 10)"), "k_i_dot": num("dK_i/dt [N/(m·s)]"),
                "d_i": num("D_i [N·s/m] (eq. 11)"), "f_s": num("f_s, simultaneous-contact force [N] (eq. 2)"),
                "f_p": pair("f_pj, impact-reduction forces [N] (eq. 4)"), "f_pd": num("f_pd, deformation force [N] (eq. 6)"),
                "x_d": num("x_d [m] (eq. 3)"), "x_v1": pair("x_v,j,1 [m]"), "x_v2": num("x_v,2 [m]"),
                "l_sum": num("l_1 + l_2 [m]"), "gate": {"type": "boolean", "description": "contact gate of eq. 6, latched (docs/reproduction.md)"},
                "clamped": {"type": "boolean", "description": "a clamp acted this step"}}),
        ),
        Topic::State => object(
            "proxgrip.State",
            json!({"timestamp": time(), "t_ns": t_ns,
                "state": {"type": "string", "enum": ["idle", "approaching", "contact", "holding", "releasing", "fault"]},
                "state_code": {"type": "integer", "description": "DaemonState code as on the bus"},
                "fault": {"type": "string", "description": "fault name, \"none\" if none"},
                "fault_code": {"type": "integer", "description": "fault code (0 none), docs/faults.md"}}),
        ),
        Topic::Log => object(
            "foxglove.Log",
            json!({"timestamp": time(), "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
                "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"}, "line": {"type": "integer"}}),
        ),
        Topic::CanFrames => object(
            "proxgrip.CanFrame",
            json!({"timestamp": time(), "t_ns": json!({"type": "integer", "description": "receive time (rx) or send tick (tx) [ns, CLOCK_MONOTONIC]"}),
                "dir": {"type": "string", "enum": ["rx", "tx"]}, "id": {"type": "integer", "description": "CAN ID without flags"},
                "extended": {"type": "boolean"}, "dlc": {"type": "integer", "minimum": 0, "maximum": 8},
                "data": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255}}}),
        ),
        Topic::CanDecoded => object(
            "proxgrip.CanMessage",
            json!({"timestamp": time(), "id": {"type": "integer"}, "message": {"type": "string", "description": "DBC message name"},
                "counter": {"type": "integer"}, "lost": {"type": "integer"},
                "error": {"type": "string", "description": "why the frame was rejected (then no signals)"},
                "signals": {"type": "object", "additionalProperties": {"type": ["number", "string"]}, "description": "physical values in the DBC units"}}),
        ),
        Topic::Scene => {
            let vec3 = json!({"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}});
            let cube = json!({"type": "object", "properties": {
                "pose": {"type": "object", "properties": {"position": vec3, "orientation": {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}}}}},
                "size": vec3, "color": {"type": "object", "properties": {"r": {"type": "number"}, "g": {"type": "number"}, "b": {"type": "number"}, "a": {"type": "number"}}}}});
            object(
                "foxglove.SceneUpdate",
                json!({"deletions": {"type": "array", "items": {"type": "object"}},
                    "entities": {"type": "array", "items": {"type": "object", "properties": {
                        "timestamp": time(), "frame_id": {"type": "string"}, "id": {"type": "string"},
                        "lifetime": {"type": "object"}, "frame_locked": {"type": "boolean"},
                        "metadata": {"type": "array"}, "cubes": {"type": "array", "items": cube}}}}}),
            )
        }
    }
}

/// Wall-clock nanoseconds as a Foxglove `time`.
fn ts(wall_ns: u64) -> Value {
    json!({"sec": wall_ns / 1_000_000_000, "nsec": wall_ns % 1_000_000_000})
}

/// Name of a state code.
pub fn state_text(code: u8) -> &'static str {
    DaemonState::from_raw(code).map_or("unknown", state_name)
}

/// Name of a fault code ("none" for 0).
pub fn fault_text(code: u8) -> &'static str {
    match code {
        0 => "none",
        c => FaultCode::from_code(c).map_or("unknown", |f| f.name()),
    }
}

/// Writes the JSON of `topic` for one tick's record into `buf` (cleared
/// first). `wall_ns` is the record's log time. Topics that are not per-tick
/// ([`Topic::Log`], [`Topic::CanFrames`], [`Topic::CanDecoded`]) write nothing.
pub fn encode_record(topic: Topic, r: &Record, wall_ns: u64, buf: &mut Vec<u8>) {
    buf.clear();
    let c = &r.c;
    let v = match topic {
        Topic::Fingers => json!({"timestamp": ts(wall_ns), "t_ns": r.t_ns,
            "x": r.x, "v": r.v, "u": r.u, "xi": r.xi, "l": r.l}),
        Topic::Controller => json!({"timestamp": ts(wall_ns), "t_ns": r.t_ns,
            "k_i": c.k_i, "k_i_dot": c.k_i_dot, "d_i": c.d_i, "f_s": c.f_s, "f_p": c.f_p, "f_pd": c.f_pd,
            "x_d": c.x_d, "x_v1": c.x_v1, "x_v2": c.x_v2, "l_sum": c.l_sum, "gate": c.gate, "clamped": c.clamped}),
        Topic::State => json!({"timestamp": ts(wall_ns), "t_ns": r.t_ns,
            "state": state_text(r.state), "state_code": r.state, "fault": fault_text(r.fault), "fault_code": r.fault}),
        Topic::Scene => scene(r, wall_ns),
        Topic::Log | Topic::CanFrames | Topic::CanDecoded => return,
    };
    // Writing JSON into a Vec cannot fail.
    let _ = serde_json::to_writer(&mut *buf, &v);
}

/// A `foxglove.Log` line.
pub fn encode_log(wall_ns: u64, level: u8, message: &str, buf: &mut Vec<u8>) {
    buf.clear();
    let v = json!({"timestamp": ts(wall_ns), "level": level, "message": message,
        "name": "proxgripd", "file": "", "line": 0});
    let _ = serde_json::to_writer(&mut *buf, &v);
}

/// A CAN frame seen by the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CanLog {
    /// The frame (receive timestamp set for rx).
    pub frame: Frame,
    /// Sent by the loop (else received).
    pub tx: bool,
    /// Loop time of the tick that received or sent it [ns].
    pub tick_ns: u64,
}

impl CanLog {
    /// Monotonic time of the frame: its receive stamp, else the tick.
    pub fn t_ns(&self) -> u64 {
        match self.frame.timestamp_ns() {
            0 => self.tick_ns,
            t => t,
        }
    }
}

/// A `proxgrip.CanFrame`.
pub fn encode_can(f: &CanLog, wall_ns: u64, buf: &mut Vec<u8>) {
    buf.clear();
    use embedded_can::Frame as _;
    let fr = &f.frame;
    let v = json!({"timestamp": ts(wall_ns), "t_ns": f.t_ns(), "dir": if f.tx { "tx" } else { "rx" },
        "id": fr.raw_id(), "extended": fr.is_extended(), "dlc": fr.dlc(), "data": fr.data()});
    let _ = serde_json::to_writer(&mut *buf, &v);
}

/// A `proxgrip.CanMessage` (already built by the caller).
pub fn encode_value(v: &Value, buf: &mut Vec<u8>) {
    buf.clear();
    let _ = serde_json::to_writer(&mut *buf, v);
    let _ = buf.flush();
}

/// Depth (y) and height (z) of the drawn finger and object boxes [m].
const BOX_YZ: (f64, f64) = (0.02, 0.04);
/// Thickness of a drawn finger [m].
const FINGER_T: f64 = 0.008;

fn cube(x: f64, sx: f64, rgba: [f64; 4]) -> Value {
    json!({"pose": {"position": {"x": x, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "size": {"x": sx, "y": BOX_YZ.0, "z": BOX_YZ.1}, "color": {"r": rgba[0], "g": rgba[1], "b": rgba[2], "a": rgba[3]}})
}

fn entity(id: &str, wall_ns: u64, cubes: Vec<Value>) -> Value {
    json!({"timestamp": ts(wall_ns), "frame_id": "gripper", "id": id,
        "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": false, "metadata": [],
        "arrows": [], "cubes": cubes, "spheres": [], "cylinders": [], "lines": [],
        "triangles": [], "texts": [], "models": []})
}

/// The object's surfaces as the sensors see them: `(left, right)` [m], from
/// the fingertip positions and the O-ToF distances (finger 2 at −x). `None`
/// when the readings do not bound an object (no object in range).
pub fn object_span(r: &Record) -> Option<(f64, f64)> {
    let left = r.x[1] + r.l[1];
    let right = r.x[0] - r.l[0];
    (right > left && (right - left).is_finite()).then_some((left, right))
}

/// The 3D scene of one tick: finger 1 (red) and finger 2 (blue) as boxes
/// at their encoder positions, the object (orange) spanning what the O-ToF
/// sensors measure. Frame `gripper` (x axis fixed to the wrist).
fn scene(r: &Record, wall_ns: u64) -> Value {
    let red = [0.85, 0.2, 0.2, 1.0];
    let blue = [0.2, 0.35, 0.85, 1.0];
    let fingers = vec![
        // The boxes' inner faces are the fingertips.
        cube(r.x[0] + FINGER_T / 2.0, FINGER_T, red),
        cube(r.x[1] - FINGER_T / 2.0, FINGER_T, blue),
    ];
    let object = match object_span(r) {
        Some((a, b)) => vec![cube((a + b) / 2.0, b - a, [0.95, 0.6, 0.1, 0.8])],
        None => Vec::new(),
    };
    json!({"deletions": [], "entities": [entity("fingers", wall_ns, fingers), entity("object", wall_ns, object)]})
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec() -> Record {
        Record {
            t_ns: 5_000_000,
            state: 3,
            fault: 0,
            causes: 0,
            x: [0.031, -0.029],
            v: [0.0; 2],
            xi: [0.5, 0.4],
            l: [0.001, 0.002],
            u: [-0.5, 0.5],
            c: Default::default(),
        }
    }

    #[test]
    fn every_schema_is_json_with_its_title() {
        for t in Topic::DAEMON.into_iter().chain([Topic::CanDecoded]) {
            let v: Value = serde_json::from_str(&t.schema()).unwrap();
            assert_eq!(v["title"], t.schema_name());
            assert_eq!(v["type"], "object");
        }
    }

    #[test]
    fn fingers_round_trip_exactly() {
        let mut b = Vec::new();
        encode_record(Topic::Fingers, &rec(), 1_700_000_000_123_456_789, &mut b);
        let v: Value = serde_json::from_slice(&b).unwrap();
        assert_eq!(v["x"][0].as_f64(), Some(0.031));
        assert_eq!(v["l"][1].as_f64(), Some(0.002));
        assert_eq!(v["timestamp"]["sec"], 1_700_000_000u64);
        assert_eq!(v["timestamp"]["nsec"], 123_456_789u64);
        assert_eq!(v["t_ns"], 5_000_000u64);
    }

    #[test]
    fn scene_object_between_the_sensed_surfaces() {
        let r = rec();
        let (a, b) = object_span(&r).unwrap();
        assert!((a - (-0.027)).abs() < 1e-12 && (b - 0.030).abs() < 1e-12);
        let mut buf = Vec::new();
        encode_record(Topic::Scene, &r, 0, &mut buf);
        let v: Value = serde_json::from_slice(&buf).unwrap();
        assert_eq!(v["entities"][0]["cubes"].as_array().unwrap().len(), 2);
        let obj = &v["entities"][1]["cubes"][0];
        assert!((obj["size"]["x"].as_f64().unwrap() - 0.057).abs() < 1e-12);
        // No object in range: nothing drawn.
        let mut far = r;
        far.l = [0.2, 0.2];
        assert_eq!(object_span(&far), None);
    }
}
