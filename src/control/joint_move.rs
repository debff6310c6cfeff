//! `move_joints`: a time-synchronised, jerk-limited joint trajectory (Ruckig, via `rsruckig`).
//!
//! Phase synchronisation makes every joint follow the same normalised profile, so the motion
//! is a straight line in joint space: the telescoping constraints and travel limits are linear
//! inequalities (a convex set), hence a line between two feasible configurations stays
//! feasible all the way. Strain and elastic stability are not convex; the caller samples the
//! planned trajectory with [`JointTrajectory::sample`] and checks them before the motion starts.
//!
//! Planning allocates (the trajectory holds a `Vec` of profiles) and runs off the loop;
//! sampling does not allocate and runs in the cycle.

// Joint arrays in loop order read best as index loops over 0..2n.
#![allow(clippy::needless_range_loop)]

use rsruckig::prelude::*;

use super::tip_path::{JointRateLimits, MAX_JOINTS};
use crate::kinematics::{Joints, MAX_TUBES};

/// Why a joint move could not be planned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum JointMoveError {
    #[error("move_joints: {field}[{index}] limit must be positive and finite, got {value}")]
    BadLimit {
        field: &'static str,
        index: usize,
        value: f64,
    },
    #[error("move_joints: duration_s must be positive and finite, got {0}")]
    BadDuration(f64),
    /// The trajectory library found no trajectory; its own report (kilobytes of internals)
    /// goes to the debug log, not to the operator.
    #[error(
        "move_joints: no trajectory within the stages' velocity, acceleration and jerk limits \
         reaches the target (and lasts duration_s, when given)"
    )]
    Planner,
}

/// A planned joint trajectory from rest to rest.
#[derive(Debug, Clone)]
pub struct JointTrajectory {
    trajectory: Trajectory<MAX_JOINTS>,
    n_tubes: usize,
}

/// Joint position and velocity at one instant of a trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointSample {
    pub joints: Joints,
    pub velocity: [f64; MAX_JOINTS],
}

impl JointTrajectory {
    /// Plans from `start` to `target` (both feasible) within `rates` and `jerk`, taking at least
    /// `min_duration_s` when given.
    pub fn plan(
        start: &Joints,
        target: &Joints,
        rates: &JointRateLimits,
        jerk: &[f64; MAX_JOINTS],
        min_duration_s: Option<f64>,
    ) -> Result<JointTrajectory, JointMoveError> {
        let n = start.n;
        let dofs = 2 * n;
        for j in 0..dofs {
            for (field, value) in [
                ("velocity", rates.velocity[j]),
                ("acceleration", rates.acceleration[j]),
                ("jerk", jerk[j]),
            ] {
                if !(value.is_finite() && value > 0.0) {
                    return Err(JointMoveError::BadLimit {
                        field,
                        index: j,
                        value,
                    });
                }
            }
        }
        if let Some(d) = min_duration_s {
            if !(d.is_finite() && d > 0.0) {
                return Err(JointMoveError::BadDuration(d));
            }
        }
        let mut input = InputParameter::<MAX_JOINTS>::new(None);
        input.synchronization = Synchronization::Phase;
        input.minimum_duration = min_duration_s;
        for j in 0..MAX_JOINTS {
            let used = j < dofs;
            input.enabled[j] = used;
            input.current_position[j] = if used { start.joint(j) } else { 0.0 };
            input.target_position[j] = if used { target.joint(j) } else { 0.0 };
            input.current_velocity[j] = 0.0;
            input.current_acceleration[j] = 0.0;
            input.target_velocity[j] = 0.0;
            input.target_acceleration[j] = 0.0;
            // Unused joints still need valid limits; they stay at 0.
            input.max_velocity[j] = if used { rates.velocity[j] } else { 1.0 };
            input.max_acceleration[j] = if used { rates.acceleration[j] } else { 1.0 };
            input.max_jerk[j] = if used { jerk[j] } else { 1.0 };
        }
        let mut otg = Ruckig::<MAX_JOINTS, ThrowErrorHandler>::new(None, 0.001);
        let mut trajectory = Trajectory::<MAX_JOINTS>::new(None);
        match otg.calculate(&input, &mut trajectory) {
            Ok(RuckigResult::Working) | Ok(RuckigResult::Finished) => Ok(JointTrajectory {
                trajectory,
                n_tubes: n,
            }),
            Ok(other) => {
                tracing::debug!(result = ?other, "the joint trajectory was not planned");
                Err(JointMoveError::Planner)
            }
            Err(e) => {
                tracing::debug!(error = %e, "the joint trajectory was not planned");
                Err(JointMoveError::Planner)
            }
        }
    }

    pub fn duration_s(&self) -> f64 {
        self.trajectory.get_duration()
    }

    /// The joints at `t` seconds from the start (clamped to the trajectory). Allocation-free.
    pub fn sample(&self, t: f64) -> JointSample {
        let t = t.clamp(0.0, self.duration_s());
        let mut position = DataArrayOrVec::<f64, MAX_JOINTS>::new(None, 0.0);
        let mut velocity = DataArrayOrVec::<f64, MAX_JOINTS>::new(None, 0.0);
        let mut section = None;
        self.trajectory.at_time(
            t,
            &mut Some(&mut position),
            &mut Some(&mut velocity),
            &mut None,
            &mut None,
            &mut section,
        );
        let n = self.n_tubes;
        let mut joints = Joints {
            beta_mm: [0.0; MAX_TUBES],
            alpha_rad: [0.0; MAX_TUBES],
            n,
        };
        let mut v = [0.0; MAX_JOINTS];
        for j in 0..2 * n {
            v[j] = velocity[j];
            if j < n {
                joints.beta_mm[j] = position[j];
            } else {
                joints.alpha_rad[j - n] = position[j];
            }
        }
        JointSample {
            joints,
            velocity: v,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> (JointRateLimits, [f64; MAX_JOINTS]) {
        let mut r = JointRateLimits {
            velocity: [0.0; MAX_JOINTS],
            acceleration: [0.0; MAX_JOINTS],
            n_tubes: 3,
        };
        let mut jerk = [0.0; MAX_JOINTS];
        for j in 0..6 {
            r.velocity[j] = if j < 3 { 10.0 } else { 1.0 };
            r.acceleration[j] = 5.0 * r.velocity[j];
            jerk[j] = 50.0 * r.velocity[j];
        }
        (r, jerk)
    }

    #[test]
    fn every_joint_arrives_together_on_a_straight_joint_space_line() {
        let (rates, jerk) = limits();
        let a = Joints::new(&[-100.0, -60.0, -30.0], &[0.0, 0.5, -0.5]).unwrap();
        let b = Joints::new(&[-90.0, -58.0, -35.0], &[1.0, 0.2, 0.5]).unwrap();
        let plan = JointTrajectory::plan(&a, &b, &rates, &jerk, None).unwrap();
        let d = plan.duration_s();
        assert!(
            d > 1.0,
            "a 10 mm / 1 rad move within these limits takes over a second: {d}"
        );
        let end = plan.sample(d);
        for j in 0..6 {
            assert!((end.joints.joint(j) - b.joint(j)).abs() < 1e-9, "joint {j}");
            assert!(end.velocity[j].abs() < 1e-9);
        }
        // Phase synchronisation: at every instant each joint has covered the same fraction.
        for k in 1..20 {
            let s = plan.sample(d * k as f64 / 20.0);
            let frac0 = (s.joints.beta_mm[0] - a.beta_mm[0]) / (b.beta_mm[0] - a.beta_mm[0]);
            for j in 0..6 {
                let f = (s.joints.joint(j) - a.joint(j)) / (b.joint(j) - a.joint(j));
                assert!(
                    (f - frac0).abs() < 1e-6,
                    "joint {j} at {f}, joint 0 at {frac0}"
                );
                assert!(s.velocity[j].abs() <= rates.velocity[j] * (1.0 + 1e-9));
            }
        }
    }

    #[test]
    fn a_minimum_duration_stretches_the_move() {
        let (rates, jerk) = limits();
        let a = Joints::new(&[-100.0, -60.0, -30.0], &[0.0, 0.0, 0.0]).unwrap();
        let b = Joints::new(&[-99.0, -60.0, -30.0], &[0.0, 0.0, 0.0]).unwrap();
        let fast = JointTrajectory::plan(&a, &b, &rates, &jerk, None).unwrap();
        let slow = JointTrajectory::plan(&a, &b, &rates, &jerk, Some(5.0)).unwrap();
        assert!(fast.duration_s() < 5.0);
        assert!(
            (slow.duration_s() - 5.0).abs() < 1e-6,
            "{}",
            slow.duration_s()
        );
    }

    #[test]
    fn bad_limits_are_named() {
        let (mut rates, jerk) = limits();
        rates.velocity[4] = 0.0;
        let a = Joints::new(&[-100.0, -60.0, -30.0], &[0.0, 0.0, 0.0]).unwrap();
        let err = JointTrajectory::plan(&a, &a, &rates, &jerk, None).unwrap_err();
        assert_eq!(
            err.to_string(),
            "move_joints: velocity[4] limit must be positive and finite, got 0"
        );
    }
}
