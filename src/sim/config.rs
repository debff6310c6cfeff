//! Simulator configuration: the `[[axes]]` array (one simulated drive per axis) and the `[sim]`
//! table (drive behaviour and fault injection). Other top-level tables are ignored, so the same
//! file as the controller's can be passed.

use std::path::Path;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::canopen::emcy;
use crate::cia402::axis::{AxisConfig, AxisError};

/// Errors loading or checking the simulator configuration; each names the key.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimConfigError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    #[error("`sim.{key}` = {value} is invalid: {rule}")]
    Invalid {
        key: &'static str,
        value: String,
        rule: &'static str,
    },
    #[error("`axes`: node id {node_id} is used by two axes")]
    DuplicateNode { node_id: u8 },
    #[error("`sim.faults[{index}].node` = {node_id}: no axis has this node id")]
    FaultForUnknownNode { index: usize, node_id: u8 },
    #[error("fault spec {spec:?}: {problem} (expected NODE:KIND@SECONDS, KIND one of drive, heartbeat-stop, mute)")]
    FaultSpec { spec: String, problem: &'static str },
    #[error(transparent)]
    Axis(#[from] AxisError),
}

/// A file with `[[axes]]` and `[sim]`; unknown top-level tables are ignored.
#[derive(Debug, Clone, Default, Deserialize)]
pub struct SimFile {
    #[serde(default)]
    pub axes: Vec<AxisConfig>,
    #[serde(default)]
    pub sim: SimSettings,
}

/// What to inject into one node.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FaultKind {
    /// The drive faults (EMCY with `code`, fault reaction, fault state).
    Drive,
    /// The heartbeat producer stops; everything else goes on.
    HeartbeatStop,
    /// The node stops answering altogether (as if unplugged).
    Mute,
}

/// One scheduled fault (`[[sim.faults]]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultSpec {
    pub node: u8,
    pub kind: FaultKind,
    /// Seconds after the simulator started.
    pub at_s: f64,
    /// EMCY error code of a drive fault (default 0x2310, continuous over-current).
    #[serde(default)]
    pub code: Option<u16>,
}

impl FaultSpec {
    /// Parse `NODE:KIND@SECONDS` (e.g. `3:drive@1.5`, `2:heartbeat-stop@4`, `5:mute@2`).
    pub fn parse(spec: &str) -> Result<FaultSpec, SimConfigError> {
        let err = |problem| SimConfigError::FaultSpec {
            spec: spec.to_owned(),
            problem,
        };
        let (node, rest) = spec.split_once(':').ok_or_else(|| err("missing ':'"))?;
        let (kind, at) = rest.split_once('@').ok_or_else(|| err("missing '@'"))?;
        let node: u8 = node
            .trim()
            .parse()
            .map_err(|_| err("node is not a number"))?;
        let kind = match kind.trim() {
            "drive" => FaultKind::Drive,
            "heartbeat-stop" | "heartbeat_stop" => FaultKind::HeartbeatStop,
            "mute" => FaultKind::Mute,
            _ => return Err(err("unknown kind")),
        };
        let at_s: f64 = at.trim().parse().map_err(|_| err("time is not a number"))?;
        if !(at_s.is_finite() && (0.0..=1e6).contains(&at_s)) {
            return Err(err("time must be within 0-1000000 s"));
        }
        Ok(FaultSpec {
            node,
            kind,
            at_s,
            code: None,
        })
    }
}

/// The `[sim]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimSettings {
    /// Device name (0x1008).
    pub device_name: String,
    /// Heartbeat producer time at power-on (0x1017), ms; the master may change it.
    pub heartbeat_ms: u16,
    /// Lag of measured behind demand position (first-order time constant), ms.
    pub lag_ms: f64,
    /// Following-error window at power-on (0x6065), counts.
    pub following_error_window_counts: u32,
    /// Following-error time-out at power-on (0x6066), ms.
    pub following_error_timeout_ms: u16,
    /// Where the home switch is, counts from the power-on position (switch homing methods).
    pub home_switch_counts: i32,
    /// Integration step of the motion model, µs.
    pub step_us: u32,
    /// Probability that a frame (in or out) is lost, 0 to 1.
    pub drop_rate: f64,
    /// Seed of the frame-drop generator (deterministic per node: seed and node id).
    pub seed: u64,
    /// Delay before SDO responses and TPDOs go out, ms.
    pub response_delay_ms: f64,
    /// Scheduled faults.
    pub faults: Vec<FaultSpec>,
}

impl Default for SimSettings {
    fn default() -> Self {
        SimSettings {
            device_name: "cannula-sim CiA 402 stage drive".to_owned(),
            heartbeat_ms: 100,
            lag_ms: 2.0,
            following_error_window_counts: 5_000,
            following_error_timeout_ms: 10,
            home_switch_counts: -2_000,
            step_us: 250,
            drop_rate: 0.0,
            seed: 1,
            response_delay_ms: 0.0,
            faults: Vec::new(),
        }
    }
}

impl SimSettings {
    pub fn validate(&self) -> Result<(), SimConfigError> {
        let bad = |key, value: &dyn std::fmt::Display, rule| SimConfigError::Invalid {
            key,
            value: value.to_string(),
            rule,
        };
        // Upper bounds keep every value inside what a `Duration` and a bench drive can mean.
        if !(self.lag_ms.is_finite() && (0.0..=10_000.0).contains(&self.lag_ms)) {
            return Err(bad("lag_ms", &self.lag_ms, "must be within 0-10000 ms"));
        }
        if !(10..=10_000).contains(&self.step_us) {
            return Err(bad("step_us", &self.step_us, "must be within 10-10000 µs"));
        }
        if !(self.drop_rate.is_finite() && (0.0..=1.0).contains(&self.drop_rate)) {
            return Err(bad("drop_rate", &self.drop_rate, "must be within 0-1"));
        }
        if !(self.response_delay_ms.is_finite()
            && (0.0..=10_000.0).contains(&self.response_delay_ms))
        {
            return Err(bad(
                "response_delay_ms",
                &self.response_delay_ms,
                "must be within 0-10000 ms",
            ));
        }
        if self.device_name.len() > 255 {
            return Err(bad(
                "device_name",
                &self.device_name.len(),
                "must be at most 255 bytes",
            ));
        }
        for f in &self.faults {
            if !(f.at_s.is_finite() && (0.0..=1e6).contains(&f.at_s)) {
                return Err(bad("faults.at_s", &f.at_s, "must be within 0-1000000 s"));
            }
        }
        Ok(())
    }
}

/// Everything one simulated node needs.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeConfig {
    pub axis: AxisConfig,
    pub device_name: String,
    pub heartbeat_ms: u16,
    pub lag: Duration,
    pub following_error_window: u32,
    pub following_error_timeout_ms: u16,
    pub home_switch_counts: i32,
    pub step: Duration,
    pub faults: NodeFaults,
}

/// Fault injection for one node; tests may change it at any time through
/// [`super::SimNode::faults_mut`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct NodeFaults {
    /// Time after start at which the drive faults, with the EMCY code.
    pub drive_fault_at: Option<(Duration, u16)>,
    /// Time after start at which the heartbeat stops.
    pub heartbeat_stop_at: Option<Duration>,
    /// Time after start at which the node goes silent.
    pub mute_at: Option<Duration>,
    /// Probability that a frame is lost (both directions).
    pub drop_rate: f64,
    pub seed: u64,
    /// Delay on SDO responses and TPDOs.
    pub response_delay: Duration,
}

impl NodeConfig {
    /// A node for `axis` with default settings and no faults.
    pub fn new(axis: AxisConfig) -> NodeConfig {
        SimSettings::default().node(axis)
    }
}

impl SimSettings {
    /// The node configuration for `axis` under these settings (faults for its node included).
    pub fn node(&self, axis: AxisConfig) -> NodeConfig {
        let mut faults = NodeFaults {
            drop_rate: self.drop_rate,
            seed: self.seed,
            response_delay: Duration::from_secs_f64(self.response_delay_ms / 1000.0),
            ..NodeFaults::default()
        };
        for f in self.faults.iter().filter(|f| f.node == axis.node_id) {
            let at = Duration::from_secs_f64(f.at_s);
            match f.kind {
                FaultKind::Drive => {
                    faults.drive_fault_at =
                        Some((at, f.code.unwrap_or(emcy::code::CONTINUOUS_OVER_CURRENT)))
                }
                FaultKind::HeartbeatStop => faults.heartbeat_stop_at = Some(at),
                FaultKind::Mute => faults.mute_at = Some(at),
            }
        }
        NodeConfig {
            device_name: self.device_name.clone(),
            heartbeat_ms: self.heartbeat_ms,
            lag: Duration::from_secs_f64(self.lag_ms / 1000.0),
            following_error_window: self.following_error_window_counts,
            following_error_timeout_ms: self.following_error_timeout_ms,
            home_switch_counts: self.home_switch_counts,
            step: Duration::from_micros(u64::from(self.step_us)),
            faults,
            axis,
        }
    }
}

/// The bench's six axes: nodes 1-3 extend tubes 1-3 (linear), nodes 4-6 rotate them.
pub fn default_axes() -> Vec<AxisConfig> {
    let mut axes = Vec::with_capacity(6);
    for tube in 1..=3u8 {
        let mut axis = AxisConfig::linear(
            tube,
            &format!("tube{tube}_extension"),
            1_000.0,
            -200.0,
            50.0,
        );
        axis.tube = Some(tube);
        axes.push(axis);
    }
    for tube in 1..=3u8 {
        let mut axis = AxisConfig::rotary(
            tube + 3,
            &format!("tube{tube}_rotation"),
            16_384.0,
            -4.0 * std::f64::consts::PI,
            4.0 * std::f64::consts::PI,
        );
        axis.tube = Some(tube);
        axes.push(axis);
    }
    axes
}

impl SimFile {
    /// Parse a TOML text (`path` only names it in errors).
    pub fn parse(text: &str, path: &str) -> Result<SimFile, SimConfigError> {
        toml::from_str(text).map_err(|e| SimConfigError::Parse {
            path: path.to_owned(),
            message: e.to_string(),
        })
    }

    pub fn load(path: &Path) -> Result<SimFile, SimConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| SimConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        SimFile::parse(&text, &path.display().to_string())
    }

    /// One node configuration per axis (the six default axes when the file has none), checked.
    pub fn nodes(&self) -> Result<Vec<NodeConfig>, SimConfigError> {
        self.sim.validate()?;
        let axes = if self.axes.is_empty() {
            default_axes()
        } else {
            self.axes.clone()
        };
        for (i, a) in axes.iter().enumerate() {
            if axes[..i].iter().any(|b| b.node_id == a.node_id) {
                return Err(SimConfigError::DuplicateNode { node_id: a.node_id });
            }
        }
        for (index, f) in self.sim.faults.iter().enumerate() {
            if !axes.iter().any(|a| a.node_id == f.node) {
                return Err(SimConfigError::FaultForUnknownNode {
                    index,
                    node_id: f.node,
                });
            }
        }
        Ok(axes.into_iter().map(|a| self.sim.node(a)).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_file_gives_six_default_axes() {
        let f = SimFile::parse("[controller]\nrate_hz = 500\n", "x.toml").unwrap();
        let nodes = f.nodes().unwrap();
        assert_eq!(nodes.len(), 6);
        let ids: Vec<u8> = nodes.iter().map(|n| n.axis.node_id).collect();
        assert_eq!(ids, [1, 2, 3, 4, 5, 6]);
        assert_eq!(nodes[0].axis.kind, crate::cia402::axis::AxisKind::Linear);
        assert_eq!(nodes[5].axis.kind, crate::cia402::axis::AxisKind::Rotary);
    }

    #[test]
    fn faults_from_the_file_reach_their_node() {
        let f = SimFile::parse(
            r#"
            [sim]
            drop_rate = 0.01
            [[sim.faults]]
            node = 3
            kind = "drive"
            at_s = 1.5
            code = 0x4310
            [[sim.faults]]
            node = 2
            kind = "heartbeat_stop"
            at_s = 2
            "#,
            "x.toml",
        )
        .unwrap();
        let nodes = f.nodes().unwrap();
        assert_eq!(
            nodes[2].faults.drive_fault_at,
            Some((Duration::from_millis(1500), 0x4310))
        );
        assert_eq!(
            nodes[1].faults.heartbeat_stop_at,
            Some(Duration::from_secs(2))
        );
        assert_eq!(nodes[0].faults.drive_fault_at, None);
        assert_eq!(nodes[0].faults.drop_rate, 0.01);
    }

    #[test]
    fn errors_name_the_key() {
        let e = SimFile::parse("[sim]\nlag = 3\n", "x.toml").unwrap_err();
        assert!(e.to_string().contains("lag"), "{e}");
        let f = SimFile::parse("[sim]\ndrop_rate = 2.0\n", "x.toml").unwrap();
        let e = f.nodes().unwrap_err().to_string();
        assert!(e.contains("sim.drop_rate"), "{e}");
        let f = SimFile::parse(
            "[[sim.faults]]\nnode = 9\nkind = \"mute\"\nat_s = 1\n",
            "x.toml",
        )
        .unwrap();
        let e = f.nodes().unwrap_err().to_string();
        assert!(e.contains("sim.faults[0].node"), "{e}");
    }

    #[test]
    fn fault_spec_strings() {
        let f = FaultSpec::parse("3:drive@1.5").unwrap();
        assert_eq!((f.node, f.kind, f.at_s), (3, FaultKind::Drive, 1.5));
        assert_eq!(
            FaultSpec::parse("2:heartbeat-stop@4").unwrap().kind,
            FaultKind::HeartbeatStop
        );
        assert!(FaultSpec::parse("2:explode@4").is_err());
        assert!(FaultSpec::parse("x:mute@4").is_err());
        assert!(FaultSpec::parse("2:mute@-1").is_err());
    }
}
