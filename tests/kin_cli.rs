//! `cannula kin fk|ik|check` as a user runs them: JSON lines in and out, one output per input
//! line, errors on their own line without stopping the stream, exit codes of the check.

use std::io::Write;
use std::process::{Command, Stdio};

use serde_json::Value;

const DEFAULT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/config/default.toml");

fn run(args: &[&str], input: &str) -> (bool, Vec<Value>, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_cannula"))
        .args(args)
        .env_remove("RUST_BACKTRACE")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8(out.stdout).unwrap();
    let lines = stdout
        .lines()
        .filter(|l| l.starts_with('{'))
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    (
        out.status.success(),
        lines,
        stdout + &String::from_utf8_lossy(&out.stderr),
    )
}

#[test]
fn fk_answers_every_line_and_reports_errors_in_place() {
    let input = concat!(
        r#"{"beta_mm":[-150,-110,-70],"alpha_rad":[0,0,0]}"#,
        "\n",
        "not json\n",
        r#"{"beta_mm":[-150,-110],"alpha_rad":[0,0]}"#,
        "\n",
        r#"{"beta_mm":[-150,-110,5],"alpha_rad":[0,0,0]}"#,
        "\n",
        r#"{"alpha_rad":[0,0,0]}"#,
        "\n",
        r#"{"beta_mm":[-150,-110,-70],"alpha_rad":[0.3,1.9,-0.7],"backbone_step_mm":5}"#,
        "\n",
        r#"{"beta_mm":[-150,-110,-70],"alpha_rad":[0,0,0],"backbone_step_mm":0}"#,
        "\n",
    );
    let (ok, lines, all) = run(&["kin", "fk", "--config", DEFAULT], input);
    assert!(ok, "{all}");
    assert_eq!(lines.len(), 7, "{all}");
    let e = lines[6]["error"].as_str().unwrap();
    assert!(e.contains("backbone_step_mm = 0"), "{e}");
    let first = &lines[0];
    let p = first["tip"]["position_mm"].as_array().unwrap();
    assert_eq!(p.len(), 3);
    // Everything in the plane y = 0 when no tube is rotated.
    assert!(p[1].as_f64().unwrap().abs() < 1e-12);
    assert_eq!(first["tip"]["quaternion_wxyz"].as_array().unwrap().len(), 4);
    assert_eq!(first["tube_angles_rad"].as_array().unwrap().len(), 3);
    assert!(first["stable"].as_bool().unwrap() && first["strain_ok"].as_bool().unwrap());
    assert!(first["energy"].as_f64().unwrap() > 0.0);
    assert!(first.get("backbone_mm").is_none());
    let regions = first["regions"].as_array().unwrap();
    assert!(regions
        .iter()
        .all(|r| r["tubes"].is_array() && r["curvature_per_mm"].is_array()));

    assert!(lines[1]["error"]
        .as_str()
        .unwrap()
        .contains("bad input line"));
    assert!(
        lines[2]["error"].as_str().unwrap().contains("3 tubes"),
        "{}",
        lines[2]
    );
    let e = lines[3]["error"].as_str().unwrap();
    assert!(e.contains("tubes[2]") && e.contains("travel"), "{e}");
    assert!(
        lines[4]["error"].as_str().unwrap().contains("beta_mm"),
        "{}",
        lines[4]
    );

    // The backbone ends at the tip.
    let last = &lines[5];
    let bb = last["backbone_mm"].as_array().unwrap();
    assert!(bb.len() > 20);
    let end: Vec<f64> = bb
        .last()
        .unwrap()
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let tip: Vec<f64> = last["tip"]["position_mm"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    for k in 0..3 {
        assert!((end[k] - tip[k]).abs() < 1e-9);
    }
}

#[test]
fn ik_recovers_fk_targets_and_keeps_going_after_errors() {
    let (_, fk, _) = run(
        &["kin", "fk", "--config", DEFAULT],
        "{\"beta_mm\":[-150,-110,-70],\"alpha_rad\":[0.3,1.9,-0.7]}\n",
    );
    let p = fk[0]["tip"]["position_mm"].clone();
    let d = fk[0]["tip"]["direction"].clone();
    let input = format!(
        "{{\"position_mm\":{p}}}\n{{\"position_mm\":[1,2]}}\n{{\"position_mm\":{p},\"direction\":{d}}}\n\
         {{\"position_mm\":[0,0,900]}}\n{{\"position_mm\":{p},\"initial\":{{\"beta_mm\":[-150,-110,-70],\"alpha_rad\":[0,0,0]}}}}\n"
    );
    let (ok, lines, all) = run(&["kin", "ik", "--config", DEFAULT], &input);
    assert!(ok, "{all}");
    assert_eq!(lines.len(), 5, "{all}");
    for i in [0, 2, 4] {
        let l = &lines[i];
        assert!(
            l["reachable"].as_bool().unwrap() && l["converged"].as_bool().unwrap(),
            "{l}"
        );
        assert!(l["position_error_mm"].as_f64().unwrap() < 1e-6);
        assert_eq!(l["beta_mm"].as_array().unwrap().len(), 3);
        assert!(l["iterations"].is_u64());
    }
    assert!(lines[2]["direction_error_rad"].as_f64().unwrap() < 1e-6);
    assert!(lines[1]["error"].is_string());
    assert!(!lines[3]["reachable"].as_bool().unwrap());
    assert!(lines[3]["position_error_mm"].as_f64().unwrap() > 600.0);
}

#[test]
fn check_passes_the_shipped_design_and_fails_an_eq3_violation() {
    let (ok, json, all) = run(&["kin", "check", "--config", DEFAULT, "--json"], "");
    assert!(ok, "{all}");
    assert_eq!(json[0]["tubes"].as_array().unwrap().len(), 3);
    assert!(json[0]["ok"].as_bool().unwrap());
    let (ok, _, table) = run(&["kin", "check", "--config", DEFAULT], "");
    assert!(
        ok && table.contains("inner") && table.contains("all tubes ok"),
        "{table}"
    );

    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    let text = std::fs::read_to_string(DEFAULT).unwrap();
    std::fs::write(
        &bad,
        text.replacen(
            "precurvature_per_mm = 0.044",
            "precurvature_per_mm = 0.2",
            1,
        ),
    )
    .unwrap();
    let (ok, _, out) = run(&["kin", "check", "--config", bad.to_str().unwrap()], "");
    assert!(!ok, "{out}");
    assert!(
        out.contains("FAIL") && out.contains("tubes[0].precurvature_per_mm"),
        "{out}"
    );
}

#[test]
fn bad_config_fails_with_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    let text = std::fs::read_to_string(DEFAULT).unwrap();
    std::fs::write(
        &bad,
        text.replacen("outer_diameter_mm = 2.390", "outer_diameter = 2.390", 1),
    )
    .unwrap();
    let (ok, _, out) = run(&["kin", "fk", "--config", bad.to_str().unwrap()], "");
    assert!(!ok);
    assert!(
        out.contains("tubes[2].outer_diameter") && out.contains("outer_diameter_mm"),
        "{out}"
    );
}
