//! The `cannula` binary: parses arguments, sets up logging, and hands over to the library.

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(name = "cannula", version, about = "Active cannula controller")]
struct Cli {
    /// Log filter (overrides RUST_LOG), e.g. "info" or "cannula=debug".
    #[arg(long, global = true)]
    log_level: Option<String>,
    /// Log format on stderr: readable lines for people, or one JSON object per line.
    #[arg(long, global = true, value_enum, default_value_t = LogFormat::Human)]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Kinematics: forward, inverse and the design check, as JSON lines.
    Kin(cannula::cli::kin::KinArgs),
    /// The controller daemon: drives the stages at a fixed rate, serves the operator socket.
    Run(cannula::cli::run::RunArgs),
    /// The daemon on the built-in simulator: a short tour of tip poses, recorded to MCAP.
    Demo(cannula::cli::run::DemoArgs),
    /// Simulated CiA 402 motor drives on a CAN bus.
    Sim(cannula::cli::sim::SimArgs),
    /// CAN bus tools: dump and send frames on any bus (candump/cansend notation).
    Can(cannula::cli::can::CanArgs),
    /// CANopen master runs: bring up the drives on a bus and move them (JSON lines).
    Drives(cannula::cli::drives::DrivesArgs),
    /// Turn a recording left by a crash (NAME.mcap.partial) into a valid NAME.mcap.
    Recover(cannula::cli::recover::RecoverArgs),
    /// Operator client: talk to a running daemon (status, moves, jog, watch, raw).
    Ctl(cannula::cli::ctl::CtlArgs),
    /// Review a recorded run: summary, plots, HTML report, CSV export.
    Review(cannula::cli::review::ReviewArgs),
    /// Fit the kinematic model to measured tip positions; optionally write the calibrated config.
    Calibrate(cannula::cli::calibrate::CalibrateArgs),
    /// Benchmarks: `bench loop` times the control loop on the built-in simulator.
    Bench(cannula::cli::bench::BenchArgs),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum LogFormat {
    Human,
    Json,
}

fn init_tracing(level: Option<&str>, format: LogFormat) {
    use tracing_subscriber::EnvFilter;
    let filter = match level {
        Some(l) => EnvFilter::new(l),
        None => EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")),
    };
    // Logs go to stderr: stdout carries the JSON lines of the kin commands.
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Human => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    init_tracing(cli.log_level.as_deref(), cli.log_format);
    match cli.command {
        Command::Kin(args) => cannula::cli::kin::run(args),
        Command::Run(args) => cannula::cli::run::run(args),
        Command::Demo(args) => cannula::cli::run::demo(args),
        Command::Sim(args) => cannula::cli::sim::run(args),
        Command::Can(args) => cannula::cli::can::run(args),
        Command::Drives(args) => cannula::cli::drives::run(args),
        Command::Recover(args) => cannula::cli::recover::run(args),
        Command::Ctl(args) => cannula::cli::ctl::run(args),
        Command::Review(args) => cannula::cli::review::run(args),
        Command::Bench(args) => cannula::cli::bench::run(args),
        Command::Calibrate(args) => cannula::cli::calibrate::run(args),
    }
}
