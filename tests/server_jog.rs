//! The jog deadman: a jog not renewed within 200 ms stops, renewals keep it going, and a client
//! that disconnects mid-jog stops it. Time-dependent cases run on tokio's paused clock over an
//! in-memory pipe, so they are exact and independent of machine load.

mod server_support;

use std::time::Duration;

use cannula::server::testing::RecordingController;
use cannula::server::{serve_stream, Command, JogStopReason, Origin, ServerConfig, Transport};
use serde_json::json;
use server_support::*;
use tokio::time::Instant;

fn stop_jogs(controller: &RecordingController) -> Vec<JogStopReason> {
    controller
        .commands()
        .into_iter()
        .filter_map(|c| match c {
            Command::StopJog { reason } => Some(reason),
            _ => None,
        })
        .collect()
}

/// A client connected through a pipe to a server task.
fn piped(controller: std::sync::Arc<RecordingController>) -> Client<tokio::io::DuplexStream> {
    let (client, server_end) = tokio::io::duplex(64 * 1024);
    let config = ServerConfig::with_socket("/nonexistent/unused.sock");
    tokio::spawn(async move {
        let origin = Origin {
            connection: 1,
            transport: Transport::Unix,
        };
        serve_stream(&config, controller, server_end, origin)
            .await
            .unwrap();
    });
    Client::new(client)
}

const JOG: &str = r#"{"id":"j","cmd":"jog","tip_velocity_mm_s":[1.5,0,0]}"#;

async fn jog(c: &mut Client<tokio::io::DuplexStream>) -> serde_json::Value {
    c.request(serde_json::from_str(JOG).unwrap()).await
}

#[tokio::test(start_paused = true)]
async fn renewed_jog_keeps_going_and_stops_200ms_after_the_last_renewal() {
    let controller = RecordingController::new(3);
    let mut c = piped(controller.clone());
    result(&c.request(json!({"id": 1, "cmd": "enable"})).await);
    let first = jog(&mut c).await;
    let motion_id = result(&first)["motion_id"].clone();
    // Renew just inside the deadman period for two seconds.
    for _ in 0..10 {
        tokio::time::sleep(Duration::from_millis(190)).await;
        let renewal = jog(&mut c).await;
        assert_eq!(
            result(&renewal)["motion_id"],
            motion_id,
            "a renewal continues the same jog"
        );
    }
    assert!(
        stop_jogs(&controller).is_empty(),
        "jog stopped despite renewals"
    );
    assert!(c.events.is_empty(), "{:?}", c.events);

    let last_renewal = Instant::now();
    let event = c.next_message().await.expect("jog_stopped event");
    assert_eq!(
        event,
        json!({"event": "jog_stopped", "reason": "deadman_timeout"})
    );
    let waited = last_renewal.elapsed();
    assert!(
        waited >= Duration::from_millis(200) && waited < Duration::from_millis(210),
        "deadman fired after {waited:?}"
    );
    assert_eq!(stop_jogs(&controller), vec![JogStopReason::DeadmanTimeout]);
    let status = c.request(json!({"id": 2, "cmd": "status"})).await;
    assert_eq!(result(&status)["mode"], "hold");
    assert_eq!(result(&status)["last_motion"]["outcome"], "stopped");
}

#[tokio::test(start_paused = true)]
async fn a_jog_without_renewal_stops_and_a_stop_ends_the_bookkeeping() {
    let controller = RecordingController::new(3);
    let mut c = piped(controller.clone());
    result(&c.request(json!({"id": 1, "cmd": "enable"})).await);
    result(
        &c.request(
            json!({"id": 2, "cmd": "jog", "beta_mm_s": [0, 1, 0], "alpha_rad_s": [0, 0, 0.2]}),
        )
        .await,
    );
    tokio::time::sleep(Duration::from_millis(199)).await;
    assert!(stop_jogs(&controller).is_empty(), "stopped early");
    tokio::time::sleep(Duration::from_millis(2)).await;
    assert_eq!(stop_jogs(&controller), vec![JogStopReason::DeadmanTimeout]);
    assert_eq!(c.next_message().await.unwrap()["event"], "jog_stopped");

    // An explicit stop replaces the deadman: nothing more is sent afterwards.
    result(&jog(&mut c).await);
    result(&c.request(json!({"id": 3, "cmd": "stop"})).await);
    tokio::time::sleep(Duration::from_secs(1)).await;
    assert_eq!(stop_jogs(&controller).len(), 1);
    let reply = c.request(json!({"id": 4, "cmd": "status"})).await;
    assert_eq!(reply["id"], 4);
    assert!(c.events.is_empty(), "unexpected events {:?}", c.events);
}

#[tokio::test(start_paused = true)]
async fn a_refused_jog_arms_no_deadman() {
    let controller = RecordingController::new(3);
    let mut c = piped(controller.clone());
    // Disabled: the controller refuses the jog.
    assert_eq!(error_code(&jog(&mut c).await), "invalid_state");
    tokio::time::sleep(Duration::from_secs(1)).await;
    assert!(stop_jogs(&controller).is_empty());
}

#[tokio::test(start_paused = true)]
async fn closing_the_pipe_mid_jog_stops_the_jog() {
    let controller = RecordingController::new(3);
    let mut c = piped(controller.clone());
    result(&c.request(json!({"id": 1, "cmd": "enable"})).await);
    result(&jog(&mut c).await);
    drop(c);
    assert!(
        controller
            .wait_for(Duration::from_millis(50), |c| matches!(
                c,
                Command::StopJog { .. }
            ))
            .await
    );
    assert_eq!(stop_jogs(&controller), vec![JogStopReason::Disconnected]);
}

#[tokio::test]
async fn unix_client_disconnecting_mid_jog_stops_it() {
    let server = TestServer::start().await;
    let mut c = server.unix_client().await;
    result(&c.request(json!({"id": 1, "cmd": "enable"})).await);
    result(
        &c.request(json!({"id": 2, "cmd": "jog", "tip_velocity_mm_s": [0, 0, -2]}))
            .await,
    );
    drop(c);
    let stopped = server
        .controller
        .wait_for(Duration::from_secs(5), |c| {
            matches!(c, Command::StopJog { .. })
        })
        .await;
    assert!(stopped, "no stop_jog after the disconnect");
    let commands = server.controller.commands_with_origin();
    let (jog_origin, _) = commands
        .iter()
        .find(|(_, c)| matches!(c, Command::Jog(_)))
        .unwrap();
    let (stop_origin, stop) = commands.last().unwrap();
    assert_eq!(
        stop,
        &Command::StopJog {
            reason: JogStopReason::Disconnected
        }
    );
    assert_eq!(
        stop_origin, jog_origin,
        "stop_jog must name the jogging connection"
    );
    server.stop().await;
}

#[tokio::test]
async fn tcp_deadman_fires_on_real_sockets_too() {
    let server = TestServer::start_tcp().await;
    let mut c = server.tcp_client().await;
    result(
        &c.request(json!({"id": 0, "cmd": "auth", "token": TOKEN}))
            .await,
    );
    result(&c.request(json!({"id": 1, "cmd": "enable"})).await);
    result(
        &c.request(json!({"id": 2, "cmd": "jog", "tip_velocity_mm_s": [1, 0, 0]}))
            .await,
    );
    let event = c.next_message().await.unwrap();
    assert_eq!(event["reason"], "deadman_timeout");
    assert_eq!(
        stop_jogs(&server.controller),
        vec![JogStopReason::DeadmanTimeout]
    );
    server.stop().await;
}

#[tokio::test]
async fn shutdown_mid_jog_stops_it() {
    let server = TestServer::start().await;
    let mut c = server.unix_client().await;
    result(&c.request(json!({"id": 1, "cmd": "enable"})).await);
    result(
        &c.request(json!({"id": 2, "cmd": "jog", "tip_velocity_mm_s": [1, 0, 0]}))
            .await,
    );
    let controller = server.controller.clone();
    server.stop().await;
    assert_eq!(stop_jogs(&controller), vec![JogStopReason::Shutdown]);
}

#[tokio::test(start_paused = true)]
async fn deadman_fires_even_while_writes_to_a_client_that_does_not_read_are_stalled() {
    let controller = RecordingController::new(3);
    // A small pipe: a few state events fill it and the server's writes block.
    let (client, server_end) = tokio::io::duplex(2048);
    let config = ServerConfig::with_socket("/nonexistent/unused.sock");
    let ctl = controller.clone();
    let served = tokio::spawn(async move {
        let origin = Origin {
            connection: 1,
            transport: Transport::Unix,
        };
        serve_stream(&config, ctl, server_end, origin)
            .await
            .unwrap();
    });
    let mut c = Client::new(client);
    result(&c.request(json!({"id": 1, "cmd": "enable"})).await);
    result(
        &c.request(json!({"id": 2, "cmd": "subscribe", "rate_hz": 100}))
            .await,
    );
    result(
        &c.request(json!({"id": 3, "cmd": "jog", "tip_velocity_mm_s": [1, 0, 0]}))
            .await,
    );
    let armed = Instant::now();
    // Stop reading. The deadman must still stop the jog on time.
    assert!(
        controller
            .wait_for(Duration::from_secs(1), |c| matches!(
                c,
                Command::StopJog { .. }
            ))
            .await
    );
    let waited = armed.elapsed();
    assert!(
        waited < Duration::from_millis(210),
        "deadman late by a stalled write: {waited:?}"
    );
    assert_eq!(stop_jogs(&controller), vec![JogStopReason::DeadmanTimeout]);
    // A client that never reads is eventually dropped.
    tokio::time::timeout(Duration::from_secs(30), served)
        .await
        .expect("stalled connection kept open")
        .unwrap();
    drop(c);
}
