//! One pass over the messages of a run: accumulators for the summary and the plot data.
//!
//! Each state message is parsed into the fixed-size [`State`] (no allocation) and folded into
//! running sums; only what a plot or a percentile needs is kept (lateness values, bounded
//! downsampled series, a bounded set of backbone scenes kept as raw bytes).

use std::collections::BTreeMap;

use super::messages::{self, RecorderStats};
use super::reader::{FileInfo, Msg, Topic};
use super::series::Series;
use super::summary::*;
use super::ReviewError;
use crate::record::MAX_TUBES;

/// Default residual above which a cycle's inverse kinematics counts as failed.
pub const DEFAULT_IK_FAILURE_RESIDUAL: f64 = 0.1;

/// RMS and maximum of an error, with when the maximum happened.
#[derive(Debug, Clone, Copy, Default)]
struct ErrorStats {
    n: u64,
    sum_sq: f64,
    max: f64,
    max_at_ns: Option<u64>,
}

impl ErrorStats {
    fn add(&mut self, t_ns: u64, e: f64) {
        if !e.is_finite() {
            return;
        }
        let a = e.abs();
        self.n += 1;
        self.sum_sq += a * a;
        if self.max_at_ns.is_none() || a > self.max {
            self.max = a;
            self.max_at_ns = Some(t_ns);
        }
    }

    fn rms(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            (self.sum_sq / self.n as f64).sqrt()
        }
    }
}

/// An extreme value and when it happened.
#[derive(Debug, Clone, Copy, Default)]
struct Extreme {
    value: Option<f64>,
    at_ns: u64,
}

impl Extreme {
    fn min(&mut self, t: u64, v: f64) {
        if v.is_finite() && self.value.is_none_or(|m| v < m) {
            *self = Extreme {
                value: Some(v),
                at_ns: t,
            };
        }
    }

    fn max(&mut self, t: u64, v: f64) {
        if v.is_finite() && self.value.is_none_or(|m| v > m) {
            *self = Extreme {
                value: Some(v),
                at_ns: t,
            };
        }
    }
}

/// Tracking in one mode.
#[derive(Debug, Clone, Copy, Default)]
struct ModeAccumulator {
    cycles: u64,
    tip: ErrorStats,
    translation: ErrorStats,
    rotation: ErrorStats,
}

/// Per-channel sequence bookkeeping.
#[derive(Debug, Clone, Default)]
struct SequenceTrack {
    messages: u64,
    last: Option<u32>,
    gaps: u64,
    out_of_order: u64,
}

impl SequenceTrack {
    fn add(&mut self, seq: u32) {
        self.messages += 1;
        if let Some(prev) = self.last {
            if seq > prev.wrapping_add(1) && seq > prev {
                self.gaps += u64::from(seq - prev - 1);
            } else if seq <= prev {
                self.out_of_order += 1;
            }
        }
        self.last = Some(seq);
    }
}

/// One backbone shape to draw: the polylines of each tube, mm, at a time.
#[derive(Debug, Clone)]
pub struct Shape {
    pub t_s: f64,
    pub tubes: Vec<Vec<[f64; 3]>>,
}

/// Plot data gathered during the pass.
#[derive(Debug, Clone, Default)]
pub struct PlotData {
    /// Per axis: label, unit, commanded, measured (translations mm, rotations deg).
    pub joints: Vec<JointSeries>,
    /// Tip position error, mm.
    pub tip_error: Series,
    /// Every wake-up lateness reviewed, us (sorted).
    pub lateness_us: Vec<f64>,
    /// Backbone shapes at the chosen times.
    pub shapes: Vec<Shape>,
    /// Mode segments (for shading the time plots).
    pub modes: Vec<ModeSegment>,
    /// Fault times, s.
    pub faults_s: Vec<f64>,
}

#[derive(Debug, Clone, Default)]
pub struct JointSeries {
    pub label: String,
    pub unit: &'static str,
    pub commanded: Series,
    pub measured: Series,
}

/// Where the review window lies, in absolute log time (ns since the Unix epoch).
#[derive(Debug, Clone, Copy)]
pub struct TimeWindow {
    pub from_ns: u64,
    pub to_ns: u64,
}

impl TimeWindow {
    pub const ALL: TimeWindow = TimeWindow {
        from_ns: 0,
        to_ns: u64::MAX,
    };

    pub(crate) fn contains(&self, t: u64) -> bool {
        t >= self.from_ns && t <= self.to_ns
    }
}

/// Which backbone shapes to keep.
#[derive(Debug, Clone)]
pub enum ShapeTimes {
    /// About this many, spread evenly over the window.
    Spread(usize),
    /// The scenes closest to these absolute times (ns).
    At(Vec<u64>),
}

/// Scenes kept spread over the run: spacing doubles whenever too many are kept.
const MAX_SPREAD_SCENES: usize = 64;

struct SceneKeeper {
    times: ShapeTimes,
    spacing_ns: u64,
    next_ns: u64,
    spread: Vec<(u64, Vec<u8>)>,
    /// For [`ShapeTimes::At`]: the closest scene so far per target.
    closest: Vec<Option<(u64, Vec<u8>)>>,
}

impl SceneKeeper {
    fn new(times: ShapeTimes) -> Self {
        let closest = match &times {
            ShapeTimes::At(t) => vec![None; t.len()],
            ShapeTimes::Spread(_) => Vec::new(),
        };
        SceneKeeper {
            times,
            spacing_ns: 250_000_000,
            next_ns: 0,
            spread: Vec::new(),
            closest,
        }
    }

    fn offer(&mut self, t: u64, data: &[u8]) {
        match &self.times {
            ShapeTimes::Spread(_) => {
                if t < self.next_ns {
                    return;
                }
                self.spread.push((t, data.to_vec()));
                if self.spread.len() > MAX_SPREAD_SCENES {
                    let mut i = 0;
                    self.spread.retain(|_| {
                        i += 1;
                        i % 2 == 1
                    });
                    self.spacing_ns *= 2;
                }
                let last = self.spread.last().map_or(t, |s| s.0);
                self.next_ns = last + self.spacing_ns;
            }
            ShapeTimes::At(targets) => {
                for (k, &target) in targets.iter().enumerate() {
                    let d = t.abs_diff(target);
                    if self.closest[k]
                        .as_ref()
                        .is_none_or(|(bt, _)| d < bt.abs_diff(target))
                    {
                        self.closest[k] = Some((t, data.to_vec()));
                    }
                }
            }
        }
    }

    /// Parses the chosen scenes into shapes.
    fn shapes(self, origin_ns: u64, window_end_ns: u64) -> Vec<Shape> {
        let chosen: Vec<(u64, Vec<u8>)> = match self.times {
            ShapeTimes::At(_) => self.closest.into_iter().flatten().collect(),
            ShapeTimes::Spread(n) => {
                let n = n.max(1);
                let s = self.spread;
                if s.len() <= n {
                    s
                } else {
                    // Evenly spaced in time, the first and the last included.
                    let (first, last) = (s[0].0, s[s.len() - 1].0.min(window_end_ns));
                    let mut picked: Vec<usize> = (0..n)
                        .map(|k| {
                            let target = first
                                + ((last - first) as f64 * k as f64 / (n - 1).max(1) as f64) as u64;
                            (0..s.len())
                                .min_by_key(|&i| s[i].0.abs_diff(target))
                                .unwrap_or(0)
                        })
                        .collect();
                    picked.dedup();
                    picked.into_iter().map(|i| s[i].clone()).collect()
                }
            }
        };
        chosen
            .into_iter()
            .filter_map(|(t, data)| {
                let scene: messages::SceneUpdate = serde_json::from_slice(&data).ok()?;
                let tubes: Vec<Vec<[f64; 3]>> = scene
                    .entities
                    .iter()
                    .flat_map(|e| e.lines.iter())
                    .map(|l| {
                        l.points
                            .iter()
                            .map(|p| [p.x * 1e3, p.y * 1e3, p.z * 1e3])
                            .collect()
                    })
                    .collect();
                Some(Shape {
                    t_s: rel_s(t, origin_ns),
                    tubes,
                })
            })
            .collect()
    }
}

fn rel_s(t: u64, origin: u64) -> f64 {
    (t as i128 - origin as i128) as f64 * 1e-9
}

/// What the analysis needs besides the messages.
#[derive(Debug, Clone)]
pub struct AnalysisOptions {
    pub window: TimeWindow,
    pub ik_failure_residual: f64,
    pub shapes: ShapeTimes,
    /// Tube names, innermost first (from the recorded configuration), for axis labels.
    pub tube_names: Vec<String>,
    pub strain_limit: Option<f64>,
    /// Gather plot data (series, lateness values, shapes).
    pub plots: bool,
}

/// The accumulators of one review pass.
pub struct Analyzer {
    opts: AnalysisOptions,
    origin_ns: u64,
    sequences: BTreeMap<String, SequenceTrack>,
    unreadable: u64,
    // states
    cycles: u64,
    first: Option<(u64, u64)>,
    last: Option<(u64, u64)>,
    cycle_jumps: u64,
    missing_cycles: u64,
    stalls: u64,
    skipped_cycles: u64,
    lost_records: u64,
    recording_gaps: u64,
    unattributed: u64,
    lateness_us: Vec<f64>,
    tubes: usize,
    axes: [ErrorStats; 2 * MAX_TUBES],
    tip_pos: ErrorStats,
    tip_rot: ErrorStats,
    ik_runs: u64,
    ik_iterations_sum: u64,
    ik_iterations: Vec<u32>,
    ik_failures: u64,
    ik_first_failure: Option<u64>,
    ik_residual_max: Extreme,
    stability_min: Extreme,
    strain_max: Extreme,
    modes: Vec<ModeSegment>,
    /// Per mode name, in order of first appearance.
    mode_stats: Vec<(String, ModeAccumulator)>,
    events: Vec<(u64, EventEntry)>,
    commands: Vec<(u64, CommandEntry)>,
    recorder: Option<RecorderStats>,
    drop_warnings: u64,
    can_rx: u64,
    can_tx: u64,
    plots: PlotData,
    scenes: SceneKeeper,
}

impl Analyzer {
    /// `origin_ns`: time 0 of the review (the first control cycle's log time).
    pub fn new(opts: AnalysisOptions, origin_ns: u64) -> Self {
        let scenes = SceneKeeper::new(opts.shapes.clone());
        Analyzer {
            opts,
            origin_ns,
            sequences: BTreeMap::new(),
            unreadable: 0,
            cycles: 0,
            first: None,
            last: None,
            cycle_jumps: 0,
            missing_cycles: 0,
            stalls: 0,
            skipped_cycles: 0,
            lost_records: 0,
            recording_gaps: 0,
            unattributed: 0,
            lateness_us: Vec::new(),
            tubes: 0,
            axes: [ErrorStats::default(); 2 * MAX_TUBES],
            tip_pos: ErrorStats::default(),
            tip_rot: ErrorStats::default(),
            ik_runs: 0,
            ik_iterations_sum: 0,
            ik_iterations: Vec::new(),
            ik_failures: 0,
            ik_first_failure: None,
            ik_residual_max: Extreme::default(),
            stability_min: Extreme::default(),
            strain_max: Extreme::default(),
            modes: Vec::new(),
            mode_stats: Vec::new(),
            events: Vec::new(),
            commands: Vec::new(),
            recorder: None,
            drop_warnings: 0,
            can_rx: 0,
            can_tx: 0,
            plots: PlotData::default(),
            scenes,
        }
    }

    fn rel_ns(&self, t: u64) -> u64 {
        t.saturating_sub(self.origin_ns)
    }

    /// Folds one message in. Health counts every message; the rest only those in the window.
    pub fn add(&mut self, m: Msg<'_>) -> Result<(), ReviewError> {
        match self.sequences.get_mut(&m.channel.topic) {
            Some(s) => s.add(m.header.sequence),
            None => {
                let mut s = SequenceTrack::default();
                s.add(m.header.sequence);
                self.sequences.insert(m.channel.topic.clone(), s);
            }
        }
        let t = m.header.log_time;
        // The recorder's counters are cumulative: the last one counts, whatever the window.
        if m.channel.kind == Topic::Recorder {
            match serde_json::from_slice::<RecorderStats>(m.data) {
                Ok(s) => self.recorder = Some(s),
                Err(_) => self.unreadable += 1,
            }
            return Ok(());
        }
        if !self.opts.window.contains(t) {
            return Ok(());
        }
        let parsed = match m.channel.kind {
            Topic::State => self.add_state(t, m.data),
            Topic::Events => self.add_event(t, m.data),
            Topic::Command => self.add_command(t, m.data),
            Topic::Can => {
                self.add_can(m.data);
                Ok(())
            }
            Topic::Backbone => {
                if self.opts.plots {
                    self.scenes.offer(t, m.data);
                }
                Ok(())
            }
            Topic::Tf | Topic::Recorder | Topic::Other => Ok(()),
        };
        if parsed.is_err() {
            self.unreadable += 1;
        }
        Ok(())
    }

    fn add_state(&mut self, t: u64, data: &[u8]) -> Result<(), serde_json::Error> {
        let s = messages::parse_state_core(data)?;
        self.cycles += 1;
        if self.first.is_none() {
            self.first = Some((s.cycle, t));
        }
        if s.missed_cycles.is_some_and(|m| m > 0) {
            self.stalls += 1;
        }
        if let Some((prev, _)) = self.last {
            if s.cycle > prev + 1 {
                let missing = s.cycle - prev - 1;
                self.cycle_jumps += 1;
                self.missing_cycles += missing;
                // The loop says how many periods it skipped just before this cycle; the rest
                // of the jump are cycles that ran but whose records are not in the file.
                match s.missed_cycles {
                    Some(skipped) => {
                        let skipped = skipped.min(missing);
                        self.skipped_cycles += skipped;
                        if missing > skipped {
                            self.lost_records += missing - skipped;
                            self.recording_gaps += 1;
                        }
                    }
                    None => self.unattributed += missing,
                }
            }
        }
        self.last = Some((s.cycle, t));
        let rel = self.rel_ns(t);
        self.lateness_us.push(s.lateness_ns as f64 * 1e-3);

        // Tracking, per axis.
        let n = s.tubes().min(MAX_TUBES);
        if n > self.tubes {
            self.grow_axes(n);
        }
        for i in 0..n {
            let ct = s.commanded.translation_mm.items[i].0;
            let mt = s.measured.translation_mm.items[i].0;
            let cr = s.commanded.rotation_rad.items[i].0.to_degrees();
            let mr = s.measured.rotation_rad.items[i].0.to_degrees();
            self.axes[2 * i].add(t, ct - mt);
            self.axes[2 * i + 1].add(t, cr - mr);
            if self.opts.plots {
                let j = &mut self.plots.joints;
                j[2 * i].commanded.push(rel, ct);
                j[2 * i].measured.push(rel, mt);
                j[2 * i + 1].commanded.push(rel, cr);
                j[2 * i + 1].measured.push(rel, mr);
            }
        }

        // Tip error.
        let pt = s.tip_target.position_mm.array();
        let pm = s.tip_measured.position_mm.array();
        let dp =
            ((pt[0] - pm[0]).powi(2) + (pt[1] - pm[1]).powi(2) + (pt[2] - pm[2]).powi(2)).sqrt();
        self.tip_pos.add(t, dp);
        let k = match self.mode_stats.iter().rposition(|(m, _)| *m == s.mode) {
            Some(k) => k,
            None => {
                self.mode_stats
                    .push((s.mode.to_string(), ModeAccumulator::default()));
                self.mode_stats.len() - 1
            }
        };
        let acc = &mut self.mode_stats[k].1;
        acc.cycles += 1;
        acc.tip.add(t, dp);
        for i in 0..n {
            acc.translation.add(
                t,
                s.commanded.translation_mm.items[i].0 - s.measured.translation_mm.items[i].0,
            );
            acc.rotation.add(
                t,
                (s.commanded.rotation_rad.items[i].0 - s.measured.rotation_rad.items[i].0)
                    .to_degrees(),
            );
        }
        self.tip_rot.add(
            t,
            quaternion_angle_deg(
                s.tip_target.orientation.array(),
                s.tip_measured.orientation.array(),
            ),
        );
        if self.opts.plots {
            self.plots.tip_error.push(rel, dp);
        }

        // Inverse kinematics.
        if s.ik.iterations > 0 {
            self.ik_runs += 1;
            self.ik_iterations_sum += u64::from(s.ik.iterations);
            self.ik_iterations.push(s.ik.iterations);
            let r = s.ik.residual;
            self.ik_residual_max.max(t, r);
            if !r.is_finite() || r > self.opts.ik_failure_residual {
                self.ik_failures += 1;
                self.ik_first_failure.get_or_insert(t);
            }
        }
        self.stability_min.min(t, s.stability_margin);
        self.strain_max.max(t, s.max_strain);

        // Mode timeline.
        let rel_s = rel_s(t, self.origin_ns);
        match self.modes.last_mut() {
            Some(seg) if seg.mode == s.mode => {
                seg.to_s = rel_s;
                seg.cycles += 1;
            }
            _ => self.modes.push(ModeSegment {
                mode: s.mode.to_string(),
                from_s: rel_s,
                to_s: rel_s,
                first_cycle: s.cycle,
                cycles: 1,
            }),
        }
        Ok(())
    }

    fn grow_axes(&mut self, n: usize) {
        for i in self.tubes..n {
            let name = self
                .opts
                .tube_names
                .get(i)
                .cloned()
                .unwrap_or_else(|| format!("tube {}", i + 1));
            if self.opts.plots {
                self.plots.joints.push(JointSeries {
                    label: format!("{name} translation"),
                    unit: "mm",
                    ..JointSeries::default()
                });
                self.plots.joints.push(JointSeries {
                    label: format!("{name} rotation"),
                    unit: "deg",
                    ..JointSeries::default()
                });
            }
        }
        self.tubes = n;
    }

    fn add_event(&mut self, t: u64, data: &[u8]) -> Result<(), serde_json::Error> {
        let e: messages::Log<'_> = serde_json::from_slice(data)?;
        if e.name == "recorder" && e.message.starts_with("recorder dropped") {
            self.drop_warnings += 1;
        }
        self.events.push((
            t,
            EventEntry {
                t_s: rel_s(t, self.origin_ns),
                level: e.level,
                name: e.name.into_owned(),
                message: e.message.into_owned(),
            },
        ));
        Ok(())
    }

    fn add_command(&mut self, t: u64, data: &[u8]) -> Result<(), serde_json::Error> {
        let c: messages::Command = serde_json::from_slice(data)?;
        let cmd = c
            .request
            .get("cmd")
            .and_then(|v| v.as_str())
            .unwrap_or("?")
            .to_string();
        let ok = c.reply.get("ok").and_then(|v| v.as_bool());
        let error = c.reply.get("error").map(|e| match e.as_str() {
            Some(s) => s.to_string(),
            None => e.to_string(),
        });
        self.commands.push((
            t,
            CommandEntry {
                t_s: rel_s(t, self.origin_ns),
                cmd,
                ok,
                error,
                request: c.request,
            },
        ));
        Ok(())
    }

    fn add_can(&mut self, data: &[u8]) {
        // The direction sits near the start of every frame's JSON: find it without a parse.
        const KEY: &[u8] = b"\"direction\":\"";
        let head = &data[..data.len().min(96)];
        let dir = head
            .windows(KEY.len())
            .position(|w| w == KEY)
            .and_then(|p| head.get(p + KEY.len()).copied())
            .or_else(|| {
                serde_json::from_slice::<messages::CanFrame>(data)
                    .ok()
                    .and_then(|f| f.direction.bytes().next())
            });
        match dir {
            Some(b'r') => self.can_rx += 1,
            Some(b't') => self.can_tx += 1,
            _ => self.unreadable += 1,
        }
    }

    /// The summary and the plot data.
    pub fn finish(mut self, file: &FileInfo, window: Window) -> (Summary, PlotData) {
        let origin = self.origin_ns;
        let period_ns = match (self.first, self.last) {
            (Some((c0, t0)), Some((c1, t1))) if c1 > c0 && t1 > t0 => {
                Some((t1 - t0) as f64 / (c1 - c0) as f64)
            }
            _ => None,
        };
        let duration_s = match (self.first, self.last) {
            (Some((_, t0)), Some((_, t1))) => {
                (t1 - t0) as f64 * 1e-9 + period_ns.unwrap_or(0.0) * 1e-9
            }
            _ => 0.0,
        };
        let late_over_period = period_ns.map_or(0, |p| {
            let p_us = p * 1e-3;
            self.lateness_us.iter().filter(|&&l| l > p_us).count() as u64
        });
        self.lateness_us
            .sort_unstable_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
        let lat = &self.lateness_us;
        let lateness_us = if lat.is_empty() {
            LatenessUs::default()
        } else {
            LatenessUs {
                p50: percentile(lat, 0.5),
                p99: percentile(lat, 0.99),
                p99_9: percentile(lat, 0.999),
                max: lat[lat.len() - 1],
                mean: lat.iter().sum::<f64>() / lat.len() as f64,
            }
        };
        let mut ik_iter = std::mem::take(&mut self.ik_iterations);
        ik_iter.sort_unstable();
        let timing = Timing {
            duration_s,
            cycles: self.cycles,
            first_cycle: self.first.map(|f| f.0),
            last_cycle: self.last.map(|l| l.0),
            nominal_rate_hz: period_ns.map(|p| 1e9 / p),
            achieved_rate_hz: (duration_s > 0.0).then(|| self.cycles as f64 / duration_s),
            lateness_us,
            cycle_jumps: self.cycle_jumps,
            missing_cycles: self.missing_cycles,
            stalls: self.stalls,
            skipped_cycles: self.skipped_cycles,
            lost_records: self.lost_records,
            recording_gaps: self.recording_gaps,
            unattributed: self.unattributed,
            late_by_more_than_a_period: late_over_period,
        };
        let at_s = |t: Option<u64>| t.map(|t| rel_s(t, origin));
        let tracking = (0..self.tubes)
            .flat_map(|i| {
                let name = self
                    .opts
                    .tube_names
                    .get(i)
                    .cloned()
                    .unwrap_or_else(|| format!("tube {}", i + 1));
                [
                    (format!("{name} translation"), "mm", self.axes[2 * i]),
                    (format!("{name} rotation"), "deg", self.axes[2 * i + 1]),
                ]
            })
            .map(|(axis, unit, e)| AxisError {
                axis,
                unit,
                rms: e.rms(),
                max: e.max,
                max_at_s: at_s(e.max_at_ns),
                samples: e.n,
            })
            .collect();
        let tip = TipError {
            position_rms_mm: self.tip_pos.rms(),
            position_max_mm: self.tip_pos.max,
            position_max_at_s: at_s(self.tip_pos.max_at_ns),
            orientation_rms_deg: self.tip_rot.rms(),
            orientation_max_deg: self.tip_rot.max,
            samples: self.tip_pos.n,
        };
        let ik = IkSummary {
            cycles_run: self.ik_runs,
            iterations_mean: if self.ik_runs == 0 {
                0.0
            } else {
                self.ik_iterations_sum as f64 / self.ik_runs as f64
            },
            iterations_p99: ik_iter
                .get(((ik_iter.len() as f64 * 0.99).ceil() as usize).saturating_sub(1))
                .copied()
                .unwrap_or(0),
            iterations_max: ik_iter.last().copied().unwrap_or(0),
            failures: self.ik_failures,
            failure_residual: self.opts.ik_failure_residual,
            residual_max: self.ik_residual_max.value,
            first_failure_s: at_s(self.ik_first_failure),
        };
        let margins = Margins {
            stability_margin_min: self.stability_min.value,
            stability_margin_min_at_s: self
                .stability_min
                .value
                .map(|_| rel_s(self.stability_min.at_ns, origin)),
            max_strain_peak: self.strain_max.value,
            max_strain_peak_at_s: self
                .strain_max
                .value
                .map(|_| rel_s(self.strain_max.at_ns, origin)),
            strain_limit: self.opts.strain_limit,
            strain_margin_min: match (self.opts.strain_limit, self.strain_max.value) {
                (Some(l), Some(s)) => Some(l - s),
                _ => None,
            },
        };
        // Events and commands in log-time order (operator messages and loop events are written
        // by different paths, so file order is only roughly time order).
        self.events.sort_by_key(|e| e.0);
        self.commands.sort_by_key(|c| c.0);
        let events: Vec<EventEntry> = self.events.into_iter().map(|e| e.1).collect();
        let health = Health {
            topics: file
                .channels
                .iter()
                .map(|c| {
                    let s = self.sequences.get(&c.topic).cloned().unwrap_or_default();
                    TopicHealth {
                        topic: c.topic.clone(),
                        messages: s.messages,
                        sequence_gaps: s.gaps,
                        out_of_order: s.out_of_order,
                    }
                })
                .collect(),
            recorder: self.recorder,
            drop_warnings: self.drop_warnings,
            unreadable_messages: self.unreadable + file.orphan_messages,
            can_rx: self.can_rx,
            can_tx: self.can_tx,
        };
        let window_end = self.last.map_or(u64::MAX, |l| l.1);
        self.plots.shapes = self.scenes.shapes(origin, window_end);
        self.plots.lateness_us = self.lateness_us;
        self.plots.modes = self.modes.clone();
        self.plots.faults_s = events
            .iter()
            .filter(|e| e.level >= 4)
            .map(|e| e.t_s)
            .collect();
        let summary = Summary {
            file: FileSummary {
                path: file.path.display().to_string(),
                bytes: file.bytes,
                finished: file.finished,
                complete: file.reached_data_end,
                stopped_by: file.stopped_by.clone(),
                metadata: file.metadata.get("cannula").cloned().unwrap_or_default(),
                messages: file.messages,
            },
            window,
            timing,
            tracking,
            tip,
            ik,
            margins,
            modes: self.modes,
            by_mode: self
                .mode_stats
                .iter()
                .map(|(mode, a)| ModeStats {
                    mode: mode.clone(),
                    cycles: a.cycles,
                    seconds: a.cycles as f64 * period_ns.unwrap_or(0.0) * 1e-9,
                    tip_position_rms_mm: a.tip.rms(),
                    tip_position_max_mm: a.tip.max,
                    translation_rms_mm: a.translation.rms(),
                    rotation_rms_deg: a.rotation.rms(),
                })
                .collect(),
            events,
            commands: self.commands.into_iter().map(|c| c.1).collect(),
            health,
        };
        (summary, self.plots)
    }
}

/// Nearest-rank percentile of sorted values.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Angle between two orientations (quaternions `[x, y, z, w]`, normalised here), degrees.
pub fn quaternion_angle_deg(a: [f64; 4], b: [f64; 4]) -> f64 {
    let na = a.iter().map(|v| v * v).sum::<f64>().sqrt();
    let nb = b.iter().map(|v| v * v).sum::<f64>().sqrt();
    if na == 0.0 || nb == 0.0 {
        return f64::NAN;
    }
    let dot = a.iter().zip(&b).map(|(x, y)| x * y).sum::<f64>() / (na * nb);
    (2.0 * dot.abs().min(1.0).acos()).to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank() {
        let v: Vec<f64> = (1..=1000).map(f64::from).collect();
        assert_eq!(percentile(&v, 0.5), 500.0);
        assert_eq!(percentile(&v, 0.99), 990.0);
        assert_eq!(percentile(&v, 0.999), 999.0);
        assert_eq!(percentile(&v, 1.0), 1000.0);
        assert_eq!(percentile(&[3.0], 0.5), 3.0);
    }

    #[test]
    fn quaternion_angle_is_the_rotation_between() {
        let id = [0.0, 0.0, 0.0, 1.0];
        let h = 0.1f64; // half of 0.2 rad about z
        let q = [0.0, 0.0, h.sin(), h.cos()];
        assert!((quaternion_angle_deg(id, q) - 0.2f64.to_degrees()).abs() < 1e-9);
        // q and -q are the same orientation.
        let neg = [0.0, 0.0, -h.sin(), -h.cos()];
        assert!(quaternion_angle_deg(q, neg).abs() < 1e-6);
    }

    #[test]
    fn sequence_gaps_count_missing_numbers() {
        let mut s = SequenceTrack::default();
        for q in [1, 2, 3, 7, 8, 8, 9] {
            s.add(q);
        }
        assert_eq!(s.gaps, 3);
        assert_eq!(s.out_of_order, 1);
        assert_eq!(s.messages, 7);
    }
}
