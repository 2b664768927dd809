//! A point-to-point in-memory CAN link between two nodes on two threads,
//! over a pair of lock-free SPSC rings (`rtrb`).
//!
//! Unlike [`MemBus`](super::MemBus) it takes no lock and allocates nothing
//! after creation, so it may sit in the real-time loop: `proxgripd --sim`
//! connects the daemon to its in-process simulated gripper with it, and the
//! zero-allocation test drives the real loop body through it. Frames are
//! stamped with CLOCK_MONOTONIC when sent, like a kernel receive timestamp.
//!
//! Waiting ([`CanTransport::wait_readable`]): each end has an eventfd
//! "doorbell" and a `waiting` flag. The waiter raises the flag, clears the
//! doorbell, looks at the ring once more and only then sleeps in `ppoll`. A
//! sender rings the peer's doorbell (one `write`) at the end of a burst —
//! [`CanTransport::flush`] (or when the endpoint is dropped) — and only while
//! that flag is up (taking it down), so a link nobody waits on costs no
//! syscall and a burst of frames wakes the peer once, not once per frame.
//! Frames sent without a flush are read when the peer next wakes. The flag and the
//! ring are ordered by SeqCst fences on both sides (the Dekker pattern): a
//! frame pushed while the receiver goes to sleep always wakes it.
//!
//! In virtual time ([`virtual_link`]) both ends share a [`VirtualClock`]:
//! frames are stamped with it, and a wait with nothing to read moves it to
//! the deadline instead of sleeping, so single-threaded tests stay
//! deterministic.

use super::frame::Frame;
use super::transport::{BusState, CanTransport, Rx, TransportError, TransportStats};
use crate::rt::clock::{now_ns, poll_readable_until};
use rtrb::{Consumer, Producer, RingBuffer};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::sync::atomic::{fence, AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

/// A virtual clock [ns] shared by both ends of a [`virtual_link`]; it only
/// moves forward. Cheap to clone; clones are the same clock.
#[derive(Debug, Clone, Default)]
pub struct VirtualClock(Arc<AtomicU64>);

impl VirtualClock {
    /// Now [ns].
    pub fn now(&self) -> u64 {
        self.0.load(Ordering::Acquire)
    }

    /// Moves the clock to `ns` if that is later than now.
    pub fn set(&self, ns: u64) {
        self.0.fetch_max(ns, Ordering::AcqRel);
    }
}

/// How an end stamps what it sends and which clock it waits on.
#[derive(Debug, Clone)]
enum Clock {
    /// CLOCK_MONOTONIC at send; waits sleep in `ppoll`.
    Monotonic,
    /// The sender's stamps are kept; waits never block.
    Kept,
    /// The shared virtual clock; waits move it.
    Virtual(VirtualClock),
}

/// The eventfd one end sleeps on and the flag that says it does.
#[derive(Debug)]
struct Doorbell {
    fd: Option<OwnedFd>,
    waiting: AtomicBool,
}

impl Doorbell {
    fn new() -> Self {
        // SAFETY: eventfd takes no pointers; a negative return is an error.
        let raw = unsafe { libc::eventfd(0, libc::EFD_NONBLOCK | libc::EFD_CLOEXEC) };
        // SAFETY: `raw` is a fresh eventfd we own (checked non-negative).
        let fd = (raw >= 0).then(|| unsafe { OwnedFd::from_raw_fd(raw) });
        Self {
            fd,
            waiting: AtomicBool::new(false),
        }
    }

    /// Wakes the owner if it is (about to be) asleep. Called after a push.
    /// Only the first push of a wait writes: taking the flag down means the
    /// frames that follow it in the same burst cost no syscall (the woken
    /// owner looks at the ring anyway).
    fn ring(&self) {
        fence(Ordering::SeqCst);
        if !self.waiting.swap(false, Ordering::Relaxed) {
            return;
        }
        if let Some(fd) = &self.fd {
            let one = 1u64.to_ne_bytes();
            // SAFETY: writes 8 bytes from a valid buffer to our eventfd. A
            // full counter (EAGAIN) already means "readable": ignored.
            let _ = unsafe { libc::write(fd.as_raw_fd(), one.as_ptr().cast(), 8) };
        }
    }

    fn clear(&self, fd: &OwnedFd) {
        let mut buf = [0u8; 8];
        // SAFETY: reads at most 8 bytes into a valid buffer; EAGAIN (already
        // zero) is fine on the non-blocking eventfd.
        let _ = unsafe { libc::read(fd.as_raw_fd(), buf.as_mut_ptr().cast(), 8) };
    }
}

/// One end of a [`link`].
pub struct RingEndpoint {
    tx: Producer<Frame>,
    rx: Consumer<Frame>,
    stats: TransportStats,
    clock: Clock,
    /// Rung by the peer when it sends to us.
    own: Arc<Doorbell>,
    /// Rung by us when we send to the peer.
    peer: Arc<Doorbell>,
    /// Frames pushed since the peer's doorbell was last rung.
    unrung: bool,
}

fn pair(capacity: usize, clock: Clock) -> (RingEndpoint, RingEndpoint) {
    let (a_tx, b_rx) = RingBuffer::new(capacity);
    let (b_tx, a_rx) = RingBuffer::new(capacity);
    let (bell_a, bell_b) = (Arc::new(Doorbell::new()), Arc::new(Doorbell::new()));
    let mk = |tx, rx, own: &Arc<Doorbell>, peer: &Arc<Doorbell>| RingEndpoint {
        tx,
        rx,
        stats: TransportStats::default(),
        clock: clock.clone(),
        own: own.clone(),
        peer: peer.clone(),
        unrung: false,
    };
    (
        mk(a_tx, a_rx, &bell_a, &bell_b),
        mk(b_tx, b_rx, &bell_b, &bell_a),
    )
}

/// Two connected endpoints, each holding `capacity` frames in flight per
/// direction, stamping with CLOCK_MONOTONIC. If no eventfd can be created,
/// [`CanTransport::wait_readable`] falls back to sleeping to the deadline.
pub fn link(capacity: usize) -> (RingEndpoint, RingEndpoint) {
    pair(capacity, Clock::Monotonic)
}

/// Two connected endpoints in virtual time: both stamp with, and wait on,
/// the returned clock, which the driver moves.
pub fn virtual_link(capacity: usize) -> (RingEndpoint, RingEndpoint, VirtualClock) {
    let clock = VirtualClock::default();
    let (a, b) = pair(capacity, Clock::Virtual(clock.clone()));
    (a, b, clock)
}

impl RingEndpoint {
    /// Keeps the sender's timestamps instead of stamping with the clock
    /// (for free-running drivers in virtual time; a wait never blocks).
    pub fn keep_timestamps(mut self) -> Self {
        self.clock = Clock::Kept;
        self
    }
}

impl RingEndpoint {
    fn ring_peer(&mut self) {
        if std::mem::replace(&mut self.unrung, false) {
            self.peer.ring();
        }
    }
}

impl Drop for RingEndpoint {
    fn drop(&mut self) {
        self.ring_peer();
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

    fn wait_readable(&mut self, until_ns: u64) -> Result<bool, TransportError> {
        if !self.rx.is_empty() {
            return Ok(true);
        }
        let fd = match &self.clock {
            Clock::Kept => return Ok(false),
            Clock::Virtual(c) => {
                c.set(until_ns);
                return Ok(false);
            }
            Clock::Monotonic => match &self.own.fd {
                Some(fd) => fd,
                None => {
                    crate::rt::clock::sleep_until_ns(until_ns).map_err(|_| TransportError::Io {
                        errno: libc::EINVAL,
                    })?;
                    return Ok(!self.rx.is_empty());
                }
            },
        };
        self.own.waiting.store(true, Ordering::Relaxed);
        fence(Ordering::SeqCst);
        self.own.clear(fd);
        let r = if self.rx.is_empty() {
            poll_readable_until(fd.as_raw_fd(), until_ns)
                .map_err(|errno| TransportError::Io { errno })
        } else {
            Ok(true)
        };
        self.own.waiting.store(false, Ordering::Relaxed);
        r.map(|woke| woke || !self.rx.is_empty())
    }

    fn now_ns(&self) -> u64 {
        match &self.clock {
            Clock::Virtual(c) => c.now(),
            Clock::Monotonic | Clock::Kept => now_ns(),
        }
    }

    fn try_send(&mut self, frame: &Frame) -> Result<(), TransportError> {
        let f = match &self.clock {
            Clock::Monotonic => frame.with_timestamp(now_ns()),
            Clock::Virtual(c) => frame.with_timestamp(c.now()),
            Clock::Kept => *frame,
        };
        match self.tx.push(f) {
            Ok(()) => {
                self.stats.tx += 1;
                self.unrung = true;
                Ok(())
            }
            Err(_) => {
                self.stats.tx_dropped_backpressure += 1;
                Err(TransportError::Backpressure)
            }
        }
    }

    fn flush(&mut self) {
        self.ring_peer();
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

    #[test]
    fn a_wait_sleeps_to_the_deadline_and_a_send_from_another_thread_wakes_it() {
        let (mut a, mut b) = link(8);
        let t0 = now_ns();
        assert_eq!(a.wait_readable(t0 + 3_000_000), Ok(false));
        assert!(now_ns() >= t0 + 3_000_000, "slept to the deadline");
        let f = Frame::new_standard(0x80, &[]).unwrap();
        let sender = std::thread::spawn(move || {
            std::thread::sleep(std::time::Duration::from_millis(20));
            b.try_send(&f).unwrap();
            b.try_send(&f).unwrap();
            b.flush();
            b
        });
        let t1 = now_ns();
        // A 10 s deadline: only the send can end this wait early.
        assert_eq!(a.wait_readable(t1 + 10_000_000_000), Ok(true));
        assert!(now_ns() - t1 < 5_000_000_000, "woken by the send");
        assert!(a.try_recv().unwrap().is_some() && a.try_recv().unwrap().is_some());
        drop(sender.join().unwrap());
        // Something waiting: returns at once, even with a past deadline.
        let (mut c, mut d) = link(2);
        d.try_send(&f).unwrap();
        assert_eq!(c.wait_readable(0), Ok(true));
    }

    #[test]
    fn a_virtual_wait_moves_the_shared_clock_instead_of_sleeping() {
        let (mut a, mut b, clock) = virtual_link(4);
        clock.set(1_000);
        let f = Frame::new_standard(0x80, &[]).unwrap();
        b.try_send(&f).unwrap();
        assert_eq!(a.wait_readable(5_000), Ok(true));
        assert_eq!(a.now_ns(), 1_000, "readable: the clock stays");
        assert_eq!(a.try_recv().unwrap().unwrap().timestamp_ns(), 1_000);
        assert_eq!(a.wait_readable(5_000), Ok(false));
        assert_eq!((a.now_ns(), b.now_ns()), (5_000, 5_000));
    }
}
