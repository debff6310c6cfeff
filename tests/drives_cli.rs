//! `cannula drives run` end to end with the in-process simulator: one JSON line per drive.

use std::process::Command;

#[test]
fn drives_run_with_in_process_sim_reports_every_drive() {
    let out = Command::new(env!("CARGO_BIN_EXE_cannula"))
        .args([
            "drives",
            "run",
            "--bus",
            "inproc:cli-test",
            "--with-sim",
            "--nodes",
            "1,4",
            "--seconds",
            "0.2",
            "--move-counts",
            "500",
            "--log-level",
            "warn",
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "stderr: {stderr}");
    let lines: Vec<serde_json::Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    for (line, node) in lines.iter().zip([1, 4]) {
        assert_eq!(line["node"], node);
        assert_eq!(line["state"], "operation enabled");
        assert!(line["max_tracking_error_counts"].as_i64().unwrap() < 500);
        // Out and back: the stage ends where it started.
        let (start, end) = (
            line["start_counts"].as_i64().unwrap(),
            line["end_counts"].as_i64().unwrap(),
        );
        assert!((start - end).abs() < 20, "{line}");
    }
}

#[test]
fn drives_run_without_drives_names_the_missing_nodes() {
    let out = Command::new(env!("CARGO_BIN_EXE_cannula"))
        .args([
            "drives",
            "run",
            "--bus",
            "inproc:nobody",
            "--nodes",
            "2,3",
            "--log-level",
            "warn",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("[2, 3]") && stderr.contains("boot-up"),
        "{stderr}"
    );
}
