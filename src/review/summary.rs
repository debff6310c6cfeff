//! The review's result: what a person reads (its `Display`) and what `--json` prints (its
//! `Serialize`), the same numbers in both.

use std::fmt;

use serde::Serialize;

use super::messages::RecorderStats;

/// Everything the review found, for people and machines.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub file: FileSummary,
    /// The part of the run reviewed (seconds from the first control cycle).
    pub window: Window,
    pub timing: Timing,
    /// Commanded against measured, per axis, innermost tube first.
    pub tracking: Vec<AxisError>,
    pub tip: TipError,
    pub ik: IkSummary,
    pub margins: Margins,
    /// Mode segments in time order, from the states.
    pub modes: Vec<ModeSegment>,
    /// Tracking per mode (the tip target means most in the moving modes).
    pub by_mode: Vec<ModeStats>,
    /// Every event (`/cannula/events`) in the window, in time order.
    pub events: Vec<EventEntry>,
    /// Every operator command in the window, in time order.
    pub commands: Vec<CommandEntry>,
    pub health: Health,
}

#[derive(Debug, Clone, Serialize)]
pub struct FileSummary {
    pub path: String,
    pub bytes: u64,
    /// Footer present: the recorder finished cleanly.
    pub finished: bool,
    /// The data section is whole (false: cut short, as a crash leaves a `.partial`).
    pub complete: bool,
    /// Why linear reading stopped early, for a cut file.
    pub stopped_by: Option<String>,
    /// The `cannula` metadata record (version, start time, mode, ...).
    pub metadata: std::collections::BTreeMap<String, String>,
    pub messages: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Window {
    pub from_s: Option<f64>,
    pub to_s: Option<f64>,
    /// What the bounds were given as (seconds or a mark's text).
    pub from: Option<String>,
    pub to: Option<String>,
    /// Log time of the first control cycle of the recording, ns since the Unix epoch (time 0 of
    /// every `_s` figure).
    pub origin_ns: u64,
    pub origin_utc: String,
}

/// Percentiles of wake-up lateness, in microseconds.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct LatenessUs {
    pub p50: f64,
    pub p99: f64,
    pub p99_9: f64,
    pub max: f64,
    pub mean: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Timing {
    /// From the first to the end of the last cycle reviewed, s.
    pub duration_s: f64,
    /// State records reviewed.
    pub cycles: u64,
    pub first_cycle: Option<u64>,
    pub last_cycle: Option<u64>,
    /// The loop's period from the cycle numbers and their times, Hz.
    pub nominal_rate_hz: Option<f64>,
    /// Cycles recorded per second of run.
    pub achieved_rate_hz: Option<f64>,
    pub lateness_us: LatenessUs,
    /// Places where the cycle number jumped (a stall of the loop, or state records missing
    /// from the recording).
    pub cycle_jumps: u64,
    /// Cycle numbers missing in those jumps: `skipped_cycles + lost_records + unattributed`.
    pub missing_cycles: u64,
    /// Wake-ups of the loop that skipped periods (state records with `missed_cycles` > 0).
    pub stalls: u64,
    /// Periods the loop skipped (no cycle ran, no SYNC went out), from `missed_cycles`.
    pub skipped_cycles: u64,
    /// Cycles that ran but whose state record is not in the recording.
    pub lost_records: u64,
    /// Places where state records are missing (`lost_records` in how many gaps).
    pub recording_gaps: u64,
    /// Missing cycle numbers after records without `missed_cycles` (older recordings): the
    /// cause is unknown.
    pub unattributed: u64,
    /// Cycles that woke more than one period late.
    pub late_by_more_than_a_period: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct AxisError {
    /// e.g. `inner translation`.
    pub axis: String,
    /// `mm` or `deg`.
    pub unit: &'static str,
    pub rms: f64,
    pub max: f64,
    /// When the largest error occurred, s.
    pub max_at_s: Option<f64>,
    /// Cycles with both values present.
    pub samples: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct TipError {
    pub position_rms_mm: f64,
    pub position_max_mm: f64,
    pub position_max_at_s: Option<f64>,
    pub orientation_rms_deg: f64,
    pub orientation_max_deg: f64,
    pub samples: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct IkSummary {
    /// Cycles in which the inverse kinematics ran (iterations > 0).
    pub cycles_run: u64,
    pub iterations_mean: f64,
    pub iterations_p99: u32,
    pub iterations_max: u32,
    /// Cycles where it ran and ended with no residual or one above `failure_residual`.
    pub failures: u64,
    pub failure_residual: f64,
    pub residual_max: Option<f64>,
    /// When the first failure happened, s.
    pub first_failure_s: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Margins {
    pub stability_margin_min: Option<f64>,
    pub stability_margin_min_at_s: Option<f64>,
    pub max_strain_peak: Option<f64>,
    pub max_strain_peak_at_s: Option<f64>,
    /// The smallest `strain_limit` of the recorded configuration, if it names one.
    pub strain_limit: Option<f64>,
    /// `strain_limit - max_strain_peak`.
    pub strain_margin_min: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ModeSegment {
    pub mode: String,
    pub from_s: f64,
    pub to_s: f64,
    pub first_cycle: u64,
    pub cycles: u64,
}

/// Time spent in a mode and the tracking there.
#[derive(Debug, Clone, Serialize)]
pub struct ModeStats {
    pub mode: String,
    pub cycles: u64,
    /// Cycles times the nominal period.
    pub seconds: f64,
    pub tip_position_rms_mm: f64,
    pub tip_position_max_mm: f64,
    /// Over every tube's translation.
    pub translation_rms_mm: f64,
    /// Over every tube's rotation.
    pub rotation_rms_deg: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct EventEntry {
    pub t_s: f64,
    /// foxglove.Log level: 1 debug, 2 info, 3 warning, 4 error, 5 fatal.
    pub level: u8,
    pub name: String,
    pub message: String,
}

impl EventEntry {
    pub fn level_name(&self) -> &'static str {
        level_name(self.level)
    }
}

pub fn level_name(level: u8) -> &'static str {
    match level {
        1 => "debug",
        2 => "info",
        3 => "warning",
        4 => "error",
        5 => "fatal",
        _ => "unknown",
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct CommandEntry {
    pub t_s: f64,
    /// The request's `cmd`.
    pub cmd: String,
    /// The reply's `ok`, if it has one.
    pub ok: Option<bool>,
    /// The reply's `error`, if any.
    pub error: Option<String>,
    pub request: serde_json::Value,
}

#[derive(Debug, Clone, Serialize)]
pub struct TopicHealth {
    pub topic: String,
    pub messages: u64,
    /// Sequence numbers missing between the first and last message of the channel.
    pub sequence_gaps: u64,
    /// Messages whose sequence number did not follow the previous one's.
    pub out_of_order: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Health {
    pub topics: Vec<TopicHealth>,
    /// The recorder's last counters (`/cannula/recorder`), if it wrote any.
    pub recorder: Option<RecorderStats>,
    /// Warnings the recorder wrote about dropped records.
    pub drop_warnings: u64,
    /// Messages on undeclared channels, or that could not be parsed.
    pub unreadable_messages: u64,
    /// CAN frames received and sent in the window.
    pub can_rx: u64,
    pub can_tx: u64,
}

impl Health {
    pub fn sequence_gaps(&self) -> u64 {
        self.topics.iter().map(|t| t.sequence_gaps).sum()
    }

    pub fn dropped(&self) -> u64 {
        self.recorder.map_or(0, |r| {
            r.state_dropped + r.can_dropped + r.event_dropped + r.async_dropped
        })
    }
}

impl Summary {
    /// Events at error level or above.
    pub fn faults(&self) -> impl Iterator<Item = &EventEntry> {
        self.events.iter().filter(|e| e.level >= 4)
    }

    /// Operator marks.
    pub fn marks(&self) -> impl Iterator<Item = &EventEntry> {
        self.events.iter().filter(|e| e.name == "mark")
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(v) if v.is_finite() => format!("{v:.digits$}"),
        _ => "-".into(),
    }
}

fn at(v: Option<f64>) -> String {
    match v {
        Some(t) => format!(" at {t:.3} s"),
        None => String::new(),
    }
}

/// Events listed in full in the text summary before it says how many more there are.
const TEXT_EVENT_LIMIT: usize = 40;

impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let t = &self.timing;
        writeln!(f, "run       {}", self.file.path)?;
        let state = if self.file.finished {
            "finished cleanly".to_string()
        } else if self.file.complete {
            "data complete, no footer".to_string()
        } else {
            format!(
                "CUT SHORT (crash?): read up to the last complete chunk{}",
                self.file
                    .stopped_by
                    .as_ref()
                    .map(|e| format!("; reader stopped with: {e}"))
                    .unwrap_or_default()
            )
        };
        writeln!(
            f,
            "file      {} bytes, {} messages, {state}",
            self.file.bytes, self.file.messages
        )?;
        if let Some(v) = self.file.metadata.get("version") {
            write!(f, "recorder  cannula {v}")?;
            if let Some(m) = self.file.metadata.get("mode") {
                write!(f, ", mode {m}")?;
            }
            writeln!(f)?;
        }
        writeln!(f, "start     {}", self.window.origin_utc)?;
        if self.window.from.is_some() || self.window.to.is_some() {
            writeln!(
                f,
                "window    {} .. {} s (from {}, to {})",
                opt(self.window.from_s, 3),
                opt(self.window.to_s, 3),
                self.window.from.as_deref().unwrap_or("start"),
                self.window.to.as_deref().unwrap_or("end"),
            )?;
        }
        writeln!(f)?;
        writeln!(f, "TIMING")?;
        writeln!(
            f,
            "  duration {:.3} s, {} cycles (#{} .. #{}), achieved {} Hz of nominal {} Hz",
            t.duration_s,
            t.cycles,
            t.first_cycle.map_or("-".into(), |c| c.to_string()),
            t.last_cycle.map_or("-".into(), |c| c.to_string()),
            opt(t.achieved_rate_hz, 2),
            opt(t.nominal_rate_hz, 2),
        )?;
        let l = &t.lateness_us;
        writeln!(
            f,
            "  wake-up lateness us: p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}  (mean {:.1})",
            l.p50, l.p99, l.p99_9, l.max, l.mean
        )?;
        write!(
            f,
            "  skipped by the loop: {} cycles in {} stalls; lost from the recording: {} records in {} gaps",
            t.skipped_cycles, t.stalls, t.lost_records, t.recording_gaps
        )?;
        if t.unattributed > 0 {
            write!(
                f,
                " ({} cycle numbers missing after records without missed_cycles: cause unknown)",
                t.unattributed
            )?;
        }
        writeln!(
            f,
            "; {} cycles woke more than a period late",
            t.late_by_more_than_a_period
        )?;
        writeln!(f)?;
        writeln!(f, "TRACKING (commanded - measured)")?;
        for a in &self.tracking {
            writeln!(
                f,
                "  {:<22} rms {:>10.4} {:<3}  max {:>10.4} {:<3}{}",
                a.axis,
                a.rms,
                a.unit,
                a.max,
                a.unit,
                at(a.max_at_s)
            )?;
        }
        let tip = &self.tip;
        writeln!(
            f,
            "  {:<22} rms {:>10.4} mm   max {:>10.4} mm {}",
            "tip position",
            tip.position_rms_mm,
            tip.position_max_mm,
            at(tip.position_max_at_s)
        )?;
        writeln!(
            f,
            "  {:<22} rms {:>10.4} deg  max {:>10.4} deg",
            "tip orientation", tip.orientation_rms_deg, tip.orientation_max_deg
        )?;
        writeln!(f)?;
        let ik = &self.ik;
        writeln!(
            f,
            "IK        ran in {} cycles, iterations mean {:.2} p99 {} max {}; {} failures (residual > {} or none){}",
            ik.cycles_run,
            ik.iterations_mean,
            ik.iterations_p99,
            ik.iterations_max,
            ik.failures,
            ik.failure_residual,
            ik.first_failure_s.map(|t| format!(", first at {t:.3} s")).unwrap_or_default()
        )?;
        let m = &self.margins;
        writeln!(
            f,
            "MARGINS   stability margin min {}{}; peak strain {}{}; strain limit {}, strain margin min {}",
            opt(m.stability_margin_min, 4),
            at(m.stability_margin_min_at_s),
            opt(m.max_strain_peak, 5),
            at(m.max_strain_peak_at_s),
            opt(m.strain_limit, 4),
            opt(m.strain_margin_min, 5),
        )?;
        writeln!(f)?;
        writeln!(f, "MODES")?;
        for s in &self.modes {
            writeln!(
                f,
                "  {:>9.3} .. {:>9.3} s  {:<12} {} cycles from #{}",
                s.from_s, s.to_s, s.mode, s.cycles, s.first_cycle
            )?;
        }
        writeln!(
            f,
            "  {:<12} {:>9} {:>9}  {:>12} {:>12}  {:>14} {:>14}",
            "per mode",
            "cycles",
            "seconds",
            "tip rms mm",
            "tip max mm",
            "transl rms mm",
            "rot rms deg"
        )?;
        for m in &self.by_mode {
            writeln!(
                f,
                "  {:<12} {:>9} {:>9.3}  {:>12.4} {:>12.4}  {:>14.4} {:>14.4}",
                m.mode,
                m.cycles,
                m.seconds,
                m.tip_position_rms_mm,
                m.tip_position_max_mm,
                m.translation_rms_mm,
                m.rotation_rms_deg
            )?;
        }
        writeln!(f)?;
        let faults = self.faults().count();
        writeln!(
            f,
            "EVENTS    {} ({} faults, {} marks)",
            self.events.len(),
            faults,
            self.marks().count()
        )?;
        for e in self.events.iter().take(TEXT_EVENT_LIMIT) {
            writeln!(
                f,
                "  {:>9.3} s  {:<7} {:<9} {}",
                e.t_s,
                e.level_name(),
                e.name,
                e.message
            )?;
        }
        if self.events.len() > TEXT_EVENT_LIMIT {
            writeln!(
                f,
                "  ... {} more (see --json or --csv)",
                self.events.len() - TEXT_EVENT_LIMIT
            )?;
        }
        writeln!(f)?;
        writeln!(f, "COMMANDS  {}", self.commands.len())?;
        for c in self.commands.iter().take(TEXT_EVENT_LIMIT) {
            let outcome = match (c.ok, &c.error) {
                (_, Some(e)) => format!("refused: {e}"),
                (Some(true), None) => "ok".into(),
                (Some(false), None) => "refused".into(),
                (None, None) => "-".into(),
            };
            writeln!(f, "  {:>9.3} s  {:<14} {}", c.t_s, c.cmd, outcome)?;
        }
        if self.commands.len() > TEXT_EVENT_LIMIT {
            writeln!(f, "  ... {} more", self.commands.len() - TEXT_EVENT_LIMIT)?;
        }
        writeln!(f)?;
        let h = &self.health;
        writeln!(
            f,
            "RECORDING {} sequence numbers missing, {} records dropped by the recorder ({} drop warnings), {} unreadable messages",
            h.sequence_gaps(),
            h.dropped(),
            h.drop_warnings,
            h.unreadable_messages
        )?;
        if let Some(r) = &h.recorder {
            writeln!(
                f,
                "  recorder: state dropped {}, CAN dropped {}, events dropped {}, operator messages dropped {}",
                r.state_dropped, r.can_dropped, r.event_dropped, r.async_dropped
            )?;
        }
        for tp in &h.topics {
            write!(f, "  {:<22} {:>9} messages", tp.topic, tp.messages)?;
            if tp.sequence_gaps > 0 {
                write!(f, ", {} missing sequence numbers", tp.sequence_gaps)?;
            }
            if tp.out_of_order > 0 {
                write!(f, ", {} out of order", tp.out_of_order)?;
            }
            writeln!(f)?;
        }
        writeln!(
            f,
            "  CAN frames in window: {} rx, {} tx",
            h.can_rx, h.can_tx
        )
    }
}
