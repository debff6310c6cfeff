//! `cannula ctl ...`: the operator client for people and scripts.
//!
//! Talks the JSON-lines protocol of [`crate::server`] over the Unix socket (default) or loopback
//! TCP with a token. Human-readable output by default, `--json` prints the raw lines. The exit
//! status is non-zero when the daemon answers with an error (the message names its code) or a
//! waited-for motion does not complete.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::os::unix::net::UnixStream;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::control::vocabulary::MotionOutcome;
use crate::server::{Reply, StatusSnapshot, DEFAULT_SOCKET_PATH};

/// `println!` that reports a closed stdout (`cannula ctl watch | head -1`) as
/// [`CtlError::StdoutClosed`] instead of panicking; the caller returns it with `?`.
macro_rules! outln {
    ($($arg:tt)*) => {
        writeln!(std::io::stdout().lock(), $($arg)*).map_err(CtlError::stdout)
    };
}

/// `cannula ctl` arguments.
#[derive(Debug, clap::Args)]
pub struct CtlArgs {
    /// Unix socket of the daemon.
    #[arg(long, env = "CANNULA_SOCKET", default_value = DEFAULT_SOCKET_PATH, conflicts_with = "tcp")]
    pub socket: PathBuf,
    /// Connect over TCP instead (loopback address and port of `server.tcp_listen`).
    #[arg(long, requires = "token_file")]
    pub tcp: Option<String>,
    /// File holding the TCP token (`server.token_file`).
    #[arg(long, env = "CANNULA_TOKEN_FILE")]
    pub token_file: Option<PathBuf>,
    /// Print the daemon's raw JSON lines instead of a summary.
    #[arg(long, global = true)]
    pub json: bool,
    /// Seconds to wait for a reply.
    #[arg(long, default_value_t = 10.0)]
    pub timeout: f64,
    #[command(subcommand)]
    pub command: CtlCommand,
}

/// What to ask the daemon.
#[derive(Debug, clap::Subcommand)]
pub enum CtlCommand {
    /// Show the controller state.
    Status,
    /// Enable the drives.
    Enable,
    /// Disable the drives.
    Disable,
    /// Run homing.
    Home(WaitArgs),
    /// Move the tip along a straight line to X Y Z (mm, base frame).
    #[command(allow_negative_numbers = true)]
    MoveTip {
        /// Target x, mm.
        x: f64,
        /// Target y, mm.
        y: f64,
        /// Target z, mm.
        z: f64,
        /// Tip direction, a unit vector DX DY DZ.
        #[arg(long, num_args = 3, value_names = ["DX", "DY", "DZ"])]
        direction: Option<Vec<f64>>,
        /// Roll about the tip direction, rad.
        #[arg(long)]
        roll: Option<f64>,
        /// Tip speed, mm/s.
        #[arg(long)]
        speed: Option<f64>,
        #[command(flatten)]
        wait: WaitArgs,
    },
    /// Move the joints (one value per tube, innermost first).
    #[command(allow_negative_numbers = true)]
    MoveJoints {
        /// Tube translations, mm.
        #[arg(long, num_args = 1.., required = true)]
        beta: Vec<f64>,
        /// Tube rotations, rad.
        #[arg(long, num_args = 1.., required = true)]
        alpha: Vec<f64>,
        /// Duration, s.
        #[arg(long)]
        duration: Option<f64>,
        #[command(flatten)]
        wait: WaitArgs,
    },
    /// Jog for a while, renewing the deadman, then stop.
    #[command(allow_negative_numbers = true)]
    Jog {
        /// Tip velocity VX VY VZ, mm/s.
        #[arg(long, num_args = 3, value_names = ["VX", "VY", "VZ"], conflicts_with_all = ["beta", "alpha"])]
        tip: Option<Vec<f64>>,
        /// Tube translation speeds, mm/s.
        #[arg(long, num_args = 1.., requires = "alpha")]
        beta: Option<Vec<f64>>,
        /// Tube rotation speeds, rad/s.
        #[arg(long, num_args = 1.., requires = "beta")]
        alpha: Option<Vec<f64>>,
        /// How long to jog, s.
        #[arg(long = "for", default_value_t = 0.5)]
        duration: f64,
    },
    /// Stop motion and hold.
    Stop,
    /// Quick stop on every drive.
    Estop,
    /// Clear a fault whose cause is gone.
    ResetFault,
    /// Acknowledge that the recording has failed (stops the warning on every reply).
    AckRecording,
    /// Put a note in the recording.
    Mark {
        /// The note (words are joined with spaces).
        #[arg(required = true, num_args = 1..)]
        text: Vec<String>,
    },
    /// Stream the state until interrupted.
    Watch {
        /// Updates per second.
        #[arg(long, default_value_t = 5.0)]
        rate: f64,
        /// Stop after this many updates.
        #[arg(long)]
        count: Option<u64>,
    },
    /// Send stdin lines as they are, print every line received.
    Raw,
}

/// `--wait` for motion commands.
#[derive(Debug, Clone, Copy, clap::Args)]
pub struct WaitArgs {
    /// Wait until the motion ends; fail unless it completes.
    #[arg(long)]
    pub wait: bool,
    /// Give up waiting after this many seconds.
    #[arg(long, default_value_t = 300.0)]
    pub wait_timeout: f64,
}

/// What can go wrong in the client.
#[derive(Debug, thiserror::Error)]
pub enum CtlError {
    /// Could not reach the daemon.
    #[error("cannot connect to {target}: {source}")]
    Connect {
        /// Socket path or address.
        target: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The token file cannot be read.
    #[error("--token-file {path}: {source}")]
    TokenFile {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// Reading or writing the connection failed.
    #[error("connection to the daemon failed: {0}")]
    Io(#[from] std::io::Error),
    /// The daemon closed the connection.
    #[error("the daemon closed the connection")]
    Closed,
    /// No reply in time.
    #[error("no reply to {cmd} within {seconds} s")]
    Timeout {
        /// The command.
        cmd: String,
        /// The limit.
        seconds: f64,
    },
    /// The daemon sent something that is not the protocol.
    #[error("unexpected message from the daemon: {0}")]
    Protocol(String),
    /// The daemon answered with an error.
    #[error("{cmd} failed: {code}: {message}")]
    Reply {
        /// The command.
        cmd: String,
        /// The error code.
        code: String,
        /// The daemon's message.
        message: String,
    },
    /// A waited-for motion did not complete.
    #[error("motion {id} {outcome}{}", message.as_deref().map(|m| format!(": {m}")).unwrap_or_default())]
    Motion {
        /// The motion.
        id: u64,
        /// How it ended (`stopped`, `faulted`, `refused`).
        outcome: String,
        /// Details.
        message: Option<String>,
    },
    /// Bad command-line values.
    #[error("{0}")]
    Usage(String),
    /// Whoever read our standard output has gone (`| head -1`): not a failure.
    #[error("standard output closed")]
    StdoutClosed,
}

impl CtlError {
    fn stdout(e: std::io::Error) -> CtlError {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            CtlError::StdoutClosed
        } else {
            CtlError::Io(e)
        }
    }
}

/// Runs `cannula ctl`.
pub fn run(args: CtlArgs) -> anyhow::Result<()> {
    match run_ctl(args) {
        // A reader that goes away (`watch | head -1`) is normal: exit quietly with status 0.
        Err(CtlError::StdoutClosed) => Ok(()),
        other => other.map_err(anyhow::Error::from),
    }
}

fn run_ctl(args: CtlArgs) -> Result<(), CtlError> {
    if !(args.timeout.is_finite() && args.timeout > 0.0) {
        return Err(CtlError::Usage(format!(
            "--timeout {}: must be positive",
            args.timeout
        )));
    }
    let mut conn = Connection::open(&args)?;
    let json_out = args.json;
    let simple = |conn: &mut Connection, cmd: &str| -> Result<(), CtlError> {
        let reply = conn.request(json!({ "cmd": cmd }))?;
        print_reply(json_out, &reply, |_| "ok".to_string())?;
        Ok(())
    };
    match args.command {
        CtlCommand::Status => {
            let reply = conn.request(json!({"cmd": "status"}))?;
            print_reply(json_out, &reply, |r| {
                match serde_json::from_value::<StatusSnapshot>(r.clone()) {
                    Ok(s) => {
                        let mut text = format_status(&s);
                        text.push_str(&format_recording(&r["recording"]));
                        text
                    }
                    Err(_) => r.to_string(),
                }
            })?;
            Ok(())
        }
        CtlCommand::Enable => simple(&mut conn, "enable"),
        CtlCommand::Disable => simple(&mut conn, "disable"),
        CtlCommand::Stop => simple(&mut conn, "stop"),
        CtlCommand::Estop => simple(&mut conn, "estop"),
        CtlCommand::ResetFault => simple(&mut conn, "reset_fault"),
        CtlCommand::AckRecording => {
            let reply = conn.request(json!({"cmd": "ack_recording"}))?;
            print_reply(json_out, &reply, |r| {
                if r["recording_failed"] == true {
                    "acknowledged: the recording has failed".into()
                } else {
                    "the recording has not failed; nothing to acknowledge".into()
                }
            })?;
            Ok(())
        }
        CtlCommand::Mark { text } => {
            let reply = conn.request(json!({"cmd": "mark", "text": text.join(" ")}))?;
            print_reply(json_out, &reply, |_| "marked".to_string())?;
            Ok(())
        }
        CtlCommand::Home(wait) => motion(&mut conn, json_out, json!({"cmd": "home"}), wait),
        CtlCommand::MoveTip {
            x,
            y,
            z,
            direction,
            roll,
            speed,
            wait,
        } => {
            let mut req = json!({"cmd": "move_tip", "position_mm": [x, y, z]});
            if let Some(d) = direction {
                req["direction"] = json!(d);
            }
            if let Some(r) = roll {
                req["roll_rad"] = json!(r);
            }
            if let Some(s) = speed {
                req["speed_mm_s"] = json!(s);
            }
            motion(&mut conn, json_out, req, wait)
        }
        CtlCommand::MoveJoints {
            beta,
            alpha,
            duration,
            wait,
        } => {
            let mut req = json!({"cmd": "move_joints", "beta_mm": beta, "alpha_rad": alpha});
            if let Some(d) = duration {
                req["duration_s"] = json!(d);
            }
            motion(&mut conn, json_out, req, wait)
        }
        CtlCommand::Jog {
            tip,
            beta,
            alpha,
            duration,
        } => {
            let req = match (tip, beta, alpha) {
                (Some(v), _, _) => json!({"cmd": "jog", "tip_velocity_mm_s": v}),
                (None, Some(b), Some(a)) => json!({"cmd": "jog", "beta_mm_s": b, "alpha_rad_s": a}),
                _ => {
                    return Err(CtlError::Usage(
                        "jog: give --tip VX VY VZ or --beta .. --alpha ..".into(),
                    ))
                }
            };
            jog(&mut conn, json_out, req, duration)
        }
        CtlCommand::Watch { rate, count } => watch(&mut conn, json_out, rate, count),
        CtlCommand::Raw => raw(conn),
    }
}

/// Starts a motion; with `--wait`, follows the state until it ends.
fn motion(
    conn: &mut Connection,
    json_out: bool,
    request: Value,
    wait: WaitArgs,
) -> Result<(), CtlError> {
    let cmd = request["cmd"].as_str().unwrap_or("?").to_string();
    let reply = conn.request(request)?;
    let id = reply.result.as_ref().and_then(|r| r["motion_id"].as_u64());
    print_reply(json_out, &reply, |_| match id {
        Some(id) => format!("motion {id} started"),
        None => "ok".into(),
    })?;
    if !wait.wait {
        return Ok(());
    }
    let id = id.ok_or_else(|| CtlError::Protocol(format!("{cmd} reply has no motion_id")))?;
    let deadline = Instant::now() + Duration::from_secs_f64(wait.wait_timeout.max(0.0));
    conn.request(json!({"cmd": "subscribe", "rate_hz": 20}))?;
    loop {
        let remaining = deadline.saturating_duration_since(Instant::now());
        if remaining.is_zero() {
            return Err(CtlError::Timeout {
                cmd: format!("{cmd} --wait"),
                seconds: wait.wait_timeout,
            });
        }
        let (line, event) = conn.next_event(remaining, &cmd)?;
        if event.get("event").and_then(Value::as_str) != Some("state") {
            continue;
        }
        let Ok(state) = serde_json::from_value::<StatusSnapshot>(event) else {
            return Err(CtlError::Protocol(line));
        };
        let Some(last) = state.last_motion.as_ref().filter(|m| m.id == id) else {
            continue;
        };
        if json_out {
            outln!("{}", line.trim_end())?;
        }
        return match last.outcome {
            MotionOutcome::Completed => {
                if !json_out {
                    outln!("motion {id} completed")?;
                }
                Ok(())
            }
            other => Err(CtlError::Motion {
                id,
                outcome: serde_json::to_value(other)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default(),
                message: last.message.clone(),
            }),
        };
    }
}

/// Jogs for `seconds`, renewing well inside the 200 ms deadman, then sends `stop`.
fn jog(
    conn: &mut Connection,
    json_out: bool,
    request: Value,
    seconds: f64,
) -> Result<(), CtlError> {
    if !(seconds.is_finite() && (0.0..=600.0).contains(&seconds)) {
        return Err(CtlError::Usage(format!(
            "jog --for {seconds}: must be within 0..=600 s"
        )));
    }
    const RENEW: Duration = Duration::from_millis(50);
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    let first = conn.request(request.clone())?;
    print_reply(json_out, &first, |r| {
        format!("jogging (motion {})", r["motion_id"])
    })?;
    while Instant::now() < end {
        std::thread::sleep(RENEW.min(end.saturating_duration_since(Instant::now())));
        let reply = conn.request(request.clone())?;
        if json_out {
            print_reply(json_out, &reply, |_| String::new())?;
        }
    }
    let reply = conn.request(json!({"cmd": "stop"}))?;
    print_reply(json_out, &reply, |_| "stopped".into())?;
    Ok(())
}

fn watch(
    conn: &mut Connection,
    json_out: bool,
    rate: f64,
    count: Option<u64>,
) -> Result<(), CtlError> {
    conn.request(json!({"cmd": "subscribe", "rate_hz": rate}))?;
    let mut seen = 0u64;
    while count.is_none_or(|c| seen < c) {
        // A stream has no deadline: the daemon may be idle but alive.
        let (line, event) = conn.next_event(Duration::from_secs(3600), "watch")?;
        let is_state = event["event"] == "state";
        if is_state {
            seen += 1;
        }
        if json_out {
            outln!("{}", line.trim_end())?;
        } else if is_state {
            match serde_json::from_value::<StatusSnapshot>(event) {
                Ok(s) => outln!("{}", format_state_line(&s))?,
                Err(_) => outln!("{}", line.trim_end())?,
            }
        } else {
            outln!("{}", line.trim_end())?;
        }
        std::io::stdout().flush().map_err(CtlError::stdout)?;
    }
    Ok(())
}

/// Sends stdin lines and prints what comes back; fails if any reply is an error.
fn raw(conn: Connection) -> Result<(), CtlError> {
    let Connection {
        reader,
        mut writer,
        timeout,
        ..
    } = conn;
    let (tx, rx) = std::sync::mpsc::channel::<bool>();
    let printer = std::thread::spawn(move || {
        let mut reader = reader;
        let mut line = String::new();
        loop {
            line.clear();
            match reader.read_line(&mut line) {
                Ok(0) | Err(_) => break,
                Ok(_) => {
                    let mut out = std::io::stdout().lock();
                    if out
                        .write_all(line.as_bytes())
                        .and_then(|()| out.flush())
                        .is_err()
                    {
                        break; // stdout closed: nobody reads the replies any more
                    }
                    drop(out);
                    if let Ok(v) = serde_json::from_str::<Value>(&line) {
                        if let Some(ok) = v.get("ok").and_then(Value::as_bool) {
                            let _ = tx.send(ok);
                        }
                    }
                }
            }
        }
    });
    let mut sent = 0usize;
    for line in std::io::stdin().lock().lines() {
        let line = line?;
        writer.write_all(line.as_bytes())?;
        writer.write_all(b"\n")?;
        writer.flush()?;
        sent += 1;
    }
    let mut failures = 0usize;
    for _ in 0..sent {
        match rx.recv_timeout(timeout) {
            Ok(true) => {}
            Ok(false) => failures += 1,
            Err(_) => {
                return Err(CtlError::Timeout {
                    cmd: "raw".into(),
                    seconds: timeout.as_secs_f64(),
                })
            }
        }
    }
    drop(writer);
    drop(printer); // Detached: it ends when the daemon closes or the process exits.
    if failures > 0 {
        return Err(CtlError::Reply {
            cmd: "raw".into(),
            code: "error_replies".into(),
            message: format!("{failures} of {sent} requests failed"),
        });
    }
    Ok(())
}

/// A blocking connection to the daemon.
struct Connection {
    reader: BufReader<Box<dyn Read + Send>>,
    writer: Box<dyn Write + Send>,
    set_timeout: Box<dyn Fn(Option<Duration>) -> std::io::Result<()>>,
    timeout: Duration,
    next_id: u64,
    json_out: bool,
    /// The daemon's reply warning (a failed recording) was shown already.
    warned: bool,
}

impl Connection {
    fn open(args: &CtlArgs) -> Result<Connection, CtlError> {
        let timeout = Duration::from_secs_f64(args.timeout);
        let mut conn = match &args.tcp {
            Some(addr) => {
                let connect_err = |source| CtlError::Connect {
                    target: addr.clone(),
                    source,
                };
                let stream = TcpStream::connect(addr).map_err(connect_err)?;
                stream.set_nodelay(true).map_err(connect_err)?;
                let read = stream.try_clone().map_err(connect_err)?;
                let timeout_handle = stream.try_clone().map_err(connect_err)?;
                Connection {
                    reader: BufReader::new(Box::new(read)),
                    writer: Box::new(stream),
                    set_timeout: Box::new(move |t| timeout_handle.set_read_timeout(t)),
                    timeout,
                    next_id: 1,
                    json_out: args.json,
                    warned: false,
                }
            }
            None => {
                let target = args.socket.display().to_string();
                let connect_err = |source| CtlError::Connect {
                    target: target.clone(),
                    source,
                };
                let stream = UnixStream::connect(&args.socket).map_err(connect_err)?;
                let read = stream.try_clone().map_err(connect_err)?;
                let timeout_handle = stream.try_clone().map_err(connect_err)?;
                Connection {
                    reader: BufReader::new(Box::new(read)),
                    writer: Box::new(stream),
                    set_timeout: Box::new(move |t| timeout_handle.set_read_timeout(t)),
                    timeout,
                    next_id: 1,
                    json_out: args.json,
                    warned: false,
                }
            }
        };
        if args.tcp.is_some() {
            let path = args
                .token_file
                .clone()
                .ok_or_else(|| CtlError::Usage("--tcp needs --token-file".into()))?;
            let token = std::fs::read_to_string(&path)
                .map_err(|source| CtlError::TokenFile { path, source })?;
            // The auth reply is not printed, even with --json: it is not what the user asked.
            conn.request(json!({"cmd": "auth", "token": token.trim()}))?;
        }
        Ok(conn)
    }

    /// Sends a request with a fresh id and waits for its reply; an error reply is an `Err`.
    fn request(&mut self, mut request: Value) -> Result<Reply, CtlError> {
        let id = self.next_id;
        self.next_id += 1;
        request["id"] = json!(id);
        let cmd = request["cmd"].as_str().unwrap_or("?").to_string();
        let mut line = request.to_string();
        line.push('\n');
        if let Err(e) = self
            .writer
            .write_all(line.as_bytes())
            .and_then(|()| self.writer.flush())
        {
            // The daemon may have answered and closed before reading (`busy`): show that.
            return Err(self
                .refusal_after_write_error(&cmd)
                .unwrap_or(CtlError::Io(e)));
        }
        let deadline = Instant::now() + self.timeout;
        loop {
            let remaining = deadline.saturating_duration_since(Instant::now());
            if remaining.is_zero() {
                return Err(CtlError::Timeout {
                    cmd,
                    seconds: self.timeout.as_secs_f64(),
                });
            }
            let (text, value) = self.next_event(remaining, &cmd)?;
            if value.get("ok").is_none() {
                continue; // an event of an earlier subscription
            }
            let reply: Reply =
                serde_json::from_value(value).map_err(|_| CtlError::Protocol(text.clone()))?;
            // A null id answers a line the daemon could not read (or `busy` before reading):
            // one request is in flight, so it is this one's.
            if reply.id != json!(id) && !(reply.id.is_null() && reply.error.is_some()) {
                continue;
            }
            self.show_warning(&reply);
            if let Some(error) = &reply.error {
                if self.json_out {
                    outln!("{}", text.trim_end())?;
                }
                let code = serde_json::to_value(error.code)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default();
                return Err(CtlError::Reply {
                    cmd,
                    code,
                    message: error.message.clone(),
                });
            }
            return Ok(reply);
        }
    }

    /// Shows the daemon's reply warning on stderr, once per `cannula ctl` run.
    fn show_warning(&mut self, reply: &Reply) {
        if let (false, Some(w)) = (self.warned, &reply.warning) {
            self.warned = true;
            eprintln!("warning: {w}");
        }
    }

    /// After a failed write: the daemon's error reply if it sent one before closing.
    fn refusal_after_write_error(&mut self, cmd: &str) -> Option<CtlError> {
        let (text, value) = self.next_event(Duration::from_millis(500), cmd).ok()?;
        let reply: Reply = serde_json::from_value(value).ok()?;
        let error = reply.error?;
        if self.json_out {
            let _ = outln!("{}", text.trim_end());
        }
        Some(CtlError::Reply {
            cmd: cmd.to_string(),
            code: serde_json::to_value(error.code)
                .ok()
                .and_then(|v| v.as_str().map(str::to_string))
                .unwrap_or_default(),
            message: error.message,
        })
    }

    /// The next line from the daemon as text and JSON, waiting at most `timeout`.
    fn next_event(&mut self, timeout: Duration, cmd: &str) -> Result<(String, Value), CtlError> {
        (self.set_timeout)(Some(timeout.max(Duration::from_millis(1))))?;
        let mut line = String::new();
        match self.reader.read_line(&mut line) {
            Ok(0) => Err(CtlError::Closed),
            Ok(_) => {
                let value =
                    serde_json::from_str(&line).map_err(|_| CtlError::Protocol(line.clone()))?;
                Ok((line, value))
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                Err(CtlError::Timeout {
                    cmd: cmd.to_string(),
                    seconds: timeout.as_secs_f64(),
                })
            }
            Err(e) => Err(e.into()),
        }
    }
}

/// Prints a success reply: raw with `--json`, else `human(result)` (skipped when empty).
fn print_reply(
    json_out: bool,
    reply: &Reply,
    human: impl FnOnce(&Value) -> String,
) -> Result<(), CtlError> {
    if json_out {
        outln!("{}", serde_json::to_string(reply).unwrap_or_default())?;
    } else {
        let text = human(reply.result.as_ref().unwrap_or(&Value::Null));
        if !text.is_empty() {
            outln!("{text}")?;
        }
    }
    Ok(())
}

/// The `recording` line of `cannula ctl status` (from the daemon's `recording` field).
fn format_recording(recording: &Value) -> String {
    if recording.get("enabled") == Some(&Value::Bool(false)) {
        return "\nrecording   off".into();
    }
    match recording.get("ok").and_then(Value::as_bool) {
        Some(true) => "\nrecording   ok".into(),
        Some(false) => format!(
            "\nrecording   FAILED: {} ({})",
            recording["error"].as_str().unwrap_or("unknown error"),
            if recording["acknowledged"] == true {
                "acknowledged"
            } else {
                "not acknowledged: `cannula ctl ack-recording`"
            }
        ),
        None => String::new(),
    }
}

fn fmt_vec(v: &[f64], decimals: usize) -> String {
    let parts: Vec<String> = v.iter().map(|x| format!("{x:.decimals$}")).collect();
    format!("[{}]", parts.join(", "))
}

fn fmt_pose(p: &Option<crate::server::TipPose>) -> String {
    match p {
        None => "unknown".into(),
        Some(p) => format!(
            "{} mm, direction {}, roll {:.3} rad",
            fmt_vec(&p.position_mm, 2),
            fmt_vec(&p.direction, 3),
            p.roll_rad
        ),
    }
}

/// The multi-line `cannula ctl status` summary.
pub fn format_status(s: &StatusSnapshot) -> String {
    let mut flags = vec![if s.enabled { "enabled" } else { "disabled" }];
    if s.homed {
        flags.push("homed");
    }
    let motion = match &s.motion {
        None => "none".to_string(),
        Some(m) => format!(
            "{} #{}{}",
            m.kind.as_str(),
            m.id,
            if m.stopping {
                " (stopping)".to_string()
            } else {
                m.progress
                    .map(|p| format!(" ({:.0}%)", p * 100.0))
                    .unwrap_or_default()
            }
        ),
    };
    let last = match &s.last_motion {
        None => "none".to_string(),
        Some(m) => format!(
            "{} #{} {}{}",
            m.kind.as_str(),
            m.id,
            m.outcome.as_str(),
            m.message
                .as_deref()
                .map(|t| format!(": {t}"))
                .unwrap_or_default()
        ),
    };
    format!(
        "mode        {} ({})\nmotion      {motion}\nlast motion {last}\nfault       {}\ntip         {}\ntarget tip  {}\nbeta_mm     {}\nalpha_rad   {}\ncycle       {} (t = {:.3} s)",
        s.mode.as_str(),
        flags.join(", "),
        s.fault.as_deref().unwrap_or("none"),
        fmt_pose(&s.tip),
        fmt_pose(&s.target_tip),
        fmt_vec(&s.joints.beta_mm, 2),
        fmt_vec(&s.joints.alpha_rad, 3),
        s.cycle,
        s.time_s,
    )
}

/// One line per `watch` update.
pub fn format_state_line(s: &StatusSnapshot) -> String {
    let tip = s
        .tip
        .map(|t| fmt_vec(&t.position_mm, 2))
        .unwrap_or_else(|| "-".into());
    let motion = s
        .motion
        .as_ref()
        .map(|m| format!("{}#{}", m.kind.as_str(), m.id))
        .unwrap_or_else(|| "-".into());
    let fault = s
        .fault
        .as_deref()
        .map(|f| format!(" fault={f:?}"))
        .unwrap_or_default();
    format!(
        "t={:.3}s cycle={} mode={} motion={motion} tip_mm={tip} beta_mm={} alpha_rad={}{fault}",
        s.time_s,
        s.cycle,
        s.mode.as_str(),
        fmt_vec(&s.joints.beta_mm, 2),
        fmt_vec(&s.joints.alpha_rad, 3),
    )
}
