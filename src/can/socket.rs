//! SocketCAN transport (the real-time path), via the `socketcan` crate.
//!
//! Non-blocking in both directions; [`CanTransport::wait_readable`] sleeps in
//! `ppoll` on the socket until a frame arrives or the deadline passes. Kernel filters pass only our IDs (standard
//! data frames); all error classes are subscribed and turned into a
//! [`BusState`]. A full queue on send (ENOBUFS/EAGAIN) is backpressure: the
//! frame is counted and dropped. `socketcan`'s blocking `transmit` retries in
//! a loop, so it is never used here. Nothing allocates after [`open`](SocketCanTransport::open).
//!
//! Receive timestamps are `CLOCK_MONOTONIC`, read right after each `recvmsg`.
//! The kernel's own socket stamps (`SO_TIMESTAMPNS`) are on `CLOCK_REALTIME`,
//! which NTP or an operator can step: converting them made frames look hours
//! old (false sensor timeouts) or newer than they were after a step, so they
//! are not used. The price is that a stamp is the read time, at most one
//! period plus the wake-up latency after the arrival; every timeout and the
//! sensor clocks' drift bound are several periods wide.

use super::frame::Frame;
use super::transport::{BusState, CanTransport, ErrorFrame, Rx, TransportError, TransportStats};
use embedded_can::Frame as _;
use socketcan::{CanFilter, CanFrame, CanSocket, ShouldRetry, Socket, SocketOptions};
use std::io;
use std::os::fd::AsRawFd;

/// Why a SocketCAN interface could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// `socket`/`bind` failed (no such interface, no AF_CAN in the kernel, …).
    #[error("cannot open CAN interface {iface}: {source}")]
    Open {
        /// Interface name.
        iface: String,
        /// OS error.
        source: io::Error,
    },
    /// A socket option could not be set.
    #[error("cannot configure CAN interface {iface} ({what}): {source}")]
    Configure {
        /// Interface name.
        iface: String,
        /// Which option.
        what: &'static str,
        /// OS error.
        source: io::Error,
    },
}

/// Now on `CLOCK_MONOTONIC` [ns] (the loop's clock, and the receive stamps').
pub use crate::rt::clock::now_ns as monotonic_now_ns;

/// A raw CAN socket bound to one interface; implements [`CanTransport`].
#[derive(Debug)]
pub struct SocketCanTransport {
    sock: CanSocket,
    state: BusState,
    stats: TransportStats,
    /// The last send failed with ENETDOWN (interface down or bus-off).
    down: bool,
}

impl SocketCanTransport {
    /// Open `iface` receiving only standard data frames with an ID in `rx_ids`
    /// (empty: no data frames), plus all error frames.
    pub fn open(iface: &str, rx_ids: &[u16]) -> Result<Self, OpenError> {
        let sock = CanSocket::open(iface).map_err(|source| OpenError::Open {
            iface: iface.into(),
            source,
        })?;
        let cfg = |what, r: io::Result<()>| {
            r.map_err(|source| OpenError::Configure {
                iface: iface.into(),
                what,
                source,
            })
        };
        cfg("O_NONBLOCK", sock.set_nonblocking(true))?;
        // Mask includes the EFF and RTR flags, so extended and remote frames
        // with a matching ID number are rejected by the kernel too.
        let mask = libc::CAN_SFF_MASK | libc::CAN_EFF_FLAG | libc::CAN_RTR_FLAG;
        let filters: Vec<CanFilter> = rx_ids
            .iter()
            .map(|&id| CanFilter::new(u32::from(id), mask))
            .collect();
        if filters.is_empty() {
            cfg("CAN_RAW_FILTER", sock.set_filter_drop_all())?;
        } else {
            cfg("CAN_RAW_FILTER", sock.set_filters(&filters))?;
        }
        cfg("CAN_RAW_ERR_FILTER", sock.set_error_filter_accept_all())?;
        tracing::info!(iface, ids = ?rx_ids, "SocketCAN transport open");
        Ok(Self {
            sock,
            state: BusState::ErrorActive,
            stats: TransportStats::default(),
            down: false,
        })
    }
}

fn errno(e: &io::Error) -> i32 {
    e.raw_os_error().unwrap_or(0)
}

impl CanTransport for SocketCanTransport {
    fn recv(&mut self) -> Result<Rx, TransportError> {
        let frame = loop {
            match self.sock.read_frame() {
                Ok(f) => break f,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) if e.should_retry() => return Ok(Rx::Empty),
                Err(e) => return Err(TransportError::Io { errno: errno(&e) }),
            }
        };
        match frame {
            CanFrame::Data(d) => {
                let now = monotonic_now_ns();
                // Kernel filters admit classic data frames only, so this always succeeds.
                let Some(f) = Frame::new_data(d.id(), d.data()) else {
                    return Ok(Rx::Error);
                };
                self.stats.rx += 1;
                Ok(Rx::Data(f.with_timestamp(now)))
            }
            CanFrame::Error(e) => {
                let mut data = [0u8; 8];
                let n = e.data().len().min(8);
                data[..n].copy_from_slice(&e.data()[..n]);
                ErrorFrame {
                    class: e.error_bits(),
                    data,
                }
                .apply(&mut self.state, &mut self.stats);
                Ok(Rx::Error)
            }
            // Filtered out by the kernel; consumed like an error frame if one slips through.
            CanFrame::Remote(_) => Ok(Rx::Error),
        }
    }

    /// `ppoll` on the socket with the time left until `until_ns`
    /// (CLOCK_MONOTONIC, the clock of the receive stamps).
    fn wait_readable(&mut self, until_ns: u64) -> Result<bool, TransportError> {
        crate::rt::clock::poll_readable_until(self.sock.as_raw_fd(), until_ns)
            .map_err(|errno| TransportError::Io { errno })
    }

    fn try_send(&mut self, frame: &Frame) -> Result<(), TransportError> {
        let out = if frame.is_remote_frame() {
            CanFrame::new_remote(frame.id(), frame.dlc())
        } else {
            CanFrame::new(frame.id(), frame.data())
        };
        // Our Frame has the same limits as a classic CAN frame.
        let Some(out) = out else {
            return Err(TransportError::Io {
                errno: libc::EINVAL,
            });
        };
        match self.sock.write_frame(&out) {
            Ok(()) => {
                self.stats.tx += 1;
                self.down = false;
                Ok(())
            }
            Err(e) if e.should_retry() || e.raw_os_error() == Some(libc::ENOBUFS) => {
                self.stats.tx_dropped_backpressure += 1;
                Err(TransportError::Backpressure)
            }
            Err(e) if e.raw_os_error() == Some(libc::ENETDOWN) => {
                // The kernel refuses frames while the controller is bus-off or
                // the interface is down: report it as bus-off, so the daemon
                // faults at once; the next accepted frame ends it.
                self.stats.tx_dropped_bus_off += 1;
                self.down = true;
                Err(TransportError::BusOff)
            }
            Err(e) => Err(TransportError::Io { errno: errno(&e) }),
        }
    }

    fn bus_state(&self) -> BusState {
        if self.down {
            BusState::BusOff
        } else {
            self.state
        }
    }

    fn stats(&self) -> TransportStats {
        self.stats
    }
}
