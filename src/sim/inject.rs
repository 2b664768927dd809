//! Bus-level fault injection of the simulated gripper: what happens to its
//! frames between the nodes and the wire. Sans-IO: the real-time runner
//! ([`super::realtime`]) hands each tick's frames to [`BusInjector::process`]
//! and sends what comes out.
//!
//! - **Delay / jitter** of sensor frames: held in a fixed-size queue
//!   ([`QUEUE`] entries), released at `sent + delay + U(0, jitter)`, never
//!   before an earlier frame of the same stream (a CAN controller keeps the
//!   order of one ID). A full queue drops the frame and counts it.
//! - **Garbage** frames with our sensor/feedback IDs: wrong DLC or a random
//!   payload (so a bad CRC, a reserved bit or an out-of-range value).
//! - **Flood**: 8-byte frames with a high-priority ID (default 0x001).
//!
//! Everything is bounded: rates by [`super::node::limits`] and per tick by
//! [`MAX_GARBAGE_PER_TICK`] / [`MAX_FLOOD_PER_TICK`]; a flood stops by itself
//! after [`FLOOD_MAX_NS`] and stays off until `flood_per_s` is set to 0 and
//! back. Nothing allocates.

use super::node::SimFaults;
use crate::can::{Codec, Frame, MessageKind};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// Delay queue size [frames] (500 ms of both sensor streams at 1 kHz fit).
pub const QUEUE: usize = 1024;
/// Garbage frames per tick at most.
pub const MAX_GARBAGE_PER_TICK: u32 = 4;
/// Flood frames per tick at most.
pub const MAX_FLOOD_PER_TICK: u32 = 32;
/// A flood switches itself off after this long [ns].
pub const FLOOD_MAX_NS: u64 = 30_000_000_000;

/// What the injector did, since start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct InjectStats {
    /// Sensor frames that went through the delay queue.
    pub delayed: u64,
    /// Sensor frames dropped because the delay queue was full.
    pub queue_overflow: u64,
    /// Garbage frames produced.
    pub garbage: u64,
    /// Flood frames produced.
    pub flood: u64,
    /// Floods that hit [`FLOOD_MAX_NS`] and stopped.
    pub flood_timeouts: u64,
}

/// The bus side of the simulated gripper.
#[derive(Debug, Clone)]
pub struct BusInjector {
    /// (release time, sequence, stream 0/1, frame).
    queue: [Option<(u64, u64, usize, Frame)>; QUEUE],
    seq: u64,
    queued: [usize; 2],
    last_release: [u64; 2],
    ids: [u16; 4],
    rng: Pcg64,
    garbage_acc: f64,
    flood_acc: f64,
    flood_since_ns: Option<u64>,
    flood_expired: bool,
    flood_seq: u64,
    stats: InjectStats,
}

impl BusInjector {
    /// An injector for the gripper with `codec`'s IDs.
    pub fn new(codec: &Codec, seed: u64) -> Self {
        use crate::can::Finger::{Left, Right};
        Self {
            queue: [None; QUEUE],
            seq: 0,
            queued: [0; 2],
            last_release: [0; 2],
            ids: [
                codec.id(MessageKind::SensorSample(Right)),
                codec.id(MessageKind::SensorSample(Left)),
                codec.id(MessageKind::MotorFeedback(Right)),
                codec.id(MessageKind::MotorFeedback(Left)),
            ],
            rng: Pcg64::seed_from_u64(seed ^ 0x1_2ec7),
            garbage_acc: 0.0,
            flood_acc: 0.0,
            flood_since_ns: None,
            flood_expired: false,
            flood_seq: 0,
            stats: InjectStats::default(),
        }
    }

    /// Counters.
    pub fn stats(&self) -> InjectStats {
        self.stats
    }

    /// Frames waiting in the delay queue.
    pub fn queued(&self) -> usize {
        self.queued[0] + self.queued[1]
    }

    fn enqueue(&mut self, at_ns: u64, stream: usize, f: Frame) {
        let at = at_ns.max(self.last_release[stream]);
        match self.queue.iter_mut().find(|e| e.is_none()) {
            Some(slot) => {
                self.seq += 1;
                *slot = Some((at, self.seq, stream, f));
                self.last_release[stream] = at;
                self.queued[stream] += 1;
                self.stats.delayed += 1;
            }
            None => self.stats.queue_overflow += 1,
        }
    }

    /// One tick at `now_ns`, `dt_ns` after the previous one: takes the node's
    /// frames (`[sensor0, sensor1, feedback0, feedback1]`, as
    /// [`super::node::SimGripper::tick`] returns them) and calls `send` for
    /// each frame to put on the bus now, in order.
    pub fn process(
        &mut self,
        now_ns: u64,
        dt_ns: u64,
        faults: &SimFaults,
        frames: &[Option<Frame>; 4],
        mut send: impl FnMut(&Frame),
    ) {
        let delay_ns = (faults.sensor_delay_ms * 1e6) as u64;
        let jitter_ns = (faults.sensor_jitter_ms * 1e6) as u64;
        for (j, f) in frames.iter().enumerate() {
            let Some(f) = f else { continue };
            // A sensor frame goes through the queue while a delay is set or
            // earlier frames of its stream still wait (order is kept).
            if j < 2 && (delay_ns > 0 || jitter_ns > 0 || self.queued[j] > 0) {
                let extra = if jitter_ns > 0 {
                    self.rng.gen_range(0..=jitter_ns)
                } else {
                    0
                };
                self.enqueue(now_ns + delay_ns + extra, j, *f);
            } else {
                send(f);
            }
        }
        // Due frames, oldest release first (ties: first queued first).
        while self.queued() > 0 {
            let Some(i) = self
                .queue
                .iter()
                .enumerate()
                .filter_map(|(i, e)| {
                    e.filter(|(at, ..)| *at <= now_ns)
                        .map(|(at, seq, ..)| (at, seq, i))
                })
                .min()
                .map(|(.., i)| i)
            else {
                break;
            };
            if let Some((_, _, stream, f)) = self.queue[i].take() {
                self.queued[stream] -= 1;
                send(&f);
            }
        }
        let dt = dt_ns as f64 * 1e-9;
        self.garbage(faults, dt, &mut send);
        self.flood(now_ns, faults, dt, &mut send);
    }

    fn garbage(&mut self, faults: &SimFaults, dt: f64, send: &mut impl FnMut(&Frame)) {
        if faults.garbage_per_s <= 0.0 {
            self.garbage_acc = 0.0;
            return;
        }
        self.garbage_acc =
            (self.garbage_acc + faults.garbage_per_s * dt).min(f64::from(MAX_GARBAGE_PER_TICK));
        while self.garbage_acc >= 1.0 {
            self.garbage_acc -= 1.0;
            let k = self.rng.gen_range(0..4);
            let right_dlc = if k < 2 { 8 } else { 7 };
            let dlc = if self.rng.gen_bool(0.5) {
                right_dlc
            } else {
                // Any DLC but the right one.
                let d = self.rng.gen_range(0..8usize);
                if d >= right_dlc {
                    d + 1
                } else {
                    d
                }
            };
            let mut data = [0u8; 8];
            self.rng.fill(&mut data[..]);
            if let Some(f) = Frame::new_standard(self.ids[k], &data[..dlc]) {
                self.stats.garbage += 1;
                send(&f);
            }
        }
    }

    fn flood(&mut self, now_ns: u64, faults: &SimFaults, dt: f64, send: &mut impl FnMut(&Frame)) {
        if faults.flood_per_s <= 0.0 {
            self.flood_since_ns = None;
            self.flood_expired = false;
            self.flood_acc = 0.0;
            return;
        }
        if self.flood_expired {
            return;
        }
        let since = *self.flood_since_ns.get_or_insert(now_ns);
        if now_ns.saturating_sub(since) > FLOOD_MAX_NS {
            self.flood_expired = true;
            self.stats.flood_timeouts += 1;
            return;
        }
        self.flood_acc =
            (self.flood_acc + faults.flood_per_s * dt).min(f64::from(MAX_FLOOD_PER_TICK));
        while self.flood_acc >= 1.0 {
            self.flood_acc -= 1.0;
            self.flood_seq += 1;
            if let Some(f) = Frame::new_standard(faults.flood_id, &self.flood_seq.to_le_bytes()) {
                self.stats.flood += 1;
                send(&f);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can::CanConfig;

    fn frames(n: u8) -> [Option<Frame>; 4] {
        let f = |id| Frame::new_standard(id, &[n; 8]);
        [f(0x102), f(0x103), f(0x104), None]
    }

    fn run(inj: &mut BusInjector, faults: &SimFaults, ticks: u64) -> Vec<(u64, Frame)> {
        let mut out = Vec::new();
        for t in 0..ticks {
            let now = (t + 1) * 1_000_000;
            inj.process(now, 1_000_000, faults, &frames(t as u8), |f| {
                out.push((now, *f))
            });
        }
        out
    }

    fn inj() -> BusInjector {
        BusInjector::new(&Codec::from_config(&CanConfig::default()), 1)
    }

    #[test]
    fn no_faults_pass_everything_through_at_once() {
        let out = run(&mut inj(), &SimFaults::default(), 10);
        assert_eq!(out.len(), 30);
        assert!(out
            .chunks(3)
            .enumerate()
            .all(|(t, c)| c.iter().all(|(at, _)| *at == (t as u64 + 1) * 1_000_000)));
    }

    #[test]
    fn delay_and_jitter_hold_sensor_frames_in_order() {
        let faults = SimFaults {
            sensor_delay_ms: 5.0,
            sensor_jitter_ms: 3.0,
            ..SimFaults::default()
        };
        let mut i = inj();
        let out = run(&mut i, &faults, 100);
        for id in [0x102u32, 0x103] {
            let s: Vec<_> = out.iter().filter(|(_, f)| f.raw_id() == id).collect();
            assert!(s.len() >= 90, "{}", s.len());
            // Sent in order, each at least 5 ms and at most 8 ms + order slack late.
            for (k, (at, f)) in s.iter().enumerate() {
                assert_eq!(f.data8()[0], k as u8, "order of {id:#x}");
                let sent = (k as u64 + 1) * 1_000_000;
                assert!(*at >= sent + 5_000_000, "{at} {sent}");
            }
        }
        // Feedback is not delayed.
        assert_eq!(out.iter().filter(|(_, f)| f.raw_id() == 0x104).count(), 100);
        assert!(i.queued() <= 2 * 9);
        assert_eq!(i.stats().queue_overflow, 0);
    }

    #[test]
    fn queue_holds_the_largest_valid_delay_and_is_bounded() {
        let mut faults = SimFaults {
            sensor_delay_ms: crate::sim::node::limits::MAX_DELAY_MS,
            ..SimFaults::default()
        };
        let mut i = inj();
        let _ = run(&mut i, &faults, 1000);
        assert_eq!(i.stats().queue_overflow, 0);
        // Beyond the validated bound the queue overflows instead of growing.
        faults.sensor_delay_ms = 2000.0;
        let mut i = inj();
        let _ = run(&mut i, &faults, 1000);
        assert_eq!(i.queued(), QUEUE);
        assert!(i.stats().queue_overflow > 0);
    }

    #[test]
    fn garbage_and_flood_are_rate_bounded() {
        let faults = SimFaults {
            garbage_per_s: 1e6, // validate() refuses this; the injector caps it anyway
            flood_per_s: 1e9,
            ..SimFaults::default()
        };
        let mut i = inj();
        let out = run(&mut i, &faults, 100);
        let s = i.stats();
        assert_eq!(s.garbage, 100 * u64::from(MAX_GARBAGE_PER_TICK));
        assert_eq!(s.flood, 100 * u64::from(MAX_FLOOD_PER_TICK));
        assert_eq!(
            out.iter().filter(|(_, f)| f.raw_id() == 0x001).count(),
            3200
        );
        let codec = Codec::from_config(&CanConfig::default());
        let bad = out
            .iter()
            .filter(|(_, f)| (0x102..=0x105).contains(&f.raw_id()))
            .filter(|(_, f)| codec.decode(f).is_err())
            .count();
        // Random payloads pass the CRC with probability 1/256 at most.
        assert!(bad >= 390, "{bad}");
    }

    #[test]
    fn flood_stops_by_itself() {
        let faults = SimFaults {
            flood_per_s: 1000.0,
            ..SimFaults::default()
        };
        let mut i = inj();
        let mut n = 0;
        let step = 100_000_000;
        for t in 0..400u64 {
            i.process(t * step, step, &faults, &[None; 4], |_| n += 1);
        }
        assert_eq!(i.stats().flood_timeouts, 1);
        assert!(n <= (FLOOD_MAX_NS / step + 1) * u64::from(MAX_FLOOD_PER_TICK));
    }
}
