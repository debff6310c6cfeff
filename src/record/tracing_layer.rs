//! A `tracing` layer that copies log events (warnings and errors by default) into the
//! recording's `/cannula/events`, so what the daemon logs is also in the run's file.
//!
//! Install it next to the human or JSON formatter:
//! `tracing_subscriber::registry().with(fmt_layer).with(EventLayer::new(handle, Level::WARN))`.
//! It formats each event (allocates), so it is for the async side: the control loop reports
//! through [`super::LoopRecorder::push_event`] instead.

use std::fmt::Write;

use tracing::field::{Field, Visit};
use tracing::{Event, Level, Subscriber};
use tracing_subscriber::layer::{Context, Layer};

use super::{LogLevel, RecorderHandle};

/// Forwards events at `max_level` or more severe to the recorder.
pub struct EventLayer {
    handle: RecorderHandle,
    max_level: Level,
}

impl EventLayer {
    /// `max_level`: the most verbose level forwarded (`Level::WARN` forwards warnings and
    /// errors).
    pub fn new(handle: RecorderHandle, max_level: Level) -> Self {
        EventLayer { handle, max_level }
    }
}

fn foxglove_level(level: &Level) -> LogLevel {
    match *level {
        Level::ERROR => LogLevel::Error,
        Level::WARN => LogLevel::Warning,
        Level::INFO => LogLevel::Info,
        _ => LogLevel::Debug,
    }
}

/// The `message` field first, then the other fields as `key=value`.
#[derive(Default)]
struct Text {
    message: String,
    fields: String,
}

impl Visit for Text {
    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            self.message.push_str(value);
        } else {
            let _ = write!(self.fields, " {}={value}", field.name());
        }
    }

    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            let _ = write!(self.message, "{value:?}");
        } else {
            let _ = write!(self.fields, " {}={value:?}", field.name());
        }
    }
}

impl<S: Subscriber> Layer<S> for EventLayer {
    fn on_event(&self, event: &Event<'_>, _ctx: Context<'_, S>) {
        let meta = event.metadata();
        // More verbose levels compare greater in `tracing`.
        if *meta.level() > self.max_level {
            return;
        }
        // The recorder's own warnings are already in the file (and would loop back).
        if meta.target().starts_with("cannula::record") {
            return;
        }
        let mut text = Text::default();
        event.record(&mut text);
        text.message.push_str(&text.fields);
        // A full queue or a stopped recorder must not disturb logging: drop it (counted).
        let _ = self.handle.event_at(
            foxglove_level(meta.level()),
            meta.target(),
            text.message,
            meta.file().unwrap_or(""),
            meta.line().unwrap_or(0),
        );
    }
}
