//! Names the drive protocols' frames in a `candump` log, for `proxgripctl
//! decode` ([`crate::can::candump::decode_log_with`]): with
//! `[drive] protocol = "cia402"` the CANopen frames of the configured nodes
//! (NMT, SYNC, EMCY, the PDOs with the mapping the master configures, SDO
//! with index, sub-index and abort code, heartbeat); with `"mit"` the MIT
//! command and reply frames of the configured IDs. Off the RT path.

use std::io::{self, Write};

use embedded_can::Frame as _;

use super::cia402::emcy::{self, Emcy};
use super::cia402::nmt::{NmtCommand, NmtState};
use super::cia402::pdo::Mapping;
use super::cia402::sdo::{self, SdoFrame, Side};
use super::cia402::startup::{object_name, Pdo};
use super::mit::{MitCodec, MitIncoming};
use super::DriveProtocol;
use crate::can::candump::Describe;
use crate::can::Frame;
use crate::config::Config;

/// The drive protocol's describer of a configuration.
#[derive(Debug, Clone)]
pub enum DriveDescriber {
    /// `protocol = "proxgrip"`: no frames of its own (the proxgrip codec decodes them).
    None,
    /// CiA 402 nodes `[right, left]`, the master's node ID and the SYNC COB-ID.
    Cia402 {
        /// Node IDs per finger.
        nodes: [u8; 2],
        /// The master's own node ID (its heartbeat).
        master: u8,
        /// `cycle.sync_cob_id`.
        sync: u16,
    },
    /// MIT actuators: one codec per finger (command ID = node ID, shared reply ID).
    Mit {
        /// Codecs per finger.
        codecs: Box<[MitCodec; 2]>,
        /// Node IDs per finger.
        nodes: [u8; 2],
        /// The replies' ID.
        reply_id: u16,
    },
}

impl DriveDescriber {
    /// From a validated configuration.
    pub fn from_config(cfg: &Config) -> Self {
        let d = &cfg.drive;
        match d.protocol {
            DriveProtocol::Proxgrip => Self::None,
            DriveProtocol::Cia402 => match &d.cia402 {
                Some(c) => Self::Cia402 {
                    nodes: c.node_ids,
                    master: c.master_node_id,
                    sync: cfg.cycle.sync_cob_id,
                },
                None => Self::None,
            },
            DriveProtocol::Mit => {
                match d.mit.as_ref().and_then(|m| m.ranges().ok().map(|r| (m, r))) {
                    Some((m, r)) => Self::Mit {
                        codecs: Box::new(m.node_ids.map(|n| MitCodec::new(n, m.reply_id, r))),
                        nodes: m.node_ids,
                        reply_id: m.reply_id,
                    },
                    None => Self::None,
                }
            }
        }
    }

    fn cia402(
        nodes: [u8; 2],
        master: u8,
        sync: u16,
        f: &Frame,
        w: &mut dyn Write,
    ) -> io::Result<bool> {
        let id = f.raw_id() as u16;
        let d = &f.data8()[..f.dlc().min(8)];
        if id == 0x000 {
            match NmtCommand::parse(f) {
                Some((c, node)) => write!(w, " NMT {c:?} node {node}")?,
                None => write!(w, " NMT (malformed, {} bytes)", d.len())?,
            }
            return Ok(true);
        }
        if id == sync {
            match d {
                [] => write!(w, " SYNC")?,
                [c] => write!(w, " SYNC counter={c}")?,
                _ => write!(w, " SYNC (malformed, {} bytes)", d.len())?,
            }
            return Ok(true);
        }
        let node_of = |base: u16| (0..2).find(|&j| id == base + u16::from(nodes[j]));
        let finger = |j: usize| format!("finger {j} node {}", nodes[j]);
        if let Some(j) = node_of(0x080) {
            match Emcy::decode(f) {
                Ok(e) => write!(
                    w,
                    " EMCY {} code={:#06x} ({}) register={:#04x}",
                    finger(j),
                    e.code,
                    emcy::error_code_text(e.code),
                    e.register
                )?,
                Err(e) => write!(w, " EMCY {} ERROR: {e}", finger(j))?,
            }
            return Ok(true);
        }
        for (pdo, label) in [
            (Pdo::Tpdo1, "TPDO1"),
            (Pdo::Tpdo2, "TPDO2"),
            (Pdo::Rpdo1, "RPDO1"),
        ] {
            if let Some(j) = node_of(pdo.cob(0)) {
                write!(w, " {label} {}", finger(j))?;
                // The mapping the master configures (a drive with a fixed
                // mapping may differ: docs/drives.md).
                let Ok(m) = Mapping::new(pdo.wanted()) else {
                    return Ok(true);
                };
                if d.len() < m.bytes() {
                    write!(
                        w,
                        " ERROR: {} bytes, the mapping needs {}",
                        d.len(),
                        m.bytes()
                    )?;
                    return Ok(true);
                }
                for e in m.entries() {
                    let name = object_name(e.index);
                    match e.index {
                        0x6040 | 0x6041 => {
                            let v = m.read_u64(d, e.index).unwrap_or(0);
                            write!(w, " {name}={v:#06x}")?;
                        }
                        _ => {
                            let v = m.read_i64(d, e.index).unwrap_or(0);
                            let unit = match e.index {
                                0x6071 | 0x6077 => " permille",
                                0x6064 => " counts",
                                _ => "",
                            };
                            write!(w, " {name}={v}{unit}")?;
                        }
                    }
                }
                return Ok(true);
            }
        }
        for (base, side, dir) in [
            (0x600, Side::Client, "request"),
            (0x580, Side::Server, "response"),
        ] {
            if let Some(j) = node_of(base) {
                write!(w, " SDO {dir} {}", finger(j))?;
                match SdoFrame::parse(f, side) {
                    Ok(s) => write_sdo(w, &s)?,
                    Err(e) => write!(w, " ERROR: {e}")?,
                }
                return Ok(true);
            }
        }
        let heartbeat = |who: &str, w: &mut dyn Write| -> io::Result<()> {
            match d.first().and_then(|b| NmtState::from_byte(*b)) {
                Some(s) if d.len() == 1 => write!(w, " heartbeat {who} state={s:?}"),
                _ => write!(w, " heartbeat {who} (malformed: {d:02X?})"),
            }
        };
        if let Some(j) = node_of(0x700) {
            heartbeat(&finger(j), w)?;
            return Ok(true);
        }
        if id == 0x700 + u16::from(master) {
            heartbeat(&format!("master node {master}"), w)?;
            return Ok(true);
        }
        Ok(false)
    }
}

fn write_sdo(w: &mut dyn Write, s: &SdoFrame) -> io::Result<()> {
    let obj = |index: u16, sub: u8| format!("{index:#06x}:{sub:02x} ({})", object_name(index));
    let value = |data: &[u8; 4], len: u8| {
        let n = usize::from(len.min(4));
        data[..n]
            .iter()
            .enumerate()
            .fold(0u32, |v, (i, b)| v | u32::from(*b) << (8 * i))
    };
    match *s {
        SdoFrame::DownloadExpedited {
            index,
            sub,
            data,
            len,
        } => write!(
            w,
            " download {} = {} ({len} bytes)",
            obj(index, sub),
            value(&data, len)
        ),
        SdoFrame::DownloadResponse { index, sub } => write!(w, " download {} ok", obj(index, sub)),
        SdoFrame::UploadRequest { index, sub } => write!(w, " upload {}", obj(index, sub)),
        SdoFrame::UploadExpedited {
            index,
            sub,
            data,
            len,
        } => write!(
            w,
            " upload {} = {} ({len} bytes)",
            obj(index, sub),
            value(&data, len)
        ),
        SdoFrame::UploadSegmentedInit { index, sub, size } => {
            write!(w, " upload {} segmented, {size} bytes", obj(index, sub))
        }
        SdoFrame::UploadSegmentRequest { toggle } => {
            write!(w, " upload segment request toggle={}", u8::from(toggle))
        }
        SdoFrame::UploadSegment {
            toggle,
            data,
            len,
            last,
        } => write!(
            w,
            " upload segment toggle={} {:02X?}{}",
            u8::from(toggle),
            &data[..usize::from(len.min(7))],
            if last { " (last)" } else { "" }
        ),
        SdoFrame::Abort { index, sub, code } => write!(
            w,
            " ABORT {} code={:#010x} ({})",
            obj(index, sub),
            code.0,
            code.text()
        ),
    }
}

impl Describe for DriveDescriber {
    fn describe(&self, f: &Frame, w: &mut dyn Write) -> io::Result<bool> {
        if f.is_remote_frame() {
            return Ok(false);
        }
        match self {
            Self::None => Ok(false),
            Self::Cia402 {
                nodes,
                master,
                sync,
            } => Self::cia402(*nodes, *master, *sync, f, w),
            Self::Mit {
                codecs,
                nodes,
                reply_id,
            } => {
                let id = f.raw_id();
                for (j, c) in codecs.iter().enumerate() {
                    if id == u32::from(nodes[j]) {
                        write!(w, " MIT command finger {j} node {}", nodes[j])?;
                        match c.decode_command(f) {
                            Ok(MitIncoming::Special(s)) => write!(w, " {s:?}")?,
                            Ok(MitIncoming::Command(m)) => write!(
                                w,
                                " p_des={:.4} rad v_des={:.3} rad/s kp={:.3} kd={:.4} t_ff={:.4} N·m",
                                m.p_des, m.v_des, m.kp, m.kd, m.t_ff
                            )?,
                            Err(e) => write!(w, " ERROR: {e}")?,
                        }
                        return Ok(true);
                    }
                }
                // One reply ID for both: the actuator's ID is in byte 0.
                if let Some(c) = codecs.first() {
                    if id == u32::from(*reply_id) {
                        write!(w, " MIT reply")?;
                        match c.decode_reply(f) {
                            Ok(r) => {
                                match (0..2).find(|&j| nodes[j] == r.id) {
                                    Some(j) => write!(w, " finger {j} node {}", r.id)?,
                                    None => write!(w, " node {} (not configured)", r.id)?,
                                }
                                write!(
                                    w,
                                    " position={:.4} rad velocity={:.3} rad/s torque={:.4} N·m",
                                    r.position, r.velocity, r.torque
                                )?;
                                if let Some(t) = r.temperature_c {
                                    write!(w, " temperature={t} °C")?;
                                }
                                if let Some(e) = r.error {
                                    write!(w, " error={e:#04x}")?;
                                }
                            }
                            Err(e) => write!(w, " ERROR: {e}")?,
                        }
                        return Ok(true);
                    }
                }
                Ok(false)
            }
        }
    }
}

// SDO COB-IDs are computed from the node here; keep them the module's.
const _: () = assert!(sdo::rx_cob(0) == 0x600 && sdo::tx_cob(0) == 0x580);
const _: () = assert!(emcy::cob_id(0) == 0x080);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drive::mit::{MitCommand, MitReply, Special};

    fn cfg(text: &str) -> Config {
        Config::from_toml_str(text, "test").unwrap()
    }

    fn say(d: &DriveDescriber, f: &Frame) -> Option<String> {
        let mut out = Vec::new();
        d.describe(f, &mut out)
            .unwrap()
            .then(|| String::from_utf8(out).unwrap())
    }

    /// The number after `key` in `s`.
    fn num(s: &str, key: &str) -> f64 {
        let at = s.find(key).unwrap() + key.len();
        s[at..].split(' ').next().unwrap().parse().unwrap()
    }

    fn frame(id: u16, data: &[u8]) -> Frame {
        Frame::new_standard(id, data).unwrap()
    }

    #[test]
    fn canopen_frames_of_the_configured_nodes_are_named() {
        let d = DriveDescriber::from_config(&cfg(include_str!("../../config/sim-cia402.toml")));
        // Nodes [5, 6], master 126.
        let cases: [(u16, &[u8], &str); 11] = [
            (0x000, &[0x01, 5], " NMT Start node 5"),
            (0x080, &[], " SYNC"),
            (0x080, &[7], " SYNC counter=7"),
            (
                0x085,
                &[0x10, 0x23, 0x01, 0, 0, 0, 0, 0],
                " EMCY finger 0 node 5 code=0x2310",
            ),
            // statusword 0x0637, position -2 counts, torque actual 100 ‰
            (
                0x186,
                &[0x37, 0x06, 0xFE, 0xFF, 0xFF, 0xFF, 100, 0],
                " TPDO1 finger 1 node 6 statusword=0x0637 position actual value=-2 counts",
            ),
            (
                0x205,
                &[0x0F, 0x00, 0x9C, 0xFF],
                " RPDO1 finger 0 node 5 controlword=0x000f",
            ),
            (
                0x605,
                &[0x2B, 0x17, 0x10, 0x00, 0x0A, 0x00, 0, 0],
                " SDO request finger 0 node 5 download 0x1017:00",
            ),
            (
                0x585,
                &[0x80, 0x17, 0x10, 0x00, 0x00, 0x00, 0x02, 0x06],
                " SDO response finger 0 node 5 ABORT 0x1017:00",
            ),
            (
                0x705,
                &[0x05],
                " heartbeat finger 0 node 5 state=Operational",
            ),
            (
                0x77E,
                &[0x7F],
                " heartbeat master node 126 state=PreOperational",
            ),
            (0x706, &[], " heartbeat finger 1 node 6 (malformed"),
        ];
        for (id, data, want) in cases {
            let got = say(&d, &frame(id, data)).unwrap_or_else(|| panic!("{id:#x} not named"));
            assert!(got.starts_with(want), "{id:#x}: {got}");
        }
        let rpdo = say(&d, &frame(0x205, &[0x0F, 0x00, 0x9C, 0xFF])).unwrap();
        assert!(rpdo.ends_with("=-100 permille"), "{rpdo}");
        let abort = say(
            &d,
            &frame(0x585, &[0x80, 0x17, 0x10, 0x00, 0x00, 0x00, 0x02, 0x06]),
        )
        .unwrap();
        assert!(abort.contains("code=0x06020000"), "{abort}");
        // A short PDO is an error, not a panic; other nodes and IDs are not ours.
        assert!(say(&d, &frame(0x186, &[1])).unwrap().contains("ERROR"));
        assert_eq!(say(&d, &frame(0x187, &[0; 8])), None);
        assert_eq!(say(&d, &frame(0x101, &[0; 8])), None);
        // proxgrip frames: nothing of its own.
        let p = DriveDescriber::from_config(&Config::default());
        assert_eq!(say(&p, &frame(0x000, &[1, 5])), None);
    }

    #[test]
    fn mit_commands_and_replies_are_named_with_their_units() {
        let c = cfg(include_str!("../../config/sim-mit.toml"));
        let d = DriveDescriber::from_config(&c);
        let DriveDescriber::Mit { codecs, .. } = &d else {
            panic!("not MIT: {d:?}");
        };
        let cmd = codecs[1]
            .encode_command(&MitCommand {
                p_des: 0.0,
                v_des: 0.0,
                kp: 0.0,
                kd: 0.0,
                t_ff: 0.25,
            })
            .unwrap();
        let got = say(&d, &cmd).unwrap();
        assert!(
            got.starts_with(" MIT command finger 1 node 2 p_des="),
            "{got}"
        );
        assert!((num(&got, "t_ff=") - 0.25).abs() < 1e-3, "{got}");
        let enter = codecs[0].special(Special::EnterMotorMode).unwrap();
        assert_eq!(
            say(&d, &enter).unwrap(),
            " MIT command finger 0 node 1 EnterMotorMode"
        );
        let reply = codecs[0]
            .encode_reply(&MitReply {
                id: 1,
                position: 1.0,
                velocity: 0.0,
                torque: -0.5,
                temperature_c: None,
                error: None,
            })
            .unwrap();
        let got = say(&d, &reply).unwrap();
        assert!(
            got.starts_with(" MIT reply finger 0 node 1 position="),
            "{got}"
        );
        assert!((num(&got, "position=") - 1.0).abs() < 1e-3, "{got}");
        assert!((num(&got, "torque=") + 0.5).abs() < 1e-2, "{got}");
    }
}
