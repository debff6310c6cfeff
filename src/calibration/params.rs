//! The parameters a calibration can fit, the `--fit` list that chooses them, and the candidate
//! model a parameter vector stands for.

use crate::config::TubeConfig;
use crate::kinematics::MAX_TUBES;

/// A model parameter of one tube (index 0 = innermost).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelParameter {
    /// `precurvature_per_mm` (1/mm).
    Precurvature(usize),
    /// `youngs_modulus_gpa` relative to the innermost tube's, which is held: only the ratios of
    /// the bending stiffnesses shape the cannula.
    Stiffness(usize),
    /// `poisson_ratio`: torsional stiffness `G J = E J / (2 (1 + nu))`.
    Poisson(usize),
    /// Extension zero of the tube's linear stage (mm, added to the reported beta).
    ExtensionOffset(usize),
    /// Rotation zero of the tube's rotary stage (rad, added to the reported alpha).
    RotationOffset(usize),
}

impl ModelParameter {
    pub fn tube(&self) -> usize {
        match *self {
            ModelParameter::Precurvature(i)
            | ModelParameter::Stiffness(i)
            | ModelParameter::Poisson(i)
            | ModelParameter::ExtensionOffset(i)
            | ModelParameter::RotationOffset(i) => i,
        }
    }

    /// Display name: the tube's name and the key.
    pub fn name(&self, tube_names: &[String]) -> String {
        let t = &tube_names[self.tube()];
        match self {
            ModelParameter::Precurvature(_) => format!("{t}.precurvature_per_mm"),
            ModelParameter::Stiffness(_) => format!("{t}.youngs_modulus_gpa"),
            ModelParameter::Poisson(_) => format!("{t}.poisson_ratio"),
            ModelParameter::ExtensionOffset(_) => format!("{t}.extension_offset_mm"),
            ModelParameter::RotationOffset(_) => format!("{t}.rotation_offset_deg"),
        }
    }

    /// Unit of the displayed value and the factor from the internal value to it.
    pub fn unit(&self) -> (&'static str, f64) {
        match self {
            ModelParameter::Precurvature(_) => ("1/mm", 1.0),
            ModelParameter::Stiffness(_) => ("GPa", 1.0),
            ModelParameter::Poisson(_) => ("", 1.0),
            ModelParameter::ExtensionOffset(_) => ("mm", 1.0),
            ModelParameter::RotationOffset(_) => ("deg", 180.0 / std::f64::consts::PI),
        }
    }

    /// Offsets are zero when nominal: an uncertainty is judged against this floor (1 mm, 1 deg)
    /// rather than the value; other parameters against their value.
    pub fn identification_floor(&self) -> f64 {
        match self {
            ModelParameter::ExtensionOffset(_) => 1.0,
            ModelParameter::RotationOffset(_) => 1f64.to_radians(),
            _ => 0.0,
        }
    }

    /// Finite-difference step for the Jacobian (internal units).
    pub fn step(&self, value: f64) -> f64 {
        match self {
            ModelParameter::Precurvature(_) => 1e-5 * value.abs().max(1e-3),
            ModelParameter::Stiffness(_) => 1e-5 * value.abs().max(1.0),
            ModelParameter::Poisson(_) => 1e-5,
            ModelParameter::ExtensionOffset(_) => 1e-4,
            ModelParameter::RotationOffset(_) => 1e-5,
        }
    }
}

/// The model a parameter vector stands for: tube descriptions and stage zero offsets.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    pub tubes: Vec<TubeConfig>,
    pub extension_offset_mm: [f64; MAX_TUBES],
    pub rotation_offset_rad: [f64; MAX_TUBES],
}

impl Candidate {
    /// The configured model, no offsets.
    pub fn nominal(tubes: &[TubeConfig]) -> Candidate {
        Candidate {
            tubes: tubes.to_vec(),
            extension_offset_mm: [0.0; MAX_TUBES],
            rotation_offset_rad: [0.0; MAX_TUBES],
        }
    }

    pub fn get(&self, p: ModelParameter) -> f64 {
        match p {
            ModelParameter::Precurvature(i) => self.tubes[i].precurvature_per_mm,
            ModelParameter::Stiffness(i) => self.tubes[i].youngs_modulus_gpa,
            ModelParameter::Poisson(i) => self.tubes[i].poisson_ratio,
            ModelParameter::ExtensionOffset(i) => self.extension_offset_mm[i],
            ModelParameter::RotationOffset(i) => self.rotation_offset_rad[i],
        }
    }

    pub fn set(&mut self, p: ModelParameter, value: f64) {
        match p {
            ModelParameter::Precurvature(i) => self.tubes[i].precurvature_per_mm = value,
            ModelParameter::Stiffness(i) => self.tubes[i].youngs_modulus_gpa = value,
            ModelParameter::Poisson(i) => self.tubes[i].poisson_ratio = value,
            ModelParameter::ExtensionOffset(i) => self.extension_offset_mm[i] = value,
            ModelParameter::RotationOffset(i) => self.rotation_offset_rad[i] = value,
        }
    }
}

/// The default `--fit` list: what tip measurements identify on a typical bench.
pub const DEFAULT_FIT: &str = "curvature,extension_offset,rotation_offset";

/// Parses a `--fit` list: comma-separated `curvature`, `stiffness`, `poisson`,
/// `extension_offset`, `rotation_offset`, each for every tube or for one as `KIND:TUBE` (the
/// tube's name or its number, 1 = innermost). `stiffness` leaves the innermost tube as the
/// reference. `rotation_offset` without a tube leaves out the outermost stage when the tracker
/// pose is fitted: turning every stage by the same angle turns the whole cannula about its axis,
/// which a turn of the tracker explains as well.
pub fn parse_fit_list(
    list: &str,
    tube_names: &[String],
    tracker_fitted: bool,
) -> Result<Vec<ModelParameter>, String> {
    let n = tube_names.len();
    let mut out: Vec<ModelParameter> = Vec::new();
    for item in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let (kind, tube) = match item.split_once(':') {
            Some((k, t)) => (k.trim(), Some(t.trim())),
            None => (item, None),
        };
        let make: fn(usize) -> ModelParameter = match kind {
            "curvature" | "precurvature" => ModelParameter::Precurvature,
            "stiffness" => ModelParameter::Stiffness,
            "poisson" | "torsion" => ModelParameter::Poisson,
            "extension_offset" => ModelParameter::ExtensionOffset,
            "rotation_offset" => ModelParameter::RotationOffset,
            other => {
                return Err(format!(
                    "--fit: unknown parameter `{other}`; expected curvature, stiffness, poisson, \
                     extension_offset, rotation_offset (optionally `:TUBE`)"
                ))
            }
        };
        let tubes: Vec<usize> = match tube {
            Some(t) => {
                let index = tube_names
                    .iter()
                    .position(|name| name == t)
                    .or_else(|| {
                        t.parse::<usize>()
                            .ok()
                            .filter(|&k| (1..=n).contains(&k))
                            .map(|k| k - 1)
                    })
                    .ok_or_else(|| {
                        format!(
                            "--fit: `{item}`: no tube `{t}` (names: {}; or numbers 1 to {n})",
                            tube_names.join(", ")
                        )
                    })?;
                if kind == "stiffness" && index == 0 {
                    return Err(format!(
                        "--fit: `{item}`: the innermost tube is the stiffness reference (only the \
                         ratios of the stiffnesses change the shape)"
                    ));
                }
                vec![index]
            }
            None => match kind {
                "stiffness" => (1..n).collect(),
                "rotation_offset" if tracker_fitted => (0..n.saturating_sub(1)).collect(),
                _ => (0..n).collect(),
            },
        };
        for i in tubes {
            let p = make(i);
            if !out.contains(&p) {
                out.push(p);
            }
        }
    }
    Ok(out)
}
