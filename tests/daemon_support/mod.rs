//! Shared helpers for the daemon integration tests: the default configuration pointed at a temp
//! dir, a daemon on the built-in simulator with its runtime, operator commands through the
//! `Controller` interface, and MCAP read-back.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard};
use std::time::Duration;

use cannula::config::Config;
use cannula::control::command::LoopStatus;
use cannula::control::daemon::{wait_until, Daemon, DaemonOptions, RunReport};
use cannula::control::handle::LoopHandle;
use cannula::server::{Command, Controller, Mode, MotionOutcome, Origin, Outcome, Transport};
use serde_json::Value;

pub const DEFAULT_CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/config/default.toml");

/// The operator as the tests speak to the loop.
pub const OPERATOR: Origin = Origin {
    connection: 0,
    transport: Transport::Unix,
};

static ONE_DAEMON: Mutex<()> = Mutex::new(());

/// One daemon at a time per test binary: two 500 Hz loops plus their simulators on this 2-core
/// machine could miss deadlines for reasons that have nothing to do with the test.
pub fn exclusive() -> MutexGuard<'static, ()> {
    ONE_DAEMON.lock().unwrap_or_else(|e| e.into_inner())
}

pub fn default_config_text() -> String {
    std::fs::read_to_string(DEFAULT_CONFIG).expect("config/default.toml")
}

/// `config/default.toml` with its recording and socket in `dir`, plus `extra` TOML appended
/// (e.g. a `[safety]` table).
/// `base` with the tables of `extra` merged in (keys of `extra` win), so a test can change
/// one key of a section the default file already has.
pub fn merged_config_text(base: &str, extra: &str) -> String {
    fn merge(into: &mut toml::Table, from: toml::Table) {
        for (key, value) in from {
            match (into.get_mut(&key), value) {
                (Some(toml::Value::Table(a)), toml::Value::Table(b)) => merge(a, b),
                (_, value) => {
                    into.insert(key, value);
                }
            }
        }
    }
    let mut table: toml::Table = base.parse().expect("base config parses");
    merge(&mut table, extra.parse().expect("extra config parses"));
    toml::to_string(&table).expect("config serialises")
}

pub fn config_in(dir: &Path, extra: &str) -> (Config, String) {
    let text = merged_config_text(&default_config_text(), extra);
    let (mut config, _warnings) = Config::from_toml_str(&text).expect("config parses");
    config.recording.directory = dir.join("runs");
    config.server.socket_path = dir.join("cannula.sock");
    (config, text)
}

/// A daemon on the built-in simulator with its own runtime.
pub struct TestDaemon {
    pub runtime: tokio::runtime::Runtime,
    pub daemon: Option<Daemon>,
    pub handle: LoopHandle,
}

impl TestDaemon {
    pub fn start(config: Config, text: String, record: bool) -> TestDaemon {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let options = DaemonOptions {
            simulate: true,
            record,
            ..DaemonOptions::new(config, text)
        };
        let daemon = Daemon::start(options, runtime.handle()).expect("daemon starts");
        let handle = daemon.handle();
        let started = runtime.block_on(handle.wait_first_status(Duration::from_secs(3)));
        assert!(started, "the loop published no status within 3 s");
        TestDaemon {
            runtime,
            daemon: Some(daemon),
            handle,
        }
    }

    pub fn daemon(&self) -> &Daemon {
        self.daemon.as_ref().expect("running")
    }

    pub fn status(&self) -> LoopStatus {
        self.handle.latest().expect("status")
    }

    pub fn execute(&self, command: Command) -> Result<Outcome, cannula::server::ReplyError> {
        self.runtime
            .block_on(self.handle.execute(OPERATOR, command))
    }

    /// Polls the status until `done` holds; false after `timeout`.
    pub fn wait(&self, timeout: Duration, done: impl Fn(&LoopStatus) -> bool) -> bool {
        self.runtime
            .block_on(wait_until(&self.handle, timeout, done))
    }

    /// Waits for a status at least `cycles` cycles newer than the current one.
    pub fn wait_cycles(&self, cycles: u64) -> LoopStatus {
        let from = self.status().cycle;
        assert!(
            self.wait(Duration::from_secs(5), |s| s.cycle >= from + cycles),
            "the loop stopped cycling"
        );
        self.status()
    }

    /// Sends a motion command, checks it started, waits for its end; returns the outcome.
    pub fn motion(&self, command: Command, timeout: Duration) -> (MotionOutcome, LoopStatus) {
        let name = command.name();
        let outcome = self
            .execute(command)
            .unwrap_or_else(|e| panic!("{name} refused: {}", e.message));
        let Outcome::MotionStarted { motion_id } = outcome else {
            panic!("{name} started no motion: {outcome:?}");
        };
        let ended = self.wait(timeout, |s| {
            s.last_motion.is_some_and(|m| m.id == motion_id)
        });
        let status = self.status();
        assert!(ended, "{name} did not end within {timeout:?}: {status:?}");
        (status.last_motion.unwrap().outcome, status)
    }

    /// Enable, then home; panics unless both succeed.
    pub fn enable_and_home(&self) {
        self.execute(Command::Enable).expect("enable");
        assert!(
            self.wait(Duration::from_secs(5), |s| s.mode == Mode::Hold),
            "not holding after enable: {:?}",
            self.status().mode
        );
        let (outcome, _) = self.motion(Command::Home, Duration::from_secs(60));
        assert_eq!(outcome, MotionOutcome::Completed, "home");
    }

    /// Shuts down (stop, disable, finish the recording) and reports.
    pub fn shutdown(mut self) -> RunReport {
        let daemon = self.daemon.take().unwrap();
        self.runtime
            .block_on(daemon.shutdown())
            .expect("clean shutdown")
    }
}

/// Position of every drive in counts, in loop order.
pub fn drive_positions(s: &LoopStatus) -> Vec<i32> {
    s.drives[..s.drive_count]
        .iter()
        .map(|d| d.position_counts)
        .collect()
}

// ---- MCAP read-back ----

pub struct Recording {
    pub path: PathBuf,
    pub messages: Vec<mcap::Message<'static>>,
}

impl Recording {
    pub fn read(path: &Path) -> Recording {
        let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let messages = mcap::MessageStream::new(&bytes)
            .expect("an MCAP file")
            .collect::<Result<Vec<_>, _>>()
            .expect("every message reads back");
        Recording {
            path: path.to_owned(),
            messages,
        }
    }

    /// Messages of one topic as JSON, in file order.
    pub fn topic(&self, topic: &str) -> Vec<Value> {
        self.messages
            .iter()
            .filter(|m| m.channel.topic == topic)
            .map(|m| serde_json::from_slice(&m.data).expect("JSON message"))
            .collect()
    }

    pub fn topics(&self) -> BTreeMap<String, usize> {
        let mut map = BTreeMap::new();
        for m in &self.messages {
            *map.entry(m.channel.topic.clone()).or_default() += 1;
        }
        map
    }
}

/// The only `.mcap` file in `dir`.
pub fn single_recording(dir: &Path) -> PathBuf {
    let files: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(
        files.len(),
        1,
        "one recording expected in {}: {files:?}",
        dir.display()
    );
    let path = files[0].clone();
    assert_eq!(
        path.extension().and_then(|e| e.to_str()),
        Some("mcap"),
        "finished recording has the .mcap name: {}",
        path.display()
    );
    path
}

/// A CAN frame from `/cannula/can`.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub direction: String,
    pub id: u16,
    pub data: Vec<u8>,
}

pub fn can_frames(rec: &Recording) -> Vec<Frame> {
    rec.topic("/cannula/can")
        .into_iter()
        .map(|v| Frame {
            direction: v["direction"].as_str().expect("direction").to_owned(),
            id: v["id"].as_u64().expect("id") as u16,
            data: v["data"]
                .as_array()
                .expect("data")
                .iter()
                .map(|b| b.as_u64().unwrap() as u8)
                .collect(),
        })
        .collect()
}

pub const SYNC_ID: u16 = 0x080;

/// The controlword of an RPDO1 (0x200 + node), or `None` for other frames.
pub fn rpdo1_controlword(f: &Frame) -> Option<(u8, u16)> {
    (f.direction == "tx" && (0x201..=0x27F).contains(&f.id) && f.data.len() >= 2).then(|| {
        (
            (f.id - 0x200) as u8,
            u16::from_le_bytes([f.data[0], f.data[1]]),
        )
    })
}

// ---- `cannula run --sim` as a separate process, and a line client ----

/// A `cannula run --sim` process with its socket and recording in a temp dir.
pub struct DaemonProcess {
    pub dir: tempfile::TempDir,
    pub socket: PathBuf,
    pub runs: PathBuf,
    pub child: Option<std::process::Child>,
}

impl DaemonProcess {
    /// Starts the daemon with `config/default.toml` plus `extra` TOML; waits for its socket.
    pub fn start(extra: &str) -> DaemonProcess {
        Self::start_with_config(&merged_config_text(&default_config_text(), extra))
    }

    /// Starts the daemon with this configuration text.
    pub fn start_with_config(text: &str) -> DaemonProcess {
        let dir = tempfile::tempdir().unwrap();
        let config = dir.path().join("cannula.toml");
        std::fs::write(&config, text).unwrap();
        let socket = dir.path().join("cannula.sock");
        let runs = dir.path().join("runs");
        let child = std::process::Command::new(env!("CARGO_BIN_EXE_cannula"))
            .arg("run")
            .arg("--sim")
            .arg("--no-realtime")
            .arg("--config")
            .arg(&config)
            .arg("--socket")
            .arg(&socket)
            .arg("--record-dir")
            .arg(&runs)
            .env("RUST_LOG", "warn")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("spawn cannula run --sim");
        let mut p = DaemonProcess {
            dir,
            socket,
            runs,
            child: Some(child),
        };
        let deadline = std::time::Instant::now() + Duration::from_secs(20);
        while std::os::unix::net::UnixStream::connect(&p.socket).is_err() {
            if let Some(status) = p.child.as_mut().unwrap().try_wait().unwrap() {
                let out = p.child.take().unwrap().wait_with_output().unwrap();
                panic!(
                    "cannula run exited ({status}) before serving:\n{}",
                    String::from_utf8_lossy(&out.stderr)
                );
            }
            assert!(std::time::Instant::now() < deadline, "no socket after 20 s");
            std::thread::sleep(Duration::from_millis(20));
        }
        p
    }

    pub fn client(&self) -> LineClient {
        LineClient::connect(&self.socket)
    }

    pub fn pid(&self) -> i32 {
        self.child.as_ref().unwrap().id() as i32
    }

    /// SIGTERM, then waits (at most 20 s) for the exit; returns status, stdout, stderr.
    pub fn terminate(&mut self) -> (std::process::ExitStatus, String, String) {
        // SAFETY: kill(2) on the pid of our own child.
        let rc = unsafe { libc::kill(self.pid(), libc::SIGTERM) };
        assert_eq!(rc, 0, "kill failed");
        let mut child = self.child.take().unwrap();
        let deadline = std::time::Instant::now() + Duration::from_secs(20);
        loop {
            if child.try_wait().unwrap().is_some() {
                break;
            }
            if std::time::Instant::now() > deadline {
                let _ = child.kill();
                panic!("cannula run did not exit within 20 s of SIGTERM");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let out = child.wait_with_output().unwrap();
        (
            out.status,
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    }
}

impl Drop for DaemonProcess {
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// A blocking JSON-lines client on the daemon's Unix socket.
pub struct LineClient {
    reader: std::io::BufReader<std::os::unix::net::UnixStream>,
    writer: std::os::unix::net::UnixStream,
    /// Events (lines without `ok`) met while waiting for replies.
    pub events: Vec<Value>,
}

impl LineClient {
    pub fn connect(path: &Path) -> LineClient {
        let stream = std::os::unix::net::UnixStream::connect(path).expect("connect");
        stream
            .set_read_timeout(Some(Duration::from_secs(10)))
            .unwrap();
        LineClient {
            reader: std::io::BufReader::new(stream.try_clone().unwrap()),
            writer: stream,
            events: Vec::new(),
        }
    }

    pub fn send_raw(&mut self, bytes: &[u8]) {
        use std::io::Write;
        self.writer.write_all(bytes).expect("write");
    }

    /// The next reply (a line with `ok`), or `None` when the daemon closed the connection.
    pub fn reply(&mut self) -> Option<Value> {
        use std::io::BufRead;
        loop {
            let mut line = String::new();
            let n = self.reader.read_line(&mut line).expect("read a reply");
            if n == 0 {
                return None;
            }
            let v: Value = serde_json::from_str(&line)
                .unwrap_or_else(|e| panic!("daemon sent non-JSON {line:?}: {e}"));
            if v.get("ok").is_some() {
                return Some(v);
            }
            self.events.push(v);
        }
    }

    /// Sends one request object and returns its reply.
    pub fn request(&mut self, request: Value) -> Value {
        let mut line = serde_json::to_vec(&request).unwrap();
        line.push(b'\n');
        self.send_raw(&line);
        self.reply().expect("the daemon closed the connection")
    }

    /// The `result` of an ok reply (panics with the error otherwise).
    pub fn ok(&mut self, request: Value) -> Value {
        let reply = self.request(request.clone());
        assert_eq!(reply["ok"], true, "{request} -> {reply}");
        reply["result"].clone()
    }

    pub fn status(&mut self) -> Value {
        self.ok(serde_json::json!({"id": "s", "cmd": "status"}))
    }

    /// Polls `status` until `done` holds; the last status, or panics after `timeout`.
    pub fn wait_status(&mut self, timeout: Duration, done: impl Fn(&Value) -> bool) -> Value {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let s = self.status();
            if done(&s) {
                return s;
            }
            assert!(
                std::time::Instant::now() < deadline,
                "status condition not met within {timeout:?}: {s}"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// enable and home, waiting for each.
    pub fn enable_and_home(&mut self) {
        self.ok(serde_json::json!({"id": "e", "cmd": "enable"}));
        self.wait_status(Duration::from_secs(5), |s| s["mode"] == "hold");
        self.ok(serde_json::json!({"id": "h", "cmd": "home"}));
        self.wait_status(Duration::from_secs(60), |s| {
            s["mode"] == "hold" && s["homed"] == true
        });
    }
}
