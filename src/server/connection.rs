//! One client connection: reads request lines, replies, streams `state` events, and keeps the
//! jog deadman. Everything a connection owns (subscription, jog, authentication) ends with it.

use std::sync::Arc;
use std::time::Duration;

use serde::Serialize;
use serde_json::{json, Value};
use tokio::io::{AsyncRead, AsyncWrite, AsyncWriteExt};
use tokio::sync::watch;
use tokio::time::{Instant, Interval, MissedTickBehavior};

use super::auth::Token;
use super::controller::{
    Command, Controller, Exchange, JogStopReason, Origin, StatusSnapshot, Transport,
};
use super::line::{LineEvent, LineReader};
use super::protocol::{parse_request, ErrorCode, ParseLimits, Reply, ReplyError, Request};

/// A write that makes no progress for this long (client not reading) ends the connection.
const WRITE_TIMEOUT: Duration = Duration::from_secs(5);

/// What every connection of one server shares.
pub(crate) struct Shared<C> {
    pub controller: Arc<C>,
    pub limits: ParseLimits,
    pub max_line_bytes: usize,
    pub jog_timeout: Duration,
    pub token: Option<Token>,
}

/// Why the read loop ended.
enum End {
    Closed,
    Shutdown,
}

/// A state event on the wire: `{"event":"state", ...snapshot fields}`.
#[derive(Serialize)]
struct StateEvent<'a> {
    event: &'static str,
    #[serde(flatten)]
    state: &'a StatusSnapshot,
}

/// Serves one connection until the client leaves or the server shuts down.
pub(crate) async fn serve<C, S>(
    shared: Arc<Shared<C>>,
    stream: S,
    origin: Origin,
    mut shutdown: watch::Receiver<bool>,
) where
    C: Controller,
    S: AsyncRead + AsyncWrite + Send + Unpin,
{
    let (read_half, write_half) = tokio::io::split(stream);
    let mut reader = LineReader::new(read_half, shared.max_line_bytes);
    let mut session = Session {
        status: shared.controller.subscribe(),
        authenticated: origin.transport == Transport::Unix,
        shared: &shared,
        writer: write_half,
        origin,
        jog_deadline: None,
        jog_stop_notice: None,
        subscription: None,
    };
    let end = if *shutdown.borrow_and_update() {
        End::Shutdown
    } else {
        session.run(&mut reader, &mut shutdown).await
    };
    if session.jog_deadline.is_some() {
        let reason = match end {
            End::Closed => JogStopReason::Disconnected,
            End::Shutdown => JogStopReason::Shutdown,
        };
        session.stop_jog(reason).await;
    }
    if let End::Shutdown = end {
        // Best effort: tell the client why the connection closes.
        // Bounded, so a client that does not read cannot hold up the daemon's shutdown.
        let notice = json!({"event": "shutdown"});
        let _ = tokio::time::timeout(Duration::from_secs(1), session.send_event(&notice)).await;
    }
    let _ = session.writer.shutdown().await;
    tracing::debug!(connection = origin.connection, "connection closed");
}

struct Session<'a, C, W> {
    shared: &'a Shared<C>,
    writer: W,
    origin: Origin,
    authenticated: bool,
    status: watch::Receiver<StatusSnapshot>,
    /// When the current jog must be renewed by; `None` when this connection is not jogging.
    jog_deadline: Option<Instant>,
    /// A deadman stop that happened during a write and still has to be announced.
    jog_stop_notice: Option<JogStopReason>,
    subscription: Option<Interval>,
}

impl<C: Controller, W: AsyncWrite + Unpin> Session<'_, C, W> {
    async fn run<R: AsyncRead + Unpin>(
        &mut self,
        reader: &mut LineReader<R>,
        shutdown: &mut watch::Receiver<bool>,
    ) -> End {
        loop {
            let deadline = self.jog_deadline;
            let step = tokio::select! {
                _ = shutdown.changed() => return End::Shutdown,
                event = reader.next_line() => match event {
                    Ok(Some(LineEvent::Line(line))) => self.handle_line(&line).await,
                    Ok(Some(LineEvent::TooLong { limit })) => {
                        let error = ReplyError::new(
                            ErrorCode::LineTooLong,
                            format!("request line longer than {limit} bytes (server.max_line_bytes); skipped up to the next newline"),
                        );
                        self.reply(Reply::err(Value::Null, error), "").await
                    }
                    Ok(None) => return End::Closed,
                    Err(e) => {
                        tracing::debug!(connection = self.origin.connection, error = %e, "read failed");
                        return End::Closed;
                    }
                },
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
        // The recording must never hold the token.
        let request_text = match &parsed {
            Ok((id, Request::Auth { .. })) => {
                json!({"id": id, "cmd": "auth", "token": "<redacted>"})
                    .to_string()
                    .into()
            }
            _ => String::from_utf8_lossy(line),
        };
        let reply = match parsed {
            Err(failure) => Reply::err(failure.id, failure.error),
            Ok((id, request)) if !self.authenticated && !matches!(request, Request::Auth { .. }) => Reply::err(
                id,
                ReplyError::new(
                    ErrorCode::AuthRequired,
                    "this connection must authenticate first: {\"id\":..,\"cmd\":\"auth\",\"token\":\"...\"}",
                ),
            ),
            Ok((id, request)) => self.dispatch(id, request).await,
        };
        self.reply(reply, &request_text).await
    }

    fn auth(&mut self, id: Value, token: &str) -> Reply {
        match (&self.shared.token, self.origin.transport) {
            (_, Transport::Unix) => Reply::ok(id, json!({"authenticated": true})),
            (Some(expected), Transport::Tcp) if expected.matches(token.as_bytes()) => {
                self.authenticated = true;
                Reply::ok(id, json!({"authenticated": true}))
            }
            _ => {
                self.authenticated = false;
                tracing::warn!(
                    connection = self.origin.connection,
                    "TCP client sent a wrong token"
                );
                Reply::err(
                    id,
                    ReplyError::new(ErrorCode::AuthFailed, "auth.token: token does not match"),
                )
            }
        }
    }

    async fn dispatch(&mut self, id: Value, request: Request) -> Reply {
        match request {
            Request::Auth { token } => self.auth(id, &token),
            Request::Status => match serde_json::to_value(&*self.status.borrow()) {
                Ok(v) => Reply::ok(id, v),
                Err(e) => Reply::err(
                    id,
                    ReplyError::internal(format!("status not encodable: {e}")),
                ),
            },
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

    async fn reply(&mut self, reply: Reply, request_text: &str) -> std::io::Result<()> {
        let line = reply.to_line();
        let reply_text = std::str::from_utf8(&line[..line.len() - 1]).unwrap_or("");
        self.shared.controller.record_exchange(&Exchange {
            origin: self.origin,
            request: request_text,
            reply: reply_text,
        });
        self.write(&line).await
    }

    async fn send_state(&mut self) -> std::io::Result<()> {
        let encoded = serde_json::to_vec(&StateEvent {
            event: "state",
            state: &self.status.borrow(),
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
