//! A drive fault injected in the middle of a `move_tip`: the loop quick-stops every drive within
//! two cycles of receiving the EMCY, enters mode fault with the cause, records all of it
//! (`/cannula/can`, `/cannula/events`, `/cannula/state`), and `reset_fault` recovers to hold.

mod daemon_support;

use std::time::Duration;

use cannula::control::command::{EndReason, FaultCause};
use cannula::server::{Command, Mode, MotionOutcome, MoveTip, Outcome};
use cannula::sim::runner::Injection;
use daemon_support::*;

const FAULTY_NODE: u8 = 3;
const CODE: u16 = 0x2310;

#[test]
fn drive_fault_mid_move_quick_stops_every_drive_and_is_recorded() {
    let _one = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let (config, text) = config_in(dir.path(), "");
    let runs = config.recording.directory.clone();
    let d = TestDaemon::start(config, text, true);
    d.enable_and_home();

    let tip = d.status().tip_position_mm;
    let Outcome::MotionStarted { motion_id } = d
        .execute(Command::MoveTip(MoveTip {
            position_mm: [tip.x, tip.y, tip.z + 4.0],
            direction: None,
            roll_rad: None,
            speed_mm_s: Some(2.0),
        }))
        .expect("move_tip accepted")
    else {
        panic!("move_tip started no motion");
    };
    assert!(d.wait(Duration::from_secs(2), |s| s.mode == Mode::MoveTip));
    // Well into the move (2 s at 2 mm/s): the tip is moving when the fault comes.
    std::thread::sleep(Duration::from_millis(400));
    let moving = d.status();
    assert_eq!(
        moving.mode,
        Mode::MoveTip,
        "still moving when the fault is injected"
    );
    d.daemon()
        .sim()
        .expect("simulated")
        .inject(Injection::DriveFault {
            node: FAULTY_NODE,
            code: CODE,
        });
    assert!(
        d.wait(Duration::from_secs(2), |s| s.mode == Mode::Fault),
        "no fault after the injection: {:?}",
        d.status().mode
    );
    let s = d.status();
    match s.fault {
        Some(FaultCause::Emcy { node, code, .. }) => {
            assert_eq!((node, code), (FAULTY_NODE, CODE));
        }
        other => panic!("fault cause should be the EMCY of node {FAULTY_NODE}: {other:?}"),
    }
    let end = s.last_motion.expect("the move ended");
    assert_eq!(end.id, motion_id);
    assert_eq!(end.outcome, MotionOutcome::Faulted);
    assert!(matches!(
        end.reason,
        Some(EndReason::Fault(FaultCause::Emcy { .. }))
    ));
    assert!(s.motion.is_none(), "no motion in fault: {:?}", s.motion);
    // The operator sees the cause by name.
    let snapshot = cannula::control::handle::snapshot(&s);
    let text = snapshot.fault.expect("fault text");
    assert!(
        text.contains("node 3") && text.contains("0x2310"),
        "status fault text: {text}"
    );
    // Motions are refused while in fault, and say why.
    let refused = d
        .execute(Command::Home)
        .expect_err("home must be refused in fault");
    assert!(refused.message.contains("fault"), "{}", refused.message);

    // Recovery: the simulated drive accepts the fault reset; the loop re-enables and holds.
    d.execute(Command::ResetFault).expect("reset_fault");
    assert!(
        d.wait(Duration::from_secs(5), |s| s.mode == Mode::Hold),
        "not holding after reset_fault: {:?}",
        d.status()
    );
    assert!(d.status().fault.is_none());
    let report = d.shutdown();
    let recording = report.recording.expect("recorded");
    assert_eq!(recording.stats.can_dropped, 0);

    let rec = Recording::read(&single_recording(&runs));
    let frames = can_frames(&rec);
    let emcy_at = frames
        .iter()
        .position(|f| {
            f.direction == "rx"
                && f.id == 0x080 + u16::from(FAULTY_NODE)
                && f.data.len() == 8
                && u16::from_le_bytes([f.data[0], f.data[1]]) == CODE
        })
        .expect("the EMCY frame of node 3 is recorded");
    let nodes: Vec<u8> = (1..=6).collect();
    for &node in &nodes {
        // The faulted drive has already run its own fault reaction (power stage off); it may
        // be sent disable voltage (0x00) instead: either way never enable operation again.
        let stopped = |cw: u16| cw == 0x0002 || (node == FAULTY_NODE && cw == 0x0000);
        let (k, _) = frames[emcy_at..]
            .iter()
            .enumerate()
            .find(|(_, f)| rpdo1_controlword(f).is_some_and(|(n, cw)| n == node && stopped(cw)))
            .unwrap_or_else(|| panic!("no quick-stop controlword to node {node} after the EMCY"));
        let syncs = frames[emcy_at..emcy_at + k]
            .iter()
            .filter(|f| f.direction == "tx" && f.id == SYNC_ID)
            .count();
        // The cycle that reads the EMCY sends the quick stop in its own RPDOs, before its
        // SYNC (cycle.rs promises the same cycle; the issue asks for two at most).
        assert_eq!(
            syncs, 0,
            "node {node}: quick stop only {syncs} SYNC periods after the EMCY"
        );
    }
    // Before the fault, the drives were driven with enable operation (0x0F), not quick stop.
    let before: Vec<u16> = frames[..emcy_at]
        .iter()
        .filter_map(rpdo1_controlword)
        .rev()
        .take(6)
        .map(|(_, cw)| cw)
        .collect();
    assert!(before.iter().all(|&cw| cw == 0x000F), "{before:x?}");

    let events = rec.topic("/cannula/events");
    let fault_event = events
        .iter()
        .find(|e| {
            let m = e["message"].as_str().unwrap_or("");
            m.contains("node 3") && m.contains("0x2310")
        })
        .unwrap_or_else(|| panic!("no fault event naming the cause: {events:#?}"));
    assert_eq!(fault_event["level"], 4, "an error: {fault_event}");
    assert!(
        events
            .iter()
            .any(|e| e["name"].as_str().unwrap_or("").contains("EMCY")
                || e["message"].as_str().unwrap_or("").contains("EMCY")),
        "the loop's EMCY event is recorded: {events:#?}"
    );

    let states = rec.topic("/cannula/state");
    let modes: Vec<&str> = states.iter().map(|s| s["mode"].as_str().unwrap()).collect();
    let first_fault = modes
        .iter()
        .position(|m| *m == "fault")
        .expect("fault state");
    assert_eq!(modes[first_fault - 1], "move_tip", "fault came mid-move");
    let after = &modes[first_fault..];
    let back = after
        .iter()
        .position(|m| *m == "hold")
        .expect("hold after reset");
    assert!(after[..back]
        .iter()
        .all(|m| *m == "fault" || *m == "disabled"));
}

#[test]
fn heartbeat_loss_faults_and_reset_is_refused_while_the_cause_persists() {
    let _one = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let (config, text) = config_in(dir.path(), "");
    let d = TestDaemon::start(config, text, false);
    d.enable_and_home();
    d.daemon()
        .sim()
        .expect("simulated")
        .inject(Injection::StopHeartbeat { node: 5 });
    assert!(
        d.wait(Duration::from_secs(3), |s| s.mode == Mode::Fault),
        "no fault after the heartbeat stopped: {:?}",
        d.status().mode
    );
    assert_eq!(
        d.status().fault,
        Some(FaultCause::HeartbeatLost { node: 5 }),
        "the cause names the silent node"
    );
    // Give it a few heartbeat periods: the cause is still there, so the fault stays.
    std::thread::sleep(Duration::from_millis(300));
    let refused = d
        .execute(Command::ResetFault)
        .expect_err("reset_fault must be refused while the heartbeat is missing");
    assert!(
        refused.message.contains("still present") && refused.message.contains("node 5"),
        "{}",
        refused.message
    );
    let s = d.wait_cycles(20);
    assert_eq!(
        s.mode,
        Mode::Fault,
        "still in fault after the refused reset"
    );
    d.shutdown();
}

#[test]
fn enabling_with_late_feedback_reaches_hold_and_stays() {
    let _one = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let (config, text) = config_in(dir.path(), "");
    let d = TestDaemon::start(config, text, false);
    // Node 1 answers SYNC a cycle and a half late: its TPDO misses the cycle that applies the
    // enable (a busy bus, a slow drive). The drive must stay enabled all the same.
    let sim = d.daemon().sim().expect("simulated");
    sim.inject(Injection::ResponseDelay {
        node: 1,
        delay: Duration::from_millis(3),
    });
    std::thread::sleep(Duration::from_millis(50));
    d.execute(Command::Enable).expect("enable");
    assert!(
        d.wait(Duration::from_secs(5), |s| s.mode == Mode::Hold),
        "not holding after enable: {:?}",
        d.status()
    );
    let s = d.wait_cycles(100);
    assert_eq!(s.mode, Mode::Hold, "fault after enable: {:?}", s.fault);
    let (outcome, _) = d.motion(Command::Home, Duration::from_secs(30));
    assert_eq!(outcome, MotionOutcome::Completed);
    d.shutdown();
}
