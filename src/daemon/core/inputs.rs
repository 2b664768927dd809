//! The core's inputs: the demux of a frame on the gripper's ID block (E2E
//! check, sensor samples through their clock, proxgrip drive feedback to the
//! backends, foreign masters), the E2E error window, readiness, and the
//! controller sample built from the newest frames.

use super::clock::SensorIn;
use super::timers::stamp;
use super::Core;
use crate::can::codec::SensorSample;
use crate::can::{DecodeError, Frame, Message};
use crate::control::Sample;

impl Core {
    /// Whether `frame` is on the gripper's ID block (sensors, proxgrip
    /// drives, our own IDs).
    pub(super) fn on_block(&self, frame: &Frame) -> bool {
        u16::try_from(frame.raw_id())
            .ok()
            .and_then(|id| self.codec.kind_of(id))
            .is_some()
    }

    /// A frame on the block, or one no drive backend took: E2E-checked and
    /// decoded, then handed to what it is for, or counted as lost, foreign
    /// or bad.
    pub(super) fn demux(&mut self, now_ns: u64, frame: &Frame) {
        let result = self.codec.decode_checked(frame, &mut self.e2e);
        self.counters.decode.record(&result);
        let rx_ns = stamp(frame.timestamp_ns()).unwrap_or(now_ns);
        match result {
            Ok(d) => {
                self.counters.lost_frames += u64::from(d.lost);
                match d.message {
                    Message::SensorSample(f, s) => self.on_sample(f.index(), s, rx_ns),
                    Message::MotorFeedback(f, m) => {
                        match self.drives.on_proxgrip_feedback(f, m, rx_ns) {
                            Some(j) => self.refresh_drive(j, now_ns),
                            // proxgrip feedback while the drives speak another
                            // protocol: a misconfigured node; never a sample.
                            None => self.counters.bad_frames += 1,
                        }
                    }
                    Message::MotorCommand(..) | Message::Status(_) => {
                        // Another node speaks with our master IDs: a misconfigured bus.
                        self.counters.foreign_master += 1;
                        self.e2e_error(now_ns);
                    }
                }
                self.check_ready(now_ns);
            }
            Err(DecodeError::UnknownId { .. }) => {} // another device on a shared bus
            // The start-up backlog (frames queued between opening the socket
            // and the first tick) may have overflowed the socket: frames
            // dropped here, not on the bus. Before the first tick a counter
            // jump or repeat only resyncs its stream (the checker already
            // took the new counter) and counts as lost, not as an E2E error;
            // checksum, DLC and range errors still count. Nothing is
            // commanded before the first tick, and a slow start-up must not
            // latch `e2e_errors`.
            Err(DecodeError::CounterJump { .. } | DecodeError::Repeated { .. })
                if self.counters.ticks == 0 =>
            {
                self.counters.lost_frames += 1;
            }
            Err(_) => {
                self.counters.bad_frames += 1;
                self.e2e_error(now_ns);
            }
        }
    }

    /// Finger j's sensor sample received at `rx_ns`: mapped into loop time,
    /// or rejected as stale.
    fn on_sample(&mut self, j: usize, s: SensorSample, rx_ns: u64) {
        self.counters.rli_saturated += u64::from(s.rli_saturated);
        self.counters.tof_below_min += u64::from(s.tof_below_min);
        match self.clocks[j].map(s.sample_time_us, rx_ns) {
            Some((t_ns, resync)) => {
                self.counters.clock_resyncs += u64::from(resync);
                self.sensors[j] = Some(SensorIn {
                    msg: s,
                    rx_ns,
                    t_ns,
                });
                self.timers.sensor_heard(j, rx_ns);
            }
            None => self.counters.stale_samples += 1,
        }
    }

    fn e2e_error(&mut self, now_ns: u64) {
        self.e2e_window.record(now_ns);
    }

    /// All four streams have arrived: ready from now on.
    pub(super) fn check_ready(&mut self, now_ns: u64) {
        if self.ready_since_ns.is_none()
            && self.sensors.iter().all(Option::is_some)
            && self.feedback.iter().all(Option::is_some)
        {
            self.ready_since_ns = Some(now_ns);
            // Hold where the fingers are: a daemon restarted mid-grasp
            // must not open them and drop the object. `release` opens.
            self.hold_target = self.positions().unwrap_or(self.x_open);
        }
    }

    /// How far apart the newest sensor and feedback frames were received [s].
    pub(super) fn frame_skew_s(&self) -> f64 {
        let mut skew = 0u64;
        for j in 0..2 {
            if let (Some(s), Some(f)) = (self.sensors[j], self.feedback[j]) {
                skew = skew.max(s.rx_ns.abs_diff(f.rx_ns));
            }
        }
        skew as f64 * 1e-9
    }

    /// Both fingers' positions, once both drives have reported one.
    pub(super) fn positions(&self) -> Option<[f64; 2]> {
        match (&self.feedback[0], &self.feedback[1]) {
            (Some(a), Some(b)) => Some([a.position, b.position]),
            _ => None,
        }
    }

    /// The controller sample from the latest frames.
    pub(super) fn sample(&self) -> Option<Sample> {
        let (s0, s1) = (self.sensors[0]?, self.sensors[1]?);
        let (f0, f1) = (self.feedback[0]?, self.feedback[1]?);
        let t_xi = [s0.t_ns as f64 * 1e-9, s1.t_ns as f64 * 1e-9];
        Some(Sample {
            t: t_xi[0].max(t_xi[1]),
            t_xi,
            x: [f0.position, f1.position],
            v: [f0.velocity, f1.velocity],
            xi: [s0.msg.rli, s1.msg.rli],
            l: [s0.msg.tof, s1.msg.tof],
            l_valid: [!s0.msg.tof_out_of_range, !s1.msg.tof_out_of_range],
        })
    }
}
