//! The master's cycle against the simulated drives in lockstep: one thread, a scripted clock,
//! every frame handed over by hand, and chosen TPDOs delayed or dropped for chosen cycles.
//!
//! Both sides are sans-IO: the master is the [`CyclicMaster`], the drives are [`SimNode`]s. A
//! frame the master produces is handled by every node at once, at the scripted time, and what
//! the nodes answer waits in the master's queue until the next cycle hands it to `on_frame`.
//! No bus, no thread, no lock, no sleep: a cycle's outcome depends on the script alone.
//!
//! Bring-up is `DriveNetwork::bring_up` as the daemon runs it (blocking, on the wall clock,
//! through a [`Bus`] whose far side is the same nodes; they answer within the master's `send`,
//! so it never waits for them). Then `DriveNetwork::into_cyclic` hands over the cyclic master
//! and the bus is gone. The scripted clock starts there: cycle `k` runs at `base + k * cycle`.
#![allow(dead_code)]

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use cannula::can::{Bus, CanError, Frame, Received, Timestamp};
use cannula::canopen::cob;
use cannula::canopen::pdo::{CspCommand, CspFeedback};
use cannula::cia402::AxisConfig;
use cannula::drives::{CyclicMaster, DriveEvent, DriveNetwork, NetworkConfig, Routed};
use cannula::sim::config::default_axes;
use cannula::sim::{NodeConfig, SimNode};

pub const CYCLE: Duration = Duration::from_millis(2);

/// What happens to one drive's TPDO1 answering one cycle's SYNC.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fate {
    /// It reaches the master `n` cycles late: not at the next cycle's receive but `n` later.
    Late(usize),
    /// It never reaches the master.
    Lost,
}

/// The far side of the bus: the simulated drives, the clock they read and the master's queue.
struct Wire {
    nodes: Vec<SimNode>,
    /// The scripted time; `None` during bring-up, when the nodes read the wall clock as the
    /// master does.
    clock: Option<Instant>,
    cycle: usize,
    /// Frames for the master's next receive, in bus order.
    to_master: VecDeque<Frame>,
    /// Late frames and the cycle at whose receive they arrive.
    held: Vec<(usize, Frame)>,
    /// (node, cycle of the SYNC, fate) for TPDO1s.
    script: Vec<(u8, usize, Fate)>,
    /// Every frame the master sent since the scripted clock started, with its cycle.
    sent: Vec<(usize, Frame)>,
    out: Vec<Frame>,
}

impl Wire {
    fn now(&self) -> Instant {
        self.clock.unwrap_or_else(Instant::now)
    }

    /// Frames the nodes produced go to the master, except a scripted TPDO1.
    fn route_out(&mut self) {
        for frame in std::mem::take(&mut self.out) {
            let id = frame.id();
            let scripted = self.clock.is_some();
            let fate = self
                .script
                .iter()
                .filter(|_| scripted)
                .find(|&&(node, cycle, _)| id == cob::TPDO1 + node as u16 && cycle == self.cycle)
                .map(|&(_, _, fate)| fate);
            // A drive sends its frames in order: one behind a late one waits behind it.
            let behind = self
                .held
                .iter()
                .filter(|(_, f)| f.id() == id)
                .map(|&(due, _)| due)
                .max();
            match fate {
                None => match behind {
                    Some(due) => self.held.push((due, frame)),
                    None => self.to_master.push_back(frame),
                },
                Some(Fate::Lost) => {}
                Some(Fate::Late(n)) => {
                    let due = behind.unwrap_or(0).max(self.cycle + 1 + n);
                    self.held.push((due, frame));
                }
            }
        }
    }

    fn tick(&mut self) {
        let now = self.now();
        let mut out = std::mem::take(&mut self.out);
        for node in &mut self.nodes {
            node.tick(now, &mut out);
        }
        self.out = out;
        self.route_out();
    }

    /// A frame from the master: every node handles it now; it is recorded once the scripted
    /// clock runs.
    fn deliver(&mut self, frame: &Frame) {
        let now = self.now();
        if self.clock.is_some() {
            let cycle = self.cycle;
            self.sent.push((cycle, *frame));
        }
        let mut out = std::mem::take(&mut self.out);
        for node in &mut self.nodes {
            node.handle(frame, now, &mut out);
        }
        self.out = out;
        self.route_out();
    }
}

fn lock(wire: &Mutex<Wire>) -> MutexGuard<'_, Wire> {
    // One thread: nothing can hold the lock while it panics and leave the wire inconsistent.
    wire.lock().unwrap_or_else(|e| e.into_inner())
}

/// The master's end of the wire during bring-up. (A `Bus` must be `Send`, hence the mutex;
/// only this thread ever takes it, and the cycles run without it.)
struct BringUpBus {
    wire: Arc<Mutex<Wire>>,
}

impl Bus for BringUpBus {
    fn send(&mut self, frame: &Frame) -> Result<(), CanError> {
        lock(&self.wire).deliver(frame);
        Ok(())
    }

    fn try_recv(&mut self) -> Result<Option<Received>, CanError> {
        Ok(lock(&self.wire)
            .to_master
            .pop_front()
            .map(|frame| Received {
                frame,
                timestamp: Timestamp::from_nanos(0),
            }))
    }

    /// Bring-up's blocking receive: lets the nodes' time pass instead of waiting.
    fn recv_timeout(&mut self, _timeout: Duration) -> Result<Option<Received>, CanError> {
        {
            let mut w = lock(&self.wire);
            if w.to_master.is_empty() {
                w.tick();
            }
        }
        self.try_recv()
    }

    fn name(&self) -> &str {
        "lockstep bring-up"
    }
}

fn is_rpdo1(id: u16) -> bool {
    (cob::RPDO1 + 1..=cob::RPDO1 + 0x7F).contains(&id)
}

/// What the master put on the bus in one cycle, decoded.
#[derive(Debug)]
pub struct Sent {
    pub cycle: usize,
    /// (node, RPDO1) in the order sent.
    pub rpdos: Vec<(u8, CspCommand)>,
    /// Every frame sent, raw, in order.
    pub frames: Vec<Frame>,
    /// The events the master reported this cycle before the control step.
    pub events: Vec<DriveEvent>,
}

impl Sent {
    /// The RPDO1 sent to `node` this cycle; panics unless exactly one was.
    pub fn rpdo(&self, node: u8) -> CspCommand {
        let mut them = self.rpdos.iter().filter(|(n, _)| *n == node);
        match (them.next(), them.next()) {
            (Some(&(_, cmd)), None) => cmd,
            _ => panic!(
                "cycle {}: not exactly one RPDO1 to node {node}: {self:?}",
                self.cycle
            ),
        }
    }
}

/// The controlwords sent to `node` over `cycles`, in order.
pub fn controlwords(cycles: &[Sent], node: u8) -> Vec<u16> {
    cycles.iter().map(|s| s.rpdo(node).controlword).collect()
}

pub struct Lockstep {
    pub master: CyclicMaster,
    wire: Wire,
    base: Instant,
    pub axes: Vec<AxisConfig>,
    /// The master's frames of one step, on their way to the nodes.
    out: Vec<Frame>,
}

impl Lockstep {
    /// The bench's six simulated drives (nodes 1-6) and a master brought up to operation enabled.
    pub fn new() -> Lockstep {
        let axes = default_axes();
        let powered_on = Instant::now();
        let nodes = axes
            .iter()
            .map(|axis| SimNode::new(NodeConfig::new(axis.clone()), powered_on).unwrap())
            .collect();
        let wire = Arc::new(Mutex::new(Wire {
            nodes,
            clock: None,
            cycle: 0,
            to_master: VecDeque::new(),
            held: Vec::new(),
            script: Vec::new(),
            sent: Vec::new(),
            out: Vec::new(),
        }));
        let config = NetworkConfig::from_axes(&axes, CYCLE).unwrap();
        let bus = BringUpBus { wire: wire.clone() };
        let mut net = DriveNetwork::new(Box::new(bus), config).unwrap();
        net.bring_up().unwrap();
        // The bus goes with the network: the wire is ours alone from here on.
        let master = net.into_cyclic();
        let Ok(wire) = Arc::try_unwrap(wire) else {
            panic!("the bring-up bus outlived the network");
        };
        let mut wire = wire.into_inner().unwrap_or_else(|e| e.into_inner());
        let base = Instant::now();
        // What the nodes answered to bring-up's last cycle arrives at the first cycle.
        wire.clock = Some(base);
        Lockstep {
            master,
            wire,
            base,
            axes,
            out: Vec::new(),
        }
    }

    /// The TPDO1 of `node` answering the SYNC of `cycle` meets `fate`.
    pub fn script(&mut self, node: u8, cycle: usize, fate: Fate) {
        self.wire.script.push((node, cycle, fate));
    }

    /// The cycle the next [`cycle`](Self::cycle) call runs.
    pub fn next_cycle(&self) -> usize {
        self.wire.cycle
    }

    /// The scripted time of cycle `k`.
    pub fn time_of(&self, k: usize) -> Instant {
        self.base + CYCLE * k as u32
    }

    /// One cycle as the control loop runs it: the nodes' time passes to this cycle's instant,
    /// late frames due now arrive, the master takes every frame waiting (`on_frame`) and lets
    /// its timers run (`poll`: a master heartbeat goes out here, as `DriveNetwork::receive`
    /// sends it), `decide` acts on what it saw (the control step), and the master's RPDOs and
    /// SYNC (`transmit`) go to the nodes, which handle them.
    pub fn cycle(&mut self, decide: impl FnOnce(&mut CyclicMaster)) -> Sent {
        let k = self.next_cycle();
        let now = self.time_of(k);
        let w = &mut self.wire;
        w.clock = Some(now);
        w.tick();
        let (due, later): (Vec<_>, Vec<_>) = std::mem::take(&mut w.held)
            .into_iter()
            .partition(|&(at, _)| at <= k);
        w.held = later;
        // Late frames are older than what the last cycle's SYNC brought: they come first.
        for (_, frame) in due.into_iter().rev() {
            w.to_master.push_front(frame);
        }
        self.master.start_cycle();
        while let Some(frame) = self.wire.to_master.pop_front() {
            let routed = self.master.on_frame(&frame, now);
            assert!(
                !matches!(routed, Routed::Sdo { .. }),
                "cycle {k}: an SDO response after bring-up: {frame:?}"
            );
        }
        self.master.poll(now, &mut self.out);
        self.send_out();
        let events = self.master.events().to_vec();
        decide(&mut self.master);
        self.master.transmit(now, &mut self.out).unwrap();
        self.send_out();
        let w = &mut self.wire;
        w.cycle += 1;
        let frames: Vec<Frame> = w
            .sent
            .iter()
            .filter(|(c, _)| *c == k)
            .map(|&(_, f)| f)
            .collect();
        let rpdos = frames
            .iter()
            .filter(|f| is_rpdo1(f.id()))
            .map(|f| ((f.id() - cob::RPDO1) as u8, CspCommand::decode(f).unwrap()))
            .collect();
        Sent {
            cycle: k,
            rpdos,
            frames,
            events,
        }
    }

    /// The master's frames produced so far this cycle, to the nodes in order.
    fn send_out(&mut self) {
        for frame in std::mem::take(&mut self.out) {
            self.wire.deliver(&frame);
        }
    }

    /// Run cycles with nothing decided.
    pub fn idle(&mut self, n: usize) -> Vec<Sent> {
        (0..n).map(|_| self.cycle(|_| {})).collect()
    }

    /// Apply `f` to the simulated node `node` (to inject a fault, read its state).
    pub fn node<R>(&mut self, node: u8, f: impl FnOnce(&mut SimNode) -> R) -> R {
        let n = self
            .wire
            .nodes
            .iter_mut()
            .find(|n| n.node_id() == node)
            .expect("a simulated node");
        f(n)
    }

    /// TPDO1s of `node` waiting for the master (queued or held late), decoded.
    pub fn in_flight(&self, node: u8) -> Vec<CspFeedback> {
        let w = &self.wire;
        let id = cob::TPDO1 + node as u16;
        w.to_master
            .iter()
            .chain(w.held.iter().map(|(_, f)| f))
            .filter(|f| f.id() == id)
            .map(|f| CspFeedback::decode(f).unwrap())
            .collect()
    }
}
