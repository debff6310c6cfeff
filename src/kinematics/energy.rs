//! The reduced elastic energy of the tube angles and its minimum (the equilibrium).
//!
//! With curved sections torsionally rigid and torsion stored in each straight transmission
//! (Section IV-B), and the region curvature `k_j` minimised out (eqs. 6-8 for many tubes):
//!
//! `E(theta) = sum_i GJ_i/(2 Ls_i) (alpha_i - theta_i)^2
//!           + sum_j l_j/2 [ sum_i EI_i kappa_ij^2 - |m_j|^2 / B_j ]`,
//! `m_j = sum_i EI_i kappa_ij u(theta_i)`, `B_j = sum_i EI_i`, `k_j = m_j / B_j`.

use super::linalg::{cholesky_solve, Mat, Vect};
use super::{Joints, KinError, Model, Regions, MAX_TUBES};

/// The equilibrium of one joint configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Equilibrium {
    /// Angle of each tube's curvature plane along its curved section (rad).
    pub theta_rad: [f64; MAX_TUBES],
    pub n: usize,
    /// Regions with their equilibrium curvature vectors filled in.
    pub regions: Regions,
    /// Elastic energy at the equilibrium (N mm).
    pub energy: f64,
    /// Hessian of `E(theta)` at the equilibrium (leading n x n).
    pub hessian: [[f64; MAX_TUBES]; MAX_TUBES],
    /// Largest gradient component left (N mm / rad).
    pub gradient_norm: f64,
    /// Newton iterations used.
    pub iterations: u32,
}

impl Equilibrium {
    pub fn theta(&self) -> &[f64] {
        &self.theta_rad[..self.n]
    }
}

#[inline]
fn sin_cos_all(theta: &Vect, n: usize) -> ([f64; MAX_TUBES], [f64; MAX_TUBES]) {
    let mut s = [0.0; MAX_TUBES];
    let mut c = [0.0; MAX_TUBES];
    for i in 0..n {
        (s[i], c[i]) = theta[i].sin_cos();
    }
    (s, c)
}

impl Model {
    /// `E(theta)` for the given regions and base angles.
    pub fn energy(
        &self,
        regions: &Regions,
        alpha: &[f64; MAX_TUBES],
        theta: &[f64; MAX_TUBES],
    ) -> f64 {
        let n = self.n;
        let (s, c) = sin_cos_all(theta, n);
        let mut e = 0.0;
        for i in 0..n {
            let d = alpha[i] - theta[i];
            e += 0.5 * self.tubes[i].transmission_stiffness * d * d;
        }
        for r in regions.as_slice() {
            let (mut mx, mut my, mut own) = (0.0, 0.0, 0.0);
            for i in 0..n {
                let k = r.precurvature_per_mm[i];
                if k != 0.0 {
                    let a = self.tubes[i].bending_stiffness * k;
                    mx += a * c[i];
                    my += a * s[i];
                    own += a * k;
                }
            }
            e += 0.5 * r.length_mm * (own - (mx * mx + my * my) / r.bending_stiffness);
        }
        e
    }

    /// `E(theta)` with its analytic gradient and Hessian (leading n entries).
    pub fn energy_derivatives(
        &self,
        regions: &Regions,
        alpha: &[f64; MAX_TUBES],
        theta: &[f64; MAX_TUBES],
        grad: &mut [f64; MAX_TUBES],
        hess: &mut [[f64; MAX_TUBES]; MAX_TUBES],
    ) -> f64 {
        let n = self.n;
        let (s, c) = sin_cos_all(theta, n);
        *grad = [0.0; MAX_TUBES];
        *hess = [[0.0; MAX_TUBES]; MAX_TUBES];
        let mut e = 0.0;
        for i in 0..n {
            let kt = self.tubes[i].transmission_stiffness;
            let d = theta[i] - alpha[i];
            e += 0.5 * kt * d * d;
            grad[i] = kt * d;
            hess[i][i] = kt;
        }
        for r in regions.as_slice() {
            let mut a = [0.0; MAX_TUBES];
            let (mut mx, mut my, mut own) = (0.0, 0.0, 0.0);
            for i in 0..n {
                let k = r.precurvature_per_mm[i];
                a[i] = self.tubes[i].bending_stiffness * k;
                mx += a[i] * c[i];
                my += a[i] * s[i];
                own += a[i] * k;
            }
            if own == 0.0 {
                continue;
            }
            let w = r.length_mm / r.bending_stiffness;
            e += 0.5 * r.length_mm * own - 0.5 * w * (mx * mx + my * my);
            for i in 0..n {
                if a[i] == 0.0 {
                    continue;
                }
                // m . u'(theta_i) and m . u(theta_i)
                let m_du = -mx * s[i] + my * c[i];
                let m_u = mx * c[i] + my * s[i];
                grad[i] -= w * a[i] * m_du;
                hess[i][i] += w * a[i] * m_u;
                for k in 0..n {
                    if a[k] != 0.0 {
                        // u'(theta_i) . u'(theta_k) = cos(theta_i - theta_k)
                        let cik = c[i] * c[k] + s[i] * s[k];
                        hess[i][k] -= w * a[i] * a[k] * cik;
                    }
                }
            }
        }
        e
    }

    /// The equilibrium tube angles by Newton's method with a backtracking line search, started
    /// from `warm` (the previous solution, to stay on the physical branch) or from `theta = alpha`.
    pub fn equilibrium(&self, q: &Joints, warm: Option<&[f64]>) -> Result<Equilibrium, KinError> {
        self.check_shape(q)?;
        let regions = self.regions(q);
        self.equilibrium_in(regions, &q.alpha_rad, warm)
    }

    pub(crate) fn equilibrium_in(
        &self,
        regions: Regions,
        alpha: &[f64; MAX_TUBES],
        warm: Option<&[f64]>,
    ) -> Result<Equilibrium, KinError> {
        self.equilibrium_capped(
            regions,
            alpha,
            warm,
            self.settings.equilibrium_max_iterations,
        )
    }

    /// [`Model::equilibrium_in`] with at most `max_it` Newton iterations (continuation refines
    /// its step instead of letting Newton wander far, possibly onto another branch).
    pub(crate) fn equilibrium_capped(
        &self,
        mut regions: Regions,
        alpha: &[f64; MAX_TUBES],
        warm: Option<&[f64]>,
        max_it: u32,
    ) -> Result<Equilibrium, KinError> {
        let n = self.n;
        let mut theta = *alpha;
        if let Some(w) = warm {
            if w.len() != n {
                return Err(KinError::WrongLength {
                    field: "theta_init_rad",
                    expected: n,
                    got: w.len(),
                });
            }
            for (i, &v) in w.iter().enumerate() {
                if !v.is_finite() {
                    return Err(KinError::NonFinite {
                        field: "theta_init_rad",
                        index: i,
                    });
                }
                theta[i] = v;
            }
        }
        let tol = self.settings.equilibrium_tolerance_rad;
        let mut grad = [0.0; MAX_TUBES];
        let mut hess: Mat = [[0.0; MAX_TUBES]; MAX_TUBES];
        let mut energy = self.energy_derivatives(&regions, alpha, &theta, &mut grad, &mut hess);
        let mut last_step = f64::INFINITY;
        let mut iterations = 0;
        let mut converged = false;
        while iterations < max_it {
            iterations += 1;
            let step = newton_step(&hess, &grad, n);
            let size = (0..n).map(|i| step[i].abs()).fold(0.0, f64::max);
            if size < tol {
                // Converged: the step is below tolerance, so the Hessian and gradient at the
                // current angles stand for the solution (a warm start usually stops here).
                for i in 0..n {
                    theta[i] += step[i];
                }
                last_step = size;
                converged = true;
                break;
            }
            let slope: f64 = (0..n).map(|i| grad[i] * step[i]).sum();
            // Backtracking (Armijo) on the energy; steps within the quadratic basin (small)
            // are taken whole.
            let mut t = 1.0;
            let mut trial = theta;
            loop {
                if size < 1e-3 {
                    for i in 0..n {
                        trial[i] = theta[i] + step[i];
                    }
                    break;
                }
                for i in 0..n {
                    trial[i] = theta[i] + t * step[i];
                }
                let e = self.energy(&regions, alpha, &trial);
                if e <= energy + 1e-4 * t * slope || t < 1e-8 {
                    break;
                }
                t *= 0.5;
            }
            last_step = (0..n).map(|i| (t * step[i]).abs()).fold(0.0, f64::max);
            theta = trial;
            energy = self.energy_derivatives(&regions, alpha, &theta, &mut grad, &mut hess);
            if !energy.is_finite() {
                break;
            }
            if last_step < tol {
                converged = true;
                break;
            }
        }
        let gradient_norm = (0..n).map(|i| grad[i].abs()).fold(0.0, f64::max);
        if !converged {
            return Err(KinError::EquilibriumNotConverged {
                iterations,
                last_step_rad: last_step,
                gradient: gradient_norm,
            });
        }
        self.fill_curvatures(&mut regions, &theta);
        Ok(Equilibrium {
            theta_rad: theta,
            n,
            regions,
            energy,
            hessian: hess,
            gradient_norm,
            iterations,
        })
    }

    /// Sets each region's curvature vector `k_j = sum EI_i kappa_ij u(theta_i) / sum EI_i`.
    pub(crate) fn fill_curvatures(&self, regions: &mut Regions, theta: &[f64; MAX_TUBES]) {
        let (s, c) = sin_cos_all(theta, self.n);
        for r in regions.as_mut_slice() {
            let (mut mx, mut my) = (0.0, 0.0);
            for i in 0..self.n {
                let a = self.tubes[i].bending_stiffness * r.precurvature_per_mm[i];
                mx += a * c[i];
                my += a * s[i];
            }
            r.curvature_per_mm = [mx / r.bending_stiffness, my / r.bending_stiffness];
        }
    }
}

/// Newton direction `-H^-1 g`, with the Hessian shifted toward positive definite when it is not
/// (near an unstable branch), so the direction always descends.
fn newton_step(hess: &Mat, grad: &Vect, n: usize) -> Vect {
    let mut rhs = [0.0; MAX_TUBES];
    for i in 0..n {
        rhs[i] = -grad[i];
    }
    if let Some(x) = cholesky_solve(hess, n, &rhs) {
        return x;
    }
    let scale = (0..n)
        .map(|i| hess[i][i].abs())
        .fold(0.0, f64::max)
        .max(1e-300);
    let mut shift = 1e-6 * scale;
    for _ in 0..40 {
        let mut h = *hess;
        for (i, row) in h.iter_mut().enumerate().take(n) {
            row[i] += shift;
        }
        if let Some(x) = cholesky_solve(&h, n, &rhs) {
            return x;
        }
        shift *= 4.0;
    }
    // Steepest descent, scaled by the diagonal.
    let mut x = [0.0; MAX_TUBES];
    for i in 0..n {
        x[i] = rhs[i] / scale;
    }
    x
}
