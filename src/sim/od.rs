//! The simulated drive's object dictionary: a sorted table of typed entries with access rights
//! and PDO mappability. Structural checks live here (does the object exist, may it be written,
//! does the length match); the node adds the semantic rules (mode values, PDO remapping order).

use std::ops::RangeInclusive;

/// CANopen basic data types used by the simulated drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DataType {
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    VisibleString,
}

impl DataType {
    /// Size in bytes; `None` for strings (variable).
    pub const fn size(self) -> Option<usize> {
        match self {
            DataType::U8 | DataType::I8 => Some(1),
            DataType::U16 | DataType::I16 => Some(2),
            DataType::U32 | DataType::I32 => Some(4),
            DataType::VisibleString => None,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    Ro,
    Rw,
    Wo,
}

/// Whether an object may be mapped into a PDO, and in which direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mappable {
    No,
    /// Into an RPDO (master to drive).
    Rx,
    /// Into a TPDO (drive to master).
    Tx,
}

/// Why an object dictionary access failed; [`OdError::abort_code`] gives the SDO abort code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum OdError {
    #[error("object 0x{index:04X} does not exist")]
    NoObject { index: u16 },
    #[error("sub-index 0x{index:04X}:{sub} does not exist")]
    NoSubIndex { index: u16, sub: u8 },
    #[error("0x{index:04X}:{sub} is read-only")]
    ReadOnly { index: u16, sub: u8 },
    #[error("0x{index:04X}:{sub} is write-only")]
    WriteOnly { index: u16, sub: u8 },
    #[error("0x{index:04X}:{sub} takes {expected} bytes, got {got}")]
    LengthMismatch {
        index: u16,
        sub: u8,
        expected: usize,
        got: usize,
    },
    #[error("0x{index:04X}:{sub}: value out of range")]
    OutOfRange { index: u16, sub: u8 },
    #[error("0x{index:04X}:{sub} cannot be mapped into this PDO")]
    NotMappable { index: u16, sub: u8 },
    #[error("PDO mapping at 0x{index:04X} exceeds 64 bits")]
    MappingTooLong { index: u16 },
    #[error("0x{index:04X}:{sub} cannot be written in the present device state")]
    DeviceState { index: u16, sub: u8 },
}

impl OdError {
    /// The CiA 301 SDO abort code for this error.
    pub const fn abort_code(self) -> u32 {
        match self {
            OdError::NoObject { .. } => 0x0602_0000,
            OdError::NoSubIndex { .. } => 0x0609_0011,
            OdError::ReadOnly { .. } => 0x0601_0002,
            OdError::WriteOnly { .. } => 0x0601_0001,
            OdError::LengthMismatch { expected, got, .. } => {
                if got > expected {
                    0x0607_0012
                } else {
                    0x0607_0013
                }
            }
            OdError::OutOfRange { .. } => 0x0609_0030,
            OdError::NotMappable { .. } => 0x0604_0041,
            OdError::MappingTooLong { .. } => 0x0604_0042,
            OdError::DeviceState { .. } => 0x0800_0022,
        }
    }
}

#[derive(Debug, Clone)]
struct Entry {
    index: u16,
    sub: u8,
    ty: DataType,
    access: Access,
    mappable: Mappable,
    /// Little-endian value for the numeric types.
    value: [u8; 4],
    /// Contents of a string entry.
    text: Box<[u8]>,
}

/// A sorted table of entries, built once, with a hash index over it: the simulated drive reads
/// and writes a dozen objects per motion step, and a binary search per access was most of the
/// simulator's time (too slow for an emulated guest to keep up with the bus). No allocation
/// after the build (except when a string is rewritten, which the drive does not allow).
#[derive(Debug, Clone, Default)]
pub struct ObjectDictionary {
    entries: Vec<Entry>,
    /// Open addressing, linear probing: position in `entries`, or `EMPTY`; a power of two long,
    /// at least twice the entries.
    slots: Vec<u16>,
}

const EMPTY: u16 = u16::MAX;

fn key(index: u16, sub: u8) -> u32 {
    u32::from(index) << 8 | u32::from(sub)
}

/// Fibonacci hashing of the key into a table of `len` (a power of two) slots.
fn home_slot(key: u32, len: usize) -> usize {
    (key.wrapping_mul(0x9E37_79B1) >> (32 - len.trailing_zeros())) as usize
}

impl ObjectDictionary {
    pub fn new() -> ObjectDictionary {
        ObjectDictionary::default()
    }

    /// Add (or replace) a numeric entry with its initial value.
    pub fn insert(
        &mut self,
        index: u16,
        sub: u8,
        ty: DataType,
        access: Access,
        mappable: Mappable,
        value: i64,
    ) {
        let e = Entry {
            index,
            sub,
            ty,
            access,
            mappable,
            value: (value as u32).to_le_bytes(),
            text: Box::new([]),
        };
        self.put(e);
    }

    /// Add a read-only string entry.
    pub fn insert_str(&mut self, index: u16, sub: u8, text: &str) {
        let e = Entry {
            index,
            sub,
            ty: DataType::VisibleString,
            access: Access::Ro,
            mappable: Mappable::No,
            value: [0; 4],
            text: text.as_bytes().into(),
        };
        self.put(e);
    }

    fn put(&mut self, e: Entry) {
        match self
            .entries
            .binary_search_by_key(&(e.index, e.sub), |x| (x.index, x.sub))
        {
            Ok(i) => self.entries[i] = e,
            Err(i) => {
                self.entries.insert(i, e);
                self.reindex();
            }
        }
    }

    /// Rebuild the hash index (positions shift when an entry is inserted).
    fn reindex(&mut self) {
        assert!(
            self.entries.len() < usize::from(EMPTY),
            "object dictionary too large"
        );
        let len = (2 * self.entries.len()).next_power_of_two().max(64);
        self.slots.clear();
        self.slots.resize(len, EMPTY);
        for (pos, e) in self.entries.iter().enumerate() {
            let mut slot = home_slot(key(e.index, e.sub), len);
            while self.slots[slot] != EMPTY {
                slot = (slot + 1) & (len - 1);
            }
            self.slots[slot] = pos as u16;
        }
    }

    fn find(&self, index: u16, sub: u8) -> Result<usize, OdError> {
        let len = self.slots.len();
        if len > 0 {
            let mut slot = home_slot(key(index, sub), len);
            loop {
                let pos = self.slots[slot];
                if pos == EMPTY {
                    break;
                }
                let e = &self.entries[usize::from(pos)];
                if e.index == index && e.sub == sub {
                    return Ok(usize::from(pos));
                }
                slot = (slot + 1) & (len - 1);
            }
        }
        // Not there: the sorted table tells a missing object from a missing sub-index.
        self.entries
            .binary_search_by_key(&(index, sub), |x| (x.index, x.sub))
            .map_err(|i| {
                let index_exists = self.entries.get(i).is_some_and(|e| e.index == index)
                    || (i > 0 && self.entries[i - 1].index == index);
                if index_exists {
                    OdError::NoSubIndex { index, sub }
                } else {
                    OdError::NoObject { index }
                }
            })
    }

    pub fn contains(&self, index: u16, sub: u8) -> bool {
        self.find(index, sub).is_ok()
    }

    pub fn data_type(&self, index: u16, sub: u8) -> Result<DataType, OdError> {
        Ok(self.entries[self.find(index, sub)?].ty)
    }

    pub fn mappable(&self, index: u16, sub: u8) -> Result<Mappable, OdError> {
        Ok(self.entries[self.find(index, sub)?].mappable)
    }

    /// The bytes an SDO upload returns (checks read access).
    pub fn read(&self, index: u16, sub: u8) -> Result<&[u8], OdError> {
        let e = &self.entries[self.find(index, sub)?];
        if e.access == Access::Wo {
            return Err(OdError::WriteOnly { index, sub });
        }
        Ok(Self::bytes(e))
    }

    fn bytes(e: &Entry) -> &[u8] {
        match e.ty.size() {
            Some(n) => &e.value[..n],
            None => &e.text,
        }
    }

    /// Check that an SDO download of `data` to this entry is structurally allowed.
    pub fn check_write(&self, index: u16, sub: u8, data: &[u8]) -> Result<(), OdError> {
        let e = &self.entries[self.find(index, sub)?];
        if e.access == Access::Ro {
            return Err(OdError::ReadOnly { index, sub });
        }
        match e.ty.size() {
            Some(n) if n != data.len() => Err(OdError::LengthMismatch {
                index,
                sub,
                expected: n,
                got: data.len(),
            }),
            Some(_) => Ok(()),
            None => Err(OdError::ReadOnly { index, sub }),
        }
    }

    /// Store raw little-endian bytes without access checks (the drive's own updates, PDOs).
    /// Bytes beyond the entry's size are ignored; missing bytes are zero.
    pub fn store(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), OdError> {
        let i = self.find(index, sub)?;
        let e = &mut self.entries[i];
        let n = e.ty.size().unwrap_or(0);
        let mut v = [0u8; 4];
        let k = n.min(data.len());
        v[..k].copy_from_slice(&data[..k]);
        e.value = v;
        Ok(())
    }

    /// Read a numeric entry as i64 (sign-extended for the signed types).
    pub fn get(&self, index: u16, sub: u8) -> Result<i64, OdError> {
        let e = &self.entries[self.find(index, sub)?];
        let raw = u32::from_le_bytes(e.value);
        Ok(match e.ty {
            DataType::U8 => i64::from(raw as u8),
            DataType::I8 => i64::from(raw as u8 as i8),
            DataType::U16 => i64::from(raw as u16),
            DataType::I16 => i64::from(raw as u16 as i16),
            DataType::U32 => i64::from(raw),
            DataType::I32 => i64::from(raw as i32),
            DataType::VisibleString => 0,
        })
    }

    /// Set a numeric entry (truncated to its size) without access checks.
    pub fn set(&mut self, index: u16, sub: u8, value: i64) -> Result<(), OdError> {
        self.store(index, sub, &(value as u32).to_le_bytes())
    }

    /// Replace the entries of `area` (an index range) with those of `other`.
    pub fn copy_area_from(&mut self, other: &ObjectDictionary, area: RangeInclusive<u16>) {
        for e in other.entries.iter().filter(|e| area.contains(&e.index)) {
            self.put(e.clone());
        }
    }

    /// Read into `buf` (for PDO packing); returns the number of bytes.
    pub fn read_into(&self, index: u16, sub: u8, buf: &mut [u8]) -> Result<usize, OdError> {
        let e = &self.entries[self.find(index, sub)?];
        let b = Self::bytes(e);
        let n = b.len().min(buf.len());
        buf[..n].copy_from_slice(&b[..n]);
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canopen::objects::{DEVICE_NAME, SOFTWARE_POSITION_LIMITS, STATUSWORD};

    /// An index this dictionary does not hold.
    const ABSENT: u16 = 0x6042;

    fn od() -> ObjectDictionary {
        let mut od = ObjectDictionary::new();
        od.insert(
            STATUSWORD,
            0,
            DataType::U16,
            Access::Ro,
            Mappable::Tx,
            0x250,
        );
        od.insert(
            SOFTWARE_POSITION_LIMITS,
            1,
            DataType::I32,
            Access::Rw,
            Mappable::No,
            -5,
        );
        od.insert(
            SOFTWARE_POSITION_LIMITS,
            2,
            DataType::I32,
            Access::Rw,
            Mappable::No,
            5,
        );
        od.insert_str(DEVICE_NAME, 0, "long device name");
        od
    }

    #[test]
    fn every_entry_is_found_by_its_own_key_whatever_the_insertion_order() {
        // 600 entries (the index grows twice), inserted out of order, some replaced: each
        // lookup returns its own value, and keys next to them are absent.
        let mut od = ObjectDictionary::new();
        let keys: Vec<(u16, u8)> = (0..600u32)
            .map(|k| {
                let k = k.wrapping_mul(7919) % 600;
                (0x1000 + (k / 4) as u16 * 3, (k % 4) as u8 * 2)
            })
            .collect();
        for &(index, sub) in &keys {
            od.insert(index, sub, DataType::U32, Access::Rw, Mappable::No, 0);
        }
        for &(index, sub) in keys.iter().step_by(5) {
            od.set(index, sub, 1).unwrap();
        }
        for &(index, sub) in &keys {
            let value = i64::from(index) << 8 | i64::from(sub);
            od.set(index, sub, value).unwrap();
        }
        for &(index, sub) in &keys {
            assert_eq!(
                od.get(index, sub),
                Ok(i64::from(index) << 8 | i64::from(sub))
            );
            assert_eq!(
                od.get(index, sub + 1),
                Err(OdError::NoSubIndex {
                    index,
                    sub: sub + 1
                })
            );
            assert_eq!(
                od.get(index + 1, sub),
                Err(OdError::NoObject { index: index + 1 })
            );
        }
    }

    #[test]
    fn missing_object_and_sub_index_are_distinguished() {
        let od = od();
        assert_eq!(od.read(ABSENT, 0), Err(OdError::NoObject { index: ABSENT }));
        assert_eq!(
            od.read(SOFTWARE_POSITION_LIMITS, 3),
            Err(OdError::NoSubIndex {
                index: SOFTWARE_POSITION_LIMITS,
                sub: 3
            })
        );
        assert_eq!(
            od.read(SOFTWARE_POSITION_LIMITS, 3)
                .unwrap_err()
                .abort_code(),
            0x0609_0011
        );
        assert_eq!(od.read(ABSENT, 0).unwrap_err().abort_code(), 0x0602_0000);
    }

    #[test]
    fn signed_values_and_strings() {
        let mut od = od();
        assert_eq!(od.get(SOFTWARE_POSITION_LIMITS, 1).unwrap(), -5);
        od.set(SOFTWARE_POSITION_LIMITS, 1, -100_000).unwrap();
        assert_eq!(
            od.read(SOFTWARE_POSITION_LIMITS, 1).unwrap(),
            &(-100_000i32).to_le_bytes()
        );
        assert_eq!(od.read(DEVICE_NAME, 0).unwrap(), b"long device name");
    }

    #[test]
    fn write_checks() {
        let od = od();
        assert_eq!(
            od.check_write(STATUSWORD, 0, &[0, 0]),
            Err(OdError::ReadOnly {
                index: STATUSWORD,
                sub: 0
            })
        );
        assert_eq!(
            od.check_write(SOFTWARE_POSITION_LIMITS, 1, &[0, 0])
                .unwrap_err()
                .abort_code(),
            0x0607_0013
        );
        assert!(od
            .check_write(SOFTWARE_POSITION_LIMITS, 1, &[0, 0, 0, 0])
            .is_ok());
    }
}
