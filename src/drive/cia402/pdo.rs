//! PDO mappings (CiA 301 §7.4.2): the objects a PDO carries, in order, and
//! packing/unpacking of their values. The master works with whatever
//! mapping is in effect on the drive (configured or fixed), so nothing here
//! is hard-wired to one layout.

/// Most entries in one mapping.
pub const MAX_ENTRIES: usize = 8;

/// One mapped object: index, sub-index and length [bit] (a multiple of 8 here).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct MapEntry {
    /// Index.
    pub index: u16,
    /// Sub-index.
    pub sub: u8,
    /// Length [bit].
    pub bits: u8,
}

impl MapEntry {
    /// An entry.
    pub const fn new(index: u16, sub: u8, bits: u8) -> Self {
        Self { index, sub, bits }
    }

    /// The mapping-object value `(index << 16) | (sub << 8) | bits`.
    pub const fn raw(self) -> u32 {
        (self.index as u32) << 16 | (self.sub as u32) << 8 | self.bits as u32
    }

    /// From a mapping-object value.
    pub const fn from_raw(v: u32) -> Self {
        Self {
            index: (v >> 16) as u16,
            sub: (v >> 8) as u8,
            bits: v as u8,
        }
    }
}

/// Why a mapping cannot be used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum MappingError {
    /// More than 8 entries.
    #[error("more than {MAX_ENTRIES} mapped objects")]
    TooManyEntries,
    /// Longer than 64 bits.
    #[error("mapping of {0} bits exceeds 8 bytes")]
    TooLong(u32),
    /// An entry not byte-aligned (bit-mapped objects are not supported).
    #[error("object {0:#06x} mapped with {1} bits (only whole bytes are supported)")]
    NotBytes(u16, u8),
}

/// A PDO mapping.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Mapping {
    entries: [Option<MapEntry>; MAX_ENTRIES],
    len: usize,
}

impl Mapping {
    /// From entries, checked.
    pub fn new(entries: &[MapEntry]) -> Result<Self, MappingError> {
        let mut m = Self::default();
        for e in entries {
            m.push(*e)?;
        }
        Ok(m)
    }

    /// Append an entry, checked.
    pub fn push(&mut self, e: MapEntry) -> Result<(), MappingError> {
        if self.len == MAX_ENTRIES {
            return Err(MappingError::TooManyEntries);
        }
        if e.bits == 0 || !e.bits.is_multiple_of(8) || e.bits > 32 {
            return Err(MappingError::NotBytes(e.index, e.bits));
        }
        let total = self.bits() + u32::from(e.bits);
        if total > 64 {
            return Err(MappingError::TooLong(total));
        }
        self.entries[self.len] = Some(e);
        self.len += 1;
        Ok(())
    }

    /// The entries in order.
    pub fn entries(&self) -> impl Iterator<Item = MapEntry> + '_ {
        self.entries[..self.len].iter().flatten().copied()
    }

    /// Number of entries.
    pub fn len(&self) -> usize {
        self.len
    }

    /// No entries.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Total length [bit].
    pub fn bits(&self) -> u32 {
        self.entries().map(|e| u32::from(e.bits)).sum()
    }

    /// PDO length [byte].
    pub fn bytes(&self) -> usize {
        (self.bits() / 8) as usize
    }

    /// Byte offset and length of `index` (sub-index ignored), if mapped.
    pub fn find(&self, index: u16) -> Option<(usize, usize)> {
        let mut off = 0usize;
        for e in self.entries() {
            let n = usize::from(e.bits / 8);
            if e.index == index {
                return Some((off, n));
            }
            off += n;
        }
        None
    }

    /// Whether `index` is mapped.
    pub fn contains(&self, index: u16) -> bool {
        self.find(index).is_some()
    }

    /// Read `index` from PDO data as a little-endian value, sign-extended
    /// from its mapped length. `None` if not mapped or the data is short.
    pub fn read_i64(&self, data: &[u8], index: u16) -> Option<i64> {
        let (off, n) = self.find(index)?;
        let bytes = data.get(off..off + n)?;
        let mut v = 0u64;
        for (i, b) in bytes.iter().enumerate() {
            v |= u64::from(*b) << (8 * i);
        }
        let shift = 64 - 8 * n as u32;
        Some(((v << shift) as i64) >> shift)
    }

    /// Read `index` as an unsigned value.
    pub fn read_u64(&self, data: &[u8], index: u16) -> Option<u64> {
        let (off, n) = self.find(index)?;
        let bytes = data.get(off..off + n)?;
        Some(
            bytes
                .iter()
                .enumerate()
                .fold(0u64, |v, (i, b)| v | u64::from(*b) << (8 * i)),
        )
    }

    /// Write `value` (little-endian, truncated to the mapped length) into
    /// `buf`; `false` if `index` is not mapped.
    pub fn write(&self, buf: &mut [u8; 8], index: u16, value: i64) -> bool {
        let Some((off, n)) = self.find(index) else {
            return false;
        };
        let b = value.to_le_bytes();
        buf[off..off + n].copy_from_slice(&b[..n]);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pack_unpack_and_limits() {
        let m = Mapping::new(&[
            MapEntry::new(0x6041, 0, 16),
            MapEntry::new(0x6064, 0, 32),
            MapEntry::new(0x6077, 0, 16),
        ])
        .unwrap();
        assert_eq!((m.bytes(), m.len()), (8, 3));
        let mut buf = [0u8; 8];
        assert!(m.write(&mut buf, 0x6064, -5));
        assert!(m.write(&mut buf, 0x6077, -300));
        assert!(m.write(&mut buf, 0x6041, 0x0637));
        assert_eq!(m.read_i64(&buf, 0x6064), Some(-5));
        assert_eq!(m.read_i64(&buf, 0x6077), Some(-300));
        assert_eq!(m.read_u64(&buf, 0x6041), Some(0x0637));
        assert_eq!(m.read_i64(&buf[..4], 0x6077), None, "short data");
        assert_eq!(m.read_i64(&buf, 0x606C), None);
        assert_eq!(
            MapEntry::from_raw(0x6041_0010),
            MapEntry::new(0x6041, 0, 16)
        );
        assert_eq!(MapEntry::new(0x6071, 0, 16).raw(), 0x6071_0010);
        let mut full = m;
        assert_eq!(
            full.push(MapEntry::new(0x606C, 0, 32)),
            Err(MappingError::TooLong(96))
        );
        assert_eq!(
            Mapping::new(&[MapEntry::new(0x2000, 1, 1)]),
            Err(MappingError::NotBytes(0x2000, 1))
        );
    }
}
