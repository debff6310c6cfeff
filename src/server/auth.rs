//! Token authentication for TCP connections: the token is read once from a file and compared in
//! constant time (no early exit on the first differing byte).

use std::path::Path;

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
    pub fn from_file(path: &Path) -> Result<Token, ServerError> {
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
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            if let Ok(meta) = std::fs::metadata(path) {
                if meta.permissions().mode() & 0o004 != 0 {
                    tracing::warn!(path = %path.display(), "token file is world-readable");
                }
            }
        }
        Ok(Token(token.to_vec()))
    }

    /// A token from memory (tests, tools).
    pub fn new(token: impl Into<Vec<u8>>) -> Token {
        Token(token.into())
    }

    /// Whether `candidate` equals the token; the time taken depends only on the lengths.
    pub fn matches(&self, candidate: &[u8]) -> bool {
        constant_time_eq(&self.0, candidate)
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
    fn reads_and_checks_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("token");
        std::fs::write(&p, "  s3cret-token-of-some-length\n").unwrap();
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
