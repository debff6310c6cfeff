//! Regions: the free length `s >= 0` cut at the front plate and at every tube's curve start and
//! tip; within a region the set of tubes and their local pre-curvatures are constant.

use super::{Joints, Model, MAX_REGIONS, MAX_TUBES};

/// Regions shorter than this are dropped (coincident cut points).
const MIN_REGION_MM: f64 = 1e-12;

/// One region of constant tube set.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Region {
    /// Arc length from the front plate to the region's start.
    pub start_mm: f64,
    pub length_mm: f64,
    /// Bit i set when tube i runs through the region.
    pub tubes_mask: u8,
    /// Local pre-curvature of each tube: 0 on its straight part or when absent.
    pub precurvature_per_mm: [f64; MAX_TUBES],
    /// Sum of the bending stiffnesses `EI` of the tubes present.
    pub bending_stiffness: f64,
    /// The 2-D curvature vector `(k_x, k_y)` in the untwisted backbone frame; set by the
    /// equilibrium (eqs. 6-8 for many tubes).
    pub curvature_per_mm: [f64; 2],
}

impl Region {
    /// True when tube `i` runs through the region.
    pub fn has_tube(&self, i: usize) -> bool {
        self.tubes_mask & (1 << i) != 0
    }

    /// Indices of the tubes present, innermost first.
    pub fn tube_indices(&self) -> impl Iterator<Item = usize> + '_ {
        (0..MAX_TUBES).filter(|&i| self.has_tube(i))
    }
}

/// The regions of one joint configuration, from the front plate to the tip.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Regions {
    items: [Region; MAX_REGIONS],
    len: usize,
}

impl Regions {
    pub fn as_slice(&self) -> &[Region] {
        &self.items[..self.len]
    }

    pub(crate) fn as_mut_slice(&mut self) -> &mut [Region] {
        &mut self.items[..self.len]
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Total free length (front plate to tip).
    pub fn length_mm(&self) -> f64 {
        self.as_slice().iter().map(|r| r.length_mm).sum()
    }
}

impl Model {
    /// Cuts the free length into regions for the given extensions (joints need not be checked,
    /// but must have this model's tube count).
    pub fn regions(&self, q: &Joints) -> Regions {
        let n = self.n;
        let mut cuts = [0.0f64; 2 * MAX_TUBES + 1];
        let mut m = 1; // cuts[0] = 0, the front plate.
        for i in 0..n {
            let t = &self.tubes[i];
            let b = q.beta_mm[i];
            for c in [b + t.straight_length_mm, b + t.length_mm()] {
                if c > 0.0 {
                    cuts[m] = c;
                    m += 1;
                }
            }
        }
        // Insertion sort: at most 13 values.
        for a in 1..m {
            let mut k = a;
            while k > 0 && cuts[k - 1] > cuts[k] {
                cuts.swap(k - 1, k);
                k -= 1;
            }
        }
        let mut out = Regions {
            items: [Region::default(); MAX_REGIONS],
            len: 0,
        };
        for w in 0..m.saturating_sub(1) {
            let (s0, s1) = (cuts[w], cuts[w + 1]);
            if s1 - s0 < MIN_REGION_MM {
                continue;
            }
            let mid = 0.5 * (s0 + s1);
            let mut r = Region {
                start_mm: s0,
                length_mm: s1 - s0,
                ..Region::default()
            };
            for i in 0..n {
                let t = &self.tubes[i];
                let b = q.beta_mm[i];
                if mid >= b && mid < b + t.length_mm() {
                    r.tubes_mask |= 1 << i;
                    r.bending_stiffness += t.bending_stiffness;
                    if mid >= b + t.straight_length_mm {
                        r.precurvature_per_mm[i] = t.precurvature_per_mm;
                    }
                }
            }
            if r.tubes_mask != 0 && out.len < MAX_REGIONS {
                out.items[out.len] = r;
                out.len += 1;
            }
        }
        out
    }
}
