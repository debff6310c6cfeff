//! `move_tip`: the commanded tip moves along a straight line (and its orientation along a slerp)
//! from where it is toward the target, at a tip speed, with inverse kinematics warm-started every
//! cycle giving the joint targets.
//!
//! The path is fixed in space and only its timing changes: when a joint's velocity or
//! acceleration limit would be exceeded, the path parameter advances more slowly, so the tip
//! stays on its line instead of individual joints being clipped (which would pull it off).
//! Everything here is allocation-free: it runs inside the cycle.

// Joint arrays in loop order read best as index loops over 0..2n.
#![allow(clippy::needless_range_loop)]

use nalgebra::{UnitQuaternion, Vector3};

use crate::kinematics::{
    IkCache, IkOptions, IkResult, IkTarget, Joints, KinError, Model, PathOptions, MAX_TUBES,
};

/// Joints in loop order: extensions of tubes 1..n, then rotations of tubes 1..n.
pub const MAX_JOINTS: usize = 2 * MAX_TUBES;

/// Per-joint velocity and acceleration limits (mm/s, mm/s^2 for extensions; rad/s, rad/s^2
/// for rotations), in loop order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointRateLimits {
    pub velocity: [f64; MAX_JOINTS],
    pub acceleration: [f64; MAX_JOINTS],
    pub n_tubes: usize,
}

impl JointRateLimits {
    /// The limits the planner uses: each stage's velocity and acceleration (`axes` in loop
    /// order) scaled by `fraction` (`[control] rate_fraction`).
    pub fn from_axes(axes: &[crate::cia402::AxisConfig], fraction: f64, n_tubes: usize) -> Self {
        let mut rates = JointRateLimits {
            velocity: [1.0; MAX_JOINTS],
            acceleration: [1.0; MAX_JOINTS],
            n_tubes,
        };
        for (j, axis) in axes.iter().enumerate().take(2 * n_tubes) {
            rates.velocity[j] = axis.max_velocity * fraction;
            rates.acceleration[j] = axis.max_acceleration * fraction;
        }
        rates
    }
}

/// How the tip moves: speed and acceleration along the path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TipMotionLimits {
    /// Tip speed along the line (mm/s).
    pub speed_mm_s: f64,
    /// Tip acceleration along the line (mm/s^2).
    pub acceleration_mm_s2: f64,
    /// Orientation counts as distance at this many mm per rad, so a pure rotation moves too.
    pub mm_per_rad: f64,
}

/// A straight-line, slerped tip path from `start` to `goal`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TipPath {
    start_position: Vector3<f64>,
    goal_position: Vector3<f64>,
    start_rotation: UnitQuaternion<f64>,
    goal_rotation: UnitQuaternion<f64>,
    /// Which parts of the pose the target constrains (as the IK target will).
    with_direction: bool,
    with_roll: bool,
    /// Path length in the combined metric (mm).
    metric_length_mm: f64,
}

impl TipPath {
    /// A path from the current tip pose to `goal`. A goal without direction keeps the start
    /// orientation free (position-only IK along the line).
    pub fn new(
        start_position: Vector3<f64>,
        start_rotation: UnitQuaternion<f64>,
        goal: &IkTarget,
        mm_per_rad: f64,
    ) -> TipPath {
        let goal_rotation = match goal.direction {
            Some(d) => match goal.roll_rad {
                Some(roll) => crate::kinematics::forward::frame_from_direction_roll(&d, roll),
                // Without a roll, turn the tangent by the shortest rotation.
                None => {
                    let z = start_rotation * Vector3::z();
                    UnitQuaternion::rotation_between(&z, &d).unwrap_or_else(|| {
                        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
                    }) * start_rotation
                }
            },
            None => start_rotation,
        };
        let linear = (goal.position_mm - start_position).norm();
        let angular = if goal.direction.is_some() {
            start_rotation.angle_to(&goal_rotation)
        } else {
            0.0
        };
        TipPath {
            start_position,
            goal_position: goal.position_mm,
            start_rotation,
            goal_rotation,
            with_direction: goal.direction.is_some(),
            with_roll: goal.roll_rad.is_some(),
            metric_length_mm: linear.max(angular * mm_per_rad),
        }
    }

    pub fn metric_length_mm(&self) -> f64 {
        self.metric_length_mm
    }

    /// The IK target at path parameter `s` in [0, 1].
    pub fn target_at(&self, s: f64) -> IkTarget {
        let s = s.clamp(0.0, 1.0);
        let position_mm = self.start_position + (self.goal_position - self.start_position) * s;
        let rotation = self
            .start_rotation
            .try_slerp(&self.goal_rotation, s, 1e-9)
            .unwrap_or(if s < 0.5 {
                self.start_rotation
            } else {
                self.goal_rotation
            });
        IkTarget {
            position_mm,
            direction: self.with_direction.then(|| rotation * Vector3::z()),
            roll_rad: (self.with_direction && self.with_roll)
                .then(|| crate::kinematics::forward::roll_of(&rotation)),
        }
    }

    /// Distance of `p` from the path's line segment (mm), for checks and tests.
    pub fn distance_from_line(&self, p: &Vector3<f64>) -> f64 {
        let d = self.goal_position - self.start_position;
        let len2 = d.norm_squared();
        if len2 < 1e-24 {
            return (p - self.start_position).norm();
        }
        let t = ((p - self.start_position).dot(&d) / len2).clamp(0.0, 1.0);
        (p - (self.start_position + d * t)).norm()
    }
}

/// Why one cycle of tip motion could not produce joint targets.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum TipMotionError {
    #[error("inverse kinematics failed at path parameter {s:.4}: {source}")]
    Kinematics {
        s: f64,
        #[source]
        source: KinError,
    },
    #[error(
        "inverse kinematics diverged at path parameter {s:.4}: the solution is {error_mm:.3} mm \
         from the path (allowed {allowed_mm:.3} mm)"
    )]
    Diverged {
        s: f64,
        error_mm: f64,
        allowed_mm: f64,
    },
}

/// What one cycle of tip motion produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TipStep {
    pub joints: Joints,
    pub ik: IkResult,
    /// Path parameter reached, 0..=1.
    pub s: f64,
    /// Fraction of the nominal path speed that the joint limits allowed this cycle (1 = none bound).
    pub speed_scale: f64,
    pub finished: bool,
    /// Braking ended: the tip is at rest on the path, short of its end.
    pub stopped: bool,
}

/// Follows a [`TipPath`] cycle by cycle.
#[derive(Debug, Clone, Copy)]
pub struct TipMotion {
    path: TipPath,
    limits: TipMotionLimits,
    s: f64,
    /// Path speed (1/s).
    s_dot: f64,
    joints: Joints,
    /// The joints at the start: the IK's near-start objective pulls toward them the whole
    /// motion, so the free joints do not drift cycle by cycle.
    start_joints: Joints,
    joint_velocity: [f64; MAX_JOINTS],
    theta: [f64; MAX_TUBES],
    /// |dq/ds| per joint from the last step, for the acceleration bound of the path.
    dq_ds: [f64; MAX_JOINTS],
    /// The IK's distance from the path that counts as divergence (mm).
    divergence_mm: f64,
    /// Decelerating to rest on the path (`stop`).
    braking: bool,
    last_ik: Option<IkResult>,
    /// The warm IK's Jacobian, carried from cycle to cycle.
    ik_cache: IkCache,
}

/// Attempts to shrink the path step when a joint limit binds, before giving up on the cycle.
const SCALING_ATTEMPTS: usize = 3;
/// Relative margin kept below a binding joint limit.
const BOUND_MARGIN: f64 = 1e-3;

impl TipMotion {
    /// Starts at `joints` (the commanded joints now) with their equilibrium angles `theta`.
    pub fn new(
        path: TipPath,
        limits: TipMotionLimits,
        joints: Joints,
        theta: &[f64],
        divergence_mm: f64,
    ) -> TipMotion {
        let mut t = [0.0; MAX_TUBES];
        t[..theta.len()].copy_from_slice(theta);
        TipMotion {
            path,
            limits,
            start_joints: joints,
            s: 0.0,
            s_dot: 0.0,
            joints,
            joint_velocity: [0.0; MAX_JOINTS],
            theta: t,
            dq_ds: [0.0; MAX_JOINTS],
            divergence_mm,
            braking: false,
            last_ik: None,
            ik_cache: IkCache::default(),
        }
    }

    /// Decelerate to rest on the path with the path's deceleration; the next steps report
    /// `stopped` once the tip is at rest.
    pub fn brake(&mut self) {
        self.braking = true;
    }

    pub fn path(&self) -> &TipPath {
        &self.path
    }

    /// The warm IK's cache (how often its Jacobian served).
    pub fn ik_cache(&self) -> &IkCache {
        &self.ik_cache
    }

    pub fn progress(&self) -> f64 {
        self.s
    }

    /// Advances one cycle of `dt` seconds and returns the joint targets for it.
    pub fn step(
        &mut self,
        model: &Model,
        rates: &JointRateLimits,
        ik_options: &IkOptions,
        dt: f64,
    ) -> Result<TipStep, TipMotionError> {
        let length = self.path.metric_length_mm().max(1e-9);
        let n = self.joints.n;
        // Nominal path speed and acceleration from the tip limits.
        let s_dot_max = self.limits.speed_mm_s / length;
        let mut s_ddot_max = self.limits.acceleration_mm_s2 / length;
        // The joints bound the path acceleration too: |q_ddot| ~ |dq/ds| s_ddot.
        for j in 0..2 * n {
            if self.dq_ds[j] > 1e-12 {
                s_ddot_max = s_ddot_max.min(rates.acceleration[j] / self.dq_ds[j]);
            }
        }
        let mut s_dot = if self.braking {
            (self.s_dot - s_ddot_max * dt).max(0.0)
        } else {
            // Speed up toward the nominal speed, and brake so that the path ends at rest.
            let braking = (2.0 * s_ddot_max * (1.0 - self.s)).max(0.0).sqrt();
            (self.s_dot + s_ddot_max * dt)
                .min(s_dot_max)
                .min(braking.max(s_ddot_max * dt))
        };
        if self.braking && s_dot <= 0.0 {
            return self.at_rest(model, ik_options);
        }
        let anchored = IkOptions {
            anchor: Some(self.start_joints),
            ..*ik_options
        };
        let ik_options = &anchored;
        let mut speed_scale = 1.0;
        for _ in 0..SCALING_ATTEMPTS {
            let s_next = (self.s + s_dot * dt).min(1.0);
            let ds = s_next - self.s;
            let ik = self.solve_at(model, s_next, ik_options)?;
            // The joints move (to first order) along dq/ds: the fastest path speed that keeps
            // every joint within its velocity limit and its acceleration from the last cycle.
            let mut dq_ds = [0.0; MAX_JOINTS];
            let mut allowed = s_dot;
            if ds > 1e-15 {
                let mut lowest = 0.0f64;
                for j in 0..2 * n {
                    let (new, old) = (&ik.joints.joint(j), &self.joints.joint(j));
                    let g = (new - old) / ds;
                    dq_ds[j] = g.abs();
                    if g.abs() < 1e-12 {
                        continue;
                    }
                    let v_prev = self.joint_velocity[j];
                    let a_dt = rates.acceleration[j] * dt;
                    let (a_lo, a_hi) = if g > 0.0 {
                        ((v_prev - a_dt) / g, (v_prev + a_dt) / g)
                    } else {
                        ((v_prev + a_dt) / g, (v_prev - a_dt) / g)
                    };
                    allowed = allowed.min(rates.velocity[j] / g.abs()).min(a_hi);
                    lowest = lowest.max(a_lo);
                }
                // Braking harder than the acceleration limits allow is not possible; velocity
                // limits win over acceleration ones (the drives ramp on their own).
                allowed = allowed.max(lowest.min(allowed)).max(0.0);
            }
            if allowed >= s_dot * (1.0 - 1e-9) {
                return self.accept(ik, s_next, s_dot, dq_ds, speed_scale, dt);
            }
            // A joint limit binds: slow the whole path so the tip stays on its line. The small
            // margin absorbs the second-order change of dq/ds over the shorter step.
            let slowed = allowed * (1.0 - BOUND_MARGIN);
            speed_scale *= slowed / s_dot;
            s_dot = slowed;
        }
        // The linearisation kept moving the bound: take the last, slowest step.
        let s_next = (self.s + s_dot * dt).min(1.0);
        let ik = self.solve_at(model, s_next, ik_options)?;
        let dq_ds = self.dq_ds;
        self.accept(ik, s_next, s_dot, dq_ds, speed_scale, dt)
    }

    fn accept(
        &mut self,
        ik: IkResult,
        s_next: f64,
        s_dot: f64,
        dq_ds: [f64; MAX_JOINTS],
        speed_scale: f64,
        dt: f64,
    ) -> Result<TipStep, TipMotionError> {
        let n = self.joints.n;
        let error_mm = self.path.distance_from_line(&ik.solution.position());
        if error_mm > self.divergence_mm {
            return Err(TipMotionError::Diverged {
                s: s_next,
                error_mm,
                allowed_mm: self.divergence_mm,
            });
        }
        for j in 0..2 * n {
            let (new, old) = (&ik.joints.joint(j), &self.joints.joint(j));
            self.joint_velocity[j] = (new - old) / dt;
        }
        if s_next > self.s {
            self.dq_ds = dq_ds;
        }
        let finished = s_next >= 1.0;
        self.last_ik = Some(ik);
        self.s = s_next;
        self.s_dot = if finished { 0.0 } else { s_dot };
        self.joints = ik.joints;
        self.theta[..n].copy_from_slice(ik.solution.theta());
        Ok(TipStep {
            joints: ik.joints,
            ik,
            s: self.s,
            speed_scale,
            finished,
            stopped: false,
        })
    }

    /// The loop's warm IK for path point `s`, following the branch from the current joints.
    fn solve_at(
        &mut self,
        model: &Model,
        s: f64,
        ik_options: &IkOptions,
    ) -> Result<IkResult, TipMotionError> {
        let n = self.joints.n;
        model
            .inverse_warm_on_path_cached(
                &self.path.target_at(s),
                &self.joints,
                &self.theta[..n],
                ik_options,
                &PathOptions::default(),
                &mut self.ik_cache,
            )
            .map_err(|source| TipMotionError::Kinematics { s, source })
    }

    /// Braking is over: the tip rests at the current path point.
    fn at_rest(
        &mut self,
        model: &Model,
        ik_options: &IkOptions,
    ) -> Result<TipStep, TipMotionError> {
        self.s_dot = 0.0;
        self.joint_velocity = [0.0; MAX_JOINTS];
        let ik = match self.last_ik {
            Some(ik) => ik,
            None => self.solve_at(model, self.s, ik_options)?,
        };
        Ok(TipStep {
            joints: self.joints,
            ik,
            s: self.s,
            speed_scale: 0.0,
            finished: false,
            stopped: true,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> Model {
        Model::bench_for_tests()
    }

    fn rates(v_mm: f64, v_rad: f64) -> JointRateLimits {
        let mut r = JointRateLimits {
            velocity: [0.0; MAX_JOINTS],
            acceleration: [0.0; MAX_JOINTS],
            n_tubes: 3,
        };
        for j in 0..3 {
            r.velocity[j] = v_mm;
            r.acceleration[j] = 10.0 * v_mm;
            r.velocity[3 + j] = v_rad;
            r.acceleration[3 + j] = 10.0 * v_rad;
        }
        r
    }

    fn start(model: &Model) -> (Joints, crate::kinematics::ForwardSolution) {
        let q = Joints::new(&[-120.0, -80.0, -40.0], &[0.3, -0.4, 0.2]).unwrap();
        let mut q = q;
        model.clamp_to_feasible(&mut q);
        let sol = model.forward(&q, None).unwrap();
        (q, sol)
    }

    fn run(
        model: &Model,
        rate: &JointRateLimits,
        goal_offset: Vector3<f64>,
        speed: f64,
    ) -> (TipPath, Vec<TipStep>, Joints) {
        let (q, sol) = start(model);
        let goal = IkTarget {
            position_mm: sol.position() + goal_offset,
            direction: None,
            roll_rad: None,
        };
        let path = TipPath::new(sol.position(), sol.tip.rotation, &goal, 20.0);
        let limits = TipMotionLimits {
            speed_mm_s: speed,
            acceleration_mm_s2: 50.0,
            mm_per_rad: 20.0,
        };
        let mut motion = TipMotion::new(path, limits, q, sol.theta(), 0.05);
        let options = IkOptions::default();
        let mut steps = Vec::new();
        for _ in 0..20_000 {
            let step = motion.step(model, rate, &options, 0.002).unwrap();
            steps.push(step);
            if step.finished {
                break;
            }
        }
        (path, steps, q)
    }

    #[test]
    fn the_tip_follows_the_line_and_arrives() {
        let model = model();
        let (path, steps, _) = run(
            &model,
            &rates(100.0, 10.0),
            Vector3::new(3.0, -2.0, 4.0),
            10.0,
        );
        let last = steps.last().unwrap();
        assert!(last.finished, "did not finish in {} cycles", steps.len());
        assert!(
            last.ik.position_error_mm < 1e-4,
            "{}",
            last.ik.position_error_mm
        );
        for s in &steps {
            let off = path.distance_from_line(&s.ik.solution.position());
            assert!(off < 1e-3, "tip left the line by {off} mm at s = {}", s.s);
        }
        // 5.4 mm at 10 mm/s with ramps: more than 0.54 s of 2 ms cycles.
        assert!(steps.len() as f64 * 0.002 > path.metric_length_mm() / 10.0);
    }

    #[test]
    fn braking_stops_the_tip_on_the_line_short_of_the_end() {
        let model = model();
        let rate = rates(100.0, 10.0);
        let (q, sol) = start(&model);
        let goal = IkTarget {
            position_mm: sol.position() + Vector3::new(3.0, -2.0, 4.0),
            direction: None,
            roll_rad: None,
        };
        let path = TipPath::new(sol.position(), sol.tip.rotation, &goal, 20.0);
        let limits = TipMotionLimits {
            speed_mm_s: 10.0,
            acceleration_mm_s2: 50.0,
            mm_per_rad: 20.0,
        };
        let mut motion = TipMotion::new(path, limits, q, sol.theta(), 0.05);
        let options = IkOptions::default();
        for _ in 0..100 {
            motion.step(&model, &rate, &options, 0.002).unwrap();
        }
        let s_at_brake = motion.progress();
        motion.brake();
        let mut stopped = None;
        for _ in 0..1000 {
            let step = motion.step(&model, &rate, &options, 0.002).unwrap();
            assert!(!step.finished);
            let off = path.distance_from_line(&step.ik.solution.position());
            assert!(off < 1e-3, "braking left the line by {off} mm");
            if step.stopped {
                stopped = Some(step.s);
                break;
            }
        }
        let s_stop = stopped.expect("braking never came to rest");
        assert!(
            s_stop > s_at_brake && s_stop < 1.0,
            "{s_at_brake} -> {s_stop}"
        );
    }

    #[test]
    fn binding_joint_limits_slow_the_path_but_keep_the_tip_on_it() {
        let model = model();
        let slow = rates(0.5, 0.05);
        let (path, steps, start_q) = run(&model, &slow, Vector3::new(3.0, -2.0, 4.0), 20.0);
        let l = steps.last().unwrap();
        let holds = steps.iter().filter(|s| s.speed_scale == 0.0).count();
        let scaled = steps.iter().filter(|s| s.speed_scale < 1.0).count();
        assert!(
            l.finished,
            "s = {}, holds {holds}, scaled {scaled} of {}",
            l.s,
            steps.len()
        );
        assert!(steps.iter().any(|s| s.speed_scale < 1.0), "no limit bound");
        let mut prev = start_q;
        for s in &steps {
            for j in 0..6 {
                let (new, old) = (&s.joints.joint(j), &prev.joint(j));
                let v = (new - old).abs() / 0.002;
                assert!(v <= slow.velocity[j] * (1.0 + 1e-6), "joint {j} at {v}/s");
            }
            let off = path.distance_from_line(&s.ik.solution.position());
            assert!(off < 1e-3, "tip left the line by {off} mm");
            prev = s.joints;
        }
    }

    #[test]
    fn per_cycle_ik_follows_the_branch_where_the_straight_shape_is_another() {
        // The middle tube wound to 3.2 rad from 0: the tubes sit on the branch the winding
        // reached, while the shape from the straight configuration there is the other one
        // (several mm away). A move_tip of 3 mm from there must stay on the wound branch every
        // cycle: each cycle's shape is Newton's from the last cycle's angles (the continuation
        // of that step), the tip stays on the line, and it arrives.
        let model = model();
        let from = Joints::new(&[-150.0, -110.0, -70.0], &[0.0, 0.0, 0.0]).unwrap();
        let q = Joints::new(&[-150.0, -110.0, -70.0], &[0.0, 3.2, 0.0]).unwrap();
        let wound = model
            .follow_path_from_rest(&from, &q, &PathOptions::default(), false)
            .unwrap();
        assert!(wound.holds());
        let straight = model.forward(&q, None).unwrap();
        assert!((straight.position() - wound.solution.position()).norm() > 1.0);
        let goal = IkTarget {
            position_mm: wound.solution.position() + Vector3::new(1.0, -2.0, 2.0),
            direction: None,
            roll_rad: None,
        };
        let path = TipPath::new(
            wound.solution.position(),
            wound.solution.tip.rotation,
            &goal,
            20.0,
        );
        let limits = TipMotionLimits {
            speed_mm_s: 5.0,
            acceleration_mm_s2: 50.0,
            mm_per_rad: 20.0,
        };
        let mut motion = TipMotion::new(path, limits, q, wound.solution.theta(), 0.05);
        let options = IkOptions::control_loop();
        let rate = rates(10.0, 2.0);
        let mut theta = wound.solution.equilibrium.theta_rad;
        let mut apart_min = f64::INFINITY;
        let mut last = None;
        for _ in 0..5_000 {
            let step = motion.step(&model, &rate, &options, 0.002).unwrap();
            let newton = model.forward(&step.joints, Some(&theta[..3])).unwrap();
            assert!((newton.position() - step.ik.solution.position()).norm() < 1e-8);
            assert!(path.distance_from_line(&step.ik.solution.position()) < 0.05);
            let rest = model.forward(&step.joints, None).unwrap();
            apart_min = apart_min.min((rest.position() - newton.position()).norm());
            theta = step.ik.solution.equilibrium.theta_rad;
            last = Some(step);
            if step.finished {
                break;
            }
        }
        let last = last.unwrap();
        assert!(last.finished);
        assert!(last.ik.reachable);
        assert!((last.ik.solution.position() - goal.position_mm).norm() < 1e-6);
        // Most cycles stepped with the Jacobian carried from an earlier one (each checked
        // above against Newton at the answer's joints).
        let cache = motion.ik_cache();
        assert!(cache.reused > 4 * cache.taken, "{cache:?}");
        // The whole way, the straight configuration's shape was another branch.
        assert!(apart_min > 1.0, "branches only {apart_min} mm apart");
    }
}
