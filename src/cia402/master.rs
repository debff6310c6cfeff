//! Master side: walk one drive to a target state, supervising every transition with a timeout.
//!
//! Sans-IO: the caller passes each statusword it received and the current `Instant`, and sends
//! the controlword it gets back (by RPDO in the cyclic loop, or by SDO during bring-up).

use std::time::{Duration, Instant};

use super::state::{Controlword, Next, State, Statusword};
use super::Cia402Error;

/// What the caller should do after [`StateDriver::step`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriveStep {
    /// The drive is in the target state; keep sending this controlword to hold it.
    Reached(Controlword),
    /// Send this controlword and wait for the next statusword.
    Send(Controlword),
}

impl DriveStep {
    pub fn controlword(self) -> Controlword {
        match self {
            DriveStep::Reached(cw) | DriveStep::Send(cw) => cw,
        }
    }
}

/// Drives one node toward a target state.
///
/// The timeout applies per transition: the clock restarts each time the observed state changes,
/// so a drive that moves slowly but steadily is not cut off, and the error names the state the
/// drive is stuck in.
#[derive(Debug, Clone)]
pub struct StateDriver {
    node: u8,
    target: State,
    timeout: Duration,
    observed: Option<State>,
    since: Option<Instant>,
    /// `None` until the first step: what the drive last received is unknown.
    last_sent: Option<Controlword>,
    resets_allowed: u8,
    resets_left: u8,
}

impl StateDriver {
    /// Default number of fault resets a driver tries before it reports the fault.
    pub const DEFAULT_FAULT_RESETS: u8 = 2;

    pub fn new(node: u8, target: State, timeout: Duration) -> StateDriver {
        StateDriver {
            node,
            target,
            timeout,
            observed: None,
            since: None,
            last_sent: None,
            resets_allowed: Self::DEFAULT_FAULT_RESETS,
            resets_left: Self::DEFAULT_FAULT_RESETS,
        }
    }

    /// How many fault resets to try while moving toward the target (0: report a fault at once).
    pub fn with_fault_resets(mut self, resets: u8) -> StateDriver {
        self.resets_allowed = resets;
        self.resets_left = resets;
        self
    }

    pub fn node(&self) -> u8 {
        self.node
    }
    pub fn target(&self) -> State {
        self.target
    }
    /// The state seen in the last statusword.
    pub fn observed(&self) -> Option<State> {
        self.observed
    }
    /// The controlword returned by the last step (0 before the first).
    pub fn last_controlword(&self) -> Controlword {
        self.last_sent.unwrap_or_default()
    }

    /// Aim at a new target; the transition clock restarts at the next step.
    pub fn set_target(&mut self, target: State) {
        if target != self.target {
            self.target = target;
            self.since = None;
            self.resets_left = self.resets_allowed;
        }
    }

    /// Feed a statusword received at `now`; returns the controlword to send.
    pub fn step(&mut self, statusword: u16, now: Instant) -> Result<DriveStep, Cia402Error> {
        let state = Statusword(statusword)
            .state()
            .ok_or(Cia402Error::UnknownState {
                node: self.node,
                statusword,
            })?;
        if self.observed != Some(state) || self.since.is_none() {
            self.observed = Some(state);
            self.since = Some(now);
        }
        let since = self.since.unwrap_or(now);

        // Unknown history: assume bit 7 may be high, so a fault reset starts with a 0.
        let previous = self
            .last_sent
            .unwrap_or(Controlword(Controlword::FAULT_RESET));
        let next = state.next_toward(self.target, previous);
        let step = match next {
            Next::Reached => {
                // Hold: keep sending the command that leads into (and keeps) the target.
                let hold = match self.target {
                    State::OperationEnabled => Controlword(0x0F),
                    State::SwitchedOn => Controlword(0x07),
                    State::ReadyToSwitchOn => Controlword(0x06),
                    State::QuickStopActive => Controlword(0x02),
                    _ => Controlword(0x00),
                };
                self.resets_left = self.resets_allowed;
                self.last_sent = Some(hold);
                return Ok(DriveStep::Reached(hold));
            }
            Next::Unreachable => {
                return Err(Cia402Error::Unreachable {
                    node: self.node,
                    from: state,
                    target: self.target,
                })
            }
            Next::Send(cw) | Next::Wait(cw) => cw,
        };
        if state == State::Fault && step.has(Controlword::FAULT_RESET) {
            if self.resets_left == 0 {
                return Err(Cia402Error::FaultDuringTransition {
                    node: self.node,
                    state,
                    target: self.target,
                    statusword,
                    resets_left: 0,
                });
            }
            self.resets_left -= 1;
        }
        let waited = now.saturating_duration_since(since);
        if waited > self.timeout {
            return Err(Cia402Error::TransitionTimeout {
                node: self.node,
                stuck_in: state,
                target: self.target,
                statusword,
                waited,
            });
        }
        self.last_sent = Some(step);
        Ok(DriveStep::Send(step))
    }
}

/// Supervises a change of mode of operation: 0x6061 must show the requested mode in time.
#[derive(Debug, Clone, Copy)]
pub struct ModeWatch {
    node: u8,
    requested: i8,
    started: Instant,
    timeout: Duration,
}

impl ModeWatch {
    pub fn new(node: u8, requested: i8, now: Instant, timeout: Duration) -> ModeWatch {
        ModeWatch {
            node,
            requested,
            started: now,
            timeout,
        }
    }

    /// `Ok(true)` when the display shows the requested mode, `Ok(false)` while waiting.
    pub fn check(&self, displayed: i8, now: Instant) -> Result<bool, Cia402Error> {
        if displayed == self.requested {
            return Ok(true);
        }
        let waited = now.saturating_duration_since(self.started);
        if waited > self.timeout {
            return Err(Cia402Error::ModeTimeout {
                node: self.node,
                requested: self.requested,
                displayed,
                waited,
            });
        }
        Ok(false)
    }
}

/// What the caller should do after a step of [`HomingProcedure`] or [`ProfileMove`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MoveStep {
    /// Send this controlword and wait for the next statusword.
    Send(Controlword),
    /// Finished; keep the drive enabled with this controlword.
    Done(Controlword),
}

/// Checks shared by the mode procedures: enabled, not timed out.
fn supervise(
    node: u8,
    operation: &'static str,
    statusword: u16,
    started: Instant,
    timeout: Duration,
    now: Instant,
) -> Result<(), Cia402Error> {
    let state = Statusword(statusword)
        .state()
        .ok_or(Cia402Error::UnknownState { node, statusword })?;
    if state != State::OperationEnabled {
        return Err(Cia402Error::MoveInterrupted {
            node,
            operation,
            state,
            statusword,
        });
    }
    let waited = now.saturating_duration_since(started);
    if waited > timeout {
        return Err(Cia402Error::MoveTimeout {
            node,
            operation,
            statusword,
            state,
            waited,
        });
    }
    Ok(())
}

/// Homing (mode 6) on an enabled drive whose 0x6061 shows 6: a rising edge of controlword bit 4
/// starts it; bits 12 (attained) and 10 (target reached) end it; bit 13 is a homing error.
#[derive(Debug, Clone, Copy)]
pub struct HomingProcedure {
    node: u8,
    timeout: Duration,
    started: Instant,
    edge_sent: bool,
}

impl HomingProcedure {
    const OPERATION: &'static str = "homing";

    pub fn new(node: u8, now: Instant, timeout: Duration) -> HomingProcedure {
        HomingProcedure {
            node,
            timeout,
            started: now,
            edge_sent: false,
        }
    }

    pub fn step(&mut self, statusword: u16, now: Instant) -> Result<MoveStep, Cia402Error> {
        supervise(
            self.node,
            Self::OPERATION,
            statusword,
            self.started,
            self.timeout,
            now,
        )?;
        let enable = Controlword(0x0F);
        if !self.edge_sent {
            // Bit 4 low first, so the start is a rising edge whatever was sent before.
            self.edge_sent = true;
            return Ok(MoveStep::Send(enable));
        }
        let sw = Statusword(statusword);
        if sw.homing_error() {
            return Err(Cia402Error::HomingError {
                node: self.node,
                statusword,
            });
        }
        if sw.homing_attained() && sw.target_reached() {
            return Ok(MoveStep::Done(enable));
        }
        Ok(MoveStep::Send(enable.with(Controlword::OMS4)))
    }
}

/// A profile-position move (mode 1) to a target already written to 0x607A: new set-point
/// (bit 4) until the drive acknowledges (bit 12), bit 4 cleared, then wait for target reached
/// (bit 10). A following error (bit 13) or leaving operation enabled fails the move.
#[derive(Debug, Clone, Copy)]
pub struct ProfileMove {
    node: u8,
    timeout: Duration,
    started: Instant,
    phase: ProfilePhase,
    relative: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ProfilePhase {
    Start,
    SetPoint,
    Moving,
}

impl ProfileMove {
    const OPERATION: &'static str = "profile position move";

    /// An absolute move (`relative` false) or a move relative to the last target.
    pub fn new(node: u8, relative: bool, now: Instant, timeout: Duration) -> ProfileMove {
        ProfileMove {
            node,
            timeout,
            started: now,
            phase: ProfilePhase::Start,
            relative,
        }
    }

    pub fn step(&mut self, statusword: u16, now: Instant) -> Result<MoveStep, Cia402Error> {
        supervise(
            self.node,
            Self::OPERATION,
            statusword,
            self.started,
            self.timeout,
            now,
        )?;
        let sw = Statusword(statusword);
        if sw.following_error() {
            return Err(Cia402Error::MoveInterrupted {
                node: self.node,
                operation: "profile position move (following error)",
                state: State::OperationEnabled,
                statusword,
            });
        }
        let enable = Controlword(0x0F);
        let set_point = if self.relative {
            enable.with(Controlword::OMS4 | Controlword::OMS6)
        } else {
            enable.with(Controlword::OMS4)
        };
        Ok(match self.phase {
            ProfilePhase::Start => {
                self.phase = ProfilePhase::SetPoint;
                MoveStep::Send(enable)
            }
            ProfilePhase::SetPoint if sw.bit(Statusword::OMS12) => {
                self.phase = ProfilePhase::Moving;
                MoveStep::Send(enable)
            }
            ProfilePhase::SetPoint => MoveStep::Send(set_point),
            // Wait for the acknowledge to drop with bit 4, then for target reached.
            ProfilePhase::Moving if !sw.bit(Statusword::OMS12) && sw.target_reached() => {
                MoveStep::Done(enable)
            }
            ProfilePhase::Moving => MoveStep::Send(enable),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: Duration = Duration::from_millis(100);

    #[test]
    fn walks_to_operation_enabled_and_holds() {
        let t0 = Instant::now();
        let mut d = StateDriver::new(3, State::OperationEnabled, T);
        assert_eq!(
            d.step(0x0250, t0).unwrap(),
            DriveStep::Send(Controlword(0x06))
        );
        assert_eq!(
            d.step(0x0231, t0).unwrap(),
            DriveStep::Send(Controlword(0x07))
        );
        assert_eq!(
            d.step(0x0233, t0).unwrap(),
            DriveStep::Send(Controlword(0x0F))
        );
        assert_eq!(
            d.step(0x0237, t0).unwrap(),
            DriveStep::Reached(Controlword(0x0F))
        );
    }

    #[test]
    fn timeout_names_node_and_stuck_state() {
        let t0 = Instant::now();
        let mut d = StateDriver::new(4, State::OperationEnabled, T);
        d.step(0x0250, t0).unwrap();
        d.step(0x0231, t0 + Duration::from_millis(90)).unwrap();
        // Still ready to switch on 150 ms after entering it: the clock restarted at 90 ms.
        d.step(0x0231, t0 + Duration::from_millis(180)).unwrap();
        let err = d.step(0x0231, t0 + Duration::from_millis(200)).unwrap_err();
        match &err {
            Cia402Error::TransitionTimeout {
                node,
                stuck_in,
                target,
                ..
            } => {
                assert_eq!(*node, 4);
                assert_eq!(*stuck_in, State::ReadyToSwitchOn);
                assert_eq!(*target, State::OperationEnabled);
            }
            e => panic!("wrong error {e:?}"),
        }
        let msg = err.to_string();
        assert!(
            msg.contains("node 4") && msg.contains("ready to switch on"),
            "{msg}"
        );
    }

    #[test]
    fn fault_is_reset_with_a_rising_edge_then_gives_up() {
        let t0 = Instant::now();
        let mut d = StateDriver::new(1, State::OperationEnabled, T).with_fault_resets(1);
        // A fresh driver does not know what the drive last received: it sends 0 first.
        assert_eq!(d.step(0x0208, t0).unwrap().controlword(), Controlword(0x00));
        assert_eq!(d.step(0x0208, t0).unwrap().controlword(), Controlword(0x80));
        assert_eq!(d.step(0x0208, t0).unwrap().controlword(), Controlword(0x00));
        let err = d.step(0x0208, t0).unwrap_err();
        assert!(matches!(
            err,
            Cia402Error::FaultDuringTransition { node: 1, .. }
        ));
    }

    #[test]
    fn unknown_statusword_is_an_error_not_a_panic() {
        let mut d = StateDriver::new(2, State::OperationEnabled, T);
        assert!(matches!(
            d.step(0x0001, Instant::now()),
            Err(Cia402Error::UnknownState {
                node: 2,
                statusword: 1
            })
        ));
    }

    #[test]
    fn mode_watch_times_out_with_both_modes() {
        let t0 = Instant::now();
        let w = ModeWatch::new(5, 8, t0, T);
        assert!(!w.check(0, t0).unwrap());
        assert!(w.check(8, t0).unwrap());
        let e = w.check(1, t0 + Duration::from_millis(150)).unwrap_err();
        assert!(e.to_string().contains("mode 8 requested"));
    }
}
