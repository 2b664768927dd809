//! A point-to-point in-memory CAN link between two nodes on two threads,
//! over a pair of lock-free SPSC rings (`rtrb`).
//!
//! Unlike [`MemBus`](super::MemBus) it takes no lock and allocates nothing
//! after creation, so it may sit in the real-time loop: `proxgripd --sim`
//! connects the daemon to its in-process simulated gripper with it, and the
//! zero-allocation test drives the real loop body through it. Frames are
//! stamped with CLOCK_MONOTONIC when sent, like a kernel receive timestamp.

use super::frame::Frame;
use super::transport::{BusState, CanTransport, Rx, TransportError, TransportStats};
use crate::rt::clock::now_ns;
use rtrb::{Consumer, Producer, RingBuffer};

/// One end of a [`link`].
pub struct RingEndpoint {
    tx: Producer<Frame>,
    rx: Consumer<Frame>,
    stats: TransportStats,
    stamp: bool,
}

/// Two connected endpoints, each holding `capacity` frames in flight per direction.
pub fn link(capacity: usize) -> (RingEndpoint, RingEndpoint) {
    let (a_tx, b_rx) = RingBuffer::new(capacity);
    let (b_tx, a_rx) = RingBuffer::new(capacity);
    let mk = |tx, rx| RingEndpoint {
        tx,
        rx,
        stats: TransportStats::default(),
        stamp: true,
    };
    (mk(a_tx, a_rx), mk(b_tx, b_rx))
}

impl RingEndpoint {
    /// Keeps the sender's timestamps instead of stamping with the clock
    /// (for drivers in virtual time).
    pub fn keep_timestamps(mut self) -> Self {
        self.stamp = false;
        self
    }
}

impl CanTransport for RingEndpoint {
    fn recv(&mut self) -> Result<Rx, TransportError> {
        match self.rx.pop() {
            Ok(f) => {
                self.stats.rx += 1;
                Ok(Rx::Data(f))
            }
            Err(_) => Ok(Rx::Empty),
        }
    }

    fn try_send(&mut self, frame: &Frame) -> Result<(), TransportError> {
        let f = if self.stamp {
            frame.with_timestamp(now_ns())
        } else {
            *frame
        };
        match self.tx.push(f) {
            Ok(()) => {
                self.stats.tx += 1;
                Ok(())
            }
            Err(_) => {
                self.stats.tx_dropped_backpressure += 1;
                Err(TransportError::Backpressure)
            }
        }
    }

    fn bus_state(&self) -> BusState {
        BusState::ErrorActive
    }

    fn stats(&self) -> TransportStats {
        self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use embedded_can::Frame as _;

    #[test]
    fn frames_cross_both_ways_and_overflow_is_backpressure() {
        let (mut a, mut b) = link(2);
        let f = Frame::new_standard(0x123, &[1, 2, 3]).unwrap();
        a.try_send(&f).unwrap();
        a.try_send(&f).unwrap();
        assert_eq!(a.try_send(&f), Err(TransportError::Backpressure));
        let got = b.try_recv().unwrap().unwrap();
        assert_eq!(got.data(), f.data());
        assert!(got.timestamp_ns() > 0);
        b.try_send(&f).unwrap();
        assert!(a.try_recv().unwrap().is_some());
        assert_eq!(a.stats().tx_dropped_backpressure, 1);
    }
}
