//! The independent Python check (`tests/python/check_mcap.py`, PyPI `mcap` + `jsonschema`)
//! accepts a full recording and rejects a message that breaks its schema.
//!
//! Skipped, loudly, when python3 lacks the modules; set `CANNULA_REQUIRE_PYTHON_CHECK=1` (CI
//! does, after `pip install mcap jsonschema`) to make that a failure instead.

mod record_support;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use cannula::record::{schemas, LogLevel, Recorder};
use record_support::*;

const SCRIPT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/check_mcap.py");

fn python_ready() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import mcap, jsonschema"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !ok {
        if std::env::var_os("CANNULA_REQUIRE_PYTHON_CHECK").is_some() {
            panic!("python3 with the mcap and jsonschema modules is required here");
        }
        eprintln!(
            "\n*** SKIPPED: python3 lacks `mcap`/`jsonschema` (pip install mcap jsonschema); \
             the independent MCAP check did not run ***\n"
        );
    }
    ok
}

fn check(path: &Path, extra: &[&str]) -> (bool, String) {
    let out = Command::new("python3")
        .arg(SCRIPT)
        .arg(path)
        .args(extra)
        .output()
        .unwrap();
    (
        out.status.success(),
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ),
    )
}

#[test]
fn python_check_accepts_a_recording() {
    if !python_ready() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    cfg.state_ring_capacity = 600;
    cfg.can_ring_capacity = 600 * FRAMES_PER_CYCLE;
    let (recorder, mut rings) = Recorder::start(cfg, Some(backbone())).unwrap();
    let handle = recorder.handle();
    handle
        .command(
            serde_json::json!({"id": "a", "cmd": "status"}),
            serde_json::json!({"id": "a", "ok": true, "mode": "hold"}),
        )
        .unwrap();
    for c in 0..600 {
        rings.push_state(&state(c));
        for k in 0..FRAMES_PER_CYCLE {
            rings.push_can(&frame(c, k));
        }
    }
    handle.mark("done").unwrap();
    handle
        .event(LogLevel::Error, "safety", "following error on node 3")
        .unwrap();
    let summary = recorder.finish().unwrap();
    let (ok, out) = check(&summary.path, &["--expect-states", "600"]);
    assert!(ok, "{out}");
    for topic in [
        "/cannula/backbone",
        "/cannula/tf",
        "/cannula/events",
        "/cannula/can",
    ] {
        assert!(out.contains(topic), "{topic} missing:\n{out}");
    }

    // A crash-cut copy, recovered, passes the same check.
    let bytes = std::fs::read(&summary.path).unwrap();
    let cut = dir.path().join("cut.mcap.partial");
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 5]).unwrap();
    let recovered = cannula::record::recover::default_output(&cut);
    cannula::record::recover::recover(&cut, &recovered).unwrap();
    let (ok, out) = check(&recovered, &[]);
    assert!(ok, "{out}");
}

#[test]
fn python_check_rejects_a_message_that_breaks_its_schema() {
    if !python_ready() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.mcap");
    let mut w = mcap::WriteOptions::new()
        .compression_threads(0)
        .create(std::io::BufWriter::new(
            std::fs::File::create(&path).unwrap(),
        ))
        .unwrap();
    let schema = serde_json::to_vec(&schemas::can_frame()).unwrap();
    let sid = w
        .add_schema(schemas::CAN_FRAME, "jsonschema", &schema)
        .unwrap();
    let cid = w
        .add_channel(sid, "/cannula/can", "json", &BTreeMap::new())
        .unwrap();
    // An id over 11 bits and a direction that does not exist.
    let bad =
        br#"{"timestamp":{"sec":1,"nsec":0},"direction":"sideways","id":4096,"len":0,"data":[]}"#;
    w.write_to_known_channel(
        &mcap::records::MessageHeader {
            channel_id: cid,
            sequence: 1,
            log_time: 1,
            publish_time: 1,
        },
        bad,
    )
    .unwrap();
    w.finish().unwrap();
    drop(w);
    let (ok, out) = check(&path, &[]);
    assert!(!ok, "{out}");
    assert!(out.contains("direction: 'sideways'"), "{out}");
    assert!(out.contains("id: 4096"), "{out}");
}
