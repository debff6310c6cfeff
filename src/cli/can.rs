//! `cannula can dump` and `cannula can send`: candump/cansend for any bus spec, for operators
//! and test scripts (they work on inproc, udp:// and SocketCAN alike).

use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::Context;

use crate::can::{Bus, BusSpec, CanError, ErrorKind, Frame, Received};

#[derive(Debug, clap::Args)]
pub struct CanArgs {
    #[command(subcommand)]
    command: CanCommand,
}

#[derive(Debug, clap::Subcommand)]
enum CanCommand {
    /// Print every frame on the bus as `(seconds.micros) BUS ID#DATA`, like `candump -L`.
    Dump {
        /// The bus: can0, vcan0, inproc, inproc:NAME, udp://239.74.163.2:43113.
        #[arg(long)]
        bus: BusSpec,
        /// Stop after this many frames.
        #[arg(long)]
        count: Option<u64>,
        /// Stop after this many seconds.
        #[arg(long)]
        timeout: Option<f64>,
    },
    /// Send frames written as in cansend: 601#2B17100064000000, 080#, 701#R1.
    Send {
        /// The bus: can0, vcan0, inproc, inproc:NAME, udp://239.74.163.2:43113.
        #[arg(long)]
        bus: BusSpec,
        /// Milliseconds to wait between frames.
        #[arg(long, default_value_t = 0)]
        gap_ms: u64,
        /// The frames, in order.
        #[arg(required = true)]
        frames: Vec<Frame>,
    },
}

pub fn run(args: CanArgs) -> anyhow::Result<()> {
    match args.command {
        CanCommand::Dump {
            bus,
            count,
            timeout,
        } => {
            let timeout = match timeout {
                Some(s) if !(s.is_finite() && s >= 0.0) => {
                    anyhow::bail!("--timeout must be a number of seconds >= 0, got {s}")
                }
                Some(s) => Some(Duration::from_secs_f64(s)),
                None => None,
            };
            let mut bus = bus.open()?;
            eprintln!("listening on {}", bus.name());
            let stdout = std::io::stdout();
            dump(bus.as_mut(), count, timeout, &mut stdout.lock())
        }
        CanCommand::Send {
            bus,
            gap_ms,
            frames,
        } => {
            let mut bus = bus.open()?;
            for (i, frame) in frames.iter().enumerate() {
                if i > 0 && gap_ms > 0 {
                    std::thread::sleep(Duration::from_millis(gap_ms));
                }
                send_retrying(bus.as_mut(), frame)
                    .with_context(|| format!("sending {frame} on {}", bus.name()))?;
            }
            Ok(())
        }
    }
}

/// Send, waiting up to a second while the transmit queue is full.
fn send_retrying(bus: &mut dyn Bus, frame: &Frame) -> Result<(), CanError> {
    let start = Instant::now();
    loop {
        match bus.send(frame) {
            Err(e) if e.kind() == ErrorKind::TxBusy && start.elapsed() < Duration::from_secs(1) => {
                std::thread::sleep(Duration::from_millis(1))
            }
            other => return other,
        }
    }
}

/// One `candump -L` style line for a received frame.
pub fn format_line(bus: &str, r: &Received) -> String {
    let nanos = r.timestamp.as_nanos();
    format!(
        "({}.{:06}) {bus} {}",
        nanos / 1_000_000_000,
        nanos % 1_000_000_000 / 1000,
        r.frame
    )
}

/// Print frames until `count` frames or `timeout` (if given). Bus faults, lost frames and bad
/// datagrams are printed and dumping goes on; transport failures end it with an error.
pub fn dump(
    bus: &mut dyn Bus,
    count: Option<u64>,
    timeout: Option<Duration>,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    let start = Instant::now();
    let mut seen = 0u64;
    while count.is_none_or(|c| seen < c) {
        let wait = match timeout {
            Some(t) => match t.checked_sub(start.elapsed()) {
                Some(left) if !left.is_zero() => left.min(Duration::from_millis(500)),
                _ => break,
            },
            None => Duration::from_millis(500),
        };
        match bus.recv_timeout(wait) {
            Ok(Some(r)) => {
                writeln!(out, "{}", format_line(bus.name(), &r))?;
                out.flush()?;
                seen += 1;
            }
            Ok(None) => {}
            Err(e) if e.is_recoverable() => {
                writeln!(out, "{} error: {e}", bus.name())?;
                out.flush()?;
            }
            Err(e) => return Err(e.into()),
        }
    }
    Ok(())
}
