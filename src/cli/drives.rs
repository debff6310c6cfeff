//! `cannula drives run`: a small CANopen master run for operators and HIL scripts. Brings up the
//! drives on a bus (NMT, SDO configuration, CSP, enable), moves each by a smooth profile, and
//! prints one JSON line per drive with what it measured; exits non-zero on any fault.

use std::time::{Duration, Instant};

use anyhow::Context;

use crate::can::BusSpec;
use crate::canopen::NodeId;
use crate::drives::{DriveEvent, DriveNetwork, NetworkConfig};

#[derive(Debug, clap::Args)]
pub struct DrivesArgs {
    #[command(subcommand)]
    command: DrivesCommand,
}

#[derive(Debug, clap::Subcommand)]
enum DrivesCommand {
    /// Bring the drives up into CSP, move each by --move-counts and back, report as JSON lines.
    Run {
        /// The bus: can0, vcan0, inproc:NAME, udp://239.74.163.2:43113.
        #[arg(long)]
        bus: BusSpec,
        /// Drive node ids (comma-separated).
        #[arg(long, value_delimiter = ',', default_value = "1,2,3,4,5,6")]
        nodes: Vec<u8>,
        /// Cycle (SYNC) period in milliseconds.
        #[arg(long, default_value_t = 2.0)]
        cycle_ms: f64,
        /// Duration of the move out (and of the move back), seconds.
        #[arg(long, default_value_t = 1.0)]
        seconds: f64,
        /// Amplitude of the move, drive counts.
        #[arg(long, default_value_t = 2000)]
        move_counts: i32,
        /// Also run the simulated drives (default axes) in this process, on a second endpoint
        /// of the same bus (e.g. `--bus inproc:demo --with-sim`).
        #[arg(long)]
        with_sim: bool,
    },
}

pub fn run(args: DrivesArgs) -> anyhow::Result<()> {
    let DrivesCommand::Run {
        bus,
        nodes,
        cycle_ms,
        seconds,
        move_counts,
        with_sim,
    } = args.command;
    if !(cycle_ms.is_finite() && cycle_ms > 0.0) {
        anyhow::bail!("--cycle-ms must be a positive number of milliseconds, got {cycle_ms}");
    }
    if !(seconds.is_finite() && seconds > 0.0) {
        anyhow::bail!("--seconds must be positive, got {seconds}");
    }
    let nodes: Vec<NodeId> = nodes
        .iter()
        .map(|&id| NodeId::new(id).with_context(|| format!("--nodes: {id}")))
        .collect::<Result<_, _>>()?;
    let cycle = Duration::from_secs_f64(cycle_ms / 1000.0);

    let _sim = if with_sim {
        let axes: Vec<_> = crate::sim::config::default_axes()
            .into_iter()
            .filter(|a| nodes.iter().any(|n| n.get() == a.node_id))
            .map(crate::sim::NodeConfig::new)
            .collect();
        let endpoint = bus.open().context("opening the simulator's bus endpoint")?;
        Some(crate::sim::SimRunner::new(endpoint, axes)?.spawn()?)
    } else {
        None
    };

    let endpoint = bus.open().context("opening the master's bus endpoint")?;
    let mut net = DriveNetwork::new(endpoint, NetworkConfig::new(nodes.clone(), cycle))?;
    let started = Instant::now();
    net.bring_up().context("bring-up")?;
    let bring_up_s = started.elapsed().as_secs_f64();
    tracing::info!(
        drives = net.len(),
        bring_up_s,
        "all drives in operation enabled (CSP)"
    );

    let start: Vec<i32> = (0..net.len())
        .filter_map(|i| net.status(i).map(|s| s.actual_position))
        .collect();
    let steps = (seconds / cycle.as_secs_f64()).ceil() as usize;
    let mut max_error = vec![0i64; net.len()];
    let mut events: Vec<DriveEvent> = Vec::new();
    let mut targets = vec![0i32; net.len()];
    let mut next = Instant::now();
    // Out, back, then a short hold to let the stages settle.
    for k in 0..(2 * steps + steps / 4) {
        let phase = (k.min(2 * steps) as f64) / steps as f64; // 0..2
        let shape = (1.0 - (std::f64::consts::PI * phase).cos()) / 2.0;
        for (t, s) in targets.iter_mut().zip(&start) {
            *t = s + (move_counts as f64 * shape).round() as i32;
        }
        net.set_targets(&targets);
        net.exchange(Instant::now())?;
        events.extend_from_slice(net.events());
        for (i, e) in max_error.iter_mut().enumerate() {
            if let Some(s) = net.status(i) {
                *e = (*e).max((s.target_position as i64 - s.actual_position as i64).abs());
            }
        }
        next += cycle;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            next = now;
        }
    }
    for i in 0..net.len() {
        let Some(s) = net.status(i) else { continue };
        let line = serde_json::json!({
            "node": s.node,
            "state": s.state.map(|st| st.name()),
            "start_counts": start[i],
            "end_counts": s.actual_position,
            "max_tracking_error_counts": max_error[i],
            "last_emcy": s.last_emcy.map(|e| format!("0x{:04X} {}", e.code, e.name())),
            "heartbeat_lost": s.heartbeat_lost,
            "bring_up_s": bring_up_s,
        });
        println!("{line}");
    }
    let still_enabled = net.shutdown().context("shutdown")?;
    if !still_enabled.is_empty() {
        anyhow::bail!("drives {still_enabled:?} did not disable in time at shutdown");
    }
    let faults: Vec<_> = events
        .iter()
        .filter(|e| {
            matches!(
                e,
                DriveEvent::Fault { .. }
                    | DriveEvent::HeartbeatLost { .. }
                    | DriveEvent::TransitionFailed { .. }
                    | DriveEvent::UnexpectedBootUp { .. }
            )
        })
        .collect();
    if !faults.is_empty() {
        anyhow::bail!("the run saw faults: {faults:?}");
    }
    Ok(())
}
