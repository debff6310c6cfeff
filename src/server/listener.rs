//! The listeners: the Unix socket (created with the configured mode, a stale file from a crashed
//! daemon replaced atomically, removed on shutdown) and the optional loopback TCP port.

use std::future::Future;
use std::net::SocketAddr;
use std::os::unix::fs::{FileTypeExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::io::AsyncWriteExt;
use tokio::net::{TcpListener, UnixListener};
use tokio::sync::{mpsc, watch, Semaphore};

use super::auth::{AuthLimiter, Token};
use super::config::{ServerConfig, RESERVED_IDLE_TIMEOUT_MS};
use super::connection::{serve, Peer, Shared, Slot};
use super::controller::{Controller, Origin, Transport};
use super::protocol::{ErrorCode, ParseLimits, Reply, ReplyError};
use super::ServerError;

/// A bound operator interface, ready to [`run`](Server::run).
pub struct Server<C> {
    shared: Arc<Shared<C>>,
    unix: UnixListener,
    socket_file: SocketFile,
    tcp: Option<TcpListener>,
    max_connections: usize,
    reserved_connections: usize,
}

impl<C: Controller> Server<C> {
    /// Validates the configuration, reads the token file and binds the listeners.
    /// Must be called inside a tokio runtime.
    pub async fn bind(config: &ServerConfig, controller: Arc<C>) -> Result<Server<C>, ServerError> {
        config.validate()?;
        let tcp_addr = config.tcp_addr()?;
        let token = match (&tcp_addr, &config.token_file) {
            (Some(_), Some(path)) => Some(Token::from_file(path)?),
            _ => None,
        };
        let (unix, socket_file) = bind_unix(&config.socket_path, config.socket_mode)?;
        let tcp = match tcp_addr {
            Some(addr) => Some(
                TcpListener::bind(addr)
                    .await
                    .map_err(|source| ServerError::TcpBind { addr, source })?,
            ),
            None => None,
        };
        let shared = Arc::new(shared_state(config, controller, token));
        tracing::info!(socket = %config.socket_path.display(), tcp = ?tcp_addr, "operator interface listening");
        Ok(Server {
            shared,
            unix,
            socket_file,
            tcp,
            max_connections: config.max_connections,
            reserved_connections: config.reserved_connections,
        })
    }

    /// Path of the Unix socket.
    pub fn unix_path(&self) -> &Path {
        &self.socket_file.path
    }

    /// The bound TCP address (with the actual port when the configuration said port 0).
    pub fn tcp_addr(&self) -> Option<SocketAddr> {
        self.tcp.as_ref().and_then(|l| l.local_addr().ok())
    }

    /// Serves until `shutdown` completes, then stops every connection (each stops its jog),
    /// waits for them to finish and removes the socket file.
    ///
    /// `max_connections` general slots take any command; when they are all taken, up to
    /// `reserved_connections` more are accepted for `stop`, `estop` and `status` only (closed
    /// when idle for [`RESERVED_IDLE_TIMEOUT_MS`]); beyond both, a client gets `busy`.
    pub async fn run(self, shutdown: impl Future<Output = ()>) {
        let Server {
            shared,
            unix,
            socket_file,
            tcp,
            max_connections,
            reserved_connections,
        } = self;
        let (shutdown_tx, shutdown_rx) = watch::channel(false);
        // Each connection holds a clone; recv() returns None once all of them are gone.
        let (done_tx, mut done_rx) = mpsc::channel::<()>(1);
        let slots = Arc::new(Semaphore::new(max_connections));
        let reserved = Arc::new(Semaphore::new(reserved_connections));
        let next_connection = AtomicU64::new(1);
        tokio::pin!(shutdown);

        loop {
            let accepted = tokio::select! {
                _ = &mut shutdown => break,
                r = unix.accept() => r.map(|(s, _)| Accepted::Unix(s)),
                r = accept_tcp(tcp.as_ref()) => r.map(|(s, _)| Accepted::Tcp(s)),
            };
            let accepted = match accepted {
                Ok(a) => a,
                Err(e) => {
                    // E.g. out of file descriptors: back off instead of spinning.
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            };
            let (permit, slot) = match slots.clone().try_acquire_owned() {
                Ok(p) => (p, Slot::General),
                Err(_) => match reserved.clone().try_acquire_owned() {
                    Ok(p) => (p, Slot::Reserved),
                    Err(_) => {
                        tokio::spawn(refuse_busy(accepted, max_connections, reserved_connections));
                        continue;
                    }
                },
            };
            let connection = next_connection.fetch_add(1, Ordering::Relaxed);
            let (shared, shutdown_rx, done_tx) =
                (shared.clone(), shutdown_rx.clone(), done_tx.clone());
            tokio::spawn(async move {
                match accepted {
                    Accepted::Unix(s) => {
                        // File permissions already decided who may connect; log who did.
                        let peer = s.peer_cred().ok();
                        tracing::info!(
                            connection,
                            uid = peer.map(|p| p.uid()),
                            pid = peer.and_then(|p| p.pid()),
                            "operator connected (unix)"
                        );
                        let origin = Origin {
                            connection,
                            transport: Transport::Unix,
                        };
                        let peer = Peer { ip: None, slot };
                        serve(shared, s, origin, peer, shutdown_rx).await
                    }
                    Accepted::Tcp(s) => {
                        let _ = s.set_nodelay(true);
                        let addr = s.peer_addr().ok();
                        tracing::info!(connection, peer = ?addr, ?slot, "operator connected (tcp)");
                        let origin = Origin {
                            connection,
                            transport: Transport::Tcp,
                        };
                        let peer = Peer {
                            ip: addr.map(|a| a.ip()),
                            slot,
                        };
                        serve(shared, s, origin, peer, shutdown_rx).await
                    }
                }
                drop(permit);
                drop(done_tx);
            });
        }

        tracing::info!("operator interface shutting down");
        let _ = shutdown_tx.send(true);
        drop(done_tx);
        let _ = done_rx.recv().await;
        drop(socket_file);
    }
}

/// Serves one already-connected stream until it closes: an in-memory pipe in tests, or a socket
/// obtained elsewhere. `Transport::Tcp` requires `auth` with the token of `config.token_file`.
pub async fn serve_stream<C, S>(
    config: &ServerConfig,
    controller: Arc<C>,
    stream: S,
    origin: Origin,
) -> Result<(), ServerError>
where
    C: Controller,
    S: tokio::io::AsyncRead + tokio::io::AsyncWrite + Send + Unpin,
{
    config.validate()?;
    let token = match (origin.transport, &config.token_file) {
        (Transport::Tcp, Some(path)) => Some(Token::from_file(path)?),
        _ => None,
    };
    let shared = Arc::new(shared_state(config, controller, token));
    // The sender lives until the connection ends, so no shutdown is ever signalled.
    let (_shutdown_tx, shutdown_rx) = watch::channel(false);
    let peer = Peer {
        ip: None,
        slot: Slot::General,
    };
    serve(shared, stream, origin, peer, shutdown_rx).await;
    Ok(())
}

fn shared_state<C: Controller>(
    config: &ServerConfig,
    controller: Arc<C>,
    token: Option<Token>,
) -> Shared<C> {
    Shared {
        limits: ParseLimits {
            tube_count: controller.tube_count(),
            max_subscribe_hz: config.max_subscribe_hz,
        },
        controller,
        max_line_bytes: config.max_line_bytes,
        jog_timeout: Duration::from_millis(config.jog_timeout_ms),
        idle_timeout: Duration::from_millis(config.idle_timeout_ms),
        reserved_idle_timeout: Duration::from_millis(
            RESERVED_IDLE_TIMEOUT_MS.min(config.idle_timeout_ms),
        ),
        max_connections: config.max_connections,
        token,
        auth_limiter: AuthLimiter::default(),
        recording_acknowledged: std::sync::atomic::AtomicBool::new(false),
    }
}

enum Accepted {
    Unix(tokio::net::UnixStream),
    Tcp(tokio::net::TcpStream),
}

async fn accept_tcp(
    tcp: Option<&TcpListener>,
) -> std::io::Result<(tokio::net::TcpStream, SocketAddr)> {
    match tcp {
        Some(l) => l.accept().await,
        None => std::future::pending().await,
    }
}

async fn refuse_busy(accepted: Accepted, max: usize, reserved: usize) {
    let line = Reply::err(
        serde_json::Value::Null,
        ReplyError::new(
            ErrorCode::Busy,
            format!(
                "too many connections (server.max_connections = {max} and all \
                 server.reserved_connections = {reserved} stop/status slots are taken); to stop \
                 the robot now send the daemon SIGUSR1 (estop)"
            ),
        ),
    )
    .to_line();
    let _ = tokio::time::timeout(Duration::from_secs(1), async {
        match accepted {
            Accepted::Unix(mut s) => s.write_all(&line).await,
            Accepted::Tcp(mut s) => s.write_all(&line).await,
        }
    })
    .await;
}

/// The socket file this server created; removed on drop if it is still ours.
struct SocketFile {
    path: PathBuf,
    dev: u64,
    ino: u64,
}

impl Drop for SocketFile {
    fn drop(&mut self) {
        // Another daemon may have replaced it since: only remove the inode we created.
        if let Ok(meta) = std::fs::symlink_metadata(&self.path) {
            if meta.dev() == self.dev && meta.ino() == self.ino {
                if let Err(e) = std::fs::remove_file(&self.path) {
                    tracing::warn!(path = %self.path.display(), error = %e, "could not remove socket");
                }
            }
        }
    }
}

/// Binds the Unix socket at `path` with permission `mode`.
///
/// A socket file nobody listens on (left by a crash) is replaced; a live one, or a file that is
/// not a socket, is an error. The socket is bound under a temporary name, given its mode, then
/// renamed into place, so it is never reachable with the wrong permissions.
fn bind_unix(path: &Path, mode: u32) -> Result<(UnixListener, SocketFile), ServerError> {
    let io_err = |source| ServerError::UnixBind {
        path: path.to_path_buf(),
        source,
    };
    match std::fs::symlink_metadata(path) {
        Ok(meta) if meta.file_type().is_socket() => {
            match std::os::unix::net::UnixStream::connect(path) {
                Ok(_) => {
                    return Err(ServerError::SocketInUse {
                        path: path.to_path_buf(),
                    })
                }
                Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => {
                    tracing::info!(path = %path.display(), "replacing stale socket");
                }
                Err(e) => return Err(io_err(e)),
            }
        }
        Ok(_) => {
            return Err(ServerError::NotASocket {
                path: path.to_path_buf(),
            })
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(io_err(e)),
    }
    let file_name = path
        .file_name()
        .ok_or_else(|| ServerError::Config {
            key: "server.socket_path",
            reason: format!("{} has no file name", path.display()),
        })?
        .to_string_lossy();
    let tmp = path.with_file_name(format!(".{file_name}.{}.tmp", std::process::id()));
    match std::fs::remove_file(&tmp) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(io_err(e)),
    }
    let listener = std::os::unix::net::UnixListener::bind(&tmp).map_err(io_err)?;
    let placed = std::fs::set_permissions(&tmp, std::fs::Permissions::from_mode(mode))
        .and_then(|()| std::fs::rename(&tmp, path))
        .and_then(|()| std::fs::symlink_metadata(path));
    let meta = match placed {
        Ok(meta) => meta,
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(io_err(e));
        }
    };
    let socket_file = SocketFile {
        path: path.to_path_buf(),
        dev: meta.dev(),
        ino: meta.ino(),
    };
    listener.set_nonblocking(true).map_err(io_err)?;
    let listener = UnixListener::from_std(listener).map_err(io_err)?;
    Ok((listener, socket_file))
}
