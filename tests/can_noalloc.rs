//! The control loop sends and receives every cycle: those paths must not allocate. A counting
//! global allocator checks it for the in-process bus and the python-can wire codec (the UDP
//! sockets are checked the same way in tests/can_udp.rs, SocketCAN in the HIL VM's tests/vcan.rs).

use std::time::Duration;

use cannula::can::inproc::InprocBus;
use cannula::can::msgpack::{decode, encode, Decoded, MAX_ENCODED_LEN};
use cannula::can::{Bus, ErrorFrame, Frame, Timestamp};

mod alloc_support;
use alloc_support::allocations_in;

#[test]
fn the_counter_sees_allocations() {
    // Guard against a counter that never counts (the other tests would pass vacuously).
    alloc_support::assert_the_counter_counts();
}

#[test]
fn inproc_send_and_receive_do_not_allocate() {
    let mut master = InprocBus::new("noalloc");
    let mut drives: Vec<InprocBus> = (0..6).map(|_| master.endpoint()).collect();
    let mut received = 0u64;
    let n = allocations_in(|| {
        for cycle in 0..2000u32 {
            for (k, d) in drives.iter_mut().enumerate() {
                let rpdo = Frame::new(0x201 + k as u16, &cycle.to_le_bytes()).unwrap();
                master.send(&rpdo).unwrap();
                while let Some(r) = d.try_recv().unwrap() {
                    received += r.frame.len() as u64;
                }
                d.send(&Frame::new(0x181 + k as u16, &[0x27, 0x06, 0, 0, 0, 0]).unwrap())
                    .unwrap();
            }
            master.send(&Frame::new(0x080, &[]).unwrap()).unwrap();
            while let Some(r) = master.recv_timeout(Duration::ZERO).unwrap() {
                received += r.frame.len() as u64;
            }
        }
    });
    assert!(received > 0);
    assert_eq!(n, 0, "{n} allocations on the inproc send/receive path");
}

#[test]
fn reporting_a_bus_fault_does_not_allocate() {
    let injector = InprocBus::new("noalloc-fault");
    let mut rx = injector.endpoint();
    let n = allocations_in(|| {
        for _ in 0..100 {
            injector.inject_fault(ErrorFrame::bus_off());
            let err = rx.try_recv().unwrap_err();
            assert!(err.bus_fault().unwrap().is_bus_off());
        }
    });
    assert_eq!(n, 0, "{n} allocations while reporting bus faults");
}

#[test]
fn python_can_codec_does_not_allocate() {
    let frame = Frame::new(0x601, &[0x40, 0x41, 0x60, 0, 0, 0, 0, 0]).unwrap();
    let mut buf = [0u8; MAX_ENCODED_LEN];
    let n = allocations_in(|| {
        for _ in 0..1000 {
            let len = encode(&frame, Timestamp::now().as_secs_f64(), &mut buf);
            match decode(&buf[..len]) {
                Ok(Decoded::Frame { frame: f, .. }) => assert_eq!(f, frame),
                other => panic!("{other:?}"),
            }
        }
    });
    assert_eq!(n, 0, "{n} allocations in msgpack encode/decode");
}
