//! Simulated CiA 402 motor drives: any number of slaves on any bus backend, for tests, the
//! built-in simulator and `cannula sim`.
//!
//! - [`node`]: one drive, sans-IO ([`SimNode::handle`], [`SimNode::tick`]), deterministic.
//! - [`od`]: the drive's object dictionary.
//! - [`motion`]: the motion model (velocity and acceleration limits, lag).
//! - [`config`]: `[[axes]]` and `[sim]` from TOML, fault injection settings.
//! - [`runner`]: N nodes on a `Box<dyn Bus>` on their own thread.

pub mod config;
pub mod motion;
pub mod node;
pub mod od;
pub mod runner;

pub use config::{
    FaultKind, FaultSpec, NodeConfig, NodeFaults, SimConfigError, SimFile, SimSettings,
};
pub use node::SimNode;
pub use runner::{Injection, NodeStatus, SimHandle, SimRunner};

/// Errors of the simulator.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    #[error("node id {node_id} is outside 1-127")]
    InvalidNode { node_id: u8 },
    #[error("node id {node_id} is simulated twice")]
    DuplicateNode { node_id: u8 },
    #[error("simulator bus {bus}: {source}")]
    Bus {
        bus: String,
        source: crate::can::CanError,
    },
    #[error("cannot start the simulator thread: {0}")]
    Thread(std::io::Error),
    #[error(transparent)]
    Config(#[from] SimConfigError),
}
