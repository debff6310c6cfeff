//! SDO (service data objects, CiA 301 §7.2.4): confirmed access to a node's object dictionary,
//! expedited (up to 4 bytes in one frame) or segmented (7 bytes per segment, toggle bit alternating).
//!
//! - [`AbortCode`]: the standard abort codes with readable descriptions.
//! - [`SdoServer`]: the slave side over an [`ObjectDictionary`] (used by the simulated drives).
//! - [`SdoClient`]: the master side, one outstanding transfer per node, with timeouts.
//!
//! Frames (8 bytes, little-endian): byte 0 is the command specifier, bytes 1-2 the index,
//! byte 3 the sub-index, bytes 4-7 data / size / abort code; segments carry 7 data bytes after
//! byte 0.

mod abort;
mod client;
mod server;

pub use abort::AbortCode;
pub use client::{Direction, SdoClient, SdoError, SdoOutcome};
pub use server::SdoServer;

/// Largest object (in bytes) a client will upload or a server will accept in one transfer.
/// Fixed so neither side allocates; device names and identity strings fit comfortably.
pub const SDO_MAX_DATA: usize = 1024;

/// Access to a node's object dictionary, as an SDO server needs it.
///
/// Implementors return CiA 301 abort codes for refused accesses, e.g.
/// [`AbortCode::OBJECT_DOES_NOT_EXIST`], [`AbortCode::SUB_INDEX_DOES_NOT_EXIST`],
/// [`AbortCode::READ_ONLY`], [`AbortCode::LENGTH_MISMATCH`] or [`AbortCode::VALUE_OUT_OF_RANGE`].
pub trait ObjectDictionary {
    /// Copy the value of `index:sub` (little-endian, as on the wire) into `out` and return its
    /// length in bytes. `out` is [`SDO_MAX_DATA`] long; a value that does not fit is an error
    /// (e.g. [`AbortCode::OUT_OF_MEMORY`]).
    fn read(&mut self, index: u16, sub: u8, out: &mut [u8]) -> Result<usize, AbortCode>;

    /// Write `data` (little-endian, exactly as received) to `index:sub`.
    fn write(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), AbortCode>;
}

// Command specifiers (bits 7-5 of byte 0) and flags, CiA 301 §7.2.4.3.
/// Client: initiate download request (ccs = 1).
pub(crate) const CCS_INITIATE_DOWNLOAD: u8 = 1;
/// Client: download segment request (ccs = 0).
pub(crate) const CCS_DOWNLOAD_SEGMENT: u8 = 0;
/// Client: initiate upload request (ccs = 2).
pub(crate) const CCS_INITIATE_UPLOAD: u8 = 2;
/// Client: upload segment request (ccs = 3).
pub(crate) const CCS_UPLOAD_SEGMENT: u8 = 3;
/// Server: upload segment response (scs = 0).
pub(crate) const SCS_UPLOAD_SEGMENT: u8 = 0;
/// Server: download segment response (scs = 1).
pub(crate) const SCS_DOWNLOAD_SEGMENT: u8 = 1;
/// Server: initiate upload response (scs = 2).
pub(crate) const SCS_INITIATE_UPLOAD: u8 = 2;
/// Server: initiate download response (scs = 3).
pub(crate) const SCS_INITIATE_DOWNLOAD: u8 = 3;
/// Either side: abort transfer (cs = 4).
pub(crate) const CS_ABORT: u8 = 4;

/// Expedited flag (initiate frames).
pub(crate) const FLAG_EXPEDITED: u8 = 0x02;
/// Size indicated flag (initiate frames).
pub(crate) const FLAG_SIZE: u8 = 0x01;
/// Toggle bit (segment frames).
pub(crate) const FLAG_TOGGLE: u8 = 0x10;
/// Last segment ("no more segments") flag.
pub(crate) const FLAG_LAST: u8 = 0x01;

/// The command specifier in bits 7-5 of byte 0.
pub(crate) fn command_specifier(byte0: u8) -> u8 {
    byte0 >> 5
}

/// The multiplexer (index, sub) of an initiate or abort frame.
pub(crate) fn multiplexer(data: &[u8; 8]) -> (u16, u8) {
    (u16::from_le_bytes([data[1], data[2]]), data[3])
}

/// An 8-byte SDO payload `[byte0, index lo, index hi, sub, d0..d3]`.
pub(crate) fn initiate_payload(byte0: u8, index: u16, sub: u8, d: [u8; 4]) -> [u8; 8] {
    let [lo, hi] = index.to_le_bytes();
    [byte0, lo, hi, sub, d[0], d[1], d[2], d[3]]
}

/// An abort frame payload.
pub(crate) fn abort_payload(index: u16, sub: u8, code: AbortCode) -> [u8; 8] {
    initiate_payload(CS_ABORT << 5, index, sub, code.0.to_le_bytes())
}

/// The data bytes of a frame padded to 8 (SDO frames are always 8 long; be lenient on receive).
pub(crate) fn padded(data: &[u8]) -> [u8; 8] {
    let mut out = [0u8; 8];
    let n = data.len().min(8);
    out[..n].copy_from_slice(&data[..n]);
    out
}

/// One planned expedited SDO write (up to 4 bytes), e.g. a step of a configuration sequence.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct SdoWrite {
    pub index: u16,
    pub sub: u8,
    len: u8,
    data: [u8; 4],
}

impl SdoWrite {
    /// Write a u8 (also for i8 objects: pass the byte).
    pub const fn u8(index: u16, sub: u8, value: u8) -> SdoWrite {
        SdoWrite {
            index,
            sub,
            len: 1,
            data: [value, 0, 0, 0],
        }
    }

    /// Write a u16.
    pub const fn u16(index: u16, sub: u8, value: u16) -> SdoWrite {
        let [a, b] = value.to_le_bytes();
        SdoWrite {
            index,
            sub,
            len: 2,
            data: [a, b, 0, 0],
        }
    }

    /// Write a u32 (also for i32 objects: pass `value as u32`).
    pub const fn u32(index: u16, sub: u8, value: u32) -> SdoWrite {
        SdoWrite {
            index,
            sub,
            len: 4,
            data: value.to_le_bytes(),
        }
    }

    /// The bytes to write, little-endian.
    pub fn data(&self) -> &[u8] {
        &self.data[..self.len as usize]
    }
}

impl std::fmt::Debug for SdoWrite {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "SdoWrite(0x{:04X}:{:02X} = [", self.index, self.sub)?;
        for (i, b) in self.data().iter().enumerate() {
            if i > 0 {
                f.write_str(" ")?;
            }
            write!(f, "{b:02X}")?;
        }
        f.write_str("])")
    }
}
