//! libFuzzer target: arbitrary text through the candump line parser and the
//! log decoder. Invariant: no panic; a parsed data line writes back and
//! re-parses to the same frame.
#![no_main]

use libfuzzer_sys::fuzz_target;
use proxgrip::can::candump::{decode_log, parse_line, write_line, LogEntry};
use proxgrip::can::CanConfig;

fuzz_target!(|input: &[u8]| {
    let Ok(text) = std::str::from_utf8(input) else {
        return;
    };
    if let Ok(rec) = parse_line(text) {
        if let LogEntry::Data(f) = rec.entry {
            let mut out = Vec::new();
            write_line(&mut out, rec.timestamp_us, rec.iface, &f).unwrap();
            let again = parse_line(std::str::from_utf8(&out).unwrap()).unwrap();
            assert_eq!(again.entry, LogEntry::Data(f));
        }
    }
    let _ = decode_log(text.as_bytes(), std::io::sink(), &CanConfig::default());
});
