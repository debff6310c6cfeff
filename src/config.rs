//! The robot description, read from TOML and validated.
//!
//! Every physical key carries its unit in its name (`outer_diameter_mm`, `youngs_modulus_gpa`,
//! ...). Loading checks every rule the kinematics relies on and names the key path and the rule
//! in the error (`tubes[1].outer_diameter_mm: ...`). A pre-curvature above eq. 3's bound is only
//! a warning here (a real tube may already be bent that far); `cannula kin check` fails on it.
//!
//! `Config` is a plain struct: other sections (`[bus]`, `[[axes]]`, ...) are added as fields, each
//! with its own `validate_*` function called from [`Config::validate`].

use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::kinematics::safety::straightening_curvature_bound;
use crate::kinematics::MAX_TUBES;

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
    pub bus: crate::control::config::BusConfig,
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

/// One pre-curved tube (or solid wire, `inner_diameter_mm = 0`) and its extension stage limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TubeConfig {
    /// Optional label used in messages and tables.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    pub outer_diameter_mm: f64,
    pub inner_diameter_mm: f64,
    /// Straight transmission length, from the stage to the start of the curved part.
    pub straight_length_mm: f64,
    /// Length of the pre-curved distal part.
    pub curved_length_mm: f64,
    /// Constant pre-curvature of the curved part (1/mm, 0 for a straight tube).
    pub precurvature_per_mm: f64,
    pub youngs_modulus_gpa: f64,
    pub poisson_ratio: f64,
    /// Recoverable strain of the material (nitinol: about 0.08).
    pub strain_limit: f64,
    /// Extension travel: the tube base position `beta` (mm, `<= 0`, front plate at 0).
    pub extension_min_mm: f64,
    pub extension_max_mm: f64,
}

/// Solver settings (`[model]`); every key has a default.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Newton stops when the largest angle step is below this (rad).
    pub equilibrium_tolerance_rad: f64,
    /// Newton gives up (an error) after this many iterations.
    pub equilibrium_max_iterations: u32,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            equilibrium_tolerance_rad: 1e-11,
            equilibrium_max_iterations: 60,
        }
    }
}

const TUBE_KEYS: &[&str] = &[
    "name",
    "outer_diameter_mm",
    "inner_diameter_mm",
    "straight_length_mm",
    "curved_length_mm",
    "precurvature_per_mm",
    "youngs_modulus_gpa",
    "poisson_ratio",
    "strain_limit",
    "extension_min_mm",
    "extension_max_mm",
];

/// Longest tube (straight or curved part) the model accepts (mm).
pub const MAX_TUBE_LENGTH_MM: f64 = 2_000.0;

const MODEL_KEYS: &[&str] = &["equilibrium_tolerance_rad", "equilibrium_max_iterations"];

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

/// A rule that a loaded configuration breaks without being unusable.
#[derive(Debug, Clone, PartialEq)]
pub struct Warning {
    pub key: String,
    pub message: String,
}

impl fmt::Display for Warning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "`{}`: {}", self.key, self.message)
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

/// A number for a message: plain when it reads well, else in exponent form (1e300).
fn short(v: f64) -> String {
    if v == 0.0 || (1e-4..1e9).contains(&v.abs()) {
        v.to_string()
    } else {
        format!("{v:e}")
    }
}

fn invalid(key: String, rule: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key,
        rule: rule.into(),
    }
}

fn require(
    ok: bool,
    key: impl FnOnce() -> String,
    rule: impl FnOnce() -> String,
) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(invalid(key(), rule()))
    }
}

/// The rules of the `[[tubes]]` section: counts, sizes within physical ranges (every tube
/// first, so that a nesting message never quotes an absurd neighbour), nesting, a feasible
/// travel set.
pub fn validate_tubes(tubes: &[TubeConfig]) -> Result<Vec<Warning>, ConfigError> {
    let mut warnings = Vec::new();
    if tubes.is_empty() || tubes.len() > MAX_TUBES {
        return Err(invalid(
            "tubes".into(),
            format!(
                "between 1 and {MAX_TUBES} tubes are needed, found {}",
                tubes.len()
            ),
        ));
    }
    for (i, t) in tubes.iter().enumerate() {
        let key = |k: &str| format!("tubes[{i}].{k}");
        let fields = [
            ("outer_diameter_mm", t.outer_diameter_mm),
            ("inner_diameter_mm", t.inner_diameter_mm),
            ("straight_length_mm", t.straight_length_mm),
            ("curved_length_mm", t.curved_length_mm),
            ("precurvature_per_mm", t.precurvature_per_mm),
            ("youngs_modulus_gpa", t.youngs_modulus_gpa),
            ("poisson_ratio", t.poisson_ratio),
            ("strain_limit", t.strain_limit),
            ("extension_min_mm", t.extension_min_mm),
            ("extension_max_mm", t.extension_max_mm),
        ];
        for (k, v) in fields {
            require(
                v.is_finite(),
                || key(k),
                || format!("must be a finite number, got {v}"),
            )?;
        }
        let positive = [
            ("outer_diameter_mm", t.outer_diameter_mm),
            ("straight_length_mm", t.straight_length_mm),
            ("youngs_modulus_gpa", t.youngs_modulus_gpa),
            ("strain_limit", t.strain_limit),
        ];
        for (k, v) in positive {
            require(v > 0.0, || key(k), || format!("must be > 0, got {v}"))?;
        }
        let non_negative = [
            ("inner_diameter_mm", t.inner_diameter_mm),
            ("curved_length_mm", t.curved_length_mm),
            ("precurvature_per_mm", t.precurvature_per_mm),
        ];
        for (k, v) in non_negative {
            require(v >= 0.0, || key(k), || format!("must be >= 0, got {v}"))?;
        }
        // Physical ranges: beyond them the number is a typo, and the model (backbone sampling,
        // recording) would work on it as if it were a real tube.
        let ranges = [
            ("outer_diameter_mm", t.outer_diameter_mm, 50.0, "mm"),
            (
                "straight_length_mm",
                t.straight_length_mm,
                MAX_TUBE_LENGTH_MM,
                "mm",
            ),
            (
                "curved_length_mm",
                t.curved_length_mm,
                MAX_TUBE_LENGTH_MM,
                "mm",
            ),
            ("precurvature_per_mm", t.precurvature_per_mm, 1.0, "/mm"),
            ("youngs_modulus_gpa", t.youngs_modulus_gpa, 1_000.0, "GPa"),
        ];
        for (k, v, max, unit) in ranges {
            require(
                v <= max,
                || key(k),
                || format!("must be at most {max} {unit}, got {}", short(v)),
            )?;
        }
        // Lower bounds: a vanishing section or modulus makes the stiffness ratios NaN.
        let floors = [
            ("outer_diameter_mm", t.outer_diameter_mm, 0.05, "mm"),
            ("youngs_modulus_gpa", t.youngs_modulus_gpa, 1.0, "GPa"),
            ("strain_limit", t.strain_limit, 1e-4, ""),
        ];
        // A curvature of 1e-308 has a radius that overflows: straight (0) or at least 1e-6.
        require(
            t.precurvature_per_mm == 0.0 || t.precurvature_per_mm >= 1e-6,
            || key("precurvature_per_mm"),
            || {
                format!(
                    "must be 0 (straight) or at least 1e-6 /mm, got {}",
                    short(t.precurvature_per_mm)
                )
            },
        )?;
        for (k, v, min, unit) in floors {
            require(
                v >= min,
                || key(k),
                || format!("must be at least {min} {unit}, got {}", short(v)),
            )?;
        }
        require(
            t.extension_min_mm >= -MAX_TUBE_LENGTH_MM,
            || key("extension_min_mm"),
            || {
                format!(
                    "must be at least -{MAX_TUBE_LENGTH_MM} mm, got {}",
                    t.extension_min_mm
                )
            },
        )?;
    }
    for (i, t) in tubes.iter().enumerate() {
        let key = |k: &str| format!("tubes[{i}].{k}");
        require(
            t.inner_diameter_mm < t.outer_diameter_mm,
            || key("inner_diameter_mm"),
            || {
                format!(
                    "must be smaller than outer_diameter_mm ({} >= {})",
                    t.inner_diameter_mm, t.outer_diameter_mm
                )
            },
        )?;
        require(
            t.poisson_ratio > -1.0 && t.poisson_ratio < 0.5,
            || key("poisson_ratio"),
            || format!("must lie in (-1, 0.5), got {}", t.poisson_ratio),
        )?;
        require(
            t.strain_limit < 0.2,
            || key("strain_limit"),
            || {
                format!(
                    "is a fraction (0.08 = 8 %), must be < 0.2, got {}",
                    t.strain_limit
                )
            },
        )?;
        require(
            t.extension_max_mm <= 0.0,
            || key("extension_max_mm"),
            || {
                format!(
                    "the tube base stays behind the front plate (beta <= 0), got {}",
                    t.extension_max_mm
                )
            },
        )?;
        require(
            t.extension_min_mm <= t.extension_max_mm,
            || key("extension_min_mm"),
            || {
                format!(
                    "must be <= extension_max_mm ({} > {})",
                    t.extension_min_mm, t.extension_max_mm
                )
            },
        )?;
        if i + 1 < tubes.len() {
            let outer = &tubes[i + 1];
            require(
                t.outer_diameter_mm <= outer.inner_diameter_mm,
                || key("outer_diameter_mm"),
                || {
                    format!(
                        "tube does not fit inside the next tube: {} mm > tubes[{}].inner_diameter_mm = {} mm",
                        t.outer_diameter_mm,
                        i + 1,
                        outer.inner_diameter_mm
                    )
                },
            )?;
            let (li, lo) = (t.total_length_mm(), outer.total_length_mm());
            require(
                li >= lo,
                || key("curved_length_mm"),
                || {
                    format!(
                        "an inner tube must be at least as long as the tube around it \
                         (straight + curved = {li} mm < {lo} mm of tubes[{}])",
                        i + 1
                    )
                },
            )?;
        }
        let bound = straightening_curvature_bound(t.outer_diameter_mm, t.strain_limit);
        if t.precurvature_per_mm > bound {
            warnings.push(Warning {
                key: key("precurvature_per_mm"),
                message: format!(
                    "{} /mm exceeds eq. 3's bound 2 eps / (d (1 + eps)) = {bound:.5} /mm for \
                     strain_limit {} and outer diameter {} mm: straightening may deform it",
                    t.precurvature_per_mm, t.strain_limit, t.outer_diameter_mm
                ),
            });
        }
    }
    // The telescoping constraints chain consecutive tubes; check that travel leaves a feasible set.
    if feasible_extension_intervals(tubes).is_none() {
        return Err(invalid(
            "tubes".into(),
            "the extension travel limits and the telescoping constraints leave no feasible \
             configuration (beta_i <= beta_i+1, inner tips beyond outer tips)",
        ));
    }
    Ok(warnings)
}

/// The rules of the `[model]` section.
pub fn validate_model(model: &ModelConfig) -> Result<Vec<Warning>, ConfigError> {
    require(
        model.equilibrium_tolerance_rad > 0.0 && model.equilibrium_tolerance_rad < 1e-3,
        || "model.equilibrium_tolerance_rad".into(),
        || {
            format!(
                "must lie in (0, 1e-3), got {}",
                model.equilibrium_tolerance_rad
            )
        },
    )?;
    require(
        (1..=1000).contains(&model.equilibrium_max_iterations),
        || "model.equilibrium_max_iterations".into(),
        || {
            format!(
                "must lie in 1..=1000, got {}",
                model.equilibrium_max_iterations
            )
        },
    )?;
    Ok(Vec::new())
}

impl TubeConfig {
    /// Straight plus curved length.
    pub fn total_length_mm(&self) -> f64 {
        self.straight_length_mm + self.curved_length_mm
    }

    /// The name for messages: the configured one or `tube N`.
    pub fn label(&self, index: usize) -> String {
        self.name.clone().unwrap_or_else(|| format!("tube {index}"))
    }
}

/// For each tube, the interval of `beta` that still admits feasible values for all inner tubes
/// (propagated from the innermost outward); `None` when some interval is empty.
pub(crate) fn feasible_extension_intervals(tubes: &[TubeConfig]) -> Option<Vec<(f64, f64)>> {
    let mut out: Vec<(f64, f64)> = Vec::with_capacity(tubes.len());
    for (i, t) in tubes.iter().enumerate() {
        let (mut lo, mut hi) = (t.extension_min_mm, t.extension_max_mm.min(0.0));
        if i > 0 {
            // beta_{i-1} in [beta_i - d, beta_i]  <=>  beta_i in [beta_{i-1}, beta_{i-1} + d].
            let d = tubes[i - 1].total_length_mm() - t.total_length_mm();
            let (plo, phi) = out[i - 1];
            lo = lo.max(plo);
            hi = hi.min(phi + d);
        }
        if lo > hi {
            return None;
        }
        out.push((lo, hi));
    }
    Some(out)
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
