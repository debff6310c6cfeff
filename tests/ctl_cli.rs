//! `cannula ctl` end to end: the built binary against a test server in this process.

mod server_support;

use std::process::Stdio;
use std::time::Duration;

use cannula::server::testing::RecordingController;
use cannula::server::Command;
use serde_json::Value;
use server_support::*;
use tokio::io::AsyncWriteExt;

struct Run {
    code: i32,
    stdout: String,
    stderr: String,
}

async fn ctl(server: &TestServer, args: &[&str]) -> Run {
    ctl_with_stdin(server, args, None).await
}

async fn ctl_with_stdin(server: &TestServer, args: &[&str], stdin: Option<&str>) -> Run {
    let mut cmd = tokio::process::Command::new(env!("CARGO_BIN_EXE_cannula"));
    cmd.arg("ctl");
    if !args.contains(&"--tcp") && !args.contains(&"--socket") {
        cmd.arg("--socket").arg(&server.socket);
    }
    cmd.args(args)
        .env_remove("CANNULA_SOCKET")
        .env_remove("CANNULA_TOKEN_FILE")
        .stdin(if stdin.is_some() {
            Stdio::piped()
        } else {
            Stdio::null()
        })
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = cmd.spawn().expect("spawn cannula");
    if let Some(input) = stdin {
        let mut pipe = child.stdin.take().unwrap();
        pipe.write_all(input.as_bytes()).await.unwrap();
    }
    let out = tokio::time::timeout(Duration::from_secs(60), child.wait_with_output())
        .await
        .expect("cannula ctl hung")
        .unwrap();
    Run {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

fn ok(run: &Run) {
    assert_eq!(
        run.code, 0,
        "exit {}\nstdout: {}\nstderr: {}",
        run.code, run.stdout, run.stderr
    );
}

fn failed_with(run: &Run, fragment: &str) {
    assert_ne!(run.code, 0, "expected failure, stdout: {}", run.stdout);
    assert!(
        run.stderr.contains(fragment),
        "stderr lacks {fragment:?}: {}",
        run.stderr
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn status_human_and_json() {
    let server = TestServer::start().await;
    let run = ctl(&server, &["status"]).await;
    ok(&run);
    assert!(
        run.stdout.contains("mode        disabled (disabled)"),
        "{}",
        run.stdout
    );
    assert!(
        run.stdout.contains("beta_mm     [0.00, 0.00, 0.00]"),
        "{}",
        run.stdout
    );
    let run = ctl(&server, &["--json", "status"]).await;
    ok(&run);
    let reply: Value = serde_json::from_str(run.stdout.trim()).unwrap();
    assert_eq!(reply["ok"], true);
    assert_eq!(reply["result"]["mode"], "disabled");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn move_tip_wait_reports_completion_and_errors_exit_non_zero() {
    let server = TestServer::start().await;
    let run = ctl(&server, &["move-tip", "5", "0", "120"]).await;
    failed_with(&run, "invalid_state");
    ok(&ctl(&server, &["enable"]).await);
    let run = ctl(
        &server,
        &[
            "move-tip",
            "-5",
            "0",
            "120",
            "--direction",
            "0",
            "0",
            "1",
            "--speed",
            "8",
            "--wait",
        ],
    )
    .await;
    ok(&run);
    assert!(run.stdout.contains("motion 1 started"), "{}", run.stdout);
    assert!(run.stdout.contains("motion 1 completed"), "{}", run.stdout);
    let run = ctl(&server, &["move-tip", "0", "0", "999"]).await;
    failed_with(&run, "move_tip failed: refused");
    let run = ctl(
        &server,
        &[
            "move-joints",
            "--beta",
            "-10",
            "-5",
            "0",
            "--alpha",
            "0",
            "1",
            "--wait",
        ],
    )
    .await;
    failed_with(
        &run,
        "move_joints.alpha_rad: expected an array of 3 numbers, got 2",
    );
    let run = ctl(&server, &["mark", "probe", "at", "target"]).await;
    ok(&run);

    let commands = server.controller.commands();
    let moves: Vec<_> = commands
        .iter()
        .filter_map(|c| match c {
            Command::MoveTip(m) => Some(*m),
            _ => None,
        })
        .collect();
    // The first (while disabled) and the last (out of reach) were refused by the controller.
    assert_eq!(moves.len(), 3);
    assert_eq!(moves[1].position_mm, [-5.0, 0.0, 120.0]);
    assert_eq!(moves[1].direction, Some([0.0, 0.0, 1.0]));
    assert_eq!(moves[1].speed_mm_s, Some(8.0));
    assert!(commands.contains(&Command::Mark {
        text: "probe at target".into()
    }));
    assert!(
        !commands.iter().any(|c| matches!(c, Command::MoveJoints(_))),
        "bad move_joints reached the controller"
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wait_fails_when_the_motion_faults() {
    let controller = RecordingController::with_options(3, 200.0, None);
    let server = TestServer::start_with_controller(controller.clone(), false, |_| {}).await;
    ok(&ctl(&server, &["enable"]).await);
    let faulter = tokio::spawn(async move {
        assert!(
            controller
                .wait_for(Duration::from_secs(30), |c| matches!(c, Command::Home))
                .await
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
        controller.inject_fault("following error on drive 3");
    });
    let run = ctl(&server, &["home", "--wait"]).await;
    faulter.await.unwrap();
    failed_with(&run, "motion 1 faulted: following error on drive 3");
    let run = ctl(&server, &["status"]).await;
    assert!(
        run.stdout
            .contains("fault       following error on drive 3"),
        "{}",
        run.stdout
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn watch_prints_the_requested_number_of_updates() {
    let server = TestServer::start().await;
    let run = ctl(
        &server,
        &["--json", "watch", "--rate", "50", "--count", "3"],
    )
    .await;
    ok(&run);
    let lines: Vec<Value> = run
        .stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 3, "{}", run.stdout);
    assert!(lines.iter().all(|l| l["event"] == "state"));
    let run = ctl(&server, &["watch", "--rate", "50", "--count", "2"]).await;
    ok(&run);
    assert_eq!(run.stdout.lines().count(), 2);
    assert!(
        run.stdout.lines().all(|l| l.contains("mode=disabled")),
        "{}",
        run.stdout
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn raw_passes_lines_through_and_fails_on_error_replies() {
    let server = TestServer::start().await;
    let run = ctl_with_stdin(
        &server,
        &["raw"],
        Some("{\"id\":\"a\",\"cmd\":\"status\"}\n{\"id\":\"b\",\"cmd\":\"enable\"}\n"),
    )
    .await;
    ok(&run);
    let replies: Vec<Value> = run
        .stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(replies.len(), 2, "{}", run.stdout);
    assert_eq!(replies[0]["id"], "a");
    assert_eq!(replies[1]["id"], "b");
    let run = ctl_with_stdin(
        &server,
        &["raw"],
        Some("{\"id\":1,\"cmd\":\"status\"}\nnonsense\n"),
    )
    .await;
    assert_ne!(run.code, 0);
    assert!(run.stdout.contains("bad_json"), "{}", run.stdout);
    assert!(
        run.stderr.contains("1 of 2 requests failed"),
        "{}",
        run.stderr
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tcp_with_token_file_and_a_wrong_token() {
    let server = TestServer::start_tcp().await;
    let addr = server.tcp.unwrap().to_string();
    let token = server.token_file.to_str().unwrap().to_string();
    let run = ctl(&server, &["--tcp", &addr, "--token-file", &token, "status"]).await;
    ok(&run);
    assert!(
        run.stdout.contains("mode        disabled"),
        "{}",
        run.stdout
    );
    let wrong = server.dir.path().join("wrong");
    std::fs::write(&wrong, "not-the-right-token-at-all\n").unwrap();
    let run = ctl(
        &server,
        &[
            "--tcp",
            &addr,
            "--token-file",
            wrong.to_str().unwrap(),
            "enable",
        ],
    )
    .await;
    failed_with(&run, "auth failed: auth_failed");
    assert!(!server.controller.commands().contains(&Command::Enable));
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jog_renews_then_stops() {
    let server = TestServer::start().await;
    ok(&ctl(&server, &["enable"]).await);
    let run = ctl(&server, &["jog", "--tip", "0", "-1.5", "0", "--for", "0.3"]).await;
    ok(&run);
    let commands = server.controller.commands();
    let jogs = commands
        .iter()
        .filter(|c| matches!(c, Command::Jog(_)))
        .count();
    assert!(jogs >= 2, "no renewal sent: {commands:?}");
    assert_eq!(commands.last(), Some(&Command::Stop), "{commands:?}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unreachable_daemon_is_a_clear_error() {
    let server = TestServer::start().await;
    let missing = server.dir.path().join("absent.sock");
    let run = ctl(&server, &["--socket", missing.to_str().unwrap(), "status"]).await;
    failed_with(&run, "cannot connect to");
    server.stop().await;
}
