//! [`CyclicMaster`]: the per-cycle half of the CANopen master, sans-IO.
//!
//! It owns what the cycle knows of every drive (statusword, actual and target position, what the
//! master wants of the drive and the CiA 402 state driver that gets it there, the last EMCY), the
//! heartbeat consumer, the SYNC producer, the master's own heartbeat and the events of the cycle.
//! It never touches a bus or a clock: the caller hands it every frame received, the time, and
//! sends the frames it produces. No allocation after [`CyclicMaster::new`].
//!
//! One cycle, as [`DriveNetwork`](super::DriveNetwork)'s `receive` and `transmit` run it:
//! 1. [`start_cycle`](CyclicMaster::start_cycle): the last cycle's events are forgotten (but
//!    those its transmit raised, which the control step reads now);
//! 2. [`on_frame`](CyclicMaster::on_frame) for every frame received since, in bus order (an SDO
//!    response is handed back, [`Routed::Sdo`], for the blocking side's SDO client);
//! 3. [`poll`](CyclicMaster::poll): heartbeat losses, and the master heartbeat when it is due;
//! 4. the control step reads [`status`](CyclicMaster::status) and
//!    [`events`](CyclicMaster::events), then sets targets, quick-stops, re-arms or disables;
//! 5. [`transmit`](CyclicMaster::transmit): one RPDO1 per drive in configuration order, then
//!    SYNC.
//!
//! Bring-up (NMT, SDO, waiting) is not here: it is [`DriveNetwork`](super::DriveNetwork)'s,
//! which moves this master through its [`Phase`]s.

use std::time::{Duration, Instant};

use super::{DriveEvent, DrivesError, NetworkConfig};
use crate::can::{ErrorKind, Frame};
use crate::canopen::busload::BusConfig;
use crate::canopen::emcy::Emcy;
use crate::canopen::nmt::{HeartbeatConsumer, HeartbeatEvent, HeartbeatProducer, NmtState};
use crate::canopen::pdo::{CspCommand, CspFeedback};
use crate::canopen::sync::SyncProducer;
use crate::canopen::{cob, NodeId};
use crate::cia402::{Cia402Error, DriveStep, State, StateDriver, Statusword};

/// How many events one cycle can report; more are counted in
/// [`CyclicMaster::events_dropped`].
pub const EVENT_CAPACITY: usize = 256;

/// Fault resets (rising edges of bit 7) tried per operator reset before giving up.
const FAULT_RESETS: u8 = 3;

/// Where the network is in its life.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// Nothing done yet (or a reset is in progress).
    Unconfigured,
    /// Every node booted; SDO configuration happens here.
    PreOperational,
    /// NMT start sent: PDOs flow.
    Operational,
    /// Bring-up completed: every drive was enabled.
    Running,
}

/// The master's view of one drive, as the control loop reads it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriveStatus {
    pub node: u8,
    /// Last statusword (TPDO1 or SDO during bring-up).
    pub statusword: Option<u16>,
    /// Its CiA 402 state.
    pub state: Option<State>,
    /// Last actual position (0x6064), counts.
    pub actual_position: i32,
    /// Target position sent in the last RPDO, counts.
    pub target_position: i32,
    /// When the last TPDO1 arrived.
    pub last_feedback: Option<Instant>,
    /// Statusword bit 13 (following error) in the last TPDO1.
    pub following_error: bool,
    /// Last emergency message.
    pub last_emcy: Option<Emcy>,
    /// NMT state from the heartbeat.
    pub nmt: Option<NmtState>,
    /// Whether its heartbeat is currently lost.
    pub heartbeat_lost: bool,
    /// Whether the master is driving it toward operation enabled (false after a fault).
    pub enable_requested: bool,
}

impl DriveStatus {
    /// How old the last TPDO1 is at `now` (`None` before the first one): a drive whose feedback
    /// is more than a cycle or two old is not answering its SYNCs.
    pub fn feedback_age(&self, now: Instant) -> Option<Duration> {
        self.last_feedback
            .map(|at| now.saturating_duration_since(at))
    }
}

/// What [`CyclicMaster::on_frame`] did with a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Routed {
    /// A drive's TPDO1, EMCY or heartbeat: taken into the drive's state (a malformed one is a
    /// [`DriveEvent::Malformed`]).
    Taken,
    /// An SDO response from the drive at this index: for the SDO client, which is not the
    /// cyclic master's.
    Sdo { index: usize },
    /// Not from a drive of this network, or nothing the master listens to (an RPDO, a SYNC,
    /// another master's frame): ignored.
    Ignored,
}

struct Drive {
    node: NodeId,
    driver: StateDriver,
    driver_error: Option<Cia402Error>,
    enable: bool,
    booted: bool,
    statusword: Option<u16>,
    /// A statusword arrived (or the master's intent changed) that the state driver has not
    /// been stepped on yet.
    fresh: bool,
    actual: i32,
    target: i32,
    last_feedback: Option<Instant>,
    following_error: bool,
    last_emcy: Option<Emcy>,
}

impl Drive {
    fn state(&self) -> Option<State> {
        self.statusword.and_then(State::from_statusword)
    }
}

/// The per-cycle CANopen master of one network of CiA 402 drives in cyclic synchronous position
/// mode. See the module documentation.
pub struct CyclicMaster {
    drives: Vec<Drive>,
    /// Node id -> index in `drives` + 1 (0: not ours).
    slot_of: [u8; 128],
    heartbeat: HeartbeatConsumer,
    heartbeat_timeout: Duration,
    transition_timeout: Duration,
    sync: SyncProducer,
    master_heartbeat: Option<HeartbeatProducer>,
    events: Vec<DriveEvent>,
    /// Where the events of the last `transmit` (and of refused sends after it) begin: they are
    /// kept past the next `start_cycle`, so the control step that follows reads them.
    transmit_events_from: Option<usize>,
    events_dropped: u64,
    phase: Phase,
}

impl CyclicMaster {
    /// The master of `config`'s drives, [`Phase::Unconfigured`]; refuses an invalid
    /// configuration or one whose worst-case bus load is above `config.load_ceiling`.
    pub fn new(config: &NetworkConfig) -> Result<CyclicMaster, DrivesError> {
        let invalid = |key, rule: &str| DrivesError::InvalidConfig {
            key,
            rule: rule.to_string(),
        };
        if config.nodes.is_empty() {
            return Err(invalid("nodes", "at least one drive node id is needed"));
        }
        if config.cycle.is_zero() {
            return Err(invalid("cycle", "the cycle period must be positive"));
        }
        if config.heartbeat_timeout <= config.drive_heartbeat {
            return Err(invalid(
                "heartbeat_timeout",
                "must be longer than drive_heartbeat (the drives' producer time)",
            ));
        }
        if config.drive_heartbeat.as_millis() > u16::MAX as u128 || config.drive_heartbeat.is_zero()
        {
            return Err(invalid("drive_heartbeat", "must be 1..=65535 ms"));
        }
        let mut slot_of = [0u8; 128];
        for (i, node) in config.nodes.iter().enumerate() {
            let slot = &mut slot_of[node.get() as usize];
            if *slot != 0 {
                return Err(invalid(
                    "nodes",
                    &format!("node {} is listed twice", node.get()),
                ));
            }
            *slot = i as u8 + 1;
        }
        if let Some(master) = &config.master_heartbeat {
            if slot_of[master.node.get() as usize] != 0 {
                return Err(invalid(
                    "master_heartbeat.node",
                    &format!("node {} is also a drive", master.node.get()),
                ));
            }
            if master.drive_timeout <= master.period
                || master.drive_timeout.as_millis() > u16::MAX as u128
            {
                return Err(invalid(
                    "master_heartbeat.drive_timeout",
                    "must be longer than the master's period and at most 65535 ms",
                ));
            }
        }
        BusConfig::csp(
            config.bitrate,
            config.nodes.len() as u32,
            1.0 / config.cycle.as_secs_f64(),
        )
        .check(config.load_ceiling)?;
        let sync = SyncProducer::new(config.cycle).map_err(|e| invalid("cycle", &e.to_string()))?;
        let drives = config
            .nodes
            .iter()
            .map(|&node| Drive {
                node,
                driver: state_driver(node.get(), config.transition_timeout, FAULT_RESETS),
                driver_error: None,
                enable: false,
                booted: false,
                statusword: None,
                fresh: false,
                actual: 0,
                target: 0,
                last_feedback: None,
                following_error: false,
                last_emcy: None,
            })
            .collect();
        Ok(CyclicMaster {
            drives,
            slot_of,
            heartbeat: HeartbeatConsumer::new(),
            heartbeat_timeout: config.heartbeat_timeout,
            transition_timeout: config.transition_timeout,
            sync,
            master_heartbeat: config
                .master_heartbeat
                .map(|m| HeartbeatProducer::new(m.node, m.period)),
            events: Vec::with_capacity(EVENT_CAPACITY),
            transmit_events_from: None,
            events_dropped: 0,
            phase: Phase::Unconfigured,
        })
    }

    /// Where the network is.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Number of drives.
    pub fn len(&self) -> usize {
        self.drives.len()
    }

    /// Whether the network has no drives (never true: `new` refuses that).
    pub fn is_empty(&self) -> bool {
        self.drives.is_empty()
    }

    /// The index (in `config.nodes` order) of drive `node`, `None` when it is not ours.
    pub fn index_of(&self, node: u8) -> Option<usize> {
        match self.slot_of.get(node as usize) {
            Some(&s) if s != 0 => Some(s as usize - 1),
            _ => None,
        }
    }

    fn slot(&self, node: u8) -> Result<usize, DrivesError> {
        self.index_of(node).ok_or(DrivesError::UnknownNode { node })
    }

    /// The status of drive `index` (in `config.nodes` order).
    pub fn status(&self, index: usize) -> Option<DriveStatus> {
        let d = self.drives.get(index)?;
        Some(DriveStatus {
            node: d.node.get(),
            statusword: d.statusword,
            state: d.state(),
            actual_position: d.actual,
            target_position: d.target,
            last_feedback: d.last_feedback,
            following_error: d.following_error,
            last_emcy: d.last_emcy,
            nmt: self.heartbeat.state(d.node),
            heartbeat_lost: self.heartbeat.is_lost(d.node),
            enable_requested: d.enable,
        })
    }

    /// Events since the last [`start_cycle`](Self::start_cycle), and those of the
    /// [`transmit`](Self::transmit) before it (a state driver's failed transition, a refused
    /// send reported with [`on_bus_error`](Self::on_bus_error)): the control step reads events
    /// after `poll`, so a transmit's events reach it in the next cycle, in the order they came.
    pub fn events(&self) -> &[DriveEvent] {
        &self.events
    }

    /// Events that did not fit in the event buffer since the master was created.
    pub fn events_dropped(&self) -> u64 {
        self.events_dropped
    }

    fn push_event(&mut self, event: DriveEvent) {
        if self.events.len() < EVENT_CAPACITY {
            self.events.push(event);
        } else {
            self.events_dropped += 1;
        }
    }

    // ---------------------------------------------------------------- the control step's part

    /// Set the target positions (counts) for the next RPDOs, one per drive in `config.nodes`
    /// order (extra values are ignored, missing ones leave the target unchanged). A drive that is
    /// not in operation enabled is sent its actual position instead, so it never jumps on enable.
    pub fn set_targets(&mut self, targets: &[i32]) {
        for (drive, &target) in self.drives.iter_mut().zip(targets) {
            drive.target = target;
        }
    }

    /// Set one drive's target position (counts); an index that is not a drive is ignored.
    pub fn set_target(&mut self, index: usize, target: i32) {
        if let Some(drive) = self.drives.get_mut(index) {
            drive.target = target;
        }
    }

    /// (Re-)enable a drive over the next cycles: from fault a rising edge of bit 7 first, then
    /// shutdown, switch on, enable; watch [`status`](Self::status) for operation enabled.
    pub fn reset_fault(&mut self, node: u8) -> Result<(), DrivesError> {
        let slot = self.slot(node)?;
        let timeout = self.transition_timeout;
        let d = &mut self.drives[slot];
        d.driver = state_driver(node, timeout, FAULT_RESETS);
        d.driver_error = None;
        d.enable = true;
        // Step the new driver on the latest statusword at the next transmit: without a step it
        // has sent nothing, and a drive whose TPDO is late this cycle would be sent disable
        // voltage (0x00), dropping an enabled drive out of operation enabled.
        d.fresh = true;
        Ok(())
    }

    /// Quick stop every enabled drive (controlword 0x02 from the next transmit): each brakes
    /// with its quick-stop deceleration and ends disabled; [`reset_fault`](Self::reset_fault)
    /// re-enables one.
    pub fn quick_stop_all(&mut self) {
        for d in &mut self.drives {
            if d.enable {
                d.driver.set_target(State::QuickStopActive);
                // Step the driver on the latest statusword at the next transmit, not on the
                // drive's next answer: otherwise the RPDOs repeat enable operation until a TPDO
                // arrives, which on a late or lossy bus delays the quick stop by cycles.
                d.fresh = true;
            }
        }
    }

    /// Stop enabling every drive (disable voltage from the next transmit).
    pub fn disable_all(&mut self) {
        for d in &mut self.drives {
            d.enable = false;
        }
    }

    /// Stop enabling drive `node` (it is sent disable voltage from the next transmit).
    pub fn disable(&mut self, node: u8) -> Result<(), DrivesError> {
        let slot = self.slot(node)?;
        self.drives[slot].enable = false;
        Ok(())
    }

    /// The CiA 402 error that made the master stop enabling `node`, if any.
    pub fn transition_error(&self, node: u8) -> Option<&Cia402Error> {
        let slot = self.index_of(node)?;
        self.drives[slot].driver_error.as_ref()
    }

    // ---------------------------------------------------------------- receive side

    /// A new cycle: the last one's events are forgotten, except those of its transmit, which
    /// the control step has not seen yet.
    pub fn start_cycle(&mut self) {
        match self.transmit_events_from.take() {
            Some(from) => {
                self.events.drain(..from.min(self.events.len()));
            }
            None => self.events.clear(),
        }
    }

    /// Take one received frame into the drives' state. Never fails: a frame that is not a
    /// drive's, or from a node that is not ours, is [`Routed::Ignored`]; a drive's malformed
    /// TPDO1, EMCY or heartbeat is reported as [`DriveEvent::Malformed`].
    pub fn on_frame(&mut self, frame: &Frame, now: Instant) -> Routed {
        let id = frame.id();
        let (base, node) = match id {
            0x081..=0x0FF => (cob::EMCY, id - cob::EMCY),
            0x181..=0x1FF => (cob::TPDO1, id - cob::TPDO1),
            0x581..=0x5FF => (cob::SDO_TX, id - cob::SDO_TX),
            0x701..=0x77F => (cob::HEARTBEAT, id - cob::HEARTBEAT),
            _ => return Routed::Ignored,
        };
        let node = node as u8;
        let Some(slot) = self.index_of(node) else {
            return Routed::Ignored;
        };
        match base {
            cob::EMCY => match Emcy::decode(frame) {
                Ok((_, emcy)) => {
                    self.drives[slot].last_emcy = Some(emcy);
                    self.push_event(DriveEvent::Emcy { node, emcy });
                }
                Err(_) => self.push_event(DriveEvent::Malformed { node, cob_id: id }),
            },
            cob::TPDO1 => match CspFeedback::decode(frame) {
                Ok(feedback) => self.on_feedback(slot, feedback, now),
                Err(_) => self.push_event(DriveEvent::Malformed { node, cob_id: id }),
            },
            cob::SDO_TX => return Routed::Sdo { index: slot },
            _ => match self.heartbeat.handle(frame, now) {
                Ok(Some(event)) => self.on_heartbeat(slot, event),
                Ok(None) => {}
                Err(_) => self.push_event(DriveEvent::Malformed { node, cob_id: id }),
            },
        }
        Routed::Taken
    }

    /// The CAN controller or the transport reported a recoverable problem (a lost or refused
    /// frame, an error frame): an event of this cycle.
    pub fn on_bus_error(&mut self, kind: ErrorKind) {
        self.push_event(DriveEvent::Bus { kind });
    }

    fn on_feedback(&mut self, slot: usize, feedback: CspFeedback, now: Instant) {
        let phase = self.phase;
        let d = &mut self.drives[slot];
        let node = d.node.get();
        let before = d.state();
        d.statusword = Some(feedback.statusword);
        d.fresh = true;
        d.actual = feedback.actual_position;
        d.last_feedback = Some(now);
        let after = d.state();
        let sw = Statusword(feedback.statusword);
        let following_error = after == Some(State::OperationEnabled) && sw.following_error();
        let rising_following_error = following_error && !d.following_error;
        d.following_error = following_error;
        let target = d.target;
        let was_fault = before.is_some_and(State::is_fault);
        let is_fault = after.is_some_and(State::is_fault);
        if is_fault && !was_fault {
            // A fault in operation: hold the drive disabled until the operator resets it. (While
            // enabling, the state driver's bounded fault resets handle it.)
            if phase == Phase::Running {
                d.enable = false;
            }
            if let Some(state) = after {
                self.push_event(DriveEvent::Fault {
                    node,
                    state,
                    statusword: feedback.statusword,
                });
            }
        } else if was_fault && !is_fault {
            if let Some(state) = after {
                self.push_event(DriveEvent::FaultCleared { node, state });
            }
        }
        if rising_following_error {
            self.push_event(DriveEvent::FollowingError {
                node,
                actual_position: feedback.actual_position,
                target_position: target,
            });
        }
    }

    fn on_heartbeat(&mut self, slot: usize, event: HeartbeatEvent) {
        let node = self.drives[slot].node.get();
        match event {
            HeartbeatEvent::BootUp { .. } => {
                if self.phase == Phase::Unconfigured {
                    self.drives[slot].booted = true;
                } else {
                    self.drives[slot].enable = false;
                    self.push_event(DriveEvent::UnexpectedBootUp { node });
                }
            }
            HeartbeatEvent::StateChanged { from, to, .. } => {
                let expected = match self.phase {
                    Phase::Operational | Phase::Running => NmtState::Operational,
                    _ => NmtState::PreOperational,
                };
                if to != expected && self.phase != Phase::Unconfigured {
                    self.push_event(DriveEvent::NmtStateChanged { node, from, to });
                }
            }
            HeartbeatEvent::Lost {
                last_state,
                silent_for,
                ..
            } => self.push_event(DriveEvent::HeartbeatLost {
                node,
                last_state,
                silent_for,
            }),
            HeartbeatEvent::Resumed { state, .. } => {
                self.push_event(DriveEvent::HeartbeatResumed { node, state })
            }
        }
    }

    /// Let time pass to `now` without a frame: drives whose heartbeat is overdue are reported
    /// lost, and the master's own heartbeat goes to `out` when it is due.
    pub fn poll(&mut self, now: Instant, out: &mut impl Extend<Frame>) {
        while let Some(event) = self.heartbeat.poll(now) {
            let node = match event {
                HeartbeatEvent::Lost { node, .. } => node.get(),
                _ => continue,
            };
            if let Some(slot) = self.index_of(node) {
                self.on_heartbeat(slot, event);
            }
        }
        if let Some(producer) = &mut self.master_heartbeat {
            if let Some(frame) = producer.poll(now, NmtState::Operational) {
                out.extend(std::iter::once(frame));
            }
        }
    }

    // ---------------------------------------------------------------- transmit side

    /// This cycle's frames to `out`: one RPDO1 (controlword + target) per drive in
    /// `config.nodes` order, then SYNC. Only in [`Phase::Operational`] and [`Phase::Running`].
    pub fn transmit(
        &mut self,
        now: Instant,
        out: &mut impl Extend<Frame>,
    ) -> Result<(), DrivesError> {
        self.require_cyclic()?;
        if self.transmit_events_from.is_none() {
            self.transmit_events_from = Some(self.events.len());
        }
        for slot in 0..self.drives.len() {
            let command = self.next_command(slot, now);
            out.extend(std::iter::once(command.encode(self.drives[slot].node)));
        }
        out.extend(std::iter::once(self.sync.next_frame()));
        Ok(())
    }

    /// Whether the phase allows the cyclic exchange.
    pub fn require_cyclic(&self) -> Result<(), DrivesError> {
        if matches!(self.phase, Phase::Operational | Phase::Running) {
            Ok(())
        } else {
            Err(DrivesError::WrongPhase {
                operation: "the cyclic exchange",
                needed: Phase::Operational,
                actual: self.phase,
            })
        }
    }

    /// The RPDO contents for one drive this cycle.
    fn next_command(&mut self, slot: usize, now: Instant) -> CspCommand {
        let d = &mut self.drives[slot];
        // A quick stop that has run its course leaves the drive switch on disabled: done.
        if d.driver.target() == State::QuickStopActive && d.state() == Some(State::SwitchOnDisabled)
        {
            d.enable = false;
        }
        // Step the state driver only on a statusword it has not seen: the answer to a
        // controlword comes a cycle (or, on a busy bus, more) later, and stepping on stale
        // statuswords would repeat commands and use up the fault resets before the drive reacts.
        let fresh = std::mem::take(&mut d.fresh);
        let controlword = match (d.enable, d.statusword) {
            (true, Some(sw)) if fresh => match d.driver.step(sw, now) {
                Ok(DriveStep::Reached(cw) | DriveStep::Send(cw)) => cw.0,
                Err(error) => {
                    let stuck_in = d.state();
                    let target = d.driver.target();
                    let node = d.node.get();
                    d.enable = false;
                    d.driver_error = Some(error);
                    self.push_event(DriveEvent::TransitionFailed {
                        node,
                        stuck_in,
                        target,
                    });
                    0
                }
            },
            // No statusword since the last step: repeat the state driver's command. A new
            // intent (`quick_stop_all`, `reset_fault`) marks the drive fresh, so it is stepped on
            // the latest statusword at the next transmit and never waits for a late TPDO.
            (true, _) => d.driver.last_controlword().0,
            // Disable voltage: the safe command for a drive the master does not enable.
            (false, _) => 0,
        };
        let d = &mut self.drives[slot];
        if d.state() != Some(State::OperationEnabled) {
            d.target = d.actual;
        }
        CspCommand {
            controlword,
            target_position: d.target,
        }
    }

    // ---------------------------------------------------------------- bring-up's part

    pub(super) fn set_phase(&mut self, phase: Phase) {
        self.phase = phase;
    }

    /// The NMT reset is going out: nothing is known of the drives any more.
    pub(super) fn begin_reset(&mut self) {
        self.phase = Phase::Unconfigured;
        self.events.clear();
        self.transmit_events_from = None;
        for d in &mut self.drives {
            d.booted = false;
            d.enable = false;
            d.statusword = None;
            d.last_feedback = None;
        }
    }

    /// The drives that have not sent their boot-up since [`begin_reset`](Self::begin_reset).
    pub(super) fn not_booted(&self) -> impl Iterator<Item = NodeId> + '_ {
        self.drives.iter().filter(|d| !d.booted).map(|d| d.node)
    }

    /// Every drive booted at `now`: pre-operational, heartbeats not monitored until each drive
    /// is configured, the master heartbeat counted from now, and what arrived until now (an EMCY
    /// sent while the reset was on its way) forgotten: from here on, a fault is bring-up's.
    pub(super) fn end_reset(&mut self, now: Instant) {
        for d in &self.drives {
            self.heartbeat.unwatch(d.node);
        }
        if let Some(producer) = &mut self.master_heartbeat {
            producer.restart(now);
        }
        self.events.clear();
        self.transmit_events_from = None;
        self.phase = Phase::PreOperational;
    }

    /// Drive `index` has its producer heartbeat time: a heartbeat is due every period from
    /// `now`, so a drive that never sends one is still caught.
    pub(super) fn watch_heartbeat(&mut self, index: usize, now: Instant) {
        let node = self.drives[index].node;
        self.heartbeat.watch_from(node, self.heartbeat_timeout, now);
    }

    /// Drive `index` is configured, read by SDO in `statusword` at `actual`: the first RPDO
    /// holds it where it is.
    pub(super) fn configured(&mut self, index: usize, statusword: u16, actual: i32) {
        let d = &mut self.drives[index];
        d.statusword = Some(statusword);
        d.fresh = true;
        d.actual = actual;
        d.target = actual;
    }

    /// Bring-up's enable: every drive driven toward operation enabled with no fault resets (a
    /// fault there is an error, never cleared quietly).
    pub(super) fn arm_for_enable(&mut self) {
        let timeout = self.transition_timeout;
        for d in &mut self.drives {
            d.driver = state_driver(d.node.get(), timeout, 0);
            d.driver_error = None;
            d.enable = true;
        }
    }

    /// The first drive (in configuration order) whose transition failed, and why.
    pub(super) fn first_transition_error(&self) -> Option<(u8, &Cia402Error)> {
        self.drives
            .iter()
            .find_map(|d| Some((d.node.get(), d.driver_error.as_ref()?)))
    }

    /// The first drive not in operation enabled: its node, state and statusword.
    pub(super) fn first_not_enabled(&self) -> Option<(u8, Option<State>, Option<u16>)> {
        self.drives
            .iter()
            .find(|d| d.state() != Some(State::OperationEnabled))
            .map(|d| (d.node.get(), d.state(), d.statusword))
    }

    /// The drives still in operation enabled or quick stop active, in configuration order.
    pub(super) fn still_enabled(&self) -> impl Iterator<Item = u8> + '_ {
        self.drives
            .iter()
            .filter(|d| {
                matches!(
                    d.state(),
                    Some(State::OperationEnabled | State::QuickStopActive)
                )
            })
            .map(|d| d.node.get())
    }

    /// A fault or an EMCY (other than 0x0000, "no error") during bring-up is an error, not
    /// something to reset on the way to operation enabled: it says something went wrong (a
    /// drive that missed the master's heartbeat, a wiring fault) and the operator must see it.
    pub(super) fn refuse_fault(&self, step: &'static str) -> Result<(), DrivesError> {
        for event in &self.events {
            let (node, emcy) = match *event {
                DriveEvent::Emcy { node, emcy } if emcy.code != 0 => (node, Some(emcy.code)),
                DriveEvent::Fault { node, .. } => (node, None),
                _ => continue,
            };
            let statusword = self
                .index_of(node)
                .and_then(|slot| self.drives[slot].statusword);
            return Err(DrivesError::FaultDuringBringUp {
                node,
                step,
                emcy,
                statusword,
            });
        }
        if let Some(d) = self
            .drives
            .iter()
            .find(|d| d.state().is_some_and(State::is_fault))
        {
            return Err(DrivesError::FaultDuringBringUp {
                node: d.node.get(),
                step,
                emcy: d.last_emcy.map(|e| e.code).filter(|&c| c != 0),
                statusword: d.statusword,
            });
        }
        Ok(())
    }
}

/// A state driver toward operation enabled.
fn state_driver(node: u8, timeout: Duration, fault_resets: u8) -> StateDriver {
    StateDriver::new(node, State::OperationEnabled, timeout).with_fault_resets(fault_resets)
}

impl std::fmt::Debug for CyclicMaster {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CyclicMaster")
            .field("phase", &self.phase)
            .field("drives", &self.drives.len())
            .field("events", &self.events.len())
            .finish()
    }
}

#[cfg(test)]
mod tests {
    //! What the lockstep tests (tests/drives_lockstep.rs) do not reach: frames no simulated
    //! drive sends (short, garbage, remote, from strangers), calls for drives that are not
    //! ours, the event buffer's limit, the heartbeat timers and the phase guard.

    use super::*;

    const NODES: [u8; 3] = [1, 2, 3];
    const OPERATION_ENABLED: u16 = 0x1237;
    const FAULT: u16 = 0x0208;

    fn master(phase: Phase) -> CyclicMaster {
        let nodes = NODES.iter().map(|&n| NodeId::new(n).unwrap()).collect();
        let mut m =
            CyclicMaster::new(&NetworkConfig::new(nodes, Duration::from_millis(2))).unwrap();
        m.set_phase(phase);
        m
    }

    fn frame(id: u16, data: &[u8]) -> Frame {
        Frame::new(id, data).unwrap()
    }

    fn tpdo(node: u8, statusword: u16, actual_position: i32) -> Frame {
        CspFeedback {
            statusword,
            actual_position,
        }
        .encode(NodeId::new(node).unwrap())
    }

    /// Every drive's status, to compare before and after.
    fn statuses(m: &CyclicMaster) -> Vec<DriveStatus> {
        (0..m.len()).map(|i| m.status(i).unwrap()).collect()
    }

    /// Every identifier, every length, several byte patterns and remote frames, in every phase:
    /// no panic, the routing follows the COB-ID alone, and the events stay within their buffer.
    #[test]
    fn any_frame_in_any_phase_is_routed_by_its_cob_id_and_never_panics() {
        let t0 = Instant::now();
        for phase in [
            Phase::Unconfigured,
            Phase::PreOperational,
            Phase::Operational,
            Phase::Running,
        ] {
            let mut m = master(phase);
            m.arm_for_enable();
            let mut out = Vec::new();
            for id in 0..=Frame::MAX_ID {
                let node = (id & 0x7F) as u8;
                let ours = NODES.contains(&node);
                let expected = match id & !0x7F {
                    0x080 | 0x180 | 0x700 if ours => Routed::Taken,
                    0x580 if ours => Routed::Sdo {
                        index: node as usize - 1,
                    },
                    _ => Routed::Ignored,
                };
                let mut frames: Vec<Frame> = (0..=8u8)
                    .map(|dlc| Frame::remote(id, dlc).unwrap())
                    .collect();
                for byte in [0x00, 0x05, 0x7F, 0x80, 0xFF] {
                    for len in 0..=8 {
                        frames.push(frame(id, &[byte; 8][..len]));
                    }
                }
                for (k, f) in frames.iter().enumerate() {
                    let now = t0 + Duration::from_micros(id as u64 * 100 + k as u64);
                    assert_eq!(m.on_frame(f, now), expected, "{phase:?} {f:?}");
                    assert!(m.events().len() <= EVENT_CAPACITY);
                }
                let now = t0 + Duration::from_micros(id as u64 * 100 + 99);
                m.poll(now, &mut out);
                if m.transmit(now, &mut out).is_ok() {
                    assert!(matches!(phase, Phase::Operational | Phase::Running));
                }
                m.start_cycle();
                out.clear();
            }
        }
    }

    /// A drive's TPDO1, EMCY or heartbeat of the wrong length (or a remote frame) is an event
    /// naming the drive and the COB-ID, and leaves what the master knows of the drive alone.
    #[test]
    fn a_short_or_remote_frame_from_a_drive_is_malformed_and_changes_nothing() {
        let mut m = master(Phase::Running);
        let now = Instant::now();
        m.on_frame(&tpdo(2, OPERATION_ENABLED, 1234), now);
        m.start_cycle();
        let before = statuses(&m);
        for f in [
            frame(0x182, &[0x37, 0x12]),
            frame(0x182, &[0x37, 0x12, 0, 0, 0, 0, 0]),
            Frame::remote(0x182, 6).unwrap(),
            frame(0x082, &[0x10, 0x32, 0x01]),
            frame(0x702, &[]),
            frame(0x702, &[0x05, 0x05]),
            // Not an NMT state at all.
            frame(0x702, &[0x42]),
        ] {
            assert_eq!(m.on_frame(&f, now), Routed::Taken);
            assert_eq!(
                m.events().last(),
                Some(&DriveEvent::Malformed {
                    node: 2,
                    cob_id: f.id()
                }),
                "{f:?}"
            );
        }
        assert_eq!(m.events().len(), 7);
        assert_eq!(statuses(&m), before);
    }

    /// A TPDO1, EMCY or heartbeat from a node that is not one of ours (another device on the
    /// bus, a misconfigured drive) is ignored: no event, no drive changes.
    #[test]
    fn frames_from_a_node_that_is_not_ours_are_ignored() {
        let mut m = master(Phase::Running);
        let now = Instant::now();
        let before = statuses(&m);
        for f in [
            tpdo(9, FAULT, -5),
            frame(0x089, &[0x10, 0x32, 0x01, 0, 0, 0, 0, 0]),
            frame(0x709, &[0x00]),
            frame(0x589, &[0x60, 0, 0x10, 0, 0, 0, 0, 0]),
            // Node 0 and the master's own heartbeat id.
            frame(0x180, &[0; 6]),
            frame(0x77F, &[0x05]),
        ] {
            assert_eq!(m.on_frame(&f, now), Routed::Ignored, "{f:?}");
        }
        assert!(m.events().is_empty(), "{:?}", m.events());
        assert_eq!(statuses(&m), before);
    }

    /// Calls naming a drive that is not configured fail or do nothing; they never panic or
    /// touch another drive.
    #[test]
    fn calls_for_a_drive_that_is_not_configured_fail_or_do_nothing() {
        let mut m = master(Phase::Running);
        let before = statuses(&m);
        for node in [0, 4, 127, 128, 255] {
            assert!(matches!(
                m.reset_fault(node),
                Err(DrivesError::UnknownNode { node: n }) if n == node
            ));
            assert!(matches!(
                m.disable(node),
                Err(DrivesError::UnknownNode { .. })
            ));
            assert!(m.transition_error(node).is_none());
            assert_eq!(m.index_of(node), None);
        }
        m.set_target(3, 99);
        m.set_target(usize::MAX, 99);
        m.set_targets(&[]);
        assert_eq!(m.status(3), None);
        assert_eq!(statuses(&m), before);
        // Extra targets are ignored, the others taken in order.
        m.set_targets(&[10, 20, 30, 40]);
        let targets: Vec<i32> = statuses(&m).iter().map(|s| s.target_position).collect();
        assert_eq!(targets, [10, 20, 30]);
    }

    /// Outside the cyclic phases `transmit` refuses and produces nothing.
    #[test]
    fn transmit_refuses_before_nmt_start_and_writes_nothing() {
        for phase in [Phase::Unconfigured, Phase::PreOperational] {
            let mut m = master(phase);
            let mut out = Vec::new();
            assert!(matches!(
                m.transmit(Instant::now(), &mut out),
                Err(DrivesError::WrongPhase { .. })
            ));
            assert!(out.is_empty());
        }
    }

    /// One RPDO1 per drive in configuration order, then SYNC; a drive the master does not
    /// enable is sent disable voltage, and, not in operation enabled, its actual position
    /// instead of its target.
    #[test]
    fn transmit_is_one_rpdo_per_drive_in_order_then_sync() {
        let mut m = master(Phase::Running);
        let now = Instant::now();
        m.on_frame(&tpdo(1, OPERATION_ENABLED, 100), now);
        m.on_frame(&tpdo(2, 0x0250, 200), now); // switch on disabled
        m.on_frame(&tpdo(3, OPERATION_ENABLED, 300), now);
        m.reset_fault(1).unwrap();
        m.reset_fault(3).unwrap();
        m.set_targets(&[150, 250, 350]);
        let mut out = Vec::with_capacity(4);
        m.transmit(now, &mut out).unwrap();
        let expected =
            [(1, 0x0F, 150), (2, 0x00, 200), (3, 0x0F, 350)].map(|(node, cw, target)| {
                CspCommand {
                    controlword: cw,
                    target_position: target,
                }
                .encode(NodeId::new(node).unwrap())
            });
        assert_eq!(out[..3], expected);
        assert_eq!(out[3], frame(cob::SYNC, &[]));
        assert_eq!(out.len(), 4);
    }

    /// A drive that faults in operation is reported once and held disabled from the next
    /// transmit; its clearing is reported too.
    #[test]
    fn a_fault_in_operation_is_reported_once_and_the_drive_held_disabled() {
        let mut m = master(Phase::Running);
        let now = Instant::now();
        m.on_frame(&tpdo(2, OPERATION_ENABLED, 0), now);
        m.reset_fault(2).unwrap();
        m.on_frame(&tpdo(2, FAULT, 0), now);
        m.on_frame(&tpdo(2, FAULT, 0), now);
        let faults = m
            .events()
            .iter()
            .filter(|e| matches!(e, DriveEvent::Fault { node: 2, .. }))
            .count();
        assert_eq!(faults, 1, "{:?}", m.events());
        assert!(!m.status(1).unwrap().enable_requested);
        let mut out = Vec::new();
        m.transmit(now, &mut out).unwrap();
        assert_eq!(CspCommand::decode(&out[1]).unwrap().controlword, 0x00);
        m.start_cycle();
        m.on_frame(&tpdo(2, 0x0250, 0), now); // switch on disabled
        assert_eq!(
            m.events(),
            [DriveEvent::FaultCleared {
                node: 2,
                state: State::SwitchOnDisabled
            }]
        );
    }

    /// More events than the buffer holds in one cycle are counted, not stored; the next cycle
    /// starts empty.
    #[test]
    fn events_beyond_the_buffer_are_counted_and_the_next_cycle_starts_empty() {
        let mut m = master(Phase::Running);
        let now = Instant::now();
        let short = frame(0x181, &[0]);
        for _ in 0..EVENT_CAPACITY + 10 {
            m.on_frame(&short, now);
        }
        assert_eq!(m.events().len(), EVENT_CAPACITY);
        assert_eq!(m.events_dropped(), 10);
        m.start_cycle();
        assert!(m.events().is_empty());
        assert_eq!(m.events_dropped(), 10);
    }

    /// What a transmit raises (a refused send after it, here) reaches the control step of the
    /// next cycle, which reads events after `start_cycle` and the frames: it was lost before,
    /// cleared by the next receive before the loop looked. Then it is gone like any other.
    #[test]
    fn a_transmits_events_are_read_in_the_next_cycle_then_forgotten() {
        let mut m = master(Phase::Running);
        let now = Instant::now();
        let mut out = Vec::new();
        m.transmit(now, &mut out).unwrap();
        m.on_bus_error(ErrorKind::TxBusy);
        m.start_cycle();
        m.on_frame(&frame(0x181, &[0]), now); // a short TPDO1 of this cycle
        assert!(
            matches!(
                m.events(),
                [
                    DriveEvent::Bus {
                        kind: ErrorKind::TxBusy
                    },
                    DriveEvent::Malformed { .. }
                ]
            ),
            "{:?}",
            m.events()
        );
        m.start_cycle();
        assert!(m.events().is_empty(), "{:?}", m.events());
    }

    /// The heartbeat consumer: a watched drive silent for its consumer time is reported lost
    /// once by `poll`, then resumed when heard; the master heartbeat comes out of `poll` at its
    /// period.
    #[test]
    fn poll_reports_a_silent_drive_once_and_produces_the_master_heartbeat_at_its_period() {
        let mut m = master(Phase::Running);
        let t0 = Instant::now();
        m.end_reset(t0);
        m.set_phase(Phase::Running);
        m.watch_heartbeat(0, t0);
        let ms = |n| t0 + Duration::from_millis(n);
        let heartbeat = frame(0x77F, &[0x05]);
        let mut out = Vec::new();
        m.poll(t0, &mut out);
        assert!(out.is_empty(), "the first one a period after the reset");
        m.poll(ms(100), &mut out);
        assert_eq!(out, [heartbeat]);
        m.poll(ms(150), &mut out);
        m.poll(ms(200), &mut out);
        assert_eq!(out, [heartbeat, heartbeat]);
        // Drive 1 is silent from t0 on (its consumer time is 300 ms); drives 2 and 3 are not
        // watched.
        m.poll(ms(299), &mut out);
        assert!(m.events().is_empty(), "{:?}", m.events());
        m.poll(ms(300), &mut out);
        m.poll(ms(350), &mut out);
        assert!(matches!(
            m.events(),
            [DriveEvent::HeartbeatLost { node: 1, .. }]
        ));
        assert!(m.status(0).unwrap().heartbeat_lost);
        assert_eq!(out.len(), 3, "heartbeats at 100, 200, 300 ms: {out:?}");
        m.start_cycle();
        m.on_frame(&frame(0x701, &[0x05]), ms(360));
        assert_eq!(
            m.events(),
            [DriveEvent::HeartbeatResumed {
                node: 1,
                state: NmtState::Operational
            }]
        );
        assert!(!m.status(0).unwrap().heartbeat_lost);
    }
}
