//! The frame-level CAN bus: one classic-frame type and one object-safe trait, [`Bus`], with
//! three backends chosen by a [`BusSpec`] string:
//! - [`socketcan_bus`]: Linux SocketCAN (`can0` on the bench, `vcan0` in the HIL VM);
//! - [`inproc`]: an in-process bus for tests and the built-in simulator (`inproc`, `inproc:NAME`);
//! - [`udp`]: a UDP multicast bus wire-compatible with python-can's `udp_multicast` interface
//!   (`udp://239.74.163.2:43113`), for separate processes on machines without kernel CAN.
//!
//! Sending and receiving never allocate: frames are `Copy`, buffers are preallocated.
//!
//! ```
//! use std::time::Duration;
//! use cannula::can::{Bus, BusSpec, ErrorKind, Frame};
//!
//! # fn main() -> Result<(), cannula::can::CanError> {
//! let spec: BusSpec = "inproc:doc".parse()?; // or "vcan0", "udp://239.74.163.2:43113"
//! let mut master = spec.open()?;
//! let mut drive = spec.open()?; // same name, same bus
//! master.send(&"601#4041600000000000".parse().unwrap())?;
//! match drive.recv_timeout(Duration::from_millis(10)) {
//!     Ok(Some(rx)) => assert_eq!(rx.frame, Frame::new(0x601, &[0x40, 0x41, 0x60, 0, 0, 0, 0, 0]).unwrap()),
//!     Ok(None) => unreachable!("timed out"),
//!     // Bus-off, error-passive, lost frames: reported, and the bus stays usable.
//!     Err(e) if e.kind() == ErrorKind::BusFault => eprintln!("{e}"),
//!     Err(e) => return Err(e),
//! }
//! # Ok(())
//! # }
//! ```

mod error;
mod error_frame;
mod frame;
pub mod inproc;
pub mod msgpack;
pub mod socketcan_bus;
mod spec;
mod sys;
pub mod udp;

use std::time::{Duration, SystemTime, UNIX_EPOCH};

pub use error::{CanError, ErrorKind};
pub use error_frame::{class as error_class, controller as error_controller};
pub use error_frame::{ControllerState, ErrorFrame};
pub use frame::{Frame, FrameParseError};
pub use spec::{BusSpec, DEFAULT_UDP_GROUP};

/// Wall-clock time in nanoseconds since the Unix epoch (what MCAP's `log_time` expects).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct Timestamp(u64);

impl Timestamp {
    pub fn now() -> Timestamp {
        Timestamp::from_system_time(SystemTime::now())
    }

    pub fn from_nanos(nanos: u64) -> Timestamp {
        Timestamp(nanos)
    }

    pub fn from_system_time(t: SystemTime) -> Timestamp {
        let nanos = t
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_nanos().min(u64::MAX as u128) as u64)
            .unwrap_or(0);
        Timestamp(nanos)
    }

    /// Seconds since the epoch as python-can's `Message.timestamp` carries them.
    pub fn from_secs_f64(secs: f64) -> Timestamp {
        if secs.is_finite() && secs > 0.0 {
            Timestamp((secs * 1e9) as u64)
        } else {
            Timestamp(0)
        }
    }

    pub fn as_nanos(&self) -> u64 {
        self.0
    }

    pub fn as_secs_f64(&self) -> f64 {
        Duration::from_nanos(self.0).as_secs_f64()
    }
}

/// A frame as it came off the bus, with the time it was received.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Received {
    pub frame: Frame,
    pub timestamp: Timestamp,
}

/// One endpoint on a CAN bus.
///
/// Every backend: frames this endpoint sends are not received back by it; received frames come
/// in bus order; a controller error report comes back as `Err(CanError::BusFault { .. })` in its
/// place in the stream, and the bus stays usable (see [`CanError::is_recoverable`]).
pub trait Bus: Send {
    /// Queue one frame for transmission without blocking. A full transmit queue is
    /// [`CanError::TxBusy`].
    fn send(&mut self, frame: &Frame) -> Result<(), CanError>;

    /// The next received frame if one is waiting; `Ok(None)` otherwise. Never blocks.
    fn try_recv(&mut self) -> Result<Option<Received>, CanError>;

    /// The next received frame, waiting at most `timeout`; `Ok(None)` when it expires.
    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Received>, CanError>;

    /// The bus as configured (`vcan0`, `inproc:sim`, `udp://239.74.163.2:43113`), for logs.
    fn name(&self) -> &str;
}

impl<B: Bus + ?Sized> Bus for Box<B> {
    fn send(&mut self, frame: &Frame) -> Result<(), CanError> {
        (**self).send(frame)
    }
    fn try_recv(&mut self) -> Result<Option<Received>, CanError> {
        (**self).try_recv()
    }
    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Received>, CanError> {
        (**self).recv_timeout(timeout)
    }
    fn name(&self) -> &str {
        (**self).name()
    }
}
