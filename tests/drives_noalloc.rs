//! The cyclic exchange must not allocate: a counting global allocator watches this thread while
//! the master runs cycles against scripted slaves.

mod alloc_support;
mod support;

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use alloc_support::{assert_the_counter_counts, counted, Counts};
use cannula::can::inproc::InprocBus;
use cannula::canopen::NodeId;
use cannula::drives::{DriveNetwork, NetworkConfig};
use support::{spawn_slaves, Script};

#[test]
fn the_counter_counts() {
    assert_the_counter_counts();
}

#[test]
fn exchange_does_not_allocate() {
    let bus = InprocBus::new("alloc");
    let script = Arc::new(Script::default());
    let ids = [1u8, 2, 3, 4, 5, 6];
    let handle = spawn_slaves(bus.endpoint(), ids.to_vec(), script.clone());
    let mut config = NetworkConfig::new(
        ids.iter().map(|&i| NodeId::new(i).unwrap()).collect(),
        Duration::from_millis(2),
    );
    config.master_heartbeat = None;
    config.drive_heartbeat = Duration::from_millis(20);
    config.heartbeat_timeout = Duration::from_millis(200);
    let mut net = DriveNetwork::new(Box::new(bus), config).unwrap();
    net.bring_up().unwrap();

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
