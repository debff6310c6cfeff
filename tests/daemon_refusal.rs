//! Motions the controller must refuse before anything moves: an unreachable tip target, joints
//! outside the stage travel, and tip paths that would leave a tightened safe set (stability
//! margin, strain). Each refusal names its reason, and over the following cycles no drive
//! position changes and no motion appears in the status.

mod daemon_support;

use cannula::server::{Command, ErrorCode, Mode, MoveJoints, MoveTip};
use daemon_support::*;

fn move_tip(d: &TestDaemon, offset: [f64; 3]) -> Command {
    let tip = d.status().tip_position_mm;
    Command::MoveTip(MoveTip {
        position_mm: [tip.x + offset[0], tip.y + offset[1], tip.z + offset[2]],
        direction: None,
        roll_rad: None,
        speed_mm_s: None,
    })
}

/// Sends `command`, expects a refusal containing every `words`, and checks nothing moves.
fn refused_and_still(d: &TestDaemon, command: Command, code: ErrorCode, words: &[&str]) {
    let name = command.name();
    let before = d.status();
    let error = d
        .execute(command)
        .expect_err(&format!("{name} must be refused"));
    assert_eq!(error.code, code, "{name}: {}", error.message);
    for w in words {
        assert!(
            error.message.contains(w),
            "{name}: the reason should mention {w:?}: {}",
            error.message
        );
    }
    // 50 cycles (100 ms) later the stages are exactly where they were.
    for _ in 0..5 {
        let after = d.wait_cycles(10);
        assert_eq!(after.mode, Mode::Hold, "{name}: mode changed");
        assert!(
            after.motion.is_none(),
            "{name}: a motion started: {:?}",
            after.motion
        );
        assert_eq!(
            after.last_motion, before.last_motion,
            "{name}: a motion ran"
        );
        assert_eq!(
            drive_positions(&after),
            drive_positions(&before),
            "{name}: a stage moved after the refusal"
        );
        assert_eq!(
            after.commanded, before.commanded,
            "{name}: the command changed"
        );
    }
}

#[test]
fn unreachable_targets_are_refused_and_nothing_moves() {
    let _one = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let (config, text) = config_in(dir.path(), "");
    let d = TestDaemon::start(config, text, false);
    d.enable_and_home();

    // 300 mm beyond a tip that is ~40 mm from the base: no configuration gets there.
    let far = move_tip(&d, [0.0, 0.0, 300.0]);
    refused_and_still(
        &d,
        far,
        ErrorCode::Refused,
        &["move_tip", "not reachable", "nothing moved"],
    );

    // Tube 1's extension past the front plate (beta > 0) is outside its travel.
    let q = d.status().commanded;
    let mut beta = q.beta().to_vec();
    beta[0] = 5.0;
    let outside = Command::MoveJoints(MoveJoints {
        beta_mm: beta,
        alpha_rad: q.alpha().to_vec(),
        duration_s: None,
    });
    refused_and_still(&d, outside, ErrorCode::Refused, &["move_joints"]);

    // Too fast is refused before any check runs.
    let tip = d.status().tip_position_mm;
    let fast = Command::MoveTip(MoveTip {
        position_mm: [tip.x, tip.y, tip.z + 1.0],
        direction: None,
        roll_rad: None,
        speed_mm_s: Some(1e6),
    });
    refused_and_still(&d, fast, ErrorCode::Refused, &["speed_mm_s"]);

    // A reachable target still goes: the refusals left the controller usable.
    let (outcome, _) = d.motion(
        move_tip(&d, [0.0, 0.0, 1.0]),
        std::time::Duration::from_secs(30),
    );
    assert_eq!(outcome, cannula::server::MotionOutcome::Completed);
    d.shutdown();
}

#[test]
fn a_path_through_a_thin_stability_margin_is_refused() {
    let _one = exclusive();
    let dir = tempfile::tempdir().unwrap();
    // Home has a margin of about 16 N mm/rad; moving the tip 4 mm up takes it to about 13.7.
    let (config, text) = config_in(
        dir.path(),
        "[safety]\nmin_stability_margin_nmm_per_rad = 15.0\n",
    );
    let d = TestDaemon::start(config, text, false);
    d.enable_and_home();
    let up = move_tip(&d, [0.0, 0.0, 4.0]);
    refused_and_still(
        &d,
        up,
        ErrorCode::Refused,
        &["move_tip", "safe set", "stability", "nothing moved"],
    );
    d.shutdown();
}

#[test]
fn a_path_over_the_strain_limit_is_refused() {
    let _one = exclusive();
    let dir = tempfile::tempdir().unwrap();
    // Home strains the tubes to about 1.07 % (limit 8 %), 4 mm up to about 1.58 %: allow 17 %
    // of the limit, 1.36 %.
    let (config, text) = config_in(dir.path(), "[safety]\nstrain_fraction = 0.17\n");
    let d = TestDaemon::start(config, text, false);
    d.enable_and_home();
    let up = move_tip(&d, [0.0, 0.0, 4.0]);
    refused_and_still(
        &d,
        up,
        ErrorCode::Refused,
        &["move_tip", "safe set", "strain", "nothing moved"],
    );
    d.shutdown();
}

#[test]
fn a_joint_move_across_a_snap_is_refused_with_the_place_named() {
    // From home, winding the middle tube 5 rad further passes the fold near 3.16 rad (half way):
    // the tubes would snap there. Refused before anything moves, naming the fraction and joints.
    let _one = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let (config, text) = config_in(dir.path(), "");
    let d = TestDaemon::start(config, text, false);
    d.enable_and_home();
    let q = d.status().commanded;
    let mut alpha = q.alpha().to_vec();
    alpha[1] += 5.0;
    let across = Command::MoveJoints(MoveJoints {
        beta_mm: q.beta().to_vec(),
        alpha_rad: alpha.clone(),
        duration_s: None,
    });
    refused_and_still(
        &d,
        across,
        ErrorCode::Refused,
        &["move_joints", "snap", "alpha_rad", "nothing moved"],
    );
    let error = d
        .execute(Command::MoveJoints(MoveJoints {
            beta_mm: q.beta().to_vec(),
            alpha_rad: alpha,
            duration_s: None,
        }))
        .unwrap_err();
    // The fold, found by the kinematics test's independent walk too, is at about 51 % here.
    let percent: f64 = error
        .message
        .split(" % of the way")
        .next()
        .and_then(|h| h.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no percentage in {}", error.message));
    assert!((45.0..58.0).contains(&percent), "{}", error.message);

    // A wind short of the fold goes.
    let mut short = q.alpha().to_vec();
    short[1] += 1.5;
    let (outcome, _) = d.motion(
        Command::MoveJoints(MoveJoints {
            beta_mm: q.beta().to_vec(),
            alpha_rad: short,
            duration_s: None,
        }),
        std::time::Duration::from_secs(30),
    );
    assert_eq!(outcome, cannula::server::MotionOutcome::Completed);
    d.shutdown();
}
