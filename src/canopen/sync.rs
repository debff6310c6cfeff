//! The SYNC producer: `0x080` with no data, or with a 1-byte counter (CiA 301 §7.2.5; the
//! counter runs 1..=overflow, overflow from object 0x1019 in 2..=240).

use std::time::{Duration, Instant};

use super::{cob, frame, FrameError};
use crate::can::Frame;

/// Why a SYNC configuration was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum SyncError {
    #[error("SYNC counter overflow {overflow} is outside 2..=240 (object 0x1019)")]
    InvalidOverflow { overflow: u8 },
    #[error("SYNC period must be non-zero")]
    ZeroPeriod,
}

/// Produces SYNC frames, on demand ([`next_frame`](Self::next_frame), what the control loop uses)
/// or on a schedule ([`poll`](Self::poll)).
#[derive(Clone, Copy, Debug)]
pub struct SyncProducer {
    period: Duration,
    next: Option<Instant>,
    /// (last counter sent, overflow value), when the counter is enabled.
    counter: Option<(u8, u8)>,
}

impl SyncProducer {
    /// A producer without counter (empty SYNC frames).
    pub fn new(period: Duration) -> Result<SyncProducer, SyncError> {
        if period.is_zero() {
            return Err(SyncError::ZeroPeriod);
        }
        Ok(SyncProducer {
            period,
            next: None,
            counter: None,
        })
    }

    /// A producer whose frames carry a counter running 1..=`overflow`.
    pub fn with_counter(period: Duration, overflow: u8) -> Result<SyncProducer, SyncError> {
        if !(2..=240).contains(&overflow) {
            return Err(SyncError::InvalidOverflow { overflow });
        }
        let mut producer = SyncProducer::new(period)?;
        producer.counter = Some((0, overflow));
        Ok(producer)
    }

    /// The SYNC period (object 0x1006).
    pub fn period(&self) -> Duration {
        self.period
    }

    /// The next SYNC frame, now (advances the counter).
    pub fn next_frame(&mut self) -> Frame {
        match &mut self.counter {
            None => frame(cob::SYNC, &[]),
            Some((value, overflow)) => {
                *value = if *value >= *overflow { 1 } else { *value + 1 };
                frame(cob::SYNC, &[*value])
            }
        }
    }

    /// The SYNC to send at `now`, if one is due (first one immediately).
    pub fn poll(&mut self, now: Instant) -> Option<Frame> {
        let due = *self.next.get_or_insert(now);
        if now < due {
            return None;
        }
        let mut next = due + self.period;
        if next <= now {
            next = now + self.period;
        }
        self.next = Some(next);
        Some(self.next_frame())
    }
}

/// Decode a SYNC frame: `Ok(None)` without counter, `Ok(Some(n))` with.
pub fn decode_sync(f: &Frame) -> Result<Option<u8>, FrameError> {
    if f.id() != cob::SYNC {
        return Err(FrameError::WrongCobId {
            service: "SYNC",
            id: f.id(),
        });
    }
    match f.data() {
        [] => Ok(None),
        [counter] => Ok(Some(*counter)),
        _ => Err(FrameError::WrongLength {
            service: "SYNC",
            id: f.id(),
            expected: "0 or 1",
            actual: f.len(),
        }),
    }
}
