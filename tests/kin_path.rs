//! Branch-following kinematics through the public API, each answer confirmed by an independent
//! slow walk written here: many fixed small steps along the joint-space line, each equilibrium
//! warm-started from the previous one, failing on any jump or loss of stability.
#![allow(clippy::needless_range_loop)]

use std::sync::OnceLock;

use cannula::config::Config;
use cannula::kinematics::path::lerp_joints;
use cannula::kinematics::{
    ForwardSolution, IkOptions, IkTarget, Joints, Model, PathOptions, SeedTable, SnapKind,
};
use proptest::prelude::*;

fn config() -> Config {
    Config::load(concat!(env!("CARGO_MANIFEST_DIR"), "/config/default.toml"))
        .unwrap()
        .0
}

fn model() -> &'static Model {
    static M: OnceLock<Model> = OnceLock::new();
    M.get_or_init(|| Model::from_config(&config()).unwrap())
}

fn seeds() -> &'static SeedTable {
    static TABLE: OnceLock<SeedTable> = OnceLock::new();
    TABLE.get_or_init(|| model().seed_table(4096))
}

fn home() -> Joints {
    cannula::control::daemon::home_joints(model(), &config().control).unwrap()
}

/// Steps of the independent walk: fine enough for the sharp turns near a fold (angles moving
/// 300 rad per path near a margin of 0.1 N mm/rad were seen with the bench design).
const SLOW_STEPS: usize = 20_000;

/// The independent check: `steps` equal steps from `start` (angles `theta`) to `end`, Newton
/// warm-started from the last angles, tight tolerance. `Err(fraction)` where an angle jumps by
/// more than `jump_rad` in one step or the equilibrium is not stable.
fn slow_walk(
    m: &Model,
    start: &Joints,
    theta: &[f64],
    end: &Joints,
    steps: usize,
) -> Result<ForwardSolution, f64> {
    let jump_rad = 0.05;
    let mut sol = m.forward_unchecked(start, Some(theta)).map_err(|_| 0.0)?;
    for k in 1..=steps {
        let s = k as f64 / steps as f64;
        let q = lerp_joints(start, end, s);
        let next = m.forward_unchecked(&q, Some(sol.theta())).map_err(|_| s)?;
        let jump = (0..m.tube_count())
            .map(|i| (next.theta()[i] - sol.theta()[i]).abs())
            .fold(0.0, f64::max);
        if jump > jump_rad || !next.stable || next.equilibrium.gradient_norm > 1e-8 {
            return Err(s);
        }
        sol = next;
    }
    Ok(sol)
}

fn solve_from_home(target: &IkTarget) -> cannula::kinematics::PathIk {
    let m = model();
    let h = home();
    let hs = m.forward(&h, None).unwrap();
    m.inverse_on_path(
        target,
        &h,
        hs.theta(),
        Some(seeds()),
        &IkOptions::default(),
        &PathOptions::default(),
    )
    .unwrap()
}

#[test]
fn continuation_stops_where_the_slow_walk_sees_the_snap() {
    // Winding the middle tube of the bench design up: one snap, at the same place for the
    // adaptive continuation and the fixed-step walk, where the margin has all but vanished.
    let m = model();
    let a = Joints::new(&[-150.0, -110.0, -70.0], &[0.0, 0.0, 0.0]).unwrap();
    let b = Joints::new(&[-150.0, -110.0, -70.0], &[0.0, 7.0, 0.0]).unwrap();
    let out = m
        .follow_path_from_rest(&a, &b, &PathOptions::default(), false)
        .unwrap();
    let snap = out.snap.expect("the wind-up snaps");
    assert!(!out.holds());
    assert_eq!(snap.kind, SnapKind::MarginVanished);
    let start_margin = m.forward(&a, None).unwrap().stability_margin;
    assert!(snap.stability_margin < 0.05 * start_margin, "{snap:?}");
    let slow = slow_walk(m, &a, &a.alpha_rad[..3], &b, SLOW_STEPS).unwrap_err();
    assert!(
        (snap.fraction - slow).abs() < 2e-4,
        "{} vs {slow}",
        snap.fraction
    );
    assert!((snap.joints.alpha_rad[1] - 7.0 * snap.fraction).abs() < 1e-12);
    // Before the snap both agree on the shape.
    let before = lerp_joints(&a, &b, 0.99 * snap.fraction);
    let cont = m
        .follow_path_from_rest(&a, &before, &PathOptions::default(), false)
        .unwrap();
    assert!(cont.holds());
    let walked = slow_walk(m, &a, &a.alpha_rad[..3], &before, SLOW_STEPS).unwrap();
    assert!((cont.solution.position() - walked.position()).norm() < 1e-6);
    // Walking through: the tubes jump once and the walk reaches the end on the other branch.
    let through = m
        .follow_path_from_rest(&a, &b, &PathOptions::default(), true)
        .unwrap();
    assert_eq!(through.snaps, 1);
    assert_eq!(through.fraction, 1.0);
    assert!(through.snap.is_some());
}

#[test]
fn a_path_without_motion_holds_and_bad_inputs_are_errors() {
    let m = model();
    let h = home();
    let hs = m.forward(&h, None).unwrap();
    let out = m
        .follow_path(&h, hs.theta(), &h, &PathOptions::default(), false)
        .unwrap();
    assert!(out.holds());
    assert!((out.solution.position() - hs.position()).norm() < 1e-9);
    let mut bad = h;
    bad.alpha_rad[1] = f64::NAN;
    assert!(m
        .follow_path(&h, hs.theta(), &bad, &PathOptions::default(), false)
        .is_err());
    bad.alpha_rad[1] = f64::INFINITY;
    assert!(m
        .follow_path(&bad, hs.theta(), &h, &PathOptions::default(), false)
        .is_err());
    assert!(m
        .follow_path(&h, &hs.theta()[..2], &h, &PathOptions::default(), false)
        .is_err());
    // Joints::new refuses it; a line computed field by field can still be that long.
    assert!(Joints::new(&[-205.0, -150.0, -125.0], &[1e308, 0.6, -0.5]).is_err());
    let mut far = Joints::new(&[-205.0, -150.0, -125.0], &[0.0, 0.6, -0.5]).unwrap();
    far.alpha_rad[0] = 1e308;
    // A line 1e308 rad long cannot be walked in the step budget: a stop, named, not a hang.
    let out = m
        .follow_path(&h, hs.theta(), &far, &PathOptions::default(), false)
        .unwrap();
    assert!(!out.holds());
    assert_eq!(out.snap.unwrap().kind, SnapKind::BranchEnded);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn every_reachable_cold_answer_holds_along_its_path(
        u in prop::array::uniform3(0.0f64..1.0),
        a in prop::array::uniform3(-3.1f64..3.1),
        with_dir in any::<bool>(),
    ) {
        // Targets from the straight-configuration FK of random joints: which branch the robot
        // reaches there from home is not known beforehand, which is the point.
        let m = model();
        let q = m.joints_from_unit(&u, &a);
        let sol = m.forward(&q, None).unwrap();
        let target = IkTarget::from_solution(&sol, with_dir, false);
        let r = solve_from_home(&target);
        let h = home();
        let hs = m.forward(&h, None).unwrap();
        m.check_joints(&r.result.joints).unwrap();
        let walked = slow_walk(m, &h, hs.theta(), &r.result.joints, SLOW_STEPS);
        // Whatever it says, the reported tip is the one the robot reaches driven that way.
        let walked = match walked {
            Ok(w) => w,
            Err(s) => return Err(TestCaseError::fail(format!("answer snaps at {s}: {r:?}"))),
        };
        prop_assert!((walked.position() - r.result.solution.position()).norm() < 1e-6);
        if r.result.reachable {
            prop_assert!(r.result.converged);
            // Never through the edge of a fold (where the slow walk, a slightly different path
            // or the real tubes may land on the other branch).
            prop_assert!(r.min_stability_margin >= PathOptions::default().min_answer_margin,
                "reachable through a margin of {}", r.min_stability_margin);
            prop_assert!((walked.position() - target.position_mm).norm() < 1e-6,
                "reachable but the walk ends {} mm off",
                (walked.position() - target.position_mm).norm());
            if let Some(d) = target.direction {
                prop_assert!(walked.direction().angle(&d) < 1e-6);
            }
        } else {
            prop_assert!(r.result.position_error_mm > IkOptions::default().position_tolerance_mm
                || r.result.direction_error_rad > IkOptions::default().angle_tolerance_rad);
        }
    }

    #[test]
    fn every_reachable_warm_answer_holds_along_its_path(
        u in prop::array::uniform3(0.1f64..0.9),
        a in prop::array::uniform3(-3.1f64..3.1),
        d in prop::array::uniform3(-1.0f64..1.0),
    ) {
        // From a state reached from home, a target 1 mm away, as a cycle of move_tip sees it
        // (in steps of 0.01 mm, each warm from the last): every reachable step holds.
        let m = model();
        let h = home();
        let hs = m.forward(&h, None).unwrap();
        let q = m.joints_from_unit(&u, &a);
        let start = m.follow_path(&h, hs.theta(), &q, &PathOptions::default(), true).unwrap();
        let mut joints = q;
        let mut theta = start.solution.equilibrium.theta_rad;
        let origin = start.solution.position();
        let dir = nalgebra::Vector3::from(d);
        prop_assume!(dir.norm() > 0.1);
        let dir = dir.normalize();
        for k in 1..=100 {
            let target = IkTarget::new((origin + dir * (0.01 * k as f64)).into(), None, None).unwrap();
            let r = m.inverse_warm_on_path(&target, &joints, &theta[..3], &IkOptions::control_loop(), &PathOptions::default()).unwrap();
            let walked = slow_walk(m, &joints, &theta[..3], &r.joints, 2000)
                .map_err(|s| TestCaseError::fail(format!("cycle {k} snaps at {s}")))?;
            prop_assert!((walked.position() - r.solution.position()).norm() < 1e-6);
            if r.reachable {
                prop_assert!((walked.position() - target.position_mm).norm() < 1e-6);
            }
            joints = r.joints;
            theta = r.solution.equilibrium.theta_rad;
        }
    }
}

#[test]
fn a_bistable_configuration_of_the_bench_design_is_found() {
    // The outer two tubes anti-aligned over their curves: the inner tubes can lie wound either
    // way round. Both equilibria are checked here by their gradient and Hessian, not by the
    // search: each is a fixed point of Newton from itself and a strict minimum.
    let m = model();
    let q = Joints::new(&[-150.0, -110.0, -70.0], &[0.0, 3.2, 0.0]).unwrap();
    let known = m.forward(&q, None).unwrap();
    let found = m.other_branches(&q, known.theta()).unwrap();
    assert!(found.bistable(), "{found:?}");
    assert!(found.stable_count >= 2);
    let other = found.other.unwrap();
    let again = m.forward(&q, Some(other.theta())).unwrap();
    for i in 0..3 {
        assert!((again.theta()[i] - other.theta()[i]).abs() < 1e-8);
    }
    assert!(again.stable && known.stable);
    assert!(again.equilibrium.gradient_norm < 1e-8);
    let apart = (other.position() - known.position()).norm();
    assert!(apart > 1.0, "tips only {apart} mm apart");
    // The branch depends on the way there: winding the middle tube up from 0 and down from 7
    // ends on the two branches.
    let up = m
        .follow_path_from_rest(
            &Joints::new(&[-150.0, -110.0, -70.0], &[0.0, 0.0, 0.0]).unwrap(),
            &q,
            &PathOptions::default(),
            true,
        )
        .unwrap();
    let down = m
        .follow_path_from_rest(
            &Joints::new(&[-150.0, -110.0, -70.0], &[0.0, 7.0, 0.0]).unwrap(),
            &q,
            &PathOptions::default(),
            true,
        )
        .unwrap();
    assert!((up.solution.position() - down.solution.position()).norm() > 1.0);
}
