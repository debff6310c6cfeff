//! The fit: tip residuals, Levenberg-Marquardt over the chosen parameters and the tracker pose,
//! standard uncertainties from the Jacobian at the optimum, identifiability warnings, and the
//! held-out error of a k-fold cross-validation.

use nalgebra::{DMatrix, DVector, Matrix3, UnitQuaternion, Vector3};
use serde::Serialize;

use crate::config::{Config, ModelConfig};
use crate::kinematics::Model;

use super::lm::{minimize, LmOptions};
use super::measurements::{Frame, Measurement, Measurements};
use super::params::{Candidate, ModelParameter};
use super::predict::{predict, PredictError, Prediction};
use super::CalibrationError;

/// Choices of a calibration run.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationOptions {
    /// The model parameters to fit (the tracker pose is added unless the file's frame is the base).
    pub fit: Vec<ModelParameter>,
    /// Folds of the cross-validation (0 or 1: none).
    pub folds: usize,
    /// Weight of a unit-vector direction residual, in mm per unit (used when rows have directions).
    pub direction_weight_mm: f64,
}

impl Default for CalibrationOptions {
    fn default() -> Self {
        CalibrationOptions {
            fit: Vec::new(),
            folds: 5,
            direction_weight_mm: 10.0,
        }
    }
}

/// Tip position errors over the rows.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TipErrors {
    pub rms_mm: f64,
    pub max_mm: f64,
    /// Line of the file with the largest error.
    pub max_line: usize,
    pub rms_percent_of_length: f64,
    pub max_percent_of_length: f64,
}

/// The k-fold cross-validation: each row's error from a fit that did not see it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HeldOut {
    pub folds: usize,
    pub errors: TipErrors,
}

/// One fitted parameter, in display units.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FittedParameter {
    pub name: String,
    pub unit: &'static str,
    /// The configured value (`None` for the tracker pose, which has none).
    pub nominal: Option<f64>,
    pub value: f64,
    /// Standard uncertainty; `None` when the data do not determine the parameter (no measured
    /// tip depends on it, or it is part of an undetermined combination).
    pub uncertainty: Option<f64>,
    pub identifiable: bool,
    #[serde(skip)]
    pub model_parameter: Option<ModelParameter>,
}

/// The rigid transform taking tracker coordinates to the robot base: `p_base = R p_tracker + t`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrackerPose {
    pub rotation_vector_deg: [f64; 3],
    pub quaternion_wxyz: [f64; 4],
    pub translation_mm: [f64; 3],
}

impl TrackerPose {
    pub fn rotation(&self) -> UnitQuaternion<f64> {
        let [w, x, y, z] = self.quaternion_wxyz;
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z))
    }

    pub fn to_base(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation() * p + Vector3::from(self.translation_mm)
    }
}

/// Everything a calibration found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CalibrationReport {
    pub rows: usize,
    pub residuals: usize,
    pub frame: Frame,
    /// Mean length of the cannula beyond the front plate over the rows (the innermost tube's
    /// tip), the length the % figures refer to.
    pub robot_length_mm: f64,
    /// The nominal model (with the best tracker pose when it is fitted).
    pub before: TipErrors,
    pub after: TipErrors,
    pub held_out: Option<HeldOut>,
    pub parameters: Vec<FittedParameter>,
    pub tracker_to_base: Option<TrackerPose>,
    pub warnings: Vec<String>,
    pub iterations: u32,
    pub converged: bool,
    /// The calibrated model (tube descriptions and stage offsets).
    #[serde(skip)]
    pub calibrated: Candidate,
}

/// Correlation above which two parameters are reported as inseparable.
pub const CORRELATION_LIMIT: f64 = 0.99;
/// Relative singular value (of the column-scaled Jacobian) below which a combination of
/// parameters counts as undetermined.
/// (The finite-difference Jacobian is good to about 1e-5 relative, so an exact degeneracy shows
/// there, far below this.)
const NULL_SINGULAR_VALUE: f64 = 1e-4;
/// Tracker parameters: uncertainties are judged against 1 mm and 1 degree.
const TRACKER_FLOOR_MM: f64 = 1.0;
const TRACKER_FLOOR_DEG: f64 = 1.0;

/// The tracker pose is parametrised about the centroid of the measurements (so turns and shifts
/// are not correlated by a long lever arm): `p_base = exp(w) R0 (p - c) + t'`.
#[derive(Debug, Clone, Copy)]
struct TrackerBasis {
    r0: UnitQuaternion<f64>,
    centroid: Vector3<f64>,
}

struct Problem<'a> {
    settings: ModelConfig,
    nominal: &'a Candidate,
    params: &'a [ModelParameter],
    rows: &'a [Measurement],
    tracker: Option<TrackerBasis>,
    direction_weight: f64,
}

impl Problem<'_> {
    fn model_len(&self) -> usize {
        self.params.len()
    }

    fn len(&self) -> usize {
        self.params.len() + if self.tracker.is_some() { 6 } else { 0 }
    }

    fn candidate(&self, x: &DVector<f64>) -> Candidate {
        let mut c = self.nominal.clone();
        for (k, p) in self.params.iter().enumerate() {
            c.set(*p, x[k]);
        }
        c
    }

    /// The tracker rotation and the translation `t'` of the centroid.
    fn pose(&self, x: &DVector<f64>) -> Option<(UnitQuaternion<f64>, Vector3<f64>, Vector3<f64>)> {
        let b = self.tracker?;
        let m = self.model_len();
        let w = Vector3::new(x[m], x[m + 1], x[m + 2]);
        let t = Vector3::new(x[m + 3], x[m + 4], x[m + 5]);
        Some((UnitQuaternion::from_scaled_axis(w) * b.r0, t, b.centroid))
    }

    fn predict(
        &self,
        x: &DVector<f64>,
        warm: Option<&[Prediction]>,
    ) -> Result<Vec<Prediction>, PredictError> {
        predict(self.settings, &self.candidate(x), self.rows, warm)
    }

    fn residual_count(&self, mask: &[bool]) -> usize {
        self.rows
            .iter()
            .zip(mask)
            .filter(|(_, &m)| m)
            .map(|(r, _)| if r.direction.is_some() { 6 } else { 3 })
            .sum()
    }

    /// Position error vector of one row (model minus measurement), in the measurements' frame:
    /// there, turning the cannula and the tracker together about the base axis changes no
    /// residual at all, so the Jacobian shows that combination as undetermined (in the base
    /// frame it would turn the residuals themselves and look determined by the noise).
    fn row_error(&self, x: &DVector<f64>, row: &Measurement, pred: &Prediction) -> Vector3<f64> {
        match self.pose(x) {
            Some((r, t, c)) => r.inverse() * (pred.position_mm - t) - (row.position_mm - c),
            None => pred.position_mm - row.position_mm,
        }
    }

    fn residuals(&self, x: &DVector<f64>, preds: &[Prediction], mask: &[bool]) -> DVector<f64> {
        let mut out = DVector::zeros(self.residual_count(mask));
        let mut k = 0;
        for ((row, pred), _) in self.rows.iter().zip(preds).zip(mask).filter(|(_, &m)| m) {
            let e = self.row_error(x, row, pred);
            out.fixed_rows_mut::<3>(k).copy_from(&e);
            k += 3;
            if let Some(d) = row.direction {
                let model_d = match self.pose(x) {
                    Some((r, _, _)) => r.inverse() * pred.direction,
                    None => pred.direction,
                };
                out.fixed_rows_mut::<3>(k)
                    .copy_from(&(self.direction_weight * (model_d - d)));
                k += 3;
            }
        }
        out
    }

    fn jacobian(&self, x: &DVector<f64>, mask: &[bool]) -> Option<DMatrix<f64>> {
        let base = self.predict(x, None).ok()?;
        let r0 = self.residuals(x, &base, mask);
        let mut j = DMatrix::zeros(r0.len(), self.len());
        for (k, p) in self.params.iter().enumerate() {
            let h = p.step(x[k]);
            // Forward step, else backward (a parameter at the edge of its valid range).
            let col = [h, -h].iter().find_map(|&h| {
                let mut xp = x.clone();
                xp[k] += h;
                let preds = self.predict(&xp, Some(&base)).ok()?;
                Some((self.residuals(&xp, &preds, mask) - &r0) / h)
            })?;
            j.set_column(k, &col);
        }
        for k in self.model_len()..self.len() {
            let h = 1e-6;
            let mut xp = x.clone();
            xp[k] += h;
            j.set_column(k, &((self.residuals(&xp, &base, mask) - &r0) / h));
        }
        Some(j)
    }

    fn fit(&self, x0: DVector<f64>, mask: &[bool]) -> Option<super::lm::LmOutcome> {
        let mut residual = |x: &DVector<f64>| {
            let preds = self.predict(x, None).ok()?;
            Some(self.residuals(x, &preds, mask))
        };
        let mut jacobian = |x: &DVector<f64>, _: &DVector<f64>| self.jacobian(x, mask);
        minimize(x0, &mut residual, &mut jacobian, LmOptions::default())
    }

    fn errors(
        &self,
        x: &DVector<f64>,
        preds: &[Prediction],
        mask: &[bool],
        length: f64,
    ) -> TipErrors {
        let norms = self
            .rows
            .iter()
            .zip(preds)
            .zip(mask)
            .filter(|(_, &m)| m)
            .map(|((row, pred), _)| (row.line, self.row_error(x, row, pred).norm()));
        tip_errors(norms, length)
    }
}

fn tip_errors(norms: impl Iterator<Item = (usize, f64)>, length: f64) -> TipErrors {
    let (mut sum, mut count, mut max, mut max_line) = (0.0, 0usize, 0.0, 0);
    for (line, e) in norms {
        sum += e * e;
        count += 1;
        if e >= max {
            max = e;
            max_line = line;
        }
    }
    let rms = (sum / count.max(1) as f64).sqrt();
    TipErrors {
        rms_mm: rms,
        max_mm: max,
        max_line,
        rms_percent_of_length: 100.0 * rms / length,
        max_percent_of_length: 100.0 * max / length,
    }
}

/// The rotation `R` minimising `sum |R (m_i - cm) - (p_i - cp)|^2` (Kabsch).
fn kabsch(measured: &[Vector3<f64>], model: &[Vector3<f64>]) -> UnitQuaternion<f64> {
    let n = measured.len() as f64;
    let cm = measured.iter().sum::<Vector3<f64>>() / n;
    let cp = model.iter().sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    for (m, p) in measured.iter().zip(model) {
        h += (m - cm) * (p - cp).transpose();
    }
    let svd = h.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return UnitQuaternion::identity();
    };
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let r = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let r = nalgebra::Rotation3::from_matrix_unchecked(r);
    if r.matrix().iter().all(|v| v.is_finite()) {
        UnitQuaternion::from_rotation_matrix(&r)
    } else {
        UnitQuaternion::identity()
    }
}

/// Standard uncertainties and correlations from the Jacobian `j` and residual `r` at the
/// optimum: `cov = s^2 (J^T J)^+`, `s^2 = |r|^2 / (m - p)`, computed on the column-scaled
/// Jacobian, pseudo-inverse over its determined directions. The undetermined directions are
/// returned as combinations (parameter index, weight), and the parameters no residual depends
/// on separately; neither has an uncertainty.
struct Covariance {
    cov: DMatrix<f64>,
    no_effect: Vec<bool>,
    null_combinations: Vec<Vec<(usize, f64)>>,
}

fn covariance(j: &DMatrix<f64>, r: &DVector<f64>) -> Covariance {
    let (m, p) = j.shape();
    let dof = m.saturating_sub(p).max(1) as f64;
    let s2 = r.norm_squared() / dof;
    let norms: Vec<f64> = (0..p).map(|k| j.column(k).norm()).collect();
    let max_norm = norms.iter().cloned().fold(0.0, f64::max);
    let no_effect: Vec<bool> = norms
        .iter()
        .map(|&n| n.is_nan() || n <= 1e-12 * max_norm.max(1e-300))
        .collect();
    let live: Vec<usize> = (0..p).filter(|&k| !no_effect[k]).collect();
    let mut cov = DMatrix::zeros(p, p);
    let mut null_combinations = Vec::new();
    if !live.is_empty() {
        let mut js = DMatrix::zeros(m, live.len());
        for (c, &k) in live.iter().enumerate() {
            js.set_column(c, &(j.column(k) / norms[k]));
        }
        let svd = js.svd(false, true);
        let v_t = svd.v_t.expect("v_t requested");
        let smax = svd.singular_values.max();
        for (a, &ka) in live.iter().enumerate() {
            for (b, &kb) in live.iter().enumerate() {
                let mut sum = 0.0;
                for (s, sv) in svd.singular_values.iter().enumerate() {
                    if *sv >= NULL_SINGULAR_VALUE * smax {
                        sum += v_t[(s, a)] * v_t[(s, b)] / (sv * sv);
                    }
                }
                cov[(ka, kb)] = s2 * sum / (norms[ka] * norms[kb]);
            }
        }
        for (s, sv) in svd.singular_values.iter().enumerate() {
            if *sv < NULL_SINGULAR_VALUE * smax {
                let combo: Vec<(usize, f64)> = live
                    .iter()
                    .enumerate()
                    .filter(|(a, _)| v_t[(s, *a)].abs() > 0.05)
                    .map(|(a, &k)| (k, v_t[(s, a)]))
                    .collect();
                null_combinations.push(combo);
            }
        }
    }
    Covariance {
        cov,
        no_effect,
        null_combinations,
    }
}

/// Fits the model of `config` to the measurements.
pub fn calibrate(
    config: &Config,
    measurements: &Measurements,
    options: &CalibrationOptions,
) -> Result<CalibrationReport, CalibrationError> {
    let model = Model::from_config(config).map_err(|e| CalibrationError::Model(e.to_string()))?;
    let rows = &measurements.rows;
    let tube_names: Vec<String> = (0..model.tube_count())
        .map(|i| model.tube_name(i).to_owned())
        .collect();
    if !(options.direction_weight_mm.is_finite()
        && options.direction_weight_mm > 0.0
        && options.direction_weight_mm <= 1e4)
    {
        return Err(CalibrationError::Options(format!(
            "direction weight {} mm: must lie in (0, 10000]",
            options.direction_weight_mm
        )));
    }
    if options.folds > rows.len() {
        return Err(CalibrationError::Options(format!(
            "{} folds for {} rows: a fold needs at least one row",
            options.folds,
            rows.len()
        )));
    }
    let nominal = Candidate::nominal(&config.tubes);
    let inner_length = config.tubes[0].total_length_mm();
    // At least 1 um, so the % figures stay finite for a cannula retracted behind the plate.
    let robot_length = (rows
        .iter()
        .map(|r| r.joints.beta_mm[0] + inner_length)
        .sum::<f64>()
        / rows.len() as f64)
        .max(1e-3);
    let nominal_preds =
        predict(config.model, &nominal, rows, None).map_err(CalibrationError::Predict)?;

    let tracker = (measurements.frame == Frame::Tracker).then(|| {
        let measured: Vec<Vector3<f64>> = rows.iter().map(|r| r.position_mm).collect();
        let model_tips: Vec<Vector3<f64>> = nominal_preds.iter().map(|p| p.position_mm).collect();
        TrackerBasis {
            r0: kabsch(&measured, &model_tips),
            centroid: measured.iter().sum::<Vector3<f64>>() / rows.len() as f64,
        }
    });
    let tracker_x0 = |preds: &[Prediction]| {
        let c = preds.iter().map(|p| p.position_mm).sum::<Vector3<f64>>() / rows.len() as f64;
        [0.0, 0.0, 0.0, c.x, c.y, c.z]
    };
    let all = vec![true; rows.len()];

    // Before: the nominal model, with the best tracker pose when there is one to fit.
    let nominal_problem = Problem {
        settings: config.model,
        nominal: &nominal,
        params: &[],
        rows,
        tracker,
        direction_weight: options.direction_weight_mm,
    };
    let x_before = match tracker {
        Some(_) => {
            let x0 = DVector::from_row_slice(&tracker_x0(&nominal_preds));
            nominal_problem
                .fit(x0, &all)
                .ok_or_else(|| {
                    CalibrationError::Fit("the tracker pose fit of the nominal model failed".into())
                })?
                .x
        }
        None => DVector::zeros(0),
    };
    let before = nominal_problem.errors(&x_before, &nominal_preds, &all, robot_length);

    let problem = Problem {
        params: &options.fit,
        ..nominal_problem
    };
    let p = problem.len();
    let m = problem.residual_count(&all);
    if m <= p {
        return Err(CalibrationError::Options(format!(
            "{} rows give {m} residuals for {p} parameters: more measurements are needed",
            rows.len()
        )));
    }
    let mut x0 = DVector::zeros(p);
    for (k, par) in options.fit.iter().enumerate() {
        x0[k] = nominal.get(*par);
    }
    x0.rows_mut(problem.model_len(), p - problem.model_len())
        .copy_from(&x_before);
    let outcome = problem.fit(x0, &all).ok_or_else(|| {
        CalibrationError::Fit("the model could not be evaluated at its Jacobian".into())
    })?;
    let x = outcome.x.clone();
    let preds = problem
        .predict(&x, None)
        .map_err(CalibrationError::Predict)?;
    let after = problem.errors(&x, &preds, &all, robot_length);

    // Uncertainties, and the tracker translation t = t' - R c with its propagated covariance.
    let cov = covariance(&outcome.jacobian, &outcome.residual);
    let mut parameters = Vec::with_capacity(p);
    let mut names = Vec::with_capacity(p);
    let mut floors = Vec::with_capacity(p);
    for (k, par) in options.fit.iter().enumerate() {
        let (unit, scale) = par.unit();
        let name = par.name(&tube_names);
        names.push(name.clone());
        floors.push(scale * par.identification_floor());
        parameters.push(FittedParameter {
            name,
            unit,
            nominal: Some(scale * nominal.get(*par)),
            value: scale * x[k],
            uncertainty: (!cov.no_effect[k]).then(|| scale * cov.cov[(k, k)].sqrt()),
            identifiable: true,
            model_parameter: Some(*par),
        });
    }
    let mut tracker_to_base = None;
    if let Some((r, t_c, c)) = problem.pose(&x) {
        let mk = problem.model_len();
        let v = r * c;
        let t = t_c - v;
        let rv = r.scaled_axis();
        // dt = dt' + [v]x dw for a small turn dw about the base axes.
        let mut g = DMatrix::zeros(6, 6);
        g.view_mut((0, 0), (3, 3)).copy_from(&Matrix3::identity());
        g.view_mut((3, 0), (3, 3)).copy_from(&v.cross_matrix());
        g.view_mut((3, 3), (3, 3)).copy_from(&Matrix3::identity());
        let block = cov.cov.view((mk, mk), (6, 6)).into_owned();
        let tc = &g * block * g.transpose();
        let q = r.quaternion();
        tracker_to_base = Some(TrackerPose {
            rotation_vector_deg: [rv.x.to_degrees(), rv.y.to_degrees(), rv.z.to_degrees()],
            quaternion_wxyz: [q.w, q.i, q.j, q.k],
            translation_mm: [t.x, t.y, t.z],
        });
        for (a, axis) in ["x", "y", "z"].iter().enumerate() {
            names.push(format!("tracker.rotation_about_{axis}_deg"));
            floors.push(TRACKER_FLOOR_DEG);
            parameters.push(FittedParameter {
                name: format!("tracker.rotation_about_{axis}_deg"),
                unit: "deg",
                nominal: None,
                value: rv[a].to_degrees(),
                uncertainty: (!cov.no_effect[mk + a]).then(|| tc[(a, a)].sqrt().to_degrees()),
                identifiable: true,
                model_parameter: None,
            });
        }
        for (a, axis) in ["x", "y", "z"].iter().enumerate() {
            names.push(format!("tracker.translation_{axis}_mm"));
            floors.push(TRACKER_FLOOR_MM);
            parameters.push(FittedParameter {
                name: format!("tracker.translation_{axis}_mm"),
                unit: "mm",
                nominal: None,
                value: t[a],
                uncertainty: (!cov.no_effect[mk + 3 + a]).then(|| tc[(3 + a, 3 + a)].sqrt()),
                identifiable: true,
                model_parameter: None,
            });
        }
    }

    // Identifiability.
    let mut warnings = Vec::new();
    for k in 0..p {
        if cov.no_effect[k] {
            warnings.push(format!(
                "{}: no measured tip depends on it: the data cannot identify it (left at {})",
                names[k], parameters[k].value
            ));
            parameters[k].identifiable = false;
        }
    }
    // Members of an undetermined combination are named there once, not again pair by pair.
    let mut in_null = vec![false; p];
    for combo in &cov.null_combinations {
        let parts: Vec<String> = combo
            .iter()
            .map(|(k, w)| format!("{w:+.2} {}", names[*k]))
            .collect();
        warnings.push(format!(
            "the data cannot identify the combination {}: these parameters can change together \
             without moving any measured tip",
            parts.join(" ")
        ));
        for (k, _) in combo {
            parameters[*k].identifiable = false;
            parameters[*k].uncertainty = None;
            in_null[*k] = true;
        }
    }
    for k in 0..p {
        let par = &parameters[k];
        let Some(u) = par.uncertainty.filter(|_| !in_null[k]) else {
            continue;
        };
        // A parameter with a natural size is judged against its value, an offset (nominally
        // zero) against the floor it must be known to.
        let floor = floors[k];
        let has_size = matches!(
            par.model_parameter,
            Some(mp) if mp.identification_floor() == 0.0
        );
        let limit = if has_size { par.value.abs() } else { floor };
        if u > limit {
            let against = if has_size {
                format!("its value {:.4e}", par.value.abs())
            } else {
                format!("{floor} {}", par.unit)
            };
            warnings.push(format!(
                "{}: standard uncertainty {u:.3e} {} is larger than {against}: the data cannot \
                 identify it",
                par.name, par.unit
            ));
            parameters[k].identifiable = false;
        }
    }
    for a in 0..p {
        for b in a + 1..p {
            let (va, vb) = (cov.cov[(a, a)], cov.cov[(b, b)]);
            if cov.no_effect[a]
                || cov.no_effect[b]
                || (in_null[a] && in_null[b])
                || va <= 0.0
                || vb <= 0.0
            {
                continue;
            }
            let rho = cov.cov[(a, b)] / (va * vb).sqrt();
            if rho.abs() > CORRELATION_LIMIT {
                warnings.push(format!(
                    "{} and {}: correlation {rho:+.4}: the data cannot tell them apart",
                    names[a], names[b]
                ));
                parameters[a].identifiable = false;
                parameters[b].identifiable = false;
            }
        }
    }
    if !outcome.converged {
        warnings.push(format!(
            "the fit stopped at its iteration limit ({}) before converging",
            outcome.iterations
        ));
    }

    // Held-out error: each fold refitted without its rows (from the full fit, which is near the
    // training optimum), its rows predicted by that fit.
    let mut held_out = None;
    if options.folds >= 2 {
        let mut held = Vec::with_capacity(rows.len());
        for fold in 0..options.folds {
            let train: Vec<bool> = (0..rows.len()).map(|i| i % options.folds != fold).collect();
            if problem.residual_count(&train) <= p {
                held.clear();
                warnings.push(format!(
                    "too few rows for a {}-fold cross-validation of {p} parameters: no held-out error",
                    options.folds
                ));
                break;
            }
            let Some(fit) = problem.fit(x.clone(), &train) else {
                held.clear();
                warnings.push(format!(
                    "cross-validation fold {fold} could not be fitted: no held-out error"
                ));
                break;
            };
            let Ok(fold_preds) = problem.predict(&fit.x, None) else {
                held.clear();
                warnings.push(format!(
                    "cross-validation fold {fold}'s model cannot predict its rows: no held-out error"
                ));
                break;
            };
            for (i, row) in rows.iter().enumerate().filter(|(i, _)| !train[*i]) {
                held.push((
                    row.line,
                    problem.row_error(&fit.x, row, &fold_preds[i]).norm(),
                ));
            }
        }
        if !held.is_empty() {
            held_out = Some(HeldOut {
                folds: options.folds,
                errors: tip_errors(held.into_iter(), robot_length),
            });
        }
    }

    let report = CalibrationReport {
        rows: rows.len(),
        residuals: m,
        frame: measurements.frame,
        robot_length_mm: robot_length,
        before,
        after,
        held_out,
        parameters,
        tracker_to_base,
        warnings,
        iterations: outcome.iterations,
        converged: outcome.converged,
        calibrated: problem.candidate(&x),
    };
    let finite = [report.before, report.after]
        .iter()
        .chain(report.held_out.iter().map(|h| &h.errors))
        .all(|e| e.rms_mm.is_finite() && e.max_mm.is_finite())
        && report
            .parameters
            .iter()
            .all(|p| p.value.is_finite() && p.uncertainty.is_none_or(f64::is_finite));
    if !finite {
        return Err(CalibrationError::Fit(
            "the fit produced a non-finite value (the measurements are too far from any pose of the model)".into(),
        ));
    }
    Ok(report)
}
