//! Configuration of one drive network: which nodes, the cycle, heartbeat times, timeouts and the
//! bus budget; and the `[bus]` section of the robot description that sets them ([`BusConfig`]).

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::can::BusSpec;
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

/// `[bus]`: where the drives are and the bus budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BusConfig {
    /// `can0` on the bench, `vcan0` in HIL tests, `inproc` for the built-in simulator,
    /// `udp://239.74.163.2:43113` between processes without kernel CAN.
    pub interface: BusSpec,
    /// Bit rate of the physical bus, for the load check (bit/s).
    pub bitrate: u32,
    /// Largest worst-case bus load accepted (fraction of the bit rate).
    pub load_ceiling: f64,
    /// Heartbeat producer time written to every drive (ms).
    pub drive_heartbeat_ms: u64,
    /// How long a drive's heartbeat may be missing before it is lost (ms).
    pub heartbeat_timeout_ms: u64,
    /// How long to wait for every drive's boot-up after the NMT reset (ms).
    pub boot_timeout_ms: u64,
    /// How long enabling every drive may take (ms).
    pub enable_timeout_ms: u64,
    /// How long each SDO answer may take during bring-up (ms); a slow drive (or an emulated
    /// guest) needs more than the default.
    pub sdo_timeout_ms: u64,
    /// The drives' consumer time for the master's heartbeat (0x1016:1, ms): a drive that hears
    /// no master heartbeat this long faults (EMCY 0x8130). The master sends it every 100 ms.
    pub master_heartbeat_timeout_ms: u64,
}

impl Default for BusConfig {
    fn default() -> Self {
        BusConfig {
            interface: BusSpec::Inproc {
                name: "default".to_owned(),
            },
            bitrate: 1_000_000,
            load_ceiling: 0.8,
            drive_heartbeat_ms: 100,
            heartbeat_timeout_ms: 300,
            boot_timeout_ms: 3_000,
            enable_timeout_ms: 3_000,
            sdo_timeout_ms: 100,
            master_heartbeat_timeout_ms: 500,
        }
    }
}

/// How often the master sends its own heartbeat (ms), which the drives watch.
pub const MASTER_HEARTBEAT_PERIOD_MS: u64 = 100;

/// An integer in `min..=max`.
fn within(key: &str, v: u64, min: u64, max: u64, unit: &str) -> Result<(), String> {
    if (min..=max).contains(&v) {
        Ok(())
    } else {
        Err(format!("{key} must lie in {min}..={max} {unit}, got {v}"))
    }
}

impl BusConfig {
    /// Sets the timings and limits of `net` that `[bus]` configures.
    pub fn apply_to(&self, net: &mut NetworkConfig) {
        net.bitrate = self.bitrate;
        net.load_ceiling = self.load_ceiling;
        net.drive_heartbeat = Duration::from_millis(self.drive_heartbeat_ms);
        net.heartbeat_timeout = Duration::from_millis(self.heartbeat_timeout_ms);
        net.boot_timeout = Duration::from_millis(self.boot_timeout_ms);
        net.enable_timeout = Duration::from_millis(self.enable_timeout_ms);
        net.sdo_timeout = Duration::from_millis(self.sdo_timeout_ms);
        if let Some(master) = &mut net.master_heartbeat {
            master.period = Duration::from_millis(MASTER_HEARTBEAT_PERIOD_MS);
            master.drive_timeout = Duration::from_millis(self.master_heartbeat_timeout_ms);
        }
    }

    /// The rules of `[bus]`; the message starts with the key.
    pub fn validate(&self) -> Result<(), String> {
        // Classical CAN runs at most 1 Mbit/s; CAN FD data phases reach 8 Mbit/s.
        within(
            "bus.bitrate",
            u64::from(self.bitrate),
            10_000,
            8_000_000,
            "bit/s",
        )?;
        if !(self.load_ceiling > 0.0 && self.load_ceiling <= 1.0) {
            return Err(format!(
                "bus.load_ceiling must be in (0, 1], got {}",
                self.load_ceiling
            ));
        }
        // Heartbeat times go to 16-bit objects (0x1017, 0x1016) in ms.
        for (key, v) in [
            ("bus.drive_heartbeat_ms", self.drive_heartbeat_ms),
            ("bus.heartbeat_timeout_ms", self.heartbeat_timeout_ms),
        ] {
            within(key, v, 1, u64::from(u16::MAX), "ms")?;
        }
        for (key, v) in [
            ("bus.boot_timeout_ms", self.boot_timeout_ms),
            ("bus.enable_timeout_ms", self.enable_timeout_ms),
        ] {
            within(key, v, 1, 600_000, "ms")?;
        }
        within("bus.sdo_timeout_ms", self.sdo_timeout_ms, 10, 10_000, "ms")?;
        // More than two of the master's 100 ms heartbeat periods, and a 16-bit object.
        within(
            "bus.master_heartbeat_timeout_ms",
            self.master_heartbeat_timeout_ms,
            MASTER_HEARTBEAT_PERIOD_MS * 2 + 1,
            u64::from(u16::MAX),
            "ms",
        )?;
        if self.heartbeat_timeout_ms <= self.drive_heartbeat_ms {
            return Err(format!(
                "bus.heartbeat_timeout_ms ({}) must be longer than bus.drive_heartbeat_ms ({})",
                self.heartbeat_timeout_ms, self.drive_heartbeat_ms
            ));
        }
        Ok(())
    }
}
