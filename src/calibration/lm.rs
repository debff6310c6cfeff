//! Levenberg-Marquardt with Marquardt's diagonal scaling, for a few dozen parameters.
//!
//! Written here rather than taken from the `levenberg-marquardt` crate: that crate is built on
//! nalgebra 0.34 and this project on 0.35, so every call would convert between two copies of
//! nalgebra; and the calibration needs the Jacobian at the optimum for the uncertainties anyway.

use nalgebra::{DMatrix, DVector};

/// Stopping rules.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LmOptions {
    pub max_iterations: u32,
    /// Stop when an accepted step lowers the cost by less than this fraction.
    pub cost_tolerance: f64,
    /// Stop when a step changes the residuals by less than this fraction of their norm.
    pub step_tolerance: f64,
}

impl Default for LmOptions {
    fn default() -> Self {
        LmOptions {
            max_iterations: 100,
            cost_tolerance: 1e-10,
            step_tolerance: 1e-9,
        }
    }
}

/// The result of a minimisation.
#[derive(Debug, Clone, PartialEq)]
pub struct LmOutcome {
    pub x: DVector<f64>,
    pub residual: DVector<f64>,
    /// Jacobian of the residual at `x`.
    pub jacobian: DMatrix<f64>,
    pub iterations: u32,
    /// A stopping rule was met (not the iteration limit).
    pub converged: bool,
}

/// The residual vector at a parameter vector (`None`: the model is undefined there).
pub type ResidualFn<'a> = dyn FnMut(&DVector<f64>) -> Option<DVector<f64>> + 'a;
/// The Jacobian at a parameter vector, given the residual there.
pub type JacobianFn<'a> = dyn FnMut(&DVector<f64>, &DVector<f64>) -> Option<DMatrix<f64>> + 'a;

/// Minimises `|r(x)|^2` from `x0`. `residual` returns `None` where the model is undefined (the
/// step is then refused like an uphill one); `jacobian(x, r(x))` gives the Jacobian. `None` from
/// the start point or its Jacobian ends the fit: there is nothing to descend from.
pub fn minimize(
    x0: DVector<f64>,
    residual: &mut ResidualFn<'_>,
    jacobian: &mut JacobianFn<'_>,
    options: LmOptions,
) -> Option<LmOutcome> {
    let mut x = x0;
    let mut r = residual(&x)?;
    let mut j = jacobian(&x, &r)?;
    let p = x.len();
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let mut converged = p == 0;
    while !converged && iterations < options.max_iterations {
        iterations += 1;
        let a = j.transpose() * &j;
        let g = j.transpose() * &r;
        let diag_floor = a.diagonal().max() * 1e-12 + f64::MIN_POSITIVE;
        let cost = 0.5 * r.norm_squared();
        let mut accepted = false;
        // Raise the damping until a step lowers the cost (or the damping says there is none).
        while lambda < 1e16 {
            let mut damped = a.clone();
            for k in 0..p {
                damped[(k, k)] += lambda * a[(k, k)].max(diag_floor);
            }
            let Some(chol) = damped.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step = -chol.solve(&g);
            let trial = &x + &step;
            match residual(&trial) {
                Some(rt) if 0.5 * rt.norm_squared() < cost => {
                    let new_cost = 0.5 * rt.norm_squared();
                    // The step's effect on the residuals, relative to their size.
                    let small_step = (&j * &step).norm()
                        <= options.step_tolerance * (r.norm() + f64::MIN_POSITIVE);
                    let small_gain = cost - new_cost <= options.cost_tolerance * cost;
                    x = trial;
                    r = rt;
                    j = jacobian(&x, &r)?;
                    lambda = (lambda / 3.0).max(1e-12);
                    accepted = true;
                    converged = small_step || small_gain;
                    break;
                }
                _ => lambda *= 4.0,
            }
        }
        if !accepted {
            // No downhill step at any damping: a minimum to the solver's precision.
            converged = true;
        }
    }
    Some(LmOutcome {
        x,
        residual: r,
        jacobian: j,
        iterations,
        converged,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fits_an_exponential_decay() {
        // y = a exp(-b t) sampled without noise: the fit returns (a, b) exactly.
        let t: Vec<f64> = (0..20).map(|k| k as f64 * 0.25).collect();
        let (a, b) = (3.0, 0.7);
        let y: Vec<f64> = t.iter().map(|t| a * (-b * t).exp()).collect();
        let mut res = |x: &DVector<f64>| {
            Some(DVector::from_iterator(
                t.len(),
                t.iter().zip(&y).map(|(t, y)| x[0] * (-x[1] * t).exp() - y),
            ))
        };
        let mut jac = |x: &DVector<f64>, _: &DVector<f64>| {
            let mut m = DMatrix::zeros(t.len(), 2);
            for (k, t) in t.iter().enumerate() {
                m[(k, 0)] = (-x[1] * t).exp();
                m[(k, 1)] = -x[0] * t * (-x[1] * t).exp();
            }
            Some(m)
        };
        let out = minimize(
            DVector::from_vec(vec![1.0, 0.1]),
            &mut res,
            &mut jac,
            LmOptions::default(),
        )
        .unwrap();
        assert!(out.converged);
        assert!((out.x[0] - a).abs() < 1e-8, "{}", out.x);
        assert!((out.x[1] - b).abs() < 1e-8, "{}", out.x);
    }

    #[test]
    fn refuses_steps_into_undefined_regions() {
        // Minimum of (x - 2)^2 but the model is undefined above 1.5: the fit stops at the edge
        // without ever returning an undefined point.
        let mut res = |x: &DVector<f64>| (x[0] <= 1.5).then(|| DVector::from_vec(vec![x[0] - 2.0]));
        let mut jac = |_: &DVector<f64>, _: &DVector<f64>| Some(DMatrix::from_element(1, 1, 1.0));
        let out = minimize(
            DVector::from_vec(vec![0.0]),
            &mut res,
            &mut jac,
            LmOptions::default(),
        )
        .unwrap();
        assert!(out.x[0] <= 1.5 && out.x[0] > 1.4, "{}", out.x);
    }
}
