//! Runs N simulated nodes on one bus endpoint on their own thread.
//!
//! Every received frame goes to every node (each picks what concerns it); time advances with each
//! frame, and every millisecond when none comes. Frames the nodes send go out on the bus in the order produced. Frames one
//! node sends are not looped back to the other nodes of the same runner (they are drives: they
//! only listen to the master).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::config::NodeConfig;
use super::node::SimNode;
use super::SimError;
use crate::can::inproc::InprocBus;
use crate::can::{Bus, CanError, Received, Timestamp};
use crate::canopen::nmt::NmtState;
use crate::cia402::State;

/// When a frame arrived, on the nodes' clock: its receive timestamp (the kernel's on SocketCAN)
/// moved back from now by its age. A timestamp from the future or older than a few seconds is
/// another clock (a test's, a sender's on another machine): then the frame counts as arriving now.
fn arrival(stamp: Timestamp, now: Instant, wall_now: Timestamp) -> Instant {
    const MAX_AGE: Duration = Duration::from_secs(5);
    let Some(age) = wall_now.as_nanos().checked_sub(stamp.as_nanos()) else {
        return now;
    };
    let age = Duration::from_nanos(age);
    if age > MAX_AGE {
        return now;
    }
    now.checked_sub(age).unwrap_or(now)
}

/// How often the nodes' time advances when the bus is quiet.
const TICK: Duration = Duration::from_millis(1);

/// A fault to inject into a running simulator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Injection {
    /// The drive faults now with this EMCY code.
    DriveFault { node: u8, code: u16 },
    /// The heartbeat of this node stops.
    StopHeartbeat { node: u8 },
    /// The node stops answering.
    Mute { node: u8 },
    /// Set the response delay (SDO responses and TPDOs).
    ResponseDelay { node: u8, delay: Duration },
    /// Set the probability that a frame in or out of this node is lost.
    DropRate { node: u8, rate: f64 },
}

/// What a node looks like from outside, refreshed by the runner.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NodeStatus {
    pub node: u8,
    pub nmt: NmtState,
    pub state: State,
    pub statusword: u16,
    pub position: i32,
}

/// The simulator before it runs: nodes and a bus.
pub struct SimRunner {
    nodes: Vec<SimNode>,
    bus: Box<dyn Bus>,
}

impl SimRunner {
    /// One node per configuration, all powered on now.
    pub fn new(bus: Box<dyn Bus>, configs: Vec<NodeConfig>) -> Result<SimRunner, SimError> {
        let now = Instant::now();
        let mut nodes: Vec<SimNode> = Vec::with_capacity(configs.len());
        for cfg in configs {
            let node = SimNode::new(cfg, now)?;
            if nodes.iter().any(|n| n.node_id() == node.node_id()) {
                return Err(SimError::DuplicateNode {
                    node_id: node.node_id(),
                });
            }
            nodes.push(node);
        }
        Ok(SimRunner { nodes, bus })
    }

    /// The simulator on a new private in-process bus; returns the master's endpoint on it and
    /// the running simulator.
    pub fn spawn_inproc(
        name: &str,
        configs: Vec<NodeConfig>,
    ) -> Result<(InprocBus, SimHandle), SimError> {
        let master = InprocBus::new(name);
        let sim = SimRunner::new(Box::new(master.endpoint()), configs)?.spawn()?;
        Ok((master, sim))
    }

    /// Start the simulator thread.
    pub fn spawn(self) -> Result<SimHandle, SimError> {
        let stop = Arc::new(AtomicBool::new(false));
        let status = Arc::new(Mutex::new(Vec::new()));
        let (tx, rx) = mpsc::channel();
        let thread = {
            let stop = stop.clone();
            let status = status.clone();
            std::thread::Builder::new()
                .name("cannula-sim".into())
                .spawn(move || self.run(&stop, &status, &rx))
                .map_err(SimError::Thread)?
        };
        Ok(SimHandle {
            stop,
            status,
            injections: tx,
            thread: Some(thread),
        })
    }

    /// Run on the current thread until `stop` is set.
    pub fn run(
        mut self,
        stop: &AtomicBool,
        status: &Mutex<Vec<NodeStatus>>,
        injections: &mpsc::Receiver<Injection>,
    ) -> Result<(), SimError> {
        let mut out = Vec::with_capacity(256);
        let mut last_tick = Instant::now();
        let mut last_status: Option<Instant> = None;
        let bus_name = self.bus.name().to_owned();
        let bus_err = |source: CanError| SimError::Bus {
            bus: bus_name.clone(),
            source,
        };
        tracing::info!(bus = %bus_name, nodes = self.nodes.len(), "simulated drives running");
        while !stop.load(Ordering::Relaxed) {
            while let Ok(inj) = injections.try_recv() {
                self.inject(inj);
            }
            let wait = TICK.saturating_sub(last_tick.elapsed());
            // Each frame is handled at the time it arrived, and the nodes' time advances only
            // as far as what has been read while frames are waiting: a simulator starved for a
            // while (a loaded host, an emulated guest) would otherwise judge its heartbeat
            // consumer at the present with the master's heartbeats still in its socket queue,
            // and fault on a master that never went silent (seen in the HIL guest: EMCY 0x8130
            // with no gap over 170 ms on the bus). One frame per turn, so what it answers goes
            // out at once, however long the backlog.
            // A recoverable bus error is logged and counts as nothing received.
            let frame_or_nothing = |r: Result<Option<Received>, CanError>| match r {
                Ok(r) => Ok(r),
                Err(e) if e.is_recoverable() => {
                    tracing::warn!(error = %e, "simulator bus reported an error");
                    Ok(None)
                }
                Err(e) => Err(bus_err(e)),
            };
            let received = frame_or_nothing(self.bus.recv_timeout(wait))?;
            let now = Instant::now();
            // The nodes' time may pass to `now` only if nothing stamped before it waits: this
            // thread can be descheduled between the receive timing out and reading the clock
            // (for seconds on an emulated guest), and a tick then would judge the heartbeat
            // consumers with the heartbeats of that gap still queued (EMCY 0x8130 with the
            // master's heartbeat regular on the bus, seen in the HIL guest). So look once more.
            let received = match received {
                None if now.duration_since(last_tick) >= TICK => {
                    frame_or_nothing(self.bus.try_recv())?
                }
                r => r,
            };
            match received {
                Some(rx) => {
                    let at = arrival(rx.timestamp, Instant::now(), Timestamp::now());
                    for node in &mut self.nodes {
                        node.handle(&rx.frame, at, &mut out);
                    }
                    // Handling a frame lets every node's time pass up to it, as a tick does:
                    // on a busy bus ticks would only repeat that work (a third of the
                    // simulator's time, too much for an emulated guest to keep up).
                    last_tick = now;
                }
                None if now.duration_since(last_tick) >= TICK => {
                    last_tick = now;
                    for node in &mut self.nodes {
                        node.tick(now, &mut out);
                    }
                }
                None => {}
            }
            for f in out.drain(..) {
                match self.bus.send(&f) {
                    Ok(()) => {}
                    Err(e) if e.is_recoverable() => {
                        tracing::warn!(error = %e, frame = ?f, "simulator could not send")
                    }
                    Err(e) => return Err(bus_err(e)),
                }
            }
            if last_status.is_none_or(|t| now.duration_since(t) >= Duration::from_millis(5)) {
                last_status = Some(now);
                let mut s = status.lock().unwrap_or_else(|e| e.into_inner());
                s.clear();
                s.extend(self.nodes.iter().map(|n| NodeStatus {
                    node: n.node_id(),
                    nmt: n.nmt_state(),
                    state: n.state(),
                    statusword: n.statusword(),
                    position: n.position(),
                }));
            }
        }
        tracing::info!(bus = %bus_name, "simulated drives stopped");
        Ok(())
    }

    fn inject(&mut self, inj: Injection) {
        let target = match inj {
            Injection::DriveFault { node, .. }
            | Injection::StopHeartbeat { node }
            | Injection::Mute { node }
            | Injection::ResponseDelay { node, .. }
            | Injection::DropRate { node, .. } => node,
        };
        let Some(node) = self.nodes.iter_mut().find(|n| n.node_id() == target) else {
            tracing::warn!(
                node = target,
                "fault injection for a node that is not simulated"
            );
            return;
        };
        match inj {
            Injection::DriveFault { code, .. } => node.inject_drive_fault(code),
            Injection::StopHeartbeat { .. } => {
                node.faults_mut().heartbeat_stop_at = Some(Duration::ZERO)
            }
            Injection::Mute { .. } => node.faults_mut().mute_at = Some(Duration::ZERO),
            Injection::ResponseDelay { delay, .. } => node.faults_mut().response_delay = delay,
            Injection::DropRate { rate, .. } => node.faults_mut().drop_rate = rate.clamp(0.0, 1.0),
        }
    }
}

/// A running simulator; dropping it stops the thread.
pub struct SimHandle {
    stop: Arc<AtomicBool>,
    status: Arc<Mutex<Vec<NodeStatus>>>,
    injections: mpsc::Sender<Injection>,
    thread: Option<JoinHandle<Result<(), SimError>>>,
}

impl SimHandle {
    /// Inject a fault (takes effect within a millisecond or so).
    pub fn inject(&self, injection: Injection) {
        let _ = self.injections.send(injection);
    }

    /// The nodes as last seen by the runner (refreshed every 5 ms).
    pub fn status(&self) -> Vec<NodeStatus> {
        self.status
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// Whether the thread has ended (by itself only on a bus error).
    pub fn is_finished(&self) -> bool {
        self.thread.as_ref().is_none_or(|t| t.is_finished())
    }

    /// Stop the thread and return how it ended.
    pub fn stop(mut self) -> Result<(), SimError> {
        self.shutdown()
    }

    fn shutdown(&mut self) -> Result<(), SimError> {
        self.stop.store(true, Ordering::Relaxed);
        match self.thread.take() {
            Some(t) => t.join().unwrap_or(Ok(())),
            None => Ok(()),
        }
    }
}

impl Drop for SimHandle {
    fn drop(&mut self) {
        let _ = self.shutdown();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can::Frame;
    use std::time::SystemTime;

    #[test]
    fn a_frame_counts_at_the_time_it_arrived_when_its_stamp_is_on_this_clock() {
        let now = Instant::now();
        let wall = Timestamp::from_nanos(1_800_000_000_000_000_000);
        let stamp = Timestamp::from_nanos(wall.as_nanos() - 2_000_000_000);
        assert_eq!(arrival(stamp, now, wall), now - Duration::from_secs(2));
        assert_eq!(arrival(wall, now, wall), now);
    }

    #[test]
    fn a_stamp_from_another_clock_counts_as_now() {
        let now = Instant::now();
        let wall = Timestamp::from_nanos(1_800_000_000_000_000_000);
        // From the future, far in the past (a test's counter clock), or zero.
        for stamp in [
            wall.as_nanos() + 1,
            wall.as_nanos() - 6_000_000_000,
            1_000,
            0,
        ] {
            assert_eq!(arrival(Timestamp::from_nanos(stamp), now, wall), now);
        }
    }

    /// A bus on which the master's heartbeat is regular: a heartbeat is due every 10 ms of
    /// wall time and queued with its due time as its stamp. Once, when a receive times out,
    /// the thread is held 200 ms before it returns (a deschedule), so the heartbeats of that
    /// gap are queued, stamped, and unread when the runner next reads its clock. Beats stop
    /// after `beats_for`.
    struct StallingBus {
        start: SystemTime,
        next_beat: Duration,
        beats_for: Duration,
        stalled: bool,
        inbox: std::collections::VecDeque<Received>,
        sent: Arc<Mutex<Vec<(SystemTime, Frame)>>>,
    }

    const BEAT: Duration = Duration::from_millis(10);

    impl StallingBus {
        fn queue_due(&mut self) {
            let elapsed = self.start.elapsed().unwrap_or_default();
            while self.next_beat <= elapsed.min(self.beats_for) {
                let stamp = Timestamp::from_system_time(self.start + self.next_beat);
                let frame = Frame::new(0x77F, &[0x05]).unwrap();
                self.inbox.push_back(Received {
                    frame,
                    timestamp: stamp,
                });
                self.next_beat += BEAT;
            }
        }
    }

    impl Bus for StallingBus {
        fn send(&mut self, frame: &Frame) -> Result<(), CanError> {
            self.sent.lock().unwrap().push((SystemTime::now(), *frame));
            Ok(())
        }
        fn try_recv(&mut self) -> Result<Option<Received>, CanError> {
            self.queue_due();
            Ok(self.inbox.pop_front())
        }
        fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Received>, CanError> {
            let deadline = Instant::now() + timeout;
            loop {
                if let Some(r) = self.try_recv()? {
                    return Ok(Some(r));
                }
                if Instant::now() >= deadline {
                    let elapsed = self.start.elapsed().unwrap_or_default();
                    if !self.stalled && elapsed > Duration::from_millis(100) {
                        self.stalled = true;
                        std::thread::sleep(Duration::from_millis(200));
                    }
                    return Ok(None);
                }
                std::thread::sleep(Duration::from_micros(200));
            }
        }
        fn name(&self) -> &str {
            "stalling"
        }
    }

    #[test]
    fn a_stall_with_the_masters_heartbeats_queued_is_not_a_lost_master() {
        use crate::sim::config::default_axes;
        use crate::sim::NodeConfig;
        let sent = Arc::new(Mutex::new(Vec::new()));
        let start = SystemTime::now();
        let beats_for = Duration::from_millis(450);
        let mut bus = StallingBus {
            start,
            next_beat: Duration::ZERO,
            beats_for,
            stalled: false,
            inbox: Default::default(),
            sent: sent.clone(),
        };
        // Every drive watches the master (0x7F) with 50 ms: 0x1016:1 by SDO, first thing.
        for axis in default_axes() {
            let request = [0x23, 0x16, 0x10, 0x01, 50, 0, 0x7F, 0];
            bus.inbox.push_back(Received {
                frame: Frame::new(0x600 + u16::from(axis.node_id), &request).unwrap(),
                timestamp: Timestamp::now(),
            });
        }
        let configs = default_axes().into_iter().map(NodeConfig::new).collect();
        let sim = SimRunner::new(Box::new(bus), configs)
            .unwrap()
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(700));
        sim.stop().unwrap();

        let sent = sent.lock().unwrap();
        let answered = sent.iter().filter(|(_, f)| f.id() & 0x780 == 0x580).count();
        assert_eq!(answered, 6, "every drive answered the consumer write");
        let lost: Vec<(Duration, u16)> = sent
            .iter()
            .filter(|(_, f)| {
                f.id() & 0x780 == 0x080 && f.data().len() == 8 && f.data()[..2] == [0x30, 0x81]
            })
            .map(|(t, f)| (t.duration_since(start).unwrap_or_default(), f.id()))
            .collect();
        // The heartbeat stops at 450 ms: then, and only then, every drive reports it lost.
        assert_eq!(lost.len(), 6, "one EMCY 0x8130 per drive: {lost:?}");
        for (at, id) in &lost {
            assert!(
                *at >= beats_for + Duration::from_millis(50),
                "drive 0x{:X} reported the master lost at {at:?}, with its heartbeat regular",
                id - 0x80
            );
        }
    }
}
