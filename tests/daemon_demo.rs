//! `cannula demo` as a user runs it: the built binary tours the tip targets on the built-in
//! simulator, reaches every one within the arrival tolerance, and leaves a finished MCAP whose
//! measured tip passes through each target.

mod daemon_support;

use daemon_support::*;

/// Parses "measured tip 0.0007 mm from target" out of a demo line.
fn error_mm(line: &str) -> f64 {
    let rest = line
        .split("measured tip ")
        .nth(1)
        .unwrap_or_else(|| panic!("no measured tip in {line:?}"));
    rest.split_whitespace().next().unwrap().parse().unwrap()
}

/// Parses the target "(x, y, z) mm" out of a demo line.
fn target(line: &str) -> [f64; 3] {
    let inside = line
        .split("-> (")
        .nth(1)
        .unwrap()
        .split(')')
        .next()
        .unwrap();
    let v: Vec<f64> = inside
        .split(',')
        .map(|t| t.trim().parse().unwrap())
        .collect();
    [v[0], v[1], v[2]]
}

#[test]
fn demo_tour_reaches_every_target_and_records_it() {
    let _one = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let runs = dir.path().join("runs");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_cannula"))
        .args(["demo", "--config", DEFAULT_CONFIG, "--record-dir"])
        .arg(&runs)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run cannula demo");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "demo failed ({}):\n{stdout}\n{stderr}",
        out.status
    );

    // Tolerance the loop uses to call a move_tip complete (control.arrival_tolerance_mm).
    let (config, _) = config_in(dir.path(), "");
    let tolerance = config.control.arrival_tolerance_mm;
    let moves: Vec<&str> = stdout
        .lines()
        .filter(|l| l.starts_with("demo: move_tip"))
        .collect();
    assert_eq!(moves.len(), 5, "five tour targets:\n{stdout}");
    let mut targets = Vec::new();
    for line in &moves {
        assert!(line.contains(": Completed in"), "not completed: {line}");
        let e = error_mm(line);
        assert!(e <= tolerance, "{line}: {e} mm > {tolerance} mm");
        targets.push(target(line));
    }
    assert!(stdout.contains("demo: 5 targets reached"), "{stdout}");
    assert!(stdout.contains("demo: back home"), "{stdout}");
    assert!(
        stdout.contains("dropped: 0 state, 0 CAN, 0 events, 0 operator"),
        "recorder dropped messages:\n{stdout}"
    );

    let rec = Recording::read(&single_recording(&runs));
    let states = rec.topic("/cannula/state");
    // The summary's stall line tells what the states record: no recorder drops above, so every
    // cycle that ran is here with the periods it skipped before it.
    let stalls = stdout
        .lines()
        .find(|l| l.starts_with("stalls: "))
        .unwrap_or_else(|| panic!("no stalls line:\n{stdout}"));
    let skips: Vec<u64> = states
        .iter()
        .map(|s| s["missed_cycles"].as_u64().expect("missed_cycles"))
        .filter(|&m| m > 0)
        .collect();
    if skips.is_empty() {
        assert_eq!(stalls, "stalls: none (no period was skipped)");
    } else {
        let expected = format!(
            "stalls: {} wake-ups skipped {} periods in all; worst stall ",
            skips.len(),
            skips.iter().sum::<u64>()
        );
        assert!(stalls.starts_with(&expected), "{stalls} vs {expected}");
    }
    assert!(states.len() > 1000, "only {} states", states.len());
    // Each target is visited: some recorded measured tip lies within tolerance of it
    // (the printed figure is cross-checked against the recording, not trusted).
    for t in &targets {
        let closest = states
            .iter()
            .map(|s| {
                let p = &s["tip_measured"]["position_mm"];
                let d: f64 = ["x", "y", "z"]
                    .iter()
                    .zip(t)
                    .map(|(k, t)| (p[k].as_f64().unwrap_or(f64::NAN) - t).powi(2))
                    .sum();
                d.sqrt()
            })
            .fold(f64::INFINITY, f64::min);
        // The printed target is rounded to 0.01 mm.
        assert!(
            closest <= tolerance + 0.01,
            "no recorded tip near {t:?}: closest {closest} mm"
        );
    }
    // The tour ends at home, holding.
    let last = states.last().unwrap();
    assert_eq!(last["mode"], "disabled", "last state: {last}");
    let modes: std::collections::BTreeSet<_> = states
        .iter()
        .map(|s| s["mode"].as_str().unwrap().to_owned())
        .collect();
    for m in ["hold", "homing", "move_tip"] {
        assert!(modes.contains(m), "mode {m} never recorded: {modes:?}");
    }
}
