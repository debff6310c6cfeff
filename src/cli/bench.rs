//! `cannula bench loop`: the full daemon (fixed-rate loop, simulated drives on the in-process
//! bus, recording to a temp dir, operator handle) driven through a realistic pattern for a set
//! time, then its timing: wake-up lateness, cycle compute, IK, overruns and the worst stall,
//! recorder drops, and whether SCHED_FIFO and mlockall were granted.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;

use super::run::{load, motion, print_report, runtime, start, OPERATOR};
use crate::control::daemon::{wait_until, DaemonOptions};
use crate::control::vocabulary::{Command, Mode, MotionOutcome, MoveTip};
use crate::server::Controller;

/// `cannula bench ...`
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub what: BenchCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum BenchCommand {
    /// The control loop on the built-in simulator: timing percentiles, overruns, drops.
    Loop(LoopArgs),
}

#[derive(Debug, clap::Args)]
pub struct LoopArgs {
    /// How long to run the pattern (after enable and home).
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
    /// The robot description.
    #[arg(long, default_value = "config/default.toml")]
    pub config: PathBuf,
    /// Loop rate (overrides control.rate_hz).
    #[arg(long)]
    pub rate: Option<f64>,
    /// Tip excursion of the back-and-forth move_tip pattern (mm, along z).
    #[arg(long, default_value_t = 3.0)]
    pub stroke_mm: f64,
    /// Do not ask for SCHED_FIFO and mlockall.
    #[arg(long)]
    pub no_realtime: bool,
}

pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    match args.what {
        BenchCommand::Loop(args) => bench_loop(args),
    }
}

fn bench_loop(args: LoopArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.seconds.is_finite() && args.seconds > 0.0,
        "--seconds must be positive, got {}",
        args.seconds
    );
    let (mut config, text, warnings) = load(&args.config)?;
    if let Some(rate) = args.rate {
        config.control.rate_hz = rate;
        config
            .control
            .validate(config.tubes.len())
            .map_err(|e| anyhow::anyhow!("--rate: {e}"))?;
    }
    // The recording only exercises the recorder (its drops count); it is removed afterwards.
    let records = std::env::temp_dir().join(format!("cannula-bench-{}", std::process::id()));
    std::fs::create_dir_all(&records).with_context(|| format!("creating {}", records.display()))?;
    let _cleanup = RemoveOnDrop(records.clone());
    config.recording.directory = records.clone();
    config.recording.enabled = true;
    let rate_hz = config.control.rate_hz;
    let realtime = !args.no_realtime;
    let fifo = config.control.fifo_priority;
    let lock = config.control.lock_memory;
    let options = DaemonOptions {
        simulate: true,
        realtime,
        warnings,
        ..DaemonOptions::new(config, text)
    };
    runtime()?.block_on(async move {
        println!(
            "bench loop: {rate_hz} Hz, simulated drives, recording to a temp dir; home, then \
             move_tip +/-{} mm for {} s",
            args.stroke_mm, args.seconds
        );
        let daemon = start(options).await?;
        let handle = daemon.handle();
        let pattern = async {
            anyhow::ensure!(
                handle.wait_first_status(Duration::from_secs(2)).await,
                "the control loop did not start"
            );
            handle
                .execute(OPERATOR, Command::Enable)
                .await
                .map_err(|e| anyhow::anyhow!("enable refused: {}", e.message))?;
            anyhow::ensure!(
                wait_until(&handle, Duration::from_secs(5), |s| s.mode == Mode::Hold).await,
                "the drives did not enable"
            );
            let (outcome, why, _) = motion(&handle, Command::Home, Duration::from_secs(60)).await?;
            anyhow::ensure!(
                outcome == MotionOutcome::Completed,
                "home ended {outcome:?}: {why:?}"
            );
            let base = handle.latest().context("no status")?.tip_position_mm;
            let started = Instant::now();
            let mut moves = 0u32;
            while started.elapsed().as_secs_f64() < args.seconds {
                let dz = if moves.is_multiple_of(2) {
                    args.stroke_mm
                } else {
                    0.0
                };
                let command = Command::MoveTip(MoveTip {
                    position_mm: [base.x, base.y, base.z + dz],
                    direction: None,
                    roll_rad: None,
                    speed_mm_s: None,
                });
                let (outcome, why, _) = motion(&handle, command, Duration::from_secs(60)).await?;
                anyhow::ensure!(
                    outcome == MotionOutcome::Completed,
                    "move_tip {moves} ended {outcome:?}: {why:?}"
                );
                moves += 1;
            }
            anyhow::Ok(moves)
        };
        let moves = pattern.await;
        let report = daemon.shutdown().await?;
        let moves = moves?;
        println!("pattern: {moves} move_tip motions completed");
        print_report(&report);
        let refused = |what: &str| report.realtime_warnings.iter().any(|w| w.contains(what));
        let grant = |asked: bool, what: &str| match (asked, refused(what)) {
            (false, _) => "not requested",
            (true, false) => "granted",
            (true, true) => "refused",
        };
        println!(
            "realtime: SCHED_FIFO priority {fifo}: {}; mlockall: {}",
            grant(realtime && fifo > 0, "SCHED_FIFO"),
            grant(realtime && lock, "mlockall")
        );
        if let Some(rec) = &report.recording {
            let st = &rec.stats;
            let drops = st.state_dropped + st.can_dropped + st.event_dropped + st.async_dropped;
            println!("recorder drops: {drops} (the bench's recording is temporary and removed)");
        }
        Ok(())
    })
}

/// Removes the bench's temporary recording directory, however the bench ends.
struct RemoveOnDrop(PathBuf);

impl Drop for RemoveOnDrop {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
