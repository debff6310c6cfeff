//! The cyclic exchange must not allocate: a counting global allocator watches this thread while
//! the master runs cycles against scripted slaves.

mod support;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use cannula::can::inproc::InprocBus;
use cannula::canopen::NodeId;
use cannula::drives::{DriveNetwork, NetworkConfig};
use support::{spawn_slaves, Script};

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            ALLOCATIONS.with(|a| a.set(a.get() + 1));
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            ALLOCATIONS.with(|a| a.set(a.get() + 1));
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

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
    for cycle in 0..200 {
        for (i, t) in targets.iter_mut().enumerate() {
            *t = 1000 * (i as i32 + 1) + cycle;
        }
        COUNTING.with(|c| c.set(true));
        net.set_targets(&targets);
        net.exchange(Instant::now()).unwrap();
        frames_seen += net.events().len();
        COUNTING.with(|c| c.set(false));
        std::thread::sleep(Duration::from_millis(1));
    }
    let allocations = ALLOCATIONS.with(Cell::get);
    assert_eq!(allocations, 0, "exchange allocated {allocations} times");
    // The drives did follow: the exchange was doing real work.
    assert!(
        net.status(5).unwrap().actual_position > 6000,
        "{frames_seen}"
    );

    script.stop.store(true, Ordering::Relaxed);
    handle.join().unwrap();
}
