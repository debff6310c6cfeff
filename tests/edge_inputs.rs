//! Extremes found by a hostile user, through the real binary: configuration values that used to
//! panic, hang or pass (`[sim]` lag and delay, `step_us = 0`, a 1e300 mm tube, zero allowed
//! overruns) are refused at load with the key and the range; `cannula kin` keeps its stream
//! going past invalid UTF-8 and answers 1e308 with an error, never a NaN, and a direction of
//! [1e308, 1e308, 0] as the direction it is.

use std::io::Write;
use std::process::{Command, Stdio};
use std::time::Duration;

use serde_json::Value;

const DEFAULT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/config/default.toml");

fn default_text() -> String {
    std::fs::read_to_string(DEFAULT).unwrap()
}

/// Runs the binary with `input` on stdin (killed after 60 s): success, stdout, stderr.
fn run(args: &[&str], input: &[u8]) -> (bool, String, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_cannula"))
        .args(args)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child.stdin.take().unwrap().write_all(input).unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    while child.try_wait().unwrap().is_none() {
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            panic!("cannula {args:?} hung");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().unwrap();
    (
        out.status.success(),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The default file with `from` replaced by `to` (or `to` appended when `from` is empty).
fn edited(dir: &std::path::Path, from: &str, to: &str) -> std::path::PathBuf {
    let text = default_text();
    let text = if from.is_empty() {
        format!("{text}\n{to}\n")
    } else {
        assert!(text.contains(from), "{from:?} is in the default file");
        text.replacen(from, to, 1)
    };
    let path = dir.join("cannula.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn bad_values_are_refused_at_load_naming_the_key_and_range() {
    let dir = tempfile::tempdir().unwrap();
    let cases: &[(&str, &str, &[&str])] = &[
        ("", "[sim]\nlag_ms = -1.0", &["sim.lag_ms", "0-10000 ms"]),
        ("", "[sim]\nlag_ms = 1e300", &["sim.lag_ms", "0-10000 ms"]),
        (
            "",
            "[sim]\nresponse_delay_ms = 1e300",
            &["sim.response_delay_ms", "0-10000 ms"],
        ),
        ("", "[sim]\nstep_us = 0", &["sim.step_us", "10-10000"]),
        (
            "",
            "[[sim.faults]]\nnode = 1\nkind = \"mute\"\nat_s = 1e300",
            &["sim.faults.at_s", "0-1000000 s"],
        ),
        (
            "straight_length_mm = 150.0",
            "straight_length_mm = 1e300",
            &["straight_length_mm", "at most 2000 mm"],
        ),
        (
            "[control]",
            "[control]\nmax_consecutive_overruns = 0",
            &["control.max_consecutive_overruns", "1..=10000"],
        ),
        (
            "[safety]",
            "[safety]\nprecheck_points_per_mm = 1e300",
            &["safety.precheck_points_per_mm", "(0, 1000]"],
        ),
        (
            "[control]",
            "[control]\nmin_speed_mm_s = 0.0",
            &["control.min_speed_mm_s", "(0, 1]"],
        ),
    ];
    for (from, to, words) in cases {
        let from = if from.is_empty() || default_text().contains(from) {
            *from
        } else {
            ""
        };
        let path = edited(dir.path(), from, to);
        let path = path.to_str().unwrap();
        // `kin check` loads the whole file; `run --sim` must refuse before it starts anything.
        for args in [
            vec!["kin", "check", "--config", path],
            vec![
                "run",
                "--sim",
                "--no-realtime",
                "--config",
                path,
                "--socket",
                dir.path().join("s.sock").to_str().unwrap(),
                "--record-dir",
                dir.path().join("runs").to_str().unwrap(),
            ],
        ] {
            let (ok, _, stderr) = run(&args, b"");
            assert!(!ok, "{args:?} with {to:?} must fail");
            for w in *words {
                assert!(stderr.contains(w), "{to:?}: {w:?} not in {stderr}");
            }
            assert!(!stderr.contains("panicked"), "{stderr}");
        }
        assert!(
            !dir.path().join("runs").exists(),
            "{to:?}: a recording was started for a configuration that does not load"
        );
    }
}

fn lines(stdout: &str) -> Vec<Value> {
    stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l}: {e}")))
        .collect()
}

fn has_null(v: &Value) -> bool {
    match v {
        Value::Null => true,
        Value::Array(a) => a.iter().any(has_null),
        Value::Object(m) => m.values().any(has_null),
        _ => false,
    }
}

#[test]
fn kin_keeps_its_stream_past_invalid_utf8_and_refuses_huge_values() {
    let good = br#"{"beta_mm":[-120,-80,-40],"alpha_rad":[0.3,-0.4,0.2]}"#;
    let mut input = Vec::new();
    input.extend_from_slice(good);
    input.extend_from_slice(b"\n\xff\xfe{\"beta_mm\n");
    input.extend_from_slice(br#"{"beta_mm":[1.7e308,-80,-40],"alpha_rad":[0,0,0]}"#);
    input.push(b'\n');
    input.extend_from_slice(br#"{"beta_mm":[-120,-80,-40],"alpha_rad":[1.7e308,0,0]}"#);
    input.push(b'\n');
    input.extend_from_slice(
        br#"{"beta_mm":[-120,-80,-40],"alpha_rad":[0,0,0],"theta_init_rad":[1e308,0,0]}"#,
    );
    input.push(b'\n');
    input.extend_from_slice(good);
    input.push(b'\n');
    let (ok, stdout, stderr) = run(&["kin", "fk", "--config", DEFAULT], &input);
    assert!(ok, "{stderr}");
    let out = lines(&stdout);
    assert_eq!(out.len(), 6, "one line out per line in: {stdout}");
    assert!(out[0].get("tip").is_some(), "{}", out[0]);
    assert!(out[1]["error"]
        .as_str()
        .unwrap()
        .contains("line 2 is not valid UTF-8"));
    assert!(out[2]["error"].as_str().unwrap().contains("beta_mm"));
    assert!(out[3]["error"].as_str().unwrap().contains("alpha_rad"));
    assert!(out[4]["error"]
        .as_str()
        .unwrap()
        .contains("theta_init_rad[0]"));
    assert_eq!(out[5], out[0], "the stream goes on unchanged");
    for line in &out {
        assert!(!has_null(line), "a NaN in {line}");
    }
}

#[test]
fn ik_answers_a_huge_direction_as_the_direction_it_is() {
    // A reachable tip and its direction, from fk.
    let (_, fk, _) = run(
        &["kin", "fk", "--config", DEFAULT],
        br#"{"beta_mm":[-120,-80,-40],"alpha_rad":[0.3,-0.4,0.2]}"#,
    );
    let tip = &lines(&fk)[0]["tip"];
    let p = &tip["position_mm"];
    let d: Vec<f64> = tip["direction"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    // The same direction scaled to 1e308 (its norm overflows).
    let m = d.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    let huge: Vec<f64> = d.iter().map(|v| v / m * 1e308).collect();
    let input = format!(
        "{}\n{}\n{}\n",
        serde_json::json!({"position_mm": p, "direction": huge}),
        serde_json::json!({"position_mm": [1e308, 0, 0]}),
        serde_json::json!({"position_mm": p, "direction": [1e308, 1e308, 0]}),
    );
    let (ok, stdout, stderr) = run(&["kin", "ik", "--config", DEFAULT], input.as_bytes());
    assert!(ok, "{stderr}");
    let out = lines(&stdout);
    assert_eq!(out.len(), 3, "{stdout}");
    assert!(out[1]["error"].as_str().unwrap().contains("position_mm"));
    for line in &out {
        assert!(!has_null(line), "a NaN in {line}");
    }
    // The solved shape's tip points along the asked direction (the bug: the norm of the
    // huge vector overflowed, the "unit" direction became zero and any tangent passed).
    // Not cross-checked with a cold `fk` of the answer: that may settle on the other
    // equilibrium branch of the same joints (issue 13's path continuation).
    for (answer, asked) in [
        (&out[0], d.clone()),
        (&out[2], vec![0.5f64.sqrt(), 0.5f64.sqrt(), 0.0]),
    ] {
        let got: Vec<f64> = answer["tip"]["direction"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let cos: f64 = got.iter().zip(&asked).map(|(a, b)| a * b).sum();
        let angle = cos.clamp(-1.0, 1.0).acos();
        let reported = answer["direction_error_rad"].as_f64().unwrap();
        assert!(
            (reported - angle).abs() < 1e-6,
            "reported {reported} rad, the tip is {angle} rad off: {answer}"
        );
        if answer["reachable"] == true {
            assert!(
                angle < 1e-3,
                "answered reachable {angle} rad away: {answer}"
            );
        }
    }
    assert_eq!(out[0]["reachable"], true, "its own direction is reachable");
}
