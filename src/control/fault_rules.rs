//! The fault rules: which observations of a cycle put the controller in fault, as a pure
//! mapping from what the cycle saw (drive events, drive states, timing, the bus, stage travel,
//! the measured shape) and the power state to a [`FaultCause`]. The cycle calls [`fault`] for
//! each observation and, on `Some`, enters fault: quick stop on every drive in the same cycle.
//! No I/O, no clock, no allocation, so each rule is unit-tested on its own.

use super::command::FaultCause;
use crate::can::ErrorKind;
use crate::cia402::State;
use crate::drives::DriveEvent;

/// The loop's power state as the rules see it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PowerState {
    /// Drives disabled (or never enabled).
    Disabled,
    /// Enabling the drives (after `enable` or `reset_fault`).
    Enabling,
    /// Every drive in operation enabled: the loop is driving.
    Enabled,
    /// In fault: nothing is a new fault until `reset_fault`.
    Fault,
}

/// One thing the cycle saw that may be a fault.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Observation {
    /// An event of the drive network's cyclic exchange.
    Drive(DriveEvent),
    /// A drive's CiA 402 state decoded from this cycle's statusword.
    DriveState { node: u8, state: State },
    /// A wake-up this late (from the deadline it missed) after skipping `periods` periods.
    Stall {
        lateness_ns: u64,
        periods: u64,
        limit_ms: f64,
    },
    /// Deadlines missed in a row, against `control.max_consecutive_overruns`.
    Overruns { count: u32, limit: u32 },
    /// A send or receive on the bus failed (`action` names it).
    BusFailure { action: &'static str },
    /// A commanded joint is outside its stage's travel (it has no drive counts).
    OutsideStageTravel { joint: usize, value: f64 },
    /// The measured shape snapped to another equilibrium between two cycles.
    BranchJump { jump_mm: f64 },
    /// The forward kinematics of the measured joints failed.
    MeasuredShapeFailed,
    /// Enabling did not finish before its deadline.
    EnableDeadlinePassed,
}

/// The fault `observation` is in `power`, or `None` when it is not one (then no quick stop).
///
/// Timing and the bus fault in any power state: the drives went without SYNC or frames, whether
/// or not they were driving. Drive events fault while enabling or enabled (a disabled drive's
/// EMCY is recorded, not a fault); a drive leaving operation enabled, stage travel and the
/// measured shape only while driving. In fault nothing is new.
pub fn fault(observation: Observation, power: PowerState) -> Option<FaultCause> {
    use PowerState::{Enabled, Enabling, Fault};
    if power == Fault {
        return None;
    }
    let driving = power == Enabled;
    match observation {
        Observation::Drive(event) if matches!(power, Enabled | Enabling) => drive_event(event),
        Observation::Drive(_) => None,
        Observation::DriveState { node, state } => (driving && state != State::OperationEnabled)
            .then_some(FaultCause::DriveDisabled { node, state }),
        Observation::Stall {
            lateness_ns,
            periods,
            limit_ms,
        } => (lateness_ns as f64 > limit_ms * 1e6).then_some(FaultCause::Stall {
            lateness_ns,
            periods,
            limit_ms,
        }),
        Observation::Overruns { count, limit } => {
            (count >= limit).then_some(FaultCause::Overruns { count })
        }
        Observation::BusFailure { action } => Some(FaultCause::Bus(action)),
        Observation::OutsideStageTravel { joint, value } => {
            driving.then_some(FaultCause::StageTravel { joint, value })
        }
        Observation::BranchJump { jump_mm } => {
            driving.then_some(FaultCause::BranchJump { jump_mm })
        }
        // Enabled implies complete feedback (the loop enables only then, and it stays complete).
        Observation::MeasuredShapeFailed => driving.then_some(FaultCause::MeasuredShape),
        Observation::EnableDeadlinePassed => {
            (power == Enabling).then_some(FaultCause::EnableTimeout)
        }
    }
}

/// The fault a drive event is, whatever the power state.
pub fn drive_event(event: DriveEvent) -> Option<FaultCause> {
    match event {
        // 0x0000 is "error reset / no error": not a fault.
        DriveEvent::Emcy { node, emcy } => (emcy.code != 0).then_some(FaultCause::Emcy {
            node,
            code: emcy.code,
            register: emcy.register,
            name: crate::canopen::emcy::error_code_name(emcy.code),
        }),
        DriveEvent::Fault {
            node, statusword, ..
        } => Some(FaultCause::DriveFault { node, statusword }),
        DriveEvent::HeartbeatLost { node, .. } => Some(FaultCause::HeartbeatLost { node }),
        DriveEvent::FollowingError { node, .. } => Some(FaultCause::DriveFollowingError { node }),
        DriveEvent::TransitionFailed {
            node,
            stuck_in,
            target,
        } => Some(FaultCause::TransitionFailed {
            node,
            stuck_in,
            target,
        }),
        // Error frames (the controller's error counters rising, bus-off); lost frames and a
        // busy queue are warnings: the heartbeat and following-error rules catch their effect.
        DriveEvent::Bus {
            kind: ErrorKind::BusFault,
        } => Some(FaultCause::Bus("controller error report (error frame)")),
        // The drive restarted and lost its configuration: it no longer drives.
        DriveEvent::UnexpectedBootUp { node } => Some(FaultCause::DriveRebooted { node }),
        DriveEvent::Bus { .. }
        | DriveEvent::FaultCleared { .. }
        | DriveEvent::HeartbeatResumed { .. }
        | DriveEvent::NmtStateChanged { .. }
        | DriveEvent::Malformed { .. } => None,
    }
}

/// One drive as `reset_fault` finds it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DriveCondition {
    pub node: u8,
    pub heartbeat_lost: bool,
    pub statusword: Option<u16>,
    pub state: Option<State>,
    /// Whether the drive's feedback (TPDO) is coming in.
    pub has_feedback: bool,
}

/// The cause that keeps `drive` from a fault reset, or `None` when the reset may go ahead.
pub fn still_present(drive: DriveCondition) -> Option<FaultCause> {
    if drive.heartbeat_lost {
        return Some(FaultCause::HeartbeatLost { node: drive.node });
    }
    match (drive.statusword, drive.state) {
        // A drive fault clears with the reset edge the network sends; it is "present" only
        // when the drive also stopped talking (no recent feedback).
        (Some(statusword), Some(State::Fault | State::FaultReactionActive))
            if !drive.has_feedback =>
        {
            Some(FaultCause::DriveFault {
                node: drive.node,
                statusword,
            })
        }
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::PowerState::{Disabled, Enabled, Enabling, Fault};
    use super::*;
    use crate::canopen::emcy::Emcy;
    use crate::canopen::nmt::NmtState;

    const ALL_POWER: [PowerState; 4] = [Disabled, Enabling, Enabled, Fault];

    fn emcy(code: u16) -> DriveEvent {
        DriveEvent::Emcy {
            node: 3,
            emcy: Emcy {
                code,
                register: 0x81,
                vendor: [0; 5],
            },
        }
    }

    /// The power states in which `observation` is a fault (and so a quick stop), and that the
    /// cause is the same in each.
    fn faults_in(observation: Observation) -> (Vec<PowerState>, Option<FaultCause>) {
        let mut causes = ALL_POWER
            .into_iter()
            .filter_map(|p| fault(observation, p).map(|c| (p, c)));
        let first = causes.next();
        let mut powers: Vec<_> = first.iter().map(|(p, _)| *p).collect();
        for (p, c) in causes {
            assert_eq!(Some(c), first.map(|f| f.1), "{observation:?} in {p:?}");
            powers.push(p);
        }
        (powers, first.map(|f| f.1))
    }

    fn drive(event: DriveEvent) -> Observation {
        Observation::Drive(event)
    }

    #[test]
    fn an_emcy_is_a_fault_while_enabling_or_enabled_except_error_reset() {
        let (powers, cause) = faults_in(drive(emcy(0x8611)));
        assert_eq!(powers, [Enabling, Enabled]);
        assert_eq!(
            cause,
            Some(FaultCause::Emcy {
                node: 3,
                code: 0x8611,
                register: 0x81,
                name: crate::canopen::emcy::error_code_name(0x8611),
            })
        );
        assert_eq!(faults_in(drive(emcy(0x0000))), (vec![], None));
    }

    #[test]
    fn a_drive_in_fault_is_a_fault() {
        let event = DriveEvent::Fault {
            node: 4,
            state: State::Fault,
            statusword: 0x0218,
        };
        let (powers, cause) = faults_in(drive(event));
        assert_eq!(powers, [Enabling, Enabled]);
        assert_eq!(
            cause,
            Some(FaultCause::DriveFault {
                node: 4,
                statusword: 0x0218
            })
        );
    }

    #[test]
    fn a_lost_heartbeat_is_a_fault() {
        let event = DriveEvent::HeartbeatLost {
            node: 5,
            last_state: Some(NmtState::Operational),
            silent_for: Duration::from_millis(300),
        };
        assert_eq!(
            faults_in(drive(event)),
            (
                vec![Enabling, Enabled],
                Some(FaultCause::HeartbeatLost { node: 5 })
            )
        );
    }

    #[test]
    fn a_drive_following_error_is_a_fault() {
        let event = DriveEvent::FollowingError {
            node: 2,
            actual_position: 0,
            target_position: 10_000,
        };
        assert_eq!(
            faults_in(drive(event)),
            (
                vec![Enabling, Enabled],
                Some(FaultCause::DriveFollowingError { node: 2 })
            )
        );
    }

    #[test]
    fn a_failed_transition_is_a_fault_naming_the_states() {
        let event = DriveEvent::TransitionFailed {
            node: 1,
            stuck_in: Some(State::SwitchOnDisabled),
            target: State::OperationEnabled,
        };
        let (powers, cause) = faults_in(drive(event));
        assert_eq!(powers, [Enabling, Enabled]);
        assert_eq!(
            cause.unwrap().to_string(),
            "node 1: could not reach operation enabled (stuck in switch on disabled)"
        );
        let silent = DriveEvent::TransitionFailed {
            node: 1,
            stuck_in: None,
            target: State::OperationEnabled,
        };
        assert_eq!(
            drive_event(silent).unwrap().to_string(),
            "node 1: could not reach operation enabled (stuck in no statusword)"
        );
    }

    #[test]
    fn an_error_frame_is_a_fault_other_bus_reports_are_not() {
        let bus = |kind| drive(DriveEvent::Bus { kind });
        assert_eq!(
            faults_in(bus(ErrorKind::BusFault)),
            (
                vec![Enabling, Enabled],
                Some(FaultCause::Bus("controller error report (error frame)"))
            )
        );
        for kind in [
            ErrorKind::FramesLost,
            ErrorKind::TxBusy,
            ErrorKind::Malformed,
        ] {
            assert_eq!(faults_in(bus(kind)), (vec![], None), "{kind:?}");
        }
    }

    #[test]
    fn a_rebooted_drive_is_a_fault() {
        let (powers, cause) = faults_in(drive(DriveEvent::UnexpectedBootUp { node: 6 }));
        assert_eq!(powers, [Enabling, Enabled]);
        assert_eq!(
            cause.unwrap().to_string(),
            "node 6: drive left operation enabled (now rebooted)"
        );
    }

    #[test]
    fn recoveries_and_reports_are_not_faults() {
        for event in [
            DriveEvent::FaultCleared {
                node: 1,
                state: State::SwitchOnDisabled,
            },
            DriveEvent::HeartbeatResumed {
                node: 1,
                state: NmtState::Operational,
            },
            DriveEvent::NmtStateChanged {
                node: 1,
                from: Some(NmtState::Operational),
                to: NmtState::PreOperational,
            },
            DriveEvent::Malformed {
                node: 1,
                cob_id: 0x181,
            },
        ] {
            assert_eq!(faults_in(drive(event)), (vec![], None), "{event:?}");
        }
    }

    #[test]
    fn leaving_operation_enabled_while_driving_is_a_fault() {
        for state in State::ALL {
            let (powers, cause) = faults_in(Observation::DriveState { node: 2, state });
            if state == State::OperationEnabled {
                assert_eq!((powers, cause), (vec![], None));
            } else {
                // Not while enabling: the drives pass through these states on the way.
                assert_eq!(powers, [Enabled], "{state:?}");
                assert_eq!(cause, Some(FaultCause::DriveDisabled { node: 2, state }));
            }
        }
        let cause = fault(
            Observation::DriveState {
                node: 2,
                state: State::QuickStopActive,
            },
            Enabled,
        );
        assert_eq!(
            cause.unwrap().to_string(),
            "node 2: drive left operation enabled (now quick stop active)"
        );
    }

    #[test]
    fn a_stall_beyond_the_limit_is_a_fault_in_any_power_state() {
        let stall = |ms: u64| Observation::Stall {
            lateness_ns: ms * 1_000_000,
            periods: ms / 2,
            limit_ms: 100.0,
        };
        assert_eq!(faults_in(stall(100)), (vec![], None), "at the limit");
        let (powers, cause) = faults_in(stall(101));
        assert_eq!(powers, [Disabled, Enabling, Enabled]);
        assert_eq!(
            cause,
            Some(FaultCause::Stall {
                lateness_ns: 101_000_000,
                periods: 50,
                limit_ms: 100.0
            })
        );
    }

    #[test]
    fn overruns_at_the_limit_are_a_fault_in_any_power_state() {
        let overruns = |count| Observation::Overruns { count, limit: 10 };
        assert_eq!(faults_in(overruns(9)), (vec![], None));
        assert_eq!(
            faults_in(overruns(10)),
            (
                vec![Disabled, Enabling, Enabled],
                Some(FaultCause::Overruns { count: 10 })
            )
        );
    }

    #[test]
    fn a_failed_bus_exchange_is_a_fault_in_any_power_state() {
        assert_eq!(
            faults_in(Observation::BusFailure { action: "send" }),
            (
                vec![Disabled, Enabling, Enabled],
                Some(FaultCause::Bus("send"))
            )
        );
    }

    #[test]
    fn stage_travel_branch_jumps_and_the_measured_shape_fault_only_while_driving() {
        for (observation, cause) in [
            (
                Observation::OutsideStageTravel {
                    joint: 4,
                    value: 9.5,
                },
                FaultCause::StageTravel {
                    joint: 4,
                    value: 9.5,
                },
            ),
            (
                Observation::BranchJump { jump_mm: 3.0 },
                FaultCause::BranchJump { jump_mm: 3.0 },
            ),
            (Observation::MeasuredShapeFailed, FaultCause::MeasuredShape),
        ] {
            assert_eq!(
                faults_in(observation),
                (vec![Enabled], Some(cause)),
                "{observation:?}"
            );
        }
    }

    #[test]
    fn an_enable_past_its_deadline_is_a_fault() {
        assert_eq!(
            faults_in(Observation::EnableDeadlinePassed),
            (vec![Enabling], Some(FaultCause::EnableTimeout))
        );
    }

    #[test]
    fn a_reset_waits_for_lost_heartbeats_and_silent_faulted_drives() {
        let ok = DriveCondition {
            node: 3,
            heartbeat_lost: false,
            statusword: Some(0x0237),
            state: Some(State::OperationEnabled),
            has_feedback: true,
        };
        assert_eq!(still_present(ok), None);
        assert_eq!(
            still_present(DriveCondition {
                heartbeat_lost: true,
                ..ok
            }),
            Some(FaultCause::HeartbeatLost { node: 3 })
        );
        for state in [State::Fault, State::FaultReactionActive] {
            let faulted = DriveCondition {
                statusword: Some(0x0218),
                state: Some(state),
                ..ok
            };
            // Still talking: the reset edge clears it.
            assert_eq!(still_present(faulted), None);
            assert_eq!(
                still_present(DriveCondition {
                    has_feedback: false,
                    ..faulted
                }),
                Some(FaultCause::DriveFault {
                    node: 3,
                    statusword: 0x0218
                })
            );
        }
    }
}
