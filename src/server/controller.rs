//! The boundary between the operator interface and the control loop.
//!
//! The server knows nothing of the loop's internals: it hands validated [`Command`]s to a
//! [`Controller`] and reads [`StatusSnapshot`]s from a `tokio::sync::watch` channel the controller
//! publishes (the lead's loop copies its state there from a lock-free ring on the async side).

use std::future::Future;

use serde::{Deserialize, Serialize};
use tokio::sync::watch;

use super::protocol::ReplyError;

/// What the control loop must offer the operator interface.
pub trait Controller: Send + Sync + 'static {
    /// Number of tubes (length of every joint array: `beta_mm`, `alpha_rad`, ...).
    fn tube_count(&self) -> usize;

    /// Carries out one validated command from the connection `origin`. Must return promptly
    /// (queue it to the loop; do not wait for a motion to finish): the connection's deadman
    /// timer waits on this future.
    ///
    /// [`Command::StopJog`] comes from the server itself: stop the jog only if it was last
    /// started or renewed by `origin.connection` (another client may have taken over since).
    fn execute(
        &self,
        origin: Origin,
        command: Command,
    ) -> impl Future<Output = Result<Outcome, ReplyError>> + Send;

    /// The latest state; `status` replies and `subscribe` streams read from it.
    fn subscribe(&self) -> watch::Receiver<StatusSnapshot>;

    /// Called once for every reply the server sends (requests that could not be parsed too),
    /// so the daemon can record `/cannula/command`. Must not block.
    fn record_exchange(&self, _exchange: &Exchange<'_>) {}

    /// Records a warning event on `/cannula/events` (failed authentication, a bad-line flood)
    /// from `source`. Must not block.
    fn record_warning(&self, _source: &'static str, _message: &str) {}

    /// Why the recording of this run has failed (e.g. the disk is full), or `None` while it
    /// records (or when nothing is recorded). Every reply warns about it until acknowledged.
    fn recording_failure(&self) -> Option<String> {
        None
    }

    /// Whether this run is being recorded at all.
    fn recording_enabled(&self) -> bool {
        false
    }
}

/// Which connection a command comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Origin {
    /// Connection number, unique while the server runs.
    pub connection: u64,
    /// The transport it arrived on.
    pub transport: Transport,
}

/// The transport of a connection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Transport {
    /// The Unix socket (access controlled by the file mode; no `auth` needed).
    Unix,
    /// Loopback TCP (must `auth` first).
    Tcp,
}

impl Transport {
    /// `"unix"` or `"tcp"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Transport::Unix => "unix",
            Transport::Tcp => "tcp",
        }
    }
}

/// One request line and the reply it got, for the recording.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Exchange<'a> {
    /// Where the request came from.
    pub origin: Origin,
    /// The request line as received (lossy UTF-8; empty when the line was too long).
    pub request: &'a str,
    /// The reply line as sent, without the newline.
    pub reply: &'a str,
}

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

/// The motion in progress.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActiveMotion {
    /// Identifier returned by the command that started it.
    pub id: u64,
    /// What kind of motion.
    pub kind: MotionKind,
    /// Fraction done, 0..=1, when the controller knows it.
    pub progress: Option<f64>,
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

/// The last motion that ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FinishedMotion {
    /// Identifier returned by the command that started it.
    pub id: u64,
    /// What kind of motion.
    pub kind: MotionKind,
    /// How it ended.
    pub outcome: MotionOutcome,
    /// Details (the fault, the reason for refusal), if any.
    pub message: Option<String>,
}

/// A tip pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TipPose {
    /// Position in the base frame, millimetres.
    pub position_mm: [f64; 3],
    /// Unit tangent at the tip.
    pub direction: [f64; 3],
    /// Roll about the tangent, radians.
    pub roll_rad: f64,
}

/// Joint positions, one per tube, innermost first.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Joints {
    /// Translations, millimetres.
    pub beta_mm: Vec<f64>,
    /// Rotations, radians.
    pub alpha_rad: Vec<f64>,
}

/// The controller state as the operator sees it (the `status` result and the `state` event).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusSnapshot {
    /// Control cycle number of this snapshot.
    pub cycle: u64,
    /// Seconds since the daemon started.
    pub time_s: f64,
    /// Operating mode.
    pub mode: Mode,
    /// Whether the drives are enabled.
    pub enabled: bool,
    /// Whether homing has completed since start-up.
    pub homed: bool,
    /// The motion in progress, if any.
    pub motion: Option<ActiveMotion>,
    /// The last motion that ended, if any.
    pub last_motion: Option<FinishedMotion>,
    /// The active fault's cause, if any.
    pub fault: Option<String>,
    /// Measured tip pose (forward kinematics of the measured joints).
    pub tip: Option<TipPose>,
    /// Target tip pose of the active motion.
    pub target_tip: Option<TipPose>,
    /// Measured joints.
    pub joints: Joints,
}

impl StatusSnapshot {
    /// The state before the loop has run: disabled, nothing known.
    pub fn initial(tube_count: usize) -> Self {
        StatusSnapshot {
            cycle: 0,
            time_s: 0.0,
            mode: Mode::Disabled,
            enabled: false,
            homed: false,
            motion: None,
            last_motion: None,
            fault: None,
            tip: None,
            target_tip: None,
            joints: Joints {
                beta_mm: vec![0.0; tube_count],
                alpha_rad: vec![0.0; tube_count],
            },
        }
    }
}
