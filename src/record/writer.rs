//! The writer thread: owns the MCAP file, drains the loop's rings and the operator queue,
//! serializes every message as JSON, derives tf, backbone, mode-change and drop events, closes
//! a chunk every flush interval and finishes the file on request.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use mcap::records::{MessageHeader, Metadata};

use super::messages::{self, LogLevel, LogMessage, RecorderStats, StatsMessage, Time};
use super::{
    now_ns, schemas, topics, AsyncMessage, BackboneFn, CanRecord, Compression, DropCounters,
    Health, LoopEvent, RecordError, RecorderConfig, RecordingSummary, StateRecord,
    MAX_COMPRESSION_THREADS, PARTIAL_SUFFIX, POLL_INTERVAL,
};
use crate::control::vocabulary::Mode;

/// How often the recorder's own counters are written.
const STATS_INTERVAL: Duration = Duration::from_secs(1);

/// Operator-side messages (commands, events, marks) handled between two drains of the loop's
/// rings: a flood of operator traffic then delays only itself (its queue fills and drops, counted)
/// and never makes the state and CAN rings overflow.
const ASYNC_BUDGET_PER_PASS: usize = 64;

/// The file handle under the MCAP writer: buffered, and `flush` also `fsync`s when asked, so a
/// chunk closed by the timer survives a power loss, not only a crash.
pub(super) struct SyncFile {
    inner: BufWriter<File>,
    sync_on_flush: bool,
}

impl Write for SyncFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.inner.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()?;
        if self.sync_on_flush {
            self.inner.get_ref().sync_data()?;
        }
        Ok(())
    }
}

impl Seek for SyncFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.inner.seek(pos)
    }
}

/// The channels of a recording, in the order they are added.
#[derive(Debug, Clone, Copy)]
enum Ch {
    State = 0,
    Can,
    Command,
    Events,
    Tf,
    Backbone,
    Recorder,
}
const CHANNELS: usize = 7;

impl Ch {
    const ALL: [Ch; CHANNELS] = [
        Ch::State,
        Ch::Can,
        Ch::Command,
        Ch::Events,
        Ch::Tf,
        Ch::Backbone,
        Ch::Recorder,
    ];

    fn topic(self) -> &'static str {
        match self {
            Ch::State => topics::STATE,
            Ch::Can => topics::CAN,
            Ch::Command => topics::COMMAND,
            Ch::Events => topics::EVENTS,
            Ch::Tf => topics::TF,
            Ch::Backbone => topics::BACKBONE,
            Ch::Recorder => topics::RECORDER,
        }
    }

    fn schema(self) -> (&'static str, serde_json::Value) {
        match self {
            Ch::State => (schemas::STATE, schemas::state()),
            Ch::Can => (schemas::CAN_FRAME, schemas::can_frame()),
            Ch::Command => (schemas::COMMAND, schemas::command()),
            Ch::Events => (schemas::LOG, schemas::log()),
            Ch::Tf => (schemas::FRAME_TRANSFORMS, schemas::frame_transforms()),
            Ch::Backbone => (schemas::SCENE_UPDATE, schemas::scene_update()),
            Ch::Recorder => (schemas::RECORDER_STATS, schemas::recorder_stats()),
        }
    }
}

/// An open recording: the MCAP writer with its channel ids and per-channel sequence numbers.
pub(super) struct RecordingFile {
    pub(super) partial_path: PathBuf,
    final_path: PathBuf,
    writer: mcap::Writer<SyncFile>,
    channel_ids: [u16; CHANNELS],
    /// Sequence number of the last message written on each channel (the first is 1).
    sequences: [u32; CHANNELS],
    counts: [u64; CHANNELS],
    start_ns: u64,
}

/// Creates the directory and a fresh `NAME.mcap.partial` with the writer options of `config`.
pub(super) fn open_recording(
    config: &RecorderConfig,
    start_ns: u64,
) -> Result<RecordingFile, RecordError> {
    std::fs::create_dir_all(&config.directory).map_err(|source| RecordError::CreateDirectory {
        path: config.directory.clone(),
        source,
    })?;
    let base = config
        .file_stem
        .clone()
        .unwrap_or_else(|| super::utc_file_stem(start_ns));
    let (file, partial_path, final_path) = create_unique(config, &base)?;

    let mut options = mcap::WriteOptions::new()
        .library(format!("cannula/{}", env!("CARGO_PKG_VERSION")))
        .chunk_size(Some(config.chunk_size_bytes))
        .compression(match config.compression {
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::None => None,
        });
    // Always set: left alone, zstd starts one worker per physical core.
    options = options.compression_threads(config.compression_threads.min(MAX_COMPRESSION_THREADS));
    let sink = SyncFile {
        inner: BufWriter::with_capacity(256 * 1024, file),
        sync_on_flush: config.sync_on_flush,
    };
    let writer = options.create(sink).map_err(|source| RecordError::Mcap {
        action: "starting",
        path: partial_path.clone(),
        source,
    })?;
    Ok(RecordingFile {
        partial_path,
        final_path,
        writer,
        channel_ids: [0; CHANNELS],
        sequences: [0; CHANNELS],
        counts: [0; CHANNELS],
        start_ns,
    })
}

/// Opens `DIR/BASE.mcap.partial` (or `BASE-1`, `BASE-2`, ... when a recording of that name
/// exists, finished or not) with `create_new`, so two recorders never share a file.
fn create_unique(
    config: &RecorderConfig,
    base: &str,
) -> Result<(File, PathBuf, PathBuf), RecordError> {
    for n in 0..1000u32 {
        let stem = if n == 0 {
            base.to_string()
        } else {
            format!("{base}-{n}")
        };
        let final_path = config.directory.join(format!("{stem}.mcap"));
        let partial_path = config
            .directory
            .join(format!("{stem}.mcap{PARTIAL_SUFFIX}"));
        if final_path.exists() {
            continue;
        }
        match OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&partial_path)
        {
            Ok(f) => return Ok((f, partial_path, final_path)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(source) => {
                return Err(RecordError::CreateFile {
                    path: partial_path,
                    source,
                })
            }
        }
    }
    Err(RecordError::CreateFile {
        path: config
            .directory
            .join(format!("{base}.mcap{PARTIAL_SUFFIX}")),
        source: std::io::Error::new(
            std::io::ErrorKind::AlreadyExists,
            "1000 recordings of that name already exist",
        ),
    })
}

impl RecordingFile {
    fn mcap_err(&self, action: &'static str) -> impl FnOnce(mcap::McapError) -> RecordError + '_ {
        move |source| RecordError::Mcap {
            action,
            path: self.partial_path.clone(),
            source,
        }
    }

    /// Schemas, channels and the metadata records, flushed at once so even a run that crashes
    /// in its first second leaves a file that says what it was.
    pub(super) fn write_preamble(&mut self, config: &RecorderConfig) -> Result<(), RecordError> {
        for ch in Ch::ALL {
            let (name, schema) = ch.schema();
            let data = serde_json::to_vec(&schema).map_err(|source| RecordError::Serialize {
                topic: ch.topic(),
                source,
            })?;
            let schema_id =
                self.writer
                    .add_schema(name, "jsonschema", &data)
                    .map_err(|source| RecordError::Mcap {
                        action: "adding a schema to",
                        path: self.partial_path.clone(),
                        source,
                    })?;
            let id = self
                .writer
                .add_channel(schema_id, ch.topic(), "json", &BTreeMap::new())
                .map_err(|source| RecordError::Mcap {
                    action: "adding a channel to",
                    path: self.partial_path.clone(),
                    source,
                })?;
            self.channel_ids[ch as usize] = id;
        }

        let mut info = config.metadata.clone();
        info.insert("version".into(), env!("CARGO_PKG_VERSION").into());
        info.insert("program".into(), env!("CARGO_PKG_NAME").into());
        info.insert("start_time_utc".into(), super::utc_rfc3339(self.start_ns));
        info.insert("start_time_ns".into(), self.start_ns.to_string());
        self.writer
            .write_metadata(&Metadata {
                name: "cannula".into(),
                metadata: info,
            })
            .map_err(self.mcap_err("writing metadata to"))?;
        let mut cfg = BTreeMap::new();
        cfg.insert("format".into(), "toml".into());
        cfg.insert("text".into(), config.config_toml.clone());
        if let Some(json) = &config.config_json {
            cfg.insert("json".into(), json.clone());
        }
        self.writer
            .write_metadata(&Metadata {
                name: "cannula.config".into(),
                metadata: cfg,
            })
            .map_err(self.mcap_err("writing metadata to"))?;
        self.flush()
    }

    fn write(&mut self, ch: Ch, log_time: u64, data: &[u8]) -> Result<(), RecordError> {
        let i = ch as usize;
        let sequence = self.sequences[i].wrapping_add(1);
        let header = MessageHeader {
            channel_id: self.channel_ids[i],
            sequence,
            log_time,
            publish_time: log_time,
        };
        self.writer
            .write_to_known_channel(&header, data)
            .map_err(|source| RecordError::Mcap {
                action: "writing a message to",
                path: self.partial_path.clone(),
                source,
            })?;
        self.sequences[i] = sequence;
        self.counts[i] += 1;
        Ok(())
    }

    /// Closes the current chunk and flushes (and, if configured, syncs) the file.
    fn flush(&mut self) -> Result<(), RecordError> {
        self.writer.flush().map_err(|source| RecordError::Mcap {
            action: "flushing",
            path: self.partial_path.clone(),
            source,
        })
    }

    fn messages_written(&self) -> u64 {
        self.counts.iter().sum()
    }

    /// Summary and footer, sync, rename to the final name.
    fn finish(mut self) -> Result<RecordingSummary, RecordError> {
        self.writer.finish().map_err(|source| RecordError::Mcap {
            action: "finishing",
            path: self.partial_path.clone(),
            source,
        })?;
        let io_err = |action: &'static str, path: &PathBuf| {
            let path = path.clone();
            move |source| RecordError::Io {
                action,
                path,
                source,
            }
        };
        let partial = self.partial_path.clone();
        let sink = self.writer.into_inner();
        let file = sink
            .inner
            .into_inner()
            .map_err(|e| e.into_error())
            .map_err(io_err("flushing", &partial))?;
        file.sync_all().map_err(io_err("syncing", &partial))?;
        drop(file);
        std::fs::rename(&partial, &self.final_path).map_err(io_err("renaming", &partial))?;
        // Make the rename itself durable; failure here only weakens power-loss safety.
        if let Some(dir) = self.final_path.parent() {
            if let Ok(d) = File::open(if dir.as_os_str().is_empty() {
                std::path::Path::new(".")
            } else {
                dir
            }) {
                let _ = d.sync_all();
            }
        }
        let messages = Ch::ALL
            .iter()
            .map(|&ch| (ch.topic().to_string(), self.counts[ch as usize]))
            .collect();
        Ok(RecordingSummary {
            path: self.final_path,
            messages,
            stats: RecorderStats::default(),
        })
    }
}

/// Rate limiter for derived topics, on the states' own clock (so replayed or mock-clock runs
/// decimate the same way). Due times advance by whole periods, so the average rate is exact
/// even when the period is not a multiple of the loop period.
struct Decimator {
    period_ns: Option<u64>,
    next_ns: Option<u64>,
}

impl Decimator {
    fn new(rate_hz: f64) -> Self {
        Decimator {
            period_ns: (rate_hz > 0.0).then(|| ((1e9 / rate_hz) as u64).max(1)),
            next_ns: None,
        }
    }

    fn due(&mut self, t_ns: u64) -> bool {
        let Some(period) = self.period_ns else {
            return false;
        };
        match self.next_ns {
            // Not yet due, unless the clock went back past the last emission.
            Some(next) if t_ns < next && next - t_ns <= period => false,
            Some(next) if t_ns >= next => {
                let after = next + period;
                // After a gap (dropped states, a pause) restart from now instead of bursting.
                self.next_ns = Some(if after <= t_ns { t_ns + period } else { after });
                true
            }
            _ => {
                self.next_ns = Some(t_ns + period);
                true
            }
        }
    }
}

/// The consumer ends of the loop's rings: states, CAN frames, events.
pub(super) type LoopRings = (
    rtrb::Consumer<StateRecord>,
    rtrb::Consumer<CanRecord>,
    rtrb::Consumer<LoopEvent>,
);

pub(super) struct WriterThread {
    file: RecordingFile,
    backbone: Option<BackboneFn>,
    outer_diameters_mm: Vec<f64>,
    state_rx: rtrb::Consumer<StateRecord>,
    can_rx: rtrb::Consumer<CanRecord>,
    event_rx: rtrb::Consumer<LoopEvent>,
    rx: Receiver<AsyncMessage>,
    drops: Arc<DropCounters>,
    health: Arc<Health>,
    buf: Vec<u8>,
    text: String,
    flush_interval: Duration,
    tf: Decimator,
    scene: Decimator,
    last_mode: Option<Mode>,
    reported: RecorderStats,
    stats: RecorderStats,
}

impl WriterThread {
    pub(super) fn new(
        file: RecordingFile,
        config: &RecorderConfig,
        backbone: Option<BackboneFn>,
        (state_rx, can_rx, event_rx): LoopRings,
        rx: Receiver<AsyncMessage>,
        drops: Arc<DropCounters>,
        health: Arc<Health>,
    ) -> Self {
        WriterThread {
            file,
            backbone,
            outer_diameters_mm: config.tube_outer_diameters_mm.clone(),
            state_rx,
            can_rx,
            event_rx,
            rx,
            drops,
            health,
            buf: Vec::with_capacity(4096),
            text: String::new(),
            flush_interval: config.flush_interval,
            tf: Decimator::new(config.tf_rate_hz),
            scene: Decimator::new(config.backbone_rate_hz),
            last_mode: None,
            reported: RecorderStats::default(),
            stats: RecorderStats::default(),
        }
    }

    pub(super) fn run(self) -> Result<RecordingSummary, RecordError> {
        let health = self.health.clone();
        let result = self.run_and_finish();
        if let Err(e) = &result {
            // The partial file stays for `cannula recover`; the loop keeps running and its
            // pushes are counted as drops once the rings fill. The operator side sees `health`.
            health.fail(e);
            tracing::error!(error = %e, "recorder stopped: the rest of the run is not recorded");
        }
        result
    }

    fn run_and_finish(mut self) -> Result<RecordingSummary, RecordError> {
        self.run_until_finish()?;
        self.write_stats(now_ns())?;
        let stats = self.stats;
        let mut summary = self.file.finish()?;
        summary.stats = stats;
        Ok(summary)
    }

    fn run_until_finish(&mut self) -> Result<(), RecordError> {
        let mut last_flush = Instant::now();
        let mut last_stats = Instant::now();
        loop {
            let mut finish = match self.rx.recv_timeout(POLL_INTERVAL) {
                Ok(msg) => self.handle_async(msg)?,
                Err(RecvTimeoutError::Timeout) => false,
                // Every handle and the recorder are gone: finish what we have.
                Err(RecvTimeoutError::Disconnected) => true,
            };
            // The loop's rings first, then a bounded share of the operator queue.
            self.drain_rings()?;
            if !finish {
                finish = self.drain_async_budget(ASYNC_BUDGET_PER_PASS)?;
                self.drain_rings()?;
            }
            if finish {
                // The queue may still hold messages sent before the finish request.
                self.drain_async()?;
                self.report_drops()?;
                return Ok(());
            }
            if last_stats.elapsed() >= STATS_INTERVAL {
                last_stats = Instant::now();
                self.report_drops()?;
                self.write_stats(now_ns())?;
            }
            if last_flush.elapsed() >= self.flush_interval {
                last_flush = Instant::now();
                self.file.flush()?;
            }
        }
    }

    /// Handles at most `budget` queued operator messages without waiting; `true` if a finish
    /// was requested.
    fn drain_async_budget(&mut self, budget: usize) -> Result<bool, RecordError> {
        for _ in 0..budget {
            match self.rx.try_recv() {
                Ok(msg) => {
                    if self.handle_async(msg)? {
                        return Ok(true);
                    }
                }
                Err(_) => break,
            }
        }
        Ok(false)
    }

    /// Handles queued operator messages without waiting; `true` if a finish was requested.
    fn drain_async(&mut self) -> Result<bool, RecordError> {
        let mut finish = false;
        while let Ok(msg) = self.rx.try_recv() {
            finish |= self.handle_async(msg)?;
        }
        Ok(finish)
    }

    fn handle_async(&mut self, msg: AsyncMessage) -> Result<bool, RecordError> {
        match msg {
            AsyncMessage::Command {
                time_ns,
                request,
                reply,
            } => {
                let m = messages::CommandMessage {
                    timestamp: Time::from_ns(time_ns),
                    request: &request,
                    reply: &reply,
                };
                self.write_json(Ch::Command, time_ns, &m)?;
            }
            AsyncMessage::Log {
                time_ns,
                level,
                name,
                message,
                file,
                line,
            } => self.write_log(time_ns, level, &name, &message, file, line)?,
            AsyncMessage::Finish => return Ok(true),
        }
        Ok(false)
    }

    fn drain_rings(&mut self) -> Result<(), RecordError> {
        // Bounded passes: a loop pushing faster than we write cannot keep us here forever
        // (the timers above must still run). Events first: they explain the states after them.
        for _ in 0..self.event_rx.slots() {
            let Ok(e) = self.event_rx.pop() else { break };
            let mut text = std::mem::take(&mut self.text);
            text.clear();
            e.describe(&mut text);
            let r = self.write_log(e.time_ns, e.level, "control", &text, e.file, e.line);
            self.text = text;
            r?;
        }
        let states = self.state_rx.slots();
        for _ in 0..states {
            let Ok(s) = self.state_rx.pop() else { break };
            self.write_state(&s)?;
        }
        let frames = self.can_rx.slots();
        for _ in 0..frames {
            let Ok(c) = self.can_rx.pop() else { break };
            self.buf.clear();
            messages::write_can(&mut self.buf, &c).map_err(|source| RecordError::Serialize {
                topic: topics::CAN,
                source,
            })?;
            self.file.write(Ch::Can, c.time_ns, &self.buf)?;
            self.stats.can_written += 1;
        }
        Ok(())
    }

    fn write_state(&mut self, s: &StateRecord) -> Result<(), RecordError> {
        self.buf.clear();
        messages::write_state(&mut self.buf, s).map_err(|source| RecordError::Serialize {
            topic: topics::STATE,
            source,
        })?;
        self.file.write(Ch::State, s.time_ns, &self.buf)?;
        self.stats.state_written += 1;

        if self.last_mode != Some(s.mode) {
            let (level, text) = match self.last_mode {
                None => (
                    LogLevel::Info,
                    format!("mode {} at cycle {}", s.mode, s.cycle),
                ),
                Some(old) => (
                    if s.mode == Mode::Fault {
                        LogLevel::Error
                    } else {
                        LogLevel::Info
                    },
                    format!("mode {old} -> {} at cycle {}", s.mode, s.cycle),
                ),
            };
            self.last_mode = Some(s.mode);
            self.write_log(s.time_ns, level, "control", &text, file!(), line!())?;
        }
        if self.tf.due(s.time_ns) && s.tip_measured.is_finite() {
            let tf = messages::tip_transform(s);
            self.write_json(Ch::Tf, s.time_ns, &tf)?;
        }
        if self.backbone.is_some() && self.scene.due(s.time_ns) {
            let f = self.backbone.as_ref().expect("checked above");
            // A panicking kinematics callback must not end the recording of the run: the
            // backbone topic stops, with an error event saying why, and everything else goes on.
            match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(s))) {
                Ok(tubes) => {
                    let scene =
                        messages::backbone_scene(s.time_ns, &tubes, &self.outer_diameters_mm);
                    self.write_json(Ch::Backbone, s.time_ns, &scene)?;
                }
                Err(panic) => {
                    self.backbone = None;
                    let why = panic
                        .downcast_ref::<&str>()
                        .map(|m| m.to_string())
                        .or_else(|| panic.downcast_ref::<String>().cloned())
                        .unwrap_or_else(|| "unknown panic".into());
                    let text = format!(
                        "backbone callback panicked at cycle {} ({why}); /cannula/backbone stops",
                        s.cycle
                    );
                    tracing::error!("{text}");
                    self.write_log(
                        s.time_ns,
                        LogLevel::Error,
                        "recorder",
                        &text,
                        file!(),
                        line!(),
                    )?;
                }
            }
        }
        Ok(())
    }

    fn write_json<T: serde::Serialize>(
        &mut self,
        ch: Ch,
        time_ns: u64,
        value: &T,
    ) -> Result<(), RecordError> {
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, value).map_err(|source| RecordError::Serialize {
            topic: ch.topic(),
            source,
        })?;
        self.file.write(ch, time_ns, &self.buf)
    }

    fn write_log(
        &mut self,
        time_ns: u64,
        level: LogLevel,
        name: &str,
        message: &str,
        file: &str,
        line: u32,
    ) -> Result<(), RecordError> {
        let m = LogMessage {
            timestamp: Time::from_ns(time_ns),
            level: level as u8,
            message,
            name,
            file,
            line,
        };
        self.write_json(Ch::Events, time_ns, &m)
    }

    /// Copies the loop's and the operator side's drop counters into the stats.
    fn update_drops(&mut self) {
        self.stats.state_dropped = self.drops.state.load(Ordering::Relaxed);
        self.stats.can_dropped = self.drops.can.load(Ordering::Relaxed);
        self.stats.event_dropped = self.drops.event.load(Ordering::Relaxed);
        self.stats.async_dropped = self.drops.asynchronous.load(Ordering::Relaxed);
    }

    /// A warning event for every kind of record dropped since the last report.
    fn report_drops(&mut self) -> Result<(), RecordError> {
        self.update_drops();
        let (now, was) = (self.stats, self.reported);
        let kinds = [
            (
                "state records (ring full)",
                now.state_dropped,
                was.state_dropped,
            ),
            ("CAN records (ring full)", now.can_dropped, was.can_dropped),
            (
                "loop events (ring full)",
                now.event_dropped,
                was.event_dropped,
            ),
            (
                "operator messages (queue full)",
                now.async_dropped,
                was.async_dropped,
            ),
        ];
        let t = now_ns();
        for (what, total, before) in kinds {
            if total > before {
                let text = format!(
                    "recorder dropped {} {what}, {total} in total",
                    total - before
                );
                tracing::warn!("{text}");
                self.write_log(t, LogLevel::Warning, "recorder", &text, file!(), line!())?;
            }
        }
        self.reported = self.stats;
        Ok(())
    }

    fn write_stats(&mut self, time_ns: u64) -> Result<(), RecordError> {
        self.update_drops();
        self.stats.messages_written =
            self.file.messages_written() - self.file.counts[Ch::Recorder as usize];
        let m = StatsMessage {
            timestamp: Time::from_ns(time_ns),
            stats: self.stats,
        };
        self.write_json(Ch::Recorder, time_ns, &m)
    }
}

#[cfg(test)]
mod tests {
    use super::Decimator;

    #[test]
    fn decimator_keeps_the_average_rate() {
        let mut d = Decimator::new(30.0);
        let n = (0..1500u64).filter(|c| d.due(c * 2_000_000)).count();
        assert_eq!(n, 90);
        let mut d = Decimator::new(100.0);
        assert_eq!((0..1500u64).filter(|c| d.due(c * 2_000_000)).count(), 300);
        let mut off = Decimator::new(0.0);
        assert!(!off.due(0));
    }

    #[test]
    fn decimator_restarts_after_a_gap_or_a_clock_jump() {
        let mut d = Decimator::new(100.0);
        assert!(d.due(0));
        assert!(!d.due(5_000_000));
        assert!(d.due(1_000_000_000));
        assert!(!d.due(1_002_000_000));
        // Back in time by more than a period: emit and restart.
        assert!(d.due(10_000_000));
        assert!(!d.due(12_000_000));
    }
}
