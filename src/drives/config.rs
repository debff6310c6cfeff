//! Configuration of one drive network: which nodes, the cycle, heartbeat times, timeouts and the
//! bus budget.

use std::time::Duration;

use crate::canopen::NodeId;

/// The master's own heartbeat, which the drives consume (0x1016:1) to notice a dead master.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MasterHeartbeat {
    /// The master's node id on the bus (not used by any drive).
    pub node: NodeId,
    /// How often the master sends its heartbeat.
    pub period: Duration,
    /// Consumer time written to each drive's 0x1016:1 (more than `period`).
    pub drive_timeout: Duration,
}

/// Timings and limits of one network.
#[derive(Clone, Debug, PartialEq)]
pub struct NetworkConfig {
    /// Drive node ids, in the order the control loop addresses them.
    pub nodes: Vec<NodeId>,
    /// The SYNC period; 0x60C2 is set to it.
    pub cycle: Duration,
    /// Producer heartbeat time written to each drive's 0x1017.
    pub drive_heartbeat: Duration,
    /// The master's consumer time for each drive's heartbeat (more than `drive_heartbeat`).
    pub heartbeat_timeout: Duration,
    /// The master's own heartbeat, or `None` for drives that do not watch the master.
    pub master_heartbeat: Option<MasterHeartbeat>,
    /// How long to wait for every boot-up after the NMT reset.
    pub boot_timeout: Duration,
    /// How long each SDO response may take.
    pub sdo_timeout: Duration,
    /// How many times a timed-out SDO transfer is repeated (lost frames) before failing.
    pub sdo_retries: u8,
    /// How long each CiA 402 transition (and the mode change) may take.
    pub transition_timeout: Duration,
    /// Overall limit for shutdown -> switch on -> enable of all drives.
    pub enable_timeout: Duration,
    /// Bit rate for the bus-load check (bit/s).
    pub bitrate: u32,
    /// Largest worst-case bus load accepted (fraction).
    pub load_ceiling: f64,
}

impl NetworkConfig {
    /// Defaults (see [`NetworkConfig::new`]) for the drives of `axes`, in their order.
    pub fn from_axes(
        axes: &[crate::cia402::AxisConfig],
        cycle: Duration,
    ) -> Result<NetworkConfig, crate::canopen::FrameError> {
        let nodes = axes
            .iter()
            .map(|a| NodeId::new(a.node_id))
            .collect::<Result<_, _>>()?;
        Ok(NetworkConfig::new(nodes, cycle))
    }

    /// Defaults for `nodes` at `cycle`: drive heartbeat 100 ms watched with 300 ms, master
    /// heartbeat from node 127 every 100 ms watched by the drives with 500 ms, 2 s boot, 100 ms
    /// SDO (2 retries), 500 ms per transition, 3 s to enable everything, 1 Mbit/s, 80 % ceiling.
    pub fn new(nodes: Vec<NodeId>, cycle: Duration) -> NetworkConfig {
        NetworkConfig {
            nodes,
            cycle,
            drive_heartbeat: Duration::from_millis(100),
            heartbeat_timeout: Duration::from_millis(300),
            master_heartbeat: NodeId::new(127).ok().map(|node| MasterHeartbeat {
                node,
                period: Duration::from_millis(100),
                drive_timeout: Duration::from_millis(500),
            }),
            boot_timeout: Duration::from_secs(2),
            sdo_timeout: Duration::from_millis(100),
            sdo_retries: 2,
            transition_timeout: Duration::from_millis(500),
            enable_timeout: Duration::from_secs(3),
            bitrate: 1_000_000,
            load_ceiling: 0.8,
        }
    }
}
