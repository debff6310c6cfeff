//! Limits that protect the tubes (Section III): the pre-curvature bounds of eqs. 2-3, and the
//! design check of Section III-C, the worst case over every relative rotation and overlap.
//! Runtime strain and the elastic-stability margin are part of every `ForwardSolution`.

use serde::Serialize;

use super::Model;

/// Eq. 2: the largest curvature a straight tube of outer diameter `d` can be bent to at strain
/// `eps`, `2 eps / d` (8 % and 1 mm give 0.16 /mm, a 6.25 mm radius).
pub fn bending_curvature_bound(outer_diameter_mm: f64, strain_limit: f64) -> f64 {
    2.0 * strain_limit / outer_diameter_mm
}

/// Eq. 3: the largest pre-curvature a tube can have and still be straightened without plastic
/// deformation, `2 eps / (d (1 + eps))`.
pub fn straightening_curvature_bound(outer_diameter_mm: f64, strain_limit: f64) -> f64 {
    2.0 * strain_limit / (outer_diameter_mm * (1.0 + strain_limit))
}

/// The design check of one tube.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TubeDesign {
    pub index: usize,
    pub name: String,
    pub precurvature_per_mm: f64,
    /// Eq. 2's bound.
    pub bending_bound_per_mm: f64,
    /// Eq. 3's bound.
    pub straightening_bound_per_mm: f64,
    /// `straightening_bound - precurvature`: negative breaks eq. 3.
    pub precurvature_margin_per_mm: f64,
    /// Smallest in-plane equilibrium curvature over every configuration (eq. 6 with every
    /// other tube present straight, absent, or curved and rotated by 180 degrees).
    pub min_equilibrium_curvature_per_mm: f64,
    /// Section III-C: `precurvature - min_equilibrium_curvature`.
    pub delta_kappa_max_per_mm: f64,
    /// `straightening_bound - delta_kappa_max`: negative means some rotation can deform it.
    pub delta_kappa_margin_per_mm: f64,
    /// Strain at the worst case, `d/2 * delta_kappa_max`.
    pub worst_strain: f64,
    pub strain_limit: f64,
    pub ok: bool,
}

/// Elastic stability of one pair of tubes anti-aligned over their longest possible curved
/// overlap: snap-free while `GJ_eff > l EI_i EI_k kappa_i kappa_k / (EI_i + EI_k)`, with
/// `GJ_eff` the series stiffness of the two transmissions (model.md). Other tubes are ignored,
/// so this is a screening figure; the runtime margin is `ForwardSolution::stability_margin`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairStability {
    pub inner: usize,
    pub outer: usize,
    pub overlap_mm: f64,
    /// `GJ_eff` (N mm / rad).
    pub torsional_stiffness: f64,
    /// `l EI_i EI_k kappa_i kappa_k / (EI_i + EI_k)` (N mm / rad).
    pub bending_coupling: f64,
    /// `torsional_stiffness / bending_coupling`: above 1, no snap at 180 degrees.
    pub ratio: f64,
    pub snap_free: bool,
}

/// The design check of every tube, and the pairwise stability screening (informational: a
/// design may snap and still be used within a restricted rotation range).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DesignCheck {
    pub tubes: Vec<TubeDesign>,
    pub pairs: Vec<PairStability>,
    /// Every tube passes eqs. 2-3 and Section III-C.
    pub ok: bool,
}

impl Model {
    /// Section III's design check for every tube. Inner tubes always run through a tube's
    /// curved part (they are longer and reach beyond it); an outer tube may be absent there,
    /// present with its straight part, or with its curved part, so every combination is tried.
    pub fn design_check(&self) -> DesignCheck {
        let n = self.n;
        let mut tubes = Vec::with_capacity(n);
        for i in 0..n {
            let t = &self.tubes[i];
            let others: Vec<usize> = (0..n).filter(|&k| k != i).collect();
            let mut min_eq = t.precurvature_per_mm;
            // Each other tube: 0 = absent (outer tubes only), 1 = straight, 2 = curved at 180 deg.
            let combos = 3usize.pow(others.len() as u32);
            for code in 0..combos {
                let (mut num, mut den, mut c, mut valid) = (
                    t.bending_stiffness * t.precurvature_per_mm,
                    t.bending_stiffness,
                    code,
                    true,
                );
                for &k in &others {
                    let choice = c % 3;
                    c /= 3;
                    let o = &self.tubes[k];
                    match choice {
                        0 if k < i => valid = false,
                        0 => {}
                        1 => den += o.bending_stiffness,
                        _ => {
                            den += o.bending_stiffness;
                            num -= o.bending_stiffness * o.precurvature_per_mm;
                        }
                    }
                }
                if valid {
                    min_eq = min_eq.min(num / den);
                }
            }
            let bend = bending_curvature_bound(t.outer_diameter_mm, t.strain_limit);
            let straighten = straightening_curvature_bound(t.outer_diameter_mm, t.strain_limit);
            let delta = t.precurvature_per_mm - min_eq;
            let pre_margin = straighten - t.precurvature_per_mm;
            let delta_margin = straighten - delta;
            tubes.push(TubeDesign {
                index: i,
                name: self.tube_name(i).to_string(),
                precurvature_per_mm: t.precurvature_per_mm,
                bending_bound_per_mm: bend,
                straightening_bound_per_mm: straighten,
                precurvature_margin_per_mm: pre_margin,
                min_equilibrium_curvature_per_mm: min_eq,
                delta_kappa_max_per_mm: delta,
                delta_kappa_margin_per_mm: delta_margin,
                worst_strain: 0.5 * t.outer_diameter_mm * delta,
                strain_limit: t.strain_limit,
                ok: pre_margin >= 0.0 && delta_margin >= 0.0,
            });
        }
        let ok = tubes.iter().all(|t| t.ok);
        let mut pairs = Vec::new();
        for i in 0..n {
            for k in i + 1..n {
                let (a, b) = (&self.tubes[i], &self.tubes[k]);
                if a.precurvature_per_mm == 0.0 || b.precurvature_per_mm == 0.0 {
                    continue;
                }
                let overlap = a.curved_length_mm.min(b.curved_length_mm);
                let (ka, kb) = (a.transmission_stiffness, b.transmission_stiffness);
                let torsion = ka * kb / (ka + kb);
                let bending = overlap
                    * a.bending_stiffness
                    * b.bending_stiffness
                    * a.precurvature_per_mm
                    * b.precurvature_per_mm
                    / (a.bending_stiffness + b.bending_stiffness);
                pairs.push(PairStability {
                    inner: i,
                    outer: k,
                    overlap_mm: overlap,
                    torsional_stiffness: torsion,
                    bending_coupling: bending,
                    ratio: torsion / bending,
                    snap_free: torsion > bending,
                });
            }
        }
        DesignCheck { tubes, pairs, ok }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eq2_example_from_the_paper() {
        // 8 % strain, 1 mm tube: radius 6.25 mm.
        let k = bending_curvature_bound(1.0, 0.08);
        assert!((1.0 / k - 6.25).abs() < 1e-12);
        // Eq. 3 adds d/2 to the radius.
        let k3 = straightening_curvature_bound(1.0, 0.08);
        assert!((1.0 / k3 - (6.25 + 0.5)).abs() < 1e-12);
    }
}
