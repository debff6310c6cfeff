//! PDOs (process data objects): the mapping of objects into a frame, the SDO sequence that
//! configures a PDO in pre-operational, and allocation-free encode/decode for the cyclic exchange.
//!
//! A mapping entry is `index << 16 | sub << 8 | bits` (e.g. 0x60410010, the statusword). The
//! standard CSP mapping used by the controller: RPDO1 = controlword 0x6040 (16 bits) + target
//! position 0x607A (32), TPDO1 = statusword 0x6041 (16) + actual position 0x6064 (32).

use super::sdo::SdoWrite;
use super::{cob, frame, objects, NodeId};
use crate::can::Frame;

/// COB-ID bit 31: the PDO does not exist / is disabled.
pub const COB_ID_INVALID: u32 = 0x8000_0000;
/// Transmission type 1: synchronous, on every SYNC.
pub const TRANSMISSION_SYNC_EVERY: u8 = 1;
/// Most entries a PDO mapping object holds when every entry is at least a byte.
pub const MAX_ENTRIES: usize = 8;

/// Why a PDO mapping, configuration or frame was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum PdoError {
    #[error("PDO mapping has {count} entries; at most {MAX_ENTRIES} fit in a classic frame")]
    TooManyEntries { count: usize },
    #[error(
        "PDO mapping entry 0x{entry:08X} (0x{index:04X}:{sub:02X}) has {bits} bits; only \
         whole bytes (8, 16, 24, 32, ... 64) are supported"
    )]
    NotByteAligned {
        entry: u32,
        index: u16,
        sub: u8,
        bits: u8,
    },
    #[error("PDO mapping totals {bits} bits; a classic CAN frame carries at most 64")]
    TooLong { bits: u32 },
    #[error("PDO number {number} is outside 1..=512")]
    InvalidNumber { number: u16 },
    #[error(
        "no default COB-ID for {direction} {number}: give one explicitly (only PDOs 1-4 have one)"
    )]
    NoDefaultCobId {
        direction: PdoDirection,
        number: u16,
    },
    #[error("PDO with COB-ID 0x{cob_id:03X}: {actual} values given for {expected} mapped objects")]
    WrongValueCount {
        cob_id: u16,
        expected: usize,
        actual: usize,
    },
    #[error("PDO frame 0x{cob_id:03X} has {actual} bytes, its mapping needs {expected}")]
    WrongLength {
        cob_id: u16,
        expected: usize,
        actual: usize,
    },
    #[error("PDO frame 0x{actual:03X} received where 0x{expected:03X} was expected")]
    WrongCobId { expected: u16, actual: u16 },
}

/// One mapping entry, `index << 16 | sub << 8 | bits`.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct MappingEntry(pub u32);

impl MappingEntry {
    /// The entry mapping `index:sub` with `bits` bits.
    pub const fn new(index: u16, sub: u8, bits: u8) -> MappingEntry {
        MappingEntry(((index as u32) << 16) | ((sub as u32) << 8) | bits as u32)
    }

    pub const fn index(self) -> u16 {
        (self.0 >> 16) as u16
    }

    pub const fn sub(self) -> u8 {
        (self.0 >> 8) as u8
    }

    pub const fn bits(self) -> u8 {
        self.0 as u8
    }
}

impl std::fmt::Debug for MappingEntry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "MappingEntry(0x{:08X})", self.0)
    }
}

/// The objects mapped into one PDO, in frame order. Fixed-size and `Copy`.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug)]
pub struct PdoMapping {
    entries: [MappingEntry; MAX_ENTRIES],
    count: u8,
}

impl PdoMapping {
    /// A mapping of byte-aligned entries totalling at most 64 bits.
    pub fn new(entries: &[MappingEntry]) -> Result<PdoMapping, PdoError> {
        if entries.len() > MAX_ENTRIES {
            return Err(PdoError::TooManyEntries {
                count: entries.len(),
            });
        }
        let mut bits = 0u32;
        for e in entries {
            if e.bits() == 0 || e.bits() % 8 != 0 || e.bits() > 64 {
                return Err(PdoError::NotByteAligned {
                    entry: e.0,
                    index: e.index(),
                    sub: e.sub(),
                    bits: e.bits(),
                });
            }
            bits += e.bits() as u32;
        }
        if bits > 64 {
            return Err(PdoError::TooLong { bits });
        }
        let mut table = [MappingEntry::default(); MAX_ENTRIES];
        table[..entries.len()].copy_from_slice(entries);
        Ok(PdoMapping {
            entries: table,
            count: entries.len() as u8,
        })
    }

    /// The entries in frame order.
    pub fn entries(&self) -> &[MappingEntry] {
        &self.entries[..self.count as usize]
    }

    /// The frame length in bytes.
    pub fn byte_len(&self) -> usize {
        self.entries().iter().map(|e| e.bits() as usize / 8).sum()
    }

    /// Pack one raw value per entry (little-endian, truncated to the entry's width; pass signed
    /// values as their two's complement, e.g. `-5i32 as u64`) into a frame on `cob_id`.
    pub fn encode(&self, cob_id: u16, values: &[u64]) -> Result<Frame, PdoError> {
        if values.len() != self.count as usize {
            return Err(PdoError::WrongValueCount {
                cob_id,
                expected: self.count as usize,
                actual: values.len(),
            });
        }
        let mut data = [0u8; 8];
        let mut at = 0;
        for (e, value) in self.entries().iter().zip(values) {
            let n = e.bits() as usize / 8;
            data[at..at + n].copy_from_slice(&value.to_le_bytes()[..n]);
            at += n;
        }
        Ok(frame(cob_id & 0x7FF, &data[..at]))
    }

    /// Unpack a received PDO into one raw (zero-extended) value per entry; returns how many.
    /// Use [`sign_extend`] for signed objects.
    pub fn decode(&self, f: &Frame, out: &mut [u64; MAX_ENTRIES]) -> Result<usize, PdoError> {
        let expected = self.byte_len();
        if f.len() != expected {
            return Err(PdoError::WrongLength {
                cob_id: f.id(),
                expected,
                actual: f.len(),
            });
        }
        let data = f.data();
        let mut at = 0;
        for (e, slot) in self.entries().iter().zip(out.iter_mut()) {
            let n = e.bits() as usize / 8;
            let mut bytes = [0u8; 8];
            bytes[..n].copy_from_slice(&data[at..at + n]);
            *slot = u64::from_le_bytes(bytes);
            at += n;
        }
        Ok(self.count as usize)
    }
}

/// Sign-extend the low `bits` bits of `value`.
pub const fn sign_extend(value: u64, bits: u8) -> i64 {
    if bits == 0 || bits >= 64 {
        return value as i64;
    }
    let shift = 64 - bits as u32;
    ((value << shift) as i64) >> shift
}

/// Receive PDOs go master to drive, transmit PDOs drive to master (named from the drive).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PdoDirection {
    Rpdo,
    Tpdo,
}

impl std::fmt::Display for PdoDirection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            PdoDirection::Rpdo => "RPDO",
            PdoDirection::Tpdo => "TPDO",
        })
    }
}

/// The default COB-ID of PDO `number` (1-4) of `node`, per the predefined connection set.
pub fn default_cob_id(direction: PdoDirection, number: u16, node: NodeId) -> Result<u16, PdoError> {
    if !(1..=4).contains(&number) {
        return Err(PdoError::NoDefaultCobId { direction, number });
    }
    let base = match direction {
        PdoDirection::Rpdo => cob::RPDO1,
        PdoDirection::Tpdo => cob::TPDO1,
    };
    Ok(base + 0x100 * (number - 1) + node.get() as u16)
}

/// The communication parameter object of a PDO (0x1400 + n - 1 or 0x1800 + n - 1).
pub fn communication_index(direction: PdoDirection, number: u16) -> Result<u16, PdoError> {
    check_number(number)?;
    Ok(match direction {
        PdoDirection::Rpdo => objects::RPDO_COMM,
        PdoDirection::Tpdo => objects::TPDO_COMM,
    } + (number - 1))
}

/// The mapping parameter object of a PDO (0x1600 + n - 1 or 0x1A00 + n - 1).
pub fn mapping_index(direction: PdoDirection, number: u16) -> Result<u16, PdoError> {
    check_number(number)?;
    Ok(match direction {
        PdoDirection::Rpdo => objects::RPDO_MAP,
        PdoDirection::Tpdo => objects::TPDO_MAP,
    } + (number - 1))
}

fn check_number(number: u16) -> Result<(), PdoError> {
    if (1..=512).contains(&number) {
        Ok(())
    } else {
        Err(PdoError::InvalidNumber { number })
    }
}

/// The SDO write that disables a PDO (COB-ID with bit 31 set), e.g. for unused PDOs 2-4.
pub fn disable_write(
    direction: PdoDirection,
    number: u16,
    node: NodeId,
) -> Result<SdoWrite, PdoError> {
    let cob_id = default_cob_id(direction, number, node)?;
    Ok(SdoWrite::u32(
        communication_index(direction, number)?,
        objects::pdo_comm::COB_ID,
        COB_ID_INVALID | cob_id as u32,
    ))
}

/// How one PDO is to be configured on a node.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct PdoConfig {
    pub direction: PdoDirection,
    /// PDO number, 1-based (RPDO1 = 1).
    pub number: u16,
    /// 11-bit COB-ID.
    pub cob_id: u16,
    /// Transmission type (1 = on every SYNC).
    pub transmission_type: u8,
    pub mapping: PdoMapping,
}

impl PdoConfig {
    /// PDO `number` of `node` with its default COB-ID, transmitted on every SYNC.
    pub fn new(
        direction: PdoDirection,
        number: u16,
        node: NodeId,
        mapping: PdoMapping,
    ) -> Result<PdoConfig, PdoError> {
        Ok(PdoConfig {
            direction,
            number,
            cob_id: default_cob_id(direction, number, node)?,
            transmission_type: TRANSMISSION_SYNC_EVERY,
            mapping,
        })
    }

    /// The SDO writes that configure this PDO, in order, to be done in pre-operational:
    /// disable (COB-ID bit 31), zero the entry count, write the entries, set the count, set the
    /// transmission type, then write the COB-ID without bit 31 (enable).
    pub fn configuration_writes(&self) -> Result<Vec<SdoWrite>, PdoError> {
        let comm = communication_index(self.direction, self.number)?;
        let map = mapping_index(self.direction, self.number)?;
        let cob_id = (self.cob_id & 0x7FF) as u32;
        let entries = self.mapping.entries();
        let mut writes = Vec::with_capacity(entries.len() + 5);
        use objects::pdo_comm::{COB_ID, TRANSMISSION_TYPE};
        writes.push(SdoWrite::u32(comm, COB_ID, COB_ID_INVALID | cob_id));
        writes.push(SdoWrite::u8(map, 0, 0));
        for (i, e) in entries.iter().enumerate() {
            writes.push(SdoWrite::u32(map, i as u8 + 1, e.0));
        }
        writes.push(SdoWrite::u8(map, 0, entries.len() as u8));
        writes.push(SdoWrite::u8(
            comm,
            TRANSMISSION_TYPE,
            self.transmission_type,
        ));
        writes.push(SdoWrite::u32(comm, COB_ID, cob_id));
        Ok(writes)
    }
}

/// Mapping entries of the standard CSP PDOs.
pub mod csp {
    use super::MappingEntry;
    use crate::canopen::objects;

    pub const CONTROLWORD: MappingEntry = MappingEntry::new(objects::CONTROLWORD, 0, 16);
    pub const TARGET_POSITION: MappingEntry = MappingEntry::new(objects::TARGET_POSITION, 0, 32);
    pub const STATUSWORD: MappingEntry = MappingEntry::new(objects::STATUSWORD, 0, 16);
    pub const ACTUAL_POSITION: MappingEntry = MappingEntry::new(objects::POSITION_ACTUAL, 0, 32);
}

/// RPDO1 of the CSP mapping: controlword + target position, 6 bytes, every SYNC.
pub fn csp_rpdo1(node: NodeId) -> PdoConfig {
    let mapping = PdoMapping::new(&[csp::CONTROLWORD, csp::TARGET_POSITION])
        .expect("the CSP mapping is 48 bits");
    PdoConfig::new(PdoDirection::Rpdo, 1, node, mapping).expect("RPDO1 has a default COB-ID")
}

/// TPDO1 of the CSP mapping: statusword + actual position, 6 bytes, every SYNC.
pub fn csp_tpdo1(node: NodeId) -> PdoConfig {
    let mapping = PdoMapping::new(&[csp::STATUSWORD, csp::ACTUAL_POSITION])
        .expect("the CSP mapping is 48 bits");
    PdoConfig::new(PdoDirection::Tpdo, 1, node, mapping).expect("TPDO1 has a default COB-ID")
}

/// What the master sends each cycle in CSP (RPDO1): `[cw lo, cw hi, target (i32 LE)]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub struct CspCommand {
    pub controlword: u16,
    pub target_position: i32,
}

impl CspCommand {
    /// The RPDO1 frame for `node` (0x200 + node).
    pub fn encode(&self, node: NodeId) -> Frame {
        let [c0, c1] = self.controlword.to_le_bytes();
        let [p0, p1, p2, p3] = self.target_position.to_le_bytes();
        frame(cob::RPDO1 + node.get() as u16, &[c0, c1, p0, p1, p2, p3])
    }

    /// Decode an RPDO1 frame (the drive side).
    pub fn decode(f: &Frame) -> Result<CspCommand, PdoError> {
        let &[c0, c1, p0, p1, p2, p3] = f.data() else {
            return Err(PdoError::WrongLength {
                cob_id: f.id(),
                expected: 6,
                actual: f.len(),
            });
        };
        Ok(CspCommand {
            controlword: u16::from_le_bytes([c0, c1]),
            target_position: i32::from_le_bytes([p0, p1, p2, p3]),
        })
    }
}

/// What a drive answers each SYNC in CSP (TPDO1): `[sw lo, sw hi, actual (i32 LE)]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub struct CspFeedback {
    pub statusword: u16,
    pub actual_position: i32,
}

impl CspFeedback {
    /// The TPDO1 frame of `node` (0x180 + node).
    pub fn encode(&self, node: NodeId) -> Frame {
        let [s0, s1] = self.statusword.to_le_bytes();
        let [p0, p1, p2, p3] = self.actual_position.to_le_bytes();
        frame(cob::TPDO1 + node.get() as u16, &[s0, s1, p0, p1, p2, p3])
    }

    /// Decode a TPDO1 frame (the master side).
    pub fn decode(f: &Frame) -> Result<CspFeedback, PdoError> {
        let &[s0, s1, p0, p1, p2, p3] = f.data() else {
            return Err(PdoError::WrongLength {
                cob_id: f.id(),
                expected: 6,
                actual: f.len(),
            });
        };
        Ok(CspFeedback {
            statusword: u16::from_le_bytes([s0, s1]),
            actual_position: i32::from_le_bytes([p0, p1, p2, p3]),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sign_extension() {
        assert_eq!(sign_extend(0xFFFF_FFFB, 32), -5);
        assert_eq!(sign_extend(0x7FFF, 16), 0x7FFF);
        assert_eq!(sign_extend(0x8000, 16), -32768);
        assert_eq!(sign_extend(u64::MAX, 64), -1);
    }
}
