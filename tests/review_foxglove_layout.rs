//! `config/foxglove-layout.json` is a Foxglove layout whose panels point at what the recorder
//! really writes: every panel of the layout tree is configured, every message path resolves to
//! a number (or the mode string) in a recorded `/cannula/state` message or in the output of the
//! layout's user script, and the 3-D and log panels use the recorded topics.

use cannula::record::{messages::write_state, topics, StateRecord};
use serde_json::Value;

fn layout() -> Value {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/config/foxglove-layout.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).expect("the layout is JSON")
}

/// A state as the recorder writes it, for three tubes.
fn recorded_state() -> Value {
    let mut s = StateRecord::EMPTY;
    s.tube_count = 3;
    s.ik_residual = 1e-6;
    s.drive_count = 6;
    let mut out = Vec::new();
    write_state(&mut out, &s).unwrap();
    serde_json::from_slice(&out).unwrap()
}

/// Resolves `.a.b[2].c` in `v`.
fn resolve<'a>(v: &'a Value, path: &str) -> Option<&'a Value> {
    let mut cur = v;
    for part in path.trim_start_matches('.').split('.') {
        let (name, index) = match part.split_once('[') {
            Some((n, rest)) => (n, Some(rest.trim_end_matches(']').parse::<usize>().ok()?)),
            None => (part, None),
        };
        cur = cur.get(name)?;
        if let Some(i) = index {
            cur = cur.get(i)?;
        }
    }
    Some(cur)
}

fn panel_ids(node: &Value, out: &mut Vec<String>) {
    match node {
        Value::String(id) => out.push(id.clone()),
        Value::Object(split) => {
            assert!(
                matches!(split["direction"].as_str(), Some("row" | "column")),
                "{split:?}"
            );
            panel_ids(&split["first"], out);
            panel_ids(&split["second"], out);
        }
        other => panic!("bad layout node {other}"),
    }
}

#[test]
fn every_panel_in_the_tree_is_configured() {
    let l = layout();
    let mut ids = Vec::new();
    panel_ids(&l["layout"], &mut ids);
    let configured: Vec<&String> = l["configById"].as_object().unwrap().keys().collect();
    assert_eq!(ids.len(), configured.len());
    for id in &ids {
        assert!(configured.contains(&id), "{id} is not configured");
        let kind = id.split('!').next().unwrap();
        assert!(
            ["3D", "Plot", "RosOut", "StateTransitions"].contains(&kind),
            "{id}: unexpected panel type"
        );
    }
    for key in ["globalVariables", "userNodes", "playbackConfig"] {
        assert!(l.get(key).is_some(), "{key}");
    }
}

#[test]
fn the_3d_and_log_panels_use_the_recorded_topics() {
    let l = layout();
    let three_d = &l["configById"]["3D!cannula"];
    assert_eq!(three_d["topics"][topics::BACKBONE]["visible"], true);
    assert_eq!(three_d["topics"][topics::TF]["visible"], true);
    assert_eq!(three_d["followTf"], cannula::record::BASE_FRAME);
    let log = &l["configById"]["RosOut!events"];
    assert_eq!(log["topicToRender"], topics::EVENTS);
}

#[test]
fn every_plotted_path_resolves_in_a_recorded_message_or_the_user_script() {
    let l = layout();
    let state = recorded_state();
    let script = l["userNodes"]
        .as_object()
        .unwrap()
        .values()
        .next()
        .expect("one user script")["sourceCode"]
        .as_str()
        .unwrap()
        .to_string();
    assert!(script.contains(&format!("inputs = [\"{}\"]", topics::STATE)));
    let script_topic = script
        .split("output = \"")
        .nth(1)
        .and_then(|r| r.split('"').next())
        .unwrap()
        .to_string();
    // The script's output fields, from its Output type.
    let output_type = script.split("type Output = {").nth(1).unwrap();
    let output_type = &output_type[..output_type.find("};").unwrap()];

    let mut plotted = 0;
    for (id, config) in l["configById"].as_object().unwrap() {
        let Some(paths) = config.get("paths").and_then(|p| p.as_array()) else {
            continue;
        };
        for p in paths {
            let value = p["value"].as_str().unwrap();
            assert_eq!(p["timestampMethod"], "receiveTime", "{id}: {value}");
            plotted += 1;
            if let Some(field) = value.strip_prefix(topics::STATE) {
                let v = resolve(&state, field)
                    .unwrap_or_else(|| panic!("{id}: {value} is not in a recorded state"));
                if id.starts_with("StateTransitions") {
                    assert!(v.is_string(), "{id}: {value}");
                } else {
                    assert!(v.is_number(), "{id}: {value} is {v}, not a number");
                }
            } else if let Some(field) = value.strip_prefix(script_topic.as_str()) {
                let name = field
                    .trim_start_matches('.')
                    .split(['[', '.'])
                    .next()
                    .unwrap();
                assert!(
                    output_type.contains(&format!("{name}: number")),
                    "{id}: {value} is not an output of the user script"
                );
            } else {
                panic!("{id}: {value} is neither a recorded topic nor the script's output");
            }
        }
    }
    assert!(plotted >= 10);
    // Tracking error and lateness are both plotted.
    let all = l.to_string();
    assert!(all.contains("/cannula/state.lateness_ns"));
    assert!(all.contains(".tip_error_mm"));
    assert!(all.contains(".translation_error_mm[2]"));
}
