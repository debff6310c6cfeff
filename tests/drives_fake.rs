//! The master's bring-up and cycle against a deliberately minimal scripted slave (not the
//! simulator): checks what the master puts on the wire, frame by frame, and that it reacts to a
//! drive's fault, EMCY and heartbeat loss. The simulator-based tests are in `drives_sim.rs`.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use cannula::can::inproc::InprocBus;
use cannula::can::{Bus, Frame};
use cannula::canopen::emcy::Emcy;
use cannula::canopen::nmt::{bootup_frame, heartbeat_frame, NmtRequest, NmtState};
use cannula::canopen::pdo::{CspCommand, CspFeedback};
use cannula::canopen::sdo::{AbortCode, ObjectDictionary, SdoServer};
use cannula::canopen::NodeId;
use cannula::cia402::{DeviceStateMachine, State};
use cannula::drives::{DriveEvent, DriveNetwork, DrivesError, NetworkConfig, Phase};

struct Od(BTreeMap<(u16, u8), Vec<u8>>);

impl ObjectDictionary for Od {
    fn read(&mut self, index: u16, sub: u8, out: &mut [u8]) -> Result<usize, AbortCode> {
        let v = self
            .0
            .get(&(index, sub))
            .ok_or(AbortCode::OBJECT_DOES_NOT_EXIST)?;
        out[..v.len()].copy_from_slice(v);
        Ok(v.len())
    }
    fn write(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), AbortCode> {
        if index == 0x6060 {
            self.0.insert((0x6061, 0), data.to_vec());
        }
        self.0.insert((index, sub), data.to_vec());
        Ok(())
    }
}

/// Shared controls of the scripted slaves.
#[derive(Default)]
struct Script {
    stop: AtomicBool,
    /// Node that faults at its next SYNC (0 = none).
    fault_node: Mutex<u8>,
    /// Node whose heartbeat stops.
    silent_node: Mutex<u8>,
}

/// One thread playing `nodes` as trivial CiA 402 slaves that follow targets instantly.
fn spawn_slaves(mut bus: InprocBus, nodes: Vec<u8>, script: Arc<Script>) -> JoinHandle<()> {
    std::thread::spawn(move || {
        struct Slave {
            node: NodeId,
            nmt: NmtState,
            sm: DeviceStateMachine,
            sdo: SdoServer,
            od: Od,
            position: i32,
            target: i32,
            next_heartbeat: Instant,
        }
        let mut slaves: Vec<Slave> = nodes
            .iter()
            .map(|&id| {
                let node = NodeId::new(id).unwrap();
                let mut od = BTreeMap::new();
                od.insert((0x6061, 0), vec![0]);
                Slave {
                    node,
                    nmt: NmtState::PreOperational,
                    sm: DeviceStateMachine::new(),
                    sdo: SdoServer::new(node),
                    od: Od(od),
                    position: 1000 * id as i32,
                    target: 0,
                    next_heartbeat: Instant::now(),
                }
            })
            .collect();
        let statusword = |s: &Slave| s.sm.state().statusword_bits() | 0x0200;
        while !script.stop.load(Ordering::Relaxed) {
            let now = Instant::now();
            let silent = *script.silent_node.lock().unwrap();
            for s in &mut slaves {
                if now >= s.next_heartbeat && s.node.get() != silent {
                    bus.send(&heartbeat_frame(s.node, s.nmt)).unwrap();
                    s.next_heartbeat = now + Duration::from_millis(20);
                }
            }
            let Ok(Some(rx)) = bus.recv_timeout(Duration::from_millis(1)) else {
                continue;
            };
            let f = rx.frame;
            for s in &mut slaves {
                let id = s.node.get() as u16;
                if f.id() == 0 {
                    let req = NmtRequest::decode(&f).unwrap();
                    if req.applies_to(s.node) {
                        s.nmt = s.nmt.after(req.command);
                        if s.nmt == NmtState::BootUp {
                            s.sm = DeviceStateMachine::new();
                            s.sm.self_test_done();
                            bus.send(&bootup_frame(s.node)).unwrap();
                            s.nmt = NmtState::PreOperational;
                        }
                    }
                } else if f.id() == 0x600 + id {
                    if let Some(resp) = s.sdo.handle(&f, &mut s.od) {
                        s.od.0
                            .insert((0x6041, 0), statusword(s).to_le_bytes().to_vec());
                        s.od.0
                            .insert((0x6064, 0), s.position.to_le_bytes().to_vec());
                        bus.send(&resp).unwrap();
                    }
                } else if f.id() == 0x200 + id && s.nmt == NmtState::Operational {
                    let cmd = CspCommand::decode(&f).unwrap();
                    s.sm.on_controlword(cmd.controlword);
                    s.target = cmd.target_position;
                } else if f.id() == 0x080 && s.nmt == NmtState::Operational {
                    let mut fault = script.fault_node.lock().unwrap();
                    if *fault == s.node.get() {
                        *fault = 0;
                        s.sm.fault();
                        s.sm.fault_reaction_done();
                        bus.send(&Emcy::new(0x8611, 0x21).encode(s.node)).unwrap();
                    }
                    if s.sm.state() == State::OperationEnabled {
                        s.position = s.target;
                    }
                    let fb = CspFeedback {
                        statusword: statusword(s),
                        actual_position: s.position,
                    };
                    bus.send(&fb.encode(s.node)).unwrap();
                }
            }
        }
    })
}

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
