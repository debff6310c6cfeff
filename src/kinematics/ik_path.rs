//! Inverse kinematics whose answers hold along the path the robot takes: from a start (the
//! joints and the angles the cannula is in) along the straight joint-space line to the answer.
//! The solver's own iterates are no path the robot drives, so every candidate answer is walked
//! with continuation ([`super::path`]) and judged by the equilibrium reached that way. A
//! candidate whose walk ends on another branch is searched again from that branch; one whose
//! walk snaps is refused. Allocation-free (the seed table is built beforehand).

use super::ik::{nearest_seeds, IkCache, Residual};
use super::{IkOptions, IkResult, IkTarget, Joints, KinError, Model, PathOptions, SeedTable, Snap};

/// Rounds of "walk the path, search again on the branch it ends on" per candidate.
const BRANCH_ROUNDS: u32 = 3;

/// An answer checked along its path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathIk {
    /// The answer. `solution` is the equilibrium reached by continuation along the path from
    /// the start, and the errors, `converged` and `reachable` describe that equilibrium.
    pub result: IkResult,
    /// Where the path to the closest answer the solver found snaps, when that answer was refused
    /// for it (a path-consistent answer farther from the target is reported instead).
    pub snap: Option<Snap>,
    /// Smallest stability margin along the path to `result.joints` (N mm / rad).
    pub min_stability_margin: f64,
    /// Candidate answers walked.
    pub candidates: u32,
}

fn reached(res: &Residual, options: &IkOptions) -> bool {
    res.position_error <= options.position_tolerance_mm
        && res.direction_error <= options.angle_tolerance_rad
        && res.roll_error <= options.angle_tolerance_rad
}

/// Reachable first, then the smaller position plus direction error.
fn closer(a: &IkResult, b: &IkResult) -> bool {
    (a.reachable && !b.reachable)
        || (a.reachable == b.reachable
            && a.position_error_mm + a.direction_error_rad
                < b.position_error_mm + b.direction_error_rad)
}

/// What walking one candidate gave.
struct Verdict {
    /// The best path-consistent answer of the rounds.
    consistent: Option<(IkResult, f64)>,
    /// The first snap met.
    snap: Option<Snap>,
    iterations: u32,
}

impl Model {
    /// The answer as the robot reaches it from `start` (in the equilibrium `start_theta`):
    /// local search from the start first, then the seeds nearest the target (when given), then
    /// `options.restarts` spread starts, until one holds along its path and reaches the target.
    /// Without one, `reachable: false` with the closest path-consistent answer (the start itself
    /// at worst, which holds trivially).
    pub fn inverse_on_path(
        &self,
        target: &IkTarget,
        start: &Joints,
        start_theta: &[f64],
        seeds: Option<&SeedTable>,
        options: &IkOptions,
        path: &PathOptions,
    ) -> Result<PathIk, KinError> {
        self.check_joints(start)?;
        let n = self.n;
        // Every candidate's null-space objective pulls toward the start, whatever seed it
        // came from: the nearer answer is the shorter, likelier consistent path.
        let single = IkOptions {
            restarts: 0,
            anchor: Some(*start),
            ..*options
        };
        // The start itself: path-consistent by definition.
        let at_start = self.follow_path(start, start_theta, start, path, false)?;
        let res = self.residual(
            target,
            &at_start.solution.tip,
            options.orientation_weight_mm_per_rad,
        );
        let mut best = PathIk {
            result: IkResult {
                joints: *start,
                solution: at_start.solution,
                converged: false,
                reachable: reached(&res, options),
                position_error_mm: res.position_error,
                direction_error_rad: res.direction_error,
                roll_error_rad: res.roll_error,
                iterations: 0,
            },
            snap: None,
            min_stability_margin: at_start.min_stability_margin,
            candidates: 0,
        };
        if best.result.reachable {
            best.result.converged = true;
            return Ok(best);
        }
        // The closest answer refused for a snap, to report where.
        let mut snapped: Option<(f64, Snap)> = None;
        let mut iterations = 0;
        let seed_list = seeds.map(|s| (s, nearest_seeds(target, s, options)));
        let seed_count = seed_list.as_ref().map_or(0, |(_, idx)| {
            idx.iter().filter(|&&k| k != usize::MAX).count()
        });
        let total = 1 + seed_count + options.restarts as usize;
        for c in 0..total {
            let candidate = if c == 0 {
                self.inverse_once(target, start, Some(start_theta), &single)
            } else if c <= seed_count {
                let (table, idx) = seed_list.as_ref().expect("seed_count > 0 needs seeds");
                let s = &table.entries[idx[c - 1]];
                self.inverse_once(target, &s.joints, Some(&s.theta[..n]), &single)
            } else {
                let q = self.restart_seed(start, (c - seed_count) as u32, options.restarts);
                self.inverse_once(target, &q, None, &single)
            };
            let Ok(candidate) = candidate else { continue };
            best.candidates += 1;
            iterations += candidate.iterations;
            let v = self.walk_candidate(target, start, start_theta, candidate, &single, path);
            iterations += v.iterations;
            if let Some(s) = v.snap {
                let err = candidate.position_error_mm + candidate.direction_error_rad;
                if snapped.is_none_or(|(e, _)| err < e) {
                    snapped = Some((err, s));
                }
            }
            if let Some((r, margin)) = v.consistent {
                if closer(&r, &best.result) {
                    best.result = r;
                    best.min_stability_margin = margin;
                }
            }
            if best.result.reachable {
                break;
            }
        }
        best.result.iterations = iterations;
        if !best.result.reachable {
            // Report the snap only when the refused answer was better than what is reported.
            best.snap = snapped
                .filter(|(e, _)| {
                    *e < best.result.position_error_mm + best.result.direction_error_rad
                })
                .map(|(_, s)| s);
        }
        Ok(best)
    }

    /// Walks the path to one candidate; where it ends on another branch than the solver's,
    /// searches again from that branch (a few rounds).
    fn walk_candidate(
        &self,
        target: &IkTarget,
        start: &Joints,
        start_theta: &[f64],
        mut candidate: IkResult,
        options: &IkOptions,
        path: &PathOptions,
    ) -> Verdict {
        let mut v = Verdict {
            consistent: None,
            snap: None,
            iterations: 0,
        };
        let w = options.orientation_weight_mm_per_rad;
        for round in 0..BRANCH_ROUNDS {
            let Ok(out) = self.follow_path(start, start_theta, &candidate.joints, path, false)
            else {
                break;
            };
            if !out.holds() {
                v.snap = v.snap.or(out.snap);
                break;
            }
            if out.min_stability_margin < path.min_answer_margin {
                // It gets there, but through the edge of a fold: not an answer to stand on.
                break;
            }
            let res = self.residual(target, &out.solution.tip, w);
            let ok = reached(&res, options);
            let r = IkResult {
                joints: candidate.joints,
                solution: out.solution,
                converged: candidate.converged || ok,
                reachable: ok,
                position_error_mm: res.position_error,
                direction_error_rad: res.direction_error,
                roll_error_rad: res.roll_error,
                iterations: candidate.iterations,
            };
            if v.consistent.as_ref().is_none_or(|(b, _)| closer(&r, b)) {
                v.consistent = Some((r, out.min_stability_margin));
            }
            if ok || round + 1 == BRANCH_ROUNDS {
                break;
            }
            // The walk ends on another branch than the iterates: search on that branch.
            let n = self.n;
            let Ok(again) = self.inverse_once(
                target,
                &candidate.joints,
                Some(out.solution.theta()),
                options,
            ) else {
                break;
            };
            v.iterations += again.iterations;
            let moved = (0..n).any(|i| {
                again.joints.beta_mm[i] != candidate.joints.beta_mm[i]
                    || again.joints.alpha_rad[i] != candidate.joints.alpha_rad[i]
            });
            if !moved {
                break;
            }
            candidate = again;
        }
        v
    }

    /// The control loop's solve: a warm solve from the commanded joints, whose answer must be
    /// one continuation step away on the same branch (the cycle step is the path). The result's
    /// solution is that step's equilibrium. If the step leaves the branch, the answer is the
    /// current joints, not converged and not reachable (the motion then stops on divergence).
    /// [`Model::inverse_warm_on_path_cached`] without a cache carried between calls.
    pub fn inverse_warm_on_path(
        &self,
        target: &IkTarget,
        current: &Joints,
        theta: &[f64],
        options: &IkOptions,
        path: &PathOptions,
    ) -> Result<IkResult, KinError> {
        let mut cache = IkCache::default();
        self.inverse_warm_on_path_cached(target, current, theta, options, path, &mut cache)
    }

    /// [`Model::inverse_warm_on_path`] with the loop's [`IkCache`]: the solve starts with the
    /// cached Jacobian when it serves and leaves the last one it took there. The answer's tip,
    /// errors and `reachable` come from the continuation step's equilibrium, never from the
    /// Jacobian. The continuation starts from the solve's own equilibrium at `current` (the
    /// same solve from the same angles, done once).
    pub fn inverse_warm_on_path_cached(
        &self,
        target: &IkTarget,
        current: &Joints,
        theta: &[f64],
        options: &IkOptions,
        path: &PathOptions,
        cache: &mut IkCache,
    ) -> Result<IkResult, KinError> {
        let (mut r, mut start_eq) =
            self.inverse_warm_cached(target, current, theta, options, cache)?;
        if !r.reachable && options.restarts > 0 {
            // As `inverse` does: spread starts (off the loop's options; their answers are
            // checked along the path like any other).
            r = self.inverse(target, current, Some(theta), options)?;
            start_eq = None;
        }
        let w = options.orientation_weight_mm_per_rad;
        let out = match start_eq {
            Some(first) => self.follow_path_from(current, first, &r.joints, path, false)?,
            None => self.follow_path(current, theta, &r.joints, path, false)?,
        };
        let (joints, solution, holds) = if out.holds() {
            (r.joints, out.solution, true)
        } else {
            let here = match start_eq {
                Some(first) => self.solution_from(first),
                None => {
                    self.follow_path(current, theta, current, path, false)?
                        .solution
                }
            };
            (*current, here, false)
        };
        let res = self.residual(target, &solution.tip, w);
        let ok = holds && reached(&res, options);
        Ok(IkResult {
            joints,
            solution,
            converged: holds && (r.converged || ok),
            reachable: ok,
            position_error_mm: res.position_error,
            direction_error_rad: res.direction_error,
            roll_error_rad: res.roll_error,
            iterations: r.iterations,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn model() -> Model {
        Model::bench_for_tests()
    }

    /// The answer's tip, confirmed without the solver: the forward kinematics at the returned
    /// joints (Newton from the answer's angles) and a continuation walk from the start.
    fn confirm(m: &Model, start: &Joints, theta: &[f64], r: &IkResult, target: &IkTarget) {
        let fk = m.forward(&r.joints, Some(r.solution.theta())).unwrap();
        assert!((fk.position() - r.solution.position()).norm() < 1e-9);
        let walk = m
            .follow_path(start, theta, &r.joints, &PathOptions::default(), false)
            .unwrap();
        assert!(walk.holds());
        assert!((walk.solution.position() - r.solution.position()).norm() < 1e-8);
        if r.reachable {
            assert!((fk.position() - target.position_mm).norm() <= 1e-7 + 1e-12);
        }
    }

    #[test]
    fn a_wrong_cached_jacobian_never_makes_a_wrong_answer() {
        // The cache holds the Jacobian of a far configuration, labelled as the start's (so it
        // passes the reuse test): the solve steps with it, finds its steps converge slowly or
        // fail, takes a fresh one, and reaches the target; the reported tip is the
        // equilibrium's at the returned joints, not the wrong Jacobian's prediction.
        let m = model();
        let q = Joints::new(&[-150.0, -110.0, -70.0], &[0.3, 1.9, -0.7]).unwrap();
        let sol = m.forward(&q, None).unwrap();
        let far = Joints::new(&[-190.0, -140.0, -100.0], &[-1.2, 0.2, 1.1]).unwrap();
        let far_sol = m.forward(&far, None).unwrap();
        let wrong = m.jacobian(&far, &far_sol).unwrap();
        for d in [[0.01, 0.0, 0.0], [0.3, -0.2, 0.1], [-1.5, 2.0, 0.5]] {
            let mut cache = IkCache::default();
            cache.set_for_test(q, sol.equilibrium.theta_rad, wrong);
            let target = IkTarget {
                position_mm: sol.position() + Vector3::from(d),
                direction: None,
                roll_rad: None,
            };
            let options = IkOptions::control_loop();
            let path = PathOptions::default();
            let r = m
                .inverse_warm_on_path_cached(&target, &q, sol.theta(), &options, &path, &mut cache)
                .unwrap();
            assert_eq!(cache.reused, 1, "{d:?}: the wrong Jacobian was used");
            assert!(cache.taken >= 1, "{d:?}: no fresh Jacobian taken");
            assert!(r.reachable, "{d:?}: {r:?}");
            confirm(&m, &q, sol.theta(), &r, &target);
            // The same solve without a cache agrees on reaching it.
            let plain = m
                .inverse_warm_on_path(&target, &q, sol.theta(), &options, &path)
                .unwrap();
            assert!(plain.reachable);
        }
    }

    #[test]
    fn a_target_jump_beyond_the_cache_still_reaches_the_target() {
        // 30 cycles of 0.01 mm (the cache serves most of them), then a jump of 2 mm and one of
        // 0.8 mm in another direction: the joints move farther than the cache's validity in
        // one solve; every answer that says reachable is confirmed at its joints.
        let m = model();
        let mut q = Joints::new(&[-150.0, -110.0, -70.0], &[0.3, 1.9, -0.7]).unwrap();
        let sol = m.forward(&q, None).unwrap();
        let mut theta = sol.equilibrium.theta_rad;
        let mut p = sol.position();
        let options = IkOptions {
            anchor: Some(q),
            ..IkOptions::control_loop()
        };
        let path = PathOptions::default();
        let mut cache = IkCache::default();
        let steps = (0..30)
            .map(|_| Vector3::new(0.01, 0.0, 0.0))
            .chain([Vector3::new(0.0, 2.0, 0.0), Vector3::new(-0.5, 0.0, 0.6)]);
        for (k, d) in steps.enumerate() {
            p += d;
            let target = IkTarget {
                position_mm: p,
                direction: None,
                roll_rad: None,
            };
            let reused = cache.reused;
            let r = m
                .inverse_warm_on_path_cached(&target, &q, &theta[..3], &options, &path, &mut cache)
                .unwrap();
            confirm(&m, &q, &theta[..3], &r, &target);
            if k < 30 {
                assert!(r.reachable, "cycle {k}: {r:?}");
            } else {
                // The jumps start with the cached Jacobian and still get there.
                assert_eq!(cache.reused, reused + 1, "jump {k}");
                assert!(r.reachable, "jump {k}: {r:?}");
            }
            q = r.joints;
            theta = r.solution.equilibrium.theta_rad;
        }
        assert!(cache.reused >= 25, "cache served {} of 32", cache.reused);
        assert!(cache.taken < 10, "{} Jacobians in 32 solves", cache.taken);
    }

    #[test]
    fn the_cache_does_not_serve_another_branch_or_far_joints() {
        let m = model();
        let q = Joints::new(&[-150.0, -110.0, -70.0], &[0.3, 1.9, -0.7]).unwrap();
        let sol = m.forward(&q, None).unwrap();
        let jac = m.jacobian(&q, &sol).unwrap();
        let mut cache = IkCache::default();
        let theta = sol.equilibrium.theta_rad;
        cache.set_for_test(q, theta, jac);
        assert!(cache.valid_for(&m, &q, &theta).is_some());
        let mut other = theta;
        other[1] += 0.2;
        assert!(cache.valid_for(&m, &q, &other).is_none(), "another branch");
        let mut moved = q;
        moved.beta_mm[2] += 0.6;
        assert!(cache.valid_for(&m, &moved, &theta).is_none(), "0.6 mm away");
        let mut turned = q;
        turned.alpha_rad[0] += 0.02; // 0.4 mm in the default metric (20 mm/rad)
        assert!(cache.valid_for(&m, &turned, &theta).is_some());
        turned.alpha_rad[0] += 0.01;
        assert!(cache.valid_for(&m, &turned, &theta).is_none());
        cache.clear();
        assert!(cache.valid_for(&m, &q, &theta).is_none());
    }
}
