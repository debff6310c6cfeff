//! The SDO client: one outstanding expedited or segmented transfer to one node's server.

use std::time::{Duration, Instant};

use super::{
    abort_payload, command_specifier, initiate_payload, multiplexer, padded, AbortCode,
    CCS_DOWNLOAD_SEGMENT, CCS_INITIATE_DOWNLOAD, CCS_INITIATE_UPLOAD, CCS_UPLOAD_SEGMENT, CS_ABORT,
    FLAG_EXPEDITED, FLAG_LAST, FLAG_SIZE, FLAG_TOGGLE, SCS_DOWNLOAD_SEGMENT, SCS_INITIATE_DOWNLOAD,
    SCS_INITIATE_UPLOAD, SCS_UPLOAD_SEGMENT, SDO_MAX_DATA,
};
use crate::can::Frame;
use crate::canopen::{cob, frame, NodeId};

/// Which way a transfer goes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Direction {
    /// Server to client (a read).
    Upload,
    /// Client to server (a write).
    Download,
}

impl std::fmt::Display for Direction {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Direction::Upload => "upload (read)",
            Direction::Download => "download (write)",
        })
    }
}

/// Why an SDO transfer could not be started or did not complete.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum SdoError {
    #[error(
        "SDO to {node}: a {direction} of 0x{index:04X}:{sub:02X} is still outstanding \
         (one transfer at a time per node)"
    )]
    Busy {
        node: NodeId,
        direction: Direction,
        index: u16,
        sub: u8,
    },
    #[error("SDO {direction} of 0x{index:04X}:{sub:02X} on {node} aborted by the server: {code}")]
    Aborted {
        node: NodeId,
        direction: Direction,
        index: u16,
        sub: u8,
        code: AbortCode,
    },
    #[error(
        "SDO {direction} of 0x{index:04X}:{sub:02X} on {node}: no response within {timeout:?}"
    )]
    Timeout {
        node: NodeId,
        direction: Direction,
        index: u16,
        sub: u8,
        timeout: Duration,
    },
    #[error(
        "SDO {direction} of 0x{index:04X}:{sub:02X} on {node}: segment toggle bit not \
         alternated (expected {expected})"
    )]
    ToggleMismatch {
        node: NodeId,
        direction: Direction,
        index: u16,
        sub: u8,
        expected: u8,
    },
    #[error(
        "SDO {direction} of 0x{index:04X}:{sub:02X} on {node}: unexpected response \
         (byte 0 = 0x{byte0:02X}): {reason}"
    )]
    Protocol {
        node: NodeId,
        direction: Direction,
        index: u16,
        sub: u8,
        byte0: u8,
        reason: &'static str,
    },
    #[error(
        "SDO {direction} of 0x{index:04X}:{sub:02X} on {node}: {len} bytes exceed the \
         {max}-byte transfer buffer"
    )]
    TooLarge {
        node: NodeId,
        direction: Direction,
        index: u16,
        sub: u8,
        len: usize,
        max: usize,
    },
    #[error("SDO download of 0x{index:04X}:{sub:02X} on {node}: no data to write")]
    EmptyData { node: NodeId, index: u16, sub: u8 },
}

/// What a received frame (or the passing of time) did to the transfer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SdoOutcome {
    /// Send this frame to the server; the transfer continues.
    Send(Frame),
    /// The upload finished; the value is [`SdoClient::data`] (`len` bytes).
    Uploaded { index: u16, sub: u8, len: usize },
    /// The download finished and the server confirmed it.
    Downloaded { index: u16, sub: u8 },
    /// The transfer failed. When the client is the one ending it (timeout, protocol error), `abort`
    /// is the abort frame to send so the server forgets it too.
    Failed {
        error: SdoError,
        abort: Option<Frame>,
    },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Stage {
    Idle,
    /// Initiate download sent; `segmented` when segments follow the confirmation.
    InitiateDownload {
        segmented: bool,
    },
    /// A download segment carrying `toggle` sent; `sent` bytes out so far including it.
    DownloadSegment {
        sent: usize,
        toggle: bool,
    },
    /// Initiate upload sent.
    InitiateUpload,
    /// Upload segment request carrying `toggle` sent.
    UploadSegment {
        received: usize,
        announced: Option<usize>,
        toggle: bool,
    },
}

/// The SDO client for one node (requests on 0x600 + id, responses on 0x580 + id).
///
/// Sans-IO: [`upload`](Self::upload) / [`download`](Self::download) return the first frame to send;
/// feed every received frame to [`handle`](Self::handle) and call [`poll`](Self::poll) with the
/// current time to detect a silent server. Only one transfer at a time: starting another while
/// one is outstanding is refused with [`SdoError::Busy`]. The timeout applies to each response.
pub struct SdoClient {
    node: NodeId,
    timeout: Duration,
    stage: Stage,
    direction: Direction,
    index: u16,
    sub: u8,
    /// When the outstanding request times out (`None` while idle).
    deadline: Option<Instant>,
    /// Download: the value being written. Upload: the value received so far.
    buffer: [u8; SDO_MAX_DATA],
    /// Length of the value in `buffer` (download total or completed upload).
    len: usize,
}

impl SdoClient {
    /// The client for `node`, waiting at most `timeout` for each response.
    pub fn new(node: NodeId, timeout: Duration) -> SdoClient {
        SdoClient {
            node,
            timeout,
            stage: Stage::Idle,
            direction: Direction::Upload,
            index: 0,
            sub: 0,
            deadline: None,
            buffer: [0; SDO_MAX_DATA],
            len: 0,
        }
    }

    /// The node this client talks to.
    pub fn node(&self) -> NodeId {
        self.node
    }

    /// The per-response timeout.
    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    /// Whether a transfer is outstanding.
    pub fn is_busy(&self) -> bool {
        self.stage != Stage::Idle
    }

    /// The value of the last completed upload.
    pub fn data(&self) -> &[u8] {
        match (self.stage, self.direction) {
            (Stage::Idle, Direction::Upload) => &self.buffer[..self.len],
            _ => &[],
        }
    }

    fn request_id(&self) -> u16 {
        cob::SDO_RX + self.node.get() as u16
    }

    fn response_id(&self) -> u16 {
        cob::SDO_TX + self.node.get() as u16
    }

    fn check_idle(&self) -> Result<(), SdoError> {
        if self.is_busy() {
            return Err(SdoError::Busy {
                node: self.node,
                direction: self.direction,
                index: self.index,
                sub: self.sub,
            });
        }
        Ok(())
    }

    fn begin(&mut self, direction: Direction, index: u16, sub: u8, now: Instant) {
        self.direction = direction;
        self.index = index;
        self.sub = sub;
        self.deadline = Some(now + self.timeout);
    }

    /// Start reading `index:sub`; returns the initiate upload request to send.
    pub fn upload(&mut self, index: u16, sub: u8, now: Instant) -> Result<Frame, SdoError> {
        self.check_idle()?;
        self.begin(Direction::Upload, index, sub, now);
        self.len = 0;
        self.stage = Stage::InitiateUpload;
        let payload = initiate_payload(CCS_INITIATE_UPLOAD << 5, index, sub, [0; 4]);
        Ok(frame(self.request_id(), &payload))
    }

    /// Start writing `data` (little-endian, as on the wire) to `index:sub`: expedited up to 4
    /// bytes, segmented (size indicated) above. Returns the initiate download request to send.
    pub fn download(
        &mut self,
        index: u16,
        sub: u8,
        data: &[u8],
        now: Instant,
    ) -> Result<Frame, SdoError> {
        self.check_idle()?;
        let (node, direction) = (self.node, Direction::Download);
        if data.is_empty() {
            return Err(SdoError::EmptyData { node, index, sub });
        }
        if data.len() > SDO_MAX_DATA {
            return Err(SdoError::TooLarge {
                node,
                direction,
                index,
                sub,
                len: data.len(),
                max: SDO_MAX_DATA,
            });
        }
        self.begin(direction, index, sub, now);
        self.buffer[..data.len()].copy_from_slice(data);
        self.len = data.len();
        let payload = if data.len() <= 4 {
            let unused = (4 - data.len()) as u8;
            let mut d = [0u8; 4];
            d[..data.len()].copy_from_slice(data);
            self.stage = Stage::InitiateDownload { segmented: false };
            let byte0 = (CCS_INITIATE_DOWNLOAD << 5) | (unused << 2) | FLAG_EXPEDITED | FLAG_SIZE;
            initiate_payload(byte0, index, sub, d)
        } else {
            self.stage = Stage::InitiateDownload { segmented: true };
            let byte0 = (CCS_INITIATE_DOWNLOAD << 5) | FLAG_SIZE;
            initiate_payload(byte0, index, sub, (data.len() as u32).to_le_bytes())
        };
        Ok(frame(self.request_id(), &payload))
    }

    /// Give up on the outstanding transfer; returns the abort frame to send, if there was one.
    pub fn cancel(&mut self, code: AbortCode) -> Option<Frame> {
        if !self.is_busy() {
            return None;
        }
        self.stage = Stage::Idle;
        self.len = 0;
        Some(frame(
            self.request_id(),
            &abort_payload(self.index, self.sub, code),
        ))
    }

    /// Check the response timeout: after the deadline the transfer fails with
    /// [`SdoError::Timeout`] and an abort frame (0x05040000) to send.
    pub fn poll(&mut self, now: Instant) -> Option<SdoOutcome> {
        match self.deadline {
            Some(deadline) if self.is_busy() && now >= deadline => {}
            _ => return None,
        }
        let error = SdoError::Timeout {
            node: self.node,
            direction: self.direction,
            index: self.index,
            sub: self.sub,
            timeout: self.timeout,
        };
        let abort = self.cancel(AbortCode::TIMEOUT);
        Some(SdoOutcome::Failed { error, abort })
    }

    /// Feed a received frame. Frames that are not this node's SDO responses, or that arrive while
    /// no transfer is outstanding, return `None`.
    pub fn handle(&mut self, response: &Frame, now: Instant) -> Option<SdoOutcome> {
        if response.id() != self.response_id() || !self.is_busy() || response.is_empty() {
            return None;
        }
        let data = padded(response.data());
        let byte0 = data[0];
        let scs = command_specifier(byte0);
        if scs == CS_ABORT {
            let code = AbortCode(u32::from_le_bytes([data[4], data[5], data[6], data[7]]));
            let error = SdoError::Aborted {
                node: self.node,
                direction: self.direction,
                index: self.index,
                sub: self.sub,
                code,
            };
            self.stage = Stage::Idle;
            self.len = 0;
            return Some(SdoOutcome::Failed { error, abort: None });
        }
        // A late answer to a request this client already gave up on (timed out, aborted and
        // sent again, or moved on to the next object): on a slow bus or a loaded machine it
        // arrives while the next transfer waits. It names another object; ignore it and keep
        // waiting, without extending this transfer's deadline.
        let stale = match self.stage {
            Stage::InitiateDownload { .. } => scs == SCS_INITIATE_DOWNLOAD,
            Stage::InitiateUpload => scs == SCS_INITIATE_UPLOAD,
            _ => false,
        } && multiplexer(&data) != (self.index, self.sub);
        if stale {
            return None;
        }
        self.deadline = Some(now + self.timeout);
        match self.stage {
            Stage::Idle => None,
            Stage::InitiateDownload { segmented } => {
                if scs != SCS_INITIATE_DOWNLOAD {
                    return Some(self.protocol(byte0, "expected an initiate download response"));
                }
                if multiplexer(&data) != (self.index, self.sub) {
                    return Some(self.protocol(byte0, "response names another object"));
                }
                if !segmented {
                    return Some(self.finish_download());
                }
                Some(self.send_download_segment(0, false))
            }
            Stage::DownloadSegment { sent, toggle } => {
                if scs != SCS_DOWNLOAD_SEGMENT {
                    return Some(self.protocol(byte0, "expected a download segment response"));
                }
                if (byte0 & FLAG_TOGGLE != 0) != toggle {
                    return Some(self.toggle_mismatch(toggle));
                }
                if sent == self.len {
                    return Some(self.finish_download());
                }
                Some(self.send_download_segment(sent, !toggle))
            }
            Stage::InitiateUpload => {
                if scs != SCS_INITIATE_UPLOAD {
                    return Some(self.protocol(byte0, "expected an initiate upload response"));
                }
                if multiplexer(&data) != (self.index, self.sub) {
                    return Some(self.protocol(byte0, "response names another object"));
                }
                let size_indicated = byte0 & FLAG_SIZE != 0;
                if byte0 & FLAG_EXPEDITED != 0 {
                    let len = if size_indicated {
                        4 - ((byte0 >> 2) & 0x03) as usize
                    } else {
                        4
                    };
                    self.buffer[..len].copy_from_slice(&data[4..4 + len]);
                    return Some(self.finish_upload(len));
                }
                let announced = if size_indicated {
                    let size = u32::from_le_bytes([data[4], data[5], data[6], data[7]]) as usize;
                    if size > SDO_MAX_DATA {
                        return Some(self.too_large(size));
                    }
                    Some(size)
                } else {
                    None
                };
                Some(self.request_upload_segment(0, announced, false))
            }
            Stage::UploadSegment {
                received,
                announced,
                toggle,
            } => {
                if scs != SCS_UPLOAD_SEGMENT {
                    return Some(self.protocol(byte0, "expected an upload segment response"));
                }
                if (byte0 & FLAG_TOGGLE != 0) != toggle {
                    return Some(self.toggle_mismatch(toggle));
                }
                let count = 7 - ((byte0 >> 1) & 0x07) as usize;
                let total = received + count;
                if total > SDO_MAX_DATA {
                    return Some(self.too_large(total));
                }
                if announced.is_some_and(|size| total > size) {
                    return Some(self.protocol(byte0, "more data than the announced size"));
                }
                self.buffer[received..total].copy_from_slice(&data[1..1 + count]);
                if byte0 & FLAG_LAST == 0 {
                    return Some(self.request_upload_segment(total, announced, !toggle));
                }
                if announced.is_some_and(|size| total != size) {
                    return Some(self.protocol(byte0, "less data than the announced size"));
                }
                Some(self.finish_upload(total))
            }
        }
    }

    fn send_download_segment(&mut self, from: usize, toggle: bool) -> SdoOutcome {
        let count = (self.len - from).min(7);
        let last = from + count == self.len;
        let mut payload = [0u8; 8];
        payload[0] = (CCS_DOWNLOAD_SEGMENT << 5)
            | if toggle { FLAG_TOGGLE } else { 0 }
            | (((7 - count) as u8) << 1)
            | if last { FLAG_LAST } else { 0 };
        payload[1..1 + count].copy_from_slice(&self.buffer[from..from + count]);
        self.stage = Stage::DownloadSegment {
            sent: from + count,
            toggle,
        };
        SdoOutcome::Send(frame(self.request_id(), &payload))
    }

    fn request_upload_segment(
        &mut self,
        received: usize,
        announced: Option<usize>,
        toggle: bool,
    ) -> SdoOutcome {
        self.stage = Stage::UploadSegment {
            received,
            announced,
            toggle,
        };
        let byte0 = (CCS_UPLOAD_SEGMENT << 5) | if toggle { FLAG_TOGGLE } else { 0 };
        SdoOutcome::Send(frame(self.request_id(), &[byte0, 0, 0, 0, 0, 0, 0, 0]))
    }

    fn finish_download(&mut self) -> SdoOutcome {
        self.stage = Stage::Idle;
        self.len = 0;
        SdoOutcome::Downloaded {
            index: self.index,
            sub: self.sub,
        }
    }

    fn finish_upload(&mut self, len: usize) -> SdoOutcome {
        self.stage = Stage::Idle;
        self.len = len;
        SdoOutcome::Uploaded {
            index: self.index,
            sub: self.sub,
            len,
        }
    }

    fn fail(&mut self, error: SdoError, code: AbortCode) -> SdoOutcome {
        let abort = self.cancel(code);
        SdoOutcome::Failed { error, abort }
    }

    fn protocol(&mut self, byte0: u8, reason: &'static str) -> SdoOutcome {
        let error = SdoError::Protocol {
            node: self.node,
            direction: self.direction,
            index: self.index,
            sub: self.sub,
            byte0,
            reason,
        };
        self.fail(error, AbortCode::INVALID_COMMAND)
    }

    fn toggle_mismatch(&mut self, expected: bool) -> SdoOutcome {
        let error = SdoError::ToggleMismatch {
            node: self.node,
            direction: self.direction,
            index: self.index,
            sub: self.sub,
            expected: expected as u8,
        };
        self.fail(error, AbortCode::TOGGLE_BIT_NOT_ALTERNATED)
    }

    fn too_large(&mut self, len: usize) -> SdoOutcome {
        let error = SdoError::TooLarge {
            node: self.node,
            direction: self.direction,
            index: self.index,
            sub: self.sub,
            len,
            max: SDO_MAX_DATA,
        };
        self.fail(error, AbortCode::OUT_OF_MEMORY)
    }
}

impl std::fmt::Debug for SdoClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SdoClient")
            .field("node", &self.node)
            .field("stage", &self.stage)
            .field("direction", &self.direction)
            .field("index", &self.index)
            .field("sub", &self.sub)
            .finish()
    }
}
