//! A recorder process killed mid-run (SIGKILL) leaves `NAME.mcap.partial` without summary or
//! footer and with a half-written last chunk; `cannula review` reads it linearly and reports
//! the run up to the last data that reached the disk.

mod review_support;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use review_support::*;

const DIR_ENV: &str = "CANNULA_REVIEW_CRASH_DIR";

/// The child process of `a_recording_left_by_a_killed_process_reviews_up_to_the_crash`: records
/// a paced run into the directory it is given until it is killed. Not a test on its own.
#[test]
#[ignore = "run as a child process by the crash test"]
fn crash_child() {
    let dir = std::env::var_os(DIR_ENV).expect("the crash test sets the directory");
    record_run(std::path::Path::new(&dir), &Spec::TEST);
}

#[test]
fn a_recording_left_by_a_killed_process_reviews_up_to_the_crash() {
    let dir = tempfile::tempdir().unwrap();
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(["--ignored", "--exact", "crash_child", "--test-threads", "1"])
        .env(DIR_ENV, dir.path())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let partial = dir.path().join("bench-run.mcap.partial");
    let started = Instant::now();
    while !partial.exists() {
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "the child never started recording"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // About 2.5 s of a 4.8 s run, then the equivalent of a power cut for the process.
    std::thread::sleep(Duration::from_millis(2500));
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        !dir.path().join("bench-run.mcap").exists(),
        "killed before finishing"
    );

    let out = Command::new(env!("CARGO_BIN_EXE_cannula"))
        .args(["review", partial.to_str().unwrap(), "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["file"]["finished"], false);
    assert_eq!(v["file"]["complete"], false);
    let cycles = v["timing"]["cycles"].as_u64().unwrap();
    let last = v["timing"]["last_cycle"].as_u64().unwrap();
    eprintln!("killed after about 2.5 s: {cycles} cycles (up to #{last}) had reached the disk");
    assert!(cycles >= 100, "only {cycles} cycles reached the disk");
    assert!(last < CYCLES - 1, "the run was cut");
    // A gapless prefix of the run: cycles 0..=last, less the overrun's skipped ones.
    let skipped = if last >= OVERRUN_SKIP.end {
        OVERRUN_SKIP.end - OVERRUN_SKIP.start
    } else {
        0
    };
    assert_eq!(v["timing"]["first_cycle"], 0);
    assert_eq!(cycles, last + 1 - skipped);
    for t in v["health"]["topics"].as_array().unwrap() {
        assert_eq!(t["sequence_gaps"], 0, "{t}");
    }
    // The events and modes up to the crash are there.
    let modes = v["modes"].as_array().unwrap();
    assert_eq!(modes[0]["mode"], "disabled");
    assert!(modes.len() >= 2, "{modes:?}");
}
