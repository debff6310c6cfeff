//! Redundancy resolution through the public API: a small tip move is a small joint move (in
//! the solver's joint metric, against the old 1 mm = 1 rad), the null-space objectives keep
//! the task (answers still reach the target and hold along their path, confirmed by an
//! independent slow walk), and `[ik]` is validated at load.
#![allow(clippy::needless_range_loop)]

use cannula::config::Config;
use cannula::kinematics::path::lerp_joints;
use cannula::kinematics::{
    ForwardSolution, IkOptions, IkTarget, Joints, Model, PathOptions, Redundancy,
};

const SHIPPED: &str = include_str!("../config/default.toml");

/// The shipped file without its `[ik]` section (the tests add their own).
fn base_text() -> String {
    let start = SHIPPED.find("\n[ik]\n").expect("default.toml has [ik]");
    let end = SHIPPED[start + 1..]
        .find("\n\n")
        .map_or(SHIPPED.len(), |e| start + 1 + e);
    format!("{}{}", &SHIPPED[..start], &SHIPPED[end..])
}

fn config() -> Config {
    Config::from_toml_str(SHIPPED).unwrap().0
}

fn model() -> Model {
    Model::from_config(&config()).unwrap()
}

fn home(m: &Model) -> Joints {
    cannula::control::daemon::home_joints(m, &config().control).unwrap()
}

/// Largest extension (mm) and rotation (deg) change between two joint sets.
fn joint_change(a: &Joints, b: &Joints) -> (f64, f64) {
    let mut ext = 0.0f64;
    let mut rot = 0.0f64;
    for i in 0..a.n {
        ext = ext.max((a.beta_mm[i] - b.beta_mm[i]).abs());
        rot = rot.max((a.alpha_rad[i] - b.alpha_rad[i]).abs().to_degrees());
    }
    (ext, rot)
}

const DIRECTIONS: [[f64; 3]; 6] = [
    [1.0, 0.0, 0.0],
    [-1.0, 0.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, 0.0, 1.0],
    [0.0, 0.0, -1.0],
];

/// The control loop's sequence of warm solves along a straight tip line of `length_mm` in
/// `steps` cycles from `start`; every cycle must reach its target and hold. Returns the end
/// joints and the largest per-tube change over the whole line.
fn loop_along_line(m: &Model, start: &Joints, d: [f64; 3], length_mm: f64, steps: usize) -> Joints {
    let sol = m.forward(start, None).unwrap();
    let p0 = sol.position();
    let mut q = *start;
    let mut theta = sol.theta().to_vec();
    // As `move_tip` does: the near-start objective pulls toward the motion's start.
    let options = IkOptions {
        anchor: Some(*start),
        ..IkOptions::control_loop()
    };
    for k in 1..=steps {
        let s = length_mm * k as f64 / steps as f64;
        let p = [p0.x + s * d[0], p0.y + s * d[1], p0.z + s * d[2]];
        let target = IkTarget::new(p, None, None).unwrap();
        let r = m
            .inverse_warm_on_path(&target, &q, &theta, &options, &PathOptions::default())
            .unwrap();
        assert!(r.reachable, "cycle {k} of {d:?}: {r:?}");
        q = r.joints;
        theta = r.solution.theta().to_vec();
    }
    q
}

/// 1 mm of position-only tip motion from the home pose, in each axis direction: the loop's
/// warm solves and the off-loop solve both move every rotation by at most 6 degrees and every
/// extension by at most 3 mm (the worst, 1 mm toward the plate, takes 2.8 mm and 4.7 degrees).
/// The old solver (commit 722c5ea, Marquardt damping) fails it: 11.7 degrees for 1 mm in +y.
/// A plain metric (1 rad weighs as much as 1 mm) turns a rotation by 47 degrees for 1 mm in -z,
/// checked below so this bound is known to bite.
#[test]
fn a_small_tip_move_gives_a_small_joint_move() {
    let m = model();
    let h = home(&m);
    let hs = m.forward(&h, None).unwrap();
    for d in DIRECTIONS {
        let q = loop_along_line(&m, &h, d, 1.0, 100);
        let (ext, rot) = joint_change(&h, &q);
        assert!(ext <= 3.0 && rot <= 6.0, "loop, {d:?}: {ext} mm, {rot} deg");
        let p = hs.position();
        let target = IkTarget::new([p.x + d[0], p.y + d[1], p.z + d[2]], None, None).unwrap();
        let r = m
            .inverse_on_path(
                &target,
                &h,
                hs.theta(),
                None,
                &IkOptions::default(),
                &PathOptions::default(),
            )
            .unwrap();
        assert!(r.result.reachable, "{d:?}: {r:?}");
        let (ext, rot) = joint_change(&h, &r.result.joints);
        assert!(
            ext <= 3.0 && rot <= 6.0,
            "solve, {d:?}: {ext} mm, {rot} deg"
        );
    }
}

#[test]
fn the_old_metric_breaks_that_bound() {
    let m = model().with_redundancy(Redundancy::plain()).unwrap();
    let h = home(&m);
    let worst = DIRECTIONS
        .iter()
        .map(|&d| joint_change(&h, &loop_along_line(&m, &h, d, 1.0, 100)).1)
        .fold(0.0, f64::max);
    assert!(worst > 6.0, "worst rotation change {worst} deg");
}

/// Back and forth along a 2 mm line, the loop's joints come back close to where they started
/// (the near-start objective and the minimum-norm steps leave no drift in the free joints).
#[test]
fn there_and_back_returns_near_the_start_joints() {
    let m = model();
    let h = home(&m);
    let d = [0.0, 0.6, 0.8];
    let there = loop_along_line(&m, &h, d, 2.0, 200);
    let back = loop_along_line(&m, &there, [-d[0], -d[1], -d[2]], 2.0, 200);
    let (ext, rot) = joint_change(&h, &back);
    assert!(ext <= 0.2 && rot <= 0.5, "{ext} mm, {rot} deg");
}

/// Many small steps from `start` to `end`, each equilibrium warm-started from the last;
/// `None` on an angle jump or a loss of stability (as in tests/kin_path.rs).
fn slow_walk(m: &Model, start: &Joints, theta: &[f64], end: &Joints) -> Option<ForwardSolution> {
    let steps = 20_000;
    let mut sol = m.forward_unchecked(start, Some(theta)).ok()?;
    for k in 1..=steps {
        let q = lerp_joints(start, end, k as f64 / steps as f64);
        let next = m.forward_unchecked(&q, Some(sol.theta())).ok()?;
        let jump = (0..m.tube_count())
            .map(|i| (next.theta()[i] - sol.theta()[i]).abs())
            .fold(0.0, f64::max);
        if jump > 0.05 || !next.stable {
            return None;
        }
        sol = next;
    }
    Some(sol)
}

/// Heavy null-space weights do not cost task accuracy: cold answers (seeded, from home) still
/// reach their targets within the tolerance, and the slow walk confirms they hold; the
/// objectives change the answers (the weights are not ignored).
#[test]
fn null_space_objectives_keep_the_task_and_the_path() {
    let heavy = Redundancy {
        weight_near_start: 1.0,
        weight_stability: 100.0,
        weight_strain: 100.0,
        weight_travel: 100.0,
        ..Redundancy::default()
    };
    let none = Redundancy {
        weight_near_start: 0.0,
        weight_stability: 0.0,
        weight_strain: 0.0,
        weight_travel: 0.0,
        ..Redundancy::default()
    };
    let base = model();
    let seeds = base.seed_table(1024);
    let h = home(&base);
    let hs = base.forward(&h, None).unwrap();
    let p = hs.position();
    let options = IkOptions::default();
    let mut differ = 0;
    let mut reached = 0;
    let targets = [
        [p.x + 6.0, p.y - 4.0, p.z - 8.0],
        [p.x - 10.0, p.y + 5.0, p.z - 3.0],
        [p.x + 3.0, p.y + 9.0, p.z + 2.0],
        [p.x - 4.0, p.y - 8.0, p.z - 12.0],
    ];
    for t in targets {
        let target = IkTarget::new(t, None, None).unwrap();
        let mut answers = Vec::new();
        for r in [heavy, none] {
            let m = model().with_redundancy(r).unwrap();
            let a = m
                .inverse_on_path(
                    &target,
                    &h,
                    hs.theta(),
                    Some(&seeds),
                    &options,
                    &PathOptions::default(),
                )
                .unwrap();
            if a.result.reachable {
                assert!(a.result.position_error_mm <= options.position_tolerance_mm);
                let walked = slow_walk(&m, &h, hs.theta(), &a.result.joints)
                    .unwrap_or_else(|| panic!("{t:?}: the slow walk snaps: {a:?}"));
                let err = (walked.position() - target.position_mm).norm();
                assert!(err < 1e-6, "{t:?}: walked to {err} mm off");
            }
            answers.push(a.result);
        }
        if answers[0].reachable {
            reached += 1;
        }
        if answers[0].reachable && answers[1].reachable {
            let (ext, rot) = joint_change(&answers[0].joints, &answers[1].joints);
            if ext > 1e-3 || rot > 1e-2 {
                differ += 1;
            }
        }
    }
    assert!(reached >= 3, "only {reached} of {} reached", targets.len());
    assert!(differ >= 1, "the weights changed no answer");
}

fn load_err(ik: &str) -> String {
    match Config::from_toml_str(&format!("{}\n[ik]\n{ik}\n", base_text())) {
        Ok(_) => panic!("accepted [ik] {ik}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn ik_section_values_are_validated_with_key_and_range() {
    // Accepted: the section's defaults written out, and a metric per tube.
    let ok = format!(
        "{}\n[ik]\nrotation_mm_per_rad = [10.0, 20.0, 30.0]\nweight_near_start = 0.0\n\
         weight_stability = 1e6\nweight_strain = 2.5\nweight_travel = 0\n",
        base_text()
    );
    let c = Config::from_toml_str(&ok).unwrap().0;
    let m = Model::from_config(&c).unwrap();
    assert_eq!(m.redundancy().rotation_mm_per_rad[..3], [10.0, 20.0, 30.0]);
    assert_eq!(m.redundancy().weight_stability, 1e6);
    for bad in [
        "nan", "inf", "-inf", "1e308", "-1.0", "0.0", "1e-4", "10001.0",
    ] {
        let e = load_err(&format!("rotation_mm_per_rad = [20.0, {bad}, 20.0]"));
        assert!(
            e.contains("ik.rotation_mm_per_rad[1]") && e.contains("[0.001, 10000] mm/rad"),
            "{bad}: {e}"
        );
    }
    let e = load_err("rotation_mm_per_rad = [20.0, 20.0]");
    assert!(
        e.contains("ik.rotation_mm_per_rad") && e.contains("2 values") && e.contains("3 tubes"),
        "{e}"
    );
    for key in [
        "weight_near_start",
        "weight_stability",
        "weight_strain",
        "weight_travel",
    ] {
        for bad in ["nan", "inf", "-inf", "1e308", "-1.0", "-1e-9", "1000001.0"] {
            let e = load_err(&format!("{key} = {bad}"));
            assert!(
                e.contains(&format!("ik.{key}")) && e.contains("[0, 1e6]"),
                "{key} = {bad}: {e}"
            );
        }
    }
    let e = load_err("weight_nearness = 1.0");
    assert!(e.contains("weight_nearness"), "{e}");
    // Built by hand, the same rules hold.
    let m = model();
    let r = Redundancy {
        weight_travel: f64::NAN,
        ..Redundancy::default()
    };
    assert!(m.clone().with_redundancy(r).is_err());
    let mut r = Redundancy::default();
    r.rotation_mm_per_rad[5] = f64::INFINITY;
    assert!(m.with_redundancy(r).is_err());
}

/// Without `[ik]` the model uses the documented defaults, which the shipped file spells out.
#[test]
fn the_ik_section_is_optional() {
    let text = base_text();
    assert!(!text.contains("[ik]") && text.contains("[bus]"));
    let bare = Model::from_config(&Config::from_toml_str(&text).unwrap().0).unwrap();
    assert_eq!(*bare.redundancy(), Redundancy::default());
    assert_eq!(*model().redundancy(), Redundancy::default());
}
