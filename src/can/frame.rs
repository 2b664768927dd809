//! [`Frame`]: the crate's own classic-CAN frame, so the codec and the daemon
//! core never see `socketcan` types.

use embedded_can::{ExtendedId, Id, StandardId};

/// A classic CAN 2.0 frame (data or remote) with an optional receive time.
///
/// `Copy` and fixed-size: nothing on the hot path allocates. The receive
/// timestamp is nanoseconds on `CLOCK_MONOTONIC` (or the virtual clock of the
/// in-memory bus); 0 means "not received" (a frame built for sending).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Frame {
    id: Id,
    remote: bool,
    dlc: u8,
    data: [u8; 8],
    timestamp_ns: u64,
}

impl Frame {
    /// A data frame with a standard (11-bit) ID; `None` if `id > 0x7FF` or
    /// `data` is longer than 8 bytes.
    pub fn new_standard(id: u16, data: &[u8]) -> Option<Self> {
        Self::new_data(Id::Standard(StandardId::new(id)?), data)
    }

    /// A data frame; `None` if `data` is longer than 8 bytes.
    pub fn new_data(id: Id, data: &[u8]) -> Option<Self> {
        if data.len() > 8 {
            return None;
        }
        let mut buf = [0u8; 8];
        buf[..data.len()].copy_from_slice(data);
        Some(Self {
            id,
            remote: false,
            dlc: data.len() as u8,
            data: buf,
            timestamp_ns: 0,
        })
    }

    /// A frame from a raw ID word as candump and SocketCAN spell it: bit 31
    /// set (`CAN_EFF_FLAG`) means extended. `None` if the ID does not fit.
    pub fn from_raw_id(raw: u32, extended: bool, data: &[u8]) -> Option<Self> {
        let id = if extended {
            Id::Extended(ExtendedId::new(raw)?)
        } else {
            Id::Standard(StandardId::new(u16::try_from(raw).ok()?)?)
        };
        Self::new_data(id, data)
    }

    /// The same frame stamped with a receive time [ns, monotonic].
    #[must_use]
    pub fn with_timestamp(mut self, timestamp_ns: u64) -> Self {
        self.timestamp_ns = timestamp_ns;
        self
    }

    /// Receive time [ns] on `CLOCK_MONOTONIC` (or the virtual bus clock); 0 if unset.
    pub fn timestamp_ns(&self) -> u64 {
        self.timestamp_ns
    }

    /// The ID without flags: 11 bits for standard, 29 for extended.
    pub fn raw_id(&self) -> u32 {
        match self.id {
            Id::Standard(s) => u32::from(s.as_raw()),
            Id::Extended(e) => e.as_raw(),
        }
    }

    /// All 8 data bytes; bytes at and beyond the DLC are zero.
    pub fn data8(&self) -> &[u8; 8] {
        &self.data
    }

    /// Mutable payload (bytes `..dlc`); used by fault injection to corrupt frames.
    pub fn data_mut(&mut self) -> &mut [u8] {
        let n = if self.remote {
            0
        } else {
            usize::from(self.dlc)
        };
        &mut self.data[..n]
    }
}

impl embedded_can::Frame for Frame {
    fn new(id: impl Into<Id>, data: &[u8]) -> Option<Self> {
        Self::new_data(id.into(), data)
    }

    fn new_remote(id: impl Into<Id>, dlc: usize) -> Option<Self> {
        if dlc > 8 {
            return None;
        }
        Some(Self {
            id: id.into(),
            remote: true,
            dlc: dlc as u8,
            data: [0; 8],
            timestamp_ns: 0,
        })
    }

    fn is_extended(&self) -> bool {
        matches!(self.id, Id::Extended(_))
    }

    fn is_remote_frame(&self) -> bool {
        self.remote
    }

    fn id(&self) -> Id {
        self.id
    }

    fn dlc(&self) -> usize {
        usize::from(self.dlc)
    }

    fn data(&self) -> &[u8] {
        if self.remote {
            &[]
        } else {
            &self.data[..usize::from(self.dlc)]
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use embedded_can::Frame as _;

    #[test]
    fn data_and_remote_frames() {
        let f = Frame::new_standard(0x123, &[1, 2, 3]).unwrap();
        assert_eq!(
            (f.raw_id(), f.dlc(), f.data()),
            (0x123, 3, &[1u8, 2, 3][..])
        );
        assert!(Frame::new_standard(0x800, &[]).is_none());
        assert!(Frame::new_standard(1, &[0; 9]).is_none());
        let r = Frame::new_remote(StandardId::new(5).unwrap(), 4).unwrap();
        assert!(r.is_remote_frame() && r.data().is_empty() && r.dlc() == 4);
        let e = Frame::from_raw_id(0x1234_5678, true, &[]).unwrap();
        assert!(e.is_extended() && e.raw_id() == 0x1234_5678);
        assert_eq!(f.with_timestamp(7).timestamp_ns(), 7);
    }
}
