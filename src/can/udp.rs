//! A CAN bus over UDP multicast, wire-compatible with python-can's `udp_multicast` interface.
//!
//! Every frame is one datagram to the group (239.74.163.2:43113 by default) holding one msgpack
//! map ([`super::msgpack`]). Any number of processes, Rust or python-can, share the bus. TTL is 1
//! and multicast loopback is on, so processes on the same host (or network namespace) hear each
//! other and nothing is routed further.
//!
//! python-can receives its own frames; this bus must not (a CAN controller does not). It sends
//! from its own socket with an ephemeral port, connected to the group so the kernel fixes the
//! source address up front, and drops received datagrams whose source is exactly that address.
//!
//! Receive timestamps are the kernel's; datagrams the kernel dropped because the socket queue
//! overflowed are reported as [`CanError::FramesLost`] (with the next datagram, like SocketCAN).

use std::io;
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr, UdpSocket};
use std::os::fd::AsRawFd;
use std::sync::Arc;
use std::time::{Duration, Instant};

use socket2::{Domain, Protocol, Socket, Type};

use super::msgpack::{self, Decoded, MAX_DATAGRAM_LEN, MAX_ENCODED_LEN};
use super::{sys, Bus, CanError, Frame, Received, Timestamp};

/// One endpoint on a UDP multicast CAN bus.
pub struct UdpBus {
    label: Arc<str>,
    rx: UdpSocket,
    tx: UdpSocket,
    /// Source address of our own datagrams, to drop their loopback copies.
    own: SocketAddr,
    rx_buf: Box<[u8; MAX_DATAGRAM_LEN]>,
    tx_buf: [u8; MAX_ENCODED_LEN],
    unsupported: u64,
    /// The kernel's running count of datagrams dropped on the receiving socket.
    dropped: u32,
    /// A datagram read together with news of a drop: handled after the [`CanError::FramesLost`].
    pending: Option<(usize, SocketAddr, Timestamp)>,
}

impl UdpBus {
    /// Join the multicast `group` (e.g. [`super::DEFAULT_UDP_GROUP`]).
    pub fn open(group: SocketAddr) -> Result<UdpBus, CanError> {
        let fail = |action: &'static str| {
            move |source| CanError::Multicast {
                group,
                action,
                source,
            }
        };
        let domain = Domain::for_address(group);
        let any = match group.ip() {
            IpAddr::V4(_) => IpAddr::V4(Ipv4Addr::UNSPECIFIED),
            IpAddr::V6(_) => IpAddr::V6(Ipv6Addr::UNSPECIFIED),
        };

        // Receiving socket: shared port, like python-can (SO_REUSEADDR + SO_REUSEPORT).
        let rx = Socket::new(domain, Type::DGRAM, Some(Protocol::UDP))
            .map_err(fail("create the receiving UDP socket"))?;
        rx.set_reuse_address(true)
            .map_err(fail("set SO_REUSEADDR"))?;
        rx.set_reuse_port(true).map_err(fail("set SO_REUSEPORT"))?;
        if group.is_ipv6() {
            rx.set_only_v6(true).map_err(fail("set IPV6_V6ONLY"))?;
        }
        rx.bind(&SocketAddr::new(any, group.port()).into())
            .map_err(fail("bind the group port"))?;
        match group.ip() {
            IpAddr::V4(g) => rx.join_multicast_v4(&g, &Ipv4Addr::UNSPECIFIED),
            IpAddr::V6(g) => rx.join_multicast_v6(&g, 0),
        }
        .map_err(fail(
            "join the multicast group (no multicast route? in a network namespace: \
             ip link set lo up; ip link set lo multicast on; ip route add 224.0.0.0/4 dev lo)",
        ))?;
        rx.set_nonblocking(true)
            .map_err(fail("set the receiving socket non-blocking"))?;
        sys::enable_timestamps_and_drop_count(rx.as_raw_fd())
            .map_err(fail("enable receive timestamps and drop counting"))?;

        // Sending socket: TTL 1, loopback on, connected to the group.
        let tx = Socket::new(domain, Type::DGRAM, Some(Protocol::UDP))
            .map_err(fail("create the sending UDP socket"))?;
        match group.ip() {
            IpAddr::V4(_) => {
                tx.set_multicast_ttl_v4(1).map_err(fail("set the TTL"))?;
                tx.set_multicast_loop_v4(true)
                    .map_err(fail("enable multicast loopback"))?;
            }
            IpAddr::V6(_) => {
                tx.set_multicast_hops_v6(1)
                    .map_err(fail("set the hop limit"))?;
                tx.set_multicast_loop_v6(true)
                    .map_err(fail("enable multicast loopback"))?;
            }
        }
        tx.bind(&SocketAddr::new(any, 0).into())
            .map_err(fail("bind the sending socket"))?;
        tx.connect(&group.into())
            .map_err(fail("route to the group (no multicast route?)"))?;
        tx.set_nonblocking(true)
            .map_err(fail("set the sending socket non-blocking"))?;
        let own = tx
            .local_addr()
            .map_err(fail("read the sending address"))?
            .as_socket()
            .ok_or_else(|| CanError::Multicast {
                group,
                action: "read the sending address",
                source: io::Error::other("not an IP address"),
            })?;

        Ok(UdpBus {
            label: format!("udp://{group}").into(),
            rx: rx.into(),
            tx: tx.into(),
            own,
            rx_buf: Box::new([0; MAX_DATAGRAM_LEN]),
            tx_buf: [0; MAX_ENCODED_LEN],
            unsupported: 0,
            dropped: 0,
            pending: None,
        })
    }

    /// The source address our own datagrams carry.
    pub fn local_addr(&self) -> SocketAddr {
        self.own
    }

    /// Frames received that a classic 11-bit [`Frame`] cannot carry (29-bit ids, CAN FD); they
    /// are skipped, as a controller's acceptance filter would.
    pub fn unsupported_frames(&self) -> u64 {
        self.unsupported
    }

    fn io_error(&self, op: &'static str, source: io::Error) -> CanError {
        CanError::Io {
            bus: self.label.clone(),
            op,
            source,
        }
    }
}

impl Bus for UdpBus {
    fn send(&mut self, frame: &Frame) -> Result<(), CanError> {
        let n = msgpack::encode(frame, Timestamp::now().as_secs_f64(), &mut self.tx_buf);
        match self.tx.send(&self.tx_buf[..n]) {
            Ok(sent) if sent == n => Ok(()),
            Ok(_) => Err(self.io_error("send", io::Error::other("datagram truncated"))),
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
            let (n, from, timestamp) = match self.pending.take() {
                Some(p) => p,
                None => match sys::recv_msg(self.rx.as_raw_fd(), &mut self.rx_buf[..]) {
                    Ok(None) => return Ok(None),
                    Ok(Some(info)) => {
                        let Some(from) = info.from else { continue };
                        let item = (info.len, from, info.timestamp);
                        let lost = sys::newly_dropped(&mut self.dropped, info.dropped);
                        if lost > 0 {
                            self.pending = Some(item);
                            return Err(CanError::FramesLost {
                                bus: self.label.clone(),
                                lost,
                            });
                        }
                        item
                    }
                    Err(e) => return Err(self.io_error("receive", e)),
                },
            };
            if from == self.own {
                continue;
            }
            if n > self.rx_buf.len() {
                return Err(CanError::Malformed {
                    bus: self.label.clone(),
                    from,
                    reason: "datagram longer than any python-can frame",
                });
            }
            match msgpack::decode(&self.rx_buf[..n]) {
                Ok(Decoded::Frame { frame, .. }) => return Ok(Some(Received { frame, timestamp })),
                Ok(Decoded::Fault(fault)) => {
                    return Err(CanError::BusFault {
                        bus: self.label.clone(),
                        fault,
                        timestamp,
                    })
                }
                Ok(Decoded::Unsupported) => self.unsupported += 1,
                Err(reason) => {
                    return Err(CanError::Malformed {
                        bus: self.label.clone(),
                        from,
                        reason,
                    })
                }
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
            sys::wait_readable(self.rx.as_raw_fd(), left).map_err(|e| self.io_error("poll", e))?;
        }
    }

    fn name(&self) -> &str {
        &self.label
    }
}
