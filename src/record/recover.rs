//! Recovery of a recording left by a crash (`NAME.mcap.partial`, no summary, no footer, the
//! last chunk cut short) into a valid indexed `NAME.mcap`.
//!
//! The file is read linearly with the `mcap` crate's chunk-flattening reader (the one under
//! `MessageStream`) with `Options::IgnoreEndMagic`; every schema, channel, metadata record,
//! attachment and complete message is rewritten, in file order, with its original ids,
//! sequence numbers and times. Reading stops at the data end record or at the first record that
//! cannot be read (the cut), and the report says what was kept and where the loss starts.

use std::collections::BTreeMap;
use std::fmt;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use mcap::read::{ChunkFlattener, Options};
use mcap::records::Record;

use super::{RecordError, PARTIAL_SUFFIX};

/// Messages kept on one topic.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicRecovery {
    pub topic: String,
    pub kept: u64,
    /// Sequence numbers missing between the first and last kept message (0 for a recorder
    /// file that was only cut at its end).
    pub sequence_gaps: u64,
    pub first_log_time: u64,
    pub last_log_time: u64,
}

/// What [`recover`] did.
#[derive(Debug, Clone)]
pub struct RecoveryReport {
    pub input: PathBuf,
    pub output: PathBuf,
    pub input_bytes: u64,
    /// End of the last complete top-level record: everything after it is the cut.
    pub complete_bytes: u64,
    /// Whether the input already had its data end record (it was not cut in its data section).
    pub reached_data_end: bool,
    /// The reader's error at the cut, if reading stopped on one.
    pub stopped_by: Option<String>,
    pub schemas: usize,
    pub channels: usize,
    pub metadata: usize,
    pub attachments: usize,
    /// Messages whose channel was never defined (cannot be rewritten).
    pub orphan_messages: u64,
    /// Per topic, by topic name.
    pub topics: Vec<TopicRecovery>,
}

impl RecoveryReport {
    pub fn messages_kept(&self) -> u64 {
        self.topics.iter().map(|t| t.kept).sum()
    }

    /// Bytes after the last complete record (an unfinished chunk, typically).
    pub fn bytes_lost(&self) -> u64 {
        self.input_bytes - self.complete_bytes
    }
}

impl fmt::Display for RecoveryReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "recovered {} -> {}",
            self.input.display(),
            self.output.display()
        )?;
        writeln!(
            f,
            "kept {} messages, {} schemas, {} channels, {} metadata records, {} attachments",
            self.messages_kept(),
            self.schemas,
            self.channels,
            self.metadata,
            self.attachments
        )?;
        for t in &self.topics {
            write!(f, "  {:<22} {:>9} messages", t.topic, t.kept)?;
            if t.kept > 0 {
                let span = t.last_log_time.saturating_sub(t.first_log_time) as f64 * 1e-9;
                write!(f, ", {span:.3} s")?;
            }
            if t.sequence_gaps > 0 {
                write!(f, ", {} missing sequence numbers", t.sequence_gaps)?;
            }
            writeln!(f)?;
        }
        if self.orphan_messages > 0 {
            writeln!(
                f,
                "skipped {} messages on undefined channels",
                self.orphan_messages
            )?;
        }
        if self.reached_data_end {
            writeln!(f, "the data section was complete; nothing was lost")
        } else {
            write!(
                f,
                "lost: the last {} of {} bytes (an incomplete record: the messages after the last \
                 complete chunk)",
                self.bytes_lost(),
                self.input_bytes
            )?;
            if let Some(e) = &self.stopped_by {
                write!(f, "; reading stopped with: {e}")?;
            }
            writeln!(f)
        }
    }
}

/// `NAME.mcap.partial` -> `NAME.mcap`; any other name gets `.recovered.mcap` appended.
pub fn default_output(input: &Path) -> PathBuf {
    let name = input.as_os_str().to_string_lossy();
    match name.strip_suffix(PARTIAL_SUFFIX) {
        Some(stem) if stem.ends_with(".mcap") => PathBuf::from(stem),
        _ => PathBuf::from(format!("{name}.recovered.mcap")),
    }
}

/// End offset of the last complete top-level record (opcode u8, length u64 LE, body), walking
/// from after the magic. Only framing is checked; contents are the reader's business.
fn complete_prefix(buf: &[u8]) -> u64 {
    let mut at = mcap::MAGIC.len();
    while at + 9 <= buf.len() {
        let len = u64::from_le_bytes(buf[at + 1..at + 9].try_into().expect("8 bytes"));
        let Some(end) = (at as u64 + 9).checked_add(len) else {
            break;
        };
        if end > buf.len() as u64 {
            break;
        }
        at = end as usize;
    }
    at.min(buf.len()) as u64
}

/// Rewrites every readable record of `input` into a new indexed MCAP at `output` (which must
/// not exist). The input is read into memory whole.
pub fn recover(input: &Path, output: &Path) -> Result<RecoveryReport, RecordError> {
    let io = |action: &'static str, path: &Path| {
        let path = path.to_path_buf();
        move |source| RecordError::Io {
            action,
            path,
            source,
        }
    };
    let buf = std::fs::read(input).map_err(io("reading", input))?;
    if !buf.starts_with(mcap::MAGIC) {
        return Err(RecordError::NotMcap {
            path: input.to_path_buf(),
        });
    }
    if output.exists() {
        return Err(RecordError::OutputExists {
            path: output.to_path_buf(),
        });
    }
    let file = File::options()
        .write(true)
        .create_new(true)
        .open(output)
        .map_err(|source| RecordError::CreateFile {
            path: output.to_path_buf(),
            source,
        })?;
    let result = rewrite(&buf, BufWriter::new(file), input, output);
    if result.is_err() {
        // Leave no half-written output that looks like a recovered file.
        let _ = std::fs::remove_file(output);
    }
    result
}

fn rewrite(
    buf: &[u8],
    sink: BufWriter<File>,
    input: &Path,
    output: &Path,
) -> Result<RecoveryReport, RecordError> {
    let mcap_err = |action: &'static str| {
        let path = output.to_path_buf();
        move |source| RecordError::Mcap {
            action,
            path,
            source,
        }
    };
    let mut report = RecoveryReport {
        input: input.to_path_buf(),
        output: output.to_path_buf(),
        input_bytes: buf.len() as u64,
        complete_bytes: complete_prefix(buf),
        reached_data_end: false,
        stopped_by: None,
        schemas: 0,
        channels: 0,
        metadata: 0,
        attachments: 0,
        orphan_messages: 0,
        topics: Vec::new(),
    };
    let reader = ChunkFlattener::new_with_options(buf, Options::IgnoreEndMagic.into()).map_err(
        |source| RecordError::Mcap {
            action: "reading",
            path: input.to_path_buf(),
            source,
        },
    )?;

    let mut sink = Some(sink);
    let mut writer: Option<mcap::Writer<BufWriter<File>>> = None;
    // channel id -> (topic, per-topic tally index)
    let mut channels: BTreeMap<u16, usize> = BTreeMap::new();
    let mut tallies: Vec<(TopicRecovery, Option<u32>)> = Vec::new();

    let options = |profile: &str| {
        mcap::WriteOptions::new()
            .profile(profile)
            .library(format!("cannula-recover/{}", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .compression_threads(0)
    };

    for record in reader {
        let record = match record {
            Ok(r) => r,
            Err(e) => {
                report.stopped_by = Some(e.to_string());
                break;
            }
        };
        if writer.is_none() {
            let profile = match &record {
                Record::Header(h) => h.profile.clone(),
                _ => String::new(),
            };
            let s = sink.take().expect("sink used once");
            writer = Some(options(&profile).create(s).map_err(mcap_err("starting"))?);
        }
        let w = writer.as_mut().expect("created above");
        match record {
            Record::Schema { header, data } => {
                w.add_schema_with_id(header.id, &header.name, &header.encoding, &data)
                    .map_err(mcap_err("adding a schema to"))?;
                report.schemas += 1;
            }
            Record::Channel(c) => {
                w.add_channel_with_id(
                    c.id,
                    c.schema_id,
                    &c.topic,
                    &c.message_encoding,
                    &c.metadata,
                )
                .map_err(mcap_err("adding a channel to"))?;
                if let std::collections::btree_map::Entry::Vacant(v) = channels.entry(c.id) {
                    report.channels += 1;
                    let index = match tallies.iter().position(|(t, _)| t.topic == c.topic) {
                        Some(i) => i,
                        None => {
                            tallies.push((
                                TopicRecovery {
                                    topic: c.topic.clone(),
                                    kept: 0,
                                    sequence_gaps: 0,
                                    first_log_time: 0,
                                    last_log_time: 0,
                                },
                                None,
                            ));
                            tallies.len() - 1
                        }
                    };
                    v.insert(index);
                }
            }
            Record::Message { header, data } => {
                let Some(&index) = channels.get(&header.channel_id) else {
                    report.orphan_messages += 1;
                    continue;
                };
                w.write_to_known_channel(&header, &data)
                    .map_err(mcap_err("writing a message to"))?;
                let (t, last_seq) = &mut tallies[index];
                if t.kept == 0 {
                    t.first_log_time = header.log_time;
                }
                t.kept += 1;
                t.first_log_time = t.first_log_time.min(header.log_time);
                t.last_log_time = t.last_log_time.max(header.log_time);
                if let Some(prev) = *last_seq {
                    if header.sequence > prev.wrapping_add(1) {
                        t.sequence_gaps += u64::from(header.sequence - prev - 1);
                    }
                }
                *last_seq = Some(header.sequence);
            }
            Record::Metadata(m) => {
                w.write_metadata(&m)
                    .map_err(mcap_err("writing metadata to"))?;
                report.metadata += 1;
            }
            Record::Attachment { header, data, .. } => {
                w.attach(&mcap::Attachment {
                    log_time: header.log_time,
                    create_time: header.create_time,
                    name: header.name,
                    media_type: header.media_type,
                    data,
                })
                .map_err(mcap_err("writing an attachment to"))?;
                report.attachments += 1;
            }
            Record::DataEnd(_) => {
                report.reached_data_end = true;
                break;
            }
            // Headers, indexes and summary records are rebuilt by the writer.
            _ => {}
        }
    }
    if report.reached_data_end {
        report.complete_bytes = report.input_bytes;
    }

    let mut writer = match writer {
        Some(w) => w,
        None => options("")
            .create(sink.take().expect("sink unused"))
            .map_err(mcap_err("starting"))?,
    };
    writer.finish().map_err(mcap_err("finishing"))?;
    let file = writer
        .into_inner()
        .into_inner()
        .map_err(|e| RecordError::Io {
            action: "flushing",
            path: output.to_path_buf(),
            source: e.into_error(),
        })?;
    file.sync_all().map_err(|source| RecordError::Io {
        action: "syncing",
        path: output.to_path_buf(),
        source,
    })?;
    report.topics = tallies.into_iter().map(|(t, _)| t).collect();
    report.topics.sort_by(|a, b| a.topic.cmp(&b.topic));
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_name_drops_partial() {
        assert_eq!(
            default_output(Path::new("runs/a.mcap.partial")),
            PathBuf::from("runs/a.mcap")
        );
        assert_eq!(
            default_output(Path::new("runs/a.bin")),
            PathBuf::from("runs/a.bin.recovered.mcap")
        );
    }

    #[test]
    fn complete_prefix_stops_at_a_cut_record() {
        let mut buf = mcap::MAGIC.to_vec();
        buf.push(0x01);
        buf.extend_from_slice(&3u64.to_le_bytes());
        buf.extend_from_slice(b"abc");
        let whole = buf.len() as u64;
        buf.push(0x06);
        buf.extend_from_slice(&100u64.to_le_bytes());
        buf.extend_from_slice(&[0; 10]);
        assert_eq!(complete_prefix(&buf), whole);
        // A huge bogus length must not overflow.
        buf.truncate(whole as usize);
        buf.push(0x06);
        buf.extend_from_slice(&u64::MAX.to_le_bytes());
        assert_eq!(complete_prefix(&buf), whole);
    }
}
