//! `docs/can/mit.dbc` against the MIT codec: every signal's position, length,
//! byte order and scaling equals `proxgrip::drive::mit`'s layout table, and
//! frames the codec encodes decode by the DBC's rule to the same values.

use can_dbc::{ByteOrder, MessageId, ValueType, DBC};
use proptest::prelude::*;
use proxgrip::drive::mit::{
    command_signals, reply_signals, MitCodec, MitCommand, MitRanges, MitReply, MitSignal,
};

fn dbc() -> DBC {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/docs/can/mit.dbc");
    let text = std::fs::read_to_string(path).expect("read DBC");
    DBC::try_from(text.as_str()).unwrap_or_else(|e| panic!("DBC does not parse: {e:?}"))
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * a.abs().max(b.abs()).max(1.0)
}

fn check(dbc: &DBC, id: u16, ours: &[MitSignal]) {
    let mid = MessageId::Standard(id);
    let msg = dbc
        .messages()
        .iter()
        .find(|m| *m.message_id() == mid)
        .unwrap_or_else(|| panic!("ID {id} not in the DBC"));
    assert_eq!(*msg.message_size(), 8);
    assert_eq!(
        msg.signals().len(),
        ours.len(),
        "{} signals",
        msg.message_name()
    );
    for s in ours {
        let d = dbc
            .signal_by_name(mid, s.name)
            .unwrap_or_else(|| panic!("{}: not in the DBC", s.name));
        assert_eq!(d.start_bit, u64::from(s.msb), "{} start", s.name);
        assert_eq!(d.signal_size, u64::from(s.len), "{} len", s.name);
        assert_eq!(*d.byte_order(), ByteOrder::BigEndian, "{} order", s.name);
        assert_eq!(*d.value_type(), ValueType::Unsigned, "{} sign", s.name);
        let factor = (s.max - s.min) / f64::from((1u32 << s.len) - 1);
        assert!(
            close(d.factor, factor),
            "{} factor {} vs {factor}",
            s.name,
            d.factor
        );
        assert!(close(d.offset, s.min), "{} offset", s.name);
        assert!(
            close(d.min, s.min) && close(d.max, s.max),
            "{} range",
            s.name
        );
        assert_eq!(d.unit(), s.unit, "{} unit", s.name);
    }
}

#[test]
fn dbc_matches_the_codec_layout() {
    let dbc = dbc();
    let r = MitRanges::AK80_9;
    check(&dbc, 1, &command_signals(&r));
    check(&dbc, 2, &command_signals(&r));
    check(&dbc, 0, &reply_signals(&r));
    assert_eq!(dbc.messages().len(), 3);
}

fn phys(s: &MitSignal, raw: u32) -> f64 {
    s.min + f64::from(raw) * (s.max - s.min) / f64::from((1u32 << s.len) - 1)
}

proptest! {
    #[test]
    fn encoded_commands_read_back_by_the_dbc_rule(
        p in -12.5f64..=12.5, v in -50.0f64..=50.0, kp in 0.0f64..=500.0,
        kd in 0.0f64..=5.0, t in -18.0f64..=18.0,
    ) {
        let r = MitRanges::AK80_9;
        let c = MitCodec::new(1, 0, r);
        let cmd = MitCommand { p_des: p, v_des: v, kp, kd, t_ff: t };
        if let Ok(f) = c.encode_command(&cmd) {
            let sig = command_signals(&r);
            let vals: Vec<f64> = sig.iter().map(|s| phys(s, s.extract(f.data8()))).collect();
            for (got, want, s) in [(vals[0], p, &sig[0]), (vals[1], v, &sig[1]), (vals[2], kp, &sig[2]),
                                   (vals[3], kd, &sig[3]), (vals[4], t, &sig[4])] {
                let lsb = (s.max - s.min) / f64::from((1u32 << s.len) - 1);
                prop_assert!((got - want).abs() <= lsb / 2.0 + 1e-9, "{}: {} vs {}", s.name, got, want);
            }
        }
    }

    #[test]
    fn encoded_replies_read_back_by_the_dbc_rule(
        p in -12.5f64..=12.5, v in -50.0f64..=50.0, t in -18.0f64..=18.0, temp in any::<u8>(), err in any::<u8>(),
    ) {
        let r = MitRanges::AK80_9;
        let c = MitCodec::new(1, 0, r);
        let f = c.encode_reply(&MitReply { id: 1, position: p, velocity: v, torque: t,
            temperature_c: Some(temp), error: Some(err) }).unwrap();
        let sig = reply_signals(&r);
        let d = f.data8();
        prop_assert_eq!(sig[0].extract(d), 1);
        prop_assert!((phys(&sig[1], sig[1].extract(d)) - p).abs() <= 25.0 / 65535.0);
        prop_assert!((phys(&sig[2], sig[2].extract(d)) - v).abs() <= 100.0 / 4095.0);
        prop_assert!((phys(&sig[3], sig[3].extract(d)) - t).abs() <= 36.0 / 4095.0);
        prop_assert_eq!(sig[4].extract(d), u32::from(temp));
        prop_assert_eq!(sig[5].extract(d), u32::from(err));
    }
}
