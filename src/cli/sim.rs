//! `cannula sim ...`: simulated CiA 402 drives on a CAN bus, until SIGINT or SIGTERM.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;

use crate::can::BusSpec;
use crate::sim::{FaultKind, FaultSpec, Injection, SimFile, SimRunner};

#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// The bus: can0, vcan0, inproc[:NAME], udp://239.74.163.2:43113.
    #[arg(long)]
    pub bus: BusSpec,
    /// TOML file with `[[axes]]` and `[sim]` (other tables are ignored); without it, the bench's
    /// six default axes.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Simulate only these node ids (comma-separated), e.g. `--nodes 1,2,3`.
    #[arg(long, value_delimiter = ',')]
    pub nodes: Vec<u8>,
    /// Inject a fault: NODE:KIND@SECONDS, KIND one of drive, heartbeat-stop, mute
    /// (repeatable), e.g. `--fault 3:drive@1.5`.
    #[arg(long = "fault")]
    pub faults: Vec<String>,
    /// Inject a fault when the simulator receives SIGUSR1: NODE:KIND (repeatable; all fire on
    /// each signal), e.g. `--fault-on-usr1 3:drive`. For tests that must fault mid-move whatever
    /// the machine's speed, where `--fault NODE:KIND@SECONDS` cannot tell when the move is.
    #[arg(long = "fault-on-usr1")]
    pub faults_on_usr1: Vec<String>,
    /// Probability that a frame is lost, 0-1 (overrides `sim.drop_rate`).
    #[arg(long)]
    pub drop_rate: Option<f64>,
    /// Seed of the frame-loss generator (overrides `sim.seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Delay SDO responses and TPDOs by this many ms (overrides `sim.response_delay_ms`).
    #[arg(long)]
    pub response_delay_ms: Option<f64>,
}

pub fn run(args: SimArgs) -> anyhow::Result<()> {
    let mut file = match &args.config {
        Some(path) => SimFile::load(path)?,
        None => SimFile::default(),
    };
    for spec in &args.faults {
        file.sim.faults.push(FaultSpec::parse(spec)?);
    }
    if let Some(rate) = args.drop_rate {
        file.sim.drop_rate = rate;
    }
    if let Some(seed) = args.seed {
        file.sim.seed = seed;
    }
    if let Some(delay) = args.response_delay_ms {
        file.sim.response_delay_ms = delay;
    }
    // Same NODE:KIND syntax as --fault, without the time.
    let on_usr1 = args
        .faults_on_usr1
        .iter()
        .map(|spec| {
            let f = FaultSpec::parse(&format!("{spec}@0"))
                .with_context(|| format!("--fault-on-usr1 {spec:?}"))?;
            Ok(match f.kind {
                FaultKind::Drive => Injection::DriveFault {
                    node: f.node,
                    code: crate::canopen::emcy::code::CONTINUOUS_OVER_CURRENT,
                },
                FaultKind::HeartbeatStop => Injection::StopHeartbeat { node: f.node },
                FaultKind::Mute => Injection::Mute { node: f.node },
            })
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut nodes = file.nodes()?;
    if !args.nodes.is_empty() {
        for id in &args.nodes {
            if !nodes.iter().any(|n| n.axis.node_id == *id) {
                anyhow::bail!("--nodes: node {id} is not among the configured axes");
            }
        }
        nodes.retain(|n| args.nodes.contains(&n.axis.node_id));
    }
    let bus = args
        .bus
        .open()
        .with_context(|| format!("cannot open bus {}", args.bus))?;
    for n in &nodes {
        tracing::info!(node = n.axis.node_id, axis = %n.axis, "simulating drive");
    }
    let handle = SimRunner::new(bus, nodes)?.spawn()?;

    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the signal handler runtime")?;
    runtime.block_on(async {
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = signal(SignalKind::terminate()).context("cannot watch SIGTERM")?;
        let mut int = signal(SignalKind::interrupt()).context("cannot watch SIGINT")?;
        let mut usr1 = signal(SignalKind::user_defined1()).context("cannot watch SIGUSR1")?;
        let mut check = tokio::time::interval(Duration::from_millis(100));
        loop {
            tokio::select! {
                _ = term.recv() => break,
                _ = int.recv() => break,
                _ = usr1.recv() => for injection in &on_usr1 {
                    tracing::info!(?injection, "SIGUSR1: injecting");
                    handle.inject(*injection);
                },
                _ = check.tick() => if handle.is_finished() { break },
            }
        }
        anyhow::Ok(())
    })?;
    handle.stop()?;
    Ok(())
}
