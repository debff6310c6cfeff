//! A full ring drops and counts without blocking the loop, and the drops are recorded.

mod record_support;

use std::sync::mpsc;
use std::sync::{Arc, Mutex};

use cannula::record::{topics, Recorder, StateRecord};
use record_support::*;

const CAPACITY: usize = 8;
const EXTRA: usize = 50;

#[test]
fn full_rings_drop_and_count_while_the_writer_is_stuck() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    cfg.state_ring_capacity = CAPACITY;
    cfg.can_ring_capacity = CAPACITY;

    // The backbone callback runs on the writer thread for the first state: it reports that it
    // entered, then blocks until released. While it blocks nothing drains the rings, so what
    // the loop side does against a full ring is deterministic.
    let (entered_tx, entered_rx) = mpsc::channel::<()>();
    let (release_tx, release_rx) = mpsc::channel::<()>();
    let entered_tx = Mutex::new(entered_tx);
    let release_rx = Arc::new(Mutex::new(release_rx));
    let gate = release_rx.clone();
    cfg.backbone_rate_hz = 1.0;
    let stuck: cannula::record::BackboneFn = Box::new(move |_s: &StateRecord| {
        let _ = entered_tx.lock().unwrap().send(());
        let _ = gate.lock().unwrap().recv();
        Vec::new()
    });
    let (recorder, mut rings) = Recorder::start(cfg, Some(stuck)).unwrap();

    assert!(rings.push_state(&state(0)));
    entered_rx.recv().unwrap(); // the writer took cycle 0 and is now stuck

    // The loop keeps pushing: exactly CAPACITY fit, the rest are refused at once and counted.
    let mut accepted = 0;
    for c in 1..=(CAPACITY + EXTRA) as u64 {
        if rings.push_state(&state(c)) {
            accepted += 1;
        }
    }
    let mut frames_accepted = 0;
    for k in 0..CAPACITY + EXTRA {
        if rings.push_can(&frame(1, k % FRAMES_PER_CYCLE)) {
            frames_accepted += 1;
        }
    }
    assert_eq!(accepted, CAPACITY);
    assert_eq!(frames_accepted, CAPACITY);
    assert_eq!(rings.state_dropped(), EXTRA as u64);
    assert_eq!(rings.can_dropped(), EXTRA as u64);

    release_tx.send(()).unwrap();
    drop(release_tx); // later backbone calls return at once
    let summary = recorder.finish().unwrap();
    assert_eq!(summary.stats.state_dropped, EXTRA as u64);
    assert_eq!(summary.stats.can_dropped, EXTRA as u64);
    assert_eq!(summary.stats.state_written, 1 + CAPACITY as u64);

    let buf = std::fs::read(&summary.path).unwrap();
    let msgs = messages(&buf);
    assert_sequences_contiguous(&msgs);
    let t = by_topic(&msgs);
    // The kept cycles are 0..=CAPACITY; the reader sees the gap from the cycle numbers.
    let cycles: Vec<u64> = t[topics::STATE]
        .iter()
        .map(|m| json(m)["cycle"].as_u64().unwrap())
        .collect();
    assert_eq!(cycles, (0..=CAPACITY as u64).collect::<Vec<_>>());
    assert_eq!(t[topics::CAN].len(), CAPACITY);

    // The drop counts are in the stats topic and in warning events.
    let last = json(t[topics::RECORDER].last().unwrap());
    assert_eq!(last["state_dropped"], EXTRA as u64);
    assert_eq!(last["can_dropped"], EXTRA as u64);
    let warnings: Vec<String> = t[topics::EVENTS]
        .iter()
        .map(|m| json(m))
        .filter(|e| e["name"] == "recorder" && e["level"] == 3)
        .map(|e| e["message"].as_str().unwrap().to_string())
        .collect();
    assert!(
        warnings.iter().any(|w| w.contains("50 state records")),
        "{warnings:?}"
    );
    assert!(
        warnings.iter().any(|w| w.contains("50 CAN records")),
        "{warnings:?}"
    );
}

#[test]
fn operator_queue_full_is_an_error_not_a_wait() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    cfg.async_queue_capacity = 2;
    let (entered_tx, entered_rx) = mpsc::channel::<()>();
    let (release_tx, release_rx) = mpsc::channel::<()>();
    let entered_tx = Mutex::new(entered_tx);
    let release_rx = Mutex::new(release_rx);
    let stuck: cannula::record::BackboneFn = Box::new(move |_s: &StateRecord| {
        let _ = entered_tx.lock().unwrap().send(());
        let _ = release_rx.lock().unwrap().recv();
        Vec::new()
    });
    let (recorder, mut rings) = Recorder::start(cfg, Some(stuck)).unwrap();
    rings.push_state(&state(0));
    entered_rx.recv().unwrap();
    let handle = recorder.handle();
    let results: Vec<_> = (0..5).map(|i| handle.mark(format!("note {i}"))).collect();
    assert!(results[0].is_ok() && results[1].is_ok());
    for r in &results[2..] {
        let e = r.as_ref().unwrap_err().to_string();
        assert!(
            e.contains("queue is full") && e.contains("/cannula/events"),
            "{e}"
        );
    }
    drop(release_tx);
    let summary = recorder.finish().unwrap();
    assert_eq!(summary.stats.async_dropped, 3);
    let buf = std::fs::read(&summary.path).unwrap();
    let msgs = messages(&buf);
    let events: Vec<_> = by_topic(&msgs)[topics::EVENTS]
        .iter()
        .map(|m| json(m))
        .collect();
    let marks: Vec<_> = events.iter().filter(|e| e["name"] == "mark").collect();
    assert_eq!(marks.len(), 2);
    assert_eq!(marks[1]["message"], "note 1");
    assert!(events
        .iter()
        .any(|e| e["message"] == "recorder dropped 3 operator messages (queue full), 3 in total"));
    // After finish the handle reports that the recorder stopped.
    let e = handle.mark("late").unwrap_err().to_string();
    assert!(e.contains("stopped"), "{e}");
}
