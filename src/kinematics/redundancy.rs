//! Redundancy resolution: which of the many joint configurations that reach a target the IK
//! answers. A position-only target leaves 3 of the 6 joints free (a direction target 1), so the
//! choice is made deliberately, in two parts:
//!
//! - A joint-space metric `W` (diagonal): an extension counts in mm, a rotation of tube i in
//!   `rotation_mm_per_rad[i]` mm per rad. The solver's damping is `lambda W`, so its steps are the
//!   `W`-minimum-norm ones (the smallest joint move, in that metric, that makes the tip move).
//! - Secondary objectives, minimised in the `W`-weighted null space of the task once the target
//!   is reached (the task stays met: every null-space step is corrected back onto the target and
//!   kept only if the target is still reached and the objective fell):
//!   `weight_near_start / 2 |q - q_start|_W^2` (mm^2: stay near the joints the solve starts
//!   from), `- weight_stability ln(margin)` (keep the stability margin high),
//!   `- weight_strain ln(1 - strain / limit)` (worst tube: keep the strain margin high) and
//!   `weight_travel sum (1 - d / zone)^2` over the extension stages within `zone` (10 % of the
//!   travel) of a travel limit.
//!
//! The margin objectives need finite-difference gradients (2n equilibria), so they are used by
//! the off-loop solves ([`super::IkOptions::default`]); the control loop's warm solve
//! ([`super::IkOptions::control_loop`]) uses the metric, the near-start and the travel terms.

use serde::{Deserialize, Serialize};

use super::{Equilibrium, Joints, Model, MAX_TUBES};

/// Largest mm-per-rad a rotation may be given: 1 rad worth 10 m of extension.
pub const MAX_ROTATION_MM_PER_RAD: f64 = 1e4;
/// Smallest: below it a rotation is free and the solver's steps are unbounded in it.
pub const MIN_ROTATION_MM_PER_RAD: f64 = 1e-3;
/// Largest objective weight.
pub const MAX_WEIGHT: f64 = 1e6;
/// Fraction of an extension stage's travel, next to each limit, where the travel term acts.
pub const TRAVEL_ZONE_FRACTION: f64 = 0.1;

/// `[ik]`: the joint metric and the weights of the secondary objectives. Every key has a
/// default; `rotation_mm_per_rad` has one value per tube (innermost first), or is absent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IkConfig {
    /// What a radian of rotation of each tube's stage is worth in mm of extension.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rotation_mm_per_rad: Option<Vec<f64>>,
    pub weight_near_start: f64,
    pub weight_stability: f64,
    pub weight_strain: f64,
    pub weight_travel: f64,
}

/// The metric a tube's rotation gets when `rotation_mm_per_rad` is absent: about the distance
/// of the bench cannula's tip from its axis of rotation, so a rotation costs what the tip
/// motion it causes costs.
pub const DEFAULT_ROTATION_MM_PER_RAD: f64 = 20.0;

impl Default for IkConfig {
    fn default() -> Self {
        let r = Redundancy::default();
        IkConfig {
            rotation_mm_per_rad: None,
            weight_near_start: r.weight_near_start,
            weight_stability: r.weight_stability,
            weight_strain: r.weight_strain,
            weight_travel: r.weight_travel,
        }
    }
}

impl IkConfig {
    /// The rules: one metric value per tube, each finite and within
    /// [`MIN_ROTATION_MM_PER_RAD`, `MAX_ROTATION_MM_PER_RAD`]; weights finite in
    /// [0, `MAX_WEIGHT`]. Errors start with the key.
    pub fn validate(&self, tubes: usize) -> Result<(), String> {
        if let Some(v) = &self.rotation_mm_per_rad {
            if v.len() != tubes {
                return Err(format!(
                    "ik.rotation_mm_per_rad has {} values, the model has {tubes} tubes",
                    v.len()
                ));
            }
            for (i, &x) in v.iter().enumerate() {
                if !(MIN_ROTATION_MM_PER_RAD..=MAX_ROTATION_MM_PER_RAD).contains(&x) {
                    return Err(format!(
                        "ik.rotation_mm_per_rad[{i}] must lie in \
                         [{MIN_ROTATION_MM_PER_RAD}, {MAX_ROTATION_MM_PER_RAD}] mm/rad, got {x}"
                    ));
                }
            }
        }
        for (key, w) in [
            ("weight_near_start", self.weight_near_start),
            ("weight_stability", self.weight_stability),
            ("weight_strain", self.weight_strain),
            ("weight_travel", self.weight_travel),
        ] {
            if !(0.0..=MAX_WEIGHT).contains(&w) {
                return Err(format!("ik.{key} must lie in [0, {MAX_WEIGHT:e}], got {w}"));
            }
        }
        Ok(())
    }

    /// The solver's form (assumes [`IkConfig::validate`] passed for `tubes` tubes).
    pub fn redundancy(&self, tubes: usize) -> Redundancy {
        let mut r = Redundancy {
            weight_near_start: self.weight_near_start,
            weight_stability: self.weight_stability,
            weight_strain: self.weight_strain,
            weight_travel: self.weight_travel,
            ..Redundancy::default()
        };
        if let Some(v) = &self.rotation_mm_per_rad {
            for (i, &x) in v.iter().enumerate().take(tubes.min(MAX_TUBES)) {
                r.rotation_mm_per_rad[i] = x;
            }
        }
        r
    }
}

/// The joint metric and objective weights as the solver holds them (fixed size, `Copy`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Redundancy {
    pub rotation_mm_per_rad: [f64; MAX_TUBES],
    pub weight_near_start: f64,
    pub weight_stability: f64,
    pub weight_strain: f64,
    pub weight_travel: f64,
}

impl Default for Redundancy {
    fn default() -> Self {
        Redundancy {
            rotation_mm_per_rad: [DEFAULT_ROTATION_MM_PER_RAD; MAX_TUBES],
            weight_near_start: 1.0,
            weight_stability: 1.0,
            weight_strain: 1.0,
            weight_travel: 1.0,
        }
    }
}

impl Redundancy {
    /// The metric of the old solver: a radian weighs as much as a mm, no objectives.
    pub fn plain() -> Redundancy {
        Redundancy {
            rotation_mm_per_rad: [1.0; MAX_TUBES],
            weight_near_start: 0.0,
            weight_stability: 0.0,
            weight_strain: 0.0,
            weight_travel: 0.0,
        }
    }

    /// Checks the values (for callers that build one by hand).
    pub fn check(&self) -> Result<(), String> {
        let config = IkConfig {
            rotation_mm_per_rad: Some(self.rotation_mm_per_rad.to_vec()),
            weight_near_start: self.weight_near_start,
            weight_stability: self.weight_stability,
            weight_strain: self.weight_strain,
            weight_travel: self.weight_travel,
        };
        config.validate(MAX_TUBES)
    }

    /// Diagonal of `W` in solver order (extensions, then rotations).
    pub(crate) fn metric(&self, n: usize) -> [f64; 2 * MAX_TUBES] {
        let mut w = [1.0; 2 * MAX_TUBES];
        for i in 0..n {
            w[n + i] = self.rotation_mm_per_rad[i] * self.rotation_mm_per_rad[i];
        }
        w
    }

    /// Any objective switched on (with or without the margin terms).
    pub(crate) fn has_objectives(&self, margins: bool) -> bool {
        self.weight_near_start > 0.0
            || self.weight_travel > 0.0
            || (margins && (self.weight_stability > 0.0 || self.weight_strain > 0.0))
    }
}

/// Floors of the logarithmic barriers (a margin of zero is a fold, a strain fraction of 1 the
/// limit; past them the objective stays finite and steep).
const MARGIN_FLOOR: f64 = 1e-9;

impl Model {
    /// The joint metric and objective weights the IK uses.
    pub fn redundancy(&self) -> &Redundancy {
        &self.redundancy
    }

    /// The model with other redundancy settings (checked).
    pub fn with_redundancy(mut self, r: Redundancy) -> Result<Model, super::KinError> {
        r.check().map_err(super::KinError::Config)?;
        self.redundancy = r;
        Ok(self)
    }

    /// The secondary objective at `q` (equilibrium `eq`), with or without the margin terms.
    pub(crate) fn objective(
        &self,
        q: &Joints,
        eq: &Equilibrium,
        anchor: &Joints,
        margins: bool,
    ) -> f64 {
        let r = &self.redundancy;
        let n = self.n;
        let w = r.metric(n);
        let mut f = 0.0;
        if r.weight_near_start > 0.0 {
            let mut d2 = 0.0;
            for i in 0..n {
                let db = q.beta_mm[i] - anchor.beta_mm[i];
                let da = q.alpha_rad[i] - anchor.alpha_rad[i];
                d2 += w[i] * db * db + w[n + i] * da * da;
            }
            f += 0.5 * r.weight_near_start * d2;
        }
        if r.weight_travel > 0.0 {
            for i in 0..n {
                let t = &self.tubes[i];
                let zone = TRAVEL_ZONE_FRACTION * (t.extension_max_mm - t.extension_min_mm);
                let d = (q.beta_mm[i] - t.extension_min_mm).min(t.extension_max_mm - q.beta_mm[i]);
                if zone > 0.0 && d < zone {
                    let x = 1.0 - d.max(0.0) / zone;
                    f += r.weight_travel * x * x;
                }
            }
        }
        if margins {
            f += self.margin_objective(eq);
        }
        f
    }

    /// The stability and strain terms alone.
    fn margin_objective(&self, eq: &Equilibrium) -> f64 {
        let r = &self.redundancy;
        let mut f = 0.0;
        if r.weight_stability > 0.0 {
            let m = super::linalg::min_eigenvalue(&eq.hessian, self.n);
            f -= r.weight_stability * m.max(MARGIN_FLOOR).ln();
        }
        if r.weight_strain > 0.0 {
            let strain = self.max_strain(eq);
            let worst = (0..self.n)
                .map(|i| strain[i] / self.tubes[i].strain_limit)
                .fold(0.0, f64::max);
            f -= r.weight_strain * (1.0 - worst).max(MARGIN_FLOOR).ln();
        }
        f
    }

    /// The objective's gradient in solver order (extensions, then rotations): the near-start
    /// and travel terms analytically, the margin terms by forward differences (one
    /// equilibrium per joint, warm-started from `eq`). `None` when an equilibrium fails.
    pub(crate) fn objective_gradient(
        &self,
        q: &Joints,
        eq: &Equilibrium,
        anchor: &Joints,
        margins: bool,
    ) -> Option<[f64; 2 * MAX_TUBES]> {
        let r = &self.redundancy;
        let n = self.n;
        let w = r.metric(n);
        let mut g = [0.0; 2 * MAX_TUBES];
        if r.weight_near_start > 0.0 {
            for i in 0..n {
                g[i] += r.weight_near_start * w[i] * (q.beta_mm[i] - anchor.beta_mm[i]);
                g[n + i] += r.weight_near_start * w[n + i] * (q.alpha_rad[i] - anchor.alpha_rad[i]);
            }
        }
        if r.weight_travel > 0.0 {
            for i in 0..n {
                let t = &self.tubes[i];
                let zone = TRAVEL_ZONE_FRACTION * (t.extension_max_mm - t.extension_min_mm);
                let to_min = q.beta_mm[i] - t.extension_min_mm;
                let to_max = t.extension_max_mm - q.beta_mm[i];
                let (d, sign) = if to_min <= to_max {
                    (to_min, 1.0)
                } else {
                    (to_max, -1.0)
                };
                if zone > 0.0 && d < zone {
                    let x = 1.0 - d.max(0.0) / zone;
                    // d(x^2)/dbeta = 2x * (-1/zone) * dd/dbeta, dd/dbeta = sign.
                    g[i] -= r.weight_travel * 2.0 * x * sign / zone;
                }
            }
        }
        let margin_terms = margins && (r.weight_stability > 0.0 || r.weight_strain > 0.0);
        if margin_terms {
            let f0 = self.margin_objective(eq);
            for j in 0..2 * n {
                // Steps of about 1e-6 of the joint's scale: mm, and rad in its metric.
                let h = if j < n {
                    1e-6
                } else {
                    1e-6 / w[j].sqrt().max(1.0)
                };
                let mut p = *q;
                p.set_joint(j, q.joint(j) + h);
                let e = self
                    .equilibrium_in(self.regions(&p), &p.alpha_rad, Some(&eq.theta_rad[..n]))
                    .ok()?;
                g[j] += (self.margin_objective(&e) - f0) / h;
            }
        }
        Some(g)
    }
}
