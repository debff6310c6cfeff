//! The model's tip for each measurement row, following the equilibrium branch the robot was on.

use nalgebra::Vector3;

use crate::config::ModelConfig;
use crate::kinematics::{ForwardSolution, Joints, KinError, Model, MAX_TUBES};

use super::measurements::Measurement;
use super::params::Candidate;

/// Joint steps of the continuation along a measured path: small enough that the warm-started
/// Newton stays on the branch it starts on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathSteps {
    pub max_mm: f64,
    pub max_rad: f64,
}

impl PathSteps {
    /// The calibration's steps (0.5 mm, 0.02 rad).
    pub const FIT: PathSteps = PathSteps {
        max_mm: 0.5,
        max_rad: 0.02,
    };
}

/// The equilibrium reached by driving the joints from `from` (at tube angles `from_theta`) in a
/// straight joint-space line to `to`, warm-starting each small step from the last. The one place
/// the calibration follows a branch: swap it for the kinematics' continuation when there is one.
pub fn follow_joint_path(
    model: &Model,
    from: &Joints,
    from_theta: &[f64],
    to: &Joints,
    steps: PathSteps,
) -> Result<ForwardSolution, KinError> {
    let n = model.tube_count();
    let mut count = 1.0f64;
    for i in 0..n {
        count = count
            .max(((to.beta_mm[i] - from.beta_mm[i]).abs() / steps.max_mm).ceil())
            .max(((to.alpha_rad[i] - from.alpha_rad[i]).abs() / steps.max_rad).ceil());
    }
    // Measured joints are bounded (see `measurements`), so this is a few thousand at most.
    let count = count.min(1e5) as usize;
    let mut theta = [0.0; MAX_TUBES];
    theta[..n].copy_from_slice(&from_theta[..n]);
    let mut q = *from;
    let mut last = None;
    for s in 1..=count {
        let f = s as f64 / count as f64;
        for i in 0..n {
            q.beta_mm[i] = from.beta_mm[i] + f * (to.beta_mm[i] - from.beta_mm[i]);
            q.alpha_rad[i] = from.alpha_rad[i] + f * (to.alpha_rad[i] - from.alpha_rad[i]);
        }
        let sol = model.forward_unchecked(&q, Some(&theta[..n]))?;
        theta[..n].copy_from_slice(sol.theta());
        last = Some(sol);
    }
    Ok(last.expect("at least one step"))
}

/// The model's tip at one row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prediction {
    pub position_mm: Vector3<f64>,
    pub direction: Vector3<f64>,
    pub theta_rad: [f64; MAX_TUBES],
    pub joints: Joints,
}

/// Why the candidate model cannot predict the rows.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PredictError {
    #[error("the model is not valid: {0}")]
    Model(KinError),
    #[error("line {line}: {source}")]
    Row { line: usize, source: KinError },
}

/// Tips of every row for the candidate. A row that starts its path at the previous row follows
/// the branch from there; any other row takes the equilibrium from the straight configuration
/// (tube angles at the joint angles), or from `warm`'s angles when given (the Jacobian's small
/// parameter steps, which must stay on the branch of the unperturbed model).
pub fn predict(
    settings: ModelConfig,
    candidate: &Candidate,
    rows: &[Measurement],
    warm: Option<&[Prediction]>,
) -> Result<Vec<Prediction>, PredictError> {
    let model = Model::new(&candidate.tubes, settings).map_err(PredictError::Model)?;
    let n = model.tube_count();
    let mut out: Vec<Prediction> = Vec::with_capacity(rows.len());
    for (k, row) in rows.iter().enumerate() {
        let mut q = row.joints;
        for i in 0..n {
            q.beta_mm[i] += candidate.extension_offset_mm[i];
            q.alpha_rad[i] += candidate.rotation_offset_rad[i];
        }
        let sol = match out.last() {
            Some(prev) if row.path_from_previous => {
                follow_joint_path(&model, &prev.joints, &prev.theta_rad, &q, PathSteps::FIT)
            }
            _ => {
                let start = warm.map(|w| &w[k].theta_rad[..n]);
                model.forward_unchecked(&q, start)
            }
        }
        .map_err(|source| PredictError::Row {
            line: row.line,
            source,
        })?;
        let mut theta = [0.0; MAX_TUBES];
        theta[..n].copy_from_slice(sol.theta());
        out.push(Prediction {
            position_mm: sol.position(),
            direction: sol.direction(),
            theta_rad: theta,
            joints: q,
        });
    }
    Ok(out)
}
