//! The `cannula` binary: parses arguments, sets up logging, and hands over to the library.

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(name = "cannula", version, about = "Active cannula controller")]
struct Cli {
    /// Log filter (overrides RUST_LOG), e.g. "info" or "cannula=debug".
    #[arg(long, global = true)]
    log_level: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Kinematics: forward, inverse and the design check, as JSON lines.
    Kin(cannula::cli::kin::KinArgs),
    /// Simulated CiA 402 motor drives on a CAN bus.
    Sim(cannula::cli::sim::SimArgs),
    /// Turn a recording left by a crash (NAME.mcap.partial) into a valid NAME.mcap.
    Recover(cannula::cli::recover::RecoverArgs),
    /// Review a recorded run: summary, plots, HTML report, CSV export.
    Review(cannula::cli::review::ReviewArgs),
}

fn init_tracing(level: Option<&str>) {
    use tracing_subscriber::EnvFilter;
    let filter = match level {
        Some(l) => EnvFilter::new(l),
        None => EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")),
    };
    // Logs go to stderr: stdout carries the JSON lines of the kin commands.
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    init_tracing(cli.log_level.as_deref());
    match cli.command {
        Command::Kin(args) => cannula::cli::kin::run(args),
        Command::Sim(args) => cannula::cli::sim::run(args),
        Command::Recover(args) => cannula::cli::recover::run(args),
        Command::Review(args) => cannula::cli::review::run(args),
    }
}
