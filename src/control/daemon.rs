//! The controller daemon: from a configuration to a running loop with its operator interface
//! and recording, and back down again.
//!
//! Start-up, everything that can be refused first: the model and the stages from the
//! configuration, this machine's locks on the operator socket and the bus
//! ([`master_lock`](super::master_lock)), the recorder, the bus (or the built-in simulated drives
//! on an in-process bus), a listen for another master on it, the planner and the loop's rings.
//! Only then the loop thread: real-time setup, bring-up of every drive (NMT reset, boot-up, SDO
//! configuration, NMT start, enable, each with a timeout that names the drive and state), and
//! straight on into the loop at its fixed rate. Bring-up runs on the loop thread so that from the
//! moment a drive watches the master's heartbeat (0x1016, written during SDO configuration) to
//! the network's shutdown, one thread produces it, with nothing slow between bring-up and the
//! first cycle. Shutdown: stop any motion, disable the drives, stop the loop, which shuts the
//! network down at once (the drives stop watching the heartbeat before it ends), finish the
//! recording.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;

use super::config::ControlConfig;
use super::cycle::{ring_pair, ControlCycle, CycleSetup, CycleTiming};
use super::handle::{LoopHandle, Planning};
use super::master_lock::{bus_key, check_socket_free, default_run_dir, socket_key, MasterLock};
use super::rt::{acquire_realtime, monotonic_ns, PeriodicTimer, RtRequest};
use super::safety::{Safety, StageTravel};
use super::tip_path::{JointRateLimits, MAX_JOINTS};
use crate::can::{Bus, BusSpec};
use crate::cia402::AxisConfig;
use crate::config::Config;
use crate::drives::{DriveNetwork, NetworkConfig};
use crate::kinematics::{Joints, Model};
use crate::record::{LogLevel, Recorder, RecorderConfig, RecordingSummary};
use crate::sim::SimHandle;

/// How a daemon is started.
#[derive(Debug, Clone)]
pub struct DaemonOptions {
    pub config: Config,
    /// The configuration file's text, stored in the recording.
    pub config_text: String,
    /// Drive the built-in simulated drives on an in-process bus instead of `[bus]`.
    pub simulate: bool,
    /// Record the run (`[recording]` decides where).
    pub record: bool,
    /// Ask for SCHED_FIFO and mlockall (`[control]`); tests turn it off.
    pub realtime: bool,
    /// Warnings from loading the configuration, recorded in `/cannula/events`.
    pub warnings: Vec<String>,
    /// Where the bus and socket lock files go (`None`: [`default_run_dir`]).
    pub run_dir: Option<PathBuf>,
    /// The operator socket the caller will serve: locked, and refused when a daemon answers on
    /// it, before the bus is touched.
    pub operator_socket: Option<PathBuf>,
    /// Test knob (`cannula run --test-startup-stall-ms`): stall the start this long twice, on
    /// the loop thread after its real-time setup (like a slow `mlockall`) and on the starting
    /// thread after bring-up (a slow hand-over). Neither may let a drive miss the heartbeat.
    pub startup_stall: Duration,
}

impl DaemonOptions {
    /// Options for `config`: record, no real-time, default run directory, no socket to lock.
    pub fn new(config: Config, config_text: String) -> DaemonOptions {
        DaemonOptions {
            config,
            config_text,
            simulate: false,
            record: true,
            realtime: false,
            warnings: Vec::new(),
            run_dir: None,
            operator_socket: None,
            startup_stall: Duration::ZERO,
        }
    }
}

/// What a finished run reports.
#[derive(Debug)]
pub struct RunReport {
    pub timing: CycleTiming,
    pub recording: Option<RecordingSummary>,
    /// Why the recording is incomplete (the recorder failed during the run or at its end);
    /// the drives were still stopped and disabled.
    pub recording_error: Option<String>,
    pub realtime_warnings: Vec<String>,
}

/// A running daemon: the loop thread, its handle, the recorder and the simulator.
pub struct Daemon {
    handle: LoopHandle,
    stop: Arc<AtomicBool>,
    loop_thread: Option<std::thread::JoinHandle<Option<LoopEnd>>>,
    recorder: Option<Recorder>,
    sim: Option<SimHandle>,
    pump: Option<tokio::task::JoinHandle<()>>,
    realtime_warnings: Vec<String>,
    period: Duration,
    /// Held until the daemon is gone: no second master on this bus, no second daemon on the socket.
    _locks: Vec<MasterLock>,
}

/// The stages in loop order, or a clear error when the configuration has none.
pub fn loop_axes(config: &Config) -> anyhow::Result<Vec<AxisConfig>> {
    config.axes_in_loop_order().with_context(|| {
        "the configuration has no [[axes]]: the daemon needs one linear and one rotary stage \
         per tube (see config/default.toml)"
    })
}

/// The home configuration: `[control] home_*` or the model's own.
pub fn home_joints(model: &Model, control: &ControlConfig) -> anyhow::Result<Joints> {
    let mut home = model.home();
    if let Some(b) = &control.home_beta_mm {
        home.beta_mm[..b.len()].copy_from_slice(b);
    }
    if let Some(a) = &control.home_alpha_rad {
        home.alpha_rad[..a.len()].copy_from_slice(a);
    }
    model
        .check_joints(&home)
        .with_context(|| "control.home_beta_mm / home_alpha_rad is not a feasible configuration")?;
    Ok(home)
}

fn network_config(config: &Config, axes: &[AxisConfig]) -> anyhow::Result<NetworkConfig> {
    let period = config.control.period();
    let mut net = NetworkConfig::from_axes(axes, period)
        .map_err(|e| anyhow::anyhow!("[[axes]] node ids: {e}"))?;
    config.bus.apply_to(&mut net);
    Ok(net)
}

impl Daemon {
    /// Builds everything and starts the loop. Blocking (bring-up waits on the drives): call it
    /// from `spawn_blocking` or before the runtime is busy. Needs a tokio runtime for the pump.
    pub fn start(
        options: DaemonOptions,
        runtime: &tokio::runtime::Handle,
    ) -> anyhow::Result<Daemon> {
        let config = &options.config;
        let model = Model::from_config(config).context("building the kinematic model")?;
        let n = model.tube_count();
        let axes = loop_axes(config)?;
        let home = home_joints(&model, &config.control)?;
        let safety = Safety::new(config.safety).with_stage_travel(StageTravel::from_axes(&axes));
        let rates = JointRateLimits::from_axes(&axes, config.control.rate_fraction, n);
        let mut jerk = [1.0; MAX_JOINTS];
        for (jerk, acceleration) in jerk.iter_mut().zip(&rates.acceleration).take(2 * n) {
            *jerk = acceleration * config.control.jerk_per_s;
        }

        let net_config = network_config(config, &axes)?;
        let locks = take_locks(&options)?;

        let (recorder, mut loop_recorder) = if options.record && config.recording.enabled {
            let mut cfg = RecorderConfig::new(&config.recording.directory);
            cfg.config_toml = options.config_text.clone();
            cfg.config_json = serde_json::to_string(config).ok();
            cfg.tube_outer_diameters_mm =
                config.tubes.iter().map(|t| t.outer_diameter_mm).collect();
            let backbone_model = model.clone();
            let backbone: crate::record::BackboneFn =
                Box::new(move |state| backbone_polylines(&backbone_model, state));
            let (recorder, rings) = Recorder::start(cfg, Some(backbone)).with_context(|| {
                format!(
                    "starting the recording in {}",
                    config.recording.directory.display()
                )
            })?;
            (Some(recorder), Some(rings))
        } else {
            (None, None)
        };

        let (bus, sim): (Box<dyn Bus>, Option<SimHandle>) = if options.simulate {
            let nodes: Vec<_> = axes.iter().map(|a| config.sim.node(a.clone())).collect();
            let name = format!("cannula-sim-{}", std::process::id());
            let (master, sim) = crate::sim::SimRunner::spawn_inproc(&name, nodes)
                .context("starting the simulated drives")?;
            (Box::new(master), Some(sim))
        } else {
            let spec: &BusSpec = &config.bus.interface;
            (
                spec.open()
                    .with_context(|| format!("opening the CAN bus {spec}"))?,
                None,
            )
        };
        let bus: Box<dyn Bus> = match loop_recorder.as_mut().and_then(|r| r.take_can_tap()) {
            Some(tap) => Box::new(super::bus_tap::RecordingBus::new(bus, tap)),
            None => bus,
        };

        let mut network =
            DriveNetwork::new(bus, net_config).context("configuring the drive network")?;
        if !options.simulate {
            // The lock covers this machine; a master on another one shows itself on the bus.
            let window = other_master_window(network.config());
            network
                .listen_for_master(window)
                .with_context(|| format!("the CAN bus {}", config.bus.interface))?;
        }

        // Everything slow happens before bring-up, while no drive watches our heartbeat yet.
        let (loop_rings, handle_rings) = ring_pair();
        let planning = Planning {
            model: model.clone(),
            safety,
            control: config.control.clone(),
            rates,
            jerk,
            home,
            seeds: model.seed_table(4096),
        };
        let (handle, pump) = LoopHandle::new(
            handle_rings,
            planning,
            recorder.as_ref().map(|r| r.handle()),
        );

        let setup = CycleSetup {
            model,
            safety,
            axes,
            control: config.control.clone(),
            network,
            rings: loop_rings,
            recorder: loop_recorder,
        };
        let stop = Arc::new(AtomicBool::new(false));
        let period = config.control.period();
        let request = RtRequest {
            fifo_priority: (options.realtime && config.control.fifo_priority > 0)
                .then_some(config.control.fifo_priority),
            lock_memory: options.realtime && config.control.lock_memory,
        };
        let stall = options.startup_stall;
        let bus_name = network_bus_name(config, options.simulate);
        let drives = setup.axes.len();
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let thread_stop = stop.clone();
        let loop_thread = std::thread::Builder::new()
            .name("cannula-loop".into())
            .spawn(move || {
                let grant = acquire_realtime(request);
                std::thread::sleep(stall);
                let mut cycle = ControlCycle::new(setup, monotonic_ns());
                tracing::info!(drives, bus = %bus_name, "bringing up the drives");
                if let Err(e) = cycle.network_mut().bring_up() {
                    let _ = ready_tx.send(Err(e));
                    return None;
                }
                // No work between bring-up's last exchange and the loop's first: the drives
                // watch our heartbeat from here on.
                let mut timer = PeriodicTimer::new(period);
                let _ = ready_tx.send(Ok(grant.warnings));
                while !thread_stop.load(Ordering::Relaxed) {
                    let tick = timer.wait();
                    cycle.run(&tick, monotonic_ns());
                }
                // Straight on to the network's shutdown: the heartbeat must not pause while
                // the drives still watch it.
                let shutdown = cycle.network_mut().shutdown();
                Some((cycle, shutdown))
            })
            .context("spawning the control loop thread")?;
        let realtime_warnings = match ready_rx.recv() {
            Ok(Ok(warnings)) => warnings,
            Ok(Err(e)) => {
                let _ = loop_thread.join();
                return Err(anyhow::Error::new(e).context("bringing up the drives"));
            }
            Err(_) => anyhow::bail!("the control loop thread ended during bring-up"),
        };
        tracing::info!("every drive is in operation enabled (CSP); the loop runs");
        let pump = runtime.spawn(pump);
        std::thread::sleep(stall);
        for w in &realtime_warnings {
            tracing::warn!("{w}");
            if let Some(rec) = &recorder {
                let _ = rec.handle().event(LogLevel::Warning, "realtime", w.clone());
            }
        }
        if let Some(rec) = &recorder {
            for w in &options.warnings {
                let _ = rec.handle().event(LogLevel::Warning, "config", w.clone());
            }
        }
        Ok(Daemon {
            handle,
            stop,
            loop_thread: Some(loop_thread),
            recorder,
            sim,
            pump: Some(pump),
            realtime_warnings,
            period,
            _locks: locks,
        })
    }

    pub fn handle(&self) -> LoopHandle {
        self.handle.clone()
    }

    pub fn sim(&self) -> Option<&SimHandle> {
        self.sim.as_ref()
    }

    /// The recording being written (`.mcap.partial` until the run finishes).
    pub fn recording_path(&self) -> Option<std::path::PathBuf> {
        self.recorder
            .as_ref()
            .map(|r| r.partial_path().to_path_buf())
    }

    /// Stops motion, disables the drives, stops the loop and finishes the recording.
    pub async fn shutdown(mut self) -> anyhow::Result<RunReport> {
        use super::vocabulary::{Command, Mode};
        use crate::server::{Controller, Origin, Transport};
        let origin = Origin {
            connection: 0,
            transport: Transport::Unix,
        };
        let handle = self.handle.clone();
        if handle.latest().is_some_and(|s| s.motion.is_some()) {
            let _ = handle.execute(origin, Command::Stop).await;
            wait_until(&handle, Duration::from_secs(3), |s| s.motion.is_none()).await;
        }
        if handle.latest().is_some_and(|s| s.mode != Mode::Fault) {
            let _ = handle.execute(origin, Command::Disable).await;
            wait_until(&handle, Duration::from_secs(2), |s| {
                s.mode == Mode::Disabled
            })
            .await;
        }
        // A few more cycles so the drives see the disable before the loop ends.
        tokio::time::sleep(self.period * 5).await;
        self.stop.store(true, Ordering::Relaxed);
        let thread = self
            .loop_thread
            .take()
            .expect("the loop runs until shutdown");
        let (timing, mut cycle) = tokio::task::spawn_blocking(move || {
            let (mut cycle, shutdown) = thread
                .join()
                .map_err(|_| anyhow::anyhow!("the control loop thread panicked"))?
                .context("the control loop never ran")?;
            match shutdown {
                Ok(still) if !still.is_empty() => {
                    tracing::warn!(nodes = ?still, "drives still enabled at shutdown")
                }
                Ok(_) => {}
                Err(e) => tracing::warn!("drive network shutdown: {e}"),
            }
            let armed = cycle.network_mut().consumers_left_armed();
            if !armed.is_empty() {
                tracing::warn!(nodes = ?armed, "drives still watch the master heartbeat (0x1016) after shutdown: they will report it lost");
            }
            anyhow::Ok((cycle.timing().clone(), cycle))
        })
        .await??;
        // The loop's rings are gone: the pump answers what is left and ends.
        drop(cycle.take_recorder());
        drop(cycle);
        if let Some(pump) = self.pump.take() {
            let _ = tokio::time::timeout(Duration::from_secs(1), pump).await;
        }
        if let Some(sim) = self.sim.take() {
            if let Err(e) = sim.stop() {
                tracing::warn!("stopping the simulated drives: {e}");
            }
        }
        // A failed recorder must not stop the shutdown: the report says the recording is
        // incomplete instead.
        let (recording, recording_error) = match self.recorder.take() {
            Some(rec) => match tokio::task::spawn_blocking(move || rec.finish()).await? {
                Ok(summary) => (Some(summary), None),
                Err(e) => (None, Some(format!("{e}"))),
            },
            None => (None, None),
        };
        Ok(RunReport {
            timing,
            recording,
            recording_error,
            realtime_warnings: std::mem::take(&mut self.realtime_warnings),
        })
    }
}

/// What the loop thread hands back: the loop state and how the network's shutdown went.
type LoopEnd = (ControlCycle, Result<Vec<u8>, crate::drives::DrivesError>);

/// The operator socket's lock and the bus's, each refused with who holds it; a socket a
/// daemon answers on is refused too (one started before locks existed, or another program).
fn take_locks(options: &DaemonOptions) -> anyhow::Result<Vec<MasterLock>> {
    let run_dir = options.run_dir.clone().unwrap_or_else(default_run_dir);
    let mut locks = Vec::new();
    if let Some(socket) = &options.operator_socket {
        let what = format!("the operator socket {}", socket.display());
        locks.push(MasterLock::acquire(&run_dir, &socket_key(socket), &what)?);
        check_socket_free(socket).map_err(anyhow::Error::msg)?;
    }
    if !options.simulate {
        let bus = &options.config.bus.interface;
        if let Some(key) = bus_key(bus) {
            let what = format!("the CAN bus {bus} (its master on this machine)");
            locks.push(MasterLock::acquire(&run_dir, &key, &what)?);
        }
    }
    Ok(locks)
}

/// How long to listen for another master before bring-up: two of its heartbeat periods (or
/// 200 ms without one) and at least 20 cycles, so one SYNC of a running loop is surely heard.
fn other_master_window(net: &NetworkConfig) -> Duration {
    let heartbeat = net
        .master_heartbeat
        .map(|m| m.period * 2)
        .unwrap_or(Duration::from_millis(200));
    heartbeat.max(net.cycle * 20)
}

fn network_bus_name(config: &Config, simulate: bool) -> String {
    if simulate {
        "built-in simulator (in-process)".to_owned()
    } else {
        config.bus.interface.to_string()
    }
}

/// Polls the latest status until `done` holds or `timeout` passes.
pub async fn wait_until(
    handle: &LoopHandle,
    timeout: Duration,
    done: impl Fn(&super::command::LoopStatus) -> bool,
) -> bool {
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        if handle.latest().is_some_and(|s| done(&s)) {
            return true;
        }
        if tokio::time::Instant::now() >= deadline {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

/// One polyline (mm) per tube along the measured backbone, for `/cannula/backbone` (runs on
/// the recorder's thread, off the loop).
fn backbone_polylines(model: &Model, state: &crate::record::StateRecord) -> Vec<Vec<[f64; 3]>> {
    let n = state.tubes().min(model.tube_count());
    let Ok(q) = Joints::new(
        &state.measured.translation_mm[..n],
        &state.measured.rotation_rad[..n],
    ) else {
        return Vec::new();
    };
    let Ok(solution) = model.forward_unchecked(&q, None) else {
        return Vec::new();
    };
    let mut points = Vec::new();
    if model.backbone(&solution, 1.0, &mut points).is_err() {
        return Vec::new();
    }
    // Tube i covers the free length from the front plate to its own tip, beta_i + L_i.
    (0..n)
        .map(|i| {
            let tip_s = q.beta_mm[i] + model.tubes()[i].length_mm();
            points
                .iter()
                .filter(|p| p.s_mm <= tip_s + 1e-9)
                .map(|p| p.position_mm)
                .collect()
        })
        .collect()
}
