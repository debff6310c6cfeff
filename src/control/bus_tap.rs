//! A bus wrapper that records every frame sent and received to `/cannula/can`, where it
//! happens, through the recorder's lock-free CAN ring (never blocks, never allocates).

use std::time::Duration;

use crate::can::{Bus, CanError, Frame, Received};
use crate::record::{CanDirection, CanRecord, CanTap};

/// `inner`, with every frame copied into the recording.
pub struct RecordingBus {
    inner: Box<dyn Bus>,
    tap: CanTap,
}

impl RecordingBus {
    pub fn new(inner: Box<dyn Bus>, tap: CanTap) -> RecordingBus {
        RecordingBus { inner, tap }
    }

    fn record_rx(&mut self, received: &Option<Received>) {
        if let Some(r) = received {
            self.tap.push(&CanRecord::from_frame(
                r.timestamp.as_nanos(),
                CanDirection::Rx,
                &r.frame,
            ));
        }
    }
}

fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

impl Bus for RecordingBus {
    fn send(&mut self, frame: &Frame) -> Result<(), CanError> {
        self.inner.send(frame)?;
        self.tap
            .push(&CanRecord::from_frame(now_ns(), CanDirection::Tx, frame));
        Ok(())
    }

    fn try_recv(&mut self) -> Result<Option<Received>, CanError> {
        let received = self.inner.try_recv()?;
        self.record_rx(&received);
        Ok(received)
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Received>, CanError> {
        let received = self.inner.recv_timeout(timeout)?;
        self.record_rx(&received);
        Ok(received)
    }

    fn name(&self) -> &str {
        self.inner.name()
    }
}
