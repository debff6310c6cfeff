//! The Unix socket's file handling and the loopback TCP transport with its token.

mod server_support;

use std::os::unix::fs::{FileTypeExt, PermissionsExt};

use cannula::server::testing::RecordingController;
use cannula::server::{Command, Server, ServerConfig, ServerError};
use serde_json::json;
use server_support::*;

#[tokio::test]
async fn socket_is_created_0660_and_removed_on_shutdown() {
    let server = TestServer::start().await;
    let meta = std::fs::symlink_metadata(&server.socket).unwrap();
    assert!(meta.file_type().is_socket());
    assert_eq!(meta.permissions().mode() & 0o777, 0o660);
    // No temporary file left next to it.
    let names: Vec<_> = std::fs::read_dir(server.dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
    let socket = server.socket.clone();
    let dir = server.stop().await;
    assert!(!socket.exists(), "socket file left behind");
    assert!(dir.path().join("token").exists());
}

#[tokio::test]
async fn configured_mode_is_applied() {
    let server = TestServer::start_with(false, |c| c.socket_mode = 0o600).await;
    let mode = std::fs::metadata(&server.socket)
        .unwrap()
        .permissions()
        .mode()
        & 0o777;
    assert_eq!(mode, 0o600);
    server.stop().await;
}

#[tokio::test]
async fn stale_socket_is_replaced_live_one_and_other_files_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.sock");
    // A socket nobody listens on, as a crashed daemon leaves it.
    drop(std::os::unix::net::UnixListener::bind(&path).unwrap());
    assert!(path.exists());
    let controller = RecordingController::new(3);
    let config = ServerConfig::with_socket(&path);
    let server = Server::bind(&config, controller.clone())
        .await
        .expect("stale socket replaced");
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(server.run(async {
        let _ = rx.await;
    }));

    // A second daemon on the same path must not steal the live socket.
    match Server::bind(&config, controller.clone()).await {
        Err(ServerError::SocketInUse { path: p }) => assert_eq!(p, path),
        Err(other) => panic!("expected SocketInUse, got {other}"),
        Ok(_) => panic!("second server bound a live socket"),
    }
    let mut c = server_support::Client::new(tokio::net::UnixStream::connect(&path).await.unwrap());
    result(&c.request(json!({"id": 1, "cmd": "status"})).await);
    let _ = tx.send(());
    task.await.unwrap();

    // A regular file at the path is left alone.
    std::fs::write(&path, "keep me").unwrap();
    let err = Server::bind(&config, controller)
        .await
        .err()
        .expect("must refuse");
    assert!(matches!(err, ServerError::NotASocket { .. }), "{err}");
    assert!(err.to_string().contains("server.socket_path"), "{err}");
    assert_eq!(std::fs::read_to_string(&path).unwrap(), "keep me");
}

#[tokio::test]
async fn missing_directory_is_an_error_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let config = ServerConfig::with_socket(dir.path().join("no/such/dir/s.sock"));
    let err = Server::bind(&config, RecordingController::new(3))
        .await
        .err()
        .unwrap();
    assert!(err.to_string().starts_with("server.socket_path"), "{err}");
}

#[tokio::test]
async fn non_loopback_tcp_is_refused_before_binding_anything() {
    let dir = tempfile::tempdir().unwrap();
    let token = dir.path().join("token");
    std::fs::write(&token, TOKEN).unwrap();
    for addr in ["0.0.0.0:0", "192.168.1.10:7070", "[::]:0", "localhost:7070"] {
        let mut config = ServerConfig::with_socket(dir.path().join("s.sock"));
        config.tcp_listen = Some(addr.into());
        config.token_file = Some(token.clone());
        let err = Server::bind(&config, RecordingController::new(3))
            .await
            .err()
            .unwrap();
        assert!(
            matches!(
                err,
                ServerError::Config {
                    key: "server.tcp_listen",
                    ..
                }
            ),
            "{addr}: {err}"
        );
        assert!(
            !dir.path().join("s.sock").exists(),
            "{addr}: socket created despite the error"
        );
    }
}

#[tokio::test]
async fn tcp_requires_the_token_and_checks_it() {
    let server = TestServer::start_tcp().await;
    assert!(server.tcp.unwrap().ip().is_loopback());
    let mut c = server.tcp_client().await;
    let reply = c.request(json!({"id": 1, "cmd": "status"})).await;
    assert_eq!(error_code(&reply), "auth_required");
    let reply = c.request(json!({"id": 2, "cmd": "enable"})).await;
    assert_eq!(error_code(&reply), "auth_required");
    let reply = c
        .request(json!({"id": 3, "cmd": "auth", "token": "wrong-token-0123456789"}))
        .await;
    assert_eq!(error_code(&reply), "auth_failed");
    let reply = c
        .request(json!({"id": 4, "cmd": "auth", "token": &TOKEN[..TOKEN.len() - 1]}))
        .await;
    assert_eq!(error_code(&reply), "auth_failed");
    assert!(
        reply["error"]["message"]
            .as_str()
            .unwrap()
            .contains("too many failed attempts"),
        "a retry right after a failure is refused unchecked: {reply}"
    );
    assert!(
        server.controller.commands().is_empty(),
        "unauthenticated command executed"
    );
    // The same connection can still authenticate, once the back-off has passed.
    tokio::time::sleep(cannula::server::AUTH_BACKOFF_START).await;
    let reply = c
        .request(json!({"id": 5, "cmd": "auth", "token": TOKEN}))
        .await;
    assert_eq!(result(&reply)["authenticated"], true);
    result(&c.request(json!({"id": 6, "cmd": "enable"})).await);
    assert_eq!(server.controller.commands().len(), 1);
    // A wrong token later revokes it.
    c.request(json!({"id": 7, "cmd": "auth", "token": "x"}))
        .await;
    assert_eq!(
        error_code(&c.request(json!({"id": 8, "cmd": "status"})).await),
        "auth_required"
    );

    // Another connection starts unauthenticated; Unix clients need no token.
    let mut other = server.tcp_client().await;
    assert_eq!(
        error_code(&other.request(json!({"id": 1, "cmd": "status"})).await),
        "auth_required"
    );
    let mut unix = server.unix_client().await;
    result(&unix.request(json!({"id": 1, "cmd": "status"})).await);
    server.stop().await;
}

#[tokio::test]
async fn connections_beyond_the_limit_get_busy_and_the_others_keep_working() {
    let server = TestServer::start_with(false, |c| {
        c.max_connections = 2;
        c.reserved_connections = 1;
    })
    .await;
    let mut a = server.unix_client().await;
    let mut b = server.unix_client().await;
    result(&a.request(json!({"id": 1, "cmd": "status"})).await);
    result(&b.request(json!({"id": 1, "cmd": "status"})).await);
    // The third gets the reserved slot: the stop path only.
    let mut stopper = server.unix_client().await;
    result(&stopper.request(json!({"id": 1, "cmd": "status"})).await);
    let refused = stopper.request(json!({"id": 2, "cmd": "enable"})).await;
    assert_eq!(error_code(&refused), "busy");
    assert!(
        refused["error"]["message"]
            .as_str()
            .unwrap()
            .contains("only stop, estop, status"),
        "{refused}"
    );
    result(&stopper.request(json!({"id": 3, "cmd": "estop"})).await);
    assert!(server.controller.commands().contains(&Command::Estop));
    assert!(!server.controller.commands().contains(&Command::Enable));
    let mut c = server.unix_client().await;
    let msg = c.next_message().await.expect("busy reply");
    assert_eq!(error_code(&msg), "busy");
    assert!(
        c.next_message().await.is_none(),
        "busy connection must be closed"
    );
    drop(a);
    drop(stopper);
    // The slot frees once the server sees the disconnect.
    let mut ok = false;
    for _ in 0..100 {
        let mut d = server.unix_client().await;
        d.send_raw(b"{\"id\":1,\"cmd\":\"status\"}\n").await;
        if d.next_message().await.is_some_and(|m| m["ok"] == true) {
            ok = true;
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    assert!(ok, "slot was not released");
    result(&b.request(json!({"id": 2, "cmd": "status"})).await);
    server.stop().await;
}

#[tokio::test]
async fn shutdown_tells_connected_clients_and_closes_them() {
    let server = TestServer::start().await;
    let mut c = server.unix_client().await;
    result(&c.request(json!({"id": 1, "cmd": "status"})).await);
    server.stop().await;
    assert_eq!(c.next_message().await.unwrap()["event"], "shutdown");
    assert!(c.next_message().await.is_none());
}
