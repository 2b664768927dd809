//! can-utils interoperability: read and write `candump -l` log lines
//! (`(1700000000.123456) vcan0 101#0011223344556677`, which `canplayer`
//! replays) and decode a whole log into named signals with units for
//! `proxgripctl decode`.

use super::codec::{Codec, DecodeError, DecodeStats};
use super::e2e::E2eMonitor;
use super::frame::Frame;
use super::spec::{MessageKind, SignalSpec, COUNTER, CRC, SENSOR_RLI_LN};
use super::transport::{BusState, ErrorFrame};
use super::CanConfig;
use embedded_can::Frame as _;
use std::io::{self, BufRead, Write};

/// What a log line carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogEntry {
    /// A data frame (`123#11223344`, `12345678#…` for extended IDs).
    Data(Frame),
    /// A remote frame (`123#R`, `123#R4`).
    Remote(Frame),
    /// An error frame (8-digit ID with `CAN_ERR_FLAG` set).
    Error(ErrorFrame),
}

/// One parsed log line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LogRecord<'a> {
    /// Wall-clock time of the line [µs since the epoch].
    pub timestamp_us: u64,
    /// Interface name as logged.
    pub iface: &'a str,
    /// The frame.
    pub entry: LogEntry,
}

/// Why a log line could not be parsed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CandumpError {
    /// Not `(seconds.micros) iface frame`.
    #[error("expected `(sec.usec) iface ID#DATA`")]
    Format,
    /// The timestamp is not `(digits.6digits)`.
    #[error("bad timestamp")]
    Timestamp,
    /// The ID is not 3 (standard) or 8 (extended) hex digits.
    #[error("bad CAN ID")]
    Id,
    /// The data is not up to 8 hex byte pairs (or `R[dlc]`).
    #[error("bad data field")]
    Data,
    /// CAN FD (`ID##flags data`) frames are not part of this protocol.
    #[error("CAN FD frame not supported")]
    CanFd,
}

const CAN_ERR_FLAG: u32 = libc::CAN_ERR_FLAG;
const CAN_ERR_MASK: u32 = libc::CAN_ERR_MASK;

fn hex_nibble(c: u8) -> Option<u8> {
    (c as char).to_digit(16).map(|d| d as u8)
}

fn parse_timestamp(s: &str) -> Result<u64, CandumpError> {
    let inner = s
        .strip_prefix('(')
        .and_then(|s| s.strip_suffix(')'))
        .ok_or(CandumpError::Timestamp)?;
    let (sec, usec) = inner.split_once('.').ok_or(CandumpError::Timestamp)?;
    let digits = |t: &str| !t.is_empty() && t.bytes().all(|b| b.is_ascii_digit());
    if !digits(sec) || usec.len() != 6 || !digits(usec) {
        return Err(CandumpError::Timestamp);
    }
    let sec: u64 = sec.parse().map_err(|_| CandumpError::Timestamp)?;
    let usec: u64 = usec.parse().map_err(|_| CandumpError::Timestamp)?;
    sec.checked_mul(1_000_000)
        .and_then(|s| s.checked_add(usec))
        .ok_or(CandumpError::Timestamp)
}

/// Parse one frame field (`123#DEADBEEF`, `123#R`, `20000004#…`).
pub fn parse_frame(s: &str) -> Result<LogEntry, CandumpError> {
    if s.contains("##") {
        return Err(CandumpError::CanFd);
    }
    let (id_s, data_s) = s.split_once('#').ok_or(CandumpError::Format)?;
    if !id_s.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(CandumpError::Id);
    }
    let raw = u32::from_str_radix(id_s, 16).map_err(|_| CandumpError::Id)?;
    let extended = match id_s.len() {
        3 => false,
        8 => true,
        _ => return Err(CandumpError::Id),
    };
    if let Some(dlc) = data_s.strip_prefix(['R', 'r']) {
        let dlc = match dlc.as_bytes() {
            [] => 0,
            [c] => hex_nibble(*c)
                .filter(|&d| d <= 8)
                .ok_or(CandumpError::Data)?,
            _ => return Err(CandumpError::Data),
        };
        let id = if extended {
            embedded_can::ExtendedId::new(raw).map(embedded_can::Id::from)
        } else {
            u16::try_from(raw)
                .ok()
                .and_then(embedded_can::StandardId::new)
                .map(embedded_can::Id::from)
        }
        .ok_or(CandumpError::Id)?;
        return Frame::new_remote(id, usize::from(dlc))
            .map(LogEntry::Remote)
            .ok_or(CandumpError::Data);
    }
    let mut data = [0u8; 8];
    let mut n = 0;
    let mut bytes = data_s.bytes().filter(|&b| b != b'.');
    while let Some(hi) = bytes.next() {
        let lo = bytes.next().ok_or(CandumpError::Data)?;
        let (Some(hi), Some(lo)) = (hex_nibble(hi), hex_nibble(lo)) else {
            return Err(CandumpError::Data);
        };
        *data.get_mut(n).ok_or(CandumpError::Data)? = hi << 4 | lo;
        n += 1;
    }
    if extended && raw & CAN_ERR_FLAG != 0 {
        return Ok(LogEntry::Error(ErrorFrame {
            class: raw & CAN_ERR_MASK,
            data,
        }));
    }
    Frame::from_raw_id(raw, extended, &data[..n])
        .map(LogEntry::Data)
        .ok_or(CandumpError::Id)
}

/// Parse one `candump -l` line. Allocation-free; borrows the interface name.
pub fn parse_line(line: &str) -> Result<LogRecord<'_>, CandumpError> {
    let mut parts = line.split_ascii_whitespace();
    let (Some(ts), Some(iface), Some(frame)) = (parts.next(), parts.next(), parts.next()) else {
        return Err(CandumpError::Format);
    };
    // candump may append a direction or comment field (e.g. `R`/`T`); ignore it.
    Ok(LogRecord {
        timestamp_us: parse_timestamp(ts)?,
        iface,
        entry: parse_frame(frame)?,
    })
}

/// Write `frame` as a `candump -l` line (uppercase hex, like candump).
pub fn write_line(
    w: &mut impl Write,
    timestamp_us: u64,
    iface: &str,
    frame: &Frame,
) -> io::Result<()> {
    let sec = timestamp_us / 1_000_000;
    let usec = timestamp_us % 1_000_000;
    write!(w, "({sec:010}.{usec:06}) {iface} ")?;
    write_frame_field(w, frame)?;
    writeln!(w)
}

fn write_frame_field(w: &mut impl Write, frame: &Frame) -> io::Result<()> {
    if frame.is_extended() {
        write!(w, "{:08X}#", frame.raw_id())?;
    } else {
        write!(w, "{:03X}#", frame.raw_id())?;
    }
    if frame.is_remote_frame() {
        write!(w, "R")?;
        if frame.dlc() > 0 {
            write!(w, "{}", frame.dlc())?;
        }
        return Ok(());
    }
    for b in frame.data() {
        write!(w, "{b:02X}")?;
    }
    Ok(())
}

/// What [`decode_log`] saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LogSummary {
    /// Non-empty, non-comment lines.
    pub lines: u64,
    /// Lines that did not parse.
    pub parse_errors: u64,
    /// Remote frames (not part of the protocol; listed, not decoded).
    pub remote_frames: u64,
    /// Error frames.
    pub error_frames: u64,
    /// Outcome of decoding the data frames, counters supervised per stream.
    pub decode: DecodeStats,
    /// Data frames of another protocol, named by [`decode_log_with`]'s `other`.
    pub other: u64,
}

/// Decimal places that show one raw step of a signal.
fn decimals(s: &SignalSpec) -> usize {
    (-s.factor.log10()).ceil().clamp(0.0, 9.0) as usize
}

fn write_signals(w: &mut impl Write, kind: MessageKind, frame: &Frame) -> io::Result<()> {
    let word = u64::from_le_bytes(*frame.data8());
    // The E2E header is printed as `ctr=` by the caller.
    let payload = kind
        .spec()
        .signals
        .iter()
        .filter(|s| **s != CRC && **s != COUNTER);
    for s in payload {
        let raw = s.extract(word);
        if let Some(name) = s.value_name(raw) {
            write!(w, " {}={name}", s.name)?;
            continue;
        }
        let v = s.to_physical(raw);
        write!(w, " {}={v:.*}", s.name, decimals(s))?;
        if !s.unit.is_empty() {
            write!(w, " {}", s.unit)?;
        }
        if s.name == SENSOR_RLI_LN.name {
            write!(w, " (xi={:.6e})", v.exp())?;
        }
    }
    Ok(())
}

/// Names frames of another protocol on the same bus (the drive protocols:
/// `crate::drive::describe::DriveDescriber`), for [`decode_log_with`].
pub trait Describe {
    /// Writes what `frame` is (a leading space, one line's worth) and
    /// returns true, or returns false for a frame it does not know.
    fn describe(&self, frame: &Frame, w: &mut dyn Write) -> io::Result<bool>;
}

/// Knows no frames.
struct NoOther;

impl Describe for NoOther {
    fn describe(&self, _: &Frame, _: &mut dyn Write) -> io::Result<bool> {
        Ok(false)
    }
}

/// Decode a `candump -l` log: every line is echoed, followed by the message
/// name, counter and each signal with its unit (or the reason it was
/// rejected). Ends with a `# summary` line. For `proxgripctl decode`.
pub fn decode_log(
    reader: impl BufRead,
    writer: impl Write,
    cfg: &CanConfig,
) -> io::Result<LogSummary> {
    decode_log_with(reader, writer, cfg, &NoOther)
}

/// [`decode_log`], with the frames `other` knows (a drive protocol's) named
/// by it first and counted in [`LogSummary::other`].
pub fn decode_log_with(
    reader: impl BufRead,
    mut writer: impl Write,
    cfg: &CanConfig,
    other: &dyn Describe,
) -> io::Result<LogSummary> {
    let codec = Codec::from_config(cfg);
    let mut e2e = E2eMonitor::new();
    let mut sum = LogSummary::default();
    let mut bus_state = BusState::default();
    for line in reader.lines() {
        let line = line?;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        sum.lines += 1;
        write!(writer, "{line}")?;
        match parse_line(line) {
            Err(e) => {
                sum.parse_errors += 1;
                write!(writer, " # unparsed: {e}")?;
            }
            Ok(LogRecord {
                entry: LogEntry::Remote(_),
                ..
            }) => {
                sum.remote_frames += 1;
                write!(writer, " remote frame (not part of the protocol)")?;
            }
            Ok(LogRecord {
                entry: LogEntry::Error(e),
                ..
            }) => {
                sum.error_frames += 1;
                write!(writer, " error frame class={:#x}", e.class)?;
                if e.is_overflow() {
                    write!(writer, " (controller overflow)")?;
                }
                bus_state = e.next_state(bus_state);
                write!(writer, " state->{bus_state:?}")?;
            }
            Ok(LogRecord {
                entry: LogEntry::Data(frame),
                ..
            }) if other.describe(&frame, &mut writer)? => sum.other += 1,
            Ok(LogRecord {
                entry: LogEntry::Data(frame),
                ..
            }) => {
                let r = codec.decode_checked(&frame, &mut e2e);
                sum.decode.record(&r);
                match r {
                    Ok(d) => {
                        let kind = d.message.kind();
                        write!(writer, " {} ctr={}", kind.spec().name, d.counter)?;
                        if d.lost > 0 {
                            write!(writer, " LOST={}", d.lost)?;
                        }
                        write_signals(&mut writer, kind, &frame)?;
                    }
                    Err(DecodeError::UnknownId { id }) => {
                        write!(writer, " unknown ID {id:#x} (base {:#x})", cfg.base_id)?;
                    }
                    Err(e) => write!(writer, " ERROR: {e}")?,
                }
            }
        }
        writeln!(writer)?;
    }
    let d = &sum.decode;
    writeln!(
        writer,
        "# summary: {} lines, {} decoded, {} unknown ID, {} bad DLC, {} bad CRC, {} out of range, \
         {} repeated, {} counter jumps, {} lost, {} error frames, {} remote, {} unparsed, \
         {} drive-protocol frames",
        sum.lines,
        d.ok,
        d.unknown_id + d.foreign,
        d.wrong_dlc,
        d.checksum,
        d.out_of_range,
        d.repeated,
        d.counter_jump,
        d.lost,
        sum.error_frames,
        sum.remote_frames,
        sum.parse_errors,
        sum.other
    )?;
    Ok(sum)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can::codec::{Message, MotorCommand};
    use crate::can::Finger;

    #[test]
    fn parse_and_write_round_trip() {
        let lines = [
            "(1700000000.123456) vcan0 101#0011223344556677",
            "(0000000001.000001) can0 7FF#",
            "(1700000000.000000) vcan0 12345678#DEAD",
            "(1700000000.000000) vcan0 123#R",
            "(1700000000.000000) vcan0 123#R8",
        ];
        for l in lines {
            let r = parse_line(l).unwrap();
            let frame = match r.entry {
                LogEntry::Data(f) | LogEntry::Remote(f) => f,
                LogEntry::Error(_) => unreachable!(),
            };
            let mut out = Vec::new();
            write_line(&mut out, r.timestamp_us, r.iface, &frame).unwrap();
            assert_eq!(String::from_utf8(out).unwrap().trim_end(), l);
        }
        let r = parse_line("(1700000000.123456) vcan0 101#0011223344556677").unwrap();
        assert_eq!(r.timestamp_us, 1_700_000_000_123_456);
        assert_eq!(r.iface, "vcan0");
    }

    #[test]
    fn bad_lines_are_typed_errors() {
        for (l, e) in [
            ("garbage", CandumpError::Format),
            ("(17.5) vcan0 101#00", CandumpError::Timestamp),
            ("(1.000000) vcan0 10#00", CandumpError::Id),
            ("(1.000000) vcan0 800#00", CandumpError::Id),
            ("(1.000000) vcan0 101#001", CandumpError::Data),
            (
                "(1.000000) vcan0 101#00112233445566778899",
                CandumpError::Data,
            ),
            ("(1.000000) vcan0 101#R9", CandumpError::Data),
            ("(1.000000) vcan0 101##1001122", CandumpError::CanFd),
        ] {
            assert_eq!(parse_line(l), Err(e), "{l}");
        }
        let err = parse_line("(1.000000) vcan0 20000040#0000000000000000").unwrap();
        assert_eq!(err.entry, LogEntry::Error(ErrorFrame::bus_off()));
    }

    #[test]
    fn decode_log_names_signals_and_units() {
        let cfg = CanConfig::default();
        let codec = Codec::from_config(&cfg);
        let cmd = |force| {
            Message::MotorCommand(
                Finger::Left,
                MotorCommand {
                    force,
                    enable: true,
                    mode: crate::can::codec::DriveMode::Force,
                },
            )
        };
        let mut log = Vec::new();
        for (i, c) in [0u8, 1, 1, 4, 9].into_iter().enumerate() {
            let f = codec.encode(&cmd(-1.25), c).unwrap();
            write_line(
                &mut log,
                1_700_000_000_000_000 + i as u64 * 1000,
                "vcan0",
                &f,
            )
            .unwrap();
        }
        log.extend_from_slice(b"(1700000000.010000) vcan0 101#00\n");
        log.extend_from_slice(b"(1700000000.010000) vcan0 20000040#0000000000000000\n");
        log.extend_from_slice(b"not a line\n");
        let mut out = Vec::new();
        let sum = decode_log(&log[..], &mut out, &cfg).unwrap();
        let text = String::from_utf8(out).unwrap();
        assert!(
            text.contains("MotorCommand1 ctr=0 Enable=1 Mode=Force ForceSetpoint=-1.250 N"),
            "{text}"
        );
        assert!(text.contains("counter 1 repeated"), "{text}");
        assert!(text.contains("ctr=4 LOST=2"), "{text}");
        assert!(text.contains("counter 9, expected 5"), "{text}");
        assert!(text.contains("DLC 1, expected 4"), "{text}");
        assert!(text.contains("state->BusOff"), "{text}");
        assert!(text.contains("# unparsed"), "{text}");
        assert_eq!(
            (
                sum.lines,
                sum.decode.ok,
                sum.decode.repeated,
                sum.decode.wrong_dlc
            ),
            (8, 3, 1, 1)
        );
        // 2 lost in the accepted gap 1→4, 4 in the jump 4→9.
        assert_eq!((sum.decode.counter_jump, sum.decode.lost), (1, 6));
        assert_eq!((sum.error_frames, sum.parse_errors), (1, 1));
    }
}
