//! Every motion kind is checked whole before it starts, against what the cycle checks: a
//! `move_joints` beyond a rotary stage's travel, jogs beyond the stages' speed limits or below
//! the minimum speed, a jog that would run into a stage's travel before its deadman, a
//! `move_tip` so slow it would last for ages and a `move_joints` asking for ages. Each is
//! refused with the field and the limit named, and over the following cycles no drive moves.

mod daemon_support;

use cannula::server::{Command, ErrorCode, Jog, Mode, MoveJoints, MoveTip};
use daemon_support::*;

/// The default configuration with every rotary stage's travel narrowed to [-1, 1] rad (the
/// home rotations lie inside it).
fn narrow_rotary_config(dir: &std::path::Path) -> (cannula::config::Config, String) {
    let text = default_config_text()
        .replace("min_rad = -12.566", "min_rad = -1.0")
        .replace("max_rad = 12.566", "max_rad = 1.0");
    assert_eq!(
        text.matches("max_rad = 1.0").count(),
        3,
        "three rotary stages"
    );
    let (mut config, _) = cannula::config::Config::from_toml_str(&text).expect("config parses");
    config.recording.directory = dir.join("runs");
    config.server.socket_path = dir.join("cannula.sock");
    (config, text)
}

/// Sends `command`, expects a refusal mentioning every one of `words`, then checks over 50
/// cycles that the drives' positions, the commanded joints and the motion state stay put.
fn refused_and_still(d: &TestDaemon, command: Command, words: &[&str]) {
    let name = command.name();
    let before = d.status();
    let error = d
        .execute(command)
        .expect_err(&format!("{name} must be refused"));
    assert_eq!(error.code, ErrorCode::Refused, "{name}: {}", error.message);
    for w in words {
        assert!(
            error.message.contains(w),
            "{name}: the reason should mention {w:?}: {}",
            error.message
        );
    }
    assert!(
        error.message.len() < 400,
        "{name}: one sentence, not a dump: {}",
        error.message
    );
    for _ in 0..5 {
        let after = d.wait_cycles(10);
        assert_eq!(after.mode, Mode::Hold, "{name}: mode changed");
        assert!(after.motion.is_none(), "{name}: a motion started");
        assert_eq!(
            after.last_motion, before.last_motion,
            "{name}: a motion ran"
        );
        assert_eq!(
            drive_positions(&after),
            drive_positions(&before),
            "{name}: a stage moved after the refusal"
        );
        assert_eq!(after.commanded, before.commanded, "{name}: command changed");
    }
}

fn joint_jog(beta: [f64; 3], alpha: [f64; 3]) -> Command {
    Command::Jog(Jog::Joints {
        beta_mm_s: beta.to_vec(),
        alpha_rad_s: alpha.to_vec(),
    })
}

#[test]
fn motions_beyond_the_stages_are_refused_before_anything_moves() {
    let _one = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let (config, text) = narrow_rotary_config(dir.path());
    let d = TestDaemon::start(config, text, false);
    d.enable_and_home();
    let q = d.status().commanded;

    // Inside the model (rotations are unlimited there) but beyond tube 2's rotary stage.
    let mut alpha = q.alpha().to_vec();
    alpha[1] = 1.5;
    refused_and_still(
        &d,
        Command::MoveJoints(MoveJoints {
            beta_mm: q.beta().to_vec(),
            alpha_rad: alpha,
            duration_s: None,
        }),
        &[
            "move_joints",
            "joint 4 (rotation)",
            "stage's travel",
            "1.0000",
            "nothing moved",
        ],
    );

    // Speeds: beyond the stage's limit (2 rad/s x rate_fraction 0.8), and uselessly slow.
    refused_and_still(
        &d,
        joint_jog([0.0; 3], [0.0, 1e300, 0.0]),
        &["jog.alpha_rad_s[1]", "velocity limit 1.6 rad/s"],
    );
    refused_and_still(
        &d,
        joint_jog([1e300, 0.0, 0.0], [0.0; 3]),
        &["jog.beta_mm_s[0]", "velocity limit 8 mm/s"],
    );
    refused_and_still(
        &d,
        joint_jog([1e-300, 0.0, 0.0], [0.0; 3]),
        &["jog.beta_mm_s[0]", "below the minimum 0.01 mm/s"],
    );
    refused_and_still(
        &d,
        joint_jog([0.0; 3], [0.0, 0.0, -1e-300]),
        &["jog.alpha_rad_s[2]", "below the minimum 0.001 rad/s"],
    );
    refused_and_still(
        &d,
        Command::Jog(Jog::Tip {
            velocity_mm_s: [1e300, 1e300, 0.0],
        }),
        &["jog.tip_velocity_mm_s", "above the configured maximum 20"],
    );
    refused_and_still(
        &d,
        Command::Jog(Jog::Tip {
            velocity_mm_s: [1e-300, 0.0, 0.0],
        }),
        &["jog.tip_velocity_mm_s", "below the minimum 0.01 mm/s"],
    );

    // A move_tip at 1e-300 mm/s would last for ages; a move_joints asking for 1e300 s too.
    let tip = d.status().tip_position_mm;
    refused_and_still(
        &d,
        Command::MoveTip(MoveTip {
            position_mm: [tip.x + 1.0, tip.y, tip.z],
            direction: None,
            roll_rad: None,
            speed_mm_s: Some(1e-300),
        }),
        &["move_tip.speed_mm_s", "below the minimum 0.01 mm/s"],
    );
    let mut beta = q.beta().to_vec();
    beta[2] -= 1.0;
    refused_and_still(
        &d,
        Command::MoveJoints(MoveJoints {
            beta_mm: beta,
            alpha_rad: q.alpha().to_vec(),
            duration_s: Some(1e300),
        }),
        &[
            "move_joints.duration_s",
            "control.max_motion_duration_s (600 s)",
        ],
    );
    d.shutdown();
}

#[test]
fn a_jog_that_would_reach_a_stage_limit_before_its_deadman_is_refused() {
    let _one = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let (config, text) = narrow_rotary_config(dir.path());
    let d = TestDaemon::start(config, text, false);
    d.enable_and_home();

    // Put tube 1's rotation 0.1 rad short of its stage's end.
    let q = d.status().commanded;
    let mut alpha = q.alpha().to_vec();
    alpha[0] = 0.9;
    let (outcome, _) = d.motion(
        Command::MoveJoints(MoveJoints {
            beta_mm: q.beta().to_vec(),
            alpha_rad: alpha,
            duration_s: None,
        }),
        std::time::Duration::from_secs(20),
    );
    assert_eq!(outcome, cannula::server::MotionOutcome::Completed);
    // "Arrived" is within the tolerance: let the stages settle completely.
    let mut last = drive_positions(&d.wait_cycles(25));
    for _ in 0..100 {
        let now = drive_positions(&d.wait_cycles(25));
        if now == last {
            break;
        }
        last = now;
    }

    // 1.5 rad/s for the 200 ms deadman (plus margin and braking) passes 1.0 rad.
    refused_and_still(
        &d,
        joint_jog([0.0; 3], [1.5, 0.0, 0.0]),
        &[
            "jog",
            "joint 3 (rotation)",
            "stage's travel",
            "nothing moved",
        ],
    );
    // Away from the end the same speed is fine: the jog starts and then stops on its own.
    let started = d
        .execute(joint_jog([0.0; 3], [-1.5, 0.0, 0.0]))
        .expect("a jog away from the stage's end starts");
    assert!(matches!(
        started,
        cannula::server::Outcome::MotionStarted { .. }
    ));
    assert!(
        d.wait(std::time::Duration::from_secs(3), |s| s.mode == Mode::Hold
            && s.motion.is_none()),
        "the unrenewed jog stops at its deadman"
    );
    let after = d.status();
    assert!(after.fault.is_none(), "no fault: {:?}", after.fault);
    assert!(after.commanded.alpha_rad[0] < 0.9);
    d.shutdown();
}
