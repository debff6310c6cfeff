//! The fixed-size, `Copy` records the control loop hands to the recorder.
//!
//! They hold no heap data (names are `&'static str`, arrays are fixed with a count) so a push
//! into the ring is a plain memory copy: no allocation on the real-time path.

use crate::control::vocabulary::Mode;

/// Most tubes a record can describe (the robot has three; the model supports more).
pub const MAX_TUBES: usize = 6;
/// Most drives a record can describe (two per tube).
pub const MAX_DRIVES: usize = 2 * MAX_TUBES;

/// Joint values of every tube: translation of each tube's linear stage and rotation of its rotary
/// stage, innermost tube first. Only the first `count` entries of a [`StateRecord`] are meaningful.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TubeJoints {
    /// Linear stage positions, mm.
    pub translation_mm: [f64; MAX_TUBES],
    /// Rotary stage angles, rad.
    pub rotation_rad: [f64; MAX_TUBES],
}

impl TubeJoints {
    pub const ZERO: TubeJoints = TubeJoints {
        translation_mm: [0.0; MAX_TUBES],
        rotation_rad: [0.0; MAX_TUBES],
    };
}

impl Default for TubeJoints {
    fn default() -> Self {
        Self::ZERO
    }
}

/// A tip pose in the robot base frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TipPose {
    /// Tip position, mm.
    pub position_mm: [f64; 3],
    /// Tip orientation as a unit quaternion in `[x, y, z, w]` order (nalgebra's `coords` order).
    pub orientation_xyzw: [f64; 4],
}

impl TipPose {
    pub const IDENTITY: TipPose = TipPose {
        position_mm: [0.0; 3],
        orientation_xyzw: [0.0, 0.0, 0.0, 1.0],
    };

    /// Whether every component is finite (a pose from a diverged solve may not be).
    pub fn is_finite(&self) -> bool {
        self.position_mm.iter().all(|v| v.is_finite())
            && self.orientation_xyzw.iter().all(|v| v.is_finite())
    }
}

impl Default for TipPose {
    fn default() -> Self {
        Self::IDENTITY
    }
}

/// One drive's feedback in one cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DriveSample {
    /// CANopen node id.
    pub node: u8,
    /// CiA 402 statusword (0x6041) as received.
    pub statusword: u16,
    /// The CiA 402 state decoded from the statusword, e.g. `"operation_enabled"`.
    pub state: &'static str,
    /// Position actual value (0x6064), drive counts.
    pub position: i32,
}

impl DriveSample {
    pub const EMPTY: DriveSample = DriveSample {
        node: 0,
        statusword: 0,
        state: "unknown",
        position: 0,
    };
}

impl Default for DriveSample {
    fn default() -> Self {
        Self::EMPTY
    }
}

/// What the loop records every cycle on `/cannula/state`.
///
/// Floats that have no value this cycle (no IK ran, say) may be NaN: they are written as JSON
/// `null`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateRecord {
    /// Cycle number since the loop started, counting periods (0, 1, 2, ...): it jumps by
    /// `missed_cycles + 1` after a stall. Any other gap in a recording is a lost record.
    pub cycle: u64,
    /// Periods the loop skipped (no cycle ran, no SYNC was sent) just before this cycle.
    pub missed_cycles: u64,
    /// Start of the cycle, ns since the Unix epoch (the MCAP `log_time`).
    pub time_ns: u64,
    /// How late the loop woke up against the absolute deadline it was due at (the first one
    /// missed after a stall), ns (negative: early).
    pub lateness_ns: i64,
    /// The active mode, recorded by its wire name (`"move_tip"`, `"hold"`, `"fault"`).
    pub mode: Mode,
    /// Number of tubes described in the joint arrays.
    pub tube_count: u8,
    /// Joints measured by the drives this cycle.
    pub measured: TubeJoints,
    /// Joints commanded this cycle.
    pub commanded: TubeJoints,
    /// Tip pose from forward kinematics of the measured joints.
    pub tip_measured: TipPose,
    /// The tip pose the active mode aims at this cycle.
    pub tip_target: TipPose,
    /// Iterations the inverse kinematics took this cycle (0 when it did not run).
    pub ik_iterations: u32,
    /// Final IK residual (task-space error norm), NaN when it did not run.
    pub ik_residual: f64,
    /// Elastic-stability margin of the measured configuration (model.md), dimensionless.
    pub stability_margin: f64,
    /// Largest bending strain over the tubes, dimensionless.
    pub max_strain: f64,
    /// Number of drives described in `drives`.
    pub drive_count: u8,
    /// Each drive's feedback.
    pub drives: [DriveSample; MAX_DRIVES],
}

impl StateRecord {
    /// A record with every value zero or identity, to fill in field by field.
    pub const EMPTY: StateRecord = StateRecord {
        cycle: 0,
        missed_cycles: 0,
        time_ns: 0,
        lateness_ns: 0,
        mode: Mode::Disabled,
        tube_count: 0,
        measured: TubeJoints::ZERO,
        commanded: TubeJoints::ZERO,
        tip_measured: TipPose::IDENTITY,
        tip_target: TipPose::IDENTITY,
        ik_iterations: 0,
        ik_residual: f64::NAN,
        stability_margin: f64::NAN,
        max_strain: f64::NAN,
        drive_count: 0,
        drives: [DriveSample::EMPTY; MAX_DRIVES],
    };

    /// The tube count clamped to what the arrays hold (a bad count never panics a reader).
    pub fn tubes(&self) -> usize {
        (self.tube_count as usize).min(MAX_TUBES)
    }

    /// The drives actually present.
    pub fn active_drives(&self) -> &[DriveSample] {
        &self.drives[..(self.drive_count as usize).min(MAX_DRIVES)]
    }
}

impl Default for StateRecord {
    fn default() -> Self {
        Self::EMPTY
    }
}

/// Whether a CAN frame was received or sent by the controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CanDirection {
    Rx,
    Tx,
}

impl CanDirection {
    pub fn as_str(self) -> &'static str {
        match self {
            CanDirection::Rx => "rx",
            CanDirection::Tx => "tx",
        }
    }
}

/// One CAN frame on `/cannula/can`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CanRecord {
    /// When the frame was sent or received, ns since the Unix epoch.
    pub time_ns: u64,
    pub direction: CanDirection,
    /// 11-bit identifier.
    pub id: u16,
    /// Payload length, 0..=8.
    pub len: u8,
    /// Payload; bytes past `len` are ignored.
    pub data: [u8; 8],
}

impl CanRecord {
    /// A record of a shared-type frame (the bus's [`crate::can::Frame`]).
    pub fn from_frame(time_ns: u64, direction: CanDirection, frame: &crate::can::Frame) -> Self {
        let mut data = [0u8; 8];
        let payload = frame.data();
        data[..payload.len()].copy_from_slice(payload);
        CanRecord {
            time_ns,
            direction,
            id: frame.id(),
            len: payload.len() as u8,
            data,
        }
    }

    /// The payload bytes (clamped to 8).
    pub fn payload(&self) -> &[u8] {
        &self.data[..(self.len as usize).min(8)]
    }
}

/// An event raised inside the control loop (a fault, a limit hit), recorded on
/// `/cannula/events` without allocating: the text is a `&'static str` and the details are
/// plain numbers, formatted on the writer thread.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopEvent {
    /// When it happened, ns since the Unix epoch.
    pub time_ns: u64,
    pub level: crate::record::LogLevel,
    /// What happened, e.g. `"EMCY"`, `"following error"`, `"heartbeat lost"`.
    pub what: &'static str,
    /// The drive concerned, if any.
    pub node: Option<u8>,
    /// A code (EMCY error code, CiA 402 state, ...); 0 when none.
    pub code: u32,
    /// A value (the error, the limit), NaN when none.
    pub value: f64,
    /// The unit of `value` (`"ms"`), empty when it has none.
    pub unit: &'static str,
    /// A count and what it counts (`30`, `"periods without SYNC"`); shown when `count_of` is
    /// not empty.
    pub count: u64,
    pub count_of: &'static str,
    /// Where in the source it was raised.
    pub file: &'static str,
    pub line: u32,
}

impl LoopEvent {
    /// An event raised here (the caller's file and line), without details.
    #[track_caller]
    pub fn new(time_ns: u64, level: crate::record::LogLevel, what: &'static str) -> Self {
        let at = std::panic::Location::caller();
        LoopEvent {
            time_ns,
            level,
            what,
            node: None,
            code: 0,
            value: f64::NAN,
            unit: "",
            count: 0,
            count_of: "",
            file: at.file(),
            line: at.line(),
        }
    }

    pub fn node(self, node: u8) -> Self {
        LoopEvent {
            node: Some(node),
            ..self
        }
    }

    pub fn code(self, code: u32) -> Self {
        LoopEvent { code, ..self }
    }

    pub fn value(self, value: f64) -> Self {
        LoopEvent { value, ..self }
    }

    /// A value with its unit, shown as `60.2 ms`.
    pub fn value_in(self, value: f64, unit: &'static str) -> Self {
        LoopEvent {
            value,
            unit,
            ..self
        }
    }

    /// A count of something, shown as `30 periods without SYNC`.
    pub fn count(self, count: u64, count_of: &'static str) -> Self {
        LoopEvent {
            count,
            count_of,
            ..self
        }
    }

    /// Appends the event's text: `what (node N, code 0xCCCC, value V)`.
    pub fn describe(&self, out: &mut String) {
        use std::fmt::Write;
        out.push_str(self.what);
        let mut sep = " (";
        if let Some(n) = self.node {
            let _ = write!(out, "{sep}node {n}");
            sep = ", ";
        }
        if self.code != 0 {
            let _ = write!(out, "{sep}code 0x{:04X}", self.code);
            sep = ", ";
        }
        if self.value.is_finite() {
            if self.unit.is_empty() {
                let _ = write!(out, "{sep}value {}", self.value);
            } else {
                let _ = write!(out, "{sep}{} {}", self.value, self.unit);
            }
            sep = ", ";
        }
        if !self.count_of.is_empty() {
            let _ = write!(out, "{sep}{} {}", self.count, self.count_of);
            sep = ", ";
        }
        if sep == ", " {
            out.push(')');
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::LogLevel;

    #[test]
    fn loop_event_text_lists_the_details_given() {
        let mut s = String::new();
        LoopEvent::new(0, LogLevel::Error, "EMCY")
            .node(3)
            .code(0x8611)
            .describe(&mut s);
        assert_eq!(s, "EMCY (node 3, code 0x8611)");
        s.clear();
        LoopEvent::new(0, LogLevel::Warning, "overrun").describe(&mut s);
        assert_eq!(s, "overrun");
        s.clear();
        let e = LoopEvent::new(0, LogLevel::Error, "following error").value(2.5);
        e.describe(&mut s);
        assert_eq!(s, "following error (value 2.5)");
        assert!(e.file.ends_with("types.rs") && e.line > 0);
        s.clear();
        LoopEvent::new(0, LogLevel::Warning, "stall")
            .value_in(60.25, "ms")
            .count(30, "periods without SYNC")
            .describe(&mut s);
        assert_eq!(s, "stall (60.25 ms, 30 periods without SYNC)");
    }
}
