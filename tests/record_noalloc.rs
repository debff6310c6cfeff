//! The loop-side push never allocates: a counting global allocator watches the pushing thread
//! while it pushes states and CAN frames, both into free slots and into full rings.

mod alloc_support;
mod record_support;

use alloc_support::{assert_the_counter_counts, counted};
use cannula::record::Recorder;
use record_support::*;

#[test]
fn counting_allocator_sees_allocations() {
    // The harness itself must be able to fail.
    assert_the_counter_counts();
}

#[test]
fn loop_side_push_does_not_allocate() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    // Small rings, so both paths are exercised: accepted and dropped-and-counted.
    cfg.state_ring_capacity = 16;
    cfg.can_ring_capacity = 64;
    // The writer is held in the backbone callback of the first state until the pushes are
    // done, so the full-ring path is certainly taken.
    let (release_tx, release_rx) = std::sync::mpsc::channel::<()>();
    let release_rx = std::sync::Mutex::new(release_rx);
    let hold: cannula::record::BackboneFn = Box::new(move |_s| {
        let _ = release_rx.lock().unwrap().recv();
        Vec::new()
    });
    let (recorder, mut rings) = Recorder::start(cfg, Some(hold)).unwrap();
    let records: Vec<_> = (0..2000u64).map(state).collect();
    let frames: Vec<_> = (0..2000u64)
        .flat_map(|c| (0..FRAMES_PER_CYCLE).map(move |k| frame(c, k)))
        .collect();

    let fault = cannula::record::LoopEvent::new(T0_NS, cannula::record::LogLevel::Error, "EMCY");
    let ((accepted, dropped), counts) = counted(|| {
        let mut accepted = 0u64;
        for (c, s) in records.iter().enumerate() {
            accepted += rings.push_state(s) as u64;
            if c % 4 == 0 {
                // The event ring (256) also fills up: 500 events.
                let e = fault.node((c % 6) as u8).code(c as u32).value(s.max_strain);
                accepted += rings.push_event(&e) as u64;
            }
            for f in &frames[c * FRAMES_PER_CYCLE..(c + 1) * FRAMES_PER_CYCLE] {
                accepted += rings.push_can(f) as u64;
            }
        }
        (
            accepted,
            rings.state_dropped() + rings.can_dropped() + rings.event_dropped(),
        )
    });
    assert_eq!(counts.allocations, 0, "the loop-side push allocated");
    assert_eq!(
        accepted + dropped,
        2000 * (1 + FRAMES_PER_CYCLE as u64) + 500
    );
    assert!(dropped > 0, "the full-ring path was exercised");
    drop(release_tx);
    recorder.finish().unwrap();
}
