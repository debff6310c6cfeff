//! Continuation: the equilibrium followed along the straight joint-space line from a start
//! (joints and the tube angles the cannula is in there) to an end, which is what `move_joints`
//! drives (a phase-synchronised trajectory). The bench design is multi-stable, so the shape at
//! given joints depends on the way there; this is the model of that way.
//!
//! Each step warm-starts Newton from a secant prediction of the angles and is accepted only when
//! Newton converges in a few iterations, no tube angle moved more than a small bound, and the
//! equilibrium is stable. Otherwise the step is halved. On a branch the angles are smooth in the
//! path fraction, so halving always ends in an accepted step; where the branch ends (a fold: the
//! stability margin falls to zero and the tubes snap to another equilibrium) no step is accepted
//! however small, and that place is the snap. Allocation-free.

use super::linalg::{cholesky_solve, min_eigenvalue};
use super::{Equilibrium, ForwardSolution, Joints, KinError, Model, MAX_TUBES};

/// Step control of a continuation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathOptions {
    /// Largest extension change per step (mm).
    pub max_joint_step_mm: f64,
    /// Largest rotation change per step (rad).
    pub max_joint_step_rad: f64,
    /// A step that moves any tube angle more than this is refined (rad).
    pub max_angle_step_rad: f64,
    /// A step whose Newton needs more iterations than this is refined.
    pub max_newton_iterations: u32,
    /// A step refined below this fraction of the path means the branch ended: a snap.
    pub min_step_fraction: f64,
    /// Steps (accepted and refined) before the walk gives up, naming where it stopped.
    pub max_steps: u32,
    /// An IK answer whose path comes closer to a snap than this stability margin (N mm/rad) is
    /// not path-consistent: near a fold the branch is ill-defined (a slightly different path,
    /// model or tube lands on the other one), and the daemon's safe set refuses it anyway
    /// (`safety.min_stability_margin_nmm_per_rad`, 0.5 by default).
    pub min_answer_margin: f64,
}

impl Default for PathOptions {
    fn default() -> Self {
        PathOptions {
            max_joint_step_mm: 4.0,
            max_joint_step_rad: 0.1,
            max_angle_step_rad: 0.1,
            max_newton_iterations: 8,
            min_step_fraction: 1e-7,
            max_steps: 20_000,
            min_answer_margin: 0.5,
        }
    }
}

/// Why a branch ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SnapKind {
    /// The stability margin fell to zero: the tubes jump to another equilibrium.
    MarginVanished,
    /// No nearby equilibrium could be followed further (Newton fails, or the step limit).
    BranchEnded,
}

/// Where a path leaves its branch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Snap {
    /// Fraction of the path (0 at the start, 1 at the end) of the last equilibrium on the branch.
    pub fraction: f64,
    /// The joints there.
    pub joints: Joints,
    /// The stability margin of that last equilibrium (N mm / rad, near zero at a fold).
    pub stability_margin: f64,
    pub kind: SnapKind,
}

/// The outcome of following the equilibrium along a path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathOutcome {
    /// The equilibrium at `fraction` (the end, unless the walk stopped at a snap).
    pub solution: ForwardSolution,
    /// The joints at `fraction`.
    pub joints: Joints,
    /// 1 when the end was reached.
    pub fraction: f64,
    /// The first snap on the way, if any.
    pub snap: Option<Snap>,
    /// How many snaps were passed (only above 1 when walking through snaps).
    pub snaps: u32,
    /// Smallest stability margin of the equilibria on the way.
    pub min_stability_margin: f64,
    /// Accepted steps.
    pub steps: u32,
}

impl PathOutcome {
    /// The end was reached on the start's branch.
    pub fn holds(&self) -> bool {
        self.snap.is_none() && self.fraction >= 1.0
    }
}

/// The joints `a + s (b - a)`.
pub fn lerp_joints(a: &Joints, b: &Joints, s: f64) -> Joints {
    let mut q = *a;
    for i in 0..a.n {
        q.beta_mm[i] = a.beta_mm[i] + s * (b.beta_mm[i] - a.beta_mm[i]);
        q.alpha_rad[i] = a.alpha_rad[i] + s * (b.alpha_rad[i] - a.alpha_rad[i]);
    }
    q
}

/// Positive definite (Cholesky succeeds): a strict minimum of the energy.
fn positive_definite(eq: &Equilibrium) -> bool {
    let mut one = [0.0; MAX_TUBES];
    one[0] = 1.0;
    cholesky_solve(&eq.hessian, eq.n, &one).is_some()
}

fn largest_angle_change(a: &[f64; MAX_TUBES], b: &[f64; MAX_TUBES], n: usize) -> f64 {
    (0..n).map(|i| (a[i] - b[i]).abs()).fold(0.0, f64::max)
}

impl Model {
    /// The equilibrium at `start` warm-started from `start_theta` (the angles the cannula is
    /// in), then followed along the straight line to `end`. Stops at the first snap, unless
    /// `through_snaps`, in which case the walk lets the tubes jump (Newton from the last
    /// equilibrium before the fold, just past it) and goes on: the forward kinematics of a
    /// robot driven that way. Joints are checked for shape and finiteness, not limits (the
    /// line between two feasible configurations is feasible: the set is convex).
    pub fn follow_path(
        &self,
        start: &Joints,
        start_theta: &[f64],
        end: &Joints,
        options: &PathOptions,
        through_snaps: bool,
    ) -> Result<PathOutcome, KinError> {
        self.check_shape(start)?;
        self.check_shape(end)?;
        let first =
            self.equilibrium_in(self.regions(start), &start.alpha_rad, Some(start_theta))?;
        self.follow_path_from(start, first, end, options, through_snaps)
    }

    /// [`Model::follow_path`] with the start's equilibrium already solved (`first`: the one
    /// at `start` from the angles the cannula is in, as `follow_path` would solve it).
    pub(crate) fn follow_path_from(
        &self,
        start: &Joints,
        first: Equilibrium,
        end: &Joints,
        options: &PathOptions,
        through_snaps: bool,
    ) -> Result<PathOutcome, KinError> {
        self.check_shape(start)?;
        self.check_shape(end)?;
        let n = self.n;
        let mut cur = first;
        let mut cur_margin = min_eigenvalue(&cur.hessian, n);
        let mut min_margin = cur_margin;
        // Largest step allowed by the joint distance.
        let mut dist_steps: f64 = 0.0;
        for i in 0..n {
            dist_steps = dist_steps
                .max((end.beta_mm[i] - start.beta_mm[i]).abs() / options.max_joint_step_mm)
                .max((end.alpha_rad[i] - start.alpha_rad[i]).abs() / options.max_joint_step_rad);
        }
        let h_max = if dist_steps > 1.0 {
            1.0 / dist_steps
        } else {
            1.0
        };
        let h_min = options.min_step_fraction.max(1e-12);
        let mut h = h_max;
        let mut s = 0.0;
        // Secant predictor: the previous accepted angles and step.
        let mut prev: Option<([f64; MAX_TUBES], f64)> = None;
        let mut snap: Option<Snap> = None;
        let mut snaps = 0;
        let mut accepted = 0u32;
        let mut tries = 0u32;
        while s < 1.0 {
            tries += 1;
            let s_try = if 1.0 - s <= h { 1.0 } else { s + h };
            let step = s_try - s;
            let q = lerp_joints(start, end, s_try);
            let mut guess = cur.theta_rad;
            if let Some((p, hp)) = prev {
                let r = step / hp;
                for i in 0..n {
                    guess[i] += r * (cur.theta_rad[i] - p[i]);
                }
            }
            let trial = self
                .equilibrium_capped(
                    self.regions(&q),
                    &q.alpha_rad,
                    Some(&guess[..n]),
                    options.max_newton_iterations,
                )
                .ok()
                .filter(|eq| {
                    largest_angle_change(&eq.theta_rad, &cur.theta_rad, n)
                        <= options.max_angle_step_rad
                        && positive_definite(eq)
                });
            if let Some(eq) = trial {
                let change = largest_angle_change(&eq.theta_rad, &cur.theta_rad, n);
                let easy = eq.iterations <= 3 && change <= 0.5 * options.max_angle_step_rad;
                prev = Some((cur.theta_rad, step));
                cur = eq;
                cur_margin = min_eigenvalue(&cur.hessian, n);
                min_margin = min_margin.min(cur_margin);
                s = s_try;
                accepted += 1;
                if easy {
                    h = (2.0 * h).min(h_max);
                }
                continue;
            }
            h *= 0.5;
            let out_of_steps = tries >= options.max_steps;
            if h >= h_min && !out_of_steps {
                continue;
            }
            // No step along the branch: it ends at `s`.
            let here = Snap {
                fraction: s,
                joints: lerp_joints(start, end, s),
                stability_margin: cur_margin,
                kind: if cur_margin < 1e-3 * first_margin_scale(&first) && !out_of_steps {
                    SnapKind::MarginVanished
                } else {
                    SnapKind::BranchEnded
                },
            };
            snaps += 1;
            snap.get_or_insert(here);
            if !through_snaps || out_of_steps {
                return Ok(PathOutcome {
                    solution: self.solution_from(cur),
                    joints: here.joints,
                    fraction: s,
                    snap,
                    snaps,
                    min_stability_margin: min_margin.min(cur_margin),
                    steps: accepted,
                });
            }
            // The jump: full Newton from the last angles, just past the fold.
            let s_past = (s + 4.0 * h_min).min(1.0);
            let q = lerp_joints(start, end, s_past);
            let eq =
                self.equilibrium_in(self.regions(&q), &q.alpha_rad, Some(&cur.theta_rad[..n]))?;
            if !positive_definite(&eq) {
                return Err(KinError::EquilibriumNotConverged {
                    iterations: eq.iterations,
                    last_step_rad: f64::NAN,
                    gradient: eq.gradient_norm,
                });
            }
            cur = eq;
            cur_margin = min_eigenvalue(&cur.hessian, n);
            min_margin = min_margin.min(cur_margin);
            prev = None;
            s = s_past;
            h = h_max;
        }
        Ok(PathOutcome {
            solution: self.solution_from(cur),
            joints: *end,
            fraction: 1.0,
            snap,
            snaps,
            min_stability_margin: min_margin,
            steps: accepted,
        })
    }

    /// [`Model::follow_path`] from joints whose angles are not known: the start's equilibrium
    /// from the straight configuration (`theta = alpha`, as [`Model::forward`] without a warm
    /// start).
    pub fn follow_path_from_rest(
        &self,
        start: &Joints,
        end: &Joints,
        options: &PathOptions,
        through_snaps: bool,
    ) -> Result<PathOutcome, KinError> {
        self.check_shape(start)?;
        let n = self.n;
        self.follow_path(start, &start.alpha_rad[..n], end, options, through_snaps)
    }
}

/// A scale for "the margin is practically zero": the diagonal of the Hessian (the torsional
/// springs dominate it), so the test does not depend on the design's units.
fn first_margin_scale(eq: &Equilibrium) -> f64 {
    (0..eq.n)
        .map(|i| eq.hessian[i][i].abs())
        .fold(0.0, f64::max)
        .max(1e-12)
}
