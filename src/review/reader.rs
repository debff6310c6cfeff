//! Linear reading of a recording, finished or cut short by a crash.
//!
//! The whole file is read once from start to end (the `mcap` crate's sans-IO linear reader,
//! end magic optional), so a `NAME.mcap.partial` with no summary and a half-written last
//! chunk reads exactly like a finished file up to its cut. Channels and metadata are collected
//! as they appear; each message is handed to a callback with its topic already resolved.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mcap::records::{MessageHeader, Record};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

use super::ReviewError;
use crate::record::topics;

/// The topics the review understands; anything else is [`Topic::Other`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Topic {
    State,
    Can,
    Command,
    Events,
    Tf,
    Backbone,
    Recorder,
    Other,
}

impl Topic {
    pub fn of(name: &str) -> Topic {
        match name {
            topics::STATE => Topic::State,
            topics::CAN => Topic::Can,
            topics::COMMAND => Topic::Command,
            topics::EVENTS => Topic::Events,
            topics::TF => Topic::Tf,
            topics::BACKBONE => Topic::Backbone,
            topics::RECORDER => Topic::Recorder,
            _ => Topic::Other,
        }
    }
}

/// A channel as declared in the file.
#[derive(Debug, Clone)]
pub struct ChannelInfo {
    pub id: u16,
    pub topic: String,
    pub kind: Topic,
    pub message_encoding: String,
}

/// One message as handed to the callback.
#[derive(Debug, Clone, Copy)]
pub struct Msg<'a> {
    /// What has been read of the file so far (its metadata come before the messages).
    pub file: &'a FileInfo,
    pub channel: &'a ChannelInfo,
    pub header: &'a MessageHeader,
    pub data: &'a [u8],
}

/// What the reader learnt about the file itself.
#[derive(Debug, Clone, Default)]
pub struct FileInfo {
    pub path: PathBuf,
    pub bytes: u64,
    /// The data end record was reached: the file was not cut in its data section.
    pub reached_data_end: bool,
    /// The footer and closing magic were present (a cleanly finished recording).
    pub finished: bool,
    /// The reader's error at the cut, if reading stopped on one (a crash's half-written chunk).
    pub stopped_by: Option<String>,
    /// Metadata records by name (`cannula`, `cannula.config`).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    pub channels: Vec<ChannelInfo>,
    /// Messages on channels that were never declared (a damaged file).
    pub orphan_messages: u64,
    pub messages: u64,
}

/// Reads `path` into memory (recordings are compressed: a ten-minute run is tens of MB).
pub fn load(path: &Path) -> Result<Vec<u8>, ReviewError> {
    let buf = std::fs::read(path).map_err(|source| ReviewError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    if !buf.starts_with(mcap::MAGIC) {
        return Err(ReviewError::NotMcap {
            path: path.to_path_buf(),
        });
    }
    Ok(buf)
}

/// Streams every message of `buf` through `on_message`, in file order.
///
/// Reading stops quietly at the first unreadable record (the cut of a crashed recording): the
/// returned [`FileInfo`] says where and why. An error from the callback stops reading and is
/// returned.
pub fn read(
    path: &Path,
    buf: &[u8],
    mut on_message: impl FnMut(Msg<'_>) -> Result<(), ReviewError>,
) -> Result<FileInfo, ReviewError> {
    let mut info = FileInfo {
        path: path.to_path_buf(),
        bytes: buf.len() as u64,
        ..FileInfo::default()
    };
    // The sans-IO reader hands out each record borrowed from its own buffer (chunks are
    // decompressed there), so no message is copied on its way to the callback.
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_end_magic(true)
            .with_record_length_limit(buf.len()),
    );
    let mut rest = buf;
    // Channel ids are small integers assigned in order: index a vector by them.
    let mut by_id: Vec<Option<usize>> = Vec::new();
    while let Some(event) = reader.next_event() {
        let (opcode, data) = match event {
            Ok(LinearReadEvent::ReadRequest(need)) => {
                let n = need.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
                continue;
            }
            Ok(LinearReadEvent::Record { opcode, data }) => (opcode, data),
            Err(e) => {
                info.stopped_by = Some(e.to_string());
                break;
            }
        };
        let record = match mcap::parse_record(opcode, data) {
            Ok(r) => r,
            Err(e) => {
                info.stopped_by = Some(e.to_string());
                break;
            }
        };
        match record {
            Record::Channel(c) => {
                let slot = c.id as usize;
                if by_id.len() <= slot {
                    by_id.resize(slot + 1, None);
                }
                if by_id[slot].is_none() {
                    by_id[slot] = Some(info.channels.len());
                    info.channels.push(ChannelInfo {
                        id: c.id,
                        kind: Topic::of(&c.topic),
                        topic: c.topic,
                        message_encoding: c.message_encoding,
                    });
                }
            }
            Record::Message { header, data } => {
                let Some(index) = by_id.get(header.channel_id as usize).copied().flatten() else {
                    info.orphan_messages += 1;
                    continue;
                };
                info.messages += 1;
                on_message(Msg {
                    file: &info,
                    channel: &info.channels[index],
                    header: &header,
                    data: &data,
                })?;
            }
            Record::Metadata(m) => {
                info.metadata.insert(m.name, m.metadata);
            }
            Record::DataEnd(_) => info.reached_data_end = true,
            Record::Footer(_) => info.finished = true,
            _ => {}
        }
    }
    Ok(info)
}
