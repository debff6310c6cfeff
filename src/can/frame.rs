//! The classic CAN frame and its candump notation (`123#DEADBEEF`, `123#R`, `123#R4`).

use std::fmt;
use std::str::FromStr;

/// A classic CAN 2.0A frame: 11-bit identifier, up to 8 data bytes, or a remote request.
///
/// Fixed-size and `Copy` so the control loop can move frames without allocating.
/// Extended (29-bit) identifiers and CAN FD are deliberately not representable: the drives
/// speak CANopen, which uses 11-bit ids, and every backend filters the others out.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Frame {
    id: u16,
    /// Data length code: number of data bytes, or the requested length of a remote frame.
    len: u8,
    remote: bool,
    data: [u8; 8],
}

impl Frame {
    /// Largest 11-bit identifier.
    pub const MAX_ID: u16 = 0x7FF;
    /// Largest classic payload.
    pub const MAX_LEN: usize = 8;

    /// A data frame; `None` when the id is over 11 bits or the payload over 8 bytes.
    pub fn new(id: u16, payload: &[u8]) -> Option<Frame> {
        if id > Self::MAX_ID || payload.len() > Self::MAX_LEN {
            return None;
        }
        let mut data = [0u8; 8];
        data[..payload.len()].copy_from_slice(payload);
        Some(Frame {
            id,
            len: payload.len() as u8,
            remote: false,
            data,
        })
    }

    /// A remote transmission request for `dlc` bytes (CANopen node guarding uses these).
    pub fn remote(id: u16, dlc: u8) -> Option<Frame> {
        if id > Self::MAX_ID || dlc as usize > Self::MAX_LEN {
            return None;
        }
        Some(Frame {
            id,
            len: dlc,
            remote: true,
            data: [0; 8],
        })
    }

    pub fn id(&self) -> u16 {
        self.id
    }

    /// The payload (empty for a remote frame).
    pub fn data(&self) -> &[u8] {
        if self.remote {
            &[]
        } else {
            &self.data[..self.len as usize]
        }
    }

    /// Payload length; for a remote frame the number of bytes requested.
    pub fn len(&self) -> usize {
        self.len as usize
    }

    /// The data length code as sent on the wire.
    pub fn dlc(&self) -> u8 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn is_remote(&self) -> bool {
        self.remote
    }
}

/// candump/cansend notation: `123#DEADBEEF`, `123#` (empty), `123#R` / `123#R4` (remote).
impl fmt::Display for Frame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:03X}#", self.id)?;
        if self.remote {
            return if self.len == 0 {
                write!(f, "R")
            } else {
                write!(f, "R{}", self.len)
            };
        }
        for b in self.data() {
            write!(f, "{b:02X}")?;
        }
        Ok(())
    }
}

impl fmt::Debug for Frame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(self, f)
    }
}

/// Why a candump-notation frame could not be parsed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameParseError {
    #[error("frame {text:?} has no '#' between id and data (expected e.g. 601#4041600000000000)")]
    MissingSeparator { text: String },
    #[error("frame {text:?}: id {id:?} is not 1-3 hex digits up to 7FF (extended ids are not supported)")]
    BadId { text: String, id: String },
    #[error("frame {text:?}: data must be an even number of hex digits, at most 8 bytes, optionally separated by '.'")]
    BadData { text: String },
    #[error("frame {text:?}: remote frame length must be a digit 0-8 after 'R'")]
    BadRemoteLength { text: String },
}

impl FromStr for Frame {
    type Err = FrameParseError;

    fn from_str(text: &str) -> Result<Frame, FrameParseError> {
        let (id_text, data_text) =
            text.split_once('#')
                .ok_or_else(|| FrameParseError::MissingSeparator {
                    text: text.to_owned(),
                })?;
        let bad_id = || FrameParseError::BadId {
            text: text.to_owned(),
            id: id_text.to_owned(),
        };
        if id_text.is_empty()
            || id_text.len() > 3
            || !id_text.bytes().all(|b| b.is_ascii_hexdigit())
        {
            return Err(bad_id());
        }
        let id = u16::from_str_radix(id_text, 16).map_err(|_| bad_id())?;
        if id > Frame::MAX_ID {
            return Err(bad_id());
        }
        if let Some(rest) = data_text
            .strip_prefix('R')
            .or_else(|| data_text.strip_prefix('r'))
        {
            let dlc = match rest {
                "" => 0,
                d if d.len() == 1 => d.parse::<u8>().ok().filter(|n| *n <= 8).ok_or_else(|| {
                    FrameParseError::BadRemoteLength {
                        text: text.to_owned(),
                    }
                })?,
                _ => {
                    return Err(FrameParseError::BadRemoteLength {
                        text: text.to_owned(),
                    })
                }
            };
            return Frame::remote(id, dlc).ok_or_else(bad_id);
        }
        let bad_data = || FrameParseError::BadData {
            text: text.to_owned(),
        };
        let mut data = [0u8; 8];
        let mut len = 0;
        let mut digits = data_text.bytes().filter(|b| *b != b'.');
        while let Some(hi) = digits.next() {
            let lo = digits.next().ok_or_else(bad_data)?;
            if len == Frame::MAX_LEN {
                return Err(bad_data());
            }
            let hex = |c: u8| (c as char).to_digit(16).ok_or_else(bad_data);
            data[len] = (hex(hi)? << 4 | hex(lo)?) as u8;
            len += 1;
        }
        Frame::new(id, &data[..len]).ok_or_else(bad_data)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_prints_candump_notation() {
        let f: Frame = "601#4041600000000000".parse().unwrap();
        assert_eq!(f.id(), 0x601);
        assert_eq!(f.data(), &[0x40, 0x41, 0x60, 0, 0, 0, 0, 0]);
        assert_eq!(f.to_string(), "601#4041600000000000");
        assert_eq!(
            "80#".parse::<Frame>().unwrap(),
            Frame::new(0x80, &[]).unwrap()
        );
        assert_eq!(
            "701#R".parse::<Frame>().unwrap(),
            Frame::remote(0x701, 0).unwrap()
        );
        let r: Frame = "701#R1".parse().unwrap();
        assert!(r.is_remote());
        assert_eq!((r.dlc(), r.data().len()), (1, 0));
        assert_eq!(r.to_string(), "701#R1");
        assert_eq!(
            "0.1#".parse::<Frame>().unwrap_err(),
            FrameParseError::BadId {
                text: "0.1#".into(),
                id: "0.1".into()
            }
        );
        assert_eq!("000#11.22".parse::<Frame>().unwrap().data(), &[0x11, 0x22]);
    }

    #[test]
    fn rejects_bad_notation() {
        for bad in [
            "601",
            "800#00",
            "1234#00",
            "#00",
            "601#0",
            "601#001122334455667788",
            "601#zz",
            "601#R9",
            "601#R12",
        ] {
            assert!(bad.parse::<Frame>().is_err(), "{bad} should not parse");
        }
    }

    #[test]
    fn rejects_out_of_range_construction() {
        assert!(Frame::new(0x800, &[]).is_none());
        assert!(Frame::new(0x7FF, &[0; 9]).is_none());
        assert!(Frame::remote(0x100, 9).is_none());
    }
}
