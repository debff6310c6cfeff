//! The CiA 402 drive profile, sans-IO: the same code serves the master (the control loop) and the
//! simulated drives.
//!
//! - [`state`]: statusword decoding into the eight states, the other statusword bits, the
//!   controlword commands and the master-side path toward a target state.
//! - [`master`]: [`master::StateDriver`], which walks one drive to a target state and supervises
//!   every transition with a timeout (time is passed in, nothing here reads a clock).
//! - [`device`]: how a drive reacts to controlwords (used by the simulator).
//! - [`mode`]: modes of operation (0x6060/0x6061), supported-modes bits (0x6502), homing methods.
//! - [`axis`]: the axis configuration and conversion between joint units (mm, rad) and counts.

pub mod axis;
pub mod device;
pub mod master;
pub mod mode;
pub mod state;

pub use axis::{AxisConfig, AxisError, AxisKind, Direction};
pub use device::DeviceStateMachine;
pub use master::{DriveStep, HomingProcedure, MoveStep, ProfileMove, StateDriver};
pub use mode::{HomingMethod, ModeOfOperation};
pub use state::{Command, Controlword, State, Statusword};

use std::time::Duration;

/// Errors of the CiA 402 profile logic (state machine and modes). Axis configuration errors are
/// in [`AxisError`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum Cia402Error {
    /// A transition did not happen in time: the drive stayed in `stuck_in`.
    #[error(
        "node {node}: transition toward {target} timed out after {waited:?}, \
         drive is stuck in {stuck_in} (statusword 0x{statusword:04X})"
    )]
    TransitionTimeout {
        node: u8,
        stuck_in: State,
        target: State,
        statusword: u16,
        waited: Duration,
    },
    /// The target cannot be reached from the current state by controlwords alone.
    #[error("node {node}: {target} cannot be reached from {from} by a controlword")]
    Unreachable {
        node: u8,
        from: State,
        target: State,
    },
    /// The drive went to fault while being driven to a non-fault state.
    #[error(
        "node {node}: drive entered {state} while moving toward {target} \
         (statusword 0x{statusword:04X}); fault reset attempts left: {resets_left}"
    )]
    FaultDuringTransition {
        node: u8,
        state: State,
        target: State,
        statusword: u16,
        resets_left: u8,
    },
    /// A statusword that matches no state of the table (cannot happen with the full table, kept
    /// for drives that report reserved combinations).
    #[error("node {node}: statusword 0x{statusword:04X} matches no CiA 402 state")]
    UnknownState { node: u8, statusword: u16 },
    /// A value of 0x6060/0x6061 that is not a known mode of operation.
    #[error("mode of operation {value} is not a CiA 402 mode")]
    UnknownMode { value: i8 },
    /// The mode display (0x6061) did not follow the requested mode (0x6060) in time.
    #[error("node {node}: mode {requested} requested, drive still displays {displayed} after {waited:?}")]
    ModeTimeout {
        node: u8,
        requested: i8,
        displayed: i8,
        waited: Duration,
    },
    /// A homing or profile-position move did not finish in time.
    #[error(
        "node {node}: {operation} did not finish within {waited:?} \
         (statusword 0x{statusword:04X}, {state})"
    )]
    MoveTimeout {
        node: u8,
        operation: &'static str,
        statusword: u16,
        state: State,
        waited: Duration,
    },
    /// The drive reported a homing error (statusword bit 13 in homing mode).
    #[error("node {node}: homing error reported by the drive (statusword 0x{statusword:04X})")]
    HomingError { node: u8, statusword: u16 },
    /// The drive left operation enabled (fault, quick stop, disable) during a move.
    #[error(
        "node {node}: {operation} interrupted, drive is in {state} (statusword 0x{statusword:04X})"
    )]
    MoveInterrupted {
        node: u8,
        operation: &'static str,
        state: State,
        statusword: u16,
    },
}
