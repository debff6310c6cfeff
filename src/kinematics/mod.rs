//! The paper's energy model for n concentric pre-curved tubes (Webster et al., Sections III-IV,
//! generalised in `shared/design/model.md`): regions from the joints, the reduced energy of the
//! tube angles and its Newton equilibrium, forward kinematics, the Jacobian, damped least-squares
//! inverse kinematics, and the limits that protect the tubes (strain, design bounds, stability).
//!
//! Pure functions over fixed-size data: after [`Model::new`], `equilibrium`, `forward`,
//! `jacobian` and `inverse` never allocate, lock or do I/O, so the control loop can call them
//! every cycle. Units: mm, rad, N (energies in N mm, stiffnesses `EI` in N mm^2).
//!
//! Layout: [`config`] (the `[[tubes]]` and `[model]` sections and their rules), [`tubes`] (the
//! model and its precomputed stiffnesses), [`joints`] (joint values and
//! the feasible set), [`regions`], [`energy`] (energy, gradient, Hessian, equilibrium),
//! [`forward`], [`jacobian`], [`ik`], [`safety`], [`path`] (the equilibrium followed along a
//! joint-space line: continuation and snaps), [`redundancy`] (the IK's joint metric and
//! null-space objectives), [`branches`] (other stable equilibria at the same
//! joints), and `linalg` (small fixed-size solvers).

// Dense small-matrix numerics read best as index loops over the leading n x n block.
#![allow(clippy::needless_range_loop)]

pub mod branches;
pub mod config;
pub mod energy;
pub mod forward;
pub mod ik;
pub mod ik_path;
pub mod jacobian;
pub mod joints;
mod linalg;
pub mod path;
pub mod redundancy;
pub mod regions;
pub mod safety;
pub mod tubes;

pub use branches::{BranchSearch, BranchSurvey};
pub use config::{ModelConfig, TubeConfig};
pub use energy::Equilibrium;
pub use forward::{BackbonePoint, ForwardSolution};
pub use ik::{IkCache, IkOptions, IkResult, IkTarget, SeedTable, TargetError};
pub use ik_path::PathIk;
pub use jacobian::Jacobian;
pub use joints::{Joints, LimitError};
pub use path::{PathOptions, PathOutcome, Snap, SnapKind};
pub use redundancy::{IkConfig, Redundancy};
pub use regions::{Region, Regions};
pub use safety::{DesignCheck, PairStability, TubeDesign};
pub use tubes::{Model, Tube};

/// Most tubes a model can hold (fixed-capacity storage on the hot path).
pub const MAX_TUBES: usize = 6;
/// Most regions: the cut points 0, `beta_i + Ls_i`, `beta_i + L_i` give at most 2n regions.
pub const MAX_REGIONS: usize = 2 * MAX_TUBES;

/// Why a kinematic computation failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum KinError {
    #[error("{field} has {got} values, the model has {expected} tubes")]
    WrongLength {
        field: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("{field}[{index}] is not a finite number")]
    NonFinite { field: &'static str, index: usize },
    #[error("{field} = {value}: {rule}")]
    InvalidArgument {
        field: &'static str,
        value: f64,
        rule: &'static str,
    },
    #[error(transparent)]
    Limit(#[from] LimitError),
    #[error(
        "the equilibrium did not converge in {iterations} Newton iterations \
         (last step {last_step_rad:e} rad, gradient {gradient:e} N mm)"
    )]
    EquilibriumNotConverged {
        iterations: u32,
        last_step_rad: f64,
        gradient: f64,
    },
    #[error("the energy Hessian is singular (the cannula is exactly at a snap): no Jacobian")]
    SingularEquilibrium,
    #[error("invalid model: {0}")]
    Config(String),
}
