//! `cannula bench loop` runs the whole daemon on the simulator and reports every figure it
//! promises (no timing is asserted: only that the figures are there and consistent), and it
//! refuses settings it cannot run.

mod daemon_support;

use daemon_support::*;

fn bench(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_cannula"))
        .args(["bench", "loop", "--config", DEFAULT_CONFIG])
        .args(args)
        .env("RUST_LOG", "warn")
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("run cannula bench loop")
}

#[test]
fn bench_loop_prints_timing_drops_and_realtime_grants() {
    let _one = exclusive();
    let out = bench(&["--seconds", "1.5", "--no-realtime"]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cycles: u64 = stdout
        .lines()
        .find_map(|l| l.strip_prefix("cycles: "))
        .and_then(|l| l.split(',').next())
        .expect("cycles line")
        .parse()
        .unwrap();
    // 1.5 s of pattern at 500 Hz, plus enable and home.
    assert!(cycles >= 700, "{cycles} cycles:\n{stdout}");
    let stalls = stdout
        .lines()
        .find(|l| l.starts_with("stalls: "))
        .unwrap_or_else(|| panic!("no stalls line:\n{stdout}"));
    assert!(
        stalls == "stalls: none (no period was skipped)" || stalls.contains("worst stall"),
        "{stalls}"
    );
    for label in ["wake-up lateness", "cycle compute", "IK per cycle"] {
        let line = stdout
            .lines()
            .find(|l| l.starts_with(label))
            .unwrap_or_else(|| panic!("no {label} line:\n{stdout}"));
        for p in ["p50", "p99", "p99.9", "max"] {
            assert!(line.contains(p), "{label}: no {p}: {line}");
        }
    }
    let lateness = stdout.lines().find(|l| l.starts_with("wake-up")).unwrap();
    assert!(
        lateness.contains(&format!("({cycles} samples)")),
        "{lateness}"
    );
    assert!(stdout.contains("move_tip motions completed"), "{stdout}");
    assert!(stdout.contains("recorder drops: "), "{stdout}");
    assert!(
        stdout.contains("SCHED_FIFO priority 80: not requested; mlockall: not requested"),
        "{stdout}"
    );
}

#[test]
fn bench_loop_refuses_a_rate_the_bus_cannot_carry_and_a_bad_duration() {
    let out = bench(&["--seconds", "1", "--rate", "1000", "--no-realtime"]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("bus load"), "{stderr}");
    let out = bench(&["--seconds", "0"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--seconds"));
    let out = bench(&["--seconds", "1", "--rate", "9000"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("rate_hz"));
}
