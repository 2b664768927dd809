//! The simulated drive's object dictionary: the objects the master uses
//! with their types, access and defaults, and the EDS (CiA 306) generated
//! from the same table.

/// CiA 301 data types used here (CiA 306 codes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DataType {
    /// INTEGER8.
    I8 = 0x0002,
    /// INTEGER16.
    I16 = 0x0003,
    /// INTEGER32.
    I32 = 0x0004,
    /// UNSIGNED8.
    U8 = 0x0005,
    /// UNSIGNED16.
    U16 = 0x0006,
    /// UNSIGNED32.
    U32 = 0x0007,
    /// VISIBLE_STRING.
    Str = 0x0009,
}

impl DataType {
    /// Size [byte] (strings: 0, variable).
    pub fn size(self) -> usize {
        match self {
            DataType::I8 | DataType::U8 => 1,
            DataType::I16 | DataType::U16 => 2,
            DataType::I32 | DataType::U32 => 4,
            DataType::Str => 0,
        }
    }
}

/// Access type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Read only.
    Ro,
    /// Read/write.
    Rw,
    /// Constant.
    Const,
}

/// One object dictionary entry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdEntry {
    /// Index.
    pub index: u16,
    /// Sub-index.
    pub sub: u8,
    /// Parameter name (for the EDS).
    pub name: &'static str,
    /// Data type.
    pub ty: DataType,
    /// Access.
    pub access: Access,
    /// Default value; `node_relative` adds the node ID (`$NODEID+` in the EDS).
    pub default: u32,
    /// The default is `$NODEID + default`.
    pub node_relative: bool,
    /// PDO-mappable.
    pub mappable: bool,
}

const fn e(
    index: u16,
    sub: u8,
    name: &'static str,
    ty: DataType,
    access: Access,
    default: u32,
    mappable: bool,
) -> OdEntry {
    OdEntry {
        index,
        sub,
        name,
        ty,
        access,
        default,
        node_relative: false,
        mappable,
    }
}

const fn nr(index: u16, sub: u8, name: &'static str, default: u32) -> OdEntry {
    OdEntry {
        index,
        sub,
        name,
        ty: DataType::U32,
        access: Access::Rw,
        default,
        node_relative: true,
        mappable: false,
    }
}

use Access::{Const, Ro, Rw};
use DataType::{Str, I16, I32, I8, U16, U32, U8};

/// The device name (0x1008), uploaded segmented.
pub const DEVICE_NAME: &str = "proxgrip-sim-402";

/// The object dictionary (defaults). Object names follow CiA 301/402.
pub const OD: &[OdEntry] = &[
    e(0x1000, 0, "Device type", U32, Ro, 0x0002_0192, false),
    e(0x1001, 0, "Error register", U8, Ro, 0, false),
    e(0x1006, 0, "Communication cycle period", U32, Rw, 0, false),
    e(0x1008, 0, "Manufacturer device name", Str, Const, 0, false),
    e(0x1016, 0, "Highest sub-index supported", U8, Ro, 1, false),
    e(0x1016, 1, "Consumer heartbeat time 1", U32, Rw, 0, false),
    e(0x1017, 0, "Producer heartbeat time", U16, Rw, 0, false),
    e(0x1018, 0, "Highest sub-index supported", U8, Ro, 1, false),
    e(0x1018, 1, "Vendor-ID", U32, Ro, 0, false),
    e(0x1400, 0, "Highest sub-index supported", U8, Ro, 5, false),
    nr(0x1400, 1, "COB-ID used by RPDO", 0x200),
    e(0x1400, 2, "Transmission type", U8, Rw, 255, false),
    e(0x1400, 5, "Event timer", U16, Rw, 0, false),
    e(0x1600, 0, "Number of mapped objects", U8, Rw, 2, false),
    e(0x1600, 1, "Mapping entry 1", U32, Rw, 0x6040_0010, false),
    e(0x1600, 2, "Mapping entry 2", U32, Rw, 0x6071_0010, false),
    e(0x1600, 3, "Mapping entry 3", U32, Rw, 0, false),
    e(0x1600, 4, "Mapping entry 4", U32, Rw, 0, false),
    e(0x1800, 0, "Highest sub-index supported", U8, Ro, 5, false),
    nr(0x1800, 1, "COB-ID used by TPDO", 0x180),
    e(0x1800, 2, "Transmission type", U8, Rw, 255, false),
    e(0x1800, 3, "Inhibit time", U16, Rw, 0, false),
    e(0x1800, 5, "Event timer", U16, Rw, 0, false),
    e(0x1801, 0, "Highest sub-index supported", U8, Ro, 5, false),
    nr(0x1801, 1, "COB-ID used by TPDO", 0x8000_0280),
    e(0x1801, 2, "Transmission type", U8, Rw, 255, false),
    e(0x1801, 3, "Inhibit time", U16, Rw, 0, false),
    e(0x1801, 5, "Event timer", U16, Rw, 0, false),
    e(0x1A00, 0, "Number of mapped objects", U8, Rw, 2, false),
    e(0x1A00, 1, "Mapping entry 1", U32, Rw, 0x6041_0010, false),
    e(0x1A00, 2, "Mapping entry 2", U32, Rw, 0x6064_0020, false),
    e(0x1A00, 3, "Mapping entry 3", U32, Rw, 0, false),
    e(0x1A00, 4, "Mapping entry 4", U32, Rw, 0, false),
    e(0x1A01, 0, "Number of mapped objects", U8, Rw, 0, false),
    e(0x1A01, 1, "Mapping entry 1", U32, Rw, 0, false),
    e(0x1A01, 2, "Mapping entry 2", U32, Rw, 0, false),
    e(0x1A01, 3, "Mapping entry 3", U32, Rw, 0, false),
    e(0x1A01, 4, "Mapping entry 4", U32, Rw, 0, false),
    e(0x603F, 0, "Error code", U16, Ro, 0, true),
    e(0x6007, 0, "Abort connection option code", I16, Rw, 1, false),
    e(0x605A, 0, "Quick stop option code", I16, Rw, 2, false),
    e(0x6040, 0, "Controlword", U16, Rw, 0, true),
    e(0x6041, 0, "Statusword", U16, Ro, 0, true),
    e(0x6060, 0, "Modes of operation", I8, Rw, 0, true),
    e(0x6061, 0, "Modes of operation display", I8, Ro, 0, true),
    e(0x6064, 0, "Position actual value", I32, Ro, 0, true),
    e(0x606C, 0, "Velocity actual value", I32, Ro, 0, true),
    e(0x6071, 0, "Target torque", I16, Rw, 0, true),
    e(0x6072, 0, "Max torque", U16, Rw, 1000, false),
    e(0x6076, 0, "Motor rated torque", U32, Ro, 0, false),
    e(0x6077, 0, "Torque actual value", I16, Ro, 0, true),
    e(0x6502, 0, "Supported drive modes", U32, Ro, 1 << 9, false),
];

pub(super) fn find(index: u16, sub: u8) -> Option<usize> {
    OD.iter().position(|e| e.index == index && e.sub == sub)
}

/// The EDS (CiA 306) of the simulated drive, generated from [`OD`].
pub fn eds() -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = write!(
        s,
        "[FileInfo]\nFileName=proxgrip-sim-402.eds\nFileVersion=1\nFileRevision=0\n\
         EDSVersion=4.0\nDescription=Simulated CiA 402 drive of proxgrip (src/drive/cia402/sim.rs); generated, do not edit\n\
         CreatedBy=proxgrip\n\n\
         [DeviceInfo]\nVendorName=proxgrip\nVendorNumber=0\nProductName={DEVICE_NAME}\nProductNumber=0\n\
         RevisionNumber=0\nOrderCode=\nBaudRate_10=0\nBaudRate_20=0\nBaudRate_50=0\nBaudRate_125=1\n\
         BaudRate_250=1\nBaudRate_500=1\nBaudRate_800=0\nBaudRate_1000=1\nSimpleBootUpMaster=0\n\
         SimpleBootUpSlave=1\nGranularity=8\nDynamicChannelsSupported=0\nGroupMessaging=0\n\
         NrOfRXPDO=1\nNrOfTXPDO=2\nLSS_Supported=0\n\n\
         [DummyUsage]\nDummy0001=0\nDummy0002=0\nDummy0003=0\nDummy0004=0\nDummy0005=0\nDummy0006=0\nDummy0007=0\n\n"
    );
    let mut indices: Vec<u16> = OD.iter().map(|e| e.index).collect();
    indices.dedup();
    let (mandatory, rest): (Vec<u16>, Vec<u16>) = indices
        .iter()
        .partition(|i| matches!(**i, 0x1000 | 0x1001 | 0x1018));
    let (optional, manufacturer): (Vec<u16>, Vec<u16>) =
        rest.iter().partition(|i| **i < 0x2000 || **i >= 0x6000);
    for (name, list) in [
        ("MandatoryObjects", &mandatory),
        ("OptionalObjects", &optional),
        ("ManufacturerObjects", &manufacturer),
    ] {
        let _ = writeln!(s, "[{name}]\nSupportedObjects={}", list.len());
        for (k, i) in list.iter().enumerate() {
            let _ = writeln!(s, "{}=0x{i:04X}", k + 1);
        }
        s.push('\n');
    }
    for idx in &indices {
        let subs: Vec<&OdEntry> = OD.iter().filter(|e| e.index == *idx).collect();
        let is_var = subs.len() == 1 && subs[0].sub == 0;
        let name = object_title(*idx, subs[0].name);
        if is_var {
            let _ = writeln!(s, "[{idx:04X}]\nParameterName={name}\nObjectType=0x7");
            var_body(&mut s, subs[0]);
            s.push('\n');
        } else {
            let ot = if matches!(*idx, 0x1016) { 0x8 } else { 0x9 };
            let _ = writeln!(
                s,
                "[{idx:04X}]\nParameterName={name}\nObjectType=0x{ot:X}\nSubNumber={}\n",
                subs.len()
            );
            for e in subs {
                let _ = writeln!(
                    s,
                    "[{idx:04X}sub{:X}]\nParameterName={}\nObjectType=0x7",
                    e.sub, e.name
                );
                var_body(&mut s, e);
                s.push('\n');
            }
        }
    }
    s
}

fn object_title(idx: u16, first: &'static str) -> &'static str {
    match idx {
        0x1016 => "Consumer heartbeat time",
        0x1018 => "Identity object",
        0x1400 => "RPDO1 communication parameter",
        0x1600 => "RPDO1 mapping parameter",
        0x1800 => "TPDO1 communication parameter",
        0x1801 => "TPDO2 communication parameter",
        0x1A00 => "TPDO1 mapping parameter",
        0x1A01 => "TPDO2 mapping parameter",
        _ => first,
    }
}

fn var_body(s: &mut String, e: &OdEntry) {
    use std::fmt::Write as _;
    let access = match e.access {
        Access::Ro => "ro",
        Access::Rw => "rw",
        Access::Const => "const",
    };
    let default = if e.ty == DataType::Str {
        DEVICE_NAME.to_string()
    } else if e.node_relative {
        format!("$NODEID+0x{:X}", e.default)
    } else {
        format!("0x{:X}", e.default)
    };
    let _ = writeln!(
        s,
        "DataType=0x{:04X}\nAccessType={access}\nDefaultValue={default}\nPDOMapping={}",
        e.ty as u16,
        u8::from(e.mappable)
    );
}
