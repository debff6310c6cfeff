//! The SocketCAN backend on a real `vcan0`. Runs inside the HIL virtual machine (hil/), which
//! builds `cargo test --release --features vcan-tests --test vcan --no-run` and runs the binary in
//! a guest where vcan0 exists and is up. Needs nothing else: no `ip`, no can-utils.
#![cfg(feature = "vcan-tests")]

use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use cannula::can::socketcan_bus::SocketCanBus;
use cannula::can::{error_class, Bus, BusSpec, CanError, ErrorKind, Frame};
use socketcan::{CanFrame, EmbeddedFrame, ExtendedId, Socket, StandardId};

mod alloc_support;
use alloc_support::allocations_in;

const WAIT: Duration = Duration::from_secs(5);

/// The tests share vcan0 (every socket sees every frame), so they take turns.
fn serial() -> MutexGuard<'static, ()> {
    static SERIAL: Mutex<()> = Mutex::new(());
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn open() -> Box<dyn Bus> {
    "vcan0"
        .parse::<BusSpec>()
        .unwrap()
        .open()
        .unwrap_or_else(|e| panic!("opening vcan0: {e}"))
}

/// The next frame with `id`, skipping traffic of the other tests (they share vcan0 and run in
/// parallel; each uses its own ids).
fn recv_id(bus: &mut dyn Bus, id: u16) -> Frame {
    loop {
        let r = match bus.recv_timeout(WAIT) {
            Ok(Some(r)) => r,
            Ok(None) => panic!("no frame with id {id:03X} within {WAIT:?}"),
            // error_frames_come_back_as_bus_faults injects a bus-off that every socket sees.
            Err(e) if e.kind() == ErrorKind::BusFault => continue,
            Err(e) => panic!("waiting for {id:03X}: {e}"),
        };
        assert!(r.timestamp.as_nanos() > 0);
        if r.frame.id() == id {
            return r.frame;
        }
    }
}

/// Drain what earlier tests may have left on this socket's queue (tests share vcan0).
fn settle(bus: &mut dyn Bus) {
    while !matches!(bus.recv_timeout(Duration::from_millis(20)), Ok(None)) {}
}

#[test]
fn thousand_round_trips_between_two_sockets() {
    let _turn = serial();
    let mut master = open();
    let mut drive = open();
    assert_eq!(master.name(), "vcan0");
    let start = Instant::now();
    let allocations = allocations_in(|| {
        for seq in 0..1000u32 {
            let request = Frame::new(0x601, &seq.to_le_bytes()).unwrap();
            master.send(&request).unwrap();
            assert_eq!(recv_id(drive.as_mut(), 0x601), request, "request {seq}");
            let reply = Frame::new(0x581, &seq.to_le_bytes()).unwrap();
            drive.send(&reply).unwrap();
            assert_eq!(recv_id(master.as_mut(), 0x581), reply, "reply {seq}");
        }
    });
    assert_eq!(
        allocations, 0,
        "{allocations} allocations on the SocketCAN send/receive path"
    );
    println!("1000 round trips on vcan0 in {:?}", start.elapsed());
}

#[test]
fn sender_does_not_hear_itself_and_every_other_socket_does() {
    let _turn = serial();
    let mut a = open();
    let mut b = open();
    let mut c = open();
    let frames = [
        Frame::new(0x123, &[]).unwrap(),
        Frame::new(0x124, &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap(),
        Frame::remote(0x725, 1).unwrap(),
        Frame::new(0x7FF, &[0xFF]).unwrap(),
    ];
    for f in &frames {
        a.send(f).unwrap();
    }
    for rx in [&mut b, &mut c] {
        for f in &frames {
            assert_eq!(recv_id(rx.as_mut(), f.id()), *f);
        }
    }
    // Our own frames would have arrived by now (they came back to b and c already).
    loop {
        match a.try_recv() {
            Ok(Some(r)) => assert!(
                !frames.contains(&r.frame),
                "sender received its own {:?}",
                r.frame
            ),
            Ok(None) => break,
            Err(e) => assert_eq!(e.kind(), ErrorKind::BusFault, "{e}"),
        }
    }
}
#[test]
fn extended_frames_are_filtered_out() {
    let _turn = serial();
    let mut rx = open();
    settle(rx.as_mut());
    let raw = socketcan::CanSocket::open("vcan0").unwrap();
    let ext = CanFrame::new(ExtendedId::new(0x18FF_0001).unwrap(), &[9]).unwrap();
    let std = CanFrame::new(StandardId::new(0x3A5).unwrap(), &[7]).unwrap();
    raw.write_frame(&ext).unwrap();
    raw.write_frame(&std).unwrap();
    loop {
        let r = match rx.recv_timeout(WAIT) {
            Ok(r) => r.expect("standard frame lost"),
            Err(e) if e.kind() == ErrorKind::BusFault => continue,
            Err(e) => panic!("{e}"),
        };
        // The 29-bit frame must not show up truncated to 11 bits.
        assert!(
            r.frame.id() != 0x001 || r.frame.data() != [9],
            "29-bit frame passed the filter"
        );
        if r.frame.id() == 0x3A5 {
            assert_eq!(r.frame.data(), [7]);
            break;
        }
    }
}

#[test]
fn error_frames_come_back_as_bus_faults() {
    let _turn = serial();
    let mut rx = open();
    settle(rx.as_mut());
    // vcan has no controller, but a raw socket may write an error frame; receivers with an
    // error mask get it exactly as they would a controller's bus-off report.
    let raw = socketcan::CanSocket::open("vcan0").unwrap();
    let err = socketcan::CanErrorFrame::new_error(error_class::BUS_OFF, &[0; 8]).unwrap();
    raw.write_frame(&err).unwrap();
    let after = CanFrame::new(StandardId::new(0x3A6).unwrap(), &[1]).unwrap();
    raw.write_frame(&after).unwrap();
    let mut fault_seen = false;
    loop {
        match rx.recv_timeout(WAIT) {
            Err(e) => {
                assert_eq!(e.kind(), ErrorKind::BusFault, "{e}");
                assert!(e.bus_fault().unwrap().is_bus_off(), "{e}");
                assert!(e.to_string().contains("vcan0: bus-off"), "{e}");
                fault_seen = true;
            }
            Ok(Some(r)) if r.frame.id() == 0x3A6 => break,
            Ok(Some(_)) => {}
            Ok(None) => panic!("nothing received after the error frame"),
        }
    }
    assert!(fault_seen, "bus-off error frame was not reported");
}

#[test]
fn timeouts_and_missing_interfaces() {
    let _turn = serial();
    let mut bus = SocketCanBus::open("vcan0").unwrap();
    let start = Instant::now();
    // Other tests may be sending; only check that the call returns, and never early with None.
    match bus.recv_timeout(Duration::from_millis(30)) {
        Ok(None) => assert!(start.elapsed() >= Duration::from_millis(29)),
        Ok(Some(_)) => {}
        Err(e) => assert_eq!(e.kind(), ErrorKind::BusFault, "{e}"),
    }
    let missing = SocketCanBus::open("vcan9")
        .err()
        .expect("vcan9 must not exist");
    assert!(
        matches!(missing, CanError::NoSuchInterface { ref interface } if interface == "vcan9"),
        "{missing}"
    );
    assert!(missing.to_string().contains("vcan9 does not exist"));
    // lo exists in every network namespace but is not CAN.
    let not_can = SocketCanBus::open("lo")
        .err()
        .expect("lo is not a CAN interface");
    assert!(
        matches!(not_can, CanError::NotCanInterface { ref interface } if interface == "lo"),
        "{not_can}"
    );
}

#[test]
fn frames_dropped_by_the_kernel_are_reported() {
    let _turn = serial();
    let mut tx = open();
    let mut rx = open();
    settle(rx.as_mut());
    // Far more than a socket's receive buffer holds while nobody reads.
    const SENT: u32 = 20_000;
    for seq in 0..SENT {
        let f = Frame::new(0x3B0, &seq.to_le_bytes()).unwrap();
        loop {
            match tx.send(&f) {
                Ok(()) => break,
                Err(e) if e.kind() == ErrorKind::TxBusy => {
                    std::thread::sleep(Duration::from_millis(1))
                }
                Err(e) => panic!("{e}"),
            }
        }
    }
    let (mut received, mut lost, mut last) = (0u64, 0u64, None);
    let mut marker_sent = false;
    loop {
        match rx.recv_timeout(Duration::from_millis(200)) {
            Ok(Some(r)) => {
                let seq = u32::from_le_bytes(r.frame.data().try_into().unwrap());
                assert!(
                    last.is_none_or(|l| seq > l),
                    "frames out of order: {seq} after {last:?}"
                );
                last = Some(seq);
                received += 1;
            }
            // The kernel tells of drops with the next frame queued after them: send one more.
            Ok(None) if !marker_sent => {
                tx.send(&Frame::new(0x3B0, &SENT.to_le_bytes()).unwrap())
                    .unwrap();
                marker_sent = true;
            }
            Ok(None) => break,
            Err(CanError::FramesLost { lost: n, .. }) => lost += n,
            Err(e) => panic!("{e}"),
        }
    }
    assert!(
        lost > 0,
        "no drop reported although {received} of {SENT} frames arrived"
    );
    assert_eq!(
        last,
        Some(SENT),
        "the frame sent after the drops arrived last"
    );
    assert_eq!(
        received + lost,
        SENT as u64 + 1,
        "every frame is either received or counted lost"
    );
}
