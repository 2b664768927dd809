//! SDO (CiA 301 §7.2.4): the frame layer, abort codes, and a sans-IO client.
//!
//! Client → server on COB-ID 0x600 + node, server → client on 0x580 + node.
//! The client does one transfer at a time: expedited download (≤ 4 bytes),
//! expedited upload, and segmented upload of up to [`UPLOAD_CAP`] bytes.
//! A missing answer within the timeout aborts the transfer with 0x05040000
//! on the bus and reports [`SdoError::Timeout`].

mod client;

pub use client::{SdoClient, SdoDone, SdoError, SdoResult};

use crate::can::Frame;
use embedded_can::Frame as _;

/// COB-ID of requests to node `node`.
pub const fn rx_cob(node: u8) -> u16 {
    0x600 + node as u16
}

/// COB-ID of responses from node `node`.
pub const fn tx_cob(node: u8) -> u16 {
    0x580 + node as u16
}

/// Largest upload the client keeps [bytes].
pub const UPLOAD_CAP: usize = 32;

/// An SDO abort code (CiA 301 Table 22) with its meaning.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct AbortCode(pub u32);

impl AbortCode {
    /// Toggle bit not alternated.
    pub const TOGGLE: Self = Self(0x0503_0000);
    /// SDO protocol timed out.
    pub const TIMEOUT: Self = Self(0x0504_0000);
    /// Command specifier not valid or unknown.
    pub const COMMAND: Self = Self(0x0504_0001);
    /// Unsupported access to an object.
    pub const UNSUPPORTED: Self = Self(0x0601_0000);
    /// Attempt to read a write-only object.
    pub const WRITE_ONLY: Self = Self(0x0601_0001);
    /// Attempt to write a read-only object.
    pub const READ_ONLY: Self = Self(0x0601_0002);
    /// Object does not exist in the object dictionary.
    pub const NO_OBJECT: Self = Self(0x0602_0000);
    /// Object cannot be mapped to the PDO.
    pub const NOT_MAPPABLE: Self = Self(0x0604_0041);
    /// The mapped objects would exceed the PDO length.
    pub const PDO_LENGTH: Self = Self(0x0604_0042);
    /// General parameter incompatibility.
    pub const INCOMPATIBLE: Self = Self(0x0604_0043);
    /// Data type does not match, length of service parameter does not match.
    pub const LENGTH: Self = Self(0x0607_0010);
    /// Sub-index does not exist.
    pub const NO_SUBINDEX: Self = Self(0x0609_0011);
    /// Invalid value for parameter (download only).
    pub const INVALID_VALUE: Self = Self(0x0609_0030);
    /// Value of parameter written too high.
    pub const TOO_HIGH: Self = Self(0x0609_0031);
    /// General error.
    pub const GENERAL: Self = Self(0x0800_0000);
    /// Data cannot be transferred or stored because of the present device state.
    pub const DEVICE_STATE: Self = Self(0x0800_0022);

    /// The CiA 301 meaning.
    pub fn text(self) -> &'static str {
        match self.0 {
            0x0503_0000 => "toggle bit not alternated",
            0x0504_0000 => "SDO protocol timed out",
            0x0504_0001 => "client/server command specifier not valid or unknown",
            0x0504_0002 => "invalid block size",
            0x0504_0003 => "invalid sequence number",
            0x0504_0004 => "CRC error",
            0x0504_0005 => "out of memory",
            0x0601_0000 => "unsupported access to an object",
            0x0601_0001 => "attempt to read a write only object",
            0x0601_0002 => "attempt to write a read only object",
            0x0602_0000 => "object does not exist in the object dictionary",
            0x0604_0041 => "object cannot be mapped to the PDO",
            0x0604_0042 => {
                "the number and length of the objects to be mapped would exceed PDO length"
            }
            0x0604_0043 => "general parameter incompatibility reason",
            0x0604_0047 => "general internal incompatibility in the device",
            0x0606_0000 => "access failed due to a hardware error",
            0x0607_0010 => "data type does not match, length of service parameter does not match",
            0x0607_0012 => "data type does not match, length of service parameter too high",
            0x0607_0013 => "data type does not match, length of service parameter too low",
            0x0609_0011 => "sub-index does not exist",
            0x0609_0030 => "invalid value for parameter (download only)",
            0x0609_0031 => "value of parameter written too high (download only)",
            0x0609_0032 => "value of parameter written too low (download only)",
            0x0609_0036 => "maximum value is less than minimum value",
            0x060A_0023 => "resource not available: SDO connection",
            0x0800_0000 => "general error",
            0x0800_0020 => "data cannot be transferred or stored to the application",
            0x0800_0021 => "data cannot be transferred or stored because of local control",
            0x0800_0022 => {
                "data cannot be transferred or stored because of the present device state"
            }
            0x0800_0023 => {
                "object dictionary dynamic generation fails or no object dictionary present"
            }
            0x0800_0024 => "no data available",
            _ => "unknown abort code",
        }
    }
}

impl core::fmt::Display for AbortCode {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{:#010x} ({})", self.0, self.text())
    }
}

/// One SDO frame, either direction, as CiA 301 defines its command byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdoFrame {
    /// Client: expedited download of 1..=4 bytes (`data[..len]`).
    DownloadExpedited {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Bytes (little-endian value).
        data: [u8; 4],
        /// 1..=4.
        len: u8,
    },
    /// Server: download confirmed.
    DownloadResponse {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
    /// Client: initiate upload.
    UploadRequest {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
    /// Server: expedited upload of 1..=4 bytes (or unsized: `len` 4).
    UploadExpedited {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Bytes.
        data: [u8; 4],
        /// 1..=4.
        len: u8,
    },
    /// Server: segmented upload follows, `size` bytes in total.
    UploadSegmentedInit {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Total size.
        size: u32,
    },
    /// Client: request the next segment.
    UploadSegmentRequest {
        /// Toggle bit.
        toggle: bool,
    },
    /// Server: one segment of up to 7 bytes.
    UploadSegment {
        /// Toggle bit.
        toggle: bool,
        /// Bytes (`data[..len]`).
        data: [u8; 7],
        /// 0..=7.
        len: u8,
        /// Last segment.
        last: bool,
    },
    /// Either side: abort.
    Abort {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Why.
        code: AbortCode,
    },
}

/// Why a frame on an SDO COB-ID could not be parsed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SdoFrameError {
    /// SDO frames are always 8 bytes.
    #[error("SDO frame with DLC {0}, expected 8")]
    Dlc(u8),
    /// Remote frame.
    #[error("remote frame on an SDO COB-ID")]
    Remote,
    /// Command specifier not one this implementation speaks (block transfer, …).
    #[error("SDO command byte {0:#04x} not supported")]
    Command(u8),
}

/// Which side sent the frame (the command specifiers overlap).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// Client → server (0x600 + node).
    Client,
    /// Server → client (0x580 + node).
    Server,
}

fn mux(d: &[u8; 8]) -> (u16, u8) {
    (u16::from_le_bytes([d[1], d[2]]), d[3])
}

impl SdoFrame {
    /// The 8 data bytes.
    pub fn to_bytes(&self) -> [u8; 8] {
        let mut d = [0u8; 8];
        let put_mux = |d: &mut [u8; 8], index: u16, sub: u8| {
            d[1..3].copy_from_slice(&index.to_le_bytes());
            d[3] = sub;
        };
        match *self {
            SdoFrame::DownloadExpedited {
                index,
                sub,
                data,
                len,
            } => {
                let n = 4 - len.clamp(1, 4);
                d[0] = 0x20 | (n << 2) | 0x03;
                put_mux(&mut d, index, sub);
                d[4..8].copy_from_slice(&data);
            }
            SdoFrame::DownloadResponse { index, sub } => {
                d[0] = 0x60;
                put_mux(&mut d, index, sub);
            }
            SdoFrame::UploadRequest { index, sub } => {
                d[0] = 0x40;
                put_mux(&mut d, index, sub);
            }
            SdoFrame::UploadExpedited {
                index,
                sub,
                data,
                len,
            } => {
                let n = 4 - len.clamp(1, 4);
                d[0] = 0x40 | (n << 2) | 0x03;
                put_mux(&mut d, index, sub);
                d[4..8].copy_from_slice(&data);
            }
            SdoFrame::UploadSegmentedInit { index, sub, size } => {
                d[0] = 0x41;
                put_mux(&mut d, index, sub);
                d[4..8].copy_from_slice(&size.to_le_bytes());
            }
            SdoFrame::UploadSegmentRequest { toggle } => d[0] = 0x60 | (u8::from(toggle) << 4),
            SdoFrame::UploadSegment {
                toggle,
                data,
                len,
                last,
            } => {
                let len = len.min(7);
                d[0] = (u8::from(toggle) << 4) | ((7 - len) << 1) | u8::from(last);
                d[1..1 + usize::from(len)].copy_from_slice(&data[..usize::from(len)]);
            }
            SdoFrame::Abort { index, sub, code } => {
                d[0] = 0x80;
                put_mux(&mut d, index, sub);
                d[4..8].copy_from_slice(&code.0.to_le_bytes());
            }
        }
        d
    }

    /// The frame on `cob`.
    pub fn to_frame(&self, cob: u16) -> Option<Frame> {
        Frame::new_standard(cob, &self.to_bytes())
    }

    /// Parse a frame sent by `side`.
    pub fn parse(f: &Frame, side: Side) -> Result<Self, SdoFrameError> {
        if f.is_remote_frame() {
            return Err(SdoFrameError::Remote);
        }
        if f.dlc() != 8 {
            return Err(SdoFrameError::Dlc(f.dlc() as u8));
        }
        let d = f.data8();
        let cmd = d[0];
        let (index, sub) = mux(d);
        let four = [d[4], d[5], d[6], d[7]];
        if cmd == 0x80 {
            return Ok(SdoFrame::Abort {
                index,
                sub,
                code: AbortCode(u32::from_le_bytes(four)),
            });
        }
        let exp_len = |c: u8| {
            // e = 1; s = 1 → 4 − n bytes; s = 0 → unspecified (take 4).
            if c & 0x01 != 0 {
                4 - ((c >> 2) & 0x03)
            } else {
                4
            }
        };
        match (side, cmd >> 5) {
            (Side::Client, 1) if cmd & 0x02 != 0 => Ok(SdoFrame::DownloadExpedited {
                index,
                sub,
                data: four,
                len: exp_len(cmd),
            }),
            (Side::Client, 2) if cmd & 0x1F == 0 => Ok(SdoFrame::UploadRequest { index, sub }),
            (Side::Client, 3) if cmd & 0x0F == 0 => Ok(SdoFrame::UploadSegmentRequest {
                toggle: cmd & 0x10 != 0,
            }),
            (Side::Server, 3) if cmd & 0x1F == 0 => Ok(SdoFrame::DownloadResponse { index, sub }),
            (Side::Server, 2) if cmd & 0x02 != 0 => Ok(SdoFrame::UploadExpedited {
                index,
                sub,
                data: four,
                len: exp_len(cmd),
            }),
            (Side::Server, 2) if cmd & 0x03 == 0x01 => Ok(SdoFrame::UploadSegmentedInit {
                index,
                sub,
                size: u32::from_le_bytes(four),
            }),
            (Side::Server, 0) => {
                let len = 7 - ((cmd >> 1) & 0x07);
                let mut data = [0u8; 7];
                data.copy_from_slice(&d[1..8]);
                Ok(SdoFrame::UploadSegment {
                    toggle: cmd & 0x10 != 0,
                    data,
                    len,
                    last: cmd & 0x01 != 0,
                })
            }
            _ => Err(SdoFrameError::Command(cmd)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn command_bytes_are_cia301s() {
        let d = SdoFrame::DownloadExpedited {
            index: 0x6060,
            sub: 0,
            data: [10, 0, 0, 0],
            len: 1,
        }
        .to_bytes();
        assert_eq!(d, [0x2F, 0x60, 0x60, 0x00, 10, 0, 0, 0]);
        let d = SdoFrame::DownloadExpedited {
            index: 0x1017,
            sub: 0,
            data: [100, 0, 0, 0],
            len: 2,
        }
        .to_bytes();
        assert_eq!(d[0], 0x2B);
        assert_eq!(
            SdoFrame::UploadRequest {
                index: 0x6076,
                sub: 0
            }
            .to_bytes(),
            [0x40, 0x76, 0x60, 0, 0, 0, 0, 0]
        );
        assert_eq!(
            SdoFrame::UploadSegmentRequest { toggle: true }.to_bytes()[0],
            0x70
        );
        let f = Frame::new_standard(0x585, &[0x43, 0x76, 0x60, 0, 0x10, 0x27, 0, 0]).unwrap();
        assert_eq!(
            SdoFrame::parse(&f, Side::Server),
            Ok(SdoFrame::UploadExpedited {
                index: 0x6076,
                sub: 0,
                data: [0x10, 0x27, 0, 0],
                len: 4
            })
        );
        assert_eq!(
            AbortCode(0x0602_0000).to_string(),
            "0x06020000 (object does not exist in the object dictionary)"
        );
    }

    fn server(f: &Frame, bytes: [u8; 8]) -> Frame {
        let _ = f;
        Frame::new_standard(0x585, &bytes).unwrap()
    }

    #[test]
    fn client_download_upload_abort_timeout() {
        let mut c = SdoClient::new(5, 10);
        let mut tx = None;
        let req = c.download(0, 0x6060, 0, &[10]).unwrap().unwrap();
        assert_eq!(req.raw_id(), 0x605);
        assert_eq!(c.download(0, 1, 0, &[1]), Err(SdoError::Busy));
        // A response for another object is a protocol error and aborts.
        let wrong = server(&req, [0x60, 0x61, 0x60, 0, 0, 0, 0, 0]);
        assert!(matches!(
            c.on_frame(1, &wrong, &mut tx),
            Some(Err(SdoError::Protocol { .. }))
        ));
        assert_eq!(tx.take().unwrap().data()[0], 0x80);
        c.download(2, 0x6060, 0, &[10]).unwrap();
        let ok = server(&req, [0x60, 0x60, 0x60, 0, 0, 0, 0, 0]);
        assert_eq!(
            c.on_frame(3, &ok, &mut tx),
            Some(Ok(SdoDone::Downloaded {
                index: 0x6060,
                sub: 0
            }))
        );
        c.upload(4, 0x1600, 1).unwrap();
        let abort = server(
            &req,
            SdoFrame::Abort {
                index: 0x1600,
                sub: 1,
                code: AbortCode::NO_OBJECT,
            }
            .to_bytes(),
        );
        assert_eq!(
            c.on_frame(5, &abort, &mut tx),
            Some(Err(SdoError::Abort {
                index: 0x1600,
                sub: 1,
                code: AbortCode::NO_OBJECT
            }))
        );
        c.upload(6, 0x6076, 0).unwrap();
        assert_eq!(c.poll(15, &mut tx), None);
        assert_eq!(
            c.poll(16, &mut tx),
            Some(Err(SdoError::Timeout {
                index: 0x6076,
                sub: 0
            }))
        );
        let a = tx.take().unwrap();
        assert_eq!(
            SdoFrame::parse(&a, Side::Client),
            Ok(SdoFrame::Abort {
                index: 0x6076,
                sub: 0,
                code: AbortCode::TIMEOUT
            })
        );
        assert!(!c.busy());
    }

    #[test]
    fn segmented_upload_and_toggle_check() {
        let mut c = SdoClient::new(5, 1000);
        let mut tx = None;
        let dummy = Frame::new_standard(0x585, &[0; 8]).unwrap();
        c.upload(0, 0x1008, 0).unwrap();
        let init = server(
            &dummy,
            SdoFrame::UploadSegmentedInit {
                index: 0x1008,
                sub: 0,
                size: 10,
            }
            .to_bytes(),
        );
        assert_eq!(c.on_frame(1, &init, &mut tx), None);
        assert_eq!(tx.take().unwrap().data()[0], 0x60);
        let seg = |toggle, text: &[u8], last| {
            let mut data = [0u8; 7];
            data[..text.len()].copy_from_slice(text);
            server(
                &dummy,
                SdoFrame::UploadSegment {
                    toggle,
                    data,
                    len: text.len() as u8,
                    last,
                }
                .to_bytes(),
            )
        };
        assert_eq!(c.on_frame(2, &seg(false, b"proxgri", false), &mut tx), None);
        assert_eq!(tx.take().unwrap().data()[0], 0x70);
        let done = c
            .on_frame(3, &seg(true, b"p-d", true), &mut tx)
            .unwrap()
            .unwrap();
        assert_eq!(done.bytes(), b"proxgrip-d");
        c.upload(4, 0x1008, 0).unwrap();
        c.on_frame(5, &init, &mut tx);
        assert!(matches!(
            c.on_frame(6, &seg(true, b"x", false), &mut tx),
            Some(Err(SdoError::Protocol {
                what: "toggle bit not alternated",
                ..
            }))
        ));
    }

    proptest! {
        #[test]
        fn garbage_never_panics(bytes in proptest::array::uniform8(any::<u8>()), dlc in 0usize..=8) {
            let f = Frame::new_standard(0x585, &bytes[..dlc]).unwrap();
            let _ = SdoFrame::parse(&f, Side::Server);
            let _ = SdoFrame::parse(&f, Side::Client);
            let mut c = SdoClient::new(5, 10);
            let mut tx = None;
            c.upload(0, 0x1000, 0).unwrap();
            let _ = c.on_frame(1, &f, &mut tx);
        }

        #[test]
        fn expedited_round_trip(index in any::<u16>(), sub in any::<u8>(), data in proptest::array::uniform4(any::<u8>()), len in 1u8..=4) {
            let mut data = data;
            for b in &mut data[usize::from(len)..] { *b = 0; }
            for (fr, side) in [
                (SdoFrame::DownloadExpedited { index, sub, data, len }, Side::Client),
                (SdoFrame::UploadExpedited { index, sub, data, len }, Side::Server),
            ] {
                let f = fr.to_frame(0x600).unwrap();
                prop_assert_eq!(SdoFrame::parse(&f, side), Ok(fr));
            }
        }
    }
}
