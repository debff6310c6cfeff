//! SDO abort codes (CiA 301 table 22), decoded into readable descriptions.

/// An SDO abort code as carried in bytes 4-7 of an abort frame.
///
/// A newtype rather than an enum: vendors send codes outside the standard table, and those must
/// round-trip unchanged.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct AbortCode(pub u32);

impl AbortCode {
    pub const TOGGLE_BIT_NOT_ALTERNATED: AbortCode = AbortCode(0x0503_0000);
    pub const TIMEOUT: AbortCode = AbortCode(0x0504_0000);
    pub const INVALID_COMMAND: AbortCode = AbortCode(0x0504_0001);
    pub const INVALID_BLOCK_SIZE: AbortCode = AbortCode(0x0504_0002);
    pub const INVALID_SEQUENCE_NUMBER: AbortCode = AbortCode(0x0504_0003);
    pub const CRC_ERROR: AbortCode = AbortCode(0x0504_0004);
    pub const OUT_OF_MEMORY: AbortCode = AbortCode(0x0504_0005);
    pub const UNSUPPORTED_ACCESS: AbortCode = AbortCode(0x0601_0000);
    pub const WRITE_ONLY: AbortCode = AbortCode(0x0601_0001);
    pub const READ_ONLY: AbortCode = AbortCode(0x0601_0002);
    pub const OBJECT_DOES_NOT_EXIST: AbortCode = AbortCode(0x0602_0000);
    pub const CANNOT_BE_MAPPED: AbortCode = AbortCode(0x0604_0041);
    pub const PDO_LENGTH_EXCEEDED: AbortCode = AbortCode(0x0604_0042);
    pub const PARAMETER_INCOMPATIBILITY: AbortCode = AbortCode(0x0604_0043);
    pub const INTERNAL_INCOMPATIBILITY: AbortCode = AbortCode(0x0604_0047);
    pub const HARDWARE_ERROR: AbortCode = AbortCode(0x0606_0000);
    pub const LENGTH_MISMATCH: AbortCode = AbortCode(0x0607_0010);
    pub const LENGTH_TOO_HIGH: AbortCode = AbortCode(0x0607_0012);
    pub const LENGTH_TOO_LOW: AbortCode = AbortCode(0x0607_0013);
    pub const SUB_INDEX_DOES_NOT_EXIST: AbortCode = AbortCode(0x0609_0011);
    pub const VALUE_OUT_OF_RANGE: AbortCode = AbortCode(0x0609_0030);
    pub const VALUE_TOO_HIGH: AbortCode = AbortCode(0x0609_0031);
    pub const VALUE_TOO_LOW: AbortCode = AbortCode(0x0609_0032);
    pub const MAX_LESS_THAN_MIN: AbortCode = AbortCode(0x0609_0036);
    pub const RESOURCE_NOT_AVAILABLE: AbortCode = AbortCode(0x060A_0023);
    pub const GENERAL_ERROR: AbortCode = AbortCode(0x0800_0000);
    pub const CANNOT_STORE: AbortCode = AbortCode(0x0800_0020);
    pub const CANNOT_STORE_LOCAL_CONTROL: AbortCode = AbortCode(0x0800_0021);
    pub const CANNOT_STORE_DEVICE_STATE: AbortCode = AbortCode(0x0800_0022);
    pub const NO_OBJECT_DICTIONARY: AbortCode = AbortCode(0x0800_0023);
    pub const NO_DATA_AVAILABLE: AbortCode = AbortCode(0x0800_0024);

    /// What the code means (CiA 301 wording), or `None` for a code outside the standard table.
    pub fn description(self) -> Option<&'static str> {
        Some(match self {
            Self::TOGGLE_BIT_NOT_ALTERNATED => "toggle bit not alternated",
            Self::TIMEOUT => "SDO protocol timed out",
            Self::INVALID_COMMAND => "client/server command specifier not valid or unknown",
            Self::INVALID_BLOCK_SIZE => "invalid block size",
            Self::INVALID_SEQUENCE_NUMBER => "invalid sequence number",
            Self::CRC_ERROR => "CRC error",
            Self::OUT_OF_MEMORY => "out of memory",
            Self::UNSUPPORTED_ACCESS => "unsupported access to an object",
            Self::WRITE_ONLY => "attempt to read a write-only object",
            Self::READ_ONLY => "attempt to write a read-only object",
            Self::OBJECT_DOES_NOT_EXIST => "object does not exist in the object dictionary",
            Self::CANNOT_BE_MAPPED => "object cannot be mapped to the PDO",
            Self::PDO_LENGTH_EXCEEDED => {
                "the number and length of the objects to be mapped would exceed the PDO length"
            }
            Self::PARAMETER_INCOMPATIBILITY => "general parameter incompatibility",
            Self::INTERNAL_INCOMPATIBILITY => "general internal incompatibility in the device",
            Self::HARDWARE_ERROR => "access failed due to a hardware error",
            Self::LENGTH_MISMATCH => "data type does not match: length of service parameter does not match",
            Self::LENGTH_TOO_HIGH => "data type does not match: length of service parameter too high",
            Self::LENGTH_TOO_LOW => "data type does not match: length of service parameter too low",
            Self::SUB_INDEX_DOES_NOT_EXIST => "sub-index does not exist",
            Self::VALUE_OUT_OF_RANGE => "invalid value for parameter (value range exceeded)",
            Self::VALUE_TOO_HIGH => "value of parameter written too high",
            Self::VALUE_TOO_LOW => "value of parameter written too low",
            Self::MAX_LESS_THAN_MIN => "maximum value is less than minimum value",
            Self::RESOURCE_NOT_AVAILABLE => "resource not available: SDO connection",
            Self::GENERAL_ERROR => "general error",
            Self::CANNOT_STORE => "data cannot be transferred or stored to the application",
            Self::CANNOT_STORE_LOCAL_CONTROL => {
                "data cannot be transferred or stored to the application because of local control"
            }
            Self::CANNOT_STORE_DEVICE_STATE => {
                "data cannot be transferred or stored to the application because of the present device state"
            }
            Self::NO_OBJECT_DICTIONARY => {
                "object dictionary dynamic generation failed or no object dictionary is present"
            }
            Self::NO_DATA_AVAILABLE => "no data available",
            _ => return None,
        })
    }
}

impl std::fmt::Display for AbortCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.description() {
            Some(text) => write!(f, "0x{:08X} ({text})", self.0),
            None => write!(
                f,
                "0x{:08X} (vendor-specific or unknown abort code)",
                self.0
            ),
        }
    }
}

impl std::fmt::Debug for AbortCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "AbortCode({self})")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standard_codes_have_descriptions_and_unknown_ones_say_so() {
        assert_eq!(
            AbortCode(0x0602_0000).to_string(),
            "0x06020000 (object does not exist in the object dictionary)"
        );
        assert_eq!(
            AbortCode(0x0609_0030).description(),
            Some("invalid value for parameter (value range exceeded)")
        );
        assert_eq!(
            AbortCode(0x0504_0000).description(),
            Some("SDO protocol timed out")
        );
        assert_eq!(AbortCode(0x1234_5678).description(), None);
        assert!(AbortCode(0x1234_5678).to_string().contains("unknown"));
    }
}
