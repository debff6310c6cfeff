//! The one counting global allocator of the no-allocation tests (`tests/*_noalloc.rs`, and the
//! bus tests with a no-allocation case). `mod alloc_support;` installs it as the test binary's
//! global allocator; [`counted`] runs a closure with counting armed on the calling thread only,
//! so the harness's and other threads' allocations (a loaded machine, the operator side of a
//! loop test) never count.
#![allow(dead_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct CountingAllocator;

thread_local! {
    // Const-initialised without destructors: touching them from the allocator never allocates.
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
    static FREES: Cell<u64> = const { Cell::new(0) };
}

fn note(counter: &'static std::thread::LocalKey<Cell<u64>>) {
    // try_with: the allocator may run while this thread's locals are being torn down.
    if ARMED.try_with(Cell::get).unwrap_or(false) {
        let _ = counter.try_with(|n| n.set(n.get() + 1));
    }
}

// SAFETY: forwards every call to the system allocator; the bookkeeping touches const
// thread-locals only.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(&ALLOCATIONS);
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(&ALLOCATIONS);
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        note(&FREES);
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(&ALLOCATIONS);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

/// What the allocator saw on this thread while a closure ran.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Counts {
    /// Allocations and reallocations.
    pub allocations: u64,
    pub frees: u64,
}

impl Counts {
    pub fn total(&self) -> u64 {
        self.allocations + self.frees
    }
}

impl std::ops::AddAssign for Counts {
    fn add_assign(&mut self, other: Counts) {
        self.allocations += other.allocations;
        self.frees += other.frees;
    }
}

/// Runs `f` with counting armed on this thread; its result and what it allocated and freed.
pub fn counted<R>(f: impl FnOnce() -> R) -> (R, Counts) {
    ALLOCATIONS.with(|n| n.set(0));
    FREES.with(|n| n.set(0));
    ARMED.with(|a| a.set(true));
    let r = f();
    ARMED.with(|a| a.set(false));
    let counts = Counts {
        allocations: ALLOCATIONS.with(Cell::get),
        frees: FREES.with(Cell::get),
    };
    (r, counts)
}

/// Allocations made by this thread while `f` runs.
pub fn allocations_in(f: impl FnOnce()) -> u64 {
    counted(f).1.allocations
}

/// Panics unless the counter sees a deliberate allocation and free, and nothing once disarmed:
/// every no-allocation test file calls it, so none can pass on a counter that never counts.
pub fn assert_the_counter_counts() {
    let (len, counts) = counted(|| std::hint::black_box(vec![7u8; 32]).len());
    assert_eq!(len, 32);
    assert_eq!(
        counts,
        Counts {
            allocations: 1,
            frees: 1
        },
        "the deliberate allocation and free were not both counted"
    );
    drop(std::hint::black_box(vec![1u8; 8]));
    assert_eq!(
        ALLOCATIONS.with(Cell::get) + FREES.with(Cell::get),
        2,
        "counting continued after disarming"
    );
}
