//! `cannula run`, `cannula demo` and `cannula bench loop`: the controller daemon, a tour of tip
//! poses on the built-in simulator, and the loop's timing benchmark.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;

use crate::config::Config;
use crate::control::command::LoopStatus;
use crate::control::daemon::{wait_until, Daemon, DaemonOptions, RunReport};
use crate::control::handle::LoopHandle;
use crate::control::rt::Percentiles;
use crate::control::vocabulary::{Command, Mode, MotionOutcome, MoveTip, Outcome};
use crate::server::{Controller, Origin, Server, Transport};

/// `cannula run`: the daemon.
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// The robot description (tubes, stages, bus, control, safety, server, recording).
    #[arg(long, default_value = "config/default.toml")]
    pub config: PathBuf,
    /// Drive the built-in simulated drives (in-process) instead of the configured bus.
    #[arg(long)]
    pub sim: bool,
    /// The operator socket (overrides server.socket_path).
    #[arg(long)]
    pub socket: Option<PathBuf>,
    /// Where to record (overrides recording.directory).
    #[arg(long)]
    pub record_dir: Option<PathBuf>,
    /// Do not record this run.
    #[arg(long)]
    pub no_record: bool,
    /// Do not ask for SCHED_FIFO and mlockall.
    #[arg(long)]
    pub no_realtime: bool,
    /// Where the lock files go that keep a second daemon off this bus and socket (default
    /// /run/cannula, else $XDG_RUNTIME_DIR/cannula, else /tmp/cannula-UID).
    #[arg(long, env = "CANNULA_RUN_DIR")]
    pub run_dir: Option<PathBuf>,
    /// Tests only: stall the start-up this long on the loop thread before bring-up and on the
    /// starting thread after it (the drives must not miss the master's heartbeat).
    #[arg(long, hide = true, default_value_t = 0, value_parser = clap::value_parser!(u64).range(0..=60_000))]
    pub test_startup_stall_ms: u64,
}

pub(crate) fn load(path: &PathBuf) -> anyhow::Result<(Config, String, Vec<String>)> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read the configuration {}", path.display()))?;
    let (config, warnings) =
        Config::from_toml_str(&text).with_context(|| format!("in {}", path.display()))?;
    let warnings: Vec<String> = warnings
        .iter()
        .map(|w| format!("{}: {w}", path.display()))
        .collect();
    for w in &warnings {
        tracing::warn!("{w}");
    }
    Ok((config, text, warnings))
}

pub(crate) fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")
}

pub(crate) async fn start(options: DaemonOptions) -> anyhow::Result<Daemon> {
    let runtime = tokio::runtime::Handle::current();
    tokio::task::spawn_blocking(move || Daemon::start(options, &runtime)).await?
}

async fn shutdown_signal() {
    use tokio::signal::unix::{signal, SignalKind};
    let (Ok(mut term), Ok(mut int)) = (
        signal(SignalKind::terminate()),
        signal(SignalKind::interrupt()),
    ) else {
        // Without signal handlers the daemon could not stop cleanly: wait forever instead of
        // stopping at once.
        std::future::pending::<()>().await;
        return;
    };
    tokio::select! {
        _ = term.recv() => tracing::info!("SIGTERM: shutting down"),
        _ = int.recv() => tracing::info!("SIGINT: shutting down"),
    }
}

/// Exit status of `cannula run` when the run itself ended cleanly (drives stopped and disabled)
/// but its recording is incomplete: the recorder failed (e.g. the disk filled).
pub const EXIT_RECORDING_INCOMPLETE: i32 = 3;

/// SIGUSR1 is an emergency stop that needs no free operator connection: `kill -USR1 <pid>`
/// quick-stops every drive, like `cannula ctl estop`.
async fn estop_on_sigusr1(handle: LoopHandle) {
    use tokio::signal::unix::{signal, SignalKind};
    let Ok(mut usr1) = signal(SignalKind::user_defined1()) else {
        tracing::error!("cannot install the SIGUSR1 (estop) handler");
        return;
    };
    while usr1.recv().await.is_some() {
        tracing::warn!("SIGUSR1: emergency stop");
        if let Err(e) = handle.execute(OPERATOR, Command::Estop).await {
            tracing::error!("SIGUSR1 estop refused: {}", e.message);
        }
    }
}

pub fn run(args: RunArgs) -> anyhow::Result<()> {
    let (mut config, text, warnings) = load(&args.config)?;
    if let Some(socket) = args.socket {
        config.server.socket_path = socket;
    }
    if let Some(dir) = args.record_dir {
        config.recording.directory = dir;
    }
    // The operator interface's own settings are refused before anything starts, like the rest
    // of the configuration; the daemon then takes the socket's and the bus's locks.
    config
        .server
        .validate()
        .context("the [server] configuration")?;
    if let (Some(_), Some(path)) = (config.server.tcp_addr()?, &config.server.token_file) {
        crate::server::Token::from_file(path).context("the [server] token file")?;
    }
    let options = DaemonOptions {
        config: config.clone(),
        config_text: text,
        simulate: args.sim,
        record: !args.no_record,
        realtime: !args.no_realtime,
        warnings,
        run_dir: args.run_dir,
        operator_socket: Some(config.server.socket_path.clone()),
        startup_stall: Duration::from_millis(args.test_startup_stall_ms),
    };
    let recording_error = runtime()?.block_on(async move {
        let daemon = start(options).await?;
        if let Some(path) = daemon.recording_path() {
            tracing::info!("recording to {}", path.display());
        }
        let estop_signal = tokio::spawn(estop_on_sigusr1(daemon.handle()));
        let server = Server::bind(&config.server, Arc::new(daemon.handle()))
            .await
            .context("starting the operator interface")?;
        tracing::info!(
            socket = %config.server.socket_path.display(),
            "ready: the drives are enabled and holding; send commands with `cannula ctl`"
        );
        server.run(shutdown_signal()).await;
        estop_signal.abort();
        let report = daemon.shutdown().await?;
        print_report(&report);
        anyhow::Ok(report.recording_error)
    })?;
    if let Some(e) = recording_error {
        eprintln!(
            "error: the run ended (drives stopped and disabled) but its recording is incomplete: \
             {e}; exit status {EXIT_RECORDING_INCOMPLETE}"
        );
        std::process::exit(EXIT_RECORDING_INCOMPLETE);
    }
    Ok(())
}

fn ms(ns: u64) -> String {
    format!("{:.3} ms", ns as f64 * 1e-6)
}

fn us(ns: u64) -> String {
    format!("{:.1} us", ns as f64 * 1e-3)
}

fn line(name: &str, p: &Percentiles, f: fn(u64) -> String) -> String {
    format!(
        "{name:<22} p50 {:>10}  p99 {:>10}  p99.9 {:>10}  max {:>10}  ({} samples)",
        f(p.p50_ns),
        f(p.p99_ns),
        f(p.p999_ns),
        f(p.max_ns),
        p.count
    )
}

pub(crate) fn print_report(report: &RunReport) {
    let t = &report.timing;
    println!("cycles: {}, overruns: {}", t.cycles, t.overruns);
    match t.worst_stall {
        Some(w) => println!(
            "stalls: {} wake-ups skipped {} periods in all; worst stall {} ({} periods without \
             SYNC) before cycle {}",
            t.overruns,
            t.skipped_cycles,
            ms(w.lateness_ns),
            w.periods,
            w.cycle
        ),
        None => println!("stalls: none (no period was skipped)"),
    }
    println!(
        "{}",
        line("wake-up lateness", &t.lateness.percentiles(), ms)
    );
    println!("{}", line("cycle compute", &t.compute.percentiles(), us));
    println!("{}", line("IK per cycle", &t.ik.percentiles(), us));
    if let Some(rec) = &report.recording {
        println!("recording: {}", rec.path.display());
        let st = &rec.stats;
        println!(
            "recorder: {} messages written ({} state, {} CAN frames); dropped: {} state, {} CAN, {} events, {} operator",
            rec.messages.values().sum::<u64>(),
            st.state_written,
            st.can_written,
            st.state_dropped,
            st.can_dropped,
            st.event_dropped,
            st.async_dropped
        );
    }
    if let Some(e) = &report.recording_error {
        println!("recording: INCOMPLETE, the recorder failed: {e}");
    }
    for w in &report.realtime_warnings {
        println!("warning: {w}");
    }
}

/// `cannula demo`: the daemon on the built-in simulator, a tour of tip poses.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// The robot description.
    #[arg(long, default_value = "config/default.toml")]
    pub config: PathBuf,
    /// Where to record.
    #[arg(long, default_value = "runs")]
    pub record_dir: PathBuf,
    /// Tip speed of the tour (mm/s).
    #[arg(long, default_value_t = 5.0)]
    pub speed: f64,
}

pub(crate) const OPERATOR: Origin = Origin {
    connection: 0,
    transport: Transport::Unix,
};

/// Sends one command and waits for the motion it starts to end; returns how it ended.
pub(crate) async fn motion(
    handle: &LoopHandle,
    command: Command,
    timeout: Duration,
) -> anyhow::Result<(MotionOutcome, Option<String>, Duration)> {
    motion_watched(handle, command, timeout, |_| {}).await
}

/// [`motion`], showing every status seen on the way (polled every 2 ms) to `watch`.
pub(crate) async fn motion_watched(
    handle: &LoopHandle,
    command: Command,
    timeout: Duration,
    mut watch: impl FnMut(&LoopStatus),
) -> anyhow::Result<(MotionOutcome, Option<String>, Duration)> {
    let name = command.name();
    let started = Instant::now();
    let outcome = handle
        .execute(OPERATOR, command)
        .await
        .map_err(|e| anyhow::anyhow!("{name} refused: {}", e.message))?;
    let Outcome::MotionStarted { motion_id } = outcome else {
        anyhow::bail!("{name} started no motion");
    };
    let deadline = tokio::time::Instant::now() + timeout;
    let ended = loop {
        if let Some(s) = handle.latest() {
            watch(&s);
            if s.last_motion.is_some_and(|m| m.id == motion_id) {
                break true;
            }
        }
        if tokio::time::Instant::now() >= deadline {
            break false;
        }
        tokio::time::sleep(Duration::from_millis(2)).await;
    };
    let status = handle.latest().context("no status from the loop")?;
    if !ended {
        anyhow::bail!(
            "{name} did not finish within {timeout:?} (mode {:?})",
            status.mode
        );
    }
    let end = status.last_motion.expect("checked above");
    Ok((
        end.outcome,
        end.reason.map(|r| r.to_string()),
        started.elapsed(),
    ))
}

/// What the tour's `move_tip` motions did with the joints: the commanded joints' path against
/// the commanded tip's path, and the smallest stability margin of the commanded shape.
#[derive(Debug, Clone)]
struct TourStats {
    model: crate::kinematics::Model,
    last: Option<(crate::kinematics::Joints, nalgebra::Vector3<f64>, u64)>,
    tip_mm: f64,
    extension_mm: f64,
    rotation_rad: f64,
    min_margin: f64,
    /// Range of each tube's rotation (rad).
    rotation_range: [(f64, f64); crate::kinematics::MAX_TUBES],
}

impl TourStats {
    fn new(model: crate::kinematics::Model) -> TourStats {
        TourStats {
            model,
            last: None,
            tip_mm: 0.0,
            extension_mm: 0.0,
            rotation_rad: 0.0,
            min_margin: f64::INFINITY,
            rotation_range: [(f64::INFINITY, f64::NEG_INFINITY); crate::kinematics::MAX_TUBES],
        }
    }

    /// One status; `None` ends a stretch (the next sample starts a new one).
    fn sample(&mut self, s: Option<&LoopStatus>) {
        let Some(s) = s else {
            self.last = None;
            return;
        };
        let q = s.commanded;
        let tip = s.commanded_tip_position_mm;
        if let Some((lq, ltip, cycle)) = self.last {
            if cycle == s.cycle {
                return;
            }
            self.tip_mm += (tip - ltip).norm();
            for i in 0..q.n {
                self.extension_mm += (q.beta_mm[i] - lq.beta_mm[i]).abs();
                self.rotation_rad += (q.alpha_rad[i] - lq.alpha_rad[i]).abs();
            }
        }
        for i in 0..q.n {
            let (lo, hi) = &mut self.rotation_range[i];
            *lo = lo.min(q.alpha_rad[i]);
            *hi = hi.max(q.alpha_rad[i]);
        }
        if let Ok(sol) = self
            .model
            .forward_unchecked(&q, Some(&s.commanded_theta[..q.n]))
        {
            self.min_margin = self.min_margin.min(sol.stability_margin);
        }
        self.last = Some((q, tip, s.cycle));
    }

    fn print(&self) {
        let per = |x: f64| x / self.tip_mm.max(1e-9);
        println!(
            "demo: joint path per mm of tip path: extensions {:.3} mm/mm, rotations {:.2} deg/mm \
             (tip path {:.2} mm, extensions {:.2} mm, rotations {:.1} deg in all)",
            per(self.extension_mm),
            per(self.rotation_rad.to_degrees()),
            self.tip_mm,
            self.extension_mm,
            self.rotation_rad.to_degrees()
        );
        let n = self.model.tube_count();
        let ranges: Vec<String> = (0..n)
            .map(|i| {
                let (lo, hi) = self.rotation_range[i];
                format!(
                    "{} {:.1} to {:.1}",
                    self.model.tube_name(i),
                    lo.to_degrees(),
                    hi.to_degrees()
                )
            })
            .collect();
        println!(
            "demo: rotations during the moves (deg): {}",
            ranges.join(", ")
        );
        println!(
            "demo: minimum stability margin along the moves {:.3} N mm/rad",
            self.min_margin
        );
    }
}

pub fn demo(args: DemoArgs) -> anyhow::Result<()> {
    let (mut config, text, warnings) = load(&args.config)?;
    let model = crate::kinematics::Model::from_config(&config)?;
    config.recording.directory = args.record_dir;
    let options = DaemonOptions {
        simulate: true,
        warnings,
        ..DaemonOptions::new(config, text)
    };
    runtime()?.block_on(async move {
        println!("demo: starting the daemon on the built-in simulator (six CiA 402 drives, in-process CAN)");
        let daemon = start(options).await?;
        let handle = daemon.handle();
        let mut stats = TourStats::new(model);
        let tour = tour(&handle, args.speed, &mut stats).await;
        if let Some(mark) = &tour.as_ref().err() {
            println!("demo: tour stopped: {mark:#}");
        }
        let report = daemon.shutdown().await?;
        print_report(&report);
        if let Some(e) = &report.recording_error {
            anyhow::bail!("the demo's recording is incomplete: {e}");
        }
        let results = tour?;
        let worst = results.iter().map(|r| r.1).fold(0.0, f64::max);
        println!(
            "demo: {} targets reached, worst measured tip error {:.4} mm",
            results.len(),
            worst
        );
        stats.print();
        Ok(())
    })
}

/// enable, home, several move_tip targets around home, home again.
async fn tour(
    handle: &LoopHandle,
    speed: f64,
    stats: &mut TourStats,
) -> anyhow::Result<Vec<(String, f64)>> {
    anyhow::ensure!(
        handle.wait_first_status(Duration::from_secs(2)).await,
        "the control loop did not start"
    );
    handle
        .execute(OPERATOR, Command::Enable)
        .await
        .map_err(|e| anyhow::anyhow!("enable refused: {}", e.message))?;
    anyhow::ensure!(
        wait_until(handle, Duration::from_secs(5), |s| s.mode == Mode::Hold).await,
        "the drives did not enable"
    );
    println!("demo: enabled; homing");
    let (outcome, why, took) = motion(handle, Command::Home, Duration::from_secs(60)).await?;
    anyhow::ensure!(
        outcome == MotionOutcome::Completed,
        "home ended {outcome:?}: {why:?}"
    );
    let home = handle.latest().context("no status")?;
    let base = home.tip_position_mm;
    println!(
        "demo: homed in {:.2} s; tip at ({:.2}, {:.2}, {:.2}) mm",
        took.as_secs_f64(),
        base.x,
        base.y,
        base.z
    );
    let offsets: [(&str, [f64; 3]); 5] = [
        ("up 4 mm", [0.0, 0.0, 4.0]),
        ("left 4 mm", [0.0, 4.0, 4.0]),
        ("back 3 mm", [-3.0, 4.0, 0.0]),
        ("right 4 mm", [-3.0, -4.0, 0.0]),
        ("down 3 mm", [0.0, -4.0, -3.0]),
    ];
    let mut results = Vec::new();
    for (name, d) in offsets {
        let target = [base.x + d[0], base.y + d[1], base.z + d[2]];
        let command = Command::MoveTip(MoveTip {
            position_mm: target,
            direction: None,
            roll_rad: None,
            speed_mm_s: Some(speed),
        });
        let (outcome, why, took) = motion_watched(handle, command, Duration::from_secs(60), |s| {
            stats.sample(Some(s))
        })
        .await?;
        stats.sample(None);
        let s = handle.latest().context("no status")?;
        let error = (s.tip_position_mm - nalgebra::Vector3::from(target)).norm();
        println!(
            "demo: move_tip {name:<11} -> ({:7.2}, {:7.2}, {:7.2}) mm: {outcome:?} in {:.2} s, measured tip {:.4} mm from target{}",
            target[0],
            target[1],
            target[2],
            took.as_secs_f64(),
            error,
            why.map(|w| format!(" ({w})")).unwrap_or_default()
        );
        anyhow::ensure!(
            outcome == MotionOutcome::Completed,
            "move_tip {name} ended {outcome:?}"
        );
        results.push((name.to_owned(), error));
    }
    let (outcome, why, took) = motion(handle, Command::Home, Duration::from_secs(60)).await?;
    anyhow::ensure!(
        outcome == MotionOutcome::Completed,
        "home ended {outcome:?}: {why:?}"
    );
    println!("demo: back home in {:.2} s", took.as_secs_f64());
    Ok(results)
}
