//! The SDO server: answers a client's requests from an [`ObjectDictionary`].

use super::{
    abort_payload, command_specifier, initiate_payload, multiplexer, padded, AbortCode,
    ObjectDictionary, CCS_DOWNLOAD_SEGMENT, CCS_INITIATE_DOWNLOAD, CCS_INITIATE_UPLOAD,
    CCS_UPLOAD_SEGMENT, CS_ABORT, FLAG_EXPEDITED, FLAG_LAST, FLAG_SIZE, FLAG_TOGGLE,
    SCS_DOWNLOAD_SEGMENT, SCS_INITIATE_DOWNLOAD, SCS_INITIATE_UPLOAD, SCS_UPLOAD_SEGMENT,
    SDO_MAX_DATA,
};
use crate::can::Frame;
use crate::canopen::{cob, frame, NodeId};

/// What the server is in the middle of.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Transfer {
    Idle,
    /// Segmented download: bytes received so far are in the buffer.
    Download {
        index: u16,
        sub: u8,
        received: usize,
        announced: Option<usize>,
        toggle: bool,
    },
    /// Segmented upload: the value is in the buffer, `sent` bytes of it already sent.
    Upload {
        index: u16,
        sub: u8,
        len: usize,
        sent: usize,
        toggle: bool,
    },
}

/// The SDO server of one node (requests on 0x600 + id, responses on 0x580 + id).
///
/// Expedited and segmented transfers both ways; a new initiate request always starts afresh (a
/// client that gave up on a transfer can begin another), an abort from the client ends the
/// current one silently. No allocation: the transfer buffer is part of the server.
pub struct SdoServer {
    node: NodeId,
    transfer: Transfer,
    buffer: [u8; SDO_MAX_DATA],
}

impl SdoServer {
    /// The server of `node`, idle.
    pub fn new(node: NodeId) -> SdoServer {
        SdoServer {
            node,
            transfer: Transfer::Idle,
            buffer: [0; SDO_MAX_DATA],
        }
    }

    /// The node this server answers for.
    pub fn node(&self) -> NodeId {
        self.node
    }

    /// COB-ID the server listens on (0x600 + node).
    pub fn request_cob_id(&self) -> u16 {
        cob::SDO_RX + self.node.get() as u16
    }

    /// COB-ID the server answers on (0x580 + node).
    pub fn response_cob_id(&self) -> u16 {
        cob::SDO_TX + self.node.get() as u16
    }

    /// Whether a segmented transfer is in progress.
    pub fn is_busy(&self) -> bool {
        self.transfer != Transfer::Idle
    }

    /// Forget any transfer in progress (e.g. on NMT reset communication).
    pub fn reset(&mut self) {
        self.transfer = Transfer::Idle;
    }

    /// Handle one received frame. Frames not addressed to this server return `None`; requests
    /// return the response (or abort) to send.
    pub fn handle<O: ObjectDictionary + ?Sized>(
        &mut self,
        request: &Frame,
        od: &mut O,
    ) -> Option<Frame> {
        if request.id() != self.request_cob_id() || request.is_empty() {
            return None;
        }
        let data = padded(request.data());
        let payload = match command_specifier(data[0]) {
            CCS_INITIATE_DOWNLOAD => self.initiate_download(&data, od),
            CCS_DOWNLOAD_SEGMENT => self.download_segment(&data, od),
            CCS_INITIATE_UPLOAD => self.initiate_upload(&data, od),
            CCS_UPLOAD_SEGMENT => self.upload_segment(&data),
            CS_ABORT => {
                self.transfer = Transfer::Idle;
                return None;
            }
            // Block transfers (5, 6) and reserved specifiers are not supported.
            _ => {
                let (index, sub) = multiplexer(&data);
                self.abort(index, sub, AbortCode::INVALID_COMMAND)
            }
        };
        Some(frame(self.response_cob_id(), &payload))
    }

    fn abort(&mut self, index: u16, sub: u8, code: AbortCode) -> [u8; 8] {
        self.transfer = Transfer::Idle;
        abort_payload(index, sub, code)
    }

    /// The multiplexer of the transfer in progress, for aborts in the segment phase.
    fn current_multiplexer(&self) -> (u16, u8) {
        match self.transfer {
            Transfer::Idle => (0, 0),
            Transfer::Download { index, sub, .. } | Transfer::Upload { index, sub, .. } => {
                (index, sub)
            }
        }
    }

    fn initiate_download<O: ObjectDictionary + ?Sized>(
        &mut self,
        data: &[u8; 8],
        od: &mut O,
    ) -> [u8; 8] {
        self.transfer = Transfer::Idle;
        let (index, sub) = multiplexer(data);
        let size_indicated = data[0] & FLAG_SIZE != 0;
        if data[0] & FLAG_EXPEDITED != 0 {
            // n = number of bytes in 4..8 that do not contain data (valid with s set).
            let len = if size_indicated {
                4 - ((data[0] >> 2) & 0x03) as usize
            } else {
                4
            };
            return match od.write(index, sub, &data[4..4 + len]) {
                Ok(()) => initiate_payload(SCS_INITIATE_DOWNLOAD << 5, index, sub, [0; 4]),
                Err(code) => self.abort(index, sub, code),
            };
        }
        let announced = if size_indicated {
            let size = u32::from_le_bytes([data[4], data[5], data[6], data[7]]) as usize;
            if size > SDO_MAX_DATA {
                return self.abort(index, sub, AbortCode::OUT_OF_MEMORY);
            }
            Some(size)
        } else {
            None
        };
        self.transfer = Transfer::Download {
            index,
            sub,
            received: 0,
            announced,
            toggle: false,
        };
        initiate_payload(SCS_INITIATE_DOWNLOAD << 5, index, sub, [0; 4])
    }

    fn download_segment<O: ObjectDictionary + ?Sized>(
        &mut self,
        data: &[u8; 8],
        od: &mut O,
    ) -> [u8; 8] {
        let Transfer::Download {
            index,
            sub,
            received,
            announced,
            toggle,
        } = self.transfer
        else {
            let (index, sub) = self.current_multiplexer();
            return self.abort(index, sub, AbortCode::INVALID_COMMAND);
        };
        let segment_toggle = data[0] & FLAG_TOGGLE != 0;
        if segment_toggle != toggle {
            return self.abort(index, sub, AbortCode::TOGGLE_BIT_NOT_ALTERNATED);
        }
        let count = 7 - ((data[0] >> 1) & 0x07) as usize;
        let total = received + count;
        if total > SDO_MAX_DATA || announced.is_some_and(|size| total > size) {
            return self.abort(index, sub, AbortCode::LENGTH_TOO_HIGH);
        }
        self.buffer[received..total].copy_from_slice(&data[1..1 + count]);
        let response = (SCS_DOWNLOAD_SEGMENT << 5) | (data[0] & FLAG_TOGGLE);
        if data[0] & FLAG_LAST == 0 {
            self.transfer = Transfer::Download {
                index,
                sub,
                received: total,
                announced,
                toggle: !toggle,
            };
            return [response, 0, 0, 0, 0, 0, 0, 0];
        }
        self.transfer = Transfer::Idle;
        if announced.is_some_and(|size| total < size) {
            return self.abort(index, sub, AbortCode::LENGTH_TOO_LOW);
        }
        match od.write(index, sub, &self.buffer[..total]) {
            Ok(()) => [response, 0, 0, 0, 0, 0, 0, 0],
            Err(code) => self.abort(index, sub, code),
        }
    }

    fn initiate_upload<O: ObjectDictionary + ?Sized>(
        &mut self,
        data: &[u8; 8],
        od: &mut O,
    ) -> [u8; 8] {
        self.transfer = Transfer::Idle;
        let (index, sub) = multiplexer(data);
        let len = match od.read(index, sub, &mut self.buffer) {
            Ok(len) if len <= SDO_MAX_DATA => len,
            Ok(_) => return self.abort(index, sub, AbortCode::OUT_OF_MEMORY),
            Err(code) => return self.abort(index, sub, code),
        };
        if (1..=4).contains(&len) {
            let unused = (4 - len) as u8;
            let mut d = [0u8; 4];
            d[..len].copy_from_slice(&self.buffer[..len]);
            let byte0 = (SCS_INITIATE_UPLOAD << 5) | (unused << 2) | FLAG_EXPEDITED | FLAG_SIZE;
            return initiate_payload(byte0, index, sub, d);
        }
        // Longer (or empty) values go segmented, size indicated.
        self.transfer = Transfer::Upload {
            index,
            sub,
            len,
            sent: 0,
            toggle: false,
        };
        initiate_payload(
            (SCS_INITIATE_UPLOAD << 5) | FLAG_SIZE,
            index,
            sub,
            (len as u32).to_le_bytes(),
        )
    }

    fn upload_segment(&mut self, data: &[u8; 8]) -> [u8; 8] {
        let Transfer::Upload {
            index,
            sub,
            len,
            sent,
            toggle,
        } = self.transfer
        else {
            let (index, sub) = self.current_multiplexer();
            return self.abort(index, sub, AbortCode::INVALID_COMMAND);
        };
        let request_toggle = data[0] & FLAG_TOGGLE != 0;
        if request_toggle != toggle {
            return self.abort(index, sub, AbortCode::TOGGLE_BIT_NOT_ALTERNATED);
        }
        let count = (len - sent).min(7);
        let last = sent + count == len;
        let mut out = [0u8; 8];
        out[0] = (SCS_UPLOAD_SEGMENT << 5)
            | (data[0] & FLAG_TOGGLE)
            | (((7 - count) as u8) << 1)
            | if last { FLAG_LAST } else { 0 };
        out[1..1 + count].copy_from_slice(&self.buffer[sent..sent + count]);
        self.transfer = if last {
            Transfer::Idle
        } else {
            Transfer::Upload {
                index,
                sub,
                len,
                sent: sent + count,
                toggle: !toggle,
            }
        };
        out
    }
}

impl std::fmt::Debug for SdoServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SdoServer")
            .field("node", &self.node)
            .field("transfer", &self.transfer)
            .finish()
    }
}
