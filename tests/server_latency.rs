//! Request round-trip latency over the Unix socket, printed, never asserted (the machine is
//! shared): `cargo test --release --test server_latency -- --ignored --nocapture`.

mod server_support;

use std::time::Instant;

use serde_json::json;
use server_support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "measurement, run explicitly"]
async fn status_and_jog_round_trip_latency() {
    let server = TestServer::start().await;
    let mut c = server.unix_client().await;
    result(&c.request(json!({"id": 0, "cmd": "enable"})).await);
    for (name, request) in [
        ("status", json!({"id": 1, "cmd": "status"})),
        (
            "jog",
            json!({"id": 1, "cmd": "jog", "tip_velocity_mm_s": [1, 0, 0]}),
        ),
    ] {
        let mut micros: Vec<f64> = Vec::with_capacity(5000);
        for _ in 0..5000 {
            let t = Instant::now();
            result(&c.request(request.clone()).await);
            micros.push(t.elapsed().as_secs_f64() * 1e6);
        }
        micros.sort_by(f64::total_cmp);
        let pct = |p: f64| micros[((micros.len() as f64 - 1.0) * p) as usize];
        println!(
            "{name}: {} round trips, p50 {:.0} us, p99 {:.0} us, p99.9 {:.0} us, max {:.0} us",
            micros.len(),
            pct(0.5),
            pct(0.99),
            pct(0.999),
            micros[micros.len() - 1]
        );
    }
    server.stop().await;
}
