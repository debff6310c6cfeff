//! MCAP recording of a run: every control cycle, every CAN frame, every operator command, the
//! events, and derived 3-D views, written by a plain std thread off the control loop.
//!
//! Three ways in, by who is calling:
//! - the control loop holds the [`LoopRecorder`] and pushes fixed-size `Copy` records
//!   ([`StateRecord`], [`CanRecord`], [`LoopEvent`]) into bounded lock-free SPSC rings
//!   (`rtrb`). A push never blocks and never allocates; when a ring is full the record is
//!   dropped and counted, and the counts are recorded on `/cannula/recorder` and as warnings on
//!   `/cannula/events`.
//! - tokio tasks and other threads hold a cloneable [`RecorderHandle`] (a bounded channel into
//!   the writer) for `/cannula/command`, `/cannula/events` and operator marks;
//!   [`tracing_layer::EventLayer`] forwards the daemon's `tracing` warnings and errors there.
//! - the writer thread (`writer.rs`) drains both, serializes JSON, writes `/cannula/tf` and
//!   `/cannula/backbone` from the states (plus an event whenever the state's mode changes, and
//!   the `/cannula/recorder` counters every second), closes a chunk every `flush_interval` (the
//!   loss window after a crash), and on [`Recorder::finish`] writes the summary and renames
//!   `NAME.mcap.partial` to `NAME.mcap`.
//!
//! [`recover`] turns a partial file left by a crash into a valid indexed one.
//!
//! ```
//! use cannula::control::vocabulary::Mode;
//! use cannula::record::{LogLevel, LoopEvent, Recorder, RecorderConfig, StateRecord};
//!
//! let dir = tempfile::tempdir().unwrap();
//! let mut config = RecorderConfig::new(dir.path()); // normally "runs"
//! config.config_toml = "[robot]\nname = \"bench\"\n".into();
//! config.tube_outer_diameters_mm = vec![0.9, 1.5, 2.2];
//! let (recorder, mut rings) = Recorder::start(config, None).unwrap();
//!
//! // Loop thread, every cycle: fill a record in place and push it (never blocks).
//! let mut state = StateRecord::EMPTY;
//! state.cycle = 1;
//! state.mode = Mode::Hold;
//! assert!(rings.push_state(&state));
//! rings.push_event(&LoopEvent::new(state.time_ns, LogLevel::Error, "EMCY").node(3).code(0x8611));
//!
//! // Operator side (clone the handle into tokio tasks).
//! let handle = recorder.handle();
//! handle.command(serde_json::json!({"id": 1, "cmd": "status"}), serde_json::json!({"id": 1, "ok": true})).unwrap();
//! handle.mark("first target reached").unwrap();
//!
//! // Shutdown: drains everything and renames NAME.mcap.partial to NAME.mcap.
//! let summary = recorder.finish().unwrap();
//! assert_eq!(summary.messages["/cannula/state"], 1);
//! assert!(summary.path.extension().unwrap() == "mcap");
//! ```

pub mod messages;
pub mod recover;
pub mod schemas;
pub mod tracing_layer;
pub mod types;
mod writer;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, SyncSender, TrySendError};
use std::sync::{Arc, OnceLock};
use std::thread::JoinHandle;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

pub use messages::{LogLevel, RecorderStats};
pub use types::{
    CanDirection, CanRecord, DriveSample, LoopEvent, StateRecord, TipPose, TubeJoints, MAX_DRIVES,
    MAX_TUBES,
};

/// Topic names: part of the interface (viewers and review tools select by them).
pub mod topics {
    pub const STATE: &str = "/cannula/state";
    pub const CAN: &str = "/cannula/can";
    pub const COMMAND: &str = "/cannula/command";
    pub const EVENTS: &str = "/cannula/events";
    pub const TF: &str = "/cannula/tf";
    pub const BACKBONE: &str = "/cannula/backbone";
    pub const RECORDER: &str = "/cannula/recorder";
}

/// Frame ids used on `/cannula/tf` and `/cannula/backbone`.
pub const BASE_FRAME: &str = "base";
pub const TIP_FRAME: &str = "tip";

/// The extension of a recording still being written (or left by a crash).
pub const PARTIAL_SUFFIX: &str = ".partial";

/// Computes one backbone polyline per tube (points in mm, base frame) for a state; supplied by
/// the kinematics so the recorder does not depend on it. Runs on the writer thread (~30 Hz).
pub type BackboneFn = Box<dyn Fn(&StateRecord) -> Vec<Vec<[f64; 3]>> + Send + 'static>;

/// Chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Compression {
    #[default]
    Zstd,
    Lz4,
    None,
}

/// Everything the recorder needs to start. [`RecorderConfig::new`] gives the defaults.
#[derive(Debug, Clone)]
pub struct RecorderConfig {
    /// Directory of the recordings (created if missing), `runs` by default.
    pub directory: PathBuf,
    /// File name without extension; `None` names it by the UTC start time
    /// (`2026-12-14T09-52-09Z`, with `-1`, `-2`, ... if taken).
    pub file_stem: Option<String>,
    pub compression: Compression,
    /// zstd worker threads; 0 compresses on the writer thread itself (the default: the machine
    /// is small and the loop must keep its core). Capped at [`MAX_COMPRESSION_THREADS`].
    pub compression_threads: u32,
    /// How often the current chunk is closed and the file flushed: the loss window on a crash.
    pub flush_interval: Duration,
    /// Largest uncompressed chunk before the writer closes it early (bounds the writer's memory;
    /// normally the flush timer closes chunks first).
    pub chunk_size_bytes: u64,
    /// `fsync` the file at every flush, so a power loss also loses at most one interval.
    pub sync_on_flush: bool,
    /// Capacity of the state ring, in records (the writer wakes every [`POLL_INTERVAL`]).
    pub state_ring_capacity: usize,
    /// Capacity of the CAN ring, in frames.
    pub can_ring_capacity: usize,
    /// Capacity of the loop's event ring, in events.
    pub event_ring_capacity: usize,
    /// Capacity of the operator-side queue, in messages.
    pub async_queue_capacity: usize,
    /// Rate of `/cannula/backbone` scenes, Hz (0 disables).
    pub backbone_rate_hz: f64,
    /// Rate of `/cannula/tf`, Hz (0 disables; at or above the loop rate: every state).
    pub tf_rate_hz: f64,
    /// Outer diameter of each tube, innermost first, mm: the line thickness of the backbone.
    pub tube_outer_diameters_mm: Vec<f64>,
    /// The full configuration text as loaded (TOML), stored in the `cannula.config` metadata
    /// under `text`.
    pub config_toml: String,
    /// The configuration as resolved (defaults filled in), as JSON, stored under `json`.
    pub config_json: Option<String>,
    /// More key/values for the `cannula` metadata record (e.g. `"mode": "sim"`).
    pub metadata: BTreeMap<String, String>,
}

/// Most zstd worker threads the recorder will start.
pub const MAX_COMPRESSION_THREADS: u32 = 2;
/// How often the writer wakes to drain the rings when nothing else wakes it.
pub const POLL_INTERVAL: Duration = Duration::from_millis(10);

impl RecorderConfig {
    /// Defaults: `runs/`, zstd on the writer thread, 250 ms chunks with fsync, 2 s of state and
    /// CAN at 500 Hz x 13 frames in the rings, backbone at 30 Hz, tf at 100 Hz.
    pub fn new(directory: impl Into<PathBuf>) -> Self {
        RecorderConfig {
            directory: directory.into(),
            file_stem: None,
            compression: Compression::Zstd,
            compression_threads: 0,
            flush_interval: Duration::from_millis(250),
            chunk_size_bytes: 4 * 1024 * 1024,
            sync_on_flush: true,
            state_ring_capacity: 1024,
            can_ring_capacity: 16 * 1024,
            event_ring_capacity: 256,
            async_queue_capacity: 4096,
            backbone_rate_hz: 30.0,
            tf_rate_hz: 100.0,
            tube_outer_diameters_mm: Vec::new(),
            config_toml: String::new(),
            config_json: None,
            metadata: BTreeMap::new(),
        }
    }

    fn validate(&self) -> Result<(), RecordError> {
        let bad = |field: &'static str, reason: &'static str| {
            Err(RecordError::InvalidConfig { field, reason })
        };
        if self.state_ring_capacity == 0 {
            return bad("state_ring_capacity", "must be at least 1");
        }
        if self.can_ring_capacity == 0 {
            return bad("can_ring_capacity", "must be at least 1");
        }
        if self.event_ring_capacity == 0 {
            return bad("event_ring_capacity", "must be at least 1");
        }
        if self.async_queue_capacity == 0 {
            return bad("async_queue_capacity", "must be at least 1");
        }
        if self.chunk_size_bytes < 1024 {
            return bad("chunk_size_bytes", "must be at least 1024");
        }
        if self.flush_interval.is_zero() {
            return bad("flush_interval", "must be longer than zero");
        }
        if !(self.backbone_rate_hz.is_finite() && self.backbone_rate_hz >= 0.0) {
            return bad("backbone_rate_hz", "must be a finite rate >= 0");
        }
        if !(self.tf_rate_hz.is_finite() && self.tf_rate_hz >= 0.0) {
            return bad("tf_rate_hz", "must be a finite rate >= 0");
        }
        if let Some(stem) = &self.file_stem {
            if stem.is_empty() || stem.contains(['/', '\\']) || stem.starts_with('.') {
                return bad("file_stem", "must be a plain non-empty file name");
            }
        }
        Ok(())
    }
}

/// Errors of the recorder and of recovery.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RecordError {
    #[error("recorder config: `{field}` {reason}")]
    InvalidConfig {
        field: &'static str,
        reason: &'static str,
    },
    #[error("cannot create the recording directory {path}: {source}")]
    CreateDirectory {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot create the recording file {path}: {source}")]
    CreateFile {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("MCAP error while {action} {path}: {source}")]
    Mcap {
        action: &'static str,
        path: PathBuf,
        source: mcap::McapError,
    },
    #[error("I/O error while {action} {path}: {source}")]
    Io {
        action: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot serialize a {topic} message: {source}")]
    Serialize {
        topic: &'static str,
        source: serde_json::Error,
    },
    #[error(
        "the recorder's operator queue is full ({capacity} messages): {topic} message dropped"
    )]
    QueueFull {
        topic: &'static str,
        capacity: usize,
    },
    #[error("the recorder has stopped: {topic} message not recorded")]
    Stopped { topic: &'static str },
    #[error("the recorder's writer thread panicked")]
    WriterPanicked,
    #[error("cannot spawn the recorder's writer thread: {0}")]
    Spawn(std::io::Error),
    #[error("{path} is not an MCAP file (bad magic)")]
    NotMcap { path: PathBuf },
    #[error("{path} already exists; refusing to overwrite it")]
    OutputExists { path: PathBuf },
}

/// Drop counters shared by the loop side (increment) and the writer (read).
#[derive(Debug, Default)]
struct DropCounters {
    state: AtomicU64,
    can: AtomicU64,
    event: AtomicU64,
    asynchronous: AtomicU64,
}

/// Whether the writer is still recording: set once, by the writer thread, when it stops on an
/// error (a full disk, a failed write). Shared with every handle so the operator side can say so.
#[derive(Debug, Default)]
struct Health {
    failure: OnceLock<String>,
}

impl Health {
    fn fail(&self, error: &RecordError) {
        // With its causes: "MCAP error while flushing ...: I/O error ...: No space left on device".
        let mut text = error.to_string();
        let mut source = std::error::Error::source(error);
        while let Some(cause) = source {
            let cause_text = cause.to_string();
            if !text.contains(&cause_text) {
                text.push_str(": ");
                text.push_str(&cause_text);
            }
            source = cause.source();
        }
        let _ = self.failure.set(text);
    }
}

/// The loop's end of the recorder: push records, never wait.
///
/// Owned by the control-loop thread (it is `Send`, not `Clone`: each ring has one producer).
pub struct LoopRecorder {
    state: rtrb::Producer<StateRecord>,
    can: Option<CanTap>,
    events: rtrb::Producer<LoopEvent>,
    drops: Arc<DropCounters>,
}

/// The CAN ring of a [`LoopRecorder`], taken out so a bus wrapper can record every frame it
/// sends and receives where it happens. Never blocks, never allocates.
pub struct CanTap {
    can: rtrb::Producer<CanRecord>,
    drops: Arc<DropCounters>,
}

impl CanTap {
    /// Queues a CAN frame record; `false` if the ring was full and it was dropped (counted).
    #[inline]
    pub fn push(&mut self, record: &CanRecord) -> bool {
        match self.can.push(*record) {
            Ok(()) => true,
            Err(rtrb::PushError::Full(_)) => {
                self.drops.can.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }
}

impl LoopRecorder {
    /// Queues a state record; `false` if the ring was full and the record was dropped (counted).
    #[inline]
    pub fn push_state(&mut self, record: &StateRecord) -> bool {
        match self.state.push(*record) {
            Ok(()) => true,
            Err(rtrb::PushError::Full(_)) => {
                self.drops.state.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// Queues a CAN frame record; `false` if the ring was full and it was dropped (counted).
    #[inline]
    pub fn push_can(&mut self, record: &CanRecord) -> bool {
        match &mut self.can {
            Some(tap) => tap.push(record),
            // The tap was taken by a bus wrapper, which records the frames itself.
            None => false,
        }
    }

    /// Hands the CAN ring to a bus wrapper (once); `push_can` records nothing afterwards.
    pub fn take_can_tap(&mut self) -> Option<CanTap> {
        self.can.take()
    }

    /// Queues an event (fault, limit) for `/cannula/events`; `false` if the ring was full and
    /// it was dropped (counted).
    #[inline]
    pub fn push_event(&mut self, event: &LoopEvent) -> bool {
        match self.events.push(*event) {
            Ok(()) => true,
            Err(rtrb::PushError::Full(_)) => {
                self.drops.event.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// State records dropped so far because the ring was full.
    pub fn state_dropped(&self) -> u64 {
        self.drops.state.load(Ordering::Relaxed)
    }

    /// CAN records dropped so far because the ring was full.
    pub fn can_dropped(&self) -> u64 {
        self.drops.can.load(Ordering::Relaxed)
    }

    /// Loop events dropped so far because the ring was full.
    pub fn event_dropped(&self) -> u64 {
        self.drops.event.load(Ordering::Relaxed)
    }
}

/// What the operator side sends to the writer thread.
enum AsyncMessage {
    Command {
        time_ns: u64,
        request: serde_json::Value,
        reply: serde_json::Value,
    },
    Log {
        time_ns: u64,
        level: LogLevel,
        name: String,
        message: String,
        file: &'static str,
        line: u32,
    },
    /// Drain everything, write the summary, rename the file.
    Finish,
}

/// A cloneable handle for the operator side (tokio tasks, supervision): commands, events, marks.
///
/// Every call is a non-blocking `try_send` into a bounded queue; a full queue drops the message,
/// counts it, and returns [`RecordError::QueueFull`].
#[derive(Clone)]
pub struct RecorderHandle {
    tx: SyncSender<AsyncMessage>,
    drops: Arc<DropCounters>,
    health: Arc<Health>,
    capacity: usize,
}

/// Name used for events that do not give one.
pub const EVENT_SOURCE: &str = "cannula";

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

impl RecorderHandle {
    fn send(&self, topic: &'static str, msg: AsyncMessage) -> Result<(), RecordError> {
        match self.tx.try_send(msg) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(_)) => {
                self.drops.asynchronous.fetch_add(1, Ordering::Relaxed);
                Err(RecordError::QueueFull {
                    topic,
                    capacity: self.capacity,
                })
            }
            Err(TrySendError::Disconnected(_)) => Err(RecordError::Stopped { topic }),
        }
    }

    /// Records an operator request and its reply on `/cannula/command`.
    pub fn command(
        &self,
        request: serde_json::Value,
        reply: serde_json::Value,
    ) -> Result<(), RecordError> {
        self.send(
            topics::COMMAND,
            AsyncMessage::Command {
                time_ns: now_ns(),
                request,
                reply,
            },
        )
    }

    /// Records an event (`foxglove.Log`) from `name`, with the caller's file and line.
    #[track_caller]
    pub fn event(
        &self,
        level: LogLevel,
        name: &str,
        message: impl Into<String>,
    ) -> Result<(), RecordError> {
        let at = std::panic::Location::caller();
        self.event_at(level, name, message, at.file(), at.line())
    }

    /// Records an event with an explicit source location (e.g. forwarded from `tracing`).
    pub fn event_at(
        &self,
        level: LogLevel,
        name: &str,
        message: impl Into<String>,
        file: &'static str,
        line: u32,
    ) -> Result<(), RecordError> {
        self.send(
            topics::EVENTS,
            AsyncMessage::Log {
                time_ns: now_ns(),
                level,
                name: name.to_string(),
                message: message.into(),
                file,
                line,
            },
        )
    }

    /// Records an operator's note (the `mark` command) on `/cannula/events`, named `mark`.
    #[track_caller]
    pub fn mark(&self, note: impl Into<String>) -> Result<(), RecordError> {
        self.event(LogLevel::Info, "mark", note)
    }

    /// Why the writer stopped recording (e.g. the disk is full), or `None` while it records.
    /// Once set it stays set: the rest of the run is not in the file.
    pub fn failure(&self) -> Option<&str> {
        self.health.failure.get().map(String::as_str)
    }
}

/// What a finished recording holds.
#[derive(Debug, Clone)]
pub struct RecordingSummary {
    /// The final `.mcap` path.
    pub path: PathBuf,
    /// Messages written per topic.
    pub messages: BTreeMap<String, u64>,
    /// The final counters (drops included).
    pub stats: RecorderStats,
}

/// The running recorder: owns the writer thread. Finish it with [`Recorder::finish`]; dropping
/// it finishes too (errors are then only logged).
pub struct Recorder {
    tx: SyncSender<AsyncMessage>,
    drops: Arc<DropCounters>,
    health: Arc<Health>,
    capacity: usize,
    partial_path: PathBuf,
    thread: Option<JoinHandle<Result<RecordingSummary, RecordError>>>,
}

impl Recorder {
    /// Creates `DIR/NAME.mcap.partial`, writes the header, schemas, channels and metadata, and
    /// starts the writer thread. Returns the recorder and the loop's end of the rings.
    ///
    /// Does file I/O (and an fsync): from async code call it in `spawn_blocking` or before
    /// the runtime starts. The same holds for [`Recorder::finish`], which joins the writer.
    pub fn start(
        config: RecorderConfig,
        backbone: Option<BackboneFn>,
    ) -> Result<(Recorder, LoopRecorder), RecordError> {
        config.validate()?;
        let (state_tx, state_rx) = rtrb::RingBuffer::new(config.state_ring_capacity);
        let (can_tx, can_rx) = rtrb::RingBuffer::new(config.can_ring_capacity);
        let (event_tx, event_rx) = rtrb::RingBuffer::new(config.event_ring_capacity);
        let (tx, rx) = mpsc::sync_channel(config.async_queue_capacity);
        let drops = Arc::new(DropCounters::default());
        let health = Arc::new(Health::default());
        let capacity = config.async_queue_capacity;

        let mut file = writer::open_recording(&config, now_ns())?;
        let partial_path = file.partial_path.clone();
        file.write_preamble(&config)?;
        let state = writer::WriterThread::new(
            file,
            &config,
            backbone,
            (state_rx, can_rx, event_rx),
            rx,
            drops.clone(),
            health.clone(),
        );
        let thread = std::thread::Builder::new()
            .name("cannula-recorder".into())
            .spawn(move || state.run())
            .map_err(RecordError::Spawn)?;
        Ok((
            Recorder {
                tx,
                drops: drops.clone(),
                health,
                capacity,
                partial_path,
                thread: Some(thread),
            },
            LoopRecorder {
                state: state_tx,
                can: Some(CanTap {
                    can: can_tx,
                    drops: drops.clone(),
                }),
                events: event_tx,
                drops,
            },
        ))
    }

    /// A handle for the operator side.
    pub fn handle(&self) -> RecorderHandle {
        RecorderHandle {
            tx: self.tx.clone(),
            drops: self.drops.clone(),
            health: self.health.clone(),
            capacity: self.capacity,
        }
    }

    /// Why the writer stopped recording, or `None` while it records (see
    /// [`RecorderHandle::failure`]).
    pub fn failure(&self) -> Option<&str> {
        self.health.failure.get().map(String::as_str)
    }

    /// The file being written (`NAME.mcap.partial`).
    pub fn partial_path(&self) -> &Path {
        &self.partial_path
    }

    /// Drains the rings and the queue, writes the final stats and the summary, syncs and
    /// renames the file to `NAME.mcap`. Records pushed after this call are not recorded.
    pub fn finish(mut self) -> Result<RecordingSummary, RecordError> {
        self.finish_inner()
    }

    fn finish_inner(&mut self) -> Result<RecordingSummary, RecordError> {
        let Some(thread) = self.thread.take() else {
            return Err(RecordError::Stopped { topic: "finish" });
        };
        // Blocking send is fine here: this is the shutdown path, never the loop. If the writer
        // already stopped (an I/O error), the send fails and join returns its error.
        let _ = self.tx.send(AsyncMessage::Finish);
        thread.join().map_err(|_| RecordError::WriterPanicked)?
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        if self.thread.is_some() {
            if let Err(e) = self.finish_inner() {
                tracing::error!(error = %e, "recording not finished cleanly");
            }
        }
    }
}

/// UTC date and time of ns since the Unix epoch: (year, month, day, hour, minute, second).
fn utc_parts(time_ns: u64) -> (i64, u32, u32, u64, u64, u64) {
    let secs = time_ns / 1_000_000_000;
    let rem = secs % 86_400;
    let (y, m, d) = civil_from_days((secs / 86_400) as i64);
    (y, m, d, rem / 3600, (rem / 60) % 60, rem % 60)
}

/// `YYYY-MM-DDTHH-MM-SSZ` for a time in ns since the Unix epoch (UTC; no colons, so the name
/// is valid on every file system).
pub fn utc_file_stem(time_ns: u64) -> String {
    let (y, m, d, h, mi, s) = utc_parts(time_ns);
    format!("{y:04}-{m:02}-{d:02}T{h:02}-{mi:02}-{s:02}Z")
}

/// RFC 3339 UTC time with nanoseconds, e.g. `2026-12-14T09:52:09.500000000Z`.
pub fn utc_rfc3339(time_ns: u64) -> String {
    let (y, m, d, h, mi, s) = utc_parts(time_ns);
    let ns = time_ns % 1_000_000_000;
    format!("{y:04}-{m:02}-{d:02}T{h:02}:{mi:02}:{s:02}.{ns:09}Z")
}

/// Gregorian date from days since 1970-01-01 (Howard Hinnant's civil-from-days algorithm).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_stem_known_dates() {
        assert_eq!(utc_file_stem(0), "1970-01-01T00-00-00Z");
        // 2026-12-14 09:52:09 UTC
        assert_eq!(
            utc_file_stem(1_797_241_929_500_000_000),
            "2026-12-14T09-52-09Z"
        );
        // Leap day.
        assert_eq!(
            utc_file_stem(951_782_400_000_000_000),
            "2000-02-29T00-00-00Z"
        );
    }

    #[test]
    fn config_errors_name_the_field() {
        let mut c = RecorderConfig::new("runs");
        c.state_ring_capacity = 0;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("state_ring_capacity"), "{e}");
        let mut c = RecorderConfig::new("runs");
        c.file_stem = Some("../x".into());
        assert!(c.validate().unwrap_err().to_string().contains("file_stem"));
    }
}
