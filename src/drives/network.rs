//! [`DriveNetwork`]: the CANopen master of one bus of CiA 402 drives in cyclic synchronous
//! position mode.
//!
//! Bring-up ([`DriveNetwork::bring_up`], blocking, before the control loop starts):
//! NMT reset -> every boot-up (timeout names the missing nodes) -> SDO configuration in
//! pre-operational (0x1017, 0x1016, RPDO1/TPDO1 CSP mapping, 0x6060 = 8, 0x60C2 = cycle; 0x6061
//! read back) -> NMT start -> shutdown, switch on, enable through the cyclic exchange, each
//! transition supervised by [`StateDriver`] (its error names the node and the stuck state).
//!
//! The cycle ([`DriveNetwork::exchange`], every control period, no allocation): drain received
//! frames into per-drive state (TPDO1, EMCY, heartbeats, SDO responses), check heartbeat and
//! SDO timeouts, then send one RPDO1 per drive and SYNC. Faults come back as [`DriveEvent`]s; a
//! faulted drive is held disabled until [`DriveNetwork::reset_fault`].

use std::time::{Duration, Instant};

use super::{DriveEvent, DrivesError, NetworkConfig};
use crate::can::{Bus, Frame};
use crate::canopen::busload::BusConfig;
use crate::canopen::emcy::Emcy;
use crate::canopen::nmt::{
    consumer_heartbeat_entry, HeartbeatConsumer, HeartbeatEvent, HeartbeatProducer, NmtCommand,
    NmtRequest, NmtState,
};
use crate::canopen::objects;
use crate::canopen::pdo::{csp_rpdo1, csp_tpdo1, CspCommand, CspFeedback};
use crate::canopen::sdo::{SdoClient, SdoError, SdoOutcome, SdoWrite};
use crate::canopen::sync::SyncProducer;
use crate::canopen::{cob, NodeId};
use crate::cia402::{Cia402Error, DriveStep, ModeOfOperation, State, StateDriver, Statusword};

/// How many events one exchange can report; more are counted in
/// [`DriveNetwork::events_dropped`].
pub const EVENT_CAPACITY: usize = 256;
/// Most frames one exchange drains, so a babbling node cannot stall the loop.
const MAX_FRAMES_PER_EXCHANGE: usize = 4096;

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

struct Drive {
    node: NodeId,
    sdo: SdoClient,
    /// Result of the last finished SDO transfer, for the blocking helpers.
    sdo_done: Option<Result<(), SdoError>>,
    driver: StateDriver,
    driver_error: Option<Cia402Error>,
    enable: bool,
    booted: bool,
    statusword: Option<u16>,
    /// A statusword arrived that the state driver has not seen yet.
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

/// The master of one CAN bus of CiA 402 drives. See the module documentation.
pub struct DriveNetwork {
    bus: Box<dyn Bus>,
    config: NetworkConfig,
    drives: Vec<Drive>,
    /// Node id -> index in `drives` + 1 (0: not ours).
    slot_of: [u8; 128],
    heartbeat: HeartbeatConsumer,
    sync: SyncProducer,
    master_heartbeat: Option<HeartbeatProducer>,
    events: Vec<DriveEvent>,
    events_dropped: u64,
    phase: Phase,
    /// Drives whose master-heartbeat consumer the last shutdown could not release.
    consumers_left_armed: Vec<u8>,
}

fn bus_error(action: &'static str) -> impl FnOnce(crate::can::CanError) -> DrivesError {
    move |source| DrivesError::Bus { action, source }
}

impl DriveNetwork {
    /// A network on `bus`; refuses an invalid configuration or one whose worst-case bus load is
    /// above `config.load_ceiling`.
    pub fn new(bus: Box<dyn Bus>, config: NetworkConfig) -> Result<DriveNetwork, DrivesError> {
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
                sdo: SdoClient::new(node, config.sdo_timeout),
                sdo_done: None,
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
        let master_heartbeat = config
            .master_heartbeat
            .map(|m| HeartbeatProducer::new(m.node, m.period));
        Ok(DriveNetwork {
            bus,
            config,
            drives,
            slot_of,
            heartbeat: HeartbeatConsumer::new(),
            sync,
            master_heartbeat,
            events: Vec::with_capacity(EVENT_CAPACITY),
            events_dropped: 0,
            phase: Phase::Unconfigured,
            consumers_left_armed: Vec::new(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &NetworkConfig {
        &self.config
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

    /// Events of the last [`exchange`](Self::exchange) (or blocking call).
    pub fn events(&self) -> &[DriveEvent] {
        &self.events
    }

    /// Events that did not fit in the event buffer since the network was created.
    pub fn events_dropped(&self) -> u64 {
        self.events_dropped
    }

    /// Set the target positions (counts) for the next RPDOs, one per drive in `config.nodes`
    /// order (extra values are ignored, missing ones leave the target unchanged). A drive that is
    /// not in operation enabled is sent its actual position instead, so it never jumps on enable.
    pub fn set_targets(&mut self, targets: &[i32]) {
        for (drive, &target) in self.drives.iter_mut().zip(targets) {
            drive.target = target;
        }
    }

    /// Set one drive's target position (counts).
    pub fn set_target(&mut self, index: usize, target: i32) {
        if let Some(drive) = self.drives.get_mut(index) {
            drive.target = target;
        }
    }

    fn slot(&self, node: u8) -> Result<usize, DrivesError> {
        match self.slot_of.get(node as usize) {
            Some(&s) if s != 0 => Ok(s as usize - 1),
            _ => Err(DrivesError::UnknownNode { node }),
        }
    }

    fn push_event(&mut self, event: DriveEvent) {
        if self.events.len() < EVENT_CAPACITY {
            self.events.push(event);
        } else {
            self.events_dropped += 1;
        }
    }

    fn send(&mut self, frame: &Frame, action: &'static str) -> Result<(), DrivesError> {
        self.bus.send(frame).map_err(bus_error(action))
    }

    /// Send a cyclic frame: a full transmit queue or a bus fault loses this frame (reported as
    /// an event; the next cycle sends fresh data anyway), only transport failure is an error.
    fn send_cyclic(&mut self, frame: &Frame, action: &'static str) -> Result<(), DrivesError> {
        match self.bus.send(frame) {
            Ok(()) => Ok(()),
            Err(e) if e.is_recoverable() => {
                self.push_event(DriveEvent::Bus { kind: e.kind() });
                Ok(())
            }
            Err(e) => Err(bus_error(action)(e)),
        }
    }

    // ---------------------------------------------------------------- receive side

    /// Route one received frame into per-drive state.
    fn dispatch(&mut self, frame: &Frame, now: Instant) -> Result<(), DrivesError> {
        let id = frame.id();
        let (base, node) = match id {
            0x081..=0x0FF => (cob::EMCY, id - cob::EMCY),
            0x181..=0x1FF => (cob::TPDO1, id - cob::TPDO1),
            0x581..=0x5FF => (cob::SDO_TX, id - cob::SDO_TX),
            0x701..=0x77F => (cob::HEARTBEAT, id - cob::HEARTBEAT),
            _ => return Ok(()),
        };
        let Ok(slot) = self.slot(node as u8) else {
            return Ok(());
        };
        let node = node as u8;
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
            cob::SDO_TX => {
                let outcome = self.drives[slot].sdo.handle(frame, now);
                self.on_sdo_outcome(slot, outcome)?;
            }
            _ => match self.heartbeat.handle(frame, now) {
                Ok(Some(event)) => self.on_heartbeat(slot, event),
                Ok(None) => {}
                Err(_) => self.push_event(DriveEvent::Malformed { node, cob_id: id }),
            },
        }
        Ok(())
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

    fn on_sdo_outcome(
        &mut self,
        slot: usize,
        outcome: Option<SdoOutcome>,
    ) -> Result<(), DrivesError> {
        match outcome {
            None => {}
            Some(SdoOutcome::Send(frame)) => self.send(&frame, "send an SDO segment")?,
            Some(SdoOutcome::Uploaded { .. } | SdoOutcome::Downloaded { .. }) => {
                self.drives[slot].sdo_done = Some(Ok(()));
            }
            Some(SdoOutcome::Failed { error, abort }) => {
                if let Some(abort) = abort {
                    self.send(&abort, "send an SDO abort")?;
                }
                self.drives[slot].sdo_done = Some(Err(error));
            }
        }
        Ok(())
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

    /// Receive everything waiting, without blocking.
    fn drain(&mut self, now: Instant) -> Result<(), DrivesError> {
        for _ in 0..MAX_FRAMES_PER_EXCHANGE {
            match self.bus.try_recv() {
                Ok(Some(received)) => self.dispatch(&received.frame, now)?,
                Ok(None) => break,
                Err(e) if e.is_recoverable() => self.push_event(DriveEvent::Bus { kind: e.kind() }),
                Err(e) => return Err(bus_error("receive")(e)),
            }
        }
        Ok(())
    }

    /// Timeouts that do not need a frame: heartbeat loss, silent SDO servers, master heartbeat.
    fn service_timers(&mut self, now: Instant) -> Result<(), DrivesError> {
        while let Some(event) = self.heartbeat.poll(now) {
            let node = match event {
                HeartbeatEvent::Lost { node, .. } => node.get(),
                _ => continue,
            };
            if let Ok(slot) = self.slot(node) {
                self.on_heartbeat(slot, event);
            }
        }
        for slot in 0..self.drives.len() {
            let outcome = self.drives[slot].sdo.poll(now);
            self.on_sdo_outcome(slot, outcome)?;
        }
        if let Some(producer) = &mut self.master_heartbeat {
            if let Some(frame) = producer.poll(now, NmtState::Operational) {
                self.send(&frame, "send the master heartbeat")?;
            }
        }
        Ok(())
    }

    // ---------------------------------------------------------------- the cycle

    /// One CSP cycle at `now`: drain received frames into per-drive state, check timeouts, then
    /// send one RPDO1 (controlword + target) per drive and SYNC. Events are in
    /// [`events`](Self::events) afterwards. No allocation.
    pub fn exchange(&mut self, now: Instant) -> Result<(), DrivesError> {
        self.receive(now)?;
        self.transmit(now)
    }

    /// The first half of [`exchange`](Self::exchange): drain received frames and check timeouts,
    /// so the control loop can compute this cycle's targets from fresh feedback (and act on a
    /// fault it reveals) before [`transmit`](Self::transmit) sends them. No allocation.
    pub fn receive(&mut self, now: Instant) -> Result<(), DrivesError> {
        self.require_cyclic()?;
        self.events.clear();
        self.drain(now)?;
        self.service_timers(now)
    }

    /// The second half of [`exchange`](Self::exchange): one RPDO1 per drive, then SYNC.
    pub fn transmit(&mut self, now: Instant) -> Result<(), DrivesError> {
        self.require_cyclic()?;
        for slot in 0..self.drives.len() {
            let command = self.next_command(slot, now);
            let node = self.drives[slot].node;
            self.send_cyclic(&command.encode(node), "send an RPDO")?;
        }
        let sync = self.sync.next_frame();
        self.send_cyclic(&sync, "send SYNC")
    }

    fn require_cyclic(&self) -> Result<(), DrivesError> {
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

    /// (Re-)enable a drive over the next exchanges: from fault a rising edge of bit 7 first,
    /// then shutdown, switch on, enable; watch [`status`](Self::status) for operation enabled.
    pub fn reset_fault(&mut self, node: u8) -> Result<(), DrivesError> {
        let slot = self.slot(node)?;
        let timeout = self.config.transition_timeout;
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

    /// Quick stop every enabled drive (controlword 0x02 from the next exchange): each brakes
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

    /// Stop enabling every drive (disable voltage from the next exchange).
    pub fn disable_all(&mut self) {
        for d in &mut self.drives {
            d.enable = false;
        }
    }

    /// Stop enabling drive `node` (it is sent disable voltage from the next exchange).
    pub fn disable(&mut self, node: u8) -> Result<(), DrivesError> {
        let slot = self.slot(node)?;
        self.drives[slot].enable = false;
        Ok(())
    }

    /// The CiA 402 error that made the master stop enabling `node`, if any.
    pub fn transition_error(&self, node: u8) -> Option<&Cia402Error> {
        let slot = self.slot(node).ok()?;
        self.drives[slot].driver_error.as_ref()
    }

    // ---------------------------------------------------------------- blocking helpers

    /// Wait for at most `until` for one frame and handle it and the timers.
    fn pump(&mut self, until: Instant) -> Result<(), DrivesError> {
        let now = Instant::now();
        let wait = until
            .saturating_duration_since(now)
            .min(Duration::from_millis(5));
        match self.bus.recv_timeout(wait) {
            Ok(Some(received)) => self.dispatch(&received.frame, Instant::now())?,
            Ok(None) => {}
            Err(e) if e.is_recoverable() => self.push_event(DriveEvent::Bus { kind: e.kind() }),
            Err(e) => return Err(bus_error("receive")(e)),
        }
        self.service_timers(Instant::now())
    }

    fn wait_sdo(&mut self, slot: usize, step: &'static str) -> Result<(), DrivesError> {
        loop {
            if let Some(done) = self.drives[slot].sdo_done.take() {
                let node = self.drives[slot].node.get();
                return done.map_err(|source| DrivesError::Sdo { node, step, source });
            }
            let deadline = Instant::now() + self.config.sdo_timeout;
            self.pump(deadline)?;
        }
    }

    /// One blocking SDO transfer, repeated up to `config.sdo_retries` times when the server
    /// does not answer in time (a lost frame); aborts and protocol errors are not retried.
    fn sdo_transfer(
        &mut self,
        node: u8,
        index: u16,
        sub: u8,
        write: Option<&[u8]>,
        step: &'static str,
    ) -> Result<(), DrivesError> {
        let slot = self.slot(node)?;
        let mut attempts_left = self.config.sdo_retries;
        loop {
            let now = Instant::now();
            let client = &mut self.drives[slot].sdo;
            let frame = match write {
                Some(data) => client.download(index, sub, data, now),
                None => client.upload(index, sub, now),
            }
            .map_err(|source| DrivesError::Sdo { node, step, source })?;
            self.drives[slot].sdo_done = None;
            self.send(&frame, "send an SDO request")?;
            match self.wait_sdo(slot, step) {
                Err(DrivesError::Sdo {
                    source: SdoError::Timeout { .. },
                    ..
                }) if attempts_left > 0 => attempts_left -= 1,
                other => return other,
            }
        }
    }

    /// Read `index:sub` of `node` by SDO (blocking); copies the value into `out` and returns its
    /// length (longer values are truncated to `out`).
    pub fn sdo_upload(
        &mut self,
        node: u8,
        index: u16,
        sub: u8,
        out: &mut [u8],
    ) -> Result<usize, DrivesError> {
        self.sdo_transfer(node, index, sub, None, "SDO upload")?;
        let data = self.drives[self.slot(node)?].sdo.data();
        let n = data.len().min(out.len());
        out[..n].copy_from_slice(&data[..n]);
        Ok(data.len())
    }

    /// Write `data` to `index:sub` of `node` by SDO (blocking).
    pub fn sdo_download(
        &mut self,
        node: u8,
        index: u16,
        sub: u8,
        data: &[u8],
    ) -> Result<(), DrivesError> {
        self.sdo_transfer(node, index, sub, Some(data), "SDO download")
    }

    fn sdo_download_step(
        &mut self,
        node: u8,
        index: u16,
        sub: u8,
        data: &[u8],
        step: &'static str,
    ) -> Result<(), DrivesError> {
        self.sdo_transfer(node, index, sub, Some(data), step)
    }

    fn sdo_read_u32(&mut self, node: u8, index: u16, sub: u8) -> Result<u32, DrivesError> {
        let mut buf = [0u8; 4];
        let len = self.sdo_upload(node, index, sub, &mut buf)?.min(4);
        let mut le = [0u8; 4];
        le[..len].copy_from_slice(&buf[..len]);
        Ok(u32::from_le_bytes(le))
    }

    // ---------------------------------------------------------------- bring-up

    /// The whole bring-up: [`reset`](Self::reset), [`configure`](Self::configure),
    /// [`start`](Self::start), [`enable`](Self::enable). Blocking; run before the control loop.
    pub fn bring_up(&mut self) -> Result<(), DrivesError> {
        self.reset()?;
        self.configure()?;
        self.start()?;
        self.enable()
    }

    /// NMT reset every drive and wait for each boot-up; the error names the nodes that stayed
    /// silent.
    pub fn reset(&mut self) -> Result<(), DrivesError> {
        self.phase = Phase::Unconfigured;
        self.events.clear();
        for d in &mut self.drives {
            d.booted = false;
            d.enable = false;
            d.statusword = None;
            d.last_feedback = None;
        }
        for i in 0..self.drives.len() {
            let node = self.drives[i].node;
            let reset = NmtRequest::to_node(NmtCommand::ResetNode, node).encode();
            self.send(&reset, "send NMT reset node")?;
        }
        let deadline = Instant::now() + self.config.boot_timeout;
        let mut resend_at = Instant::now() + self.config.boot_timeout / 4;
        while self.drives.iter().any(|d| !d.booted) {
            if Instant::now() >= deadline {
                return Err(DrivesError::BootTimeout {
                    missing: self
                        .drives
                        .iter()
                        .filter(|d| !d.booted)
                        .map(|d| d.node.get())
                        .collect(),
                    timeout: self.config.boot_timeout,
                });
            }
            // A boot-up can be lost like any frame: ask the silent nodes again now and then.
            if Instant::now() >= resend_at {
                resend_at += self.config.boot_timeout / 4;
                for i in 0..self.drives.len() {
                    if !self.drives[i].booted {
                        let node = self.drives[i].node;
                        let reset = NmtRequest::to_node(NmtCommand::ResetNode, node).encode();
                        self.send(&reset, "send NMT reset node")?;
                    }
                }
            }
            self.pump(deadline)?;
        }
        let now = Instant::now();
        for d in &self.drives {
            // Monitoring starts once the drive has its producer time (see `configure`).
            self.heartbeat.unwatch(d.node);
        }
        if let Some(producer) = &mut self.master_heartbeat {
            producer.restart(now);
        }
        // What arrived until every drive booted belongs to their life before the NMT reset (an
        // EMCY sent while the reset was on its way); from here on, a fault is bring-up's.
        self.events.clear();
        self.phase = Phase::PreOperational;
        Ok(())
    }

    /// Listens for `window` without sending anything: another master's frame (NMT, SYNC, TIME,
    /// an RPDO, an SDO request, or the heartbeat of our master node id) means the bus already
    /// has a master, which bring-up's NMT reset would knock out of operation. Call it before
    /// [`bring_up`](Self::bring_up). It catches a master on another machine that runs a cycle
    /// or a heartbeat faster than `window`; one on this machine is refused earlier by its lock.
    pub fn listen_for_master(&mut self, window: Duration) -> Result<(), DrivesError> {
        let master_node = self.config.master_heartbeat.map(|m| m.node.get());
        let deadline = Instant::now() + window;
        loop {
            let now = Instant::now();
            if now >= deadline {
                return Ok(());
            }
            let wait = (deadline - now).min(Duration::from_millis(5));
            match self.bus.recv_timeout(wait) {
                Ok(Some(received)) => {
                    let cob_id = received.frame.id();
                    if let Some(what) = master_frame(cob_id, master_node) {
                        return Err(DrivesError::OtherMaster {
                            cob_id,
                            what,
                            window,
                        });
                    }
                }
                Ok(None) => {}
                Err(e) if e.is_recoverable() => {}
                Err(e) => return Err(bus_error("receive")(e)),
            }
        }
    }

    /// A fault or an EMCY (other than 0x0000, "no error") during bring-up is an error, not
    /// something to reset on the way to operation enabled: it says something went wrong (a
    /// drive that missed the master's heartbeat, a wiring fault) and the operator must see it.
    fn refuse_fault(&self, step: &'static str) -> Result<(), DrivesError> {
        for event in &self.events {
            let (node, emcy) = match *event {
                DriveEvent::Emcy { node, emcy } if emcy.code != 0 => (node, Some(emcy.code)),
                DriveEvent::Fault { node, .. } => (node, None),
                _ => continue,
            };
            let statusword = self
                .slot(node)
                .ok()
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

    /// The SDO writes that configure one drive, in order.
    pub fn configuration_writes(&self, node: NodeId) -> Vec<SdoWrite> {
        let mut writes = vec![SdoWrite::u16(
            objects::PRODUCER_HEARTBEAT,
            0,
            self.config.drive_heartbeat.as_millis() as u16,
        )];
        if let Some(master) = &self.config.master_heartbeat {
            writes.push(SdoWrite::u32(
                objects::CONSUMER_HEARTBEAT,
                1,
                consumer_heartbeat_entry(master.node, master.drive_timeout.as_millis() as u16),
            ));
        }
        // Both CSP mappings are statically valid, so these cannot fail.
        writes.extend(csp_rpdo1(node).configuration_writes().unwrap_or_default());
        writes.extend(csp_tpdo1(node).configuration_writes().unwrap_or_default());
        writes.push(SdoWrite::u8(
            objects::MODES_OF_OPERATION,
            0,
            ModeOfOperation::CyclicSyncPosition.code() as u8,
        ));
        let (value, exponent) = interpolation_period(self.config.cycle);
        writes.push(SdoWrite::u8(objects::INTERPOLATION_TIME_PERIOD, 1, value));
        writes.push(SdoWrite::u8(
            objects::INTERPOLATION_TIME_PERIOD,
            2,
            exponent as u8,
        ));
        writes
    }

    /// Configure every drive by SDO in pre-operational, check that 0x6061 shows CSP, and read
    /// the statusword and actual position so the first RPDO holds the drive where it is.
    pub fn configure(&mut self) -> Result<(), DrivesError> {
        if self.phase != Phase::PreOperational {
            return Err(DrivesError::WrongPhase {
                operation: "SDO configuration",
                needed: Phase::PreOperational,
                actual: self.phase,
            });
        }
        let csp = ModeOfOperation::CyclicSyncPosition.code();
        for slot in 0..self.drives.len() {
            let node = self.drives[slot].node;
            for write in self.configuration_writes(node) {
                self.sdo_download_step(
                    node.get(),
                    write.index,
                    write.sub,
                    write.data(),
                    "configuration in pre-operational",
                )?;
            }
            let watch = crate::cia402::master::ModeWatch::new(
                node.get(),
                csp,
                Instant::now(),
                self.config.transition_timeout,
            );
            loop {
                let displayed =
                    self.sdo_read_u32(node.get(), objects::MODES_OF_OPERATION_DISPLAY, 0)? as u8
                        as i8;
                match watch.check(displayed, Instant::now()) {
                    Ok(true) => break,
                    Ok(false) => std::thread::sleep(Duration::from_millis(2)),
                    Err(source) => {
                        return Err(DrivesError::Cia402 {
                            node: node.get(),
                            step: "mode of operation (0x6061) after writing 0x6060 = 8",
                            source,
                        })
                    }
                }
            }
            // 0x1017 is written: from now on a heartbeat is due every producer period. Count
            // from now, so a drive that never sends one is still caught.
            self.heartbeat
                .watch_from(node, self.config.heartbeat_timeout, Instant::now());
            let statusword = self.sdo_read_u32(node.get(), objects::STATUSWORD, 0)? as u16;
            let actual = self.sdo_read_u32(node.get(), objects::POSITION_ACTUAL, 0)? as i32;
            let d = &mut self.drives[slot];
            d.statusword = Some(statusword);
            d.fresh = true;
            d.actual = actual;
            d.target = actual;
            self.refuse_fault("SDO configuration in pre-operational")?;
        }
        Ok(())
    }

    /// NMT start every drive: PDOs begin to flow with the next SYNC.
    pub fn start(&mut self) -> Result<(), DrivesError> {
        if self.phase != Phase::PreOperational {
            return Err(DrivesError::WrongPhase {
                operation: "NMT start",
                needed: Phase::PreOperational,
                actual: self.phase,
            });
        }
        for i in 0..self.drives.len() {
            let node = self.drives[i].node;
            let start = NmtRequest::to_node(NmtCommand::Start, node).encode();
            self.send(&start, "send NMT start")?;
        }
        self.phase = Phase::Operational;
        Ok(())
    }

    /// Run the cyclic exchange (blocking, at the configured cycle) until every drive is in
    /// operation enabled: shutdown -> switch on -> enable, each transition supervised.
    pub fn enable(&mut self) -> Result<(), DrivesError> {
        if self.phase != Phase::Operational {
            return Err(DrivesError::WrongPhase {
                operation: "enable",
                needed: Phase::Operational,
                actual: self.phase,
            });
        }
        let timeout = self.config.transition_timeout;
        for d in &mut self.drives {
            // No fault resets: a fault here is an error (`refuse_fault`), never cleared quietly.
            d.driver = state_driver(d.node.get(), timeout, 0);
            d.driver_error = None;
            d.enable = true;
        }
        let started = Instant::now();
        let mut next = started;
        loop {
            let now = Instant::now();
            self.receive(now)?;
            self.refuse_fault("enable")?;
            self.transmit(now)?;
            for d in &self.drives {
                if let Some(source) = &d.driver_error {
                    return Err(DrivesError::Cia402 {
                        node: d.node.get(),
                        step: "enable (shutdown -> switch on -> enable operation)",
                        source: source.clone(),
                    });
                }
            }
            if self
                .drives
                .iter()
                .all(|d| d.state() == Some(State::OperationEnabled))
            {
                self.phase = Phase::Running;
                return Ok(());
            }
            let waited = now.saturating_duration_since(started);
            if waited > self.config.enable_timeout {
                let stuck = self
                    .drives
                    .iter()
                    .find(|d| d.state() != Some(State::OperationEnabled))
                    .map(|d| (d.node.get(), d.state(), d.statusword));
                if let Some((node, state, statusword)) = stuck {
                    return Err(DrivesError::EnableTimeout {
                        node,
                        state,
                        statusword,
                        waited,
                    });
                }
            }
            next += self.config.cycle;
            let now = Instant::now();
            if next > now {
                std::thread::sleep(next - now);
            } else {
                next = now;
            }
        }
    }

    /// Drives whose master-heartbeat consumer the last [`shutdown`](Self::shutdown) could not
    /// release (silent, or the SDO write failed): they will report the master's heartbeat lost.
    pub fn consumers_left_armed(&self) -> &[u8] {
        &self.consumers_left_armed
    }

    fn release_heartbeat_consumers(&mut self) {
        self.consumers_left_armed.clear();
        if self.config.master_heartbeat.is_none() {
            return;
        }
        for slot in 0..self.drives.len() {
            let node = self.drives[slot].node;
            let silent = self.heartbeat.is_lost(node);
            if silent
                || self
                    .sdo_download_step(
                        node.get(),
                        0x1016,
                        1,
                        &0u32.to_le_bytes(),
                        "release the master heartbeat consumer at shutdown",
                    )
                    .is_err()
            {
                self.consumers_left_armed.push(node.get());
            }
        }
    }

    /// Orderly stop: disable voltage on every drive (through the cyclic exchange, for at most
    /// `config.transition_timeout`), release each drive's watch on the master heartbeat
    /// (0x1016:1 = 0; the heartbeat goes on meanwhile), then NMT enter pre-operational so PDOs
    /// stop. Blocking.
    /// Returns the nodes that were still enabled when the time ran out (empty when all stopped).
    pub fn shutdown(&mut self) -> Result<Vec<u8>, DrivesError> {
        let mut still_enabled = Vec::new();
        if matches!(self.phase, Phase::Operational | Phase::Running) {
            self.disable_all();
            let started = Instant::now();
            loop {
                self.exchange(Instant::now())?;
                let enabled = |d: &Drive| {
                    matches!(
                        d.state(),
                        Some(State::OperationEnabled | State::QuickStopActive)
                    )
                };
                if !self.drives.iter().any(enabled) {
                    break;
                }
                if started.elapsed() > self.config.transition_timeout {
                    still_enabled = self
                        .drives
                        .iter()
                        .filter(|d| enabled(d))
                        .map(|d| d.node.get())
                        .collect();
                    break;
                }
                std::thread::sleep(self.config.cycle);
            }
        }
        self.release_heartbeat_consumers();
        for i in 0..self.drives.len() {
            let node = self.drives[i].node;
            let preop = NmtRequest::to_node(NmtCommand::EnterPreOperational, node).encode();
            self.send(&preop, "send NMT enter pre-operational")?;
        }
        self.phase = Phase::PreOperational;
        Ok(still_enabled)
    }
}

/// Fault resets (rising edges of bit 7) tried per operator reset before giving up.
const FAULT_RESETS: u8 = 3;

/// A state driver toward operation enabled.
fn state_driver(node: u8, timeout: Duration, fault_resets: u8) -> StateDriver {
    StateDriver::new(node, State::OperationEnabled, timeout).with_fault_resets(fault_resets)
}

/// What a frame with `cob_id` says about its sender when it is a master's (see
/// [`DriveNetwork::listen_for_master`]); `None` for a drive's frame.
fn master_frame(cob_id: u16, master_node: Option<u8>) -> Option<&'static str> {
    let node = cob_id & 0x7F;
    match cob_id & !0x7F {
        _ if cob_id == cob::NMT => Some("an NMT command"),
        _ if cob_id == cob::SYNC => Some("a SYNC"),
        0x100 if node == 0 => Some("a TIME stamp"),
        0x200 | 0x300 | 0x400 | 0x500 if node != 0 => Some("an RPDO"),
        0x600 if node != 0 => Some("an SDO request"),
        0x700 if master_node == Some(node as u8) => Some("the master heartbeat"),
        _ => None,
    }
}

/// 0x60C2 (value, power of ten) for a cycle: milliseconds when whole, else 100 µs units.
pub fn interpolation_period(cycle: Duration) -> (u8, i8) {
    let us = cycle.as_micros();
    if us.is_multiple_of(1000) && us / 1000 <= u8::MAX as u128 {
        ((us / 1000) as u8, -3)
    } else if us.is_multiple_of(100) && us / 100 <= u8::MAX as u128 {
        ((us / 100) as u8, -4)
    } else {
        ((us.min(u8::MAX as u128)) as u8, -6)
    }
}

impl std::fmt::Debug for DriveNetwork {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DriveNetwork")
            .field("bus", &self.bus.name())
            .field("phase", &self.phase)
            .field("nodes", &self.config.nodes)
            .finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolation_period_encodes_the_cycle() {
        assert_eq!(interpolation_period(Duration::from_millis(2)), (2, -3));
        assert_eq!(interpolation_period(Duration::from_micros(500)), (5, -4));
        assert_eq!(interpolation_period(Duration::from_micros(250)), (250, -6));
    }

    /// Another master's frames are refused before bring-up; drives' own frames are not.
    #[test]
    fn listen_for_master_hears_another_masters_sync_and_heartbeat_but_not_drives() {
        let bus = crate::can::inproc::InprocBus::new("network-listen-for-master");
        let mut other = bus.endpoint();
        let node = NodeId::new(1).unwrap();
        let config = NetworkConfig::new(vec![node], Duration::from_millis(2));
        let mut net = DriveNetwork::new(Box::new(bus), config).unwrap();
        let window = Duration::from_millis(30);
        // A drive's heartbeat, TPDO and EMCY: no master.
        for (id, data) in [
            (0x701, &[0x7F][..]),
            (0x181, &[0; 8][..]),
            (0x081, &[0; 8][..]),
        ] {
            other.send(&Frame::new(id, data).unwrap()).unwrap();
        }
        net.listen_for_master(window).unwrap();
        for (id, data, what) in [
            (0x080, &[][..], "a SYNC"),
            (0x000, &[0x81, 0][..], "an NMT command"),
            (0x201, &[0; 6][..], "an RPDO"),
            (
                0x601,
                &[0x40, 0x41, 0x60, 0, 0, 0, 0, 0][..],
                "an SDO request",
            ),
            (0x77F, &[0x05][..], "the master heartbeat"),
        ] {
            other.send(&Frame::new(id, data).unwrap()).unwrap();
            match net.listen_for_master(window) {
                Err(DrivesError::OtherMaster {
                    cob_id, what: w, ..
                }) => {
                    assert_eq!((cob_id, w), (id, what))
                }
                r => panic!("0x{id:03X}: {r:?}"),
            }
        }
    }
}
