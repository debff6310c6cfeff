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

#[test]
fn ik_answers_are_the_tips_reached_from_home_and_fk_follows_paths_through_snaps() {
    // The new user's run: targets without `initial`. Each answer's tip must be what `kin fk`
    // reports for the answer joints walked from the configured home pose (the fk path walk).
    let text = std::fs::read_to_string(DEFAULT).unwrap();
    let (config, _) = cannula::config::Config::from_toml_str(&text).unwrap();
    let home_b = config.control.home_beta_mm.clone().unwrap();
    let home_a = config.control.home_alpha_rad.clone().unwrap();
    let joints = [
        ([-150.0, -110.0, -70.0], [0.3, 1.9, -0.7]),
        ([-180.0, -100.0, -80.0], [2.5, -2.0, 1.0]),
        ([-130.0, -95.0, -65.0], [-2.8, 2.9, 0.4]),
        ([-160.0, -118.0, -88.0], [1.0, -3.0, -2.5]),
    ];
    let fk_in: String = joints
        .iter()
        .map(|(b, a)| format!("{{\"beta_mm\":{b:?},\"alpha_rad\":{a:?}}}\n"))
        .collect();
    let (_, fk, all) = run(&["kin", "fk", "--config", DEFAULT], &fk_in);
    let fk: Vec<Value> = fk.into_iter().filter(|l| l["tip"].is_object()).collect();
    assert!(fk.len() >= 3, "{all}");
    let ik_in: String = fk
        .iter()
        .map(|l| format!("{{\"position_mm\":{}}}\n", l["tip"]["position_mm"]))
        .collect();
    let (ok, ik, all) = run(&["kin", "ik", "--config", DEFAULT], &ik_in);
    assert!(ok, "{all}");
    let mut reachable = 0;
    for (l, f) in ik.iter().zip(&fk) {
        assert_eq!(l["path_start"], "home", "{l}");
        assert!(l["bistable"].is_boolean() && l["min_stability_margin"].is_f64());
        let walk_in = format!(
            "{{\"beta_mm\":{},\"alpha_rad\":{},\"path_from\":{{\"beta_mm\":{home_b:?},\"alpha_rad\":{home_a:?}}}}}\n",
            l["beta_mm"], l["alpha_rad"]
        );
        let (_, walked, all) = run(&["kin", "fk", "--config", DEFAULT], &walk_in);
        let w = &walked[0];
        assert_eq!(w["path"]["snaps"], 0, "{all}");
        let d: f64 = (0..3)
            .map(|k| {
                w["tip"]["position_mm"][k].as_f64().unwrap()
                    - l["tip"]["position_mm"][k].as_f64().unwrap()
            })
            .map(|v| v * v)
            .sum::<f64>()
            .sqrt();
        assert!(d < 1e-6, "ik tip and walked tip {d} mm apart: {l} / {w}");
        if l["reachable"].as_bool().unwrap() {
            reachable += 1;
            let e: f64 = (0..3)
                .map(|k| {
                    w["tip"]["position_mm"][k].as_f64().unwrap()
                        - f["tip"]["position_mm"][k].as_f64().unwrap()
                })
                .map(|v| v * v)
                .sum::<f64>()
                .sqrt();
            assert!(e < 1e-6, "reachable but {e} mm off: {l}");
        }
    }
    assert!(reachable >= 3, "{ik:?}");

    // Winding the middle tube up snaps; fk names the place and says the joints are bistable.
    let (_, wind, all) = run(
        &["kin", "fk", "--config", DEFAULT],
        "{\"beta_mm\":[-150,-110,-70],\"alpha_rad\":[0,7,0],\"initial\":{\"beta_mm\":[-150,-110,-70],\"alpha_rad\":[0,0,0]}}\n\
         {\"beta_mm\":[-150,-110,-70],\"alpha_rad\":[0,3.2,0]}\n\
         {\"beta_mm\":[-150,-110,-70],\"alpha_rad\":[0,3.2,0],\"theta_init_rad\":[0,0,0],\"path_from\":{\"beta_mm\":[-150,-110,-70],\"alpha_rad\":[0,0,0]}}\n",
    );
    let snap = &wind[0]["path"]["snap_at"];
    assert_eq!(wind[0]["path"]["snaps"], 1, "{all}");
    let f = snap["fraction"].as_f64().unwrap();
    assert!(f > 0.5 && f < 0.9, "{snap}");
    assert!((snap["alpha_rad"][1].as_f64().unwrap() - 7.0 * f).abs() < 1e-9);
    assert_eq!(wind[1]["bistable"], true, "{}", wind[1]);
    assert!(wind[1]["other_branch"]["tip_position_mm"].is_array());
    assert!(wind[2]["error"].as_str().unwrap().contains("path_from"));

    let (ok, json, all) = run(&["kin", "check", "--config", DEFAULT, "--json"], "");
    assert!(ok, "{all}");
    let b = &json[0]["branches"];
    let frac = b["bistable_fraction"].as_f64().unwrap();
    assert!(frac > 0.1 && frac <= 1.0, "{b}");
    assert!(b["min_stability_margin"].as_f64().unwrap() > 0.0);
}
