//! A [`Controller`] test double that records every command and answers like a simple robot:
//! motions need the drives enabled, a tip target beyond a reach limit is refused, a fault can be
//! injected. Used by the integration tests of the server and of `cannula ctl`.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::{watch, Notify};

use super::controller::{
    ActiveMotion, Controller, Exchange, FinishedMotion, Origin, StatusSnapshot, TipPose,
};
use super::protocol::ReplyError;
use crate::control::vocabulary::{Command, Mode, MotionKind, MotionOutcome, Outcome};

/// Records commands and simulates their effect on a [`StatusSnapshot`].
pub struct RecordingController {
    tubes: usize,
    /// Tip targets farther than this from the origin are refused, mm.
    pub reach_mm: f64,
    /// How long a motion "takes" before it completes (in tokio time); `None`: never completes.
    pub motion_time: Option<Duration>,
    state: watch::Sender<StatusSnapshot>,
    inner: Mutex<Inner>,
    received: Notify,
}

#[derive(Default)]
struct Inner {
    commands: Vec<(Origin, Command)>,
    exchanges: Vec<(String, String)>,
    next_motion: u64,
    jog_owner: Option<u64>,
}

impl RecordingController {
    /// A controller for `tubes` tubes; motions complete after 50 ms.
    pub fn new(tubes: usize) -> Arc<Self> {
        Self::with_options(tubes, 200.0, Some(Duration::from_millis(50)))
    }

    /// A controller with a reach limit and a motion duration.
    pub fn with_options(tubes: usize, reach_mm: f64, motion_time: Option<Duration>) -> Arc<Self> {
        Arc::new(RecordingController {
            tubes,
            reach_mm,
            motion_time,
            state: watch::channel(StatusSnapshot::initial(tubes)).0,
            inner: Mutex::new(Inner {
                next_motion: 1,
                ..Inner::default()
            }),
            received: Notify::new(),
        })
    }

    /// Every command received so far, in order.
    pub fn commands(&self) -> Vec<Command> {
        self.lock()
            .commands
            .iter()
            .map(|(_, c)| c.clone())
            .collect()
    }

    /// Every command with its origin.
    pub fn commands_with_origin(&self) -> Vec<(Origin, Command)> {
        self.lock().commands.clone()
    }

    /// Every (request, reply) pair passed to `record_exchange`.
    pub fn exchanges(&self) -> Vec<(String, String)> {
        self.lock().exchanges.clone()
    }

    /// Waits until a command matching `pred` has been received (or `timeout` elapses).
    pub async fn wait_for(&self, timeout: Duration, pred: impl Fn(&Command) -> bool) -> bool {
        let found = async {
            loop {
                let notified = self.received.notified();
                if self.lock().commands.iter().any(|(_, c)| pred(c)) {
                    return;
                }
                notified.await;
            }
        };
        tokio::time::timeout(timeout, found).await.is_ok()
    }

    /// Replaces the published state (tests drive subscriptions with it).
    pub fn publish(&self, f: impl FnOnce(&mut StatusSnapshot)) {
        self.state.send_modify(|s| {
            f(s);
            s.cycle += 1;
        });
    }

    /// Puts the controller in fault with `cause`, ending any motion as faulted.
    pub fn inject_fault(&self, cause: &str) {
        self.publish(|s| {
            s.mode = Mode::Fault;
            s.fault = Some(cause.to_string());
            if let Some(m) = s.motion.take() {
                s.last_motion = Some(FinishedMotion {
                    id: m.id,
                    kind: m.kind,
                    outcome: MotionOutcome::Faulted,
                    message: Some(cause.to_string()),
                });
            }
        });
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        // A test that panicked while holding the lock must not hide the other tests' results.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn start_motion(&self, kind: MotionKind, mode: Mode, target: Option<TipPose>) -> Outcome {
        let id = {
            let mut inner = self.lock();
            let id = inner.next_motion;
            inner.next_motion += 1;
            id
        };
        self.publish(|s| {
            s.mode = mode;
            s.motion = Some(ActiveMotion {
                id,
                kind,
                progress: Some(0.0),
                stopping: false,
            });
            s.target_tip = target;
        });
        if let (Some(delay), false) = (self.motion_time, kind == MotionKind::Jog) {
            let state = self.state.clone();
            tokio::spawn(async move {
                tokio::time::sleep(delay).await;
                state.send_modify(|s| {
                    if s.motion.as_ref().map(|m| m.id) == Some(id) {
                        s.motion = None;
                        s.mode = Mode::Hold;
                        if kind == MotionKind::Home {
                            s.homed = true;
                        }
                        if let Some(t) = s.target_tip.take() {
                            s.tip = Some(t);
                        }
                        s.last_motion = Some(FinishedMotion {
                            id,
                            kind,
                            outcome: MotionOutcome::Completed,
                            message: None,
                        });
                    }
                });
            });
        }
        Outcome::MotionStarted { motion_id: id }
    }

    fn end_motion(&self, outcome: MotionOutcome, mode: Mode) {
        self.publish(|s| {
            if let Some(m) = s.motion.take() {
                s.last_motion = Some(FinishedMotion {
                    id: m.id,
                    kind: m.kind,
                    outcome,
                    message: None,
                });
            }
            s.mode = mode;
            s.target_tip = None;
        });
    }

    fn require_ready(&self, what: &str) -> Result<(), ReplyError> {
        let s = self.state.borrow();
        if s.mode == Mode::Fault {
            return Err(ReplyError::fault(format!(
                "{what}: controller is in fault ({}); send reset_fault",
                s.fault.as_deref().unwrap_or("unknown cause")
            )));
        }
        if !s.enabled {
            return Err(ReplyError::invalid_state(format!(
                "{what}: drives are disabled; send enable"
            )));
        }
        Ok(())
    }
}

impl Controller for RecordingController {
    fn tube_count(&self) -> usize {
        self.tubes
    }

    async fn execute(&self, origin: Origin, command: Command) -> Result<Outcome, ReplyError> {
        self.lock().commands.push((origin, command.clone()));
        self.received.notify_waiters();
        match command {
            Command::Enable => {
                if self.state.borrow().mode == Mode::Fault {
                    return Err(ReplyError::fault(
                        "enable: controller is in fault; send reset_fault",
                    ));
                }
                self.publish(|s| {
                    s.enabled = true;
                    s.mode = Mode::Hold;
                });
                Ok(Outcome::DONE)
            }
            Command::Disable => {
                self.end_motion(MotionOutcome::Stopped, Mode::Disabled);
                self.publish(|s| s.enabled = false);
                Ok(Outcome::DONE)
            }
            Command::Home => {
                self.require_ready("home")?;
                Ok(self.start_motion(MotionKind::Home, Mode::Homing, None))
            }
            Command::MoveTip(m) => {
                self.require_ready("move_tip")?;
                let [x, y, z] = m.position_mm;
                let distance = (x * x + y * y + z * z).sqrt();
                if distance > self.reach_mm {
                    return Err(ReplyError::refused(format!(
                        "move_tip: target is {distance:.1} mm from the base, beyond the reach of {:.1} mm",
                        self.reach_mm
                    )));
                }
                let target = TipPose {
                    position_mm: m.position_mm,
                    direction: m.direction.unwrap_or([0.0, 0.0, 1.0]),
                    roll_rad: m.roll_rad.unwrap_or(0.0),
                };
                Ok(self.start_motion(MotionKind::MoveTip, Mode::MoveTip, Some(target)))
            }
            Command::MoveJoints(_) => {
                self.require_ready("move_joints")?;
                Ok(self.start_motion(MotionKind::MoveJoints, Mode::MoveJoints, None))
            }
            Command::Jog(_) => {
                self.require_ready("jog")?;
                self.lock().jog_owner = Some(origin.connection);
                let current = self.state.borrow().motion.clone();
                match current {
                    Some(m) if m.kind == MotionKind::Jog => {
                        Ok(Outcome::MotionStarted { motion_id: m.id })
                    }
                    _ => Ok(self.start_motion(MotionKind::Jog, Mode::Jog, None)),
                }
            }
            Command::StopJog { .. } => {
                let owner = self.lock().jog_owner;
                if owner == Some(origin.connection) {
                    self.lock().jog_owner = None;
                    self.end_motion(MotionOutcome::Stopped, Mode::Hold);
                }
                Ok(Outcome::DONE)
            }
            Command::Stop => {
                let mode = if self.state.borrow().enabled {
                    Mode::Hold
                } else {
                    Mode::Disabled
                };
                self.end_motion(MotionOutcome::Stopped, mode);
                Ok(Outcome::DONE)
            }
            Command::Estop => {
                self.inject_fault("operator estop");
                Ok(Outcome::DONE)
            }
            Command::ResetFault => {
                self.publish(|s| {
                    if s.mode == Mode::Fault {
                        s.fault = None;
                        s.mode = if s.enabled {
                            Mode::Hold
                        } else {
                            Mode::Disabled
                        };
                    }
                });
                Ok(Outcome::DONE)
            }
            Command::Mark { .. } => Ok(Outcome::DONE),
        }
    }

    fn subscribe(&self) -> watch::Receiver<StatusSnapshot> {
        self.state.subscribe()
    }

    fn record_exchange(&self, exchange: &Exchange<'_>) {
        self.lock()
            .exchanges
            .push((exchange.request.to_string(), exchange.reply.to_string()));
    }
}
