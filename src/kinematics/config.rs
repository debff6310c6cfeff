//! The `[[tubes]]` and `[model]` sections and their validation: what the model is built from.
//!
//! The rules here are the ones the kinematics relies on, so they live with it; `crate::config`
//! reads the TOML and aggregates these sections with the others. Errors name the key path and
//! the rule (`tubes[1].outer_diameter_mm: ...`).

use std::fmt;

use serde::{Deserialize, Serialize};

use super::safety::straightening_curvature_bound;
use super::MAX_TUBES;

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

/// The keys of a `[[tubes]]` entry (for the unit hints of an unknown key).
pub const TUBE_KEYS: &[&str] = &[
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

/// Shortest straight transmission the model accepts (mm): its torsional stiffness GJ / L
/// stays finite, and a bench stage always sits some way behind the front plate.
pub const MIN_STRAIGHT_LENGTH_MM: f64 = 1.0;

/// Longest tube (straight or curved part) the model accepts (mm).
pub const MAX_TUBE_LENGTH_MM: f64 = 2_000.0;

/// The keys of `[model]`.
pub const MODEL_KEYS: &[&str] = &["equilibrium_tolerance_rad", "equilibrium_max_iterations"];

/// A key of these sections that breaks a rule.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`{key}`: {rule}")]
pub struct InvalidKey {
    /// The key path, e.g. `tubes[1].outer_diameter_mm`.
    pub key: String,
    /// The rule broken, with the value.
    pub rule: String,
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

/// A number for a message: plain when it reads well, else in exponent form (1e300).
fn short(v: f64) -> String {
    if v == 0.0 || (1e-4..1e9).contains(&v.abs()) {
        v.to_string()
    } else {
        format!("{v:e}")
    }
}

fn invalid(key: String, rule: impl Into<String>) -> InvalidKey {
    InvalidKey {
        key,
        rule: rule.into(),
    }
}

fn require(
    ok: bool,
    key: impl FnOnce() -> String,
    rule: impl FnOnce() -> String,
) -> Result<(), InvalidKey> {
    if ok {
        Ok(())
    } else {
        Err(invalid(key(), rule()))
    }
}

/// The rules of the `[[tubes]]` section: counts, sizes within physical ranges (every tube
/// first, so that a nesting message never quotes an absurd neighbour), nesting, a feasible
/// travel set.
pub fn validate_tubes(tubes: &[TubeConfig]) -> Result<Vec<Warning>, InvalidKey> {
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
        // Lower bounds: a vanishing section or modulus makes the stiffness ratios NaN, and a
        // vanishing transmission makes its torsional stiffness GJ / L overflow to infinity.
        let floors = [
            ("outer_diameter_mm", t.outer_diameter_mm, 0.05, "mm"),
            (
                "straight_length_mm",
                t.straight_length_mm,
                MIN_STRAIGHT_LENGTH_MM,
                "mm",
            ),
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
pub fn validate_model(model: &ModelConfig) -> Result<Vec<Warning>, InvalidKey> {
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
