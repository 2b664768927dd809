//! The synchronous control cycle, sans-IO: the `[cycle]` configuration, the
//! SYNC the daemon produces each period, and whether this cycle's inputs
//! are in.
//!
//! In `mode = "sync"` every period goes: SYNC out ([`Cycle::open`]) → the
//! sensor boards and drives sample on it and answer → each received frame is
//! shown to [`Cycle::note`] → once [`Cycle::complete`] (both sensors and both
//! drives of this cycle) or at [`Cycle::deadline_ns`] the daemon ticks and
//! sends its commands → [`Cycle::close`] counts the outcome.
//!
//! Which cycle a frame belongs to follows CANopen's synchronous window
//! (CiA 301 object 0x1007): synchronous nodes transmit only in answer to a
//! SYNC, so a valid frame of an input stream received at or after SYNC k
//! (its receive stamp ≥ the SYNC's send time) answers SYNC k. The sensor's
//! own `SampleTime` keeps saying when it sampled; the controller goes on
//! using it unchanged. A frame that misses the window is not lost: it is
//! the newest value at the next tick, and a stream that stays silent trips
//! the usual receive timeouts (`can.sensor_timeout_ms`, …): every input the
//! cycle waits for has its own receive stamp (each sensor, each drive's
//! feedback, and for CiA 402 each TPDO), so a run of cycles that miss one
//! input beyond its timeout is that stream's timeout fault, naming it; the
//! cycle adds no fault of its own.
//!
//! No clock, no I/O, no allocation: times are passed in.

use crate::can::codec::{SyncError, SyncProducer};
use crate::can::e2e::checksum;
use crate::can::spec::{SYNC_COB_ID_DEFAULT, SYNC_COUNTER_OVERFLOW_MAX};
use crate::can::{CanConfig, Codec, Finger, Frame, MessageKind};
use crate::config::check::Violation;
use crate::config::duration::Millis;
use crate::drive::DriveConfig;
use crate::rt::Histogram;
use embedded_can::Frame as _;
use serde::{Deserialize, Serialize};

/// How the daemon paces its period.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CycleMode {
    /// Free-running: the sensor boards and drives send on their own timers
    /// and the daemon ticks on its own (a sample waits 0–1 period).
    #[default]
    Free,
    /// The daemon sends a SYNC each period, the nodes sample on it, and the
    /// tick runs once this cycle's inputs are in (or at the deadline).
    Sync,
}

/// The `[cycle]` section.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CycleConfig {
    /// `"free"` (default) or `"sync"`.
    pub mode: CycleMode,
    /// COB-ID of the SYNC (CiA 301 object 0x1005), default 0x080. Not
    /// base-relative; must not be one of this gripper's IDs.
    pub sync_cob_id: u16,
    /// Synchronous counter overflow value (CiA 301 object 0x1019): 0 = SYNC
    /// without data; 2..=240 = a 1-byte counter 1..=value.
    pub sync_counter_overflow: u8,
    /// After the SYNC, tick at the latest this long later even if an input
    /// is missing [ms]; below the control period. The default 0.7 ms covers
    /// a real 1 Mbit/s bus: SYNC plus the four answers take 0.48 ms on the
    /// wire, 0.59 ms with worst-case bit stuffing (`docs/can-protocol.md`),
    /// and leaves 0.3 ms for the tick and the two commands.
    pub input_deadline_ms: Millis,
}

impl Default for CycleConfig {
    fn default() -> Self {
        Self {
            mode: CycleMode::Free,
            sync_cob_id: SYNC_COB_ID_DEFAULT,
            sync_counter_overflow: 0,
            input_deadline_ms: Millis::new(0.7),
        }
    }
}

/// A `[cycle]` value that is not allowed; names the key (`cycle.*`).
pub type CycleConfigError = Violation;

impl CycleConfig {
    /// Checks every key against the control period [s] and the gripper's
    /// `can.base_id`.
    pub fn validate(&self, period_s: f64, base_id: u16) -> Result<(), CycleConfigError> {
        let fail = |key: &str, value: String, allowed| {
            Err(Violation::new(format!("cycle.{key}"), value, allowed))
        };
        if self.sync_cob_id > 0x7FF {
            return fail(
                "sync_cob_id",
                format!("{:#x}", self.sync_cob_id),
                "a standard 11-bit ID (<= 0x7FF)",
            );
        }
        if (base_id..base_id + crate::can::spec::ID_SPAN).contains(&self.sync_cob_id) {
            return fail(
                "sync_cob_id",
                format!("{:#x}", self.sync_cob_id),
                "outside this gripper's IDs can.base_id ..= can.base_id + 0xF",
            );
        }
        let o = self.sync_counter_overflow;
        if o == 1 || o > SYNC_COUNTER_OVERFLOW_MAX {
            return fail(
                "sync_counter_overflow",
                o.to_string(),
                "0 (no counter) or 2..=240 (CiA 301 object 0x1019)",
            );
        }
        let d = self.input_deadline_ms.ms();
        if !(d.is_finite() && d > 0.0 && d < period_s * 1e3) {
            return fail(
                "input_deadline_ms",
                d.to_string(),
                "a time > 0 and below control.period",
            );
        }
        Ok(())
    }

    /// The SYNC producer of this configuration.
    pub fn producer(&self) -> Result<SyncProducer, SyncError> {
        SyncProducer::new(self.sync_cob_id, self.sync_counter_overflow)
    }
}

/// Counters of the cycle (monotonic since start).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CycleCounters {
    /// SYNCs produced (cycles opened).
    pub cycles: u64,
    /// Cycles whose four inputs were all in before the deadline.
    pub complete: u64,
    /// Cycles that ticked at the deadline with an input missing.
    pub incomplete: u64,
    /// Per input stream (sensor 0, sensor 1, drive 0, drive 1): cycles it missed.
    pub missed: [u64; 4],
    /// SYNC → all inputs in [ns], complete cycles only.
    pub inputs_after_sync: Histogram,
}

/// The four inputs of a cycle: sensors 0, 1 and drives 0, 1.
const INPUTS: [MessageKind; 4] = [
    MessageKind::SensorSample(Finger::Right),
    MessageKind::SensorSample(Finger::Left),
    MessageKind::MotorFeedback(Finger::Right),
    MessageKind::MotorFeedback(Finger::Left),
];
/// Most input frames per cycle: two sensors and two frames per drive (a
/// CiA 402 drive answers a SYNC with TPDO1 and TPDO2).
const MAX_INPUTS: usize = 6;

/// How an input frame is recognised.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Input {
    /// Not used.
    None,
    /// A proxgrip frame: this ID, DLC and a valid CRC byte.
    Proxgrip { id: u16, dlc: u8 },
    /// A CANopen PDO on this COB-ID (its drive backend checks the content).
    Pdo { id: u16 },
}

/// The cycle state of one gripper.
#[derive(Debug, Clone, Copy)]
pub struct Cycle {
    mode: CycleMode,
    /// `None` only for an unvalidated configuration: then no SYNC goes out
    /// and every cycle waits to its deadline.
    producer: Option<SyncProducer>,
    inputs: [Input; MAX_INPUTS],
    /// Reported stream (sensor 0, sensor 1, drive 0, drive 1) of each input.
    stream: [usize; MAX_INPUTS],
    all_in: u8,
    deadline_after_ns: u64,
    sync_ns: u64,
    counter: Option<u8>,
    arrived: u8,
    complete_ns: Option<u64>,
    open: bool,
    counters: CycleCounters,
}

impl Cycle {
    /// The cycle of a validated configuration.
    pub fn new(cfg: &CycleConfig, codec: &Codec) -> Self {
        let mut inputs = [Input::None; MAX_INPUTS];
        for (i, k) in INPUTS.iter().enumerate() {
            inputs[i] = Input::Proxgrip {
                id: codec.id(*k),
                dlc: k.spec().dlc,
            };
        }
        Self {
            mode: cfg.mode,
            producer: cfg.producer().ok(),
            inputs,
            stream: [0, 1, 2, 3, 2, 3],
            all_in: 0b1111,
            deadline_after_ns: cfg.input_deadline_ms.ns(),
            sync_ns: 0,
            counter: None,
            arrived: 0,
            complete_ns: None,
            open: false,
            counters: CycleCounters::default(),
        }
    }

    /// The cycle of validated `[cycle]`, `[can]` and `[drive]` sections:
    /// with `[drive] protocol = "cia402"` a drive's inputs are its two TPDOs
    /// (0x180 + node, 0x280 + node) instead of the proxgrip `MotorFeedback`.
    pub fn for_config(cycle: &CycleConfig, can: &CanConfig, drive: &DriveConfig) -> Self {
        let mut c = Self::new(cycle, &Codec::from_config(can));
        if let (crate::drive::DriveProtocol::Cia402, Some(k)) = (drive.protocol, drive.cia402) {
            for (j, n) in k.node_ids.iter().enumerate() {
                c.inputs[2 + j] = Input::Pdo {
                    id: 0x180 + u16::from(*n),
                };
                c.inputs[4 + j] = Input::Pdo {
                    id: 0x280 + u16::from(*n),
                };
            }
            c.all_in = 0b11_1111;
        }
        c
    }

    /// The mode.
    pub fn mode(&self) -> CycleMode {
        self.mode
    }

    /// The SYNC producer (COB-ID, counter overflow value).
    pub fn producer(&self) -> Option<&SyncProducer> {
        self.producer.as_ref()
    }

    /// Opens the cycle whose SYNC goes out at `now_ns`; returns that SYNC.
    pub fn open(&mut self, now_ns: u64) -> Option<Frame> {
        let (f, c) = match &mut self.producer {
            Some(p) => {
                let (f, c) = p.next_frame();
                (Some(f), c)
            }
            None => (None, None),
        };
        self.sync_ns = now_ns;
        self.counter = c;
        self.arrived = 0;
        self.complete_ns = None;
        self.open = true;
        self.counters.cycles += 1;
        f
    }

    /// Shows the cycle one received frame; returns whether it completed the
    /// cycle. Only a frame of an input stream with the right DLC and CRC,
    /// received at or after the SYNC, counts (the core decodes it fully).
    pub fn note(&mut self, frame: &Frame) -> bool {
        if !self.open || self.arrived == self.all_in || frame.timestamp_ns() < self.sync_ns {
            return false;
        }
        if frame.is_remote_frame() || frame.is_extended() {
            return false;
        }
        let raw = frame.raw_id();
        let Some(i) = self.inputs.iter().position(|inp| match *inp {
            Input::None => false,
            Input::Proxgrip { id, dlc } => {
                u32::from(id) == raw
                    && frame.dlc() as u8 == dlc
                    && frame.data()[0] == checksum(id, frame.data())
            }
            Input::Pdo { id } => u32::from(id) == raw,
        }) else {
            return false;
        };
        self.arrived |= 1 << i;
        if self.arrived == self.all_in {
            let t = frame.timestamp_ns();
            self.complete_ns = Some(t);
            return true;
        }
        false
    }

    /// All four inputs of this cycle are in.
    pub fn complete(&self) -> bool {
        self.arrived == self.all_in
    }

    /// When the tick runs at the latest [ns].
    pub fn deadline_ns(&self) -> u64 {
        self.sync_ns + self.deadline_after_ns
    }

    /// When this cycle's SYNC went out [ns].
    pub fn sync_ns(&self) -> u64 {
        self.sync_ns
    }

    /// The counter of this cycle's SYNC, if it carries one.
    pub fn counter(&self) -> Option<u8> {
        self.counter
    }

    /// Closes the cycle (the tick is about to run); counts its outcome.
    pub fn close(&mut self) {
        if !std::mem::replace(&mut self.open, false) {
            return;
        }
        let c = &mut self.counters;
        match self.complete_ns {
            Some(t) => {
                c.complete += 1;
                c.inputs_after_sync.record(t.saturating_sub(self.sync_ns));
            }
            None => {
                c.incomplete += 1;
                let mut missed = [false; 4];
                for i in 0..MAX_INPUTS {
                    let bit = 1 << i;
                    if self.all_in & bit != 0 && self.arrived & bit == 0 {
                        missed[self.stream[i]] = true;
                    }
                }
                for (m, x) in c.missed.iter_mut().zip(missed) {
                    *m += u64::from(x);
                }
            }
        }
    }

    /// Counters.
    pub fn counters(&self) -> &CycleCounters {
        &self.counters
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can::codec::{MotorFeedback, SensorSample};
    use crate::can::Message;

    fn frames(codec: &Codec, ts: u64) -> Vec<Frame> {
        let s = SensorSample {
            rli: 0.0015,
            tof: 0.1,
            tof_below_min: false,
            tof_out_of_range: false,
            rli_saturated: false,
            sensor_fault: false,
            sample_time_us: 1,
        };
        let fb = MotorFeedback {
            position: 0.01,
            velocity: 0.0,
            status: Default::default(),
        };
        [
            Message::SensorSample(Finger::Right, s),
            Message::SensorSample(Finger::Left, s),
            Message::MotorFeedback(Finger::Right, fb),
            Message::MotorFeedback(Finger::Left, fb),
        ]
        .iter()
        .map(|m| codec.encode(m, 0).unwrap().with_timestamp(ts))
        .collect()
    }

    fn sync_cycle() -> (Cycle, Codec) {
        let codec = Codec::new(0x100, 2);
        let cfg = CycleConfig {
            mode: CycleMode::Sync,
            sync_counter_overflow: 4,
            ..CycleConfig::default()
        };
        (Cycle::new(&cfg, &codec), codec)
    }

    #[test]
    fn four_valid_inputs_after_the_sync_complete_the_cycle() {
        let (mut c, codec) = sync_cycle();
        let sync = c.open(1_000_000).unwrap();
        assert_eq!((sync.raw_id(), sync.data()), (0x080, &[1u8][..]));
        assert_eq!(c.deadline_ns(), 1_700_000);
        let f = frames(&codec, 1_000_100);
        assert!(!c.note(&f[0]) && !c.note(&f[0]), "a repeat is no new input");
        assert!(!c.note(&f[1]) && !c.note(&f[2]));
        assert!(c.note(&f[3]) && c.complete());
        c.close();
        let k = c.counters();
        assert_eq!((k.cycles, k.complete, k.incomplete), (1, 1, 0));
        assert_eq!(k.inputs_after_sync.summary().max, 100);
        assert_eq!(
            c.open(2_000_000).unwrap().data(),
            &[2u8][..],
            "the counter counts"
        );
        assert!(!c.complete());
    }

    #[test]
    fn stale_corrupt_and_foreign_frames_do_not_count() {
        let (mut c, codec) = sync_cycle();
        c.open(1_000_000);
        let before = frames(&codec, 999_999);
        for f in &before {
            assert!(!c.note(f), "received before the SYNC: the previous cycle's");
        }
        let mut bad = frames(&codec, 1_000_001);
        bad[0].data_mut()[3] ^= 1;
        assert!(!c.note(&bad[0]), "CRC");
        let other = Frame::new_standard(0x123, &[0; 8])
            .unwrap()
            .with_timestamp(1_000_001);
        assert!(!c.note(&other));
        for f in &bad[1..] {
            c.note(f);
        }
        assert!(!c.complete());
        c.close();
        let k = c.counters();
        assert_eq!((k.incomplete, k.missed), (1, [1, 0, 0, 0]));
        c.close();
        assert_eq!(c.counters().incomplete, 1, "closing twice counts once");
    }

    #[test]
    fn config_is_checked_against_the_period_and_the_gripper_ids() {
        let ok = CycleConfig::default();
        ok.validate(0.001, 0x100).unwrap();
        // The key below `cycle.`.
        let bad = |c: CycleConfig| c.validate(0.001, 0x100).unwrap_err().key[6..].to_string();
        let c = |f: fn(&mut CycleConfig)| {
            let mut c = CycleConfig::default();
            f(&mut c);
            c
        };
        assert_eq!(bad(c(|c| c.sync_cob_id = 0x105)), "sync_cob_id");
        assert_eq!(bad(c(|c| c.sync_cob_id = 0x800)), "sync_cob_id");
        assert_eq!(
            bad(c(|c| c.sync_counter_overflow = 1)),
            "sync_counter_overflow"
        );
        assert_eq!(
            bad(c(|c| c.sync_counter_overflow = 241)),
            "sync_counter_overflow"
        );
        assert_eq!(
            bad(c(|c| c.input_deadline_ms = Millis::new(1.0))),
            "input_deadline_ms"
        );
        assert_eq!(
            bad(c(|c| c.input_deadline_ms = Millis::new(f64::NAN))),
            "input_deadline_ms"
        );
        let t: CycleConfig =
            toml::from_str("mode = \"sync\"\nsync_counter_overflow = 240").unwrap();
        assert_eq!((t.mode, t.sync_counter_overflow), (CycleMode::Sync, 240));
        assert!(toml::from_str::<CycleConfig>("mode = \"lockstep\"").is_err());
    }
}
