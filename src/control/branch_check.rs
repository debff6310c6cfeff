//! The pre-motion check of joint moves against the model's branches: the planned move (a
//! phase-synchronised trajectory, so the straight joint-space line) walked with continuation
//! from the measured state. A move is refused when the tubes would snap on the way, or when
//! they would arrive on another branch than the shape the operator is shown for the target
//! joints (`cannula kin fk` of them, the straight-configuration equilibrium). Runs off the loop.

use crate::kinematics::{Joints, KinError, Model, PathOptions, SnapKind};

/// Why a joint move was refused by the branch check.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum BranchRefusal {
    #[error(
        "the tubes would snap at {percent:.1} % of the way, at beta_mm {beta:?}, alpha_rad \
         {alpha:?} ({why}, stability margin {margin:.4} N mm/rad)",
        percent = 100.0 * .fraction
    )]
    Snap {
        fraction: f64,
        beta: Vec<f64>,
        alpha: Vec<f64>,
        margin: f64,
        why: &'static str,
    },
    #[error(
        "the tubes would arrive on another branch than the shape shown for the target joints: \
         tip at {arrive:.3?} mm instead of {shown:.3?} mm ({apart:.3} mm apart)"
    )]
    OtherBranch {
        arrive: [f64; 3],
        shown: [f64; 3],
        apart: f64,
    },
    #[error("the model cannot be followed along the path: {0}")]
    Kinematics(#[from] KinError),
}

/// Walks the straight joint line from `measured` (tube angles `measured_theta`) to `target`.
/// `tolerance_mm`: how far the arriving tip may be from the shown one.
pub fn precheck_joint_branch(
    model: &Model,
    measured: &Joints,
    measured_theta: &[f64],
    target: &Joints,
    tolerance_mm: f64,
) -> Result<(), BranchRefusal> {
    let walk = model.follow_path(
        measured,
        measured_theta,
        target,
        &PathOptions::default(),
        false,
    )?;
    if let Some(s) = walk.snap {
        return Err(BranchRefusal::Snap {
            fraction: s.fraction,
            beta: s.joints.beta().to_vec(),
            alpha: s.joints.alpha().to_vec(),
            margin: s.stability_margin,
            why: match s.kind {
                SnapKind::MarginVanished => "the stability margin vanishes",
                SnapKind::BranchEnded => "the branch ends",
            },
        });
    }
    let shown = model.forward_unchecked(target, None)?;
    let apart = (walk.solution.position() - shown.position()).norm();
    // A NaN distance (no shape) is refused too.
    if apart.is_nan() || apart > tolerance_mm {
        let (a, b) = (walk.solution.position(), shown.position());
        return Err(BranchRefusal::OtherBranch {
            arrive: [a.x, a.y, a.z],
            shown: [b.x, b.y, b.z],
            apart,
        });
    }
    Ok(())
}
