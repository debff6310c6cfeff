//! The one error type of the CAN layer.
//!
//! Receive and send results separate three kinds of trouble, because the caller reacts
//! differently: a *bus fault* reported by the controller (error frame, error-passive, bus-off:
//! the bus is still open and keeps delivering frames), *lost frames* (a receive queue overflowed),
//! and *I/O failure* of the transport itself. [`CanError::kind`] gives that classification.

use std::io;
use std::net::SocketAddr;
use std::sync::Arc;

use super::{ErrorFrame, Timestamp};

/// How a caller should treat a [`CanError`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorKind {
    /// The controller reported a bus problem; the bus stays open.
    BusFault,
    /// Frames were lost (receive overrun); the bus stays open.
    FramesLost,
    /// The transmit queue is full right now; retrying later may succeed.
    TxBusy,
    /// A datagram on a software bus could not be decoded; the bus stays open.
    Malformed,
    /// The transport failed or could not be opened.
    Io,
    /// The bus description is wrong.
    Config,
}

#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CanError {
    // ---- choosing and opening a backend ----
    #[error("invalid CAN bus {spec:?}: {reason} (expected an interface name like can0 or vcan0, inproc, inproc:NAME, or udp://239.74.163.2:43113)")]
    InvalidSpec { spec: String, reason: &'static str },

    #[error("CAN interface {interface}: this kernel has no CAN support (socket(AF_CAN) failed: address family not supported); use inproc or udp:// or run the HIL VM")]
    NoKernelCan { interface: String },

    #[error("CAN interface {interface} does not exist (create it with `ip link add dev {interface} type vcan` for virtual CAN, or check the adapter)")]
    NoSuchInterface { interface: String },

    #[error("CAN interface {interface}: could not {action}: {source}")]
    Open {
        interface: String,
        action: &'static str,
        #[source]
        source: io::Error,
    },

    #[error("UDP multicast bus {group}: could not {action}: {source}")]
    Multicast {
        group: SocketAddr,
        action: &'static str,
        #[source]
        source: io::Error,
    },

    // ---- while running ----
    #[error("CAN bus {bus}: {fault}")]
    BusFault {
        bus: Arc<str>,
        fault: ErrorFrame,
        timestamp: Timestamp,
    },

    #[error("CAN bus {bus}: {lost} received frame(s) lost (receive queue overflowed)")]
    FramesLost { bus: Arc<str>, lost: u64 },

    #[error("CAN bus {bus}: transmit queue full, frame {frame} not sent")]
    TxBusy { bus: Arc<str>, frame: super::Frame },

    #[error("CAN bus {bus}: undecodable datagram from {from}: {reason}")]
    Malformed {
        bus: Arc<str>,
        from: SocketAddr,
        reason: &'static str,
    },

    #[error("CAN bus {bus}: {op} failed: {source}")]
    Io {
        bus: Arc<str>,
        op: &'static str,
        #[source]
        source: io::Error,
    },
}

impl CanError {
    pub fn kind(&self) -> ErrorKind {
        match self {
            CanError::InvalidSpec { .. } => ErrorKind::Config,
            CanError::NoKernelCan { .. }
            | CanError::NoSuchInterface { .. }
            | CanError::Open { .. }
            | CanError::Multicast { .. }
            | CanError::Io { .. } => ErrorKind::Io,
            CanError::BusFault { .. } => ErrorKind::BusFault,
            CanError::FramesLost { .. } => ErrorKind::FramesLost,
            CanError::TxBusy { .. } => ErrorKind::TxBusy,
            CanError::Malformed { .. } => ErrorKind::Malformed,
        }
    }

    /// The controller's error report, when this is a bus fault.
    pub fn bus_fault(&self) -> Option<&ErrorFrame> {
        match self {
            CanError::BusFault { fault, .. } => Some(fault),
            _ => None,
        }
    }

    /// True when the bus is still usable after this error (faults, losses, busy, bad datagram).
    pub fn is_recoverable(&self) -> bool {
        !matches!(self.kind(), ErrorKind::Io | ErrorKind::Config)
    }
}
