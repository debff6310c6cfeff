//! One simulated CiA 402 drive, sans-IO: [`SimNode::handle`] takes a received frame and the time,
//! [`SimNode::tick`] lets time pass; both append the frames the drive sends to `out`.
//!
//! The node implements NMT (boot-up, heartbeat producer and consumer), the SDO server (the
//! `canopen` one, over this drive's object dictionary), PDOs as the master maps them, EMCY, the
//! CiA 402 state machine and the modes CSP, homing and profile position over a motion model.
//! Faults can be injected (drive fault, heartbeat stop, mute, frame loss, response delay).
//!
//! Behaviour worth knowing (and where it is simpler than a real drive):
//! - CSP: the target in 0x607A is latched on SYNC and the reference moves linearly to it over
//!   the interpolation period (0x60C2); the set-point generator follows within the axis velocity
//!   and acceleration limits and the measured position lags it (first order, `lag`). The
//!   following error (0x60F4) is reference minus measured; beyond 0x6065 for 0x6066 ms it faults
//!   (EMCY 0x8611). A latched target outside 0x607D faults (EMCY 0xFF01).
//! - Profile position: always "change set immediately"; targets are clamped to 0x607D (bit 11
//!   set); 0x6081/0x6083 bound the move; halt (bit 8) decelerates to rest.
//! - Homing: 35/37 take the current position as home (0x607C); switch methods (1-30) travel at
//!   0x6099:1 straight to one simulated switch (`home_switch_counts`), whatever the method's
//!   search direction; other methods report a homing error (bit 13).
//! - Quick stop decelerates at the axis limit, then switch on disabled (option code 2); the fault
//!   reaction decelerates the same way before the fault state.
//! - A lost heartbeat of a node listed in 0x1016 faults an enabled drive (EMCY 0x8130); leaving
//!   NMT operational while enabled faults it too (EMCY 0x8100).
//! - TPDOs: transmission types 1-240 every n-th SYNC, 0 on SYNC when changed, 254/255 on change
//!   (at most every ms, or the inhibit time) and on the event timer. RPDOs of types 0-240 apply
//!   at the next SYNC, 254/255 at once. A short RPDO is dropped with EMCY 0x8210.
//! - The response delay applies to SDO responses and TPDOs; frame loss to every frame in and
//!   out. Remote frames are ignored.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use super::config::{NodeConfig, NodeFaults};
use super::motion::{Goal, Motion};
use super::od::{Access, DataType, Mappable, ObjectDictionary, OdError};
use crate::can::Frame;
use crate::canopen::emcy::{self, Emcy};
use crate::canopen::nmt::{self, HeartbeatProducer, NmtCommand, NmtRequest, NmtState};
use crate::canopen::pdo::{self, MappingEntry, PdoMapping};
use crate::canopen::sdo::{self, AbortCode, SdoServer};
use crate::canopen::{cob, NodeId};
use crate::cia402::mode::{HomingKind, HomingMethod, ModeOfOperation};
use crate::cia402::state::{Controlword, State, Statusword};
use crate::cia402::DeviceStateMachine;

/// Object indices the node reacts to: the table the master uses too.
use crate::canopen::objects as obj;
use crate::canopen::objects::pdo_comm;

/// PDO channels per direction.
const PDOS: usize = 4;
/// Heartbeat consumer entries (0x1016:1-4).
const CONSUMERS: usize = 4;
/// Event-driven TPDOs are not sent more often than this, whatever the inhibit time.
const MIN_EVENT_SPACING: Duration = Duration::from_millis(1);

/// The modes this drive supports (0x6502).
const SUPPORTED: [ModeOfOperation; 3] = [
    ModeOfOperation::ProfilePosition,
    ModeOfOperation::Homing,
    ModeOfOperation::CyclicSyncPosition,
];

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Homing {
    Idle,
    Running,
    Attained,
    Error,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct ProfileMove {
    target: f64,
    active: bool,
    acknowledged: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Consumer {
    node: u8,
    time_ms: u16,
    last_seen: Option<Instant>,
    lost: bool,
}

/// One simulated drive.
pub struct SimNode {
    sdo: SdoServer,
    drive: Drive,
}

/// Everything but the SDO server, so the server can borrow the drive as its object dictionary.
struct Drive {
    id: NodeId,
    cfg: NodeConfig,
    od: ObjectDictionary,
    nmt: NmtState,
    booted: bool,
    heartbeat: HeartbeatProducer,
    dsm: DeviceStateMachine,
    motion: Motion,
    mode: ModeOfOperation,
    controlword: u16,
    /// CSP: the target latched at the last SYNC, the one before, and when; the reference
    /// moves linearly from one to the other over the interpolation period (0x60C2).
    csp_target: f64,
    csp_from: f64,
    csp_latched_at: Instant,
    profile: ProfileMove,
    homing: Homing,
    home_switch: f64,
    following_error: f64,
    following_error_since: Option<Instant>,
    software_limit_hit: bool,
    epoch: Instant,
    now: Instant,
    physics_at: Instant,
    rpdo_pending: [Option<Frame>; PDOS],
    sync_count: u32,
    tpdo_last: [Option<Frame>; PDOS],
    tpdo_sent_at: [Option<Instant>; PDOS],
    consumers: [Consumer; CONSUMERS],
    sdo_reset: bool,
    /// Frames produced while handling, with whether the response delay applies to them.
    pending: Vec<(Frame, bool)>,
    delayed: VecDeque<(Instant, Frame)>,
    rng: u64,
    muted: bool,
    heartbeat_stopped: bool,
    drive_fault_fired: bool,
}

impl SimNode {
    /// A drive powered on at `now`; it sends its boot-up message on the first `tick`/`handle`.
    pub fn new(cfg: NodeConfig, now: Instant) -> Result<SimNode, super::SimError> {
        let id = NodeId::new(cfg.axis.node_id).map_err(|_| super::SimError::InvalidNode {
            node_id: cfg.axis.node_id,
        })?;
        let (vmax, amax) = cfg.axis.count_rate_limits();
        let od = build_od(&cfg);
        let seed = cfg.faults.seed ^ (u64::from(id.get()).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let drive = Drive {
            id,
            heartbeat: HeartbeatProducer::new(
                id,
                Duration::from_millis(u64::from(cfg.heartbeat_ms)),
            ),
            od,
            nmt: NmtState::BootUp,
            booted: false,
            dsm: DeviceStateMachine::new(),
            motion: Motion::new(0.0, vmax, amax, cfg.lag.as_secs_f64()),
            mode: ModeOfOperation::None,
            controlword: 0,
            csp_target: 0.0,
            csp_from: 0.0,
            csp_latched_at: now,
            profile: ProfileMove {
                target: 0.0,
                active: false,
                acknowledged: false,
            },
            homing: Homing::Idle,
            home_switch: f64::from(cfg.home_switch_counts),
            following_error: 0.0,
            following_error_since: None,
            software_limit_hit: false,
            epoch: now,
            now,
            physics_at: now,
            rpdo_pending: [None; PDOS],
            sync_count: 0,
            tpdo_last: [None; PDOS],
            tpdo_sent_at: [None; PDOS],
            consumers: [Consumer {
                node: 0,
                time_ms: 0,
                last_seen: None,
                lost: false,
            }; CONSUMERS],
            sdo_reset: false,
            pending: Vec::with_capacity(32),
            delayed: VecDeque::with_capacity(64),
            rng: splitmix(seed),
            muted: false,
            heartbeat_stopped: false,
            drive_fault_fired: false,
            cfg,
        };
        Ok(SimNode {
            sdo: SdoServer::new(id),
            drive,
        })
    }

    pub fn node_id(&self) -> u8 {
        self.drive.id.get()
    }

    /// Handle one frame received at `now`; frames to send are appended to `out`.
    pub fn handle(&mut self, frame: &Frame, now: Instant, out: &mut Vec<Frame>) {
        self.drive.begin(now);
        if !self.drive.muted && !frame.is_remote() && !self.drive.lose_frame() {
            if frame.id() == self.sdo.request_cob_id() {
                if self.drive.nmt != NmtState::Stopped {
                    if let Some(resp) = self.sdo.handle(frame, &mut self.drive) {
                        self.drive.pending.push((resp, true));
                    }
                }
            } else {
                self.drive.dispatch(frame);
            }
            if std::mem::take(&mut self.drive.sdo_reset) {
                self.sdo.reset();
            }
        }
        // The node's own time, which never goes back (a frame may be stamped before the last tick).
        self.drive.finish(self.drive.now, out);
    }

    /// Let time pass up to `now` (motion, heartbeats, delayed responses, scheduled faults).
    pub fn tick(&mut self, now: Instant, out: &mut Vec<Frame>) {
        self.drive.begin(now);
        self.drive.finish(self.drive.now, out);
    }

    pub fn nmt_state(&self) -> NmtState {
        self.drive.nmt
    }
    pub fn state(&self) -> State {
        self.drive.dsm.state()
    }
    pub fn statusword(&self) -> u16 {
        self.drive.od.get(obj::STATUSWORD, 0).unwrap_or(0) as u16
    }
    pub fn mode(&self) -> ModeOfOperation {
        self.drive.mode
    }
    /// Measured position (0x6064), counts.
    pub fn position(&self) -> i32 {
        self.drive.motion.actual.round() as i32
    }
    /// Demand position of the set-point generator, counts.
    pub fn demand_position(&self) -> f64 {
        self.drive.motion.demand
    }
    /// The target latched at the last SYNC in CSP, counts.
    pub fn latched_target(&self) -> f64 {
        self.drive.csp_target
    }
    /// Value of a numeric object (as the drive holds it, no access check).
    pub fn object(&self, index: u16, sub: u8) -> Result<i64, OdError> {
        self.drive.od.get(index, sub)
    }
    /// Fault injection settings (times are measured from the node's power-on).
    pub fn faults_mut(&mut self) -> &mut NodeFaults {
        &mut self.drive.cfg.faults
    }
    /// Make the drive fault now with EMCY `code` (the EMCY goes out on the next tick/handle).
    pub fn inject_drive_fault(&mut self, code: u16) {
        self.drive.raise_fault(code);
    }
    /// Whether the node has gone silent (mute injected).
    pub fn is_muted(&self) -> bool {
        self.drive.muted
    }
}

/// CiA 301 error register bits for an EMCY code.
fn register_for(code: u16) -> u8 {
    emcy::register::GENERIC
        | match code >> 12 {
            0x2 => emcy::register::CURRENT,
            0x3 => emcy::register::VOLTAGE,
            0x4 => emcy::register::TEMPERATURE,
            0x8 if code >> 8 == 0x81 || code >> 8 == 0x82 => emcy::register::COMMUNICATION,
            0x8 | 0xF => emcy::register::DEVICE_PROFILE,
            _ => 0,
        }
}

fn splitmix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The object dictionary at power-on.
fn build_od(cfg: &NodeConfig) -> ObjectDictionary {
    use Access::*;
    use DataType::*;
    use Mappable::{No, Rx, Tx};
    let id = u32::from(cfg.axis.node_id);
    let (vmax, amax) = cfg.axis.count_rate_limits();
    let (min, max) = cfg.axis.count_limits();
    let mut od = ObjectDictionary::new();
    // Device profile 402, servo drive (additional information 0x0002).
    od.insert(obj::DEVICE_TYPE, 0, U32, Ro, No, 0x0002_0192);
    od.insert(obj::ERROR_REGISTER, 0, U8, Ro, Tx, 0);
    od.insert_str(obj::DEVICE_NAME, 0, &cfg.device_name);
    od.insert(obj::CONSUMER_HEARTBEAT, 0, U8, Ro, No, CONSUMERS as i64);
    for sub in 1..=CONSUMERS as u8 {
        od.insert(obj::CONSUMER_HEARTBEAT, sub, U32, Rw, No, 0);
    }
    od.insert(
        obj::PRODUCER_HEARTBEAT,
        0,
        U16,
        Rw,
        No,
        i64::from(cfg.heartbeat_ms),
    );
    od.insert(obj::IDENTITY, 0, U8, Ro, No, 4);
    od.insert(obj::IDENTITY, 1, U32, Ro, No, 0);
    od.insert(obj::IDENTITY, 2, U32, Ro, No, 0x0402);
    od.insert(obj::IDENTITY, 3, U32, Ro, No, 1);
    od.insert(obj::IDENTITY, 4, U32, Ro, No, i64::from(id));
    for n in 0..PDOS as u16 {
        let valid = if n == 0 { 0 } else { pdo::COB_ID_INVALID };
        let rpdo = u32::from(cob::RPDO1 + 0x100 * n) + id;
        let tpdo = u32::from(cob::TPDO1 + 0x100 * n) + id;
        od.insert(obj::RPDO_COMM + n, 0, U8, Ro, No, 2);
        od.insert(
            obj::RPDO_COMM + n,
            pdo_comm::COB_ID,
            U32,
            Rw,
            No,
            i64::from(rpdo | valid),
        );
        od.insert(
            obj::RPDO_COMM + n,
            pdo_comm::TRANSMISSION_TYPE,
            U8,
            Rw,
            No,
            1,
        );
        od.insert(obj::TPDO_COMM + n, 0, U8, Ro, No, 5);
        od.insert(
            obj::TPDO_COMM + n,
            pdo_comm::COB_ID,
            U32,
            Rw,
            No,
            i64::from(tpdo | valid),
        );
        od.insert(
            obj::TPDO_COMM + n,
            pdo_comm::TRANSMISSION_TYPE,
            U8,
            Rw,
            No,
            1,
        );
        od.insert(obj::TPDO_COMM + n, pdo_comm::INHIBIT_TIME, U16, Rw, No, 0);
        od.insert(obj::TPDO_COMM + n, pdo_comm::EVENT_TIMER, U16, Rw, No, 0);
        od.insert(obj::RPDO_MAP + n, 0, U8, Rw, No, 0);
        od.insert(obj::TPDO_MAP + n, 0, U8, Rw, No, 0);
        for sub in 1..=8 {
            od.insert(obj::RPDO_MAP + n, sub, U32, Rw, No, 0);
            od.insert(obj::TPDO_MAP + n, sub, U32, Rw, No, 0);
        }
    }
    // Default mapping: RPDO1 controlword + target position, TPDO1 statusword + actual position.
    let csp_entries = [
        (
            obj::RPDO_MAP,
            [pdo::csp::CONTROLWORD, pdo::csp::TARGET_POSITION],
        ),
        (
            obj::TPDO_MAP,
            [pdo::csp::STATUSWORD, pdo::csp::ACTUAL_POSITION],
        ),
    ];
    for (map, entries) in csp_entries {
        for (sub, e) in (1..).zip(entries) {
            let _ = od.set(map, sub, i64::from(e.0));
        }
        let _ = od.set(map, 0, entries.len() as i64);
    }

    od.insert(obj::ERROR_CODE, 0, U16, Ro, Tx, 0);
    od.insert(obj::CONTROLWORD, 0, U16, Rw, Rx, 0);
    od.insert(obj::STATUSWORD, 0, U16, Ro, Tx, 0);
    od.insert(obj::MODES_OF_OPERATION, 0, I8, Rw, Rx, 0);
    od.insert(obj::MODES_OF_OPERATION_DISPLAY, 0, I8, Ro, Tx, 0);
    od.insert(obj::POSITION_ACTUAL, 0, I32, Ro, Tx, 0);
    od.insert(
        obj::FOLLOWING_ERROR_WINDOW,
        0,
        U32,
        Rw,
        No,
        i64::from(cfg.following_error_window),
    );
    od.insert(
        obj::FOLLOWING_ERROR_TIMEOUT,
        0,
        U16,
        Rw,
        No,
        i64::from(cfg.following_error_timeout_ms),
    );
    od.insert(obj::VELOCITY_ACTUAL, 0, I32, Ro, Tx, 0);
    od.insert(obj::TORQUE_ACTUAL, 0, I16, Ro, Tx, 0);
    od.insert(obj::TARGET_POSITION, 0, I32, Rw, Rx, 0);
    od.insert(obj::HOME_OFFSET, 0, I32, Rw, No, 0);
    od.insert(obj::SOFTWARE_POSITION_LIMITS, 0, U8, Ro, No, 2);
    od.insert(
        obj::SOFTWARE_POSITION_LIMITS,
        1,
        I32,
        Rw,
        No,
        i64::from(min),
    );
    od.insert(
        obj::SOFTWARE_POSITION_LIMITS,
        2,
        I32,
        Rw,
        No,
        i64::from(max),
    );
    od.insert(obj::PROFILE_VELOCITY, 0, U32, Rw, Rx, (vmax / 2.0) as i64);
    od.insert(
        obj::PROFILE_ACCELERATION,
        0,
        U32,
        Rw,
        No,
        (amax / 2.0) as i64,
    );
    od.insert(
        obj::HOMING_METHOD,
        0,
        I8,
        Rw,
        No,
        i64::from(cfg.axis.homing_method.0),
    );
    od.insert(obj::HOMING_SPEEDS, 0, U8, Ro, No, 2);
    od.insert(obj::HOMING_SPEEDS, 1, U32, Rw, No, (vmax / 4.0) as i64);
    od.insert(obj::HOMING_SPEEDS, 2, U32, Rw, No, (vmax / 20.0) as i64);
    od.insert(obj::INTERPOLATION_TIME_PERIOD, 0, U8, Ro, No, 2);
    od.insert(obj::INTERPOLATION_TIME_PERIOD, 1, U8, Rw, No, 2);
    od.insert(obj::INTERPOLATION_TIME_PERIOD, 2, I8, Rw, No, -3);
    od.insert(obj::FOLLOWING_ERROR_ACTUAL, 0, I32, Ro, Tx, 0);
    od.insert(
        obj::SUPPORTED_DRIVE_MODES,
        0,
        U32,
        Ro,
        No,
        i64::from(ModeOfOperation::supported_mask(&SUPPORTED)),
    );
    od
}

/// Bytes of the object a mapping entry maps.
fn entry_bytes(e: MappingEntry) -> usize {
    e.bits() as usize / 8
}

impl Drive {
    // ----- time -----

    fn begin(&mut self, now: Instant) {
        let now = now.max(self.now);
        self.now = now;
        if !self.booted {
            self.boot(now);
        }
        self.scheduled_faults(now);
        let step = self.cfg.step;
        while self.physics_at + step <= now {
            self.physics_at += step;
            self.physics(step.as_secs_f64());
        }
        self.refresh_status();
    }

    fn finish(&mut self, now: Instant, out: &mut Vec<Frame>) {
        if self.booted && !self.heartbeat_stopped {
            if let Some(hb) = self.heartbeat.poll(now, self.nmt) {
                self.pending.push((hb, false));
            }
        }
        self.event_tpdos(now);
        self.check_consumers(now);
        while self.delayed.front().is_some_and(|(due, _)| *due <= now) {
            if let Some((_, f)) = self.delayed.pop_front() {
                out.push(f);
            }
        }
        let delay = self.cfg.faults.response_delay;
        for i in 0..self.pending.len() {
            let (f, delayable) = self.pending[i];
            if self.muted || self.lose_frame() {
                continue;
            }
            if delayable && !delay.is_zero() {
                self.delayed.push_back((now + delay, f));
            } else {
                out.push(f);
            }
        }
        self.pending.clear();
    }

    fn lose_frame(&mut self) -> bool {
        let rate = self.cfg.faults.drop_rate;
        if rate <= 0.0 {
            return false;
        }
        self.rng = splitmix(self.rng);
        ((self.rng >> 11) as f64 / (1u64 << 53) as f64) < rate
    }

    fn scheduled_faults(&mut self, now: Instant) {
        let elapsed = now.saturating_duration_since(self.epoch);
        let f = self.cfg.faults;
        if let Some((at, code)) = f.drive_fault_at {
            if !self.drive_fault_fired && elapsed >= at {
                self.drive_fault_fired = true;
                self.raise_fault(code);
            }
        }
        if f.heartbeat_stop_at.is_some_and(|at| elapsed >= at) {
            self.heartbeat_stopped = true;
        }
        if f.mute_at.is_some_and(|at| elapsed >= at) && !self.muted {
            self.muted = true;
            self.delayed.clear();
        }
    }

    // ----- NMT -----

    fn boot(&mut self, now: Instant) {
        self.booted = true;
        self.pending.push((nmt::bootup_frame(self.id), false));
        self.nmt = NmtState::PreOperational;
        let period = self.od.get(obj::PRODUCER_HEARTBEAT, 0).unwrap_or(0) as u64;
        self.heartbeat = HeartbeatProducer::new(self.id, Duration::from_millis(period));
        self.heartbeat.restart(now);
        self.dsm.self_test_done();
        self.refresh_status();
    }

    fn nmt_command(&mut self, command: NmtCommand) {
        match command {
            NmtCommand::ResetNode | NmtCommand::ResetCommunication => {
                let fresh = build_od(&self.cfg);
                if command == NmtCommand::ResetNode {
                    self.od = fresh;
                    // The application restarts: power stage off, errors cleared, no mode.
                    self.dsm = DeviceStateMachine::new();
                    self.mode = ModeOfOperation::None;
                    self.homing = Homing::Idle;
                    self.profile.active = false;
                    self.following_error_since = None;
                    self.software_limit_hit = false;
                    self.controlword = 0;
                } else {
                    // Only the communication profile area (0x1000-0x1FFF) returns to defaults.
                    let mut od = fresh;
                    od.copy_area_from(&self.od, 0x2000..=0xFFFF);
                    self.od = od;
                }
                self.rpdo_pending = [None; PDOS];
                self.tpdo_last = [None; PDOS];
                self.consumers.iter_mut().for_each(|c| {
                    *c = Consumer {
                        node: 0,
                        time_ms: 0,
                        last_seen: None,
                        lost: false,
                    }
                });
                self.sdo_reset = true;
                self.booted = false;
                self.boot(self.now);
            }
            other => {
                let next = self.nmt.after(other);
                if self.nmt == NmtState::Operational
                    && next != NmtState::Operational
                    && self.dsm.is_enabled()
                {
                    // Losing the PDO link while the motor is powered is a communication fault.
                    self.raise_fault(emcy::code::COMMUNICATION);
                }
                self.nmt = next;
            }
        }
    }

    // ----- frames -----

    fn dispatch(&mut self, frame: &Frame) {
        let id = frame.id();
        if id == cob::NMT {
            if let Ok(req) = NmtRequest::decode(frame) {
                if req.applies_to(self.id) {
                    self.nmt_command(req.command);
                }
            }
            return;
        }
        if id == cob::SYNC && frame.len() <= 1 {
            if self.nmt == NmtState::Operational {
                self.sync();
            }
            return;
        }
        if (cob::HEARTBEAT + 1..=cob::HEARTBEAT + 127).contains(&id) && frame.len() == 1 {
            self.heartbeat_seen((id - cob::HEARTBEAT) as u8);
            return;
        }
        if self.nmt != NmtState::Operational {
            return;
        }
        for n in 0..PDOS {
            let cob_id = self
                .od
                .get(obj::RPDO_COMM + n as u16, pdo_comm::COB_ID)
                .unwrap_or(0) as u32;
            if cob_id & pdo::COB_ID_INVALID == 0 && (cob_id & 0x7FF) as u16 == id {
                let kind = self
                    .od
                    .get(obj::RPDO_COMM + n as u16, pdo_comm::TRANSMISSION_TYPE)
                    .unwrap_or(255);
                if kind <= 240 {
                    self.rpdo_pending[n] = Some(*frame);
                } else {
                    self.apply_rpdo(n, frame);
                }
            }
        }
    }

    fn emit_emcy(&mut self, e: Emcy) {
        if matches!(self.nmt, NmtState::PreOperational | NmtState::Operational) {
            self.pending.push((e.encode(self.id), false));
        }
    }

    fn sync(&mut self) {
        for n in 0..PDOS {
            if let Some(f) = self.rpdo_pending[n].take() {
                self.apply_rpdo(n, &f);
            }
        }
        if self.dsm.state() == State::OperationEnabled
            && self.mode == ModeOfOperation::CyclicSyncPosition
        {
            let target = self.od.get(obj::TARGET_POSITION, 0).unwrap_or(0) as f64;
            if self.outside_limits(target) {
                self.software_limit_hit = true;
                self.raise_fault(emcy::code::SOFTWARE_POSITION_LIMIT);
            } else {
                self.csp_from = self.csp_reference(self.now).0;
                self.csp_target = target;
                self.csp_latched_at = self.now;
            }
        }
        self.refresh_status();
        self.sync_count = self.sync_count.wrapping_add(1);
        for n in 0..PDOS {
            let kind = self
                .od
                .get(obj::TPDO_COMM + n as u16, pdo_comm::TRANSMISSION_TYPE)
                .unwrap_or(255) as u32;
            let due = match kind {
                1..=240 => self.sync_count.is_multiple_of(kind),
                0 => true,
                _ => false,
            };
            if !due {
                continue;
            }
            if let Some(f) = self.pack_tpdo(n) {
                if kind == 0 && self.tpdo_last[n] == Some(f) {
                    continue;
                }
                self.tpdo_last[n] = Some(f);
                self.pending.push((f, true));
            }
        }
    }

    fn event_tpdos(&mut self, now: Instant) {
        if self.nmt != NmtState::Operational {
            return;
        }
        for n in 0..PDOS {
            let kind = self
                .od
                .get(obj::TPDO_COMM + n as u16, pdo_comm::TRANSMISSION_TYPE)
                .unwrap_or(0);
            if kind != 254 && kind != 255 {
                continue;
            }
            let Some(f) = self.pack_tpdo(n) else { continue };
            let inhibit = Duration::from_micros(
                100 * self
                    .od
                    .get(obj::TPDO_COMM + n as u16, pdo_comm::INHIBIT_TIME)
                    .unwrap_or(0) as u64,
            )
            .max(MIN_EVENT_SPACING);
            let timer = Duration::from_millis(
                self.od
                    .get(obj::TPDO_COMM + n as u16, pdo_comm::EVENT_TIMER)
                    .unwrap_or(0) as u64,
            );
            let since = self.tpdo_sent_at[n].map(|t| now.saturating_duration_since(t));
            let changed = self.tpdo_last[n] != Some(f);
            let send = match since {
                None => true,
                Some(s) => (changed && s >= inhibit) || (!timer.is_zero() && s >= timer),
            };
            if send {
                self.tpdo_last[n] = Some(f);
                self.tpdo_sent_at[n] = Some(now);
                self.pending.push((f, true));
            }
        }
    }

    /// The mapping held by mapping parameter object `map` (0x1600.. or 0x1A00..); `None` when
    /// it is not one `canopen::pdo` accepts (writes are validated, so it always is).
    fn mapping(&self, map: u16) -> Option<PdoMapping> {
        let count = self.od.get(map, 0).ok()? as usize;
        if count > pdo::MAX_ENTRIES {
            return None;
        }
        let mut entries = [MappingEntry::default(); pdo::MAX_ENTRIES];
        for (sub, e) in (1..).zip(entries[..count].iter_mut()) {
            *e = MappingEntry(self.od.get(map, sub).ok()? as u32);
        }
        PdoMapping::new(&entries[..count]).ok()
    }

    /// The TPDO frame of channel `n` from the current object values, packed by
    /// `canopen::pdo` (the master decodes with the same code); `None` when invalid.
    fn pack_tpdo(&self, n: usize) -> Option<Frame> {
        let cob_id = self
            .od
            .get(obj::TPDO_COMM + n as u16, pdo_comm::COB_ID)
            .ok()? as u32;
        if cob_id & pdo::COB_ID_INVALID != 0 {
            return None;
        }
        let mapping = self.mapping(obj::TPDO_MAP + n as u16)?;
        let mut values = [0u64; pdo::MAX_ENTRIES];
        for (e, value) in mapping.entries().iter().zip(values.iter_mut()) {
            let mut bytes = [0u8; 8];
            self.od
                .read_into(e.index(), e.sub(), &mut bytes[..entry_bytes(*e)])
                .ok()?;
            *value = u64::from_le_bytes(bytes);
        }
        mapping
            .encode(cob_id as u16, &values[..mapping.entries().len()])
            .ok()
    }

    /// Stores the objects an RPDO of channel `n` carries, unpacked by `canopen::pdo`. A frame
    /// shorter than the mapping is dropped with EMCY 0x8210; bytes past the mapping are ignored.
    fn apply_rpdo(&mut self, n: usize, frame: &Frame) {
        let Some(mapping) = self.mapping(obj::RPDO_MAP + n as u16) else {
            return;
        };
        let mapped = frame
            .data()
            .get(..mapping.byte_len())
            .and_then(|data| Frame::new(frame.id(), data));
        let mut values = [0u64; pdo::MAX_ENTRIES];
        let Some(count) = mapped.and_then(|f| mapping.decode(&f, &mut values).ok()) else {
            self.emit_emcy(Emcy::new(
                emcy::code::PDO_LENGTH_ERROR,
                emcy::register::GENERIC | emcy::register::COMMUNICATION,
            ));
            return;
        };
        for (e, value) in mapping.entries().iter().zip(&values[..count]) {
            let bytes = value.to_le_bytes();
            let chunk = &bytes[..entry_bytes(*e)];
            let (index, sub) = (e.index(), e.sub());
            if index == obj::MODES_OF_OPERATION && !mode_acceptable(chunk[0] as i8) {
                continue;
            }
            if self.od.store(index, sub, chunk).is_ok() {
                self.after_write(index, sub);
            }
        }
    }

    // ----- heartbeat consumer -----

    fn heartbeat_seen(&mut self, node: u8) {
        let now = self.now;
        for c in self.consumers.iter_mut() {
            if c.node == node && c.time_ms != 0 {
                c.last_seen = Some(now);
                c.lost = false;
            }
        }
    }

    fn reload_consumers(&mut self) {
        for (i, c) in self.consumers.iter_mut().enumerate() {
            let entry = self
                .od
                .get(obj::CONSUMER_HEARTBEAT, i as u8 + 1)
                .unwrap_or(0) as u32;
            let (node, time_ms) = nmt::decode_consumer_heartbeat_entry(entry);
            *c = Consumer {
                node,
                time_ms,
                last_seen: None,
                lost: false,
            };
        }
    }

    fn check_consumers(&mut self, now: Instant) {
        if self.nmt == NmtState::Stopped {
            return;
        }
        let mut lost = false;
        for c in self.consumers.iter_mut() {
            // Monitoring starts with the first heartbeat seen from the producer.
            if let Some(seen) = c.last_seen {
                if c.node != 0
                    && c.time_ms != 0
                    && !c.lost
                    && now.saturating_duration_since(seen)
                        > Duration::from_millis(u64::from(c.time_ms))
                {
                    c.lost = true;
                    lost = true;
                }
            }
        }
        if lost {
            if self.dsm.is_enabled() {
                self.raise_fault(emcy::code::HEARTBEAT_ERROR);
            } else {
                self.emit_emcy(Emcy::new(
                    emcy::code::HEARTBEAT_ERROR,
                    register_for(emcy::code::HEARTBEAT_ERROR),
                ));
            }
        }
    }

    // ----- writes -----

    /// The semantic rules of this drive on top of the dictionary's structural checks.
    fn validate_write(&self, index: u16, sub: u8, data: &[u8]) -> Result<(), OdError> {
        self.od.check_write(index, sub, data)?;
        let mut raw = [0u8; 4];
        raw[..data.len().min(4)].copy_from_slice(&data[..data.len().min(4)]);
        let value = u32::from_le_bytes(raw);
        let out_of_range = OdError::OutOfRange { index, sub };
        let device_state = OdError::DeviceState { index, sub };
        match index {
            obj::MODES_OF_OPERATION if !mode_acceptable(value as u8 as i8) => {
                return Err(out_of_range)
            }
            i if (obj::RPDO_COMM..obj::RPDO_COMM + 4).contains(&i)
                || (obj::TPDO_COMM..obj::TPDO_COMM + 4).contains(&i) =>
            {
                let current = self.od.get(index, pdo_comm::COB_ID).unwrap_or(0) as u32;
                match sub {
                    1 => {
                        let extended = value & (1 << 29) != 0;
                        let was_valid = current & pdo::COB_ID_INVALID == 0;
                        let stays_valid = value & pdo::COB_ID_INVALID == 0;
                        if extended || (was_valid && stays_valid && (value ^ current) & 0x7FF != 0)
                        {
                            return Err(out_of_range);
                        }
                    }
                    2 if !(value <= 240 || value == 254 || value == 255) => {
                        return Err(out_of_range);
                    }
                    _ => {}
                }
            }
            i if (obj::RPDO_MAP..obj::RPDO_MAP + 4).contains(&i)
                || (obj::TPDO_MAP..obj::TPDO_MAP + 4).contains(&i) =>
            {
                let (comm, dir) = if i < obj::TPDO_MAP {
                    (obj::RPDO_COMM + (i - obj::RPDO_MAP), Mappable::Rx)
                } else {
                    (obj::TPDO_COMM + (i - obj::TPDO_MAP), Mappable::Tx)
                };
                let cob_id = self.od.get(comm, pdo_comm::COB_ID).unwrap_or(0) as u32;
                if cob_id & pdo::COB_ID_INVALID == 0 {
                    return Err(device_state);
                }
                if sub == 0 {
                    if value > 8 {
                        return Err(out_of_range);
                    }
                    let mut bits = 0;
                    for s in 1..=value as u8 {
                        let entry = self.od.get(index, s).unwrap_or(0) as u32;
                        self.check_mapping_entry(index, s, entry, dir)?;
                        bits += entry & 0xFF;
                    }
                    if bits > 64 {
                        return Err(OdError::MappingTooLong { index });
                    }
                } else {
                    if self.od.get(index, 0).unwrap_or(0) != 0 {
                        return Err(device_state);
                    }
                    if value != 0 {
                        self.check_mapping_entry(index, sub, value, dir)?;
                    }
                }
            }
            _ => {}
        }
        Ok(())
    }

    fn check_mapping_entry(
        &self,
        index: u16,
        sub: u8,
        entry: u32,
        dir: Mappable,
    ) -> Result<(), OdError> {
        let e = MappingEntry(entry);
        let (oi, os, bytes) = (e.index(), e.sub(), entry_bytes(e));
        let not_mappable = OdError::NotMappable { index, sub };
        if entry & 0x7 != 0 {
            return Err(not_mappable);
        }
        let ty = self.od.data_type(oi, os)?;
        if self.od.mappable(oi, os)? != dir || ty.size() != Some(bytes) {
            return Err(not_mappable);
        }
        Ok(())
    }

    /// Side effects of a value having been stored (by SDO or RPDO).
    fn after_write(&mut self, index: u16, sub: u8) {
        match index {
            obj::CONTROLWORD => {
                let cw = self.od.get(index, 0).unwrap_or(0) as u16;
                self.apply_controlword(cw);
            }
            obj::MODES_OF_OPERATION => {
                let code = self.od.get(index, 0).unwrap_or(0) as i8;
                if let Ok(mode) = ModeOfOperation::from_code(code) {
                    self.set_mode(mode);
                }
            }
            obj::PRODUCER_HEARTBEAT => {
                let ms = self.od.get(index, 0).unwrap_or(0) as u64;
                self.heartbeat
                    .set_period(Duration::from_millis(ms), self.now);
            }
            obj::CONSUMER_HEARTBEAT => self.reload_consumers(),
            i if (obj::TPDO_COMM..obj::TPDO_COMM + 4).contains(&i) && sub == 1 => {
                let n = (i - obj::TPDO_COMM) as usize;
                self.tpdo_last[n] = None;
                self.tpdo_sent_at[n] = None;
            }
            _ => {}
        }
        self.refresh_status();
    }

    // ----- CiA 402 -----

    fn apply_controlword(&mut self, cw: u16) {
        let previous = self.controlword;
        self.controlword = cw;
        let before = self.dsm.state();
        if let Some(after) = self.dsm.on_controlword(cw) {
            self.state_changed(before, after);
        }
        let rising_bit4 = cw & Controlword::OMS4 != 0 && previous & Controlword::OMS4 == 0;
        if self.dsm.state() == State::OperationEnabled {
            match self.mode {
                ModeOfOperation::Homing => {
                    if rising_bit4 {
                        self.start_homing();
                    } else if cw & Controlword::OMS4 == 0 && self.homing == Homing::Running {
                        // Clearing bit 4 interrupts homing.
                        self.homing = Homing::Idle;
                    }
                }
                ModeOfOperation::ProfilePosition => {
                    if rising_bit4 {
                        self.new_setpoint(cw);
                    }
                    if cw & Controlword::OMS4 == 0 {
                        self.profile.acknowledged = false;
                    }
                }
                _ => {}
            }
        }
    }

    fn state_changed(&mut self, before: State, after: State) {
        if after == State::OperationEnabled && before != State::QuickStopActive {
            // Enabling holds the current position: no jump toward a stale target.
            let here = self.motion.actual;
            self.motion.demand = here;
            self.motion.demand_velocity = 0.0;
            self.csp_target = here;
            self.csp_from = here;
            self.profile.target = here;
            self.profile.active = false;
            let _ = self.od.set(obj::TARGET_POSITION, 0, here.round() as i64);
            self.following_error_since = None;
        }
        if before == State::Fault && after == State::SwitchOnDisabled {
            let _ = self.od.set(obj::ERROR_CODE, 0, 0);
            let _ = self.od.set(obj::ERROR_REGISTER, 0, 0);
            self.following_error_since = None;
            self.software_limit_hit = false;
            self.emit_emcy(Emcy::reset());
        }
    }

    fn raise_fault(&mut self, code: u16) {
        if self.dsm.fault() {
            let register = register_for(code);
            let _ = self.od.set(obj::ERROR_CODE, 0, i64::from(code));
            let _ = self.od.set(obj::ERROR_REGISTER, 0, i64::from(register));
            self.homing = Homing::Idle;
            self.profile.active = false;
            self.emit_emcy(Emcy::new(code, register));
            self.refresh_status();
        }
    }

    fn set_mode(&mut self, mode: ModeOfOperation) {
        let _ = self
            .od
            .set(obj::MODES_OF_OPERATION_DISPLAY, 0, i64::from(mode.code()));
        if mode == self.mode {
            return;
        }
        self.mode = mode;
        self.homing = Homing::Idle;
        self.profile.active = false;
        self.profile.target = self.motion.demand;
        self.csp_target = self.motion.demand;
        self.csp_from = self.motion.demand;
        self.following_error_since = None;
    }

    fn start_homing(&mut self) {
        let method = HomingMethod(self.od.get(obj::HOMING_METHOD, 0).unwrap_or(0) as i8);
        match method.kind() {
            HomingKind::CurrentPosition => self.homing_done(),
            HomingKind::SwitchSearch { .. } => self.homing = Homing::Running,
            HomingKind::Other => self.homing = Homing::Error,
        }
    }

    /// Home found: the current position becomes the home offset (0x607C).
    fn homing_done(&mut self) {
        let offset = self.od.get(obj::HOME_OFFSET, 0).unwrap_or(0) as f64;
        let shift = offset - self.motion.actual;
        self.motion.set_position(offset);
        self.home_switch += shift;
        self.csp_target = offset;
        self.csp_from = offset;
        self.profile.target = offset;
        let _ = self.od.set(obj::TARGET_POSITION, 0, offset.round() as i64);
        self.homing = Homing::Attained;
    }

    fn new_setpoint(&mut self, cw: u16) {
        let target = self.od.get(obj::TARGET_POSITION, 0).unwrap_or(0) as f64;
        let target = if cw & Controlword::OMS6 != 0 {
            self.profile.target + target
        } else {
            target
        };
        // Profile position clamps to the software limits instead of faulting.
        let (min, max, active) = self.limits();
        self.software_limit_hit = active && (target < min || target > max);
        self.profile.target = if active {
            target.clamp(min, max)
        } else {
            target
        };
        self.profile.active = true;
        self.profile.acknowledged = true;
    }

    /// The interpolation period (0x60C2: value times ten to the power), at least 100 µs.
    fn interpolation_period(&self) -> f64 {
        let value = self.od.get(obj::INTERPOLATION_TIME_PERIOD, 1).unwrap_or(2) as f64;
        let power = self.od.get(obj::INTERPOLATION_TIME_PERIOD, 2).unwrap_or(-3) as i32;
        (value * 10f64.powi(power)).max(1e-4)
    }

    /// CSP reference position and velocity at `t`.
    fn csp_reference(&self, t: Instant) -> (f64, f64) {
        let period = self.interpolation_period();
        let elapsed = t
            .saturating_duration_since(self.csp_latched_at)
            .as_secs_f64();
        if elapsed >= period {
            (self.csp_target, 0.0)
        } else {
            let v = (self.csp_target - self.csp_from) / period;
            (self.csp_from + v * elapsed, v)
        }
    }

    fn limits(&self) -> (f64, f64, bool) {
        let min = self.od.get(obj::SOFTWARE_POSITION_LIMITS, 1).unwrap_or(0) as f64;
        let max = self.od.get(obj::SOFTWARE_POSITION_LIMITS, 2).unwrap_or(0) as f64;
        (min, max, min < max)
    }

    fn outside_limits(&self, position: f64) -> bool {
        let (min, max, active) = self.limits();
        active && (position < min || position > max)
    }

    // ----- motion -----

    fn physics(&mut self, dt: f64) {
        let (vmax, amax) = self.cfg.axis.count_rate_limits();
        let state = self.dsm.state();
        let halt = self.controlword & Controlword::HALT != 0;
        let (mut v, mut a) = (vmax, amax);
        let goal = match state {
            State::OperationEnabled => match self.mode {
                ModeOfOperation::CyclicSyncPosition => {
                    let (position, velocity) = self.csp_reference(self.physics_at);
                    Goal::Track { position, velocity }
                }
                ModeOfOperation::ProfilePosition => {
                    v = (self.od.get(obj::PROFILE_VELOCITY, 0).unwrap_or(0) as f64).min(vmax);
                    a = (self.od.get(obj::PROFILE_ACCELERATION, 0).unwrap_or(0) as f64).min(amax);
                    if halt {
                        Goal::Stop
                    } else {
                        Goal::Track {
                            position: self.profile.target,
                            velocity: 0.0,
                        }
                    }
                }
                ModeOfOperation::Homing if self.homing == Homing::Running && !halt => {
                    v = (self.od.get(obj::HOMING_SPEEDS, 1).unwrap_or(0) as f64).min(vmax);
                    Goal::Track {
                        position: self.home_switch,
                        velocity: 0.0,
                    }
                }
                _ => Goal::Stop,
            },
            State::QuickStopActive | State::FaultReactionActive => Goal::Stop,
            _ => Goal::Off,
        };
        self.motion.max_velocity = v.max(1.0);
        self.motion.max_acceleration = if matches!(goal, Goal::Stop) {
            amax
        } else {
            a.max(1.0)
        };
        self.motion.step(dt, goal);

        match state {
            State::QuickStopActive if self.motion.at_rest() => self.dsm.quick_stop_done(),
            State::FaultReactionActive if self.motion.at_rest() => self.dsm.fault_reaction_done(),
            _ => {}
        }
        if self.homing == Homing::Running
            && self.motion.demand == self.home_switch
            && self.motion.at_rest()
        {
            self.homing_done();
        }

        // Following error against the reference the drive is asked to follow.
        let reference = match self.mode {
            ModeOfOperation::CyclicSyncPosition => self.csp_reference(self.physics_at).0,
            _ => self.motion.demand,
        };
        self.following_error = if state == State::OperationEnabled {
            reference - self.motion.actual
        } else {
            0.0
        };
        let window = self.od.get(obj::FOLLOWING_ERROR_WINDOW, 0).unwrap_or(0) as u32;
        let monitored = state == State::OperationEnabled
            && matches!(
                self.mode,
                ModeOfOperation::CyclicSyncPosition | ModeOfOperation::ProfilePosition
            )
            && window != u32::MAX;
        if monitored && self.following_error.abs() > f64::from(window) {
            let since = *self.following_error_since.get_or_insert(self.physics_at);
            let timeout = Duration::from_millis(
                self.od.get(obj::FOLLOWING_ERROR_TIMEOUT, 0).unwrap_or(0) as u64,
            );
            if self.physics_at.saturating_duration_since(since) >= timeout {
                self.raise_fault(emcy::code::FOLLOWING_ERROR);
            }
        } else {
            self.following_error_since = None;
        }
        if state == State::OperationEnabled
            && self.mode != ModeOfOperation::Homing
            && self.outside_limits(self.motion.actual.round())
        {
            self.software_limit_hit = true;
            self.raise_fault(emcy::code::SOFTWARE_POSITION_LIMIT);
        }
    }

    fn refresh_status(&mut self) {
        let state = self.dsm.state();
        let mut sw = state.statusword_bits() | Statusword::REMOTE;
        if state == State::OperationEnabled {
            let halted = self.controlword & Controlword::HALT != 0 && self.motion.at_rest();
            match self.mode {
                ModeOfOperation::CyclicSyncPosition => {
                    sw |= Statusword::OMS12;
                    if self.following_error_since.is_some() {
                        sw |= Statusword::OMS13;
                    }
                }
                ModeOfOperation::ProfilePosition => {
                    if self.profile.acknowledged {
                        sw |= Statusword::OMS12;
                    }
                    let arrived =
                        self.motion.demand == self.profile.target && self.motion.at_rest();
                    if arrived || halted {
                        sw |= Statusword::TARGET_REACHED;
                    }
                    if self.following_error_since.is_some() {
                        sw |= Statusword::OMS13;
                    }
                }
                ModeOfOperation::Homing => match self.homing {
                    Homing::Attained => sw |= Statusword::OMS12 | Statusword::TARGET_REACHED,
                    Homing::Error => sw |= Statusword::OMS13,
                    Homing::Idle => sw |= Statusword::TARGET_REACHED,
                    Homing::Running => {}
                },
                _ => {}
            }
        }
        if self.software_limit_hit {
            sw |= Statusword::INTERNAL_LIMIT;
        }
        // Torque (per mille of rated): an inertia-only load, full acceleration = rated torque.
        let m = &self.motion;
        let (_, amax) = self.cfg.axis.count_rate_limits();
        let torque = if state == State::OperationEnabled || self.dsm.is_enabled() {
            (1000.0 * m.demand_acceleration / amax).clamp(-1000.0, 1000.0)
        } else {
            0.0
        };
        let _ = self.od.set(obj::STATUSWORD, 0, i64::from(sw));
        let _ = self
            .od
            .set(obj::POSITION_ACTUAL, 0, m.actual.round() as i64);
        let _ = self
            .od
            .set(obj::VELOCITY_ACTUAL, 0, m.actual_velocity.round() as i64);
        let _ = self.od.set(
            obj::FOLLOWING_ERROR_ACTUAL,
            0,
            self.following_error.round() as i64,
        );
        let _ = self.od.set(obj::TORQUE_ACTUAL, 0, torque.round() as i64);
    }
}

fn mode_acceptable(code: i8) -> bool {
    match ModeOfOperation::from_code(code) {
        Ok(ModeOfOperation::None) => true,
        Ok(m) => SUPPORTED.contains(&m),
        Err(_) => false,
    }
}

impl sdo::ObjectDictionary for Drive {
    fn read(&mut self, index: u16, sub: u8, out: &mut [u8]) -> Result<usize, AbortCode> {
        let bytes = self
            .od
            .read(index, sub)
            .map_err(|e| AbortCode(e.abort_code()))?;
        if bytes.len() > out.len() {
            return Err(AbortCode::OUT_OF_MEMORY);
        }
        out[..bytes.len()].copy_from_slice(bytes);
        Ok(bytes.len())
    }

    fn write(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), AbortCode> {
        self.validate_write(index, sub, data)
            .map_err(|e| AbortCode(e.abort_code()))?;
        self.od
            .store(index, sub, data)
            .map_err(|e| AbortCode(e.abort_code()))?;
        self.after_write(index, sub);
        Ok(())
    }
}
