//! The in-process bus through the public API: fan-out, one total order, threads, named buses,
//! fault injection and timeouts.

use std::thread;
use std::time::{Duration, Instant};

use cannula::can::inproc::InprocBus;
use cannula::can::{Bus, BusSpec, CanError, ErrorFrame, ErrorKind, Frame};

fn frame(id: u16, seq: u32) -> Frame {
    Frame::new(id, &seq.to_le_bytes()).unwrap()
}

fn drain(bus: &mut dyn Bus) -> Vec<Frame> {
    let mut out = Vec::new();
    while let Some(r) = bus.try_recv().unwrap() {
        out.push(r.frame);
    }
    out
}

#[test]
fn every_frame_reaches_every_other_endpoint_in_send_order() {
    let mut a = InprocBus::new("fanout");
    let mut b = a.endpoint();
    let mut c = a.endpoint();
    let mut sent = Vec::new();
    for i in 0..100 {
        let (sender, f) = match i % 3 {
            0 => (&mut a, frame(0x181, i)),
            1 => (&mut b, frame(0x182, i)),
            _ => (&mut c, frame(0x183, i)),
        };
        sender.send(&f).unwrap();
        sent.push(f);
    }
    let others = |id: u16| {
        sent.iter()
            .copied()
            .filter(move |f| f.id() != id)
            .collect::<Vec<_>>()
    };
    assert_eq!(drain(&mut a), others(0x181));
    assert_eq!(drain(&mut b), others(0x182));
    assert_eq!(drain(&mut c), others(0x183));
}

#[test]
fn concurrent_senders_are_seen_in_the_same_order_by_all_receivers() {
    let root = InprocBus::new("order");
    let mut r1 = root.endpoint();
    let mut r2 = root.endpoint();
    let senders: Vec<_> = (0..3u16)
        .map(|k| {
            let mut tx = root.endpoint();
            thread::spawn(move || {
                for i in 0..500 {
                    tx.send(&frame(0x200 + k, i)).unwrap();
                }
            })
        })
        .collect();
    for s in senders {
        s.join().unwrap();
    }
    let seen1 = drain(&mut r1);
    let seen2 = drain(&mut r2);
    assert_eq!(seen1.len(), 1500);
    assert_eq!(seen1, seen2, "receivers disagree on the bus order");
    // Each sender's own frames stay in its send order.
    for k in 0..3u16 {
        let seqs: Vec<u32> = seen1
            .iter()
            .filter(|f| f.id() == 0x200 + k)
            .map(|f| u32::from_le_bytes(f.data().try_into().unwrap()))
            .collect();
        assert_eq!(seqs, (0..500).collect::<Vec<_>>());
    }
}

#[test]
fn request_response_across_threads_with_blocking_receive() {
    let mut master = InprocBus::new("pingpong");
    let mut slave = master.endpoint();
    let echo = thread::spawn(move || {
        for _ in 0..200 {
            let r = slave
                .recv_timeout(Duration::from_secs(10))
                .unwrap()
                .expect("request");
            let reply = Frame::new(0x580 + (r.frame.id() - 0x600), r.frame.data()).unwrap();
            slave.send(&reply).unwrap();
        }
    });
    for i in 0..200 {
        master.send(&frame(0x601, i)).unwrap();
        let r = master
            .recv_timeout(Duration::from_secs(10))
            .unwrap()
            .expect("reply");
        assert_eq!(r.frame, frame(0x581, i));
        assert!(r.timestamp.as_nanos() > 0);
    }
    echo.join().unwrap();
}

#[test]
fn recv_timeout_returns_none_when_nothing_arrives() {
    let mut a = InprocBus::new("quiet");
    let _b = a.endpoint();
    let start = Instant::now();
    assert_eq!(a.recv_timeout(Duration::from_millis(20)).unwrap(), None);
    // A lower bound only: the wait must not return early (no upper bound on a noisy machine).
    assert!(start.elapsed() >= Duration::from_millis(20));
    assert_eq!(a.try_recv().unwrap(), None);
}

#[test]
fn opening_inproc_name_twice_joins_the_same_bus() {
    let spec: BusSpec = "inproc:join-test".parse().unwrap();
    let mut a = spec.open().unwrap();
    let mut b = spec.open().unwrap();
    let mut other = "inproc:join-test-other"
        .parse::<BusSpec>()
        .unwrap()
        .open()
        .unwrap();
    assert_eq!(a.name(), "inproc:join-test");
    a.send(&frame(0x123, 7)).unwrap();
    assert_eq!(b.try_recv().unwrap().unwrap().frame, frame(0x123, 7));
    assert_eq!(other.try_recv().unwrap(), None);
    // The named bus can also be joined through the backend type.
    let mut c = InprocBus::join("join-test");
    b.send(&frame(0x124, 8)).unwrap();
    assert_eq!(c.try_recv().unwrap().unwrap().frame, frame(0x124, 8));
    assert_eq!(a.try_recv().unwrap().unwrap().frame, frame(0x124, 8));
}

#[test]
fn injected_bus_off_is_reported_in_stream_order_and_the_bus_keeps_working() {
    let mut drive = InprocBus::new("faults");
    let mut master = drive.endpoint();
    drive.send(&frame(0x181, 1)).unwrap();
    drive.inject_fault(ErrorFrame::bus_off());
    drive.send(&frame(0x181, 2)).unwrap();

    assert_eq!(master.try_recv().unwrap().unwrap().frame, frame(0x181, 1));
    let err = master.try_recv().unwrap_err();
    assert_eq!(err.kind(), ErrorKind::BusFault);
    assert!(err.bus_fault().unwrap().is_bus_off());
    assert!(err.is_recoverable());
    assert_eq!(err.to_string(), "CAN bus inproc:faults: bus-off");
    assert_eq!(master.try_recv().unwrap().unwrap().frame, frame(0x181, 2));

    drive.inject_fault(ErrorFrame::error_passive(128, 0));
    match master.recv_timeout(Duration::from_secs(1)) {
        Err(CanError::BusFault { fault, .. }) => assert!(fault.is_error_passive()),
        other => panic!("expected error-passive, got {other:?}"),
    }
}

#[test]
fn separate_buses_do_not_share_frames_and_move_across_threads() {
    let mut a: Box<dyn Bus> = Box::new(InprocBus::new("dyn"));
    let mut b: Box<dyn Bus> = "inproc:dyn-unrelated"
        .parse::<BusSpec>()
        .unwrap()
        .open()
        .unwrap();
    let handle = thread::spawn(move || {
        a.send(&frame(0x100, 1)).unwrap();
        (a, b.try_recv().unwrap())
    });
    let (_a, got) = handle.join().unwrap();
    assert_eq!(got, None, "separate buses must not share frames");
}
