//! Linux SocketCAN backend (`can0` on the bench, `vcan0` in the HIL VM) over the `socketcan` crate.
//!
//! The socket is non-blocking; `recv_timeout` waits with `poll(2)`. All controller error classes
//! are enabled and come back as [`CanError::BusFault`] (bus-off, error-passive, no ack, ...).
//! A kernel acceptance filter passes only 11-bit frames (CANopen), so 29-bit traffic sharing the
//! bus never reaches the control loop. Receive timestamps are the kernel's (`SO_TIMESTAMPNS`),
//! and frames the kernel dropped because the socket queue overflowed are reported
//! (`SO_RXQ_OVFL`) as [`CanError::FramesLost`]. The kernel reports drops with the next frame
//! it queues after them, so the error comes just before that frame.

use std::io;
use std::os::fd::AsRawFd;
use std::sync::Arc;
use std::time::{Duration, Instant};

use socketcan::frame::can_frame_default;
use socketcan::{CanFilter, CanFrame, CanSocket, Socket, SocketOptions};
use std::mem::size_of;

use super::{sys, Bus, CanError, ErrorFrame, Frame, Received, Timestamp};

const CAN_EFF_FLAG: u32 = 0x8000_0000;
const CAN_RTR_FLAG: u32 = 0x4000_0000;
const CAN_ERR_FLAG: u32 = 0x2000_0000;
const CAN_SFF_MASK: u32 = 0x7FF;

/// An open raw CAN socket on one interface.
pub struct SocketCanBus {
    socket: CanSocket,
    label: Arc<str>,
    /// The kernel's running count of frames dropped on this socket (`SO_RXQ_OVFL`).
    dropped: u32,
    /// A frame read together with news of a drop: returned after the [`CanError::FramesLost`].
    pending: Option<(libc::can_frame, Timestamp)>,
}

impl SocketCanBus {
    /// Open `interface` (e.g. `vcan0`): errors say when the kernel has no CAN at all and when the
    /// interface does not exist, by name.
    pub fn open(interface: &str) -> Result<SocketCanBus, CanError> {
        probe_af_can(interface)?;
        let socket = CanSocket::open(interface).map_err(|e| match e.raw_os_error() {
            Some(libc::ENODEV) => CanError::NoSuchInterface {
                interface: interface.to_owned(),
            },
            Some(libc::EAFNOSUPPORT) => CanError::NoKernelCan {
                interface: interface.to_owned(),
            },
            _ => CanError::Open {
                interface: interface.to_owned(),
                action: "open and bind a raw CAN socket",
                source: e,
            },
        })?;
        let setup = |action: &'static str, r: io::Result<()>| {
            r.map_err(|source| CanError::Open {
                interface: interface.to_owned(),
                action,
                source,
            })
        };
        setup("set non-blocking mode", socket.set_nonblocking(true))?;
        setup(
            "enable error frames",
            socket.set_error_filter(super::error_class::ALL),
        )?;
        // Pass frames whose EFF flag is 0: standard ids only.
        setup(
            "set the 11-bit acceptance filter",
            socket.set_filters(&[CanFilter::new(0, CAN_EFF_FLAG)]),
        )?;
        // Kernel receive timestamps are better for recording than reading the clock later, and
        // frames the kernel dropped because we read too slowly are reported, not lost silently.
        setup(
            "enable receive timestamps and drop counting",
            sys::enable_timestamps_and_drop_count(socket.as_raw_fd()),
        )?;
        Ok(SocketCanBus {
            socket,
            label: interface.into(),
            dropped: 0,
            pending: None,
        })
    }

    /// One raw frame with its kernel timestamp and the socket's drop counter, without
    /// allocating; `Ok(None)` when nothing is waiting.
    fn read_raw(&self) -> io::Result<Option<(libc::can_frame, Timestamp, Option<u32>)>> {
        let mut frame = can_frame_default();
        // SAFETY: can_frame is plain old data; the byte view lives only for this call.
        let bytes = unsafe {
            std::slice::from_raw_parts_mut(
                (&mut frame as *mut libc::can_frame).cast::<u8>(),
                size_of::<libc::can_frame>(),
            )
        };
        let Some(info) = sys::recv_msg(self.socket.as_raw_fd(), bytes)? else {
            return Ok(None);
        };
        if info.len != size_of::<libc::can_frame>() {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                "short or oversized CAN frame from the kernel",
            ));
        }
        Ok(Some((frame, info.timestamp, info.dropped)))
    }

    fn io_error(&self, op: &'static str, source: io::Error) -> CanError {
        CanError::Io {
            bus: self.label.clone(),
            op,
            source,
        }
    }
}

/// `socket(AF_CAN)` fails with EAFNOSUPPORT on kernels without CAN; say so instead of errno 97.
fn probe_af_can(interface: &str) -> Result<(), CanError> {
    let domain = socket2::Domain::from(libc::AF_CAN);
    let protocol = socket2::Protocol::from(libc::CAN_RAW);
    match socket2::Socket::new_raw(domain, socket2::Type::RAW, Some(protocol)) {
        Ok(_) => Ok(()),
        Err(e) if e.raw_os_error() == Some(libc::EAFNOSUPPORT) => Err(CanError::NoKernelCan {
            interface: interface.to_owned(),
        }),
        Err(e) => Err(CanError::Open {
            interface: interface.to_owned(),
            action: "create a CAN socket",
            source: e,
        }),
    }
}

/// What one raw frame from the socket means to us.
#[derive(Debug, PartialEq, Eq)]
enum Decoded {
    Data(Frame),
    Fault(ErrorFrame),
    /// Extended or malformed frames the acceptance filter should have kept out.
    Ignored,
}

fn decode(can_id: u32, dlc: u8, data: [u8; 8]) -> Decoded {
    if can_id & CAN_ERR_FLAG != 0 {
        return Decoded::Fault(ErrorFrame::new(can_id & !CAN_ERR_FLAG & 0x1FFF_FFFF, data));
    }
    if can_id & CAN_EFF_FLAG != 0 || dlc > 8 {
        return Decoded::Ignored;
    }
    let id = (can_id & CAN_SFF_MASK) as u16;
    let frame = if can_id & CAN_RTR_FLAG != 0 {
        Frame::remote(id, dlc)
    } else {
        Frame::new(id, &data[..dlc as usize])
    };
    frame.map_or(Decoded::Ignored, Decoded::Data)
}

fn encode(frame: &Frame) -> CanFrame {
    let mut raw = can_frame_default();
    raw.can_id = frame.id() as u32 | if frame.is_remote() { CAN_RTR_FLAG } else { 0 };
    raw.can_dlc = frame.dlc();
    raw.data[..frame.data().len()].copy_from_slice(frame.data());
    CanFrame::from(raw)
}

impl Bus for SocketCanBus {
    fn send(&mut self, frame: &Frame) -> Result<(), CanError> {
        match self.socket.write_frame(&encode(frame)) {
            Ok(()) => Ok(()),
            // The kernel's transmit queue (txqueuelen) is full: the bus is saturated or off.
            Err(e)
                if e.kind() == io::ErrorKind::WouldBlock
                    || e.raw_os_error() == Some(libc::ENOBUFS) =>
            {
                Err(CanError::TxBusy {
                    bus: self.label.clone(),
                    frame: *frame,
                })
            }
            Err(e) => Err(self.io_error("send", e)),
        }
    }

    fn try_recv(&mut self) -> Result<Option<Received>, CanError> {
        loop {
            let (raw, timestamp) = match self.pending.take() {
                Some(p) => p,
                None => match self.read_raw() {
                    Ok(None) => return Ok(None),
                    Ok(Some((raw, timestamp, dropped))) => {
                        let lost = sys::newly_dropped(&mut self.dropped, dropped);
                        if lost > 0 {
                            self.pending = Some((raw, timestamp));
                            return Err(CanError::FramesLost {
                                bus: self.label.clone(),
                                lost,
                            });
                        }
                        (raw, timestamp)
                    }
                    Err(e) => return Err(self.io_error("receive", e)),
                },
            };
            match decode(raw.can_id, raw.can_dlc, raw.data) {
                Decoded::Data(frame) => return Ok(Some(Received { frame, timestamp })),
                Decoded::Fault(fault) => {
                    return Err(CanError::BusFault {
                        bus: self.label.clone(),
                        fault,
                        timestamp,
                    })
                }
                Decoded::Ignored => continue,
            }
        }
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Received>, CanError> {
        let start = Instant::now();
        loop {
            if let Some(r) = self.try_recv()? {
                return Ok(Some(r));
            }
            let left = timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Ok(None);
            }
            sys::wait_readable(self.socket.as_raw_fd(), left)
                .map_err(|e| self.io_error("poll", e))?;
        }
    }

    fn name(&self) -> &str {
        &self.label
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can::error_class;

    #[test]
    fn decodes_raw_frames() {
        let data = [1, 2, 3, 4, 5, 6, 7, 8];
        assert_eq!(
            decode(0x601, 3, data),
            Decoded::Data(Frame::new(0x601, &[1, 2, 3]).unwrap())
        );
        assert_eq!(
            decode(0x701 | CAN_RTR_FLAG, 1, data),
            Decoded::Data(Frame::remote(0x701, 1).unwrap())
        );
        assert_eq!(decode(0x1234 | CAN_EFF_FLAG, 8, data), Decoded::Ignored);
        assert_eq!(decode(0x601, 9, data), Decoded::Ignored);
        let Decoded::Fault(fault) = decode(CAN_ERR_FLAG | error_class::BUS_OFF, 8, [0; 8]) else {
            panic!("error frame not decoded as fault")
        };
        assert!(fault.is_bus_off());
    }

    #[test]
    fn encodes_raw_frames() {
        let raw = encode(&Frame::new(0x181, &[0xAA, 0xBB]).unwrap());
        let raw: &libc::can_frame = raw.as_ref();
        assert_eq!(
            (raw.can_id, raw.can_dlc, &raw.data[..2]),
            (0x181, 2, &[0xAA, 0xBB][..])
        );
        let rtr = encode(&Frame::remote(0x705, 1).unwrap());
        let rtr: &libc::can_frame = rtr.as_ref();
        assert_eq!((rtr.can_id, rtr.can_dlc), (0x705 | CAN_RTR_FLAG, 1));
    }

    #[test]
    fn opening_without_kernel_can_names_the_problem() {
        // On these build machines there is no AF_CAN; inside the HIL VM there is no "nosuchcan7".
        let err = SocketCanBus::open("nosuchcan7").err().expect("must fail");
        let text = err.to_string();
        assert!(
            matches!(
                err,
                CanError::NoKernelCan { .. } | CanError::NoSuchInterface { .. }
            ),
            "{text}"
        );
        assert!(text.contains("nosuchcan7"), "{text}");
    }
}
