//! The controller's own configuration sections: `[control]` and `[recording]` (`[safety]` is in
//! [`super::safety`], `[bus]` in [`crate::drives`], `[server]` in [`crate::server`]). Every key
//! has a default; validation names the key and the rule.

use serde::{Deserialize, Serialize};

/// `[control]`: the loop and the motion it makes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Loop and SYNC rate (Hz); the bus budget bounds it (six drives: at most ~550 Hz at 1 Mbit/s).
    pub rate_hz: f64,
    /// SCHED_FIFO priority of the loop thread (1-99); 0 keeps the normal scheduler.
    pub fifo_priority: i32,
    /// Lock the process memory (mlockall) so page faults never stall a cycle.
    pub lock_memory: bool,
    /// Default tip speed of `move_tip` (mm/s).
    pub tip_speed_mm_s: f64,
    /// Highest tip speed an operator may ask for (mm/s).
    pub max_tip_speed_mm_s: f64,
    /// Tip acceleration along a `move_tip` path (mm/s^2).
    pub tip_acceleration_mm_s2: f64,
    /// How many mm one radian of tip orientation counts as, when timing a path.
    pub orientation_mm_per_rad: f64,
    /// Joint jerk limit as a multiple of the acceleration limit (1/s).
    pub jerk_per_s: f64,
    /// Fraction of each stage's velocity and acceleration limits the planner uses (0..1].
    pub rate_fraction: f64,
    /// A motion has arrived when the measured tip is this close to the target (mm) ...
    pub arrival_tolerance_mm: f64,
    /// ... or, for joint moves, every measured joint this close (mm or rad).
    pub arrival_tolerance_joint: f64,
    /// How long after the end of a path the measured tip may take to arrive (ms).
    pub settle_timeout_ms: u64,
    /// Jogs stop when not renewed within this time (ms), also inside the loop.
    pub jog_timeout_ms: u64,
    /// This many missed deadlines in a row are a fault (1-10000).
    pub max_consecutive_overruns: u32,
    /// A wake-up later than this (ms, counted from the deadline it missed) is a fault with a
    /// quick stop as soon as the loop runs again: the drives have had no SYNC and no new target
    /// for that long. Below `bus.heartbeat_timeout_ms` and the master-heartbeat timeout the
    /// drives watch (500 ms), well above scheduling noise without real-time priority.
    pub max_stall_ms: f64,
    /// Slowest tip or extension speed a motion may ask for (mm/s): slower would last for ages.
    pub min_speed_mm_s: f64,
    /// Slowest rotation speed a jog may ask for (rad/s).
    pub min_speed_rad_s: f64,
    /// Longest a planned motion (`move_tip`, `move_joints`, `home`) may take (s).
    pub max_motion_duration_s: f64,
    /// Home configuration: tube extensions (mm, innermost first) ...
    pub home_beta_mm: Option<Vec<f64>>,
    /// ... and rotations (rad).
    pub home_alpha_rad: Option<Vec<f64>>,
}

impl Default for ControlConfig {
    fn default() -> Self {
        ControlConfig {
            rate_hz: 500.0,
            fifo_priority: 80,
            lock_memory: true,
            tip_speed_mm_s: 5.0,
            max_tip_speed_mm_s: 20.0,
            tip_acceleration_mm_s2: 20.0,
            orientation_mm_per_rad: 20.0,
            jerk_per_s: 20.0,
            rate_fraction: 0.8,
            arrival_tolerance_mm: 0.05,
            arrival_tolerance_joint: 0.01,
            settle_timeout_ms: 1_000,
            jog_timeout_ms: 200,
            max_consecutive_overruns: 10,
            max_stall_ms: 100.0,
            min_speed_mm_s: 0.01,
            min_speed_rad_s: 0.001,
            max_motion_duration_s: 600.0,
            home_beta_mm: None,
            home_alpha_rad: None,
        }
    }
}

/// `[recording]`: where runs are recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordingConfig {
    /// Record every run (`runs/<start time>.mcap`).
    pub enabled: bool,
    /// Directory of the recordings.
    pub directory: std::path::PathBuf,
}

impl Default for RecordingConfig {
    fn default() -> Self {
        RecordingConfig {
            enabled: true,
            directory: "runs".into(),
        }
    }
}

/// The drives quick-stop themselves when the master's heartbeat is missing this long
/// (`NetworkConfig`'s master heartbeat consumer time): a stall limit must stay below it.
const MAX_STALL_CEILING_MS: f64 = 500.0;

/// `v` in `(0, max]` (a physical range: beyond it the value is a typo, not a setting).
fn positive_at_most(key: &str, v: f64, max: f64, unit: &str) -> Result<(), String> {
    if v.is_finite() && v > 0.0 && v <= max {
        Ok(())
    } else {
        Err(format!("{key} must lie in (0, {max}] {unit}, got {v}"))
    }
}

/// An integer in `min..=max`.
fn within(key: &str, v: u64, min: u64, max: u64, unit: &str) -> Result<(), String> {
    if (min..=max).contains(&v) {
        Ok(())
    } else {
        Err(format!("{key} must lie in {min}..={max} {unit}, got {v}"))
    }
}

impl ControlConfig {
    pub fn validate(&self, tube_count: usize) -> Result<(), String> {
        if !(self.rate_hz.is_finite() && (1.0..=4_000.0).contains(&self.rate_hz)) {
            return Err(format!(
                "control.rate_hz must be between 1 and 4000, got {}",
                self.rate_hz
            ));
        }
        if !(0..=99).contains(&self.fifo_priority) {
            return Err(format!(
                "control.fifo_priority must be 0 (off) or 1-99, got {}",
                self.fifo_priority
            ));
        }
        for (key, v, max, unit) in [
            (
                "control.tip_speed_mm_s",
                self.tip_speed_mm_s,
                1_000.0,
                "mm/s",
            ),
            (
                "control.max_tip_speed_mm_s",
                self.max_tip_speed_mm_s,
                1_000.0,
                "mm/s",
            ),
            (
                "control.tip_acceleration_mm_s2",
                self.tip_acceleration_mm_s2,
                100_000.0,
                "mm/s^2",
            ),
            (
                "control.orientation_mm_per_rad",
                self.orientation_mm_per_rad,
                1_000.0,
                "mm/rad",
            ),
            ("control.jerk_per_s", self.jerk_per_s, 10_000.0, "1/s"),
            (
                "control.arrival_tolerance_mm",
                self.arrival_tolerance_mm,
                10.0,
                "mm",
            ),
            (
                "control.arrival_tolerance_joint",
                self.arrival_tolerance_joint,
                1.0,
                "mm or rad",
            ),
            ("control.min_speed_mm_s", self.min_speed_mm_s, 1.0, "mm/s"),
            (
                "control.min_speed_rad_s",
                self.min_speed_rad_s,
                0.1,
                "rad/s",
            ),
            (
                "control.max_motion_duration_s",
                self.max_motion_duration_s,
                86_400.0,
                "s",
            ),
        ] {
            positive_at_most(key, v, max, unit)?;
        }
        if self.tip_speed_mm_s > self.max_tip_speed_mm_s {
            return Err(format!(
                "control.tip_speed_mm_s ({}) is above control.max_tip_speed_mm_s ({})",
                self.tip_speed_mm_s, self.max_tip_speed_mm_s
            ));
        }
        if self.tip_speed_mm_s < self.min_speed_mm_s {
            return Err(format!(
                "control.tip_speed_mm_s ({}) is below control.min_speed_mm_s ({})",
                self.tip_speed_mm_s, self.min_speed_mm_s
            ));
        }
        if !(self.rate_fraction > 0.0 && self.rate_fraction <= 1.0) {
            return Err(format!(
                "control.rate_fraction must be in (0, 1], got {}",
                self.rate_fraction
            ));
        }
        let period_ms = 1e3 / self.rate_hz;
        if !(self.max_stall_ms.is_finite()
            && self.max_stall_ms >= period_ms
            && self.max_stall_ms < MAX_STALL_CEILING_MS)
        {
            return Err(format!(
                "control.max_stall_ms must be at least one period ({period_ms} ms at \
                 control.rate_hz) and below {MAX_STALL_CEILING_MS} ms, got {}",
                self.max_stall_ms
            ));
        }
        within(
            "control.settle_timeout_ms",
            self.settle_timeout_ms,
            1,
            600_000,
            "ms",
        )?;
        within(
            "control.jog_timeout_ms",
            self.jog_timeout_ms,
            1,
            10_000,
            "ms",
        )?;
        // 0 would fault on the first late cycle; beyond 10 000 a stalled loop goes unnoticed.
        within(
            "control.max_consecutive_overruns",
            u64::from(self.max_consecutive_overruns),
            1,
            10_000,
            "cycles",
        )?;
        for (key, home) in [
            ("control.home_beta_mm", &self.home_beta_mm),
            ("control.home_alpha_rad", &self.home_alpha_rad),
        ] {
            if let Some(values) = home {
                if values.len() != tube_count {
                    return Err(format!(
                        "{key} has {} values, the robot has {tube_count} tubes",
                        values.len()
                    ));
                }
                if let Some(v) = values.iter().find(|v| !(v.is_finite() && v.abs() <= 1e4)) {
                    return Err(format!(
                        "{key} must hold numbers within [-10000, 10000], got {v}"
                    ));
                }
            }
        }
        Ok(())
    }

    /// The cycle period.
    pub fn period(&self) -> std::time::Duration {
        std::time::Duration::from_secs_f64(1.0 / self.rate_hz)
    }
}
