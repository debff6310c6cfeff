//! Forward kinematics: each region is a circular arc in the untwisted backbone frame; the tip
//! pose is their product, rolled by the innermost tube's angle.

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};

use super::linalg::min_eigenvalue;
use super::{Equilibrium, Joints, KinError, Model, Region, Regions, MAX_TUBES};

/// Everything the forward kinematics knows about one configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForwardSolution {
    /// Tip frame in the base frame (mm): z along the tangent, roll = innermost tube's angle.
    pub tip: Isometry3<f64>,
    pub equilibrium: Equilibrium,
    /// Smallest eigenvalue of the energy Hessian (N mm / rad); zero at a snap.
    pub stability_margin: f64,
    pub stable: bool,
    /// Largest bending strain of each tube over all regions.
    pub max_strain: [f64; MAX_TUBES],
    /// Every tube within its strain limit.
    pub strain_ok: bool,
}

impl ForwardSolution {
    pub fn theta(&self) -> &[f64] {
        self.equilibrium.theta()
    }

    pub fn regions(&self) -> &[Region] {
        self.equilibrium.regions.as_slice()
    }

    pub fn max_strain(&self) -> &[f64] {
        &self.max_strain[..self.equilibrium.n]
    }

    pub fn energy(&self) -> f64 {
        self.equilibrium.energy
    }

    /// Tip position (mm).
    pub fn position(&self) -> Vector3<f64> {
        self.tip.translation.vector
    }

    /// Unit tangent at the tip.
    pub fn direction(&self) -> Vector3<f64> {
        self.tip.rotation * Vector3::z()
    }
}

/// A point of the sampled backbone.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BackbonePoint {
    /// Arc length from the front plate (mm).
    pub s_mm: f64,
    pub position_mm: [f64; 3],
}

/// Transform of an arc of curvature vector `k` over length `l` (untwisted frame): a rotation by
/// the bend angle `x = |k| l` about `(-k_y, k_x, 0) / |k|`. One `sin_cos` of `x / 2` gives it
/// all: `1 - cos x = 2 sin^2(x/2)` (no cancellation for small bends), `sin x = 2 sin(x/2)
/// cos(x/2)`, and the rotation's quaternion `(cos(x/2), sin(x/2) / x (-k_y l, k_x l, 0))`.
#[inline]
pub(crate) fn arc_transform(k: [f64; 2], l: f64) -> Isometry3<f64> {
    let (kx, ky) = (k[0], k[1]);
    let kk = kx * kx + ky * ky;
    let x = kk.sqrt() * l; // bend angle
    let (sh, ch) = (0.5 * x).sin_cos();
    // (1 - cos x)/x^2, sin(x)/x and sin(x/2)/x, with series near 0.
    let (a, b, c) = if x < 1e-4 {
        let x2 = x * x;
        (0.5 - x2 / 24.0, 1.0 - x2 / 6.0, 0.5 - x2 / 48.0)
    } else {
        let c = sh / x;
        (2.0 * c * c, 2.0 * c * ch, c)
    };
    let t = Vector3::new(kx * l * l * a, ky * l * l * a, l * b);
    let r = UnitQuaternion::new_unchecked(Quaternion::new(ch, -ky * l * c, kx * l * c, 0.0));
    Isometry3::from_parts(Translation3::from(t), r)
}

/// Roll about z by `angle`.
#[inline]
fn roll(angle: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, angle))
}

impl Model {
    /// Tip pose from regions whose curvatures are set and the innermost tube's angle.
    pub(crate) fn tip_pose(&self, regions: &Regions, theta_innermost: f64) -> Isometry3<f64> {
        let mut pose = Isometry3::identity();
        for r in regions.as_slice() {
            pose *= arc_transform(r.curvature_per_mm, r.length_mm);
        }
        pose.rotation *= roll(theta_innermost);
        pose
    }

    /// Tip pose for given regions (curvatures recomputed) and tube angles: the kinematic map
    /// at fixed angles, used by the Jacobian.
    pub(crate) fn tip_pose_at(
        &self,
        regions: &mut Regions,
        theta: &[f64; MAX_TUBES],
    ) -> Isometry3<f64> {
        self.fill_curvatures(regions, theta);
        self.tip_pose(regions, theta[0])
    }

    /// Forward kinematics of checked joints: equilibrium (warm-started from `warm` tube angles,
    /// else from the joint angles), tip pose, stability and strain.
    pub fn forward(&self, q: &Joints, warm: Option<&[f64]>) -> Result<ForwardSolution, KinError> {
        self.check_joints(q)?;
        let eq = self.equilibrium_in(self.regions(q), &q.alpha_rad, warm)?;
        Ok(self.solution_from(eq))
    }

    /// Forward kinematics of joints that are only checked for shape and finiteness, not for
    /// the limits: for measured joints, which noise or a fault can put slightly outside them
    /// (the safety layer then sees the limit breach from `check_joints` separately).
    pub fn forward_unchecked(
        &self,
        q: &Joints,
        warm: Option<&[f64]>,
    ) -> Result<ForwardSolution, KinError> {
        self.check_shape(q)?;
        let eq = self.equilibrium_in(self.regions(q), &q.alpha_rad, warm)?;
        Ok(self.solution_from(eq))
    }

    pub(crate) fn solution_from(&self, eq: Equilibrium) -> ForwardSolution {
        let tip = self.tip_pose(&eq.regions, eq.theta_rad[0]);
        let stability_margin = min_eigenvalue(&eq.hessian, self.n);
        let max_strain = self.max_strain(&eq);
        let strain_ok = (0..self.n).all(|i| max_strain[i] <= self.tubes[i].strain_limit);
        ForwardSolution {
            tip,
            equilibrium: eq,
            stability_margin,
            stable: stability_margin > 0.0,
            max_strain,
            strain_ok,
        }
    }

    /// Bending strain of each tube, `(OD/2) |k_j - kappa_ij u(theta_i)|`, maximised over regions.
    pub fn max_strain(&self, eq: &Equilibrium) -> [f64; MAX_TUBES] {
        let mut out = [0.0f64; MAX_TUBES];
        let mut sc = [(0.0, 0.0); MAX_TUBES];
        for i in 0..self.n {
            sc[i] = eq.theta_rad[i].sin_cos();
        }
        for r in eq.regions.as_slice() {
            for (i, m) in out.iter_mut().enumerate().take(self.n) {
                if !r.has_tube(i) {
                    continue;
                }
                let k = r.precurvature_per_mm[i];
                let (s, c) = sc[i];
                let dx = r.curvature_per_mm[0] - k * c;
                let dy = r.curvature_per_mm[1] - k * s;
                let strain = 0.5 * self.tubes[i].outer_diameter_mm * (dx * dx + dy * dy).sqrt();
                *m = f64::max(*m, strain);
            }
        }
        out
    }

    /// Samples the backbone from the front plate to the tip, at most `step_mm` apart, with every
    /// region end included. Runs off the control loop (the sink may allocate).
    pub fn backbone(
        &self,
        solution: &ForwardSolution,
        step_mm: f64,
        out: &mut impl Extend<BackbonePoint>,
    ) -> Result<(), KinError> {
        if !(step_mm.is_finite() && step_mm >= 1e-3) {
            return Err(KinError::InvalidArgument {
                field: "backbone_step_mm",
                value: step_mm,
                rule: "must be a finite spacing of at least 0.001 mm",
            });
        }
        out.extend([BackbonePoint {
            s_mm: 0.0,
            position_mm: [0.0; 3],
        }]);
        let mut base = Isometry3::identity();
        for r in solution.regions() {
            let pieces = (r.length_mm / step_mm).ceil().clamp(1.0, 1e6) as usize;
            for p in 1..=pieces {
                let l = r.length_mm * p as f64 / pieces as f64;
                let pt = base * arc_transform(r.curvature_per_mm, l) * Point3::origin();
                out.extend([BackbonePoint {
                    s_mm: r.start_mm + l,
                    position_mm: [pt.x, pt.y, pt.z],
                }]);
            }
            base *= arc_transform(r.curvature_per_mm, r.length_mm);
        }
        Ok(())
    }
}

/// Roll of a frame about its own z axis, relative to the minimal rotation taking the base z
/// axis onto the frame's z axis (the convention of `IkTarget::roll_rad`).
pub fn roll_of(rotation: &UnitQuaternion<f64>) -> f64 {
    let z = rotation * Vector3::z();
    let align = minimal_alignment(&z);
    let rel = align.inverse() * rotation;
    let x = rel * Vector3::x();
    x.y.atan2(x.x)
}

/// The rotation of least angle taking the base z axis onto `z` (unit); about x by pi for -z.
pub fn minimal_alignment(z: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::rotation_between(&Vector3::z(), z).unwrap_or_else(|| {
        UnitQuaternion::from_scaled_axis(Vector3::new(std::f64::consts::PI, 0.0, 0.0))
    })
}

/// The frame with tangent `z` (unit) and roll `roll_rad` in the convention of [`roll_of`].
pub fn frame_from_direction_roll(z: &Vector3<f64>, roll_rad: f64) -> UnitQuaternion<f64> {
    minimal_alignment(z) * roll(roll_rad)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The closed form as it was written before the one-`sin_cos` form: two trigonometric
    /// evaluations for the translation and the quaternion from the scaled axis.
    fn arc_reference(k: [f64; 2], l: f64) -> Isometry3<f64> {
        let (kx, ky) = (k[0], k[1]);
        let x = (kx * kx + ky * ky).sqrt() * l;
        let (a, b) = if x < 1e-4 {
            (0.5 - x * x / 24.0, 1.0 - x * x / 6.0)
        } else {
            ((1.0 - x.cos()) / (x * x), x.sin() / x)
        };
        let t = Vector3::new(kx * l * l * a, ky * l * l * a, l * b);
        let r = UnitQuaternion::from_scaled_axis(Vector3::new(-ky * l, kx * l, 0.0));
        Isometry3::from_parts(Translation3::from(t), r)
    }

    #[test]
    fn one_sin_cos_arc_matches_the_reference_form() {
        let mut worst = (0.0f64, 0.0f64);
        for (i, kx) in [0.0, 1e-9, -3e-6, 2e-4, 0.004, -0.02, 0.05]
            .into_iter()
            .enumerate()
        {
            for ky in [0.0, 5e-7, -0.003, 0.03] {
                for l in [0.0, 1e-6, 0.5, 20.0, 110.0, 300.0 + i as f64] {
                    let (a, b) = (arc_transform([kx, ky], l), arc_reference([kx, ky], l));
                    let dp = (a.translation.vector - b.translation.vector).norm();
                    // Quaternion coordinates (an angle from acos is no finer than 1e-8).
                    let (qa, qb) = (a.rotation.coords, b.rotation.coords);
                    let dr = (qa - qb).norm().min((qa + qb).norm());
                    assert!((a.rotation.norm() - 1.0).abs() < 1e-15);
                    worst = (worst.0.max(dp / l.max(1.0)), worst.1.max(dr));
                }
            }
        }
        // The reference's `1 - cos x` loses digits for small bends (x ~ 1e-4: 3e-13 of the
        // length); the half-angle form does not.
        assert!(worst.0 < 1e-12 && worst.1 < 1e-14, "{worst:?}");
    }
}
