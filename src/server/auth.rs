//! Token authentication for TCP connections: the token is read once from a file (refused when
//! group or others may read it) and compared in constant time (no early exit on the first
//! differing byte); failed attempts are rate-limited per peer.

use std::collections::HashMap;
use std::net::IpAddr;
use std::path::Path;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use super::ServerError;

/// Shortest token accepted from the token file.
pub const MIN_TOKEN_BYTES: usize = 16;

/// The shared secret a TCP client must present with `auth`.
#[derive(Clone)]
pub struct Token(Vec<u8>);

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Token(<redacted>)")
    }
}

impl Token {
    /// Reads the token file (surrounding whitespace, such as the final newline, is ignored).
    /// A file that group or others may read is refused, like a socket mode that is too open.
    pub fn from_file(path: &Path) -> Result<Token, ServerError> {
        use std::os::unix::fs::PermissionsExt;
        let meta = std::fs::metadata(path).map_err(|source| ServerError::TokenFile {
            path: path.to_path_buf(),
            reason: source.to_string(),
        })?;
        let mode = meta.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            return Err(ServerError::TokenFile {
                path: path.to_path_buf(),
                reason: format!(
                    "mode {mode:#o} lets group or other users read the token; \
                     `chmod 600` it (at most 0o600)"
                ),
            });
        }
        let bytes = std::fs::read(path).map_err(|source| ServerError::TokenFile {
            path: path.to_path_buf(),
            reason: source.to_string(),
        })?;
        let token = bytes.trim_ascii();
        if token.len() < MIN_TOKEN_BYTES {
            return Err(ServerError::TokenFile {
                path: path.to_path_buf(),
                reason: format!(
                    "token is {} bytes long, at least {MIN_TOKEN_BYTES} are required",
                    token.len()
                ),
            });
        }
        Ok(Token(token.to_vec()))
    }

    /// A token from memory (tests, tools).
    pub fn new(token: impl Into<Vec<u8>>) -> Token {
        Token(token.into())
    }

    /// Whether the token occurs anywhere in `bytes` (for redacting what is recorded).
    pub fn found_in(&self, bytes: &[u8]) -> bool {
        !self.0.is_empty() && bytes.windows(self.0.len()).any(|w| w == self.0.as_slice())
    }

    /// Whether `candidate` equals the token; the time taken depends only on the lengths.
    pub fn matches(&self, candidate: &[u8]) -> bool {
        constant_time_eq(&self.0, candidate)
    }
}

/// First wait after a failed `auth`; it doubles with every further failure from the same peer.
pub const AUTH_BACKOFF_START: Duration = Duration::from_millis(250);
/// Longest wait between two accepted `auth` attempts of one peer.
pub const AUTH_BACKOFF_MAX: Duration = Duration::from_secs(5);
/// Peers remembered at once; beyond this the oldest state is forgotten (loopback has few).
const MAX_TRACKED_PEERS: usize = 1024;

/// Who an `auth` attempt comes from: the peer address of a TCP connection (every connection
/// from it shares one budget, so reconnecting does not reset it), else the connection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AuthPeer {
    /// A TCP peer address.
    Ip(IpAddr),
    /// A stream without an address (in-process tests).
    Connection(u64),
}

/// What the limiter says about one attempt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AuthGate {
    /// Check the token.
    Check,
    /// Refuse without looking at the token; the next attempt is accepted after `wait`.
    Wait(Duration),
}

#[derive(Debug, Clone, Copy)]
struct PeerState {
    failures: u32,
    next_allowed: Instant,
    /// Attempts refused by the limiter since the last recorded failure.
    refused: u64,
}

/// Failed-`auth` rate limit: after the n-th consecutive failure of a peer, its next attempt is
/// accepted only [`AUTH_BACKOFF_START`] x 2^(n-1) later (at most [`AUTH_BACKOFF_MAX`]); earlier
/// attempts are refused unchecked. A success clears the peer.
#[derive(Debug, Default)]
pub struct AuthLimiter {
    peers: Mutex<HashMap<AuthPeer, PeerState>>,
}

impl AuthLimiter {
    /// Whether an attempt from `peer` at `now` may be checked; counts a refusal.
    pub fn gate(&self, peer: AuthPeer, now: Instant) -> AuthGate {
        let mut peers = self.peers.lock().unwrap_or_else(|e| e.into_inner());
        match peers.get_mut(&peer) {
            Some(s) if now < s.next_allowed => {
                s.refused += 1;
                AuthGate::Wait(s.next_allowed - now)
            }
            _ => AuthGate::Check,
        }
    }

    /// Records a failed check; returns (consecutive failures, attempts refused unchecked since
    /// the previous failure, wait before the next accepted attempt).
    pub fn failed(&self, peer: AuthPeer, now: Instant) -> (u32, u64, Duration) {
        let mut peers = self.peers.lock().unwrap_or_else(|e| e.into_inner());
        if peers.len() >= MAX_TRACKED_PEERS && !peers.contains_key(&peer) {
            peers.clear();
        }
        let s = peers.entry(peer).or_insert(PeerState {
            failures: 0,
            next_allowed: now,
            refused: 0,
        });
        s.failures = s.failures.saturating_add(1);
        let wait = AUTH_BACKOFF_START
            .saturating_mul(1u32 << (s.failures - 1).min(16))
            .min(AUTH_BACKOFF_MAX);
        s.next_allowed = now + wait;
        let refused = std::mem::take(&mut s.refused);
        (s.failures, refused, wait)
    }

    /// A successful `auth`: the peer starts afresh.
    pub fn succeeded(&self, peer: AuthPeer) {
        self.peers
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(&peer);
    }
}

/// Compares two byte strings touching every byte of the longer one.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let len = a.len().max(b.len());
    let mut diff = u8::from(a.len() != b.len());
    for i in 0..len {
        let x = a.get(i).copied().unwrap_or(0);
        let y = b.get(i).copied().unwrap_or(0);
        diff |= x ^ y;
    }
    // black_box keeps the optimiser from turning the fold back into an early exit.
    std::hint::black_box(diff) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compares_exactly() {
        let t = Token::new("0123456789abcdef");
        assert!(t.matches(b"0123456789abcdef"));
        assert!(!t.matches(b"0123456789abcdeF"));
        assert!(!t.matches(b"0123456789abcde"));
        assert!(!t.matches(b"0123456789abcdef0"));
        assert!(!t.matches(b""));
    }

    #[test]
    fn backoff_doubles_per_peer_and_resets_on_success() {
        let limiter = AuthLimiter::default();
        let peer = AuthPeer::Ip("127.0.0.1".parse().unwrap());
        let other = AuthPeer::Ip("127.0.0.2".parse().unwrap());
        let t0 = Instant::now();
        assert_eq!(limiter.gate(peer, t0), AuthGate::Check);
        assert_eq!(limiter.failed(peer, t0), (1, 0, AUTH_BACKOFF_START));
        assert!(matches!(limiter.gate(peer, t0), AuthGate::Wait(w) if w == AUTH_BACKOFF_START));
        assert!(matches!(
            limiter.gate(peer, t0 + Duration::from_millis(100)),
            AuthGate::Wait(_)
        ));
        // Another peer is not affected.
        assert_eq!(limiter.gate(other, t0), AuthGate::Check);
        let t1 = t0 + AUTH_BACKOFF_START;
        assert_eq!(limiter.gate(peer, t1), AuthGate::Check);
        assert_eq!(limiter.failed(peer, t1), (2, 2, AUTH_BACKOFF_START * 2));
        let mut t = t1;
        for _ in 0..40 {
            t += AUTH_BACKOFF_MAX;
            let (_, _, wait) = limiter.failed(peer, t);
            assert!(wait <= AUTH_BACKOFF_MAX);
        }
        assert!(matches!(limiter.gate(peer, t), AuthGate::Wait(w) if w == AUTH_BACKOFF_MAX));
        limiter.succeeded(peer);
        assert_eq!(limiter.gate(peer, t), AuthGate::Check);
    }

    #[test]
    fn refuses_a_token_file_others_may_read() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("token");
        std::fs::write(&p, "s3cret-token-of-some-length\n").unwrap();
        for mode in [0o644, 0o640, 0o604, 0o660, 0o666, 0o610] {
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
            let err = Token::from_file(&p).unwrap_err().to_string();
            assert!(err.contains("server.token_file"), "{err}");
            assert!(err.contains(&format!("{mode:#o}")), "{err}");
            assert!(err.contains("chmod 600"), "{err}");
        }
        for mode in [0o600, 0o400] {
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
            assert!(Token::from_file(&p).is_ok(), "{mode:#o}");
        }
    }

    #[test]
    fn reads_and_checks_the_file() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("token");
        std::fs::write(&p, "  s3cret-token-of-some-length\n").unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert!(Token::from_file(&p)
            .unwrap()
            .matches(b"s3cret-token-of-some-length"));
        std::fs::write(&p, "short\n").unwrap();
        let err = Token::from_file(&p).unwrap_err().to_string();
        assert!(err.contains("at least 16"), "{err}");
        let err = Token::from_file(&dir.path().join("absent"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("absent"), "{err}");
    }
}
