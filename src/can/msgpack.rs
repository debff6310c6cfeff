//! python-can's `udp_multicast` wire format: one msgpack map per datagram.
//!
//! python-can (`can/interfaces/udp_multicast/utils.py`, `pack_message`) packs a `can.Message` as a
//! map of 11 entries in this order: `timestamp` (float64 seconds), `arbitration_id`,
//! `is_extended_id`, `is_remote_frame`, `is_error_frame`, `channel` (nil), `dlc`, `data` (bin),
//! `is_fd`, `bitrate_switch`, `error_state_indicator`, with msgpack's smallest integer encodings.
//! [`encode`] produces exactly those bytes; [`decode`] accepts any key order and encoding
//! (unknown keys skipped, as python-can's keyword arguments would be), without allocating.

use super::{ErrorFrame, Frame};

/// Longest datagram [`encode`] can produce (a full 8-byte frame is 156 bytes).
pub const MAX_ENCODED_LEN: usize = 192;

/// A receive buffer that holds any datagram python-can sends (its `max_buffer`).
pub const MAX_DATAGRAM_LEN: usize = 4096;

/// What a received datagram carries.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decoded {
    /// A classic 11-bit data or remote frame, with the sender's timestamp (seconds since epoch).
    Frame { frame: Frame, sent_at: f64 },
    /// An error frame (`is_error_frame`): class bits in the id, details in the data.
    Fault(ErrorFrame),
    /// A frame our [`Frame`] cannot carry (29-bit id or CAN FD): not for a CANopen master.
    Unsupported,
}

struct Writer<'a> {
    buf: &'a mut [u8; MAX_ENCODED_LEN],
    len: usize,
}

impl Writer<'_> {
    fn bytes(&mut self, b: &[u8]) {
        self.buf[self.len..self.len + b.len()].copy_from_slice(b);
        self.len += b.len();
    }

    fn key(&mut self, key: &str) {
        debug_assert!(key.len() < 32);
        self.bytes(&[0xA0 | key.len() as u8]);
        self.bytes(key.as_bytes());
    }

    fn bool(&mut self, key: &str, v: bool) {
        self.key(key);
        self.bytes(&[if v { 0xC3 } else { 0xC2 }]);
    }

    fn uint(&mut self, key: &str, v: u16) {
        self.key(key);
        match v {
            0..=0x7F => self.bytes(&[v as u8]),
            0x80..=0xFF => self.bytes(&[0xCC, v as u8]),
            _ => {
                self.bytes(&[0xCD]);
                self.bytes(&v.to_be_bytes());
            }
        }
    }
}

/// Encode `frame` as python-can's `pack_message` would, with `timestamp` in seconds since the
/// epoch. Returns the number of bytes written to `buf`.
pub fn encode(frame: &Frame, timestamp: f64, buf: &mut [u8; MAX_ENCODED_LEN]) -> usize {
    let mut w = Writer { buf, len: 0 };
    w.bytes(&[0x8B]); // fixmap, 11 entries
    w.key("timestamp");
    w.bytes(&[0xCB]);
    w.bytes(&timestamp.to_be_bytes());
    w.uint("arbitration_id", frame.id());
    w.bool("is_extended_id", false);
    w.bool("is_remote_frame", frame.is_remote());
    w.bool("is_error_frame", false);
    w.key("channel");
    w.bytes(&[0xC0]);
    w.uint("dlc", frame.dlc() as u16);
    w.key("data");
    w.bytes(&[0xC4, frame.data().len() as u8]);
    w.bytes(frame.data());
    w.bool("is_fd", false);
    w.bool("bitrate_switch", false);
    w.bool("error_state_indicator", false);
    w.len
}

/// One decoded msgpack value; containers other than a short byte array are skipped.
#[derive(Clone, Copy)]
enum Value<'a> {
    Nil,
    Bool(bool),
    Int(i128),
    Float(f64),
    Bytes(&'a [u8]),
    /// An array of up to 8 small integers (some packers send `data` this way).
    SmallArray([u8; 8], usize),
    Other,
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

const TRUNCATED: &str = "msgpack ends early";

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], &'static str> {
        let end = self.pos.checked_add(n).ok_or(TRUNCATED)?;
        let s = self.buf.get(self.pos..end).ok_or(TRUNCATED)?;
        self.pos = end;
        Ok(s)
    }

    fn byte(&mut self) -> Result<u8, &'static str> {
        Ok(self.take(1)?[0])
    }

    fn be(&mut self, n: usize) -> Result<u64, &'static str> {
        Ok(self
            .take(n)?
            .iter()
            .fold(0u64, |acc, b| acc << 8 | *b as u64))
    }

    fn map_len(&mut self) -> Result<usize, &'static str> {
        match self.byte()? {
            b @ 0x80..=0x8F => Ok((b & 0x0F) as usize),
            0xDE => Ok(self.be(2)? as usize),
            0xDF => Ok(self.be(4)? as usize),
            _ => Err("datagram is not a msgpack map"),
        }
    }

    fn value(&mut self, depth: u8) -> Result<Value<'a>, &'static str> {
        if depth > 16 {
            return Err("msgpack nested too deeply");
        }
        let tag = self.byte()?;
        Ok(match tag {
            0x00..=0x7F => Value::Int(tag as i128),
            0xE0..=0xFF => Value::Int(tag as i8 as i128),
            0xC0 => Value::Nil,
            0xC2 => Value::Bool(false),
            0xC3 => Value::Bool(true),
            0xCC => Value::Int(self.be(1)? as i128),
            0xCD => Value::Int(self.be(2)? as i128),
            0xCE => Value::Int(self.be(4)? as i128),
            0xCF => Value::Int(self.be(8)? as i128),
            0xD0 => Value::Int(self.be(1)? as u8 as i8 as i128),
            0xD1 => Value::Int(self.be(2)? as u16 as i16 as i128),
            0xD2 => Value::Int(self.be(4)? as u32 as i32 as i128),
            0xD3 => Value::Int(self.be(8)? as i64 as i128),
            0xCA => Value::Float(f32::from_bits(self.be(4)? as u32) as f64),
            0xCB => Value::Float(f64::from_bits(self.be(8)?)),
            0xA0..=0xBF => Value::Bytes(self.take((tag & 0x1F) as usize)?),
            0xC4 | 0xD9 => {
                let n = self.be(1)? as usize;
                Value::Bytes(self.take(n)?)
            }
            0xC5 | 0xDA => {
                let n = self.be(2)? as usize;
                Value::Bytes(self.take(n)?)
            }
            0xC6 | 0xDB => {
                let n = self.be(4)? as usize;
                Value::Bytes(self.take(n)?)
            }
            0x90..=0x9F | 0xDC | 0xDD => {
                let n = match tag {
                    0xDC => self.be(2)? as usize,
                    0xDD => self.be(4)? as usize,
                    _ => (tag & 0x0F) as usize,
                };
                let mut small = [0u8; 8];
                let mut all_small = n <= 8;
                for i in 0..n {
                    let v = self.value(depth + 1)?;
                    match (small.get_mut(i), v) {
                        (Some(slot), Value::Int(v)) if (0..=255).contains(&v) => *slot = v as u8,
                        _ => all_small = false,
                    }
                }
                if all_small {
                    Value::SmallArray(small, n)
                } else {
                    Value::Other
                }
            }
            0x80..=0x8F | 0xDE | 0xDF => {
                self.pos -= 1;
                let n = self.map_len()?;
                for _ in 0..2 * n {
                    self.value(depth + 1)?;
                }
                Value::Other
            }
            0xD4 => self.skip(2)?,
            0xD5 => self.skip(3)?,
            0xD6 => self.skip(5)?,
            0xD7 => self.skip(9)?,
            0xD8 => self.skip(17)?,
            0xC7 => {
                let n = self.be(1)? as usize;
                self.skip(n + 1)?
            }
            0xC8 => {
                let n = self.be(2)? as usize;
                self.skip(n + 1)?
            }
            0xC9 => {
                let n = self.be(4)? as usize;
                self.skip(n + 1)?
            }
            0xC1 => return Err("msgpack uses the reserved tag 0xC1"),
        })
    }

    fn skip(&mut self, n: usize) -> Result<Value<'a>, &'static str> {
        self.take(n)?;
        Ok(Value::Other)
    }
}

fn as_bool(v: Value<'_>, err: &'static str) -> Result<bool, &'static str> {
    match v {
        Value::Bool(b) => Ok(b),
        Value::Int(i) => Ok(i != 0),
        Value::Nil => Ok(false),
        _ => Err(err),
    }
}

/// Decode one python-can datagram. Errors name what is wrong, for [`super::CanError::Malformed`].
pub fn decode(datagram: &[u8]) -> Result<Decoded, &'static str> {
    let mut r = Reader {
        buf: datagram,
        pos: 0,
    };
    let entries = r.map_len()?;
    let mut id: Option<i128> = None;
    let mut data = [0u8; 8];
    let mut data_len = 0usize;
    let mut dlc: Option<i128> = None;
    // python-can's Message defaults: is_extended_id=True, the rest False.
    let (mut extended, mut remote, mut error, mut fd) = (true, false, false, false);
    let mut sent_at = 0.0;
    let mut data_too_long = false;
    for _ in 0..entries {
        let key = match r.value(0)? {
            Value::Bytes(k) => k,
            _ => return Err("msgpack map key is not a string"),
        };
        let value = r.value(0)?;
        match key {
            b"arbitration_id" => match value {
                Value::Int(v) => id = Some(v),
                _ => return Err("arbitration_id is not an integer"),
            },
            b"data" => {
                let bytes: &[u8] = match &value {
                    Value::Bytes(b) => b,
                    Value::SmallArray(a, n) => &a[..*n],
                    Value::Nil => &[],
                    _ => return Err("data is not binary"),
                };
                if bytes.len() > 8 {
                    data_too_long = true;
                    continue;
                }
                data[..bytes.len()].copy_from_slice(bytes);
                data_len = bytes.len();
            }
            b"dlc" => match value {
                Value::Int(v) => dlc = Some(v),
                _ => return Err("dlc is not an integer"),
            },
            b"timestamp" => match value {
                Value::Float(t) => sent_at = t,
                Value::Int(t) => sent_at = t as f64,
                _ => return Err("timestamp is not a number"),
            },
            b"is_extended_id" => extended = as_bool(value, "is_extended_id is not a boolean")?,
            b"is_remote_frame" => remote = as_bool(value, "is_remote_frame is not a boolean")?,
            b"is_error_frame" => error = as_bool(value, "is_error_frame is not a boolean")?,
            b"is_fd" => fd = as_bool(value, "is_fd is not a boolean")?,
            _ => {}
        }
    }
    if r.pos != datagram.len() {
        return Err("bytes left after the msgpack map");
    }
    let id = id.ok_or("arbitration_id is missing")?;
    if !(0..=0x1FFF_FFFF).contains(&id) {
        return Err("arbitration_id is out of range");
    }
    if error {
        return Ok(Decoded::Fault(ErrorFrame::new(id as u32, data)));
    }
    if fd || extended {
        return Ok(Decoded::Unsupported);
    }
    if data_too_long {
        return Err("data is longer than 8 bytes in a classic frame");
    }
    if id > Frame::MAX_ID as i128 {
        return Err("arbitration_id is over 0x7FF in a standard frame");
    }
    let frame = if remote {
        let dlc = dlc.unwrap_or(0);
        if !(0..=8).contains(&dlc) {
            return Err("dlc of a remote frame is over 8");
        }
        Frame::remote(id as u16, dlc as u8)
    } else {
        Frame::new(id as u16, &data[..data_len])
    };
    let frame = frame.ok_or("frame out of range")?;
    Ok(Decoded::Frame { frame, sent_at })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(s: &str) -> Vec<u8> {
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
            .collect()
    }

    fn enc(frame: &Frame, ts: f64) -> Vec<u8> {
        let mut buf = [0u8; MAX_ENCODED_LEN];
        let n = encode(frame, ts, &mut buf);
        buf[..n].to_vec()
    }

    // Reference bytes printed by python-can 4.6.1 with msgpack 1.2.4:
    //   pack_message(can.Message(timestamp=..., arbitration_id=..., data=..., is_extended_id=False))
    const PY_SDO: &str = "8ba974696d657374616d70cb41da4f9c68080000ae6172626974726174696f6e5f6964cd0601ae69735f657874656e6465645f6964c2af69735f72656d6f74655f6672616d65c2ae69735f6572726f725f6672616d65c2a76368616e6e656cc0a3646c6308a464617461c4084041600000000000a569735f6664c2ae626974726174655f737769746368c2b56572726f725f73746174655f696e64696361746f72c2";
    const PY_SYNC: &str = "8ba974696d657374616d70cb0000000000000000ae6172626974726174696f6e5f6964cc80ae69735f657874656e6465645f6964c2af69735f72656d6f74655f6672616d65c2ae69735f6572726f725f6672616d65c2a76368616e6e656cc0a3646c6300a464617461c400a569735f6664c2ae626974726174655f737769746368c2b56572726f725f73746174655f696e64696361746f72c2";
    const PY_RTR: &str = "8ba974696d657374616d70cb4004000000000000ae6172626974726174696f6e5f6964cd0705ae69735f657874656e6465645f6964c2af69735f72656d6f74655f6672616d65c3ae69735f6572726f725f6672616d65c2a76368616e6e656cc0a3646c6301a464617461c400a569735f6664c2ae626974726174655f737769746368c2b56572726f725f73746174655f696e64696361746f72c2";
    const PY_FIXINT: &str = "8ba974696d657374616d70cb4004000000000000ae6172626974726174696f6e5f69647fae69735f657874656e6465645f6964c2af69735f72656d6f74655f6672616d65c2ae69735f6572726f725f6672616d65c2a76368616e6e656cc0a3646c6301a464617461c40101a569735f6664c2ae626974726174655f737769746368c2b56572726f725f73746174655f696e64696361746f72c2";

    #[test]
    fn encodes_byte_exact_like_python_can() {
        let sdo = Frame::new(0x601, &[0x40, 0x41, 0x60, 0, 0, 0, 0, 0]).unwrap();
        assert_eq!(enc(&sdo, 1765700000.125), hex(PY_SDO));
        assert_eq!(enc(&Frame::new(0x80, &[]).unwrap(), 0.0), hex(PY_SYNC));
        assert_eq!(enc(&Frame::remote(0x705, 1).unwrap(), 2.5), hex(PY_RTR));
        assert_eq!(enc(&Frame::new(0x7F, &[1]).unwrap(), 2.5), hex(PY_FIXINT));
    }

    #[test]
    fn decodes_python_can_datagrams() {
        let sdo = Frame::new(0x601, &[0x40, 0x41, 0x60, 0, 0, 0, 0, 0]).unwrap();
        assert_eq!(
            decode(&hex(PY_SDO)).unwrap(),
            Decoded::Frame {
                frame: sdo,
                sent_at: 1765700000.125
            }
        );
        assert_eq!(
            decode(&hex(PY_RTR)).unwrap(),
            Decoded::Frame {
                frame: Frame::remote(0x705, 1).unwrap(),
                sent_at: 2.5
            }
        );
    }

    #[test]
    fn decodes_other_key_orders_and_encodings() {
        // {"data": [1, 2], "arbitration_id": 0x181 as uint32, "is_extended_id": false, "extra": {"a": nil}}
        let mut m = vec![0x84];
        m.extend_from_slice(b"\xa4data\x92\x01\x02");
        m.extend_from_slice(b"\xaearbitration_id\xce\x00\x00\x01\x81");
        m.extend_from_slice(b"\xaeis_extended_id\xc2");
        m.extend_from_slice(b"\xa5extra\x81\xa1a\xc0");
        assert_eq!(
            decode(&m).unwrap(),
            Decoded::Frame {
                frame: Frame::new(0x181, &[1, 2]).unwrap(),
                sent_at: 0.0
            }
        );
    }

    #[test]
    fn classifies_extended_fd_and_error_frames() {
        let mut ext = hex(PY_SDO);
        let at = ext
            .windows(15)
            .position(|w| w == b"\xaeis_extended_id")
            .unwrap()
            + 15;
        ext[at] = 0xC3;
        assert_eq!(decode(&ext).unwrap(), Decoded::Unsupported);

        let mut err = hex(PY_SYNC);
        let at = err
            .windows(15)
            .position(|w| w == b"\xaeis_error_frame")
            .unwrap()
            + 15;
        err[at] = 0xC3;
        let at = err
            .windows(15)
            .position(|w| w == b"\xaearbitration_id")
            .unwrap()
            + 15;
        err[at..at + 2].copy_from_slice(&[0xCC, 0x40]); // class 0x40 = bus-off (keeps the length)
        match decode(&err).unwrap() {
            Decoded::Fault(f) => assert!(f.is_bus_off()),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn rejects_garbage_without_panicking() {
        let good = hex(PY_SDO);
        for cut in 0..good.len() {
            assert!(decode(&good[..cut]).is_err(), "truncated at {cut} accepted");
        }
        assert!(decode(b"\x91\x01").is_err());
        assert!(decode(b"\x81\x01\x02").is_err());
        assert!(decode(b"\x80").is_err()); // no arbitration_id
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(128))]
        #[test]
        fn round_trips(id in 0u16..=0x7FF, data in proptest::collection::vec(proptest::num::u8::ANY, 0..=8), remote: bool, ts in 0.0f64..2e9) {
            let frame = if remote { Frame::remote(id, data.len() as u8).unwrap() } else { Frame::new(id, &data).unwrap() };
            let bytes = enc(&frame, ts);
            proptest::prop_assert_eq!(decode(&bytes).unwrap(), Decoded::Frame { frame, sent_at: ts });
        }

        #[test]
        fn never_panics_on_noise(bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..200)) {
            let _ = decode(&bytes);
        }
    }
}
