//! libFuzzer target: arbitrary frames through the strict decoder.
//!
//! Input layout: byte 0 = flags (bit 0 extended, bit 1 remote, bit 2 seal the
//! payload with a valid CRC so the fuzzer gets past it, bits 4..7 DLC clamped to 8), bytes 1..5 = little-endian ID, rest = payload. Invariants:
//! no panic; whatever decodes re-encodes to the identical frame.
#![no_main]

use libfuzzer_sys::fuzz_target;
use proxgrip::can::{Codec, DecodeStats, E2eMonitor, Frame};

fuzz_target!(|input: &[u8]| {
    let Some((&flags, rest)) = input.split_first() else {
        return;
    };
    let Some((id, payload)) = rest.split_first_chunk::<4>() else {
        return;
    };
    let extended = flags & 1 != 0;
    let remote = flags & 2 != 0;
    let dlc = usize::from(flags >> 4).min(8);
    let raw = u32::from_le_bytes(*id) & if extended { 0x1FFF_FFFF } else { 0x7FF };
    let mut data = [0u8; 8];
    let n = payload.len().min(dlc);
    data[..n].copy_from_slice(&payload[..n]);
    if flags & 4 != 0 && !extended && dlc > 0 {
        data[0] = proxgrip::can::e2e::checksum(raw as u16, &data[..dlc]);
    }
    let frame = if remote {
        let id = if extended {
            embedded_can::Id::Extended(embedded_can::ExtendedId::new(raw).unwrap())
        } else {
            embedded_can::Id::Standard(embedded_can::StandardId::new(raw as u16).unwrap())
        };
        <Frame as embedded_can::Frame>::new_remote(id, dlc).unwrap()
    } else {
        Frame::from_raw_id(raw, extended, &data[..dlc]).unwrap()
    };
    let codec = Codec::new(0x100, 2);
    let mut e2e = E2eMonitor::new();
    let mut stats = DecodeStats::default();
    stats.record(&codec.decode_checked(&frame, &mut e2e));
    stats.record(&codec.decode_checked(&frame, &mut e2e));
    if let Ok(d) = codec.decode(&frame) {
        assert_eq!(codec.encode(&d.message, d.counter).unwrap(), frame);
    }
});
