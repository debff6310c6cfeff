//! One master per bus and one daemon per operator socket on this machine.
//!
//! Each is a lock file under a run directory, held with `flock(2)` for the daemon's life and
//! taken before the bus is touched, so a second `cannula run` is refused before it sends a frame.
//! The kernel drops a lock when its process dies, so a crashed daemon never blocks the next one;
//! the file says who holds it (pid, what, since when) for the refusal message. The files are
//! left in place: removing a lock file another process may be opening is a race.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

use crate::can::BusSpec;

/// The run directory when none is given: `/run/cannula` when it can be created (root), else
/// `$XDG_RUNTIME_DIR/cannula`, else `/tmp/cannula-<uid>`.
pub fn default_run_dir() -> PathBuf {
    let system = PathBuf::from("/run/cannula");
    if std::fs::create_dir_all(&system).is_ok() && writable(&system) {
        return system;
    }
    if let Some(xdg) = std::env::var_os("XDG_RUNTIME_DIR").filter(|v| !v.is_empty()) {
        let dir = PathBuf::from(xdg).join("cannula");
        if std::fs::create_dir_all(&dir).is_ok() && writable(&dir) {
            return dir;
        }
    }
    // SAFETY: getuid has no preconditions and cannot fail.
    let uid = unsafe { libc::getuid() };
    std::env::temp_dir().join(format!("cannula-{uid}"))
}

fn writable(dir: &Path) -> bool {
    let Ok(c) = std::ffi::CString::new(dir.as_os_str().as_encoded_bytes()) else {
        return false;
    };
    // SAFETY: a valid NUL-terminated path; access only reads it.
    unsafe { libc::access(c.as_ptr(), libc::W_OK) == 0 }
}

/// Why a lock could not be taken.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error("{what} is taken: {holder} holds {}; stop that daemon first (a crashed one releases it by itself)", path.display())]
    Taken {
        what: String,
        holder: String,
        path: PathBuf,
    },
    #[error("{what}: cannot use the lock file {}: {source} (choose another run directory with --run-dir)", path.display())]
    Io {
        what: String,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// A held lock; released when dropped (or when the process dies).
#[derive(Debug)]
pub struct MasterLock {
    _file: File,
    path: PathBuf,
}

impl MasterLock {
    /// Takes the lock named `key` in `run_dir` (created with mode 0755 when missing), for `what`
    /// (e.g. "the CAN bus vcan0"); refuses at once when another process holds it.
    pub fn acquire(run_dir: &Path, key: &str, what: &str) -> Result<MasterLock, LockError> {
        let path = run_dir.join(format!("{}.lock", file_safe(key)));
        let io = |source| LockError::Io {
            what: what.to_owned(),
            path: path.clone(),
            source,
        };
        std::fs::create_dir_all(run_dir).map_err(io)?;
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io)?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                let holder = holder.lines().next().unwrap_or("").trim().to_owned();
                return Err(LockError::Taken {
                    what: what.to_owned(),
                    holder: if holder.is_empty() {
                        "another process (no pid written yet)".to_owned()
                    } else {
                        holder
                    },
                    path,
                });
            }
            Err(TryLockError::Error(e)) => return Err(io(e)),
        }
        let line = format!(
            "cannula run pid {} (since unix time {})\n",
            std::process::id(),
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0)
        );
        file.set_len(0)
            .and_then(|()| file.rewind())
            .and_then(|()| file.write_all(line.as_bytes()))
            .map_err(io)?;
        Ok(MasterLock { _file: file, path })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// The lock key of a bus. Kernel CAN interfaces and UDP groups belong to a network namespace:
/// `vcan0` in another namespace is another bus, so the namespace is part of the key. An
/// in-process bus cannot be shared with another process: `None`.
pub fn bus_key(bus: &BusSpec) -> Option<String> {
    let netns = std::fs::read_link("/proc/self/ns/net")
        .map(|p| p.to_string_lossy().into_owned())
        .unwrap_or_default();
    match bus {
        BusSpec::Inproc { .. } => None,
        BusSpec::SocketCan { interface } => Some(format!("bus-can-{interface}-{netns}")),
        BusSpec::Udp { group } => Some(format!("bus-udp-{group}-{netns}")),
    }
}

/// The lock key of an operator socket: its absolute path (the directory resolved, the file
/// itself may not exist yet).
pub fn socket_key(socket: &Path) -> String {
    let absolute = std::path::absolute(socket).unwrap_or_else(|_| socket.to_path_buf());
    let resolved = match (absolute.parent(), absolute.file_name()) {
        (Some(dir), Some(name)) => std::fs::canonicalize(dir)
            .map(|d| d.join(name))
            .unwrap_or(absolute.clone()),
        _ => absolute,
    };
    format!("socket-{}", resolved.display())
}

/// A key as one file name: letters, digits, `.`, `-` kept, everything else `_`.
fn file_safe(key: &str) -> String {
    key.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '.' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// Refuses an operator socket a live daemon listens on (or a path that is not a socket); a
/// socket file nobody listens on (left by a crash) is fine: the server replaces it.
pub fn check_socket_free(socket: &Path) -> Result<(), String> {
    use std::os::unix::fs::FileTypeExt;
    match std::fs::symlink_metadata(socket) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(format!("the operator socket {}: {e}", socket.display())),
        Ok(meta) if !meta.file_type().is_socket() => Err(format!(
            "the operator socket path {} exists and is not a socket",
            socket.display()
        )),
        Ok(_) => match std::os::unix::net::UnixStream::connect(socket) {
            Ok(_) => Err(format!(
                "the operator socket {} is taken: a running daemon answers on it",
                socket.display()
            )),
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => Ok(()),
            Err(e) => Err(format!("the operator socket {}: {e}", socket.display())),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_with_the_first_ones_pid_until_it_lets_go() {
        let dir = tempfile::tempdir().unwrap();
        let first = MasterLock::acquire(dir.path(), "bus-udp-x", "the CAN bus x").unwrap();
        let err = MasterLock::acquire(dir.path(), "bus-udp-x", "the CAN bus x").unwrap_err();
        let text = err.to_string();
        assert!(text.contains("the CAN bus x is taken"), "{text}");
        assert!(
            text.contains(&format!("pid {}", std::process::id())),
            "{text}"
        );
        // Another key is another lock.
        let other = MasterLock::acquire(dir.path(), "bus-udp-y", "the CAN bus y").unwrap();
        drop(first);
        let again = MasterLock::acquire(dir.path(), "bus-udp-x", "the CAN bus x").unwrap();
        assert_eq!(again.path(), dir.path().join("bus-udp-x.lock"));
        drop((other, again));
    }

    #[test]
    fn keys_are_file_names_and_inproc_buses_have_none() {
        let udp: BusSpec = "udp://239.74.163.2:43113".parse().unwrap();
        let key = bus_key(&udp).unwrap();
        assert!(key.starts_with("bus-udp-239.74.163.2:43113-"), "{key}");
        assert!(!file_safe(&key).contains('/') && !file_safe(&key).contains(':'));
        let can: BusSpec = "vcan0".parse().unwrap();
        assert_ne!(bus_key(&can), Some(key));
        assert_eq!(bus_key(&"inproc:x".parse().unwrap()), None);
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        assert_eq!(
            socket_key(&dir.path().join("a.sock")),
            socket_key(&dir.path().join("sub/../a.sock"))
        );
    }

    #[test]
    fn a_live_socket_is_refused_a_stale_one_and_none_are_not() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.sock");
        assert!(check_socket_free(&path).is_ok());
        let listener = std::os::unix::net::UnixListener::bind(&path).unwrap();
        let err = check_socket_free(&path).unwrap_err();
        assert!(err.contains("is taken"), "{err}");
        drop(listener); // the file stays, nobody listens: stale
        assert!(check_socket_free(&path).is_ok());
        std::fs::remove_file(&path).unwrap();
        std::fs::write(&path, "x").unwrap();
        assert!(check_socket_free(&path)
            .unwrap_err()
            .contains("not a socket"));
    }
}
