//! One client connection: reads request lines, replies, streams `state` events, and keeps the
//! jog deadman. Everything a connection owns (subscription, jog, authentication) ends with it.
//!
//! It also guards the edges: an idle connection is closed, a connection in a reserved slot
//! takes only the stop path, a flood of bad lines is read at a bounded rate, failed `auth`
//! attempts back off, and what is recorded of a request never holds the token and never
//! exceeds [`RECORDED_LINE_BYTES`].

use std::borrow::Cow;
use std::net::IpAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use serde::Serialize;
use serde_json::{json, Value};
use tokio::io::{AsyncRead, AsyncWrite, AsyncWriteExt};
use tokio::sync::watch;
use tokio::time::{Instant, Interval, MissedTickBehavior};

use super::auth::{AuthGate, AuthLimiter, AuthPeer, Token};
use super::controller::{Controller, Exchange, Origin, StatusSnapshot, Transport};
use super::line::{LineEvent, LineReader};
use super::protocol::{parse_request, ErrorCode, ParseLimits, Reply, ReplyError, Request};
use crate::control::vocabulary::{Command, JogStopReason};

/// A write that makes no progress for this long (client not reading) ends the connection.
const WRITE_TIMEOUT: Duration = Duration::from_secs(5);

/// Longest request or reply text recorded on `/cannula/command`, bytes; a longer one is recorded
/// as `{"truncated": first bytes, "bytes": full length}`.
pub const RECORDED_LINE_BYTES: usize = 1024;
/// Bad lines (unreadable, too long, refused before dispatch) one connection may send at once...
pub const BAD_LINE_BURST: f64 = 20.0;
/// ...and per second after that: beyond it the server stops reading that connection until the
/// budget allows, so a flood from one client slows only that client.
pub const BAD_LINES_PER_S: f64 = 10.0;

/// What every connection of one server shares.
pub(crate) struct Shared<C> {
    pub controller: Arc<C>,
    pub limits: ParseLimits,
    pub max_line_bytes: usize,
    pub jog_timeout: Duration,
    pub idle_timeout: Duration,
    pub reserved_idle_timeout: Duration,
    pub max_connections: usize,
    pub token: Option<Token>,
    pub auth_limiter: AuthLimiter,
    /// An operator sent `ack_recording` after the recording failed: replies stop warning.
    pub recording_acknowledged: AtomicBool,
}

/// Which kind of slot a connection holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Slot {
    /// One of `server.max_connections`: every command.
    General,
    /// One of `server.reserved_connections`: the stop path only.
    Reserved,
}

/// Where a connection comes from, beyond its [`Origin`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct Peer {
    /// The TCP peer address (the `auth` rate limit is per address).
    pub ip: Option<IpAddr>,
    pub slot: Slot,
}

/// Why the read loop ended.
enum End {
    Closed,
    Shutdown,
    Idle,
}

/// The recording's health as `status` and `state` show it (`"recording"`).
#[derive(Debug, Clone, Serialize)]
struct RecordingHealth {
    /// Whether this run is recorded at all.
    enabled: bool,
    /// `false` once the recorder has stopped on an error.
    ok: bool,
    /// Why it stopped.
    error: Option<String>,
    /// Whether an operator has sent `ack_recording`.
    acknowledged: bool,
}

/// A state event on the wire: `{"event":"state", ...snapshot fields, "recording": {..}}`.
#[derive(Serialize)]
struct StateEvent<'a> {
    event: &'static str,
    #[serde(flatten)]
    state: &'a StatusSnapshot,
    recording: RecordingHealth,
}

/// Token bucket over a connection's bad lines.
struct BadLineBudget {
    tokens: f64,
    last: Instant,
}

impl BadLineBudget {
    fn new(now: Instant) -> Self {
        BadLineBudget {
            tokens: BAD_LINE_BURST,
            last: now,
        }
    }

    /// Spends one bad line; `Some(t)`: read nothing more from this connection before `t`.
    fn spend(&mut self, now: Instant) -> Option<Instant> {
        let elapsed = now.saturating_duration_since(self.last).as_secs_f64();
        self.last = now;
        self.tokens = (self.tokens + elapsed * BAD_LINES_PER_S).min(BAD_LINE_BURST) - 1.0;
        (self.tokens < 1.0)
            .then(|| now + Duration::from_secs_f64((1.0 - self.tokens) / BAD_LINES_PER_S))
    }
}

/// Serves one connection until the client leaves or the server shuts down.
pub(crate) async fn serve<C, S>(
    shared: Arc<Shared<C>>,
    stream: S,
    origin: Origin,
    peer: Peer,
    mut shutdown: watch::Receiver<bool>,
) where
    C: Controller,
    S: AsyncRead + AsyncWrite + Send + Unpin,
{
    let (read_half, write_half) = tokio::io::split(stream);
    let mut reader = LineReader::new(read_half, shared.max_line_bytes);
    let now = Instant::now();
    let idle_timeout = match peer.slot {
        Slot::General => shared.idle_timeout,
        Slot::Reserved => shared.reserved_idle_timeout,
    };
    let mut session = Session {
        status: shared.controller.subscribe(),
        authenticated: origin.transport == Transport::Unix,
        shared: &shared,
        writer: write_half,
        origin,
        slot: peer.slot,
        auth_peer: match peer.ip {
            Some(ip) => AuthPeer::Ip(ip),
            None => AuthPeer::Connection(origin.connection),
        },
        jog_deadline: None,
        jog_stop_notice: None,
        subscription: None,
        idle_timeout,
        idle_deadline: now + idle_timeout,
        bad_lines: BadLineBudget::new(now),
        throttled_until: None,
        throttle_reported: false,
        recording_failure_announced: false,
    };
    let end = if *shutdown.borrow_and_update() {
        End::Shutdown
    } else {
        session.run(&mut reader, &mut shutdown).await
    };
    if session.jog_deadline.is_some() {
        let reason = match end {
            End::Closed | End::Idle => JogStopReason::Disconnected,
            End::Shutdown => JogStopReason::Shutdown,
        };
        session.stop_jog(reason).await;
    }
    // Best effort: tell the client why the connection closes. Bounded, so a client that does
    // not read cannot hold up the daemon's shutdown.
    let notice = match end {
        End::Shutdown => Some(json!({"event": "shutdown"})),
        End::Idle => {
            tracing::info!(connection = origin.connection, "closing an idle connection");
            Some(json!({
                "event": "idle_timeout",
                "idle_timeout_ms": session.idle_timeout.as_millis() as u64,
            }))
        }
        End::Closed => None,
    };
    if let Some(notice) = notice {
        let _ = tokio::time::timeout(Duration::from_secs(1), session.send_event(&notice)).await;
    }
    let _ = session.writer.shutdown().await;
    tracing::debug!(connection = origin.connection, "connection closed");
}

struct Session<'a, C, W> {
    shared: &'a Shared<C>,
    writer: W,
    origin: Origin,
    slot: Slot,
    auth_peer: AuthPeer,
    authenticated: bool,
    status: watch::Receiver<StatusSnapshot>,
    /// When the current jog must be renewed by; `None` when this connection is not jogging.
    jog_deadline: Option<Instant>,
    /// A deadman stop that happened during a write and still has to be announced.
    jog_stop_notice: Option<JogStopReason>,
    subscription: Option<Interval>,
    idle_timeout: Duration,
    /// Closed as idle at this time unless a line arrives (subscribed or jogging: never).
    idle_deadline: Instant,
    bad_lines: BadLineBudget,
    /// Reading is paused until then (bad-line flood).
    throttled_until: Option<Instant>,
    throttle_reported: bool,
    recording_failure_announced: bool,
}

impl<C: Controller, W: AsyncWrite + Unpin> Session<'_, C, W> {
    async fn run<R: AsyncRead + Unpin>(
        &mut self,
        reader: &mut LineReader<R>,
        shutdown: &mut watch::Receiver<bool>,
    ) -> End {
        loop {
            let deadline = self.jog_deadline;
            let throttled = self.throttled_until;
            let idle_applies = self.subscription.is_none() && self.jog_deadline.is_none();
            let step = tokio::select! {
                _ = shutdown.changed() => return End::Shutdown,
                event = reader.next_line(), if throttled.is_none() => match event {
                    Ok(Some(event)) => {
                        self.idle_deadline = Instant::now() + self.idle_timeout;
                        match event {
                            LineEvent::Line(line) => self.handle_line(&line).await,
                            LineEvent::TooLong { limit } => {
                                self.bad_line();
                                let error = ReplyError::new(
                                    ErrorCode::LineTooLong,
                                    format!("request line longer than {limit} bytes (server.max_line_bytes); skipped up to the next newline"),
                                );
                                self.reply(Reply::err(Value::Null, error), Cow::Borrowed("")).await
                            }
                        }
                    }
                    Ok(None) => return End::Closed,
                    Err(e) => {
                        tracing::debug!(connection = self.origin.connection, error = %e, "read failed");
                        return End::Closed;
                    }
                },
                _ = sleep_until_opt(throttled), if throttled.is_some() => {
                    self.throttled_until = None;
                    Ok(())
                }
                _ = tokio::time::sleep_until(self.idle_deadline), if idle_applies => return End::Idle,
                _ = sleep_until_opt(deadline), if deadline.is_some() => {
                    self.stop_jog(JogStopReason::DeadmanTimeout).await;
                    Ok(())
                }
                _ = tick(&mut self.subscription), if self.subscription.is_some() => {
                    self.send_state().await
                }
            };
            if step.is_err() {
                return End::Closed;
            }
            if let Some(reason) = self.jog_stop_notice.take() {
                if self
                    .send_event(&json!({"event": "jog_stopped", "reason": reason}))
                    .await
                    .is_err()
                {
                    return End::Closed;
                }
            }
        }
    }

    async fn handle_line(&mut self, line: &[u8]) -> std::io::Result<()> {
        let parsed = parse_request(line, self.shared.limits);
        // The recording must never hold the token: any line that carries an auth command or
        // the token, whether it parsed or not, is recorded as a placeholder.
        let redacted = must_redact(line, self.shared.token.as_ref());
        let request_text = if redacted {
            Cow::Owned(
                json!({"redacted": "the line holds an auth command or a token", "bytes": line.len()})
                    .to_string(),
            )
        } else {
            bounded_text(line)
        };
        let reply = match parsed {
            Err(failure) => {
                self.bad_line();
                Reply::err(failure.id, failure.error)
            }
            Ok((id, request))
                if !self.authenticated && !matches!(request, Request::Auth { .. }) =>
            {
                self.bad_line();
                Reply::err(
                    id,
                    ReplyError::new(
                        ErrorCode::AuthRequired,
                        "this connection must authenticate first: {\"id\":..,\"cmd\":\"auth\",\"token\":\"...\"}",
                    ),
                )
            }
            Ok((id, request)) if self.slot == Slot::Reserved && !stop_path(&request) => Reply::err(
                id,
                ReplyError::new(
                    ErrorCode::Busy,
                    format!(
                        "all {} general connections (server.max_connections) are taken: this \
                             reserved connection accepts only stop, estop, status, auth and \
                             ack_recording",
                        self.shared.max_connections
                    ),
                ),
            ),
            Ok((id, request)) => self.dispatch(id, request).await,
        };
        if redacted {
            self.reply_redacted(reply, request_text).await
        } else {
            self.reply(reply, request_text).await
        }
    }

    /// Counts a bad line against the connection's budget; pauses reading when it is spent.
    fn bad_line(&mut self) {
        let now = Instant::now();
        if let Some(until) = self.bad_lines.spend(now) {
            self.throttled_until = Some(until);
            if !self.throttle_reported {
                self.throttle_reported = true;
                let text = format!(
                    "connection {} sends bad lines faster than {BAD_LINES_PER_S}/s (burst \
                     {BAD_LINE_BURST}): reading it at that rate",
                    self.origin.connection
                );
                tracing::warn!("{text}");
                self.shared.controller.record_warning("server", &text);
            }
        }
    }

    fn auth(&mut self, id: Value, token: &str) -> Reply {
        let expected = match (&self.shared.token, self.origin.transport) {
            (_, Transport::Unix) => return Reply::ok(id, json!({"authenticated": true})),
            (Some(expected), Transport::Tcp) => Some(expected),
            (None, Transport::Tcp) => None,
        };
        self.authenticated = false;
        let limiter = &self.shared.auth_limiter;
        let now = std::time::Instant::now();
        if let AuthGate::Wait(wait) = limiter.gate(self.auth_peer, now) {
            return Reply::err(
                id,
                ReplyError::new(
                    ErrorCode::AuthFailed,
                    format!(
                        "auth: too many failed attempts from this peer; the next attempt is \
                         checked in {} ms",
                        wait.as_millis().max(1)
                    ),
                ),
            );
        }
        if expected.is_some_and(|t| t.matches(token.as_bytes())) {
            limiter.succeeded(self.auth_peer);
            self.authenticated = true;
            return Reply::ok(id, json!({"authenticated": true}));
        }
        let (failures, refused, wait) = limiter.failed(self.auth_peer, now);
        let peer = match self.auth_peer {
            AuthPeer::Ip(ip) => ip.to_string(),
            AuthPeer::Connection(_) => "an in-process stream".into(),
        };
        let text = format!(
            "failed authentication on TCP connection {} from {peer}: wrong token ({failures} \
             failure(s) in a row, {refused} attempt(s) refused unchecked since the last); next \
             attempt checked in {} ms",
            self.origin.connection,
            wait.as_millis()
        );
        tracing::warn!("{text}");
        self.shared.controller.record_warning("auth", &text);
        Reply::err(
            id,
            ReplyError::new(
                ErrorCode::AuthFailed,
                format!(
                    "auth.token: token does not match; the next attempt is checked in {} ms",
                    wait.as_millis()
                ),
            ),
        )
    }

    async fn dispatch(&mut self, id: Value, request: Request) -> Reply {
        match request {
            Request::Auth { token } => self.auth(id, &token),
            Request::Status => match serde_json::to_value(&*self.status.borrow()) {
                Ok(mut v) => {
                    if let (Value::Object(map), Ok(health)) =
                        (&mut v, serde_json::to_value(self.recording_health()))
                    {
                        map.insert("recording".into(), health);
                    }
                    Reply::ok(id, v)
                }
                Err(e) => Reply::err(
                    id,
                    ReplyError::internal(format!("status not encodable: {e}")),
                ),
            },
            Request::AckRecording => {
                let failed = self.shared.controller.recording_failure().is_some();
                if failed {
                    self.shared
                        .recording_acknowledged
                        .store(true, Ordering::Relaxed);
                    tracing::warn!(
                        connection = self.origin.connection,
                        "the operator acknowledged the failed recording"
                    );
                }
                Reply::ok(
                    id,
                    json!({"recording_failed": failed, "acknowledged": failed}),
                )
            }
            Request::Subscribe { rate_hz } => {
                let mut interval = tokio::time::interval(Duration::from_secs_f64(1.0 / rate_hz));
                interval.set_missed_tick_behavior(MissedTickBehavior::Delay);
                self.subscription = Some(interval);
                Reply::ok(id, json!({"rate_hz": rate_hz}))
            }
            Request::Unsubscribe => {
                self.subscription = None;
                Reply::ok(id, json!({}))
            }
            Request::Command(command) => {
                let is_jog = matches!(command, Command::Jog(_));
                // Any other motion command that succeeds replaces or ends this connection's jog.
                let ends_jog = matches!(
                    command,
                    Command::Stop
                        | Command::Estop
                        | Command::Disable
                        | Command::Home
                        | Command::MoveTip(_)
                        | Command::MoveJoints(_)
                );
                match self.shared.controller.execute(self.origin, command).await {
                    Ok(outcome) => {
                        if is_jog {
                            self.jog_deadline = Some(Instant::now() + self.shared.jog_timeout);
                        } else if ends_jog {
                            self.jog_deadline = None;
                        }
                        match serde_json::to_value(&outcome) {
                            Ok(v) => Reply::ok(id, v),
                            Err(e) => Reply::err(
                                id,
                                ReplyError::internal(format!("result not encodable: {e}")),
                            ),
                        }
                    }
                    Err(error) => Reply::err(id, error),
                }
            }
        }
    }

    /// Tells the controller to stop this connection's jog and forgets the deadline.
    async fn stop_jog(&mut self, reason: JogStopReason) {
        self.jog_deadline = None;
        send_stop_jog(&*self.shared.controller, self.origin, reason).await;
        self.jog_stop_notice = Some(reason);
    }

    /// The recording's health for `status` and `state`.
    fn recording_health(&self) -> RecordingHealth {
        let error = self.shared.controller.recording_failure();
        RecordingHealth {
            enabled: self.shared.controller.recording_enabled(),
            ok: error.is_none(),
            acknowledged: error.is_some()
                && self.shared.recording_acknowledged.load(Ordering::Relaxed),
            error,
        }
    }

    /// The warning every reply carries while the recording has failed and nobody acknowledged.
    fn reply_warning(&self) -> Option<String> {
        let error = self.shared.controller.recording_failure()?;
        if self.shared.recording_acknowledged.load(Ordering::Relaxed) {
            return None;
        }
        Some(format!(
            "the recording has failed ({error}): the rest of this run is not recorded; send \
             ack_recording (`cannula ctl ack-recording`) once you have seen this"
        ))
    }

    async fn reply(&mut self, mut reply: Reply, request_text: Cow<'_, str>) -> std::io::Result<()> {
        reply.warning = self.reply_warning();
        let line = reply.to_line();
        let reply_text = std::str::from_utf8(&line[..line.len() - 1]).unwrap_or("");
        self.shared.controller.record_exchange(&Exchange {
            origin: self.origin,
            request: &request_text,
            reply: &bounded_text(reply_text.as_bytes()),
        });
        self.write(&line).await
    }

    /// Sends `reply` but records only its outcome and error code: its id and message may echo
    /// the token (an id or an unknown field name made of it).
    async fn reply_redacted(
        &mut self,
        mut reply: Reply,
        request_text: Cow<'_, str>,
    ) -> std::io::Result<()> {
        reply.warning = self.reply_warning();
        let line = reply.to_line();
        let recorded = json!({
            "ok": reply.ok,
            "error": reply.error.as_ref().map(|e| json!({"code": e.code})),
        })
        .to_string();
        self.shared.controller.record_exchange(&Exchange {
            origin: self.origin,
            request: &request_text,
            reply: &recorded,
        });
        self.write(&line).await
    }

    async fn send_state(&mut self) -> std::io::Result<()> {
        let recording = self.recording_health();
        if let (false, Some(error)) = (self.recording_failure_announced, &recording.error) {
            self.recording_failure_announced = true;
            let event = json!({"event": "recording_failed", "error": error});
            self.send_event(&event).await?;
        }
        let encoded = serde_json::to_vec(&StateEvent {
            event: "state",
            state: &self.status.borrow(),
            recording,
        });
        match encoded {
            Ok(mut line) => {
                line.push(b'\n');
                self.write(&line).await
            }
            Err(e) => {
                tracing::error!(error = %e, "state not encodable");
                Ok(())
            }
        }
    }

    async fn send_event(&mut self, event: &Value) -> std::io::Result<()> {
        let mut line = event.to_string().into_bytes();
        line.push(b'\n');
        self.write(&line).await
    }

    /// Writes one line; a jog deadline that passes while the client is slow to read is still
    /// honoured, and a write that stalls for [`WRITE_TIMEOUT`] fails.
    async fn write(&mut self, line: &[u8]) -> std::io::Result<()> {
        let write = tokio::time::timeout(WRITE_TIMEOUT, self.writer.write_all(line));
        tokio::pin!(write);
        loop {
            let deadline = self.jog_deadline;
            tokio::select! {
                result = &mut write => {
                    return match result {
                        Ok(r) => r,
                        Err(_) => Err(std::io::Error::new(std::io::ErrorKind::TimedOut, "client does not read")),
                    };
                }
                _ = sleep_until_opt(deadline), if deadline.is_some() => {
                    // Not self.stop_jog(): the pending write still borrows self.writer.
                    let reason = JogStopReason::DeadmanTimeout;
                    self.jog_deadline = None;
                    send_stop_jog(&*self.shared.controller, self.origin, reason).await;
                    self.jog_stop_notice = Some(reason);
                }
            }
        }
    }
}

async fn send_stop_jog<C: Controller>(controller: &C, origin: Origin, reason: JogStopReason) {
    tracing::info!(connection = origin.connection, ?reason, "stopping jog");
    if let Err(error) = controller
        .execute(origin, Command::StopJog { reason })
        .await
    {
        tracing::warn!(connection = origin.connection, %error, "controller refused stop_jog");
    }
}

/// The requests a reserved slot serves: the stop path and what it needs.
fn stop_path(request: &Request) -> bool {
    matches!(
        request,
        Request::Status
            | Request::Auth { .. }
            | Request::AckRecording
            | Request::Command(Command::Stop | Command::Estop)
    )
}

/// Whether a request line must not be recorded as it is: it holds the token, or it may be an
/// `auth` command or carry a token field, parsed or not. Checked on the raw bytes and, when the
/// line is JSON, on every decoded key and string (an escape such as `\u0061uth` hides nothing);
/// a line that is not JSON but has `\u` escapes is redacted since they could hide either.
fn must_redact(line: &[u8], token: Option<&Token>) -> bool {
    fn suspicious(bytes: &[u8], token: Option<&Token>) -> bool {
        contains_ignore_case(bytes, b"auth")
            || contains_ignore_case(bytes, b"token")
            || token.is_some_and(|t| t.found_in(bytes))
    }
    fn any_string(v: &Value, f: &dyn Fn(&str) -> bool) -> bool {
        match v {
            Value::String(s) => f(s),
            Value::Array(a) => a.iter().any(|v| any_string(v, f)),
            Value::Object(m) => m.iter().any(|(k, v)| f(k) || any_string(v, f)),
            _ => false,
        }
    }
    if suspicious(line, token) {
        return true;
    }
    if !contains_ignore_case(line, b"\\u") {
        return false;
    }
    match serde_json::from_slice::<Value>(line) {
        Ok(v) => any_string(&v, &|s| suspicious(s.as_bytes(), token)),
        Err(_) => true,
    }
}

fn contains_ignore_case(haystack: &[u8], needle: &[u8]) -> bool {
    haystack
        .windows(needle.len())
        .any(|w| w.eq_ignore_ascii_case(needle))
}

/// The text of a request or reply as recorded: as it is when short, else
/// `{"truncated": first RECORDED_LINE_BYTES bytes, "bytes": length}`.
fn bounded_text(bytes: &[u8]) -> Cow<'_, str> {
    if bytes.len() <= RECORDED_LINE_BYTES {
        return String::from_utf8_lossy(bytes);
    }
    let head = String::from_utf8_lossy(&bytes[..RECORDED_LINE_BYTES]);
    Cow::Owned(json!({"truncated": head, "bytes": bytes.len()}).to_string())
}

async fn sleep_until_opt(deadline: Option<Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}

async fn tick(interval: &mut Option<Interval>) {
    match interval {
        Some(i) => {
            i.tick().await;
        }
        None => std::future::pending().await,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SECRET: &str = "s3cret-token-of-some-length";

    #[test]
    fn redacts_auth_lines_and_the_token_parsed_or_not() {
        let token = Token::new(SECRET);
        let t = Some(&token);
        let redacted = [
            format!(r#"{{"id":1,"cmd":"auth","token":"{SECRET}","extra":1}}"#),
            format!(r#"{{"cmd":"auth","token":"{SECRET}"}}"#),
            format!(r#"{{"id":3,"cmd":"auth","token":"{}"#, &SECRET[..5]),
            r#"{"id":4,"cmd":"AUTH"}"#.to_string(),
            r#"{"id":5,"cmd":"\u0061uth","t\u006fken":"x"}"#.to_string(),
            r#"{"id":6,"cmd":"\u0061u"#.to_string(),
            format!(r#"{{"id":7,"cmd":"mark","text":"{SECRET}"}}"#),
            format!("garbage {SECRET} garbage"),
            r#"{"id":9,"cmd":"mark","text":"\u0073\u0033cret-token-of-some-length"}"#.to_string(),
        ];
        for line in &redacted {
            assert!(must_redact(line.as_bytes(), t), "{line}");
        }
        let kept = [
            r#"{"id":1,"cmd":"status"}"#,
            r#"{"id":2,"cmd":"mark","text":"\u00e9t\u00e9"}"#,
            "not json at all",
            "",
        ];
        for line in kept {
            assert!(!must_redact(line.as_bytes(), t), "{line}");
        }
        assert!(!must_redact(b"{\"id\":1,\"cmd\":\"status\"}", None));
        assert!(must_redact(b"{\"id\":1,\"cmd\":\"auth\"}", None));
    }

    #[test]
    fn recorded_text_is_bounded() {
        assert_eq!(bounded_text(b"short"), "short");
        let exact = vec![b'a'; RECORDED_LINE_BYTES];
        assert_eq!(bounded_text(&exact).len(), RECORDED_LINE_BYTES);
        let long = vec![b'b'; 100_000];
        let v: Value = serde_json::from_str(&bounded_text(&long)).unwrap();
        assert_eq!(v["bytes"], 100_000);
        assert_eq!(v["truncated"].as_str().unwrap().len(), RECORDED_LINE_BYTES);
        // A cut through a multi-byte character stays valid text.
        let mut utf8 = vec![b'x'; RECORDED_LINE_BYTES - 1];
        utf8.extend("ééé".as_bytes());
        let v: Value = serde_json::from_str(&bounded_text(&utf8)).unwrap();
        assert!(v["truncated"].is_string());
    }

    #[test]
    fn bad_line_budget_allows_the_burst_then_the_rate() {
        let t0 = Instant::now();
        let mut b = BadLineBudget::new(t0);
        // The 20th line of a burst is still handled, and pauses reading after it.
        let mut handled = 1;
        while b.spend(t0).is_none() {
            handled += 1;
        }
        assert_eq!(handled as f64, BAD_LINE_BURST);
        // Throttled until one full line of budget is back.
        let until = b.spend(t0).unwrap();
        assert!(until > t0 && until <= t0 + Duration::from_secs_f64(3.0 / BAD_LINES_PER_S));
        // Over 10 s of steady flooding, about the rate gets through.
        let mut t = t0 + Duration::from_secs(1);
        let mut spent = 0;
        let end = t + Duration::from_secs(10);
        while t < end {
            spent += 1;
            t = b.spend(t).unwrap_or(t);
        }
        assert!((95..=125).contains(&spent), "{spent}");
    }
}
