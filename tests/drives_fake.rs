//! The master's bring-up and cycle against a deliberately minimal scripted slave (not the
//! simulator): checks what the master puts on the wire, frame by frame, and that it reacts to a
//! drive's fault, EMCY and heartbeat loss. The simulator-based tests are in `drives_sim.rs`.

mod support;

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use support::{spawn_slaves, Script};

use cannula::can::inproc::InprocBus;
use cannula::can::{Bus, Frame};
use cannula::canopen::pdo::CspCommand;
use cannula::canopen::NodeId;
use cannula::cia402::State;
use cannula::drives::{DriveEvent, DriveNetwork, DrivesError, NetworkConfig, Phase};

fn config(ids: &[u8]) -> NetworkConfig {
    let mut c = NetworkConfig::new(
        ids.iter().map(|&i| NodeId::new(i).unwrap()).collect(),
        Duration::from_millis(2),
    );
    c.drive_heartbeat = Duration::from_millis(20);
    c.heartbeat_timeout = Duration::from_millis(60);
    c.master_heartbeat = None;
    c
}

fn run_cycles(net: &mut DriveNetwork, n: usize, mut each: impl FnMut(&mut DriveNetwork, usize)) {
    let mut events = Vec::new();
    for i in 0..n {
        each(net, i);
        net.exchange(Instant::now()).unwrap();
        events.extend_from_slice(net.events());
        std::thread::sleep(Duration::from_millis(2));
    }
}

#[test]
fn bring_up_puts_the_expected_frames_on_the_wire_and_enables() {
    let bus = InprocBus::new("fake-bringup");
    let slaves = bus.endpoint();
    let mut spy = bus.endpoint_with_capacity(100_000);
    let script = Arc::new(Script::default());
    let handle = spawn_slaves(slaves, vec![1, 2], script.clone());

    let mut net = DriveNetwork::new(Box::new(bus), config(&[1, 2])).unwrap();
    net.bring_up().unwrap();
    assert_eq!(net.phase(), Phase::Running);
    for i in 0..2 {
        let st = net.status(i).unwrap();
        assert_eq!(st.state, Some(State::OperationEnabled), "{st:?}");
        // The first RPDOs held the drive where it was.
        assert_eq!(st.actual_position, 1000 * (i as i32 + 1));
    }

    // What the master sent, in order (the spy also sees the slaves' frames: skip those).
    let mut sent: Vec<Frame> = Vec::new();
    while let Ok(Some(rx)) = spy.try_recv() {
        let id = rx.frame.id();
        if id == 0 || id == 0x080 || (0x200..0x280).contains(&id) || (0x600..0x680).contains(&id) {
            sent.push(rx.frame);
        }
    }
    let f = |id, d: &[u8]| Frame::new(id, d).unwrap();
    assert_eq!(sent[0], f(0x000, &[0x81, 1]));
    assert_eq!(sent[1], f(0x000, &[0x81, 2]));
    let to_node1: Vec<Frame> = sent.iter().copied().filter(|f| f.id() == 0x601).collect();
    let expected_config = [
        f(0x601, &[0x2B, 0x17, 0x10, 0x00, 20, 0, 0, 0]), // 0x1017 = 20 ms
        f(0x601, &[0x23, 0x00, 0x14, 0x01, 0x01, 0x02, 0x00, 0x80]), // RPDO1 off
        f(0x601, &[0x2F, 0x00, 0x16, 0x00, 0, 0, 0, 0]),
        f(0x601, &[0x23, 0x00, 0x16, 0x01, 0x10, 0x00, 0x40, 0x60]),
        f(0x601, &[0x23, 0x00, 0x16, 0x02, 0x20, 0x00, 0x7A, 0x60]),
        f(0x601, &[0x2F, 0x00, 0x16, 0x00, 2, 0, 0, 0]),
        f(0x601, &[0x2F, 0x00, 0x14, 0x02, 1, 0, 0, 0]),
        f(0x601, &[0x23, 0x00, 0x14, 0x01, 0x01, 0x02, 0x00, 0x00]), // RPDO1 on
        f(0x601, &[0x23, 0x00, 0x18, 0x01, 0x81, 0x01, 0x00, 0x80]), // TPDO1 off
        f(0x601, &[0x2F, 0x00, 0x1A, 0x00, 0, 0, 0, 0]),
        f(0x601, &[0x23, 0x00, 0x1A, 0x01, 0x10, 0x00, 0x41, 0x60]),
        f(0x601, &[0x23, 0x00, 0x1A, 0x02, 0x20, 0x00, 0x64, 0x60]),
        f(0x601, &[0x2F, 0x00, 0x1A, 0x00, 2, 0, 0, 0]),
        f(0x601, &[0x2F, 0x00, 0x18, 0x02, 1, 0, 0, 0]),
        f(0x601, &[0x23, 0x00, 0x18, 0x01, 0x81, 0x01, 0x00, 0x00]), // TPDO1 on
        f(0x601, &[0x2F, 0x60, 0x60, 0x00, 8, 0, 0, 0]),             // mode 8
        f(0x601, &[0x2F, 0xC2, 0x60, 0x01, 2, 0, 0, 0]),             // 2
        f(0x601, &[0x2F, 0xC2, 0x60, 0x02, 0xFD, 0, 0, 0]),          // x 10^-3 s
        f(0x601, &[0x40, 0x61, 0x60, 0x00, 0, 0, 0, 0]),             // read 0x6061
        f(0x601, &[0x40, 0x41, 0x60, 0x00, 0, 0, 0, 0]),             // read statusword
        f(0x601, &[0x40, 0x64, 0x60, 0x00, 0, 0, 0, 0]),             // read position
    ];
    assert_eq!(to_node1, expected_config);
    let start = sent
        .iter()
        .position(|f| f.id() == 0 && f.data() == [0x01, 1]);
    let first_sync = sent.iter().position(|f| f.id() == 0x080);
    assert!(
        start.is_some() && start < first_sync,
        "NMT start before the first SYNC"
    );
    // Enable sequence on node 1's RPDOs: shutdown, switch on, enable, target = its position.
    let cws: Vec<u16> = sent
        .iter()
        .filter(|f| f.id() == 0x201)
        .map(|f| CspCommand::decode(f).unwrap().controlword)
        .collect();
    let mut steps = cws.clone();
    steps.dedup();
    assert_eq!(steps, [0x06, 0x07, 0x0F], "{cws:?}");
    assert!(sent
        .iter()
        .filter(|f| f.id() == 0x201)
        .all(|f| CspCommand::decode(f).unwrap().target_position == 1000));

    script.stop.store(true, Ordering::Relaxed);
    handle.join().unwrap();
}

#[test]
fn cycle_follows_targets_reports_fault_and_resets_it() {
    let bus = InprocBus::new("fake-cycle");
    let script = Arc::new(Script::default());
    let handle = spawn_slaves(bus.endpoint(), vec![3], script.clone());
    let mut net = DriveNetwork::new(Box::new(bus), config(&[3])).unwrap();
    net.bring_up().unwrap();

    run_cycles(&mut net, 20, |net, i| {
        net.set_targets(&[3000 + 10 * i as i32])
    });
    let st = net.status(0).unwrap();
    assert!(st.actual_position > 3000, "{st:?}");

    *script.fault_node.lock().unwrap() = 3;
    let mut events = Vec::new();
    for _ in 0..20 {
        net.exchange(Instant::now()).unwrap();
        events.extend_from_slice(net.events());
        std::thread::sleep(Duration::from_millis(2));
    }
    assert!(
        events
            .iter()
            .any(|e| matches!(e, DriveEvent::Emcy { node: 3, emcy } if emcy.code == 0x8611)),
        "{events:?}"
    );
    assert!(
        events.iter().any(|e| matches!(
            e,
            DriveEvent::Fault {
                node: 3,
                state: State::Fault,
                ..
            }
        )),
        "{events:?}"
    );
    let st = net.status(0).unwrap();
    assert_eq!(st.state, Some(State::Fault));
    assert!(
        !st.enable_requested,
        "a faulted drive is not re-enabled by itself"
    );

    net.reset_fault(3).unwrap();
    let mut events = Vec::new();
    for _ in 0..40 {
        net.exchange(Instant::now()).unwrap();
        events.extend_from_slice(net.events());
        if net.status(0).unwrap().state == Some(State::OperationEnabled) {
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    assert_eq!(net.status(0).unwrap().state, Some(State::OperationEnabled));
    assert!(events
        .iter()
        .any(|e| matches!(e, DriveEvent::FaultCleared { node: 3, .. })));

    script.stop.store(true, Ordering::Relaxed);
    handle.join().unwrap();
}

#[test]
fn heartbeat_loss_is_reported_within_the_consumer_time() {
    let bus = InprocBus::new("fake-heartbeat");
    let script = Arc::new(Script::default());
    let handle = spawn_slaves(bus.endpoint(), vec![4, 5], script.clone());
    let mut net = DriveNetwork::new(Box::new(bus), config(&[4, 5])).unwrap();
    net.bring_up().unwrap();

    *script.silent_node.lock().unwrap() = 5;
    let stopped = Instant::now();
    let mut lost_at = None;
    while stopped.elapsed() < Duration::from_millis(500) {
        net.exchange(Instant::now()).unwrap();
        if let Some(e) = net
            .events()
            .iter()
            .find(|e| matches!(e, DriveEvent::HeartbeatLost { .. }))
        {
            assert!(
                matches!(e, DriveEvent::HeartbeatLost { node: 5, .. }),
                "{e:?}"
            );
            lost_at = Some(stopped.elapsed());
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let lost_at = lost_at.expect("heartbeat loss reported");
    // Last heartbeat <= 20 ms before the stop, timeout 60 ms: reported by ~60 ms after it (plus
    // scheduling noise on a loaded machine; the bound is deliberately loose).
    assert!(lost_at <= Duration::from_millis(400), "{lost_at:?}");
    assert!(net.status(1).unwrap().heartbeat_lost);
    assert!(!net.status(0).unwrap().heartbeat_lost);

    script.stop.store(true, Ordering::Relaxed);
    handle.join().unwrap();
}

#[test]
fn sdo_to_a_missing_object_returns_the_decoded_abort() {
    let bus = InprocBus::new("fake-sdo");
    let script = Arc::new(Script::default());
    let handle = spawn_slaves(bus.endpoint(), vec![6], script.clone());
    let mut net = DriveNetwork::new(Box::new(bus), config(&[6])).unwrap();
    net.bring_up().unwrap();
    let mut buf = [0u8; 8];
    let err = net.sdo_upload(6, 0x2345, 1, &mut buf).unwrap_err();
    assert!(
        matches!(&err, DrivesError::Sdo { node: 6, source, .. }
            if source.to_string().contains("object does not exist")),
        "{err}"
    );
    assert!(matches!(
        net.sdo_upload(9, 0x1000, 0, &mut buf),
        Err(DrivesError::UnknownNode { node: 9 })
    ));
    script.stop.store(true, Ordering::Relaxed);
    handle.join().unwrap();
}

#[test]
fn quick_stop_sends_0x02_and_leaves_the_drive_stopped() {
    let bus = InprocBus::new("fake-quickstop");
    let mut spy = bus.endpoint_with_capacity(100_000);
    let script = Arc::new(Script::default());
    let handle = spawn_slaves(bus.endpoint(), vec![2], script.clone());
    let mut net = DriveNetwork::new(Box::new(bus), config(&[2])).unwrap();
    net.bring_up().unwrap();
    while spy.try_recv().unwrap().is_some() {}

    net.quick_stop_all();
    let mut events = Vec::new();
    run_cycles(&mut net, 10, |net, _| {
        events.extend_from_slice(net.events())
    });
    assert_eq!(net.status(0).unwrap().state, Some(State::QuickStopActive));
    assert!(
        !events
            .iter()
            .any(|e| matches!(e, DriveEvent::TransitionFailed { .. })),
        "{events:?}"
    );
    let mut cws = Vec::new();
    while let Some(rx) = spy.try_recv().unwrap() {
        if rx.frame.id() == 0x202 {
            cws.push(CspCommand::decode(&rx.frame).unwrap().controlword);
        }
    }
    assert!(cws.contains(&0x02), "{cws:?}");

    net.reset_fault(2).unwrap();
    run_cycles(&mut net, 20, |_, _| {});
    assert_eq!(net.status(0).unwrap().state, Some(State::OperationEnabled));
    script.stop.store(true, Ordering::Relaxed);
    handle.join().unwrap();
}

/// A drive that faults during bring-up (here at the first SYNC, while it is being enabled) is
/// an error naming it and its EMCY, and the master never sends it a fault reset (controlword
/// bit 7): resetting it on the way to operation enabled would hide why it faulted.
#[test]
fn a_fault_during_bring_up_is_an_error_and_never_reset() {
    let bus = InprocBus::new("fake-bringup-fault");
    let slaves = bus.endpoint();
    let mut spy = bus.endpoint_with_capacity(100_000);
    let script = Arc::new(Script::default());
    *script.fault_node.lock().unwrap() = 2;
    let handle = spawn_slaves(slaves, vec![1, 2], script.clone());

    let mut net = DriveNetwork::new(Box::new(bus), config(&[1, 2])).unwrap();
    let err = net.bring_up().unwrap_err();
    match &err {
        DrivesError::FaultDuringBringUp {
            node: 2,
            emcy: Some(0x8611),
            ..
        } => {}
        other => panic!("expected node 2's fault during bring-up, got {other:?}"),
    }
    let text = err.to_string();
    assert!(
        text.contains("node 2") && text.contains("0x8611") && text.contains("not reset"),
        "{text}"
    );
    assert_ne!(net.phase(), Phase::Running);

    let mut resets = 0;
    let mut rpdos_to_2 = 0;
    while let Ok(Some(rx)) = spy.try_recv() {
        if rx.frame.id() == 0x202 {
            rpdos_to_2 += 1;
            if CspCommand::decode(&rx.frame).unwrap().controlword & 0x80 != 0 {
                resets += 1;
            }
        }
    }
    assert!(rpdos_to_2 > 0, "node 2 was being enabled when it faulted");
    assert_eq!(resets, 0, "the master sent node 2 a fault reset");
    script.stop.store(true, Ordering::Relaxed);
    handle.join().unwrap();
}
