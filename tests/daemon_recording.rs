//! A `cannula run --sim` process recorded from start to SIGTERM: the signal stops the motion in
//! progress, disables the drives and finishes the file (`.mcap.partial` renamed to `.mcap`); the
//! file reads back with one `/cannula/state` per cycle that ran (none lost), a SYNC on
//! `/cannula/can` in every cycle, the operator's requests on `/cannula/command`.

mod daemon_support;

use std::time::Duration;

use daemon_support::*;
use serde_json::{json, Value};

fn time_ns(v: &Value) -> i128 {
    let t = &v["timestamp"];
    t["sec"].as_u64().unwrap() as i128 * 1_000_000_000 + t["nsec"].as_u64().unwrap() as i128
}

/// The CAN frames the recorder reports as dropped ("dropped: A state, B CAN, ...").
fn dropped_can(stdout: &str) -> u64 {
    let line = stdout
        .lines()
        .find(|l| l.contains("dropped: "))
        .unwrap_or_else(|| panic!("no recorder line on stdout:\n{stdout}"));
    let after = line.split("dropped: ").nth(1).unwrap();
    let state: u64 = after.split(' ').next().unwrap().parse().unwrap();
    assert_eq!(state, 0, "states dropped: {line}");
    after
        .split(", ")
        .nth(1)
        .and_then(|t| t.strip_suffix(" CAN"))
        .expect("CAN drop count")
        .parse()
        .unwrap()
}

/// "cycles: N, overruns: M" from the daemon's report.
fn report_counts(stdout: &str) -> (u64, u64) {
    let line = stdout
        .lines()
        .find(|l| l.starts_with("cycles: "))
        .unwrap_or_else(|| panic!("no cycle report on stdout:\n{stdout}"));
    let nums: Vec<u64> = line
        .split(|c: char| !c.is_ascii_digit())
        .filter(|t| !t.is_empty())
        .map(|t| t.parse().unwrap())
        .collect();
    (nums[0], nums[1])
}

#[test]
fn sigterm_mid_move_shuts_down_cleanly_and_the_recording_has_every_cycle() {
    let _one = exclusive();
    let mut daemon = DaemonProcess::start("");
    let mut c = daemon.client();
    c.enable_and_home();
    c.ok(json!({"id": "m", "cmd": "mark", "text": "before the long move"}));
    let tip = c.status()["tip"]["position_mm"].clone();
    let target = [
        tip[0].as_f64().unwrap(),
        tip[1].as_f64().unwrap(),
        tip[2].as_f64().unwrap() + 4.0,
    ];
    c.ok(json!({"id": "t", "cmd": "move_tip", "position_mm": target, "speed_mm_s": 1.0}));
    c.wait_status(Duration::from_secs(2), |s| s["mode"] == "move_tip");
    std::thread::sleep(Duration::from_millis(500));
    // While running, the recording is the partial file.
    let names: Vec<String> = std::fs::read_dir(&daemon.runs)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        names.len() == 1 && names[0].ends_with(".mcap.partial"),
        "while running: {names:?}"
    );
    drop(c);

    let (status, stdout, stderr) = daemon.terminate();
    assert!(status.success(), "exit {status}:\n{stdout}\n{stderr}");
    assert!(
        !stderr.contains("drives still enabled"),
        "drives left enabled:\n{stderr}"
    );
    let (cycles, overruns) = report_counts(&stdout);
    let path = single_recording(&daemon.runs);
    assert!(
        stdout.contains(&path.display().to_string()),
        "the report names the file:\n{stdout}"
    );
    let rec = Recording::read(&path);

    // Every channel's sequence numbers run without a gap: nothing was dropped.
    let mut seqs: std::collections::BTreeMap<String, u32> = Default::default();
    for m in &rec.messages {
        let last = seqs.entry(m.channel.topic.clone()).or_insert(0);
        assert_eq!(m.sequence, *last + 1, "{}: sequence gap", m.channel.topic);
        *last = m.sequence;
    }

    // One state per cycle that ran; cycle numbers rise by one except where the loop skipped
    // periods, and each state says how many it skipped before it: every jump is explained.
    let states = rec.topic("/cannula/state");
    assert_eq!(states.len() as u64, cycles, "one /cannula/state per cycle");
    let numbers: Vec<u64> = states
        .iter()
        .map(|s| s["cycle"].as_u64().unwrap())
        .collect();
    let missed: Vec<u64> = states
        .iter()
        .map(|s| s["missed_cycles"].as_u64().expect("missed_cycles"))
        .collect();
    assert!(
        numbers.windows(2).all(|w| w[1] > w[0]),
        "cycle numbers must increase"
    );
    // A late first wake-up skips the first numbers too.
    assert_eq!(numbers[0], missed[0], "first cycle");
    for i in 1..numbers.len() {
        assert_eq!(
            numbers[i] - numbers[i - 1] - 1,
            missed[i],
            "cycle {} after {}: the jump is not the skipped periods recorded",
            numbers[i],
            numbers[i - 1]
        );
    }
    let stalls = missed.iter().filter(|&&m| m > 0).count() as u64;
    assert_eq!(stalls, overruns, "one overrun per stall");
    let stall_events = rec
        .topic("/cannula/events")
        .iter()
        .filter(|e| {
            e["message"]
                .as_str()
                .is_some_and(|m| m.starts_with("stall ("))
        })
        .count() as u64;
    assert_eq!(stall_events, stalls, "one stall event per stall");

    // A SYNC goes out in every cycle: the k-th SYNC after the loop started lies between the
    // k-th and the (k+1)-th wake-up. The slack covers the two clocks the timestamps come from
    // (CAN frames: wall clock when sent; states: monotonic at wake-up, shifted to wall time).
    let slack = 300_000;
    let wake: Vec<i128> = states.iter().map(time_ns).collect();
    let syncs: Vec<i128> = rec
        .topic("/cannula/can")
        .iter()
        .filter(|f| f["direction"] == "tx" && f["id"] == SYNC_ID)
        .map(time_ns)
        .collect();
    // The recorder drops (and counts) frames rather than block the loop: a SYNC may be
    // missing from the file only where the report counts a dropped CAN frame.
    let can_dropped = dropped_can(&stdout);
    let mut k = syncs
        .iter()
        .position(|t| *t >= wake[0] - slack)
        .expect("SYNC frames during the loop");
    let (mut missing, mut extra) = (0u64, 0u64);
    for (i, t) in wake.iter().enumerate() {
        let next = wake.get(i + 1).copied().unwrap_or(i128::MAX - slack);
        while k < syncs.len() && syncs[k] < t - slack {
            extra += 1;
            k += 1;
        }
        if k < syncs.len() && syncs[k] <= next + slack {
            k += 1;
        } else {
            missing += 1;
            eprintln!("cycle {} (state {i}): no SYNC recorded", numbers[i]);
        }
    }
    assert_eq!(extra, 0, "SYNC frames outside any cycle");
    assert!(
        missing <= can_dropped,
        "{missing} cycles without a recorded SYNC, but only {can_dropped} CAN frames dropped"
    );

    // The signal stopped the move before disabling: move_tip, then hold, then disabled.
    let modes: Vec<&str> = states.iter().map(|s| s["mode"].as_str().unwrap()).collect();
    let last_move = modes
        .iter()
        .rposition(|m| *m == "move_tip")
        .expect("move_tip recorded");
    let tail = &modes[last_move + 1..];
    let first_disabled = tail
        .iter()
        .position(|m| *m == "disabled")
        .expect("disabled at the end");
    assert!(
        tail[..first_disabled].iter().all(|m| *m == "hold"),
        "after the move: {:?}",
        &tail[..first_disabled.min(20)]
    );
    assert!(tail[first_disabled..].iter().all(|m| *m == "disabled"));
    let last = states.last().unwrap();
    for d in last["drives"].as_array().unwrap() {
        assert_ne!(d["state"], "operation enabled", "drive left enabled: {d}");
    }
    assert_eq!(last["drives"].as_array().unwrap().len(), 6);

    // The operator's requests and replies, the mark among them.
    let commands = rec.topic("/cannula/command");
    assert!(
        commands
            .iter()
            .any(|c| c.to_string().contains("before the long move")),
        "mark not in /cannula/command: {commands:#?}"
    );
    assert!(commands.iter().any(|c| c.to_string().contains("move_tip")));
}
