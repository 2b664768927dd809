//! CiA 301 emergency (EMCY, COB-ID 0x80 + node) messages and the error
//! code table shared by EMCY and the CiA 402 error code object 0x603F.

use crate::can::Frame;
use embedded_can::Frame as _;

/// One decoded EMCY message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Emcy {
    /// Emergency error code (0x0000 = error reset / no error).
    pub code: u16,
    /// Error register (object 0x1001).
    pub register: u8,
    /// Manufacturer-specific bytes.
    pub vendor: [u8; 5],
}

/// Why a frame on an EMCY COB-ID is not an EMCY.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EmcyError {
    /// EMCY is 8 bytes (CiA 301 §7.2.7.3.1).
    #[error("EMCY with DLC {0}, expected 8")]
    Dlc(u8),
    /// Remote frame.
    #[error("remote frame on an EMCY COB-ID")]
    Remote,
}

/// COB-ID of node `node`'s EMCY.
pub const fn cob_id(node: u8) -> u16 {
    0x080 + node as u16
}

impl Emcy {
    /// Decode (the caller matched the COB-ID).
    pub fn decode(f: &Frame) -> Result<Self, EmcyError> {
        if f.is_remote_frame() {
            return Err(EmcyError::Remote);
        }
        if f.dlc() != 8 {
            return Err(EmcyError::Dlc(f.dlc() as u8));
        }
        let d = f.data8();
        Ok(Self {
            code: u16::from_le_bytes([d[0], d[1]]),
            register: d[2],
            vendor: [d[3], d[4], d[5], d[6], d[7]],
        })
    }

    /// Encode for node `node` (the simulated drive's side).
    pub fn encode(&self, node: u8) -> Option<Frame> {
        let c = self.code.to_le_bytes();
        let v = self.vendor;
        Frame::new_standard(
            cob_id(node),
            &[c[0], c[1], self.register, v[0], v[1], v[2], v[3], v[4]],
        )
    }
}

/// Meaning of a CiA 301 / CiA 402 error code: the specific codes a gripper
/// drive is likely to send, else the class (high byte) from CiA 301 Table 21.
pub fn error_code_text(code: u16) -> &'static str {
    match code {
        0x0000 => "no error / error reset",
        0x2310 => "continuous overcurrent",
        0x2320 => "short circuit at outputs",
        0x3210 => "DC link overvoltage",
        0x3220 => "DC link undervoltage",
        0x4210 => "excess temperature device",
        0x4310 => "excess temperature drive",
        0x5441 => "safe torque off (STO) active",
        0x6320 => "parameter error",
        0x7121 => "motor blocked",
        0x7305 => "incremental sensor fault",
        0x8110 => "CAN overrun (objects lost)",
        0x8120 => "CAN in error passive mode",
        0x8130 => "life guard or heartbeat error",
        0x8140 => "recovered from bus off",
        0x8210 => "PDO not processed due to length error",
        0x8250 => "RPDO timeout",
        0x8611 => "following error",
        _ => match code >> 8 {
            0x10 => "generic error",
            0x20..=0x2F => "current",
            0x30..=0x3F => "voltage",
            0x40..=0x4F => "temperature",
            0x50..=0x5F => "device hardware",
            0x60..=0x6F => "device software",
            0x70..=0x7F => "additional modules",
            0x80..=0x8F => "monitoring / communication",
            0x90..=0x9F => "external error",
            0xF0..=0xFE => "additional functions",
            0xFF => "device specific",
            _ => "unknown error code",
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_refusals() {
        let e = Emcy {
            code: 0x8250,
            register: 0x11,
            vendor: [1, 2, 3, 4, 5],
        };
        let f = e.encode(5).unwrap();
        assert_eq!(f.raw_id(), 0x85);
        assert_eq!(Emcy::decode(&f), Ok(e));
        assert_eq!(
            Emcy::decode(&Frame::new_standard(0x85, &[0; 3]).unwrap()),
            Err(EmcyError::Dlc(3))
        );
        assert_eq!(error_code_text(0x8250), "RPDO timeout");
        assert_eq!(error_code_text(0x2399), "current");
        assert_eq!(error_code_text(0x0101), "unknown error code");
    }
}
