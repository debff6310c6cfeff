//! The robot description, read from TOML and validated.
//!
//! Every physical key carries its unit in its name (`outer_diameter_mm`, `youngs_modulus_gpa`,
//! ...). Loading checks every rule the kinematics relies on and names the key path and the rule
//! in the error (`tubes[1].outer_diameter_mm: ...`). A pre-curvature above eq. 3's bound is only
//! a warning here (a real tube may already be bent that far); `cannula kin check` fails on it.
//!
//! `Config` only aggregates: each section, with its defaults and its rules, lives in the module
//! that uses it (`[[tubes]]` and `[model]` in [`crate::kinematics::config`], `[bus]` in
//! [`crate::drives`], `[control]` and `[recording]` in [`crate::control::config`], ...), and
//! [`Config::validate`] calls each one's validation plus the rules that span sections. Nothing
//! below this module imports it.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::kinematics::config::{
    validate_model, validate_tubes, InvalidKey, MODEL_KEYS, TUBE_KEYS,
};
// Re-exported: the tube sections are part of the description's public shape.
pub use crate::kinematics::config::{
    ModelConfig, TubeConfig, Warning, MAX_TUBE_LENGTH_MM, MIN_STRAIGHT_LENGTH_MM,
};
use crate::kinematics::{KinError, Model};

/// The whole robot description.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// The tubes, innermost (longest) first.
    pub tubes: Vec<TubeConfig>,
    /// Solver settings of the kinematic model.
    #[serde(default)]
    pub model: ModelConfig,
    /// The IK's joint metric and secondary objectives (redundancy resolution).
    #[serde(default)]
    pub ik: crate::kinematics::IkConfig,
    /// The CAN bus of the drives.
    #[serde(default)]
    pub bus: crate::drives::BusConfig,
    /// The motor stages: one linear (extension) and one rotary (rotation) axis per tube.
    #[serde(default)]
    pub axes: Vec<crate::cia402::AxisConfig>,
    /// The control loop and its motions.
    #[serde(default)]
    pub control: crate::control::config::ControlConfig,
    /// The margins of the safe set.
    #[serde(default)]
    pub safety: crate::control::safety::SafetyConfig,
    /// The operator interface.
    #[serde(default)]
    pub server: crate::server::ServerConfig,
    /// MCAP recording of every run.
    #[serde(default)]
    pub recording: crate::control::config::RecordingConfig,
    /// The simulated drives (`cannula run --sim`, `cannula sim`).
    #[serde(default)]
    pub sim: crate::sim::config::SimSettings,
}

/// Why a configuration was rejected.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("config is not valid TOML for this schema: {message}")]
    Parse { message: String },
    #[error("unknown key `{key}`: {hint}")]
    UnknownKey { key: String, hint: String },
    #[error("`{key}`: {rule}")]
    Invalid { key: String, rule: String },
}

impl From<InvalidKey> for ConfigError {
    fn from(InvalidKey { key, rule }: InvalidKey) -> Self {
        ConfigError::Invalid { key, rule }
    }
}

// Here rather than in `kinematics`, which knows only its own sections and not the whole file.
impl Model {
    /// The model of a loaded configuration, with its `[ik]` metric and objectives.
    pub fn from_config(config: &Config) -> Result<Model, KinError> {
        let n = config.tubes.len();
        config.ik.validate(n).map_err(KinError::Config)?;
        Model::new(&config.tubes, config.model)?.with_redundancy(config.ik.redundancy(n))
    }

    /// The bench design of `config/default.toml`, for unit tests.
    #[cfg(test)]
    pub(crate) fn bench_for_tests() -> Model {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/config/default.toml");
        let (config, _) = Config::load(path).expect("config/default.toml loads");
        Model::from_config(&config).expect("config/default.toml's model builds")
    }
}

impl Config {
    /// Reads and validates a TOML file.
    pub fn load(path: impl AsRef<Path>) -> Result<(Config, Vec<Warning>), ConfigError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text)
    }

    /// Parses and validates TOML text.
    pub fn from_toml_str(text: &str) -> Result<(Config, Vec<Warning>), ConfigError> {
        let value: toml::Table = toml::from_str(text).map_err(|e| ConfigError::Parse {
            message: e.to_string(),
        })?;
        check_known_keys(&value)?;
        let config: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            message: e.to_string(),
        })?;
        let warnings = config.validate()?;
        Ok((config, warnings))
    }

    /// Checks every section; returns the warnings of a usable configuration.
    pub fn validate(&self) -> Result<Vec<Warning>, ConfigError> {
        let mut warnings = validate_tubes(&self.tubes)?;
        warnings.extend(validate_model(&self.model)?);
        let section = |r: Result<(), String>| {
            r.map_err(|rule| {
                // The section validators start their message with the key: keep it once.
                let key = rule.split_whitespace().next().unwrap_or("").to_owned();
                let rest = rule[key.len()..].trim_start().to_owned();
                invalid(key, rest)
            })
        };
        section(self.ik.validate(self.tubes.len()))?;
        section(self.bus.validate())?;
        section(self.control.validate(self.tubes.len()))?;
        if self.control.max_stall_ms >= self.bus.master_heartbeat_timeout_ms as f64 {
            // The drives would have faulted on the missing master heartbeat first.
            return Err(invalid(
                "control.max_stall_ms".into(),
                format!(
                    "must be below bus.master_heartbeat_timeout_ms ({} ms), got {}",
                    self.bus.master_heartbeat_timeout_ms, self.control.max_stall_ms
                ),
            ));
        }
        if self.control.max_stall_ms >= self.bus.heartbeat_timeout_ms as f64 {
            // A longer stall is first seen as every drive's heartbeat lost.
            return Err(invalid(
                "control.max_stall_ms".into(),
                format!(
                    "must be below bus.heartbeat_timeout_ms ({} ms), got {}",
                    self.bus.heartbeat_timeout_ms, self.control.max_stall_ms
                ),
            ));
        }
        section(self.safety.validate())?;
        validate_axes(&self.axes, self.tubes.len())?;
        if let Err(e) = self.server.validate() {
            return Err(invalid("server".into(), e.to_string()));
        }
        // `[sim]` is only used by `--sim`, but a bad value must not wait for that run to panic.
        if let Err(e) = self.sim.validate() {
            let key = match &e {
                crate::sim::config::SimConfigError::Invalid { key, .. } => format!("sim.{key}"),
                _ => "sim".into(),
            };
            return Err(invalid(key, e.to_string()));
        }
        Ok(warnings)
    }

    /// The stages in loop order (extensions of tubes 1..n, then rotations of tubes 1..n);
    /// `None` when the file has no `[[axes]]` (the kinematics alone needs none).
    pub fn axes_in_loop_order(&self) -> Option<Vec<crate::cia402::AxisConfig>> {
        use crate::cia402::AxisKind;
        if self.axes.is_empty() {
            return None;
        }
        let n = self.tubes.len();
        let mut out = Vec::with_capacity(2 * n);
        for kind in [AxisKind::Linear, AxisKind::Rotary] {
            for tube in 1..=n {
                let axis = self
                    .axes
                    .iter()
                    .find(|a| a.kind == kind && a.tube == Some(tube as u8))?;
                out.push(axis.clone());
            }
        }
        Some(out)
    }
}

/// The rules of `[[axes]]`: when present, each tube has exactly one linear and one rotary stage,
/// each stage names its tube, and node ids are unique.
pub fn validate_axes(
    axes: &[crate::cia402::AxisConfig],
    tube_count: usize,
) -> Result<(), ConfigError> {
    use crate::cia402::AxisKind;
    if axes.is_empty() {
        return Ok(());
    }
    for (i, a) in axes.iter().enumerate() {
        let Some(tube) = a.tube else {
            return Err(invalid(
                format!("axes[{i}].tube"),
                format!(
                    "stage `{}` must name the tube it drives (1 = innermost)",
                    a.name
                ),
            ));
        };
        if tube == 0 || tube as usize > tube_count {
            return Err(invalid(
                format!("axes[{i}].tube"),
                format!("must be between 1 and {tube_count}, got {tube}"),
            ));
        }
        // The drive works in 32-bit counts: travel, speed and acceleration must fit.
        for (what, value) in [("min", a.min), ("max", a.max)] {
            if a.to_counts(value).is_err() {
                return Err(invalid(
                    format!("axes[{i}].{what}_{}", a.kind.unit()),
                    format!(
                        "{value} {} is beyond the drive's 32-bit position range at {} counts/{}",
                        a.kind.unit(),
                        a.counts_per_unit,
                        a.kind.unit()
                    ),
                ));
            }
        }
        let (velocity, acceleration) = a.count_rate_limits();
        for (what, counts, unit) in [
            ("max_velocity", velocity, "s"),
            ("max_acceleration", acceleration, "s2"),
        ] {
            if counts > f64::from(i32::MAX) {
                return Err(invalid(
                    format!("axes[{i}].{what}_{}_{unit}", a.kind.unit()),
                    format!(
                        "is {counts:e} counts per second, beyond the drive's 32-bit range \
                         (at most {})",
                        i32::MAX
                    ),
                ));
            }
        }
        if let Some(j) = axes[..i].iter().position(|b| b.node_id == a.node_id) {
            return Err(invalid(
                format!("axes[{i}].node_id"),
                format!("node {} is already used by axes[{j}]", a.node_id),
            ));
        }
        if let Some(j) = axes[..i]
            .iter()
            .position(|b| b.tube == a.tube && b.kind == a.kind)
        {
            let what = match a.kind {
                AxisKind::Linear => "linear (extension)",
                AxisKind::Rotary => "rotary (rotation)",
            };
            return Err(invalid(
                format!("axes[{i}].tube"),
                format!("tube {tube} already has a {what} stage in axes[{j}]"),
            ));
        }
    }
    for tube in 1..=tube_count as u8 {
        for kind in [AxisKind::Linear, AxisKind::Rotary] {
            if !axes.iter().any(|a| a.tube == Some(tube) && a.kind == kind) {
                let what = match kind {
                    AxisKind::Linear => "linear (extension)",
                    AxisKind::Rotary => "rotary (rotation)",
                };
                return Err(invalid(
                    "axes".into(),
                    format!("tube {tube} has no {what} stage"),
                ));
            }
        }
    }
    Ok(())
}

/// Unknown keys in `[[tubes]]` and `[model]` get a hint about units before serde sees them.
fn check_known_keys(root: &toml::Table) -> Result<(), ConfigError> {
    if let Some(toml::Value::Array(tubes)) = root.get("tubes") {
        for (i, tube) in tubes.iter().enumerate() {
            if let toml::Value::Table(t) = tube {
                for key in t.keys() {
                    if !TUBE_KEYS.contains(&key.as_str()) {
                        return Err(unknown_key(format!("tubes[{i}].{key}"), key, TUBE_KEYS));
                    }
                }
            }
        }
    }
    if let Some(toml::Value::Table(t)) = root.get("model") {
        for key in t.keys() {
            if !MODEL_KEYS.contains(&key.as_str()) {
                return Err(unknown_key(format!("model.{key}"), key, MODEL_KEYS));
            }
        }
    }
    Ok(())
}

fn unknown_key(path: String, key: &str, known: &[&str]) -> ConfigError {
    let with_unit = known
        .iter()
        .find(|k| k.len() > key.len() && k.starts_with(key) && k[key.len()..].starts_with('_'));
    let hint = match with_unit {
        Some(k) => {
            let what = if k.ends_with("_mm") {
                "lengths need a unit"
            } else {
                "keys carry their unit"
            };
            format!("{what}: {k}")
        }
        None => format!("expected one of {}", known.join(", ")),
    };
    ConfigError::UnknownKey { key: path, hint }
}

fn invalid(key: String, rule: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key,
        rule: rule.into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TWO: &str = r#"
[[tubes]]
outer_diameter_mm = 1.778
inner_diameter_mm = 0.0
straight_length_mm = 49.0
curved_length_mm = 27.5
precurvature_per_mm = 0.0157
youngs_modulus_gpa = 60.0
poisson_ratio = 0.33
strain_limit = 0.08
extension_min_mm = -76.5
extension_max_mm = 0.0

[[tubes]]
outer_diameter_mm = 2.39
inner_diameter_mm = 2.01
straight_length_mm = 16.0
curved_length_mm = 27.5
precurvature_per_mm = 0.0263
youngs_modulus_gpa = 60.0
poisson_ratio = 0.33
strain_limit = 0.08
extension_min_mm = -43.5
extension_max_mm = 0.0
"#;

    #[test]
    fn loads_a_valid_description() {
        let (c, w) = Config::from_toml_str(TWO).unwrap();
        assert_eq!(c.tubes.len(), 2);
        assert!(w.is_empty(), "{w:?}");
        assert_eq!(c.model, ModelConfig::default());
    }

    #[test]
    fn the_stall_limit_is_validated_with_its_key_and_range() {
        let with = |v: &str| format!("{TWO}\n[control]\nmax_stall_ms = {v}\n");
        let (c, _) = Config::from_toml_str(TWO).unwrap();
        assert_eq!(c.control.max_stall_ms, 100.0);
        let (c, _) = Config::from_toml_str(&with("2.0")).unwrap();
        assert_eq!(
            c.control.max_stall_ms, 2.0,
            "one period at 500 Hz is allowed"
        );
        for bad in [
            "nan", "inf", "-inf", "1e308", "1e-300", "0.0", "-5.0", "1.9", "500.0",
        ] {
            let msg = Config::from_toml_str(&with(bad)).unwrap_err().to_string();
            assert!(
                msg.contains("control.max_stall_ms") && msg.contains("one period"),
                "{bad}: {msg}"
            );
        }
        // Below the 500 ms ceiling but not below the master's watch of the drives' heartbeats.
        let msg = Config::from_toml_str(&with("300.0"))
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("control.max_stall_ms") && msg.contains("bus.heartbeat_timeout_ms"),
            "{msg}"
        );
        let text =
            format!("{TWO}\n[bus]\nheartbeat_timeout_ms = 400\n[control]\nmax_stall_ms = 300.0\n");
        assert!(Config::from_toml_str(&text).is_ok());
        let msg = Config::from_toml_str("[control]\nmax_stall_ms = \"fast\"\n")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("max_stall_ms"), "{msg}");
    }

    #[test]
    fn sdo_and_master_heartbeat_timeouts_are_validated_with_key_and_range() {
        let bus = |k: &str, v: &str| format!("{TWO}\n[bus]\n{k} = {v}\n");
        let (c, _) = Config::from_toml_str(TWO).unwrap();
        assert_eq!(
            (c.bus.sdo_timeout_ms, c.bus.master_heartbeat_timeout_ms),
            (100, 500)
        );
        let (c, _) = Config::from_toml_str(&bus("sdo_timeout_ms", "750")).unwrap();
        assert_eq!(c.bus.sdo_timeout_ms, 750);
        for (key, bad) in [
            ("sdo_timeout_ms", "0"),
            ("sdo_timeout_ms", "9"),
            ("sdo_timeout_ms", "10001"),
            ("master_heartbeat_timeout_ms", "200"),
            ("master_heartbeat_timeout_ms", "65536"),
        ] {
            let msg = Config::from_toml_str(&bus(key, bad))
                .unwrap_err()
                .to_string();
            assert!(
                msg.contains(&format!("bus.{key}")) && msg.contains("..="),
                "{key} = {bad}: {msg}"
            );
        }
        for (key, bad) in [
            ("sdo_timeout_ms", "-1"),
            ("sdo_timeout_ms", "1e308"),
            ("master_heartbeat_timeout_ms", "\"long\""),
        ] {
            let msg = Config::from_toml_str(&bus(key, bad))
                .unwrap_err()
                .to_string();
            assert!(msg.contains(key), "{key} = {bad}: {msg}");
        }
        // A stall limit the drives' watch of the master would beat.
        let text = format!(
            "{TWO}\n[bus]\nheartbeat_timeout_ms = 1000\nmaster_heartbeat_timeout_ms = 300\n\
             [control]\nmax_stall_ms = 300.0\n"
        );
        let msg = Config::from_toml_str(&text).unwrap_err().to_string();
        assert!(
            msg.contains("control.max_stall_ms") && msg.contains("bus.master_heartbeat_timeout_ms"),
            "{msg}"
        );
    }

    #[test]
    fn unit_less_key_gets_a_hint() {
        let text = TWO.replacen("outer_diameter_mm = 2.39", "outer_diameter = 2.39", 1);
        let e = Config::from_toml_str(&text).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("tubes[1].outer_diameter"), "{msg}");
        assert!(
            msg.contains("lengths need a unit: outer_diameter_mm"),
            "{msg}"
        );
    }

    #[test]
    fn feasibility_needs_consistent_travel() {
        // Inner tube can only be retracted far behind while the outer tube stays forward.
        let text = TWO.replacen("extension_max_mm = 0.0", "extension_max_mm = -70.0", 1);
        let text = text.replacen("extension_min_mm = -43.5", "extension_min_mm = -5.0", 1);
        let e = Config::from_toml_str(&text).unwrap_err();
        assert!(e.to_string().contains("no feasible configuration"), "{e}");
    }
}
