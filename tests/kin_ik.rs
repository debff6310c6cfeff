//! Inverse kinematics through the public API: forward-then-inverse recovers targets, results
//! always satisfy the joint constraints, and warm-started equilibria follow their branch.
#![allow(clippy::needless_range_loop)]

use std::sync::OnceLock;

use cannula::config::Config;
use cannula::kinematics::{IkOptions, IkTarget, Joints, Model, SeedTable};
use proptest::prelude::*;

fn model(file: &str) -> Model {
    let (c, _) = Config::load(format!("{}/config/{file}", env!("CARGO_MANIFEST_DIR"))).unwrap();
    Model::from_config(&c).unwrap()
}

fn seeds(m: &Model) -> &'static SeedTable {
    static TABLE: OnceLock<SeedTable> = OnceLock::new();
    TABLE.get_or_init(|| m.seed_table(4096))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn forward_then_inverse_recovers_position(
        u in prop::array::uniform3(0.0f64..1.0),
        a in prop::array::uniform3(-3.1f64..3.1),
    ) {
        let m = model("default.toml");
        let q = m.joints_from_unit(&u, &a);
        let sol = m.forward(&q, None).unwrap();
        let target = IkTarget::from_solution(&sol, false, false);
        let r = m.inverse_cold(&target, seeds(&m), &IkOptions::default()).unwrap();
        prop_assert!(r.reachable, "q {:?}: err {} mm after {} it", q, r.position_error_mm, r.iterations);
        prop_assert!(r.converged);
        prop_assert!(r.position_error_mm < 1e-6);
        m.check_joints(&r.joints).unwrap();
        let check = m.forward(&r.joints, Some(r.solution.theta())).unwrap();
        prop_assert!((check.position() - target.position_mm).norm() < 1e-6);
    }

    #[test]
    fn inverse_outputs_always_satisfy_the_constraints(
        p in prop::array::uniform3(-300.0f64..300.0),
        d in prop::array::uniform3(-1.0f64..1.0),
        u in prop::array::uniform3(0.0f64..1.0),
        a in prop::array::uniform3(-10.0f64..10.0),
        with_dir in any::<bool>(),
    ) {
        let m = model("default.toml");
        let start = m.joints_from_unit(&u, &a);
        let dir = (with_dir && d.iter().map(|v| v * v).sum::<f64>() > 1e-3).then_some(d);
        let target = IkTarget::new(p, dir, None).unwrap();
        let opts = IkOptions { max_iterations: 30, ..IkOptions::default() };
        let r = m.inverse(&target, &start, None, &opts).unwrap();
        prop_assert!(m.check_joints(&r.joints).is_ok(), "{:?}", m.check_joints(&r.joints));
        prop_assert!(r.joints.beta().iter().chain(r.joints.alpha()).all(|v| v.is_finite()));
        prop_assert!(r.position_error_mm.is_finite() && r.direction_error_rad.is_finite());
        if r.reachable {
            prop_assert!(r.converged);
        }
    }

    #[test]
    fn warm_started_equilibrium_follows_its_branch(
        start in -3.0f64..3.0,
        step in 0.005f64..0.05,
    ) {
        // Section IV-C's pair is stable at every angle: rotating the tube through a full turn in
        // small steps, each warm-started angle is the first-order prediction from the previous
        // one (d theta / d alpha from the Jacobian), and after 2 pi the wire is back.
        let m = model("seed-rotation.toml");
        let mut q = Joints::new(&[-49.0, -16.0], &[0.0, start]).unwrap();
        let mut sol = m.forward(&q, None).unwrap();
        let first = sol.theta().to_vec();
        let steps = (std::f64::consts::TAU / step).ceil() as usize;
        let h = std::f64::consts::TAU / steps as f64;
        for _ in 0..steps {
            let jac = m.jacobian(&q, &sol).unwrap();
            let prev = sol.theta().to_vec();
            q.alpha_rad[1] += h;
            sol = m.forward(&q, Some(&prev)).unwrap();
            for i in 0..2 {
                // Column 3 is alpha_2 (columns: beta_1, beta_2, alpha_1, alpha_2).
                let predicted = prev[i] + jac.dtheta[i][3] * h;
                prop_assert!((sol.theta()[i] - predicted).abs() < 2.0 * h * h,
                    "tube {}: {} vs {}", i, sol.theta()[i], predicted);
            }
            prop_assert!(sol.stable);
        }
        prop_assert!((sol.theta()[1] - first[1] - std::f64::consts::TAU).abs() < 1e-6);
        prop_assert!((sol.theta()[0] - first[0]).abs() < 1e-6);
    }
}

#[test]
fn three_tube_snap_happens_where_the_margin_vanishes_and_is_hysteretic() {
    // The bench design snaps when the middle tube winds up: sweeping its rotation up and back
    // down, warm-started, the angles jump once each way, only after the stability margin fell
    // close to zero, and between the two snap inputs the sweeps sit on different branches.
    let m = model("default.toml");
    let h = 0.005;
    let sweep = |from: f64, dir: f64| {
        let mut q = Joints::new(&[-150.0, -110.0, -70.0], &[0.0, from, 0.0]).unwrap();
        let mut sol = m.forward(&q, None).unwrap();
        let initial_margin = sol.stability_margin;
        let mut jumps = Vec::new();
        let mut trace = Vec::new();
        for k in 0..1400 {
            let prev = sol;
            q.alpha_rad[1] = from + dir * h * (k + 1) as f64;
            sol = m.forward(&q, Some(prev.theta())).unwrap();
            if (sol.theta()[1] - prev.theta()[1]).abs() > 20.0 * h {
                jumps.push((q.alpha_rad[1], prev.stability_margin));
            }
            trace.push((q.alpha_rad[1], sol.theta()[1]));
        }
        (jumps, trace, initial_margin)
    };
    let (up, up_trace, m0) = sweep(0.0, 1.0);
    let (down, down_trace, _) = sweep(7.0, -1.0);
    assert_eq!(up.len(), 1, "{up:?}");
    assert_eq!(down.len(), 1, "{down:?}");
    for (_, margin) in up.iter().chain(&down) {
        assert!(*margin < 0.25 * m0, "snap at margin {margin} (start {m0})");
    }
    let mid = 0.5 * (up[0].0 + down[0].0);
    let at = |t: &[(f64, f64)]| {
        t.iter()
            .min_by(|a, b| (a.0 - mid).abs().total_cmp(&(b.0 - mid).abs()))
            .unwrap()
            .1
    };
    let (a_up, a_down) = (at(&up_trace), at(&down_trace));
    assert!(
        (a_up - a_down).abs() > 0.5,
        "branches {a_up} vs {a_down} at {mid}"
    );
}

#[test]
fn position_and_direction_targets_are_recovered_from_cold() {
    // A deterministic spread of 200 configurations: nearly all are recovered to 1e-6; the rare
    // misses (a tube's curve start on the front plate, a near-snap branch) still give feasible,
    // finite joints. The success rate guards against regressions.
    let m = model("default.toml");
    let table = seeds(&m);
    let mut missed = Vec::new();
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    for _ in 0..200 {
        let u = [next(), next(), next()];
        let a = [
            6.2 * (next() - 0.5),
            6.2 * (next() - 0.5),
            6.2 * (next() - 0.5),
        ];
        let q = m.joints_from_unit(&u, &a);
        let sol = m.forward(&q, None).unwrap();
        let target = IkTarget::from_solution(&sol, true, false);
        let r = m
            .inverse_cold(&target, table, &IkOptions::default())
            .unwrap();
        m.check_joints(&r.joints).unwrap();
        if !(r.reachable && r.position_error_mm < 1e-6 && r.direction_error_rad < 1e-6) {
            missed.push((q, r.position_error_mm));
        }
    }
    assert!(missed.len() <= 3, "{} missed: {missed:?}", missed.len());
}

#[test]
fn warm_ik_tracks_a_nearby_target_in_few_iterations() {
    let m = model("default.toml");
    let q = Joints::new(&[-150.0, -110.0, -70.0], &[0.3, 1.9, -0.7]).unwrap();
    let sol = m.forward(&q, None).unwrap();
    let mut target = IkTarget::from_solution(&sol, false, false);
    target.position_mm.x += 0.1;
    let r = m
        .inverse(&target, &q, Some(sol.theta()), &IkOptions::default())
        .unwrap();
    assert!(
        r.reachable && r.iterations <= 6,
        "{} it, {} mm",
        r.iterations,
        r.position_error_mm
    );
}

#[test]
fn full_pose_target_recovers_the_roll() {
    let m = model("default.toml");
    let q = Joints::new(&[-160.0, -120.0, -80.0], &[0.5, -1.0, 2.0]).unwrap();
    let sol = m.forward(&q, None).unwrap();
    let target = IkTarget::from_solution(&sol, true, true);
    let r = m
        .inverse_cold(&target, seeds(&m), &IkOptions::default())
        .unwrap();
    assert!(
        r.reachable,
        "{} mm {} rad {} rad",
        r.position_error_mm, r.direction_error_rad, r.roll_error_rad
    );
    let rel = r.solution.tip.rotation.inverse() * sol.tip.rotation;
    assert!(rel.angle() < 1e-6);
}

#[test]
fn unreachable_target_returns_a_closer_feasible_configuration() {
    let m = model("default.toml");
    let home = m.home();
    let target = IkTarget::new([0.0, 0.0, 1000.0], None, None).unwrap();
    let start_error = (m.forward(&home, None).unwrap().position() - target.position_mm).norm();
    let r = m
        .inverse(&target, &home, None, &IkOptions::default())
        .unwrap();
    assert!(!r.reachable);
    m.check_joints(&r.joints).unwrap();
    // The whole cannula is 260 mm long: at least 740 mm short, and no worse than home.
    assert!(r.position_error_mm >= 740.0 - 1e-9);
    assert!(
        r.position_error_mm <= start_error,
        "{} vs {start_error}",
        r.position_error_mm
    );
}
