//! Synthetic measurements: tips of a model with known perturbed parameters, seen by a tracker at
//! a known pose, with Gaussian noise. For tests, benchmarks and the README's worked example
//! (`cargo run --release --example calibration_data`), never for a real calibration.

use std::fmt::Write as _;

use nalgebra::{UnitQuaternion, Vector3};

use crate::config::{Config, TubeConfig};
use crate::kinematics::{Joints, Model, MAX_TUBES};

use super::params::Candidate;
use super::predict::{follow_joint_path, PathSteps};

/// The model and tracker pose the measurements are made from.
#[derive(Debug, Clone, PartialEq)]
pub struct Truth {
    pub candidate: Candidate,
    /// `p_base = R p_tracker + t`.
    pub tracker_rotation: UnitQuaternion<f64>,
    pub tracker_translation_mm: Vector3<f64>,
}

/// The perturbation the issue states for the bench: curvatures 5 % off (+, -, + from the
/// innermost), stage zeros 1 mm and 2 degrees off (alternating sign), and a tracker turned and
/// shifted well away from the base.
pub fn bench_truth(tubes: &[TubeConfig]) -> Truth {
    let mut candidate = Candidate::nominal(tubes);
    for (i, t) in candidate.tubes.iter_mut().enumerate() {
        let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
        t.precurvature_per_mm *= 1.0 + 0.05 * sign;
        candidate.extension_offset_mm[i] = sign;
        candidate.rotation_offset_rad[i] = sign * 2f64.to_radians();
    }
    Truth {
        candidate,
        tracker_rotation: UnitQuaternion::from_scaled_axis(Vector3::new(
            20f64.to_radians(),
            -35f64.to_radians(),
            110f64.to_radians(),
        )),
        tracker_translation_mm: Vector3::new(150.0, -80.0, 320.0),
    }
}

/// How the rows are laid out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SyntheticOptions {
    pub rows: usize,
    /// Rows per continuous sequence: the first from the straight configuration, the others
    /// reached by a joint move from the row before (`path_start = 1`). 1: all independent.
    pub sequence: usize,
    /// Standard deviation of the position noise on each axis (mm).
    pub noise_mm: f64,
    pub seed: u64,
}

impl Default for SyntheticOptions {
    fn default() -> Self {
        SyntheticOptions {
            rows: 200,
            sequence: 10,
            noise_mm: 0.2,
            seed: 1,
        }
    }
}

/// SplitMix64: a small, fixed generator so a seed always gives the same file.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal (Box-Muller).
    fn normal(&mut self) -> f64 {
        let u = 1.0 - self.uniform();
        let v = self.uniform();
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
}

/// The continuation steps of the generator: ten times finer than the fit's, so the data do not
/// come from the same discretisation as the model that is fitted to them.
pub const GENERATOR_STEPS: PathSteps = PathSteps {
    max_mm: 0.05,
    max_rad: 0.002,
};

/// Measurements of `truth` as a CSV file (with the truth stated in its header comments).
pub fn generate(
    config: &Config,
    truth: &Truth,
    options: SyntheticOptions,
) -> Result<String, String> {
    let nominal = Model::from_config(config).map_err(|e| e.to_string())?;
    let model = Model::new(&truth.candidate.tubes, config.model).map_err(|e| e.to_string())?;
    let n = model.tube_count();
    let mut rng = Rng(options.seed);
    let c = &truth.candidate;
    let to_true = |reported: &Joints| {
        let mut q = *reported;
        for i in 0..n {
            q.beta_mm[i] += c.extension_offset_mm[i];
            q.alpha_rad[i] += c.rotation_offset_rad[i];
        }
        q
    };
    let mut out = String::new();
    let rv = truth.tracker_rotation.scaled_axis();
    let _ = writeln!(
        out,
        "# Synthetic measurements (cannula::calibration::synthetic, seed {}, {} rows, sequences of {}, noise {} mm per axis).",
        options.seed, options.rows, options.sequence, options.noise_mm
    );
    let _ = writeln!(out, "# True parameters:");
    for i in 0..n {
        let _ = writeln!(
            out,
            "#   {}: precurvature_per_mm {:.6} (configured {}), extension offset {} mm, rotation offset {} deg",
            nominal.tube_name(i),
            c.tubes[i].precurvature_per_mm,
            config.tubes[i].precurvature_per_mm,
            c.extension_offset_mm[i],
            c.rotation_offset_rad[i].to_degrees()
        );
    }
    let _ = writeln!(
        out,
        "#   tracker to base (p_base = R p_tracker + t): rotation vector [{:.3}, {:.3}, {:.3}] deg, t = [{}, {}, {}] mm",
        rv.x.to_degrees(),
        rv.y.to_degrees(),
        rv.z.to_degrees(),
        truth.tracker_translation_mm.x,
        truth.tracker_translation_mm.y,
        truth.tracker_translation_mm.z
    );
    let _ = writeln!(out, "# frame: tracker");
    let mut header: Vec<String> = (1..=n).map(|i| format!("beta{i}_mm")).collect();
    header.extend((1..=n).map(|i| format!("alpha{i}_rad")));
    header.extend(["x_mm", "y_mm", "z_mm", "path_start"].map(String::from));
    let _ = writeln!(out, "{}", header.join(","));

    let mut previous: Option<(Joints, [f64; MAX_TUBES])> = None;
    let mut written = 0;
    let mut attempts = 0;
    while written < options.rows {
        attempts += 1;
        if attempts > 100 * options.rows + 1000 {
            return Err("could not place the rows inside the joint limits".into());
        }
        let in_sequence = written % options.sequence.max(1) != 0;
        let reported = match (in_sequence, &previous) {
            (true, Some((prev, _))) => {
                let mut q = *prev;
                for i in 0..n {
                    q.beta_mm[i] += 6.0 * (rng.uniform() - 0.5);
                    q.alpha_rad[i] += 0.4 * (rng.uniform() - 0.5);
                }
                q
            }
            _ => {
                let u: Vec<f64> = (0..n).map(|_| 0.05 + 0.9 * rng.uniform()).collect();
                let a: Vec<f64> = (0..n)
                    .map(|_| std::f64::consts::PI * (2.0 * rng.uniform() - 1.0))
                    .collect();
                nominal.joints_from_unit(&u, &a)
            }
        };
        // Both the reported joints (what the stages say) and the true ones must be feasible.
        let q = to_true(&reported);
        if nominal.check_joints(&reported).is_err() || model.check_joints(&q).is_err() {
            continue;
        }
        let solution = match (in_sequence, &previous) {
            (true, Some((prev, theta))) => {
                follow_joint_path(&model, &to_true(prev), &theta[..n], &q, GENERATOR_STEPS)
            }
            _ => model.forward(&q, None),
        };
        let Ok(solution) = solution else { continue };
        if !solution.stable {
            continue;
        }
        let mut theta = [0.0; MAX_TUBES];
        theta[..n].copy_from_slice(solution.theta());
        let noise = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * options.noise_mm;
        let p = truth.tracker_rotation.inverse()
            * (solution.position() - truth.tracker_translation_mm)
            + noise;
        let mut cells: Vec<String> = reported.beta().iter().map(|v| format!("{v:.6}")).collect();
        cells.extend(reported.alpha().iter().map(|v| format!("{v:.6}")));
        cells.extend([p.x, p.y, p.z].iter().map(|v| format!("{v:.4}")));
        cells.push(if in_sequence { "1" } else { "0" }.into());
        let _ = writeln!(out, "{}", cells.join(","));
        previous = Some((reported, theta));
        written += 1;
    }
    Ok(out)
}
