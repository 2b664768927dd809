//! `docs/canopen/proxgrip-sim-402.eds` is generated from the simulated
//! drive's object dictionary: the shipped file must equal the generator's
//! output, and must describe every object the master configures.

use proxgrip::drive::cia402::sim::{eds, OD};

const PATH: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/docs/canopen/proxgrip-sim-402.eds"
);

#[test]
fn shipped_eds_is_the_generated_one() {
    let text = eds();
    if std::env::var_os("PROXGRIP_WRITE_EDS").is_some() {
        std::fs::write(PATH, &text).unwrap();
    }
    let shipped = std::fs::read_to_string(PATH).expect("read EDS");
    assert!(
        shipped == text,
        "docs/canopen/proxgrip-sim-402.eds differs from sim::eds(); regenerate with PROXGRIP_WRITE_EDS=1 cargo test --test drive drive_eds"
    );
}

#[test]
fn eds_lists_every_object_the_master_uses() {
    let text = eds();
    for idx in [
        0x1000u16, 0x1006, 0x1016, 0x1017, 0x1400, 0x1600, 0x1800, 0x1801, 0x1A00, 0x1A01, 0x6007,
        0x603F, 0x6040, 0x6041, 0x6060, 0x6061, 0x6064, 0x606C, 0x6071, 0x6072, 0x6076, 0x6077,
    ] {
        assert!(text.contains(&format!("[{idx:04X}]")), "{idx:04X} missing");
        assert!(OD.iter().any(|e| e.index == idx));
    }
    // Sub-objects of records have their own sections; counts match the OD.
    let subs_1400 = OD.iter().filter(|e| e.index == 0x1400).count();
    assert!(text.contains(&format!("[1400]\nParameterName=RPDO1 communication parameter\nObjectType=0x9\nSubNumber={subs_1400}")));
    assert!(text.contains("[1400sub1]\nParameterName=COB-ID used by RPDO\nObjectType=0x7\nDataType=0x0007\nAccessType=rw\nDefaultValue=$NODEID+0x200"));
}
