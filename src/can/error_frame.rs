//! CAN controller error reports ("error frames"), decoded from Linux's `can/error.h` layout.
//!
//! SocketCAN delivers them as frames with `CAN_ERR_FLAG` set: the class in the id bits, details
//! in the 8 data bytes. The same layout is used by python-can (`is_error_frame`) and by the
//! in-process bus for fault injection, so every backend reports faults the same way.

use std::fmt;

/// Error class bits (the id of an error frame), from `linux/can/error.h`.
pub mod class {
    pub const TX_TIMEOUT: u32 = 0x001;
    pub const LOST_ARBITRATION: u32 = 0x002;
    pub const CONTROLLER: u32 = 0x004;
    pub const PROTOCOL: u32 = 0x008;
    pub const TRANSCEIVER: u32 = 0x010;
    pub const NO_ACK: u32 = 0x020;
    pub const BUS_OFF: u32 = 0x040;
    pub const BUS_ERROR: u32 = 0x080;
    pub const RESTARTED: u32 = 0x100;
    pub const COUNTERS: u32 = 0x200;
    /// Every class bit defined above.
    pub const ALL: u32 = 0x3FF;
}

/// Controller status bits (data byte 1 when [`class::CONTROLLER`] is set).
pub mod controller {
    pub const RX_OVERFLOW: u8 = 0x01;
    pub const TX_OVERFLOW: u8 = 0x02;
    pub const RX_WARNING: u8 = 0x04;
    pub const TX_WARNING: u8 = 0x08;
    pub const RX_PASSIVE: u8 = 0x10;
    pub const TX_PASSIVE: u8 = 0x20;
    pub const ACTIVE: u8 = 0x40;
}

/// The controller's fault confinement state implied by an error report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum ControllerState {
    /// Normal operation (also reported after recovering from warning or passive).
    ErrorActive,
    /// An error counter passed 96.
    ErrorWarning,
    /// An error counter passed 127: the node may no longer signal errors actively.
    ErrorPassive,
    /// Transmit errors passed 255: the controller has left the bus.
    BusOff,
}

impl fmt::Display for ControllerState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ControllerState::ErrorActive => "error-active",
            ControllerState::ErrorWarning => "error-warning",
            ControllerState::ErrorPassive => "error-passive",
            ControllerState::BusOff => "bus-off",
        })
    }
}

/// One error report: class bits and the 8 detail bytes. `Copy`, no allocation.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct ErrorFrame {
    class: u32,
    data: [u8; 8],
}

impl ErrorFrame {
    /// From the raw id (without `CAN_ERR_FLAG`; unknown bits are kept) and detail bytes.
    pub fn new(class: u32, data: [u8; 8]) -> ErrorFrame {
        ErrorFrame {
            class: class & 0x1FFF_FFFF,
            data,
        }
    }

    /// A bus-off report, as a controller sends it (used for fault injection).
    pub fn bus_off() -> ErrorFrame {
        ErrorFrame::new(class::BUS_OFF, [0; 8])
    }

    /// An error-passive report for both directions with the given counters.
    pub fn error_passive(tx_errors: u8, rx_errors: u8) -> ErrorFrame {
        let mut data = [0; 8];
        data[1] = controller::RX_PASSIVE | controller::TX_PASSIVE;
        data[6] = tx_errors;
        data[7] = rx_errors;
        ErrorFrame::new(class::CONTROLLER | class::COUNTERS, data)
    }

    pub fn class(&self) -> u32 {
        self.class
    }

    pub fn data(&self) -> &[u8; 8] {
        &self.data
    }

    pub fn is_bus_off(&self) -> bool {
        self.class & class::BUS_OFF != 0
    }

    pub fn is_error_passive(&self) -> bool {
        self.class & class::CONTROLLER != 0
            && self.data[1] & (controller::RX_PASSIVE | controller::TX_PASSIVE) != 0
    }

    pub fn is_warning(&self) -> bool {
        self.class & class::CONTROLLER != 0
            && self.data[1] & (controller::RX_WARNING | controller::TX_WARNING) != 0
    }

    /// No acknowledgement on transmission: typically no other node is powered or connected.
    pub fn is_no_ack(&self) -> bool {
        self.class & class::NO_ACK != 0
    }

    /// The worst controller state this report implies, if it implies one.
    pub fn state(&self) -> Option<ControllerState> {
        if self.is_bus_off() {
            Some(ControllerState::BusOff)
        } else if self.is_error_passive() {
            Some(ControllerState::ErrorPassive)
        } else if self.is_warning() {
            Some(ControllerState::ErrorWarning)
        } else if self.class & class::RESTARTED != 0
            || (self.class & class::CONTROLLER != 0 && self.data[1] & controller::ACTIVE != 0)
        {
            Some(ControllerState::ErrorActive)
        } else {
            None
        }
    }

    /// Transmit and receive error counters, when the report carries them.
    pub fn counters(&self) -> Option<(u8, u8)> {
        (self.class & class::COUNTERS != 0).then_some((self.data[6], self.data[7]))
    }
}

impl fmt::Display for ErrorFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        const NAMES: [(u32, &str); 10] = [
            (class::BUS_OFF, "bus-off"),
            (class::CONTROLLER, "controller problem"),
            (class::NO_ACK, "no acknowledgement"),
            (class::PROTOCOL, "protocol violation"),
            (class::TRANSCEIVER, "transceiver fault"),
            (class::LOST_ARBITRATION, "lost arbitration"),
            (class::TX_TIMEOUT, "transmit timeout"),
            (class::BUS_ERROR, "bus error"),
            (class::RESTARTED, "controller restarted"),
            (class::COUNTERS, "error counters"),
        ];
        let mut first = true;
        let mut sep = |f: &mut fmt::Formatter<'_>| {
            let s = if first { "" } else { ", " };
            first = false;
            f.write_str(s)
        };
        for (bit, name) in NAMES {
            if self.class & bit != 0 {
                sep(f)?;
                f.write_str(name)?;
            }
        }
        if self.class & class::CONTROLLER != 0 {
            const CTRL: [(u8, &str); 7] = [
                (controller::RX_OVERFLOW, "rx overflow"),
                (controller::TX_OVERFLOW, "tx overflow"),
                (controller::RX_WARNING, "rx warning"),
                (controller::TX_WARNING, "tx warning"),
                (controller::RX_PASSIVE, "rx error-passive"),
                (controller::TX_PASSIVE, "tx error-passive"),
                (controller::ACTIVE, "back to error-active"),
            ];
            for (bit, name) in CTRL {
                if self.data[1] & bit != 0 {
                    sep(f)?;
                    f.write_str(name)?;
                }
            }
        }
        if let Some((tx, rx)) = self.counters() {
            sep(f)?;
            write!(f, "tx errors {tx}, rx errors {rx}")?;
        }
        if first {
            write!(f, "unknown error class 0x{:X}", self.class)?;
        }
        Ok(())
    }
}

impl fmt::Debug for ErrorFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "ErrorFrame(0x{:03X}, {:02X?}: {self})",
            self.class, self.data
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decodes_bus_off_and_passive() {
        let off = ErrorFrame::bus_off();
        assert!(off.is_bus_off());
        assert_eq!(off.state(), Some(ControllerState::BusOff));
        assert_eq!(off.to_string(), "bus-off");

        let passive = ErrorFrame::error_passive(130, 5);
        assert!(passive.is_error_passive() && !passive.is_bus_off());
        assert_eq!(passive.state(), Some(ControllerState::ErrorPassive));
        assert_eq!(passive.counters(), Some((130, 5)));
        assert_eq!(
            passive.to_string(),
            "controller problem, error counters, rx error-passive, tx error-passive, tx errors 130, rx errors 5"
        );
    }

    #[test]
    fn decodes_other_classes() {
        let ack = ErrorFrame::new(class::NO_ACK | class::BUS_ERROR, [0; 8]);
        assert!(ack.is_no_ack());
        assert_eq!(ack.state(), None);
        let back = ErrorFrame::new(class::CONTROLLER, [0, controller::ACTIVE, 0, 0, 0, 0, 0, 0]);
        assert_eq!(back.state(), Some(ControllerState::ErrorActive));
        assert_eq!(
            ErrorFrame::new(0x1000, [0; 8]).to_string(),
            "unknown error class 0x1000"
        );
    }
}
