//! `docs/canopen/proxgrip-sim-402.eds` is generated from the simulated
//! drive's object dictionary: the shipped file must equal the generator's
//! output, and must describe every object the CiA 402 master's start-up
//! reads or writes, as the master accesses it.

use std::collections::HashMap;

use proxgrip::drive::cia402::sim::{eds, FixedMapping, SimPitfalls};
use proxgrip::drive::{DriveRequest, TxFrames};

use crate::drive_cia402::{Rig, NODE};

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

/// One SDO access of the master: object, direction, and the bytes on the wire
/// (the download's or the upload response's expedited size).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct Access {
    index: u16,
    sub: u8,
    write: bool,
    size: Option<usize>,
}

/// The expedited size of an initiate frame (`e` and `s` set), if it has one.
fn expedited_size(cmd: u8) -> Option<usize> {
    (cmd & 0b11 == 0b11).then(|| 4 - usize::from((cmd >> 2) & 0b11))
}

/// A bring-up to Operation Enabled (then, with `fault`, a drive fault whose
/// EMCY is lost, which the master answers by reading the error code), and every SDO initiate the
/// master sent to node [`NODE`] in it (for uploads with the size the drive
/// answered).
fn startup(p: SimPitfalls, fault: bool) -> (Rig, Vec<Access>) {
    let mut rig = Rig::enabled(p);
    if fault {
        // Its EMCY lost on the bus: the master learns of the fault from the
        // statusword and reads the error code.
        let mut lost_emcy = TxFrames::new();
        rig.sim.inject_fault(0x2310, &mut lost_emcy);
        rig.run(20, DriveRequest::force(1.0));
    }
    let node = u32::from(NODE);
    let mut upload_sizes = HashMap::new();
    for f in &rig.received {
        let d = f.data8();
        // Initiate upload response (scs = 2): index, sub and the size.
        if f.raw_id() == 0x580 + node && d[0] >> 5 == 2 {
            let key = (u16::from_le_bytes([d[1], d[2]]), d[3]);
            upload_sizes.insert(key, expedited_size(d[0]));
        }
    }
    let mut out = Vec::new();
    for (_, f) in &rig.sent {
        let d = f.data8();
        if f.raw_id() != 0x600 + node {
            continue;
        }
        let (index, sub) = (u16::from_le_bytes([d[1], d[2]]), d[3]);
        let a = match d[0] >> 5 {
            // Initiate download (ccs = 1).
            1 => Access {
                index,
                sub,
                write: true,
                size: expedited_size(d[0]),
            },
            // Initiate upload (ccs = 2).
            2 => Access {
                index,
                sub,
                write: false,
                size: upload_sizes.get(&(index, sub)).copied().flatten(),
            },
            _ => continue,
        };
        if !out.contains(&a) {
            out.push(a);
        }
    }
    (rig, out)
}

/// The EDS's sections by name (`1600`, `1600sub1`), each its `key=value`s.
fn sections(text: &str) -> HashMap<String, HashMap<String, String>> {
    let mut out: HashMap<String, HashMap<String, String>> = HashMap::new();
    let mut cur = String::new();
    for line in text.lines() {
        if let Some(name) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
            cur = name.to_ascii_uppercase().replace("SUB", "sub");
            out.entry(cur.clone()).or_default();
        } else if let Some((k, v)) = line.split_once('=') {
            out.entry(cur.clone())
                .or_default()
                .insert(k.to_string(), v.to_string());
        }
    }
    out
}

/// The description of `index`/`sub`: its own sub-section, or the VAR
/// section for sub-index 0 of a plain variable.
fn describe(
    eds: &HashMap<String, HashMap<String, String>>,
    index: u16,
    sub: u8,
) -> Option<&HashMap<String, String>> {
    eds.get(&format!("{index:04X}sub{sub:X}")).or_else(|| {
        let var = eds.get(&format!("{index:04X}"))?;
        (sub == 0 && var.get("ObjectType").map(String::as_str) == Some("0x7")).then_some(var)
    })
}

/// The size in bytes of a CiA 301 basic data type.
fn type_size(data_type: &str) -> Option<usize> {
    match data_type {
        "0x0001" | "0x0002" | "0x0005" => Some(1),
        "0x0003" | "0x0006" => Some(2),
        "0x0004" | "0x0007" => Some(4),
        _ => None,
    }
}

/// A PDO mapping parameter entry (RPDO 0x1600.., TPDO 0x1A00.., sub ≥ 1).
fn is_mapping_entry(index: u16, sub: u8) -> bool {
    matches!(index, 0x1600..=0x17FF | 0x1A00..=0x1BFF) && sub > 0
}

/// The objects the CiA 402 master's start-up reads and writes by SDO, taken
/// from the frames it sends (in the default bring-up and in those variants
/// that take other steps): each is described in the shipped EDS, with an
/// access type that allows what the master does and a data type of the size
/// on the wire; every object a PDO mapping names is mappable with the
/// mapped length.
#[test]
fn shipped_eds_describes_every_object_the_startup_accesses() {
    let shipped = std::fs::read_to_string(PATH).expect("read EDS");
    let eds = sections(&shipped);
    let variants = [
        (SimPitfalls::default(), false),
        // Fixed mappings: the master reads them back instead of writing.
        (
            SimPitfalls {
                fixed_mapping: Some(FixedMapping::Usable),
                ..SimPitfalls::default()
            },
            false,
        ),
        // A drive fault: the master reads the error code (0x603F).
        (SimPitfalls::default(), true),
    ];
    let mut seen = Vec::new();
    for (p, fault) in variants {
        let (rig, accesses) = startup(p, fault);
        for a in accesses {
            let what = format!(
                "{:04X}sub{} ({})",
                a.index,
                a.sub,
                if a.write { "written" } else { "read" }
            );
            let d =
                describe(&eds, a.index, a.sub).unwrap_or_else(|| panic!("{what}: not in the EDS"));
            let access = d.get("AccessType").map(String::as_str).unwrap_or("");
            let allowed: &[&str] = if a.write {
                &["rw", "wo", "rww", "rwr"]
            } else {
                &["ro", "rw", "const", "rww", "rwr"]
            };
            assert!(allowed.contains(&access), "{what}: AccessType={access}");
            if let Some(size) = a.size {
                let ty = d.get("DataType").map(String::as_str).unwrap_or("");
                assert_eq!(
                    type_size(ty),
                    Some(size),
                    "{what}: DataType={ty}, {size} bytes on the wire"
                );
            }
            // Mapping entries: the object they name is mappable, with that length.
            if is_mapping_entry(a.index, a.sub) {
                let v = rig.sim.get(a.index, a.sub);
                let (obj, obj_sub, bits) = ((v >> 16) as u16, (v >> 8) as u8, v as u8);
                let m = describe(&eds, obj, obj_sub)
                    .unwrap_or_else(|| panic!("{what} maps {obj:04X}sub{obj_sub}: not in the EDS"));
                assert_eq!(
                    m.get("PDOMapping").map(String::as_str),
                    Some("1"),
                    "{obj:04X} mappable"
                );
                let ty = m.get("DataType").map(String::as_str).unwrap_or("");
                assert_eq!(
                    type_size(ty).map(|s| s * 8),
                    Some(usize::from(bits)),
                    "{obj:04X}: DataType={ty}, mapped {bits} bits"
                );
            }
            seen.push(a);
        }
    }
    // Not vacuous: the start-up really configured the drive by SDO.
    let writes = seen.iter().filter(|a| a.write).count();
    let reads = seen.len() - writes;
    assert!(
        writes >= 10 && reads >= 3,
        "{writes} writes, {reads} reads: {seen:?}"
    );
    for idx in [0x6060u16, 0x1600, 0x1A00, 0x1400, 0x1017, 0x6072, 0x603F] {
        assert!(
            seen.iter().any(|a| a.index == idx),
            "{idx:04X} never accessed: {seen:?}"
        );
    }
}
