//! Statusword (0x6041) decoding, controlword (0x6040) commands, and the master-side path from
//! any state toward a target state.

use std::fmt;

/// The eight states of the CiA 402 power state machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum State {
    NotReadyToSwitchOn,
    SwitchOnDisabled,
    ReadyToSwitchOn,
    SwitchedOn,
    OperationEnabled,
    QuickStopActive,
    FaultReactionActive,
    Fault,
}

impl State {
    /// Every state, in the order of the statusword table.
    pub const ALL: [State; 8] = [
        State::NotReadyToSwitchOn,
        State::SwitchOnDisabled,
        State::ReadyToSwitchOn,
        State::SwitchedOn,
        State::OperationEnabled,
        State::QuickStopActive,
        State::FaultReactionActive,
        State::Fault,
    ];

    /// The (mask, value) pair that identifies this state in a statusword.
    pub const fn mask_value(self) -> (u16, u16) {
        match self {
            State::NotReadyToSwitchOn => (0x4F, 0x00),
            State::SwitchOnDisabled => (0x4F, 0x40),
            State::ReadyToSwitchOn => (0x6F, 0x21),
            State::SwitchedOn => (0x6F, 0x23),
            State::OperationEnabled => (0x6F, 0x27),
            State::QuickStopActive => (0x6F, 0x07),
            State::FaultReactionActive => (0x4F, 0x0F),
            State::Fault => (0x4F, 0x08),
        }
    }

    /// Decode the state bits of a statusword; `None` for a reserved combination.
    pub fn from_statusword(statusword: u16) -> Option<State> {
        State::ALL.into_iter().find(|s| {
            let (mask, value) = s.mask_value();
            statusword & mask == value
        })
    }

    /// The state bits a drive reports in this state (bit 4 "voltage enabled" set when powered).
    pub const fn statusword_bits(self) -> u16 {
        let (_, value) = self.mask_value();
        match self {
            State::ReadyToSwitchOn
            | State::SwitchedOn
            | State::OperationEnabled
            | State::QuickStopActive
            | State::FaultReactionActive => value | Statusword::VOLTAGE_ENABLED,
            _ => value,
        }
    }

    /// A fault state (fault reaction active or fault).
    pub const fn is_fault(self) -> bool {
        matches!(self, State::FaultReactionActive | State::Fault)
    }

    /// Human-readable name, as in the standard.
    pub const fn name(self) -> &'static str {
        match self {
            State::NotReadyToSwitchOn => "not ready to switch on",
            State::SwitchOnDisabled => "switch on disabled",
            State::ReadyToSwitchOn => "ready to switch on",
            State::SwitchedOn => "switched on",
            State::OperationEnabled => "operation enabled",
            State::QuickStopActive => "quick stop active",
            State::FaultReactionActive => "fault reaction active",
            State::Fault => "fault",
        }
    }

    /// What the master should do next to move a drive from `self` toward `target`.
    ///
    /// `previous` is the controlword last sent: it matters for fault reset, which acts on a rising
    /// edge of bit 7, so the master first sends 0x0000 and then 0x0080.
    pub fn next_toward(self, target: State, previous: Controlword) -> Next {
        use State::*;
        if self == target {
            return Next::Reached;
        }
        let cmd = match (self, target) {
            // Nothing a controlword can do: the drive moves on by itself.
            (NotReadyToSwitchOn, _) | (FaultReactionActive, _) => {
                return Next::Wait(Controlword(Command::DisableVoltage.bits()))
            }
            (_, NotReadyToSwitchOn) | (_, FaultReactionActive) | (_, Fault) => {
                return Next::Unreachable
            }
            (Fault, _) => {
                return if previous.0 == 0 {
                    Next::Send(Controlword(Command::FaultReset.bits()))
                } else {
                    Next::Send(Controlword(0))
                };
            }
            // Quick stop is only entered from operation enabled.
            (OperationEnabled, QuickStopActive) => Command::QuickStop,
            (_, QuickStopActive) => return Next::Unreachable,
            // Leaving quick stop goes through switch on disabled (transition 12).
            (QuickStopActive, _) => Command::DisableVoltage,
            (_, SwitchOnDisabled) => Command::DisableVoltage,
            (SwitchOnDisabled, _) => Command::Shutdown,
            (ReadyToSwitchOn, SwitchedOn | OperationEnabled) => Command::SwitchOn,
            (SwitchedOn, OperationEnabled) => Command::EnableOperation,
            (SwitchedOn, ReadyToSwitchOn) => Command::Shutdown,
            (OperationEnabled, SwitchedOn) => Command::DisableOperation,
            (OperationEnabled, ReadyToSwitchOn) => Command::Shutdown,
            // Every (from, to) pair with from == to was answered above.
            (ReadyToSwitchOn, ReadyToSwitchOn)
            | (SwitchedOn, SwitchedOn)
            | (OperationEnabled, OperationEnabled) => return Next::Reached,
        };
        Next::Send(Controlword(cmd.bits()))
    }
}

impl fmt::Display for State {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The master's next step toward a target state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Next {
    /// The drive is in the target state.
    Reached,
    /// Send this controlword.
    Send(Controlword),
    /// The drive is in a transient state; keep sending this (neutral) controlword and wait.
    Wait(Controlword),
    /// No controlword leads there from the current state.
    Unreachable,
}

/// A decoded statusword (0x6041).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Statusword(pub u16);

impl Statusword {
    pub const READY_TO_SWITCH_ON: u16 = 1 << 0;
    pub const SWITCHED_ON: u16 = 1 << 1;
    pub const OPERATION_ENABLED: u16 = 1 << 2;
    pub const FAULT: u16 = 1 << 3;
    pub const VOLTAGE_ENABLED: u16 = 1 << 4;
    /// Active low: cleared while a quick stop is active.
    pub const QUICK_STOP: u16 = 1 << 5;
    pub const SWITCH_ON_DISABLED: u16 = 1 << 6;
    pub const WARNING: u16 = 1 << 7;
    pub const REMOTE: u16 = 1 << 9;
    pub const TARGET_REACHED: u16 = 1 << 10;
    pub const INTERNAL_LIMIT: u16 = 1 << 11;
    /// Mode-specific bit 12: homing attained (homing), set-point acknowledge (profile
    /// position), drive follows the target (CSP).
    pub const OMS12: u16 = 1 << 12;
    /// Mode-specific bit 13: homing error (homing), following error (profile position, CSP).
    pub const OMS13: u16 = 1 << 13;

    pub fn state(self) -> Option<State> {
        State::from_statusword(self.0)
    }
    pub fn bit(self, mask: u16) -> bool {
        self.0 & mask != 0
    }
    pub fn remote(self) -> bool {
        self.bit(Self::REMOTE)
    }
    pub fn target_reached(self) -> bool {
        self.bit(Self::TARGET_REACHED)
    }
    pub fn warning(self) -> bool {
        self.bit(Self::WARNING)
    }
    pub fn internal_limit(self) -> bool {
        self.bit(Self::INTERNAL_LIMIT)
    }
    /// Homing mode: homing attained (bit 12).
    pub fn homing_attained(self) -> bool {
        self.bit(Self::OMS12)
    }
    /// Homing mode: homing error (bit 13).
    pub fn homing_error(self) -> bool {
        self.bit(Self::OMS13)
    }
    /// CSP: the drive follows the target position (bit 12).
    pub fn following_target(self) -> bool {
        self.bit(Self::OMS12)
    }
    /// CSP and profile position: following error (bit 13).
    pub fn following_error(self) -> bool {
        self.bit(Self::OMS13)
    }
}

/// The device-control commands of the controlword (bits 0-3 and 7).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Command {
    Shutdown,
    SwitchOn,
    EnableOperation,
    DisableOperation,
    DisableVoltage,
    QuickStop,
    FaultReset,
}

impl Command {
    /// The controlword bits this command sets (mode-specific bits are zero).
    pub const fn bits(self) -> u16 {
        match self {
            Command::Shutdown => 0x06,
            Command::SwitchOn => 0x07,
            Command::EnableOperation => 0x0F,
            Command::DisableOperation => 0x07,
            Command::DisableVoltage => 0x00,
            Command::QuickStop => 0x02,
            Command::FaultReset => 0x80,
        }
    }

    /// Decode the command bits of a controlword, as a drive does (CiA 402 table of device
    /// control commands). Fault reset (bit 7) is reported as such; the device acts on its rising
    /// edge only. `DisableOperation` and `SwitchOn` share a bit pattern: the pattern decodes as
    /// `SwitchOn`, and the device treats it as disable operation in operation enabled.
    pub const fn decode(controlword: u16) -> Command {
        if controlword & 0x80 != 0 {
            Command::FaultReset
        } else if controlword & 0x02 == 0 {
            Command::DisableVoltage
        } else if controlword & 0x04 == 0 {
            Command::QuickStop
        } else if controlword & 0x01 == 0 {
            Command::Shutdown
        } else if controlword & 0x08 == 0 {
            Command::SwitchOn
        } else {
            Command::EnableOperation
        }
    }
}

/// A controlword (0x6040): command bits plus operation-mode-specific bits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash)]
pub struct Controlword(pub u16);

impl Controlword {
    /// Homing: start homing. Profile position: new set-point.
    pub const OMS4: u16 = 1 << 4;
    /// Profile position: change set immediately.
    pub const OMS5: u16 = 1 << 5;
    /// Profile position: absolute (0) / relative (1).
    pub const OMS6: u16 = 1 << 6;
    pub const FAULT_RESET: u16 = 1 << 7;
    pub const HALT: u16 = 1 << 8;

    pub const fn from_command(cmd: Command) -> Controlword {
        Controlword(cmd.bits())
    }
    pub const fn command(self) -> Command {
        Command::decode(self.0)
    }
    /// This controlword with `bits` set as well.
    pub const fn with(self, bits: u16) -> Controlword {
        Controlword(self.0 | bits)
    }
    pub const fn has(self, bits: u16) -> bool {
        self.0 & bits == bits
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_state_round_trips_through_its_statusword_bits() {
        for s in State::ALL {
            let sw = s.statusword_bits() | Statusword::REMOTE | Statusword::TARGET_REACHED;
            assert_eq!(State::from_statusword(sw), Some(s), "{s}");
        }
    }

    #[test]
    fn statusword_table_values_decode() {
        assert_eq!(
            State::from_statusword(0x0250),
            Some(State::SwitchOnDisabled)
        );
        assert_eq!(State::from_statusword(0x0231), Some(State::ReadyToSwitchOn));
        assert_eq!(State::from_statusword(0x0233), Some(State::SwitchedOn));
        assert_eq!(
            State::from_statusword(0x1637),
            Some(State::OperationEnabled)
        );
        assert_eq!(State::from_statusword(0x0217), Some(State::QuickStopActive));
        assert_eq!(
            State::from_statusword(0x021F),
            Some(State::FaultReactionActive)
        );
        assert_eq!(State::from_statusword(0x0208), Some(State::Fault));
        assert_eq!(
            State::from_statusword(0x0000),
            Some(State::NotReadyToSwitchOn)
        );
        // Bit 0 alone with quick stop cleared is a reserved combination.
        assert_eq!(State::from_statusword(0x0001), None);
    }

    #[test]
    fn path_from_switch_on_disabled_to_operation_enabled() {
        let mut s = State::SwitchOnDisabled;
        let mut sent = vec![];
        let mut prev = Controlword(0);
        // Simulate an ideal drive: each command moves one step.
        for _ in 0..5 {
            match s.next_toward(State::OperationEnabled, prev) {
                Next::Reached => break,
                Next::Send(cw) => {
                    sent.push(cw.0);
                    prev = cw;
                    s = match cw.command() {
                        Command::Shutdown => State::ReadyToSwitchOn,
                        Command::SwitchOn => State::SwitchedOn,
                        Command::EnableOperation => State::OperationEnabled,
                        c => panic!("unexpected {c:?}"),
                    };
                }
                other => panic!("unexpected {other:?}"),
            }
        }
        assert_eq!(sent, vec![0x06, 0x07, 0x0F]);
        assert_eq!(s, State::OperationEnabled);
    }

    #[test]
    fn fault_reset_sends_zero_then_bit7() {
        let n = State::Fault.next_toward(State::OperationEnabled, Controlword(0x0F));
        assert_eq!(n, Next::Send(Controlword(0x00)));
        let n = State::Fault.next_toward(State::OperationEnabled, Controlword(0x00));
        assert_eq!(n, Next::Send(Controlword(0x80)));
        let n = State::Fault.next_toward(State::SwitchOnDisabled, Controlword(0x80));
        assert_eq!(n, Next::Send(Controlword(0x00)));
    }

    #[test]
    fn quick_stop_only_from_operation_enabled() {
        assert_eq!(
            State::OperationEnabled.next_toward(State::QuickStopActive, Controlword(0x0F)),
            Next::Send(Controlword(0x02))
        );
        assert_eq!(
            State::SwitchedOn.next_toward(State::QuickStopActive, Controlword(0x07)),
            Next::Unreachable
        );
        assert_eq!(
            State::QuickStopActive.next_toward(State::OperationEnabled, Controlword(0x02)),
            Next::Send(Controlword(0x00))
        );
    }

    #[test]
    fn transient_states_wait() {
        assert!(matches!(
            State::FaultReactionActive.next_toward(State::OperationEnabled, Controlword(0)),
            Next::Wait(_)
        ));
        assert_eq!(
            State::OperationEnabled.next_toward(State::Fault, Controlword(0x0F)),
            Next::Unreachable
        );
    }

    #[test]
    fn command_decoding_matches_the_table() {
        assert_eq!(Command::decode(0x06), Command::Shutdown);
        assert_eq!(Command::decode(0x07), Command::SwitchOn);
        assert_eq!(Command::decode(0x0F), Command::EnableOperation);
        assert_eq!(Command::decode(0x00), Command::DisableVoltage);
        assert_eq!(Command::decode(0x0D), Command::DisableVoltage);
        assert_eq!(Command::decode(0x02), Command::QuickStop);
        assert_eq!(Command::decode(0x0B), Command::QuickStop);
        assert_eq!(Command::decode(0x8F), Command::FaultReset);
        // Mode bits do not change the command.
        assert_eq!(Command::decode(0x001F), Command::EnableOperation);
        assert_eq!(Command::decode(0x010F), Command::EnableOperation);
    }
}
