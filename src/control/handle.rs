//! The async side of the control loop: the operator interface's [`Controller`].
//!
//! Commands are validated and checked against the safe set here, off the loop (a `move_tip`
//! path is walked with IK, a joint plan sampled), then queued to the loop through a lock-free
//! ring; the loop acknowledges each one (it may still refuse, e.g. when the robot moved since
//! the check). A pump task drains the loop's status ring into a `watch` channel for `status`
//! and `subscribe`, frees retired joint plans, and records fault details.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use nalgebra::Vector3;
use tokio::sync::{oneshot, watch};

use super::command::{
    EndReason, Envelope, FaultCause, JogVelocity, LoopAck, LoopCommand, LoopRefusal, LoopStatus,
};
use super::config::ControlConfig;
use super::joint_move::JointTrajectory;
use super::safety::{Refusal, Safety};
use super::tip_path::{JointRateLimits, TipPath, MAX_JOINTS};
use super::vocabulary::{Command, Jog, Mode, MotionKind, MoveTip, Outcome};
use crate::kinematics::forward::roll_of;
use crate::kinematics::{IkOptions, IkTarget, Joints, Model};
use crate::record::{LogLevel, RecorderHandle};
use crate::server::{
    ActiveMotion, Controller, Exchange, FinishedMotion, Origin, ReplyError, StatusSnapshot, TipPose,
};

/// The async side's ends of the rings.
pub struct HandleRings {
    pub commands: rtrb::Producer<Envelope>,
    pub acks: rtrb::Consumer<LoopAck>,
    pub status: rtrb::Consumer<LoopStatus>,
    pub retired: rtrb::Consumer<Box<JointTrajectory>>,
}

/// How long a command may wait for the loop's acknowledgement.
const ACK_TIMEOUT: Duration = Duration::from_millis(1_000);
/// How often the pump drains the loop's rings.
const PUMP_PERIOD: Duration = Duration::from_millis(2);
/// How often the status snapshot is refreshed (subscribers read from it).
const SNAPSHOT_PERIOD: Duration = Duration::from_millis(10);

/// Everything the checks off the loop need.
pub struct Planning {
    pub model: Model,
    pub safety: Safety,
    pub control: ControlConfig,
    pub rates: JointRateLimits,
    pub jerk: [f64; MAX_JOINTS],
    pub home: Joints,
    /// Seeds for solving a target from scratch (is it reachable at all?), built once.
    pub seeds: crate::kinematics::ik::SeedTable,
}

struct Shared {
    commands: Mutex<rtrb::Producer<Envelope>>,
    pending: Mutex<HashMap<u64, oneshot::Sender<Result<(), LoopRefusal>>>>,
    next_seq: AtomicU64,
    next_motion: AtomicU64,
    latest: Mutex<Option<LoopStatus>>,
    status_tx: watch::Sender<StatusSnapshot>,
    planning: Planning,
    recorder: Option<RecorderHandle>,
    /// The connection that owns the current jog, and its motion id.
    jog: Mutex<Option<(u64, u64)>>,
}

/// The operator interface's view of the loop. Cheap to clone.
#[derive(Clone)]
pub struct LoopHandle {
    shared: Arc<Shared>,
}

impl LoopHandle {
    /// The handle and its pump (spawn the pump on the runtime; it ends when `rings` are closed).
    pub fn new(
        rings: HandleRings,
        planning: Planning,
        recorder: Option<RecorderHandle>,
    ) -> (LoopHandle, impl std::future::Future<Output = ()>) {
        let n = planning.model.tube_count();
        let (status_tx, _) = watch::channel(StatusSnapshot::initial(n));
        let HandleRings {
            commands,
            acks,
            status,
            retired,
        } = rings;
        let shared = Arc::new(Shared {
            commands: Mutex::new(commands),
            pending: Mutex::new(HashMap::new()),
            next_seq: AtomicU64::new(1),
            next_motion: AtomicU64::new(1),
            latest: Mutex::new(None),
            status_tx,
            planning,
            recorder,
            jog: Mutex::new(None),
        });
        let pump = pump(shared.clone(), acks, status, retired);
        (LoopHandle { shared }, pump)
    }

    /// The latest status from the loop (`None` before its first cycle).
    pub fn latest(&self) -> Option<LoopStatus> {
        *self.shared.latest.lock().unwrap()
    }

    /// Waits until the loop has run at least one cycle.
    pub async fn wait_first_status(&self, timeout: Duration) -> bool {
        let deadline = tokio::time::Instant::now() + timeout;
        while tokio::time::Instant::now() < deadline {
            if self.latest().is_some() {
                return true;
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        false
    }

    async fn send(&self, command: LoopCommand) -> Result<(), ReplyError> {
        let seq = self.shared.next_seq.fetch_add(1, Ordering::Relaxed);
        let (tx, rx) = oneshot::channel();
        self.shared.pending.lock().unwrap().insert(seq, tx);
        let pushed = self
            .shared
            .commands
            .lock()
            .unwrap()
            .push(Envelope { seq, command });
        if pushed.is_err() {
            self.shared.pending.lock().unwrap().remove(&seq);
            return Err(ReplyError::internal(
                "the control loop's command queue is full; try again",
            ));
        }
        match tokio::time::timeout(ACK_TIMEOUT, rx).await {
            Ok(Ok(Ok(()))) => Ok(()),
            Ok(Ok(Err(refusal))) => Err(refusal_reply(&refusal)),
            Ok(Err(_)) | Err(_) => {
                self.shared.pending.lock().unwrap().remove(&seq);
                Err(ReplyError::internal(
                    "the control loop did not answer within 1 s",
                ))
            }
        }
    }

    fn status_now(&self) -> Result<LoopStatus, ReplyError> {
        self.latest()
            .ok_or_else(|| ReplyError::invalid_state("the control loop has not started yet"))
    }

    fn motion_id(&self) -> u64 {
        self.shared.next_motion.fetch_add(1, Ordering::Relaxed)
    }

    /// Checks and starts a joint-space motion to `target`.
    async fn start_joint_move(
        &self,
        target: Joints,
        kind: MotionKind,
        duration_s: Option<f64>,
    ) -> Result<Outcome, ReplyError> {
        let p = &self.shared.planning;
        let status = self.status_now()?;
        ready_for_motion(&status, kind != MotionKind::Home)?;
        let start = status.commanded;
        let name = kind.as_str();
        p.safety
            .check_joint_target(&p.model, &target)
            .map_err(|v| ReplyError::refused(format!("{name}: the target: {v}; nothing moved")))?;
        let longest = p.control.max_motion_duration_s;
        if let Some(d) = duration_s {
            if d > longest {
                return Err(ReplyError::refused(format!(
                    "{name}.duration_s {d:e} s is above control.max_motion_duration_s \
                     ({longest} s); nothing moved"
                )));
            }
        }
        let plan = JointTrajectory::plan(&start, &target, &p.rates, &p.jerk, duration_s)
            .map_err(|e| ReplyError::refused(format!("{e}; nothing moved")))?;
        if plan.duration_s().is_nan() || plan.duration_s() > longest {
            return Err(ReplyError::refused(format!(
                "{name}: the motion would take {:.1} s within the stages' limits, above \
                 control.max_motion_duration_s ({longest} s); nothing moved",
                plan.duration_s()
            )));
        }
        // The branch walk first: a snap is named as such, not as the margin it passes.
        crate::control::branch_check::precheck_joint_branch(
            &p.model,
            &status.measured,
            &status.measured_theta[..start.n],
            &target,
            p.safety.config().reach_tolerance_mm,
        )
        .map_err(|e| ReplyError::refused(format!("{name}: {e}; nothing moved")))?;
        p.safety
            .precheck_joint_path(
                &p.model,
                |t| plan.sample(t).joints,
                plan.duration_s(),
                &status.commanded_theta[..start.n],
            )
            .map_err(|e| refused_motion(kind, &e))?;
        let motion_id = self.motion_id();
        self.send(LoopCommand::MoveJoints {
            motion_id,
            kind,
            plan: Box::new(plan),
            start,
        })
        .await?;
        Ok(Outcome::MotionStarted { motion_id })
    }

    async fn move_tip(&self, m: &MoveTip) -> Result<Outcome, ReplyError> {
        let p = &self.shared.planning;
        let speed = m.speed_mm_s.unwrap_or(p.control.tip_speed_mm_s);
        if speed > p.control.max_tip_speed_mm_s {
            return Err(ReplyError::refused(format!(
                "move_tip.speed_mm_s {speed:e} is above the configured maximum {} mm/s \
                 (control.max_tip_speed_mm_s); nothing moved",
                p.control.max_tip_speed_mm_s
            )));
        }
        if speed.is_nan() || speed < p.control.min_speed_mm_s {
            return Err(ReplyError::refused(format!(
                "move_tip.speed_mm_s {speed:e} is below the minimum {} mm/s \
                 (control.min_speed_mm_s); nothing moved",
                p.control.min_speed_mm_s
            )));
        }
        let status = self.status_now()?;
        ready_for_motion(&status, true)?;
        let target = IkTarget::new(m.position_mm, m.direction, m.roll_rad)
            .map_err(|e| ReplyError::refused(format!("move_tip: {e}")))?;
        let path = TipPath::new(
            status.commanded_tip_position_mm,
            status.commanded_tip_rotation,
            &target,
            p.control.orientation_mm_per_rad,
        );
        // Cruise plus a ramp up and down: the path's duration at this speed.
        let seconds = path.metric_length_mm() / speed + speed / p.control.tip_acceleration_mm_s2;
        let longest = p.control.max_motion_duration_s;
        if seconds.is_nan() || seconds > longest {
            return Err(ReplyError::refused(format!(
                "move_tip: the path would take {seconds:.1} s at speed_mm_s {speed}, above \
                 control.max_motion_duration_s ({longest} s); nothing moved"
            )));
        }
        let start = status.commanded;
        let shared = self.shared.clone();
        // Walking the path with IK takes a few ms for a long path: keep it off the runtime.
        let checked = tokio::task::spawn_blocking(move || {
            let p = &shared.planning;
            p.safety
                .check_target_reachable(&p.model, &target, &p.seeds)?;
            p.safety.precheck_tip_path(
                &p.model,
                &path,
                &start,
                &status.commanded_theta[..start.n],
                &IkOptions::default(),
            )
        })
        .await
        .map_err(|e| ReplyError::internal(format!("the path check failed: {e}")))?;
        checked.map_err(|e| refused_motion(MotionKind::MoveTip, &e))?;
        let motion_id = self.motion_id();
        self.send(LoopCommand::MoveTip {
            motion_id,
            path,
            speed_mm_s: speed,
            start,
        })
        .await?;
        Ok(Outcome::MotionStarted { motion_id })
    }

    async fn jog(&self, origin: Origin, jog: &Jog) -> Result<Outcome, ReplyError> {
        let p = &self.shared.planning;
        let velocity = jog_velocity(p, jog)?;
        let renewing = {
            let owner = *self.shared.jog.lock().unwrap();
            let status = self.status_now()?;
            match (owner, status.motion) {
                (Some((conn, id)), Some((active, MotionKind::Jog, _)))
                    if conn == origin.connection && id == active =>
                {
                    Some(id)
                }
                _ => None,
            }
        };
        let status = self.status_now()?;
        if renewing.is_none() {
            ready_for_motion(&status, true)?;
        }
        // Where the loop can take the jog before it is renewed (each renewal is checked
        // again): checked whole, as the loop will check it every cycle.
        let shared = self.shared.clone();
        let checked =
            tokio::task::spawn_blocking(move || precheck_jog(&shared.planning, &status, &velocity))
                .await
                .map_err(|e| ReplyError::internal(format!("the jog check failed: {e}")))?;
        if let Err(refusal) = checked {
            return Err(match renewing {
                Some(motion_id) => {
                    // The jog in progress would go on until its deadman: brake it now.
                    *self.shared.jog.lock().unwrap() = None;
                    let _ = self.send(LoopCommand::StopJog { motion_id }).await;
                    ReplyError::refused(format!("jog: {refusal}; the jog stops"))
                }
                None => refused_motion(MotionKind::Jog, &refusal),
            });
        }
        let motion_id = match renewing {
            Some(id) => id,
            None => self.motion_id(),
        };
        self.send(LoopCommand::Jog {
            motion_id,
            velocity,
        })
        .await?;
        *self.shared.jog.lock().unwrap() = Some((origin.connection, motion_id));
        Ok(Outcome::MotionStarted { motion_id })
    }
}

/// A jog's velocity, refused (naming the field and the limit) when a component is above its
/// stage's velocity limit (tip: `control.max_tip_speed_mm_s`) or, when not zero, below the
/// minimum speed. Refused rather than clamped, so that the operator's number is never
/// silently replaced.
fn jog_velocity(p: &Planning, jog: &Jog) -> Result<JogVelocity, ReplyError> {
    let n = p.model.tube_count();
    let c = &p.control;
    match jog {
        Jog::Tip { velocity_mm_s } => {
            let v = Vector3::from(*velocity_mm_s);
            // Scaled first: the norm of [1e300, 1e300, 0] would overflow.
            let scale = v.amax();
            let speed = if scale > 0.0 {
                scale * (v / scale).norm()
            } else {
                0.0
            };
            if speed > c.max_tip_speed_mm_s {
                return Err(ReplyError::refused(format!(
                    "jog.tip_velocity_mm_s: {speed:e} mm/s is above the configured maximum {} \
                     mm/s (control.max_tip_speed_mm_s); nothing moved",
                    c.max_tip_speed_mm_s
                )));
            }
            if speed > 0.0 && speed < c.min_speed_mm_s {
                return Err(ReplyError::refused(format!(
                    "jog.tip_velocity_mm_s: {speed:e} mm/s is below the minimum {} mm/s \
                     (control.min_speed_mm_s); nothing moved",
                    c.min_speed_mm_s
                )));
            }
            Ok(JogVelocity::Tip(*velocity_mm_s))
        }
        Jog::Joints {
            beta_mm_s,
            alpha_rad_s,
        } => {
            if beta_mm_s.len() != n || alpha_rad_s.len() != n {
                return Err(ReplyError::refused(format!(
                    "jog: beta_mm_s and alpha_rad_s need {n} values each"
                )));
            }
            let mut v = [0.0; MAX_JOINTS];
            v[..n].copy_from_slice(beta_mm_s);
            v[n..2 * n].copy_from_slice(alpha_rad_s);
            for (j, &value) in v.iter().enumerate().take(2 * n) {
                let (field, index, unit, min) = if j < n {
                    ("beta_mm_s", j, "mm/s", c.min_speed_mm_s)
                } else {
                    ("alpha_rad_s", j - n, "rad/s", c.min_speed_rad_s)
                };
                let limit = p.rates.velocity[j];
                if value.abs() > limit {
                    return Err(ReplyError::refused(format!(
                        "jog.{field}[{index}]: {value:e} {unit} is beyond the stage's velocity \
                         limit {limit} {unit} (its max_velocity times control.rate_fraction); \
                         nothing moved"
                    )));
                }
                if value != 0.0 && value.abs() < min {
                    return Err(ReplyError::refused(format!(
                        "jog.{field}[{index}]: {value:e} {unit} is below the minimum {min} \
                         {unit} (control.min_speed_{}); nothing moved",
                        &unit.replace('/', "_")
                    )));
                }
            }
            Ok(JogVelocity::Joints(v))
        }
    }
}

/// Margin on a jog's horizon for the status the check starts from being a few cycles old
/// and for the command's way to the loop.
const JOG_HORIZON_MARGIN_S: f64 = 0.05;

/// The jog over the longest it can run unrenewed (the loop's deadman, a margin, braking).
fn precheck_jog(p: &Planning, status: &LoopStatus, velocity: &JogVelocity) -> Result<(), Refusal> {
    let n = status.commanded.n;
    let deadman_s = p.control.jog_timeout_ms as f64 * 1e-3 + JOG_HORIZON_MARGIN_S;
    let theta = &status.commanded_theta[..n];
    match velocity {
        JogVelocity::Joints(v) => {
            // Braking ramps every joint down together in the slowest joint's time.
            let brake_s = (0..2 * n)
                .map(|j| v[j].abs() / p.rates.acceleration[j])
                .fold(0.0, f64::max);
            let horizon_s = deadman_s + 0.5 * brake_s;
            p.safety
                .precheck_jog_joints(&p.model, &status.commanded, theta, v, horizon_s)
        }
        JogVelocity::Tip(v) => {
            let v = Vector3::from(*v);
            // The joint speeds behind a tip speed are not known here: brake at the tip's
            // acceleration.
            let brake_s = v.norm() / p.control.tip_acceleration_mm_s2;
            p.safety.precheck_jog_tip(
                &p.model,
                &status.commanded,
                theta,
                &status.commanded_tip_position_mm,
                &v,
                deadman_s + 0.5 * brake_s,
                &IkOptions::control_loop(),
            )
        }
    }
}

fn refused_motion(kind: MotionKind, refusal: &Refusal) -> ReplyError {
    ReplyError::refused(format!("{}: {refusal}; nothing moved", kind.as_str()))
}

/// Motions need enabled drives, no motion in progress and (except homing) a homed robot.
fn ready_for_motion(status: &LoopStatus, needs_home: bool) -> Result<(), ReplyError> {
    match status.mode {
        Mode::Fault => {
            let cause = status
                .fault
                .map(|c| c.to_string())
                .unwrap_or_else(|| "unknown".into());
            return Err(ReplyError::fault(format!(
                "the controller is in fault ({cause}): send reset_fault first"
            )));
        }
        Mode::Disabled => {
            return Err(ReplyError::invalid_state(
                "the drives are disabled: send enable first",
            ))
        }
        _ => {}
    }
    if let Some((_, kind, _)) = status.motion {
        return Err(ReplyError::invalid_state(format!(
            "a {} motion is in progress: stop it first",
            kind.as_str()
        )));
    }
    if needs_home && !status.homed {
        return Err(ReplyError::invalid_state(
            "the robot is not homed: send home first",
        ));
    }
    Ok(())
}

fn refusal_reply(refusal: &LoopRefusal) -> ReplyError {
    match refusal {
        LoopRefusal::FaultPresent(_) => ReplyError::fault(refusal.to_string()),
        LoopRefusal::WrongMode { mode: Mode::Fault } => {
            ReplyError::fault(format!("{refusal}: send reset_fault first"))
        }
        _ => ReplyError::invalid_state(refusal.to_string()),
    }
}

impl Controller for LoopHandle {
    fn tube_count(&self) -> usize {
        self.shared.planning.model.tube_count()
    }

    async fn execute(&self, origin: Origin, command: Command) -> Result<Outcome, ReplyError> {
        match command {
            Command::Enable => self.send(LoopCommand::Enable).await.map(|()| Outcome::DONE),
            Command::Disable => self
                .send(LoopCommand::Disable)
                .await
                .map(|()| Outcome::DONE),
            Command::Stop => self.send(LoopCommand::Stop).await.map(|()| Outcome::DONE),
            Command::Estop => self.send(LoopCommand::Estop).await.map(|()| Outcome::DONE),
            Command::ResetFault => self
                .send(LoopCommand::ResetFault)
                .await
                .map(|()| Outcome::DONE),
            Command::Home => {
                let home = self.shared.planning.home;
                self.start_joint_move(home, MotionKind::Home, None).await
            }
            Command::MoveTip(m) => self.move_tip(&m).await,
            Command::MoveJoints(m) => {
                let target = Joints::new(&m.beta_mm, &m.alpha_rad)
                    .map_err(|e| ReplyError::refused(format!("move_joints: {e}")))?;
                self.start_joint_move(target, MotionKind::MoveJoints, m.duration_s)
                    .await
            }
            Command::Jog(j) => self.jog(origin, &j).await,
            Command::StopJog { .. } => {
                let owner = *self.shared.jog.lock().unwrap();
                match owner {
                    Some((conn, motion_id)) if conn == origin.connection => {
                        *self.shared.jog.lock().unwrap() = None;
                        // NoSuchJog: it had already ended; nothing to stop.
                        match self.send(LoopCommand::StopJog { motion_id }).await {
                            Ok(()) | Err(_) => Ok(Outcome::DONE),
                        }
                    }
                    _ => Ok(Outcome::DONE),
                }
            }
            Command::Mark { text } => {
                if let Some(rec) = &self.shared.recorder {
                    rec.mark(text)
                        .map_err(|e| ReplyError::internal(format!("mark: {e}")))?;
                }
                Ok(Outcome::DONE)
            }
        }
    }

    fn subscribe(&self) -> watch::Receiver<StatusSnapshot> {
        self.shared.status_tx.subscribe()
    }

    fn record_exchange(&self, exchange: &Exchange<'_>) {
        if let Some(rec) = &self.shared.recorder {
            let request = serde_json::from_str(exchange.request)
                .unwrap_or_else(|_| serde_json::Value::String(exchange.request.to_owned()));
            let reply = serde_json::from_str(exchange.reply)
                .unwrap_or_else(|_| serde_json::Value::String(exchange.reply.to_owned()));
            // A full queue only loses this record; the operator is never blocked.
            let _ = rec.command(request, reply);
        }
    }

    fn record_warning(&self, source: &'static str, message: &str) {
        if let Some(rec) = &self.shared.recorder {
            let _ = rec.event(LogLevel::Warning, source, message);
        }
    }

    fn recording_failure(&self) -> Option<String> {
        self.shared.recorder.as_ref()?.failure().map(str::to_owned)
    }

    fn recording_enabled(&self) -> bool {
        self.shared.recorder.is_some()
    }
}

fn tip_pose(p: &Vector3<f64>, r: &nalgebra::UnitQuaternion<f64>) -> Option<TipPose> {
    if !p.iter().all(|v| v.is_finite()) {
        return None;
    }
    let d = r * Vector3::z();
    Some(TipPose {
        position_mm: [p.x, p.y, p.z],
        direction: [d.x, d.y, d.z],
        roll_rad: roll_of(r),
    })
}

/// The operator's view of one loop status.
pub fn snapshot(s: &LoopStatus) -> StatusSnapshot {
    StatusSnapshot {
        cycle: s.cycle,
        time_s: s.time_s,
        mode: s.mode,
        enabled: s.enabled,
        homed: s.homed,
        motion: s.motion.map(|(id, kind, progress)| ActiveMotion {
            id,
            kind,
            progress,
            stopping: progress.is_none(),
        }),
        last_motion: s.last_motion.map(|m| FinishedMotion {
            id: m.id,
            kind: m.kind,
            outcome: m.outcome,
            message: m.reason.map(|r| r.to_string()),
        }),
        fault: s.fault.map(|c| c.to_string()),
        tip: tip_pose(&s.tip_position_mm, &s.tip_rotation),
        target_tip: s.target_tip.and_then(|(p, r)| tip_pose(&p, &r)),
        joints: crate::server::Joints {
            beta_mm: s.measured.beta().to_vec(),
            alpha_rad: s.measured.alpha().to_vec(),
        },
    }
}

async fn pump(
    shared: Arc<Shared>,
    mut acks: rtrb::Consumer<LoopAck>,
    mut status: rtrb::Consumer<LoopStatus>,
    mut retired: rtrb::Consumer<Box<JointTrajectory>>,
) {
    let mut ticker = tokio::time::interval(PUMP_PERIOD);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut last_snapshot = tokio::time::Instant::now();
    let mut last_fault: Option<FaultCause> = None;
    let mut last_end: Option<u64> = None;
    // Acks wait here until the status of their cycle is published, so that a `status` asked
    // right after a reply already shows what the reply said (a started motion, a fault reset).
    let mut early: Vec<LoopAck> = Vec::with_capacity(64);
    loop {
        ticker.tick().await;
        while let Ok(ack) = acks.pop() {
            early.push(ack);
        }
        let mut newest = None;
        while let Ok(s) = status.pop() {
            newest = Some(s);
        }
        if let Some(s) = newest {
            *shared.latest.lock().unwrap() = Some(s);
        }
        let latest = *shared.latest.lock().unwrap();
        let published = latest.map(|s| s.cycle);
        // A loop that has ended publishes no more: answer what it decided.
        let ended = acks.is_abandoned() && status.is_abandoned();
        let answerable = |ack: &LoopAck| ended || published.is_some_and(|c| c >= ack.cycle);
        if early.iter().any(answerable) {
            // The status the operator reads next already holds what the reply says.
            if let Some(s) = &latest {
                shared.status_tx.send_replace(snapshot(s));
                last_snapshot = tokio::time::Instant::now();
            }
            early.retain(|ack| {
                if !answerable(ack) {
                    return true;
                }
                if let Some(tx) = shared.pending.lock().unwrap().remove(&ack.seq) {
                    let _ = tx.send(ack.result);
                }
                false
            });
        }
        // Freed here, off the loop.
        while retired.pop().is_ok() {}
        if let Some(s) = newest {
            if s.fault != last_fault {
                if let (Some(cause), Some(rec)) = (s.fault, &shared.recorder) {
                    let _ = rec.event(LogLevel::Error, "fault", cause.to_string());
                }
                if let Some(cause) = s.fault {
                    tracing::error!(%cause, "fault: every drive quick-stopped");
                }
                last_fault = s.fault;
            }
            if let Some(end) = s.last_motion {
                if last_end != Some(end.id) {
                    last_end = Some(end.id);
                    let text = match end.reason {
                        Some(EndReason::Fault(_)) | None => format!(
                            "motion {} ({}) ended: {:?}",
                            end.id,
                            end.kind.as_str(),
                            end.outcome
                        ),
                        Some(reason) => format!(
                            "motion {} ({}) ended: {:?}: {reason}",
                            end.id,
                            end.kind.as_str(),
                            end.outcome
                        ),
                    };
                    tracing::info!("{text}");
                    if let Some(rec) = &shared.recorder {
                        let _ = rec.event(LogLevel::Info, "motion", text);
                    }
                }
            }
            if last_snapshot.elapsed() >= SNAPSHOT_PERIOD {
                last_snapshot = tokio::time::Instant::now();
                shared.status_tx.send_replace(snapshot(&s));
            }
        }
        if acks.is_abandoned() && status.is_abandoned() {
            // The loop has ended: answer what is left, publish the last state, stop.
            for (_, tx) in shared.pending.lock().unwrap().drain() {
                let _ = tx.send(Err(LoopRefusal::WrongMode {
                    mode: Mode::Disabled,
                }));
            }
            if let Some(s) = *shared.latest.lock().unwrap() {
                shared.status_tx.send_replace(snapshot(&s));
            }
            return;
        }
    }
}
