//! The Jacobian of the tip pose with respect to all 2n joints.
//!
//! From `grad E(theta; alpha, beta) = 0` at the equilibrium: `d theta / d alpha = H^-1 K_t`
//! (`K_t = diag(GJ_i / Ls_i)`) and `d theta / d beta = -H^-1 d(grad E)/d beta`. The
//! extension derivatives at fixed angles are analytic (a cut point moving grows one region and
//! shrinks the next); the pose's derivatives in the angles at fixed regions are central
//! differences of the closed-form product of arcs (no equilibrium solve in them).

use nalgebra::{Isometry3, SMatrix, Vector3};

use super::forward::arc_transform;
use super::linalg::lu_solve;
use super::{ForwardSolution, Joints, KinError, Model, MAX_REGIONS, MAX_TUBES};

/// Step of the central differences in the angles (rad).
const H_THETA: f64 = 1e-6;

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

        // Pose and gradient sensitivity to the extensions at fixed angles, analytic: an
        // extension moves its tube's cut points (curve start, tip), growing the region before a
        // cut and shrinking the one after it. Prefix poses give each boundary frame. Where two
        // cut points coincide (or one sits on the plate) the map has a kink: this is one side.
        let regs = eq.regions.as_slice();
        let mut prefix = [Isometry3::identity(); MAX_REGIONS + 1];
        for (j, r) in regs.iter().enumerate() {
            prefix[j + 1] = prefix[j] * arc_transform(r.curvature_per_mm, r.length_mm);
        }
        let tip = prefix[regs.len()].translation.vector;
        // Per unit length of region j, its contribution to the energy gradient.
        let mut grad_density = [[0.0; MAX_TUBES]; MAX_REGIONS];
        let mut sc = [(0.0, 0.0); MAX_TUBES];
        for i in 0..n {
            sc[i] = theta[i].sin_cos();
        }
        for (j, r) in regs.iter().enumerate() {
            let (mx, my) = (r.curvature_per_mm[0], r.curvature_per_mm[1]); // m_j / B_j
            for i in 0..n {
                let a = self.tubes[i].bending_stiffness * r.precurvature_per_mm[i];
                let (s, c) = sc[i];
                grad_density[j][i] = -a * (-mx * s + my * c);
            }
        }
        let mut dv_dbeta = [Vector3::zeros(); MAX_TUBES];
        let mut dw_dbeta = [Vector3::zeros(); MAX_TUBES];
        // Right-hand sides of H X = [ -dgrad/dbeta | K_t ].
        let mut rhs = [[0.0; 2 * MAX_TUBES]; MAX_TUBES];
        for k in 0..n {
            let t = &self.tubes[k];
            for cut in [
                q.beta_mm[k] + t.straight_length_mm,
                q.beta_mm[k] + t.length_mm(),
            ] {
                if cut <= 0.0 {
                    continue;
                }
                // The region that ends at this cut.
                let Some(j) = regs
                    .iter()
                    .position(|r| (r.start_mm + r.length_mm - cut).abs() < 1e-9)
                else {
                    continue;
                };
                let twist = |r: &super::Region| {
                    let [kx, ky] = r.curvature_per_mm;
                    Vector3::new(-ky, kx, 0.0)
                };
                let (mut v, mut w) = (Vector3::z(), twist(&regs[j]));
                for i in 0..n {
                    rhs[i][k] -= grad_density[j][i];
                }
                if let Some(after) = regs.get(j + 1) {
                    v -= Vector3::z();
                    w -= twist(after);
                    for i in 0..n {
                        rhs[i][k] += grad_density[j + 1][i];
                    }
                }
                let g = &prefix[j + 1];
                let (v, w) = (g.rotation * v, g.rotation * w);
                dv_dbeta[k] += v + w.cross(&(tip - g.translation.vector));
                dw_dbeta[k] += w;
            }
            rhs[k][n + k] = t.transmission_stiffness;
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
