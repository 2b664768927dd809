//! An in-memory CAN bus for tests and the in-process simulator, with
//! deterministic fault injection and a virtual clock.
//!
//! One [`MemBus`] holds any number of named endpoints; each endpoint receives
//! the frames every *other* endpoint sends (like SocketCAN without
//! `recv_own_msgs`). Frames are stamped with the bus's virtual time at
//! delivery, which the driver sets with [`MemBus::set_now`]/[`MemBus::advance`].
//!
//! [`CanTransport::wait_readable`] never sleeps: it moves the virtual clock to
//! the next delivery due by the deadline, or to the deadline.
//!
//! The state sits behind a `Mutex` so a simulator and a daemon may run on two
//! threads. That lock makes this bus unfit for the real-time path; there the
//! SocketCAN transport is used.

use super::frame::Frame;
use super::transport::{BusState, CanTransport, ErrorFrame, Rx, TransportError, TransportStats};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::sync::{Arc, Mutex, MutexGuard};

/// Faults applied to one endpoint: on what it receives, and on what it sends.
///
/// Rates are probabilities per frame in 0..=1. The default injects nothing.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FaultConfig {
    /// RX: probability that a frame starts a drop burst.
    pub drop_rate: f64,
    /// RX: frames dropped after the first one of a burst (0 = single drops).
    pub drop_burst: u32,
    /// RX: fixed delivery delay [ns].
    pub delay_ns: u64,
    /// RX: extra uniform random delay 0..=jitter [ns]; can reorder frames.
    pub jitter_ns: u64,
    /// RX: probability that a frame is delivered twice.
    pub duplicate_rate: f64,
    /// RX: probability that one random payload bit is flipped.
    pub corrupt_rate: f64,
    /// TX: everything this endpoint sends vanishes (a dead node).
    pub silenced: bool,
    /// TX: probability that a send fails with [`TransportError::Backpressure`].
    pub backpressure_rate: f64,
}

/// Default per-endpoint receive queue length (frames), like a socket buffer.
pub const DEFAULT_QUEUE: usize = 4096;

#[derive(Clone, Copy)]
enum Item {
    Data(Frame),
    Error(ErrorFrame),
}

/// A queued delivery; ordered by (due time, sequence) only.
struct Pending {
    at: u64,
    seq: u64,
    item: Item,
}

impl PartialEq for Pending {
    fn eq(&self, other: &Self) -> bool {
        (self.at, self.seq) == (other.at, other.seq)
    }
}
impl Eq for Pending {}
impl PartialOrd for Pending {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Pending {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        (self.at, self.seq).cmp(&(other.at, other.seq))
    }
}

struct Node {
    name: String,
    faults: FaultConfig,
    burst_left: u32,
    // Min-heap on (deliver_at, seq): in time order, FIFO among equal times.
    queue: BinaryHeap<Reverse<Pending>>,
    state: BusState,
    stats: TransportStats,
}

struct Inner {
    now_ns: u64,
    seq: u64,
    capacity: usize,
    rng: Pcg64,
    nodes: Vec<Node>,
}

impl Inner {
    fn enqueue(&mut self, to: usize, at: u64, item: Item) {
        let node = &mut self.nodes[to];
        if node.queue.len() >= self.capacity {
            node.stats.rx_overflow += 1;
            return;
        }
        self.seq += 1;
        node.queue.push(Reverse(Pending {
            at,
            seq: self.seq,
            item,
        }));
    }

    /// Deliver `frame` from `from` to every other node through its RX faults.
    fn broadcast(&mut self, from: usize, frame: Frame) {
        for to in 0..self.nodes.len() {
            if to == from {
                continue;
            }
            let f = self.nodes[to].faults;
            let rng = &mut self.rng;
            let node = &mut self.nodes[to];
            if node.burst_left > 0 {
                node.burst_left -= 1;
                continue;
            }
            if f.drop_rate > 0.0 && rng.gen_bool(f.drop_rate.min(1.0)) {
                node.burst_left = f.drop_burst;
                continue;
            }
            let mut fr = frame;
            if f.corrupt_rate > 0.0 && rng.gen_bool(f.corrupt_rate.min(1.0)) {
                let d = fr.data_mut();
                if !d.is_empty() {
                    let bit = rng.gen_range(0..d.len() * 8);
                    d[bit / 8] ^= 1 << (bit % 8);
                }
            }
            let copies = if f.duplicate_rate > 0.0 && rng.gen_bool(f.duplicate_rate.min(1.0)) {
                2
            } else {
                1
            };
            for _ in 0..copies {
                let jitter = if f.jitter_ns > 0 {
                    self.rng.gen_range(0..=f.jitter_ns)
                } else {
                    0
                };
                let at = self.now_ns + f.delay_ns + jitter;
                self.enqueue(to, at, Item::Data(fr));
            }
        }
    }
}

/// The shared bus. Cheap to clone; clones are the same bus.
#[derive(Clone)]
pub struct MemBus {
    inner: Arc<Mutex<Inner>>,
}

impl Default for MemBus {
    fn default() -> Self {
        Self::new()
    }
}

impl std::fmt::Debug for MemBus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let g = self.lock();
        f.debug_struct("MemBus")
            .field("now_ns", &g.now_ns)
            .field(
                "nodes",
                &g.nodes.iter().map(|n| &n.name).collect::<Vec<_>>(),
            )
            .finish()
    }
}

impl MemBus {
    /// A bus with seed 0 and time 0.
    pub fn new() -> Self {
        Self::with_seed(0)
    }

    /// A bus whose fault injection draws from a PCG seeded with `seed`.
    pub fn with_seed(seed: u64) -> Self {
        Self {
            inner: Arc::new(Mutex::new(Inner {
                now_ns: 0,
                seq: 0,
                capacity: DEFAULT_QUEUE,
                rng: Pcg64::seed_from_u64(seed),
                nodes: Vec::new(),
            })),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        // A panicking test thread must not take the bus down with it.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Attach a new endpoint called `name` (names are labels, need not be unique).
    pub fn endpoint(&self, name: &str) -> MemEndpoint {
        let mut g = self.lock();
        g.nodes.push(Node {
            name: name.to_owned(),
            faults: FaultConfig::default(),
            burst_left: 0,
            queue: BinaryHeap::new(),
            state: BusState::ErrorActive,
            stats: TransportStats::default(),
        });
        MemEndpoint {
            bus: self.clone(),
            idx: g.nodes.len() - 1,
        }
    }

    /// Receive-queue length of every endpoint; overflow is counted and dropped.
    pub fn set_queue_capacity(&self, frames: usize) {
        self.lock().capacity = frames;
    }

    /// Virtual time [ns]; stamped on frames at delivery.
    pub fn now(&self) -> u64 {
        self.lock().now_ns
    }

    /// Set the virtual time [ns]. Time never goes backwards: earlier values are ignored.
    pub fn set_now(&self, now_ns: u64) {
        let mut g = self.lock();
        g.now_ns = g.now_ns.max(now_ns);
    }

    /// Advance the virtual time by `dt_ns`.
    pub fn advance(&self, dt_ns: u64) {
        let mut g = self.lock();
        g.now_ns += dt_ns;
    }

    /// Replace the faults of every endpoint named `name`.
    pub fn set_faults(&self, name: &str, faults: FaultConfig) {
        let mut g = self.lock();
        for n in g.nodes.iter_mut().filter(|n| n.name == name) {
            n.faults = faults;
            n.burst_left = 0;
        }
    }

    /// Silence (or revive) every endpoint named `name`: its sends vanish.
    pub fn silence(&self, name: &str, silenced: bool) {
        let mut g = self.lock();
        for n in g.nodes.iter_mut().filter(|n| n.name == name) {
            n.faults.silenced = silenced;
        }
    }

    /// Deliver an error frame now to every endpoint named `name`
    /// (e.g. [`ErrorFrame::bus_off`]).
    pub fn inject_error(&self, name: &str, error: ErrorFrame) {
        let mut g = self.lock();
        let now = g.now_ns;
        let targets: Vec<usize> = (0..g.nodes.len())
            .filter(|&i| g.nodes[i].name == name)
            .collect();
        for i in targets {
            g.enqueue(i, now, Item::Error(error));
        }
    }
}

/// One node on a [`MemBus`]; implements [`CanTransport`].
#[derive(Debug)]
pub struct MemEndpoint {
    bus: MemBus,
    idx: usize,
}

impl MemEndpoint {
    /// The bus this endpoint is attached to.
    pub fn bus(&self) -> &MemBus {
        &self.bus
    }
}

impl CanTransport for MemEndpoint {
    fn recv(&mut self) -> Result<Rx, TransportError> {
        let mut g = self.bus.lock();
        let now = g.now_ns;
        let node = &mut g.nodes[self.idx];
        if node.queue.peek().is_none_or(|p| p.0.at > now) {
            return Ok(Rx::Empty);
        }
        let Some(Reverse(p)) = node.queue.pop() else {
            return Ok(Rx::Empty);
        };
        match p.item {
            Item::Data(f) => {
                node.stats.rx += 1;
                Ok(Rx::Data(f.with_timestamp(p.at)))
            }
            Item::Error(e) => {
                e.apply(&mut node.state, &mut node.stats);
                Ok(Rx::Error)
            }
        }
    }

    /// Virtual time: if a delivery is due by `until_ns` the bus clock moves
    /// to it (`Ok(true)`, at once if one is due now); otherwise the clock
    /// moves to `until_ns` (`Ok(false)`). Never sleeps, so a single-threaded
    /// driver stays deterministic; the clock is the whole bus's, as if the
    /// receiver had slept that long.
    fn wait_readable(&mut self, until_ns: u64) -> Result<bool, TransportError> {
        let mut g = self.bus.lock();
        let now = g.now_ns;
        let due = g.nodes[self.idx].queue.peek().map(|p| p.0.at);
        match due {
            Some(at) if at <= now => Ok(true),
            Some(at) if at <= until_ns => {
                g.now_ns = at;
                Ok(true)
            }
            _ => {
                g.now_ns = now.max(until_ns);
                Ok(false)
            }
        }
    }

    fn now_ns(&self) -> u64 {
        self.bus.now()
    }

    fn try_send(&mut self, frame: &Frame) -> Result<(), TransportError> {
        let mut g = self.bus.lock();
        let faults = g.nodes[self.idx].faults;
        if g.nodes[self.idx].state == BusState::BusOff {
            g.nodes[self.idx].stats.tx_dropped_bus_off += 1;
            return Err(TransportError::BusOff);
        }
        if faults.backpressure_rate > 0.0 && g.rng.gen_bool(faults.backpressure_rate.min(1.0)) {
            g.nodes[self.idx].stats.tx_dropped_backpressure += 1;
            return Err(TransportError::Backpressure);
        }
        g.nodes[self.idx].stats.tx += 1;
        if !faults.silenced {
            g.broadcast(self.idx, frame.with_timestamp(0));
        }
        Ok(())
    }

    fn bus_state(&self) -> BusState {
        self.bus.lock().nodes[self.idx].state
    }

    fn stats(&self) -> TransportStats {
        self.bus.lock().nodes[self.idx].stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(b: u8) -> Frame {
        Frame::new_standard(0x100, &[b]).unwrap()
    }

    /// Delays every frame to endpoint `b` by `ns`.
    fn delay_b(bus: &MemBus, ns: u64) {
        bus.set_faults(
            "b",
            FaultConfig {
                delay_ns: ns,
                ..Default::default()
            },
        );
    }

    fn drain(ep: &mut MemEndpoint) -> Vec<(u64, u8)> {
        std::iter::from_fn(|| ep.try_recv().unwrap())
            .map(|f| (f.timestamp_ns(), f.data8()[0]))
            .collect()
    }

    #[test]
    fn others_see_frames_with_virtual_time() {
        let bus = MemBus::new();
        let (mut a, mut b, mut c) = (bus.endpoint("a"), bus.endpoint("b"), bus.endpoint("c"));
        bus.set_now(5_000);
        a.try_send(&frame(1)).unwrap();
        assert!(a.try_recv().unwrap().is_none(), "no own frames");
        assert_eq!(drain(&mut b), [(5_000, 1)]);
        assert_eq!(drain(&mut c), [(5_000, 1)]);
        assert_eq!((a.stats().tx, b.stats().rx), (1, 1));
    }

    #[test]
    fn delay_holds_frames_until_due() {
        let bus = MemBus::new();
        let (mut a, mut b) = (bus.endpoint("a"), bus.endpoint("b"));
        delay_b(&bus, 300);
        a.try_send(&frame(1)).unwrap();
        bus.advance(100);
        a.try_send(&frame(2)).unwrap();
        bus.advance(250);
        assert_eq!(drain(&mut b), [(300, 1)]);
        bus.advance(100);
        assert_eq!(drain(&mut b), [(400, 2)]);
    }

    #[test]
    fn drop_burst_duplicate_corrupt_silence() {
        let bus = MemBus::with_seed(7);
        let (mut a, mut b) = (bus.endpoint("a"), bus.endpoint("b"));
        bus.set_faults(
            "b",
            FaultConfig {
                drop_rate: 1.0,
                drop_burst: 2,
                ..Default::default()
            },
        );
        for i in 0..4 {
            a.try_send(&frame(i)).unwrap();
        }
        // Frame 0 starts the burst, 1 and 2 are in it, 3 starts another.
        assert!(drain(&mut b).is_empty());
        bus.set_faults(
            "b",
            FaultConfig {
                duplicate_rate: 1.0,
                ..Default::default()
            },
        );
        a.try_send(&frame(9)).unwrap();
        assert_eq!(drain(&mut b), [(0, 9), (0, 9)]);
        bus.set_faults(
            "b",
            FaultConfig {
                corrupt_rate: 1.0,
                ..Default::default()
            },
        );
        a.try_send(&frame(0)).unwrap();
        let got = drain(&mut b);
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].1.count_ones(), 1, "exactly one bit flipped");
        bus.set_faults("b", FaultConfig::default());
        bus.silence("a", true);
        a.try_send(&frame(1)).unwrap();
        assert!(drain(&mut b).is_empty());
    }

    #[test]
    fn bus_off_and_backpressure() {
        let bus = MemBus::new();
        let mut a = bus.endpoint("a");
        bus.inject_error("a", ErrorFrame::bus_off());
        assert!(a.try_recv().unwrap().is_none());
        assert_eq!(a.bus_state(), BusState::BusOff);
        assert_eq!(a.try_send(&frame(1)), Err(TransportError::BusOff));
        bus.inject_error("a", ErrorFrame::restarted());
        a.try_recv().unwrap();
        assert_eq!(a.bus_state(), BusState::ErrorActive);
        bus.set_faults(
            "a",
            FaultConfig {
                backpressure_rate: 1.0,
                ..Default::default()
            },
        );
        assert_eq!(a.try_send(&frame(1)), Err(TransportError::Backpressure));
        let s = a.stats();
        assert_eq!(
            (
                s.error_frames,
                s.tx_dropped_bus_off,
                s.tx_dropped_backpressure
            ),
            (2, 1, 1)
        );
    }

    #[test]
    fn queue_overflow_is_counted() {
        let bus = MemBus::new();
        bus.set_queue_capacity(2);
        let (mut a, mut b) = (bus.endpoint("a"), bus.endpoint("b"));
        for i in 0..3 {
            a.try_send(&frame(i)).unwrap();
        }
        assert_eq!(drain(&mut b).len(), 2);
        assert_eq!(b.stats().rx_overflow, 1);
    }

    #[test]
    fn a_wait_moves_virtual_time_to_the_next_delivery_or_the_deadline() {
        let bus = MemBus::new();
        let (mut a, mut b) = (bus.endpoint("a"), bus.endpoint("b"));
        delay_b(&bus, 300);
        bus.set_now(1_000);
        a.try_send(&frame(1)).unwrap();
        assert_eq!(
            b.wait_readable(1_200),
            Ok(false),
            "due at 1300, after the deadline"
        );
        assert_eq!(b.now_ns(), 1_200);
        assert_eq!(b.wait_readable(2_000), Ok(true));
        assert_eq!(bus.now(), 1_300, "moved to the delivery, not the deadline");
        assert_eq!(drain(&mut b), [(1_300, 1)]);
        assert_eq!(b.wait_readable(1_000), Ok(false), "never backwards");
        assert_eq!(bus.now(), 1_300);
    }

    #[test]
    fn usable_from_two_threads() {
        let bus = MemBus::new();
        let (mut a, mut b) = (bus.endpoint("a"), bus.endpoint("b"));
        let t = std::thread::spawn(move || {
            for i in 0..100 {
                a.try_send(&frame(i)).unwrap();
            }
        });
        t.join().unwrap();
        assert_eq!(drain(&mut b).len(), 100);
    }
}
