//! The control cycle never allocates or frees: a `ControlCycle` built from the public parts (the
//! simulated drives on an in-process bus, the drive network brought up, the CAN tap and the
//! recorder's rings) runs on this thread at its real rate, with a counting global allocator armed
//! only around `cycle.run(..)`, while the operator side (the real `LoopHandle` and its pump, on
//! other threads) enables, homes, moves the tip, moves the joints, jogs, stops, e-stops and
//! resets the fault. Joint plans are built and freed off the loop, as in the daemon.

mod alloc_support;
mod daemon_support;

use std::time::Duration;

use alloc_support::{assert_the_counter_counts, counted, Counts};

use cannula::control::bus_tap::RecordingBus;
use cannula::control::cycle::{ring_pair, ControlCycle, CycleSetup};
use cannula::control::daemon::{home_joints, loop_axes, wait_until};
use cannula::control::handle::{LoopHandle, Planning};
use cannula::control::rt::{monotonic_ns, PeriodicTimer};
use cannula::control::safety::Safety;
use cannula::control::tip_path::{JointRateLimits, MAX_JOINTS};
use cannula::drives::{DriveNetwork, NetworkConfig};
use cannula::kinematics::Model;
use cannula::record::{Recorder, RecorderConfig};
use cannula::server::{
    Command, Controller, Jog, Mode, MotionOutcome, MoveJoints, MoveTip, Outcome,
};
use daemon_support::*;

#[test]
fn the_counter_sees_an_allocation_and_a_free() {
    assert_the_counter_counts();
}

/// The operator's side of the run: every mode of the loop, with replies checked.
async fn operator_script(handle: LoopHandle) -> Result<u32, String> {
    let exec = |c: Command| {
        let h = handle.clone();
        async move {
            let name = c.name();
            h.execute(OPERATOR, c)
                .await
                .map_err(|e| format!("{name}: {}", e.message))
        }
    };
    let wait_mode = |mode: Mode| {
        let h = handle.clone();
        async move {
            if wait_until(&h, Duration::from_secs(10), |s| s.mode == mode).await {
                Ok(())
            } else {
                Err(format!(
                    "mode {mode:?} not reached: {:?}",
                    h.latest().map(|s| s.mode)
                ))
            }
        }
    };
    let finish = |outcome: Outcome| {
        let h = handle.clone();
        async move {
            let Outcome::MotionStarted { motion_id } = outcome else {
                return Err(format!("no motion started: {outcome:?}"));
            };
            if !wait_until(&h, Duration::from_secs(30), |s| {
                s.last_motion.is_some_and(|m| m.id == motion_id)
            })
            .await
            {
                return Err(format!("motion {motion_id} did not end"));
            }
            Ok(h.latest().unwrap().last_motion.unwrap().outcome)
        }
    };
    let mut motions = 0;
    if !handle.wait_first_status(Duration::from_secs(5)).await {
        return Err("no status".into());
    }
    exec(Command::Enable).await?;
    wait_mode(Mode::Hold).await?;
    let done = finish(exec(Command::Home).await?).await?;
    if done != MotionOutcome::Completed {
        return Err(format!("home {done:?}"));
    }
    motions += 1;

    let tip = handle.latest().unwrap().tip_position_mm;
    for dz in [1.5, -1.5] {
        let done = finish(
            exec(Command::MoveTip(MoveTip {
                position_mm: [tip.x, tip.y + dz, tip.z + dz],
                direction: None,
                roll_rad: None,
                speed_mm_s: Some(8.0),
            }))
            .await?,
        )
        .await?;
        if done != MotionOutcome::Completed {
            return Err(format!("move_tip {done:?}"));
        }
        motions += 1;
    }

    let q = handle.latest().unwrap().commanded;
    let mut beta = q.beta().to_vec();
    let mut alpha = q.alpha().to_vec();
    beta[0] -= 1.0;
    alpha[1] += 0.1;
    let done = finish(
        exec(Command::MoveJoints(MoveJoints {
            beta_mm: beta,
            alpha_rad: alpha,
            duration_s: None,
        }))
        .await?,
    )
    .await?;
    if done != MotionOutcome::Completed {
        return Err(format!("move_joints {done:?}"));
    }
    motions += 1;

    // A tip jog renewed a few times, then left to the deadman.
    let jog = || {
        Command::Jog(Jog::Tip {
            velocity_mm_s: [0.0, 0.5, 0.0],
        })
    };
    let started = exec(jog()).await?;
    for _ in 0..4 {
        tokio::time::sleep(Duration::from_millis(60)).await;
        exec(jog()).await?;
    }
    let done = finish(started).await?;
    if done != MotionOutcome::Stopped {
        return Err(format!("jog ended {done:?}"));
    }
    motions += 1;

    // A joint jog stopped by the operator mid-way (a braking ramp).
    let started = exec(Command::Jog(Jog::Joints {
        beta_mm_s: vec![0.0, 0.0, 0.0],
        alpha_rad_s: vec![0.2, 0.0, 0.0],
    }))
    .await?;
    tokio::time::sleep(Duration::from_millis(100)).await;
    exec(Command::Stop).await?;
    finish(started).await?;
    motions += 1;

    // A fault and its recovery: quick stop, fault event, reset, re-enable.
    exec(Command::Estop).await?;
    wait_mode(Mode::Fault).await?;
    exec(Command::ResetFault).await?;
    wait_mode(Mode::Hold).await?;
    exec(Command::Disable).await?;
    wait_mode(Mode::Disabled).await?;
    Ok(motions)
}

#[test]
fn a_full_session_of_cycles_neither_allocates_nor_frees() {
    let _one = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let (config, text) = config_in(dir.path(), "");
    let model = Model::from_config(&config).unwrap();
    let n = model.tube_count();
    let axes = loop_axes(&config).unwrap();
    let safety = Safety::new(config.safety);
    let rates = JointRateLimits::from_axes(&axes, config.control.rate_fraction, n);
    let mut jerk = [1.0; MAX_JOINTS];
    for (jerk, acceleration) in jerk.iter_mut().zip(&rates.acceleration).take(2 * n) {
        *jerk = acceleration * config.control.jerk_per_s;
    }

    let mut rec_cfg = RecorderConfig::new(dir.path().join("runs"));
    rec_cfg.config_toml = text;
    let (recorder, mut loop_recorder) = Recorder::start(rec_cfg, None).unwrap();
    let nodes = axes.iter().map(|a| config.sim.node(a.clone())).collect();
    let (master, sim) = cannula::sim::SimRunner::spawn_inproc("daemon-noalloc", nodes).unwrap();
    let tap = loop_recorder.take_can_tap().expect("a CAN tap");
    let bus = Box::new(RecordingBus::new(Box::new(master), tap));
    let period = config.control.period();
    let net_cfg = NetworkConfig::from_axes(&axes, period).unwrap();
    let mut network = DriveNetwork::new(bus, net_cfg).unwrap();
    network.bring_up().expect("bring-up on the simulator");

    let (loop_rings, handle_rings) = ring_pair();
    let home = home_joints(&model, &config.control).unwrap();
    let (handle, pump) = LoopHandle::new(
        handle_rings,
        Planning {
            model: model.clone(),
            safety,
            control: config.control.clone(),
            rates,
            jerk,
            home,
            seeds: model.seed_table(256),
        },
        Some(recorder.handle()),
    );
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    runtime.spawn(pump);
    let script = runtime.spawn(operator_script(handle));

    let mut cycle = ControlCycle::new(
        CycleSetup {
            model,
            safety,
            axes,
            control: config.control.clone(),
            network,
            rings: loop_rings,
            recorder: Some(loop_recorder),
        },
        monotonic_ns(),
    );
    let mut timer = PeriodicTimer::new(period);
    let (mut counts, mut cycles) = (Counts::default(), 0u64);
    let mut first_allocating_cycle = None;
    // At most 60 s of cycles; the script takes a few seconds.
    while !script.is_finished() && cycles < 30_000 {
        let tick = timer.wait();
        let now = monotonic_ns();
        let ((), c) = counted(|| cycle.run(&tick, now));
        if c.total() > 0 && first_allocating_cycle.is_none() {
            first_allocating_cycle = Some((tick.cycle, cycle.mode(), c));
        }
        counts += c;
        cycles += 1;
    }
    let motions = runtime
        .block_on(script)
        .expect("script task")
        .expect("the operator script ran through");
    assert_eq!(motions, 6);
    assert!(cycles > 1000, "only {cycles} cycles");
    assert_eq!(
        counts,
        Counts::default(),
        "the cycle allocated/freed over {cycles} cycles; first at (cycle, mode, counts) \
         {first_allocating_cycle:?}"
    );

    // Tear down off the armed region: the recording holds the session.
    let _ = cycle.network_mut().shutdown();
    drop(cycle.take_recorder());
    drop(cycle);
    sim.stop().unwrap();
    let summary = recorder.finish().unwrap();
    assert_eq!(summary.stats.state_dropped, 0);
    assert_eq!(summary.stats.state_written, cycles);
}
