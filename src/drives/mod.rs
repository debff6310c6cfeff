//! The master side of a CANopen drive network: bring-up of CiA 402 drives over any [`Bus`]
//! (NMT reset, boot-up, SDO configuration, NMT start, enable) and the per-cycle CSP exchange
//! the control loop calls every cycle (allocation-free), with faults reported as
//! [`DriveEvent`]s.
//!
//! - [`config`]: [`NetworkConfig`], the timings and limits of one network, and [`BusConfig`],
//!   the `[bus]` section that sets them.
//! - [`cyclic`]: [`CyclicMaster`], the per-cycle master, sans-IO: every drive's cyclic state
//!   (statusword, positions, targets, controlword decisions), heartbeats, EMCY, events; frames in
//!   by `on_frame`, this cycle's RPDOs and SYNC out by `transmit(now, &mut out)`.
//! - [`network`]: [`DriveNetwork`], the shell: owns the bus and the SDO clients, runs the
//!   blocking bring-up and shutdown, and the cycle through the cyclic master.
//! - [`event`]: [`DriveEvent`], what the exchange noticed (EMCY, fault, heartbeat loss, ...).
//!
//! [`Bus`]: crate::can::Bus

pub mod config;
pub mod cyclic;
pub mod event;
pub mod network;

pub use config::{BusConfig, MasterHeartbeat, NetworkConfig};
pub use cyclic::{CyclicMaster, DriveStatus, Phase, Routed};
pub use event::DriveEvent;
pub use network::DriveNetwork;

use std::time::Duration;

use crate::can::CanError;
use crate::canopen::busload::BusLoadError;
use crate::canopen::sdo::SdoError;
use crate::cia402::{Cia402Error, State};

/// Why bring-up or the cyclic exchange failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DrivesError {
    #[error("drive network: {key} is invalid: {rule}")]
    InvalidConfig { key: &'static str, rule: String },
    #[error("drive network: {0}")]
    BusLoad(#[from] BusLoadError),
    #[error("drive network: could not {action} on the CAN bus: {source}")]
    Bus {
        action: &'static str,
        #[source]
        source: CanError,
    },
    #[error(
        "drive network: node(s) {missing:?} sent no boot-up within {timeout:?} of the NMT reset"
    )]
    BootTimeout { missing: Vec<u8>, timeout: Duration },
    #[error("drive network: node {node}: {step}: {source}")]
    Sdo {
        node: u8,
        step: &'static str,
        #[source]
        source: SdoError,
    },
    #[error("drive network: node {node}: {step}: {source}")]
    Cia402 {
        node: u8,
        step: &'static str,
        #[source]
        source: Cia402Error,
    },
    #[error(
        "drive network: node {node} not in operation enabled after {waited:?}: {}",
        match (.state, .statusword) {
            (Some(s), Some(sw)) => format!("stuck in {s} (statusword 0x{sw:04X})"),
            _ => "no TPDO (statusword) received from it".to_string(),
        }
    )]
    EnableTimeout {
        node: u8,
        state: Option<State>,
        statusword: Option<u16>,
        waited: Duration,
    },
    #[error("drive network: node {node} reports mode of operation {displayed} in 0x6061, expected {expected}")]
    WrongMode {
        node: u8,
        displayed: i8,
        expected: i8,
    },
    #[error("drive network: node {node} is not part of this network")]
    UnknownNode { node: u8 },
    #[error(
        "drive network: node {node} {} during bring-up ({step}); not reset: find the cause, \
         then power-cycle or reset the drive",
        match (.emcy, .statusword) {
            (Some(code), _) => format!(
                "sent EMCY 0x{code:04X} ({})",
                crate::canopen::emcy::error_code_name(*code)
            ),
            (None, Some(sw)) => format!("is in fault (statusword 0x{sw:04X})"),
            (None, None) => "is in fault".to_string(),
        }
    )]
    FaultDuringBringUp {
        node: u8,
        step: &'static str,
        emcy: Option<u16>,
        statusword: Option<u16>,
    },
    #[error(
        "drive network: another master is active on this bus: it sent {what} (COB-ID 0x{cob_id:03X}) \
         within {window:?} of listening, before any frame of ours; stop it first (the drives \
         were not touched)"
    )]
    OtherMaster {
        cob_id: u16,
        what: &'static str,
        window: Duration,
    },
    #[error("drive network: {operation} needs phase {needed:?}, the network is {actual:?}")]
    WrongPhase {
        operation: &'static str,
        needed: Phase,
        actual: Phase,
    },
}
