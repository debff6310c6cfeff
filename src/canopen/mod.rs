//! CANopen (CiA 301) protocol logic, sans-IO: callers pass received [`Frame`]s and `Instant`s in
//! and take frames to send out. Nothing here opens a socket or reads a clock, so every service is
//! testable byte for byte and drives both the master and the simulated slaves.
//!
//! - [`nmt`]: NMT commands, node states, boot-up and heartbeat (producer and consumer).
//! - [`sync`]: the SYNC producer (with the optional counter).
//! - [`emcy`]: emergency messages, with readable names for the common CiA 301/402 codes.
//! - [`sdo`]: SDO abort codes, the SDO client and the SDO server over an [`sdo::ObjectDictionary`].
//! - [`pdo`]: PDO mapping, the configuration sequence, allocation-free encode/decode.
//! - [`busload`]: the bus budget of a cyclic configuration, refused above a ceiling.
//! - [`objects`]: the CiA 301/402 object indices, named once for the master and the simulator.

pub mod busload;
pub mod emcy;
pub mod nmt;
pub mod objects;
pub mod pdo;
pub mod sdo;
pub mod sync;

use crate::can::Frame;

/// COB-ID function codes of the CiA 301 predefined connection set (add the node id).
pub mod cob {
    /// NMT commands, master to all nodes.
    pub const NMT: u16 = 0x000;
    /// SYNC.
    pub const SYNC: u16 = 0x080;
    /// EMCY base (0x080 + node).
    pub const EMCY: u16 = 0x080;
    /// TPDO1 base (drive to master); TPDO n is `TPDO1 + 0x100 * (n - 1)`.
    pub const TPDO1: u16 = 0x180;
    /// RPDO1 base (master to drive); RPDO n is `RPDO1 + 0x100 * (n - 1)`.
    pub const RPDO1: u16 = 0x200;
    /// SDO response base, server to client (0x580 + node).
    pub const SDO_TX: u16 = 0x580;
    /// SDO request base, client to server (0x600 + node).
    pub const SDO_RX: u16 = 0x600;
    /// Heartbeat / boot-up base (0x700 + node).
    pub const HEARTBEAT: u16 = 0x700;
}

/// A CANopen node id, 1 to 127.
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Debug)]
pub struct NodeId(u8);

impl NodeId {
    /// Smallest valid node id.
    pub const MIN: u8 = 1;
    /// Largest valid node id.
    pub const MAX: u8 = 127;

    /// A node id; an error when outside 1..=127.
    pub const fn new(id: u8) -> Result<NodeId, FrameError> {
        if id >= Self::MIN && id <= Self::MAX {
            Ok(NodeId(id))
        } else {
            Err(FrameError::InvalidNodeId { id })
        }
    }

    /// The raw id.
    pub const fn get(self) -> u8 {
        self.0
    }

    /// Index 0..=126, for per-node tables.
    pub(crate) const fn slot(self) -> usize {
        (self.0 - 1) as usize
    }
}

impl TryFrom<u8> for NodeId {
    type Error = FrameError;
    fn try_from(id: u8) -> Result<Self, Self::Error> {
        NodeId::new(id)
    }
}

impl std::fmt::Display for NodeId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "node {}", self.0)
    }
}

/// Why a received frame could not be decoded as the CANopen service it was given to.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum FrameError {
    #[error("node id {id} is outside 1..=127")]
    InvalidNodeId { id: u8 },
    #[error("{service}: COB-ID 0x{id:03X} does not belong to this service")]
    WrongCobId { service: &'static str, id: u16 },
    #[error("{service}: frame 0x{id:03X} has {actual} data bytes, expected {expected}")]
    WrongLength {
        service: &'static str,
        id: u16,
        expected: &'static str,
        actual: usize,
    },
    #[error("NMT: unknown command specifier 0x{command:02X}")]
    UnknownNmtCommand { command: u8 },
    #[error("heartbeat from node {node}: unknown NMT state byte 0x{state:02X}")]
    UnknownNmtState { node: u8, state: u8 },
}

/// Build a frame whose payload is known to fit (internal helper: ids and lengths are constants).
pub(crate) fn frame(id: u16, payload: &[u8]) -> Frame {
    Frame::new(id, payload).expect("CANopen frames have 11-bit ids and at most 8 bytes")
}

/// The node id in a COB-ID of the predefined connection set, if `id` is `base + node`.
pub(crate) fn node_of(id: u16, base: u16) -> Option<NodeId> {
    let node = id.checked_sub(base)?;
    if (1..=127).contains(&node) {
        Some(NodeId(node as u8))
    } else {
        None
    }
}
