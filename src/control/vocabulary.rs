//! The loop's vocabulary: the operator commands it carries out, its modes, the kinds of motion
//! and how they end. It lives with the loop (the operator interface, the recording and the CLI
//! import it from here) so that nothing below the loop in the dependency graph defines what the
//! loop does. The serde names are the wire and recording names: they must not change
//! (`/cannula/state.mode`, `status.mode`, `motion.kind`, `last_motion.outcome`).

use serde::{Deserialize, Serialize};

/// A validated operator command (units in the field names), as handed to the controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "snake_case")]
pub enum Command {
    /// Enable all drives (CiA 402 operation enabled), holding position.
    Enable,
    /// Disable all drives after stopping motion.
    Disable,
    /// Run the homing procedure.
    Home,
    /// Move the tip along a straight line to a pose.
    MoveTip(MoveTip),
    /// Time-synchronised joint move.
    MoveJoints(MoveJoints),
    /// Start or renew a velocity jog (renewed within the deadman period or it stops).
    Jog(Jog),
    /// Stop any motion with a controlled ramp and hold.
    Stop,
    /// Quick stop on every drive (operator emergency stop).
    Estop,
    /// Clear a fault once its cause is gone.
    ResetFault,
    /// A note for the recording.
    Mark {
        /// The note.
        text: String,
    },
    /// Sent by the server itself, never by a client: a jog of this connection must stop.
    StopJog {
        /// Why the server stops it.
        reason: JogStopReason,
    },
}

impl Command {
    /// The wire name of the command (`"move_tip"`, ...).
    pub fn name(&self) -> &'static str {
        match self {
            Command::Enable => "enable",
            Command::Disable => "disable",
            Command::Home => "home",
            Command::MoveTip(_) => "move_tip",
            Command::MoveJoints(_) => "move_joints",
            Command::Jog(_) => "jog",
            Command::Stop => "stop",
            Command::Estop => "estop",
            Command::ResetFault => "reset_fault",
            Command::Mark { .. } => "mark",
            Command::StopJog { .. } => "stop_jog",
        }
    }
}

/// `move_tip` target.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MoveTip {
    /// Tip position in the base frame, millimetres.
    pub position_mm: [f64; 3],
    /// Tip direction (unit vector, normalised by the parser); `None` keeps the current one.
    pub direction: Option<[f64; 3]>,
    /// Roll about the tip direction, radians; `None` leaves it free.
    pub roll_rad: Option<f64>,
    /// Tip speed along the line, mm/s (> 0); `None` uses the configured default.
    pub speed_mm_s: Option<f64>,
}

/// `move_joints` target: one value per tube, innermost first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MoveJoints {
    /// Translation of each tube, millimetres.
    pub beta_mm: Vec<f64>,
    /// Rotation of each tube, radians.
    pub alpha_rad: Vec<f64>,
    /// Duration (> 0 s); `None` lets the trajectory generator pick the fastest one.
    pub duration_s: Option<f64>,
}

/// `jog` velocities.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "space", rename_all = "snake_case")]
pub enum Jog {
    /// Cartesian tip velocity, mm/s.
    Tip {
        /// Velocity of the tip in the base frame.
        velocity_mm_s: [f64; 3],
    },
    /// Joint velocities, one per tube.
    Joints {
        /// Translation speeds, mm/s.
        beta_mm_s: Vec<f64>,
        /// Rotation speeds, rad/s.
        alpha_rad_s: Vec<f64>,
    },
}

/// Why the server stopped a jog on its own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JogStopReason {
    /// Not renewed within the deadman period.
    DeadmanTimeout,
    /// The client disconnected (or its connection failed) mid-jog.
    Disconnected,
    /// The server is shutting down.
    Shutdown,
}

/// What a successful command returns (the reply's `result`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Outcome {
    /// A motion was accepted and has started; `status.motion.id` and later
    /// `status.last_motion.id` carry this number.
    MotionStarted {
        /// Identifier of the motion.
        motion_id: u64,
    },
    /// The command took effect; nothing more to say (`{}` on the wire).
    Done {},
}

impl Outcome {
    /// `Done` without the braces.
    pub const DONE: Outcome = Outcome::Done {};
}

/// Operating mode of the controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Drives disabled.
    Disabled,
    /// Enabled, holding position.
    Hold,
    /// Homing.
    Homing,
    /// Tip-space straight-line move.
    MoveTip,
    /// Joint-space trajectory.
    MoveJoints,
    /// Velocity jog.
    Jog,
    /// Faulted: drives quick-stopped; needs `reset_fault`.
    Fault,
}

impl Mode {
    /// The wire name.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Disabled => "disabled",
            Mode::Hold => "hold",
            Mode::Homing => "homing",
            Mode::MoveTip => "move_tip",
            Mode::MoveJoints => "move_joints",
            Mode::Jog => "jog",
            Mode::Fault => "fault",
        }
    }

    /// Every mode, in declaration order.
    pub const ALL: [Mode; 7] = [
        Mode::Disabled,
        Mode::Hold,
        Mode::Homing,
        Mode::MoveTip,
        Mode::MoveJoints,
        Mode::Jog,
        Mode::Fault,
    ];

    /// The mode of a wire name (`"move_tip"`), `None` for any other text.
    pub fn from_name(name: &str) -> Option<Mode> {
        Mode::ALL.into_iter().find(|m| m.as_str() == name)
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Kind of a motion (for `motion` and `last_motion`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MotionKind {
    /// `home`.
    Home,
    /// `move_tip`.
    MoveTip,
    /// `move_joints`.
    MoveJoints,
    /// `jog`.
    Jog,
}

impl MotionKind {
    /// The wire name (the command that starts it).
    pub fn as_str(self) -> &'static str {
        match self {
            MotionKind::Home => "home",
            MotionKind::MoveTip => "move_tip",
            MotionKind::MoveJoints => "move_joints",
            MotionKind::Jog => "jog",
        }
    }
}

/// How a motion ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MotionOutcome {
    /// Reached its target within tolerance.
    Completed,
    /// Stopped early by `stop`, `disable`, the jog deadman or a disconnect.
    Stopped,
    /// Ended by a fault or `estop`.
    Faulted,
    /// Refused during execution (e.g. the path would leave the safe set).
    Refused,
}

impl MotionOutcome {
    /// The wire name.
    pub fn as_str(self) -> &'static str {
        match self {
            MotionOutcome::Completed => "completed",
            MotionOutcome::Stopped => "stopped",
            MotionOutcome::Faulted => "faulted",
            MotionOutcome::Refused => "refused",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The names recordings, `cannula review`, the review's colours and operator clients read;
    /// changing one changes the recorded format.
    #[test]
    fn the_recorded_and_wire_names_are_unchanged() {
        let modes = [
            (Mode::Disabled, "disabled"),
            (Mode::Hold, "hold"),
            (Mode::Homing, "homing"),
            (Mode::MoveTip, "move_tip"),
            (Mode::MoveJoints, "move_joints"),
            (Mode::Jog, "jog"),
            (Mode::Fault, "fault"),
        ];
        assert_eq!(modes.len(), Mode::ALL.len());
        for (mode, name) in modes {
            assert_eq!(serde_json::to_value(mode).unwrap(), name);
            assert_eq!(mode.as_str(), name);
            assert_eq!(mode.to_string(), name);
            assert_eq!(Mode::from_name(name), Some(mode));
            assert_eq!(serde_json::from_value::<Mode>(name.into()).unwrap(), mode);
        }
        assert_eq!(Mode::from_name("idle"), None);
        for (kind, name) in [
            (MotionKind::Home, "home"),
            (MotionKind::MoveTip, "move_tip"),
            (MotionKind::MoveJoints, "move_joints"),
            (MotionKind::Jog, "jog"),
        ] {
            assert_eq!(serde_json::to_value(kind).unwrap(), name);
            assert_eq!(kind.as_str(), name);
        }
        for (outcome, name) in [
            (MotionOutcome::Completed, "completed"),
            (MotionOutcome::Stopped, "stopped"),
            (MotionOutcome::Faulted, "faulted"),
            (MotionOutcome::Refused, "refused"),
        ] {
            assert_eq!(serde_json::to_value(outcome).unwrap(), name);
            assert_eq!(outcome.as_str(), name);
        }
        for (reason, name) in [
            (JogStopReason::DeadmanTimeout, "deadman_timeout"),
            (JogStopReason::Disconnected, "disconnected"),
            (JogStopReason::Shutdown, "shutdown"),
        ] {
            assert_eq!(serde_json::to_value(reason).unwrap(), name);
        }
        let stop = Command::StopJog {
            reason: JogStopReason::Shutdown,
        };
        assert_eq!(
            serde_json::to_value(&stop).unwrap(),
            serde_json::json!({"cmd": "stop_jog", "reason": "shutdown"})
        );
        assert_eq!(stop.name(), "stop_jog");
        assert_eq!(
            serde_json::to_string(&Outcome::MotionStarted { motion_id: 4 }).unwrap(),
            r#"{"motion_id":4}"#
        );
        assert_eq!(serde_json::to_string(&Outcome::DONE).unwrap(), "{}");
    }
}
