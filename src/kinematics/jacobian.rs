//! The Jacobian of the tip pose with respect to all 2n joints.
//!
//! From `grad E(theta; alpha, beta) = 0` at the equilibrium: `d theta / d alpha = H^-1 K_t`
//! (`K_t = diag(GJ_i / Ls_i)`) and `d theta / d beta = -H^-1 d(grad E)/d beta`. The pose's
//! partial derivatives at fixed angles, and `d(grad E)/d beta` (the region lengths move with
//! beta), are central differences of closed-form maps, with no equilibrium solve in them.

use nalgebra::{Isometry3, SMatrix, Vector3};

use super::linalg::lu_solve;
use super::{ForwardSolution, Joints, KinError, Model, MAX_TUBES};

/// Step of the central differences in the angles (rad) and extensions (mm).
const H_THETA: f64 = 1e-6;
const H_BETA: f64 = 1e-6;

/// Tip velocity per joint velocity, in the base frame. Columns `0..n` are `beta_1..beta_n`
/// (mm/mm and rad/mm), columns `n..2n` are `alpha_1..alpha_n` (mm/rad and rad/rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Jacobian {
    /// Rows: tip linear velocity (mm per joint unit).
    pub linear: SMatrix<f64, 3, { 2 * MAX_TUBES }>,
    /// Rows: tip angular velocity (rad per joint unit), base frame.
    pub angular: SMatrix<f64, 3, { 2 * MAX_TUBES }>,
    /// `d theta_i / d beta_k` (columns 0..n) and `d theta_i / d alpha_k` (columns n..2n).
    pub dtheta: [[f64; 2 * MAX_TUBES]; MAX_TUBES],
    pub n: usize,
}

impl Jacobian {
    /// Number of joint columns in use (2n).
    pub fn columns(&self) -> usize {
        2 * self.n
    }
}

/// Linear and angular velocity between two poses `2h` apart.
#[inline]
fn central_twist(
    plus: &Isometry3<f64>,
    minus: &Isometry3<f64>,
    h: f64,
) -> (Vector3<f64>, Vector3<f64>) {
    let v = (plus.translation.vector - minus.translation.vector) / (2.0 * h);
    let w = (plus.rotation * minus.rotation.inverse()).scaled_axis() / (2.0 * h);
    (v, w)
}

impl Model {
    /// The Jacobian at a forward solution of joints `q`. Fails only when the Hessian is singular
    /// (exactly at a snap).
    pub fn jacobian(&self, q: &Joints, solution: &ForwardSolution) -> Result<Jacobian, KinError> {
        let n = self.n;
        let eq = &solution.equilibrium;
        let theta = eq.theta_rad;

        // Pose sensitivity to the angles at fixed regions.
        let mut dv_dtheta = [Vector3::zeros(); MAX_TUBES];
        let mut dw_dtheta = [Vector3::zeros(); MAX_TUBES];
        let mut regions = eq.regions;
        for i in 0..n {
            let mut tp = theta;
            tp[i] += H_THETA;
            let plus = self.tip_pose_at(&mut regions, &tp);
            tp[i] = theta[i] - H_THETA;
            let minus = self.tip_pose_at(&mut regions, &tp);
            (dv_dtheta[i], dw_dtheta[i]) = central_twist(&plus, &minus, H_THETA);
        }

        // Pose and gradient sensitivity to the extensions at fixed angles.
        let mut dv_dbeta = [Vector3::zeros(); MAX_TUBES];
        let mut dw_dbeta = [Vector3::zeros(); MAX_TUBES];
        // Right-hand sides of H X = [ -dgrad/dbeta | K_t ].
        let mut rhs = [[0.0; 2 * MAX_TUBES]; MAX_TUBES];
        let mut grad_p = [0.0; MAX_TUBES];
        let mut grad_m = [0.0; MAX_TUBES];
        let mut scratch = [[0.0; MAX_TUBES]; MAX_TUBES];
        for k in 0..n {
            let mut qp = *q;
            qp.beta_mm[k] += H_BETA;
            let mut rp = self.regions(&qp);
            let plus = self.tip_pose_at(&mut rp, &theta);
            self.energy_derivatives(&rp, &q.alpha_rad, &theta, &mut grad_p, &mut scratch);
            let mut qm = *q;
            qm.beta_mm[k] -= H_BETA;
            let mut rm = self.regions(&qm);
            let minus = self.tip_pose_at(&mut rm, &theta);
            self.energy_derivatives(&rm, &q.alpha_rad, &theta, &mut grad_m, &mut scratch);
            (dv_dbeta[k], dw_dbeta[k]) = central_twist(&plus, &minus, H_BETA);
            for i in 0..n {
                rhs[i][k] = -(grad_p[i] - grad_m[i]) / (2.0 * H_BETA);
            }
            rhs[k][n + k] = self.tubes[k].transmission_stiffness;
        }
        let dtheta = lu_solve(&eq.hessian, n, &rhs, 2 * n).ok_or(KinError::SingularEquilibrium)?;

        let mut jac = Jacobian {
            linear: SMatrix::zeros(),
            angular: SMatrix::zeros(),
            dtheta: [[0.0; 2 * MAX_TUBES]; MAX_TUBES],
            n,
        };
        for c in 0..2 * n {
            let (mut v, mut w) = if c < n {
                (dv_dbeta[c], dw_dbeta[c])
            } else {
                (Vector3::zeros(), Vector3::zeros())
            };
            for i in 0..n {
                v += dv_dtheta[i] * dtheta[i][c];
                w += dw_dtheta[i] * dtheta[i][c];
                jac.dtheta[i][c] = dtheta[i][c];
            }
            jac.linear.set_column(c, &v);
            jac.angular.set_column(c, &w);
        }
        Ok(jac)
    }
}
