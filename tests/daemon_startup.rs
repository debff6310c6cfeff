//! The master's heartbeat from bring-up through the hand-over to the loop: a start-up held slow
//! (1.2 s, more than twice the 500 ms the drives are told to expect the heartbeat within, and
//! about twice the 615 ms gap that faulted every drive on a loaded 2-core machine) on the loop
//! thread before bring-up (a slow real-time setup) and on the starting thread after it (a slow
//! hand-over) must not let any drive miss the heartbeat: no EMCY on the bus at all, no drive
//! fault, no fault cleared, and the loop comes up disabled and enables to hold without a reset.

mod daemon_support;

use std::time::Duration;

use cannula::cia402::State;
use cannula::control::daemon::{Daemon, DaemonOptions};
use cannula::server::Mode;
use daemon_support::*;

const STALL: Duration = Duration::from_millis(1200);

#[test]
fn a_slow_start_up_never_lets_a_drive_miss_the_master_heartbeat() {
    let _one = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let (config, text) = config_in(dir.path(), "");
    let drive_timeout_ms = 500;
    assert!(STALL > Duration::from_millis(2 * drive_timeout_ms));
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let options = DaemonOptions {
        simulate: true,
        record: true,
        startup_stall: STALL,
        ..DaemonOptions::new(config.clone(), text)
    };
    let started = std::time::Instant::now();
    let daemon = Daemon::start(options, runtime.handle()).expect("daemon starts");
    assert!(
        started.elapsed() >= 2 * STALL,
        "both stalls happened: {:?}",
        started.elapsed()
    );
    let sim_states: Vec<_> = daemon
        .sim()
        .expect("simulated drives")
        .status()
        .iter()
        .map(|n| (n.node, n.state))
        .collect();
    assert!(
        sim_states.iter().all(|(_, s)| !s.is_fault()),
        "a drive faulted during the slow start: {sim_states:?}"
    );
    let handle = daemon.handle();
    let test = TestDaemon {
        runtime,
        daemon: Some(daemon),
        handle,
    };
    assert!(test.wait(Duration::from_secs(3), |s| s.cycle > 10));
    let status = test.status();
    assert_eq!(status.mode, Mode::Disabled, "{:?}", status.fault);
    test.execute(cannula::server::Command::Enable)
        .expect("enable");
    assert!(
        test.wait(Duration::from_secs(5), |s| s.mode == Mode::Hold),
        "not holding after enable: {:?}",
        test.status()
    );
    // Hold a while: the loop's own heartbeat keeps them too.
    std::thread::sleep(Duration::from_millis(700));
    assert_eq!(test.status().mode, Mode::Hold);
    let sim_states: Vec<_> = test
        .daemon()
        .sim()
        .unwrap()
        .status()
        .iter()
        .map(|n| n.state)
        .collect();
    assert!(
        sim_states.iter().all(|s| *s == State::OperationEnabled),
        "{sim_states:?}"
    );
    test.shutdown();

    let rec = Recording::read(&single_recording(&config.recording.directory));
    let frames = can_frames(&rec);
    assert!(
        frames.iter().any(|f| f.id == 0x77F),
        "master heartbeat recorded"
    );
    let emcy: Vec<_> = frames
        .iter()
        .filter(|f| f.direction == "rx" && (0x081..=0x0FF).contains(&f.id))
        .collect();
    assert!(emcy.is_empty(), "a drive sent EMCY: {emcy:x?}");
    // Independently of the EMCY: the drives' statuswords in their TPDOs never showed a fault.
    let faulted: Vec<_> = frames
        .iter()
        .filter(|f| f.direction == "rx" && (0x181..=0x1FF).contains(&f.id) && f.data.len() >= 2)
        .filter(|f| u16::from_le_bytes([f.data[0], f.data[1]]) & 0x0008 != 0)
        .collect();
    assert!(faulted.is_empty(), "a TPDO showed a fault: {faulted:x?}");
    // On the bus as recorded: from the first drive told to watch the heartbeat (0x1016:1
    // written) to the last one released (0x1016:1 = 0 at shutdown), the master's heartbeat never
    // paused for anything near the drives' 500 ms (its period is 100 ms). This holds even where
    // the simulator would not notice (its watch starts with the first heartbeat after the write).
    let mut beats = Vec::new();
    let (mut armed, mut released) = (None, None);
    for m in rec
        .messages
        .iter()
        .filter(|m| m.channel.topic == "/cannula/can")
    {
        let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        let id = v["id"].as_u64().unwrap();
        let data: Vec<u64> = v["data"]
            .as_array()
            .unwrap()
            .iter()
            .map(|b| b.as_u64().unwrap())
            .collect();
        if v["direction"] == "tx" && id == 0x77F {
            beats.push(m.log_time);
        }
        let consumer_write = v["direction"] == "tx"
            && (0x601..=0x67F).contains(&id)
            && data.len() == 8
            && data[1..4] == [0x16, 0x10, 0x01];
        if consumer_write && data[4..8] != [0, 0, 0, 0] {
            armed.get_or_insert(m.log_time);
        }
        if consumer_write && data[4..8] == [0, 0, 0, 0] {
            released = Some(m.log_time);
        }
    }
    let (armed, released) = (
        armed.expect("the drives were told to watch the heartbeat"),
        released.expect("the drives' heartbeat consumers were released at shutdown"),
    );
    let watched: Vec<u64> = beats
        .iter()
        .copied()
        .filter(|&t| t >= armed && t <= released)
        .collect();
    let mut edges = vec![armed];
    edges.extend(&watched);
    edges.push(released);
    let worst_ms = edges
        .windows(2)
        .map(|w| (w[1] - w[0]) as f64 * 1e-6)
        .fold(0.0, f64::max);
    assert!(
        worst_ms < 300.0,
        "the master heartbeat paused {worst_ms:.0} ms while the drives watched it"
    );

    let events = rec.topic("/cannula/events");
    let bad: Vec<_> = events
        .iter()
        .filter(|e| {
            let m = format!("{} {}", e["name"], e["message"]);
            m.contains("EMCY") || m.contains("fault") || m.contains("heartbeat")
        })
        .collect();
    assert!(bad.is_empty(), "{bad:#?}");
}
