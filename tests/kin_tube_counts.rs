//! One to six tubes: the same code paths (regions, equilibrium, Jacobian, IK, design check) work
//! for every tube count the configuration allows.

use cannula::config::{ModelConfig, TubeConfig};
use cannula::kinematics::{IkOptions, IkTarget, Model};

/// `n` nested tubes, innermost first, each wider and shorter than the one inside.
fn nested(n: usize) -> Model {
    let tubes: Vec<TubeConfig> = (0..n)
        .map(|i| {
            let id = if i == 0 { 0.0 } else { 0.5 + 0.55 * i as f64 };
            let od = 0.5 + 0.55 * (i + 1) as f64 - 0.05;
            let ls = 200.0 - 21.0 * i as f64 - 1.7 * (i * i) as f64;
            TubeConfig {
                name: Some(format!("t{i}")),
                outer_diameter_mm: od,
                inner_diameter_mm: id,
                straight_length_mm: ls,
                curved_length_mm: 30.0,
                precurvature_per_mm: 0.02 / (1.0 + i as f64),
                youngs_modulus_gpa: 60.0,
                poisson_ratio: 0.33,
                strain_limit: 0.08,
                extension_min_mm: -(ls + 30.0),
                extension_max_mm: 0.0,
            }
        })
        .collect();
    Model::new(&tubes, ModelConfig::default()).unwrap()
}

#[test]
fn every_tube_count_from_one_to_six() {
    for n in 1..=6 {
        let m = nested(n);
        assert_eq!(m.tube_count(), n);
        let check = m.design_check();
        assert_eq!(check.tubes.len(), n);
        // Irregular values keep every cut point apart (where two coincide the map has a kink).
        let u: Vec<f64> = (0..n)
            .map(|i| 0.31 + 0.1 * i as f64 + 0.013 * (i * i) as f64)
            .collect();
        let a: Vec<f64> = (0..n).map(|i| 0.7 * i as f64 - 1.0).collect();
        let q = m.joints_from_unit(&u, &a);
        m.check_joints(&q).unwrap();
        let sol = m.forward(&q, None).unwrap();
        assert!(sol.equilibrium.gradient_norm < 1e-8, "n = {n}");
        assert!(sol.stability_margin.is_finite());

        // Jacobian column by column against full finite differences.
        let jac = m.jacobian(&q, &sol).unwrap();
        for c in 0..2 * n {
            let h = 1e-5;
            let (mut qp, mut qm) = (q, q);
            if c < n {
                qp.beta_mm[c] += h;
                qm.beta_mm[c] -= h;
            } else {
                qp.alpha_rad[c - n] += h;
                qm.alpha_rad[c - n] -= h;
            }
            let sp = m.forward_unchecked(&qp, Some(sol.theta())).unwrap();
            let sm = m.forward_unchecked(&qm, Some(sol.theta())).unwrap();
            let v = (sp.position() - sm.position()) / (2.0 * h);
            for r in 0..3 {
                let jv = jac.linear[(r, c)];
                assert!(
                    (v[r] - jv).abs() < 1e-5 * v.norm().max(1.0),
                    "n {n} col {c}: {} vs {jv}",
                    v[r]
                );
            }
        }

        // Forward then inverse, cold from a small seed table.
        let seeds = m.seed_table(1024);
        let target = IkTarget::from_solution(&sol, n >= 2, false);
        let r = m
            .inverse_cold(&target, &seeds, &IkOptions::default())
            .unwrap();
        m.check_joints(&r.joints).unwrap();
        assert!(
            r.reachable,
            "n = {n}: {} mm {} rad",
            r.position_error_mm, r.direction_error_rad
        );
    }
}
