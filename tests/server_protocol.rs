//! Bad input of every class gets the right error reply and the connection keeps working;
//! ids are echoed; nothing reaches the controller from a bad request.

mod server_support;

use cannula::server::Command;
use serde_json::json;
use server_support::*;

#[tokio::test]
async fn every_bad_input_class_is_answered_and_the_connection_survives() {
    let server = TestServer::start().await;
    let mut c = server.unix_client().await;
    let cases: &[(&[u8], &str, &str)] = &[
        (b"not json\n", "bad_json", "not JSON"),
        (b"[1,2,3]\n", "bad_json", "must be a JSON object"),
        (b"{\"id\":1,\"cmd\":\"status\"\xff}\n", "bad_utf8", "UTF-8"),
        (b"{\"cmd\":\"status\"}\n", "missing_id", "\"id\""),
        (
            b"{\"id\":{\"a\":1},\"cmd\":\"status\"}\n",
            "bad_id",
            "\"id\"",
        ),
        (b"{\"id\":1}\n", "missing_cmd", "\"cmd\""),
        (
            b"{\"id\":1,\"cmd\":\"fly\"}\n",
            "unknown_command",
            "\"fly\"",
        ),
        (
            b"{\"id\":1,\"cmd\":\"move_tip\"}\n",
            "missing_field",
            "move_tip.position_mm",
        ),
        (
            b"{\"id\":1,\"cmd\":\"move_tip\",\"position_mm\":[1,2]}\n",
            "bad_field",
            "move_tip.position_mm: expected an array of 3 numbers, got 2",
        ),
        (
            b"{\"id\":1,\"cmd\":\"move_tip\",\"position_mm\":[1,2,3],\"sped\":3}\n",
            "unknown_field",
            "\"sped\"",
        ),
        (
            b"{\"id\":1,\"cmd\":\"move_joints\",\"beta_mm\":[1,2,3,4],\"alpha_rad\":[0,0,0]}\n",
            "bad_field",
            "move_joints.beta_mm: expected an array of 3 numbers, got 4",
        ),
        (
            b"{\"id\":1,\"cmd\":\"move_tip\",\"position_mm\":[1,2,1e999]}\n",
            "bad_json",
            "out of range",
        ),
        (
            b"{\"id\":1,\"cmd\":\"move_tip\",\"position_mm\":[1,2,NaN]}\n",
            "bad_json",
            "not JSON",
        ),
        (
            b"{\"id\":1,\"cmd\":\"move_tip\",\"position_mm\":[1,2,\"3\"]}\n",
            "bad_field",
            "position_mm[2]",
        ),
        (
            b"{\"id\":1,\"cmd\":\"subscribe\",\"rate_hz\":-1}\n",
            "bad_field",
            "subscribe.rate_hz",
        ),
    ];
    for (line, code, fragment) in cases {
        c.send_raw(line).await;
        let reply = c.reply().await;
        assert_eq!(
            error_code(&reply),
            *code,
            "for {:?}: {reply}",
            String::from_utf8_lossy(line)
        );
        assert!(
            error_message(&reply).contains(fragment),
            "for {:?}: message {:?} lacks {fragment:?}",
            String::from_utf8_lossy(line),
            error_message(&reply)
        );
        // Still serving after each one.
        let ok = c.request(json!({"id": "after", "cmd": "status"})).await;
        assert_eq!(ok["id"], "after");
        assert_eq!(result(&ok)["mode"], "disabled");
    }
    assert!(
        server.controller.commands().is_empty(),
        "bad requests reached the controller: {:?}",
        server.controller.commands()
    );
    server.stop().await;
}

#[tokio::test]
async fn ids_of_every_scalar_kind_are_echoed_and_unreadable_lines_get_null() {
    let server = TestServer::start().await;
    let mut c = server.unix_client().await;
    for id in [json!(7), json!(-2.5), json!("req-1"), json!(true)] {
        let reply = c.request(json!({"id": id, "cmd": "status"})).await;
        assert_eq!(reply["id"], id);
    }
    let reply = c.request(json!({"id": 99, "cmd": "nope"})).await;
    assert_eq!(
        reply["id"], 99,
        "a request with a readable id echoes it even when it fails"
    );
    c.send_raw(b"}{\n").await;
    assert_eq!(c.reply().await["id"], serde_json::Value::Null);
    // Several requests in one write, and \r\n line ends.
    c.send_raw(b"{\"id\":1,\"cmd\":\"status\"}\r\n{\"id\":2,\"cmd\":\"status\"}\n")
        .await;
    assert_eq!(c.reply().await["id"], 1);
    assert_eq!(c.reply().await["id"], 2);
    server.stop().await;
}

#[tokio::test]
async fn over_long_line_is_refused_and_the_next_line_is_served() {
    let server = TestServer::start_with(false, |c| c.max_line_bytes = 1024).await;
    let mut c = server.unix_client().await;
    // 1 MiB without a newline, sent in pieces, then the newline and a good request.
    let chunk = vec![b'x'; 64 * 1024];
    for _ in 0..16 {
        c.send_raw(&chunk).await;
    }
    let reply = c.reply().await;
    assert_eq!(error_code(&reply), "line_too_long");
    assert!(error_message(&reply).contains("1024"), "{reply}");
    c.send_raw(b"\n{\"id\":\"next\",\"cmd\":\"status\"}\n")
        .await;
    let reply = c.reply().await;
    assert_eq!(reply["id"], "next");
    result(&reply);
    // A line exactly at the limit is still accepted (padded JSON).
    let mut line = br#"{"id":"pad","cmd":"status"}"#.to_vec();
    line.resize(1024, b' ');
    line.push(b'\n');
    c.send_raw(&line).await;
    assert_eq!(c.reply().await["id"], "pad");
    server.stop().await;
}

#[tokio::test]
async fn commands_reach_the_controller_typed_and_its_errors_come_back() {
    let server = TestServer::start().await;
    let mut c = server.unix_client().await;
    let reply = c
        .request(json!({"id": 1, "cmd": "move_tip", "position_mm": [5, 0, 120]}))
        .await;
    assert_eq!(
        error_code(&reply),
        "invalid_state",
        "moving while disabled: {reply}"
    );
    result(&c.request(json!({"id": 2, "cmd": "enable"})).await);
    let reply = c
        .request(json!({"id": 3, "cmd": "move_tip", "position_mm": [5, 0, 120], "direction": [0, 0, 1], "roll_rad": 0.25, "speed_mm_s": 12.5}))
        .await;
    let motion_id = result(&reply)["motion_id"].as_u64().expect("motion_id");
    let reply = c
        .request(json!({"id": 4, "cmd": "move_tip", "position_mm": [0, 0, 999]}))
        .await;
    assert_eq!(error_code(&reply), "refused");
    assert!(error_message(&reply).contains("reach"), "{reply}");
    result(
        &c.request(json!({"id": 5, "cmd": "mark", "text": "probe touched"}))
            .await,
    );
    result(&c.request(json!({"id": 6, "cmd": "move_joints", "beta_mm": [-10, -5, 0], "alpha_rad": [0, 1.5, 3], "duration_s": 2})).await);
    result(&c.request(json!({"id": 7, "cmd": "estop"})).await);
    let status = c.request(json!({"id": 8, "cmd": "status"})).await;
    assert_eq!(result(&status)["mode"], "fault");
    assert_eq!(result(&status)["fault"], "operator estop");
    result(&c.request(json!({"id": 9, "cmd": "reset_fault"})).await);

    let commands = server.controller.commands();
    assert_eq!(commands.len(), 8, "{commands:?}");
    match &commands[2] {
        Command::MoveTip(m) => {
            assert_eq!(m.position_mm, [5.0, 0.0, 120.0]);
            assert_eq!(m.direction, Some([0.0, 0.0, 1.0]));
            assert_eq!(m.roll_rad, Some(0.25));
            assert_eq!(m.speed_mm_s, Some(12.5));
        }
        other => panic!("expected move_tip, got {other:?}"),
    }
    assert_eq!(
        commands[4],
        Command::Mark {
            text: "probe touched".into()
        }
    );
    match &commands[5] {
        Command::MoveJoints(m) => {
            assert_eq!(m.beta_mm, vec![-10.0, -5.0, 0.0]);
            assert_eq!(m.alpha_rad, vec![0.0, 1.5, 3.0]);
            assert_eq!(m.duration_s, Some(2.0));
        }
        other => panic!("expected move_joints, got {other:?}"),
    }
    assert!(motion_id >= 1);
    // Every exchange, good or bad, was offered for the recording.
    let exchanges = server.controller.exchanges();
    assert_eq!(exchanges.len(), 9);
    assert!(exchanges[3].1.contains("\"refused\""), "{:?}", exchanges[3]);
    server.stop().await;
}
