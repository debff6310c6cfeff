//! Axis layer: one stage (linear or rotary) on one drive, with conversion between joint units
//! and drive counts.
//!
//! Configuration keys carry their units: a linear axis is described in millimetres
//! (`counts_per_mm`, `offset_mm`, `min_mm`, `max_mm`, `max_velocity_mm_s`,
//! `max_acceleration_mm_s2`), a rotary axis in radians (`counts_per_rev`, `offset_rad`,
//! `min_rad`, `max_rad`, `max_velocity_rad_s`, `max_acceleration_rad_s2`). Joint values in the
//! API are mm for linear axes and rad for rotary ones.
//!
//! Conversion: `counts = sign * (joint - offset) * counts_per_unit`, with `sign` -1 for an
//! inverted direction. So `offset` is the joint value at which the drive reads 0 counts.

use std::f64::consts::TAU;
use std::fmt;

use serde::{Deserialize, Serialize};

use super::mode::HomingMethod;

/// Linear (tube extension, mm) or rotary (tube rotation, rad).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AxisKind {
    Linear,
    Rotary,
}

impl AxisKind {
    pub const fn unit(self) -> &'static str {
        match self {
            AxisKind::Linear => "mm",
            AxisKind::Rotary => "rad",
        }
    }
}

/// Whether positive joint motion is positive drive counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Direction {
    #[default]
    Normal,
    Inverted,
}

impl Direction {
    pub const fn sign(self) -> f64 {
        match self {
            Direction::Normal => 1.0,
            Direction::Inverted => -1.0,
        }
    }
}

/// Errors of the axis configuration and conversions; each names the axis and the key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum AxisError {
    #[error("axis {axis:?}: key `{key}` is required for a {kind:?} axis")]
    MissingKey {
        axis: String,
        key: &'static str,
        kind: AxisKind,
    },
    #[error("axis {axis:?}: key `{key}` is for {for_kind:?} axes, this axis is {kind:?} (use `{instead}`)")]
    WrongUnitKey {
        axis: String,
        key: &'static str,
        for_kind: AxisKind,
        kind: AxisKind,
        instead: &'static str,
    },
    #[error("axis {axis:?}: `{key}` = {value} is invalid: {rule}")]
    InvalidValue {
        axis: String,
        key: &'static str,
        value: f64,
        rule: &'static str,
    },
    #[error("axis {axis:?}: `node_id` = {node_id} is outside 1-127")]
    InvalidNodeId { axis: String, node_id: u8 },
    #[error("axis {axis:?}: `{min_key}` = {min} must be below `{max_key}` = {max}")]
    EmptyTravel {
        axis: String,
        min_key: &'static str,
        min: f64,
        max_key: &'static str,
        max: f64,
    },
    #[error("node {node_id}: position {value} {unit} is outside the travel [{min}, {max}] {unit}")]
    OutOfTravel {
        node_id: u8,
        value: f64,
        min: f64,
        max: f64,
        unit: &'static str,
    },
    #[error("node {node_id}: {value} {unit} does not fit a 32-bit count")]
    CountOverflow {
        node_id: u8,
        value: f64,
        unit: &'static str,
    },
}

/// One axis, validated. Values are in joint units: mm (linear) or rad (rotary).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RawAxisConfig", into = "RawAxisConfig")]
pub struct AxisConfig {
    pub name: String,
    /// The tube (1 = innermost) whose extension (linear) or rotation (rotary) this stage drives;
    /// the controller requires it, the simulator does not.
    pub tube: Option<u8>,
    pub node_id: u8,
    pub kind: AxisKind,
    /// Counts per mm (linear) or per rad (rotary; `counts_per_rev / 2π`).
    pub counts_per_unit: f64,
    pub direction: Direction,
    pub offset: f64,
    pub min: f64,
    pub max: f64,
    pub max_velocity: f64,
    pub max_acceleration: f64,
    pub homing_method: HomingMethod,
}

/// The TOML form of an axis (one `[[axes]]` entry), before validation.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawAxisConfig {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tube: Option<u8>,
    pub node_id: u8,
    pub kind: AxisKind,
    #[serde(default)]
    pub direction: Direction,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub homing_method: Option<i8>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub counts_per_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub offset_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_velocity_mm_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_acceleration_mm_s2: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub counts_per_rev: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub offset_rad: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_rad: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_rad: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_velocity_rad_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_acceleration_rad_s2: Option<f64>,
}

/// Key names of one kind, in the order: counts, offset, min, max, velocity, acceleration.
const LINEAR_KEYS: [&str; 6] = [
    "counts_per_mm",
    "offset_mm",
    "min_mm",
    "max_mm",
    "max_velocity_mm_s",
    "max_acceleration_mm_s2",
];
const ROTARY_KEYS: [&str; 6] = [
    "counts_per_rev",
    "offset_rad",
    "min_rad",
    "max_rad",
    "max_velocity_rad_s",
    "max_acceleration_rad_s2",
];

impl RawAxisConfig {
    fn linear_values(&self) -> [Option<f64>; 6] {
        [
            self.counts_per_mm,
            self.offset_mm,
            self.min_mm,
            self.max_mm,
            self.max_velocity_mm_s,
            self.max_acceleration_mm_s2,
        ]
    }
    fn rotary_values(&self) -> [Option<f64>; 6] {
        [
            self.counts_per_rev,
            self.offset_rad,
            self.min_rad,
            self.max_rad,
            self.max_velocity_rad_s,
            self.max_acceleration_rad_s2,
        ]
    }
}

impl TryFrom<RawAxisConfig> for AxisConfig {
    type Error = AxisError;

    fn try_from(raw: RawAxisConfig) -> Result<AxisConfig, AxisError> {
        let axis = raw
            .name
            .clone()
            .unwrap_or_else(|| format!("node {}", raw.node_id));
        if !(1..=127).contains(&raw.node_id) {
            return Err(AxisError::InvalidNodeId {
                axis,
                node_id: raw.node_id,
            });
        }
        let (keys, values, other_keys, other_values, other_kind) = match raw.kind {
            AxisKind::Linear => (
                LINEAR_KEYS,
                raw.linear_values(),
                ROTARY_KEYS,
                raw.rotary_values(),
                AxisKind::Rotary,
            ),
            AxisKind::Rotary => (
                ROTARY_KEYS,
                raw.rotary_values(),
                LINEAR_KEYS,
                raw.linear_values(),
                AxisKind::Linear,
            ),
        };
        for i in 0..6 {
            if other_values[i].is_some() {
                return Err(AxisError::WrongUnitKey {
                    axis,
                    key: other_keys[i],
                    for_kind: other_kind,
                    kind: raw.kind,
                    instead: keys[i],
                });
            }
        }
        let mut v = [0.0; 6];
        for i in 0..6 {
            v[i] = match values[i] {
                Some(x) => x,
                // The offset defaults to zero; everything else must be stated.
                None if i == 1 => 0.0,
                None => {
                    return Err(AxisError::MissingKey {
                        axis,
                        key: keys[i],
                        kind: raw.kind,
                    })
                }
            };
            if !v[i].is_finite() {
                return Err(AxisError::InvalidValue {
                    axis,
                    key: keys[i],
                    value: v[i],
                    rule: "must be a finite number",
                });
            }
        }
        let [counts, offset, min, max, vel, acc] = v;
        for (i, x) in [(0, counts), (4, vel), (5, acc)] {
            if x <= 0.0 {
                return Err(AxisError::InvalidValue {
                    axis,
                    key: keys[i],
                    value: x,
                    rule: "must be positive",
                });
            }
        }
        if min >= max {
            return Err(AxisError::EmptyTravel {
                axis,
                min_key: keys[2],
                min,
                max_key: keys[3],
                max,
            });
        }
        let counts_per_unit = match raw.kind {
            AxisKind::Linear => counts,
            AxisKind::Rotary => counts / TAU,
        };
        let cfg = AxisConfig {
            name: axis,
            tube: raw.tube,
            node_id: raw.node_id,
            kind: raw.kind,
            counts_per_unit,
            direction: raw.direction,
            offset,
            min,
            max,
            max_velocity: vel,
            max_acceleration: acc,
            homing_method: raw.homing_method.map(HomingMethod).unwrap_or_default(),
        };
        // The whole travel must be representable in 32-bit counts.
        for (key, x) in [(keys[2], min), (keys[3], max)] {
            if cfg.to_counts_unchecked(x).is_none() {
                return Err(AxisError::InvalidValue {
                    axis: cfg.name,
                    key,
                    value: x,
                    rule: "travel does not fit 32-bit drive counts at this resolution",
                });
            }
        }
        Ok(cfg)
    }
}

impl From<AxisConfig> for RawAxisConfig {
    fn from(a: AxisConfig) -> RawAxisConfig {
        let mut raw = RawAxisConfig {
            name: Some(a.name),
            tube: a.tube,
            node_id: a.node_id,
            kind: a.kind,
            direction: a.direction,
            homing_method: Some(a.homing_method.0),
            counts_per_mm: None,
            offset_mm: None,
            min_mm: None,
            max_mm: None,
            max_velocity_mm_s: None,
            max_acceleration_mm_s2: None,
            counts_per_rev: None,
            offset_rad: None,
            min_rad: None,
            max_rad: None,
            max_velocity_rad_s: None,
            max_acceleration_rad_s2: None,
        };
        match a.kind {
            AxisKind::Linear => {
                raw.counts_per_mm = Some(a.counts_per_unit);
                raw.offset_mm = Some(a.offset);
                raw.min_mm = Some(a.min);
                raw.max_mm = Some(a.max);
                raw.max_velocity_mm_s = Some(a.max_velocity);
                raw.max_acceleration_mm_s2 = Some(a.max_acceleration);
            }
            AxisKind::Rotary => {
                raw.counts_per_rev = Some(a.counts_per_unit * TAU);
                raw.offset_rad = Some(a.offset);
                raw.min_rad = Some(a.min);
                raw.max_rad = Some(a.max);
                raw.max_velocity_rad_s = Some(a.max_velocity);
                raw.max_acceleration_rad_s2 = Some(a.max_acceleration);
            }
        }
        raw
    }
}

impl AxisConfig {
    /// A linear axis with the given travel and limits (mm, mm/s, mm/s²).
    pub fn linear(node_id: u8, name: &str, counts_per_mm: f64, min: f64, max: f64) -> AxisConfig {
        AxisConfig {
            name: name.to_owned(),
            tube: None,
            node_id,
            kind: AxisKind::Linear,
            counts_per_unit: counts_per_mm,
            direction: Direction::Normal,
            offset: 0.0,
            min,
            max,
            max_velocity: 20.0,
            max_acceleration: 200.0,
            homing_method: HomingMethod::default(),
        }
    }

    /// A rotary axis (rad, rad/s, rad/s²).
    pub fn rotary(node_id: u8, name: &str, counts_per_rev: f64, min: f64, max: f64) -> AxisConfig {
        AxisConfig {
            name: name.to_owned(),
            tube: None,
            node_id,
            kind: AxisKind::Rotary,
            counts_per_unit: counts_per_rev / TAU,
            direction: Direction::Normal,
            offset: 0.0,
            min,
            max,
            max_velocity: 6.0,
            max_acceleration: 60.0,
            homing_method: HomingMethod::default(),
        }
    }

    /// Revalidate (e.g. after building one in code).
    pub fn validate(&self) -> Result<(), AxisError> {
        AxisConfig::try_from(RawAxisConfig::from(self.clone())).map(|_| ())
    }

    fn to_counts_unchecked(&self, joint: f64) -> Option<i32> {
        let c = (self.direction.sign() * (joint - self.offset) * self.counts_per_unit).round();
        if c.is_finite() && c >= i32::MIN as f64 && c <= i32::MAX as f64 {
            Some(c as i32)
        } else {
            None
        }
    }

    /// Joint position (mm or rad) to drive counts, refusing positions outside the travel.
    pub fn to_counts(&self, joint: f64) -> Result<i32, AxisError> {
        self.check_travel(joint)?;
        self.to_counts_unchecked(joint)
            .ok_or(AxisError::CountOverflow {
                node_id: self.node_id,
                value: joint,
                unit: self.kind.unit(),
            })
    }

    /// Drive counts to joint position (mm or rad).
    pub fn from_counts(&self, counts: i32) -> f64 {
        self.offset + self.direction.sign() * f64::from(counts) / self.counts_per_unit
    }

    /// Joint velocity (mm/s or rad/s) to counts per second.
    pub fn velocity_to_counts(&self, joint_per_s: f64) -> f64 {
        self.direction.sign() * joint_per_s * self.counts_per_unit
    }

    /// Counts per second to joint velocity (mm/s or rad/s).
    pub fn velocity_from_counts(&self, counts_per_s: f64) -> f64 {
        self.direction.sign() * counts_per_s / self.counts_per_unit
    }

    /// An error naming the node when `joint` is outside `[min, max]` (or not a number).
    pub fn check_travel(&self, joint: f64) -> Result<(), AxisError> {
        if joint >= self.min && joint <= self.max {
            Ok(())
        } else {
            Err(AxisError::OutOfTravel {
                node_id: self.node_id,
                value: joint,
                min: self.min,
                max: self.max,
                unit: self.kind.unit(),
            })
        }
    }

    /// Software position limits for 0x607D (sub 1 min, sub 2 max) in counts.
    pub fn count_limits(&self) -> (i32, i32) {
        let a = self.to_counts_unchecked(self.min).unwrap_or(i32::MIN);
        let b = self.to_counts_unchecked(self.max).unwrap_or(i32::MAX);
        (a.min(b), a.max(b))
    }

    /// Velocity and acceleration limits in counts/s and counts/s².
    pub fn count_rate_limits(&self) -> (f64, f64) {
        (
            self.max_velocity * self.counts_per_unit,
            self.max_acceleration * self.counts_per_unit,
        )
    }
}

impl fmt::Display for AxisConfig {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} (node {}, {:?}, [{}, {}] {})",
            self.name,
            self.node_id,
            self.kind,
            self.min,
            self.max,
            self.kind.unit()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<AxisConfig, String> {
        toml::from_str::<AxisConfig>(s).map_err(|e| e.to_string())
    }

    const LINEAR: &str = r#"
        name = "tube1_ext"
        node_id = 1
        kind = "linear"
        counts_per_mm = 1000.0
        offset_mm = 10.0
        min_mm = 0.0
        max_mm = 100.0
        max_velocity_mm_s = 20.0
        max_acceleration_mm_s2 = 200.0
    "#;

    #[test]
    fn linear_axis_parses_and_converts() {
        let a = parse(LINEAR).unwrap();
        assert_eq!(a.to_counts(10.0).unwrap(), 0);
        assert_eq!(a.to_counts(12.5).unwrap(), 2500);
        assert_eq!(a.from_counts(2500), 12.5);
        assert_eq!(a.count_limits(), (-10_000, 90_000));
        assert!(matches!(
            a.to_counts(100.5),
            Err(AxisError::OutOfTravel { node_id: 1, .. })
        ));
        assert!(a.to_counts(f64::NAN).is_err());
    }

    #[test]
    fn inverted_rotary_axis_converts() {
        let a = parse(
            r#"
            node_id = 4
            kind = "rotary"
            direction = "inverted"
            counts_per_rev = 4096
            min_rad = -7.0
            max_rad = 7.0
            max_velocity_rad_s = 6.0
            max_acceleration_rad_s2 = 60.0
            homing_method = 35
            "#,
        )
        .unwrap();
        assert_eq!(a.to_counts(std::f64::consts::PI).unwrap(), -2048);
        assert!((a.from_counts(-1024) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert_eq!(a.homing_method, HomingMethod(35));
        assert_eq!(a.name, "node 4");
    }

    #[test]
    fn errors_name_the_key() {
        let e = parse(&LINEAR.replace("counts_per_mm", "counts_per_rev")).unwrap_err();
        assert!(
            e.contains("counts_per_rev") && e.contains("counts_per_mm"),
            "{e}"
        );
        let e = parse(&LINEAR.replace("max_velocity_mm_s = 20.0", "")).unwrap_err();
        assert!(e.contains("max_velocity_mm_s"), "{e}");
        let e = parse(&LINEAR.replace("max_mm = 100.0", "max_mm = -1.0")).unwrap_err();
        assert!(e.contains("min_mm") && e.contains("max_mm"), "{e}");
        let e =
            parse(&LINEAR.replace("counts_per_mm = 1000.0", "counts_per_mm = -1.0")).unwrap_err();
        assert!(e.contains("counts_per_mm") && e.contains("positive"), "{e}");
        let e = parse(&format!("{LINEAR}\nspeed = 3")).unwrap_err();
        assert!(e.contains("speed"), "{e}");
        let e = parse(&LINEAR.replace("node_id = 1", "node_id = 0")).unwrap_err();
        assert!(e.contains("node_id"), "{e}");
        let e =
            parse(&LINEAR.replace("counts_per_mm = 1000.0", "counts_per_mm = 1e9")).unwrap_err();
        assert!(e.contains("32-bit"), "{e}");
    }

    #[test]
    fn serialises_back_to_the_same_axis() {
        let a = parse(LINEAR).unwrap();
        let s = toml::to_string(&a).unwrap();
        assert_eq!(parse(&s).unwrap(), a);
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(128))]
        #[test]
        fn counts_round_trip_within_half_a_count(x in 0.0f64..100.0) {
            let a = parse(LINEAR).unwrap();
            let c = a.to_counts(x).unwrap();
            proptest::prop_assert!((a.from_counts(c) - x).abs() <= 0.5 / 1000.0 + 1e-12);
        }
    }
}
