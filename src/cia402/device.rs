//! Device side of the CiA 402 state machine: how a drive reacts to controlwords and to its own
//! events (power-up, a fault, a quick stop that has come to rest). Used by the simulator.

use super::state::{Command, Controlword, State};

/// The power state machine of one drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeviceStateMachine {
    state: State,
    last_controlword: u16,
}

impl Default for DeviceStateMachine {
    fn default() -> Self {
        DeviceStateMachine::new()
    }
}

impl DeviceStateMachine {
    /// A drive that has just been powered: not ready to switch on.
    pub const fn new() -> DeviceStateMachine {
        DeviceStateMachine {
            state: State::NotReadyToSwitchOn,
            last_controlword: 0,
        }
    }

    pub const fn state(&self) -> State {
        self.state
    }

    /// Whether the power stage is enabled (the motor holds or follows a position).
    pub const fn is_enabled(&self) -> bool {
        matches!(
            self.state,
            State::OperationEnabled | State::QuickStopActive | State::FaultReactionActive
        )
    }

    /// Transition 1: self-test done, the drive becomes switch on disabled.
    pub fn self_test_done(&mut self) {
        if self.state == State::NotReadyToSwitchOn {
            self.state = State::SwitchOnDisabled;
        }
    }

    /// React to a controlword; returns the new state when the state changed.
    pub fn on_controlword(&mut self, controlword: u16) -> Option<State> {
        use State::*;
        let rising_reset =
            controlword & Controlword::FAULT_RESET != 0 && self.last_controlword & 0x80 == 0;
        self.last_controlword = controlword;
        let cmd = Command::decode(controlword);
        let next = match (self.state, cmd) {
            (Fault, Command::FaultReset) if rising_reset => SwitchOnDisabled,
            (Fault, _) | (FaultReactionActive, _) | (NotReadyToSwitchOn, _) => return None,
            // Fault reset outside fault: no device-control effect.
            (_, Command::FaultReset) => return None,
            (SwitchOnDisabled, Command::Shutdown) => ReadyToSwitchOn,
            (ReadyToSwitchOn, Command::SwitchOn) => SwitchedOn,
            // Transitions 3 and 4 in one go, as most drives allow.
            (ReadyToSwitchOn, Command::EnableOperation) => OperationEnabled,
            (SwitchedOn, Command::EnableOperation) => OperationEnabled,
            (SwitchedOn, Command::Shutdown) => ReadyToSwitchOn,
            (OperationEnabled, Command::SwitchOn | Command::DisableOperation) => SwitchedOn,
            (OperationEnabled, Command::Shutdown) => ReadyToSwitchOn,
            (OperationEnabled, Command::QuickStop) => QuickStopActive,
            (QuickStopActive, Command::EnableOperation) => OperationEnabled,
            (
                ReadyToSwitchOn | SwitchedOn | OperationEnabled | QuickStopActive,
                Command::DisableVoltage,
            ) => SwitchOnDisabled,
            (ReadyToSwitchOn | SwitchedOn, Command::QuickStop) => SwitchOnDisabled,
            _ => return None,
        };
        if next == self.state {
            return None;
        }
        self.state = next;
        Some(next)
    }

    /// Transition 13: a fault was detected; the drive starts its fault reaction.
    /// Returns false when already in a fault state.
    pub fn fault(&mut self) -> bool {
        if self.state.is_fault() {
            return false;
        }
        self.state = State::FaultReactionActive;
        true
    }

    /// Transition 14: the fault reaction is over (the motor is stopped and disabled).
    pub fn fault_reaction_done(&mut self) {
        if self.state == State::FaultReactionActive {
            self.state = State::Fault;
        }
    }

    /// Transition 12: a quick stop has brought the motor to rest.
    pub fn quick_stop_done(&mut self) {
        if self.state == State::QuickStopActive {
            self.state = State::SwitchOnDisabled;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn enabled() -> DeviceStateMachine {
        let mut d = DeviceStateMachine::new();
        d.self_test_done();
        d.on_controlword(0x06);
        d.on_controlword(0x07);
        d.on_controlword(0x0F);
        assert_eq!(d.state(), State::OperationEnabled);
        d
    }

    #[test]
    fn no_controlword_acts_before_self_test() {
        let mut d = DeviceStateMachine::new();
        assert_eq!(d.on_controlword(0x06), None);
        assert_eq!(d.state(), State::NotReadyToSwitchOn);
    }

    #[test]
    fn full_path_and_back() {
        let mut d = enabled();
        assert_eq!(d.on_controlword(0x07), Some(State::SwitchedOn));
        assert_eq!(d.on_controlword(0x06), Some(State::ReadyToSwitchOn));
        assert_eq!(d.on_controlword(0x00), Some(State::SwitchOnDisabled));
    }

    #[test]
    fn skipping_a_step_is_refused() {
        let mut d = DeviceStateMachine::new();
        d.self_test_done();
        assert_eq!(d.on_controlword(0x0F), None);
        assert_eq!(d.on_controlword(0x07), None);
        assert_eq!(d.state(), State::SwitchOnDisabled);
    }

    #[test]
    fn fault_reset_needs_a_rising_edge() {
        let mut d = enabled();
        assert!(d.fault());
        assert!(!d.fault());
        d.fault_reaction_done();
        assert_eq!(d.state(), State::Fault);
        // 0x80 held from before the fault: first 0x80 after a 0x80 is not an edge.
        d.last_controlword = 0x80;
        assert_eq!(d.on_controlword(0x80), None);
        assert_eq!(d.on_controlword(0x00), None);
        assert_eq!(d.on_controlword(0x80), Some(State::SwitchOnDisabled));
    }

    #[test]
    fn quick_stop_then_rest_gives_switch_on_disabled() {
        let mut d = enabled();
        assert_eq!(d.on_controlword(0x02), Some(State::QuickStopActive));
        assert!(d.is_enabled());
        d.quick_stop_done();
        assert_eq!(d.state(), State::SwitchOnDisabled);
    }
}
