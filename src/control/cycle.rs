//! One control cycle, and the state it carries from cycle to cycle.
//!
//! Each cycle (canopen.md's CSP cycle): read the drives' TPDOs, compute the measured tip pose
//! (forward kinematics of the measured joints), take the operator's commands, run the active
//! mode, check the safe set, send one RPDO per drive and SYNC, record the state. A fault found
//! while reading quick-stops every drive in the same cycle's RPDOs.
//!
//! Nothing here allocates, locks (other than what the bus backend does) or does I/O other than
//! the CAN bus: commands, acknowledgements, status and records cross through `rtrb` rings.

// Joint arrays in loop order read best as index loops over 0..2n.
#![allow(clippy::needless_range_loop)]

use std::time::Instant;

use nalgebra::{Isometry3, UnitQuaternion, Vector3};

use super::command::{
    DriveView, EndReason, Envelope, FaultCause, JogVelocity, LoopAck, LoopCommand, LoopRefusal,
    LoopStatus, MotionEnd, SettleMiss, MAX_DRIVES,
};
use super::config::ControlConfig;
use super::fault_rules::{self, DriveCondition, Observation, PowerState};
use super::joint_move::JointTrajectory;
use super::rt::{DurationHistogram, Tick};
use super::safety::Safety;
use super::tip_path::{JointRateLimits, TipMotion, TipMotionError, TipMotionLimits, MAX_JOINTS};
use super::vocabulary::{Mode, MotionKind, MotionOutcome};
use crate::cia402::{AxisConfig, State};
use crate::drives::{DriveEvent, DriveNetwork, DrivesError};
use crate::kinematics::{
    ForwardSolution, IkOptions, IkTarget, Joints, Model, PathOptions, MAX_TUBES,
};
use crate::record::{self, LogLevel, LoopEvent, LoopRecorder, StateRecord};

/// The loop's ends of the rings to the async side.
pub struct LoopRings {
    pub commands: rtrb::Consumer<Envelope>,
    pub acks: rtrb::Producer<LoopAck>,
    pub status: rtrb::Producer<LoopStatus>,
    /// Finished joint plans go back to be freed off the loop.
    pub retired: rtrb::Producer<Box<JointTrajectory>>,
}

/// Both ends of every ring between the loop and the async side: commands (64), acks (64),
/// status (1024 cycles, 2 s at 500 Hz: the async side only needs the latest), retired plans (64).
pub fn ring_pair() -> (LoopRings, super::handle::HandleRings) {
    let (commands_tx, commands_rx) = rtrb::RingBuffer::<Envelope>::new(64);
    let (acks_tx, acks_rx) = rtrb::RingBuffer::new(64);
    let (status_tx, status_rx) = rtrb::RingBuffer::new(1024);
    let (retired_tx, retired_rx) = rtrb::RingBuffer::new(64);
    (
        LoopRings {
            commands: commands_rx,
            acks: acks_tx,
            status: status_tx,
            retired: retired_tx,
        },
        super::handle::HandleRings {
            commands: commands_tx,
            acks: acks_rx,
            status: status_rx,
            retired: retired_rx,
        },
    )
}

/// Most commands taken per cycle (the rest wait for the next cycle).
const COMMANDS_PER_CYCLE: usize = 8;

/// Where the drives are in their life, as the loop drives them.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Power {
    Disabled,
    /// Driving every drive to operation enabled; a fault when not done by the deadline.
    Enabling {
        deadline_ns: u64,
    },
    Enabled,
    Fault,
}

/// The motion in progress.
// Boxing the large variant would allocate on the loop when a move starts; the enum lives in
// one place, so its size costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
enum Motion {
    None,
    Tip {
        id: u64,
        motion: TipMotion,
        goal: (Vector3<f64>, UnitQuaternion<f64>),
        /// Set when the path has ended: the measured tip must arrive by then.
        settle_deadline_ns: Option<u64>,
        /// Why it is braking, once `stop` or the deadman asked it to.
        brake_reason: Option<EndReason>,
    },
    Joints {
        id: u64,
        kind: MotionKind,
        plan: Box<JointTrajectory>,
        start_ns: u64,
        settle_deadline_ns: Option<u64>,
    },
    Jog {
        id: u64,
        velocity: JogVelocity,
        deadline_ns: u64,
    },
    /// A joint-space ramp to rest along the current velocity (phase-synchronised, so a joint
    /// move stays on its line), then hold (or disable).
    Brake {
        id: u64,
        kind: MotionKind,
        from: Joints,
        velocity: [f64; MAX_JOINTS],
        start_ns: u64,
        duration_s: f64,
        reason: EndReason,
        then_disable: bool,
    },
}

impl Motion {
    fn kind(&self) -> Option<MotionKind> {
        match self {
            Motion::None => None,
            Motion::Tip { .. } => Some(MotionKind::MoveTip),
            Motion::Joints { kind, .. } | Motion::Brake { kind, .. } => Some(*kind),
            Motion::Jog { .. } => Some(MotionKind::Jog),
        }
    }
}

/// Everything the loop needs, built before it starts.
pub struct CycleSetup {
    pub model: Model,
    pub safety: Safety,
    /// Stages in loop order: extensions of tubes 1..n, then rotations.
    pub axes: Vec<AxisConfig>,
    pub control: ControlConfig,
    pub network: DriveNetwork,
    pub rings: LoopRings,
    pub recorder: Option<LoopRecorder>,
}

/// One wake-up that skipped periods.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stall {
    /// The cycle that ran after it.
    pub cycle: u64,
    /// From the deadline missed to the wake-up, ns.
    pub lateness_ns: u64,
    /// Periods without a cycle (and so without a SYNC).
    pub periods: u64,
}

/// Timing of the cycles so far.
#[derive(Debug, Clone)]
pub struct CycleTiming {
    /// Wake-up lateness from the deadline each cycle was due at (stalls counted in full).
    pub lateness: DurationHistogram,
    pub compute: DurationHistogram,
    pub ik: DurationHistogram,
    /// Wake-ups that skipped periods (stalls).
    pub overruns: u64,
    /// Periods skipped over all stalls.
    pub skipped_cycles: u64,
    /// The longest stall, if any.
    pub worst_stall: Option<Stall>,
    pub cycles: u64,
}

/// The controller's state between cycles.
pub struct ControlCycle {
    model: Model,
    safety: Safety,
    axes: Vec<AxisConfig>,
    control: ControlConfig,
    network: DriveNetwork,
    rings: LoopRings,
    recorder: Option<LoopRecorder>,
    rates: JointRateLimits,
    ik_options: IkOptions,
    period_s: f64,
    n: usize,

    power: Power,
    motion: Motion,
    homed: bool,
    fault: Option<FaultCause>,
    last_motion: Option<MotionEnd>,

    measured: Joints,
    measured_theta: [f64; MAX_TUBES],
    /// The joints `measured_theta` belongs to (the start of the next cycle's continuation).
    measured_walked_from: Joints,
    measured_solution: Option<ForwardSolution>,
    /// Whether every drive has sent feedback since start (before that, measured is a guess).
    feedback_complete: bool,
    commanded: Joints,
    commanded_theta: [f64; MAX_TUBES],
    commanded_tip: Isometry3<f64>,
    commanded_velocity: [f64; MAX_JOINTS],
    target_tip: Option<(Vector3<f64>, UnitQuaternion<f64>)>,
    ik_iterations: u32,
    ik_residual: f64,

    consecutive_overruns: u32,
    start_ns: u64,
    wall_offset_ns: u64,
    timing: CycleTiming,
    cycle: u64,
    leaked_plans: u64,
}

fn wall_clock_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

impl ControlCycle {
    /// Builds the loop state; `home` is the configuration `home` moves to. The commanded joints
    /// start at the measured ones once feedback arrives.
    pub fn new(setup: CycleSetup, start_ns: u64) -> ControlCycle {
        let n = setup.model.tube_count();
        let rates = JointRateLimits::from_axes(&setup.axes, setup.control.rate_fraction, n);
        let home = setup.model.home();
        let solution = setup.model.forward(&home, None).ok();
        let mut theta = [0.0; MAX_TUBES];
        if let Some(s) = &solution {
            theta[..n].copy_from_slice(s.theta());
        }
        let tip = solution.map(|s| s.tip).unwrap_or_else(Isometry3::identity);
        ControlCycle {
            rates,
            ik_options: IkOptions::control_loop(),
            period_s: 1.0 / setup.control.rate_hz,
            n,
            model: setup.model,
            safety: setup.safety,
            axes: setup.axes,
            control: setup.control,
            network: setup.network,
            rings: setup.rings,
            recorder: setup.recorder,
            power: Power::Disabled,
            motion: Motion::None,
            homed: false,
            fault: None,
            last_motion: None,
            measured: home,
            measured_theta: theta,
            measured_walked_from: home,
            measured_solution: solution,
            feedback_complete: false,
            commanded: home,
            commanded_theta: theta,
            commanded_tip: tip,
            commanded_velocity: [0.0; MAX_JOINTS],
            target_tip: None,
            ik_iterations: 0,
            ik_residual: f64::NAN,
            consecutive_overruns: 0,
            start_ns,
            wall_offset_ns: wall_clock_ns().saturating_sub(start_ns),
            timing: CycleTiming {
                lateness: DurationHistogram::new(),
                compute: DurationHistogram::new(),
                ik: DurationHistogram::new(),
                overruns: 0,
                skipped_cycles: 0,
                worst_stall: None,
                cycles: 0,
            },
            cycle: 0,
            leaked_plans: 0,
        }
    }

    pub fn timing(&self) -> &CycleTiming {
        &self.timing
    }

    pub fn network_mut(&mut self) -> &mut DriveNetwork {
        &mut self.network
    }

    /// Gives the recorder back (to finish it off the loop).
    pub fn take_recorder(&mut self) -> Option<LoopRecorder> {
        self.recorder.take()
    }

    /// Whether a motion is in progress.
    pub fn is_moving(&self) -> bool {
        !matches!(self.motion, Motion::None)
    }

    pub fn mode(&self) -> Mode {
        match self.power {
            Power::Fault => Mode::Fault,
            Power::Disabled | Power::Enabling { .. } => Mode::Disabled,
            Power::Enabled => match self.motion.kind() {
                None => Mode::Hold,
                Some(MotionKind::Home) => Mode::Homing,
                Some(MotionKind::MoveTip) => Mode::MoveTip,
                Some(MotionKind::MoveJoints) => Mode::MoveJoints,
                Some(MotionKind::Jog) => Mode::Jog,
            },
        }
    }

    /// One cycle, woken by `tick`. `now_ns` is CLOCK_MONOTONIC at wake-up.
    pub fn run(&mut self, tick: &Tick, now_ns: u64) {
        let now = Instant::now();
        self.cycle = tick.cycle;
        self.timing.cycles += 1;
        self.timing.lateness.record(tick.lateness_ns);
        if tick.stalled() {
            self.on_stall(tick, now_ns);
            self.consecutive_overruns += 1;
            let overruns = Observation::Overruns {
                count: self.consecutive_overruns,
                limit: self.control.max_consecutive_overruns,
            };
            self.observe(overruns, now_ns);
        } else {
            self.consecutive_overruns = 0;
        }

        if let Err(e) = self.network.receive(now) {
            self.on_network_error(&e, now_ns);
        }
        self.read_feedback(now_ns);
        self.take_events(now_ns);
        self.take_commands(now_ns);
        self.step_power(now_ns);
        self.step_motion(now_ns);
        self.send_targets(now_ns);
        if let Err(e) = self.network.transmit(now) {
            self.on_network_error(&e, now_ns);
        }
        self.publish(tick, now_ns);
        self.timing
            .compute
            .record(super::rt::monotonic_ns().saturating_sub(now_ns));
    }

    /// A wake-up that skipped periods: counted, recorded with its length and the periods the
    /// drives went without SYNC, and a fault (quick stop in this cycle's RPDOs) beyond
    /// `control.max_stall_ms`.
    fn on_stall(&mut self, tick: &Tick, now_ns: u64) {
        let stall = Stall {
            cycle: tick.cycle,
            lateness_ns: tick.lateness_ns,
            periods: tick.missed,
        };
        self.timing.overruns += 1;
        self.timing.skipped_cycles += tick.missed;
        if self
            .timing
            .worst_stall
            .is_none_or(|w| stall.lateness_ns > w.lateness_ns)
        {
            self.timing.worst_stall = Some(stall);
        }
        let ev = LoopEvent::new(self.wall_ns(now_ns), LogLevel::Warning, "stall")
            .value_in(tick.lateness_ns as f64 * 1e-6, "ms")
            .count(tick.missed, "periods without SYNC");
        if let Some(rec) = self.recorder.as_mut() {
            rec.push_event(&ev);
        }
        let stall = Observation::Stall {
            lateness_ns: tick.lateness_ns,
            periods: tick.missed,
            limit_ms: self.control.max_stall_ms,
        };
        self.observe(stall, now_ns);
    }

    fn on_network_error(&mut self, e: &DrivesError, now_ns: u64) {
        let what = match e {
            DrivesError::Bus { action, .. } => *action,
            _ => "the cyclic exchange failed",
        };
        self.observe(Observation::BusFailure { action: what }, now_ns);
    }

    /// Measured joints from the drives' actual positions, and their shape.
    fn read_feedback(&mut self, now_ns: u64) {
        let mut complete = true;
        for j in 0..2 * self.n {
            match self.network.status(j) {
                Some(status) if status.last_feedback.is_some() => {
                    let v = self.axes[j].from_counts(status.actual_position);
                    self.measured.set_joint(j, v);
                }
                _ => complete = false,
            }
        }
        let first_feedback = complete && !self.feedback_complete;
        if first_feedback {
            // First full feedback: command where the stages are, so nothing jumps.
            self.commanded = self.measured;
            self.feedback_complete = true;
        }
        // The shape of the measured joints follows its branch across the whole run: from the
        // last cycle's joints and angles by continuation (one step, the cycle's motion). Before
        // the first full feedback there is no history: the shape at rest.
        let n = self.n;
        let walked = if self.feedback_complete && !first_feedback {
            self.model
                .follow_path(
                    &self.measured_walked_from,
                    &self.measured_theta[..n],
                    &self.measured,
                    &PathOptions::default(),
                    true,
                )
                .map(|w| (w.solution, w.snaps))
        } else {
            self.model
                .forward_unchecked(&self.measured, None)
                .map(|s| (s, 0))
        };
        match walked {
            Ok((solution, snaps)) => {
                let jump_mm = self
                    .measured_solution
                    .map_or(0.0, |s| (s.position() - solution.position()).norm());
                self.measured_theta[..n].copy_from_slice(solution.theta());
                self.measured_walked_from = self.measured;
                self.measured_solution = Some(solution);
                if snaps > 0 {
                    self.observe(Observation::BranchJump { jump_mm }, now_ns);
                }
            }
            Err(_) => {
                self.measured_solution = None;
                self.observe(Observation::MeasuredShapeFailed, now_ns);
            }
        }
    }

    /// Drive events from this cycle's frames, and the drives' states: records and faults.
    fn take_events(&mut self, now_ns: u64) {
        let count = self.network.events().len();
        for k in 0..count {
            let event = self.network.events()[k];
            let record = event_record(&event, self.wall_ns(now_ns));
            if let (Some(rec), Some(ev)) = (self.recorder.as_mut(), record) {
                rec.push_event(&ev);
            }
            self.observe(Observation::Drive(event), now_ns);
        }
        // A drive that leaves operation enabled by itself while we run is a fault too.
        for j in 0..self.network.len() {
            if let Some(status) = self.network.status(j) {
                if let Some(state) = status.state {
                    let node = status.node;
                    self.observe(Observation::DriveState { node, state }, now_ns);
                }
            }
        }
    }

    /// Applies the fault rules to one observation; a fault quick-stops every drive in this
    /// cycle. Returns whether it did.
    fn observe(&mut self, observation: Observation, now_ns: u64) -> bool {
        match fault_rules::fault(observation, self.power_state()) {
            Some(cause) => {
                self.enter_fault(cause, now_ns);
                true
            }
            None => false,
        }
    }

    fn power_state(&self) -> PowerState {
        match self.power {
            Power::Disabled => PowerState::Disabled,
            Power::Enabling { .. } => PowerState::Enabling,
            Power::Enabled => PowerState::Enabled,
            Power::Fault => PowerState::Fault,
        }
    }

    fn ack(&mut self, seq: u64, result: Result<(), LoopRefusal>) {
        // The async side drains acks continuously; a full ring only loses the reply (its
        // request times out with an error), never blocks the loop.
        let _ = self.rings.acks.push(LoopAck {
            seq,
            cycle: self.cycle,
            result,
        });
    }

    fn retire(&mut self, plan: Box<JointTrajectory>) {
        if let Err(rtrb::PushError::Full(plan)) = self.rings.retired.push(plan) {
            // Freeing here would call the allocator on the loop: leak it instead (counted).
            std::mem::forget(plan);
            self.leaked_plans += 1;
        }
    }

    fn take_commands(&mut self, now_ns: u64) {
        for _ in 0..COMMANDS_PER_CYCLE {
            let Ok(Envelope { seq, command }) = self.rings.commands.pop() else {
                break;
            };
            let result = self.apply(command, now_ns);
            self.ack(seq, result);
        }
    }

    fn require_idle_enabled(&self, needs_home: bool) -> Result<(), LoopRefusal> {
        let mode = self.mode();
        match self.power {
            Power::Enabled => {}
            Power::Fault => return Err(LoopRefusal::WrongMode { mode }),
            _ => return Err(LoopRefusal::NotEnabled { mode }),
        }
        if let Some(kind) = self.motion.kind() {
            return Err(LoopRefusal::Busy { kind });
        }
        if needs_home && !self.homed {
            return Err(LoopRefusal::WrongMode { mode });
        }
        Ok(())
    }

    fn same_joints(a: &Joints, b: &Joints) -> bool {
        (0..2 * a.n).all(|j| (a.joint(j) - b.joint(j)).abs() < 1e-9)
    }

    fn apply(&mut self, command: LoopCommand, now_ns: u64) -> Result<(), LoopRefusal> {
        match command {
            LoopCommand::Enable => match self.power {
                Power::Enabled | Power::Enabling { .. } => Ok(()),
                Power::Fault => Err(LoopRefusal::WrongMode { mode: Mode::Fault }),
                Power::Disabled => {
                    self.start_enabling(now_ns);
                    Ok(())
                }
            },
            LoopCommand::Disable => {
                if self.power == Power::Enabled && self.is_moving() {
                    self.brake(EndReason::Operator, true, now_ns);
                } else {
                    self.disable();
                }
                Ok(())
            }
            LoopCommand::Stop => {
                if self.is_moving() {
                    self.brake(EndReason::Operator, false, now_ns);
                }
                Ok(())
            }
            LoopCommand::Estop => {
                self.enter_fault(FaultCause::Estop, now_ns);
                Ok(())
            }
            LoopCommand::ResetFault => {
                if self.power != Power::Fault {
                    return Err(LoopRefusal::WrongMode { mode: self.mode() });
                }
                if let Some(cause) = self.fault_still_present() {
                    return Err(LoopRefusal::FaultPresent(cause));
                }
                self.fault = None;
                self.start_enabling(now_ns);
                Ok(())
            }
            LoopCommand::MoveTip {
                motion_id,
                path,
                speed_mm_s,
                start,
            } => {
                self.require_idle_enabled(true)?;
                if !Self::same_joints(&start, &self.commanded) {
                    return Err(LoopRefusal::StartMoved);
                }
                let limits = TipMotionLimits {
                    speed_mm_s,
                    acceleration_mm_s2: self.control.tip_acceleration_mm_s2,
                    mm_per_rad: self.control.orientation_mm_per_rad,
                };
                let end = path.target_at(1.0);
                let goal_rotation = match end.direction {
                    Some(d) => match end.roll_rad {
                        Some(r) => crate::kinematics::forward::frame_from_direction_roll(&d, r),
                        None => crate::kinematics::forward::minimal_alignment(&d),
                    },
                    None => self.commanded_tip.rotation,
                };
                let motion = TipMotion::new(
                    path,
                    limits,
                    self.commanded,
                    &self.commanded_theta[..self.n],
                    self.safety.config().ik_divergence_mm,
                );
                self.motion = Motion::Tip {
                    id: motion_id,
                    motion,
                    goal: (end.position_mm, goal_rotation),
                    settle_deadline_ns: None,
                    brake_reason: None,
                };
                self.target_tip = Some((end.position_mm, goal_rotation));
                Ok(())
            }
            LoopCommand::MoveJoints {
                motion_id,
                kind,
                plan,
                start,
            } => {
                let check = self
                    .require_idle_enabled(kind != MotionKind::Home)
                    .and_then(|()| {
                        if Self::same_joints(&start, &self.commanded) {
                            Ok(())
                        } else {
                            Err(LoopRefusal::StartMoved)
                        }
                    });
                if let Err(refusal) = check {
                    self.retire(plan);
                    return Err(refusal);
                }
                self.target_tip = None;
                self.motion = Motion::Joints {
                    id: motion_id,
                    kind,
                    plan,
                    start_ns: now_ns,
                    settle_deadline_ns: None,
                };
                Ok(())
            }
            LoopCommand::Jog {
                motion_id,
                velocity,
            } => {
                let deadline_ns = now_ns + self.control.jog_timeout_ms * 1_000_000;
                if let Motion::Jog {
                    id,
                    velocity: v,
                    deadline_ns: d,
                } = &mut self.motion
                {
                    if *id == motion_id {
                        *v = velocity;
                        *d = deadline_ns;
                        return Ok(());
                    }
                }
                self.require_idle_enabled(true)?;
                self.target_tip = None;
                self.motion = Motion::Jog {
                    id: motion_id,
                    velocity,
                    deadline_ns,
                };
                Ok(())
            }
            LoopCommand::StopJog { motion_id } => match self.motion {
                Motion::Jog { id, .. } if id == motion_id => {
                    self.brake(EndReason::Deadman, false, now_ns);
                    Ok(())
                }
                _ => Err(LoopRefusal::NoSuchJog),
            },
        }
    }

    /// The cause of the fault if it is still there (drives in fault, heartbeats missing).
    fn fault_still_present(&self) -> Option<FaultCause> {
        for j in 0..self.network.len() {
            let status = self.network.status(j)?;
            let cause = fault_rules::still_present(DriveCondition {
                node: status.node,
                heartbeat_lost: status.heartbeat_lost,
                statusword: status.statusword,
                state: status.state,
                has_feedback: status.last_feedback.is_some(),
            });
            if cause.is_some() {
                return cause;
            }
        }
        None
    }

    fn start_enabling(&mut self, now_ns: u64) {
        for j in 0..self.network.len() {
            if let Some(status) = self.network.status(j) {
                // Re-arms the drive's state driver: fault reset edge, shutdown, switch on, enable.
                let _ = self.network.reset_fault(status.node);
            }
        }
        self.commanded = self.measured;
        self.power = Power::Enabling {
            deadline_ns: now_ns + 3_000_000_000,
        };
    }

    fn disable(&mut self) {
        self.network.disable_all();
        self.end_motion(MotionOutcome::Stopped, Some(EndReason::Operator));
        self.power = Power::Disabled;
    }

    fn enter_fault(&mut self, cause: FaultCause, now_ns: u64) {
        if self.power == Power::Fault {
            return;
        }
        self.network.quick_stop_all();
        self.power = Power::Fault;
        self.fault = Some(cause);
        self.end_motion(MotionOutcome::Faulted, Some(EndReason::Fault(cause)));
        self.commanded = self.measured;
        let ev = LoopEvent::new(self.wall_ns(now_ns), LogLevel::Error, "fault: quick stop");
        if let Some(rec) = self.recorder.as_mut() {
            rec.push_event(&ev);
        }
    }

    fn end_motion(&mut self, outcome: MotionOutcome, reason: Option<EndReason>) {
        let motion = std::mem::replace(&mut self.motion, Motion::None);
        let (id, kind) = match motion {
            Motion::None => return,
            Motion::Tip { id, .. } => (id, MotionKind::MoveTip),
            Motion::Jog { id, .. } => (id, MotionKind::Jog),
            Motion::Brake { id, kind, .. } => (id, kind),
            Motion::Joints { id, kind, plan, .. } => {
                self.retire(plan);
                (id, kind)
            }
        };
        if outcome == MotionOutcome::Completed && kind == MotionKind::Home {
            self.homed = true;
        }
        self.last_motion = Some(MotionEnd {
            id,
            kind,
            outcome,
            reason,
        });
        self.target_tip = None;
        self.commanded_velocity = [0.0; MAX_JOINTS];
    }

    /// Decelerate the motion in progress to rest (along its path for `move_tip`).
    fn brake(&mut self, reason: EndReason, then_disable: bool, now_ns: u64) {
        if let Motion::Tip {
            motion,
            brake_reason,
            ..
        } = &mut self.motion
        {
            if !then_disable {
                motion.brake();
                *brake_reason = Some(reason);
                return;
            }
        }
        let Some(kind) = self.motion.kind() else {
            return;
        };
        let id = match &self.motion {
            Motion::Tip { id, .. }
            | Motion::Joints { id, .. }
            | Motion::Jog { id, .. }
            | Motion::Brake { id, .. } => *id,
            Motion::None => return,
        };
        // Phase-synchronised ramp: every joint stops at the same time T, the slowest joint
        // decelerating at its limit.
        let mut duration_s: f64 = 0.0;
        for j in 0..2 * self.n {
            duration_s =
                duration_s.max(self.commanded_velocity[j].abs() / self.rates.acceleration[j]);
        }
        let velocity = self.commanded_velocity;
        let old = std::mem::replace(
            &mut self.motion,
            Motion::Brake {
                id,
                kind,
                from: self.commanded,
                velocity,
                start_ns: now_ns,
                duration_s,
                reason,
                then_disable,
            },
        );
        if let Motion::Joints { plan, .. } = old {
            self.retire(plan);
        }
    }

    fn step_power(&mut self, now_ns: u64) {
        if let Power::Enabling { deadline_ns } = self.power {
            let all_enabled = (0..self.network.len()).all(|j| {
                self.network
                    .status(j)
                    .is_some_and(|s| s.state == Some(State::OperationEnabled))
            });
            if all_enabled && self.feedback_complete {
                self.power = Power::Enabled;
                self.commanded = self.measured;
                self.commanded_velocity = [0.0; MAX_JOINTS];
                self.refresh_commanded_shape();
            } else if now_ns > deadline_ns {
                self.observe(Observation::EnableDeadlinePassed, now_ns);
            }
        }
        if matches!(
            self.power,
            Power::Disabled | Power::Fault | Power::Enabling { .. }
        ) {
            // Targets follow the stages while nothing is driven, so re-enabling never jumps.
            self.commanded = self.measured;
            self.refresh_commanded_shape();
        }
    }

    /// FK of the commanded joints (warm), for the status and for jogging in tip space.
    fn refresh_commanded_shape(&mut self) -> Option<ForwardSolution> {
        let warm = self.commanded_theta;
        let solution = self
            .model
            .forward_unchecked(&self.commanded, Some(&warm[..self.n]))
            .ok()?;
        self.commanded_theta[..self.n].copy_from_slice(solution.theta());
        self.commanded_tip = solution.tip;
        Some(solution)
    }

    fn step_motion(&mut self, now_ns: u64) {
        if self.power != Power::Enabled {
            return;
        }
        let dt = self.period_s;
        let previous = self.commanded;
        let mut solution: Option<ForwardSolution> = None;
        let mut finished: Option<(MotionOutcome, Option<EndReason>)> = None;
        let settle_ns = self.control.settle_timeout_ms * 1_000_000;
        self.ik_iterations = 0;
        match &mut self.motion {
            Motion::None => {}
            Motion::Tip {
                motion,
                goal,
                settle_deadline_ns,
                brake_reason,
                ..
            } => {
                if let Some(deadline) = *settle_deadline_ns {
                    let error_mm = match &self.measured_solution {
                        Some(s) => (s.position() - goal.0).norm(),
                        None => f64::INFINITY,
                    };
                    if error_mm <= self.control.arrival_tolerance_mm {
                        finished = Some((MotionOutcome::Completed, None));
                    } else if now_ns > deadline {
                        finished = Some((
                            MotionOutcome::Stopped,
                            Some(EndReason::NotSettled {
                                off: SettleMiss::TipMm(error_mm),
                                after_ms: self.control.settle_timeout_ms,
                            }),
                        ));
                    }
                } else {
                    let t0 = super::rt::monotonic_ns();
                    let step = motion.step(&self.model, &self.rates, &self.ik_options, dt);
                    self.timing
                        .ik
                        .record(super::rt::monotonic_ns().saturating_sub(t0));
                    match step {
                        Ok(step) => {
                            self.commanded = step.joints;
                            self.ik_iterations = step.ik.iterations;
                            self.ik_residual = step.ik.position_error_mm;
                            solution = Some(step.ik.solution);
                            if step.stopped {
                                finished = Some((MotionOutcome::Stopped, *brake_reason));
                            } else if step.finished {
                                *settle_deadline_ns = Some(now_ns + settle_ns);
                            }
                        }
                        Err(TipMotionError::Diverged { s, error_mm, .. }) => {
                            self.enter_fault(FaultCause::IkDiverged { s, error_mm }, now_ns);
                            return;
                        }
                        Err(TipMotionError::Kinematics { s, .. }) => {
                            self.enter_fault(FaultCause::IkFailed { s }, now_ns);
                            return;
                        }
                    }
                }
            }
            Motion::Joints {
                plan,
                start_ns,
                settle_deadline_ns,
                ..
            } => {
                let t = (now_ns - *start_ns) as f64 * 1e-9;
                let sample = plan.sample(t);
                self.commanded = sample.joints;
                if t >= plan.duration_s() {
                    let deadline = *settle_deadline_ns.get_or_insert(now_ns + settle_ns);
                    let target = sample.joints;
                    let arrived = (0..2 * self.n).all(|j| {
                        (self.measured.joint(j) - target.joint(j)).abs()
                            <= self.control.arrival_tolerance_joint
                    });
                    if arrived {
                        finished = Some((MotionOutcome::Completed, None));
                    } else if now_ns > deadline {
                        let (joint, error) = (0..2 * self.n)
                            .map(|j| (j, (self.measured.joint(j) - target.joint(j)).abs()))
                            .fold((0, 0.0), |worst, j| if j.1 > worst.1 { j } else { worst });
                        finished = Some((
                            MotionOutcome::Stopped,
                            Some(EndReason::NotSettled {
                                off: SettleMiss::Joint {
                                    joint,
                                    tubes: self.n,
                                    error,
                                },
                                after_ms: self.control.settle_timeout_ms,
                            }),
                        ));
                    }
                }
            }
            Motion::Jog {
                velocity,
                deadline_ns,
                ..
            } => {
                if now_ns > *deadline_ns {
                    self.brake(EndReason::Deadman, false, now_ns);
                } else {
                    let velocity = *velocity;
                    match self.jog_step(velocity, dt) {
                        Ok(s) => solution = s,
                        Err(cause) => {
                            self.enter_fault(cause, now_ns);
                            return;
                        }
                    }
                }
            }
            Motion::Brake {
                from,
                velocity,
                start_ns,
                duration_s,
                reason,
                then_disable,
                ..
            } => {
                let t = ((now_ns - *start_ns) as f64 * 1e-9).min(*duration_s);
                let mut q = *from;
                for j in 0..2 * self.n {
                    let v = velocity[j];
                    let travel = if *duration_s > 0.0 {
                        v * t - v * t * t / (2.0 * *duration_s)
                    } else {
                        0.0
                    };
                    q.set_joint(j, from.joint(j) + travel);
                }
                self.model.clamp_to_feasible(&mut q);
                self.commanded = q;
                if t >= *duration_s {
                    let (reason, disable) = (*reason, *then_disable);
                    self.end_motion(MotionOutcome::Stopped, Some(reason));
                    if disable {
                        self.disable();
                    }
                }
            }
        }
        if let Some((outcome, reason)) = finished {
            self.end_motion(outcome, reason);
        }
        for j in 0..2 * self.n {
            self.commanded_velocity[j] = (self.commanded.joint(j) - previous.joint(j)) / dt;
        }
        // The safe set, every cycle, on what is about to be commanded.
        let solution = match solution {
            Some(s) => {
                self.commanded_theta[..self.n].copy_from_slice(s.theta());
                self.commanded_tip = s.tip;
                Some(s)
            }
            None => self.refresh_commanded_shape(),
        };
        match solution {
            Some(s) => {
                if let Err(v) = self
                    .safety
                    .check_configuration(&self.model, &self.commanded, &s)
                {
                    self.enter_fault(FaultCause::Safety(v), now_ns);
                    return;
                }
            }
            None => {
                self.enter_fault(FaultCause::MeasuredShape, now_ns);
                return;
            }
        }
        if self.feedback_complete {
            if let Err(v) = self.safety.check_following(&previous, &self.measured) {
                self.enter_fault(FaultCause::Safety(v), now_ns);
            }
        }
    }

    /// One cycle of jog: tip velocity through a warm IK (slowed when a joint would exceed its
    /// velocity limit), or joint velocity within the feasible set.
    fn jog_step(
        &mut self,
        velocity: JogVelocity,
        dt: f64,
    ) -> Result<Option<ForwardSolution>, FaultCause> {
        match velocity {
            JogVelocity::Joints(v) => {
                let mut q = self.commanded;
                for j in 0..2 * self.n {
                    let limited = v[j].clamp(-self.rates.velocity[j], self.rates.velocity[j]);
                    q.set_joint(j, self.commanded.joint(j) + limited * dt);
                }
                self.model.clamp_to_feasible(&mut q);
                self.commanded = q;
                Ok(None)
            }
            JogVelocity::Tip(v) => {
                let goal = self.commanded_tip.translation.vector + Vector3::from(v) * dt;
                let target = IkTarget {
                    position_mm: goal,
                    direction: None,
                    roll_rad: None,
                };
                let t0 = super::rt::monotonic_ns();
                let ik = self
                    .model
                    .inverse(
                        &target,
                        &self.commanded,
                        Some(&self.commanded_theta[..self.n]),
                        &self.ik_options,
                    )
                    .map_err(|_| FaultCause::IkFailed { s: 0.0 })?;
                self.timing
                    .ik
                    .record(super::rt::monotonic_ns().saturating_sub(t0));
                self.ik_iterations = ik.iterations;
                self.ik_residual = ik.position_error_mm;
                // Slow the whole step (tip direction kept) when a joint would be too fast.
                let mut scale: f64 = 1.0;
                for j in 0..2 * self.n {
                    let speed = (ik.joints.joint(j) - self.commanded.joint(j)).abs() / dt;
                    if speed > self.rates.velocity[j] {
                        scale = scale.min(self.rates.velocity[j] / speed);
                    }
                }
                if scale >= 1.0 {
                    self.commanded = ik.joints;
                    return Ok(Some(ik.solution));
                }
                let mut q = self.commanded;
                for j in 0..2 * self.n {
                    let a = self.commanded.joint(j);
                    q.set_joint(j, a + (ik.joints.joint(j) - a) * scale);
                }
                self.model.clamp_to_feasible(&mut q);
                self.commanded = q;
                Ok(None)
            }
        }
    }

    /// Commanded joints to drive counts. Outside a stage's travel is a fault (nothing is sent
    /// beyond the stage's software limits).
    fn send_targets(&mut self, now_ns: u64) {
        for j in 0..2 * self.n {
            let value = self.commanded.joint(j);
            match self.axes[j].to_counts(value) {
                Ok(counts) => self.network.set_target(j, counts),
                // Not driving, it is no fault: the network holds the drives where they are.
                Err(_) => {
                    let outside = Observation::OutsideStageTravel { joint: j, value };
                    if self.observe(outside, now_ns) {
                        return;
                    }
                }
            }
        }
    }

    fn wall_ns(&self, now_ns: u64) -> u64 {
        now_ns + self.wall_offset_ns
    }

    fn publish(&mut self, tick: &Tick, now_ns: u64) {
        let mut drives = [DriveView {
            node: 0,
            statusword: 0,
            state: None,
            position_counts: 0,
        }; MAX_DRIVES];
        let drive_count = self.network.len().min(MAX_DRIVES);
        for (j, view) in drives.iter_mut().enumerate().take(drive_count) {
            if let Some(s) = self.network.status(j) {
                *view = DriveView {
                    node: s.node,
                    statusword: s.statusword.unwrap_or(0),
                    state: s.state,
                    position_counts: s.actual_position,
                };
            }
        }
        let (tip_position, tip_rotation) = match &self.measured_solution {
            Some(s) => (s.position(), s.tip.rotation),
            None => (Vector3::from_element(f64::NAN), UnitQuaternion::identity()),
        };
        let motion = match &self.motion {
            Motion::None => None,
            Motion::Tip { id, motion, .. } => {
                Some((*id, MotionKind::MoveTip, Some(motion.progress())))
            }
            Motion::Joints {
                id,
                kind,
                plan,
                start_ns,
                ..
            } => {
                let d = plan.duration_s().max(1e-9);
                let p = ((now_ns - start_ns) as f64 * 1e-9 / d).min(1.0);
                Some((*id, *kind, Some(p)))
            }
            Motion::Jog { id, .. } => Some((*id, MotionKind::Jog, Some(0.0))),
            // Braking to a stop: no progress to report, and the status says it is stopping.
            Motion::Brake { id, kind, .. } => Some((*id, *kind, None)),
        };
        let status = LoopStatus {
            cycle: tick.cycle,
            time_s: (now_ns.saturating_sub(self.start_ns)) as f64 * 1e-9,
            mode: self.mode(),
            enabled: self.power == Power::Enabled,
            homed: self.homed,
            motion,
            last_motion: self.last_motion,
            fault: self.fault,
            measured: self.measured,
            measured_theta: self.measured_theta,
            commanded: self.commanded,
            commanded_theta: self.commanded_theta,
            tip_position_mm: tip_position,
            tip_rotation,
            commanded_tip_position_mm: self.commanded_tip.translation.vector,
            commanded_tip_rotation: self.commanded_tip.rotation,
            target_tip: self.target_tip,
            drive_count,
            drives,
            overruns: self.timing.overruns,
        };
        // A full ring means the async side is behind: it only ever needs the latest status.
        let _ = self.rings.status.push(status);

        let Some(rec) = self.recorder.as_mut() else {
            return;
        };
        let mut record = StateRecord::EMPTY;
        record.cycle = tick.cycle;
        record.missed_cycles = tick.missed;
        record.time_ns = now_ns + self.wall_offset_ns;
        record.lateness_ns = tick.lateness_ns as i64;
        record.mode = status.mode;
        record.tube_count = self.n as u8;
        for i in 0..self.n {
            record.measured.translation_mm[i] = self.measured.beta_mm[i];
            record.measured.rotation_rad[i] = self.measured.alpha_rad[i];
            record.commanded.translation_mm[i] = self.commanded.beta_mm[i];
            record.commanded.rotation_rad[i] = self.commanded.alpha_rad[i];
        }
        record.tip_measured = pose(&tip_position, &tip_rotation);
        // The pose commanded this cycle (the path point, not the motion's final goal), so that
        // review's tip tracking error is measured against where the tip should be now.
        record.tip_target = pose(
            &self.commanded_tip.translation.vector,
            &self.commanded_tip.rotation,
        );
        record.ik_iterations = self.ik_iterations;
        record.ik_residual = self.ik_residual;
        if let Some(s) = &self.measured_solution {
            record.stability_margin = s.stability_margin;
            record.max_strain = s.max_strain[..self.n].iter().fold(0.0, |m, v| m.max(*v));
        }
        record.drive_count = drive_count as u8;
        for (j, d) in drives
            .iter()
            .enumerate()
            .take(drive_count.min(record::MAX_DRIVES))
        {
            record.drives[j] = record::DriveSample {
                node: d.node,
                statusword: d.statusword,
                state: d.state.map(State::name).unwrap_or("unknown"),
                position: d.position_counts,
            };
        }
        rec.push_state(&record);
    }
}

/// The `/cannula/events` record of a drive event (faults are decided by [`fault_rules`]).
fn event_record(event: &DriveEvent, time_ns: u64) -> Option<LoopEvent> {
    let ev = |level, text| LoopEvent::new(time_ns, level, text);
    Some(match *event {
        DriveEvent::Emcy { node, emcy } => ev(LogLevel::Error, "EMCY")
            .node(node)
            .code(u32::from(emcy.code)),
        DriveEvent::Fault {
            node, statusword, ..
        } => ev(LogLevel::Error, "drive fault")
            .node(node)
            .code(u32::from(statusword)),
        DriveEvent::HeartbeatLost { node, .. } => ev(LogLevel::Error, "heartbeat lost").node(node),
        DriveEvent::FollowingError { node, .. } => {
            ev(LogLevel::Error, "drive following error").node(node)
        }
        DriveEvent::TransitionFailed { node, .. } => {
            ev(LogLevel::Error, "drive transition failed").node(node)
        }
        DriveEvent::Bus { .. } => ev(LogLevel::Warning, "CAN bus error"),
        DriveEvent::HeartbeatResumed { node, .. } => {
            ev(LogLevel::Info, "heartbeat resumed").node(node)
        }
        DriveEvent::FaultCleared { node, .. } => {
            ev(LogLevel::Info, "drive fault cleared").node(node)
        }
        DriveEvent::UnexpectedBootUp { node } => {
            ev(LogLevel::Error, "unexpected boot-up").node(node)
        }
        DriveEvent::NmtStateChanged { .. } | DriveEvent::Malformed { .. } => return None,
    })
}

fn pose(p: &Vector3<f64>, r: &UnitQuaternion<f64>) -> record::TipPose {
    let q = r.quaternion();
    record::TipPose {
        position_mm: [p.x, p.y, p.z],
        orientation_xyzw: [q.i, q.j, q.k, q.w],
    }
}
