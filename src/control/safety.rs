//! The safe set the controller keeps the tubes in, checked before a motion starts and on every
//! cycle: telescoping constraints and travel limits, strain within each tube's recoverable
//! limit, elastic stability (the smallest Hessian eigenvalue of the energy stays above a margin,
//! away from the snap near 180 degrees), and commanded-vs-measured following error.
//!
//! Every check is allocation-free and returns a [`Violation`] that says which tube or joint,
//! the value and the bound, so an operator reading the refusal or the fault knows why.

// Joint arrays in loop order read best as index loops over 0..2n.
#![allow(clippy::needless_range_loop)]

use serde::{Deserialize, Serialize};

use super::tip_path::{TipPath, MAX_JOINTS};
use crate::cia402::AxisConfig;
use crate::kinematics::{
    ForwardSolution, IkOptions, Joints, KinError, LimitError, Model, MAX_TUBES,
};

/// Safety margins (`[safety]` in the configuration); every key has a default.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// Fraction of each tube's recoverable strain the controller allows (0..1].
    pub strain_fraction: f64,
    /// Smallest allowed stability margin (smallest energy-Hessian eigenvalue, N mm / rad).
    pub min_stability_margin_nmm_per_rad: f64,
    /// Largest commanded-vs-measured difference of an extension stage (mm).
    pub following_error_mm: f64,
    /// Largest commanded-vs-measured difference of a rotary stage (rad).
    pub following_error_rad: f64,
    /// IK solutions farther than this from the commanded tip path are a divergence (mm).
    pub ik_divergence_mm: f64,
    /// Path points checked per mm of a `move_tip` path before it starts (at least 10 in all).
    pub precheck_points_per_mm: f64,
    /// A target counts as reachable when the IK gets the tip this close (mm) ...
    pub reach_tolerance_mm: f64,
    /// ... and its tangent (and roll, when asked) this close (rad).
    pub reach_tolerance_rad: f64,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        SafetyConfig {
            strain_fraction: 0.9,
            min_stability_margin_nmm_per_rad: 0.5,
            following_error_mm: 2.0,
            following_error_rad: 0.2,
            ik_divergence_mm: 0.05,
            precheck_points_per_mm: 4.0,
            reach_tolerance_mm: 0.01,
            reach_tolerance_rad: 1e-3,
        }
    }
}

impl SafetyConfig {
    /// Checks the values, naming the `[safety]` key that is wrong.
    pub fn validate(&self) -> Result<(), String> {
        // Each margin in (0, max]: beyond the maximum it is a typo (and the precheck's point
        // count would not fit in memory or time).
        let ranges = [
            (
                "min_stability_margin_nmm_per_rad",
                self.min_stability_margin_nmm_per_rad,
                1e6,
                "N mm/rad",
            ),
            ("following_error_mm", self.following_error_mm, 100.0, "mm"),
            ("following_error_rad", self.following_error_rad, 10.0, "rad"),
            ("ik_divergence_mm", self.ik_divergence_mm, 10.0, "mm"),
            (
                "precheck_points_per_mm",
                self.precheck_points_per_mm,
                1_000.0,
                "points/mm",
            ),
            ("reach_tolerance_mm", self.reach_tolerance_mm, 10.0, "mm"),
            ("reach_tolerance_rad", self.reach_tolerance_rad, 1.0, "rad"),
        ];
        for (key, v, max, unit) in ranges {
            if !(v.is_finite() && v > 0.0 && v <= max) {
                return Err(format!(
                    "safety.{key} must lie in (0, {max}] {unit}, got {v}"
                ));
            }
        }
        if !(self.strain_fraction > 0.0 && self.strain_fraction <= 1.0) {
            return Err(format!(
                "safety.strain_fraction must be in (0, 1], got {}",
                self.strain_fraction
            ));
        }
        Ok(())
    }
}

/// A way in which a configuration or a cycle leaves the safe set.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum Violation {
    #[error(transparent)]
    Limit(#[from] LimitError),
    #[error(
        "tube {tube} would be strained to {strain:.4}, over {allowed:.4} \
         ({fraction:.0} % of its recoverable {limit:.3})",
        fraction = 100.0 * .allowed / .limit
    )]
    Strain {
        tube: usize,
        strain: f64,
        allowed: f64,
        limit: f64,
    },
    #[error(
        "elastic stability margin {margin:.4} N mm/rad is below {min:.4}: \
         the tubes are close to snapping"
    )]
    Stability { margin: f64, min: f64 },
    #[error(
        "joint {joint} ({name}) would be at {value:.4} {unit}, outside its stage's travel \
         [{min:.4}, {max:.4}] {unit}"
    )]
    StageTravel {
        joint: usize,
        name: &'static str,
        value: f64,
        min: f64,
        max: f64,
        unit: &'static str,
    },
    #[error(
        "joint {joint} ({name}) follows {error:.4} {unit} behind its target, over {allowed:.4}"
    )]
    FollowingError {
        joint: usize,
        name: &'static str,
        error: f64,
        allowed: f64,
        unit: &'static str,
    },
}

/// Why a motion was refused before it started.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum Refusal {
    #[error("the target is not reachable: the closest configuration is {error_mm:.3} mm away")]
    Unreachable { error_mm: f64 },
    #[error(
        "the straight path leaves the workspace at {fraction:.0} % of the way: the tip cannot \
         follow the line there (it would be {off_mm:.3} mm off it)",
        fraction = 100.0 * .s
    )]
    LeavesWorkspace { s: f64, off_mm: f64 },
    #[error("the path leaves the safe set at {fraction:.0} % of the way: {violation}", fraction = 100.0 * .s)]
    PathUnsafe { s: f64, violation: Violation },
    #[error("the target leaves the safe set: {0}")]
    TargetUnsafe(Violation),
    #[error("the model cannot be solved along the path at {fraction:.0} % of the way: {source}", fraction = 100.0 * .s)]
    Kinematics {
        s: f64,
        #[source]
        source: KinError,
    },
}

/// Each stage's travel in loop order (mm or rad), from `[[axes]]`: the cycle faults on a
/// command outside it, so every motion is checked against it before it starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StageTravel {
    min: [f64; MAX_JOINTS],
    max: [f64; MAX_JOINTS],
}

impl StageTravel {
    /// From the stages in loop order (extensions of tubes 1..n, then rotations).
    pub fn from_axes(axes: &[AxisConfig]) -> StageTravel {
        let mut travel = StageTravel {
            min: [f64::NEG_INFINITY; MAX_JOINTS],
            max: [f64::INFINITY; MAX_JOINTS],
        };
        for (j, axis) in axes.iter().enumerate().take(MAX_JOINTS) {
            travel.min[j] = axis.min;
            travel.max[j] = axis.max;
        }
        travel
    }
}

/// The checks, with the margins they use.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Safety {
    config: SafetyConfig,
    stages: Option<StageTravel>,
}

impl Safety {
    pub fn new(config: SafetyConfig) -> Safety {
        Safety {
            config,
            stages: None,
        }
    }

    /// The same checks, with the stages' travel added to the motion prechecks.
    pub fn with_stage_travel(self, stages: StageTravel) -> Safety {
        Safety {
            stages: Some(stages),
            ..self
        }
    }

    /// Every joint inside its stage's travel (always true without `[[axes]]`).
    pub fn check_stage_travel(&self, joints: &Joints) -> Result<(), Violation> {
        let Some(stages) = &self.stages else {
            return Ok(());
        };
        let n = joints.n;
        for j in 0..2 * n {
            let value = joints.joint(j);
            if !(value >= stages.min[j] && value <= stages.max[j]) {
                let (name, unit) = if j < n {
                    ("extension", "mm")
                } else {
                    ("rotation", "rad")
                };
                return Err(Violation::StageTravel {
                    joint: j,
                    name,
                    value,
                    min: stages.min[j],
                    max: stages.max[j],
                    unit,
                });
            }
        }
        Ok(())
    }

    /// Everything a cycle checks on a configuration: stage travel, then limits, strain and
    /// stability.
    pub fn check_whole(
        &self,
        model: &Model,
        joints: &Joints,
        solution: &ForwardSolution,
    ) -> Result<(), Violation> {
        self.check_stage_travel(joints)?;
        self.check_configuration(model, joints, solution)
    }

    /// The end of a joint-space motion: model limits (travel, telescoping) and stage travel.
    /// A joint-space line between two such points stays inside both (convex sets), so the
    /// path check only needs strain and stability.
    pub fn check_joint_target(&self, model: &Model, target: &Joints) -> Result<(), Violation> {
        match model.check_joints(target) {
            Ok(()) => {}
            Err(KinError::Limit(limit)) => return Err(Violation::Limit(limit)),
            // Joints::new and the planner only build joints of the model's shape.
            Err(_) => {}
        }
        self.check_stage_travel(target)
    }

    /// A jog from `start` at joint velocity `velocity` (loop order), over `horizon_s`: the
    /// most the loop moves before the jog's deadman (plus braking) unless it is renewed, and
    /// each renewal is checked again. Samples the line as the loop clamps it to the feasible
    /// set and checks every cycle check on each sample.
    pub fn precheck_jog_joints(
        &self,
        model: &Model,
        start: &Joints,
        start_theta: &[f64],
        velocity: &[f64; MAX_JOINTS],
        horizon_s: f64,
    ) -> Result<(), Refusal> {
        let points = 10usize;
        let mut theta = [0.0; MAX_TUBES];
        theta[..start_theta.len()].copy_from_slice(start_theta);
        for k in 1..=points {
            let s = k as f64 / points as f64;
            let mut q = *start;
            for j in 0..2 * start.n {
                q.set_joint(j, start.joint(j) + velocity[j] * horizon_s * s);
            }
            model.clamp_to_feasible(&mut q);
            let solution = model
                .forward(&q, Some(&theta[..q.n]))
                .map_err(|source| Refusal::Kinematics { s, source })?;
            self.check_whole(model, &q, &solution)
                .map_err(|violation| Refusal::PathUnsafe { s, violation })?;
            theta[..q.n].copy_from_slice(solution.theta());
        }
        Ok(())
    }

    /// A tip jog from `start` (tip at `tip_mm`) at `velocity_mm_s` over `horizon_s`, followed
    /// with warm IK as the loop does, every cycle check on each sample.
    #[allow(clippy::too_many_arguments)]
    pub fn precheck_jog_tip(
        &self,
        model: &Model,
        start: &Joints,
        start_theta: &[f64],
        tip_mm: &nalgebra::Vector3<f64>,
        velocity_mm_s: &nalgebra::Vector3<f64>,
        horizon_s: f64,
        ik_options: &IkOptions,
    ) -> Result<(), Refusal> {
        let points = 10usize;
        let mut joints = *start;
        let mut theta = [0.0; MAX_TUBES];
        theta[..start_theta.len()].copy_from_slice(start_theta);
        for k in 1..=points {
            let s = k as f64 / points as f64;
            let target = crate::kinematics::IkTarget {
                position_mm: tip_mm + velocity_mm_s * (horizon_s * s),
                direction: None,
                roll_rad: None,
            };
            let ik = model
                .inverse(&target, &joints, Some(&theta[..joints.n]), ik_options)
                .map_err(|source| Refusal::Kinematics { s, source })?;
            self.check_whole(model, &ik.joints, &ik.solution)
                .map_err(|violation| Refusal::PathUnsafe { s, violation })?;
            joints = ik.joints;
            theta[..joints.n].copy_from_slice(ik.solution.theta());
        }
        Ok(())
    }

    pub fn config(&self) -> &SafetyConfig {
        &self.config
    }

    /// Limits, strain and stability of one configuration and its solved shape.
    pub fn check_configuration(
        &self,
        model: &Model,
        joints: &Joints,
        solution: &ForwardSolution,
    ) -> Result<(), Violation> {
        match model.check_joints(joints) {
            Ok(()) => {}
            Err(KinError::Limit(limit)) => return Err(Violation::Limit(limit)),
            // A shape error cannot come from joints the controller built for this model.
            Err(_) => {}
        }
        for (i, tube) in model.tubes().iter().enumerate() {
            let limit = tube.strain_limit;
            let allowed = limit * self.config.strain_fraction;
            let strain = solution.max_strain[i];
            if strain > allowed {
                return Err(Violation::Strain {
                    tube: i + 1,
                    strain,
                    allowed,
                    limit,
                });
            }
        }
        let min = self.config.min_stability_margin_nmm_per_rad;
        // A NaN margin (no converged shape) is unsafe too.
        if solution.stability_margin.is_nan() || solution.stability_margin < min {
            return Err(Violation::Stability {
                margin: solution.stability_margin,
                min,
            });
        }
        Ok(())
    }

    /// Commanded against measured joints, per stage.
    pub fn check_following(&self, commanded: &Joints, measured: &Joints) -> Result<(), Violation> {
        let n = commanded.n;
        for j in 0..2 * n {
            let (c, m, allowed, name, unit) = if j < n {
                (
                    commanded.beta_mm[j],
                    measured.beta_mm[j],
                    self.config.following_error_mm,
                    "extension",
                    "mm",
                )
            } else {
                (
                    commanded.alpha_rad[j - n],
                    measured.alpha_rad[j - n],
                    self.config.following_error_rad,
                    "rotation",
                    "rad",
                )
            };
            let error = (c - m).abs();
            if error > allowed {
                return Err(Violation::FollowingError {
                    joint: j,
                    name,
                    error,
                    allowed,
                    unit,
                });
            }
        }
        Ok(())
    }

    /// Walks a `move_tip` path with warm-started IK before it starts: the target must be
    /// reachable and every checked point inside the safe set. Runs off the loop.
    pub fn precheck_tip_path(
        &self,
        model: &Model,
        path: &TipPath,
        start: &Joints,
        start_theta: &[f64],
        ik_options: &IkOptions,
    ) -> Result<Joints, Refusal> {
        let points = ((path.metric_length_mm() * self.config.precheck_points_per_mm).ceil()
            as usize)
            .max(10);
        let mut joints = *start;
        let mut theta = [0.0; MAX_TUBES];
        theta[..start_theta.len()].copy_from_slice(start_theta);
        // The loop's choice of joints is what is checked: its objectives (near the motion's
        // start, away from the travel limits; not the margins, which the loop does not steer).
        let loop_like = IkOptions::control_loop();
        let anchored = IkOptions {
            anchor: Some(*start),
            null_space_iterations: loop_like.null_space_iterations,
            margin_objectives: loop_like.margin_objectives,
            ..*ik_options
        };
        let ik_options = &anchored;
        for k in 1..=points {
            let s = k as f64 / points as f64;
            let target = path.target_at(s);
            let ik = model
                .inverse(&target, &joints, Some(&theta[..joints.n]), ik_options)
                .map_err(|source| Refusal::Kinematics { s, source })?;
            let reached = ik.position_error_mm <= self.config.reach_tolerance_mm
                && ik.direction_error_rad <= self.config.reach_tolerance_rad
                && ik.roll_error_rad <= self.config.reach_tolerance_rad;
            if k == points && !reached {
                return Err(Refusal::Unreachable {
                    error_mm: ik.position_error_mm,
                });
            }
            let off = path.distance_from_line(&ik.solution.position());
            if off > self.config.ik_divergence_mm {
                // Part of the line is outside the workspace (or beyond the branch the tubes
                // are on), even where its end may be reachable.
                return Err(Refusal::LeavesWorkspace { s, off_mm: off });
            }
            self.check_whole(model, &ik.joints, &ik.solution)
                .map_err(|violation| {
                    if k == points {
                        Refusal::TargetUnsafe(violation)
                    } else {
                        Refusal::PathUnsafe { s, violation }
                    }
                })?;
            joints = ik.joints;
            theta[..joints.n].copy_from_slice(ik.solution.theta());
        }
        Ok(joints)
    }

    /// Whether the end of a motion is reachable at all, from the best of a table of seeds
    /// (the path check then tells whether the straight line to it can be followed).
    pub fn check_target_reachable(
        &self,
        model: &Model,
        target: &crate::kinematics::IkTarget,
        seeds: &crate::kinematics::ik::SeedTable,
    ) -> Result<(), Refusal> {
        let ik = model
            .inverse_cold(target, seeds, &IkOptions::default())
            .map_err(|source| Refusal::Kinematics { s: 1.0, source })?;
        let reached = ik.position_error_mm <= self.config.reach_tolerance_mm
            && ik.direction_error_rad <= self.config.reach_tolerance_rad
            && ik.roll_error_rad <= self.config.reach_tolerance_rad;
        if reached {
            Ok(())
        } else {
            Err(Refusal::Unreachable {
                error_mm: ik.position_error_mm,
            })
        }
    }

    /// Samples a planned joint trajectory and checks each point (limits, strain, stability).
    pub fn precheck_joint_path(
        &self,
        model: &Model,
        sample: impl Fn(f64) -> Joints,
        duration_s: f64,
        start_theta: &[f64],
    ) -> Result<(), Refusal> {
        let points = 50usize;
        let mut theta = [0.0; MAX_TUBES];
        theta[..start_theta.len()].copy_from_slice(start_theta);
        for k in 1..=points {
            let s = k as f64 / points as f64;
            let q = sample(duration_s * s);
            let n = q.n;
            let solution = model
                .forward(&q, Some(&theta[..n]))
                .map_err(|source| Refusal::Kinematics { s, source })?;
            self.check_configuration(model, &q, &solution)
                .map_err(|violation| {
                    if k == points {
                        Refusal::TargetUnsafe(violation)
                    } else {
                        Refusal::PathUnsafe { s, violation }
                    }
                })?;
            theta[..n].copy_from_slice(solution.theta());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::IkTarget;
    use nalgebra::Vector3;

    fn model() -> Model {
        Model::bench_for_tests()
    }

    fn start(model: &Model) -> (Joints, ForwardSolution) {
        let mut q = Joints::new(&[-120.0, -80.0, -40.0], &[0.3, -0.4, 0.2]).unwrap();
        model.clamp_to_feasible(&mut q);
        let sol = model.forward(&q, None).unwrap();
        (q, sol)
    }

    #[test]
    fn a_reachable_nearby_target_passes_the_precheck() {
        let model = model();
        let safety = Safety::new(SafetyConfig::default());
        let (q, sol) = start(&model);
        safety.check_configuration(&model, &q, &sol).unwrap();
        let goal = IkTarget {
            position_mm: sol.position() + Vector3::new(2.0, 1.0, 3.0),
            direction: None,
            roll_rad: None,
        };
        let path = TipPath::new(sol.position(), sol.tip.rotation, &goal, 20.0);
        let end = safety
            .precheck_tip_path(&model, &path, &q, sol.theta(), &IkOptions::default())
            .unwrap();
        let reached = model.forward(&end, None).unwrap().position();
        assert!((reached - goal.position_mm).norm() < 1e-4);
    }

    #[test]
    fn a_target_beyond_the_workspace_is_refused_as_unreachable() {
        let model = model();
        let safety = Safety::new(SafetyConfig::default());
        let (q, sol) = start(&model);
        // Far past the fully extended inner tube.
        let goal = IkTarget {
            position_mm: Vector3::new(0.0, 0.0, 1000.0),
            direction: None,
            roll_rad: None,
        };
        let path = TipPath::new(sol.position(), sol.tip.rotation, &goal, 20.0);
        let err = safety
            .precheck_tip_path(&model, &path, &q, sol.theta(), &IkOptions::default())
            .unwrap_err();
        assert!(matches!(err, Refusal::LeavesWorkspace { .. }), "{err}");
        let seeds = model.seed_table(512);
        match safety.check_target_reachable(&model, &goal, &seeds) {
            Err(Refusal::Unreachable { error_mm }) => {
                assert!(error_mm > 500.0, "900 mm out is far: {error_mm}")
            }
            other => panic!("expected unreachable, got {other:?}"),
        }
        let near = IkTarget {
            position_mm: sol.position() + Vector3::new(1.0, 0.0, 0.0),
            direction: None,
            roll_rad: None,
        };
        safety
            .check_target_reachable(&model, &near, &seeds)
            .unwrap();
    }

    #[test]
    fn a_tight_strain_fraction_refuses_the_configuration_naming_the_tube() {
        let model = model();
        let (q, sol) = start(&model);
        let worst = (0..3)
            .max_by(|&a, &b| {
                let ra = sol.max_strain[a] / model.tubes()[a].strain_limit;
                let rb = sol.max_strain[b] / model.tubes()[b].strain_limit;
                ra.total_cmp(&rb)
            })
            .unwrap();
        let fraction = 0.5 * sol.max_strain[worst] / model.tubes()[worst].strain_limit;
        let safety = Safety::new(SafetyConfig {
            strain_fraction: fraction,
            ..SafetyConfig::default()
        });
        match safety.check_configuration(&model, &q, &sol) {
            Err(Violation::Strain { tube, .. }) => assert!((1..=3).contains(&tube)),
            other => panic!("expected a strain violation, got {other:?}"),
        }
    }

    #[test]
    fn an_unstable_margin_is_refused() {
        let model = model();
        let (q, sol) = start(&model);
        let safety = Safety::new(SafetyConfig {
            min_stability_margin_nmm_per_rad: sol.stability_margin * 2.0,
            ..SafetyConfig::default()
        });
        let err = safety.check_configuration(&model, &q, &sol).unwrap_err();
        assert!(matches!(err, Violation::Stability { .. }), "{err}");
        assert!(err.to_string().contains("snapping"));
    }

    #[test]
    fn following_error_names_the_joint_and_unit() {
        let safety = Safety::new(SafetyConfig::default());
        let c = Joints::new(&[-100.0, -60.0, -30.0], &[0.0, 0.0, 0.0]).unwrap();
        let mut m = c;
        safety.check_following(&c, &m).unwrap();
        m.alpha_rad[1] = 0.5;
        let err = safety.check_following(&c, &m).unwrap_err();
        assert_eq!(
            err.to_string(),
            "joint 4 (rotation) follows 0.5000 rad behind its target, over 0.2000"
        );
    }

    #[test]
    fn bad_margins_name_the_key() {
        let cfg = SafetyConfig {
            following_error_mm: -1.0,
            ..SafetyConfig::default()
        };
        assert_eq!(
            cfg.validate().unwrap_err(),
            "safety.following_error_mm must lie in (0, 100] mm, got -1"
        );
    }
}
