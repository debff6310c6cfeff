//! What crosses between the control loop and the async side, through lock-free rings:
//! commands in, acknowledgements and status out. Everything is `Copy` (the loop neither
//! allocates nor frees) except the boxed joint plan, which the loop hands back through the
//! retired-plan ring so that it is freed on the async side.

use nalgebra::{UnitQuaternion, Vector3};

use super::joint_move::JointTrajectory;
use super::safety::Violation;
use super::tip_path::{TipPath, MAX_JOINTS};
use super::vocabulary::{Mode, MotionKind, MotionOutcome};
use crate::cia402::State;
use crate::kinematics::{Joints, MAX_TUBES};

/// Most drives the loop addresses (two per tube).
pub const MAX_DRIVES: usize = MAX_JOINTS;

/// A velocity jog, renewed by the operator within the deadman time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum JogVelocity {
    /// Tip velocity in the base frame (mm/s).
    Tip([f64; 3]),
    /// Joint velocities in loop order (mm/s, rad/s).
    Joints([f64; MAX_JOINTS]),
}

/// A command for the loop, already validated and checked against the safe set.
#[derive(Debug)]
pub enum LoopCommand {
    Enable,
    Disable,
    /// Stop the motion with a controlled ramp and hold.
    Stop,
    /// Quick stop every drive (operator emergency stop): a fault until `reset_fault`.
    Estop,
    ResetFault,
    MoveTip {
        motion_id: u64,
        path: TipPath,
        speed_mm_s: f64,
        /// The commanded joints the path was checked from; the loop refuses if they changed.
        start: Joints,
    },
    MoveJoints {
        motion_id: u64,
        kind: MotionKind,
        plan: Box<JointTrajectory>,
        start: Joints,
    },
    Jog {
        motion_id: u64,
        velocity: JogVelocity,
    },
    /// The jog of the given motion must stop (deadman, disconnect).
    StopJog {
        motion_id: u64,
    },
}

/// A command with its sequence number, for the acknowledgement.
#[derive(Debug)]
pub struct Envelope {
    pub seq: u64,
    pub command: LoopCommand,
}

/// Why the loop refused a command it received.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum LoopRefusal {
    #[error("not possible in mode {mode}", mode = .mode.as_str())]
    WrongMode { mode: Mode },
    #[error("the drives are not enabled (mode {mode}): send enable first", mode = .mode.as_str())]
    NotEnabled { mode: Mode },
    #[error("a {kind:?} motion is in progress: stop it first")]
    Busy { kind: MotionKind },
    #[error("the robot moved since the motion was checked; send it again")]
    StartMoved,
    #[error("the fault is still present: {0}")]
    FaultPresent(FaultCause),
    #[error("no jog of this motion is active")]
    NoSuchJog,
}

/// The loop's answer to one command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopAck {
    pub seq: u64,
    /// The cycle that decided it: its status already shows the command's effect.
    pub cycle: u64,
    pub result: Result<(), LoopRefusal>,
}

/// What put the controller in fault, with the numbers an operator needs.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum FaultCause {
    #[error("operator emergency stop")]
    Estop,
    #[error("node {node}: emergency 0x{code:04X} ({name}), error register 0x{register:02X}")]
    Emcy {
        node: u8,
        code: u16,
        register: u8,
        name: &'static str,
    },
    #[error("node {node}: drive in fault (statusword 0x{statusword:04X})")]
    DriveFault { node: u8, statusword: u16 },
    #[error("node {node}: heartbeat lost")]
    HeartbeatLost { node: u8 },
    #[error("node {node}: the drive reports a following error")]
    DriveFollowingError { node: u8 },
    #[error(
        "node {node}: could not reach {target} (stuck in {})",
        .stuck_in.map_or("no statusword", State::name)
    )]
    TransitionFailed {
        node: u8,
        /// `None`: the drive sent no statusword.
        stuck_in: Option<State>,
        target: State,
    },
    #[error("node {node}: drive left operation enabled (now {state})")]
    DriveDisabled { node: u8, state: State },
    #[error("node {node}: drive left operation enabled (now rebooted)")]
    DriveRebooted { node: u8 },
    #[error("CAN bus error: {0}")]
    Bus(&'static str),
    #[error("the safe set was left: {0}")]
    Safety(Violation),
    #[error("inverse kinematics diverged at {fraction:.0} % of the path ({error_mm:.3} mm off)", fraction = 100.0 * .s)]
    IkDiverged { s: f64, error_mm: f64 },
    #[error("the model could not be solved at {fraction:.0} % of the path", fraction = 100.0 * .s)]
    IkFailed { s: f64 },
    #[error("the forward kinematics of the measured joints failed")]
    MeasuredShape,
    #[error(
        "the measured tip jumped {jump_mm:.3} mm in one cycle: the tubes snapped to another \
         equilibrium between the measured joints (more than the joints' motion explains)"
    )]
    BranchJump { jump_mm: f64 },
    #[error("{count} deadlines missed in a row")]
    Overruns { count: u32 },
    #[error(
        "the loop stalled {ms:.1} ms ({periods} periods without SYNC), over control.max_stall_ms \
         ({limit_ms} ms)",
        ms = *.lateness_ns as f64 * 1e-6
    )]
    Stall {
        lateness_ns: u64,
        periods: u64,
        limit_ms: f64,
    },
    #[error("joint {joint} target {value:.4} is outside its stage travel")]
    StageTravel { joint: usize, value: f64 },
    #[error("the drives did not all reach operation enabled in time")]
    EnableTimeout,
}

/// One drive as the status shows it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveView {
    pub node: u8,
    pub statusword: u16,
    pub state: Option<State>,
    pub position_counts: i32,
}

/// The last motion that ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionEnd {
    pub id: u64,
    pub kind: MotionKind,
    pub outcome: MotionOutcome,
    /// Why, when it did not complete (`None` for a completed motion).
    pub reason: Option<EndReason>,
}

/// Why a motion ended early.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EndReason {
    Fault(FaultCause),
    Operator,
    Deadman,
    /// The path ended, and the settle time (`control.settle_timeout_ms`) later the
    /// measurement was still this far from the target.
    NotSettled {
        off: SettleMiss,
        after_ms: u64,
    },
}

/// What had not arrived when the settle time ran out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SettleMiss {
    /// The measured tip's distance from the target (a tip motion).
    TipMm(f64),
    /// The joint (loop order: extensions, then rotations) furthest from its target, and by how
    /// much: mm for an extension, rad for a rotation (a joint motion).
    Joint {
        joint: usize,
        tubes: usize,
        error: f64,
    },
}

impl std::fmt::Display for EndReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            EndReason::Fault(cause) => write!(f, "fault: {cause}"),
            EndReason::Operator => write!(f, "stopped by the operator"),
            EndReason::Deadman => write!(f, "jog not renewed in time (deadman)"),
            EndReason::NotSettled { off, after_ms } => {
                match off {
                    SettleMiss::TipMm(mm) => write!(f, "the measured tip was {mm:.3} mm")?,
                    SettleMiss::Joint {
                        joint,
                        tubes,
                        error,
                    } if joint < tubes => {
                        write!(f, "tube {}'s extension was {error:.3} mm", joint + 1)?
                    }
                    SettleMiss::Joint {
                        joint,
                        tubes,
                        error,
                    } => write!(
                        f,
                        "tube {}'s rotation was {error:.4} rad",
                        joint - tubes + 1
                    )?,
                }
                write!(
                    f,
                    " from the target {after_ms} ms after the path ended (control.settle_timeout_ms)"
                )
            }
        }
    }
}

/// The loop's state after one cycle, for the operator side (copied out every cycle).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopStatus {
    pub cycle: u64,
    /// Seconds since the loop started.
    pub time_s: f64,
    pub mode: Mode,
    pub enabled: bool,
    pub homed: bool,
    /// The motion in progress: id, kind, progress 0..1 (`None` while it is being stopped).
    pub motion: Option<(u64, MotionKind, Option<f64>)>,
    pub last_motion: Option<MotionEnd>,
    pub fault: Option<FaultCause>,
    pub measured: Joints,
    /// Equilibrium angles of the measured joints, followed by the loop across the run.
    pub measured_theta: [f64; MAX_TUBES],
    pub commanded: Joints,
    /// Equilibrium angles of the commanded joints (to warm-start checks off the loop).
    pub commanded_theta: [f64; MAX_TUBES],
    pub tip_position_mm: Vector3<f64>,
    pub tip_rotation: UnitQuaternion<f64>,
    pub commanded_tip_position_mm: Vector3<f64>,
    pub commanded_tip_rotation: UnitQuaternion<f64>,
    pub target_tip: Option<(Vector3<f64>, UnitQuaternion<f64>)>,
    pub drive_count: usize,
    pub drives: [DriveView; MAX_DRIVES],
    pub overruns: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_motion_that_did_not_settle_says_what_was_off_in_its_unit_and_after_how_long() {
        let tip = EndReason::NotSettled {
            off: SettleMiss::TipMm(1.3784),
            after_ms: 1000,
        };
        assert_eq!(
            tip.to_string(),
            "the measured tip was 1.378 mm from the target 1000 ms after the path ended \
             (control.settle_timeout_ms)"
        );
        let extension = EndReason::NotSettled {
            off: SettleMiss::Joint {
                joint: 2,
                tubes: 3,
                error: 0.25,
            },
            after_ms: 5000,
        };
        assert!(extension
            .to_string()
            .starts_with("tube 3's extension was 0.250 mm from the target 5000 ms"));
        let rotation = EndReason::NotSettled {
            off: SettleMiss::Joint {
                joint: 4,
                tubes: 3,
                error: 0.0125,
            },
            after_ms: 1000,
        };
        assert!(rotation
            .to_string()
            .starts_with("tube 2's rotation was 0.0125 rad from the target"));
    }
}
