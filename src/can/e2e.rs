//! End-to-end protection in the manner of AUTOSAR E2E profile 1: a CRC-8
//! (SAE J1850) in byte 0 over the CAN ID and the rest of the payload, and a
//! 4-bit rolling counter in the low nibble of byte 1.
//!
//! Folding the CAN ID into the CRC (profile 1's "Data ID") means a frame that
//! arrives under the wrong ID — e.g. from the other gripper on a shared bus
//! with a mis-set base ID — fails the checksum instead of being believed.

use super::spec::{MessageKind, STREAMS};
use crc::{Crc, CRC_8_SAE_J1850};

const CRC8: Crc<u8> = Crc::<u8>::new(&CRC_8_SAE_J1850);

/// CRC-8/SAE-J1850 over `[id & 0xFF, id >> 8, payload[1..]]`.
///
/// `payload` is the frame data up to its DLC; byte 0 (the CRC itself) is skipped.
pub fn checksum(id: u16, payload: &[u8]) -> u8 {
    let mut d = CRC8.digest();
    d.update(&id.to_le_bytes());
    d.update(payload.get(1..).unwrap_or(&[]));
    d.finalize()
}

/// How a received counter relates to the previous one on its stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CounterStatus {
    /// First frame seen (or first after [`E2eChecker::reset`]).
    First,
    /// Exactly the next counter.
    Ok,
    /// Same counter as the previous frame: stale or duplicated data.
    Repeated,
    /// `n` frames (1..=14) were lost between the previous frame and this one.
    Lost(u8),
}

/// Counter supervision of one stream. Allocation-free, `Copy`.
///
/// Losses of more than 14 frames alias (the counter has 16 values); the
/// receive timeouts in `docs/can-protocol.md` catch those.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct E2eChecker {
    last: Option<u8>,
}

impl E2eChecker {
    /// A checker that has seen nothing yet.
    pub const fn new() -> Self {
        Self { last: None }
    }

    /// Classify `counter` (masked to 4 bits) and make it the new reference.
    pub fn check(&mut self, counter: u8) -> CounterStatus {
        let counter = counter & 0x0F;
        let status = match self.last {
            None => CounterStatus::First,
            Some(prev) => match counter.wrapping_sub(prev) & 0x0F {
                0 => CounterStatus::Repeated,
                1 => CounterStatus::Ok,
                d => CounterStatus::Lost(d - 1),
            },
        };
        self.last = Some(counter);
        status
    }

    /// Forget the history, e.g. after a timeout: the next frame is `First`.
    pub fn reset(&mut self) {
        self.last = None;
    }

    /// The counter expected next, if any frame has been seen.
    pub fn expected(&self) -> Option<u8> {
        self.last.map(|c| (c + 1) & 0x0F)
    }
}

/// One [`E2eChecker`] per stream, indexed by [`MessageKind`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct E2eMonitor {
    checkers: [E2eChecker; STREAMS],
}

impl E2eMonitor {
    /// Fresh checkers for every stream.
    pub const fn new() -> Self {
        Self {
            checkers: [E2eChecker::new(); STREAMS],
        }
    }

    /// The checker of one stream.
    pub fn stream(&mut self, kind: MessageKind) -> &mut E2eChecker {
        &mut self.checkers[kind.index()]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_is_sae_j1850() {
        // Catalogue check value of CRC-8/SAE-J1850 over "123456789".
        assert_eq!(CRC8.checksum(b"123456789"), 0x4B);
        // The ID is part of the checksum.
        assert_ne!(checksum(0x102, &[0, 1, 2]), checksum(0x103, &[0, 1, 2]));
    }

    #[test]
    fn counter_classification() {
        let mut c = E2eChecker::new();
        assert_eq!(c.check(14), CounterStatus::First);
        assert_eq!(c.check(15), CounterStatus::Ok);
        assert_eq!(c.check(0), CounterStatus::Ok);
        assert_eq!(c.check(0), CounterStatus::Repeated);
        assert_eq!(c.expected(), Some(1));
        assert_eq!(c.check(3), CounterStatus::Lost(2));
        assert_eq!(c.check(2), CounterStatus::Lost(14));
        c.reset();
        assert_eq!(c.check(9), CounterStatus::First);
    }
}
