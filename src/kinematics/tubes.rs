//! The model: tubes with their stiffnesses precomputed once from the validated configuration.

use std::f64::consts::PI;

use super::config::{
    feasible_extension_intervals, validate_model, validate_tubes, ModelConfig, TubeConfig,
};

use super::{KinError, MAX_TUBES};

/// One tube as the model uses it (mm, 1/mm, N mm^2).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Tube {
    pub outer_diameter_mm: f64,
    pub inner_diameter_mm: f64,
    pub straight_length_mm: f64,
    pub curved_length_mm: f64,
    pub precurvature_per_mm: f64,
    /// Bending stiffness `E I` (N mm^2).
    pub bending_stiffness: f64,
    /// Torsional stiffness `G J` (N mm^2).
    pub torsional_stiffness: f64,
    /// Torsional spring of the straight transmission, `G J / Ls` (N mm / rad).
    pub transmission_stiffness: f64,
    pub strain_limit: f64,
    pub extension_min_mm: f64,
    pub extension_max_mm: f64,
    /// Travel interval that still leaves room for every inner tube (see `Model::clamp_to_feasible`).
    pub(crate) feasible_min_mm: f64,
    pub(crate) feasible_max_mm: f64,
}

impl Tube {
    /// Straight plus curved length.
    pub fn length_mm(&self) -> f64 {
        self.straight_length_mm + self.curved_length_mm
    }

    fn from_config(c: &TubeConfig) -> Tube {
        let i = PI * (c.outer_diameter_mm.powi(4) - c.inner_diameter_mm.powi(4)) / 64.0;
        let j = 2.0 * i;
        let e = c.youngs_modulus_gpa * 1e3; // GPa -> N/mm^2
        let g = e / (2.0 * (1.0 + c.poisson_ratio));
        Tube {
            outer_diameter_mm: c.outer_diameter_mm,
            inner_diameter_mm: c.inner_diameter_mm,
            straight_length_mm: c.straight_length_mm,
            curved_length_mm: c.curved_length_mm,
            precurvature_per_mm: c.precurvature_per_mm,
            bending_stiffness: e * i,
            torsional_stiffness: g * j,
            transmission_stiffness: g * j / c.straight_length_mm,
            strain_limit: c.strain_limit,
            extension_min_mm: c.extension_min_mm,
            extension_max_mm: c.extension_max_mm,
            feasible_min_mm: c.extension_min_mm,
            feasible_max_mm: c.extension_max_mm,
        }
    }
}

/// The kinematic model of a cannula of 1 to [`MAX_TUBES`] tubes, innermost first.
#[derive(Debug, Clone)]
pub struct Model {
    pub(crate) tubes: [Tube; MAX_TUBES],
    pub(crate) n: usize,
    pub(crate) settings: ModelConfig,
    /// The IK's joint metric and secondary objectives (`[ik]`).
    pub(crate) redundancy: super::redundancy::Redundancy,
    names: Vec<String>,
}

impl Model {
    /// Builds the model from tube descriptions (validated again here, so any caller is safe).
    pub fn new(tubes: &[TubeConfig], settings: ModelConfig) -> Result<Model, KinError> {
        validate_tubes(tubes).map_err(|e| KinError::Config(e.to_string()))?;
        validate_model(&settings).map_err(|e| KinError::Config(e.to_string()))?;
        let feasible = feasible_extension_intervals(tubes)
            .ok_or_else(|| KinError::Config("no feasible configuration".into()))?;
        let mut out = [Tube::default(); MAX_TUBES];
        for (i, c) in tubes.iter().enumerate() {
            out[i] = Tube::from_config(c);
            (out[i].feasible_min_mm, out[i].feasible_max_mm) = feasible[i];
        }
        Ok(Model {
            tubes: out,
            n: tubes.len(),
            settings,
            redundancy: super::redundancy::Redundancy::default(),
            names: tubes.iter().enumerate().map(|(i, t)| t.label(i)).collect(),
        })
    }

    /// Number of tubes.
    pub fn tube_count(&self) -> usize {
        self.n
    }

    /// The tubes, innermost first.
    pub fn tubes(&self) -> &[Tube] {
        &self.tubes[..self.n]
    }

    /// The tube's configured name or `tube N`.
    pub fn tube_name(&self, index: usize) -> &str {
        &self.names[index]
    }

    /// Solver settings.
    pub fn settings(&self) -> &ModelConfig {
        &self.settings
    }
}
