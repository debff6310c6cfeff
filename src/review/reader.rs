//! Linear reading of a recording, finished or cut short by a crash.
//!
//! The whole file is read once from start to end (the `mcap` crate's sans-IO linear reader,
//! end magic optional), so a `NAME.mcap.partial` with no summary and a half-written last
//! chunk reads exactly like a finished file up to its cut. Channels and metadata are collected
//! as they appear; each message is handed to a callback with its topic already resolved.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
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

/// Where a recording is read from: its file (streamed, so memory stays flat however long the
/// run) or bytes already in memory.
#[derive(Debug, Clone, Copy)]
pub enum Source<'a> {
    File(&'a Path),
    Bytes(&'a [u8]),
}

impl<'a> Source<'a> {
    /// Opens the recording after checking its magic; returns the byte stream and its length.
    pub fn open(&self, path: &Path) -> Result<(Box<dyn Read + 'a>, u64), ReviewError> {
        let read_err = |source| ReviewError::Read {
            path: path.to_path_buf(),
            source,
        };
        let not_mcap = || ReviewError::NotMcap {
            path: path.to_path_buf(),
        };
        match *self {
            Source::Bytes(buf) => {
                if !buf.starts_with(mcap::MAGIC) {
                    return Err(not_mcap());
                }
                Ok((Box::new(buf), buf.len() as u64))
            }
            Source::File(file) => {
                let mut f = File::open(file).map_err(read_err)?;
                let len = f.metadata().map_err(read_err)?.len();
                let mut magic = [0u8; 8];
                let got = f.read(&mut magic).map_err(read_err)?;
                if got < magic.len() && f.read_exact(&mut magic[got..]).is_err()
                    || magic[..] != mcap::MAGIC[..]
                {
                    return Err(not_mcap());
                }
                f.seek(SeekFrom::Start(0)).map_err(read_err)?;
                Ok((Box::new(BufReader::with_capacity(1 << 20, f)), len))
            }
        }
    }
}

/// Streams every message of the recording through `on_message`, in file order.
///
/// Reading stops quietly at the first unreadable record (the cut of a crashed recording): the
/// returned [`FileInfo`] says where and why. An error from the callback stops reading and is
/// returned.
pub fn read(
    path: &Path,
    source: Source<'_>,
    mut on_message: impl FnMut(Msg<'_>) -> Result<(), ReviewError>,
) -> Result<FileInfo, ReviewError> {
    let (mut input, bytes) = source.open(path)?;
    let mut info = FileInfo {
        path: path.to_path_buf(),
        bytes,
        ..FileInfo::default()
    };
    // The sans-IO reader hands out each record borrowed from its own buffer (chunks are
    // decompressed there), so no message is copied on its way to the callback.
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_end_magic(true)
            .with_record_length_limit(usize::try_from(bytes).unwrap_or(usize::MAX)),
    );
    // Channel ids are small integers assigned in order: index a vector by them.
    let mut by_id: Vec<Option<usize>> = Vec::new();
    while let Some(event) = reader.next_event() {
        let (opcode, data) = match event {
            Ok(LinearReadEvent::ReadRequest(need)) => {
                // 0 bytes read means the end of the file (a cut file ends mid-record).
                let n = read_some(&mut input, reader.insert(need)).map_err(|source| {
                    ReviewError::Read {
                        path: path.to_path_buf(),
                        source,
                    }
                })?;
                reader.notify_read(n);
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

/// One `read`, retried on interruption.
fn read_some(input: &mut dyn Read, dst: &mut [u8]) -> std::io::Result<usize> {
    loop {
        match input.read(dst) {
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            r => return r,
        }
    }
}
