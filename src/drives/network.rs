//! [`DriveNetwork`]: the CANopen master of one bus of CiA 402 drives in cyclic synchronous
//! position mode: the shell around the sans-IO [`CyclicMaster`], owning the bus and the SDO
//! clients.
//!
//! Bring-up ([`DriveNetwork::bring_up`], blocking, before the control loop starts):
//! NMT reset -> every boot-up (timeout names the missing nodes) -> SDO configuration in
//! pre-operational (0x1017, 0x1016, RPDO1/TPDO1 CSP mapping, 0x6060 = 8, 0x60C2 = cycle; 0x6061
//! read back) -> NMT start -> shutdown, switch on, enable through the cyclic exchange, each
//! transition supervised by the cyclic master's state drivers (an error names the node and the
//! stuck state).
//!
//! The cycle ([`DriveNetwork::receive`] and [`DriveNetwork::transmit`], or both at once with
//! [`DriveNetwork::exchange`], every control period, no allocation): drain received frames into
//! the cyclic master, let it check heartbeat timeouts (and check SDO timeouts here), then send
//! what it produces: the master heartbeat when due, one RPDO1 per drive and SYNC. Faults come
//! back as [`DriveEvent`]s; a faulted drive is held disabled until
//! [`DriveNetwork::reset_fault`]. The per-cycle methods delegate to the cyclic master
//! ([`DriveNetwork::cyclic`], [`DriveNetwork::into_cyclic`] to run it without a bus).

use std::time::{Duration, Instant};

use super::cyclic::{CyclicMaster, Routed};
use super::{DriveEvent, DriveStatus, DrivesError, NetworkConfig, Phase};
use crate::can::{Bus, Frame};
use crate::canopen::nmt::{consumer_heartbeat_entry, NmtCommand, NmtRequest};
use crate::canopen::objects;
use crate::canopen::pdo::{csp_rpdo1, csp_tpdo1};
use crate::canopen::sdo::{SdoClient, SdoError, SdoOutcome, SdoWrite};
use crate::canopen::{cob, NodeId};
use crate::cia402::{Cia402Error, ModeOfOperation};

pub use super::cyclic::EVENT_CAPACITY;

/// Most frames one exchange drains, so a babbling node cannot stall the loop.
const MAX_FRAMES_PER_EXCHANGE: usize = 4096;

/// The SDO client of one drive, for the blocking helpers.
struct SdoLink {
    client: SdoClient,
    /// Result of the last finished SDO transfer.
    done: Option<Result<(), SdoError>>,
}

/// The master of one CAN bus of CiA 402 drives. See the module documentation.
pub struct DriveNetwork {
    bus: Box<dyn Bus>,
    config: NetworkConfig,
    master: CyclicMaster,
    /// One per drive, in `config.nodes` order.
    sdo: Vec<SdoLink>,
    /// Frames the cyclic master produced, on their way to the bus (capacity for one cycle).
    out: Vec<Frame>,
    /// Drives whose master-heartbeat consumer the last shutdown could not release.
    consumers_left_armed: Vec<u8>,
}

fn bus_error(action: &'static str) -> impl FnOnce(crate::can::CanError) -> DrivesError {
    move |source| DrivesError::Bus { action, source }
}

impl DriveNetwork {
    /// A network on `bus`; refuses an invalid configuration or one whose worst-case bus load is
    /// above `config.load_ceiling` (see [`CyclicMaster::new`]).
    pub fn new(bus: Box<dyn Bus>, config: NetworkConfig) -> Result<DriveNetwork, DrivesError> {
        let master = CyclicMaster::new(&config)?;
        let sdo = config
            .nodes
            .iter()
            .map(|&node| SdoLink {
                client: SdoClient::new(node, config.sdo_timeout),
                done: None,
            })
            .collect();
        // One cycle: the master heartbeat, an RPDO1 per drive, SYNC.
        let out = Vec::with_capacity(config.nodes.len() + 2);
        Ok(DriveNetwork {
            bus,
            config,
            master,
            sdo,
            out,
            consumers_left_armed: Vec::new(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &NetworkConfig {
        &self.config
    }

    /// The per-cycle master.
    pub fn cyclic(&self) -> &CyclicMaster {
        &self.master
    }

    /// The per-cycle master, to run the cycle without this network's bus (bring-up done): the
    /// caller hands it the frames and sends what it produces. The bus is dropped.
    pub fn into_cyclic(self) -> CyclicMaster {
        self.master
    }

    /// Where the network is.
    pub fn phase(&self) -> Phase {
        self.master.phase()
    }

    /// Number of drives.
    pub fn len(&self) -> usize {
        self.master.len()
    }

    /// Whether the network has no drives (never true: `new` refuses that).
    pub fn is_empty(&self) -> bool {
        self.master.is_empty()
    }

    /// The status of drive `index` (in `config.nodes` order).
    pub fn status(&self, index: usize) -> Option<DriveStatus> {
        self.master.status(index)
    }

    /// Events of the last [`receive`](Self::receive) (or blocking call).
    pub fn events(&self) -> &[DriveEvent] {
        self.master.events()
    }

    /// Events that did not fit in the event buffer since the network was created.
    pub fn events_dropped(&self) -> u64 {
        self.master.events_dropped()
    }

    /// See [`CyclicMaster::set_targets`].
    pub fn set_targets(&mut self, targets: &[i32]) {
        self.master.set_targets(targets)
    }

    /// Set one drive's target position (counts).
    pub fn set_target(&mut self, index: usize, target: i32) {
        self.master.set_target(index, target)
    }

    /// See [`CyclicMaster::reset_fault`].
    pub fn reset_fault(&mut self, node: u8) -> Result<(), DrivesError> {
        self.master.reset_fault(node)
    }

    /// See [`CyclicMaster::quick_stop_all`].
    pub fn quick_stop_all(&mut self) {
        self.master.quick_stop_all()
    }

    /// Stop enabling every drive (disable voltage from the next exchange).
    pub fn disable_all(&mut self) {
        self.master.disable_all()
    }

    /// Stop enabling drive `node` (it is sent disable voltage from the next exchange).
    pub fn disable(&mut self, node: u8) -> Result<(), DrivesError> {
        self.master.disable(node)
    }

    /// The CiA 402 error that made the master stop enabling `node`, if any.
    pub fn transition_error(&self, node: u8) -> Option<&Cia402Error> {
        self.master.transition_error(node)
    }

    fn slot(&self, node: u8) -> Result<usize, DrivesError> {
        self.master
            .index_of(node)
            .ok_or(DrivesError::UnknownNode { node })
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
                self.master.on_bus_error(e.kind());
                Ok(())
            }
            Err(e) => Err(bus_error(action)(e)),
        }
    }

    // ---------------------------------------------------------------- receive side

    /// Route one received frame: to the cyclic master, and an SDO response on to its client.
    fn dispatch(&mut self, frame: &Frame, now: Instant) -> Result<(), DrivesError> {
        if let Routed::Sdo { index } = self.master.on_frame(frame, now) {
            let outcome = self.sdo[index].client.handle(frame, now);
            self.on_sdo_outcome(index, outcome)?;
        }
        Ok(())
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
                self.sdo[slot].done = Some(Ok(()));
            }
            Some(SdoOutcome::Failed { error, abort }) => {
                if let Some(abort) = abort {
                    self.send(&abort, "send an SDO abort")?;
                }
                self.sdo[slot].done = Some(Err(error));
            }
        }
        Ok(())
    }

    /// Receive everything waiting, without blocking.
    fn drain(&mut self, now: Instant) -> Result<(), DrivesError> {
        for _ in 0..MAX_FRAMES_PER_EXCHANGE {
            match self.bus.try_recv() {
                Ok(Some(received)) => self.dispatch(&received.frame, now)?,
                Ok(None) => break,
                Err(e) if e.is_recoverable() => self.master.on_bus_error(e.kind()),
                Err(e) => return Err(bus_error("receive")(e)),
            }
        }
        Ok(())
    }

    /// Timeouts that do not need a frame: heartbeat loss and the master heartbeat (the cyclic
    /// master's), silent SDO servers.
    fn service_timers(&mut self, now: Instant) -> Result<(), DrivesError> {
        self.out.clear();
        self.master.poll(now, &mut self.out);
        for slot in 0..self.sdo.len() {
            let outcome = self.sdo[slot].client.poll(now);
            self.on_sdo_outcome(slot, outcome)?;
        }
        for i in 0..self.out.len() {
            let frame = self.out[i];
            self.send(&frame, "send the master heartbeat")?;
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
        self.master.require_cyclic()?;
        self.master.start_cycle();
        self.drain(now)?;
        self.service_timers(now)
    }

    /// The second half of [`exchange`](Self::exchange): one RPDO1 per drive, then SYNC.
    pub fn transmit(&mut self, now: Instant) -> Result<(), DrivesError> {
        self.out.clear();
        self.master.transmit(now, &mut self.out)?;
        for i in 0..self.out.len() {
            let frame = self.out[i];
            let action = if frame.id() == cob::SYNC {
                "send SYNC"
            } else {
                "send an RPDO"
            };
            self.send_cyclic(&frame, action)?;
        }
        Ok(())
    }

    /// Wait for at most `until` for one frame and handle it and the timers.
    fn pump(&mut self, until: Instant) -> Result<(), DrivesError> {
        let now = Instant::now();
        let wait = until
            .saturating_duration_since(now)
            .min(Duration::from_millis(5));
        match self.bus.recv_timeout(wait) {
            Ok(Some(received)) => self.dispatch(&received.frame, Instant::now())?,
            Ok(None) => {}
            Err(e) if e.is_recoverable() => self.master.on_bus_error(e.kind()),
            Err(e) => return Err(bus_error("receive")(e)),
        }
        self.service_timers(Instant::now())
    }

    fn wait_sdo(&mut self, slot: usize, step: &'static str) -> Result<(), DrivesError> {
        loop {
            if let Some(done) = self.sdo[slot].done.take() {
                let node = self.sdo[slot].client.node().get();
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
            let client = &mut self.sdo[slot].client;
            let frame = match write {
                Some(data) => client.download(index, sub, data, now),
                None => client.upload(index, sub, now),
            }
            .map_err(|source| DrivesError::Sdo { node, step, source })?;
            self.sdo[slot].done = None;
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
        let data = self.sdo[self.slot(node)?].client.data();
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
        self.master.begin_reset();
        for i in 0..self.config.nodes.len() {
            let node = self.config.nodes[i];
            let reset = NmtRequest::to_node(NmtCommand::ResetNode, node).encode();
            self.send(&reset, "send NMT reset node")?;
        }
        let deadline = Instant::now() + self.config.boot_timeout;
        let mut resend_at = Instant::now() + self.config.boot_timeout / 4;
        while self.master.not_booted().next().is_some() {
            if Instant::now() >= deadline {
                return Err(DrivesError::BootTimeout {
                    missing: self.master.not_booted().map(NodeId::get).collect(),
                    timeout: self.config.boot_timeout,
                });
            }
            // A boot-up can be lost like any frame: ask the silent nodes again now and then.
            if Instant::now() >= resend_at {
                resend_at += self.config.boot_timeout / 4;
                for i in 0..self.config.nodes.len() {
                    let node = self.config.nodes[i];
                    if self.master.not_booted().any(|n| n == node) {
                        let reset = NmtRequest::to_node(NmtCommand::ResetNode, node).encode();
                        self.send(&reset, "send NMT reset node")?;
                    }
                }
            }
            self.pump(deadline)?;
        }
        // Heartbeat monitoring starts once a drive has its producer time (see `configure`).
        self.master.end_reset(Instant::now());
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
        if self.phase() != Phase::PreOperational {
            return Err(DrivesError::WrongPhase {
                operation: "SDO configuration",
                needed: Phase::PreOperational,
                actual: self.phase(),
            });
        }
        let csp = ModeOfOperation::CyclicSyncPosition.code();
        for slot in 0..self.config.nodes.len() {
            let node = self.config.nodes[slot];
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
            self.master.watch_heartbeat(slot, Instant::now());
            let statusword = self.sdo_read_u32(node.get(), objects::STATUSWORD, 0)? as u16;
            let actual = self.sdo_read_u32(node.get(), objects::POSITION_ACTUAL, 0)? as i32;
            self.master.configured(slot, statusword, actual);
            self.master
                .refuse_fault("SDO configuration in pre-operational")?;
        }
        Ok(())
    }

    /// NMT start every drive: PDOs begin to flow with the next SYNC.
    pub fn start(&mut self) -> Result<(), DrivesError> {
        if self.phase() != Phase::PreOperational {
            return Err(DrivesError::WrongPhase {
                operation: "NMT start",
                needed: Phase::PreOperational,
                actual: self.phase(),
            });
        }
        for i in 0..self.config.nodes.len() {
            let node = self.config.nodes[i];
            let start = NmtRequest::to_node(NmtCommand::Start, node).encode();
            self.send(&start, "send NMT start")?;
        }
        self.master.set_phase(Phase::Operational);
        Ok(())
    }

    /// Run the cyclic exchange (blocking, at the configured cycle) until every drive is in
    /// operation enabled: shutdown -> switch on -> enable, each transition supervised.
    pub fn enable(&mut self) -> Result<(), DrivesError> {
        if self.phase() != Phase::Operational {
            return Err(DrivesError::WrongPhase {
                operation: "enable",
                needed: Phase::Operational,
                actual: self.phase(),
            });
        }
        // No fault resets: a fault here is an error (`refuse_fault`), never cleared quietly.
        self.master.arm_for_enable();
        let started = Instant::now();
        let mut next = started;
        loop {
            let now = Instant::now();
            self.receive(now)?;
            self.master.refuse_fault("enable")?;
            self.transmit(now)?;
            if let Some((node, source)) = self.master.first_transition_error() {
                return Err(DrivesError::Cia402 {
                    node,
                    step: "enable (shutdown -> switch on -> enable operation)",
                    source: source.clone(),
                });
            }
            let stuck = self.master.first_not_enabled();
            if stuck.is_none() {
                self.master.set_phase(Phase::Running);
                return Ok(());
            }
            let waited = now.saturating_duration_since(started);
            if waited > self.config.enable_timeout {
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
        for slot in 0..self.config.nodes.len() {
            let node = self.config.nodes[slot];
            let silent = self.master.status(slot).is_some_and(|s| s.heartbeat_lost);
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
        if matches!(self.phase(), Phase::Operational | Phase::Running) {
            self.disable_all();
            let started = Instant::now();
            loop {
                self.exchange(Instant::now())?;
                if self.master.still_enabled().next().is_none() {
                    break;
                }
                if started.elapsed() > self.config.transition_timeout {
                    still_enabled = self.master.still_enabled().collect();
                    break;
                }
                std::thread::sleep(self.config.cycle);
            }
        }
        self.release_heartbeat_consumers();
        for i in 0..self.config.nodes.len() {
            let node = self.config.nodes[i];
            let preop = NmtRequest::to_node(NmtCommand::EnterPreOperational, node).encode();
            self.send(&preop, "send NMT enter pre-operational")?;
        }
        self.master.set_phase(Phase::PreOperational);
        Ok(still_enabled)
    }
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
            .field("phase", &self.phase())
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
