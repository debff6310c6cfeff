//! The `tracing` layer puts the daemon's warnings and errors into `/cannula/events`.

mod record_support;

use cannula::record::tracing_layer::EventLayer;
use cannula::record::{topics, Recorder};
use record_support::*;
use tracing_subscriber::layer::SubscriberExt;

#[test]
fn warnings_and_errors_reach_the_recording() {
    let dir = tempfile::tempdir().unwrap();
    let (recorder, _rings) = Recorder::start(config(dir.path()), None).unwrap();
    let subscriber = tracing_subscriber::registry()
        .with(EventLayer::new(recorder.handle(), tracing::Level::WARN));
    tracing::subscriber::with_default(subscriber, || {
        tracing::info!("not forwarded: below the level");
        tracing::warn!(node = 3, "heartbeat lost");
        tracing::error!(target: "cannula::control", cause = "bus-off", "fault");
    });
    let summary = recorder.finish().unwrap();
    let buf = std::fs::read(&summary.path).unwrap();
    let msgs = messages(&buf);
    let events: Vec<_> = by_topic(&msgs)[topics::EVENTS]
        .iter()
        .map(|m| json(m))
        .collect();
    assert_eq!(events.len(), 2, "{events:?}");
    assert_eq!(events[0]["message"], "heartbeat lost node=3");
    assert_eq!(events[0]["level"], 3);
    assert_eq!(events[0]["name"], "record_tracing");
    assert!(events[0]["file"]
        .as_str()
        .unwrap()
        .ends_with("record_tracing.rs"));
    assert!(events[0]["line"].as_u64().unwrap() > 0);
    assert_eq!(events[1]["message"], "fault cause=bus-off");
    assert_eq!(events[1]["level"], 4);
    assert_eq!(events[1]["name"], "cannula::control");
}
