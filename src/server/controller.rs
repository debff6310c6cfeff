//! The boundary between the operator interface and the control loop.
//!
//! The server knows nothing of the loop's internals: it hands validated [`Command`]s to a
//! [`Controller`] and reads [`StatusSnapshot`]s from a `tokio::sync::watch` channel the controller
//! publishes (the lead's loop copies its state there from a lock-free ring on the async side).

use std::future::Future;

use serde::{Deserialize, Serialize};
use tokio::sync::watch;

use super::protocol::ReplyError;
use crate::control::vocabulary::{Command, Mode, MotionKind, MotionOutcome, Outcome};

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

/// The motion in progress.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActiveMotion {
    /// Identifier returned by the command that started it.
    pub id: u64,
    /// What kind of motion.
    pub kind: MotionKind,
    /// Fraction done, 0..=1, when the controller knows it.
    pub progress: Option<f64>,
    /// Being brought to a stop (by `stop`, `disable` or the end of a jog): the stages are
    /// decelerating; `last_motion` tells the outcome once they have.
    #[serde(default)]
    pub stopping: bool,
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
