//! `[server]` section of the daemon configuration: where the operator interface listens and
//! the limits it enforces. Validation errors name the TOML key and the rule broken.

use std::net::SocketAddr;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::ServerError;

/// Operator interface settings (`[server]` in the top-level configuration).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServerConfig {
    /// Path of the Unix socket (JSON lines); always enabled.
    #[serde(default = "default_socket_path")]
    pub socket_path: PathBuf,
    /// Permission bits of the socket file (e.g. `0o660` in TOML). Never world-accessible.
    #[serde(default = "default_socket_mode")]
    pub socket_mode: u32,
    /// Optional TCP listener, `"127.0.0.1:7070"` or `"[::1]:7070"`; loopback only.
    #[serde(default)]
    pub tcp_listen: Option<String>,
    /// File holding the token a TCP client must send with `auth` (required with `tcp_listen`).
    #[serde(default)]
    pub token_file: Option<PathBuf>,
    /// Longest accepted request line in bytes (without the newline).
    #[serde(default = "default_max_line_bytes")]
    pub max_line_bytes: usize,
    /// Deadman: a jog not renewed within this many milliseconds is stopped.
    #[serde(default = "default_jog_timeout_ms")]
    pub jog_timeout_ms: u64,
    /// Highest `subscribe.rate_hz` a client may ask for.
    #[serde(default = "default_max_subscribe_hz")]
    pub max_subscribe_hz: f64,
    /// Simultaneous connections over both transports with the full command set.
    #[serde(default = "default_max_connections")]
    pub max_connections: usize,
    /// Connections accepted beyond `max_connections` for `stop`, `estop`, `status`, `auth` and
    /// `ack_recording` only, closed after [`RESERVED_IDLE_TIMEOUT_MS`] without a request, so
    /// that idle clients holding every general slot cannot lock out a stop. Further clients get
    /// a `busy` error.
    #[serde(default = "default_reserved_connections")]
    pub reserved_connections: usize,
    /// A connection that sends no complete request line for this long is closed (after an
    /// `{"event":"idle_timeout"}`); subscribed and jogging connections are exempt.
    #[serde(default = "default_idle_timeout_ms")]
    pub idle_timeout_ms: u64,
}

/// Idle time after which a connection in a reserved slot is closed, milliseconds.
pub const RESERVED_IDLE_TIMEOUT_MS: u64 = 2_000;
/// Accepted range of `server.idle_timeout_ms` (1 s to 24 h).
pub const IDLE_TIMEOUT_RANGE_MS: std::ops::RangeInclusive<u64> = 1_000..=86_400_000;
/// Accepted range of `server.reserved_connections`.
pub const RESERVED_CONNECTIONS_RANGE: std::ops::RangeInclusive<usize> = 1..=64;
/// Accepted range of `server.max_connections`.
pub const MAX_CONNECTIONS_RANGE: std::ops::RangeInclusive<usize> = 1..=1024;

/// Default Unix socket path, shared with `cannula ctl`.
pub const DEFAULT_SOCKET_PATH: &str = "/run/cannula/cannula.sock";

fn default_socket_path() -> PathBuf {
    PathBuf::from(DEFAULT_SOCKET_PATH)
}
fn default_socket_mode() -> u32 {
    0o660
}
fn default_max_line_bytes() -> usize {
    64 * 1024
}
fn default_jog_timeout_ms() -> u64 {
    200
}
fn default_max_subscribe_hz() -> f64 {
    100.0
}
fn default_max_connections() -> usize {
    16
}
fn default_reserved_connections() -> usize {
    4
}
fn default_idle_timeout_ms() -> u64 {
    60_000
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            socket_path: default_socket_path(),
            socket_mode: default_socket_mode(),
            tcp_listen: None,
            token_file: None,
            max_line_bytes: default_max_line_bytes(),
            jog_timeout_ms: default_jog_timeout_ms(),
            max_subscribe_hz: default_max_subscribe_hz(),
            max_connections: default_max_connections(),
            reserved_connections: default_reserved_connections(),
            idle_timeout_ms: default_idle_timeout_ms(),
        }
    }
}

impl ServerConfig {
    /// A configuration with defaults and the given socket path (handy for tests and tools).
    pub fn with_socket(socket_path: impl Into<PathBuf>) -> Self {
        ServerConfig {
            socket_path: socket_path.into(),
            ..ServerConfig::default()
        }
    }

    /// Checks every key; the error names the first key that breaks a rule.
    pub fn validate(&self) -> Result<(), ServerError> {
        let bad = |key: &'static str, reason: String| Err(ServerError::Config { key, reason });
        if self.socket_path.as_os_str().is_empty() {
            return bad("server.socket_path", "must not be empty".into());
        }
        if self.socket_mode > 0o777 {
            return bad(
                "server.socket_mode",
                format!(
                    "{:#o} is not a permission mode (at most 0o777)",
                    self.socket_mode
                ),
            );
        }
        if self.socket_mode & 0o007 != 0 {
            return bad(
                "server.socket_mode",
                format!(
                    "{:#o} gives other users access to the robot; use at most 0o770",
                    self.socket_mode
                ),
            );
        }
        if self.socket_mode & 0o600 != 0o600 {
            return bad(
                "server.socket_mode",
                format!("{:#o} must let the owner read and write", self.socket_mode),
            );
        }
        if let Some(addr) = &self.tcp_listen {
            self.tcp_addr_of(addr)?;
            if self.token_file.is_none() {
                return bad(
                    "server.token_file",
                    "is required when server.tcp_listen is set".into(),
                );
            }
        }
        if !(256..=16 * 1024 * 1024).contains(&self.max_line_bytes) {
            return bad(
                "server.max_line_bytes",
                format!("{} is outside 256..=16777216", self.max_line_bytes),
            );
        }
        if !(20..=2000).contains(&self.jog_timeout_ms) {
            return bad(
                "server.jog_timeout_ms",
                format!("{} is outside 20..=2000", self.jog_timeout_ms),
            );
        }
        if !(self.max_subscribe_hz.is_finite()
            && self.max_subscribe_hz > 0.0
            && self.max_subscribe_hz <= 1000.0)
        {
            return bad(
                "server.max_subscribe_hz",
                format!("{} is outside (0, 1000]", self.max_subscribe_hz),
            );
        }
        if !MAX_CONNECTIONS_RANGE.contains(&self.max_connections) {
            return bad(
                "server.max_connections",
                format!("{} is outside 1..=1024", self.max_connections),
            );
        }
        if !RESERVED_CONNECTIONS_RANGE.contains(&self.reserved_connections) {
            return bad(
                "server.reserved_connections",
                format!(
                    "{} is outside 1..=64 (at least one slot stays free for stop and estop)",
                    self.reserved_connections
                ),
            );
        }
        if !IDLE_TIMEOUT_RANGE_MS.contains(&self.idle_timeout_ms) {
            return bad(
                "server.idle_timeout_ms",
                format!(
                    "{} is outside 1000..=86400000 (1 s to 24 h)",
                    self.idle_timeout_ms
                ),
            );
        }
        Ok(())
    }

    /// The parsed TCP address, if TCP is configured (validated: loopback only).
    pub fn tcp_addr(&self) -> Result<Option<SocketAddr>, ServerError> {
        self.tcp_listen
            .as_deref()
            .map(|a| self.tcp_addr_of(a))
            .transpose()
    }

    fn tcp_addr_of(&self, addr: &str) -> Result<SocketAddr, ServerError> {
        let parsed: SocketAddr = addr.parse().map_err(|_| ServerError::Config {
            key: "server.tcp_listen",
            reason: format!("{addr:?} is not an IP address and port such as \"127.0.0.1:7070\""),
        })?;
        if !parsed.ip().is_loopback() {
            return Err(ServerError::Config {
                key: "server.tcp_listen",
                reason: format!(
                    "{parsed} is not a loopback address; the operator interface only listens on \
                     127.0.0.0/8 or ::1 (use an SSH tunnel for remote access)"
                ),
            });
        }
        Ok(parsed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key_of(result: Result<(), ServerError>) -> &'static str {
        match result {
            Err(ServerError::Config { key, .. }) => key,
            other => panic!("expected a config error, got {other:?}"),
        }
    }

    #[test]
    fn defaults_validate() {
        ServerConfig::default().validate().unwrap();
        assert_eq!(ServerConfig::default().socket_mode, 0o660);
        assert_eq!(ServerConfig::default().max_line_bytes, 65536);
    }

    #[test]
    fn parses_toml_with_octal_mode_and_rejects_unknown_keys() {
        let c: ServerConfig = toml::from_str(
            "socket_path = \"/tmp/x.sock\"\nsocket_mode = 0o640\ntcp_listen = \"127.0.0.1:7070\"\ntoken_file = \"/etc/cannula/token\"\n",
        )
        .unwrap();
        assert_eq!(c.socket_mode, 0o640);
        c.validate().unwrap();
        let err = toml::from_str::<ServerConfig>("socket_pth = \"/tmp/x\"\n").unwrap_err();
        assert!(err.to_string().contains("socket_pth"), "{err}");
    }

    #[test]
    fn rejects_non_loopback_tcp_naming_the_key() {
        let c = ServerConfig {
            tcp_listen: Some("0.0.0.0:7070".into()),
            token_file: Some("/t".into()),
            ..ServerConfig::default()
        };
        assert_eq!(key_of(c.validate()), "server.tcp_listen");
        let c = ServerConfig {
            tcp_listen: Some("[::1]:7070".into()),
            token_file: Some("/t".into()),
            ..ServerConfig::default()
        };
        c.validate().unwrap();
    }

    #[test]
    fn tcp_needs_a_token_file() {
        let c = ServerConfig {
            tcp_listen: Some("127.0.0.1:0".into()),
            ..ServerConfig::default()
        };
        assert_eq!(key_of(c.validate()), "server.token_file");
    }

    #[test]
    fn rejects_world_access_and_bad_limits() {
        let mode = |m| ServerConfig {
            socket_mode: m,
            ..ServerConfig::default()
        };
        assert_eq!(key_of(mode(0o666).validate()), "server.socket_mode");
        assert_eq!(key_of(mode(0o1660).validate()), "server.socket_mode");
        assert_eq!(key_of(mode(0o060).validate()), "server.socket_mode");
        let c = ServerConfig {
            max_line_bytes: 10,
            ..ServerConfig::default()
        };
        assert_eq!(key_of(c.validate()), "server.max_line_bytes");
        let c = ServerConfig {
            jog_timeout_ms: 0,
            ..ServerConfig::default()
        };
        assert_eq!(key_of(c.validate()), "server.jog_timeout_ms");
    }

    #[test]
    fn connection_limits_and_idle_timeout_have_named_ranges() {
        for (idle, ok) in [
            (0, false),
            (999, false),
            (1_000, true),
            (86_400_000, true),
            (86_400_001, false),
            (u64::MAX, false),
        ] {
            let c = ServerConfig {
                idle_timeout_ms: idle,
                ..ServerConfig::default()
            };
            match c.validate() {
                Ok(()) => assert!(ok, "{idle} accepted"),
                Err(ServerError::Config { key, reason }) => {
                    assert!(!ok, "{idle} refused: {reason}");
                    assert_eq!(key, "server.idle_timeout_ms");
                    assert!(reason.contains("1000..=86400000"), "{reason}");
                }
                Err(e) => panic!("{e}"),
            }
        }
        for (reserved, ok) in [
            (0, false),
            (1, true),
            (64, true),
            (65, false),
            (usize::MAX, false),
        ] {
            let c = ServerConfig {
                reserved_connections: reserved,
                ..ServerConfig::default()
            };
            assert_eq!(
                c.validate().is_ok(),
                ok,
                "reserved_connections = {reserved}"
            );
            if !ok {
                assert_eq!(key_of(c.validate()), "server.reserved_connections");
            }
        }
        for max in [0, 1025, usize::MAX] {
            let c = ServerConfig {
                max_connections: max,
                ..ServerConfig::default()
            };
            assert_eq!(key_of(c.validate()), "server.max_connections");
        }
        let c: ServerConfig =
            toml::from_str("idle_timeout_ms = 5000\nreserved_connections = 2\n").unwrap();
        assert_eq!((c.idle_timeout_ms, c.reserved_connections), (5000, 2));
        assert!(toml::from_str::<ServerConfig>("idle_timeout_ms = -1\n").is_err());
    }
}
