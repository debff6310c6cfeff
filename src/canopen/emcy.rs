//! EMCY (emergency) messages: `0x080 + node`, 8 bytes: error code (u16 LE), error register
//! (object 0x1001), 5 manufacturer-specific bytes. Code 0x0000 announces "error reset / no error".

use super::{cob, frame, node_of, FrameError, NodeId};
use crate::can::Frame;

/// Common emergency error codes (CiA 301 table 21 and CiA 402).
pub mod code {
    pub const NO_ERROR: u16 = 0x0000;
    pub const GENERIC: u16 = 0x1000;
    pub const CURRENT: u16 = 0x2000;
    pub const CONTINUOUS_OVER_CURRENT: u16 = 0x2310;
    pub const SHORT_CIRCUIT: u16 = 0x2320;
    pub const VOLTAGE: u16 = 0x3000;
    pub const DC_LINK_OVER_VOLTAGE: u16 = 0x3210;
    pub const DC_LINK_UNDER_VOLTAGE: u16 = 0x3220;
    pub const TEMPERATURE: u16 = 0x4000;
    pub const EXCESS_TEMPERATURE_DEVICE: u16 = 0x4210;
    pub const EXCESS_TEMPERATURE_DRIVE: u16 = 0x4310;
    pub const DEVICE_HARDWARE: u16 = 0x5000;
    pub const INTERLOCK: u16 = 0x5441;
    pub const SOFTWARE: u16 = 0x6000;
    pub const INTERNAL_SOFTWARE: u16 = 0x6100;
    pub const PARAMETER_ERROR: u16 = 0x6320;
    pub const SENSOR: u16 = 0x7300;
    pub const MONITORING: u16 = 0x8000;
    pub const COMMUNICATION: u16 = 0x8100;
    pub const CAN_OVERRUN: u16 = 0x8110;
    pub const CAN_ERROR_PASSIVE: u16 = 0x8120;
    pub const HEARTBEAT_ERROR: u16 = 0x8130;
    pub const RECOVERED_FROM_BUS_OFF: u16 = 0x8140;
    pub const CAN_ID_COLLISION: u16 = 0x8150;
    pub const PDO_LENGTH_ERROR: u16 = 0x8210;
    pub const PDO_LENGTH_EXCEEDED: u16 = 0x8220;
    pub const FOLLOWING_ERROR: u16 = 0x8611;
    pub const REFERENCE_LIMIT: u16 = 0x8612;
    pub const SOFTWARE_POSITION_LIMIT: u16 = 0xFF01;
    pub const EXTERNAL: u16 = 0x9000;
    pub const DEVICE_SPECIFIC: u16 = 0xFF00;
}

/// Error register (object 0x1001) bits.
pub mod register {
    pub const GENERIC: u8 = 0x01;
    pub const CURRENT: u8 = 0x02;
    pub const VOLTAGE: u8 = 0x04;
    pub const TEMPERATURE: u8 = 0x08;
    pub const COMMUNICATION: u8 = 0x10;
    pub const DEVICE_PROFILE: u8 = 0x20;
    pub const MANUFACTURER: u8 = 0x80;
}

/// A readable name for an emergency error code: the exact code when known, else its class.
pub fn error_code_name(code: u16) -> &'static str {
    match code {
        code::NO_ERROR => "no error / error reset",
        code::GENERIC => "generic error",
        code::CONTINUOUS_OVER_CURRENT => "continuous over-current",
        code::SHORT_CIRCUIT => "short circuit / earth leakage",
        code::DC_LINK_OVER_VOLTAGE => "DC link over-voltage",
        code::DC_LINK_UNDER_VOLTAGE => "DC link under-voltage",
        code::EXCESS_TEMPERATURE_DEVICE => "excess ambient / device temperature",
        code::EXCESS_TEMPERATURE_DRIVE => "excess drive temperature",
        code::INTERLOCK => "power stage interlock (enable input / safe torque off)",
        code::INTERNAL_SOFTWARE => "internal software error",
        code::PARAMETER_ERROR => "parameter error",
        code::SENSOR => "position sensor error",
        code::CAN_OVERRUN => "CAN overrun (objects lost)",
        code::CAN_ERROR_PASSIVE => "CAN in error-passive mode",
        code::HEARTBEAT_ERROR => "life guard or heartbeat error",
        code::RECOVERED_FROM_BUS_OFF => "recovered from bus-off",
        code::CAN_ID_COLLISION => "CAN-ID collision",
        code::PDO_LENGTH_ERROR => "PDO not processed due to length error",
        code::PDO_LENGTH_EXCEEDED => "PDO length exceeded",
        code::FOLLOWING_ERROR => "following error",
        code::REFERENCE_LIMIT => "reference limit",
        code::SOFTWARE_POSITION_LIMIT => "software position limit (device specific)",
        _ => match code >> 8 {
            0x10 => "generic error",
            0x20..=0x2F => "current error",
            0x30..=0x3F => "voltage error",
            0x40..=0x4F => "temperature error",
            0x50..=0x5F => "device hardware error",
            0x60..=0x6F => "device software error",
            0x70..=0x7F => "additional modules error",
            0x80 => "monitoring error",
            0x81 => "communication error",
            0x82 => "protocol error",
            0x83..=0x8F => "monitoring error",
            0x90..=0x9F => "external error",
            0xF0 => "additional functions error",
            0xFF => "device specific error",
            _ => "unknown error code",
        },
    }
}

/// One emergency message.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Emcy {
    /// Emergency error code.
    pub code: u16,
    /// Error register (object 0x1001) at the time of the error.
    pub register: u8,
    /// Manufacturer-specific error field.
    pub vendor: [u8; 5],
}

impl Emcy {
    /// An emergency with no vendor bytes.
    pub const fn new(code: u16, register: u8) -> Emcy {
        Emcy {
            code,
            register,
            vendor: [0; 5],
        }
    }

    /// The "error reset / no error" emergency a node sends when its errors are cleared.
    pub const fn reset() -> Emcy {
        Emcy::new(code::NO_ERROR, 0)
    }

    /// Whether this announces that the errors are gone.
    pub const fn is_reset(&self) -> bool {
        self.code == code::NO_ERROR
    }

    /// A readable name for the error code.
    pub fn name(&self) -> &'static str {
        error_code_name(self.code)
    }

    /// The frame `0x080 + node [code lo, code hi, register, vendor...]`.
    pub fn encode(&self, node: NodeId) -> Frame {
        let [lo, hi] = self.code.to_le_bytes();
        let v = self.vendor;
        frame(
            cob::EMCY + node.get() as u16,
            &[lo, hi, self.register, v[0], v[1], v[2], v[3], v[4]],
        )
    }

    /// Decode an EMCY frame into its node and contents.
    pub fn decode(f: &Frame) -> Result<(NodeId, Emcy), FrameError> {
        let node = node_of(f.id(), cob::EMCY).ok_or(FrameError::WrongCobId {
            service: "EMCY",
            id: f.id(),
        })?;
        let &[lo, hi, register, v0, v1, v2, v3, v4] = f.data() else {
            return Err(FrameError::WrongLength {
                service: "EMCY",
                id: f.id(),
                expected: "8",
                actual: f.len(),
            });
        };
        Ok((
            node,
            Emcy {
                code: u16::from_le_bytes([lo, hi]),
                register,
                vendor: [v0, v1, v2, v3, v4],
            },
        ))
    }
}

impl std::fmt::Display for Emcy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "EMCY 0x{:04X} ({}), error register 0x{:02X}",
            self.code,
            self.name(),
            self.register
        )
    }
}
