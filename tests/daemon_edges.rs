//! The operator's edges against a real `cannula run --sim` process: silent clients cannot lock
//! out a stop, idle connections are closed, `cannula ctl` shows `busy` and survives a closed
//! stdout, SIGUSR1 is an estop that needs no connection, secrets never reach the recording,
//! failed `auth` backs off, a bad-line flood costs no state or CAN record, and a full disk is
//! reported on every reply and in the exit status.

mod daemon_support;

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::fs::PermissionsExt;
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use daemon_support::*;
use serde_json::{json, Value};

const TOKEN: &str = "edge-test-token-5f0c2a9e71b4";

/// Exit status of `cannula run` whose recording is incomplete (documented in the README).
const EXIT_RECORDING_INCOMPLETE: i32 = 3;

/// Starts `cannula run --sim` with `text` in `dir`, recording into `runs`; `tweak` may change
/// the command (limits of the child). Waits for the socket.
fn spawn_daemon(
    dir: tempfile::TempDir,
    text: &str,
    runs: PathBuf,
    tweak: impl FnOnce(&mut Command),
) -> DaemonProcess {
    let config = dir.path().join("cannula.toml");
    std::fs::write(&config, text).unwrap();
    let socket = dir.path().join("cannula.sock");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_cannula"));
    cmd.args(["run", "--sim", "--no-realtime", "--config"])
        .arg(&config)
        .arg("--socket")
        .arg(&socket)
        .arg("--record-dir")
        .arg(&runs)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    tweak(&mut cmd);
    let child = cmd.spawn().expect("spawn cannula run --sim");
    let mut p = DaemonProcess {
        dir,
        socket,
        runs,
        child: Some(child),
    };
    let deadline = Instant::now() + Duration::from_secs(20);
    while UnixStream::connect(&p.socket).is_err() {
        if let Some(status) = p.child.as_mut().unwrap().try_wait().unwrap() {
            let out = p.child.take().unwrap().wait_with_output().unwrap();
            panic!(
                "cannula run exited ({status}) before serving:\n{}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        assert!(Instant::now() < deadline, "no socket after 20 s");
        std::thread::sleep(Duration::from_millis(20));
    }
    p
}

struct Ctl {
    code: i32,
    stdout: String,
    stderr: String,
}

fn ctl(socket: &Path, args: &[&str]) -> Ctl {
    let out = Command::new(env!("CARGO_BIN_EXE_cannula"))
        .arg("ctl")
        .arg("--socket")
        .arg(socket)
        .args(args)
        .env_remove("CANNULA_SOCKET")
        .env_remove("CANNULA_TOKEN_FILE")
        .stdin(Stdio::null())
        .output()
        .expect("run cannula ctl");
    Ctl {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

/// `n` connections that never send anything; kept open while the vector lives.
fn silent_clients(socket: &Path, n: usize) -> Vec<UnixStream> {
    let clients: Vec<_> = (0..n)
        .map(|_| UnixStream::connect(socket).expect("connect"))
        .collect();
    // Connect returns once queued; give the daemon time to accept them all into slots.
    std::thread::sleep(Duration::from_millis(400));
    clients
}

/// Starts a slow joint move so that a stop has something to stop; returns the moving status.
fn start_slow_move(c: &mut LineClient) -> Value {
    let s = c.status();
    let beta = s["joints"]["beta_mm"].clone();
    let mut alpha: Vec<f64> = serde_json::from_value(s["joints"]["alpha_rad"].clone()).unwrap();
    alpha[0] += 0.5;
    c.ok(json!({"id": "m", "cmd": "move_joints", "beta_mm": beta, "alpha_rad": alpha, "duration_s": 30.0}));
    let moving = c.wait_status(Duration::from_secs(2), |s| s["mode"] == "move_joints");
    std::thread::sleep(Duration::from_millis(200));
    let later = c.status();
    assert_ne!(later["joints"], moving["joints"], "the move does not move");
    later
}

/// Two statuses 300 ms apart with the same measured joints: the stages stand still.
fn assert_standing_still(c: &mut LineClient) -> Value {
    std::thread::sleep(Duration::from_millis(200));
    let a = c.status();
    std::thread::sleep(Duration::from_millis(300));
    let b = c.status();
    assert_eq!(a["joints"], b["joints"], "stages still moving: {a} vs {b}");
    b
}

#[test]
fn silent_clients_cannot_lock_out_estop_and_ctl_shows_busy() {
    let _one = exclusive();
    let daemon = DaemonProcess::start("");
    let mut c = daemon.client();
    c.enable_and_home();
    start_slow_move(&mut c);
    drop(c);
    std::thread::sleep(Duration::from_millis(100));

    // Every general slot (server.max_connections = 16) held by a client that says nothing.
    let general = silent_clients(&daemon.socket, 16);
    let run = ctl(&daemon.socket, &["estop"]);
    assert_eq!(run.code, 0, "estop did not get through: {}", run.stderr);

    // Judged by the state, not the reply: faulted by the operator's estop and standing still.
    // (The status snapshot is refreshed every 10 ms, so allow it that long.)
    let mut reserved = daemon.client();
    let s = reserved.wait_status(Duration::from_secs(1), |s| s["mode"] != "move_joints");
    assert_eq!(s["mode"], "fault", "{s}");
    assert_eq!(s["fault"], "operator emergency stop", "{s}");
    assert_eq!(s["last_motion"]["kind"], "move_joints", "{s}");
    assert_eq!(s["last_motion"]["outcome"], "faulted", "{s}");
    assert_standing_still(&mut reserved);
    // A reserved slot serves the stop path only.
    let refused = reserved.request(json!({"id": 1, "cmd": "reset_fault"}));
    assert_eq!(refused["error"]["code"], "busy", "{refused}");
    assert_eq!(reserved.status()["mode"], "fault", "reset_fault ran anyway");
    drop(reserved);
    std::thread::sleep(Duration::from_millis(100));

    // Reserved slots (server.reserved_connections = 4) full as well: ctl says busy, not
    // "Broken pipe".
    let more = silent_clients(&daemon.socket, 4);
    let run = ctl(&daemon.socket, &["status"]);
    assert_ne!(run.code, 0, "{}", run.stdout);
    assert!(
        run.stderr.contains("busy") && run.stderr.contains("server.max_connections = 16"),
        "{}",
        run.stderr
    );
    assert!(run.stderr.contains("SIGUSR1"), "{}", run.stderr);
    assert!(!run.stderr.contains("Broken pipe"), "{}", run.stderr);
    let run = ctl(&daemon.socket, &["--json", "estop"]);
    assert_ne!(run.code, 0);
    assert!(run.stdout.contains("\"busy\""), "{}", run.stdout);
    drop(more);
    drop(general);
}

#[test]
fn idle_connections_close_subscriptions_stay_and_sigusr1_stops_a_saturated_daemon() {
    let _one = exclusive();
    let mut daemon = DaemonProcess::start("[server]\nidle_timeout_ms = 1500\n");
    let mut c = daemon.client();
    c.enable_and_home();
    let mut watcher = daemon.client();
    watcher.ok(json!({"id": "w", "cmd": "subscribe", "rate_hz": 5}));
    start_slow_move(&mut c);
    drop(c);
    std::thread::sleep(Duration::from_millis(100));

    // 15 general (the watcher holds the 16th) and 4 reserved: saturated.
    let t0 = Instant::now();
    let mut silent = silent_clients(&daemon.socket, 19);
    let run = ctl(&daemon.socket, &["status"]);
    assert!(run.stderr.contains("busy"), "not saturated: {}", run.stderr);

    // The stop path that needs no connection.
    // SAFETY: kill(2) on our own child.
    assert_eq!(unsafe { libc::kill(daemon.pid(), libc::SIGUSR1) }, 0);

    // Every silent client is told and closed after 1.5 s; none long before.
    for s in &mut silent {
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut text = String::new();
        BufReader::new(s.try_clone().unwrap())
            .read_to_string(&mut text)
            .expect("closed by the daemon within 5 s");
        let event: Value = serde_json::from_str(text.trim()).expect("one JSON line");
        assert_eq!(event["event"], "idle_timeout", "{text}");
        assert_eq!(event["idle_timeout_ms"], 1500, "{text}");
    }
    let took = t0.elapsed();
    assert!(took >= Duration::from_millis(1400), "closed after {took:?}");

    // The subscriber was not idle-closed: it still streams, and sees the estop's effect.
    let deadline = Instant::now() + Duration::from_secs(3);
    let mut last = Value::Null;
    while Instant::now() < deadline {
        let reply = watcher.request(json!({"id": "s", "cmd": "status"}));
        last = reply["result"].clone();
        if last["mode"] == "fault" {
            break;
        }
    }
    assert_eq!(
        last["fault"], "operator emergency stop",
        "SIGUSR1 did not estop: {last}"
    );
    assert!(
        watcher.events.iter().any(|e| e["event"] == "state"),
        "no state events"
    );
    assert_standing_still(&mut watcher);
    let (status, stdout, stderr) = daemon.terminate();
    assert!(status.success(), "{status}: {stderr}");
    assert!(stdout.contains("cycles:"), "{stdout}");
}

#[test]
fn ctl_watch_into_head_exits_quietly() {
    let _one = exclusive();
    let daemon = DaemonProcess::start("");
    let out = Command::new("bash")
        .arg("-c")
        .arg(format!(
            "'{}' ctl --socket '{}' watch --rate 20 | head -1; echo \"status=${{PIPESTATUS[0]}}\" >&2",
            env!("CARGO_BIN_EXE_cannula"),
            daemon.socket.display()
        ))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(stdout.lines().count(), 1, "{stdout}");
    assert!(stdout.starts_with("t="), "{stdout}");
    assert!(stderr.contains("status=0"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(!stderr.to_lowercase().contains("error"), "{stderr}");
}

fn free_tcp_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn tcp_config(dir: &Path, port: u16, mode: u32) -> String {
    let token = dir.join("token");
    std::fs::write(&token, format!("{TOKEN}\n")).unwrap();
    std::fs::set_permissions(&token, std::fs::Permissions::from_mode(mode)).unwrap();
    merged_config_text(
        &default_config_text(),
        &format!(
            "[server]\ntcp_listen = \"127.0.0.1:{port}\"\ntoken_file = \"{}\"\n",
            token.display()
        ),
    )
}

#[test]
fn a_token_file_others_may_read_is_refused_at_start() {
    let _one = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let text = tcp_config(dir.path(), free_tcp_port(), 0o644);
    let config = dir.path().join("cannula.toml");
    std::fs::write(&config, text).unwrap();
    let socket = dir.path().join("cannula.sock");
    let out = Command::new(env!("CARGO_BIN_EXE_cannula"))
        .args(["run", "--sim", "--no-realtime", "--no-record", "--config"])
        .arg(&config)
        .arg("--socket")
        .arg(&socket)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "started with a 0644 token file");
    assert!(
        stderr.contains("server.token_file") && stderr.contains("0o644"),
        "{stderr}"
    );
    assert!(!socket.exists(), "socket left behind");
}

/// A TCP line client for the auth tests.
struct Tcp {
    reader: BufReader<std::net::TcpStream>,
    writer: std::net::TcpStream,
}

impl Tcp {
    fn connect(port: u16) -> Tcp {
        let s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        Tcp {
            reader: BufReader::new(s.try_clone().unwrap()),
            writer: s,
        }
    }
    fn line(&mut self, line: &str) -> Value {
        self.writer.write_all(line.as_bytes()).unwrap();
        self.writer.write_all(b"\n").unwrap();
        loop {
            let mut text = String::new();
            assert!(self.reader.read_line(&mut text).unwrap() > 0, "closed");
            let v: Value = serde_json::from_str(&text).unwrap();
            if v.get("ok").is_some() {
                return v;
            }
        }
    }
}

#[test]
fn secrets_never_reach_the_recording_and_failed_auth_backs_off() {
    let _one = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let port = free_tcp_port();
    let text = tcp_config(dir.path(), port, 0o600);
    let runs = dir.path().join("runs");
    let mut daemon = spawn_daemon(dir, &text, runs, |_| {});
    let mut t = Tcp::connect(port);

    // Malformed auth lines, each carrying the real token: extra field, no id, cut short, an
    // escaped command name, the token in another command's field, the token as the id.
    let escaped_token: String = TOKEN
        .chars()
        .map(|c| format!("\\u{:04x}", c as u32))
        .collect();
    let malformed = [
        format!(r#"{{"id":1,"cmd":"auth","token":"{TOKEN}","extra":1}}"#),
        format!(r#"{{"cmd":"auth","token":"{TOKEN}"}}"#),
        format!(r#"{{"id":3,"cmd":"auth","token":"{TOKEN}"#),
        format!(r#"{{"id":4,"cmd":"\u0061uth","t\u006fken":"{TOKEN}","x":2}}"#),
        format!(r#"{{"id":5,"cmd":"mark","text":"{TOKEN}"}}"#),
        format!(r#"{{"id":"{TOKEN}","cmd":"status"}}"#),
        format!(r#"{{"id":7,"cmd":"status","{TOKEN}":1}}"#),
        format!(r#"{{"id":8,"cmd":"mark","text":"{escaped_token}"}}"#),
    ];
    for line in &malformed {
        let reply = t.line(line);
        assert_eq!(reply["ok"], false, "{line} -> {reply}");
    }
    // A wrong token is checked and refused; an immediate retry is refused unchecked, also from
    // a new connection of the same peer, even with the right token.
    let wrong = t.line(r#"{"id":10,"cmd":"auth","token":"wrong-token-wrong-token"}"#);
    assert_eq!(wrong["error"]["code"], "auth_failed", "{wrong}");
    let again = Tcp::connect(port).line(&format!(r#"{{"id":11,"cmd":"auth","token":"{TOKEN}"}}"#));
    assert_eq!(again["error"]["code"], "auth_failed", "{again}");
    assert!(
        again["error"]["message"]
            .as_str()
            .unwrap()
            .contains("too many failed attempts"),
        "{again}"
    );
    let wrong2 = {
        std::thread::sleep(Duration::from_millis(300));
        t.line(r#"{"id":12,"cmd":"auth","token":"still-the-wrong-token"}"#)
    };
    assert!(
        wrong2["error"]["message"]
            .as_str()
            .unwrap()
            .contains("500 ms"),
        "the second failure doubles the wait: {wrong2}"
    );
    std::thread::sleep(Duration::from_millis(600));
    let good = t.line(&format!(r#"{{"id":13,"cmd":"auth","token":"{TOKEN}"}}"#));
    assert_eq!(good["ok"], true, "{good}");
    assert_eq!(t.line(r#"{"id":14,"cmd":"status"}"#)["ok"], true);

    let (status, _, stderr) = daemon.terminate();
    assert!(status.success(), "{status}: {stderr}");
    // Read back with the mcap crate: no message anywhere holds the token.
    let rec = Recording::read(&single_recording(&daemon.runs));
    for m in &rec.messages {
        let data = String::from_utf8_lossy(&m.data);
        assert!(
            !data.contains(TOKEN) && !data.contains(&escaped_token),
            "{} holds the token: {data}",
            m.channel.topic
        );
    }
    let commands = rec.topic("/cannula/command");
    let redacted = commands
        .iter()
        .filter(|c| c["request"]["redacted"].is_string())
        .count();
    // The malformed lines, the three auth attempts and the good auth.
    assert_eq!(redacted, malformed.len() + 4, "{commands:#?}");
    let events = rec.topic("/cannula/events");
    let auth_events: Vec<_> = events.iter().filter(|e| e["name"] == "auth").collect();
    assert_eq!(
        auth_events.len(),
        2,
        "one event per checked failure: {events:#?}"
    );
    assert!(
        auth_events[1]["message"]
            .as_str()
            .unwrap()
            .contains("2 failure(s) in a row, 1 attempt(s) refused unchecked"),
        "{:?}",
        auth_events[1]
    );
}

/// One `/cannula/state` per cycle the loop ran (the run report's `cycles:`), in order: nothing
/// was dropped.
fn assert_every_state_recorded(rec: &Recording, stdout: &str) {
    let cycles: Vec<u64> = rec
        .topic("/cannula/state")
        .iter()
        .map(|s| s["cycle"].as_u64().unwrap())
        .collect();
    let ran: usize = stdout
        .lines()
        .find_map(|l| l.strip_prefix("cycles: "))
        .and_then(|l| l.split(',').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no cycle count in the report: {stdout}"));
    assert!(ran > 500, "only {ran} cycles");
    assert_eq!(cycles.len(), ran, "state records missing");
    assert!(
        cycles.windows(2).all(|w| w[1] > w[0]),
        "states out of order"
    );
}

#[test]
fn a_bad_line_flood_is_rate_limited_and_costs_no_state_or_can_record() {
    let _one = exclusive();
    let mut daemon = DaemonProcess::start("");
    let mut c = daemon.client();
    c.enable_and_home();
    // Eight clients each sending 48 KB bad lines as fast as the daemon reads them, for 3 s.
    const CLIENTS: usize = 8;
    const SECONDS: f64 = 3.0;
    let flood_line = {
        let mut l = vec![b'{'; 48 * 1024];
        l.push(b'\n');
        l
    };
    let flooders: Vec<_> = (0..CLIENTS)
        .map(|_| {
            let socket = daemon.socket.clone();
            let line = flood_line.clone();
            std::thread::spawn(move || {
                let mut s = UnixStream::connect(&socket).unwrap();
                s.set_write_timeout(Some(Duration::from_millis(200)))
                    .unwrap();
                let reader = s.try_clone().unwrap();
                let replies = std::thread::spawn(move || {
                    BufReader::new(reader).lines().map_while(Result::ok).count()
                });
                let end = Instant::now() + Duration::from_secs_f64(SECONDS);
                let mut sent = 0usize;
                while Instant::now() < end {
                    match s.write_all(&line) {
                        Ok(()) => sent += 1,
                        Err(_) => std::thread::sleep(Duration::from_millis(5)),
                    }
                }
                let _ = s.shutdown(std::net::Shutdown::Write);
                (sent, replies.join().unwrap())
            })
        })
        .collect();
    let results: Vec<(usize, usize)> = flooders.into_iter().map(|f| f.join().unwrap()).collect();
    // The daemon still answers and nothing moved.
    assert_eq!(c.status()["mode"], "hold");
    let (status, stdout, stderr) = daemon.terminate();
    assert!(status.success(), "{status}: {stderr}");

    let rec = Recording::read(&single_recording(&daemon.runs));
    assert_every_state_recorded(&rec, &stdout);
    let stats = rec.topic("/cannula/recorder");
    let last = stats.last().expect("recorder stats");
    assert_eq!(last["state_dropped"], 0, "{last}");
    assert_eq!(last["can_dropped"], 0, "{last}");
    assert!(stdout.contains("dropped: 0 state, 0 CAN"), "{stdout}");
    // Every recorded operator line is bounded, and the flood was read at the limited rate:
    // burst 20, then 10 per second per client (plus slack for timing).
    let commands: Vec<_> = rec
        .messages
        .iter()
        .filter(|m| m.channel.topic == "/cannula/command")
        .collect();
    for m in &commands {
        assert!(
            m.data.len() < 3 * 1024,
            "recorded command of {} bytes",
            m.data.len()
        );
    }
    let flood_records = rec
        .topic("/cannula/command")
        .iter()
        .filter(|c| c["request"]["truncated"].is_string())
        .count();
    let ceiling = CLIENTS * (20 + (10.0 * (SECONDS + 1.5)) as usize);
    assert!(
        flood_records > CLIENTS * 10,
        "flood not recorded: {flood_records}"
    );
    assert!(
        flood_records <= ceiling,
        "{flood_records} bad lines read from {CLIENTS} clients in {SECONDS} s (at most {ceiling}); sent/replies {results:?}"
    );
    let throttle_events = rec
        .topic("/cannula/events")
        .iter()
        .filter(|e| {
            e["name"] == "server" && e["message"].as_str().unwrap().contains("bad lines faster")
        })
        .count();
    assert_eq!(
        throttle_events, CLIENTS,
        "one event per flooding connection"
    );
}

/// A file system of `bytes` mounted at `path` (we run as root), unmounted on drop.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(path: &Path, bytes: u64) -> Option<Tmpfs> {
        std::fs::create_dir_all(path).unwrap();
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs"])
            .arg(path)
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        ok.then(|| Tmpfs(path.to_owned()))
    }

    /// Fills what is left of the file system.
    fn fill(&self) {
        let mut f = std::fs::File::create(self.0.join("filler")).unwrap();
        let block = vec![0xA5u8; 64 * 1024];
        while f.write_all(&block).is_ok() {}
        let _ = f.sync_all();
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_is_reported_on_every_reply_and_in_the_exit_status() {
    let _one = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let runs = dir.path().join("runs");
    // A real ENOSPC on a small tmpfs when we may mount one; otherwise a file-size limit on
    // the daemon (EFBIG, SIGXFSZ ignored), which fails the recorder's writes the same way.
    let tmpfs = Tmpfs::mount(&runs, 8 * 1024 * 1024);
    let text = default_config_text();
    let mut daemon = spawn_daemon(dir, &text, runs.clone(), |cmd| {
        if tmpfs.is_none() {
            use std::os::unix::process::CommandExt;
            // SAFETY: only async-signal-safe calls between fork and exec.
            unsafe {
                cmd.pre_exec(|| {
                    libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
                    let limit = libc::rlimit {
                        rlim_cur: 1024 * 1024,
                        rlim_max: 1024 * 1024,
                    };
                    libc::setrlimit(libc::RLIMIT_FSIZE, &limit);
                    Ok(())
                });
            }
        }
    });
    let mut c = daemon.client();
    c.enable_and_home();
    let healthy = c.status();
    assert_eq!(healthy["recording"]["ok"], true, "{healthy}");
    assert_eq!(healthy["recording"]["enabled"], true, "{healthy}");
    let run = ctl(&daemon.socket, &["status"]);
    assert!(run.stdout.contains("recording   ok"), "{}", run.stdout);
    if let Some(fs) = &tmpfs {
        fs.fill();
    }
    // Within a few flush intervals the recorder fails; the loop goes on holding.
    let deadline = Instant::now() + Duration::from_secs(30);
    let failed = loop {
        let reply = c.request(json!({"id": "s", "cmd": "status"}));
        if reply["result"]["recording"]["ok"] == false {
            break reply;
        }
        assert!(
            Instant::now() < deadline,
            "the recorder never failed: {reply}"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    let result = &failed["result"];
    assert_eq!(result["mode"], "hold", "{failed}");
    assert_eq!(result["recording"]["acknowledged"], false);
    let why = result["recording"]["error"].as_str().unwrap().to_owned();
    assert!(
        why.contains("No space left") || why.contains("File too large"),
        "{why}"
    );
    // Every reply warns, whatever it answers, and ctl shows it.
    for request in [
        json!({"id": 1, "cmd": "stop"}),
        json!({"id": 2, "cmd": "fly"}),
    ] {
        let reply = c.request(request);
        assert!(
            reply["warning"]
                .as_str()
                .unwrap()
                .contains("the recording has failed"),
            "{reply}"
        );
    }
    let run = ctl(&daemon.socket, &["status"]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    assert!(run.stdout.contains("recording   FAILED"), "{}", run.stdout);
    assert!(
        run.stderr.contains("warning: the recording has failed"),
        "{}",
        run.stderr
    );
    // A subscriber is told once.
    let mut watcher = daemon.client();
    watcher.ok(json!({"id": "w", "cmd": "subscribe", "rate_hz": 20}));
    std::thread::sleep(Duration::from_millis(200));
    watcher.status();
    let told = watcher
        .events
        .iter()
        .filter(|e| e["event"] == "recording_failed")
        .count();
    assert_eq!(told, 1, "{:?}", watcher.events);

    // Acknowledged: replies stop warning, status still says failed.
    let run = ctl(&daemon.socket, &["ack-recording"]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    assert!(run.stdout.contains("acknowledged"), "{}", run.stdout);
    let after = c.request(json!({"id": 3, "cmd": "status"}));
    assert!(after.get("warning").is_none(), "{after}");
    assert_eq!(after["result"]["recording"]["ok"], false);
    assert_eq!(after["result"]["recording"]["acknowledged"], true);
    let run = ctl(&daemon.socket, &["status"]);
    assert!(!run.stderr.contains("warning"), "{}", run.stderr);
    assert!(run.stdout.contains("(acknowledged)"), "{}", run.stdout);
    drop(c);
    drop(watcher);

    // SIGTERM still stops, disables and reports, and the exit status says it is incomplete.
    let (status, stdout, stderr) = daemon.terminate();
    assert_eq!(
        status.code(),
        Some(EXIT_RECORDING_INCOMPLETE),
        "{status}\n{stdout}\n{stderr}"
    );
    assert!(stdout.contains("cycles:"), "{stdout}");
    assert!(stdout.contains("recording: INCOMPLETE"), "{stdout}");
    assert!(stderr.contains("recording is incomplete"), "{stderr}");
    assert!(!stderr.contains("still enabled"), "{stderr}");
    // The partial file is left for `cannula recover`.
    let partial = std::fs::read_dir(&runs)
        .unwrap()
        .map(|e| e.unwrap().path())
        .any(|p| p.to_string_lossy().ends_with(".mcap.partial"));
    assert!(partial, "no partial recording left");
    drop(tmpfs);
}
