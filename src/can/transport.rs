//! The transport trait shared by SocketCAN ([`super::socket`]) and the
//! in-memory bus ([`super::membus`]), and the bus-state logic both use.
//!
//! Every call is non-blocking except [`CanTransport::wait_readable`], which
//! blocks (sleeps, never spins) until a frame may be read or an absolute
//! deadline passes. A full transmit queue is backpressure: the frame is
//! counted and dropped, never retried in a loop (the RT loop sends fresh
//! values next cycle anyway).

use super::frame::Frame;

/// CAN controller fault confinement state, from error frames.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
pub enum BusState {
    /// Normal operation.
    #[default]
    ErrorActive,
    /// An error counter passed the warning level (96).
    ErrorWarning,
    /// An error counter passed 127: the node may only send passive error flags.
    ErrorPassive,
    /// TX error counter passed 255: the controller left the bus.
    BusOff,
}

/// Why a transport call failed. `Copy`, so the RT loop can count it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum TransportError {
    /// Transmit queue full (ENOBUFS / EAGAIN); the frame was dropped and counted.
    #[error("transmit queue full, frame dropped")]
    Backpressure,
    /// The controller is bus-off; the frame was dropped and counted.
    #[error("bus-off, frame dropped")]
    BusOff,
    /// Any other OS error (errno).
    #[error("I/O error: errno {errno}")]
    Io {
        /// `errno` of the failed call.
        errno: i32,
    },
}

/// Running counters of one transport endpoint.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TransportStats {
    /// Frames handed to the bus.
    pub tx: u64,
    /// Data frames received.
    pub rx: u64,
    /// Frames dropped because the transmit queue was full.
    pub tx_dropped_backpressure: u64,
    /// Frames dropped because the controller was bus-off.
    pub tx_dropped_bus_off: u64,
    /// Error frames received (whatever their class).
    pub error_frames: u64,
    /// Receive-side overflows reported by the controller or the bus.
    pub rx_overflow: u64,
}

/// What one receive call found: exactly one read from the endpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rx {
    /// A data frame, stamped on `CLOCK_MONOTONIC` (or the bus's virtual clock).
    Data(Frame),
    /// An error frame was consumed: [`CanTransport::bus_state`] and the
    /// counters are updated; more frames may be waiting behind it.
    Error,
    /// Nothing is waiting.
    Empty,
}

/// Reads per [`CanTransport::try_recv`] call at most that may be error
/// frames, so an error storm cannot keep one call busy.
pub const MAX_ERROR_FRAMES_PER_CALL: usize = 16;

/// A non-blocking CAN endpoint.
pub trait CanTransport {
    /// One read, never blocking: a data frame, a consumed error frame, or
    /// nothing. The RT loop counts every call against its per-tick budget,
    /// so an error storm costs bounded time and data frames behind it are
    /// still read in the same tick.
    fn recv(&mut self) -> Result<Rx, TransportError>;

    /// The next received data frame, if one is waiting; never blocks. Error
    /// frames are consumed here (at most [`MAX_ERROR_FRAMES_PER_CALL`] per
    /// call): they update [`CanTransport::bus_state`] and the counters but are
    /// not returned. `Ok(None)` may therefore mean "only error frames so far".
    /// For simulators and tests; the RT loop uses [`CanTransport::recv`].
    fn try_recv(&mut self) -> Result<Option<Frame>, TransportError> {
        for _ in 0..MAX_ERROR_FRAMES_PER_CALL {
            match self.recv()? {
                Rx::Data(f) => return Ok(Some(f)),
                Rx::Error => {}
                Rx::Empty => return Ok(None),
            }
        }
        Ok(None)
    }

    /// Blocks until a frame (data or error) may be read, or until the
    /// transport's clock ([`CanTransport::now_ns`]) reaches `until_ns`
    /// (absolute). `Ok(true)`: something may be readable (the next
    /// [`CanTransport::recv`] can still find nothing); `Ok(false)`: the
    /// deadline passed with nothing to read. Returns at once if something is
    /// waiting or the deadline has passed. Sleeps in the kernel (poll, or the
    /// bus's virtual clock moves); never spins, allocates, locks a lock the
    /// RT loop could wait on, or logs.
    ///
    /// The default, for transports that cannot wait: sleep until `until_ns`
    /// on CLOCK_MONOTONIC and report `Ok(true)`, so the caller reads once more.
    fn wait_readable(&mut self, until_ns: u64) -> Result<bool, TransportError> {
        match crate::rt::clock::sleep_until_ns(until_ns) {
            Ok(()) => Ok(true),
            Err(crate::rt::RtError::Sleep { errno }) => Err(TransportError::Io { errno }),
            Err(_) => Err(TransportError::Io {
                errno: libc::EINVAL,
            }),
        }
    }

    /// Now on the clock of this transport's receive stamps and of
    /// [`CanTransport::wait_readable`]: CLOCK_MONOTONIC [ns], or the virtual
    /// clock of an in-memory bus in virtual time.
    fn now_ns(&self) -> u64 {
        crate::rt::clock::now_ns()
    }

    /// Queue one frame for sending; never blocks or retries.
    fn try_send(&mut self, frame: &Frame) -> Result<(), TransportError>;

    /// Ends a burst of [`CanTransport::try_send`] calls: a transport that
    /// wakes a waiting peer once per burst (the in-process ring link) does it
    /// now. Senders call it after the last frame of a cycle. Default: nothing
    /// (the kernel wakes a socket's readers itself).
    fn flush(&mut self) {}

    /// The controller state as of the last error frame.
    fn bus_state(&self) -> BusState;

    /// Counters since the endpoint was opened.
    fn stats(&self) -> TransportStats;
}

/// A CAN error frame: the class bits of the ID word and the 8 detail bytes
/// (Linux `linux/can/error.h` layout).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ErrorFrame {
    /// Error class (`CAN_ERR_*` bits, without `CAN_ERR_FLAG`).
    pub class: u32,
    /// Detail bytes; byte 1 holds the controller status (`CAN_ERR_CRTL_*`).
    pub data: [u8; 8],
}

const ERR_CRTL: u32 = libc::CAN_ERR_CRTL;
const ERR_BUSOFF: u32 = libc::CAN_ERR_BUSOFF;
const ERR_RESTARTED: u32 = libc::CAN_ERR_RESTARTED;
const CRTL_OVERFLOW: u8 = (libc::CAN_ERR_CRTL_RX_OVERFLOW | libc::CAN_ERR_CRTL_TX_OVERFLOW) as u8;
const CRTL_WARNING: u8 = (libc::CAN_ERR_CRTL_RX_WARNING | libc::CAN_ERR_CRTL_TX_WARNING) as u8;
const CRTL_PASSIVE: u8 = (libc::CAN_ERR_CRTL_RX_PASSIVE | libc::CAN_ERR_CRTL_TX_PASSIVE) as u8;
const CRTL_ACTIVE: u8 = libc::CAN_ERR_CRTL_ACTIVE as u8;

impl ErrorFrame {
    /// The controller went bus-off.
    pub const fn bus_off() -> Self {
        Self {
            class: ERR_BUSOFF,
            data: [0; 8],
        }
    }

    /// The controller was restarted after bus-off (error-active again).
    pub const fn restarted() -> Self {
        Self {
            class: ERR_RESTARTED,
            data: [0; 8],
        }
    }

    /// Controller status change to error-passive (RX and TX).
    pub const fn error_passive() -> Self {
        Self {
            class: ERR_CRTL,
            data: [0, CRTL_PASSIVE, 0, 0, 0, 0, 0, 0],
        }
    }

    /// Whether the controller reported an RX/TX buffer overflow.
    pub fn is_overflow(&self) -> bool {
        self.class & ERR_CRTL != 0 && self.data[1] & CRTL_OVERFLOW != 0
    }

    /// The bus state after this error frame, starting from `current`.
    ///
    /// Bus-off dominates; a restart or an "active" report returns to
    /// error-active; passive and warning reports move there. Other classes
    /// (protocol violations, lost arbitration, …) leave the state alone.
    pub fn next_state(&self, current: BusState) -> BusState {
        if self.class & ERR_BUSOFF != 0 {
            return BusState::BusOff;
        }
        if self.class & ERR_RESTARTED != 0 {
            return BusState::ErrorActive;
        }
        if self.class & ERR_CRTL != 0 {
            let s = self.data[1];
            if s & CRTL_PASSIVE != 0 {
                return BusState::ErrorPassive;
            }
            if s & CRTL_WARNING != 0 {
                return BusState::ErrorWarning;
            }
            if s & CRTL_ACTIVE != 0 {
                return BusState::ErrorActive;
            }
        }
        current
    }

    /// Update state and counters for this error frame; logs state changes.
    pub(crate) fn apply(&self, state: &mut BusState, stats: &mut TransportStats) {
        stats.error_frames += 1;
        if self.is_overflow() {
            stats.rx_overflow += 1;
        }
        // No logging here: this runs inside `try_recv` on the RT thread. The
        // daemon logs bus state changes from its housekeeping thread.
        *state = self.next_state(*state);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_transitions() {
        use BusState::*;
        assert_eq!(ErrorFrame::bus_off().next_state(ErrorActive), BusOff);
        assert_eq!(ErrorFrame::restarted().next_state(BusOff), ErrorActive);
        assert_eq!(
            ErrorFrame::error_passive().next_state(ErrorWarning),
            ErrorPassive
        );
        let warn = ErrorFrame {
            class: ERR_CRTL,
            data: [0, 0x08, 0, 0, 0, 0, 0, 0],
        };
        assert_eq!(warn.next_state(ErrorActive), ErrorWarning);
        let prot = ErrorFrame {
            class: libc::CAN_ERR_PROT,
            data: [0; 8],
        };
        assert_eq!(prot.next_state(ErrorPassive), ErrorPassive);
        let ovf = ErrorFrame {
            class: ERR_CRTL,
            data: [0, 0x01, 0, 0, 0, 0, 0, 0],
        };
        let (mut st, mut stats) = (ErrorActive, TransportStats::default());
        ovf.apply(&mut st, &mut stats);
        assert_eq!(
            (st, stats.error_frames, stats.rx_overflow),
            (ErrorActive, 1, 1)
        );
    }
}
