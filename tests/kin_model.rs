//! The energy model against its own definitions and the paper: derivatives against finite
//! differences, eqs. 7-8 at equilibrium, closed-form cases, Table I, Section IV-C, stability.
#![allow(clippy::needless_range_loop)]

use std::f64::consts::PI;

use cannula::config::{Config, ModelConfig, TubeConfig};
use cannula::kinematics::{Joints, Model, MAX_TUBES};

fn default_model() -> Model {
    let (c, _) = Config::load(concat!(env!("CARGO_MANIFEST_DIR"), "/config/default.toml")).unwrap();
    Model::from_config(&c).unwrap()
}

fn seed_model() -> Model {
    let (c, _) = Config::load(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/seed-rotation.toml"
    ))
    .unwrap();
    Model::from_config(&c).unwrap()
}

#[allow(clippy::too_many_arguments)]
fn tube(od: f64, id: f64, ls: f64, lc: f64, kappa: f64, min: f64) -> TubeConfig {
    TubeConfig {
        name: None,
        outer_diameter_mm: od,
        inner_diameter_mm: id,
        straight_length_mm: ls,
        curved_length_mm: lc,
        precurvature_per_mm: kappa,
        youngs_modulus_gpa: 60.0,
        poisson_ratio: 0.33,
        strain_limit: 0.08,
        extension_min_mm: min,
        extension_max_mm: 0.0,
    }
}

/// Configurations off the kinks of the map (no two cut points coincide, none on the plate).
fn configs() -> Vec<Joints> {
    vec![
        Joints::new(&[-150.0, -110.0, -72.0], &[0.3, 1.9, -0.7]).unwrap(),
        Joints::new(&[-185.3, -131.7, -101.1], &[0.0, 2.8, 3.0]).unwrap(),
        Joints::new(&[-178.9, -147.2, -118.6], &[1.0, -2.0, 0.5]).unwrap(),
        Joints::new(&[-111.3, -61.7, -31.9], &[3.1, 0.2, -3.1]).unwrap(),
    ]
}

#[test]
fn gradient_and_hessian_match_finite_differences() {
    let m = default_model();
    for q in configs() {
        m.check_joints(&q).unwrap();
        let regions = m.regions(&q);
        // Away from the equilibrium, so the gradient is not zero.
        let mut theta = q.alpha_rad;
        theta[0] += 0.4;
        theta[1] -= 0.9;
        theta[2] += 0.2;
        let mut g = [0.0; MAX_TUBES];
        let mut h = [[0.0; MAX_TUBES]; MAX_TUBES];
        let e = m.energy_derivatives(&regions, &q.alpha_rad, &theta, &mut g, &mut h);
        assert!((e - m.energy(&regions, &q.alpha_rad, &theta)).abs() < 1e-9 * e.abs().max(1.0));
        let step = 1e-5;
        for i in 0..3 {
            let mut tp = theta;
            tp[i] += step;
            let mut tm = theta;
            tm[i] -= step;
            let fd = (m.energy(&regions, &q.alpha_rad, &tp)
                - m.energy(&regions, &q.alpha_rad, &tm))
                / (2.0 * step);
            assert!(
                (fd - g[i]).abs() < 1e-6 * g[i].abs().max(1.0),
                "grad {i}: {fd} vs {}",
                g[i]
            );
            let (mut gp, mut gm) = ([0.0; MAX_TUBES], [0.0; MAX_TUBES]);
            let mut scratch = [[0.0; MAX_TUBES]; MAX_TUBES];
            m.energy_derivatives(&regions, &q.alpha_rad, &tp, &mut gp, &mut scratch);
            m.energy_derivatives(&regions, &q.alpha_rad, &tm, &mut gm, &mut scratch);
            for k in 0..3 {
                let fd = (gp[k] - gm[k]) / (2.0 * step);
                assert!(
                    (fd - h[k][i]).abs() < 1e-6 * h[k][i].abs().max(1.0),
                    "hess {k},{i}: {fd} vs {}",
                    h[k][i]
                );
            }
        }
    }
}

#[test]
fn equilibrium_has_zero_gradient_and_eq8_cross_plane_curvature() {
    let m = default_model();
    for q in configs() {
        let sol = m.forward(&q, None).unwrap();
        assert!(
            sol.equilibrium.gradient_norm < 1e-8,
            "{}",
            sol.equilibrium.gradient_norm
        );
        let theta = sol.theta();
        for r in sol.regions() {
            let [kx, ky] = r.curvature_per_mm;
            let phi = ky.atan2(kx);
            // Eqs. 7-8 in the equilibrium plane phi, over the tubes present.
            let (mut num_x, mut num_y, mut den) = (0.0, 0.0, 0.0);
            for i in r.tube_indices() {
                let t = &m.tubes()[i];
                let k = r.precurvature_per_mm[i];
                num_x += t.bending_stiffness * k * (theta[i] - phi).cos();
                num_y += t.bending_stiffness * k * (theta[i] - phi).sin();
                den += t.bending_stiffness;
            }
            let kappa = (kx * kx + ky * ky).sqrt();
            assert!(
                (num_y / den).abs() < 1e-12,
                "eq. 8 cross-plane {}",
                num_y / den
            );
            assert!(
                (num_x / den - kappa).abs() < 1e-12,
                "eq. 7 {} vs {kappa}",
                num_x / den
            );
        }
        assert!(sol.stable && sol.stability_margin > 0.0);
    }
}

#[test]
fn single_tube_is_the_closed_form_arc() {
    let (kappa, ls, lc) = (0.02, 80.0, 50.0);
    let m = Model::new(
        &[tube(1.0, 0.5, ls, lc, kappa, -130.0)],
        ModelConfig::default(),
    )
    .unwrap();
    for (beta, alpha) in [(-80.0, 0.0), (-60.0, 0.7), (-100.0, -2.5)] {
        let q = Joints::new(&[beta], &[alpha]).unwrap();
        let sol = m.forward(&q, None).unwrap();
        let straight = beta + ls; // free straight length (<= 0 when the curve starts behind)
        let arc = lc + straight.min(0.0);
        let (s0, a) = (straight.max(0.0), kappa * arc);
        let r = (1.0 - a.cos()) / kappa;
        let expect = [r * alpha.cos(), r * alpha.sin(), s0 + a.sin() / kappa];
        let p = sol.position();
        for k in 0..3 {
            assert!(
                (p[k] - expect[k]).abs() < 1e-10,
                "beta {beta}: {p:?} vs {expect:?}"
            );
        }
        // Tangent bent by kappa * arc toward alpha, no torsion for one tube, roll = alpha.
        let d = sol.direction();
        assert!((d.z - a.cos()).abs() < 1e-12);
        assert!((sol.theta()[0] - alpha).abs() < 1e-12);
        // A lone tube takes its own shape: no bending strain anywhere.
        assert!(sol.max_strain()[0].abs() < 1e-15);
    }
}

#[test]
fn two_identical_tubes_anti_aligned_are_straight() {
    // A wire and a tube with equal second moments (OD^4 - ID^4 equal) and equal curvature.
    let od = 2f64.powf(0.25);
    let tubes = [
        tube(1.0, 0.0, 30.0, 40.0, 0.02, -70.0),
        tube(od, 1.0, 30.0, 40.0, 0.02, -70.0),
    ];
    let m = Model::new(&tubes, ModelConfig::default()).unwrap();
    let q = Joints::new(&[-30.0, -30.0], &[0.3, 0.3 + PI]).unwrap();
    let sol = m.forward(&q, None).unwrap();
    assert!(sol.stable, "margin {}", sol.stability_margin);
    for r in sol.regions() {
        let k = r.curvature_per_mm;
        assert!(k[0].hypot(k[1]) < 1e-12, "region curvature {k:?}");
    }
    let p = sol.position();
    assert!(
        p.x.abs() < 1e-9 && p.y.abs() < 1e-9 && (p.z - 40.0).abs() < 1e-9,
        "{p:?}"
    );
    // Aligned they bend with the common curvature.
    let q = Joints::new(&[-30.0, -30.0], &[0.3, 0.3]).unwrap();
    let sol = m.forward(&q, None).unwrap();
    let k = sol.regions()[0].curvature_per_mm;
    assert!((k[0].hypot(k[1]) - 0.02).abs() < 1e-12);
}

#[test]
fn table_one_predicted_radii() {
    // Table I rows: tube ID, tube OD, tube kappa, wire OD, predicted radius (eq. 6).
    let rows = [
        (0.622, 0.800, 0.044, 0.43, 25.5),
        (0.965, 1.27, 0.020, 0.8, 61.2),
        (1.47, 1.78, 0.021, 1.2954, 72.8),
        (2.01, 2.39, 0.028, 1.6002, 50.5),
    ];
    for (id, od, kappa, wire, r_pred) in rows {
        let tubes = [
            tube(wire, 0.0, 50.0, 30.0, 0.0, -80.0),
            tube(od, id, 50.0, 30.0, kappa, -80.0),
        ];
        let m = Model::new(&tubes, ModelConfig::default()).unwrap();
        let q = Joints::new(&[-50.0, -50.0], &[0.0, 0.0]).unwrap();
        let sol = m.forward(&q, None).unwrap();
        let k = sol.regions()[0].curvature_per_mm;
        let r = 1.0 / k[0].hypot(k[1]);
        // Eq. 6 from the table's own inputs.
        let (it, iw) = (od.powi(4) - id.powi(4), wire.powi(4));
        let r_eq6 = (it + iw) / (it * kappa);
        assert!((r - r_eq6).abs() < 1e-9 * r, "{r} vs {r_eq6}");
        // The paper's column, within the rounding of its tabulated curvatures (2 %).
        assert!(
            (r - r_pred).abs() < 0.02 * r_pred,
            "OD {od}: {r} vs table {r_pred}"
        );
    }
}

#[test]
fn seed_rotation_lags_and_straightens() {
    // Section IV-C: the outer tube rotated by the input angle, the wire held at 0.
    let m = seed_model();
    let mut last_kappa = f64::INFINITY;
    let mut warm: Option<Vec<f64>> = None;
    for deg in (0..=180).step_by(10) {
        let input = (deg as f64).to_radians();
        let q = Joints::new(&[-49.0, -16.0], &[0.0, input]).unwrap();
        let sol = m.forward(&q, warm.as_deref()).unwrap();
        warm = Some(sol.theta().to_vec());
        let k = sol.regions()[0].curvature_per_mm;
        let kappa = k[0].hypot(k[1]);
        let phi = k[1].atan2(k[0]);
        assert!(
            kappa <= last_kappa + 1e-12,
            "{deg} deg: curvature must fall toward 180"
        );
        if deg > 0 && deg < 180 {
            // The equilibrium plane lies between the wire (0) and the tube (input) and lags the
            // input; torsion winds the tube back (theta_2 < input) and the wire forward.
            assert!(phi > 0.0 && phi < input, "{deg} deg: plane {phi}");
            assert!(sol.theta()[1] < input && sol.theta()[0] > 0.0);
        }
        assert!(sol.stable);
        last_kappa = kappa;
    }
    assert!(m.design_check().pairs[0].snap_free);
    // Aligned: eq. 6; anti-aligned: the difference of moments.
    let (ew, et) = (
        m.tubes()[0].bending_stiffness,
        m.tubes()[1].bending_stiffness,
    );
    let aligned = (ew * 0.0157 + et * 0.0263) / (ew + et);
    let q = Joints::new(&[-49.0, -16.0], &[0.0, 0.0]).unwrap();
    let k = m.forward(&q, None).unwrap().regions()[0].curvature_per_mm;
    assert!((k[0] - aligned).abs() < 1e-12);
    assert!(last_kappa < 0.5 * aligned);
}

#[test]
fn stability_margin_changes_sign_at_the_two_tube_threshold() {
    // Anti-aligned pair: stable iff GJ_eff > l EI1 EI2 k1 k2 / (EI1 + EI2).
    let critical_ls = |m: &Model| {
        let t = m.tubes();
        let l = 40.0;
        let bend = l * t[0].bending_stiffness * t[1].bending_stiffness * 0.03 * 0.03
            / (t[0].bending_stiffness + t[1].bending_stiffness);
        // Equal transmission lengths: GJ_eff = (GJ1 GJ2 / (GJ1 + GJ2)) / Ls.
        let gj = t[0].torsional_stiffness * t[1].torsional_stiffness
            / (t[0].torsional_stiffness + t[1].torsional_stiffness);
        gj / bend
    };
    let make = |ls: f64| {
        let tubes = [
            tube(1.0, 0.0, ls, 40.0, 0.03, -ls - 40.0),
            tube(1.4, 1.1, ls, 40.0, 0.03, -ls - 40.0),
        ];
        Model::new(&tubes, ModelConfig::default()).unwrap()
    };
    let ls_crit = critical_ls(&make(100.0));
    for (factor, expect_stable) in [(0.8, true), (1.25, false)] {
        let ls = factor * ls_crit;
        let m = make(ls);
        let q = Joints::new(&[-ls, -ls], &[0.0, PI]).unwrap();
        let sol = m.forward(&q, None).unwrap();
        assert_eq!(
            sol.stable, expect_stable,
            "Ls {ls} (critical {ls_crit}): margin {}",
            sol.stability_margin
        );
        // The design check's screening agrees with the runtime margin for a lone pair.
        let pair = &m.design_check().pairs[0];
        assert_eq!(pair.snap_free, expect_stable, "{pair:?}");
    }
}

#[test]
fn jacobian_matches_finite_differences_of_forward() {
    let m = default_model();
    for q in configs() {
        let sol = m.forward(&q, None).unwrap();
        let jac = m.jacobian(&q, &sol).unwrap();
        for c in 0..6 {
            let h = 1e-5;
            let (mut qp, mut qm) = (q, q);
            if c < 3 {
                qp.beta_mm[c] += h;
                qm.beta_mm[c] -= h;
            } else {
                qp.alpha_rad[c - 3] += h;
                qm.alpha_rad[c - 3] -= h;
            }
            let sp = m.forward(&qp, Some(sol.theta())).unwrap();
            let sm = m.forward(&qm, Some(sol.theta())).unwrap();
            let v = (sp.position() - sm.position()) / (2.0 * h);
            let w = (sp.tip.rotation * sm.tip.rotation.inverse()).scaled_axis() / (2.0 * h);
            for r in 0..3 {
                let (jv, jw) = (jac.linear[(r, c)], jac.angular[(r, c)]);
                assert!(
                    (v[r] - jv).abs() < 1e-5 * v.norm().max(1.0),
                    "col {c} row {r}: {} vs {jv}",
                    v[r]
                );
                assert!(
                    (w[r] - jw).abs() < 1e-5 * w.norm().max(1e-2),
                    "col {c} row {r}: {} vs {jw}",
                    w[r]
                );
            }
        }
    }
}

#[test]
fn limits_name_the_tube_and_bound() {
    let m = default_model();
    let q = Joints::new(&[-100.0, -110.0, -70.0], &[0.0; 3]).unwrap();
    let e = m.check_joints(&q).unwrap_err().to_string();
    assert!(e.contains("tubes[0]") && e.contains("tubes[1]"), "{e}");
    let q = Joints::new(&[-230.0, -20.0, -10.0], &[0.0; 3]).unwrap();
    let e = m.check_joints(&q).unwrap_err().to_string();
    assert!(e.contains("tip") && e.contains("behind"), "{e}");
    // Joints::new refuses non-finite values; joints set field by field (as a loop computes
    // them) can still hold them, and the checks and the clamp must cope.
    assert!(Joints::new(&[5.0, -200.0, f64::NAN], &[0.0, 0.0, 1.0]).is_err());
    let mut q = Joints::new(&[5.0, -200.0, 0.0], &[0.0, 0.0, 1.0]).unwrap();
    q.beta_mm[2] = f64::NAN;
    q.alpha_rad[1] = f64::INFINITY;
    assert!(m.check_joints(&q).is_err());
    m.clamp_to_feasible(&mut q);
    m.check_joints(&q).unwrap();
    assert!(m.forward(&q, None).is_ok());
}
