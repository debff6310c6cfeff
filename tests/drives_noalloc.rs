//! The cyclic exchange must not allocate: a counting global allocator watches this thread while
//! the master runs cycles against scripted slaves.

mod alloc_support;
mod support;

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use alloc_support::{assert_the_counter_counts, counted, Counts};
use cannula::can::inproc::InprocBus;
use cannula::can::{Bus, Frame};
use cannula::canopen::NodeId;
use cannula::drives::{DriveNetwork, NetworkConfig};
use support::{spawn_slaves, Script};

#[test]
fn the_counter_counts() {
    assert_the_counter_counts();
}

/// Six drives on `bus` brought up into CSP (2 ms cycle, drives' heartbeats watched, no master
/// heartbeat).
fn brought_up(bus: InprocBus, ids: &[u8]) -> DriveNetwork {
    let mut config = NetworkConfig::new(
        ids.iter().map(|&i| NodeId::new(i).unwrap()).collect(),
        Duration::from_millis(2),
    );
    config.master_heartbeat = None;
    config.drive_heartbeat = Duration::from_millis(20);
    config.heartbeat_timeout = Duration::from_millis(200);
    let mut net = DriveNetwork::new(Box::new(bus), config).unwrap();
    net.bring_up().unwrap();
    net
}

#[test]
fn exchange_does_not_allocate() {
    let bus = InprocBus::new("alloc");
    let script = Arc::new(Script::default());
    let ids = [1u8, 2, 3, 4, 5, 6];
    let handle = spawn_slaves(bus.endpoint(), ids.to_vec(), script.clone());
    let mut net = brought_up(bus, &ids);

    let mut targets = [0i32; 6];
    let mut frames_seen = 0;
    let mut counts = Counts::default();
    for cycle in 0..200 {
        for (i, t) in targets.iter_mut().enumerate() {
            *t = 1000 * (i as i32 + 1) + cycle;
        }
        let ((), c) = counted(|| {
            net.set_targets(&targets);
            net.exchange(Instant::now()).unwrap();
            frames_seen += net.events().len();
        });
        counts += c;
        std::thread::sleep(Duration::from_millis(1));
    }
    assert_eq!(counts, Counts::default(), "the exchange allocated or freed");
    // The drives did follow: the exchange was doing real work.
    assert!(
        net.status(5).unwrap().actual_position > 6000,
        "{frames_seen}"
    );

    script.stop.store(true, Ordering::Relaxed);
    handle.join().unwrap();
}

/// The sans-IO cyclic master on its own, the caller's buffer the only output: handing it the
/// frames, polling, setting targets and transmitting allocate nothing either.
#[test]
fn the_cyclic_master_alone_does_not_allocate() {
    let bus = InprocBus::new("alloc-cyclic");
    let script = Arc::new(Script::default());
    let ids = [1u8, 2, 3, 4, 5, 6];
    let handle = spawn_slaves(bus.endpoint(), ids.to_vec(), script.clone());
    // The master's side of the wire once the network (and its endpoint) is gone.
    let mut wire = bus.endpoint();
    let mut master = brought_up(bus, &ids).into_cyclic();
    // What the wire heard during bring-up is old.
    while let Ok(Some(_)) = wire.try_recv() {}

    let mut out: Vec<Frame> = Vec::with_capacity(ids.len() + 2);
    let mut targets = [0i32; 6];
    let mut counts = Counts::default();
    let mut sent = 0;
    for cycle in 0..200 {
        for (i, t) in targets.iter_mut().enumerate() {
            *t = 1000 * (i as i32 + 1) + cycle;
        }
        let now = Instant::now();
        let ((), c) = counted(|| {
            master.start_cycle();
            while let Ok(Some(received)) = wire.try_recv() {
                master.on_frame(&received.frame, now);
            }
            master.poll(now, &mut out);
            master.set_targets(&targets);
            master.transmit(now, &mut out).unwrap();
            for frame in out.drain(..) {
                wire.send(&frame).unwrap();
                sent += 1;
            }
        });
        counts += c;
        std::thread::sleep(Duration::from_millis(1));
    }
    assert_eq!(
        counts,
        Counts::default(),
        "the cyclic master allocated or freed"
    );
    assert_eq!(
        sent,
        200 * (ids.len() + 1),
        "one RPDO1 per drive and SYNC per cycle"
    );
    assert!(master.status(5).unwrap().actual_position > 6000);

    script.stop.store(true, Ordering::Relaxed);
    handle.join().unwrap();
}
