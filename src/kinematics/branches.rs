//! Other stable equilibria at the same joints. With torsionally soft transmissions the curved
//! parts want to align, and they can do so with the transmissions wound by different whole or
//! half turns: each winding that is a strict energy minimum is a branch the cannula can be in.
//! The search starts Newton from the known angles shifted by such windings. Allocation-free.

use std::f64::consts::{PI, TAU};

use super::linalg::cholesky_solve;
use super::{ForwardSolution, Joints, KinError, Model, MAX_TUBES};

/// Equilibria closer than this in every angle are the same one (rad).
const SAME_EQUILIBRIUM_RAD: f64 = 1e-5;

/// What the branch search found at one joint configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BranchSearch {
    /// Distinct stable equilibria found, the known one included.
    pub stable_count: u32,
    /// The lowest-energy stable equilibrium other than the known one.
    pub other: Option<ForwardSolution>,
}

impl BranchSearch {
    pub fn bistable(&self) -> bool {
        self.other.is_some()
    }
}

impl Model {
    /// Looks for stable equilibria at `q` other than the one with angles `known_theta`. Starts:
    /// every combination of `-1, 0, +1` turns per tube, and a half turn of each single tube, on
    /// top of the known angles (for n up to 4; larger models use the single-tube starts only).
    pub fn other_branches(
        &self,
        q: &Joints,
        known_theta: &[f64],
    ) -> Result<BranchSearch, KinError> {
        self.check_shape(q)?;
        let n = self.n;
        if known_theta.len() != n {
            return Err(KinError::WrongLength {
                field: "theta_rad",
                expected: n,
                got: known_theta.len(),
            });
        }
        let regions = self.regions(q);
        let mut found = [[0.0; MAX_TUBES]; 32];
        let mut count = 0usize;
        let mut known = [0.0; MAX_TUBES];
        known[..n].copy_from_slice(known_theta);
        found[0] = known;
        count += 1;
        let mut other: Option<ForwardSolution> = None;
        let combos = if n <= 4 { 3usize.pow(n as u32) } else { 1 };
        let mut starts = 0usize;
        let total = combos + 2 * n;
        while starts < total {
            let k = starts;
            starts += 1;
            let mut guess = known;
            if k < combos {
                if k == combos / 2 {
                    continue; // all zero turns: the known equilibrium
                }
                let mut code = k;
                for g in guess.iter_mut().take(n) {
                    *g += TAU * ((code % 3) as f64 - 1.0);
                    code /= 3;
                }
            } else {
                let j = k - combos;
                guess[j / 2] += if j.is_multiple_of(2) { PI } else { -PI };
            }
            let Ok(eq) = self.equilibrium_in(regions, &q.alpha_rad, Some(&guess[..n])) else {
                continue;
            };
            let mut one = [0.0; MAX_TUBES];
            one[0] = 1.0;
            if cholesky_solve(&eq.hessian, n, &one).is_none() {
                continue; // a saddle or a degenerate point, not a branch
            }
            let seen = found[..count]
                .iter()
                .any(|f| (0..n).all(|i| (f[i] - eq.theta_rad[i]).abs() < SAME_EQUILIBRIUM_RAD));
            if seen {
                continue;
            }
            if count < found.len() {
                found[count] = eq.theta_rad;
                count += 1;
            }
            let better = other.as_ref().is_none_or(|o| eq.energy < o.energy());
            if better {
                other = Some(self.solution_from(eq));
            }
        }
        Ok(BranchSearch {
            stable_count: count as u32,
            other,
        })
    }
}

/// How multi-stable a design is over its joint space.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct BranchSurvey {
    /// Configurations sampled (a Halton sequence over the feasible set, rotations over a turn
    /// each way).
    pub samples: usize,
    /// Fraction of them where a second stable equilibrium exists.
    pub bistable_fraction: f64,
    /// Smallest stability margin of the sampled equilibria, from the straight configuration
    /// (N mm / rad).
    pub min_stability_margin: f64,
    /// Where it was seen.
    pub min_margin_beta_mm: [f64; MAX_TUBES],
    pub min_margin_alpha_rad: [f64; MAX_TUBES],
}

impl Model {
    /// Samples `samples` configurations and counts the multi-stable ones (off the loop).
    pub fn branch_survey(&self, samples: usize) -> BranchSurvey {
        const PRIMES: [usize; 2 * MAX_TUBES] = [2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37];
        let n = self.n;
        let mut out = BranchSurvey {
            samples: 0,
            bistable_fraction: 0.0,
            min_stability_margin: f64::INFINITY,
            min_margin_beta_mm: [0.0; MAX_TUBES],
            min_margin_alpha_rad: [0.0; MAX_TUBES],
        };
        let mut bistable = 0usize;
        for k in 1..=samples {
            let mut u = [0.0; MAX_TUBES];
            let mut a = [0.0; MAX_TUBES];
            for i in 0..n {
                // Other bases than the seed table's, so the two samples differ.
                u[i] = super::ik::halton(k, PRIMES[(i + 1) % (2 * n)]);
                a[i] = TAU * (super::ik::halton(k, PRIMES[(n + i + 1) % (2 * n)]) - 0.5);
            }
            let q = self.joints_from_unit(&u[..n], &a[..n]);
            let Ok(sol) = self.forward(&q, None) else {
                continue;
            };
            out.samples += 1;
            if sol.stability_margin < out.min_stability_margin {
                out.min_stability_margin = sol.stability_margin;
                out.min_margin_beta_mm = q.beta_mm;
                out.min_margin_alpha_rad = q.alpha_rad;
            }
            if self
                .other_branches(&q, sol.theta())
                .is_ok_and(|b| b.bistable())
            {
                bistable += 1;
            }
        }
        out.bistable_fraction = bistable as f64 / out.samples.max(1) as f64;
        out
    }
}
