//! A hostile client against a real `cannula run --sim` while a motion runs: garbage bytes,
//! invalid UTF-8, JSON of every wrong shape and every numeric field at its extremes. Each line
//! gets an error reply on a connection that stays usable; the motion in progress completes as
//! planned; while holding, the same abuse moves nothing; and the recording (read independently)
//! shows the loop kept cycling on time, no other motion ran and no fault happened.

mod daemon_support;

use std::time::{Duration, Instant};

use daemon_support::*;
use serde_json::{json, Value};

/// Lines a careless or hostile client sends; none may start or change a motion.
fn abuse(include_motion_starts: bool) -> Vec<Vec<u8>> {
    let mut lines: Vec<Vec<u8>> = vec![
        b"\xff\xfe\x00garbage".to_vec(),
        b"{not json".to_vec(),
        b"[]".to_vec(),
        b"null".to_vec(),
        "\"\u{fc}\u{20ac}\u{1F600}\"".as_bytes().to_vec(),
        b"{\"id\":1e999,\"cmd\":\"status\"}".to_vec(),
        format!("{}{}", "[".repeat(300), "]".repeat(300)).into_bytes(),
    ];
    let requests = [
        json!({"id": 1, "cmd": "subscribe", "rate_hz": 1e-20}),
        json!({"id": 2, "cmd": "subscribe", "rate_hz": -1.0}),
        json!({"id": 3, "cmd": "move_tip", "position_mm": [1e308, 0, 0]}),
        json!({"id": 4, "cmd": "move_tip", "position_mm": [0, 0, 100],
               "direction": [1e308, 1e308, 0]}),
        json!({"id": 5, "cmd": "move_tip", "position_mm": [0, 0, 100],
               "direction": [0, 0, 1], "roll_rad": 1e308}),
        json!({"id": 6, "cmd": "move_tip", "position_mm": [0, 0, 100], "speed_mm_s": 1e-300}),
        json!({"id": 7, "cmd": "move_tip", "position_mm": [0, 0, 100], "speed_mm_s": 1e300}),
        json!({"id": 8, "cmd": "move_joints", "beta_mm": [1e308, 0, 0], "alpha_rad": [0, 0, 0]}),
        json!({"id": 9, "cmd": "move_joints", "beta_mm": [-100, -60, -30],
               "alpha_rad": [1e308, 0, 0]}),
        json!({"id": 10, "cmd": "move_joints", "beta_mm": [-205, -150, -125],
               "alpha_rad": [0, 0.6, -0.5], "duration_s": 1e300}),
        json!({"id": 12, "cmd": "jog", "beta_mm_s": [1e300, 0, 0], "alpha_rad_s": [0, 0, 0]}),
        json!({"id": 13, "cmd": "jog", "beta_mm_s": [0, 0, 0], "alpha_rad_s": [0, -1e-300, 0]}),
        json!({"id": 14, "cmd": "jog", "tip_velocity_mm_s": [1e300, 1e300, 1e300]}),
        json!({"id": 15, "cmd": "jog", "tip_velocity_mm_s": [1e-300, 0, 0]}),
        json!({"id": 16, "cmd": "jog", "tip_velocity_mm_s": [1, 0, 0], "beta_mm_s": [1, 0, 0]}),
        json!({"id": 17, "cmd": "move_joints", "beta_mm": [1, 2], "alpha_rad": "x"}),
        json!({"id": 18, "cmd": "mark", "text": "   "}),
        json!({"id": 19, "cmd": "\u{0}\u{ffff}"}),
        json!({"id": [1], "cmd": "status"}),
        json!({"id": 20, "cmd": "enable", "force": true}),
        json!({"id": 21, "cmd": "reset_fault"}),
        json!({"id": 22, "cmd": "move_tip", "position_mm": [18446744073709551615u64, 0, 0]}),
    ];
    lines.extend(requests.iter().map(|r| r.to_string().into_bytes()));
    if include_motion_starts {
        // Refused because a motion is in progress (while holding these would start one: a
        // `duration_s` is a minimum, so a tiny one is as fast as the limits allow).
        lines.push(json!({"id": 23, "cmd": "home"}).to_string().into_bytes());
        lines.push(
            json!({"id": 11, "cmd": "move_joints", "beta_mm": [-205, -150, -125],
                   "alpha_rad": [0, 0.6, -0.5], "duration_s": 1e-300})
            .to_string()
            .into_bytes(),
        );
        lines.push(
            json!({"id": 24, "cmd": "jog", "beta_mm_s": [0.5, 0, 0], "alpha_rad_s": [0, 0, 0]})
                .to_string()
                .into_bytes(),
        );
    }
    lines
}

/// Sends every line; each must be answered with an error, one reply per line.
fn send_abuse(client: &mut LineClient, lines: &[Vec<u8>]) {
    for line in lines {
        let mut bytes = line.clone();
        bytes.push(b'\n');
        client.send_raw(&bytes);
        let reply = client
            .reply()
            .unwrap_or_else(|| panic!("the daemon closed the connection after {line:?}"));
        assert_eq!(
            reply["ok"],
            false,
            "{} was accepted: {reply}",
            String::from_utf8_lossy(line)
        );
        let message = reply["error"]["message"].as_str().unwrap_or("");
        assert!(
            !message.is_empty() && message.len() < 600,
            "a one-sentence reason for {}: {reply}",
            String::from_utf8_lossy(line)
        );
    }
    assert!(
        client.events.is_empty(),
        "no subscription was started: {:?}",
        client.events
    );
}

fn joints(status: &Value) -> Vec<f64> {
    ["beta_mm", "alpha_rad"]
        .iter()
        .flat_map(|k| status["joints"][k].as_array().unwrap().clone())
        .map(|v| v.as_f64().unwrap())
        .collect()
}

#[test]
fn garbage_and_extremes_during_a_motion_change_nothing_and_the_loop_keeps_time() {
    let _one = exclusive();
    let mut daemon = DaemonProcess::start("");
    let mut operator = daemon.client();
    operator.enable_and_home();

    // A 3 s joint move the abuse runs against.
    let target = json!({"beta_mm": [-200.0, -145.0, -120.0], "alpha_rad": [0.5, 0.2, -0.1]});
    let started = operator.ok(json!({"id": "m", "cmd": "move_joints",
        "beta_mm": target["beta_mm"], "alpha_rad": target["alpha_rad"], "duration_s": 3.0}));
    let motion_id = started["motion_id"].clone();
    let abuse_start = Instant::now();
    let mut hostile = daemon.client();
    send_abuse(&mut hostile, &abuse(true));
    let during = abuse_start.elapsed();
    assert!(
        during < Duration::from_secs(3),
        "the abuse ran during the motion ({during:?})"
    );
    let status = operator.status();
    assert_eq!(
        status["mode"], "move_joints",
        "the motion goes on: {status}"
    );

    let done = operator.wait_status(Duration::from_secs(15), |s| {
        s["last_motion"]["id"] == motion_id
    });
    assert_eq!(done["last_motion"]["outcome"], "completed", "{done}");
    assert!(done["fault"].is_null(), "{done}");
    let expected: Vec<f64> = ["beta_mm", "alpha_rad"]
        .iter()
        .flat_map(|k| target[k].as_array().unwrap().clone())
        .map(|v| v.as_f64().unwrap())
        .collect();
    for (got, want) in joints(&done).iter().zip(&expected) {
        assert!((got - want).abs() < 0.02, "{got} vs {want}: {done}");
    }

    // Holding: the same abuse (bar the motions that would legitimately start) moves nothing.
    std::thread::sleep(Duration::from_millis(300));
    let before = joints(&operator.status());
    send_abuse(&mut hostile, &abuse(false));
    for _ in 0..10 {
        std::thread::sleep(Duration::from_millis(30));
        let now = operator.status();
        assert_eq!(now["mode"], "hold", "{now}");
        assert_eq!(joints(&now), before, "a stage moved after bad input: {now}");
    }
    // The hostile connection still works.
    assert_eq!(hostile.status()["mode"], "hold");

    let (exit, stdout, stderr) = daemon.terminate();
    assert!(exit.success(), "{stdout}\n{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");

    // The recording, read back independently.
    let rec = Recording::read(&single_recording(&daemon.runs));
    let states = rec.topic("/cannula/state");
    let modes: std::collections::BTreeSet<&str> =
        states.iter().map(|s| s["mode"].as_str().unwrap()).collect();
    for mode in &modes {
        assert!(
            ["disabled", "hold", "homing", "move_joints"].contains(mode),
            "a {mode} state: bad input started something ({modes:?})"
        );
    }
    let events = rec.topic("/cannula/events");
    assert!(
        !events.iter().any(|e| e.to_string().contains("fault")),
        "a fault was recorded: {events:?}"
    );
    // Cycles: increasing, and at 500 Hz over the run (the timer skips only missed deadlines).
    let cycles: Vec<u64> = states
        .iter()
        .map(|s| s["cycle"].as_u64().unwrap())
        .collect();
    assert!(cycles.windows(2).all(|w| w[1] > w[0]));
    let missed: u64 = cycles.windows(2).map(|w| w[1] - w[0] - 1).sum();
    let span = cycles.last().unwrap() - cycles.first().unwrap();
    assert!(
        missed * 100 <= span,
        "{missed} of {span} cycles missed: the loop lost its timing"
    );
    let late: Vec<f64> = states
        .iter()
        .map(|s| s["lateness_ns"].as_f64().unwrap_or(0.0))
        .collect();
    let mut sorted = late.clone();
    sorted.sort_by(f64::total_cmp);
    let p99 = sorted[sorted.len() * 99 / 100];
    assert!(
        p99 < 2e6,
        "99 % of wake-ups within a cycle (2 ms), got {p99} ns"
    );
    let commands = rec.topic("/cannula/command");
    assert!(
        commands.len() >= abuse(true).len() + abuse(false).len(),
        "every bad line was recorded: {} records",
        commands.len()
    );
}
