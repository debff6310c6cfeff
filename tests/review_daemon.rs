//! Review of recordings made by the daemon itself (the demo tour on the built-in simulator),
//! whole and cut short as a crash leaves them: what an operator reads after a run.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

fn cannula() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cannula"))
}

fn review_json(path: &Path) -> Value {
    let out = cannula()
        .arg("review")
        .arg(path)
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "review {} failed: {}",
        path.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn demo_recording(dir: &Path) -> PathBuf {
    let out = cannula()
        .args(["demo", "--record-dir"])
        .arg(dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "demo failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("5 targets reached"), "{stdout}");
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    assert_eq!(files.len(), 1, "one finished recording: {files:?}");
    files.pop().unwrap()
}

fn modes(summary: &Value) -> Vec<String> {
    summary["modes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["mode"].as_str().unwrap().to_owned())
        .collect()
}

fn state_topic(summary: &Value) -> Value {
    summary["health"]["topics"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["topic"] == "/cannula/state")
        .unwrap()
        .clone()
}

#[test]
fn a_daemon_run_reviews_whole_and_cut_short() {
    let dir = tempfile::tempdir().unwrap();
    let run = demo_recording(dir.path());

    let whole = review_json(&run);
    assert_eq!(whole["file"]["finished"], true);
    let cycles = whole["timing"]["cycles"].as_u64().unwrap();
    assert!(
        cycles > 1000,
        "a tour at 500 Hz takes seconds: {cycles} cycles"
    );
    let state = state_topic(&whole);
    assert_eq!(
        state["messages"].as_u64(),
        Some(cycles),
        "one state message per cycle recorded"
    );
    assert_eq!(state["sequence_gaps"], 0, "the recorder dropped nothing");
    let m = modes(&whole);
    for mode in ["hold", "homing", "move_tip", "disabled"] {
        assert!(
            m.iter().any(|x| x == mode),
            "mode {mode} missing from {m:?}"
        );
    }
    // The tip followed its commanded path closely, and the IK never failed.
    let tip_rms = whole["tip"]["position_rms_mm"].as_f64().unwrap();
    assert!(tip_rms < 0.5, "tip tracking rms {tip_rms} mm");
    assert_eq!(whole["ik"]["failures"], 0);
    for axis in whole["tracking"].as_array().unwrap() {
        let rms = axis["rms"].as_f64().unwrap();
        assert!(rms.is_finite() && rms < 1.0, "{axis}");
    }

    // A crash leaves the file without its end: cut a copy in the middle of the data.
    let bytes = std::fs::read(&run).unwrap();
    let partial = dir.path().join("crashed.mcap.partial");
    std::fs::write(&partial, &bytes[..bytes.len() * 3 / 5]).unwrap();
    let cut = review_json(&partial);
    assert_eq!(cut["file"]["finished"], false);
    let cut_cycles = cut["timing"]["cycles"].as_u64().unwrap();
    assert!(
        cut_cycles > 100 && cut_cycles < cycles,
        "a cut file keeps its complete chunks: {cut_cycles} of {cycles}"
    );
    assert_eq!(
        state_topic(&cut)["sequence_gaps"],
        0,
        "what is kept has no gaps"
    );

    // And `cannula recover` makes it a valid recording again, which reviews the same.
    let out = cannula().arg("recover").arg(&partial).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let recovered = dir.path().join("crashed.mcap");
    let again = review_json(&recovered);
    assert_eq!(again["file"]["finished"], true);
    assert!(again["timing"]["cycles"].as_u64().unwrap() >= cut_cycles - 1);
}
