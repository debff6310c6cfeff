//! The frame-level CAN bus: one classic-frame type and one trait, with three backends
//! (SocketCAN for can0/vcan0, an in-process bus, and a python-can compatible UDP multicast bus).

/// A classic CAN 2.0A data frame: 11-bit identifier, up to 8 data bytes.
///
/// Fixed-size and `Copy` so the control loop can move frames without allocating.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Frame {
    id: u16,
    len: u8,
    data: [u8; 8],
}

impl Frame {
    /// Largest 11-bit identifier.
    pub const MAX_ID: u16 = 0x7FF;

    /// A data frame; `None` when the id is over 11 bits or the payload over 8 bytes.
    pub fn new(id: u16, payload: &[u8]) -> Option<Frame> {
        if id > Self::MAX_ID || payload.len() > 8 {
            return None;
        }
        let mut data = [0u8; 8];
        data[..payload.len()].copy_from_slice(payload);
        Some(Frame {
            id,
            len: payload.len() as u8,
            data,
        })
    }

    pub fn id(&self) -> u16 {
        self.id
    }

    pub fn data(&self) -> &[u8] {
        &self.data[..self.len as usize]
    }

    pub fn len(&self) -> usize {
        self.len as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

impl std::fmt::Debug for Frame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:03X}#", self.id)?;
        for b in self.data() {
            write!(f, "{b:02X}")?;
        }
        Ok(())
    }
}
