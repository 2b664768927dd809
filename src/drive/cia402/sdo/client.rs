//! The sans-IO SDO client: one transfer at a time, each frame answered
//! within the timeout or the transfer aborted.

use super::{rx_cob, tx_cob, AbortCode, SdoFrame, Side, UPLOAD_CAP};
use crate::can::Frame;
use embedded_can::Frame as _;

/// Why a transfer failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SdoError {
    /// The server aborted.
    #[error("SDO {index:#06x}:{sub:02x} aborted by the drive: {code}")]
    Abort {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Abort code.
        code: AbortCode,
    },
    /// No answer within the timeout (the client sent an abort).
    #[error("SDO {index:#06x}:{sub:02x}: no answer within the timeout")]
    Timeout {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
    /// An answer that does not fit the request (wrong object, toggle, …);
    /// the client sent an abort.
    #[error("SDO {index:#06x}:{sub:02x}: protocol error ({what})")]
    Protocol {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// What did not fit.
        what: &'static str,
    },
    /// A transfer is already running.
    #[error("SDO client busy")]
    Busy,
}

/// A finished transfer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdoDone {
    /// Download confirmed.
    Downloaded {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
    /// Upload finished: `data[..len]`.
    Uploaded {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Bytes.
        data: [u8; UPLOAD_CAP],
        /// Length.
        len: usize,
    },
}

impl SdoDone {
    /// An upload's value as a little-endian integer of up to 4 bytes.
    pub fn value_u32(&self) -> Option<u32> {
        match self {
            SdoDone::Uploaded { data, len, .. } if *len <= 4 => {
                let mut b = [0u8; 4];
                b[..*len].copy_from_slice(&data[..*len]);
                Some(u32::from_le_bytes(b))
            }
            _ => None,
        }
    }

    /// Bytes uploaded (empty for a download).
    pub fn bytes(&self) -> &[u8] {
        match self {
            SdoDone::Uploaded { data, len, .. } => &data[..*len],
            SdoDone::Downloaded { .. } => &[],
        }
    }
}

/// Outcome of a transfer.
pub type SdoResult = Result<SdoDone, SdoError>;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pending {
    Idle,
    Download {
        index: u16,
        sub: u8,
    },
    Upload {
        index: u16,
        sub: u8,
    },
    Segments {
        index: u16,
        sub: u8,
        toggle: bool,
        size: usize,
        got: usize,
    },
}

/// A sans-IO SDO client for one server node.
#[derive(Debug, Clone)]
pub struct SdoClient {
    node: u8,
    timeout_ns: u64,
    pending: Pending,
    deadline_ns: u64,
    buf: [u8; UPLOAD_CAP],
}

impl SdoClient {
    /// A client for `node` with a per-frame answer timeout.
    pub fn new(node: u8, timeout_ns: u64) -> Self {
        Self {
            node,
            timeout_ns,
            pending: Pending::Idle,
            deadline_ns: 0,
            buf: [0; UPLOAD_CAP],
        }
    }

    /// When the running transfer's answer timeout runs out (a poll at or
    /// after it aborts the transfer); `None` when idle.
    pub fn next_deadline(&self) -> Option<u64> {
        self.busy().then_some(self.deadline_ns)
    }

    /// A transfer is running.
    pub fn busy(&self) -> bool {
        self.pending != Pending::Idle
    }

    fn send(&self, f: SdoFrame) -> Option<Frame> {
        f.to_frame(rx_cob(self.node))
    }

    /// Start an expedited download of `data` (1..=4 bytes; more are cut).
    pub fn download(
        &mut self,
        now_ns: u64,
        index: u16,
        sub: u8,
        data: &[u8],
    ) -> Result<Option<Frame>, SdoError> {
        if self.busy() {
            return Err(SdoError::Busy);
        }
        let len = data.len().clamp(1, 4);
        let mut four = [0u8; 4];
        four[..data.len().min(4)].copy_from_slice(&data[..data.len().min(4)]);
        self.pending = Pending::Download { index, sub };
        self.deadline_ns = now_ns.saturating_add(self.timeout_ns);
        Ok(self.send(SdoFrame::DownloadExpedited {
            index,
            sub,
            data: four,
            len: len as u8,
        }))
    }

    /// Start an upload.
    pub fn upload(&mut self, now_ns: u64, index: u16, sub: u8) -> Result<Option<Frame>, SdoError> {
        if self.busy() {
            return Err(SdoError::Busy);
        }
        self.pending = Pending::Upload { index, sub };
        self.deadline_ns = now_ns.saturating_add(self.timeout_ns);
        Ok(self.send(SdoFrame::UploadRequest { index, sub }))
    }

    fn ids(&self) -> (u16, u8) {
        match self.pending {
            Pending::Download { index, sub }
            | Pending::Upload { index, sub }
            | Pending::Segments { index, sub, .. } => (index, sub),
            Pending::Idle => (0, 0),
        }
    }

    fn fail(&mut self, what: &'static str, tx: &mut Option<Frame>) -> SdoResult {
        let (index, sub) = self.ids();
        *tx = self.send(SdoFrame::Abort {
            index,
            sub,
            code: AbortCode::COMMAND,
        });
        self.pending = Pending::Idle;
        Err(SdoError::Protocol { index, sub, what })
    }

    /// Offer a frame from the server's COB-ID (others are ignored: `None`).
    /// `tx` receives a frame to send (next segment request or an abort).
    pub fn on_frame(
        &mut self,
        now_ns: u64,
        f: &Frame,
        tx: &mut Option<Frame>,
    ) -> Option<SdoResult> {
        if f.raw_id() != u32::from(tx_cob(self.node)) || f.is_extended() || !self.busy() {
            return None;
        }
        let (index, sub) = self.ids();
        let Ok(frame) = SdoFrame::parse(f, Side::Server) else {
            return Some(self.fail("unparsable response", tx));
        };
        if let SdoFrame::Abort {
            index: i,
            sub: s,
            code,
        } = frame
        {
            self.pending = Pending::Idle;
            let _ = (i, s);
            return Some(Err(SdoError::Abort { index, sub, code }));
        }
        let r = match (self.pending, frame) {
            (Pending::Download { .. }, SdoFrame::DownloadResponse { index: i, sub: s })
                if (i, s) == (index, sub) =>
            {
                self.pending = Pending::Idle;
                Ok(SdoDone::Downloaded { index, sub })
            }
            (
                Pending::Upload { .. },
                SdoFrame::UploadExpedited {
                    index: i,
                    sub: s,
                    data,
                    len,
                },
            ) if (i, s) == (index, sub) => {
                self.pending = Pending::Idle;
                let mut out = [0u8; UPLOAD_CAP];
                out[..4].copy_from_slice(&data);
                Ok(SdoDone::Uploaded {
                    index,
                    sub,
                    data: out,
                    len: usize::from(len),
                })
            }
            (
                Pending::Upload { .. },
                SdoFrame::UploadSegmentedInit {
                    index: i,
                    sub: s,
                    size,
                },
            ) if (i, s) == (index, sub) => {
                if size as usize > UPLOAD_CAP {
                    return Some(self.fail("upload larger than the client buffer", tx));
                }
                self.pending = Pending::Segments {
                    index,
                    sub,
                    toggle: false,
                    size: size as usize,
                    got: 0,
                };
                self.deadline_ns = now_ns.saturating_add(self.timeout_ns);
                *tx = self.send(SdoFrame::UploadSegmentRequest { toggle: false });
                return None;
            }
            (
                Pending::Segments {
                    toggle, size, got, ..
                },
                SdoFrame::UploadSegment {
                    toggle: t,
                    data,
                    len,
                    last,
                },
            ) => {
                if t != toggle {
                    let (index, sub) = self.ids();
                    *tx = self.send(SdoFrame::Abort {
                        index,
                        sub,
                        code: AbortCode::TOGGLE,
                    });
                    self.pending = Pending::Idle;
                    return Some(Err(SdoError::Protocol {
                        index,
                        sub,
                        what: "toggle bit not alternated",
                    }));
                }
                let n = usize::from(len);
                if got + n > UPLOAD_CAP {
                    return Some(self.fail("upload larger than the client buffer", tx));
                }
                self.buf[got..got + n].copy_from_slice(&data[..n]);
                let got = got + n;
                if last {
                    self.pending = Pending::Idle;
                    if got != size && size != 0 {
                        return Some(Err(SdoError::Protocol {
                            index,
                            sub,
                            what: "segmented upload length differs from its announced size",
                        }));
                    }
                    return Some(Ok(SdoDone::Uploaded {
                        index,
                        sub,
                        data: self.buf,
                        len: got,
                    }));
                }
                self.pending = Pending::Segments {
                    index,
                    sub,
                    toggle: !toggle,
                    size,
                    got,
                };
                self.deadline_ns = now_ns.saturating_add(self.timeout_ns);
                *tx = self.send(SdoFrame::UploadSegmentRequest { toggle: !toggle });
                return None;
            }
            _ => return Some(self.fail("response does not match the request", tx)),
        };
        Some(r)
    }

    /// Check the timeout; on expiry an abort goes into `tx`.
    pub fn poll(&mut self, now_ns: u64, tx: &mut Option<Frame>) -> Option<SdoResult> {
        if !self.busy() || now_ns < self.deadline_ns {
            return None;
        }
        let (index, sub) = self.ids();
        *tx = self.send(SdoFrame::Abort {
            index,
            sub,
            code: AbortCode::TIMEOUT,
        });
        self.pending = Pending::Idle;
        Some(Err(SdoError::Timeout { index, sub }))
    }

    /// Drop a running transfer without a frame (NMT reset).
    pub fn cancel(&mut self) {
        self.pending = Pending::Idle;
    }
}
