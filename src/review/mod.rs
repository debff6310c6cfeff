//! Post-run review of a recording: a summary for people and machines, plots, a self-contained
//! HTML report and CSV export.
//!
//! A review is one linear pass over the file ([`reader`]), so a `NAME.mcap.partial` left by a
//! crash reviews like a finished file up to its last complete chunk. Messages are parsed into
//! typed structs ([`messages`]) and folded into accumulators ([`analysis`]); only bounded plot
//! data is kept ([`series`]). Outputs: [`Summary`] (`Display` for the terminal, `Serialize` for
//! `--json`), [`plot`] (SVG), [`html`] (one page with the plots inline) and [`csv`].
//!
//! Time 0 of every `_s` figure is the log time of the run's first control cycle. A window
//! (`--from`, `--to`) is given in seconds from there or as the text of an operator mark.
//!
//! ```no_run
//! use cannula::review::{review, ReviewOptions};
//!
//! let r = review("runs/2026-12-14T09-52-09Z.mcap".as_ref(), &ReviewOptions::default()).unwrap();
//! println!("{}", r.summary);
//! std::fs::write("report.html", cannula::review::html::report(&r).unwrap()).unwrap();
//! ```

pub mod analysis;
pub mod csv;
pub mod html;
pub mod messages;
pub mod plot;
pub mod reader;
pub mod series;
pub mod summary;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub use analysis::{PlotData, Shape, ShapeTimes, DEFAULT_IK_FAILURE_RESIDUAL};
pub use summary::Summary;

use analysis::{AnalysisOptions, Analyzer, TimeWindow};
use reader::{ChannelInfo, FileInfo, Msg, Topic};

/// Errors of the review.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReviewError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} is not an MCAP file (bad magic)")]
    NotMcap { path: PathBuf },
    #[error("`--{option}`: no mark matches \"{text}\" (marks in this run: {available})")]
    UnknownMark {
        option: &'static str,
        text: String,
        available: String,
    },
    #[error("`--{option}`: \"{text}\" matches {count} different marks; give more of the text")]
    AmbiguousMark {
        option: &'static str,
        text: String,
        count: usize,
    },
    #[error("`--{option}` must be seconds >= 0 or the text of a mark, not \"{value}\"")]
    BadBound { option: &'static str, value: String },
    #[error("the window is empty: --from ({from_s:.3} s) is after --to ({to_s:.3} s)")]
    EmptyWindow { from_s: f64, to_s: f64 },
    #[error("cannot draw the {plot} plot: {reason}")]
    Plot { plot: &'static str, reason: String },
}

/// A window bound: seconds from the first control cycle, or an operator mark's text.
#[derive(Debug, Clone, PartialEq)]
pub enum Bound {
    Seconds(f64),
    Mark(String),
}

impl Bound {
    /// `12.5`, `12.5s` -> seconds; anything else is a mark's text.
    pub fn parse(s: &str) -> Bound {
        let t = s.trim();
        let number = t.strip_suffix('s').unwrap_or(t);
        match number.parse::<f64>() {
            Ok(v) if v.is_finite() => Bound::Seconds(v),
            _ => Bound::Mark(s.to_string()),
        }
    }

    fn text(&self) -> String {
        match self {
            Bound::Seconds(s) => format!("{s} s"),
            Bound::Mark(m) => format!("mark \"{m}\""),
        }
    }
}

/// What to review and what to gather.
#[derive(Debug, Clone)]
pub struct ReviewOptions {
    pub from: Option<Bound>,
    pub to: Option<Bound>,
    /// Residual above which a cycle's IK counts as failed.
    pub ik_failure_residual: f64,
    /// Gather plot data (off for a summary only: a little faster).
    pub plots: bool,
    /// Backbone shapes to draw: seconds from the start (or spread evenly when empty).
    pub shape_times_s: Vec<f64>,
    /// Write CSV files here during the pass.
    pub csv_dir: Option<PathBuf>,
}

impl Default for ReviewOptions {
    fn default() -> Self {
        ReviewOptions {
            from: None,
            to: None,
            ik_failure_residual: DEFAULT_IK_FAILURE_RESIDUAL,
            plots: true,
            shape_times_s: Vec::new(),
            csv_dir: None,
        }
    }
}

/// A finished review.
#[derive(Debug, Clone)]
pub struct Review {
    pub summary: Summary,
    pub plots: PlotData,
    /// CSV files written (path, rows), if asked.
    pub csv_files: Vec<(PathBuf, u64)>,
}

/// Shapes drawn when no times are given.
const DEFAULT_SHAPES: usize = 5;

/// Reviews the recording at `path` (finished `.mcap` or crashed `.mcap.partial`).
pub fn review(path: &Path, options: &ReviewOptions) -> Result<Review, ReviewError> {
    review_source(path, reader::Source::File(path), options)
}

/// Reviews a recording already in memory (`path` names it in the summary).
pub fn review_bytes(
    path: &Path,
    buf: &[u8],
    options: &ReviewOptions,
) -> Result<Review, ReviewError> {
    review_source(path, reader::Source::Bytes(buf), options)
}

fn review_source(
    path: &Path,
    source: reader::Source<'_>,
    options: &ReviewOptions,
) -> Result<Review, ReviewError> {
    // Marks can lie anywhere in the file: find them first, only when a bound names one.
    let uses_marks =
        matches!(options.from, Some(Bound::Mark(_))) || matches!(options.to, Some(Bound::Mark(_)));
    let marks = if uses_marks {
        Some(scan_marks(path, source)?)
    } else {
        None
    };

    let mut pass = Pass {
        options,
        marks: marks.as_ref(),
        pending: Vec::new(),
        state: None,
    };
    let info = reader::read(path, source, |m| pass.message(m))?;
    if pass.state.is_none() {
        // No control cycle at all: time 0 is the first message.
        let origin = pass.pending.iter().map(|p| p.1.log_time).min().unwrap_or(0);
        pass.start(&info, origin)?;
    }
    let mut running = pass.state.take().expect("started above");
    for p in std::mem::take(&mut pass.pending) {
        running.feed(Msg {
            file: &info,
            channel: &p.0,
            header: &p.1,
            data: &p.2,
        })?;
    }
    let (summary, plots) = running.analyzer.finish(&info, running.window);
    let csv_files = match running.csv {
        Some(c) => c.finish()?,
        None => Vec::new(),
    };
    Ok(Review {
        summary,
        plots,
        csv_files,
    })
}

/// `(time, text)` of every operator mark, and the first control cycle's log time.
struct Marks {
    marks: Vec<(u64, String)>,
    origin_ns: Option<u64>,
}

fn scan_marks(path: &Path, source: reader::Source<'_>) -> Result<Marks, ReviewError> {
    let mut marks = Vec::new();
    let mut origin_ns = None;
    reader::read(path, source, |m| {
        match m.channel.kind {
            Topic::State if origin_ns.is_none() => origin_ns = Some(m.header.log_time),
            Topic::Events => {
                if let Ok(e) = serde_json::from_slice::<messages::Log>(m.data) {
                    if e.name == "mark" {
                        marks.push((m.header.log_time, e.message.into_owned()));
                    }
                }
            }
            _ => {}
        }
        Ok(())
    })?;
    marks.sort_by_key(|m| m.0);
    Ok(Marks { marks, origin_ns })
}

fn resolve_mark(option: &'static str, text: &str, marks: &Marks) -> Result<u64, ReviewError> {
    if let Some((t, _)) = marks.marks.iter().find(|(_, m)| m == text) {
        return Ok(*t);
    }
    let matching: Vec<&(u64, String)> = marks
        .marks
        .iter()
        .filter(|(_, m)| m.contains(text))
        .collect();
    let distinct: std::collections::BTreeSet<&str> =
        matching.iter().map(|(_, m)| m.as_str()).collect();
    match distinct.len() {
        0 => Err(ReviewError::UnknownMark {
            option,
            text: text.to_string(),
            available: if marks.marks.is_empty() {
                "none".into()
            } else {
                marks
                    .marks
                    .iter()
                    .map(|(_, m)| format!("\"{m}\""))
                    .collect::<Vec<_>>()
                    .join(", ")
            },
        }),
        1 => Ok(matching[0].0),
        count => Err(ReviewError::AmbiguousMark {
            option,
            text: text.to_string(),
            count,
        }),
    }
}

/// The one pass: buffers the few messages before the first control cycle (whose time is the
/// origin the window is measured from), then feeds everything to the analyzer and the CSV.
struct Pass<'o> {
    options: &'o ReviewOptions,
    marks: Option<&'o Marks>,
    pending: Vec<(ChannelInfo, mcap::records::MessageHeader, Vec<u8>)>,
    state: Option<Running>,
}

/// Messages buffered before the first state before giving up on one (a file without states).
const MAX_PENDING: usize = 100_000;

struct Running {
    window: summary::Window,
    time_window: TimeWindow,
    analyzer: Analyzer,
    csv: Option<csv::CsvExport>,
}

impl Running {
    fn feed(&mut self, m: Msg<'_>) -> Result<(), ReviewError> {
        self.analyzer.add(m)?;
        if let Some(c) = &mut self.csv {
            if self.time_window.contains(m.header.log_time) {
                c.add(m)?;
            }
        }
        Ok(())
    }
}

impl Pass<'_> {
    fn message(&mut self, m: Msg<'_>) -> Result<(), ReviewError> {
        if self.state.is_none() {
            if m.channel.kind == Topic::State || self.pending.len() >= MAX_PENDING {
                let origin = if m.channel.kind == Topic::State {
                    m.header.log_time
                } else {
                    let earliest = self.pending.iter().map(|p| p.1.log_time).min();
                    earliest.unwrap_or(m.header.log_time).min(m.header.log_time)
                };
                self.start(m.file, origin)?;
                let running = self.state.as_mut().expect("just started");
                for p in std::mem::take(&mut self.pending) {
                    running.feed(Msg {
                        file: m.file,
                        channel: &p.0,
                        header: &p.1,
                        data: &p.2,
                    })?;
                }
            } else {
                self.pending
                    .push((m.channel.clone(), *m.header, m.data.to_vec()));
                return Ok(());
            }
        }
        self.state.as_mut().expect("started").feed(m)
    }

    fn start(&mut self, file: &FileInfo, origin_ns: u64) -> Result<(), ReviewError> {
        let origin_ns = self.marks.and_then(|m| m.origin_ns).unwrap_or(origin_ns);
        let o = self.options;
        let bound = |option: &'static str, b: &Option<Bound>, default: u64| match b {
            None => Ok(default),
            Some(Bound::Seconds(s)) if *s >= 0.0 => {
                Ok(origin_ns.saturating_add((s * 1e9).round() as u64))
            }
            Some(Bound::Seconds(s)) => Err(ReviewError::BadBound {
                option,
                value: s.to_string(),
            }),
            Some(Bound::Mark(text)) => resolve_mark(
                option,
                text,
                self.marks.expect("marks scanned when a bound names one"),
            ),
        };
        let from_ns = bound("from", &o.from, 0)?;
        let to_ns = bound("to", &o.to, u64::MAX)?;
        let rel = |t: u64| (t as i128 - origin_ns as i128) as f64 * 1e-9;
        if from_ns > to_ns {
            return Err(ReviewError::EmptyWindow {
                from_s: rel(from_ns),
                to_s: rel(to_ns),
            });
        }
        let time_window = TimeWindow { from_ns, to_ns };
        let config = RecordedConfig::from_metadata(&file.metadata);
        let shapes = if o.shape_times_s.is_empty() {
            ShapeTimes::Spread(DEFAULT_SHAPES)
        } else {
            ShapeTimes::At(
                o.shape_times_s
                    .iter()
                    .map(|s| origin_ns.saturating_add((s.max(0.0) * 1e9).round() as u64))
                    .collect(),
            )
        };
        let analyzer = Analyzer::new(
            AnalysisOptions {
                window: time_window,
                ik_failure_residual: o.ik_failure_residual,
                shapes,
                tube_names: config.tube_names.clone(),
                strain_limit: config.strain_limit,
                plots: o.plots,
            },
            origin_ns,
        );
        let csv = match &o.csv_dir {
            Some(dir) => Some(csv::CsvExport::new(dir, origin_ns, config.tube_names)?),
            None => None,
        };
        let window = summary::Window {
            from_s: o.from.as_ref().map(|_| rel(from_ns)),
            to_s: o.to.as_ref().map(|_| rel(to_ns)),
            from: o.from.as_ref().map(Bound::text),
            to: o.to.as_ref().map(Bound::text),
            origin_ns,
            origin_utc: crate::record::utc_rfc3339(origin_ns),
        };
        self.state = Some(Running {
            window,
            time_window,
            analyzer,
            csv,
        });
        Ok(())
    }
}

/// What the review takes from the configuration recorded in the `cannula.config` metadata.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RecordedConfig {
    /// `[[tubes]] name`, innermost first.
    pub tube_names: Vec<String>,
    /// The smallest `[[tubes]] strain_limit`.
    pub strain_limit: Option<f64>,
}

impl RecordedConfig {
    /// Reads the TOML text (key `text`); a missing or unreadable configuration gives defaults
    /// (the review then names tubes `tube 1`, ... and reports no strain margin).
    pub fn from_metadata(metadata: &BTreeMap<String, BTreeMap<String, String>>) -> Self {
        let Some(text) = metadata.get("cannula.config").and_then(|c| c.get("text")) else {
            return RecordedConfig::default();
        };
        let Ok(table) = text.parse::<toml::Table>() else {
            return RecordedConfig::default();
        };
        let tubes = table
            .get("tubes")
            .or_else(|| table.get("tube"))
            .and_then(|t| t.as_array());
        let mut out = RecordedConfig::default();
        for (i, tube) in tubes.into_iter().flatten().enumerate() {
            let name = tube
                .get("name")
                .and_then(|n| n.as_str())
                .map(str::to_string)
                .unwrap_or_else(|| format!("tube {}", i + 1));
            out.tube_names.push(name);
            if let Some(l) = tube.get("strain_limit").and_then(|v| v.as_float()) {
                out.strain_limit = Some(out.strain_limit.map_or(l, |m: f64| m.min(l)));
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_are_seconds_or_mark_text() {
        assert_eq!(Bound::parse("12.5"), Bound::Seconds(12.5));
        assert_eq!(Bound::parse("3s"), Bound::Seconds(3.0));
        assert_eq!(
            Bound::parse("first target"),
            Bound::Mark("first target".into())
        );
    }

    #[test]
    fn recorded_config_names_tubes_and_takes_the_smallest_strain_limit() {
        let text = "[[tubes]]\nname = \"inner\"\nstrain_limit = 0.08\n[[tubes]]\nname = \"outer\"\nstrain_limit = 0.06\n";
        let mut md = BTreeMap::new();
        md.insert(
            "cannula.config".to_string(),
            BTreeMap::from([("text".to_string(), text.to_string())]),
        );
        let c = RecordedConfig::from_metadata(&md);
        assert_eq!(c.tube_names, vec!["inner", "outer"]);
        assert_eq!(c.strain_limit, Some(0.06));
        assert_eq!(
            RecordedConfig::from_metadata(&BTreeMap::new()),
            RecordedConfig::default()
        );
    }

    #[test]
    fn marks_resolve_exactly_then_by_unique_substring() {
        let marks = Marks {
            marks: vec![
                (10, "start of sweep".into()),
                (20, "end of sweep".into()),
                (30, "start of sweep".into()),
            ],
            origin_ns: Some(0),
        };
        assert_eq!(resolve_mark("from", "start of sweep", &marks).unwrap(), 10);
        assert_eq!(resolve_mark("to", "end", &marks).unwrap(), 20);
        let e = resolve_mark("from", "sweep", &marks)
            .unwrap_err()
            .to_string();
        assert!(e.contains("2 different marks"), "{e}");
        let e = resolve_mark("to", "nothing", &marks)
            .unwrap_err()
            .to_string();
        assert!(e.contains("--to") && e.contains("\"end of sweep\""), "{e}");
    }
}
