//! Shared helpers for the server and ctl integration tests: a real server on sockets in a temp
//! dir with a recording controller, and a line client.
#![allow(dead_code)]

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use cannula::server::testing::RecordingController;
use cannula::server::{Server, ServerConfig};
use serde_json::Value;
use tokio::io::{AsyncBufReadExt, AsyncRead, AsyncWrite, AsyncWriteExt, BufReader};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

/// A token long enough for the server's minimum.
pub const TOKEN: &str = "test-token-0123456789";

pub struct TestServer {
    pub dir: tempfile::TempDir,
    pub socket: PathBuf,
    pub tcp: Option<std::net::SocketAddr>,
    pub token_file: PathBuf,
    pub controller: Arc<RecordingController>,
    shutdown: Option<oneshot::Sender<()>>,
    task: Option<JoinHandle<()>>,
}

impl TestServer {
    /// A server with three tubes, Unix only.
    pub async fn start() -> TestServer {
        Self::start_with(false, |_| {}).await
    }

    /// A server with TCP on 127.0.0.1 (ephemeral port) as well.
    pub async fn start_tcp() -> TestServer {
        Self::start_with(true, |_| {}).await
    }

    pub async fn start_with(tcp: bool, tweak: impl FnOnce(&mut ServerConfig)) -> TestServer {
        let controller = RecordingController::new(3);
        Self::start_with_controller(controller, tcp, tweak).await
    }

    pub async fn start_with_controller(
        controller: Arc<RecordingController>,
        tcp: bool,
        tweak: impl FnOnce(&mut ServerConfig),
    ) -> TestServer {
        let dir = tempfile::tempdir().unwrap();
        let socket = dir.path().join("cannula.sock");
        let token_file = dir.path().join("token");
        std::fs::write(&token_file, format!("{TOKEN}\n")).unwrap();
        // The server refuses a token file that group or others may read.
        std::fs::set_permissions(
            &token_file,
            std::os::unix::fs::PermissionsExt::from_mode(0o600),
        )
        .unwrap();
        let mut config = ServerConfig::with_socket(&socket);
        if tcp {
            config.tcp_listen = Some("127.0.0.1:0".into());
            config.token_file = Some(token_file.clone());
        }
        tweak(&mut config);
        let server = Server::bind(&config, controller.clone()).await.unwrap();
        let tcp = server.tcp_addr();
        let (tx, rx) = oneshot::channel::<()>();
        let task = tokio::spawn(server.run(async {
            let _ = rx.await;
        }));
        TestServer {
            dir,
            socket,
            tcp,
            token_file,
            controller,
            shutdown: Some(tx),
            task: Some(task),
        }
    }

    pub async fn unix_client(&self) -> Client<tokio::net::UnixStream> {
        Client::new(tokio::net::UnixStream::connect(&self.socket).await.unwrap())
    }

    pub async fn tcp_client(&self) -> Client<tokio::net::TcpStream> {
        Client::new(
            tokio::net::TcpStream::connect(self.tcp.unwrap())
                .await
                .unwrap(),
        )
    }

    /// Signals shutdown and waits for the server to finish; the temp dir lives on in the result.
    pub async fn stop(mut self) -> tempfile::TempDir {
        let _ = self.shutdown.take().unwrap().send(());
        tokio::time::timeout(Duration::from_secs(10), self.task.take().unwrap())
            .await
            .expect("server did not shut down")
            .unwrap();
        self.dir
    }
}

/// A JSON-lines client that separates replies from events.
pub struct Client<S> {
    reader: BufReader<tokio::io::ReadHalf<S>>,
    writer: tokio::io::WriteHalf<S>,
    pub events: Vec<Value>,
}

impl<S: AsyncRead + AsyncWrite> Client<S> {
    pub fn new(stream: S) -> Self {
        let (r, w) = tokio::io::split(stream);
        Client {
            reader: BufReader::new(r),
            writer: w,
            events: Vec::new(),
        }
    }

    pub async fn send_raw(&mut self, bytes: &[u8]) {
        self.writer.write_all(bytes).await.unwrap();
    }

    /// The next line of any kind, or `None` at end of stream (panics after 10 s).
    pub async fn next_message(&mut self) -> Option<Value> {
        let mut line = String::new();
        let n = tokio::time::timeout(Duration::from_secs(10), self.reader.read_line(&mut line))
            .await
            .expect("no message within 10 s")
            .unwrap();
        if n == 0 {
            return None;
        }
        Some(
            serde_json::from_str(&line)
                .unwrap_or_else(|e| panic!("server sent non-JSON {line:?}: {e}")),
        )
    }

    /// The next reply (a line with `ok`); events met on the way are kept in `events`.
    pub async fn reply(&mut self) -> Value {
        loop {
            let msg = self
                .next_message()
                .await
                .expect("connection closed before the reply");
            if msg.get("ok").is_some() {
                return msg;
            }
            self.events.push(msg);
        }
    }

    /// Sends one JSON request and returns its reply.
    pub async fn request(&mut self, request: Value) -> Value {
        let mut line = request.to_string().into_bytes();
        line.push(b'\n');
        self.send_raw(&line).await;
        self.reply().await
    }
}

/// The error code of an error reply (panics on success).
pub fn error_code(reply: &Value) -> &str {
    assert_eq!(reply["ok"], false, "expected an error reply, got {reply}");
    reply["error"]["code"].as_str().unwrap()
}

/// The error message of an error reply.
pub fn error_message(reply: &Value) -> &str {
    reply["error"]["message"].as_str().unwrap()
}

/// Asserts a success reply and returns its result.
pub fn result(reply: &Value) -> &Value {
    assert_eq!(reply["ok"], true, "expected success, got {reply}");
    &reply["result"]
}
