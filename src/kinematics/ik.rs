//! Inverse kinematics: damped least squares (Levenberg-Marquardt) on the model, with every
//! iterate projected onto the feasible joint set, so no result breaks the telescoping
//! constraints or the travel limits. Allocation-free.

use nalgebra::Vector3;

use super::forward::frame_from_direction_roll;
use super::linalg::{cholesky_solve, lu_solve};
use super::{ForwardSolution, Jacobian, Joints, KinError, Model, MAX_TUBES};

const MAX_JOINTS: usize = 2 * MAX_TUBES;
/// Travel (2 per tube) and telescoping (2 per pair) constraints.
const MAX_CONSTRAINTS: usize = 4 * MAX_TUBES - 2;
/// Joints plus at most one active constraint per extension.
const KKT: usize = MAX_JOINTS + MAX_TUBES;

/// What the tip should reach: a position, optionally a tangent direction, optionally also the
/// roll about it (full pose; roll in the convention of [`super::forward::roll_of`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkTarget {
    pub position_mm: Vector3<f64>,
    /// Unit tangent; normalised by [`IkTarget::new`].
    pub direction: Option<Vector3<f64>>,
    pub roll_rad: Option<f64>,
}

/// Why a target is unusable.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum TargetError {
    #[error("{field} is not finite")]
    NonFinite { field: &'static str },
    #[error("direction has zero length")]
    ZeroDirection,
    #[error("roll_rad needs a direction")]
    RollWithoutDirection,
    #[error("{field} = {value:e} is outside [-{max}, {max}] {unit}")]
    OutOfRange {
        field: &'static str,
        value: f64,
        max: f64,
        unit: &'static str,
    },
}

/// Largest tip coordinate a target may have (mm): far beyond any cannula's reach, and small
/// enough that distances and their squares stay finite.
pub const MAX_TARGET_MM: f64 = 1e4;
/// Largest roll a target may ask for (rad).
pub const MAX_TARGET_ROLL_RAD: f64 = 1e3;

impl IkTarget {
    /// A checked target; the direction is normalised.
    pub fn new(
        position_mm: [f64; 3],
        direction: Option<[f64; 3]>,
        roll_rad: Option<f64>,
    ) -> Result<IkTarget, TargetError> {
        if position_mm.iter().any(|v| !v.is_finite()) {
            return Err(TargetError::NonFinite {
                field: "position_mm",
            });
        }
        if let Some(&value) = position_mm.iter().find(|v| v.abs() > MAX_TARGET_MM) {
            return Err(TargetError::OutOfRange {
                field: "position_mm",
                value,
                max: MAX_TARGET_MM,
                unit: "mm",
            });
        }
        let direction = match direction {
            None => None,
            Some(d) => {
                if d.iter().any(|v| !v.is_finite()) {
                    return Err(TargetError::NonFinite { field: "direction" });
                }
                // Scale by the largest component first: the norm of [1e308, 1e308, 0] would
                // overflow to infinity and the "normalised" direction become zero.
                let v = Vector3::from(d);
                let scale = v.amax();
                if scale <= 1e-12 {
                    return Err(TargetError::ZeroDirection);
                }
                let v = v / scale;
                Some(v / v.norm())
            }
        };
        if let Some(r) = roll_rad {
            if !r.is_finite() {
                return Err(TargetError::NonFinite { field: "roll_rad" });
            }
            if r.abs() > MAX_TARGET_ROLL_RAD {
                return Err(TargetError::OutOfRange {
                    field: "roll_rad",
                    value: r,
                    max: MAX_TARGET_ROLL_RAD,
                    unit: "rad",
                });
            }
            if direction.is_none() {
                return Err(TargetError::RollWithoutDirection);
            }
        }
        Ok(IkTarget {
            position_mm: Vector3::from(position_mm),
            direction,
            roll_rad,
        })
    }

    /// The position and tangent of a forward solution (roll too when `with_roll`).
    pub fn from_solution(sol: &ForwardSolution, with_direction: bool, with_roll: bool) -> IkTarget {
        IkTarget {
            position_mm: sol.position(),
            direction: with_direction.then(|| sol.direction()),
            roll_rad: (with_direction && with_roll)
                .then(|| super::forward::roll_of(&sol.tip.rotation)),
        }
    }
}

/// Solver settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkOptions {
    pub max_iterations: u32,
    /// Reachable when the position error is at most this...
    pub position_tolerance_mm: f64,
    /// ...and the direction (and roll) errors at most this.
    pub angle_tolerance_rad: f64,
    /// Weight of angular residuals against position residuals (mm per rad).
    pub orientation_weight_mm_per_rad: f64,
    /// Initial Levenberg-Marquardt damping, relative to the diagonal of J^T J.
    pub initial_damping: f64,
    /// Extra starts (spread rotations, mid-travel extensions) tried when a run ends unreachable.
    pub restarts: u32,
    /// Null-space steps on the secondary objectives ([`super::redundancy`]) once the target
    /// is reached; 0 leaves the answer where the metric's minimum-norm steps put it.
    pub null_space_iterations: u32,
    /// The null-space steps move the joints at most this many times the task distance at the
    /// start (both in mm, rotations in the joint metric), so a small tip move stays a small
    /// joint move and a solve that starts on the target does not move.
    pub null_step_ratio: f64,
    /// Include the stability and strain margins (finite-difference gradients, 2n equilibria
    /// per null-space step) in the objective.
    pub margin_objectives: bool,
    /// The joints the near-start objective pulls toward; `None`: the solve's initial joints.
    pub anchor: Option<Joints>,
}

impl Default for IkOptions {
    fn default() -> Self {
        IkOptions {
            max_iterations: 60,
            position_tolerance_mm: 1e-7,
            angle_tolerance_rad: 1e-8,
            orientation_weight_mm_per_rad: 20.0,
            initial_damping: 1e-3,
            restarts: 0,
            null_space_iterations: 8,
            null_step_ratio: 1.0,
            margin_objectives: true,
            anchor: None,
        }
    }
}

impl IkOptions {
    /// Settings for the 2 ms control loop: a warm solve from the current joints rarely needs
    /// more than 3 iterations; capping them bounds the worst case (an unreachable target) to a
    /// few tens of microseconds. The result is the best feasible configuration found so far.
    /// Of the secondary objectives only the cheap ones (near the start, away from the travel
    /// limits), one null-space step per cycle: the margin gradients cost 2n equilibria.
    pub fn control_loop() -> IkOptions {
        IkOptions {
            max_iterations: 6,
            null_space_iterations: 1,
            margin_objectives: false,
            ..IkOptions::default()
        }
    }
}

/// The outcome of an inverse kinematics solve. `joints` are always feasible and finite.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkResult {
    pub joints: Joints,
    /// Forward solution at `joints` (its angles warm-start the next solve).
    pub solution: ForwardSolution,
    /// The solver stopped on its criteria (target reached or no further progress possible).
    pub converged: bool,
    /// The target was reached within the tolerances; otherwise `joints` is the closest found.
    pub reachable: bool,
    pub position_error_mm: f64,
    pub direction_error_rad: f64,
    pub roll_error_rad: f64,
    pub iterations: u32,
}

/// The control loop's warm-solve state, carried from one cycle to the next: the last Jacobian
/// the solver took, with the joints and tube angles it was taken at. A solve that starts within
/// [`JACOBIAN_REUSE_MM`] of those joints (in the joint metric) and [`JACOBIAN_REUSE_RAD`] of those
/// angles (the same branch) steps with it instead of taking a new one: a Jacobian costs about
/// three equilibria, and from one cycle to the next it hardly changes. The Jacobian only shapes
/// the steps: every iterate's tip, and so the answer's, comes from an equilibrium solve at its
/// joints, and a step that converges slowly (or fails) takes a fresh Jacobian, which then
/// replaces the cached one. One cache belongs to one model and one sequence of solves.
#[derive(Debug, Clone, Copy, Default)]
pub struct IkCache {
    entry: Option<CachedJacobian>,
    /// Solves that started with the cached Jacobian.
    pub reused: u32,
    /// Jacobians taken (a solve may take more than one).
    pub taken: u32,
}

#[derive(Debug, Clone, Copy)]
struct CachedJacobian {
    joints: Joints,
    theta: [f64; MAX_TUBES],
    jacobian: Jacobian,
}

/// A cached Jacobian serves solves that start within this distance (mm, rotations in the joint
/// metric) of the joints it was taken at.
pub const JACOBIAN_REUSE_MM: f64 = 0.5;
/// ...and whose start angles are within this of the angles it was taken at (rad, each tube).
pub const JACOBIAN_REUSE_RAD: f64 = 0.05;

impl IkCache {
    /// Forget the cached Jacobian (the next solve takes a fresh one).
    pub fn clear(&mut self) {
        self.entry = None;
    }

    /// The cached Jacobian, when it serves a solve starting at `q` in the angles `theta`.
    pub(crate) fn valid_for(
        &self,
        model: &Model,
        q: &Joints,
        theta: &[f64; MAX_TUBES],
    ) -> Option<&Jacobian> {
        let c = self.entry.as_ref()?;
        let n = model.n;
        if c.joints.n != n || c.jacobian.n != n {
            return None;
        }
        let metric = model.redundancy.metric(n);
        let d2: f64 = (0..n)
            .map(|i| {
                let db = q.beta_mm[i] - c.joints.beta_mm[i];
                let da = q.alpha_rad[i] - c.joints.alpha_rad[i];
                metric[i] * db * db + metric[n + i] * da * da
            })
            .sum();
        let same_branch = (0..n).all(|i| (theta[i] - c.theta[i]).abs() <= JACOBIAN_REUSE_RAD);
        // `d2 <=` is false for NaN: a broken entry is never used.
        (d2 <= JACOBIAN_REUSE_MM * JACOBIAN_REUSE_MM && same_branch).then_some(&c.jacobian)
    }

    #[cfg(test)]
    pub(crate) fn set_for_test(
        &mut self,
        joints: Joints,
        theta: [f64; MAX_TUBES],
        jacobian: Jacobian,
    ) {
        self.entry = Some(CachedJacobian {
            joints,
            theta,
            jacobian,
        });
    }
}

/// Precomputed configurations spread over the joint space with their tip poses: the seeds of a
/// cold inverse kinematics solve (built once, off the loop; searching it does not allocate).
#[derive(Debug, Clone)]
pub struct SeedTable {
    pub(crate) entries: Vec<Seed>,
}

#[derive(Debug, Clone, Copy)]
pub(crate) struct Seed {
    pub(crate) joints: Joints,
    pub(crate) theta: [f64; MAX_TUBES],
    position: Vector3<f64>,
    direction: Vector3<f64>,
}

impl SeedTable {
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

/// How many of the nearest seeds a cold solve tries.
pub(crate) const COLD_SEEDS: usize = 16;

/// The radical inverse of `k` in `base` (a Halton coordinate in [0, 1)).
pub(crate) fn halton(mut k: usize, base: usize) -> f64 {
    let (mut f, mut r) = (1.0, 0.0);
    while k > 0 {
        f /= base as f64;
        r += f * (k % base) as f64;
        k /= base;
    }
    r
}

/// Indices of the seeds whose tips are nearest the target (position, and direction weighted by
/// the orientation weight), nearest first; `usize::MAX` marks unused slots.
pub(crate) fn nearest_seeds(
    target: &IkTarget,
    seeds: &SeedTable,
    options: &IkOptions,
) -> [usize; COLD_SEEDS] {
    let w2 = options.orientation_weight_mm_per_rad.powi(2);
    let mut best_idx = [usize::MAX; COLD_SEEDS];
    let mut best_cost = [f64::INFINITY; COLD_SEEDS];
    for (k, s) in seeds.entries.iter().enumerate() {
        let mut c = (s.position - target.position_mm).norm_squared();
        if let Some(d) = target.direction {
            c += w2 * (s.direction - d).norm_squared();
        }
        if c < best_cost[COLD_SEEDS - 1] {
            let mut j = COLD_SEEDS - 1;
            while j > 0 && best_cost[j - 1] > c {
                best_cost[j] = best_cost[j - 1];
                best_idx[j] = best_idx[j - 1];
                j -= 1;
            }
            best_cost[j] = c;
            best_idx[j] = k;
        }
    }
    best_idx
}

/// Residual with up to six rows and its size.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Residual {
    pub(crate) r: [f64; 6],
    pub(crate) m: usize,
    pub(crate) position_error: f64,
    pub(crate) direction_error: f64,
    pub(crate) roll_error: f64,
}

/// The target is reached within the options' tolerances.
pub(crate) fn reached(r: &Residual, options: &IkOptions) -> bool {
    r.position_error <= options.position_tolerance_mm
        && r.direction_error <= options.angle_tolerance_rad
        && r.roll_error <= options.angle_tolerance_rad
}

/// Largest null-space step (mm, in the joint metric).
const MAX_NULL_STEP_MM: f64 = 5.0;
/// Halvings of a null-space step before the phase stops.
const NULL_BACKTRACKS: u32 = 5;
/// LM iterations that bring a null-space step back onto the target.
const NULL_CORRECTION_ITERATIONS: u32 = 4;

/// The state of a Levenberg-Marquardt run.
#[derive(Clone, Copy)]
struct Lm {
    q: Joints,
    eq: super::Equilibrium,
    tip: nalgebra::Isometry3<f64>,
    res: Residual,
    cost: f64,
    /// The last Jacobian taken (or the cache's), and whether this solve took it.
    jac: Option<Jacobian>,
    jac_taken: Option<(Joints, [f64; MAX_TUBES])>,
    /// Residual Jacobian rows (m x 2n) and `J^T J`, from the last refresh.
    jr: [[f64; MAX_JOINTS]; 6],
    a: [[f64; MAX_JOINTS]; MAX_JOINTS],
    /// Damping diagonal (the joint metric, scaled).
    d: [f64; MAX_JOINTS],
    lambda: f64,
    need_jacobian: bool,
    iterations: u32,
    /// Jacobians taken.
    jacobians: u32,
    converged: bool,
}

impl Residual {
    pub(crate) fn cost(&self) -> f64 {
        0.5 * self.r[..self.m].iter().map(|v| v * v).sum::<f64>()
    }
}

impl Model {
    pub(crate) fn residual(
        &self,
        target: &IkTarget,
        tip: &nalgebra::Isometry3<f64>,
        w: f64,
    ) -> Residual {
        let dp = tip.translation.vector - target.position_mm;
        let mut res = Residual {
            r: [dp.x, dp.y, dp.z, 0.0, 0.0, 0.0],
            m: 3,
            position_error: dp.norm(),
            direction_error: 0.0,
            roll_error: 0.0,
        };
        if let Some(dir) = target.direction {
            let z = tip.rotation * Vector3::z();
            res.direction_error = z.cross(&dir).norm().atan2(z.dot(&dir));
            let e = match target.roll_rad {
                None => z - dir,
                Some(roll) => {
                    let want = frame_from_direction_roll(&dir, roll);
                    let err = tip.rotation * want.inverse();
                    let rel = want.inverse() * tip.rotation;
                    let x = rel * Vector3::x();
                    res.roll_error = x.y.atan2(x.x).abs();
                    err.scaled_axis()
                }
            };
            res.r[3..6].copy_from_slice(&[w * e.x, w * e.y, w * e.z]);
            res.m = 6;
        }
        res
    }

    /// Equilibrium and tip pose without the strain and stability extras (the LM inner loop).
    fn pose_only(
        &self,
        q: &Joints,
        warm: &[f64],
    ) -> Result<(super::Equilibrium, nalgebra::Isometry3<f64>), KinError> {
        let eq = self.equilibrium_in(self.regions(q), &q.alpha_rad, Some(warm))?;
        let tip = self.tip_pose(&eq.regions, eq.theta_rad[0]);
        Ok((eq, tip))
    }

    /// Samples `samples` configurations over the feasible set (a Halton sequence in the unit
    /// coordinates of [`Model::joints_from_unit`], rotations over a full turn) for cold solves.
    pub fn seed_table(&self, samples: usize) -> SeedTable {
        const PRIMES: [usize; 2 * MAX_TUBES] = [2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37];
        let n = self.n;
        let mut entries = Vec::with_capacity(samples);
        for k in 1..=samples {
            let mut u = [0.0; MAX_TUBES];
            let mut a = [0.0; MAX_TUBES];
            for i in 0..n {
                u[i] = halton(k, PRIMES[i]);
                a[i] = std::f64::consts::TAU * (halton(k, PRIMES[n + i]) - 0.5);
            }
            let q = self.joints_from_unit(&u[..n], &a[..n]);
            if let Ok(sol) = self.forward(&q, None) {
                entries.push(Seed {
                    joints: q,
                    theta: sol.equilibrium.theta_rad,
                    position: sol.position(),
                    direction: sol.direction(),
                });
            }
        }
        SeedTable { entries }
    }

    /// A cold solve: the LM run from the seeds nearest the target (in tip position and
    /// direction), best result kept; stops at the first that reaches the target.
    pub fn inverse_cold(
        &self,
        target: &IkTarget,
        seeds: &SeedTable,
        options: &IkOptions,
    ) -> Result<IkResult, KinError> {
        let best_idx = nearest_seeds(target, seeds, options);
        let single = IkOptions {
            restarts: 0,
            ..*options
        };
        let mut best: Option<IkResult> = None;
        let mut iterations = 0;
        for &k in best_idx.iter().filter(|&&k| k != usize::MAX) {
            let s = &seeds.entries[k];
            let r = self.inverse_once(target, &s.joints, Some(&s.theta[..self.n]), &single)?;
            iterations += r.iterations;
            let better = match &best {
                None => true,
                Some(b) => {
                    r.position_error_mm + r.direction_error_rad
                        < b.position_error_mm + b.direction_error_rad
                }
            };
            if better {
                best = Some(r);
            }
            if r.reachable {
                break;
            }
        }
        let home = self.home();
        let mut result = match best {
            Some(b) => b,
            None => self.inverse(target, &home, None, options)?,
        };
        if !result.reachable && options.restarts > 0 {
            let r = self.inverse(target, &home, None, options)?;
            iterations += r.iterations;
            if r.reachable || r.position_error_mm < result.position_error_mm {
                result = r;
            }
        }
        result.iterations = iterations.max(result.iterations);
        Ok(result)
    }

    /// Solves for joints reaching `target`, starting from `initial` (projected onto the feasible
    /// set first) and warm-starting the equilibrium from `warm_theta` when given.
    pub fn inverse(
        &self,
        target: &IkTarget,
        initial: &Joints,
        warm_theta: Option<&[f64]>,
        options: &IkOptions,
    ) -> Result<IkResult, KinError> {
        self.check_shape(initial)?;
        let mut best = self.inverse_once(target, initial, warm_theta, options)?;
        let mut attempt = 0;
        while !best.reachable && attempt < options.restarts {
            attempt += 1;
            let start = self.restart_seed(initial, attempt, options.restarts);
            if let Ok(r) = self.inverse_once(target, &start, None, options) {
                let better = r.reachable
                    || r.position_error_mm + r.direction_error_rad
                        < best.position_error_mm + best.direction_error_rad;
                let iterations = best.iterations + r.iterations;
                if better {
                    best = r;
                }
                best.iterations = iterations;
            }
        }
        Ok(best)
    }

    /// A deterministic spread of starting points: rotations fanned out, extensions mid-travel.
    pub(crate) fn restart_seed(&self, initial: &Joints, attempt: u32, total: u32) -> Joints {
        let mut q = *initial;
        let frac = attempt as f64 / (total + 1) as f64;
        for i in 0..self.n {
            let t = &self.tubes[i];
            let golden = 0.618_033_988_749_895 * (i as f64 + 1.0);
            q.alpha_rad[i] = initial.alpha_rad[i]
                + std::f64::consts::TAU * ((frac + golden * attempt as f64) % 1.0);
            let mid = 0.5 * (t.feasible_min_mm + t.feasible_max_mm);
            q.beta_mm[i] = mid + (frac - 0.5) * 0.5 * (t.feasible_max_mm - t.feasible_min_mm);
        }
        self.clamp_to_feasible(&mut q);
        q
    }

    pub(crate) fn inverse_once(
        &self,
        target: &IkTarget,
        initial: &Joints,
        warm_theta: Option<&[f64]>,
        options: &IkOptions,
    ) -> Result<IkResult, KinError> {
        let (st, _) = self.solve_state(target, initial, warm_theta, options, None)?;
        Ok(self.result_of(&st, options, true))
    }

    /// The answer of a solve's final state, with the full forward solution at its joints (or,
    /// without `full`, only its equilibrium and tip: no margin and strain).
    fn result_of(&self, st: &Lm, options: &IkOptions, full: bool) -> IkResult {
        let reachable = reached(&st.res, options);
        IkResult {
            joints: st.q,
            solution: if full {
                self.solution_from(st.eq)
            } else {
                self.solution_light(st.eq, st.tip)
            },
            converged: st.converged || reachable,
            reachable,
            position_error_mm: st.res.position_error,
            direction_error_rad: st.res.direction_error,
            roll_error_rad: st.res.roll_error,
            iterations: st.iterations,
        }
    }

    /// The warm solve the control loop runs: [`Model::inverse`] without restarts, starting with
    /// the cache's Jacobian when it serves (and leaving the last Jacobian taken in it). Besides
    /// the answer, the start's equilibrium when the start was feasible as given (`initial` is
    /// then the start exactly, and the equilibrium the one at `initial` from `warm_theta`).
    pub(crate) fn inverse_warm_cached(
        &self,
        target: &IkTarget,
        initial: &Joints,
        warm_theta: &[f64],
        options: &IkOptions,
        cache: &mut IkCache,
    ) -> Result<(IkResult, Option<super::Equilibrium>), KinError> {
        self.check_shape(initial)?;
        let (st, start) =
            self.solve_state(target, initial, Some(warm_theta), options, Some(cache))?;
        if let (Some(jacobian), Some((joints, theta))) = (st.jac, st.jac_taken) {
            cache.entry = Some(CachedJacobian {
                joints,
                theta,
                jacobian,
            });
        }
        let start_eq = (start.0 == *initial).then_some(start.1);
        // The caller reports the continuation's equilibrium: no margin and strain work here.
        Ok((self.result_of(&st, options, false), start_eq))
    }

    /// The LM run and the null-space phase from `initial` (projected onto the feasible set):
    /// the final state, and the projected start with its equilibrium.
    fn solve_state(
        &self,
        target: &IkTarget,
        initial: &Joints,
        warm_theta: Option<&[f64]>,
        options: &IkOptions,
        mut cache: Option<&mut IkCache>,
    ) -> Result<(Lm, (Joints, super::Equilibrium)), KinError> {
        let n = self.n;
        let w = options.orientation_weight_mm_per_rad;
        let mut q = *initial;
        self.clamp_to_feasible(&mut q);
        let start_theta: &[f64] = match warm_theta {
            Some(t) => t,
            None => &q.alpha_rad[..n],
        };
        let (eq, tip) = self.pose_only(&q, start_theta)?;
        let res = self.residual(target, &tip, w);
        // The task distance at the start (mm, angles in their weight): the null-space budget.
        let task_distance = res.position_error + w * (res.direction_error + res.roll_error);
        let mut st = Lm {
            q,
            eq,
            tip,
            cost: res.cost(),
            res,
            jac: None,
            jac_taken: None,
            jr: [[0.0; MAX_JOINTS]; 6],
            a: [[0.0; MAX_JOINTS]; MAX_JOINTS],
            d: [0.0; MAX_JOINTS],
            lambda: options.initial_damping,
            need_jacobian: true,
            iterations: 0,
            jacobians: 0,
            converged: false,
        };
        if let Some(c) = cache.as_deref_mut() {
            if let Some(jac) = c.valid_for(self, &q, &eq.theta_rad).copied() {
                // Stepping with it: the first step is then not "fresh" (a failure or a slow
                // convergence takes a new Jacobian).
                self.lm_rows(target, &mut st, &jac, w);
                st.jac = Some(jac);
                c.reused += 1;
            }
        }
        self.lm_run(target, &mut st, options, options.max_iterations);
        // A budget within the position tolerance (a start already on the target: the loop
        // holding still) would move the joints by less than the tolerance: no null-space step.
        let budget = options.null_step_ratio * task_distance;
        if options.null_space_iterations > 0
            && reached(&st.res, options)
            && budget > options.position_tolerance_mm
        {
            let anchor = options.anchor.unwrap_or(q);
            self.null_space_phase(target, &mut st, &anchor, options, budget);
        }
        if let Some(c) = cache {
            c.taken += st.jacobians;
        }
        Ok((st, (q, eq)))
    }

    /// The residual Jacobian (m x 2n rows), `J^T J` and the damping diagonal at the state's
    /// joints: the joint metric `W` scaled to the mean diagonal of `J^T J`, so the damped
    /// step tends to the `W`-minimum-norm step as the damping falls. `false` when the Jacobian
    /// fails (at a snap).
    fn lm_jacobian(&self, target: &IkTarget, st: &mut Lm, w: f64) -> bool {
        let sol = self.solution_light(st.eq, st.tip);
        let jac = match self.jacobian(&st.q, &sol) {
            Ok(j) => j,
            Err(_) => return false,
        };
        st.jac = Some(jac);
        st.jac_taken = Some((st.q, st.eq.theta_rad));
        st.jacobians += 1;
        self.lm_rows(target, st, &jac, w);
        true
    }

    /// The residual rows, `J^T J` and the damping diagonal from a tip Jacobian (the state's own
    /// or a cached one) at the state's tip direction.
    fn lm_rows(&self, target: &IkTarget, st: &mut Lm, jac: &Jacobian, w: f64) {
        let n = self.n;
        let nj = 2 * n;
        let z = st.tip.rotation * Vector3::z();
        for c in 0..nj {
            let v = jac.linear.column(c);
            let om = Vector3::new(
                jac.angular[(0, c)],
                jac.angular[(1, c)],
                jac.angular[(2, c)],
            );
            st.jr[0][c] = v[0];
            st.jr[1][c] = v[1];
            st.jr[2][c] = v[2];
            if st.res.m == 6 {
                let d = if target.roll_rad.is_some() {
                    om
                } else {
                    om.cross(&z)
                };
                st.jr[3][c] = w * d.x;
                st.jr[4][c] = w * d.y;
                st.jr[5][c] = w * d.z;
            }
        }
        for i in 0..nj {
            for k in i..nj {
                let s: f64 = (0..st.res.m).map(|r| st.jr[r][i] * st.jr[r][k]).sum();
                st.a[i][k] = s;
                st.a[k][i] = s;
            }
        }
        let metric = self.redundancy.metric(n);
        let trace_a: f64 = (0..nj).map(|i| st.a[i][i]).sum();
        let trace_w: f64 = metric[..nj].iter().sum();
        let scale = trace_a / trace_w;
        for i in 0..nj {
            st.d[i] = scale * metric[i] + 1e-6;
        }
        st.need_jacobian = false;
    }

    /// Levenberg-Marquardt iterations on the task from the state, at most `max_iterations`.
    fn lm_run(&self, target: &IkTarget, st: &mut Lm, options: &IkOptions, max_iterations: u32) {
        let n = self.n;
        let nj = 2 * n;
        let w = options.orientation_weight_mm_per_rad;
        let mut iterations = 0;
        while iterations < max_iterations {
            if reached(&st.res, options) {
                st.converged = true;
                break;
            }
            iterations += 1;
            // The Jacobian is refreshed only when the last step converged slowly: near the
            // target the previous one is accurate enough and costs 5x an evaluation.
            let fresh = st.need_jacobian;
            if st.need_jacobian && !self.lm_jacobian(target, st, w) {
                break;
            }
            let mut g = [0.0; MAX_JOINTS];
            for i in 0..nj {
                g[i] = (0..st.res.m).map(|r| st.jr[r][i] * st.res.r[r]).sum();
            }
            let gmax = g[..nj].iter().fold(0.0f64, |m, v| m.max(v.abs()));
            if gmax < 1e-15 {
                if !fresh {
                    st.need_jacobian = true;
                    continue;
                }
                st.converged = true; // stationary: a local minimum of the residual
                break;
            }
            let mut accepted = false;
            let mut stalled = false;
            for _ in 0..12 {
                let mut damped = st.a;
                for (i, row) in damped.iter_mut().enumerate().take(nj) {
                    row[i] += st.lambda * st.d[i];
                }
                let Some(dq) = self.constrained_step(&damped, &g, &st.q) else {
                    st.lambda *= 10.0;
                    continue;
                };
                if dq[..nj].iter().any(|v| !v.is_finite()) {
                    st.lambda *= 10.0;
                    continue;
                }
                let mut trial = st.q;
                for i in 0..n {
                    trial.beta_mm[i] += dq[i];
                    trial.alpha_rad[i] += dq[n + i];
                }
                self.clamp_to_feasible(&mut trial);
                let moved = (0..n)
                    .map(|i| {
                        (trial.beta_mm[i] - st.q.beta_mm[i])
                            .abs()
                            .max((trial.alpha_rad[i] - st.q.alpha_rad[i]).abs())
                    })
                    .fold(0.0, f64::max);
                if moved < 1e-14 {
                    stalled = true;
                    break;
                }
                if let Ok((teq, ttip)) = self.pose_only(&trial, &st.eq.theta_rad[..n]) {
                    let tres = self.residual(target, &ttip, w);
                    let tcost = tres.cost();
                    if tcost < st.cost {
                        st.need_jacobian = tcost > 1e-4 * st.cost;
                        st.q = trial;
                        st.eq = teq;
                        st.tip = ttip;
                        st.res = tres;
                        st.cost = tcost;
                        // The floor keeps the metric's share of the step well defined (the
                        // null space of J^T J is decided by the damping alone).
                        st.lambda = (st.lambda * 0.1).max(1e-9);
                        accepted = true;
                        break;
                    }
                }
                st.lambda *= 10.0;
            }
            if !accepted && !fresh {
                st.need_jacobian = true;
                st.lambda = options.initial_damping;
                continue;
            }
            if !accepted {
                // No descent even with heavy damping: a local minimum (or a bound) stops us.
                st.converged = stalled || st.lambda > 1e6;
                break;
            }
        }
        st.iterations += iterations;
    }

    /// Once the target is reached: steps down the secondary objective in the `W`-weighted null
    /// space of the task Jacobian, `dq = -t N W^-1 grad f` with
    /// `N = I - W^-1 J^T (J W^-1 J^T)^-1 J`, each corrected back onto the target by a few LM
    /// iterations and kept only when the target is still reached and `f` fell (halving `t`
    /// otherwise). The joints move at most `budget` (mm, in the metric) in all.
    fn null_space_phase(
        &self,
        target: &IkTarget,
        st: &mut Lm,
        anchor: &Joints,
        options: &IkOptions,
        mut budget: f64,
    ) {
        let n = self.n;
        let nj = 2 * n;
        let m = st.res.m;
        let margins = options.margin_objectives;
        let r = &self.redundancy;
        if !r.has_objectives(margins) || m >= nj {
            return;
        }
        let w = options.orientation_weight_mm_per_rad;
        let metric = r.metric(n);
        let mut f = self.objective(&st.q, &st.eq, anchor, margins);
        for k in 0..options.null_space_iterations {
            if budget.is_nan() || budget <= 1e-9 {
                break;
            }
            // The LM's last Jacobian (or the cache's) is a few small steps old: a solve without
            // the margin objectives (the loop's) projects with it, and its correction steps
            // take a fresh one if they converge slowly; with them (off the loop), a fresh one
            // when the LM's last step converged slowly, and after every null-space step.
            let refresh = st.jac.is_none() || (margins && (st.need_jacobian || k > 0));
            if refresh {
                if !self.lm_jacobian(target, st, w) {
                    break;
                }
            } else {
                st.need_jacobian = false;
            }
            let Some(grad) = self.objective_gradient(&st.q, &st.eq, anchor, margins) else {
                break;
            };
            let mut z = [0.0; MAX_JOINTS];
            for i in 0..nj {
                z[i] = -grad[i] / metric[i];
            }
            // u = (J W^-1 J^T)^-1 J z, regularised for a rank-deficient task (a direction).
            let mut jwj = [[0.0; 6]; 6];
            let mut jz = [0.0; 6];
            for a in 0..m {
                jz[a] = (0..nj).map(|c| st.jr[a][c] * z[c]).sum();
                for b in a..m {
                    let s: f64 = (0..nj).map(|c| st.jr[a][c] * st.jr[b][c] / metric[c]).sum();
                    jwj[a][b] = s;
                    jwj[b][a] = s;
                }
            }
            let trace: f64 = (0..m).map(|a| jwj[a][a]).sum();
            for (a, row) in jwj.iter_mut().enumerate().take(m) {
                row[a] += 1e-10 * trace + 1e-300;
            }
            let Some(u) = cholesky_solve(&jwj, m, &jz) else {
                break;
            };
            let mut dir = z;
            for c in 0..nj {
                dir[c] -= (0..m).map(|a| st.jr[a][c] * u[a]).sum::<f64>() / metric[c];
            }
            let norm = (0..nj)
                .map(|c| metric[c] * dir[c] * dir[c])
                .sum::<f64>()
                .sqrt();
            if norm.is_nan() || norm <= 1e-12 || norm.is_infinite() {
                break;
            }
            // The near-start term's Newton step, within the budget and the step cap.
            let mut t = (1.0 / r.weight_near_start.max(1e-3))
                .min(budget / norm)
                .min(MAX_NULL_STEP_MM / norm);
            let mut accepted = false;
            for _ in 0..NULL_BACKTRACKS {
                let mut q = st.q;
                for i in 0..n {
                    q.beta_mm[i] += t * dir[i];
                    q.alpha_rad[i] += t * dir[n + i];
                }
                self.clamp_to_feasible(&mut q);
                if let Ok((eq, tip)) = self.pose_only(&q, &st.eq.theta_rad[..n]) {
                    let res = self.residual(target, &tip, w);
                    let mut trial = Lm {
                        q,
                        eq,
                        tip,
                        cost: res.cost(),
                        res,
                        iterations: 0,
                        jacobians: 0,
                        converged: false,
                        ..*st
                    };
                    self.lm_run(target, &mut trial, options, NULL_CORRECTION_ITERATIONS);
                    st.iterations += trial.iterations;
                    st.jacobians += trial.jacobians;
                    if reached(&trial.res, options) {
                        let ft = self.objective(&trial.q, &trial.eq, anchor, margins);
                        if ft < f - 1e-12 * (1.0 + f.abs()) {
                            let moved = (0..n)
                                .map(|i| {
                                    let db = trial.q.beta_mm[i] - st.q.beta_mm[i];
                                    let da = trial.q.alpha_rad[i] - st.q.alpha_rad[i];
                                    metric[i] * db * db + metric[n + i] * da * da
                                })
                                .sum::<f64>()
                                .sqrt();
                            budget -= moved;
                            trial.iterations = st.iterations;
                            trial.jacobians = st.jacobians;
                            trial.converged = true;
                            *st = trial;
                            f = ft;
                            accepted = true;
                            break;
                        }
                    }
                }
                t *= 0.5;
            }
            if !accepted {
                break;
            }
        }
    }

    /// The joint constraints as rows `c . beta <= b`: travel bounds, base order, tip order.
    fn constraints(
        &self,
    ) -> (
        [[f64; MAX_TUBES]; MAX_CONSTRAINTS],
        [f64; MAX_CONSTRAINTS],
        usize,
    ) {
        let mut c = [[0.0; MAX_TUBES]; MAX_CONSTRAINTS];
        let mut b = [0.0; MAX_CONSTRAINTS];
        let mut m = 0;
        for i in 0..self.n {
            let t = &self.tubes[i];
            c[m][i] = 1.0;
            b[m] = t.extension_max_mm;
            m += 1;
            c[m][i] = -1.0;
            b[m] = -t.extension_min_mm;
            m += 1;
            if i + 1 < self.n {
                // beta_i - beta_i+1 <= 0 and beta_i+1 - beta_i <= L_i - L_i+1.
                c[m][i] = 1.0;
                c[m][i + 1] = -1.0;
                m += 1;
                c[m][i] = -1.0;
                c[m][i + 1] = 1.0;
                b[m] = t.length_mm() - self.tubes[i + 1].length_mm();
                m += 1;
            }
        }
        (c, b, m)
    }

    /// The damped Gauss-Newton step `M dq = -g` with the constraints active at `q` that the
    /// step would break held as equalities (an active set, via the KKT system), so that steps
    /// slide along the bounds instead of being cut by the projection.
    fn constrained_step(
        &self,
        damped: &[[f64; MAX_JOINTS]; MAX_JOINTS],
        g: &[f64; MAX_JOINTS],
        q: &Joints,
    ) -> Option<[f64; MAX_JOINTS]> {
        let n = self.n;
        let nj = 2 * n;
        let (c, b, m) = self.constraints();
        let mut active = [0usize; MAX_TUBES];
        let mut na = 0;
        let mut rhs = [0.0; MAX_JOINTS];
        for i in 0..nj {
            rhs[i] = -g[i];
        }
        let mut dq = cholesky_solve(damped, nj, &rhs)?;
        while na < n {
            // The most violated constraint among those at their bound.
            let mut worst = None;
            let mut worst_rate = 1e-12;
            for k in 0..m {
                let slack = b[k] - (0..n).map(|i| c[k][i] * q.beta_mm[i]).sum::<f64>();
                if slack > 1e-7 || active[..na].contains(&k) {
                    continue;
                }
                let rate: f64 = (0..n).map(|i| c[k][i] * dq[i]).sum();
                if rate > worst_rate {
                    worst_rate = rate;
                    worst = Some(k);
                }
            }
            let Some(k) = worst else { break };
            active[na] = k;
            na += 1;
            let size = nj + na;
            let mut kkt = [[0.0; KKT]; KKT];
            let mut r = [[0.0; 1]; KKT];
            for i in 0..nj {
                kkt[i][..nj].copy_from_slice(&damped[i][..nj]);
                r[i][0] = -g[i];
            }
            for (row, &k) in active[..na].iter().enumerate() {
                for i in 0..n {
                    kkt[nj + row][i] = c[k][i];
                    kkt[i][nj + row] = c[k][i];
                }
            }
            match lu_solve(&kkt, size, &r, 1) {
                Some(x) => {
                    for i in 0..nj {
                        dq[i] = x[i][0];
                    }
                }
                None => break, // dependent constraints: keep the last step
            }
        }
        Some(dq)
    }

    /// A forward solution without the eigenvalue and strain work (for the Jacobian inside LM).
    fn solution_light(
        &self,
        eq: super::Equilibrium,
        tip: nalgebra::Isometry3<f64>,
    ) -> ForwardSolution {
        ForwardSolution {
            tip,
            equilibrium: eq,
            stability_margin: f64::NAN,
            stable: false,
            max_strain: [0.0; MAX_TUBES],
            strain_ok: false,
        }
    }
}
