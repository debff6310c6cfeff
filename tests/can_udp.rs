//! The UDP multicast bus between real sockets. Multicast must only run inside a private network
//! namespace, so these tests are `#[ignore]`d and run by `tests/netns/udp_python_can.sh`, which
//! sets `CANNULA_NETNS=1` inside the namespace it creates.

use std::net::{SocketAddr, UdpSocket};
use std::thread;
use std::time::Duration;

use cannula::can::msgpack::{encode, MAX_ENCODED_LEN};
use cannula::can::udp::UdpBus;
use cannula::can::{Bus, BusSpec, CanError, Frame, DEFAULT_UDP_GROUP};

mod alloc_support;
use alloc_support::allocations_in;

const WAIT: Duration = Duration::from_secs(5);

fn in_namespace() {
    assert_eq!(
        std::env::var("CANNULA_NETNS").as_deref(),
        Ok("1"),
        "run these from tests/netns/udp_python_can.sh: multicast only inside a private network namespace"
    );
}

fn group(port: u16) -> SocketAddr {
    SocketAddr::new(DEFAULT_UDP_GROUP.ip(), port)
}

fn frame(id: u16, seq: u32) -> Frame {
    Frame::new(id, &seq.to_le_bytes()).unwrap()
}

#[test]
#[ignore = "needs a private network namespace: tests/netns/udp_python_can.sh"]
fn frames_reach_others_but_not_the_sender() {
    in_namespace();
    let mut a = "udp://239.74.163.2:43113"
        .parse::<BusSpec>()
        .unwrap()
        .open()
        .unwrap();
    let mut b = UdpBus::open(DEFAULT_UDP_GROUP).unwrap();
    let mut c = UdpBus::open(DEFAULT_UDP_GROUP).unwrap();
    for i in 0..10 {
        a.send(&frame(0x181, i)).unwrap();
    }
    b.send(&frame(0x182, 99)).unwrap();
    for i in 0..10 {
        assert_eq!(
            b.recv_timeout(WAIT).unwrap().unwrap().frame,
            frame(0x181, i)
        );
        assert_eq!(
            c.recv_timeout(WAIT).unwrap().unwrap().frame,
            frame(0x181, i)
        );
    }
    assert_eq!(
        c.recv_timeout(WAIT).unwrap().unwrap().frame,
        frame(0x182, 99)
    );
    assert_eq!(
        a.recv_timeout(WAIT).unwrap().unwrap().frame,
        frame(0x182, 99)
    );
    // Nobody hears its own frames.
    assert_eq!(a.recv_timeout(Duration::from_millis(200)).unwrap(), None);
    assert_eq!(b.recv_timeout(Duration::from_millis(200)).unwrap(), None);
}

#[test]
#[ignore = "needs a private network namespace: tests/netns/udp_python_can.sh"]
fn thousand_round_trips_between_threads() {
    in_namespace();
    let g = group(43200);
    let mut master = UdpBus::open(g).unwrap();
    let mut slave = UdpBus::open(g).unwrap();
    let echo = thread::spawn(move || {
        for _ in 0..1000 {
            let r = slave.recv_timeout(WAIT).unwrap().expect("request");
            let reply = Frame::new(r.frame.id() - 0x80, r.frame.data()).unwrap();
            slave.send(&reply).unwrap();
        }
    });
    let start = std::time::Instant::now();
    let allocations = allocations_in(|| {
        for i in 0..1000 {
            master.send(&frame(0x601, i)).unwrap();
            let r = master.recv_timeout(WAIT).unwrap().expect("reply");
            assert_eq!(r.frame, frame(0x581, i));
        }
    });
    println!("1000 UDP round trips in {:?}", start.elapsed());
    echo.join().unwrap();
    assert_eq!(
        allocations, 0,
        "{allocations} allocations on the UDP send/receive path"
    );
}

#[test]
#[ignore = "needs a private network namespace: tests/netns/udp_python_can.sh"]
fn bad_datagrams_and_error_frames_are_reported_and_the_bus_keeps_working() {
    in_namespace();
    let g = group(43201);
    let mut bus = UdpBus::open(g).unwrap();
    let raw = UdpSocket::bind("0.0.0.0:0").unwrap();
    raw.set_multicast_ttl_v4(1).unwrap();

    raw.send_to(b"not msgpack", g).unwrap();
    match bus.recv_timeout(WAIT) {
        Err(CanError::Malformed { from, .. }) => {
            assert_eq!(from.port(), raw.local_addr().unwrap().port())
        }
        other => panic!("expected a malformed-datagram error, got {other:?}"),
    }

    // An error frame as python-can would carry it: class 0x40 (bus-off) as the id.
    let mut buf = [0u8; MAX_ENCODED_LEN];
    let n = encode(&Frame::new(0x40, &[0; 8]).unwrap(), 0.0, &mut buf);
    let at = buf[..n]
        .windows(15)
        .position(|w| w == b"\xaeis_error_frame")
        .unwrap();
    buf[at + 15] = 0xC3;
    raw.send_to(&buf[..n], g).unwrap();
    let err = bus.recv_timeout(WAIT).unwrap_err();
    assert!(err.bus_fault().is_some_and(|f| f.is_bus_off()), "{err}");

    let n = encode(&Frame::new(0x701, &[0x05]).unwrap(), 0.0, &mut buf);
    raw.send_to(&buf[..n], g).unwrap();
    assert_eq!(
        bus.recv_timeout(WAIT).unwrap().unwrap().frame,
        Frame::new(0x701, &[0x05]).unwrap()
    );
}

#[test]
#[ignore = "needs a private network namespace: tests/netns/udp_python_can.sh"]
fn datagrams_dropped_by_the_kernel_are_reported() {
    in_namespace();
    let g = group(43202);
    let mut tx = UdpBus::open(g).unwrap();
    let mut rx = UdpBus::open(g).unwrap();
    // Far more than the receiving socket's buffer holds while nobody reads.
    const SENT: u32 = 20_000;
    let send = |tx: &mut UdpBus, seq: u32| loop {
        match tx.send(&frame(0x3B0, seq)) {
            Ok(()) => break,
            Err(e) if e.kind() == cannula::can::ErrorKind::TxBusy => {
                thread::sleep(Duration::from_millis(1))
            }
            Err(e) => panic!("{e}"),
        }
    };
    for seq in 0..SENT {
        send(&mut tx, seq);
    }
    let (mut received, mut lost, mut last, mut marker_sent) = (0u64, 0u64, None, false);
    loop {
        match rx.recv_timeout(Duration::from_millis(200)) {
            Ok(Some(r)) => {
                let seq = u32::from_le_bytes(r.frame.data().try_into().unwrap());
                assert!(
                    last.is_none_or(|l| seq > l),
                    "out of order: {seq} after {last:?}"
                );
                last = Some(seq);
                received += 1;
            }
            // The kernel tells of drops with the next datagram queued after them.
            Ok(None) if !marker_sent => {
                send(&mut tx, SENT);
                marker_sent = true;
            }
            Ok(None) => break,
            Err(CanError::FramesLost { lost: n, .. }) => lost += n,
            Err(e) => panic!("{e}"),
        }
    }
    assert!(
        lost > 0,
        "no drop reported although {received} of {SENT} arrived"
    );
    assert_eq!(
        last,
        Some(SENT),
        "the datagram sent after the drops arrived last"
    );
    assert_eq!(received + lost, SENT as u64 + 1);
}
