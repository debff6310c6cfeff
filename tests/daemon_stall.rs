//! A stall of the control loop, injected on a clock the test controls: the loop (a
//! `ControlCycle` on the simulated drives, recording) is handed ticks from `PeriodicTimer::advance`
//! at wake-up times the test chooses, one of them 60 ms past its deadline and one 150 ms past.
//! The test only sleeps to keep the simulated drives in step with those times; every assertion
//! is on the numbers it injected, read back from the bus frames and from the recording.
//!
//! - each stall is one `/cannula/events` record with its length and periods without SYNC;
//! - the state after it carries `missed_cycles`, and the cycle numbers jump by exactly that;
//! - lateness counts from the deadline missed (60 ms, not the 0.x ms past the last period);
//! - the stall beyond `control.max_stall_ms` (100 ms by default) is a fault whose quick stop is
//!   in the RPDOs of the very cycle that ran after it, while the shorter stall is not;
//! - `cannula review` counts the skipped cycles apart from recording gaps.

mod daemon_support;

use std::sync::{Arc, Mutex};
use std::time::Duration;

use cannula::can::{Bus, CanError, Frame, Received};
use cannula::control::bus_tap::RecordingBus;
use cannula::control::command::{Envelope, FaultCause, LoopCommand, LoopStatus};
use cannula::control::cycle::{ring_pair, ControlCycle, CycleSetup};
use cannula::control::daemon::loop_axes;
use cannula::control::rt::{monotonic_ns, PeriodicTimer, Tick};
use cannula::control::safety::Safety;
use cannula::drives::{DriveNetwork, NetworkConfig};
use cannula::kinematics::Model;
use cannula::record::{Recorder, RecorderConfig};
use cannula::review::{review, ReviewOptions};
use cannula::server::Mode;
use daemon_support::*;

const MS: u64 = 1_000_000;

/// The bus as the loop sees it, keeping a copy of every frame the loop sends.
struct Capture {
    inner: Box<dyn Bus>,
    sent: Arc<Mutex<Vec<Frame>>>,
}

impl Bus for Capture {
    fn send(&mut self, frame: &Frame) -> Result<(), CanError> {
        self.sent.lock().unwrap().push(*frame);
        self.inner.send(frame)
    }
    fn try_recv(&mut self) -> Result<Option<Received>, CanError> {
        self.inner.try_recv()
    }
    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Received>, CanError> {
        self.inner.recv_timeout(timeout)
    }
    fn name(&self) -> &str {
        self.inner.name()
    }
}

/// The loop under test with the clock in the test's hands.
struct Rig {
    cycle: ControlCycle,
    timer: PeriodicTimer,
    commands: rtrb::Producer<Envelope>,
    status: rtrb::Consumer<LoopStatus>,
    sent: Arc<Mutex<Vec<Frame>>>,
    latest: Option<LoopStatus>,
    seq: u64,
}

impl Rig {
    /// One cycle woken at `now_ns` (scripted): returns its tick and the frames it sent.
    fn run_at(&mut self, now_ns: u64) -> (Tick, Vec<Frame>) {
        // Real time follows the script so the simulated drives see the same stall.
        let real = monotonic_ns();
        if now_ns > real {
            std::thread::sleep(Duration::from_nanos(now_ns - real));
        }
        self.sent.lock().unwrap().clear();
        let tick = self.timer.advance(now_ns);
        self.cycle.run(&tick, now_ns);
        while let Ok(s) = self.status.pop() {
            self.latest = Some(s);
        }
        (tick, std::mem::take(&mut *self.sent.lock().unwrap()))
    }

    /// `count` on-time cycles (50 us after each deadline).
    fn run_on_time(&mut self, count: usize, next_deadline: &mut u64, period: u64) {
        for _ in 0..count {
            let (tick, _) = self.run_at(*next_deadline + 50_000);
            assert_eq!(tick.missed, 0);
            *next_deadline = tick.deadline_ns + period;
        }
    }

    fn command(&mut self, command: LoopCommand) {
        self.seq += 1;
        self.commands
            .push(Envelope {
                seq: self.seq,
                command,
            })
            .unwrap();
    }

    fn mode(&self) -> Mode {
        self.latest.as_ref().expect("a status").mode
    }
}

/// RPDO1 controlwords in `frames`, by node.
fn controlwords(frames: &[Frame]) -> Vec<(u8, u16)> {
    frames
        .iter()
        .filter(|f| (0x201..=0x27F).contains(&f.id()) && f.len() >= 2)
        .map(|f| {
            (
                (f.id() - 0x200) as u8,
                u16::from_le_bytes([f.data()[0], f.data()[1]]),
            )
        })
        .collect()
}

#[test]
fn a_stall_is_recorded_in_full_and_one_beyond_the_limit_quick_stops_in_the_next_cycle() {
    let _one = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let (config, text) = config_in(dir.path(), "");
    assert_eq!(config.control.max_stall_ms, 100.0, "the default limit");
    let model = Model::from_config(&config).unwrap();
    let axes = loop_axes(&config).unwrap();
    let drives = axes.len();

    let mut rec_cfg = RecorderConfig::new(dir.path().join("runs"));
    rec_cfg.config_toml = text;
    let (recorder, mut loop_recorder) = Recorder::start(rec_cfg, None).unwrap();
    let nodes = axes.iter().map(|a| config.sim.node(a.clone())).collect();
    let (master, sim) = cannula::sim::SimRunner::spawn_inproc("daemon-stall", nodes).unwrap();
    let sent = Arc::new(Mutex::new(Vec::new()));
    let capture = Capture {
        inner: Box::new(master),
        sent: sent.clone(),
    };
    let tap = loop_recorder.take_can_tap().expect("a CAN tap");
    let bus = Box::new(RecordingBus::new(Box::new(capture), tap));
    let period = config.control.period();
    let period_ns = period.as_nanos() as u64;
    let mut network =
        DriveNetwork::new(bus, NetworkConfig::from_axes(&axes, period).unwrap()).unwrap();
    network.bring_up().expect("bring-up on the simulator");

    let (loop_rings, handle_rings) = ring_pair();
    let start = monotonic_ns();
    let cycle = ControlCycle::new(
        CycleSetup {
            model,
            safety: Safety::new(config.safety),
            axes,
            control: config.control.clone(),
            network,
            rings: loop_rings,
            recorder: Some(loop_recorder),
        },
        start,
    );
    let mut next_deadline = start + period_ns;
    let mut rig = Rig {
        cycle,
        timer: PeriodicTimer::starting_at(period, next_deadline),
        commands: handle_rings.commands,
        status: handle_rings.status,
        sent,
        latest: None,
        seq: 0,
    };

    rig.command(LoopCommand::Enable);
    for _ in 0..1000 {
        rig.run_on_time(1, &mut next_deadline, period_ns);
        if rig.mode() == Mode::Hold {
            break;
        }
    }
    assert_eq!(rig.mode(), Mode::Hold, "the drives enabled");
    rig.run_on_time(20, &mut next_deadline, period_ns);

    // A 60 ms stall: below the limit, recorded, no fault.
    let (tick, frames) = rig.run_at(next_deadline + 60 * MS);
    assert_eq!((tick.lateness_ns, tick.missed), (60 * MS, 30));
    let short_stall_cycle = tick.cycle;
    next_deadline = tick.deadline_ns + (tick.missed + 1) * period_ns;
    assert_eq!(
        rig.mode(),
        Mode::Hold,
        "a stall under the limit is no fault"
    );
    let cws = controlwords(&frames);
    assert_eq!(cws.len(), drives, "{cws:x?}");
    assert!(cws.iter().all(|&(_, cw)| cw == 0x000F), "{cws:x?}");
    assert_eq!(rig.cycle.timing().skipped_cycles, 30);
    rig.run_on_time(20, &mut next_deadline, period_ns);

    // A 150 ms stall: beyond the 100 ms limit, a fault; the cycle that runs after it sends the
    // quick stop (controlword 0x02) to every drive, before its SYNC.
    let (tick, frames) = rig.run_at(next_deadline + 150 * MS);
    assert_eq!((tick.lateness_ns, tick.missed), (150 * MS, 75));
    let long_stall_cycle = tick.cycle;
    next_deadline = tick.deadline_ns + (tick.missed + 1) * period_ns;
    let status = rig.latest.unwrap();
    assert_eq!(status.mode, Mode::Fault);
    assert_eq!(
        status.fault,
        Some(FaultCause::Stall {
            lateness_ns: 150 * MS,
            periods: 75,
            limit_ms: 100.0
        })
    );
    let cws = controlwords(&frames);
    assert_eq!(cws.len(), drives, "{cws:x?}");
    assert!(cws.iter().all(|&(_, cw)| cw == 0x0002), "{cws:x?}");
    let sync_at = frames
        .iter()
        .position(|f| f.id() == SYNC_ID)
        .expect("a SYNC");
    assert!(
        frames[..sync_at]
            .iter()
            .filter(|f| (0x201..=0x27F).contains(&f.id()))
            .count()
            == drives,
        "the quick stops go out before the cycle's SYNC"
    );
    let timing = rig.cycle.timing().clone();
    assert_eq!(timing.overruns, 2);
    assert_eq!(timing.skipped_cycles, 105);
    let worst = timing.worst_stall.expect("a worst stall");
    assert_eq!(
        (worst.cycle, worst.lateness_ns, worst.periods),
        (long_stall_cycle, 150 * MS, 75)
    );
    assert_eq!(timing.lateness.percentiles().max_ns / MS, 150);
    rig.run_on_time(10, &mut next_deadline, period_ns);

    let _ = rig.cycle.network_mut().shutdown();
    drop(rig.cycle.take_recorder());
    drop(rig);
    sim.stop().unwrap();
    let summary = recorder.finish().unwrap();
    assert_eq!(summary.stats.state_dropped, 0);
    assert_eq!(summary.stats.event_dropped, 0);

    // Read back independently: the events, the states, then the review.
    let rec = Recording::read(&summary.path);
    let stalls: Vec<String> = rec
        .topic("/cannula/events")
        .iter()
        .filter_map(|e| e["message"].as_str().map(str::to_owned))
        .filter(|m| m.starts_with("stall"))
        .collect();
    assert_eq!(
        stalls,
        [
            "stall (60 ms, 30 periods without SYNC)",
            "stall (150 ms, 75 periods without SYNC)"
        ]
    );
    let states = rec.topic("/cannula/state");
    let at = |cycle: u64| {
        states
            .iter()
            .position(|s| s["cycle"] == cycle)
            .unwrap_or_else(|| panic!("no state of cycle {cycle}"))
    };
    for (cycle, missed, lateness) in [
        (short_stall_cycle, 30, 60 * MS),
        (long_stall_cycle, 75, 150 * MS),
    ] {
        let i = at(cycle);
        assert_eq!(states[i]["missed_cycles"], missed);
        assert_eq!(states[i]["lateness_ns"], lateness);
        assert_eq!(
            states[i - 1]["cycle"],
            cycle - missed - 1,
            "the jump is the skip"
        );
        assert_eq!(states[i - 1]["missed_cycles"], 0);
    }
    assert_eq!(states[at(long_stall_cycle)]["mode"], "fault");
    assert_eq!(states[at(long_stall_cycle) - 1]["mode"], "hold");

    let r = review(&summary.path, &ReviewOptions::default()).unwrap();
    let t = &r.summary.timing;
    assert_eq!((t.stalls, t.skipped_cycles), (2, 105));
    assert_eq!(
        (t.lost_records, t.recording_gaps, t.unattributed),
        (0, 0, 0)
    );
    assert_eq!(t.missing_cycles, 105);
    assert_eq!(t.lateness_us.max, 150_000.0);
    let text = r.summary.to_string();
    assert!(
        text.contains(
            "skipped by the loop: 105 cycles in 2 stalls; lost from the recording: 0 records in 0 gaps"
        ),
        "{text}"
    );
}
