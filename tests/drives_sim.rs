//! The master (`DriveNetwork`) against the simulated CiA 402 drives over the in-process bus:
//! bring-up of the bench's six drives into CSP, a CSP move, a fault mid-move, heartbeat loss,
//! and SDO aborts.

use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use cannula::can::inproc::InprocBus;
use cannula::canopen::emcy::code;
use cannula::cia402::{AxisConfig, State};
use cannula::drives::{DriveEvent, DriveNetwork, DrivesError, NetworkConfig, Phase};
use cannula::sim::config::default_axes;
use cannula::sim::{Injection, NodeConfig, SimHandle, SimRunner};

const CYCLE: Duration = Duration::from_millis(2);

struct Rig {
    net: DriveNetwork,
    sim: SimHandle,
    axes: Vec<AxisConfig>,
    // Last: released after the simulator has stopped.
    _serial: MutexGuard<'static, ()>,
}

/// The rigs run one at a time: each is two real-time threads, and the machine is small and
/// shared, so running them side by side only adds scheduling noise to timing-based behaviour.
static SERIAL: Mutex<()> = Mutex::new(());

/// Six simulated drives (nodes 1-6) and a master on a private in-process bus, brought up.
fn rig(name: &str, tweak: impl FnOnce(&mut NetworkConfig)) -> Rig {
    rig_with(name, 0.0, tweak)
}

/// As [`rig`], with every simulated drive losing frames (both ways) at `drop_rate`.
fn rig_with(name: &str, drop_rate: f64, tweak: impl FnOnce(&mut NetworkConfig)) -> Rig {
    rig_nodes(
        name,
        |node| {
            node.faults.drop_rate = drop_rate;
            node.faults.seed = 7;
        },
        tweak,
    )
}

/// As [`rig`], with each simulated node's configuration adjusted by `node_tweak`.
fn rig_nodes(
    name: &str,
    node_tweak: impl Fn(&mut NodeConfig),
    tweak: impl FnOnce(&mut NetworkConfig),
) -> Rig {
    let serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let bus = InprocBus::new(name);
    let axes = default_axes();
    let nodes: Vec<NodeConfig> = axes
        .iter()
        .cloned()
        .map(|axis| {
            let mut node = NodeConfig::new(axis);
            node_tweak(&mut node);
            node
        })
        .collect();
    let sim = SimRunner::new(Box::new(bus.endpoint()), nodes)
        .unwrap()
        .spawn()
        .unwrap();
    let mut config = NetworkConfig::from_axes(&axes, CYCLE).unwrap();
    tweak(&mut config);
    let mut net = DriveNetwork::new(Box::new(bus), config).unwrap();
    net.bring_up().unwrap();
    Rig {
        net,
        sim,
        axes,
        _serial: serial,
    }
}

/// Run `n` cycles at the cycle period; `each(net, i)` sets targets before each exchange.
/// Returns every event seen.
fn cycles(
    net: &mut DriveNetwork,
    n: usize,
    mut each: impl FnMut(&mut DriveNetwork, usize),
) -> Vec<DriveEvent> {
    let mut events = Vec::new();
    let mut next = Instant::now();
    for i in 0..n {
        each(net, i);
        net.exchange(Instant::now()).unwrap();
        events.extend_from_slice(net.events());
        next += CYCLE;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            next = now;
        }
    }
    events
}

#[test]
fn six_drives_come_up_from_power_on_to_operation_enabled_in_csp() {
    let mut rig = rig("drives-sim-bringup", |_| {});
    assert_eq!(rig.net.phase(), Phase::Running);
    for i in 0..6 {
        let st = rig.net.status(i).unwrap();
        assert_eq!(st.state, Some(State::OperationEnabled), "{st:?}");
        assert!(!st.heartbeat_lost);
        assert!(st.feedback_age(Instant::now()).unwrap() < Duration::from_secs(1));
    }
    // The simulator agrees, and the drives report CSP in 0x6061 and the cycle in 0x60C2.
    std::thread::sleep(Duration::from_millis(10));
    for s in rig.sim.status() {
        assert_eq!(s.state, State::OperationEnabled, "{s:?}");
    }
    let mut buf = [0u8; 64];
    for node in 1..=6 {
        assert_eq!(rig.net.sdo_upload(node, 0x6061, 0, &mut buf).unwrap(), 1);
        assert_eq!(buf[0] as i8, 8, "node {node} mode");
        rig.net.sdo_upload(node, 0x60C2, 1, &mut buf).unwrap();
        assert_eq!(buf[0], 2);
    }
    // The device name is longer than 4 bytes: a segmented upload.
    let len = rig.net.sdo_upload(3, 0x1008, 0, &mut buf).unwrap();
    assert!(len > 4);
    assert!(std::str::from_utf8(&buf[..len])
        .unwrap()
        .contains("cannula"));
    // Keep cycling: the drives stay enabled.
    let events = cycles(&mut rig.net, 50, |_, _| {});
    assert!(
        !events.iter().any(|e| matches!(
            e,
            DriveEvent::Fault { .. } | DriveEvent::HeartbeatLost { .. }
        )),
        "{events:?}"
    );
}

/// Smooth move of `amplitude` (joint units) over `steps` cycles: (1 - cos) / 2.
fn profile(amplitude: f64, i: usize, steps: usize) -> f64 {
    let s = (i.min(steps) as f64) / steps as f64;
    amplitude * (1.0 - (std::f64::consts::PI * s).cos()) / 2.0
}

#[test]
fn csp_move_measured_positions_follow_the_targets() {
    let mut rig = rig("drives-sim-move", |_| {});
    let start: Vec<i32> = (0..6)
        .map(|i| rig.net.status(i).unwrap().actual_position)
        .collect();
    let start_joint: Vec<f64> = (0..6).map(|i| rig.axes[i].from_counts(start[i])).collect();
    // 5 mm on the linear stages, 1 rad on the rotary ones, over 1 s.
    let amplitude = |i: usize| if i < 3 { 5.0 } else { 1.0 };
    let steps = 500;
    let axes = rig.axes.clone();
    let targets_at = |k: usize| -> [i32; 6] {
        let mut t = [0; 6];
        for (i, axis) in axes.iter().enumerate() {
            t[i] = axis
                .to_counts(start_joint[i] + profile(amplitude(i), k, steps))
                .unwrap();
        }
        t
    };
    let mut max_error = [0i64; 6];
    // Cycles in mid-move where the measurement trailed the target, per drive.
    let mut trailing = [0usize; 6];
    let moving = 50..steps - 50;
    let mut events = Vec::new();
    let mut next = Instant::now();
    for k in 0..steps + 150 {
        rig.net.set_targets(&targets_at(k));
        rig.net.exchange(Instant::now()).unwrap();
        events.extend_from_slice(rig.net.events());
        for (i, (err, trail)) in max_error.iter_mut().zip(&mut trailing).enumerate() {
            let st = rig.net.status(i).unwrap();
            let e = (st.target_position as i64 - st.actual_position as i64).abs();
            *err = (*err).max(e);
            if moving.contains(&k) && st.actual_position < st.target_position {
                *trail += 1;
            }
        }
        next += CYCLE;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            next = now;
        }
    }
    assert!(
        !events.iter().any(|e| matches!(e, DriveEvent::Fault { .. })),
        "{events:?}"
    );
    let end = targets_at(steps);
    for i in 0..6 {
        let st = rig.net.status(i).unwrap();
        assert_eq!(st.state, Some(State::OperationEnabled));
        let moved = (st.actual_position - start[i]) as f64;
        let commanded = (end[i] - start[i]) as f64;
        assert!(commanded > 1000.0, "drive {i} commanded {commanded}");
        assert!(
            (moved - commanded).abs() <= 0.01 * commanded,
            "drive {i}: moved {moved} of {commanded} counts"
        );
        // Tracking error stays well inside the drives' 5000-count following-error window.
        assert!(
            max_error[i] < 5000,
            "drive {i}: max tracking error {}",
            max_error[i]
        );
        // In motion the measurement lags behind the target (the drive's servo lag); scheduling
        // jitter can let a drive that extrapolates get ahead now and then, so not every cycle.
        assert!(
            trailing[i] * 10 >= moving.len() * 6,
            "drive {i}: trailed in only {} of {} moving cycles",
            trailing[i],
            moving.len()
        );
    }
}

#[test]
fn fault_mid_move_comes_back_as_emcy_and_fault_state_and_is_reset() {
    let mut rig = rig("drives-sim-fault", |_| {});
    let start = rig.net.status(1).unwrap().actual_position;
    // Move drive 2 (node 2) slowly; fault it halfway.
    let mut events = cycles(&mut rig.net, 100, |net, k| {
        net.set_target(1, start + 20 * k as i32);
    });
    rig.sim.inject(Injection::DriveFault {
        node: 2,
        code: code::CONTINUOUS_OVER_CURRENT,
    });
    events.extend(cycles(&mut rig.net, 50, |net, k| {
        net.set_target(1, start + 2000 + 20 * k as i32);
    }));
    assert!(
        events.iter().any(|e| matches!(e,
            DriveEvent::Emcy { node: 2, emcy } if emcy.code == 0x2310)),
        "{events:?}"
    );
    assert!(
        events
            .iter()
            .any(|e| matches!(e, DriveEvent::Fault { node: 2, .. })),
        "{events:?}"
    );
    let st = rig.net.status(1).unwrap();
    assert_eq!(st.state, Some(State::Fault));
    assert_eq!(st.last_emcy.unwrap().name(), "continuous over-current");
    assert!(!st.enable_requested);
    // The other drives are unaffected.
    assert_eq!(
        rig.net.status(0).unwrap().state,
        Some(State::OperationEnabled)
    );

    rig.net.reset_fault(2).unwrap();
    let mut recovered = false;
    let mut events = Vec::new();
    for _ in 0..250 {
        events.extend(cycles(&mut rig.net, 1, |_, _| {}));
        if rig.net.status(1).unwrap().state == Some(State::OperationEnabled) {
            recovered = true;
            break;
        }
    }
    assert!(recovered, "drive 2 re-enabled after reset: {events:?}");
    assert!(
        events
            .iter()
            .any(|e| matches!(e, DriveEvent::FaultCleared { node: 2, .. })),
        "{events:?}"
    );
    // It holds where it stopped (no jump to an old target) and moves again.
    let here = rig.net.status(1).unwrap().actual_position;
    cycles(&mut rig.net, 100, |net, k| {
        net.set_target(1, here + 10 * k as i32)
    });
    let st = rig.net.status(1).unwrap();
    assert_eq!(st.state, Some(State::OperationEnabled));
    assert!(st.actual_position > here + 500, "{st:?} from {here}");
}

#[test]
fn heartbeat_loss_is_detected_within_the_configured_time() {
    let mut rig = rig("drives-sim-heartbeat", |c| {
        c.drive_heartbeat = Duration::from_millis(20);
        c.heartbeat_timeout = Duration::from_millis(60);
    });
    cycles(&mut rig.net, 30, |_, _| {});
    rig.sim.inject(Injection::StopHeartbeat { node: 4 });
    let injected = Instant::now();
    let mut detected = None;
    for _ in 0..500 {
        let events = cycles(&mut rig.net, 1, |_, _| {});
        if let Some(e) = events
            .iter()
            .find(|e| matches!(e, DriveEvent::HeartbeatLost { .. }))
        {
            detected = Some((*e, injected.elapsed()));
            break;
        }
    }
    let (event, after) = detected.expect("heartbeat loss detected");
    let DriveEvent::HeartbeatLost {
        node, silent_for, ..
    } = event
    else {
        unreachable!()
    };
    assert_eq!(node, 4);
    // Reported once the 60 ms consumer time has passed since the last heartbeat...
    assert!(silent_for >= Duration::from_millis(60), "{silent_for:?}");
    // ...and not much later: last heartbeat <= 20 ms before the injection, 60 ms timeout,
    // plus a cycle and generous scheduling slack for a loaded machine.
    assert!(
        after < Duration::from_millis(300),
        "detected {after:?} after injection"
    );
    assert!(rig.net.status(3).unwrap().heartbeat_lost);
    assert!(!rig.net.status(2).unwrap().heartbeat_lost);
}

#[test]
fn sdo_to_a_missing_object_returns_the_decoded_abort() {
    let mut rig = rig("drives-sim-sdo", |_| {});
    let mut buf = [0u8; 8];
    let err = rig.net.sdo_upload(5, 0x2345, 0, &mut buf).unwrap_err();
    let DrivesError::Sdo { node, source, .. } = &err else {
        panic!("expected an SDO error, got {err:?}");
    };
    assert_eq!(*node, 5);
    let text = err.to_string();
    assert!(
        text.contains("0x2345:00")
            && text.contains("0x06020000 (object does not exist in the object dictionary)"),
        "{text}"
    );
    assert!(matches!(
        source,
        cannula::canopen::sdo::SdoError::Aborted { .. }
    ));
    // Writing a read-only object (0x6041 statusword) is refused too, with its code.
    let err = rig.net.sdo_download(5, 0x6041, 0, &[0, 0]).unwrap_err();
    assert!(err.to_string().contains("0x06010002"), "{err}");
    // The network keeps running afterwards.
    let events = cycles(&mut rig.net, 20, |_, _| {});
    assert!(
        !events.iter().any(|e| matches!(e, DriveEvent::Fault { .. })),
        "{events:?}"
    );
}

#[test]
fn bring_up_and_cycle_survive_lost_frames() {
    // 2 % of frames lost in each direction: SDO transfers and boot-ups are retried.
    let mut rig = rig_with("drives-sim-drops", 0.02, |c| c.sdo_retries = 5);
    assert_eq!(rig.net.phase(), Phase::Running);
    let start = rig.net.status(0).unwrap().actual_position;
    let events = cycles(&mut rig.net, 200, |net, k| {
        net.set_target(0, start + 10 * k as i32)
    });
    assert!(
        !events.iter().any(|e| matches!(e, DriveEvent::Fault { .. })),
        "{events:?}"
    );
    // Hold the last target until the stage has arrived (it trails by its lag).
    let goal = start + 10 * 199;
    for _ in 0..250 {
        cycles(&mut rig.net, 1, |net, _| net.set_target(0, goal));
        if (rig.net.status(0).unwrap().actual_position - goal).abs() < 20 {
            break;
        }
    }
    let st = rig.net.status(0).unwrap();
    assert_eq!(st.state, Some(State::OperationEnabled));
    assert!((st.actual_position - goal).abs() < 20, "{st:?}");
}

#[test]
fn a_target_jump_raises_the_following_error_bit_then_a_following_error_fault() {
    // Following-error window 5000 counts, tolerated for 40 ms before the drive faults.
    let mut rig = rig_nodes(
        "drives-sim-following",
        |node| node.following_error_timeout_ms = 40,
        |_| {},
    );
    let start = rig.net.status(0).unwrap().actual_position;
    // 20 mm in one cycle: far beyond the 20 mm/s the stage can do.
    let events = cycles(&mut rig.net, 100, |net, _| {
        net.set_target(0, start + 20_000)
    });
    let first = |pred: &dyn Fn(&DriveEvent) -> bool| events.iter().position(pred);
    let bit = first(&|e| matches!(e, DriveEvent::FollowingError { node: 1, .. }));
    let emcy = first(
        &|e| matches!(e, DriveEvent::Emcy { node: 1, emcy } if emcy.code == code::FOLLOWING_ERROR),
    );
    let fault = first(&|e| matches!(e, DriveEvent::Fault { node: 1, .. }));
    assert!(
        bit.is_some() && emcy.is_some() && fault.is_some(),
        "{events:?}"
    );
    assert!(
        bit < fault,
        "statusword bit 13 is seen before the fault: {events:?}"
    );
    if let Some(DriveEvent::FollowingError {
        target_position,
        actual_position,
        ..
    }) = bit.map(|i| events[i])
    {
        assert_eq!(target_position, start + 20_000);
        assert!(actual_position < target_position - 5000);
    }
    assert_eq!(rig.net.status(0).unwrap().state, Some(State::Fault));
    assert_eq!(
        rig.net.status(0).unwrap().last_emcy.unwrap().name(),
        "following error"
    );
}

#[test]
fn shutdown_disables_every_drive_and_stops_the_pdos() {
    let mut rig = rig("drives-sim-shutdown", |_| {});
    cycles(&mut rig.net, 20, |_, _| {});
    assert_eq!(rig.net.shutdown().unwrap(), Vec::<u8>::new());
    assert_eq!(rig.net.phase(), Phase::PreOperational);
    std::thread::sleep(Duration::from_millis(20));
    for s in rig.sim.status() {
        assert_eq!(s.state, State::SwitchOnDisabled, "{s:?}");
        assert_eq!(
            s.nmt,
            cannula::canopen::nmt::NmtState::PreOperational,
            "{s:?}"
        );
    }
    assert!(
        rig.net.exchange(Instant::now()).is_err(),
        "no cycle after shutdown"
    );
}
