//! The operator interface: JSON lines over a Unix socket and, optionally, loopback TCP.
//!
//! The server validates requests and hands [`Command`]s to a [`Controller`] (the control loop's
//! async-side handle); it reads state from the controller's `watch` channel. It owns the
//! per-connection concerns: authentication, subscriptions, and the jog deadman.
//!
//! # Protocol
//! One JSON object per line (`\n`, an optional `\r` before it is ignored), UTF-8, at most
//! `server.max_line_bytes` (default 64 KiB). Every request carries an `id` (string, number or
//! boolean), echoed in its reply:
//!
//! ```text
//! -> {"id":1,"cmd":"move_tip","position_mm":[5,0,120],"speed_mm_s":10}
//! <- {"id":1,"ok":true,"result":{"motion_id":4}}
//! -> {"id":2,"cmd":"move_tip","position_mm":[5,0]}
//! <- {"id":2,"ok":false,"error":{"code":"bad_field","message":"move_tip.position_mm: expected an array of 3 numbers, got 2"}}
//! ```
//!
//! A line that cannot be read at all (not UTF-8, not JSON, too long, no id) gets a reply with
//! `"id":null`. The connection stays usable after every error. Error codes: see [`ErrorCode`]
//! (`bad_utf8`, `bad_json`, `line_too_long`, `missing_id`, `bad_id`, `missing_cmd`,
//! `unknown_command`, `missing_field`, `bad_field`, `unknown_field`, `auth_required`,
//! `auth_failed`, `refused`, `invalid_state`, `fault`, `busy`, `internal`).
//!
//! | `cmd` | fields | `result` |
//! |---|---|---|
//! | `auth` | `token` (TCP only; on Unix always ok) | `{"authenticated":true}` |
//! | `status` | | the [`StatusSnapshot`] |
//! | `enable`, `disable`, `stop`, `estop`, `reset_fault` | | `{}` |
//! | `home` | | `{"motion_id":n}` |
//! | `move_tip` | `position_mm` [3]; optional `direction` [3] (unit), `roll_rad`, `speed_mm_s` (>0) | `{"motion_id":n}` |
//! | `move_joints` | `beta_mm` [n], `alpha_rad` [n]; optional `duration_s` (>0) | `{"motion_id":n}` |
//! | `jog` | `tip_velocity_mm_s` [3], or `beta_mm_s` [n] and `alpha_rad_s` [n] | `{"motion_id":n}` |
//! | `subscribe` | optional `rate_hz` (default 10, at most `server.max_subscribe_hz`) | `{"rate_hz":r}` |
//! | `unsubscribe` | | `{}` |
//! | `mark` | `text` (non-empty) | `{}` |
//! | `ack_recording` | | `{"recording_failed":b,"acknowledged":b}` |
//!
//! `n` is the number of tubes, innermost first. Unknown fields are refused. Numbers must be
//! finite. What a controller command returns besides these (e.g. `refused` with the reason) is
//! the controller's.
//!
//! Events (no `id`, an `event` key) are interleaved with replies on the same connection:
//! - `{"event":"state", ...the StatusSnapshot fields...}` at the subscribed rate, the first one
//!   right after the `subscribe` reply;
//! - `{"event":"jog_stopped","reason":"deadman_timeout"}` when a jog was not renewed in time;
//! - `{"event":"shutdown"}` just before the server closes the connection;
//! - `{"event":"idle_timeout","idle_timeout_ms":n}` before it closes a connection that sent no
//!   complete line for `server.idle_timeout_ms` (not while subscribed or jogging);
//! - `{"event":"recording_failed","error":".."}` once, to a subscriber, when the recorder fails.
//!
//! **Connection slots**: `server.max_connections` take any command; beyond them
//! `server.reserved_connections` more take only `stop`, `estop`, `status`, `auth` and
//! `ack_recording` (others: `busy`) and close after [`RESERVED_IDLE_TIMEOUT_MS`] idle; beyond
//! both a client gets one `busy` line (naming SIGUSR1, the estop that needs no connection).
//!
//! **Recording failure**: while the recorder has failed and nobody sent `ack_recording`, every
//! reply carries a top-level `"warning"`; `status` and `state` carry
//! `"recording":{"enabled","ok","error","acknowledged"}` always.
//!
//! **Limits**: bad lines per connection: [`BAD_LINE_BURST`], then [`BAD_LINES_PER_S`] (reading
//! pauses beyond it). Recorded request and reply texts: at most [`RECORDED_LINE_BYTES`]; a line
//! holding the token or an `auth` command (parsed or not) is recorded redacted.
//!
//! **Jog deadman**: a `jog` must be renewed (sent again, with the same or new velocities) within
//! `server.jog_timeout_ms` (200 ms) of the previous one, or the server sends
//! [`Command::StopJog`] to the controller. The same happens when the client disconnects (or its
//! writes stall) mid-jog, and at shutdown. A successful `stop`, `estop`, `disable`, `home`,
//! `move_tip` or `move_joints` ends the connection's jog bookkeeping.
//!
//! **TCP**: loopback only; every request before a successful `auth` gets `auth_required`, a
//! wrong token `auth_failed` (and the connection is unauthenticated again); both keep the
//! connection open. The token is compared in constant time. After the n-th failure in a row from
//! a peer address, its next attempt is checked only [`AUTH_BACKOFF_START`] x 2^(n-1) later (at
//! most [`AUTH_BACKOFF_MAX`]); each checked failure is recorded as a warning event.
//!
//! **Status** (`status` result and `state` events): `cycle`, `time_s`, `mode` (`disabled`,
//! `hold`, `homing`, `move_tip`, `move_joints`, `jog`, `fault`), `enabled`, `homed`, `motion`
//! (`{id, kind, progress, stopping}` or null; `stopping` while a stopped motion decelerates), `last_motion` (`{id, kind, outcome: completed | stopped |
//! faulted | refused, message}` or null), `fault` (cause or null), `tip` and `target_tip`
//! (`{position_mm, direction, roll_rad}` or null), `joints` (`{beta_mm, alpha_rad}`). A client
//! waits for motion `k` by watching for `last_motion.id == k`.
//!
//! # Use
//! ```no_run
//! # async fn demo<C: cannula::server::Controller>(controller: std::sync::Arc<C>) -> Result<(), cannula::server::ServerError> {
//! let config = cannula::server::ServerConfig::with_socket("/run/cannula/cannula.sock");
//! let server = cannula::server::Server::bind(&config, controller).await?;
//! server.run(async { let _ = tokio::signal::ctrl_c().await; }).await;
//! # Ok(()) }
//! ```

mod auth;
mod config;
mod connection;
mod controller;
mod line;
mod listener;
mod protocol;
pub mod testing;

use std::net::SocketAddr;
use std::path::PathBuf;

pub use auth::{Token, AUTH_BACKOFF_MAX, AUTH_BACKOFF_START, MIN_TOKEN_BYTES};
pub use config::{ServerConfig, DEFAULT_SOCKET_PATH, RESERVED_IDLE_TIMEOUT_MS};
pub use connection::{BAD_LINES_PER_S, BAD_LINE_BURST, RECORDED_LINE_BYTES};
pub use controller::{
    ActiveMotion, Controller, Exchange, FinishedMotion, Joints, Origin, StatusSnapshot, TipPose,
    Transport,
};
// The loop's vocabulary, defined in `control`: re-exported because it is this interface's too.
pub use crate::control::vocabulary::{
    Command, Jog, JogStopReason, Mode, MotionKind, MotionOutcome, MoveJoints, MoveTip, Outcome,
};
pub use line::{LineEvent, LineReader};
pub use listener::{serve_stream, Server};
pub use protocol::{
    parse_request, ErrorCode, ParseFailure, ParseLimits, Reply, ReplyError, Request, COMMAND_NAMES,
    DEFAULT_SUBSCRIBE_HZ,
};

/// Errors setting up the operator interface (runtime problems of one request are
/// [`ReplyError`]s sent to the client instead).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServerError {
    /// A `[server]` key breaks a rule.
    #[error("{key}: {reason}")]
    Config {
        /// The TOML key, e.g. `server.tcp_listen`.
        key: &'static str,
        /// The rule broken.
        reason: String,
    },
    /// The token file cannot be used.
    #[error("server.token_file {}: {reason}", path.display())]
    TokenFile {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// Another process is serving on the socket.
    #[error("server.socket_path {}: another daemon is listening on this socket", path.display())]
    SocketInUse {
        /// The socket path.
        path: PathBuf,
    },
    /// The socket path exists and is not a socket; it is left alone.
    #[error("server.socket_path {}: exists and is not a socket (refusing to replace it)", path.display())]
    NotASocket {
        /// The path.
        path: PathBuf,
    },
    /// Creating the Unix socket failed.
    #[error("server.socket_path {}: cannot create the socket: {source}", path.display())]
    UnixBind {
        /// The socket path.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// Binding the TCP port failed.
    #[error("server.tcp_listen {addr}: cannot listen: {source}")]
    TcpBind {
        /// The address.
        addr: SocketAddr,
        /// The OS error.
        source: std::io::Error,
    },
}
