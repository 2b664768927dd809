//! The DBC is the single source of truth: parse it and check that the codec's
//! tables (`proxgrip::can::spec`) match it message by message, signal by signal.

use can_dbc::{
    AttributeValue, AttributeValuedForObjectType, ByteOrder, MessageId, Transmitter, ValueType, DBC,
};
use proxgrip::can::spec::{self, MessageSpec, SignalSpec};
use proxgrip::can::MessageKind;

/// IDs in the DBC are written for the default base.
const DBC_BASE: u32 = 0x100;

fn dbc() -> DBC {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/docs/can/proxgrip.dbc");
    let text = std::fs::read_to_string(path).expect("read DBC");
    DBC::try_from(text.as_str()).unwrap_or_else(|e| panic!("DBC does not parse: {e:?}"))
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * a.abs().max(b.abs()).max(1.0)
}

fn cycle_time(dbc: &DBC, id: MessageId) -> Option<u64> {
    dbc.attribute_values().iter().find_map(|a| {
        match (a.attribute_name().as_str(), a.attribute_value()) {
            (
                "GenMsgCycleTime",
                AttributeValuedForObjectType::MessageDefinitionAttributeValue(mid, Some(v)),
            ) if *mid == id => match v {
                AttributeValue::AttributeValueU64(n) => Some(*n),
                AttributeValue::AttributeValueI64(n) => Some(*n as u64),
                AttributeValue::AttributeValueF64(x) => Some(*x as u64),
                AttributeValue::AttributeValueCharString(_) => None,
            },
            _ => None,
        }
    })
}

#[test]
fn dbc_matches_codec_tables() {
    let dbc = dbc();
    assert_eq!(
        dbc.messages().len(),
        MessageKind::ALL.len() + 1,
        "DBC has messages the codec lacks (or vice versa): the base_id streams and the SYNC"
    );
    for kind in MessageKind::ALL {
        let spec = kind.spec();
        check_message(&dbc, (DBC_BASE + u32::from(spec.id_offset)) as u16, spec);
    }
}

#[test]
fn dbc_sync_is_the_cia301_sync_at_its_default_cob_id() {
    let dbc = dbc();
    check_message(&dbc, spec::SYNC_COB_ID_DEFAULT, &spec::SYNC_SPEC);
    assert_eq!(spec::SYNC_COB_ID_DEFAULT, 0x080);
    assert_eq!(
        spec::SYNC_COUNTER.raw_max,
        i64::from(spec::SYNC_COUNTER_OVERFLOW_MAX)
    );
}

fn check_message(dbc: &DBC, raw_id: u16, spec: &MessageSpec) {
    let id = MessageId::Standard(raw_id);
    let msg = dbc
        .messages()
        .iter()
        .find(|m| *m.message_id() == id)
        .unwrap_or_else(|| panic!("{}: ID {id:?} not in the DBC", spec.name));
    assert_eq!(msg.message_name(), spec.name);
    assert_eq!(
        *msg.message_size(),
        u64::from(spec.dlc),
        "{} DLC",
        spec.name
    );
    assert_eq!(
        *msg.transmitter(),
        Transmitter::NodeName(spec.transmitter.into()),
        "{} transmitter",
        spec.name
    );
    assert_eq!(
        cycle_time(dbc, id),
        Some(u64::from(spec.cycle_ms)),
        "{} cycle",
        spec.name
    );
    assert_eq!(
        msg.signals().len(),
        spec.signals.len(),
        "{} signals",
        spec.name
    );
    for s in spec.signals {
        check_signal(dbc, id, spec.name, s);
    }
}

fn check_signal(dbc: &DBC, id: MessageId, msg: &str, s: &SignalSpec) {
    let d = dbc
        .signal_by_name(id, s.name)
        .unwrap_or_else(|| panic!("{msg}.{}: not in the DBC", s.name));
    let what = format!("{msg}.{}", s.name);
    assert_eq!(d.start_bit, u64::from(s.start), "{what} start bit");
    assert_eq!(d.signal_size, u64::from(s.len), "{what} length");
    assert_eq!(
        *d.byte_order(),
        ByteOrder::LittleEndian,
        "{what} byte order"
    );
    let vt = if s.signed {
        ValueType::Signed
    } else {
        ValueType::Unsigned
    };
    assert_eq!(*d.value_type(), vt, "{what} signedness");
    assert!(
        close(d.factor, s.factor),
        "{what} factor {} vs {}",
        d.factor,
        s.factor
    );
    assert!(
        close(d.offset, s.offset),
        "{what} offset {} vs {}",
        d.offset,
        s.offset
    );
    assert!(close(d.min, s.min()), "{what} min {} vs {}", d.min, s.min());
    assert!(close(d.max, s.max()), "{what} max {} vs {}", d.max, s.max());
    assert_eq!(d.unit(), s.unit, "{what} unit");
    let vals: Vec<(i64, String)> = dbc
        .value_descriptions_for_signal(id, s.name)
        .unwrap_or(&[])
        .iter()
        .map(|v| (*v.a() as i64, v.b().clone()))
        .collect();
    let ours: Vec<(i64, String)> = s.values.iter().map(|(v, n)| (*v, n.to_string())).collect();
    assert_eq!(vals, ours, "{what} VAL_ table");
}
