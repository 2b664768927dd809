//! The simulated drive's SDO server: expedited transfers on its object
//! dictionary and the segmented upload of the device name.

use super::od::{find, Access, DataType, DEVICE_NAME, OD};
use super::SimDrive;
use crate::can::Frame;
use crate::drive::cia402::pdo::MapEntry;
use crate::drive::cia402::sdo::{self, AbortCode, SdoFrame, Side};
use crate::drive::TxFrames;

impl SimDrive {
    pub(super) fn respond(&self, f: SdoFrame, tx: &mut TxFrames) {
        if let Some(fr) = f.to_frame(sdo::tx_cob(self.node)) {
            tx.push(fr);
        }
    }

    pub(super) fn on_sdo(&mut self, f: &Frame, tx: &mut TxFrames) {
        let Ok(req) = SdoFrame::parse(f, Side::Client) else {
            let d = f.data8();
            self.respond(
                SdoFrame::Abort {
                    index: u16::from_le_bytes([d[1], d[2]]),
                    sub: d[3],
                    code: AbortCode::COMMAND,
                },
                tx,
            );
            return;
        };
        let abort = |index, sub, code| SdoFrame::Abort { index, sub, code };
        let resp = match req {
            SdoFrame::UploadRequest { index, sub } => self.upload(index, sub),
            SdoFrame::UploadSegmentRequest { toggle } => match self.seg {
                Some((off, t)) if t == toggle => {
                    let name = DEVICE_NAME.as_bytes();
                    let n = (name.len() - off).min(7);
                    let mut data = [0u8; 7];
                    data[..n].copy_from_slice(&name[off..off + n]);
                    let last = off + n == name.len();
                    self.seg = (!last).then_some((off + n, !t));
                    SdoFrame::UploadSegment {
                        toggle,
                        data,
                        len: n as u8,
                        last,
                    }
                }
                Some(_) => {
                    self.seg = None;
                    abort(0x1008, 0, AbortCode::TOGGLE)
                }
                None => abort(0, 0, AbortCode::COMMAND),
            },
            SdoFrame::DownloadExpedited {
                index,
                sub,
                data,
                len,
            } => match self.download(index, sub, u32::from_le_bytes(data), usize::from(len), tx) {
                Ok(()) => SdoFrame::DownloadResponse { index, sub },
                Err(code) => abort(index, sub, code),
            },
            SdoFrame::Abort { .. } => {
                self.seg = None;
                return;
            }
            _ => abort(0, 0, AbortCode::COMMAND),
        };
        self.respond(resp, tx);
    }

    pub(super) fn upload(&mut self, index: u16, sub: u8) -> SdoFrame {
        let refused = (index == 0x1017 && self.pitfalls.refuse_heartbeat_producer)
            || (index == 0x1016 && self.pitfalls.refuse_consumer_heartbeat);
        if refused {
            return SdoFrame::Abort {
                index,
                sub,
                code: AbortCode::NO_OBJECT,
            };
        }
        if index == 0x1400 && sub == 5 && self.pitfalls.refuse_rpdo_timer {
            return SdoFrame::Abort {
                index,
                sub,
                code: AbortCode::NO_SUBINDEX,
            };
        }
        let Some(i) = find(index, sub) else {
            let code = if OD.iter().any(|e| e.index == index) {
                AbortCode::NO_SUBINDEX
            } else {
                AbortCode::NO_OBJECT
            };
            return SdoFrame::Abort { index, sub, code };
        };
        let e = OD[i];
        if e.ty == DataType::Str {
            self.seg = Some((0, false));
            return SdoFrame::UploadSegmentedInit {
                index,
                sub,
                size: DEVICE_NAME.len() as u32,
            };
        }
        let v = if index == 0x6041 {
            u32::from(self.statusword())
        } else {
            self.values[i]
        };
        SdoFrame::UploadExpedited {
            index,
            sub,
            data: v.to_le_bytes(),
            len: e.ty.size() as u8,
        }
    }

    pub(super) fn download(
        &mut self,
        index: u16,
        sub: u8,
        v: u32,
        len: usize,
        tx: &mut TxFrames,
    ) -> Result<(), AbortCode> {
        let p = self.pitfalls;
        if (index == 0x1017 && p.refuse_heartbeat_producer)
            || (index == 0x1016 && p.refuse_consumer_heartbeat)
        {
            return Err(AbortCode::NO_OBJECT);
        }
        if index == 0x1400 && sub == 5 && p.refuse_rpdo_timer {
            return Err(AbortCode::NO_SUBINDEX);
        }
        if (index == 0x6007 && p.abort_option_read_only)
            || (index == 0x6072 && p.max_torque_read_only)
        {
            return Err(AbortCode::READ_ONLY);
        }
        let Some(i) = find(index, sub) else {
            return Err(if OD.iter().any(|e| e.index == index) {
                AbortCode::NO_SUBINDEX
            } else {
                AbortCode::NO_OBJECT
            });
        };
        let e = OD[i];
        if e.access != Access::Rw {
            return Err(AbortCode::READ_ONLY);
        }
        if len != e.ty.size() {
            return Err(AbortCode::LENGTH);
        }
        // Acknowledged, not applied.
        if p.keep_value.is_some_and(|k| (k.0, k.1) == (index, sub)) {
            return Ok(());
        }
        let is_map = matches!(index, 0x1600 | 0x1A00 | 0x1A01);
        if is_map {
            if p.fixed_mapping.is_some() {
                return Err(AbortCode::READ_ONLY);
            }
            let comm = match index {
                0x1600 => 0x1400,
                0x1A00 => 0x1800,
                _ => 0x1801,
            };
            // CiA 301: a mapping changes only while its PDO is invalid.
            if self.get(comm, 1) & 0x8000_0000 == 0 {
                return Err(AbortCode::DEVICE_STATE);
            }
            if sub == 0 {
                if v > 4 {
                    return Err(AbortCode::TOO_HIGH);
                }
                let mut bits = 0u32;
                for s in 1..=v as u8 {
                    bits += self.get(index, s) & 0xFF;
                }
                if bits > 64 {
                    return Err(AbortCode::PDO_LENGTH);
                }
            } else {
                if self.get(index, 0) != 0 {
                    return Err(AbortCode::DEVICE_STATE);
                }
                let m = MapEntry::from_raw(v);
                let Some(j) = find(m.index, m.sub) else {
                    return Err(AbortCode::NO_OBJECT);
                };
                if !OD[j].mappable || usize::from(m.bits) != OD[j].ty.size() * 8 {
                    return Err(AbortCode::NOT_MAPPABLE);
                }
                // The RPDO maps writable objects, TPDOs readable ones.
                if index == 0x1600 && OD[j].access != Access::Rw {
                    return Err(AbortCode::NOT_MAPPABLE);
                }
            }
        }
        match index {
            0x6060 => {
                let mode = v as u8 as i8;
                if (mode != 10 && mode != 0) || (mode == 10 && p.no_cst) {
                    return Err(AbortCode::INVALID_VALUE);
                }
                self.set(0x6061, 0, u32::from(mode as u8));
            }
            0x6040 => {
                self.values[i] = v;
                self.controlword(v as u16, tx);
                return Ok(());
            }
            _ => {}
        }
        self.values[i] = v;
        Ok(())
    }
}
