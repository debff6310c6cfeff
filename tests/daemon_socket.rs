//! The operator socket of a real `cannula run --sim` process: every kind of bad request gets an
//! error naming the problem while the connection and the daemon keep serving, and a client that
//! disconnects in the middle of a jog stops the jog (long before the deadman would), and a status
//! asked right after a reply already shows what the reply said.

mod daemon_support;

use std::time::{Duration, Instant};

use daemon_support::*;
use serde_json::json;

fn error_of(reply: &serde_json::Value) -> (String, String) {
    assert_eq!(reply["ok"], false, "expected an error: {reply}");
    (
        reply["error"]["code"].as_str().unwrap().to_owned(),
        reply["error"]["message"].as_str().unwrap().to_owned(),
    )
}

#[test]
fn bad_requests_get_errors_and_the_daemon_keeps_serving() {
    let _one = exclusive();
    let daemon = DaemonProcess::start("");
    let mut c = daemon.client();
    c.enable_and_home();
    let before = c.status();

    let cases: Vec<(&[u8], &str, &str)> = vec![
        (b"this is not json\n", "bad_json", ""),
        (b"{\"id\": 1, \"cmd\": \"fly\"}\n", "unknown_command", "fly"),
        (b"{\"id\": 2, \"cmd\": \"move_tip\"}\n", "missing_field", "position_mm"),
        (
            b"{\"id\": 3, \"cmd\": \"move_tip\", \"position_mm\": [1, 2]}\n",
            "bad_field",
            "position_mm",
        ),
        (
            b"{\"id\": 4, \"cmd\": \"move_joints\", \"beta_mm\": [-200, -150], \"alpha_rad\": [0, 0, 0]}\n",
            "bad_field",
            "beta_mm",
        ),
        (
            b"{\"id\": 5, \"cmd\": \"jog\", \"beta_mm_s\": [1, 0, 0, 0], \"alpha_rad_s\": [0, 0, 0]}\n",
            "bad_field",
            "beta_mm_s",
        ),
        (b"{\"cmd\": \"status\"}\n", "missing_id", ""),
    ];
    for (line, code, field) in &cases {
        c.send_raw(line);
        let reply = c
            .reply()
            .expect("connection stays open after a bad request");
        let (got, message) = error_of(&reply);
        assert_eq!(
            &got,
            code,
            "{} -> {reply}",
            String::from_utf8_lossy(line).trim()
        );
        assert!(
            message.contains(field),
            "{code}: message should name {field:?}: {message}"
        );
    }
    // The id of a request that parsed far enough is echoed.
    c.send_raw(b"{\"id\": \"abc\", \"cmd\": \"fly\"}\n");
    assert_eq!(c.reply().unwrap()["id"], "abc");

    // An over-long line (default limit 64 KiB) is refused, and the next line is read normally.
    let mut long = b"{\"id\": 9, \"cmd\": \"mark\", \"text\": \"".to_vec();
    long.extend(std::iter::repeat_n(b'x', 100_000));
    long.extend(b"\"}\n");
    c.send_raw(&long);
    let (code, _) = error_of(&c.reply().expect("still open after an over-long line"));
    assert_eq!(code, "line_too_long");

    // Nothing moved, and the same connection still works.
    let after = c.status();
    assert_eq!(after["mode"], "hold");
    assert_eq!(
        after["joints"], before["joints"],
        "a stage moved after bad requests"
    );
    assert!(after["motion"].is_null(), "{after}");
    // A new connection is served too.
    let mut other = daemon.client();
    assert_eq!(other.status()["mode"], "hold");
    let tip = after["tip"]["position_mm"].clone();
    let target = [
        tip[0].as_f64().unwrap(),
        tip[1].as_f64().unwrap(),
        tip[2].as_f64().unwrap() + 1.0,
    ];
    other.ok(json!({"id": 10, "cmd": "move_tip", "position_mm": target}));
    let done = other.wait_status(Duration::from_secs(30), |s| {
        s["motion"].is_null() && s["last_motion"]["kind"] == "move_tip"
    });
    assert_eq!(done["last_motion"]["outcome"], "completed", "{done}");
}

#[test]
fn a_client_disconnecting_mid_jog_stops_the_jog() {
    let _one = exclusive();
    // The deadman at its longest (2 s) so that only the disconnect can stop the jog quickly.
    let text = merged_config_text(
        &default_config_text(),
        "[control]\njog_timeout_ms = 2000\n[server]\njog_timeout_ms = 2000\n",
    );
    let daemon = DaemonProcess::start_with_config(&text);
    let mut watcher = daemon.client();
    watcher.enable_and_home();
    let mut jogger = daemon.client();
    jogger.ok(json!({"id": "j", "cmd": "jog", "tip_velocity_mm_s": [0.0, 0.5, 0.0]}));
    let jogging = watcher.wait_status(Duration::from_secs(2), |s| s["mode"] == "jog");
    let start_joints = jogging["joints"].clone();
    std::thread::sleep(Duration::from_millis(300));
    let moving = watcher.status();
    assert_eq!(
        moving["mode"], "jog",
        "the jog still runs before the disconnect"
    );
    assert_ne!(moving["joints"], start_joints, "the jog moves the stages");

    let gone = Instant::now();
    drop(jogger);
    let stopped = watcher.wait_status(Duration::from_secs(2), |s| s["mode"] == "hold");
    let took = gone.elapsed();
    assert!(
        took < Duration::from_millis(1500),
        "the jog stopped only after {took:?}: that is the 2 s deadman, not the disconnect"
    );
    assert_eq!(stopped["last_motion"]["kind"], "jog", "{stopped}");
    assert_eq!(stopped["last_motion"]["outcome"], "stopped", "{stopped}");
    // And it stays stopped (once the stages have caught up with the last target).
    std::thread::sleep(Duration::from_millis(100));
    let settled = watcher.status();
    std::thread::sleep(Duration::from_millis(200));
    let later = watcher.status();
    assert_eq!(later["mode"], "hold");
    assert_eq!(
        later["joints"], settled["joints"],
        "stages still moving after the stop"
    );
}

#[test]
fn a_status_asked_right_after_a_reply_shows_what_the_reply_said() {
    let _one = exclusive();
    let daemon = DaemonProcess::start("");
    let mut c = daemon.client();
    // Each reply is followed at once by a status on the same connection: it must already show
    // the command's effect (the loop decided it in a cycle whose status is published first).
    c.ok(json!({"id": "e", "cmd": "enable"}));
    c.wait_status(Duration::from_secs(5), |s| s["mode"] == "hold");
    let home = c.ok(json!({"id": "h", "cmd": "home"}));
    let after_home = c.status();
    assert!(
        after_home["motion"]["id"] == home["motion_id"]
            || after_home["last_motion"]["id"] == home["motion_id"],
        "home #{} started, but the status knows nothing of it: {after_home}",
        home["motion_id"]
    );
    c.wait_status(Duration::from_secs(60), |s| {
        s["mode"] == "hold" && s["homed"] == true
    });
    for round in 0..5 {
        let alpha = if round % 2 == 0 { 0.3 } else { 0.0 };
        let started = c.ok(json!({"id": round, "cmd": "move_joints",
            "beta_mm": [-205.0, -150.0, -125.0], "alpha_rad": [alpha, 0.6, -0.5],
            "duration_s": 2.0}));
        let status = c.status();
        assert_eq!(status["mode"], "move_joints", "round {round}: {status}");
        assert_eq!(
            status["motion"]["id"], started["motion_id"],
            "round {round}: {status}"
        );
        c.ok(json!({"id": "stop", "cmd": "stop"}));
        // The stop is in the status at once: the motion is gone, or it is decelerating.
        let stopped = c.status();
        assert!(
            stopped["mode"] != "move_joints" || stopped["motion"]["stopping"] == true,
            "round {round}: {stopped}"
        );
        c.wait_status(Duration::from_secs(5), |s| s["mode"] == "hold");
    }
}
