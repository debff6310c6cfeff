//! `subscribe` streams `state` events at about the requested rate, carries the controller's
//! latest state, and stops on `unsubscribe` or disconnect.

mod server_support;

use std::time::Duration;

use cannula::server::testing::RecordingController;
use cannula::server::{serve_stream, Mode, Origin, ServerConfig, Transport};
use serde_json::json;
use server_support::*;

#[tokio::test(start_paused = true)]
async fn rate_is_honoured_on_the_paused_clock() {
    let controller = RecordingController::new(3);
    let (client, server_end) = tokio::io::duplex(1 << 20);
    let config = ServerConfig::with_socket("/nonexistent/unused.sock");
    let ctl = controller.clone();
    tokio::spawn(async move {
        let origin = Origin {
            connection: 1,
            transport: Transport::Unix,
        };
        serve_stream(&config, ctl, server_end, origin)
            .await
            .unwrap();
    });
    let mut c = Client::new(client);
    let reply = c
        .request(json!({"id": 1, "cmd": "subscribe", "rate_hz": 20}))
        .await;
    assert_eq!(result(&reply)["rate_hz"], 20.0);
    let start = tokio::time::Instant::now();
    let mut count = 0;
    while start.elapsed() < Duration::from_secs(2) {
        let msg = c.next_message().await.unwrap();
        assert_eq!(msg["event"], "state");
        count += 1;
    }
    // 20 Hz for 2 s, the first event immediately.
    assert!((40..=42).contains(&count), "{count} events in 2 s at 20 Hz");
    let reply = c.request(json!({"id": 2, "cmd": "unsubscribe"})).await;
    result(&reply);
    tokio::time::sleep(Duration::from_secs(1)).await;
    let reply = c.request(json!({"id": 3, "cmd": "status"})).await;
    assert_eq!(reply["id"], 3);
    let before = c.events.len();
    assert!(before <= 1, "events after unsubscribe: {:?}", c.events);
}

#[tokio::test]
async fn stream_on_a_real_socket_carries_state_and_stops_on_unsubscribe() {
    let server = TestServer::start().await;
    let mut c = server.unix_client().await;
    result(
        &c.request(json!({"id": "s", "cmd": "subscribe", "rate_hz": 50}))
            .await,
    );
    let first = c.next_message().await.unwrap();
    assert_eq!(first["event"], "state");
    assert_eq!(first["mode"], "disabled");
    assert!(
        first["joints"]["beta_mm"].as_array().unwrap().len() == 3,
        "{first}"
    );

    // The stream reflects state changes.
    server.controller.publish(|s| {
        s.mode = Mode::Hold;
        s.enabled = true;
    });
    let mut seen_hold = false;
    for _ in 0..200 {
        let msg = c.next_message().await.unwrap();
        if msg["mode"] == "hold" && msg["enabled"] == true {
            seen_hold = true;
            break;
        }
    }
    assert!(seen_hold, "state change never streamed");

    // Roughly the requested rate: generous bounds, this machine is shared and noisy.
    let start = std::time::Instant::now();
    let mut count = 0;
    while start.elapsed() < Duration::from_secs(1) {
        c.next_message().await.unwrap();
        count += 1;
    }
    assert!((10..=60).contains(&count), "{count} events in 1 s at 50 Hz");

    result(&c.request(json!({"id": "u", "cmd": "unsubscribe"})).await);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let reply = c.request(json!({"id": "after", "cmd": "status"})).await;
    assert_eq!(reply["id"], "after");
    c.events.clear();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let reply = c.request(json!({"id": "later", "cmd": "status"})).await;
    assert_eq!(reply["id"], "later");
    assert!(
        c.events.is_empty(),
        "events after unsubscribe: {:?}",
        c.events
    );
    server.stop().await;
}

#[tokio::test]
async fn subscribers_are_independent_and_a_disconnect_ends_only_its_stream() {
    let server = TestServer::start().await;
    let mut a = server.unix_client().await;
    let mut b = server.unix_client().await;
    result(
        &a.request(json!({"id": 1, "cmd": "subscribe", "rate_hz": 100}))
            .await,
    );
    result(
        &b.request(json!({"id": 1, "cmd": "subscribe", "rate_hz": 5}))
            .await,
    );
    for _ in 0..20 {
        assert_eq!(a.next_message().await.unwrap()["event"], "state");
    }
    drop(a);
    assert_eq!(b.next_message().await.unwrap()["event"], "state");
    let reply = b.request(json!({"id": 2, "cmd": "status"})).await;
    assert_eq!(reply["id"], 2);
    server.stop().await;
}
