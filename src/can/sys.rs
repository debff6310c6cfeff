//! The system calls the socket backends share: waiting for readability, and `recvmsg` with the
//! kernel's receive timestamp (`SO_TIMESTAMPNS`) and drop counter (`SO_RXQ_OVFL`), without
//! allocating.

use std::io;
use std::mem::{size_of, size_of_val};
use std::net::SocketAddr;
use std::os::fd::RawFd;
use std::time::Duration;

use super::Timestamp;

/// `SO_RXQ_OVFL` (the same on every Linux architecture).
pub(super) const SO_RXQ_OVFL: libc::c_int = 40;

/// Turn on receive timestamps and drop counting for `fd`.
pub(super) fn enable_timestamps_and_drop_count(fd: RawFd) -> io::Result<()> {
    for option in [libc::SO_TIMESTAMPNS, SO_RXQ_OVFL] {
        let one: libc::c_int = 1;
        // SAFETY: a valid c_int option value of the right size.
        let r = unsafe {
            libc::setsockopt(
                fd,
                libc::SOL_SOCKET,
                option,
                (&one as *const libc::c_int).cast(),
                size_of::<libc::c_int>() as libc::socklen_t,
            )
        };
        if r != 0 {
            return Err(io::Error::last_os_error());
        }
    }
    Ok(())
}

/// What `recvmsg` said besides the payload.
pub(super) struct RecvInfo {
    pub len: usize,
    /// The sender (datagram sockets).
    pub from: Option<SocketAddr>,
    /// Kernel receive time, or the clock read right after when the kernel gave none.
    pub timestamp: Timestamp,
    /// The socket's running count of dropped packets, when the kernel reported it.
    pub dropped: Option<u32>,
}

/// One non-blocking `recvmsg` into `buf`; `Ok(None)` when nothing is waiting.
pub(super) fn recv_msg(fd: RawFd, buf: &mut [u8]) -> io::Result<Option<RecvInfo>> {
    let mut iov = libc::iovec {
        iov_base: buf.as_mut_ptr().cast(),
        iov_len: buf.len(),
    };
    // SAFETY: all-zero sockaddr_storage and msghdr are valid values.
    let mut addr: libc::sockaddr_storage = unsafe { std::mem::zeroed() };
    // u64 elements keep the control buffer aligned for cmsghdr.
    let mut control = [0u64; 16];
    let mut msg: libc::msghdr = unsafe { std::mem::zeroed() };
    msg.msg_name = (&mut addr as *mut libc::sockaddr_storage).cast();
    msg.msg_namelen = size_of::<libc::sockaddr_storage>() as libc::socklen_t;
    msg.msg_iov = &mut iov;
    msg.msg_iovlen = 1;
    msg.msg_control = control.as_mut_ptr().cast();
    msg.msg_controllen = size_of_val(&control) as _;
    let len = loop {
        // SAFETY: `msg` points at buffers that live until the call returns.
        let n = unsafe { libc::recvmsg(fd, &mut msg, libc::MSG_DONTWAIT | libc::MSG_TRUNC) };
        if n >= 0 {
            break n as usize;
        }
        let e = io::Error::last_os_error();
        match e.kind() {
            io::ErrorKind::WouldBlock => return Ok(None),
            io::ErrorKind::Interrupted => continue,
            _ => return Err(e),
        }
    };
    let mut timestamp = None;
    let mut dropped = None;
    // SAFETY: the kernel filled `control` with well-formed cmsgs up to msg_controllen; each
    // payload is read unaligned, only when the cmsg is long enough for its type.
    unsafe {
        let mut cmsg = libc::CMSG_FIRSTHDR(&msg);
        while !cmsg.is_null() {
            let data = libc::CMSG_DATA(cmsg);
            let cmsg_len = (*cmsg).cmsg_len as usize;
            match ((*cmsg).cmsg_level, (*cmsg).cmsg_type) {
                (libc::SOL_SOCKET, libc::SO_TIMESTAMPNS)
                    if cmsg_len >= libc::CMSG_LEN(size_of::<libc::timespec>() as u32) as usize =>
                {
                    let ts: libc::timespec = std::ptr::read_unaligned(data.cast());
                    timestamp = Some(Timestamp::from_nanos(
                        (ts.tv_sec as u64).saturating_mul(1_000_000_000) + ts.tv_nsec as u64,
                    ));
                }
                (libc::SOL_SOCKET, SO_RXQ_OVFL)
                    if cmsg_len >= libc::CMSG_LEN(size_of::<u32>() as u32) as usize =>
                {
                    dropped = Some(std::ptr::read_unaligned(data.cast::<u32>()));
                }
                _ => {}
            }
            cmsg = libc::CMSG_NXTHDR(&msg, cmsg);
        }
    }
    let from = socket_addr(&addr, msg.msg_namelen as usize);
    Ok(Some(RecvInfo {
        len,
        from,
        timestamp: timestamp.unwrap_or_else(Timestamp::now),
        dropped,
    }))
}

/// The IPv4 or IPv6 address the kernel wrote into `addr`, if it wrote one.
fn socket_addr(addr: &libc::sockaddr_storage, len: usize) -> Option<SocketAddr> {
    match addr.ss_family as libc::c_int {
        libc::AF_INET if len >= size_of::<libc::sockaddr_in>() => {
            // SAFETY: the family says the storage holds a sockaddr_in, and it is long enough.
            let a: libc::sockaddr_in =
                unsafe { std::ptr::read_unaligned((addr as *const libc::sockaddr_storage).cast()) };
            let ip = std::net::Ipv4Addr::from(u32::from_be(a.sin_addr.s_addr));
            Some(SocketAddr::from((ip, u16::from_be(a.sin_port))))
        }
        libc::AF_INET6 if len >= size_of::<libc::sockaddr_in6>() => {
            // SAFETY: the family says the storage holds a sockaddr_in6, and it is long enough.
            let a: libc::sockaddr_in6 =
                unsafe { std::ptr::read_unaligned((addr as *const libc::sockaddr_storage).cast()) };
            let ip = std::net::Ipv6Addr::from(a.sin6_addr.s6_addr);
            Some(SocketAddr::V6(std::net::SocketAddrV6::new(
                ip,
                u16::from_be(a.sin6_port),
                a.sin6_flowinfo,
                a.sin6_scope_id,
            )))
        }
        _ => None,
    }
}

/// Frames lost since the last report, given the kernel's running drop counter.
pub(super) fn newly_dropped(last: &mut u32, reported: Option<u32>) -> u64 {
    match reported {
        Some(now) => {
            let lost = now.wrapping_sub(*last);
            *last = now;
            lost as u64
        }
        None => 0,
    }
}

/// Wait until `fd` is readable or `timeout` passes; `Ok(false)` on timeout. An interrupted wait
/// counts as readable so the caller re-checks (and re-computes its remaining time).
pub(super) fn wait_readable(fd: RawFd, timeout: Duration) -> io::Result<bool> {
    let mut pfd = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    // Round up so a sub-millisecond timeout still waits rather than spinning.
    let ms = timeout.as_micros().div_ceil(1000).min(i32::MAX as u128) as i32;
    // SAFETY: `pfd` is a valid pollfd for the duration of the call, and nfds is 1.
    let n = unsafe { libc::poll(&mut pfd, 1, ms) };
    if n < 0 {
        let e = io::Error::last_os_error();
        if e.kind() == io::ErrorKind::Interrupted {
            return Ok(true);
        }
        return Err(e);
    }
    Ok(n > 0)
}
