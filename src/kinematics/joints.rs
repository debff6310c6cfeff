//! Joint values (extension `beta`, rotation `alpha` per tube) and the feasible set: stage travel
//! plus the telescoping constraints `beta_1 <= ... <= beta_n <= 0`, `beta_i + L_i >= beta_i+1 + L_i+1`.

use super::{KinError, Model, MAX_TUBES};

/// Slack for the telescoping and travel checks, so that values produced by the projection
/// (sums of lengths in floating point) are not rejected for a rounding error.
pub const LIMIT_TOLERANCE_MM: f64 = 1e-9;

/// Largest joint value [`Joints::new`] accepts (mm or rad).
pub const MAX_JOINT_VALUE: f64 = 1e4;

/// Joint values of up to [`MAX_TUBES`] tubes, innermost first. Entries past `n` are zero.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Joints {
    pub beta_mm: [f64; MAX_TUBES],
    pub alpha_rad: [f64; MAX_TUBES],
    pub n: usize,
}

impl Joints {
    /// Joints from slices of equal length (1..=MAX_TUBES) of finite values within
    /// [`MAX_JOINT_VALUE`] (travel limits are the model's to check).
    pub fn new(beta_mm: &[f64], alpha_rad: &[f64]) -> Result<Joints, KinError> {
        let n = beta_mm.len();
        if n == 0 || n > MAX_TUBES {
            return Err(KinError::WrongLength {
                field: "beta_mm",
                expected: MAX_TUBES.min(n.max(1)),
                got: n,
            });
        }
        if alpha_rad.len() != n {
            return Err(KinError::WrongLength {
                field: "alpha_rad",
                expected: n,
                got: alpha_rad.len(),
            });
        }
        let mut j = Joints {
            beta_mm: [0.0; MAX_TUBES],
            alpha_rad: [0.0; MAX_TUBES],
            n,
        };
        for (field, values, rule) in [
            (
                "beta_mm",
                beta_mm,
                "an extension must lie within [-10000, 10000] mm",
            ),
            (
                "alpha_rad",
                alpha_rad,
                "a rotation must lie within [-10000, 10000] rad",
            ),
        ] {
            for (index, &value) in values.iter().enumerate() {
                if !value.is_finite() {
                    return Err(KinError::NonFinite { field, index });
                }
                // Far beyond any stage, and where sums and trigonometry lose their meaning.
                if value.abs() > MAX_JOINT_VALUE {
                    return Err(KinError::InvalidArgument { field, value, rule });
                }
            }
        }
        j.beta_mm[..n].copy_from_slice(beta_mm);
        j.alpha_rad[..n].copy_from_slice(alpha_rad);
        Ok(j)
    }

    pub fn beta(&self) -> &[f64] {
        &self.beta_mm[..self.n]
    }

    pub fn alpha(&self) -> &[f64] {
        &self.alpha_rad[..self.n]
    }

    /// Joint `j` in the controller's loop order: extensions of tubes 1..n, then rotations.
    pub fn joint(&self, j: usize) -> f64 {
        if j < self.n {
            self.beta_mm[j]
        } else {
            self.alpha_rad[j - self.n]
        }
    }

    /// Sets joint `j` in loop order (see [`Joints::joint`]).
    pub fn set_joint(&mut self, j: usize, value: f64) {
        if j < self.n {
            self.beta_mm[j] = value;
        } else {
            self.alpha_rad[j - self.n] = value;
        }
    }
}

/// A joint configuration outside the feasible set, naming the tube and the bound.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum LimitError {
    #[error("tubes[{tube}]: beta_mm = {beta_mm} is outside its travel [{min_mm}, {max_mm}]")]
    Travel {
        tube: usize,
        beta_mm: f64,
        min_mm: f64,
        max_mm: f64,
    },
    #[error("tubes[{tube}]: beta_mm = {beta_mm} is ahead of tubes[{outer}] around it (beta_mm = {outer_beta_mm}); an inner base must not pass the outer one")]
    BaseOrder {
        tube: usize,
        beta_mm: f64,
        outer: usize,
        outer_beta_mm: f64,
    },
    #[error("tubes[{tube}]: its tip at {tip_mm} mm is behind the tip of tubes[{outer}] around it at {outer_tip_mm} mm")]
    TipOrder {
        tube: usize,
        tip_mm: f64,
        outer: usize,
        outer_tip_mm: f64,
    },
}

impl Model {
    /// Checks lengths, finiteness, travel limits and the telescoping constraints.
    pub fn check_joints(&self, q: &Joints) -> Result<(), KinError> {
        self.check_shape(q)?;
        let tol = LIMIT_TOLERANCE_MM;
        for i in 0..self.n {
            let t = &self.tubes[i];
            let b = q.beta_mm[i];
            if b < t.extension_min_mm - tol || b > t.extension_max_mm + tol {
                return Err(LimitError::Travel {
                    tube: i,
                    beta_mm: b,
                    min_mm: t.extension_min_mm,
                    max_mm: t.extension_max_mm,
                }
                .into());
            }
        }
        // Telescoping after travel, so a stage out of range is named as such.
        for i in 0..self.n {
            let t = &self.tubes[i];
            let b = q.beta_mm[i];
            if i + 1 < self.n {
                let o = &self.tubes[i + 1];
                let bo = q.beta_mm[i + 1];
                if b > bo + tol {
                    return Err(LimitError::BaseOrder {
                        tube: i,
                        beta_mm: b,
                        outer: i + 1,
                        outer_beta_mm: bo,
                    }
                    .into());
                }
                let (tip, outer_tip) = (b + t.length_mm(), bo + o.length_mm());
                if tip < outer_tip - tol {
                    return Err(LimitError::TipOrder {
                        tube: i,
                        tip_mm: tip,
                        outer: i + 1,
                        outer_tip_mm: outer_tip,
                    }
                    .into());
                }
            }
        }
        Ok(())
    }

    /// Checks that the joints have this model's tube count and finite values.
    pub fn check_shape(&self, q: &Joints) -> Result<(), KinError> {
        if q.n != self.n {
            return Err(KinError::WrongLength {
                field: "beta_mm",
                expected: self.n,
                got: q.n,
            });
        }
        for i in 0..self.n {
            if !q.beta_mm[i].is_finite() {
                return Err(KinError::NonFinite {
                    field: "beta_mm",
                    index: i,
                });
            }
            if !q.alpha_rad[i].is_finite() {
                return Err(KinError::NonFinite {
                    field: "alpha_rad",
                    index: i,
                });
            }
        }
        Ok(())
    }

    /// Moves the extensions onto the feasible set, outermost tube first, changing nothing that is
    /// already feasible (a projection, though not the Euclidean one). Non-finite values are
    /// replaced by the nearest travel bound (beta) or 0 (alpha), so the result is always usable.
    pub fn clamp_to_feasible(&self, q: &mut Joints) {
        q.n = self.n;
        for i in (0..self.n).rev() {
            let t = &self.tubes[i];
            let (mut lo, mut hi) = (t.feasible_min_mm, t.feasible_max_mm);
            if i + 1 < self.n {
                let outer_beta = q.beta_mm[i + 1];
                let d = t.length_mm() - self.tubes[i + 1].length_mm();
                lo = lo.max(outer_beta - d);
                hi = hi.min(outer_beta);
            }
            let b = q.beta_mm[i];
            let b = if b.is_nan() { hi } else { b };
            q.beta_mm[i] = b.clamp(lo, hi.max(lo));
            if !q.alpha_rad[i].is_finite() {
                q.alpha_rad[i] = 0.0;
            }
        }
    }

    /// A feasible configuration from unit-interval coordinates: `u[i]` places `beta_i` inside
    /// the interval the outer tubes leave it (outermost first), so `u` in `[0, 1]^n` covers the
    /// whole feasible set. Values outside `[0, 1]` are clamped. For sampling and seeding.
    pub fn joints_from_unit(&self, u: &[f64], alpha: &[f64]) -> Joints {
        let mut q = Joints {
            beta_mm: [0.0; MAX_TUBES],
            alpha_rad: [0.0; MAX_TUBES],
            n: self.n,
        };
        for i in (0..self.n).rev() {
            let t = &self.tubes[i];
            let (mut lo, mut hi) = (t.feasible_min_mm, t.feasible_max_mm);
            if i + 1 < self.n {
                let outer_beta = q.beta_mm[i + 1];
                let d = t.length_mm() - self.tubes[i + 1].length_mm();
                lo = lo.max(outer_beta - d);
                hi = hi.min(outer_beta);
            }
            let f = u.get(i).copied().unwrap_or(0.5);
            let f = if f.is_finite() {
                f.clamp(0.0, 1.0)
            } else {
                0.5
            };
            q.beta_mm[i] = lo + f * (hi.max(lo) - lo);
            q.alpha_rad[i] = alpha
                .get(i)
                .copied()
                .filter(|a| a.is_finite())
                .unwrap_or(0.0);
        }
        self.clamp_to_feasible(&mut q);
        q
    }

    /// The home configuration: every tube as far forward as the limits allow, no rotation.
    pub fn home(&self) -> Joints {
        let mut q = Joints {
            beta_mm: [0.0; MAX_TUBES],
            alpha_rad: [0.0; MAX_TUBES],
            n: self.n,
        };
        for i in 0..self.n {
            q.beta_mm[i] = self.tubes[i].feasible_max_mm;
        }
        self.clamp_to_feasible(&mut q);
        q
    }
}

#[cfg(test)]
mod loop_order_tests {
    use super::Joints;

    #[test]
    fn loop_order_is_extensions_then_rotations() {
        let mut q = Joints::new(&[-3.0, -2.0, -1.0], &[0.1, 0.2, 0.3]).unwrap();
        let order: Vec<f64> = (0..6).map(|j| q.joint(j)).collect();
        assert_eq!(order, [-3.0, -2.0, -1.0, 0.1, 0.2, 0.3]);
        q.set_joint(1, -5.0);
        q.set_joint(4, 0.7);
        assert_eq!(q.beta(), [-3.0, -5.0, -1.0]);
        assert_eq!(q.alpha(), [0.1, 0.7, 0.3]);
    }
}
