//! Modes of operation (0x6060 / 0x6061), the supported-drive-modes bits (0x6502) and homing
//! methods (0x6098).

use std::fmt;

use super::Cia402Error;

/// A CiA 402 mode of operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModeOfOperation {
    /// No mode selected (value 0).
    None,
    ProfilePosition,
    ProfileVelocity,
    Homing,
    InterpolatedPosition,
    CyclicSyncPosition,
    CyclicSyncVelocity,
    CyclicSyncTorque,
}

impl ModeOfOperation {
    pub const fn code(self) -> i8 {
        match self {
            ModeOfOperation::None => 0,
            ModeOfOperation::ProfilePosition => 1,
            ModeOfOperation::ProfileVelocity => 3,
            ModeOfOperation::Homing => 6,
            ModeOfOperation::InterpolatedPosition => 7,
            ModeOfOperation::CyclicSyncPosition => 8,
            ModeOfOperation::CyclicSyncVelocity => 9,
            ModeOfOperation::CyclicSyncTorque => 10,
        }
    }

    pub const fn from_code(code: i8) -> Result<ModeOfOperation, Cia402Error> {
        Ok(match code {
            0 => ModeOfOperation::None,
            1 => ModeOfOperation::ProfilePosition,
            3 => ModeOfOperation::ProfileVelocity,
            6 => ModeOfOperation::Homing,
            7 => ModeOfOperation::InterpolatedPosition,
            8 => ModeOfOperation::CyclicSyncPosition,
            9 => ModeOfOperation::CyclicSyncVelocity,
            10 => ModeOfOperation::CyclicSyncTorque,
            value => return Err(Cia402Error::UnknownMode { value }),
        })
    }

    /// This mode's bit in 0x6502 (supported drive modes); `None` has no bit.
    pub const fn supported_bit(self) -> u32 {
        match self {
            ModeOfOperation::None => 0,
            ModeOfOperation::ProfilePosition => 1 << 0,
            ModeOfOperation::ProfileVelocity => 1 << 2,
            ModeOfOperation::Homing => 1 << 5,
            ModeOfOperation::InterpolatedPosition => 1 << 6,
            ModeOfOperation::CyclicSyncPosition => 1 << 7,
            ModeOfOperation::CyclicSyncVelocity => 1 << 8,
            ModeOfOperation::CyclicSyncTorque => 1 << 9,
        }
    }

    /// The 0x6502 value for a set of modes.
    pub fn supported_mask(modes: &[ModeOfOperation]) -> u32 {
        modes.iter().fold(0, |m, mode| m | mode.supported_bit())
    }

    /// Whether 0x6502 value `mask` advertises this mode.
    pub const fn is_supported_by(self, mask: u32) -> bool {
        let bit = self.supported_bit();
        bit != 0 && mask & bit == bit
    }
}

impl fmt::Display for ModeOfOperation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let name = match self {
            ModeOfOperation::None => "no mode",
            ModeOfOperation::ProfilePosition => "profile position",
            ModeOfOperation::ProfileVelocity => "profile velocity",
            ModeOfOperation::Homing => "homing",
            ModeOfOperation::InterpolatedPosition => "interpolated position",
            ModeOfOperation::CyclicSyncPosition => "cyclic synchronous position",
            ModeOfOperation::CyclicSyncVelocity => "cyclic synchronous velocity",
            ModeOfOperation::CyclicSyncTorque => "cyclic synchronous torque",
        };
        write!(f, "{name} ({})", self.code())
    }
}

/// A homing method (0x6098), as the drive understands it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(transparent)]
pub struct HomingMethod(pub i8);

/// How a homing method finds home, in the terms the simulator and the master care about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HomingKind {
    /// 35 and 37: the current position becomes home, no motion.
    CurrentPosition,
    /// 1-30: search for a limit or home switch (with or without index pulse), moving
    /// in the negative (`true`) or positive direction.
    SwitchSearch { negative: bool },
    /// 31-34 (reserved/index only) and vendor methods (negative values).
    Other,
}

impl HomingMethod {
    /// "Current position is home" (the usual choice on a bench without switches).
    pub const CURRENT_POSITION: HomingMethod = HomingMethod(37);

    pub const fn kind(self) -> HomingKind {
        match self.0 {
            35 | 37 => HomingKind::CurrentPosition,
            // Odd methods 1,3,5,.. search in the negative direction in the standard's figures;
            // methods 17-30 repeat 1-14 without the index pulse.
            m @ 1..=30 => {
                let base = if m > 16 { m - 16 } else { m };
                HomingKind::SwitchSearch {
                    negative: matches!(base, 1 | 5 | 6 | 11..=14),
                }
            }
            _ => HomingKind::Other,
        }
    }
}

impl Default for HomingMethod {
    fn default() -> Self {
        HomingMethod::CURRENT_POSITION
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip_and_unknown_is_an_error() {
        for m in [
            ModeOfOperation::None,
            ModeOfOperation::ProfilePosition,
            ModeOfOperation::ProfileVelocity,
            ModeOfOperation::Homing,
            ModeOfOperation::InterpolatedPosition,
            ModeOfOperation::CyclicSyncPosition,
            ModeOfOperation::CyclicSyncVelocity,
            ModeOfOperation::CyclicSyncTorque,
        ] {
            assert_eq!(ModeOfOperation::from_code(m.code()), Ok(m));
        }
        assert_eq!(
            ModeOfOperation::from_code(2),
            Err(Cia402Error::UnknownMode { value: 2 })
        );
    }

    #[test]
    fn supported_modes_mask() {
        let mask = ModeOfOperation::supported_mask(&[
            ModeOfOperation::ProfilePosition,
            ModeOfOperation::Homing,
            ModeOfOperation::CyclicSyncPosition,
        ]);
        assert_eq!(mask, 0x0000_00A1);
        assert!(ModeOfOperation::CyclicSyncPosition.is_supported_by(mask));
        assert!(!ModeOfOperation::CyclicSyncVelocity.is_supported_by(mask));
    }

    #[test]
    fn homing_kinds() {
        assert_eq!(HomingMethod(37).kind(), HomingKind::CurrentPosition);
        assert_eq!(HomingMethod(35).kind(), HomingKind::CurrentPosition);
        assert!(matches!(
            HomingMethod(17).kind(),
            HomingKind::SwitchSearch { negative: true }
        ));
        assert!(matches!(
            HomingMethod(18).kind(),
            HomingKind::SwitchSearch { negative: false }
        ));
        assert_eq!(HomingMethod(-1).kind(), HomingKind::Other);
    }
}
